//! Glue shared by the CPU convolution kernels: contiguous f32 views of candle
//! storages, per-thread scratch buffers, and the batch cut into fixed groups
//! that rayon's threads take.

use std::cell::RefCell;
use std::mem::MaybeUninit;
use std::ops::Range;

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, Layout, Result, Storage, Tensor};

use super::simd::vector_fn;

/// The f32 elements of a contiguous CPU storage.
pub fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        s => bail!("{op}: {what} must be f32, got {:?}", s.dtype()),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => bail!("{op}: {what} must be contiguous"),
    }
}

/// A copy of a small CPU f32 tensor's elements in row-major order (weights).
pub fn tensor_f32(t: &Tensor, op: &str, what: &str) -> Result<Vec<f32>> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(s) => Ok(f32_slice(s, layout, op, what)?.to_vec()),
        _ => bail!("{op}: {what} must be on the CPU"),
    }
}

/// Runs `f` on the f32 elements of contiguous CPU tensors, borrowed from
/// their storages (read-locked meanwhile, so `f` must not write to them).
pub fn with_f32_slices<R>(ts: &[&Tensor], op: &str, f: impl FnOnce(&[&[f32]]) -> R) -> Result<R> {
    let guards: Vec<_> = ts.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(ts.len());
    for (i, (storage, layout)) in guards.iter().enumerate() {
        match &**storage {
            Storage::Cpu(s) => slices.push(f32_slice(s, layout, op, &format!("tensor {i}"))?),
            _ => bail!("{op}: tensor {i} must be on the CPU"),
        }
    }
    Ok(f(&slices))
}

/// The per-sample kernels of a conv-like layer (conv, transposed conv): what
/// the ops run for each sample of a batch, and what a whole-network step
/// ([`super::seg_step`]) chains. `backward` adds the sample's `dW^T` (of
/// [`Self::dwt_dims`]) to `dwt` and its bias gradient to `db`, and writes the
/// input gradient to `dx_b` if given.
pub trait SampleKernel {
    /// Elements of one input sample.
    fn in_len(&self) -> usize;
    /// Elements of one output sample.
    fn out_len(&self) -> usize;
    /// `(weight, bias)` element counts.
    fn param_lens(&self) -> (usize, usize);
    /// `dW^T`'s `(rows, cols)`, as `backward` accumulates it.
    fn dwt_dims(&self) -> (usize, usize);
    /// Whether the layer ends in a ReLU.
    fn relu(&self) -> bool;
    fn forward(&self, x_b: &[f32], w: &[f32], bias: &[f32], y_b: &mut [f32]);
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        x_b: &[f32],
        y_b: &[f32],
        gy_b: &[f32],
        w: &[f32],
        dwt: &mut [f32],
        db: &mut [f32],
        dx_b: Option<&mut [f32]>,
    );
}

