//! im2col / col2im for square-kernel, square-stride, symmetric-padding 2-D
//! convolutions of one sample, the lowering the conv kernels use to reach a GEMM.
//!
//! For a conv from `[c, h, w]` to `[*, ho, wo]` with kernel `k`, stride `s` and
//! padding `p`, the column matrix is `[c * k * k, ho * wo]` (row-major), row
//! `(ci * k + ky) * k + kx`, column `oy * wo + ox`, holding
//! `x[ci, oy * s - p + ky, ox * s - p + kx]` or 0 in the padding.
//! [`Geometry::col2im`] is its adjoint: it adds every column entry back onto the
//! input position it came from.

/// Shape of one sample's convolution (the "input" side is the side the kernel
/// slides over: the conv's input, or a transposed conv's output).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geometry {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub k: usize,
    pub s: usize,
    pub p: usize,
    pub ho: usize,
    pub wo: usize,
}

impl Geometry {
    /// `ho = (h + 2p - k) / s + 1` (floor), as PyTorch; `None` if the kernel
    /// does not fit or a size is zero.
    pub fn conv(c: usize, h: usize, w: usize, k: usize, s: usize, p: usize) -> Option<Self> {
        if c == 0 || k == 0 || s == 0 || h + 2 * p < k || w + 2 * p < k {
            return None;
        }
        Some(Self {
            c,
            h,
            w,
            k,
            s,
            p,
            ho: (h + 2 * p - k) / s + 1,
            wo: (w + 2 * p - k) / s + 1,
        })
    }

    /// Rows of the column matrix, `c * k * k`.
    pub fn rows(&self) -> usize {
        self.c * self.k * self.k
    }

    /// Columns of the column matrix, `ho * wo`.
    pub fn cols(&self) -> usize {
        self.ho * self.wo
    }

    /// Elements of one sample on the sliding side, `c * h * w`.
    pub fn input_len(&self) -> usize {
        self.c * self.h * self.w
    }

    /// Range of output indices `o` whose input index `o * s + kk - p` lies in
    /// `0..len`.
    fn valid(&self, kk: usize, len: usize, out: usize) -> (usize, usize) {
        // o * s + kk >= p  <=>  o >= ceil((p - kk) / s)
        let lo = if self.p > kk {
            (self.p - kk).div_ceil(self.s)
        } else {
            0
        };
        // o * s + kk - p <= len - 1  <=>  o <= (len - 1 + p - kk) / s
        let hi = if len + self.p > kk {
            ((len - 1 + self.p - kk) / self.s + 1).min(out)
        } else {
            0
        };
        (lo.min(hi), hi)
    }

    /// Fills `col` (`rows() x cols()`) from one sample `x` (`c x h x w`).
    pub fn im2col(&self, x: &[f32], col: &mut [f32]) {
        let (k, s, p, wo, n) = (self.k, self.s, self.p, self.wo, self.cols());
        let x = &x[..self.input_len()];
        let col = &mut col[..self.rows() * n];
        for (r, row) in col.chunks_exact_mut(n).enumerate() {
            let (ci, ky, kx) = (r / (k * k), (r / k) % k, r % k);
            let plane = &x[ci * self.h * self.w..(ci + 1) * self.h * self.w];
            let (ox0, ox1) = self.valid(kx, self.w, wo);
            let (oy0, oy1) = self.valid(ky, self.h, self.ho);
            for (oy, seg) in row.chunks_exact_mut(wo).enumerate() {
                if oy < oy0 || oy >= oy1 {
                    seg.fill(0.0);
                    continue;
                }
                let iy = oy * s + ky - p;
                let src = &plane[iy * self.w..(iy + 1) * self.w];
                seg[..ox0].fill(0.0);
                seg[ox1..].fill(0.0);
                if ox0 == ox1 {
                    continue;
                }
                let ix0 = ox0 * s + kx - p;
                if s == 1 {
                    seg[ox0..ox1].copy_from_slice(&src[ix0..ix0 + (ox1 - ox0)]);
                } else {
                    for (d, v) in seg[ox0..ox1].iter_mut().zip(src[ix0..].iter().step_by(s)) {
                        *d = *v;
                    }
                }
            }
        }
    }

