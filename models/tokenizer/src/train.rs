//! One training step of the tokenizer: AdamW with warm-up + cosine decay, global-norm
//! gradient clipping, code-usage tracking with dead-code restarts, and exact resume.
//!
//! The AdamW is dw-optim's rather than candle_nn's: candle's keeps its moments private, an
//! exact `--resume` needs them saved, and restarting a code has to clear that code's moments.

use crate::checkpoint;
use crate::config::{DecoderLayout, TokenizerConfig};
use crate::loss::{psnr, LossConfig, LossValues, TokenizerLoss};
use crate::model::VideoTokenizer;
use crate::params::seeded_var_builder;
use crate::usage::CodeUsage;
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::VarMap;
use dw_optim::{AdamW, AdamWConfig, Rewarm};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

/// Name of the codebook variable (no weight decay, restarts).
const CODEBOOK: &str = "quantizer.embedding";

/// Optimiser, schedule and code-restart settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Peak learning rate, reached after the warm-up.
    pub lr: f64,
    /// Final learning rate of the cosine decay.
    pub min_lr: f64,
    pub warmup_steps: usize,
    /// Length of the cosine schedule; later steps stay at `min_lr`.
    pub total_steps: usize,
    pub beta1: f64,
    pub beta2: f64,
    pub adam_eps: f64,
    /// Decoupled weight decay on conv/linear weights (not norms, biases or the codebook).
    pub weight_decay: f64,
    /// Gradients are rescaled when their global l2 norm exceeds this (0 = no clipping).
    pub grad_clip: f64,
    pub loss: LossConfig,
    /// Check for dead codes every this many steps (0 = never restart).
    pub restart_every: usize,
    /// No restarts after this fraction of `total_steps`, so the codebook settles.
    pub restart_until: f64,
    /// Decay of the per-code usage average (per step).
    pub usage_decay: f64,
    /// A code is dead when its average use falls below this fraction of the uniform rate
    /// (tokens per step / codebook size).
    pub dead_fraction: f64,
    /// Seed of the initial weights and of the restart sampling.
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            lr: 4e-4,
            min_lr: 4e-5,
            warmup_steps: 300,
            total_steps: 20_000,
            beta1: 0.9,
            beta2: 0.99,
            adam_eps: 1e-8,
            weight_decay: 0.0,
            grad_clip: 1.0,
            loss: LossConfig::default(),
            restart_every: 50,
            restart_until: 0.8,
            usage_decay: 0.98,
            dead_fraction: 0.03,
            seed: 0,
        }
    }
}

impl TrainConfig {
    /// Learning rate at `step` (0-based): linear warm-up, then cosine to `min_lr`.
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let decay_steps = self.total_steps.saturating_sub(self.warmup_steps).max(1);
        let p = ((step - self.warmup_steps) as f64 / decay_steps as f64).min(1.0);
        self.min_lr + 0.5 * (self.lr - self.min_lr) * (1.0 + (std::f64::consts::PI * p).cos())
    }
}

/// What one step did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepStats {
    /// Steps completed, including this one.
    pub step: usize,
    pub lr: f64,
    pub loss: LossValues,
    /// Mean per-frame PSNR (dB) of the reconstruction.
    pub psnr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Perplexity of the codes in this batch.
    pub perplexity: f64,
    /// Fraction of the codebook used in this batch.
    pub batch_usage: f64,
    /// Fraction of codes whose running usage is above the dead threshold.
    pub active_codes: f64,
    /// Codes restarted after this step.
    pub restarted: usize,
    /// Wall time of the whole step and of its parts (forward includes the losses).
    pub ms: f64,
    pub forward_ms: f64,
    pub backward_ms: f64,
    pub optimizer_ms: f64,
}

/// Reconstruction quality and code usage of a tokenizer on held-out clips.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalStats {
    /// Mean per-frame PSNR (dB) of decode(encode(x)), the inference path.
    pub psnr: f64,
    /// Mean SSIM (11-tap Gaussian window).
    pub ssim: f64,
    /// Usage of the codebook over all clips together.
    pub usage: CodeUsage,
}

/// Evaluates `model` on clips (B, T, 3, H, W) in [-1, 1].
pub fn evaluate(model: &VideoTokenizer, clips: &[Tensor]) -> Result<EvalStats> {
    if clips.is_empty() {
        bail!("evaluate needs at least one clip");
    }
    let mut usage = CodeUsage::new(model.config().codebook_size);
    let (mut p, mut s) = (0.0, 0.0);
    for clip in clips {
        let codes = model.encode(clip)?.codes;
        usage.add(&codes)?;
        let recon = model.decode_codes(&codes)?.clamp(-1f32, 1f32)?;
        p += psnr(&recon, clip)?;
        s += crate::loss::ssim(&recon, clip, 11, 1.5)?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
    }
    let n = clips.len() as f64;
    Ok(EvalStats { psnr: p / n, ssim: s / n, usage })
}

/// The small JSON part of a training checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainerState {
    config: TokenizerConfig,
    train: TrainConfig,
    step: usize,
    adam_t: usize,
    usage_ema: Vec<f64>,
    #[serde(default)]
    rewarm: Option<Rewarm>,
    #[serde(default)]
    frozen: Option<FrozenCodes>,
}

/// What a decoder fine-tune keeps: whose codes, and a digest of the weights that make them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct FrozenCodes {
    /// Hex SHA-256 of the tokenizer whose encoder and codebook these are.
    codes_of: String,
    /// SHA-256 of the frozen variables' f32 values, checked before every export.
    digest: String,
}

/// `m/NAME` -> `m.NAME` (likewise `v/`): the moment names of checkpoints before dw-optim.
fn old_moment_key(key: &str) -> Option<String> {
    ["m/", "v/"].iter().find_map(|p| key.strip_prefix(p).map(|name| format!("{}.{name}", &p[..1])))
}