thread_local! {
    /// A stack of growable buffers per thread, reused across calls (rayon's
    /// workers live as long as the process, so after the first step nothing
    /// is allocated). Nested calls take the next buffer down the stack.
    static SCRATCH: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on one of this thread's scratch buffers cut into pieces of the
/// given lengths. Their contents on entry are unspecified (old values).
/// Re-entrant: a nested call gets another buffer.
pub fn with_scratch<R, const N: usize>(
    lens: [usize; N],
    f: impl FnOnce([&mut [f32]; N]) -> R,
) -> R {
    let total: usize = lens.iter().sum();
    let mut buf = SCRATCH.with(|s| s.borrow_mut().pop()).unwrap_or_default();
    if buf.len() < total {
        buf.resize(total, 0.0);
    }
    let r = {
        let mut rest: &mut [f32] = &mut buf[..total];
        let parts = lens.map(|n| {
            let (head, tail) = std::mem::take(&mut rest).split_at_mut(n);
            rest = tail;
            head
        });
        f(parts)
    };
    SCRATCH.with(|s| s.borrow_mut().push(buf));
    r
}

/// Samples (or planes) per group of work of the per-sample kernels: the unit
/// whose partial sums (a conv layer's `dW`, a loss) are kept and then added
/// in group order, so a result is the same bits for any thread count.
///
/// A design choice: 4 keeps the ci seg batch of 8 on 2 groups (2 threads
/// busy) and cuts a batch of 32 into 8, so that work stealing can move an
/// eighth of a step off a slowed vCPU; each group costs one zeroed partial
/// of the layer's weight gradient and one add of it (the seg net's convs:
/// 0.35M values, about 1.4 MB, per group).
pub const SAMPLES_PER_GROUP: usize = 4;

/// `0..n` cut into consecutive groups of `size` items (the last one may be
/// shorter): the same groups whatever the thread count.
pub fn groups(n: usize, size: usize) -> Vec<Range<usize>> {
    let size = size.max(1);
    (0..n).step_by(size).map(|a| a..(a + size).min(n)).collect()
}

/// `0..n` samples in groups of [`SAMPLES_PER_GROUP`].
pub fn batch_ranges(n: usize) -> Vec<Range<usize>> {
    groups(n, SAMPLES_PER_GROUP)
}

/// Outputs smaller than this (elements) are filled on the calling thread.
pub const SERIAL_BELOW: usize = 1 << 15;

/// Runs `f` on each group of [`batch_ranges`]`(n)` in parallel; the results
/// come back in group order (so reductions over them do not depend on the
/// thread count).
pub fn par_ranges<T: Send>(n: usize, f: impl Fn(Range<usize>) -> T + Sync) -> Vec<T> {
    par_ranges_mut::<T, u8>(n, &mut [], 0, |r, _| f(r))
}

/// `out` cut into one part per range, `per` elements per item of the range.
pub fn split_by_ranges<'a, E>(
    out: &'a mut [E],
    ranges: &[Range<usize>],
    per: usize,
) -> Vec<&'a mut [E]> {
    let mut parts = Vec::with_capacity(ranges.len());
    let mut rest = out;
    for r in ranges {
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(r.len() * per);
        parts.push(head);
        rest = tail;
    }
    parts
}

/// `acc += v`, element by element.
pub fn add_into(acc: &mut [f32], v: &[f32]) {
    for (a, &x) in acc.iter_mut().zip(v) {
        *a += x;
    }
}

/// Elements per job of [`par_add_in_order`] (64 KB); shorter sums stay on
/// the calling thread.
const ADD_CHUNK: usize = 1 << 14;

/// `sum += parts[0]`, then `+= parts[1]`, ...: every element gets the same
/// additions in the same order as [`add_into`] called part after part, so
/// the same bits however the pool splits the elements. Each part is at
/// least as long as `sum`.
pub fn par_add_in_order(sum: &mut [f32], parts: &[&[f32]]) {
    use rayon::prelude::*;
    let add = |at: usize, s: &mut [f32]| {
        for p in parts {
            add_into(s, &p[at..at + s.len()]);
        }
    };
    if sum.len() < 2 * ADD_CHUNK || parts.is_empty() {
        return add(0, sum);
    }
    sum.par_chunks_mut(ADD_CHUNK)
        .enumerate()
        .for_each(|(i, s)| add(i * ADD_CHUNK, s));
}

/// `src^T` (`[c, r]`) of a row-major `src [r, c]`, each value as `0.0 + v`
/// (what [`transpose_add`] onto zeros gives: `-0.0` becomes `0.0`), the
/// result's rows in groups over the pool ([`par_zeroed`]).
pub fn par_transpose(src: &[f32], r: usize, c: usize) -> Vec<f32> {
    assert!(src.len() >= r * c, "transpose: {} < {r}x{c}", src.len());
    let (dst, _) = par_zeroed(c, r, 0, |cols, part: &mut [f32]| {
        for (i, row) in src.chunks_exact(c).take(r).enumerate() {
            for (j, &v) in row[cols.clone()].iter().enumerate() {
                part[j * r + i] += v;
            }
        }
    });
    dst
}

