//! The segmentation net's whole training step (forward, per-pixel
//! cross-entropy, backward) as one CPU kernel over plain slices, with no
//! autograd graph.
//!
//! Why: through candle's graph the step runs layer by layer, and every layer
//! is a barrier (both threads wait for the slower one, then for the serial
//! graph work between ops), every node's gradient is a fresh zeroed tensor
//! that candle adds into, and each activation makes a round trip through
//! memory between ops. Here the batch is cut into fixed groups of samples
//! ([`super::cpu::SAMPLES_PER_GROUP`]) that the threads take one at a time
//! (work stealing), each group going through the whole encoder, and later
//! through the whole decoder, loss and decoder backward, one sample at a
//! time, so a sample's activations stay in cache and the threads meet only
//! around the two dense layers.
//!
//! Phases, for a batch of `B` samples:
//!
//! 1. per sample (in parallel): encoder convs, activations kept for step 5;
//! 2. the dense layers for the whole batch (`z = f W_e^T + b_e`,
//!    `h = relu(z W_d^T + b_d)`, two GEMMs);
//! 3. per sample (in parallel): decoder, cross-entropy and its gradient,
//!    decoder backward down to `dL/dh` (the decoder's activations never
//!    leave the thread's scratch);
//! 4. the dense layers' backward for the whole batch;
//! 5. per sample (in parallel): encoder backward (no input gradient for the
//!    first layer: it is fed with data);
//! 6. per-group weight-gradient partials added in group order, so that a
//!    run gives the same bits for any thread count (the dense layers' GEMMs
//!    are cut into fixed row groups too, [`super::gemm::par_matmul`]).
//!
//! The per-sample kernels are the ones the conv ops run
//! ([`ConvSample`], [`ConvTransposeSample`], [`ce_sample`]), so the step
//! computes what the graph of those ops computes, up to the order of float
//! additions (tests/ops.rs compares the two).

use super::conv2d::ConvSample;
use super::conv_transpose2d::ConvTransposeSample;
use super::cpu::{
    add_into, par_add_in_order, par_ranges, par_transpose, par_zeroed, relu_grad, relu_in_place,
    with_scratch, SampleKernel,
};
use super::cross_entropy::{ce_sample, weight_sum};
use super::gemm::{par_matmul, Mat};

/// One layer's shape and its parameters, borrowed.
#[derive(Debug, Clone, Copy)]
pub struct Layer<'a, S> {
    pub shape: S,
    pub weight: &'a [f32],
    pub bias: &'a [f32],
}

/// A dense layer `y = x W^T + b`, `W [out, in]` (PyTorch's `nn.Linear`).
#[derive(Debug, Clone, Copy)]
pub struct Dense<'a> {
    pub inputs: usize,
    pub outputs: usize,
    pub weight: &'a [f32],
    pub bias: &'a [f32],
}

/// The net: encoder convs (ReLU), `enc_fc` (no activation: the embedding),
/// `dec_fc` (ReLU), transposed convs (ReLU but the last: the logits).
#[derive(Debug, Clone)]
pub struct SegLayers<'a> {
    pub convs: Vec<Layer<'a, ConvSample>>,
    pub enc_fc: Dense<'a>,
    pub dec_fc: Dense<'a>,
    pub deconvs: Vec<Layer<'a, ConvTransposeSample>>,
}

/// `(dW, db)` of every layer, in the order of [`SegLayers`]' fields.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SegGrads {
    pub convs: Vec<(Vec<f32>, Vec<f32>)>,
    pub enc_fc: (Vec<f32>, Vec<f32>),
    pub dec_fc: (Vec<f32>, Vec<f32>),
    pub deconvs: Vec<(Vec<f32>, Vec<f32>)>,
}

/// What was wrong with a step's arguments.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShapeError(pub String);

impl std::fmt::Display for ShapeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "seg step: {}", self.0)
    }
}

impl std::error::Error for ShapeError {}

/// Per-group gradient partials of a list of layers: `(dW^T, db)` each,
/// `dW^T` as the per-sample kernels accumulate it.
type Partials = Vec<(Vec<f32>, Vec<f32>)>;

