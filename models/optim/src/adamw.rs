//! AdamW with inspectable moments, so a checkpoint can resume training exactly.
//!
//! The update is candle_nn::AdamW's; the differences are decoupled weight decay only where
//! the trainer says (matrices by default, as in nanoGPT), a per-step learning rate and
//! gradient scale, and access to the moment tensors.

use std::collections::HashMap;

use anyhow::{bail, Result};
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

/// AdamW hyper-parameters (the learning rate comes per step from the schedule).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay of the parameters that decay (see [`AdamW::with_decay`]).
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self { beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.1 }
    }
}

struct Param {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
    decay: bool,
}

/// AdamW over every variable of a VarMap (sorted by name).
pub struct AdamW {
    params: Vec<Param>,
    cfg: AdamWConfig,
    step_t: usize,
}

impl AdamW {
    /// Optimises every variable in `varmap`; matrices (rank >= 2) decay.
    pub fn new(varmap: &VarMap, cfg: AdamWConfig) -> Result<Self> {
        Self::with_decay(varmap, cfg, |_, var| var.rank() >= 2)
    }

    /// Optimises every variable in `varmap`; `decays(name, var)` picks those that decay.
    pub fn with_decay(varmap: &VarMap, cfg: AdamWConfig, decays: impl Fn(&str, &Var) -> bool) -> Result<Self> {
        let mut vars: Vec<(String, Var)> = varmap
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("poisoned varmap"))?
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let params = vars
            .into_iter()
            .map(|(name, var)| {
                let zeros = var.as_tensor().zeros_like()?;
                let decay = decays(&name, &var);
                Ok(Param { name, m: zeros.clone(), v: zeros, var, decay })
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { params, cfg, step_t: 0 })
    }

    /// Updates taken so far.
    pub fn steps(&self) -> usize {
        self.step_t
    }

