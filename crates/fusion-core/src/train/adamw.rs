//! AdamW (Loshchilov & Hutter; PyTorch's `torch.optim.AdamW`) whose whole state
//! can be saved and restored, so a killed run resumes bit-identically.
//!
//! The update is candle-nn's `AdamW::step` operation for operation (and so
//! PyTorch's): `m = b1 m + (1 - b1) g`, `v = b2 v + (1 - b2) g^2`,
//! `theta = theta (1 - lr wd) - lr (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps)`.
//! Weight decay applies to every variable, biases included (PyTorch's default).
//!
//! State: the step count `t` and, per variable name, the moments `m` and `v`.
//! On disk (safetensors): tensors `m.<name>` and `v.<name>`, metadata
//! `adamw.step` and `adamw.config` (JSON).
//!
//! Frozen producers: candle has no `requires_grad`; hand this optimiser only the
//! trained model's variables (a `VarMap` of the head alone) and `.detach()` the
//! frozen outputs.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::gradients::{BatchLoss, Gradients};
use crate::data::io;
use crate::error::{one_line, Error, Result};
use crate::ops::adamw::{in_place, step_in_place, Update};

/// Optimiser settings (TOML `[optimiser]`); defaults are PyTorch's AdamW.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamWConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

impl AdamWConfig {
    /// Checks ranges; the error names the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, msg: String| {
            Err(Error::Setting {
                field: field.into(),
                msg,
            })
        };
        // The step runs in f32: a value must survive the conversion
        // (1e300 is finite as f64, infinite as f32; 1e-50 becomes 0).
        let f32_positive = |v: f64| (v as f32).is_finite() && (v as f32) > 0.0;
        if !f32_positive(self.lr) {
            return bad(
                "lr",
                format!(
                    "must be a positive number within f32 range, got {}",
                    self.lr
                ),
            );
        }
        for (field, b) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(0.0..1.0).contains(&b) {
                return bad(field, format!("must be in [0, 1), got {b}"));
            }
        }
        if !f32_positive(self.eps) {
            return bad(
                "eps",
                format!(
                    "must be a positive number within f32 range, got {}",
                    self.eps
                ),
            );
        }
        if !(self.weight_decay >= 0.0 && ((self.lr * self.weight_decay) as f32).is_finite()) {
            return bad(
                "weight_decay",
                format!("must be >= 0, got {}", self.weight_decay),
            );
        }
        Ok(())
    }
}

#[derive(Debug)]
struct Slot {
    name: String,
    var: Var,
    m: Var,
    v: Var,
}

/// AdamW over named variables.
#[derive(Debug)]
pub struct AdamW {
    slots: Vec<Slot>,
    step: u64,
    cfg: AdamWConfig,
}

impl AdamW {
    /// Optimises `vars` (name, variable); moments start at zero. Non-float
    /// variables are rejected; names must be unique.
    pub fn new(vars: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        cfg.validate()?;
        let mut vars = vars;
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        if let Some(w) = vars.windows(2).find(|w| w[0].0 == w[1].0) {
            return Err(Error::mismatch(format!(
                "adamw: variable name {} given twice",
                w[0].0
            )));
        }
        let mut slots = Vec::with_capacity(vars.len());
        for (name, var) in vars {
            if !var.dtype().is_float() {
                return Err(Error::mismatch(format!(
                    "adamw: variable {name} has non-float dtype {:?}",
                    var.dtype()
                )));
            }
            let m = Var::zeros(var.shape(), var.dtype(), var.device())?;
            let v = Var::zeros(var.shape(), var.dtype(), var.device())?;
            slots.push(Slot { name, var, m, v });
        }
        Ok(Self {
            slots,
            step: 0,
            cfg,
        })
    }

    /// Optimises every variable of `varmap`, by its name.
    pub fn from_varmap(varmap: &VarMap, cfg: AdamWConfig) -> Result<Self> {
        Self::from_varmap_where(varmap, cfg, |_| true)
    }