impl SegLayers<'_> {
    /// Checks that the layers chain (each output is the next input) and the
    /// parameter lengths; returns `(image elements, classes, pixels)`.
    fn check(&self) -> Result<(usize, usize, usize), ShapeError> {
        let err = |m: String| Err(ShapeError(m));
        let (Some(first), Some(last_conv)) = (self.convs.first(), self.convs.last()) else {
            return err("no encoder convs".into());
        };
        let Some(last) = self.deconvs.last() else {
            return err("no decoder transposed convs".into());
        };
        check_chain("conv", &self.convs, |_| true)?;
        let n_dec = self.deconvs.len();
        check_chain("deconv", &self.deconvs, |i| i + 1 < n_dec)?;
        for (name, d) in [("enc_fc", &self.enc_fc), ("dec_fc", &self.dec_fc)] {
            if d.weight.len() != d.inputs * d.outputs || d.bias.len() != d.outputs {
                return err(format!("{name}: parameter lengths"));
            }
        }
        if self.enc_fc.inputs != last_conv.shape.out_len()
            || self.dec_fc.inputs != self.enc_fc.outputs
            || self.dec_fc.outputs != self.deconvs[0].shape.in_len()
        {
            return err("dense layers do not fit the convs".into());
        }
        let pixels = last.shape.g.h * last.shape.g.w;
        Ok((first.shape.in_len(), last.shape.g.c, pixels))
    }
}

