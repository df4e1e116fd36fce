//! Sensor-fusion control heads over the frozen producers' outputs (paper,
//! section "Method", Figs. "fusion model", "sensor fusion architecture" and
//! "weight multipliers"). Inputs: depth features `d` `[B, 5]` and segmentation
//! embedding `e` `[B, 64]`; `F = concat(d, e)` `[B, 69]` (depth first). Output:
//! steering `[B, 1]`.
//!
//! Modes (`mode` in TOML):
//!
//! - `conditional` (the paper's model): conditional net `F -> fc1 (69 -> H) -> ReLU
//!   -> fc2 (H -> S) -> tanh = C`; control on `concat(F, C)`:
//!   `(69 + S) -> 10 -> ReLU -> 1`. The paper gives neither H nor C's activation:
//!   H defaults to 10 (= F4, the paper's control width); tanh keeps C bounded in
//!   (-1, 1), on the scale of the multiplier variant's M_D, M_E, so C cannot
//!   dominate F by magnitude (`cond_activation = "none"` for a linear C).
//! - `multiplier` (the paper's interpretable variant): `M_D = tanh(lin 5 -> 1 (d))`,
//!   `M_E = tanh(lin 64 -> 1 (e))` ("one fully connected layer followed by a tanh");
//!   control on `concat(M_D * d, M_E * e)`: `69 -> 10 -> ReLU -> 1`.
//! - `naive` (the ablation the paper argues fails): control on `F`: `69 -> 10 -> 1`.
//! - `weighted-sum` (after Patel et al., IROS 2017): `p_d = ReLU(lin 5 -> P (d))`,
//!   `p_e = ReLU(lin 64 -> P (e))`, gates `(w_d, w_e) = softmax(lin 2P -> 2
//!   (concat(p_d, p_e)))`, fused `w_d * p_d + w_e * p_e` `[B, P]`, control
//!   `P -> 10 -> ReLU -> 1`. Softmax makes the gates a convex combination (Patel
//!   et al.'s gating network normalises its weights); the gate sees both
//!   projections, so it can tell which sensor looks broken.
//!
//! Input standardisation (`standardise = true`, the default): every head
//! first maps `d` and `e` to `(x - mean) / std` per feature, with the mean
//! and standard deviation of the training split's cached features, stored
//! as constants under `standardise.{depth,embedding}.{mean,std}` (never
//! trained). The seg embedding is the output of a linear layer whose scale
//! is arbitrary (feature standard deviations 6-18 on the quick data) while
//! the live depth features are ~0.4, so without it the control layers'
//! first steps are dominated by the embedding; with it every head of the
//! ablation sees inputs of unit scale. A feature constant over the training
//! set (a dead depth ReLU) gets std 1, so it stays a constant 0.
//!
//! The output is linear (no tanh), as the depth net's layer 12: steering targets
//! lie in [-1, 1], Huber loss on a linear output has no vanishing gradient near
//! the bounds, and evaluation clamps to [-1, 1].
//!
//! - `health-conditional` (issue 13): the conditional head whose conditional
//!   net also sees the seven health signals `h` of [`crate::models::health`]:
//!   `concat(F, h) (76) -> H -> ReLU -> S -> tanh = C`, control on
//!   `concat(F, C)`. The Mahalanobis distances are computed here from the
//!   constants `health.{embedding,appearance,depth,cross}.{mean,precision}`
//!   (the cross-sensor residual `d - (B e + c)` from `health.cross.{weight,bias}`); the seg
//!   entropy, the seg encoder's appearance statistics (96) and the depth
//!   fractions come in as *probes* `[B, 99]`; `h` is standardised by
//!   `health.signals.{mean,std}` and clamped to +-10. All are fitted on the
//!   clean training split and never trained.
//!
//! Certainty (`certainty = true`, any mode; after Kendall and Gal, NeurIPS
//! 2017): a second small net `certainty.fc1 -> ReLU -> certainty.fc2` on the
//! control's input (plus `h` for the health head) predicts `log b`, the
//! log-scale of a Laplace distribution around the steer. It is trained by the
//! Laplace negative log-likelihood `|y - mu| / b + log b` with the steer and
//! its own input detached, so the steering is trained by the Huber loss alone,
//! as in every other head (docs/models.md says why).
//!
//! Auxiliary outputs for evaluation ([`FusionOutput`]): `multipliers` `[B, 2]`,
//! columns (depth, embedding): M_D, M_E for `multiplier`, the gates for
//! `weighted-sum`; `conditional` `[B, S]`: the vector C.

use candle_core::{bail, DType, Result, Tensor, D};
use candle_nn::{linear, Init, Linear, Module, VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use super::health::{self, HealthFit};

/// Which fusion head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FusionMode {
    Conditional,
    Multiplier,
    Naive,
    WeightedSum,
    /// Single-sensor baseline: control on the seg embedding alone (the
    /// depth input is ignored), for the ablation table.
    RgbOnly,
    /// The conditional head with the producers' health signals beside F.
    HealthConditional,
}

/// Activation of the conditional vector C.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CondActivation {
    Tanh,
    None,
}

/// Sizes of a fusion head. Keys that a mode does not use are ignored by it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FusionConfig {
    pub mode: FusionMode,
    /// Size of the depth feature vector (F3 = 5).
    pub depth_dim: usize,
    /// Size of the segmentation embedding (D = 64).
    pub embedding_dim: usize,
    /// Hidden width of the control layers (F4 = 10).
    pub control_hidden: usize,
    /// `conditional`: hidden width of the conditional net (H = 10).
    pub cond_hidden: usize,
    /// `conditional`: size S of the conditional vector C (the paper's S = 1).
    pub cond_size: usize,
    /// `conditional`: activation of C.
    pub cond_activation: CondActivation,
    /// `weighted-sum`: size P both sensors are projected to (16).
    pub projection_dim: usize,
    /// Standardise both inputs with the training features' mean and std
    /// (see the module docs).
    pub standardise: bool,
    /// Predict a Laplace scale beside the steer (see the module docs).
    #[serde(skip_serializing_if = "is_false")]
    pub certainty: bool,
    /// `health-conditional`: the health gate's false-alarm budget, the
    /// fraction of clean training frames whose sensor it may gate (see the
    /// module docs); absent: no gate.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gate_false_alarm: Option<f64>,
    /// `health-conditional` with a gate: what steers a frame whose RGB is
    /// gated (and whose depth is not); absent: [`GateFallback::DepthNet`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gate_fallback: Option<GateFallback>,
    /// `health-conditional` with a gate: how a frame that the gate passes
    /// steers; absent: by the fused path alone.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub path_blend: Option<PathBlend>,
}

/// How a gated health head steers a frame whose sensors its gate passes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PathBlend {
    /// `w * fused + (1 - w) * RGB path` (the head on the same frame with its
    /// depth input blanked), with `w` the weight of a grid that scores best on
    /// the validation episodes under the training mixture of failures,
    /// chosen by fusion-train after training (docs/models.md, "The path
    /// blend").
    Validation,
}

/// What steers a frame whose RGB sensor the health gate flags.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GateFallback {
    /// The frozen depth net's own control layers on the depth features (its
    /// steering output), copied into the head's file by fusion-train.
    DepthNet,
    /// The head itself on the blank RGB input (its depth-only path).
    Head,
}

impl FusionConfig {
    /// The gate's fallback for a gated RGB sensor; `None` without a gate.
    pub fn fallback(&self) -> Option<GateFallback> {
        self.gate_false_alarm
            .map(|_| self.gate_fallback.unwrap_or(GateFallback::DepthNet))
    }
}

fn is_false(b: &bool) -> bool {
    !*b
}

impl Default for FusionConfig {
    fn default() -> Self {
        Self {
            mode: FusionMode::Conditional,
            depth_dim: 5,
            embedding_dim: 64,
            control_hidden: 10,
            cond_hidden: 10,
            cond_size: 1,
            cond_activation: CondActivation::Tanh,
            projection_dim: 16,
            standardise: true,
            certainty: false,
            gate_false_alarm: None,
            gate_fallback: None,
            path_blend: None,
        }
    }
}

