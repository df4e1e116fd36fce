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

use candle_core::{bail, Result, Tensor};
use candle_nn::VarMap;
use fusion_sim::Rng;

/// `fan_in` of a weight of shape `dims`, as PyTorch computes it.
fn fan_in(dims: &[usize]) -> usize {
    dims.iter().skip(1).product::<usize>().max(1)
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
        if name.ends_with(".mean") || name.ends_with(".std") {
            continue;
        }
        let var = &data[name];
        let fan = if name.ends_with(".weight") {
            fan_in(var.dims())
        } else if let Some(prefix) = name.strip_suffix(".bias") {
            match data.get(&format!("{prefix}.weight")) {
                Some(w) => fan_in(w.dims()),
                None => bail!("init: bias {name} has no sibling weight"),
            }
        } else {
            bail!("init: variable {name} is neither a weight nor a bias")
        };
        let bound = 1.0 / (fan as f64).sqrt();
        let n = var.elem_count();
        let values: Vec<f32> = (0..n).map(|_| rng.range(-bound, bound) as f32).collect();
        let t = Tensor::from_vec(values, var.shape(), var.device())?.to_dtype(var.dtype())?;
        var.set(&t)?;
    }
    Ok(())
}