/// Checks one chain of per-sample layers: parameter lengths, each output
/// feeding the next, and the ReLU layer `i` must have (`relu(i)`).
fn check_chain<S: SampleKernel>(
    name: &str,
    layers: &[Layer<'_, S>],
    relu: impl Fn(usize) -> bool,
) -> Result<(), ShapeError> {
    for (i, l) in layers.iter().enumerate() {
        let at = format!("{name}{}", i + 1);
        if (l.weight.len(), l.bias.len()) != l.shape.param_lens() {
            return Err(ShapeError(format!("{at}: parameter lengths")));
        }
        if let Some(next) = layers.get(i + 1) {
            if next.shape.in_len() != l.shape.out_len() {
                return Err(ShapeError(format!(
                    "{at} output does not feed {name}{}",
                    i + 2
                )));
            }
        }
        if l.shape.relu() != relu(i) {
            let want = if relu(i) { "needs" } else { "must not have" };
            return Err(ShapeError(format!("{at} {want} a ReLU")));
        }
    }
    Ok(())
}

/// Loss and gradients of one batch: `x` `[B, C_in, H, W]` images, `targets`
/// `[B, H, W]` class ids (each `< C`), `class_weights` `C` values or none.
/// The loss is PyTorch's `F.cross_entropy(logits, targets, weight=w)`: the
/// weighted mean over every pixel of the batch.
pub fn seg_loss_and_grads(
    net: &SegLayers<'_>,
    x: &[f32],
    targets: &[u32],
    class_weights: Option<&[f32]>,
) -> Result<(f64, SegGrads), ShapeError> {
    let (per_image, classes, pixels) = net.check()?;
    if per_image == 0 || !x.len().is_multiple_of(per_image) || x.is_empty() {
        return Err(ShapeError(format!(
            "{} input values are not a whole number of {per_image}-value images",
            x.len()
        )));
    }
    let b = x.len() / per_image;
    if targets.len() != b * pixels {
        return Err(ShapeError(format!(
            "{} targets for {b} images of {pixels} pixels",
            targets.len()
        )));
    }
    if let Some(&t) = targets.iter().max() {
        if t as usize >= classes {
            return Err(ShapeError(format!("class id {t} for {classes} classes")));
        }
    }
    if class_weights.is_some_and(|w| w.len() != classes) {
        return Err(ShapeError(format!("class weights for {classes} classes")));
    }
    let weight_sum = weight_sum(targets, class_weights);
    let scale = (1.0 / weight_sum) as f32;

    let (convs, deconvs) = (&net.convs, &net.deconvs);
    let (enc_fc, dec_fc) = (&net.enc_fc, &net.dec_fc);
    let (flat, emb, hidden) = (enc_fc.inputs, enc_fc.outputs, dec_fc.outputs);

    // 1. Encoder forward, sample-major: sample i's activations of every conv.
    let encoder = Chain::new(convs);
    let per_enc = encoder.len();
    let (enc, _) = par_zeroed(b, per_enc, 0, |range, part| {
        for (acts, i) in part.chunks_exact_mut(per_enc).zip(range) {
            encoder.forward(&x[i * per_image..(i + 1) * per_image], acts);
        }
    });

    // 2. Dense layers over the batch: f [B, flat] -> z [B, emb] -> h [B, hidden].
    let mut f = Vec::with_capacity(b * flat);
    for acts in enc.chunks_exact(per_enc) {
        f.extend_from_slice(encoder.output(acts));
    }
    let z = dense_forward(enc_fc, &f, b);
    let mut h = dense_forward(dec_fc, &z, b);
    relu_in_place(&mut h);

    // 3. Decoder, loss and decoder backward per sample, down to dL/dh.
    let decoder = Chain::new(deconvs);
    let widest = decoder.widest();
    let (mut dh, decoded) = par_zeroed(b, hidden, 0, |range, part| {
        let mut partial = decoder.zero_partials();
        let mut nll = 0f64;
        with_scratch([decoder.len(), widest, widest], |[acts, ga, gb]| {
            for (dh_i, i) in part.chunks_exact_mut(hidden).zip(range) {
                let h_i = &h[i * hidden..(i + 1) * hidden];
                decoder.forward(h_i, acts);
                let logits = decoder.output(acts);
                let t_i = &targets[i * pixels..(i + 1) * pixels];
                let dlogits = Some(&mut ga[..logits.len()]);
                nll += ce_sample(logits, t_i, class_weights, classes, dlogits, scale);
                decoder.backward(h_i, acts, ga, gb, &mut partial, Some(dh_i));
            }
        });
        (nll, partial)
    });

    // 4. Dense layers' backward over the batch.
    let db_d = relu_grad_columns(&mut dh, &h, hidden); // dh is now dL/d(pre-ReLU h)
    let mut dw_d = vec![0f32; hidden * emb];
    // dW_d [hidden, emb] = gh^T [hidden, B] * z [B, emb]
    let (gh_t, z_m) = (Mat::cols(&dh, hidden, b), Mat::rows(&z, b, emb));
    par_matmul(&mut dw_d, gh_t, z_m, false);
    let mut dz = vec![0f32; b * emb];
    // dz [B, emb] = gh [B, hidden] * W_d [hidden, emb]
    let (gh, w_d) = (
        Mat::rows(&dh, b, hidden),
        Mat::rows(dec_fc.weight, hidden, emb),
    );
    par_matmul(&mut dz, gh, w_d, false);
    let db_e = column_sums(&dz, emb);
    let mut dw_e = vec![0f32; emb * flat];
    // dW_e [emb, flat] = dz^T [emb, B] * f [B, flat]
    let (dz_t, f_m) = (Mat::cols(&dz, emb, b), Mat::rows(&f, b, flat));
    par_matmul(&mut dw_e, dz_t, f_m, false);
    let mut df = vec![0f32; b * flat];
    // df [B, flat] = dz [B, emb] * W_e [emb, flat]
    let (dz_m, w_e) = (Mat::rows(&dz, b, emb), Mat::rows(enc_fc.weight, emb, flat));
    par_matmul(&mut df, dz_m, w_e, false);

    // 5. Encoder backward per sample (the first conv is fed with data: no
    // input gradient).
    let widest = encoder.widest();
    let encoded = par_ranges(b, |range| {
        let mut partial = encoder.zero_partials();
        with_scratch([widest, widest], |[ga, gb]| {
            for i in range {
                let acts = &enc[i * per_enc..(i + 1) * per_enc];
                let x_i = &x[i * per_image..(i + 1) * per_image];
                ga[..flat].copy_from_slice(&df[i * flat..(i + 1) * flat]);
                encoder.backward(x_i, acts, ga, gb, &mut partial, None);
            }
        });
        partial
    });

    // 6. Partials in group order; dW^T back to dW.
    let (nll, dec_parts): (Vec<f64>, Vec<Partials>) = decoded.into_iter().unzip();
    let nll: f64 = nll.iter().sum();
    let conv_grads = encoder.reduce(encoded);
    let deconv_grads = decoder.reduce(dec_parts);
    Ok((
        nll / weight_sum,
        SegGrads {
            convs: conv_grads,
            enc_fc: (dw_e, db_e),
            dec_fc: (dw_d, db_d),
            deconvs: deconv_grads,
        },
    ))
}

/// Layers each fed by the one before, run on one sample; a sample's
/// activations are kept back to back in one buffer (`at`: their offsets).
struct Chain<'l, 'a, S> {
    layers: &'l [Layer<'a, S>],
    at: Vec<usize>,
}