/// AdamW with the schedule's settings: conv / linear weights decay, not norms, biases or
/// the codebook.
fn new_optimizer(varmap: &VarMap, train: &TrainConfig) -> Result<AdamW> {
    let cfg = AdamWConfig { beta1: train.beta1, beta2: train.beta2, eps: train.adam_eps, weight_decay: train.weight_decay };
    AdamW::with_decay(varmap, cfg, |name, var| var.rank() >= 2 && name != CODEBOOK)
}

/// Owns the variables, the model built on them and the optimiser state.
pub struct Trainer {
    model: VideoTokenizer,
    varmap: VarMap,
    opt: AdamW,
    cfg: TokenizerConfig,
    train: TrainConfig,
    step: usize,
    /// Running average of how often each code is used per step.
    usage_ema: Vec<f64>,
    rewarm: Option<Rewarm>,
    frozen: Option<FrozenCodes>,
}

impl Trainer {
    /// A fresh model initialised from `train.seed`, in f32 on `device`.
    pub fn new(cfg: &TokenizerConfig, train: &TrainConfig, device: &Device) -> Result<Self> {
        let varmap = VarMap::new();
        let model = VideoTokenizer::new(cfg, seeded_var_builder(&varmap, train.seed, DType::F32, device))?;
        let opt = new_optimizer(&varmap, train)?;
        Ok(Self {
            model,
            varmap,
            opt,
            cfg: cfg.clone(),
            train: train.clone(),
            step: 0,
            usage_ema: Vec::new(),
            rewarm: None,
            frozen: None,
        })
    }

    /// Continues from exported weights (e.g. the shipped f16 file) at schedule position
    /// `step`, for when the exact checkpoint is lost: weights, schedule and batch order
    /// carry over; the Adam moments start from zero, so the learning rate ramps back up
    /// over `rewarm_steps`, and every code starts at the uniform usage rate (a grace
    /// period before restarts judge it).
    pub fn warm_start(weights: &Path, train: &TrainConfig, step: usize, rewarm_steps: usize, device: &Device) -> Result<Self> {
        let cfg = checkpoint::read_config(weights)?
            .with_context(|| format!("{}: no tokenizer config in its metadata", weights.display()))?;
        if step >= train.total_steps {
            bail!("cannot warm-start at step {step}: the schedule ends at step {}", train.total_steps);
        }
        let mut tr = Self::new(&cfg, train, device)?;
        tr.load_weights(&checkpoint::load_tensors(weights, &cfg, device)?)?;
        tr.step = step;
        tr.usage_ema = vec![1.0; cfg.codebook_size];
        tr.rewarm = Some(Rewarm { from: step, steps: rewarm_steps });
        Ok(tr)
    }

    /// Adds `extra` ResBlocks to every decoder level, after the trained ones. Each new
    /// block's second conv starts at zero, so the block starts as the identity and the
    /// grown decoder decodes exactly as before; training then has more capacity to fill.
    /// Only before the first step of a run (the Adam moments are rebuilt for the new
    /// variables), as after [`warm_start`](Self::warm_start).
    pub fn grow_decoder(&mut self, extra: usize) -> Result<()> {
        self.check_decoder_change("grow", "grow the decoder")?;
        if self.cfg.decoder.is_some() {
            // A layout fixes every level's depth: extra blocks would build nothing.
            bail!("a laid-out decoder grows by a new layout (relayout_decoder), not by extra blocks");
        }
        let before: std::collections::HashSet<String> = self.varmap.data().lock().map_err(|_| anyhow::anyhow!("varmap lock poisoned"))?.keys().cloned().collect();
        let mut cfg = self.cfg.clone();
        cfg.decoder_extra_blocks += extra;
        let model = self.model_for(&cfg)?;
        for (name, var) in self.varmap.data().lock().map_err(|_| anyhow::anyhow!("varmap lock poisoned"))?.iter() {
            if before.contains(name) {
                continue;
            }
            if !name.starts_with("decoder.up.") {
                bail!("growing the decoder created {name}, outside the decoder's levels");
            }
            if name.contains(".conv2.") {
                var.set(&var.as_tensor().zeros_like()?)?;
            }
        }
        self.opt = new_optimizer(&self.varmap, &self.train)?;
        self.model = model;
        self.cfg = cfg;
        Ok(())
    }

    /// Gives the decoder a new layout ([`DecoderLayout`]): every decoder variable the new
    /// layout has with the same name and shape keeps its trained value (e.g. the first
    /// blocks of each low-resolution level), the rest start from the seed, and variables
    /// the layout drops are removed. Only before a run's first step and before freezing.
    pub fn relayout_decoder(&mut self, layout: DecoderLayout) -> Result<()> {
        self.check_decoder_change("be laid out anew", "lay the decoder out")?;
        let cfg = TokenizerConfig { decoder: Some(layout), decoder_extra_blocks: 0, ..self.cfg.clone() };
        let wanted: HashMap<String, candle_core::Shape> = checkpoint::expected_tensors(&cfg)?.into_iter().collect();
        {
            let mut data = self.varmap.data().lock().map_err(|_| anyhow::anyhow!("varmap lock poisoned"))?;
            data.retain(|name, var| !name.starts_with("decoder.") || wanted.get(name).is_some_and(|s| s == var.shape()));
        }
        self.model = self.model_for(&cfg)?;
        self.opt = new_optimizer(&self.varmap, &self.train)?;
        self.cfg = cfg;
        Ok(())
    }

    /// A decoder can change shape only before a run's first step (the Adam moments are
    /// rebuilt for its new variables) and before the codes are frozen (the frozen digest).
    fn check_decoder_change(&self, verb: &str, imperative: &str) -> Result<()> {
        if self.opt.steps() > 0 {
            bail!("the decoder can only {verb} before a run's first step ({} taken)", self.opt.steps());
        }
        if self.frozen.is_some() {
            bail!("{imperative} before freezing the codes");
        }
        Ok(())
    }