/// Steering and what evaluation logs beside it.
#[derive(Debug, Clone)]
pub struct FusionOutput {
    /// `[B, 1]` steering.
    pub steer: Tensor,
    /// `[B, 2]`, columns (depth, embedding): multipliers or gates.
    pub multipliers: Option<Tensor>,
    /// `[B, S]` conditional vector C (`conditional`, `health-conditional`).
    pub conditional: Option<Tensor>,
    /// `[B, 7]` standardised health signals, unclamped (`health-conditional`).
    pub health: Option<Tensor>,
    /// `[B, 1]` predicted log Laplace scale `log b` (`certainty = true`).
    pub log_scale: Option<Tensor>,
    /// `[B, 2]`, columns (depth, RGB): the health gate's margin, the gate
    /// score minus its threshold; > 0: the sensor was gated (a health head
    /// with `gate_false_alarm`).
    pub gate: Option<Tensor>,
    /// `[B, 1]`, 1 where no sensor was trusted and the frame steered the
    /// prior, else 0 (a gated health head; docs/models.md, "No sensor to
    /// trust").
    pub prior: Option<Tensor>,
}

/// A batch's losses and gradients from [`FusionHead::fused_step`].
#[derive(Debug, Clone)]
pub struct FusedStep {
    /// `huber` plus `nll`: what the step minimises.
    pub loss: f32,
    /// The steer's Huber loss, batch mean.
    pub huber: f32,
    /// The certainty net's Laplace NLL, batch mean (`certainty = true`).
    pub nll: Option<f32>,
    /// `(variable, gradient)` of every trained variable.
    pub grads: Vec<(Tensor, Tensor)>,
}

/// The constant part of a fused step ([`FusionHead::fused_inputs`]): what
/// the trained layers of a `conditional` or `health-conditional` head see.
#[derive(Debug, Clone)]
pub struct FusedInputs {
    rows: usize,
    /// `[B, 69]`: standardised `concat(d, e)` after the gate.
    features: Vec<f32>,
    /// `[B, 7]`: the clamped health signals (health head).
    health: Option<Vec<f32>>,
    /// Rows the head does not steer (the depth net's, the prior's) and their steer.
    fallback: Option<(Vec<u8>, Vec<f32>)>,
}

/// Bounds of the predicted `log b` (keeps `exp` finite early in training).
pub const LOG_SCALE_RANGE: (f64, f64) = (-15.0, 3.0);

/// Two-layer control: `in -> hidden -> ReLU -> 1` (paper layers 10-12).
#[derive(Debug, Clone)]
struct Control {
    fc1: Linear,
    fc2: Linear,
}

impl Control {
    fn new(input: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: linear(input, hidden, vb.pp("fc1"))?,
            fc2: linear(hidden, 1, vb.pp("fc2"))?,
        })
    }

    fn detached(&self) -> Self {
        Self {
            fc1: detached(&self.fc1),
            fc2: detached(&self.fc2),
        }
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.fc1.forward(x)?.relu()?; // [B, in] -> [B, 10]
        self.fc2.forward(&h) // [B, 10] -> [B, 1]
    }
}

/// `l` with its weight and bias detached (same storage, no graph).
fn detached(l: &Linear) -> Linear {
    Linear::new(l.weight().detach(), l.bias().map(Tensor::detach))
}

/// Prefix of the standardisation constants in a head's file; they are set
/// from data ([`FusionHead::set_input_stats`]) and never trained.
pub const STATS_PREFIX: &str = "standardise";

/// Whether variable `name` of a head is trained (everything but the
/// standardisation constants).
pub fn is_trained(name: &str) -> bool {
    ![STATS_PREFIX, HEALTH_PREFIX].iter().any(|p| {
        name.strip_prefix(p)
            .is_some_and(|rest| rest.starts_with('.'))
    })
}

/// Relative slack below a blank input's gate score at which a score counts
/// as a dead sensor's (float order only, far below any real difference).
pub const BLANK_SCORE_SLACK: f64 = 1e-5;

/// Prefix of a health head's fitted constants (docs/weights.md).
pub const HEALTH_PREFIX: &str = "health";

/// The health gate's constants: per sensor a threshold on its gate score
/// and the blank input (features and probes) that replaces a gated input.
#[derive(Debug, Clone)]
struct GateConsts {
    depth_threshold: Tensor,
    rgb_threshold: Tensor,
    /// The gate scores' medians on the clean calibration rows (the
    /// double-failure rule's scale, `health::normalised_margin`).
    depth_median: Tensor,
    rgb_median: Tensor,
    /// The gate scores of the blank inputs (a dead sensor's): a sensor
    /// scoring at least as high carries no more than a dead one.
    depth_blank_score: Tensor,
    rgb_blank_score: Tensor,
    /// The clean training rows' mean steer: what a frame with no sensor to
    /// trust steers (the mean-steer baseline's constant).
    prior_steer: Tensor,
    blank_depth: Tensor,
    blank_depth_probes: Tensor,
    blank_embedding: Tensor,
    blank_rgb_probes: Tensor,
    /// The depth net's control layers (`GateFallback::DepthNet`).
    fallback: Option<Control>,
    /// `[1]`: the fused path's weight `w` of [`PathBlend`] (1 until fitted:
    /// training sees the fused path alone).
    fused_weight: Option<Tensor>,
}

/// Name, under `health.gate.`, of the path blend's fused weight.
pub const FUSED_WEIGHT_TENSOR: &str = "fused_weight";

/// Tensors of the depth-net fallback under `health.gate.`, in the depth
/// net's file order (`control.fc1.weight` there is `fallback.fc1.weight` here).
pub const FALLBACK_TENSORS: [&str; 4] = [
    "fallback.fc1.weight",
    "fallback.fc1.bias",
    "fallback.fc2.weight",
    "fallback.fc2.bias",
];

impl GateConsts {
    fn new(
        depth_dim: usize,
        embedding_dim: usize,
        fallback_hidden: Option<usize>,
        blend: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let fused_weight = match blend {
            true => Some(constant(&vb, 1, FUSED_WEIGHT_TENSOR, Init::Const(1.0))?),
            false => None,
        };
        let fallback = match fallback_hidden {
            Some(h) => {
                // Constants copied from the depth net, never initialised or trained.
                let f = vb.pp("fallback");
                let layer = |vb: VarBuilder, input: usize, out: usize| -> Result<Linear> {
                    let w = constant(&vb, (out, input), "weight", Init::Const(0.0))?;
                    let b = constant(&vb, out, "bias", Init::Const(0.0))?;
                    Ok(Linear::new(w, Some(b)))
                };
                Some(Control {
                    fc1: layer(f.pp("fc1"), depth_dim, h)?,
                    fc2: layer(f.pp("fc2"), h, 1)?,
                })
            }
            None => None,
        };
        let (d, r) = (vb.pp("depth"), vb.pp("rgb"));
        // Until fitted the thresholds gate nothing.
        let never = Init::Const(f64::from(f32::MAX));
        Ok(Self {
            depth_threshold: constant(&d, 1, "threshold", never)?,
            rgb_threshold: constant(&r, 1, "threshold", never)?,
            depth_median: constant(&d, 1, "median", Init::Const(0.0))?,
            rgb_median: constant(&r, 1, "median", Init::Const(0.0))?,
            depth_blank_score: constant(&d, 1, "blank_score", never)?,
            rgb_blank_score: constant(&r, 1, "blank_score", never)?,
            prior_steer: constant(&vb, 1, "prior_steer", Init::Const(0.0))?,
            blank_depth: constant(&d, depth_dim, "blank_features", Init::Const(0.0))?,
            blank_depth_probes: constant(
                &d,
                health::DEPTH_PROBES,
                "blank_probes",
                Init::Const(0.0),
            )?,
            blank_embedding: constant(&r, embedding_dim, "blank_embedding", Init::Const(0.0))?,
            blank_rgb_probes: constant(&r, health::RGB_PROBES, "blank_probes", Init::Const(0.0))?,
            fallback,
            fused_weight,
        })
    }
}