/// As [`par_ranges`], with each group's own part of `out` (`per` elements per
/// item, `out.len() >= n * per`; `per = 0` gives empty parts). A single
/// group, or fewer than [`SERIAL_BELOW`] output elements in all (with `per >
/// 0`), runs on the calling thread, group by group.
///
/// The groups are scheduled dynamically: each is a job of its own that any
/// idle thread can steal (`with_max_len(1)`), so a thread slowed by another
/// process takes fewer groups instead of stalling the step.
pub fn par_ranges_mut<T: Send, E: Send>(
    n: usize,
    out: &mut [E],
    per: usize,
    f: impl Fn(Range<usize>, &mut [E]) -> T + Sync,
) -> Vec<T> {
    let ranges = batch_ranges(n);
    let parts = split_by_ranges(out, &ranges, per);
    // Small outputs (a batch-1 pool: 5 x 31 x 31) cost less on this thread
    // than waking another: with 2 threads, batch-1 inference took 1.46 ms
    // against 0.80 ms with 1, mostly in wake-ups.
    if ranges.len() <= 1 || (per > 0 && n * per < SERIAL_BELOW) {
        return ranges
            .into_iter()
            .zip(parts)
            .map(|(r, p)| f(r, p))
            .collect();
    }
    par_groups(ranges, parts, f)
}

/// `f` on each `(range, part)` pair, one stealable job per pair of rayon's
/// global pool (`RAYON_NUM_THREADS`); the results in the pairs' order. The
/// thread count decides only which thread runs which group, never what a
/// group computes. Tried and measured worse: candle's own barrier pool,
/// whose threads spin instead of sleeping while they wait (on a loaded
/// 2-core machine the depth step at 2 threads ran at half the speed;
/// docs/performance.md).
pub fn par_groups<T: Send, P: Send>(
    ranges: Vec<Range<usize>>,
    parts: Vec<P>,
    f: impl Fn(Range<usize>, P) -> T + Sync,
) -> Vec<T> {
    use rayon::prelude::*;
    ranges
        .into_par_iter()
        .zip(parts.into_par_iter())
        .with_max_len(1)
        .map(|(r, p)| f(r, p))
        .collect()
}

/// A new vector of `n * per` zeros (`E::default()`) on which `f` runs as in
/// [`par_ranges_mut`], each group zeroing its own part first: a `vec![0.0;
/// ..]` would have the calling thread `memset` the whole output while the
/// other threads wait (5% of the seg step's samples at 2 threads). Capacity
/// for `extra` more elements is reserved, for a caller that appends a tail.
pub fn par_zeroed<T: Send, E: Copy + Default + Send>(
    n: usize,
    per: usize,
    extra: usize,
    f: impl Fn(Range<usize>, &mut [E]) -> T + Sync,
) -> (Vec<E>, Vec<T>) {
    let len = n * per;
    let mut v = Vec::<E>::with_capacity(len + extra);
    let results = par_ranges_mut(n, &mut v.spare_capacity_mut()[..len], per, |range, part| {
        part.fill(MaybeUninit::new(E::default()));
        // SAFETY: every element of `part` was initialised on the line above,
        // and `MaybeUninit<E>` has the size and alignment of `E`.
        let part = unsafe { &mut *(part as *mut [MaybeUninit<E>] as *mut [E]) };
        (part.len(), f(range, part))
    });
    let written: usize = results.iter().map(|(l, _)| l).sum();
    assert_eq!(written, len, "par_zeroed: the parts must cover the vector");
    // SAFETY: the parts are disjoint pieces of `v`'s first `len` elements
    // (split_at_mut) with `len` elements in all, so each was initialised.
    unsafe { v.set_len(len) };
    (v, results.into_iter().map(|(_, r)| r).collect())
}