    /// The model of `cfg` on this trainer's variables: those already in the varmap (of the
    /// shape `cfg` asks) come back as they are, missing ones are created from the seed.
    fn model_for(&self, cfg: &TokenizerConfig) -> Result<VideoTokenizer> {
        let device = self.varmap.all_vars().first().map(|v| v.device().clone()).unwrap_or(Device::Cpu);
        VideoTokenizer::new(cfg, seeded_var_builder(&self.varmap, self.train.seed, DType::F32, &device))
    }

    /// Grows the codebook to `size` codes, keeping the trained ones at their indices. The new
    /// rows start at zero, a cosine of 0 with every latent, so no latent picks one and the
    /// tokenizer encodes exactly as before; their usage starts at 0, so the first restart
    /// checks move them onto the worst-quantized latents of the batch (a data-driven init,
    /// at most half a batch of tokens per check). Only before a run's first step, as after
    /// [`warm_start`](Self::warm_start), and not on frozen codes.
    pub fn grow_codebook(&mut self, size: usize) -> Result<()> {
        let old = self.cfg.codebook_size;
        if size <= old {
            bail!("the codebook has {old} codes already: grow it to more than that, not {size}");
        }
        if self.opt.steps() > 0 {
            bail!("the codebook can only grow before a run's first step ({} taken)", self.opt.steps());
        }
        if self.frozen.is_some() {
            bail!("a decoder fine-tune keeps its parent's codes: the codebook cannot grow");
        }
        if self.train.restart_every == 0 {
            bail!("new codes are placed by dead-code restarts, and this run has none");
        }
        let var = self.codebook_var()?;
        let zeros = Tensor::zeros((size - old, self.cfg.code_dim), var.dtype(), var.device())?;
        let grown = Var::from_tensor(&Tensor::cat(&[var.as_tensor(), &zeros], 0)?)?;
        self.varmap.data().lock().map_err(|_| anyhow::anyhow!("varmap lock poisoned"))?.insert(CODEBOOK.to_string(), grown);
        let mut cfg = self.cfg.clone();
        cfg.codebook_size = size;
        self.model = self.model_for(&cfg)?;
        self.opt = new_optimizer(&self.varmap, &self.train)?;
        self.usage_ema.resize(size, 0.0);
        self.cfg = cfg;
        Ok(())
    }

    /// Turns this into a decoder fine-tune of the tokenizer whose file hash is `codes_of`
    /// (the weights loaded by [`warm_start`](Self::warm_start)): from now on only the
    /// decoding path ([`VideoTokenizer::is_decoding_path`]) trains, with no code restarts,
    /// so every frame keeps its codes; exports name `codes_of` as the tokenizer whose codes
    /// they share, after checking that the encoder and codebook did not move.
    pub fn freeze_codes(&mut self, codes_of: &str) -> Result<()> {
        if let Some(f) = &self.frozen {
            bail!("the codes are frozen already (those of tokenizer {})", f.codes_of);
        }
        self.frozen = Some(FrozenCodes { codes_of: codes_of.to_string(), digest: self.frozen_digest()? });
        Ok(())
    }

    /// Whether only the decoding path trains ([`freeze_codes`](Self::freeze_codes)).
    pub fn decoder_only(&self) -> bool {
        self.frozen.is_some()
    }

    /// The tokenizer whose codes this one shares (a decoder fine-tune), if any.
    pub fn codes_of(&self) -> Option<&str> {
        self.frozen.as_ref().map(|f| f.codes_of.as_str())
    }

    /// SHA-256 (hex) of every variable outside the decoding path, in name order.
    fn frozen_digest(&self) -> Result<String> {
        use sha2::{Digest, Sha256};
        let data = self.varmap.data().lock().map_err(|_| anyhow::anyhow!("varmap lock poisoned"))?;
        let mut names: Vec<&String> = data.keys().filter(|n| !VideoTokenizer::is_decoding_path(n)).collect();
        names.sort();
        let mut h = Sha256::new();
        for name in names {
            h.update(name.as_bytes());
            for v in data[name].as_tensor().flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()? {
                h.update(v.to_le_bytes());
            }
        }
        Ok(format!("{:x}", h.finalize()))
    }

    /// The parent's hash for an export, once the frozen weights are checked unchanged.
    fn checked_codes_of(&self) -> Result<Option<&str>> {
        let Some(f) = &self.frozen else { return Ok(None) };
        if self.frozen_digest()? != f.digest {
            bail!("the encoder or codebook changed during a decoder fine-tune: these weights no longer make the codes of tokenizer {}", f.codes_of);
        }
        Ok(Some(&f.codes_of))
    }

    fn load_weights(&mut self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        for (name, var) in self.varmap.data().lock().map_err(|_| anyhow::anyhow!("varmap lock poisoned"))?.iter() {
            let t = tensors.get(name).with_context(|| format!("checkpoint lacks {name}"))?;
            var.set(&t.to_dtype(var.dtype())?)?;
        }
        Ok(())
    }

    pub fn model(&self) -> &VideoTokenizer {
        &self.model
    }

    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    pub fn config(&self) -> &TokenizerConfig {
        &self.cfg
    }

    pub fn train_config(&self) -> &TrainConfig {
        &self.train
    }

    /// Moves the end of the cosine schedule to `total_steps` (from the next step on), e.g.
    /// to finish a resumed run sooner; it must lie beyond the steps already taken.
    pub fn set_total_steps(&mut self, total_steps: usize) -> Result<()> {
        if total_steps <= self.step {
            bail!("cannot end the schedule at step {total_steps}: {} steps are already done", self.step);
        }
        self.train.total_steps = total_steps;
        Ok(())
    }

    /// Steps completed.
    pub fn steps_done(&self) -> usize {
        self.step
    }

    /// Number of trainable parameters.
    pub fn parameter_count(&self) -> usize {
        self.varmap.all_vars().iter().map(|v| v.elem_count()).sum()
    }