/// A constant of the head's file (standardisation, health fit, gate):
/// stored in the VarMap so that it is saved and loaded, but detached, so
/// that no forward records a graph through it and no backward computes its
/// gradient (nothing trains it). The detached tensor shares the variable's
/// storage, so `Var::set` (fitting, loading) still reaches it.
fn constant<S: Into<candle_core::Shape>>(
    vb: &VarBuilder,
    shape: S,
    name: &str,
    init: Init,
) -> Result<Tensor> {
    Ok(vb.get_with_hints(shape, name, init)?.detach())
}

/// A head's VarMap, locked for setting its constants.
fn lock_constants(
    varmap: &VarMap,
) -> Result<std::sync::MutexGuard<'_, std::collections::HashMap<String, candle_core::Var>>> {
    varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))
}

/// The variable `key` of a locked head VarMap ([`lock_constants`]).
fn constant_var<'a>(
    data: &'a std::collections::HashMap<String, candle_core::Var>,
    key: &str,
) -> Result<&'a candle_core::Var> {
    match data.get(key) {
        Some(var) => Ok(var),
        None => bail!("fusion head: {key} is not in this head's VarMap"),
    }
}

/// `[B, N]` rows of `x` where `mask` `[B, 1]` is set replaced by `row` `[N]`.
fn replace_rows(mask: &Tensor, row: &Tensor, x: &Tensor) -> Result<Tensor> {
    let shape = x.shape();
    mask.broadcast_as(shape)?
        .where_cond(&row.unsqueeze(0)?.broadcast_as(shape)?, x)
}

/// The health head's constants (see the module docs).
#[derive(Debug, Clone)]
struct HealthConsts {
    emb_mean: Tensor,
    emb_precision: Tensor,
    app_mean: Tensor,
    app_precision: Tensor,
    depth_mean: Tensor,
    depth_precision: Tensor,
    /// `[dd, de]` and `[dd]`: the depth features predicted from the embedding.
    cross_weight: Tensor,
    cross_bias: Tensor,
    cross_mean: Tensor,
    cross_precision: Tensor,
    signal_mean: Tensor,
    signal_std: Tensor,
    gate: Option<GateConsts>,
}

impl HealthConsts {
    fn new(cfg: &FusionConfig, vb: VarBuilder) -> Result<Self> {
        let (depth_dim, embedding_dim) = (cfg.depth_dim, cfg.embedding_dim);
        let e = vb.pp("embedding");
        let a = vb.pp("appearance");
        let d = vb.pp("depth");
        let x = vb.pp("cross");
        let s = vb.pp("signals");
        let n = health::N_SIGNALS;
        // The depth net's control is as wide as the head's (both F4; the
        // fusion-train config checks it against the depth net's).
        let fallback_hidden =
            (cfg.fallback() == Some(GateFallback::DepthNet)).then_some(cfg.control_hidden);
        let gate = match cfg.fallback() {
            Some(_) => Some(GateConsts::new(
                depth_dim,
                embedding_dim,
                fallback_hidden,
                cfg.path_blend.is_some(),
                vb.pp("gate"),
            )?),
            None => None,
        };
        Ok(Self {
            gate,
            emb_mean: constant(&e, embedding_dim, "mean", Init::Const(0.0))?,
            emb_precision: constant(
                &e,
                (embedding_dim, embedding_dim),
                "precision",
                Init::Const(0.0),
            )?,
            app_mean: constant(&a, health::APPEARANCE_DIM, "mean", Init::Const(0.0))?,
            app_precision: constant(
                &a,
                (health::APPEARANCE_DIM, health::APPEARANCE_DIM),
                "precision",
                Init::Const(0.0),
            )?,
            depth_mean: constant(&d, depth_dim, "mean", Init::Const(0.0))?,
            depth_precision: constant(&d, (depth_dim, depth_dim), "precision", Init::Const(0.0))?,
            cross_weight: constant(&x, (depth_dim, embedding_dim), "weight", Init::Const(0.0))?,
            cross_bias: constant(&x, depth_dim, "bias", Init::Const(0.0))?,
            cross_mean: constant(&x, depth_dim, "mean", Init::Const(0.0))?,
            cross_precision: constant(&x, (depth_dim, depth_dim), "precision", Init::Const(0.0))?,
            signal_mean: constant(&s, n, "mean", Init::Const(0.0))?,
            signal_std: constant(&s, n, "std", Init::Const(1.0))?,
        })
    }

    /// `[B, 7]` standardised health signals of raw inputs `d`, `e` and
    /// probes `q` `[B, RGB_PROBES + 2]` (entropy, appearance statistics,
    /// invalid, far); the conditional net sees them clamped to +-`CLIP`,
    /// evaluation's detection scores unclamped.
    fn signals(&self, d: &Tensor, e: &Tensor, q: &Tensor) -> Result<Tensor> {
        let (de, dd) = (e.dim(1)? as f64, d.dim(1)? as f64);
        let na = health::APPEARANCE_DIM;
        let want = health::RGB_PROBES + health::DEPTH_PROBES;
        if q.dim(1)? != want {
            bail!(
                "fusion head: expected probes [B, {want}], got {:?}",
                q.dims()
            )
        }
        let a = q.narrow(1, 1, na)?; // [B, 96]
        let de_sq = health::distance_sq_tensor(e, &self.emb_mean, &self.emb_precision)?.relu()?;
        let da_sq = health::distance_sq_tensor(&a, &self.app_mean, &self.app_precision)?.relu()?;
        let dd_sq =
            health::distance_sq_tensor(d, &self.depth_mean, &self.depth_precision)?.relu()?;
        let le = ((de_sq / de)? + 1.0)?.log()?; // [B, 1]
        let la = ((da_sq / na as f64)? + 1.0)?.log()?; // [B, 1]
        let ld = ((dd_sq / dd)? + 1.0)?.log()?; // [B, 1]

        // d - (B e + c): what depth sees that the RGB embedding does not predict.
        let r = (d - e
            .matmul(&self.cross_weight.t()?)?
            .broadcast_add(&self.cross_bias)?)?;
        let dr_sq =
            health::distance_sq_tensor(&r, &self.cross_mean, &self.cross_precision)?.relu()?;
        let lr = ((dr_sq / dd)? + 1.0)?.log()?; // [B, 1]
        let q_depth = q.narrow(1, health::RGB_PROBES, health::DEPTH_PROBES)?;
        let raw = Tensor::cat(&[&le, &q.narrow(1, 0, 1)?, &la, &ld, &q_depth, &lr], 1)?; // [B, 7]
        raw.broadcast_sub(&self.signal_mean)?
            .broadcast_div(&self.signal_std)
    }

    /// `[B, 2]` gate scores, columns (depth, RGB): the largest standardised
    /// signal of each sensor (depth: its Mahalanobis distance, invalid and
    /// far fractions; RGB: its Mahalanobis distance, the seg entropy and the
    /// appearance distance). `cross_sensor` names no sensor: not used.
    fn gate_scores(&self, d: &Tensor, e: &Tensor, q: &Tensor) -> Result<Tensor> {
        let h = self.signals(d, e, q)?; // [B, 7]
        let nr = health::RGB_SIGNALS;
        let rgb = h.narrow(1, 0, nr)?.max_keepdim(1)?; // [B, 1]
        let depth = h.narrow(1, nr, health::DEPTH_SIGNALS)?.max_keepdim(1)?; // [B, 1]
        Tensor::cat(&[&depth, &rgb], 1)
    }