    /// Optimises the variables of `varmap` whose name passes `trained`
    /// (constants such as a head's input statistics stay out of it).
    pub fn from_varmap_where(
        varmap: &VarMap,
        cfg: AdamWConfig,
        trained: impl Fn(&str) -> bool,
    ) -> Result<Self> {
        let vars = varmap
            .data()
            .lock()
            .map_err(|_| Error::mismatch("VarMap lock poisoned"))?
            .iter()
            .filter(|(k, _)| trained(k))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        Self::new(vars, cfg)
    }

    pub fn config(&self) -> &AdamWConfig {
        &self.cfg
    }

    /// Steps taken so far.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    pub fn set_learning_rate(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// Names of the optimised variables, sorted.
    pub fn names(&self) -> Vec<&str> {
        self.slots.iter().map(|s| s.name.as_str()).collect()
    }

    /// One update from `grads`; variables without a gradient are left alone
    /// (their moments too), as in candle-nn.
    pub fn step(&mut self, grads: &(impl Gradients + ?Sized)) -> Result<()> {
        self.step += 1;
        let AdamWConfig {
            lr,
            beta1,
            beta2,
            eps,
            weight_decay,
        } = self.cfg;
        let t = i32::try_from(self.step).unwrap_or(i32::MAX);
        let scale_m = 1f64 / (1f64 - beta1.powi(t));
        let scale_v = 1f64 / (1f64 - beta2.powi(t));
        let lr_lambda = lr * weight_decay;
        let update = Update {
            b1: beta1 as f32,
            b1c: (1.0 - beta1) as f32,
            b2: beta2 as f32,
            b2c: (1.0 - beta2) as f32,
            scale_m: scale_m as f32,
            scale_v: scale_v as f32,
            decay: (1f64 - lr_lambda) as f32,
            eps: eps as f32,
            lr: lr as f32,
        };
        for s in &self.slots {
            let Some(g) = grads.of(s.var.as_tensor()) else {
                continue;
            };
            if in_place(&[s.var.as_tensor(), s.m.as_tensor(), s.v.as_tensor(), g]) {
                // In place, no temporaries, one pass over the four buffers.
                let (m, v) = (s.m.as_tensor(), s.v.as_tensor());
                step_in_place(update, s.var.as_tensor(), m, v, g)?;
                continue;
            }
            // Same operations, in the same order, as candle_nn::AdamW::step.
            let next_m = ((s.m.as_tensor() * beta1)? + (g * (1.0 - beta1))?)?;
            let next_v = ((s.v.as_tensor() * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let m_hat = (&next_m * scale_m)?;
            let v_hat = (&next_v * scale_v)?;
            let next_theta = (s.var.as_tensor() * (1f64 - lr_lambda))?;
            let adjusted = (m_hat / (v_hat.sqrt()? + eps)?)?;
            let next_theta = (next_theta - (adjusted * lr)?)?;
            s.m.set(&next_m)?;
            s.v.set(&next_v)?;
            s.var.set(&next_theta)?;
        }
        Ok(())
    }

    /// One update from a batch's loss: its backward then [`AdamW::step`]
    /// for a graph, the step alone for computed gradients. Returns the loss.
    pub fn apply(&mut self, loss: BatchLoss) -> Result<f32> {
        match loss {
            BatchLoss::Graph(loss) => {
                self.backward_step(&loss)?;
                Ok(loss.to_scalar::<f32>()?)
            }
            BatchLoss::Computed { loss, grads } => {
                self.step(&grads)?;
                Ok(loss)
            }
        }
    }

    /// `loss.backward()` then [`AdamW::step`].
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step(&grads)
    }

    /// A copy of the full state.
    pub fn state(&self) -> Result<AdamWState> {
        let mut moments = BTreeMap::new();
        for s in &self.slots {
            // `copy` so the snapshot does not alias the live moments.
            moments.insert(
                s.name.clone(),
                (s.m.as_tensor().copy()?, s.v.as_tensor().copy()?),
            );
        }
        Ok(AdamWState {
            step: self.step,
            config: self.cfg.clone(),
            moments,
        })
    }

    /// Restores `state` (step, config, moments). The variable names and shapes
    /// must be exactly this optimiser's.
    pub fn load_state(&mut self, state: &AdamWState) -> Result<()> {
        let ours: Vec<&str> = self.names();
        let theirs: Vec<&str> = state.moments.keys().map(String::as_str).collect();
        if ours != theirs {
            return Err(Error::mismatch(format!(
                "adamw state: variables {theirs:?} do not match the model's {ours:?}"
            )));
        }
        state.config.validate()?;
        for s in &self.slots {
            let (m, v) = &state.moments[&s.name];
            for (what, t) in [("m", m), ("v", v)] {
                if t.dims() != s.var.dims() || t.dtype() != s.var.dtype() {
                    return Err(Error::mismatch(format!(
                        "adamw state: {what}.{} is {:?} {:?}, variable is {:?} {:?}",
                        s.name,
                        t.dtype(),
                        t.dims(),
                        s.var.dtype(),
                        s.var.dims()
                    )));
                }
            }
        }
        for s in &self.slots {
            let (m, v) = &state.moments[&s.name];
            s.m.set(&m.to_device(s.var.device())?)?;
            s.v.set(&v.to_device(s.var.device())?)?;
        }
        self.step = state.step;
        self.cfg = state.config.clone();
        Ok(())
    }

    /// Saves the state to a safetensors file (atomically).
    pub fn save(&self, path: &Path) -> Result<()> {
        let state = self.state()?;
        let (tensors, metadata) = state.to_parts()?;
        io::save(path, &tensors, metadata)
    }

    /// Restores the state from a file written by [`AdamW::save`].
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let loaded = io::load(path, &Device::Cpu)?;
        let state =
            AdamWState::from_parts(&loaded.tensors, &loaded.metadata, "").map_err(|msg| {
                Error::Weights {
                    path: path.to_path_buf(),
                    msg: one_line(&msg),
                }
            })?;
        self.load_state(&state)
    }
}

