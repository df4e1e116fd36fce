//! A bounds-checked f32 matrix product on top of the `gemm` crate (candle's own
//! matmul backend), used by the convolution kernels.
//!
//! `gemm` is built with its `x86-v4` feature (workspace `Cargo.toml`), so it
//! picks its AVX-512 micro-kernels at run time when the CPU has them
//! (`is_x86_feature_detected!("avx512f")` inside `gemm`), else FMA/AVX2, else
//! scalar. The kernels call it single-threaded: the convolutions split the
//! batch over rayon's threads instead (`super::cpu::par_ranges_mut`), which
//! suits their many small products. Giving a batch-1 sample's products the
//! spare thread (`gemm`'s own split, removed in session 3) made 2-thread
//! inference slower, not faster (wake-ups cost more than the split saved).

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
    // SAFETY: `gemm` reads lhs[i * rs + p * cs] for i < m, p < k, rhs likewise
    // for p < k, j < n, and writes dst[i * n + j] for i < m, j < n. The `Mat`
    // constructors checked that their buffers hold every such element (their
    // largest index is (m - 1) * rs + (n - 1) * cs < m * n <= len), and `dst`
    // was checked above. `dst` is a `&mut` borrow, so it aliases neither input.
    // All strides fit in isize because the buffers' lengths do.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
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