    /// The global L2 norm of the gradients of all optimised variables.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut sq = 0f64;
        for p in &self.params {
            if let Some(g) = grads.get(p.var.as_tensor()) {
                sq += g.sqr()?.sum_all()?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
            }
        }
        Ok(sq.sqrt())
    }

    /// One AdamW update with learning rate `lr`, gradients multiplied by `grad_scale`
    /// first (global-norm clipping).
    pub fn step(&mut self, grads: &GradStore, lr: f64, grad_scale: f64) -> Result<()> {
        self.step_t += 1;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let scale_m = 1.0 / (1.0 - b1.powi(self.step_t as i32));
        let scale_v = 1.0 / (1.0 - b2.powi(self.step_t as i32));
        for p in &mut self.params {
            let Some(g) = grads.get(p.var.as_tensor()) else { continue };
            // Gradients carry the backward graph (and through it the forward activations):
            // detached, the moments do not chain every step's graph onto the next.
            let g = if grad_scale == 1.0 { g.detach() } else { (g.detach() * grad_scale)? };
            let m = ((&p.m * b1)? + (&g * (1.0 - b1))?)?;
            let v = ((&p.v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let update = ((&m * scale_m)? / ((&v * scale_v)?.sqrt()? + self.cfg.eps)?)?;
            let decay = if p.decay { 1.0 - lr * self.cfg.weight_decay } else { 1.0 };
            let theta = ((p.var.as_tensor() * decay)? - (update * lr)?)?;
            p.var.set(&theta)?;
            p.m = m.detach();
            p.v = v.detach();
        }
        Ok(())
    }

    /// Clears the moments of rows `rows` of the (rows, ...) parameter `name`: a row whose
    /// value was replaced (a restarted code) starts again like a fresh parameter.
    pub fn reset_rows(&mut self, name: &str, rows: &[usize]) -> Result<()> {
        let Some(p) = self.params.iter_mut().find(|p| p.name == name) else {
            bail!("the optimizer has no parameter {name}");
        };
        let n = p.m.dim(0)?;
        if let Some(&r) = rows.iter().find(|&&r| r >= n) {
            bail!("row {r} of {name}, which has {n}");
        }
        let mut keep = vec![1f32; n];
        rows.iter().for_each(|&r| keep[r] = 0.0);
        let mut shape = vec![1; p.m.rank()];
        shape[0] = n;
        let keep = Tensor::from_vec(keep, shape, p.m.device())?.to_dtype(p.m.dtype())?;
        p.m = p.m.broadcast_mul(&keep)?;
        p.v = p.v.broadcast_mul(&keep)?;
        Ok(())
    }

    /// The first and second moments of parameter `name`.
    pub fn moments(&self, name: &str) -> Option<(&Tensor, &Tensor)> {
        self.params.iter().find(|p| p.name == name).map(|p| (&p.m, &p.v))
    }

    /// Whether parameter `name` decays (None: no such parameter).
    pub fn decays(&self, name: &str) -> Option<bool> {
        self.params.iter().find(|p| p.name == name).map(|p| p.decay)
    }

    /// The moments as named tensors ("m.NAME", "v.NAME").
    pub fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for p in &self.params {
            out.insert(format!("m.{}", p.name), p.m.clone());
            out.insert(format!("v.{}", p.name), p.v.clone());
        }
        out
    }

    /// Restores moments saved by [`AdamW::state`] after `steps` updates.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, steps: usize) -> Result<()> {
        for p in &mut self.params {
            for (key, slot) in [(format!("m.{}", p.name), &mut p.m), (format!("v.{}", p.name), &mut p.v)] {
                let t = state.get(&key).ok_or_else(|| anyhow::anyhow!("optimizer state lacks {key}"))?;
                if t.dims() != p.var.dims() {
                    bail!("optimizer state {key} has shape {:?}, the parameter is {:?}", t.shape(), p.var.shape());
                }
                *slot = t.to_dtype(p.var.dtype())?.to_device(p.var.device())?;
            }
        }
        if state.len() != 2 * self.params.len() {
            bail!("optimizer state has {} tensors, expected {}", state.len(), 2 * self.params.len());
        }
        self.step_t = steps;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn the_moments_hold_no_graph_after_a_step() -> Result<()> {
        // Moments that kept the backward graph would keep every step's activations alive
        // (memory grew by GBs per step before they were detached).
        // Two layers: the second's gradient is made from the first's output (an activation,
        // tracked), so candle hands it over with its graph, as for every weight in training.
        let varmap = VarMap::new();
        let w1 = varmap.get((3, 4), "w1", candle_nn::Init::Const(0.5), DType::F32, &Device::Cpu)?;
        let w2 = varmap.get((4, 2), "w2", candle_nn::Init::Const(0.25), DType::F32, &Device::Cpu)?;
        let mut opt = AdamW::new(&varmap, AdamWConfig::default())?;
        for scale in [1.0, 0.5] {
            let x = Tensor::ones((2, 3), DType::F32, &Device::Cpu)?;
            let loss = x.matmul(&w1)?.tanh()?.matmul(&w2)?.sqr()?.sum_all()?;
            let grads = loss.backward()?;
            assert!(grads.get(&w2).unwrap().track_op(), "the gradient carries its graph (else this test tests nothing)");
            opt.step(&grads, 1e-2, scale)?;
            for t in opt.state().values() {
                assert!(!t.track_op(), "a moment tracks its graph");
            }
        }
        Ok(())
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    #[test]
    fn the_update_is_candle_nn_adamw() -> Result<()> {
        let init = Tensor::new(&[[0.5f32, -1.0, 2.0], [0.1, 0.0, -0.3]], &Device::Cpu)?;
        let varmap = VarMap::new();
        varmap.get((2, 3), "w", candle_nn::Init::Const(0.0), DType::F32, &Device::Cpu)?;
        let ours_var = varmap.data().lock().unwrap()["w"].clone();
        ours_var.set(&init)?;
        let theirs_var = Var::from_tensor(&init)?;
        let mut ours = AdamW::new(&varmap, AdamWConfig { beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.1 })?;
        let params = candle_nn::ParamsAdamW { lr: 0.01, beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.1 };
        let mut theirs = candle_nn::AdamW::new(vec![theirs_var.clone()], params)?;
        use candle_nn::Optimizer;
        for step in 0..5 {
            let target = Tensor::new(&[[1f32, 2.0, 3.0], [step as f32, 0.0, 1.0]], &Device::Cpu)?;
            ours.step(&(ours_var.as_tensor() - &target)?.sqr()?.sum_all()?.backward()?, 0.01, 1.0)?;
            theirs.backward_step(&(theirs_var.as_tensor() - &target)?.sqr()?.sum_all()?)?;
            assert!(max_diff(ours_var.as_tensor(), theirs_var.as_tensor()) < 1e-7, "step {step}");
        }
        Ok(())
    }

    #[test]
    fn decay_follows_the_predicate_and_rows_reset() -> Result<()> {
        // The same step with and without weight decay: only the bias may differ, by lr * wd.
        let build = |wd: f64| -> Result<(Var, Var, AdamW)> {
            let varmap = VarMap::new();
            varmap.get((4, 2), "table", candle_nn::Init::Const(1.0), DType::F32, &Device::Cpu)?;
            varmap.get(2, "bias", candle_nn::Init::Const(1.0), DType::F32, &Device::Cpu)?;
            let opt = AdamW::with_decay(&varmap, AdamWConfig { weight_decay: wd, ..AdamWConfig::default() }, |name, _| name != "table")?;
            let data = varmap.data().lock().unwrap();
            Ok((data["table"].clone(), data["bias"].clone(), opt))
        };
        let loss = |t: &Var, b: &Var| -> Result<GradStore> { Ok((t.sqr()?.sum_all()? + b.sqr()?.sum_all()?)?.backward()?) };
        let (t0, b0, mut plain) = build(0.0)?;
        let (t1, b1, mut decayed) = build(0.5)?;
        assert_eq!((decayed.decays("table"), decayed.decays("bias"), decayed.decays("none")), (Some(false), Some(true), None));
        plain.step(&loss(&t0, &b0)?, 0.1, 1.0)?;
        decayed.step(&loss(&t1, &b1)?, 0.1, 1.0)?;
        assert_eq!(max_diff(&t0, &t1), 0.0);
        let shrink = max_diff(&b0, &b1);
        assert!((shrink - 0.1 * 0.5).abs() < 1e-6, "{shrink}");
        // Rows 1 and 3 of the table lose their moments, rows 0 and 2 keep them.
        decayed.reset_rows("table", &[1, 3])?;
        let (m, v) = decayed.moments("table").unwrap();
        for (r, (mr, vr)) in m.to_vec2::<f32>()?.iter().zip(v.to_vec2::<f32>()?).enumerate() {
            assert_eq!(mr.iter().chain(&vr).all(|&x| x == 0.0), r % 2 == 1, "row {r}");
        }
        assert!(decayed.reset_rows("table", &[4]).is_err());
        assert!(decayed.reset_rows("missing", &[0]).is_err());
        Ok(())
    }
}
