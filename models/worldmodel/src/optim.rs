//! AdamW with inspectable moments, so a checkpoint can resume training exactly.
//!
//! The update is candle_nn::AdamW's (a test checks they agree step for step); the
//! differences are decoupled weight decay only on matrices (rank >= 2: linear weights and
//! embedding tables, not norms, biases or the relative-time bias, as in nanoGPT), a
//! per-step learning rate, and access to the moment tensors.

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
    /// Decoupled weight decay of rank >= 2 parameters.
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
    /// Optimises every variable in `varmap`.
    pub fn new(varmap: &VarMap, cfg: AdamWConfig) -> Result<Self> {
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
                // Matrices decay; norms, biases and the relative-time bias table do not.
                let decay = var.rank() >= 2 && !name.ends_with("time_bias");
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
}