    /// Fraction of codes whose running usage is above the dead threshold.
    pub fn active_codes(&self) -> f64 {
        if self.usage_ema.is_empty() {
            return 0.0;
        }
        let th = self.train.dead_fraction;
        self.usage_ema.iter().filter(|&&u| u >= th).count() as f64 / self.usage_ema.len() as f64
    }

    /// One optimisation step on frames (B, T, 3, H, W) in [-1, 1].
    pub fn step(&mut self, frames: &Tensor) -> Result<StepStats> {
        let start = Instant::now();
        let out = match self.decoder_only() {
            true => self.model.forward_train_decoder(frames)?,
            false => self.model.forward_train(frames)?,
        };
        let loss = TokenizerLoss::compute(&out, frames, &self.train.loss)?;
        let t_fwd = start.elapsed().as_secs_f64() * 1e3;
        let grads = loss.total.backward()?;
        let t_bwd = start.elapsed().as_secs_f64() * 1e3;
        let grad_norm = self.opt.grad_norm(&grads)?;
        if !grad_norm.is_finite() {
            bail!("step {}: gradient norm is {grad_norm}; loss {:?}", self.step, loss.values()?);
        }
        let scale = match self.train.grad_clip > 0.0 && grad_norm > self.train.grad_clip {
            true => self.train.grad_clip / grad_norm,
            false => 1.0,
        };
        let lr = self.train.lr_at(self.step) * self.rewarm.map_or(1.0, |r| r.factor(self.step));
        self.opt.step(&grads, lr, scale)?;
        let t_opt = start.elapsed().as_secs_f64() * 1e3;
        self.step += 1;

        let usage = CodeUsage::from_codes(&out.codes, self.cfg.codebook_size)?;
        self.track_usage(&usage, frames.dims()[0] * frames.dims()[1]);
        let restart_window = (self.train.total_steps as f64 * self.train.restart_until) as usize;
        let restarted = match self.train.restart_every > 0
            && !self.decoder_only()
            && self.step % self.train.restart_every == 0
            && self.step <= restart_window
        {
            true => self.restart_dead_codes(&out.latents)?,
            false => 0,
        };
        Ok(StepStats {
            step: self.step,
            lr,
            loss: loss.values()?,
            psnr: psnr(&out.recon.detach(), frames)?,
            grad_norm,
            perplexity: usage.perplexity(),
            batch_usage: usage.usage_fraction(),
            active_codes: self.active_codes(),
            restarted,
            ms: start.elapsed().as_secs_f64() * 1e3,
            forward_ms: t_fwd,
            backward_ms: t_bwd - t_fwd,
            optimizer_ms: t_opt - t_bwd,
        })
    }

    /// Updates the running usage, in units of the uniform rate (1.0 = used as often as
    /// if all codes were equally likely), so the dead threshold is batch-size independent.
    /// It starts at 0: codes the encoder has not reached by the first check get restarted
    /// onto data, a data-driven codebook init.
    fn track_usage(&mut self, usage: &CodeUsage, frames: usize) {
        let uniform = (frames * self.cfg.num_tokens_per_frame()) as f64 / self.cfg.codebook_size as f64;
        if self.usage_ema.is_empty() {
            self.usage_ema = vec![0.0; self.cfg.codebook_size];
        }
        let d = self.train.usage_decay;
        for (e, &c) in self.usage_ema.iter_mut().zip(&usage.counts) {
            *e = d * *e + (1.0 - d) * c as f64 / uniform;
        }
    }

    /// Restart rule: every code whose running usage is below `dead_fraction` of the
    /// uniform rate is moved onto one of this batch's latents, chosen at random among
    /// the worst-quantized half of the batch (where the codebook lacks coverage); its Adam
    /// moments are cleared and its usage reset to the uniform rate (a grace period).
    /// Returns the number of codes restarted.
    pub fn restart_dead_codes(&mut self, latents: &Tensor) -> Result<usize> {
        let th = self.train.dead_fraction;
        let dead: Vec<usize> = (0..self.usage_ema.len()).filter(|&i| self.usage_ema[i] < th).collect();
        if dead.is_empty() {
            return Ok(0);
        }
        let codebook = self.model.codebook();
        let (k, d) = codebook.dims2()?;
        let latents = latents.to_dtype(DType::F32)?;
        let raw = codebook.detach().to_dtype(DType::F32)?;
        let e = raw.broadcast_div(&(raw.sqr()?.sum_keepdim(D::Minus1)? + 1e-12)?.sqrt()?)?;
        let best = latents.matmul(&e.t()?)?.max(D::Minus1)?.to_vec1::<f32>()?; // (M,)
        let mut order: Vec<usize> = (0..best.len()).collect();
        order.sort_by(|&a, &b| best[a].total_cmp(&best[b]));
        let mut pool: Vec<usize> = order[..order.len().div_ceil(2)].to_vec();
        let mut rng = ChaCha8Rng::seed_from_u64(self.train.seed ^ (self.step as u64).wrapping_mul(0x9e37_79b9));
        pool.shuffle(&mut rng);
        let n = dead.len().min(pool.len());
        let rows = latents.to_vec2::<f32>()?;
        let mut table = raw.flatten_all()?.to_vec1::<f32>()?;
        for (&code, &src) in dead[..n].iter().zip(&pool[..n]) {
            table[code * d..(code + 1) * d].copy_from_slice(&rows[src]);
            self.usage_ema[code] = 1.0;
        }
        let var = self.codebook_var()?;
        var.set(&Tensor::from_vec(table, (k, d), var.device())?.to_dtype(var.dtype())?)?;
        self.opt.reset_rows(CODEBOOK, &dead[..n])?;
        Ok(n)
    }

    fn codebook_var(&self) -> Result<Var> {
        let data = self.varmap.data().lock().map_err(|_| anyhow::anyhow!("varmap lock poisoned"))?;
        data.get(CODEBOOK).cloned().with_context(|| format!("no variable {CODEBOOK}"))
    }

