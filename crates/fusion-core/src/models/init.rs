//! Seeded weight initialisation.
//!
//! candle's `VarBuilder::from_varmap` draws initial weights from an unseeded
//! thread generator, so every model is re-initialised here from a
//! [`fusion_sim::Rng`] after construction: same seed, same weights.
//!
//! The rule is PyTorch's default for `nn.Linear`, `nn.Conv2d` and
//! `nn.ConvTranspose2d` (`kaiming_uniform_(a = sqrt(5))` for weights, which is
//! `U(-1/sqrt(fan_in), 1/sqrt(fan_in))`, and the same bound for biases), with
//! `fan_in = shape[1] * prod(shape[2..])` of the weight, as PyTorch's
//! `_calculate_fan_in_and_fan_out` (for a transposed conv `[in, out, k, k]`
//! that is `out * k * k`, as in PyTorch). Variables are visited in sorted name
//! order, so the result does not depend on construction order. Variables
//! named `*.mean` or `*.std` are data statistics (a fusion head's input
//! standardisation), set from data by their owner: left as constructed.

use candle_core::{bail, DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use fusion_sim::Rng;

/// A model built by `build` in a fresh f32 CPU `VarMap`, then initialised
/// from `rng` ([`init_pytorch_default`]).
pub fn build_initialised<T>(
    rng: &mut Rng,
    build: impl FnOnce(VarBuilder) -> Result<T>,
) -> Result<(VarMap, T)> {
    let varmap = VarMap::new();
    let model = build(VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
    init_pytorch_default(&varmap, rng)?;
    Ok((varmap, model))
}

/// `fan_in` of a weight of shape `dims`, as PyTorch computes it.
fn fan_in(dims: &[usize]) -> usize {
    dims.iter().skip(1).product::<usize>().max(1)
}

/// PyTorch's default init bound for a layer whose weight has shape `dims`.
fn bound(dims: &[usize]) -> f64 {
    1.0 / (fan_in(dims) as f64).sqrt()
}

/// Re-initialise every variable of `varmap` (named `<prefix>.weight` or
/// `<prefix>.bias`) with PyTorch's default rule, drawing from `rng`.
pub fn init_pytorch_default(varmap: &VarMap, rng: &mut Rng) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        // Constants set from data (standardisation, health fits and gate).
        if name.ends_with(".mean")
            || name.ends_with(".std")
            || name.ends_with(".precision")
            || name.starts_with("health.gate.")
        {
            continue;
        }
        let var = &data[name];
        let bound = if name.ends_with(".weight") {
            bound(var.dims())
        } else if let Some(prefix) = name.strip_suffix(".bias") {
            match data.get(&format!("{prefix}.weight")) {
                Some(w) => bound(w.dims()),
                None => bail!("init: bias {name} has no sibling weight"),
            }
        } else {
            bail!("init: variable {name} is neither a weight nor a bias")
        };
        let n = var.elem_count();
        let values: Vec<f32> = (0..n).map(|_| rng.range(-bound, bound) as f32).collect();
        let t = Tensor::from_vec(values, var.shape(), var.device())?.to_dtype(var.dtype())?;
        var.set(&t)?;
    }
    Ok(())
}

/// Re-draws output unit `unit` of layer `prefix` with the rule of
/// [`init_pytorch_default`]: row `unit` of `<prefix>.weight` (dim 0: output
/// channels of a conv, outputs of a linear layer) and `<prefix>.bias[unit]`.
pub fn redraw_unit(varmap: &VarMap, prefix: &str, unit: usize, rng: &mut Rng) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
    let (Some(w), Some(b)) = (
        data.get(&format!("{prefix}.weight")),
        data.get(&format!("{prefix}.bias")),
    ) else {
        bail!("init: layer {prefix} has no weight and bias")
    };
    let dims = w.dims().to_vec();
    if unit >= dims[0] || b.dims() != [dims[0]] {
        bail!("init: unit {unit} out of range for {prefix} {dims:?}")
    }
    let bound = bound(&dims);
    let row: usize = dims[1..].iter().product();
    let mut wv = w.as_tensor().flatten_all()?.to_vec1::<f32>()?;
    for v in &mut wv[unit * row..(unit + 1) * row] {
        *v = rng.range(-bound, bound) as f32;
    }
    let mut bv = b.as_tensor().to_vec1::<f32>()?;
    bv[unit] = rng.range(-bound, bound) as f32;
    w.set(&Tensor::from_vec(wv, dims.as_slice(), w.device())?)?;
    b.set(&Tensor::from_vec(bv, dims[0], b.device())?)?;
    Ok(())
}

/// Zeroes the weights of layer `prefix` that read input group `group`:
/// columns `group * width .. (group + 1) * width` of `<prefix>.weight` seen as
/// `[out, in * width]` (a conv's input channel: `width = k * k`; a linear
/// layer after a flatten of `[C, H, W]`: `width = H * W`).
pub fn zero_input_group(varmap: &VarMap, prefix: &str, group: usize, width: usize) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
    let Some(w) = data.get(&format!("{prefix}.weight")) else {
        bail!("init: layer {prefix} has no weight")
    };
    let dims = w.dims().to_vec();
    let cols: usize = dims[1..].iter().product();
    if width == 0 || !cols.is_multiple_of(width) || (group + 1) * width > cols {
        bail!("init: input group {group} x {width} out of range for {prefix} {dims:?}")
    }
    let mut v = w.as_tensor().flatten_all()?.to_vec1::<f32>()?;
    for row in v.chunks_exact_mut(cols) {
        row[group * width..(group + 1) * width].fill(0.0);
    }
    w.set(&Tensor::from_vec(v, dims.as_slice(), w.device())?)?;
    Ok(())
}
