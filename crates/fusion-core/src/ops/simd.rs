//! Run-time choice of wider vector code for the kernels' own loops.
//!
//! The workspace builds for baseline x86-64 (SSE2), so the loops of this
//! crate would vectorise 4 floats wide on every CPU (`gemm` picks its FMA
//! kernels at run time by itself). [`vector_fn!`] compiles a function's body
//! three times, for AVX-512F, for AVX2 and for the baseline, and runs the
//! widest copy the CPU has. The copies compute the same bits: Rust never
//! fuses (AVX2 does not imply FMA, and `a * b + c` is never contracted) or
//! reorders float operations, so a wider vector only changes how many lanes
//! run at once. Example: the depth net's 2x2 pool backward, 27% of its step
//! at 1 thread as scalar code, 6% after.

/// Defines `fn name(args) -> ret { body }` so that on x86-64 the body runs as
/// code compiled for AVX-512F or AVX2 where the CPU has it (see the module
/// docs). Optional generics are written `[T: Bound]` after the name.
macro_rules! vector_fn {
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
            #[target_feature(enable = "avx2")]
            fn avx2 $(<$($g: $bound),+>)? ($($arg: $ty),*) $(-> $ret)? {
                portable($($arg),*)
            }

            #[cfg(target_arch = "x86_64")]
            if $crate::ops::simd::wide_allowed() {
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

pub(crate) use vector_fn;

/// Tests set this to run the portable copies on a wider CPU too (every copy
/// gives the same bits, so other tests running meanwhile are unaffected).
#[cfg(test)]
pub(crate) static FORCE_PORTABLE: std::sync::atomic::AtomicBool =
    std::sync::atomic::AtomicBool::new(false);

/// Whether [`vector_fn!`] may pick a wider copy (always, outside tests).
#[inline(always)]
pub(crate) fn wide_allowed() -> bool {
    #[cfg(test)]
    if FORCE_PORTABLE.load(std::sync::atomic::Ordering::Relaxed) {
        return false;
    }
    true
}

#[cfg(test)]
mod tests {
    vector_fn! {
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
