//! The machine's FP32 fused multiply-add peak, for the roofline of
//! `crate::bench::roofline`: a loop of independent vector FMAs whose operands
//! never leave the registers, at the CPU's widest width (AVX-512 where it has
//! it, else AVX2+FMA): the machine's peak. `gemm` runs its AVX2+FMA kernels
//! on every CPU (docs/performance.md, "Same bits on every CPU"), so on an
//! AVX-512 machine the GEMMs can reach at most half of it.

/// Independent accumulator vectors of the loop: enough to hide the FMA
/// latency (4 cycles) on two FMA ports (8 in flight), with room to spare,
/// and few enough (of 16 AVX2 / 32 AVX-512 registers) to stay in registers.
pub const ACCUMULATORS: usize = 12;

/// The widest FMA the CPU runs: f32 lanes per instruction (16 for AVX-512,
/// 8 for AVX2+FMA), or `None` without FMA.
pub fn fma_lanes() -> Option<usize> {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return Some(16);
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return Some(8);
        }
    }
    None
}

/// Runs `iters` rounds of [`ACCUMULATORS`] vector FMAs of [`fma_lanes`]
/// lanes (`2 * iters * ACCUMULATORS * lanes` flops) and returns their sum
/// (so the loop cannot be optimised away), or `None` without FMA. Each
/// accumulator steps `a <- a * 0.999999 + 1e-6` from its start near 1,
/// staying there (no overflow, no subnormals).
pub fn fma_loop(iters: u64) -> Option<f32> {
    #[cfg(target_arch = "x86_64")]
    match fma_lanes() {
        // SAFETY: each function needs only the features detected for its width.
        Some(16) => return Some(unsafe { fma_loop_avx512(iters) }),
        Some(8) => return Some(unsafe { fma_loop_avx2(iters) }),
        _ => {}
    }
    let _ = iters;
    None
}

/// `v`, hidden from the optimiser: with constant operands it would fold the
/// loop away (1 is the recurrence's fixed point) or merge equal accumulators.
fn opaque<const N: usize>(v: [f32; N]) -> [f32; N] {
    std::hint::black_box(v)
}

/// Distinct start values of the accumulators, all 1 to within 1e-5.
fn starts() -> [f32; ACCUMULATORS] {
    std::array::from_fn(|i| 1.0 + i as f32 * 1e-6)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn fma_loop_avx512(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let [m, c] = opaque([0.999_999, 1e-6]).map(|v| _mm512_set1_ps(v));
    let mut acc = opaque(starts()).map(|v| _mm512_set1_ps(v));
    for _ in 0..iters {
        for a in &mut acc {
            *a = _mm512_fmadd_ps(*a, m, c);
        }
    }
    let sum = acc
        .iter()
        .fold(_mm512_setzero_ps(), |s, &a| _mm512_add_ps(s, a));
    _mm512_reduce_add_ps(sum)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn fma_loop_avx2(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let [m, c] = opaque([0.999_999, 1e-6]).map(|v| _mm256_set1_ps(v));
    let mut acc = opaque(starts()).map(|v| _mm256_set1_ps(v));
    for _ in 0..iters {
        for a in &mut acc {
            *a = _mm256_fmadd_ps(*a, m, c);
        }
    }
    let sum = acc
        .iter()
        .fold(_mm256_setzero_ps(), |s, &a| _mm256_add_ps(s, a));
    let mut lanes = [0f32; 8];
    // SAFETY: `lanes` holds 8 f32s, the 32 bytes an unaligned store writes.
    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), sum) };
    lanes.iter().sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fma_loop_computes_its_recurrence() {
        let Some(lanes) = fma_lanes() else { return };
        // Each of ACCUMULATORS x lanes values steps a <- a m + c from its start.
        let n = 1000;
        let want: f32 = starts()
            .iter()
            .map(|&s| (0..n).fold(s, |a, _| a.mul_add(0.999_999, 1e-6)) * lanes as f32)
            .sum();
        let got = fma_loop(n).expect("FMA detected");
        assert!((got - want).abs() <= 1e-5 * want, "{got} vs {want}");
        let start: f32 = starts().iter().sum::<f32>() * lanes as f32;
        assert!(fma_loop(0).is_some_and(|s| (s - start).abs() <= 1e-5 * start));
    }
}