    /// The gated inputs: a sensor whose score exceeds its threshold gets the
    /// blank input (features and probes) instead of its own, exactly what
    /// blank-failure training showed. With both sensors over their
    /// thresholds, the double-failure rule
    /// (`health::trust_rgb_in_double_failure` on `health::normalised_margin`)
    /// keeps the RGB input when it is the less anomalous of the two, and no
    /// sensor is trusted when the less anomalous one scores at least what
    /// its blank input scores ([`Gated::untrusted`]).
    fn apply_gate(&self, g: &GateConsts, d: &Tensor, e: &Tensor, q: &Tensor) -> Result<Gated> {
        let thresholds = Tensor::cat(&[&g.depth_threshold, &g.rgb_threshold], 0)?; // [2]
        let medians = Tensor::cat(&[&g.depth_median, &g.rgb_median], 0)?; // [2]
        let blank = Tensor::cat(&[&g.depth_blank_score, &g.rgb_blank_score], 0)?; // [2]

        // Float-order slack: a blank input's score in another batch may
        // differ from the fit's in the last bits.
        let dead = (&blank - (blank.abs()? * BLANK_SCORE_SLACK)?)?; // [2]
        let spread = (&thresholds - &medians)?.maximum(health::SPREAD_FLOOR)?; // [2]
        let scores = self.gate_scores(d, e, q)?; // [B, 2]
        let as_dead = scores.broadcast_ge(&dead)?; // u8 [B, 2]
        let margin = scores.broadcast_sub(&thresholds)?; // [B, 2]
        let normalised = margin.broadcast_div(&spread)?; // [B, 2]
        let failed_d = margin.narrow(1, 0, 1)?.gt(0f32)?; // u8 [B, 1]
        let failed_e = margin.narrow(1, 1, 1)?.gt(0f32)?;
        let rgb_less = normalised
            .narrow(1, 1, 1)?
            .lt(&normalised.narrow(1, 0, 1)?)?; // u8 [B, 1]

        // Trusted: both gated and RGB the less anomalous.
        let trust_rgb = (&failed_d * &rgb_less)?;
        // Failed and not trusted.
        let replace_e = failed_e.gt(&trust_rgb)?;
        // Both gated, and the sensor the rule would trust no better than dead.
        let trusted_dead =
            rgb_less.where_cond(&as_dead.narrow(1, 1, 1)?, &as_dead.narrow(1, 0, 1)?)?;
        let untrusted = ((&failed_d * &failed_e)? * trusted_dead)?;
        let np = health::RGB_PROBES;
        let d = replace_rows(&failed_d, &g.blank_depth, d)?;
        let e = replace_rows(&replace_e, &g.blank_embedding, e)?;
        let q_rgb = replace_rows(&replace_e, &g.blank_rgb_probes, &q.narrow(1, 0, np)?)?;
        let q_depth = replace_rows(
            &failed_d,
            &g.blank_depth_probes,
            &q.narrow(1, np, health::DEPTH_PROBES)?,
        )?;
        let q = Tensor::cat(&[&q_rgb, &q_depth], 1)?; // [B, RGB_PROBES + 2]
        Ok(Gated {
            depth: d,
            embedding: e,
            probes: q,
            margin,
            rgb_replaced: replace_e,
            depth_replaced: failed_d,
            untrusted,
            prior: g.prior_steer.clone(),
        })
    }
}

/// What the health gate makes of a batch ([`HealthConsts::apply_gate`]).
#[derive(Debug, Clone)]
struct Gated {
    /// The inputs the head sees: a gated sensor's replaced by its blank input.
    depth: Tensor,
    embedding: Tensor,
    probes: Tensor,
    /// `[B, 2]` (depth, RGB): gate score minus threshold; > 0: gated.
    margin: Tensor,
    /// u8 `[B, 1]`: the frame's RGB was replaced (the depth-net fallback steers it).
    rgb_replaced: Tensor,
    /// u8 `[B, 1]`: the frame's depth was replaced by the blank input.
    depth_replaced: Tensor,
    /// u8 `[B, 1]`: both sensors gated and the less anomalous one scoring at
    /// least its blank input's score: no sensor is trusted, the frame steers
    /// the prior (the clean training rows' mean steer).
    untrusted: Tensor,
    /// `[1]`: that prior.
    prior: Tensor,
}

impl Gated {
    /// `steer` `[B, 1]` with the untrusted frames' replaced by the prior.
    fn with_prior(&self, steer: &Tensor) -> Result<Tensor> {
        let prior = &self.prior;
        let shape = steer.shape();
        self.untrusted
            .broadcast_as(shape)?
            .where_cond(&prior.unsqueeze(0)?.broadcast_as(shape)?, steer)
    }
}

/// Per-feature mean and standard deviation of the head's two inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct InputStats {
    pub depth_mean: Vec<f32>,
    pub depth_std: Vec<f32>,
    pub embedding_mean: Vec<f32>,
    pub embedding_std: Vec<f32>,
}

/// `(x - mean) / std` over the last dimension: `[B, N]`, `[N]`, `[N]`.
#[derive(Debug, Clone)]
struct Standardise {
    mean: Tensor,
    std: Tensor,
}

impl Standardise {
    fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            mean: constant(&vb, dim, "mean", Init::Const(0.0))?,
            std: constant(&vb, dim, "std", Init::Const(1.0))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.broadcast_sub(&self.mean)?.broadcast_div(&self.std)
    }
}

#[derive(Debug, Clone)]
enum Head {
    Conditional {
        fc1: Linear,
        fc2: Linear,
        activation: CondActivation,
    },
    Multiplier {
        depth: Linear,
        embedding: Linear,
    },
    Naive,
    RgbOnly,
    WeightedSum {
        depth: Linear,
        embedding: Linear,
        gate: Linear,
    },
    HealthConditional {
        fc1: Linear,
        fc2: Linear,
        activation: CondActivation,
        consts: Box<HealthConsts>,
    },
}

/// A fusion head: one of [`FusionMode`] plus its control layers.
#[derive(Debug, Clone)]
pub struct FusionHead {
    head: Head,
    control: Control,
    /// (depth, embedding) standardisation, when configured.
    standardise: Option<(Standardise, Standardise)>,
    /// The certainty net (`certainty = true`).
    certainty: Option<Control>,
    depth_dim: usize,
    embedding_dim: usize,
}

impl FusionHead {
    /// Builds the head. Tensor names: `control.fc{1,2}.*` always, plus
    /// `conditional.fc{1,2}.*` (conditional), `multiplier.{depth,embedding}.*`
    /// (multiplier), `project.{depth,embedding}.*` and `gate.*` (weighted-sum),
    /// and `standardise.{depth,embedding}.{mean,std}` with `standardise`.
    pub fn new(cfg: &FusionConfig, vb: VarBuilder) -> Result<Self> {
        let sizes = [
            ("depth_dim", cfg.depth_dim),
            ("embedding_dim", cfg.embedding_dim),
            ("control_hidden", cfg.control_hidden),
            ("cond_hidden", cfg.cond_hidden),
            ("cond_size", cfg.cond_size),
            ("projection_dim", cfg.projection_dim),
        ];
        if let Some((name, _)) = sizes.iter().find(|(_, v)| *v == 0) {
            bail!("fusion head: {name} must be positive")
        }
        let f = cfg.depth_dim + cfg.embedding_dim;
        let (head, control_in) = match cfg.mode {
            FusionMode::Conditional => {
                let c = vb.pp("conditional");
                let head = Head::Conditional {
                    fc1: linear(f, cfg.cond_hidden, c.pp("fc1"))?,
                    fc2: linear(cfg.cond_hidden, cfg.cond_size, c.pp("fc2"))?,
                    activation: cfg.cond_activation,
                };
                (head, f + cfg.cond_size)
            }
            FusionMode::Multiplier => {
                let m = vb.pp("multiplier");
                let head = Head::Multiplier {
                    depth: linear(cfg.depth_dim, 1, m.pp("depth"))?,
                    embedding: linear(cfg.embedding_dim, 1, m.pp("embedding"))?,
                };
                (head, f)
            }
            FusionMode::Naive => (Head::Naive, f),
            FusionMode::RgbOnly => (Head::RgbOnly, cfg.embedding_dim),
            FusionMode::WeightedSum => {
                let p = vb.pp("project");
                let head = Head::WeightedSum {
                    depth: linear(cfg.depth_dim, cfg.projection_dim, p.pp("depth"))?,
                    embedding: linear(cfg.embedding_dim, cfg.projection_dim, p.pp("embedding"))?,
                    gate: linear(2 * cfg.projection_dim, 2, vb.pp("gate"))?,
                };
                (head, cfg.projection_dim)
            }
            FusionMode::HealthConditional => {
                let c = vb.pp("conditional");
                let head = Head::HealthConditional {
                    fc1: linear(f + health::N_SIGNALS, cfg.cond_hidden, c.pp("fc1"))?,
                    fc2: linear(cfg.cond_hidden, cfg.cond_size, c.pp("fc2"))?,
                    activation: cfg.cond_activation,
                    consts: Box::new(HealthConsts::new(cfg, vb.pp(HEALTH_PREFIX))?),
                };
                (head, f + cfg.cond_size)
            }
        };
        let certainty_in = control_in
            + if cfg.mode == FusionMode::HealthConditional {
                health::N_SIGNALS
            } else {
                0
            };
        let certainty = if cfg.certainty {
            Some(Control::new(
                certainty_in,
                cfg.control_hidden,
                vb.pp("certainty"),
            )?)
        } else {
            None
        };
        let standardise = if cfg.standardise {
            let st = vb.pp(STATS_PREFIX);
            Some((
                Standardise::new(cfg.depth_dim, st.pp("depth"))?,
                Standardise::new(cfg.embedding_dim, st.pp("embedding"))?,
            ))
        } else {
            None
        };
        Ok(Self {
            head,
            control: Control::new(control_in, cfg.control_hidden, vb.pp("control"))?,
            standardise,
            certainty,
            depth_dim: cfg.depth_dim,
            embedding_dim: cfg.embedding_dim,
        })
    }

