//! Training step (paper sec. 3.3, eq. 7): RMS-corrupted teacher-forced inputs, clean
//! targets, AdamW with linear warm-up + cosine decay and global-norm gradient clipping.
//! Data loading and the loop are the caller's; the trainer owns model, optimizer and RNG.

use std::time::Instant;

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::WorldModelConfig;
use crate::gpt2::Gpt2Baseline;
use crate::init::seeded_var_builder;
use crate::masking::random_mask;
use crate::model::{DrivingWorld, LossParts};
use dw_optim::{AdamW, AdamWConfig, Rewarm};
use crate::tokens::check_tokens;

/// A model the trainer can optimise.
pub trait WorldModel: Clone + Sized {
    /// Architecture tag stored in checkpoints.
    const ARCH: &'static str;
    /// Builds the model (weights come from `vb`).
    fn build(cfg: &WorldModelConfig, vb: VarBuilder) -> Result<Self>;
    /// The config it was built from.
    fn config(&self) -> &WorldModelConfig;
    /// Loss of frames 1..T-1 of clean `targets` given `inputs`; `train` selects
    /// differentiable kernels.
    fn loss_parts(&self, inputs: &Tensor, targets: &Tensor, train: bool) -> Result<LossParts>;
    /// Parameters for a config, without allocating.
    fn param_count(cfg: &WorldModelConfig) -> usize;
}

impl WorldModel for DrivingWorld {
    const ARCH: &'static str = "drivingworld";
    fn build(cfg: &WorldModelConfig, vb: VarBuilder) -> Result<Self> {
        DrivingWorld::new(cfg, vb)
    }
    fn config(&self) -> &WorldModelConfig {
        DrivingWorld::config(self)
    }
    fn loss_parts(&self, inputs: &Tensor, targets: &Tensor, train: bool) -> Result<LossParts> {
        DrivingWorld::loss_parts(self, inputs, targets, train)
    }
    fn param_count(cfg: &WorldModelConfig) -> usize {
        cfg.param_count().total
    }
}

impl WorldModel for Gpt2Baseline {
    const ARCH: &'static str = "gpt2";
    fn build(cfg: &WorldModelConfig, vb: VarBuilder) -> Result<Self> {
        Gpt2Baseline::new(cfg, vb)
    }
    fn config(&self) -> &WorldModelConfig {
        Gpt2Baseline::config(self)
    }
    fn loss_parts(&self, inputs: &Tensor, targets: &Tensor, train: bool) -> Result<LossParts> {
        Gpt2Baseline::loss_parts(self, inputs, targets, train)
    }
    fn param_count(cfg: &WorldModelConfig) -> usize {
        Gpt2Baseline::param_count(cfg)
    }
}

/// Optimisation settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainConfig {
    /// Peak learning rate, reached after the warm-up.
    pub lr: f64,
    /// Floor of the cosine decay.
    pub min_lr: f64,
    /// Linear warm-up steps.
    pub warmup_steps: usize,
    /// Step at which the cosine reaches `min_lr` (held there afterwards).
    pub total_steps: usize,
    /// AdamW moments and weight decay.
    pub adamw: AdamWConfig,
    /// Clip the global gradient norm to this (0: no clipping).
    pub grad_clip: f64,
    /// Seed of the weight init and of the RMS corruption stream.
    pub seed: u64,
    /// How much more often training draws windows that turn
    /// ([`crate::TokenSplit::window_sampler`]; 0: uniform over windows).
    pub turn_weight: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self { lr: 1e-3, min_lr: 1e-4, warmup_steps: 200, total_steps: 20_000, adamw: AdamWConfig::default(), grad_clip: 1.0, seed: 1337, turn_weight: 0.0 }
    }
}

impl TrainConfig {
    /// Learning rate of (0-based) step `step`: linear warm-up, then cosine to `min_lr`.
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        if step >= self.total_steps {
            return self.min_lr;
        }
        let span = (self.total_steps - self.warmup_steps).max(1) as f64;
        let progress = (step - self.warmup_steps) as f64 / span;
        self.min_lr + 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()) * (self.lr - self.min_lr)
    }

    /// Checks the settings.
    pub fn validate(&self) -> Result<()> {
        if !(self.lr.is_finite() && self.lr > 0.0 && self.min_lr >= 0.0 && self.min_lr <= self.lr) {
            bail!("train config: need lr > 0 and 0 <= min_lr <= lr (lr {}, min_lr {})", self.lr, self.min_lr);
        }
        if !(self.grad_clip.is_finite() && self.grad_clip >= 0.0) {
            bail!("train config: grad_clip {} must be >= 0", self.grad_clip);
        }
        if !(self.turn_weight.is_finite() && self.turn_weight >= 0.0) {
            bail!("train config: turn_weight {} must be finite and >= 0", self.turn_weight);
        }
        Ok(())
    }
}

/// What one training step did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepStats {
    /// Steps completed, this one included.
    pub step: usize,
    /// Mean cross-entropy over all predicted tokens (eq. 7).
    pub loss: f64,
    /// Mean over the phi and v tokens.
    pub pose_loss: f64,
    /// Mean over the image tokens.
    pub image_loss: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Wall time of forward + backward + update.
    pub ms: f64,
    /// Input tokens (B * T * S) per second.
    pub tokens_per_s: f64,
    /// Sequences the RMS corrupted in this batch.
    pub masked_sequences: usize,
}

/// Loss without gradient on clean inputs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalStats {
    pub loss: f64,
    pub pose_loss: f64,
    pub image_loss: f64,
}