/// A snapshot of an [`AdamW`]'s state.
#[derive(Debug, Clone)]
pub struct AdamWState {
    pub step: u64,
    pub config: AdamWConfig,
    /// Per variable name: (first moment m, second moment v).
    pub moments: BTreeMap<String, (Tensor, Tensor)>,
}

pub(crate) const STEP_KEY: &str = "adamw.step";
pub(crate) const CONFIG_KEY: &str = "adamw.config";

impl AdamWState {
    /// Tensors `m.<name>`, `v.<name>` and the metadata entries.
    pub(crate) fn to_parts(&self) -> Result<(BTreeMap<String, Tensor>, HashMap<String, String>)> {
        self.to_parts_prefixed("")
    }

    pub(crate) fn to_parts_prefixed(
        &self,
        prefix: &str,
    ) -> Result<(BTreeMap<String, Tensor>, HashMap<String, String>)> {
        let mut tensors = BTreeMap::new();
        for (name, (m, v)) in &self.moments {
            tensors.insert(format!("{prefix}m.{name}"), m.clone());
            tensors.insert(format!("{prefix}v.{name}"), v.clone());
        }
        let config = serde_json::to_string(&self.config)
            .map_err(|e| Error::mismatch(format!("adamw config: {e}")))?;
        let metadata = HashMap::from([
            (STEP_KEY.to_string(), self.step.to_string()),
            (CONFIG_KEY.to_string(), config),
        ]);
        Ok((tensors, metadata))
    }