    /// The head with its trained weights detached: the same function of the
    /// same storage (the optimiser's in-place updates reach it), but a
    /// forward through it records no autograd graph, so validation pays for
    /// no graph nodes it never differentiates. Same bits as [`Self::forward`].
    pub fn detached(&self) -> Self {
        let head = match &self.head {
            Head::Conditional {
                fc1,
                fc2,
                activation,
            } => Head::Conditional {
                fc1: detached(fc1),
                fc2: detached(fc2),
                activation: *activation,
            },
            Head::Multiplier { depth, embedding } => Head::Multiplier {
                depth: detached(depth),
                embedding: detached(embedding),
            },
            Head::Naive => Head::Naive,
            Head::RgbOnly => Head::RgbOnly,
            Head::WeightedSum {
                depth,
                embedding,
                gate,
            } => Head::WeightedSum {
                depth: detached(depth),
                embedding: detached(embedding),
                gate: detached(gate),
            },
            Head::HealthConditional {
                fc1,
                fc2,
                activation,
                consts,
            } => Head::HealthConditional {
                fc1: detached(fc1),
                fc2: detached(fc2),
                activation: *activation,
                consts: consts.clone(),
            },
        };
        Self {
            head,
            control: self.control.detached(),
            standardise: self.standardise.clone(),
            certainty: self.certainty.as_ref().map(Control::detached),
            depth_dim: self.depth_dim,
            embedding_dim: self.embedding_dim,
        }
    }