impl<'l, 'a, S: SampleKernel> Chain<'l, 'a, S> {
    fn new(layers: &'l [Layer<'a, S>]) -> Self {
        let at = offsets(layers.iter().map(|l| l.shape.out_len()));
        Self { layers, at }
    }

    /// Elements of one sample's activations, all layers.
    fn len(&self) -> usize {
        self.at[self.layers.len()]
    }

    /// The largest single activation (the gradient buffers' size).
    fn widest(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.shape.out_len())
            .max()
            .unwrap_or(0)
    }

    /// The last layer's output within `acts`.
    fn output<'b>(&self, acts: &'b [f32]) -> &'b [f32] {
        &acts[self.at[self.layers.len() - 1]..self.len()]
    }

    /// Every layer's output, from `input`, into `acts`.
    fn forward(&self, input: &[f32], acts: &mut [f32]) {
        for (l, layer) in self.layers.iter().enumerate() {
            let (done, rest) = acts.split_at_mut(self.at[l]);
            let x = if l == 0 {
                input
            } else {
                &done[self.at[l - 1]..]
            };
            let out = &mut rest[..self.at[l + 1] - self.at[l]];
            layer.shape.forward(x, layer.weight, layer.bias, out);
        }
    }

    /// Backward from the last output's gradient, which `gy` holds (it and
    /// `gx` are [`Self::widest`] scratch, both overwritten), adding each
    /// layer's `dW^T` / `db` to `partial`; the first layer's input gradient
    /// into `dx0` if given.
    fn backward<'g>(
        &self,
        input: &[f32],
        acts: &[f32],
        mut gy: &'g mut [f32],
        mut gx: &'g mut [f32],
        partial: &mut Partials,
        mut dx0: Option<&mut [f32]>,
    ) {
        for (l, layer) in self.layers.iter().enumerate().rev() {
            let y = &acts[self.at[l]..self.at[l + 1]];
            let x = if l == 0 {
                input
            } else {
                &acts[self.at[l - 1]..self.at[l]]
            };
            let dx = if l == 0 {
                dx0.as_deref_mut()
            } else {
                Some(&mut gx[..x.len()])
            };
            let (dwt, db) = &mut partial[l];
            let g = &gy[..y.len()];
            layer.shape.backward(x, y, g, layer.weight, dwt, db, dx);
            std::mem::swap(&mut gy, &mut gx);
        }
    }

    /// Zeroed `(dW^T, db)` accumulators, one per layer.
    fn zero_partials(&self) -> Partials {
        let lens = self.layers.iter().map(|l| l.shape.param_lens());
        lens.map(|(w, b)| (vec![0f32; w], vec![0f32; b])).collect()
    }

    /// Adds the groups' partials in order and transposes each `dW^T` into
    /// `dW`, both over the pool (element-wise: the same bits as one thread
    /// adding the groups one after another).
    ///
    /// Why over the pool: at batch 32 this adds 7 partials of the 0.35M
    /// conv weights per chain, about 20 MB of memory traffic that one
    /// thread did while the others waited.
    fn reduce(&self, parts: Vec<Partials>) -> Partials {
        let mut parts = parts.into_iter();
        let mut sum = parts.next().unwrap_or_default();
        let rest: Vec<Partials> = parts.collect();
        for (l, (sw, sb)) in sum.iter_mut().enumerate() {
            let ws: Vec<&[f32]> = rest.iter().map(|p| p[l].0.as_slice()).collect();
            par_add_in_order(sw, &ws);
            for p in &rest {
                add_into(sb, &p[l].1);
            }
        }
        sum.into_iter()
            .zip(self.layers)
            .map(|((dwt, db), layer)| {
                let (r, c) = layer.shape.dwt_dims();
                (par_transpose(&dwt, r, c), db)
            })
            .collect()
    }
}

/// `x [B, in] W^T + b` -> `[B, out]`.
fn dense_forward(d: &Dense<'_>, x: &[f32], b: usize) -> Vec<f32> {
    let mut y = Vec::with_capacity(b * d.outputs);
    for _ in 0..b {
        y.extend_from_slice(d.bias);
    }
    let w_t = Mat::cols(d.weight, d.inputs, d.outputs); // W^T [in, out]
    par_matmul(&mut y, Mat::rows(x, b, d.inputs), w_t, true);
    y
}

/// Sums over the rows of a row-major `[rows, n]` matrix.
fn column_sums(m: &[f32], n: usize) -> Vec<f32> {
    let mut s = vec![0f32; n];
    for row in m.chunks_exact(n) {
        for (a, &v) in s.iter_mut().zip(row) {
            *a += v;
        }
    }
    s
}

/// `g = g * (y > 0)` in place ([`relu_grad`], as the conv kernels), and the
/// column sums of the result (the bias gradient).
fn relu_grad_columns(g: &mut [f32], y: &[f32], n: usize) -> Vec<f32> {
    for (gv, &yv) in g.iter_mut().zip(y) {
        *gv = relu_grad(*gv, yv);
    }
    column_sums(g, n)
}

/// Prefix sums `[0, a, a + b, ...]` of the lengths.
fn offsets(lens: impl Iterator<Item = usize>) -> Vec<usize> {
    let mut v = vec![0];
    for n in lens {
        v.push(v.last().copied().unwrap_or(0) + n);
    }
    v
}