/// Model + AdamW + schedule + RMS stream.
pub struct Trainer<M: WorldModel = DrivingWorld> {
    pub(crate) model: M,
    pub(crate) varmap: VarMap,
    pub(crate) opt: AdamW,
    pub(crate) cfg: TrainConfig,
    pub(crate) step: usize,
    pub(crate) rng: ChaCha8Rng,
    /// Set after a warm start: the learning-rate ramp over fresh Adam moments.
    pub(crate) rewarm: Option<Rewarm>,
}

/// AdamW over a world model's variables: matrices decay; norms, biases and the
/// relative-time bias table do not.
pub(crate) fn new_optimizer(varmap: &VarMap, cfg: AdamWConfig) -> Result<AdamW> {
    AdamW::with_decay(varmap, cfg, |name, var| var.rank() >= 2 && !name.ends_with("time_bias"))
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

impl<M: WorldModel> Trainer<M> {
    /// A fresh model (weights from `cfg.seed`) and optimizer.
    pub fn new(model_cfg: &WorldModelConfig, cfg: TrainConfig, device: &Device) -> Result<Self> {
        model_cfg.validate()?;
        cfg.validate()?;
        let varmap = VarMap::new();
        let vb = seeded_var_builder(&varmap, cfg.seed, DType::F32, device);
        let model = M::build(model_cfg, vb)?;
        let opt = new_optimizer(&varmap, cfg.adamw)?;
        // The RMS stream is separate from the init stream.
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        rng.set_stream(1);
        Ok(Self { model, varmap, opt, cfg, step: 0, rng, rewarm: None })
    }

    /// One optimisation step on a (B, T, S) u32 batch, 2 <= T <= context_frames + 1.
    pub fn step(&mut self, tokens: &Tensor) -> Result<StepStats> {
        let start = Instant::now();
        let model_cfg = self.model.config().clone();
        let dims = check_tokens(&model_cfg, tokens, 2)?;
        let masked = random_mask(&model_cfg, &model_cfg.rms, tokens, &mut self.rng)?;
        let parts = self.model.loss_parts(&masked.inputs, tokens, true)?;
        let grads = parts.loss.backward()?;
        let grad_norm = self.opt.grad_norm(&grads)?;
        if !grad_norm.is_finite() {
            bail!("step {}: gradient norm is {grad_norm} (loss {})", self.step, scalar(&parts.loss)?);
        }
        let clip = if self.cfg.grad_clip > 0.0 && grad_norm > self.cfg.grad_clip { self.cfg.grad_clip / grad_norm } else { 1.0 };
        let lr = self.cfg.lr_at(self.step) * self.rewarm.map_or(1.0, |r| r.factor(self.step));
        self.opt.step(&grads, lr, clip)?;
        self.step += 1;
        let ms = start.elapsed().as_secs_f64() * 1e3;
        let tokens_n = (dims.b * dims.t * model_cfg.frame_tokens()) as f64;
        Ok(StepStats {
            step: self.step,
            loss: scalar(&parts.loss)?,
            pose_loss: scalar(&parts.pose_loss)?,
            image_loss: scalar(&parts.image_loss)?,
            lr,
            grad_norm,
            ms,
            tokens_per_s: tokens_n / (ms / 1e3),
            masked_sequences: masked.stats.sequences,
        })
    }

    /// Loss on clean inputs with the fast no-grad kernels.
    pub fn eval(&self, tokens: &Tensor) -> Result<EvalStats> {
        let parts = self.model.loss_parts(tokens, tokens, false)?;
        Ok(EvalStats { loss: scalar(&parts.loss)?, pose_loss: scalar(&parts.pose_loss)?, image_loss: scalar(&parts.image_loss)? })
    }

    /// The model being trained (clone it to sample while training goes on).
    pub fn model(&self) -> &M {
        &self.model
    }

    /// The trainable variables.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Steps completed.
    pub fn steps_done(&self) -> usize {
        self.step
    }

    /// The optimisation settings.
    pub fn train_config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// Moves the end of the cosine schedule to `total_steps` (from the next step on), e.g.
    /// to finish a resumed run sooner; it must lie beyond the steps already taken.
    pub fn set_total_steps(&mut self, total_steps: usize) -> Result<()> {
        if total_steps <= self.step {
            bail!("cannot end the schedule at step {total_steps}: {} steps are already done", self.step);
        }
        self.cfg.total_steps = total_steps;
        Ok(())
    }

    /// Changes how often turning windows are drawn from the next step on (see
    /// [`TrainConfig::turn_weight`]); stored with the next checkpoint.
    pub fn set_turn_weight(&mut self, turn_weight: f64) -> Result<()> {
        let cfg = TrainConfig { turn_weight, ..self.cfg };
        cfg.validate()?;
        self.cfg = cfg;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrices_decay_but_not_norms_biases_or_the_time_bias() -> Result<()> {
        let varmap = VarMap::new();
        DrivingWorld::build(&WorldModelConfig::tiny(), seeded_var_builder(&varmap, 0, DType::F32, &Device::Cpu))?;
        let opt = new_optimizer(&varmap, AdamWConfig::default())?;
        let vars: Vec<(String, usize)> = varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.rank())).collect();
        assert!(vars.iter().any(|(k, _)| k.ends_with("time_bias")), "the tiny model has a time-bias table");
        assert!(vars.iter().any(|(_, r)| *r == 1) && vars.iter().any(|(_, r)| *r >= 2));
        for (name, rank) in &vars {
            let want = *rank >= 2 && !name.ends_with("time_bias");
            assert_eq!(opt.decays(name), Some(want), "{name} (rank {rank})");
        }
        Ok(())
    }
}