    /// Sets the standardisation constants in `varmap` (the head's own, from
    /// which it was built). Standard deviations must be positive.
    pub fn set_input_stats(&self, varmap: &VarMap, stats: &InputStats) -> Result<()> {
        if self.standardise.is_none() {
            bail!("fusion head: built with standardise = false")
        }
        let parts = [
            ("depth", &stats.depth_mean, &stats.depth_std, self.depth_dim),
            (
                "embedding",
                &stats.embedding_mean,
                &stats.embedding_std,
                self.embedding_dim,
            ),
        ];
        let data = lock_constants(varmap)?;
        for (name, mean, std, dim) in parts {
            if mean.len() != dim || std.len() != dim {
                bail!("fusion head: {name} statistics must have {dim} entries")
            }
            if let Some(s) = std.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
                bail!("fusion head: {name} standard deviation {s} is not positive")
            }
            for (what, values) in [("mean", mean), ("std", std)] {
                let key = format!("{STATS_PREFIX}.{name}.{what}");
                let var = constant_var(&data, &key)?;
                var.set(&Tensor::from_slice(values, dim, var.device())?)?;
            }
        }
        Ok(())
    }

    /// Sets a health head's constants in `varmap` (the head's own).
    pub fn set_health_fit(&self, varmap: &VarMap, fit: &HealthFit) -> Result<()> {
        if !self.needs_probes() {
            bail!("fusion head: only a health-conditional head has health constants")
        }
        let data = lock_constants(varmap)?;
        let n = health::N_SIGNALS;
        let (de, dd) = (self.embedding_dim, self.depth_dim);
        let na = health::APPEARANCE_DIM;
        let parts: [(&str, &[f32], Vec<usize>); 12] = [
            ("embedding.mean", &fit.embedding.mean, vec![de]),
            (
                "embedding.precision",
                &fit.embedding.precision,
                vec![de, de],
            ),
            ("appearance.mean", &fit.appearance.mean, vec![na]),
            (
                "appearance.precision",
                &fit.appearance.precision,
                vec![na, na],
            ),
            ("depth.mean", &fit.depth.mean, vec![dd]),
            ("depth.precision", &fit.depth.precision, vec![dd, dd]),
            ("cross.weight", &fit.cross.weight, vec![dd, de]),
            ("cross.bias", &fit.cross.bias, vec![dd]),
            ("cross.mean", &fit.cross.residual.mean, vec![dd]),
            (
                "cross.precision",
                &fit.cross.residual.precision,
                vec![dd, dd],
            ),
            ("signals.mean", &fit.signals.mean, vec![n]),
            ("signals.std", &fit.signals.std, vec![n]),
        ];
        for (name, values, shape) in parts {
            let key = format!("{HEALTH_PREFIX}.{name}");
            let var = constant_var(&data, &key)?;
            var.set(&Tensor::from_slice(values, shape.as_slice(), var.device())?)?;
        }
        Ok(())
    }

    /// Sets a gated health head's gate constants in `varmap` (the head's own).
    pub fn set_gate(&self, varmap: &VarMap, fit: &health::GateFit) -> Result<()> {
        if !self.has_gate() {
            bail!("fusion head: only a health-conditional head with gate_false_alarm has a gate")
        }
        let data = lock_constants(varmap)?;
        let parts: [(&str, &[f32]); 11] = [
            ("depth.threshold", &[fit.depth_threshold]),
            ("rgb.threshold", &[fit.rgb_threshold]),
            ("depth.median", &[fit.depth_median]),
            ("rgb.median", &[fit.rgb_median]),
            ("depth.blank_score", &[fit.depth_blank_score]),
            ("rgb.blank_score", &[fit.rgb_blank_score]),
            ("prior_steer", &[fit.prior_steer]),
            ("depth.blank_features", &fit.blank_depth),
            ("depth.blank_probes", &fit.blank_depth_probes),
            ("rgb.blank_embedding", &fit.blank_embedding),
            ("rgb.blank_probes", &fit.blank_rgb_probes),
        ];
        for (name, values) in parts {
            let key = format!("{HEALTH_PREFIX}.gate.{name}");
            let var = constant_var(&data, &key)?;
            if var.elem_count() != values.len() {
                bail!("fusion head: {key} needs {} values", var.elem_count())
            }
            var.set(&Tensor::from_slice(values, values.len(), var.device())?)?;
        }
        Ok(())
    }

    /// The depth-net fallback's control layers (`gate_fallback = "depth-net"`).
    fn fallback(&self) -> Option<&Control> {
        match &self.head {
            Head::HealthConditional { consts, .. } => {
                consts.gate.as_ref().and_then(|g| g.fallback.as_ref())
            }
            _ => None,
        }
    }

    /// Whether a gated RGB sensor hands the frame to the depth net's control.
    pub fn has_depth_net_fallback(&self) -> bool {
        self.fallback().is_some()
    }

    /// Sets the depth-net fallback in `varmap` (the head's own) from the depth
    /// net's control tensors `control.fc{1,2}.{weight,bias}` (depth-train's
    /// names, [`crate::models::DepthNet::control_tensors`]).
    pub fn set_gate_fallback(&self, varmap: &VarMap, control: &[(String, Tensor)]) -> Result<()> {
        if self.fallback().is_none() {
            bail!("fusion head: only a gated health head with gate_fallback = \"depth-net\" has a fallback")
        }
        let data = lock_constants(varmap)?;
        for name in FALLBACK_TENSORS {
            let key = format!("{HEALTH_PREFIX}.gate.{name}");
            let want = name.replacen("fallback.", "control.", 1);
            let Some((_, t)) = control.iter().find(|(n, _)| *n == want) else {
                bail!("fusion head: the depth net has no {want}")
            };
            let var = constant_var(&data, &key)?;
            if var.dims() != t.dims() {
                bail!(
                    "fusion head: {key} is {:?} but the depth net's {want} is {:?}",
                    var.dims(),
                    t.dims()
                )
            }
            var.set(t)?;
        }
        Ok(())
    }

    /// Whether the head has a health gate.
    pub fn has_gate(&self) -> bool {
        matches!(&self.head, Head::HealthConditional { consts, .. } if consts.gate.is_some())
    }

    /// A health head's `[B, 2]` gate scores (depth, RGB) of raw inputs and
    /// probes `[B, 99]`, before any gating (fusion-train fits the thresholds
    /// on them).
    pub fn gate_scores(
        &self,
        depth: &Tensor,
        embedding: &Tensor,
        probes: &Tensor,
    ) -> Result<Tensor> {
        match &self.head {
            Head::HealthConditional { consts, .. } => consts.gate_scores(depth, embedding, probes),
            _ => bail!("fusion head: only a health-conditional head has gate scores"),
        }
    }

    /// Whether the head needs the producers' probes (`health-conditional`).
    pub fn needs_probes(&self) -> bool {
        matches!(self.head, Head::HealthConditional { .. })
    }

    /// Whether the head predicts a scale (`certainty = true`).
    pub fn has_certainty(&self) -> bool {
        self.certainty.is_some()
    }

    /// One training step of a `conditional` or `health-conditional` head
    /// without candle's autograd ([`crate::ops::fusion_step`]): the batch's
    /// loss (Huber of the steer, plus the Laplace NLL with certainty) and
    /// each trained variable's gradient, paired with the variable's tensor.
    /// The same function and gradients as [`Self::forward_with_probes`] and
    /// `backward` (to float rounding); `None` for the other modes. With
    /// `with_grads = false` the losses alone (validation; `grads` empty).
    /// [`Self::fused_inputs`] then [`Self::fused_step_on`].
    pub fn fused_step(
        &self,
        depth: &Tensor,
        embedding: &Tensor,
        probes: Option<&Tensor>,
        target: &[f32],
        with_grads: bool,
    ) -> Result<Option<FusedStep>> {
        match self.fused_inputs(depth, embedding, probes)? {
            Some(inputs) => Ok(Some(self.fused_step_on(&inputs, target, with_grads)?)),
            None => Ok(None),
        }
    }

    /// Whether the head's mode has a fused step (`conditional`,
    /// `health-conditional`).
    pub fn has_fused_step(&self) -> bool {
        matches!(
            self.head,
            Head::Conditional { .. } | Head::HealthConditional { .. }
        )
    }

    /// The part of [`Self::fused_step`] that no trained variable reads (the
    /// gate, the standardisation, the health signals, the fallback rows), as
    /// plain rows: computed once, a batch can be stepped on many times (the
    /// validation batches of every epoch; `None` for the other modes).
    pub fn fused_inputs(
        &self,
        depth: &Tensor,
        embedding: &Tensor,
        probes: Option<&Tensor>,
    ) -> Result<Option<FusedInputs>> {
        if self.blend_weight()?.is_some() {
            // Training fits the fused path; the blend is set after it.
            bail!("fusion head: the fused step trains the fused path alone, but this head's path blend is fitted")
        }
        if !self.has_fused_step() {
            return Ok(None);
        }
        let (b, nd) = depth.dims2()?;
        let (be, ne) = embedding.dims2()?;
        if nd != self.depth_dim || ne != self.embedding_dim || b != be {
            bail!(
                "fusion head: expected depth [B, {}] and embedding [B, {}], got {:?} and {:?}",
                self.depth_dim,
                self.embedding_dim,
                depth.dims(),
                embedding.dims()
            )
        }
        // The constant part of the forward (gate, standardisation, health
        // signals) through candle: nothing in it is trained, so it records
        // no graph.
        let (mut d, mut e, mut gated) = (depth.clone(), embedding.clone(), None);
        let mut h = None;
        if let Head::HealthConditional { consts, .. } = &self.head {
            let Some(probes) = probes else {
                bail!("fusion head: a health-conditional head needs the producers' probes")
            };
            let mut q = probes.clone();
            if let Some(g) = &consts.gate {
                let x = consts.apply_gate(g, depth, embedding, probes)?;
                (d, e, q) = (x.depth.clone(), x.embedding.clone(), x.probes.clone());
                gated = Some(x);
            }
            let signals = consts.signals(&d, &e, &q)?;
            h = Some(
                signals
                    .clamp(-health::CLIP, health::CLIP)?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
            );
        }
        let (ds, es) = match &self.standardise {
            Some((sd, se)) => (sd.forward(&d)?, se.forward(&e)?),
            None => (d, e),
        };
        let features = Tensor::cat(&[&ds, &es], 1)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        // Rows the head does not steer (none of them trains it): the depth
        // net's for a replaced RGB, the prior's for a frame with no sensor
        // to trust; as `forward_inner` does.
        let fallback = match &gated {
            Some(x) => {
                let b1 = (b, 1);
                let (mut mask, mut steer) = (x.untrusted.clone(), x.prior.broadcast_as(b1)?);
                if let Some(fb) = self.fallback() {
                    steer = x.rgb_replaced.where_cond(&fb.forward(depth)?, &steer)?;
                    mask = mask.maximum(&x.rgb_replaced)?;
                }
                steer = x.with_prior(&steer)?;
                Some((
                    mask.flatten_all()?.to_vec1::<u8>()?,
                    steer.contiguous()?.flatten_all()?.to_vec1::<f32>()?,
                ))
            }
            _ => None,
        };
        Ok(Some(FusedInputs {
            rows: b,
            features,
            health: h,
            fallback,
        }))
    }

    /// [`Self::fused_step`] on its constant part `inputs`
    /// ([`Self::fused_inputs`] of this head) and the rows' `target`s.
    pub fn fused_step_on(
        &self,
        inputs: &FusedInputs,
        target: &[f32],
        with_grads: bool,
    ) -> Result<FusedStep> {
        use crate::ops::fusion_step::{step, Dense, StepInputs, StepWeights};
        let (fc1, fc2, activation) = match &self.head {
            Head::Conditional {
                fc1,
                fc2,
                activation,
            }
            | Head::HealthConditional {
                fc1,
                fc2,
                activation,
                ..
            } => (fc1, fc2, *activation),
            _ => bail!("fusion head: only a conditional head has a fused step"),
        };
        let b = inputs.rows;
        if target.len() != b {
            bail!("fusion head: {b} rows but {} targets", target.len())
        }
        let FusedInputs {
            features,
            health: h,
            fallback,
            ..
        } = inputs;
        // The trained weights, read in place.
        let mut layers = vec![fc1, fc2, &self.control.fc1, &self.control.fc2];
        if let Some(cert) = &self.certainty {
            layers.extend([&cert.fc1, &cert.fc2]);
        }
        let mut tensors = Vec::with_capacity(2 * layers.len());
        for l in &layers {
            let Some(bias) = l.bias() else {
                bail!("fusion head: a layer without bias")
            };
            tensors.push(l.weight().contiguous()?);
            tensors.push(bias.contiguous()?);
        }
        let refs: Vec<&Tensor> = tensors.iter().collect();
        let grads = crate::ops::cpu::with_f32_slices(&refs, "fusion step", |s| -> Result<_> {
            let dense = |k: usize| -> Result<Dense> {
                let (out, inp) = tensors[2 * k].dims2()?;
                Ok(Dense {
                    w: s[2 * k],
                    b: s[2 * k + 1],
                    inp,
                    out,
                })
            };
            let weights = StepWeights {
                cond1: dense(0)?,
                cond2: dense(1)?,
                tanh: activation == CondActivation::Tanh,
                control1: dense(2)?,
                control2: dense(3)?,
                certainty: match self.certainty {
                    Some(_) => Some((dense(4)?, dense(5)?)),
                    None => None,
                },
                log_scale_range: (LOG_SCALE_RANGE.0 as f32, LOG_SCALE_RANGE.1 as f32),
            };
            let inputs = StepInputs {
                rows: b,
                features,
                health: h.as_deref(),
                fallback: fallback.as_ref().map(|(m, s)| (m.as_slice(), s.as_slice())),
                target,
            };
            Ok(step(&weights, &inputs, with_grads))
        })??;
        let (loss, huber, nll) = (grads.loss, grads.huber, grads.nll);
        if !grads.with_grads {
            return Ok(FusedStep {
                loss,
                huber,
                nll,
                grads: Vec::new(),
            });
        }
        let mut parts = vec![grads.cond1, grads.cond2, grads.control1, grads.control2];
        if let Some((g1, g2)) = grads.certainty {
            parts.extend([g1, g2]);
        }
        let mut out = Vec::with_capacity(2 * parts.len());
        for (l, g) in layers.iter().zip(parts) {
            let w = l.weight();
            out.push((w.clone(), Tensor::from_vec(g.w, w.shape(), w.device())?));
            if let Some(bias) = l.bias() {
                out.push((
                    bias.clone(),
                    Tensor::from_vec(g.b, bias.shape(), bias.device())?,
                ));
            }
        }
        Ok(FusedStep {
            loss,
            huber,
            nll,
            grads: out,
        })
    }

    /// Steering only: `([B, 5], [B, 64]) -> [B, 1]`.
    pub fn forward(&self, depth: &Tensor, embedding: &Tensor) -> Result<Tensor> {
        Ok(self.forward_with_aux(depth, embedding)?.steer)
    }

    /// Steering plus multipliers / conditional vector.
    pub fn forward_with_aux(&self, depth: &Tensor, embedding: &Tensor) -> Result<FusionOutput> {
        self.forward_with_probes(depth, embedding, None)
    }

    /// Steering plus every auxiliary output; `probes` `[B, 99]` (seg
    /// entropy, appearance statistics, depth invalid and far fractions;
    /// `features::bank::rgb_probes`) are needed by a
    /// `health-conditional` head and ignored by the others.
    pub fn forward_with_probes(
        &self,
        depth: &Tensor,
        embedding: &Tensor,
        probes: Option<&Tensor>,
    ) -> Result<FusionOutput> {
        let (mut out, control_input, rgb_path) = self.forward_inner(depth, embedding, probes)?;
        if let Some(cert) = &self.certainty {
            let log_scale = |x: &Tensor, h: Option<&Tensor>| -> Result<Tensor> {
                let x = match h {
                    Some(h) => Tensor::cat(&[x, &h.clamp(-health::CLIP, health::CLIP)?], 1)?,
                    None => x.clone(),
                };
                let (lo, hi) = LOG_SCALE_RANGE;
                cert.forward(&x.detach())?.clamp(lo, hi)
            };
            let mut ls = log_scale(&control_input, out.health.as_ref())?;
            if let Some(p) = &rgb_path {
                // The blend's scale is the paths' scales blended alike (the
                // scale of w X + (1 - w) Y for perfectly dependent errors):
                // never below the smaller one's, never above the larger.
                let ls_rgb = log_scale(&p.control_input, Some(&p.health))?;
                ls = p.blend_log_scale(&ls, &ls_rgb)?;
            }
            out.log_scale = Some(ls);
        }
        Ok(out)
    }

    /// The fused weight `w` of the path blend, when the head has one and it
    /// is fitted below 1 (before fitting, and for a head without a blend,
    /// the fused path steers alone).
    fn blend_weight(&self) -> Result<Option<&Tensor>> {
        let Head::HealthConditional { consts, .. } = &self.head else {
            return Ok(None);
        };
        match consts.gate.as_ref().and_then(|g| g.fused_weight.as_ref()) {
            Some(w) if w.to_vec1::<f32>()?[0] != 1.0 => Ok(Some(w)),
            _ => Ok(None),
        }
    }

    /// Whether the head blends its fused and RGB paths (`path_blend`).
    pub fn has_path_blend(&self) -> bool {
        matches!(&self.head, Head::HealthConditional { consts, .. }
            if consts.gate.as_ref().is_some_and(|g| g.fused_weight.is_some()))
    }

    /// Sets the path blend's fused weight `w` (in [0, 1]) in `varmap` (the
    /// head's own).
    pub fn set_fused_weight(&self, varmap: &VarMap, w: f32) -> Result<()> {
        if !self.has_path_blend() {
            bail!("fusion head: only a gated health head with path_blend has a fused weight")
        }
        if !(0.0..=1.0).contains(&w) {
            bail!("fusion head: fused weight {w} is not in [0, 1]")
        }
        let key = format!("{HEALTH_PREFIX}.gate.{FUSED_WEIGHT_TENSOR}");
        let data = lock_constants(varmap)?;
        let var = constant_var(&data, &key)?;
        var.set(&Tensor::from_slice(&[w], 1, var.device())?)
    }

    fn forward_inner(
        &self,
        depth: &Tensor,
        embedding: &Tensor,
        probes: Option<&Tensor>,
    ) -> Result<(FusionOutput, Tensor, Option<RgbPath>)> {
        let (b, nd) = depth.dims2()?;
        let (be, ne) = embedding.dims2()?;
        if nd != self.depth_dim || ne != self.embedding_dim || b != be {
            bail!(
                "fusion head: expected depth [B, {}] and embedding [B, {}], got {:?} and {:?}",
                self.depth_dim,
                self.embedding_dim,
                depth.dims(),
                embedding.dims()
            )
        }
        let ungated_depth = depth;
        // The health gate first: a gated sensor's raw input becomes the
        // blank one, and everything below sees only that.
        let gated_batch;
        let (depth, embedding, probes, gated) = match (&self.head, probes) {
            (Head::HealthConditional { consts, .. }, Some(q)) => match &consts.gate {
                Some(g) => {
                    gated_batch = consts.apply_gate(g, depth, embedding, q)?;
                    let x = &gated_batch;
                    (&x.depth, &x.embedding, Some(&x.probes), Some(x))
                }
                None => (depth, embedding, probes, None),
            },
            _ => (depth, embedding, probes, None),
        };
        let gate = gated.map(|x| x.margin.clone());
        let prior_rows = gated
            .map(|x| x.untrusted.to_dtype(DType::F32))
            .transpose()?;
        let rgb_replaced = gated.map(|x| &x.rgb_replaced);
        let (raw_depth, raw_embedding) = (depth, embedding);
        let (depth, embedding) = match &self.standardise {
            Some((sd, se)) => (&sd.forward(depth)?, &se.forward(embedding)?),
            None => (depth, embedding),
        };
        let (mut multipliers, mut conditional, mut health) = (None, None, None);
        let x = match &self.head {
            Head::Conditional {
                fc1,
                fc2,
                activation,
            } => {
                let f = Tensor::cat(&[depth, embedding], 1)?; // [B, 5] ++ [B, 64] -> [B, 69]
                let c = conditional_vector(fc1, fc2, *activation, &f)?; // [B, 69] -> [B, S]
                let x = Tensor::cat(&[&f, &c], 1)?; // -> [B, 69 + S]
                conditional = Some(c);
                x
            }
            Head::HealthConditional {
                fc1,
                fc2,
                activation,
                consts,
            } => {
                let Some(q) = probes else {
                    bail!("fusion head: a health-conditional head needs the producers' probes")
                };
                let h = consts.signals(raw_depth, raw_embedding, q)?; // [B, 7]
                let f = Tensor::cat(&[depth, embedding], 1)?; // [B, 69]
                let hc = h.clamp(-health::CLIP, health::CLIP)?;
                let fh = Tensor::cat(&[&f, &hc], 1)?; // [B, 76]
                let c = conditional_vector(fc1, fc2, *activation, &fh)?; // [B, S]
                let x = Tensor::cat(&[&f, &c], 1)?; // -> [B, 69 + S]
                conditional = Some(c);
                health = Some(h);
                x
            }
            Head::Multiplier {
                depth: lin_d,
                embedding: lin_e,
            } => {
                let m_d = lin_d.forward(depth)?.tanh()?; // [B, 5] -> [B, 1]
                let m_e = lin_e.forward(embedding)?.tanh()?; // [B, 64] -> [B, 1]
                let wd = depth.broadcast_mul(&m_d)?; // [B, 5]
                let we = embedding.broadcast_mul(&m_e)?; // [B, 64]
                multipliers = Some(Tensor::cat(&[&m_d, &m_e], 1)?); // [B, 2]
                Tensor::cat(&[&wd, &we], 1)? // -> [B, 69]
            }
            Head::RgbOnly => embedding.clone(), // [B, 64]
            Head::Naive => Tensor::cat(&[depth, embedding], 1)?, // -> [B, 69]
            Head::WeightedSum {
                depth: lin_d,
                embedding: lin_e,
                gate,
            } => {
                let p_d = lin_d.forward(depth)?.relu()?; // [B, 5] -> [B, P]
                let p_e = lin_e.forward(embedding)?.relu()?; // [B, 64] -> [B, P]
                let g = gate.forward(&Tensor::cat(&[&p_d, &p_e], 1)?)?; // [B, 2P] -> [B, 2]
                let g = candle_nn::ops::softmax_last_dim(&g)?;
                let w_d = g.narrow(D::Minus1, 0, 1)?; // [B, 1]
                let w_e = g.narrow(D::Minus1, 1, 1)?; // [B, 1]
                multipliers = Some(g);
                (p_d.broadcast_mul(&w_d)? + p_e.broadcast_mul(&w_e)?)? // [B, P]
            }
        };
        let mut steer = self.control.forward(&x)?; // -> [B, 1]
        let mut rgb_path = None;
        if let (Some(w), Some(q), Some(x)) = (self.blend_weight()?, probes, gated) {
            // The path blend: the same head on the same (gated) frame with
            // its depth input blanked, as blank-depth training showed it, and
            // the two steers mixed by the fitted weight. Only a frame with
            // neither sensor replaced blends: one whose depth is gated is on
            // its RGB path already (and a blend of two equal values could
            // move its last bit), one whose RGB is gated steers without it.
            let kept = x.depth_replaced.maximum(&x.rgb_replaced)?;
            let p = self.rgb_path(raw_embedding, embedding, q, w, kept)?;
            steer = p.blend(&steer, &self.control.forward(&p.control_input)?)?;
            rgb_path = Some(p);
        }
        if let (Some(fallback), Some(rgb_gated)) = (self.fallback(), rgb_replaced) {
            // A frame whose RGB is replaced steers by the depth net's control
            // on its own depth features, also when its depth is gated too and
            // the double-failure rule found depth the less anomalous sensor
            // (the head would then see two blank inputs: a constant that
            // ignores the road). A frame with only its depth gated, or both
            // gated and RGB the less anomalous, keeps the head's output on
            // its RGB path (there is no RGB-only model besides the head).
            // The raw depth features, not the gate's blank replacement.
            let depth_net = fallback.forward(ungated_depth)?; // [B, 5] -> [B, 1]
            steer = rgb_gated.where_cond(&depth_net, &steer)?;
        }
        if let Some(x) = gated {
            // Both sensors gated and even the less anomalous one as far out as
            // a dead sensor: neither is trusted, the frame steers the prior
            // (docs/models.md, "The double-failure rule").
            steer = x.with_prior(&steer)?;
        }
        let out = FusionOutput {
            steer,
            multipliers,
            conditional,
            health,
            log_scale: None,
            gate,
            prior: prior_rows,
        };
        Ok((out, x, rgb_path))
    }

    /// The control input and health signals of a health head's RGB path:
    /// raw embedding `raw_e` (`e` standardised) and probes `q` of the gated
    /// frame, with its depth features and depth probes replaced by the
    /// gate's blank input.
    fn rgb_path(
        &self,
        raw_e: &Tensor,
        e: &Tensor,
        q: &Tensor,
        w: &Tensor,
        kept: Tensor,
    ) -> Result<RgbPath> {
        let Head::HealthConditional {
            fc1,
            fc2,
            activation,
            consts,
        } = &self.head
        else {
            bail!("fusion head: only a health-conditional head has an RGB path")
        };
        let Some(g) = &consts.gate else {
            bail!("fusion head: the RGB path replaces depth by the gate's blank input")
        };
        let b = raw_e.dim(0)?;
        let rows = |row: &Tensor, n: usize| row.unsqueeze(0)?.broadcast_as((b, n))?.contiguous();
        let d = rows(&g.blank_depth, self.depth_dim)?; // [B, 5]
        let np = health::RGB_PROBES;
        let q = Tensor::cat(
            &[
                &q.narrow(1, 0, np)?,
                &rows(&g.blank_depth_probes, health::DEPTH_PROBES)?,
            ],
            1,
        )?; // [B, 99]
        let h = consts.signals(&d, raw_e, &q)?; // [B, 7]
        let ds = match &self.standardise {
            Some((sd, _)) => sd.forward(&d)?,
            None => d,
        };
        let f = Tensor::cat(&[&ds, e], 1)?; // [B, 69]
        let fh = Tensor::cat(&[&f, &h.clamp(-health::CLIP, health::CLIP)?], 1)?; // [B, 76]
        let c = conditional_vector(fc1, fc2, *activation, &fh)?; // [B, S]
        Ok(RgbPath {
            control_input: Tensor::cat(&[&f, &c], 1)?,
            health: h,
            weight: w.clone(),
            kept,
        })
    }
}

