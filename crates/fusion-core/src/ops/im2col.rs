//! im2col / col2im for square-kernel, square-stride, symmetric-padding 2-D
//! convolutions of one sample, the lowering the conv kernels use to reach a GEMM.
//!
//! For a conv from `[c, h, w]` to `[*, ho, wo]` with kernel `k`, stride `s` and
//! padding `p`, the column matrix is `[c * k * k, ho * wo]` (row-major), row
//! `(ci * k + ky) * k + kx`, column `oy * wo + ox`, holding
//! `x[ci, oy * s - p + ky, ox * s - p + kx]` or 0 in the padding.
//! [`Geometry::col2im`] is its adjoint: it adds every column entry back onto the
//! input position it came from.

use super::cpu::with_scratch;

/// `(phase q, shift d, first output, end output)` of one kernel offset, see
/// [`Geometry::tap`].
type Tap = (usize, isize, usize, usize);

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

    /// Side of a stride phase plane: `ceil(len / s)`.
    fn phase_len(&self, len: usize) -> usize {
        len.div_ceil(self.s)
    }

    /// Elements of the phase-split copy of one sample: `c * s * s` planes of
    /// `ceil(h / s) x ceil(w / s)`.
    pub fn phase_buffer_len(&self) -> usize {
        self.c * self.s * self.s * self.phase_len(self.h) * self.phase_len(self.w)
    }

    /// For kernel offset `kk` along a side of `len` inputs and `out` outputs:
    /// the stride phase `q` of the inputs it reads, the shift `d` (input
    /// `o * s + kk - p = s * (o + d) + q`), and the range of outputs `o` whose
    /// input lies inside, i.e. `0 <= o + d < ceil((len - q) / s)`.
    fn tap(&self, kk: usize, len: usize, out: usize) -> Tap {
        let t = kk as isize - self.p as isize;
        let s = self.s as isize;
        let (q, d) = (t.rem_euclid(s), t.div_euclid(s));
        let n_q = (len as isize - q + s - 1).div_euclid(s).max(0); // inputs in phase q
        let lo = (-d).clamp(0, out as isize);
        let hi = (n_q - d).clamp(lo, out as isize);
        (q as usize, d, lo as usize, hi as usize)
    }

    /// Splits one sample into its stride phases: plane `(ci, qy, qx)` holds
    /// `x[ci, s * i + qy, s * j + qx]` at `(i, j)`.
    fn split_phases(&self, x: &[f32], ph: &mut [f32]) {
        let (s, w) = (self.s, self.w);
        let (hq, wq) = (self.phase_len(self.h), self.phase_len(w));
        for ci in 0..self.c {
            for iy in 0..self.h {
                let src = &x[(ci * self.h + iy) * w..][..w];
                let (qy, i) = (iy % s, iy / s);
                let plane = |qx: usize| ((ci * s + qy) * s + qx) * hq * wq + i * wq;
                if s == 2 && w % 2 == 0 {
                    // De-interleave even and odd columns (a loop that vectorises).
                    let (p0, p1) = (plane(0), plane(1));
                    let (lo, hi) = ph.split_at_mut(p1);
                    let (e, o) = (&mut lo[p0..p0 + wq], &mut hi[..wq]);
                    for ((pair, e), o) in src.chunks_exact(2).zip(e).zip(o) {
                        *e = pair[0];
                        *o = pair[1];
                    }
                    continue;
                }
                for qx in 0..s {
                    let dst = &mut ph[plane(qx)..][..wq];
                    for (d, v) in dst.iter_mut().zip(src.iter().skip(qx).step_by(s)) {
                        *d = *v;
                    }
                }
            }
        }
    }

    /// Adds the stride phases back onto one sample (the adjoint of
    /// [`Self::split_phases`]).
    fn merge_phases(&self, ph: &[f32], x: &mut [f32]) {
        let (s, w) = (self.s, self.w);
        let (hq, wq) = (self.phase_len(self.h), self.phase_len(w));
        for ci in 0..self.c {
            for iy in 0..self.h {
                let dst = &mut x[(ci * self.h + iy) * w..][..w];
                let (qy, i) = (iy % s, iy / s);
                let plane = |qx: usize| ((ci * s + qy) * s + qx) * hq * wq + i * wq;
                if s == 2 && w % 2 == 0 {
                    let (e, o) = (&ph[plane(0)..][..wq], &ph[plane(1)..][..wq]);
                    for ((pair, e), o) in dst.chunks_exact_mut(2).zip(e).zip(o) {
                        pair[0] += *e;
                        pair[1] += *o;
                    }
                    continue;
                }
                for qx in 0..s {
                    let src = &ph[plane(qx)..][..wq];
                    for (d, v) in dst.iter_mut().skip(qx).step_by(s).zip(src) {
                        *d += *v;
                    }
                }
            }
        }
    }

    /// [`Self::tap`] of every kernel offset, along the rows and the columns.
    fn taps(&self) -> (Vec<Tap>, Vec<Tap>) {
        let along = |len, out| (0..self.k).map(|kk| self.tap(kk, len, out)).collect();
        (along(self.h, self.ho), along(self.w, self.wo))
    }

    /// Fills `col` (`rows() x cols()`) from one sample `x` (`c x h x w`).
    ///
    /// The sample is first split into its `s x s` stride phases, so that every
    /// row segment of `col` is one contiguous copy (no strided gather).
    pub fn im2col(&self, x: &[f32], col: &mut [f32]) {
        let x = &x[..self.input_len()];
        if self.s == 1 {
            self.im2col_phased(x, col);
        } else {
            with_scratch([self.phase_buffer_len()], |[ph]| {
                self.split_phases(x, ph);
                self.im2col_phased(ph, col);
            });
        }
    }

    fn im2col_phased(&self, ph: &[f32], col: &mut [f32]) {
        let (k, s, wo, n) = (self.k, self.s, self.wo, self.cols());
        let (hq, wq) = (self.phase_len(self.h), self.phase_len(self.w));
        let (ty, tx) = self.taps();
        let col = &mut col[..self.rows() * n];
        let mut rows = col.chunks_exact_mut(n);
        for ci in 0..self.c {
            for &(qy, dy, oy0, oy1) in &ty {
                for &(qx, dx, ox0, ox1) in &tx {
                    let Some(row) = rows.next() else { return };
                    let plane = &ph[((ci * s + qy) * s + qx) * hq * wq..][..hq * wq];
                    if oy0 == oy1 || ox0 == ox1 {
                        row.fill(0.0);
                        continue;
                    }
                    // Output (oy, ox) reads plane[(oy + dy) wq + ox + dx].
                    let off = dy * wq as isize + dx;
                    if wq == wo {
                        // Row-major alike: the whole window is one contiguous copy
                        // (columns outside ox0..ox1 get neighbours' values, then 0).
                        let (lo, hi) = (oy0 * wo + ox0, (oy1 - 1) * wo + ox1);
                        let src = (lo as isize + off) as usize;
                        row[..lo].fill(0.0);
                        row[lo..hi].copy_from_slice(&plane[src..src + (hi - lo)]);
                        row[hi..].fill(0.0);
                        if ox0 > 0 || ox1 < wo {
                            for seg in row[oy0 * wo..oy1 * wo].chunks_exact_mut(wo) {
                                seg[..ox0].fill(0.0);
                                seg[ox1..].fill(0.0);
                            }
                        }
                        continue;
                    }
                    row[..oy0 * wo].fill(0.0);
                    row[oy1 * wo..].fill(0.0);
                    for oy in oy0..oy1 {
                        let seg = &mut row[oy * wo..(oy + 1) * wo];
                        seg[..ox0].fill(0.0);
                        seg[ox1..].fill(0.0);
                        let start = ((oy * wq + ox0) as isize + off) as usize;
                        seg[ox0..ox1].copy_from_slice(&plane[start..start + (ox1 - ox0)]);
                    }
                }
            }
        }
        debug_assert_eq!(k * k * self.c, self.rows());
    }

    /// Adds every entry of `col` (`rows() x cols()`) onto its position in one
    /// sample `x` (`c x h x w`); padding entries are dropped (and set to 0 in
    /// `col`, which is why it is `&mut`). Accumulates into stride phases
    /// first, as [`Self::im2col`].
    pub fn col2im(&self, col: &mut [f32], x: &mut [f32]) {
        let x = &mut x[..self.input_len()];
        if self.s == 1 {
            self.col2im_phased(col, x);
        } else {
            with_scratch([self.phase_buffer_len()], |[ph]| {
                ph.fill(0.0);
                self.col2im_phased(col, ph);
                self.merge_phases(ph, x);
            });
        }
    }

    fn col2im_phased(&self, col: &mut [f32], ph: &mut [f32]) {
        let (s, wo, n) = (self.s, self.wo, self.cols());
        let (hq, wq) = (self.phase_len(self.h), self.phase_len(self.w));
        let (ty, tx) = self.taps();
        let col = &mut col[..self.rows() * n];
        let mut rows = col.chunks_exact_mut(n);
        for ci in 0..self.c {
            for &(qy, dy, oy0, oy1) in &ty {
                for &(qx, dx, ox0, ox1) in &tx {
                    let Some(row) = rows.next() else { return };
                    if oy0 == oy1 || ox0 == ox1 {
                        continue;
                    }
                    let plane = &mut ph[((ci * s + qy) * s + qx) * hq * wq..][..hq * wq];
                    let off = dy * wq as isize + dx;
                    if wq == wo {
                        // The adjoint of im2col's contiguous copy: drop the
                        // entries outside ox0..ox1, then one contiguous add.
                        if ox0 > 0 || ox1 < wo {
                            for seg in row[oy0 * wo..oy1 * wo].chunks_exact_mut(wo) {
                                seg[..ox0].fill(0.0);
                                seg[ox1..].fill(0.0);
                            }
                        }
                        let (lo, hi) = (oy0 * wo + ox0, (oy1 - 1) * wo + ox1);
                        let dst = (lo as isize + off) as usize;
                        for (d, v) in plane[dst..dst + (hi - lo)].iter_mut().zip(&row[lo..hi]) {
                            *d += *v;
                        }
                        continue;
                    }
                    for oy in oy0..oy1 {
                        let seg = &row[oy * wo + ox0..oy * wo + ox1];
                        let start = ((oy * wq + ox0) as isize + off) as usize;
                        for (d, v) in plane[start..start + seg.len()].iter_mut().zip(seg) {
                            *d += *v;
                        }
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
            (3, 10, 4, 2, 1),
            (2, 4, 4, 2, 1),
            (1, 2, 4, 2, 1),
            (2, 9, 4, 2, 1),
        ] {
            for w in [h, h + 1] {
                let g = Geometry::conv(c, h, w, k, s, p).unwrap();
                let x: Vec<f32> = (0..g.input_len()).map(|_| rng.normal() as f32).collect();
                let mut col = vec![f32::NAN; g.rows() * g.cols()];
                g.im2col(&x, &mut col);
                assert_eq!(col, reference(&g, &x), "{g:?}");
                // <im2col(x), y> == <x, col2im(y)>
                let y: Vec<f32> = (0..col.len()).map(|_| rng.normal() as f32).collect();
                let mut xt = vec![0.0; x.len()];
                g.col2im(&mut y.clone(), &mut xt);
                let lhs: f64 = col.iter().zip(&y).map(|(a, b)| (a * b) as f64).sum();
                let rhs: f64 = x.iter().zip(&xt).map(|(a, b)| (a * b) as f64).sum();
                assert!((lhs - rhs).abs() < 1e-3 * (1.0 + lhs.abs()), "{g:?}");
            }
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