    /// Writes `model.safetensors` (f32 weights + config), `optimizer.safetensors` (Adam
    /// moments) and `trainer.json` (step, configs, code usage) into `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        checkpoint::save_varmap(&dir.join("model.safetensors"), &self.varmap, &self.cfg, DType::F32, None)?;
        candle_core::safetensors::save(&self.opt.state(), dir.join("optimizer.safetensors"))?;
        let state = TrainerState {
            config: self.cfg.clone(),
            train: self.train.clone(),
            step: self.step,
            adam_t: self.opt.steps(),
            usage_ema: self.usage_ema.clone(),
            rewarm: self.rewarm,
            frozen: self.frozen.clone(),
        };
        std::fs::write(dir.join("trainer.json"), serde_json::to_string_pretty(&state)?)?;
        Ok(())
    }

    /// Continues from a `save` directory exactly where it stopped (same weights, moments,
    /// step and usage statistics; restarts are seeded by step, so they replay too).
    pub fn resume(dir: &Path, device: &Device) -> Result<Self> {
        let json = std::fs::read_to_string(dir.join("trainer.json"))
            .with_context(|| format!("reading {}", dir.join("trainer.json").display()))?;
        let state: TrainerState =
            serde_json::from_str(&json).with_context(|| format!("{}: invalid trainer.json", dir.display()))?;
        let mut tr = Self::new(&state.config, &state.train, device)?;
        tr.load_weights(&checkpoint::load_tensors(&dir.join("model.safetensors"), &state.config, device)?)?;
        let moments = candle_core::safetensors::load(dir.join("optimizer.safetensors"), device)
            .with_context(|| format!("reading {}", dir.join("optimizer.safetensors").display()))?;
        // Checkpoints before dw-optim named the moments `m/NAME`; now `m.NAME`.
        let moments = moments.into_iter().map(|(k, t)| (old_moment_key(&k).unwrap_or(k), t)).collect();
        tr.opt.load_state(&moments, state.adam_t)?;
        tr.step = state.step;
        tr.usage_ema = state.usage_ema;
        tr.rewarm = state.rewarm;
        tr.frozen = state.frozen;
        Ok(tr)
    }

    /// Writes the weights for shipping (e.g. `DType::F16`), loadable with `checkpoint::load`.
    /// A decoder fine-tune's export names its parent ([`checkpoint::read_codes_of`]).
    pub fn export(&self, path: &Path, dtype: DType) -> Result<()> {
        checkpoint::save_varmap(path, &self.varmap, &self.cfg, dtype, self.checked_codes_of()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic;

    fn tiny_train() -> TrainConfig {
        TrainConfig {
            warmup_steps: 5,
            total_steps: 100,
            loss: LossConfig { ssim_window: 7, ..Default::default() },
            restart_every: 0,
            ..Default::default()
        }
    }

    fn clip(seed: u64) -> Result<Tensor> {
        synthetic::clips(seed, 2, 2, 0, (16, 32), &Device::Cpu)
    }

    #[test]
    fn lr_schedule_warms_up_then_decays() {
        let tc = TrainConfig { lr: 1e-3, min_lr: 1e-4, warmup_steps: 10, total_steps: 110, ..Default::default() };
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(tc.lr_at(0), 1e-4) && close(tc.lr_at(9), 1e-3) && close(tc.lr_at(10), 1e-3));
        assert!(close(tc.lr_at(60), 5.5e-4), "halfway through the cosine: {}", tc.lr_at(60));
        assert!(close(tc.lr_at(110), 1e-4) && close(tc.lr_at(10_000), 1e-4));
        assert!(tc.lr_at(30) > tc.lr_at(31));
    }

    #[test]
    fn overfits_a_fixed_batch() -> Result<()> {
        let cfg = TokenizerConfig::tiny();
        let mut tr = Trainer::new(&cfg, &TrainConfig { lr: 2e-3, ..tiny_train() }, &Device::Cpu)?;
        let x = clip(3)?;
        let first = tr.step(&x)?;
        let mut last = first.clone();
        for _ in 0..40 {
            last = tr.step(&x)?;
        }
        assert!(last.loss.total < 0.6 * first.loss.total, "loss {} -> {}", first.loss.total, last.loss.total);
        assert!(last.psnr > first.psnr + 3.0, "psnr {} -> {}", first.psnr, last.psnr);
        assert!(last.grad_norm.is_finite() && last.step == 41);
        Ok(())
    }

    #[test]
    fn gradient_clipping_bounds_the_update() -> Result<()> {
        // With a tiny clip norm, Adam's first step is still +-lr per weight (sign of the
        // gradient), so the check is on the reported norm and on finiteness.
        let cfg = TokenizerConfig::tiny();
        let mut tr = Trainer::new(&cfg, &TrainConfig { grad_clip: 1e-3, ..tiny_train() }, &Device::Cpu)?;
        let s = tr.step(&clip(4)?)?;
        assert!(s.grad_norm > 1e-3);
        let w = tr.model().codebook().flatten_all()?.to_vec1::<f32>()?;
        assert!(w.iter().all(|v| v.is_finite()));
        Ok(())
    }

    #[test]
    fn conv_weights_decay_but_not_norms_biases_or_the_codebook() -> Result<()> {
        let tr = Trainer::new(&TokenizerConfig::tiny(), &tiny_train(), &Device::Cpu)?;
        let vars = crate::testutil::vars_of(&tr.varmap);
        assert!(vars.iter().any(|(_, v)| v.rank() == 1) && vars.iter().any(|(k, _)| k == CODEBOOK));
        for (name, var) in &vars {
            let want = var.rank() >= 2 && name != CODEBOOK;
            assert_eq!(tr.opt.decays(name), Some(want), "{name} (rank {})", var.rank());
        }
        // Moment names of older checkpoints map onto today's; others stay as they are.
        assert_eq!(old_moment_key("m/encoder.conv_in.weight").as_deref(), Some("m.encoder.conv_in.weight"));
        assert_eq!(old_moment_key("v/a/b").as_deref(), Some("v.a/b"));
        assert_eq!(old_moment_key("m.encoder.conv_in.weight"), None);
        Ok(())
    }

    #[test]
    fn warm_start_keeps_the_weights_and_ramps_the_rate() -> Result<()> {
        let cfg = TokenizerConfig::tiny();
        let tc = tiny_train();
        let mut a = Trainer::new(&cfg, &tc, &Device::Cpu)?;
        for i in 0..3 {
            a.step(&clip(20 + i)?)?;
        }
        let path = std::env::temp_dir().join(format!("dw-tokenizer-test-{}-warm.safetensors", std::process::id()));
        a.export(&path, DType::F32)?;
        let mut b = Trainer::warm_start(&path, &tc, 3, 4, &Device::Cpu)?;
        assert_eq!(b.steps_done(), 3);
        let x = clip(30)?;
        let eval = |t: &Trainer| -> Result<f64> { Ok(evaluate(t.model(), std::slice::from_ref(&x))?.psnr) };
        assert_eq!(eval(&a)?, eval(&b)?, "the warm start has the exported weights");
        let s = b.step(&x)?;
        assert!((s.lr - tc.lr_at(3) / 4.0).abs() < 1e-12, "first rate is a quarter of the schedule's: {}", s.lr);
        for _ in 0..3 {
            b.step(&x)?;
        }
        assert_eq!(b.step(&x)?.lr, tc.lr_at(7), "after the ramp the schedule's own rate");
        assert!(Trainer::warm_start(&path, &tc, 100, 4, &Device::Cpu).is_err(), "past the schedule's end");
        std::fs::remove_file(&path)?;
        Ok(())
    }

    /// The parent of a decoder fine-tune: a tiny tokenizer trained 3 steps (clips from
    /// `seed`) at `tc`, exported in f32 as `parent.safetensors` in a temp folder named by `tag`.
    fn exported_parent(tc: &TrainConfig, tag: &str, seed: u64) -> Result<(Trainer, std::path::PathBuf, std::path::PathBuf)> {
        let mut a = Trainer::new(&TokenizerConfig::tiny(), tc, &Device::Cpu)?;
        for i in 0..3 {
            a.step(&clip(seed + i)?)?;
        }
        let dir = std::env::temp_dir().join(format!("dw-tokenizer-test-{}-{tag}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let parent = dir.join("parent.safetensors");
        a.export(&parent, DType::F32)?;
        Ok((a, dir, parent))
    }

    #[test]
    fn decoder_fine_tune_keeps_every_code() -> Result<()> {
        let tc = TrainConfig { lr: 2e-3, ..tiny_train() };
        let (a, dir, parent) = exported_parent(&tc, "decoder", 40)?;
        let parent_sha = "ab".repeat(32);

        // Aggressive restart settings: a decoder fine-tune must ignore them.
        let tc = TrainConfig { restart_every: 1, dead_fraction: 0.9, ..tc };
        let mut b = Trainer::warm_start(&parent, &tc, 0, 1, &Device::Cpu)?;
        b.freeze_codes(&parent_sha)?;
        assert!(b.freeze_codes(&parent_sha).is_err(), "freezing twice");
        let x = clip(50)?;
        let codes_now = |t: &Trainer| -> Result<Vec<u32>> { Ok(t.model().encode(&x)?.codes.flatten_all()?.to_vec1::<u32>()?) };
        let codes = codes_now(&a)?;
        let before = b.model().forward_train(&x)?.recon;
        let first = b.step(&x)?;
        let mut last = first.clone();
        for _ in 0..30 {
            last = b.step(&x)?;
        }
        assert_eq!(last.restarted, 0);
        assert!(last.psnr > first.psnr + 1.0, "the decoder learns: psnr {} -> {}", first.psnr, last.psnr);
        let after = b.model().forward_train(&x)?.recon;
        assert!((after - before)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()? > 1e-3, "the decoding changed");
        assert_eq!(codes, codes_now(&b)?, "every code is the parent's");
        let (va, vb) = (crate::testutil::vars_of(&a.varmap), crate::testutil::vars_of(&b.varmap));
        for ((name, x), (_, y)) in va.iter().zip(&vb) {
            let d = (x.as_tensor() - y.as_tensor())?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            assert_eq!(d == 0.0, !VideoTokenizer::is_decoding_path(name), "{name}: moved by {d}");
        }

        // The export names the parent, also after a resume; a moved encoder is refused.
        let ckpt = dir.join("ckpt");
        b.save(&ckpt)?;
        let c = Trainer::resume(&ckpt, &Device::Cpu)?;
        assert_eq!((c.codes_of(), c.decoder_only()), (Some(parent_sha.as_str()), true));
        let child = dir.join("child.safetensors");
        c.export(&child, DType::F16)?;
        assert_eq!(checkpoint::read_codes_of(&child)?, Some(parent_sha.clone()));
        assert_eq!(checkpoint::read_codes_of(&parent)?, None);
        let var = c.varmap.data().lock().unwrap()["encoder.conv_in.weight"].clone();
        var.set(&(var.as_tensor() * 1.01)?)?;
        let e = format!("{:#}", c.export(&child, DType::F16).unwrap_err());
        assert!(e.contains("encoder or codebook changed") && e.contains(&parent_sha), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    #[test]
    fn a_laid_out_decoder_keeps_what_fits_and_learns() -> Result<()> {
        let tc = TrainConfig { lr: 2e-3, ..tiny_train() };
        let (_, dir, parent) = exported_parent(&tc, "layout", 61)?;
        let mut b = Trainer::warm_start(&parent, &tc, 0, 1, &Device::Cpu)?;
        let x = clip(71)?;
        let kept = |t: &Trainer, name: &str| t.varmap.data().lock().unwrap().get(name).map(|v| v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap());
        let (mid, conv_in) = (kept(&b, "decoder.mid.block_1.conv1.weight"), kept(&b, "decoder.conv_in.weight"));
        // tiny: levels [8, 16] channels, 2 blocks each; the new layout keeps the low level's
        // first block and conv, drops its second block and shuffles into a thinner top.
        let layout = DecoderLayout { widths: vec![4, 16], blocks: vec![1, 1], shuffle_into: vec![0] };
        b.relayout_decoder(layout.clone())?;
        assert_eq!(b.config().decoder.as_ref(), Some(&layout));
        assert!(b.grow_decoder(1).is_err(), "extra blocks would not reach a laid-out decoder");
        assert_eq!(kept(&b, "decoder.mid.block_1.conv1.weight"), mid);
        assert_eq!(kept(&b, "decoder.conv_in.weight"), conv_in);
        assert!(kept(&b, "decoder.up.1.block.1.conv1.weight").is_none(), "a dropped block is gone");
        assert!(kept(&b, "decoder.up.1.upsample.weight").is_none(), "the conv upsampler gave way to the shuffle");
        assert_eq!(b.varmap.data().lock().unwrap()["decoder.up.0.block.0.conv1.weight"].dims(), &[4, 4, 3, 3]);
        assert_eq!(b.model().forward_train(&x)?.recon.dims(), x.dims());

        b.freeze_codes(&"ab".repeat(32))?;
        assert!(b.relayout_decoder(DecoderLayout::fast()).is_err(), "laying out after freezing");
        let first = b.step(&x)?;
        let mut last = first.clone();
        for _ in 0..30 {
            last = b.step(&x)?;
        }
        assert!(last.psnr > first.psnr + 1.0, "the new decoder learns: psnr {} -> {}", first.psnr, last.psnr);
        // The layout travels with the weights and the checkpoint.
        let child = dir.join("laid-out.safetensors");
        b.export(&child, DType::F32)?;
        let loaded = checkpoint::load_with_stored_config(&child, &Device::Cpu)?;
        let d = (loaded.forward_train(&x)?.recon - b.model().forward_train(&x)?.recon)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert_eq!(d, 0.0);
        b.save(&dir.join("ckpt"))?;
        assert_eq!(Trainer::resume(&dir.join("ckpt"), &Device::Cpu)?.config().decoder.as_ref(), Some(&layout));
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    #[test]
    fn a_grown_decoder_decodes_as_before_then_learns() -> Result<()> {
        let tc = TrainConfig { lr: 2e-3, ..tiny_train() };
        let (_, dir, parent) = exported_parent(&tc, "grow", 60)?;
        let mut b = Trainer::warm_start(&parent, &tc, 0, 1, &Device::Cpu)?;
        let x = clip(70)?;
        let before = b.model().forward_train(&x)?.recon;
        let params = b.parameter_count();
        b.grow_decoder(1)?;
        assert_eq!((b.config().decoder_extra_blocks, b.config().decoder_blocks(0)), (1, TokenizerConfig::tiny().num_res_blocks + 2));
        assert!(b.parameter_count() > params);
        let grown = b.model().forward_train(&x)?.recon;
        let d = (&grown - &before)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert_eq!(d, 0.0, "the new blocks start as the identity");

        b.freeze_codes(&"cd".repeat(32))?;
        assert!(b.grow_decoder(1).is_err(), "growing after freezing");
        let first = b.step(&x)?;
        assert!(b.grow_decoder(1).is_err(), "growing after a step");
        let mut last = first.clone();
        for _ in 0..30 {
            last = b.step(&x)?;
        }
        assert!(last.psnr > first.psnr + 1.0, "the grown decoder learns: psnr {} -> {}", first.psnr, last.psnr);
        let new_conv = b.varmap.data().lock().unwrap()["decoder.up.0.block.2.conv2.weight"].as_tensor().clone();
        assert!(new_conv.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()? > 0.0, "a new block trained");

        // The config travels with the weights: exports load as grown, checkpoints resume grown,
        // and a file of the parent's shape is refused for the grown config.
        let child = dir.join("grown.safetensors");
        b.export(&child, DType::F32)?;
        let loaded = checkpoint::load_with_stored_config(&child, &Device::Cpu)?;
        let d = (loaded.forward_train(&x)?.recon - b.model().forward_train(&x)?.recon)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert_eq!(d, 0.0);
        b.save(&dir.join("ckpt"))?;
        assert_eq!(Trainer::resume(&dir.join("ckpt"), &Device::Cpu)?.config().decoder_extra_blocks, 1);
        let e = match checkpoint::load(&parent, b.config(), &Device::Cpu) {
            Ok(_) => panic!("the parent's file loaded as the grown config"),
            Err(e) => format!("{e:#}"),
        };
        assert!(e.contains("decoder_extra_blocks"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    #[test]
    fn a_grown_codebook_encodes_as_before_then_places_its_new_codes() -> Result<()> {
        let tc = TrainConfig { restart_every: 1, ..tiny_train() };
        let (a, dir, parent) = exported_parent(&tc, "grow-codebook", 80)?;
        let x = clip(90)?;
        let codes_of = |t: &Trainer| -> Result<Vec<u32>> { Ok(t.model().encode(&x)?.codes.flatten_all()?.to_vec1::<u32>()?) };
        let old = TokenizerConfig::tiny().codebook_size;
        let mut b = Trainer::warm_start(&parent, &tc, 0, 1, &Device::Cpu)?;
        assert!(b.grow_codebook(old).is_err(), "growing to the same size");
        b.grow_codebook(2 * old)?;
        assert_eq!(b.config().codebook_size, 2 * old);
        assert_eq!(b.model().codebook().dims2()?, (2 * old, b.config().code_dim));
        assert_eq!(codes_of(&b)?, codes_of(&a)?, "no latent picks a new (zero) code");
        let d = (b.model().forward_train(&x)?.recon - a.model().forward_train(&x)?.recon)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert_eq!(d, 0.0, "the grown tokenizer decodes as before");

        // The first restart check moves new codes onto this batch's latents, and they are used.
        let s = b.step(&x)?;
        assert!(s.restarted > 0, "no new code was placed");
        assert!(b.grow_codebook(4 * old).is_err(), "growing after a step");
        assert!(codes_of(&b)?.iter().any(|&c| c as usize >= old), "no latent picks a placed new code");

        // The size travels with the weights.
        let child = dir.join("grown-codebook.safetensors");
        b.export(&child, DType::F32)?;
        assert_eq!(checkpoint::load_with_stored_config(&child, &Device::Cpu)?.config().codebook_size, 2 * old);

        let mut c = Trainer::warm_start(&parent, &tc, 0, 1, &Device::Cpu)?;
        c.freeze_codes(&"ef".repeat(32))?;
        assert!(c.grow_codebook(2 * old).is_err(), "growing frozen codes");
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    #[test]
    fn resume_is_exact() -> Result<()> {
        let cfg = TokenizerConfig::tiny();
        // Aggressive restarts, so the resumed run must also replay a restart.
        let tc = TrainConfig { restart_every: 2, dead_fraction: 0.9, usage_decay: 0.5, ..tiny_train() };
        let mut a = Trainer::new(&cfg, &tc, &Device::Cpu)?;
        let batches: Vec<Tensor> = (0..6).map(|i| clip(10 + i)).collect::<Result<_>>()?;
        for x in &batches[..3] {
            a.step(x)?;
        }
        let dir = std::env::temp_dir().join(format!("dw-tokenizer-test-{}-resume", std::process::id()));
        a.save(&dir)?;
        let mut b = Trainer::resume(&dir, &Device::Cpu)?;
        assert_eq!(b.steps_done(), 3);
        let mut restarted = 0;
        for x in &batches[3..] {
            let (sa, sb) = (a.step(x)?, b.step(x)?);
            assert_eq!(sa.loss, sb.loss);
            assert_eq!(sa.restarted, sb.restarted);
            restarted += sa.restarted;
        }
        assert!(restarted > 0, "the test should cover a restart after resuming");
        let (va, vb) = (crate::testutil::vars_of(&a.varmap), crate::testutil::vars_of(&b.varmap));
        for ((name, x), (_, y)) in va.iter().zip(&vb) {
            let d = (x.as_tensor() - y.as_tensor())?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            assert_eq!(d, 0.0, "{name} differs after resume");
        }
        // A checkpoint of the older format (moments named `m/NAME`) resumes the same way.
        let mut new_format = Trainer::resume(&dir, &Device::Cpu)?;
        let moments = candle_core::safetensors::load(dir.join("optimizer.safetensors"), &Device::Cpu)?;
        let old: HashMap<String, Tensor> = moments.into_iter().map(|(k, t)| (k.replacen('.', "/", 1), t)).collect();
        assert!(old.keys().all(|k| k.starts_with("m/") || k.starts_with("v/")));
        candle_core::safetensors::save(&old, dir.join("optimizer.safetensors"))?;
        let mut old_format = Trainer::resume(&dir, &Device::Cpu)?;
        new_format.step(&batches[3])?;
        old_format.step(&batches[3])?;
        let (after_new, after_old) = (new_format.opt.state(), old_format.opt.state());
        assert_eq!(after_new.len(), after_old.len());
        for (k, t) in &after_new {
            let d = (t - &after_old[k])?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            assert_eq!(d, 0.0, "moment {k} differs after resuming the old format");
        }
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    #[test]
    fn evaluate_counts_every_token() -> Result<()> {
        let cfg = TokenizerConfig::tiny();
        let tr = Trainer::new(&cfg, &tiny_train(), &Device::Cpu)?;
        let clips = [clip(1)?, clip(2)?];
        let e = evaluate(tr.model(), &clips)?;
        assert_eq!(e.usage.total(), 2 * 2 * 2 * 128);
        assert!(e.psnr.is_finite() && e.ssim < 1.0);
        assert!(evaluate(tr.model(), &[]).is_err());
        Ok(())
    }

    #[test]
    fn dead_codes_restart_onto_batch_latents() -> Result<()> {
        let cfg = TokenizerConfig::tiny();
        let mut tr = Trainer::new(&cfg, &tiny_train(), &Device::Cpu)?;
        let x = clip(5)?;
        tr.step(&x)?;
        let out = tr.model().forward_train(&x)?;
        let used = CodeUsage::from_codes(&out.codes, cfg.codebook_size)?;
        // Declare dead exactly the codes this batch does not use.
        tr.usage_ema = used.counts.iter().map(|&c| if c > 0 { 1.0 } else { 0.0 }).collect();
        let dead: Vec<usize> = (0..cfg.codebook_size).filter(|&i| used.counts[i] == 0).collect();
        assert!(!dead.is_empty());
        let before = tr.model().codebook().to_vec2::<f32>()?;
        let n = tr.restart_dead_codes(&out.latents)?;
        assert_eq!(n, dead.len().min(out.latents.dim(0)?.div_ceil(2)));
        let after = tr.model().codebook().to_vec2::<f32>()?;
        let latents = out.latents.to_vec2::<f32>()?;
        for i in 0..cfg.codebook_size {
            match dead[..n].contains(&i) {
                true => assert!(latents.contains(&after[i]), "code {i} was not moved onto a latent"),
                false => assert_eq!(before[i], after[i], "live code {i} changed"),
            }
        }
        let m = tr.opt.moments(CODEBOOK).expect("codebook param").0.to_vec2::<f32>()?;
        assert!(dead[..n].iter().all(|&i| m[i].iter().all(|v| *v == 0.0)), "moments not cleared");
        assert!(dead[..n].iter().all(|&i| tr.usage_ema[i] == 1.0));
        let now = CodeUsage::from_codes(&tr.model().forward_train(&x)?.codes, cfg.codebook_size)?;
        assert!(now.used() > used.used(), "restarted codes should be picked: {} -> {}", used.used(), now.used());
        Ok(())
    }
}
