//! `exp` of a slice of f32 that vectorises: the seg decoder's entropy probe
//! ([`super::entropy`]) takes two per class and pixel, and as glibc's scalar
//! `expf` they were 11% of a bank build (docs/performance.md, "Feature banks
//! and stage overlap").
//!
//! The algorithm is Cephes' `expf`: `x = n ln 2 + r` with `n` the nearest
//! integer to `x / ln 2` (the 1.5 * 2^23 rounding trick, so no `round` call),
//! `ln 2` split in two so that `r` is exact to a few bits below f32, a
//! degree-6 polynomial for `e^r` on `[-ln 2 / 2, ln 2 / 2]`, and `2^n` built
//! from its exponent bits, in two factors so that results below f32's
//! smallest normal round once to the right subnormal. Within 2 ulp of
//! `f32::exp` over every input (tested below, large negatives and subnormal
//! results included); not glibc's bits, so the entropy probe's last bits
//! differ from candle's `exp`.
//!
//! Every operation is a plain f32 or i32 one with no branches, so the loop
//! vectorises; Rust never fuses or reorders float operations, so the
//! AVX-512, AVX2 and baseline copies ([`super::simd::vector_fn!`]) give the same
//! bits as the scalar [`exp`].

use super::simd::vector_fn;

/// Inputs are clamped to this range: below it `e^x` rounds to 0 in f32,
/// above it to infinity.
const LO: f32 = -104.0;
const HI: f32 = 89.0;
/// 1.5 * 2^23: adding it rounds a float of magnitude below 2^22 to the
/// nearest integer (ties to even) and leaves that integer in the low
/// mantissa bits.
const ROUND: f32 = 12_582_912.0;
const LOG2E: f32 = std::f32::consts::LOG2_E;
/// `ln 2 = LN2_HI + LN2_LO`; `LN2_HI` has 9 significant bits, so `n * LN2_HI`
/// is exact for every `n` the clamp allows.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// Cephes' minimax coefficients of `(e^r - 1 - r) / r^2` (the last one is
/// Cephes' 5.0000001e-1, which is 0.5 in f32).
const P: [f32; 6] = [
    1.987_569_1e-4,
    1.398_199_9e-3,
    8.333_452e-3,
    4.166_579_6e-2,
    1.666_666_5e-1,
    0.5,
];

/// `e^x` within 2 ulp of `f32::exp` (see the module docs); NaN stays NaN.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    // Comparisons, not `max`/`min`, so that NaN passes through.
    let x = if x < LO { LO } else { x };
    let x = if x > HI { HI } else { x };
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = P[0];
    for &c in &P[1..] {
        p = p * r + c;
    }
    let e = p * (r * r) + r + 1.0;
    // n in [-150, 129]: 2^n as 2^(n >> 1) * 2^(n - (n >> 1)), both normal.
    let n = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let n1 = n >> 1;
    let n2 = n - n1;
    let pow2 = |k: i32| f32::from_bits(((k + 127) << 23) as u32);
    e * pow2(n1) * pow2(n2)
}

vector_fn! {
    /// `x[i] = e^x[i]` for every element ([`exp`]'s bits).
    pub fn exp_in_place(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = exp(*v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distance in representable f32 values (same sign, both finite or equal).
    fn ulps(a: f32, b: f32) -> u32 {
        if a == b {
            return 0;
        }
        assert_eq!(a.is_sign_negative(), b.is_sign_negative(), "{a} {b}");
        a.to_bits().abs_diff(b.to_bits())
    }

    #[test]
    fn within_two_ulp_of_std_over_the_whole_range() {
        let mut worst = (0, 0f32);
        // Every 97th f32 in [-110, 90] by bits: normal and subnormal results,
        // 0 and the overflow to infinity.
        let mut check = |x: f32| {
            let (got, want) = (exp(x), x.exp());
            let u = ulps(got, want);
            if u > worst.0 {
                worst = (u, x);
            }
        };
        let mut bits = (-110f32).to_bits();
        while bits > 0x8000_0000 {
            check(f32::from_bits(bits));
            bits -= 97;
        }
        let mut bits = 0u32;
        while f32::from_bits(bits) < 90.0 {
            check(f32::from_bits(bits));
            bits += 97;
        }
        for x in [0.0, -0.0, -87.3, -87.4, -103.9, -104.0, -150.0, 88.7, 88.8] {
            check(x);
        }
        assert!(worst.0 <= 2, "{} ulp at {}", worst.0, worst.1);
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(-1e30), 0.0);
        assert_eq!(exp(f32::INFINITY), f32::INFINITY);
        assert!(exp(f32::NAN).is_nan());
    }

    #[test]
    fn the_slice_copies_give_the_scalar_bits() {
        let v: Vec<f32> = (0..1000).map(|i| (i as f32 - 800.0) * 0.137).collect();
        let want: Vec<u32> = v.iter().map(|&x| exp(x).to_bits()).collect();
        for portable in [false, true] {
            super::super::simd::FORCE_PORTABLE
                .store(portable, std::sync::atomic::Ordering::Relaxed);
            let mut got = v.clone();
            exp_in_place(&mut got);
            let got: Vec<u32> = got.iter().map(|f| f.to_bits()).collect();
            assert_eq!(got, want, "portable {portable}");
        }
        super::super::simd::FORCE_PORTABLE.store(false, std::sync::atomic::Ordering::Relaxed);
    }
}
