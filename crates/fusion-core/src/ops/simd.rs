//! Run-time choice of AVX-512 code for the kernels' own loops.
//!
//! The workspace builds for baseline x86-64 (SSE2), so the loops of this
//! crate vectorise 4 floats wide even on this project's AVX-512 machine
//! (`gemm` picks its AVX-512 kernels at run time by itself). [`avx512_fn!`]
//! compiles a function's body twice, once with `avx512f` enabled, and picks
//! that copy when the CPU has it. The two copies compute the same bits:
//! Rust never fuses or reorders float operations, so a wider vector only
//! changes how many lanes run at once. Example: the depth net's 2x2 pool
//! backward, 27% of its step at 1 thread as scalar code, 6% after.

/// Defines `fn name(args) -> ret { body }` so that on x86-64 CPUs with
/// AVX-512F the body runs as code compiled for it (see the module docs).
/// Optional generics are written `[T: Bound]` after the name.
macro_rules! avx512_fn {
    (
        $(#[$meta:meta])*
        $vis:vis fn $name:ident $([$($g:ident: $bound:path),+])? ($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)?
        $body:block
    ) => {
        $(#[$meta])*
        $vis fn $name $(<$($g: $bound),+>)? ($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn portable $(<$($g: $bound),+>)? ($($arg: $ty),*) $(-> $ret)? $body

            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f")]
            fn avx512 $(<$($g: $bound),+>)? ($($arg: $ty),*) $(-> $ret)? {
                portable($($arg),*)
            }

            #[cfg(target_arch = "x86_64")]
            if $crate::ops::simd::avx512_allowed() && std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: `avx512` only needs AVX-512F, which the CPU has
                // (checked on the line above).
                return unsafe { avx512($($arg),*) };
            }
            portable($($arg),*)
        }
    };
}

pub(crate) use avx512_fn;

/// [`avx512_fn!`] with a third copy compiled for AVX2, picked on CPUs with
/// AVX2 but not AVX-512F (the project's 2-core development machine): for
/// loops whose baseline copy is slow enough to matter there (the entropy
/// probe's `exp`, [`super::exp`]). AVX2 does not imply FMA and Rust never
/// contracts `a * b + c`, so all three copies give the same bits.
macro_rules! avx_fn {
    (
        $(#[$meta:meta])*
        $vis:vis fn $name:ident ($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)?
        $body:block
    ) => {
        $(#[$meta])*
        $vis fn $name ($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn portable ($($arg: $ty),*) $(-> $ret)? $body

            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f")]
            fn avx512 ($($arg: $ty),*) $(-> $ret)? {
                portable($($arg),*)
            }

            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            fn avx2 ($($arg: $ty),*) $(-> $ret)? {
                portable($($arg),*)
            }

            #[cfg(target_arch = "x86_64")]
            if $crate::ops::simd::avx512_allowed() {
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: `avx512` only needs AVX-512F, which the CPU has.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: `avx2` only needs AVX2, which the CPU has.
                    return unsafe { avx2($($arg),*) };
                }
            }
            portable($($arg),*)
        }
    };
}

pub(crate) use avx_fn;

/// Tests set this to run the portable copies on an AVX-512 machine too (both
/// copies give the same bits, so other tests running meanwhile are unaffected).
#[cfg(test)]
pub(crate) static FORCE_PORTABLE: std::sync::atomic::AtomicBool =
    std::sync::atomic::AtomicBool::new(false);

/// Whether [`avx512_fn!`] may pick its AVX-512 copy (always, outside tests).
#[inline(always)]
pub(crate) fn avx512_allowed() -> bool {
    #[cfg(test)]
    if FORCE_PORTABLE.load(std::sync::atomic::Ordering::Relaxed) {
        return false;
    }
    true
}

#[cfg(test)]
mod tests {
    avx512_fn! {
        /// A sum with 16 partial sums, generic, to exercise the macro's forms.
        fn scaled_sum[T: Copy](v: &[f32], k: T, f: fn(T) -> f32) -> f32 {
            let mut acc = [0f32; 16];
            for c in v.chunks_exact(16) {
                for (a, &x) in acc.iter_mut().zip(c) {
                    *a += x * f(k);
                }
            }
            acc.iter().sum()
        }
    }

    #[test]
    fn dispatched_body_computes_what_the_plain_body_does() {
        let v: Vec<f32> = (0..160).map(|i| (i as f32).sin()).collect();
        let double = |k: f32| 2.0 * k;
        let got = scaled_sum(&v, 0.5f32, double);
        let mut acc = [0f32; 16];
        for c in v.chunks_exact(16) {
            for (a, &x) in acc.iter_mut().zip(c) {
                *a += x * double(0.5);
            }
        }
        assert_eq!(got.to_bits(), acc.iter().sum::<f32>().to_bits());
    }
}