/// Lanes of the partial sums below: enough independent accumulators for the
/// compiler to vectorise a sum (a single `f32` accumulator forces the
/// sequential order, i.e. scalar code).
const LANES: usize = 16;

/// `sum(v)` over `LANES` interleaved partial sums, added in a fixed order.
#[inline]
pub fn lane_sum(v: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = v.chunks_exact(LANES);
    let tail: f32 = chunks.remainder().iter().sum();
    for c in chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a += x;
        }
    }
    acc.iter().sum::<f32>() + tail
}

vector_fn! {
    /// `g = grad * (y > 0)` when `relu`, else a copy of `grad`; also adds each
    /// channel's sum of `g` to `db` (`g` and `grad` are `[c, n]`).
    pub fn relu_grad_and_bias(
        grad: &[f32],
        y: &[f32],
        relu: bool,
        n: usize,
        g: &mut [f32],
        db: &mut [f32],
    ) {
        for (c, dbc) in db.iter_mut().enumerate() {
            let r = c * n..(c + 1) * n;
            let (gs, ys, out) = (&grad[r.clone()], &y[r.clone()], &mut g[r]);
            if relu {
                for ((o, &gv), &yv) in out.iter_mut().zip(gs).zip(ys) {
                    *o = relu_grad(gv, yv);
                }
            } else {
                for (o, &gv) in out.iter_mut().zip(gs) {
                    *o = flush(gv);
                }
            }
            *dbc += lane_sum(out);
        }
    }
}

/// The gradients of a conv-like op's `(x, weight, bias)` from its backward
/// kernel's one flat output `[dx (if need_dx), dW, db (if need_dw)]`.
pub fn split_gradients(
    flat: &Tensor,
    x: &Tensor,
    w: &Tensor,
    bias: &Tensor,
    need_dx: bool,
    need_dw: bool,
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let at = if need_dx { x.elem_count() } else { 0 };
    let dx = if need_dx {
        Some(flat.narrow(0, 0, at)?.reshape(x.shape())?)
    } else {
        None
    };
    if !need_dw {
        return Ok((dx, None, None));
    }
    let dw = flat.narrow(0, at, w.elem_count())?.reshape(w.shape())?;
    let db = flat.narrow(0, at + w.elem_count(), bias.elem_count())?;
    Ok((dx, Some(dw), Some(db)))
}

/// `dst [c, r] += src^T` for a row-major `src [r, c]`.
pub fn transpose_add(src: &[f32], r: usize, c: usize, dst: &mut [f32]) {
    for (i, row) in src.chunks_exact(c).take(r).enumerate() {
        for (j, &v) in row.iter().enumerate() {
            dst[j * r + i] += v;
        }
    }
}

/// Fills each channel of `y` (`[c, n]`) with its bias.
pub fn fill_bias(y: &mut [f32], bias: &[f32], n: usize) {
    for (yc, &b) in y.chunks_exact_mut(n).zip(bias) {
        yc.fill(b);
    }
}

/// `v`, or 0 when `v` is subnormal (`|v| < f32::MIN_POSITIVE`).
///
/// Why: as training converges, some activations and gradients become
/// subnormal, and every multiply on one costs a microcode assist of ~100
/// cycles on x86 (Rust keeps the FTZ/DAZ modes off, and changing them is
/// undefined behaviour). Flushing them where they are made, in the passes
/// that already touch every element, keeps the GEMMs fed with normal
/// numbers; the change is below 1.2e-38 per element.
#[inline(always)]
pub fn flush(v: f32) -> f32 {
    if is_subnormal_or_zero(v) {
        0.0
    } else {
        v
    }
}