/// A health head's RGB path in the path blend ([`FusionHead::rgb_path`]).
struct RgbPath {
    /// `[B, 69 + S]`: the control's input.
    control_input: Tensor,
    /// `[B, 7]`: the health signals it saw (unclamped).
    health: Tensor,
    /// `[1]`: the fused path's weight `w`.
    weight: Tensor,
    /// u8 `[B, 1]`: rows the blend leaves on the fused path's output (a
    /// sensor replaced by the gate).
    kept: Tensor,
}

impl RgbPath {
    /// `w * fused + (1 - w) * rgb` `[B, 1]`, `fused` itself on the kept rows.
    fn blend(&self, fused: &Tensor, rgb: &Tensor) -> Result<Tensor> {
        let w = &self.weight;
        let mixed = (fused.broadcast_mul(w)? + rgb.broadcast_mul(&w.affine(-1.0, 1.0)?)?)?;
        self.kept.where_cond(fused, &mixed)
    }

    /// `log(w * exp(fused) + (1 - w) * exp(rgb))`, as [`Self::blend`].
    fn blend_log_scale(&self, fused: &Tensor, rgb: &Tensor) -> Result<Tensor> {
        let w = &self.weight;
        let mixed = (fused.exp()?.broadcast_mul(w)?
            + rgb.exp()?.broadcast_mul(&w.affine(-1.0, 1.0)?)?)?
        .log()?;
        self.kept.where_cond(fused, &mixed)
    }
}

/// `C = act(fc2(ReLU(fc1(x))))`.
fn conditional_vector(
    fc1: &Linear,
    fc2: &Linear,
    activation: CondActivation,
    x: &Tensor,
) -> Result<Tensor> {
    let c = fc2.forward(&fc1.forward(x)?.relu()?)?; // [B, in] -> [B, H] -> [B, S]
    match activation {
        CondActivation::Tanh => c.tanh(),
        CondActivation::None => Ok(c),
    }
}
