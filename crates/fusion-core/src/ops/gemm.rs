//! A bounds-checked f32 matrix product on top of the `gemm` crate (candle's own
//! matmul backend), used by the convolution kernels.
//!
//! The same product is meant to give the same bits on every x86-64 CPU with
//! AVX2 and FMA (docs/performance.md, "Same bits on every CPU"): `gemm` is
//! built without its `x86-v4` feature (workspace `Cargo.toml`), so it runs
//! its FMA/AVX2 micro-kernels on AVX-512 CPUs too (its AVX-512 ones are other
//! code, never shown to give the same bits), and [`matmul`] never hands it an
//! inner dimension it would cut by the CPU's cache size ([`MAX_DEPTH`]).
//!
//! The kernels call it single-threaded: the convolutions split the batch
//! over rayon's threads instead (`super::cpu::par_ranges_mut`), which suits
//! their many small products. Giving a batch-1 sample's products the spare
//! thread (`gemm`'s own split, removed in session 3) made 2-thread inference
//! slower, not faster (wake-ups cost more than the split saved).

/// A read-only matrix view over a contiguous buffer: element `(i, j)` is
/// `data[i * rs + j * cs]`. Built only through [`Mat::rows`] and [`Mat::cols`],
/// which check that every element lies inside `data`.
#[derive(Debug, Clone, Copy)]
pub struct Mat<'a> {
    data: &'a [f32],
    m: usize,
    n: usize,
    rs: usize,
    cs: usize,
}

impl<'a> Mat<'a> {
    /// Row-major `m x n` matrix stored in `data[..m * n]`.
    pub fn rows(data: &'a [f32], m: usize, n: usize) -> Self {
        assert!(data.len() >= m * n, "gemm: {m}x{n} view of {}", data.len());
        Self {
            data,
            m,
            n,
            rs: n,
            cs: 1,
        }
    }

    /// The transpose of a row-major `n x m` buffer, seen as an `m x n` matrix.
    pub fn cols(data: &'a [f32], m: usize, n: usize) -> Self {
        assert!(data.len() >= m * n, "gemm: {m}x{n} view of {}", data.len());
        Self {
            data,
            m,
            n,
            rs: 1,
            cs: m,
        }
    }

    /// Rows `r` of this matrix (a view of the same buffer).
    pub fn row_range(self, r: std::ops::Range<usize>) -> Self {
        assert!(
            r.start <= r.end && r.end <= self.m,
            "gemm: rows {r:?} of {}",
            self.m
        );
        let at = if r.is_empty() { 0 } else { r.start * self.rs };
        Self {
            data: &self.data[at..],
            m: r.len(),
            ..self
        }
    }
}

/// `dst (m x n, row-major) = [dst +] lhs (m x k) * rhs (k x n)`.
///
/// `accumulate` adds to `dst`'s values; otherwise they are overwritten (and may
/// be anything, NaN included).
pub fn matmul(dst: &mut [f32], lhs: Mat<'_>, rhs: Mat<'_>, accumulate: bool) {
    let (m, k, n) = (lhs.m, lhs.n, rhs.n);
    assert_eq!(rhs.m, k, "gemm: inner dimensions {k} and {}", rhs.m);
    assert!(dst.len() >= m * n, "gemm: dst {} < {m}x{n}", dst.len());
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    // Fixed pieces of the inner dimension, summed in order (see MAX_DEPTH).
    let pieces = k.div_ceil(MAX_DEPTH);
    let depth = k.div_ceil(pieces);
    for p0 in (0..k).step_by(depth) {
        let kp = depth.min(k - p0);
        // SAFETY: `gemm` reads lhs[p0 * cs + i * rs + p * cs] for i < m,
        // p < kp (so p0 + p < k), rhs[p0 * rs + p * rs + j * cs] likewise for
        // j < n, and writes dst[i * n + j] for i < m, j < n. The `Mat`
        // constructors checked that their buffers hold every element of the
        // whole m x k and k x n views (the largest index is (m - 1) * rs +
        // (k - 1) * cs < len), and `dst` was checked above. `dst` is a `&mut`
        // borrow, so it aliases neither input. All strides and offsets fit
        // in isize because the buffers' lengths do.
        unsafe {
            gemm::gemm(
                m,
                n,
                kp,
                dst.as_mut_ptr(),
                1,
                n as isize,
                accumulate || p0 > 0,
                lhs.data.as_ptr().add(p0 * lhs.cs),
                lhs.cs as isize,
                lhs.rs as isize,
                rhs.data.as_ptr().add(p0 * rhs.rs),
                rhs.cs as isize,
                rhs.rs as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            )
        }
    }
}

/// The longest inner dimension one `gemm` call gets. `gemm` cuts a longer one
/// into blocks whose length it derives from the CPU's L1 cache
/// (`gemm_common::cache::kernel_params`, read from /sys at run time), and each
/// block's partial sums are added to the result in turn, so the same product
/// had other bits on a machine with another L1 (measured: the ci profile's
/// seg weights and 18 report fields moved with a faked 48 KB 12-way L1 in
/// place of this machine's 32 KB 8-way). Its blocks are never shorter than
/// 512, so a call of at most 512 is one block on every machine: [`matmul`]
/// cuts the inner dimension itself, into `ceil(k / 512)` equal pieces (the
/// cut `gemm` makes when its L1 rule gives 512), and adds them in order.
pub const MAX_DEPTH: usize = 512;