    /// Inverse of `to_parts_prefixed`; tensors outside `prefix` are ignored.
    pub(crate) fn from_parts(
        tensors: &BTreeMap<String, Tensor>,
        metadata: &HashMap<String, String>,
        prefix: &str,
    ) -> std::result::Result<Self, String> {
        let step = metadata
            .get(STEP_KEY)
            .ok_or_else(|| format!("metadata `{STEP_KEY}` missing"))?
            .parse::<u64>()
            .map_err(|e| format!("metadata `{STEP_KEY}`: {e}"))?;
        let config: AdamWConfig = serde_json::from_str(
            metadata
                .get(CONFIG_KEY)
                .ok_or_else(|| format!("metadata `{CONFIG_KEY}` missing"))?,
        )
        .map_err(|e| format!("metadata `{CONFIG_KEY}`: {e}"))?;
        let mut moments = BTreeMap::new();
        let m_prefix = format!("{prefix}m.");
        for (key, m) in tensors {
            let Some(name) = key.strip_prefix(&m_prefix) else {
                continue;
            };
            let v_key = format!("{prefix}v.{name}");
            let v = tensors
                .get(&v_key)
                .ok_or_else(|| format!("tensor `{v_key}` missing (have `{key}`)"))?;
            moments.insert(name.to_string(), (m.clone(), v.clone()));
        }
        let v_prefix = format!("{prefix}v.");
        for key in tensors.keys() {
            if let Some(name) = key.strip_prefix(&v_prefix) {
                if !moments.contains_key(name) {
                    return Err(format!("tensor `{key}` has no matching `{m_prefix}{name}`"));
                }
            }
        }
        Ok(Self {
            step,
            config,
            moments,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::Optimizer;

    use crate::ops::adamw::CHUNK;

    /// A small least-squares problem: `w` [4, 3], `b` [4], 8 samples.
    fn problem(seed: u64) -> (Tensor, Tensor, Vec<f32>, Vec<f32>) {
        let mut rng = fusion_sim::Rng::new(seed);
        let mut draw = |n: usize| (0..n).map(|_| rng.normal() as f32).collect::<Vec<_>>();
        let x = Tensor::from_vec(draw(8 * 3), (8, 3), &Device::Cpu).unwrap();
        let y = Tensor::from_vec(draw(8 * 4), (8, 4), &Device::Cpu).unwrap();
        (x, y, draw(12), draw(4))
    }

    fn loss(w: &Var, b: &Var, x: &Tensor, y: &Tensor) -> Tensor {
        let pred = x
            .matmul(&w.as_tensor().t().unwrap())
            .unwrap()
            .broadcast_add(b.as_tensor())
            .unwrap();
        (pred - y).unwrap().sqr().unwrap().mean_all().unwrap()
    }

    /// The same settings for candle-nn's AdamW.
    fn candle_params(cfg: &AdamWConfig) -> candle_nn::ParamsAdamW {
        candle_nn::ParamsAdamW {
            lr: cfg.lr,
            beta1: cfg.beta1,
            beta2: cfg.beta2,
            eps: cfg.eps,
            weight_decay: cfg.weight_decay,
        }
    }

    #[test]
    fn matches_candle_adamw_bit_for_bit_over_10_steps() {
        let (x, y, w0, b0) = problem(11);
        let cfg = AdamWConfig {
            lr: 0.05,
            weight_decay: 0.1,
            ..Default::default()
        };
        let dev = Device::Cpu;
        let (w1, b1) = (
            Var::from_slice(&w0, (4, 3), &dev).unwrap(),
            Var::from_slice(&b0, 4, &dev).unwrap(),
        );
        let (w2, b2) = (
            Var::from_slice(&w0, (4, 3), &dev).unwrap(),
            Var::from_slice(&b0, 4, &dev).unwrap(),
        );
        let mut ours = AdamW::new(
            vec![("w".into(), w1.clone()), ("b".into(), b1.clone())],
            cfg.clone(),
        )
        .unwrap();
        let params = candle_params(&cfg);
        let mut theirs = candle_nn::AdamW::new(vec![w2.clone(), b2.clone()], params).unwrap();
        for _ in 0..10 {
            ours.backward_step(&loss(&w1, &b1, &x, &y)).unwrap();
            theirs.backward_step(&loss(&w2, &b2, &x, &y)).unwrap();
        }
        for (a, b) in [(&w1, &w2), (&b1, &b2)] {
            let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(a, b);
        }
        assert_eq!(ours.step_count(), 10);
    }

    #[test]
    fn large_variables_split_over_threads_match_candle_adamw_bit_for_bit() {
        // 5 chunks and a ragged tail: the in-place passes run in parallel.
        let n = 4 * CHUNK + 1234;
        let dev = Device::Cpu;
        let mut rng = fusion_sim::Rng::new(13);
        let w0: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
        let target: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
        let target = Tensor::from_vec(target, n, &dev).unwrap();
        let (w1, w2) = (
            Var::from_slice(&w0, n, &dev).unwrap(),
            Var::from_slice(&w0, n, &dev).unwrap(),
        );
        let cfg = AdamWConfig {
            lr: 0.01,
            weight_decay: 0.1,
            ..Default::default()
        };
        let mut ours = AdamW::new(vec![("w".into(), w1.clone())], cfg.clone()).unwrap();
        let params = candle_params(&cfg);
        let mut theirs = candle_nn::AdamW::new(vec![w2.clone()], params).unwrap();
        let loss = |w: &Var| {
            (w.as_tensor() - &target)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
        };
        for _ in 0..5 {
            ours.backward_step(&loss(&w1)).unwrap();
            theirs.backward_step(&loss(&w2)).unwrap();
        }
        let a = w1.as_tensor().to_vec1::<f32>().unwrap();
        let b = w2.as_tensor().to_vec1::<f32>().unwrap();
        assert!(
            a == b,
            "the parallel in-place update differs from candle-nn's"
        );
    }

    #[test]
    fn state_round_trips_through_a_file() {
        let (x, y, w0, b0) = problem(12);
        let dev = Device::Cpu;
        let w = Var::from_slice(&w0, (4, 3), &dev).unwrap();
        let b = Var::from_slice(&b0, 4, &dev).unwrap();
        let named = || {
            vec![
                ("fc.weight".to_string(), w.clone()),
                ("fc.bias".into(), b.clone()),
            ]
        };
        let mut opt = AdamW::new(named(), AdamWConfig::default()).unwrap();
        for _ in 0..3 {
            opt.backward_step(&loss(&w, &b, &x, &y)).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("adamw.safetensors");
        opt.save(&path).unwrap();
        let mut fresh = AdamW::new(named(), AdamWConfig::default()).unwrap();
        fresh.load(&path).unwrap();
        assert_eq!(fresh.step_count(), 3);
        let (a, b) = (opt.state().unwrap(), fresh.state().unwrap());
        for (name, (m, v)) in &a.moments {
            let (m2, v2) = &b.moments[name];
            for (p, q) in [(m, m2), (v, v2)] {
                let p = p.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let q = q.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert_eq!(p, q, "{name}");
            }
        }
        // A state for other variables is refused.
        let other = Var::zeros(3, DType::F32, &dev).unwrap();
        let mut wrong = AdamW::new(vec![("x".into(), other)], AdamWConfig::default()).unwrap();
        assert!(wrong.load(&path).is_err());
    }

    #[test]
    fn config_rejects_out_of_range_values() {
        let cfg = AdamWConfig {
            beta2: 1.0,
            ..Default::default()
        };
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("beta2"), "{err}");
        assert!(toml::from_str::<AdamWConfig>("lr = 0.1\nmomentum = 0.9").is_err());
        let parsed: AdamWConfig = toml::from_str("lr = 0.1").unwrap();
        assert_eq!(parsed.lr, 0.1);
        assert_eq!(parsed.beta2, 0.999);
    }
}