/// The gradient `g` through a ReLU whose output was `y`, subnormals flushed
/// ([`flush`]). One select, no branch: `if y > 0.0 { flush(g) }` compiled to
/// a scalar branchy loop (35% slower depth step).
#[inline(always)]
pub fn relu_grad(g: f32, y: f32) -> f32 {
    let keep = (y > 0.0) & !is_subnormal_or_zero(g);
    if keep {
        g
    } else {
        0.0
    }
}

/// `|v| < f32::MIN_POSITIVE` (false for NaN, so NaNs pass through).
#[inline(always)]
pub fn is_subnormal_or_zero(v: f32) -> bool {
    v.abs() < f32::MIN_POSITIVE
}

vector_fn! {
    /// `max(y, 0)` in place, with subnormal results flushed to 0 ([`flush`]).
    pub fn relu_in_place(y: &mut [f32]) {
        for v in y {
            *v = if *v >= f32::MIN_POSITIVE { *v } else { 0.0 };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subnormals_are_flushed_in_the_relu_passes_and_normals_kept() {
        let tiny = f32::MIN_POSITIVE / 4.0; // subnormal
        assert!(tiny > 0.0 && !tiny.is_normal());
        assert_eq!(flush(tiny), 0.0);
        assert_eq!(flush(-tiny), 0.0);
        assert_eq!(flush(f32::MIN_POSITIVE), f32::MIN_POSITIVE);
        assert_eq!(flush(-2.5), -2.5);
        let mut y = [tiny, -1.0, 3.0, f32::MIN_POSITIVE, -tiny, 0.0];
        relu_in_place(&mut y);
        assert_eq!(y, [0.0, 0.0, 3.0, f32::MIN_POSITIVE, 0.0, 0.0]);
        // One channel of 4: the masked gradient, with and without ReLU.
        let grad = [tiny, 2.0, -tiny, -3.0];
        let ys = [1.0, 1.0, 1.0, -1.0];
        let (mut g, mut db) = ([9.0; 4], [0.5]);
        relu_grad_and_bias(&grad, &ys, true, 4, &mut g, &mut db);
        assert_eq!(g, [0.0, 2.0, 0.0, 0.0]);
        assert_eq!(db, [2.5]);
        relu_grad_and_bias(&grad, &ys, false, 4, &mut g, &mut db);
        assert_eq!(g, [0.0, 2.0, 0.0, -3.0]);
        assert_eq!(db, [1.5]);
    }

    #[test]
    fn scratch_pieces_have_the_asked_lengths_and_nest() {
        with_scratch([3, 5], |[a, b]| {
            assert_eq!((a.len(), b.len()), (3, 5));
            a.fill(1.0);
            with_scratch([4], |[c]| {
                assert_eq!(c.len(), 4);
                c.fill(2.0);
            });
            assert!(a.iter().all(|&v| v == 1.0));
        });
    }

    #[test]
    fn lane_sum_adds_every_element() {
        for n in [0usize, 1, 15, 16, 17, 100] {
            let v: Vec<f32> = (0..n).map(|i| i as f32).collect();
            assert_eq!(lane_sum(&v), (n * n.saturating_sub(1) / 2) as f32, "{n}");
        }
    }

    #[test]
    fn par_ranges_return_in_order_with_their_parts() {
        let mut out = vec![0u32; 2 * 7];
        let got = par_ranges_mut(7, &mut out, 2, |r, part| {
            for (v, i) in part.chunks_exact_mut(2).zip(r.clone()) {
                v.fill(i as u32);
            }
            r
        });
        let flat: Vec<usize> = got.into_iter().flatten().collect();
        assert_eq!(flat, (0..7).collect::<Vec<_>>());
        assert_eq!(out, [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6]);
        // Nested calls run inline.
        let sums = par_ranges(4, |r| {
            par_ranges(3, |q| q.len()).iter().sum::<usize>() * r.len()
        });
        assert_eq!(sums.iter().sum::<usize>(), 12);
    }

    #[test]
    fn transpose_add_adds_the_transpose() {
        let src = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]; // [2, 3]
        let mut dst = [1.0; 6]; // [3, 2]
        transpose_add(&src, 2, 3, &mut dst);
        assert_eq!(dst, [2.0, 5.0, 3.0, 6.0, 4.0, 7.0]);
    }

    #[test]
    fn parallel_sum_and_transpose_give_the_serial_bits_on_any_pool() {
        // Long enough for several jobs and a ragged tail; values whose sums
        // round differently in another order, and a -0.0.
        let (r, c) = (3 * ADD_CHUNK / 64 + 7, 67);
        let mut rng = fusion_sim::Rng::new(5);
        let mut val = || (rng.normal() * 10f64.powi((rng.normal() * 3.0) as i32)) as f32;
        let parts: Vec<Vec<f32>> = (0..5)
            .map(|_| (0..r * c).map(|_| val()).collect())
            .collect();
        let mut want = parts[0].clone();
        want[3] = -0.0;
        let first = want.clone();
        for p in &parts[1..] {
            add_into(&mut want, p);
        }
        let mut want_t = vec![0f32; r * c];
        transpose_add(&first, r, c, &mut want_t);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("a pool");
            pool.install(|| {
                let mut got = first.clone();
                let rest: Vec<&[f32]> = parts[1..].iter().map(|p| p.as_slice()).collect();
                par_add_in_order(&mut got, &rest);
                assert_eq!(bits(&got), bits(&want), "sum, {threads} threads");
                let t = par_transpose(&first, r, c);
                assert_eq!(bits(&t), bits(&want_t), "transpose, {threads} threads");
            });
        }
        assert_eq!(par_transpose(&first, r, c)[3 * r].to_bits(), 0f32.to_bits());
    }

    #[test]
    fn batch_ranges_cover_every_sample_once_in_fixed_groups() {
        for n in [0, 1, 2, 3, 7, 32] {
            let r = batch_ranges(n);
            assert!(r.iter().all(|g| g.len() == SAMPLES_PER_GROUP || g.end == n));
            let all: Vec<usize> = r.into_iter().flatten().collect();
            assert_eq!(all, (0..n).collect::<Vec<_>>());
        }
    }

    #[test]
    fn groups_and_their_sums_do_not_depend_on_the_thread_count() {
        let v: Vec<f32> = (0..1000).map(|i| (i as f32 * 0.37).sin() * 1e3).collect();
        let sum_on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("a pool");
            pool.install(|| {
                assert_eq!(batch_ranges(33), groups(33, SAMPLES_PER_GROUP));
                let parts = par_ranges(v.len(), |r| v[r].iter().sum::<f32>());
                parts.iter().sum::<f32>().to_bits()
            })
        };
        let one = sum_on(1);
        for threads in [2, 3, 16] {
            assert_eq!(sum_on(threads), one, "{threads} threads");
        }
    }

    #[test]
    fn par_zeroed_gives_zeroed_parts_in_order_and_reserves_the_tail() {
        for n in [0usize, 1, 2, 3, 17] {
            let (v, firsts) = par_zeroed(n, 3, 5, |range, part: &mut [f32]| {
                assert!(part.iter().all(|&x| x == 0.0));
                assert_eq!(part.len(), range.len() * 3);
                for (chunk, i) in part.chunks_exact_mut(3).zip(range.clone()) {
                    chunk[1] = i as f32;
                }
                range.start
            });
            let want: Vec<f32> = (0..n).flat_map(|i| [0.0, i as f32, 0.0]).collect();
            assert_eq!(v, want, "n = {n}");
            assert!(v.capacity() >= 3 * n + 5);
            assert!(firsts.windows(2).all(|w| w[0] < w[1]));
        }
        let (empty, _) = par_zeroed::<(), f64>(4, 0, 0, |_, part| assert!(part.is_empty()));
        assert!(empty.is_empty());
    }
}