/// Row groups of [`par_matmul`]: a product is cut into at most this many
/// pieces of at least [`MIN_ROWS_PER_GROUP`] rows, by its row count alone, so
/// that every element is computed by the same `gemm` call shape whatever the
/// thread count (`gemm` picks its blocking from the call's sizes). A design
/// choice: 4 pieces let work stealing balance 2 threads, and each piece
/// repacks the right-hand matrix (the seg step's 2 MB dense weights), so
/// more pieces cost more packing.
pub const ROW_GROUPS: usize = 4;
/// The fewest rows of one [`par_matmul`] piece (a batch of 8 still splits in 4).
pub const MIN_ROWS_PER_GROUP: usize = 2;

/// As [`matmul`], with the rows of `dst` cut into fixed groups
/// ([`ROW_GROUPS`]) that the pool's threads take: for products that pay for
/// waking them (the seg step's dense layers, about 17M multiply-adds each
/// at batch 32), unlike the convolutions' per-sample products, which the
/// callers split by sample instead.
pub fn par_matmul(dst: &mut [f32], lhs: Mat<'_>, rhs: Mat<'_>, accumulate: bool) {
    let (m, n) = (lhs.m, rhs.n);
    assert!(dst.len() >= m * n, "gemm: dst {} < {m}x{n}", dst.len());
    let size = m.div_ceil(ROW_GROUPS).max(MIN_ROWS_PER_GROUP);
    let ranges = super::cpu::groups(m, size);
    let parts = super::cpu::split_by_ranges(&mut dst[..m * n], &ranges, n);
    super::cpu::par_groups(ranges, parts, |r, part| {
        matmul(part, lhs.row_range(r), rhs, accumulate)
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|p| a[i * k + p] * b[p * n + j]).sum();
            }
        }
        c
    }

    fn transpose(a: &[f32], m: usize, n: usize) -> Vec<f32> {
        let mut t = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                t[j * m + i] = a[i * n + j];
            }
        }
        t
    }

    #[test]
    fn matches_a_naive_product_in_every_layout() {
        let mut rng = fusion_sim::Rng::new(1);
        for (m, k, n) in [
            (5, 25, 37),
            (1, 1, 1),
            (17, 3, 64),
            (64, 130, 9),
            (128, 300, 256),
            // Longer than one piece (MAX_DEPTH): cut into 3 pieces of 434.
            (7, 1301, 33),
        ] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.normal() as f32).collect();
            let b: Vec<f32> = (0..k * n).map(|_| rng.normal() as f32).collect();
            let want = naive(&a, &b, m, k, n);
            let (at, bt) = (transpose(&a, m, k), transpose(&b, k, n));
            for (lhs, rhs) in [
                (Mat::rows(&a, m, k), Mat::rows(&b, k, n)),
                (Mat::cols(&at, m, k), Mat::rows(&b, k, n)),
                (Mat::rows(&a, m, k), Mat::cols(&bt, k, n)),
                (Mat::cols(&at, m, k), Mat::cols(&bt, k, n)),
            ] {
                let mut got = vec![f32::NAN; m * n];
                matmul(&mut got, lhs, rhs, false);
                let mut acc = vec![1.0; m * n];
                matmul(&mut acc, lhs, rhs, true);
                for i in 0..m * n {
                    assert!((got[i] - want[i]).abs() < 1e-4, "{m}x{k}x{n} [{i}]");
                    assert!((acc[i] - want[i] - 1.0).abs() < 1e-4, "{m}x{k}x{n} [{i}]");
                }
            }
        }
    }

    #[test]
    fn split_rows_give_the_whole_product() {
        let mut rng = fusion_sim::Rng::new(2);
        let (m, k, n) = (37, 19, 11);
        let a: Vec<f32> = (0..m * k).map(|_| rng.normal() as f32).collect();
        let b: Vec<f32> = (0..k * n).map(|_| rng.normal() as f32).collect();
        let at = transpose(&a, m, k);
        let want = naive(&a, &b, m, k, n);
        for lhs in [Mat::rows(&a, m, k), Mat::cols(&at, m, k)] {
            let mut got = vec![f32::NAN; m * n];
            par_matmul(&mut got, lhs, Mat::rows(&b, k, n), false);
            for i in 0..m * n {
                assert!((got[i] - want[i]).abs() < 1e-4, "[{i}]");
            }
            let mut part = vec![0.0; 5 * n];
            matmul(&mut part, lhs.row_range(30..35), Mat::rows(&b, k, n), false);
            for i in 0..5 * n {
                assert!(
                    (part[i] - want[30 * n + i]).abs() < 1e-4,
                    "rows 30..35 [{i}]"
                );
            }
        }
    }

    #[test]
    #[should_panic]
    fn rejects_a_view_larger_than_its_buffer() {
        let a = [0.0f32; 5];
        let _ = Mat::rows(&a, 2, 3);
    }
}