    /// Adds every entry of `col` (`rows() x cols()`) onto its position in one
    /// sample `x` (`c x h x w`); padding entries are dropped.
    pub fn col2im(&self, col: &[f32], x: &mut [f32]) {
        let (k, s, p, wo, n) = (self.k, self.s, self.p, self.wo, self.cols());
        let x = &mut x[..self.input_len()];
        let col = &col[..self.rows() * n];
        let plane_len = self.h * self.w;
        for (r, row) in col.chunks_exact(n).enumerate() {
            let (ci, ky, kx) = (r / (k * k), (r / k) % k, r % k);
            let plane = &mut x[ci * plane_len..(ci + 1) * plane_len];
            let (ox0, ox1) = self.valid(kx, self.w, wo);
            if ox0 == ox1 {
                continue;
            }
            let (oy0, oy1) = self.valid(ky, self.h, self.ho);
            for oy in oy0..oy1 {
                let seg = &row[oy * wo..(oy + 1) * wo];
                let iy = oy * s + ky - p;
                let dst = &mut plane[iy * self.w..(iy + 1) * self.w];
                let ix0 = ox0 * s + kx - p;
                if s == 1 {
                    for (d, v) in dst[ix0..ix0 + (ox1 - ox0)].iter_mut().zip(&seg[ox0..ox1]) {
                        *d += *v;
                    }
                } else {
                    for (d, v) in dst[ix0..].iter_mut().step_by(s).zip(&seg[ox0..ox1]) {
                        *d += *v;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct definition, one element at a time.
    fn reference(g: &Geometry, x: &[f32]) -> Vec<f32> {
        let mut col = vec![0.0; g.rows() * g.cols()];
        for ci in 0..g.c {
            for ky in 0..g.k {
                for kx in 0..g.k {
                    let r = (ci * g.k + ky) * g.k + kx;
                    for oy in 0..g.ho {
                        for ox in 0..g.wo {
                            let iy = (oy * g.s + ky) as isize - g.p as isize;
                            let ix = (ox * g.s + kx) as isize - g.p as isize;
                            if iy >= 0 && ix >= 0 && (iy as usize) < g.h && (ix as usize) < g.w {
                                col[r * g.cols() + oy * g.wo + ox] =
                                    x[(ci * g.h + iy as usize) * g.w + ix as usize];
                            }
                        }
                    }
                }
            }
        }
        col
    }

    #[test]
    fn im2col_matches_the_definition_and_col2im_is_its_adjoint() {
        let mut rng = fusion_sim::Rng::new(2);
        // The models' shapes, and odd ones.
        for (c, h, k, s, p) in [
            (3, 16, 4, 2, 1),
            (2, 8, 4, 2, 1),
            (1, 31, 5, 2, 0),
            (5, 7, 5, 2, 0),
            (2, 9, 3, 1, 1),
            (1, 5, 5, 3, 2),
            (2, 6, 2, 2, 0),
        ] {
            let g = Geometry::conv(c, h, h + 1, k, s, p).unwrap();
            let x: Vec<f32> = (0..g.input_len()).map(|_| rng.normal() as f32).collect();
            let mut col = vec![f32::NAN; g.rows() * g.cols()];
            g.im2col(&x, &mut col);
            assert_eq!(col, reference(&g, &x), "{g:?}");
            // <im2col(x), y> == <x, col2im(y)>
            let y: Vec<f32> = (0..col.len()).map(|_| rng.normal() as f32).collect();
            let mut xt = vec![0.0; x.len()];
            g.col2im(&y, &mut xt);
            let lhs: f64 = col.iter().zip(&y).map(|(a, b)| (a * b) as f64).sum();
            let rhs: f64 = x.iter().zip(&xt).map(|(a, b)| (a * b) as f64).sum();
            assert!((lhs - rhs).abs() < 1e-3 * (1.0 + lhs.abs()), "{g:?}");
        }
    }

    #[test]
    fn geometry_follows_pytorch_sizes() {
        let g = Geometry::conv(1, 128, 128, 5, 2, 0).unwrap();
        assert_eq!((g.ho, g.wo), (62, 62));
        let g = Geometry::conv(3, 128, 128, 4, 2, 1).unwrap();
        assert_eq!((g.ho, g.wo), (64, 64));
        assert!(Geometry::conv(1, 3, 3, 5, 2, 0).is_none());
    }
}
