//! The fused in-place AdamW update of f32 CPU tensors: the moments and the
//! variable updated element by element in one pass, with the same f32
//! operations in the same order as candle's tensor ops, so both give the same
//! bits. The optimiser itself (state, steps, saving) is
//! `crate::train::adamw`.

use candle_core::Tensor;

/// Whether the fused update applies: f32 tensors on the CPU (the gradient
/// may have any layout; it is made contiguous).
pub(crate) fn in_place(ts: &[&Tensor]) -> bool {
    ts.iter()
        .all(|t| t.device().is_cpu() && t.dtype() == candle_core::DType::F32)
}

/// The constants of one step, as the f32 values candle's ops use (a tensor
/// times an `f64` is candle's `affine(mul, 0)` in the tensor's dtype).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Update {
    pub(crate) b1: f32,
    pub(crate) b1c: f32,
    pub(crate) b2: f32,
    pub(crate) b2c: f32,
    pub(crate) scale_m: f32,
    pub(crate) scale_v: f32,
    pub(crate) decay: f32,
    pub(crate) eps: f32,
    pub(crate) lr: f32,
}

/// `next_m` (`square = false`) or `next_v` of one element, as candle computes
/// it, except that a subnormal result is stored as 0.
///
/// Why: a weight whose gradient stays 0 (a dead filter) has its first moment
/// decay by `b1` each step, into the subnormal range after ~800 steps, where it
/// stays for hundreds more; every multiply on it costs a microcode assist. In
/// a quick seg-train run a quarter million such moments made each epoch slower
/// than the last (296, 277, 230 samples/s). The change is below 1.2e-38 per
/// element, far under `eps`.
#[inline(always)]
fn moment(old: f32, g: f32, beta: f32, beta_c: f32, square: bool) -> f32 {
    let g = if square { g * g } else { g };
    super::cpu::flush((old * beta + 0.0) + (g * beta_c + 0.0))
}

/// Contiguous element range of a layout of `n` elements.
fn dense(l: &candle_core::Layout, n: usize) -> candle_core::Result<std::ops::Range<usize>> {
    match l.contiguous_offsets() {
        Some((a, b)) if b - a == n => Ok(a..b),
        _ => candle_core::bail!("adamw: fused update needs contiguous tensors of one size"),
    }
}

/// Elements per piece of work of the in-place pass. The seg net's 1.4M
/// parameters made the serial passes ~4 ms of a 30 ms batch-8 step at 2
/// threads; variables below two pieces stay on the calling thread.
pub(crate) const CHUNK: usize = 1 << 15;

/// One AdamW step of a variable in place: `theta`, `m` and `v` updated
/// together from the (contiguous) gradient `g` in one pass over the four
/// buffers. Element by element the same f32 operations in the same order as
/// the tensor path in [`crate::train::adamw::AdamW::step`] (`+ 0.0` and
/// `* 1.0` are candle's affine terms), so both give the same bits, except for
/// moments that [`moment`] flushes to 0.
///
/// Why one pass: three (the variable from the old moments, then each moment)
/// read the gradient three times and the moments twice, 11 streams over the
/// seg net's 1.4M parameters where this reads 4 and writes 3.
pub(crate) fn step_in_place(
    u: Update,
    theta: &Tensor,
    m: &Tensor,
    v: &Tensor,
    g: &Tensor,
) -> candle_core::Result<()> {
    let g = g.contiguous()?;
    super::cpu::with_f32_slices(&[&g], "adamw", |gs| {
        let g = gs[0];
        with_f32_mut(theta, "variable", |t| {
            with_f32_mut(m, "first moment", |m| {
                with_f32_mut(v, "second moment", |v| {
                    if [t.len(), m.len(), v.len()] != [g.len(); 3] {
                        candle_core::bail!("adamw: fused update needs tensors of one size")
                    }
                    par_step(u, t, m, v, g);
                    Ok(())
                })?
            })?
        })?
    })?
}

/// [`step_chunk`] over matching chunks of the four buffers (all as long),
/// in parallel when they are long enough. Element-wise work gives the same
/// bits however it is split.
fn par_step(u: Update, t: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32]) {
    use rayon::prelude::*;
    if t.len() < 2 * CHUNK {
        return step_chunk(u, t, m, v, g);
    }
    t.par_chunks_mut(CHUNK)
        .zip(m.par_chunks_mut(CHUNK))
        .zip(v.par_chunks_mut(CHUNK))
        .zip(g.par_chunks(CHUNK))
        .for_each(|(((t, m), v), g)| step_chunk(u, t, m, v, g));
}

super::simd::vector_fn! {
    /// The update of a chunk (see [`step_in_place`]): the new moments, and
    /// the variable from them.
    fn step_chunk(u: Update, t: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32]) {
        for (((t, mv), vv), &gv) in t.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
            let next_m = moment(*mv, gv, u.b1, u.b1c, false);
            let next_v = moment(*vv, gv, u.b2, u.b2c, true);
            let m_hat = next_m * u.scale_m + 0.0;
            let v_hat = next_v * u.scale_v + 0.0;
            let adjusted = m_hat / (v_hat.sqrt() * 1.0 + u.eps);
            *t = (*t * u.decay + 0.0) - (adjusted * u.lr + 0.0);
            (*mv, *vv) = (next_m, next_v);
        }
    }
}

/// Runs `f` on the elements of a contiguous f32 CPU tensor, mutably, under
/// the write lock of its storage (candle's in-place op); `what` names the
/// tensor in errors. Nested calls lock the tensors one after another, so
/// they must be distinct storages.
fn with_f32_mut<R>(
    t: &Tensor,
    what: &'static str,
    f: impl FnOnce(&mut [f32]) -> R,
) -> candle_core::Result<R> {
    let op = MutOp {
        what,
        f: std::cell::Cell::new(Some(f)),
        out: std::cell::Cell::new(None),
    };
    t.inplace_op1(&op)?;
    op.out
        .into_inner()
        .ok_or_else(|| candle_core::Error::Msg(format!("adamw: {what} was not updated")))
}

/// The in-place op of [`with_f32_mut`]: `f` once, its result kept.
struct MutOp<F, R> {
    what: &'static str,
    f: std::cell::Cell<Option<F>>,
    out: std::cell::Cell<Option<R>>,
}

impl<F: FnOnce(&mut [f32]) -> R, R> candle_core::InplaceOp1 for MutOp<F, R> {
    fn name(&self) -> &'static str {
        "fusion-adamw-step"
    }

    fn cpu_fwd(
        &self,
        s: &mut candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> candle_core::Result<()> {
        let candle_core::CpuStorage::F32(data) = s else {
            candle_core::bail!("adamw: fused update needs an f32 {}", self.what)
        };
        let r = dense(l, l.shape().elem_count())?;
        let Some(f) = self.f.take() else {
            candle_core::bail!("adamw: {} updated twice", self.what)
        };
        self.out.set(Some(f(&mut data[r])));
        Ok(())
    }
}
