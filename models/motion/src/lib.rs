//! Ego-motion estimator ("inverse dynamics"): the step (dx, dy, dyaw) the camera made
//! between two consecutive front-camera frames. The evaluation uses it to read the path a
//! generated video actually drives, and compares that with the path it was asked to follow;
//! its own error on real (rendered) frames is measured the same way and reported beside it.
//!
//! The net is a small strided conv stack over the two frames and their difference
//! (9 channels), flattened (so the position of flow in the image, which separates a lateral
//! shift from a turn, survives) and regressed by a two-layer MLP onto normalised targets.
//!
//! ```no_run
//! # use candle_core::Device;
//! # fn main() -> anyhow::Result<()> {
//! let net = dw_motion::MotionNet::load("models/weights/motion.safetensors".as_ref(), &Device::Cpu)?;
//! # let frames: Vec<image::RgbImage> = vec![];
//! let steps = net.estimate(&frames)?; // frames.len() - 1 relative poses
//! # Ok(()) }
//! ```

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{Init, VarBuilder, VarMap};
use dw_data::{Pose, RelPose};
use dw_tokenizer::ops::{conv2d, group_norm, ConvSpec};
use dw_optim::{AdamW, AdamWConfig};
use image::RgbImage;
use serde::{Deserialize, Serialize};

pub const META_KEY: &str = "dw_motion_config";

/// Architecture and target scaling.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MotionConfig {
    pub image_height: usize,
    pub image_width: usize,
    /// Output channels of each stride-2 conv (each halves the resolution).
    pub channels: Vec<usize>,
    pub norm_groups: usize,
    pub hidden: usize,
    /// Targets are regressed as (dx - dx_mean) / dx_scale, dy / dy_scale, dyaw_deg / yaw_scale.
    pub dx_mean: f64,
    pub dx_scale: f64,
    pub dy_scale: f64,
    pub yaw_scale_deg: f64,
}

impl Default for MotionConfig {
    fn default() -> Self {
        // Scales from the bundled dataset's pose histogram (dx mean 0.83 m, std 0.40; dy std
        // 0.004 m; yaw std 0.48 deg per step at 10 Hz).
        Self {
            image_height: 64,
            image_width: 128,
            channels: vec![16, 32, 48, 64, 96],
            norm_groups: 8,
            hidden: 128,
            dx_mean: 0.8,
            dx_scale: 0.4,
            dy_scale: 0.01,
            yaw_scale_deg: 0.5,
        }
    }
}

impl MotionConfig {
    /// Unit tests: 16x32 frames, 2 convs.
    pub fn tiny() -> Self {
        Self { image_height: 16, image_width: 32, channels: vec![8, 16], norm_groups: 4, hidden: 16, ..Self::default() }
    }

    fn validate(&self) -> Result<()> {
        let down = 1usize << self.channels.len();
        ensure!(!self.channels.is_empty(), "motion net: no conv layers");
        ensure!(
            self.image_height % down == 0 && self.image_width % down == 0,
            "motion net: {}x{} frames do not halve {} times",
            self.image_height,
            self.image_width,
            self.channels.len()
        );
        ensure!(self.channels.iter().all(|c| c % self.norm_groups == 0), "motion net: channels {:?} must divide into {} groups", self.channels, self.norm_groups);
        Ok(())
    }

    fn flat_features(&self) -> usize {
        let down = 1usize << self.channels.len();
        self.channels.last().copied().unwrap_or(0) * (self.image_height / down) * (self.image_width / down)
    }

    fn normalise(&self, s: &RelPose) -> [f32; 3] {
        [((s.dx - self.dx_mean) / self.dx_scale) as f32, (s.dy / self.dy_scale) as f32, (s.dyaw_rad.to_degrees() / self.yaw_scale_deg) as f32]
    }

    fn denormalise(&self, v: &[f32]) -> RelPose {
        RelPose {
            dx: v[0] as f64 * self.dx_scale + self.dx_mean,
            dy: v[1] as f64 * self.dy_scale,
            dyaw_rad: (v[2] as f64 * self.yaw_scale_deg).to_radians(),
        }
    }
}

struct ConvBlock {
    weight: Tensor,
    bias: Tensor,
    gamma: Tensor,
    beta: Tensor,
    groups: usize,
}

impl ConvBlock {
    fn new(c_in: usize, c_out: usize, groups: usize, vb: VarBuilder) -> Result<Self> {
        let bound = 1.0 / ((c_in * 9) as f64).sqrt();
        Ok(Self {
            weight: vb.get_with_hints((c_out, c_in, 3, 3), "weight", Init::Uniform { lo: -bound, up: bound })?,
            bias: vb.get_with_hints(c_out, "bias", Init::Const(0.0))?,
            gamma: vb.get_with_hints(c_out, "norm.weight", Init::Const(1.0))?,
            beta: vb.get_with_hints(c_out, "norm.bias", Init::Const(0.0))?,
            groups,
        })
    }

    /// 3x3 stride-2 conv, then group norm + SiLU: (N, C_in, H, W) -> (N, C_out, H/2, W/2).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = conv2d(x, &self.weight, &self.bias, ConvSpec { k: 3, stride: 2, pad_lo: 1, pad_hi: 0 })?;
        Ok(group_norm(&y, &self.gamma, &self.beta, self.groups, 1e-5, true)?)
    }
}

/// A linear layer with PyTorch's default init, U(+-1/sqrt(fan_in)).
fn linear(d_in: usize, d_out: usize, vb: VarBuilder) -> Result<candle_nn::Linear> {
    let bound = 1.0 / (d_in as f64).sqrt();
    let w = vb.get_with_hints((d_out, d_in), "weight", Init::Uniform { lo: -bound, up: bound })?;
    let b = vb.get_with_hints(d_out, "bias", Init::Uniform { lo: -bound, up: bound })?;
    Ok(candle_nn::Linear::new(w, Some(b)))
}

/// The motion estimator.
pub struct MotionNet {
    cfg: MotionConfig,
    convs: Vec<ConvBlock>,
    fc1: candle_nn::Linear,
    fc2: candle_nn::Linear,
}

impl MotionNet {
    pub fn new(cfg: &MotionConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let mut convs = Vec::new();
        let mut c_in = 9;
        for (i, &c) in cfg.channels.iter().enumerate() {
            convs.push(ConvBlock::new(c_in, c, cfg.norm_groups, vb.pp(format!("conv{i}")))?);
            c_in = c;
        }
        Ok(Self {
            cfg: cfg.clone(),
            convs,
            fc1: linear(cfg.flat_features(), cfg.hidden, vb.pp("fc1"))?,
            fc2: linear(cfg.hidden, 3, vb.pp("fc2"))?,
        })
    }

    pub fn config(&self) -> &MotionConfig {
        &self.cfg
    }

    /// Frame pairs (B, 2, 3, H, W) in [-1, 1] -> normalised steps (B, 3).
    pub fn forward(&self, pairs: &Tensor) -> Result<Tensor> {
        let (b, two, c, h, w) = pairs.dims5()?;
        ensure!(
            two == 2 && c == 3 && h == self.cfg.image_height && w == self.cfg.image_width,
            "motion net: expected frame pairs (B, 2, 3, {}, {}), got {:?}",
            self.cfg.image_height,
            self.cfg.image_width,
            pairs.dims()
        );
        let (a, z) = (pairs.narrow(1, 0, 1)?.squeeze(1)?, pairs.narrow(1, 1, 1)?.squeeze(1)?);
        let mut x = Tensor::cat(&[&a, &z, &(&z - &a)?], 1)?;
        for conv in &self.convs {
            x = conv.forward(&x)?;
        }
        let x = x.reshape((b, ()))?;
        let x = candle_nn::Module::forward(&self.fc1, &x)?.silu()?;
        Ok(candle_nn::Module::forward(&self.fc2, &x)?)
    }

    /// The steps between consecutive frames (`frames.len() - 1` of them), batched.
    pub fn estimate(&self, frames: &[RgbImage]) -> Result<Vec<RelPose>> {
        let device = self.fc2.weight().device().clone();
        let mut out = Vec::with_capacity(frames.len().saturating_sub(1));
        let pairs: Vec<(&RgbImage, &RgbImage)> = frames.windows(2).map(|w| (&w[0], &w[1])).collect();
        for chunk in pairs.chunks(32) {
            let x = pairs_tensor(chunk, &self.cfg, &device)?;
            let y = self.forward(&x)?.to_vec2::<f32>()?;
            out.extend(y.iter().map(|v| self.cfg.denormalise(v)));
        }
        Ok(out)
    }

    /// Loads weights saved by [`MotionTrainer::save_weights`] (config from the metadata).
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("reading motion weights {}", path.display()))?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| anyhow::anyhow!("{}: not a safetensors file ({e})", path.display()))?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let cfg_json = meta.metadata().as_ref().and_then(|m| m.get(META_KEY)).with_context(|| format!("{}: no {META_KEY} metadata (not a motion-net file)", path.display()))?;
        let cfg: MotionConfig = serde_json::from_str(cfg_json).with_context(|| format!("{}: bad config metadata", path.display()))?;
        let mut tensors = HashMap::new();
        for (name, view) in st.tensors() {
            let t = Tensor::from_raw_buffer(view.data(), convert_dtype(view.dtype())?, view.shape(), device)?.to_dtype(DType::F32)?;
            tensors.insert(name, t);
        }
        let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
        MotionNet::new(&cfg, vb).with_context(|| format!("{}: weights do not match the stored config", path.display()))
    }
}

fn convert_dtype(d: safetensors::Dtype) -> Result<DType> {
    Ok(match d {
        safetensors::Dtype::F32 => DType::F32,
        safetensors::Dtype::F16 => DType::F16,
        safetensors::Dtype::BF16 => DType::BF16,
        other => bail!("unsupported tensor dtype {other:?}"),
    })
}

/// Frame pairs as a (B, 2, 3, H, W) tensor in [-1, 1], checking their size.
pub fn pairs_tensor(pairs: &[(&RgbImage, &RgbImage)], cfg: &MotionConfig, device: &Device) -> Result<Tensor> {
    let (h, w) = (cfg.image_height, cfg.image_width);
    let mut data = Vec::with_capacity(pairs.len() * 2 * 3 * h * w);
    for (a, b) in pairs {
        for img in [a, b] {
            ensure!(img.height() as usize == h && img.width() as usize == w, "motion net takes {h}x{w} frames, got {}x{}", img.height(), img.width());
            for c in 0..3 {
                data.extend(img.pixels().map(|p| p.0[c] as f32 / 127.5 - 1.0));
            }
        }
    }
    Ok(Tensor::from_vec(data, (pairs.len(), 2, 3, h, w), device)?)
}

/// Normalised targets (B, 3) of steps.
pub fn targets_tensor(steps: &[RelPose], cfg: &MotionConfig, device: &Device) -> Result<Tensor> {
    let data: Vec<f32> = steps.iter().flat_map(|s| cfg.normalise(s)).collect();
    Ok(Tensor::from_vec(data, (steps.len(), 3), device)?)
}

/// Poses reached from `start` by applying `steps` in turn.
pub fn integrate(start: Pose, steps: &[RelPose]) -> Vec<Pose> {
    let mut pose = start;
    steps
        .iter()
        .map(|&s| {
            pose = pose.then(s);
            pose
        })
        .collect()
}

/// What one training step did.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct MotionStep {
    pub step: usize,
    pub loss: f64,
    pub lr: f64,
    pub ms: f64,
}

/// Model + AdamW with a cosine schedule; weights and moments save for an exact resume.
pub struct MotionTrainer {
    net: MotionNet,
    varmap: VarMap,
    opt: AdamW,
    step: usize,
    pub lr: f64,
    pub warmup: usize,
    pub total_steps: usize,
}

#[derive(Serialize, Deserialize)]
struct TrainerJson {
    config: MotionConfig,
    step: usize,
    adam_steps: usize,
    lr: f64,
    warmup: usize,
    total_steps: usize,
}

impl MotionTrainer {
    pub fn new(cfg: &MotionConfig, seed: u64, lr: f64, total_steps: usize, device: &Device) -> Result<Self> {
        let varmap = VarMap::new();
        let net = MotionNet::new(cfg, dw_tokenizer::seeded_var_builder(&varmap, seed, DType::F32, device))?;
        let opt = AdamW::new(&varmap, AdamWConfig { weight_decay: 1e-4, ..AdamWConfig::default() })?;
        Ok(Self { net, varmap, opt, step: 0, lr, warmup: 100.min(total_steps / 10 + 1), total_steps })
    }

    /// A trainer that fine-tunes the weights in `path` (its stored config; fresh moments).
    pub fn init_from(path: &Path, lr: f64, total_steps: usize, device: &Device) -> Result<Self> {
        let cfg = MotionNet::load(path, device)?.config().clone();
        let tr = Self::new(&cfg, 0, lr, total_steps, device)?;
        load_into(&tr.varmap, path, device)?;
        Ok(tr)
    }

    pub fn net(&self) -> &MotionNet {
        &self.net
    }

    pub fn steps_done(&self) -> usize {
        self.step
    }

    fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup {
            return self.lr * (step + 1) as f64 / self.warmup as f64;
        }
        let p = ((step - self.warmup) as f64 / (self.total_steps.saturating_sub(self.warmup)).max(1) as f64).min(1.0);
        self.lr * (0.05 + 0.95 * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()))
    }

    /// Mean squared error of the normalised step, one AdamW update.
    pub fn step(&mut self, pairs: &Tensor, targets: &Tensor) -> Result<MotionStep> {
        let t0 = Instant::now();
        let loss = (self.net.forward(pairs)? - targets)?.sqr()?.mean_all()?;
        let grads = loss.backward()?;
        let norm = self.opt.grad_norm(&grads)?;
        ensure!(norm.is_finite(), "motion net: gradient norm {norm} at step {}", self.step);
        let lr = self.lr_at(self.step);
        self.opt.step(&grads, lr, if norm > 1.0 { 1.0 / norm } else { 1.0 })?;
        self.step += 1;
        Ok(MotionStep { step: self.step, loss: loss.to_scalar::<f32>()? as f64, lr, ms: t0.elapsed().as_secs_f64() * 1e3 })
    }

    fn weights(&self) -> Result<Vec<(String, Tensor)>> {
        let data = self.varmap.data().lock().map_err(|_| anyhow::anyhow!("poisoned varmap"))?;
        let mut v: Vec<(String, Tensor)> = data.iter().map(|(k, t)| (k.clone(), t.as_tensor().clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(v)
    }

    /// The weights as one self-describing safetensors file (what [`MotionNet::load`] reads).
    pub fn save_weights(&self, path: &Path, dtype: DType) -> Result<()> {
        let tensors = self.weights()?.into_iter().map(|(k, t)| Ok((k, t.to_dtype(dtype)?))).collect::<Result<Vec<_>>>()?;
        let meta = HashMap::from([(META_KEY.to_string(), serde_json::to_string(&self.net.cfg)?)]);
        safetensors::serialize_to_file(tensors, Some(meta), path).with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }

    /// Weights, moments and step into `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir)?;
        self.save_weights(&dir.join("model.safetensors"), DType::F32)?;
        let mut state: Vec<(String, Tensor)> = self.opt.state().into_iter().collect();
        state.sort_by(|a, b| a.0.cmp(&b.0));
        safetensors::serialize_to_file(state, None, &dir.join("optimizer.safetensors"))?;
        let j = TrainerJson { config: self.net.cfg.clone(), step: self.step, adam_steps: self.opt.steps(), lr: self.lr, warmup: self.warmup, total_steps: self.total_steps };
        std::fs::write(dir.join("trainer.json"), serde_json::to_string_pretty(&j)?)?;
        Ok(())
    }

    /// Continues a trainer saved by [`MotionTrainer::save`].
    pub fn resume(dir: &Path, device: &Device) -> Result<Self> {
        let j: TrainerJson = serde_json::from_str(&std::fs::read_to_string(dir.join("trainer.json")).with_context(|| format!("reading {}/trainer.json", dir.display()))?)?;
        let varmap = VarMap::new();
        let net = MotionNet::new(&j.config, dw_tokenizer::seeded_var_builder(&varmap, 0, DType::F32, device))?;
        load_into(&varmap, &dir.join("model.safetensors"), device)?;
        let mut opt = AdamW::new(&varmap, AdamWConfig { weight_decay: 1e-4, ..AdamWConfig::default() })?;
        let obytes = std::fs::read(dir.join("optimizer.safetensors"))?;
        let ost = safetensors::SafeTensors::deserialize(&obytes).map_err(|e| anyhow::anyhow!("{e}"))?;
        let mut moments = HashMap::new();
        for (name, view) in ost.tensors() {
            moments.insert(name, Tensor::from_raw_buffer(view.data(), convert_dtype(view.dtype())?, view.shape(), device)?);
        }
        opt.load_state(&moments, j.adam_steps)?;
        Ok(Self { net, varmap, opt, step: j.step, lr: j.lr, warmup: j.warmup, total_steps: j.total_steps })
    }
}

/// Sets every variable of `varmap` from the weight file `path` (any float dtype), after
/// checking the file against its own stored config.
fn load_into(varmap: &VarMap, path: &Path, device: &Device) -> Result<()> {
    MotionNet::load(path, device)?;
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let data = varmap.data().lock().map_err(|_| anyhow::anyhow!("poisoned varmap"))?;
    for (name, var) in data.iter() {
        let view = st.tensor(name).map_err(|e| anyhow::anyhow!("{}: {name}: {e}", path.display()))?;
        let t = Tensor::from_raw_buffer(view.data(), convert_dtype(view.dtype())?, view.shape(), device)?.to_dtype(DType::F32)?;
        ensure!(t.dims() == var.dims(), "{}: {name} has shape {:?}, the net expects {:?}", path.display(), t.dims(), var.dims());
        var.set(&t)?;
    }
    Ok(())
}

/// Errors of estimated against true steps, and of the integrated paths at horizons.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct MotionAccuracy {
    pub steps: usize,
    pub dx_mae_m: f64,
    pub dy_mae_m: f64,
    pub yaw_mae_deg: f64,
    /// (horizon in frames, mean position error in metres of the integrated path).
    pub path_error_m: Vec<(usize, f64)>,
}

/// Accumulates [`MotionAccuracy`] over clips.
#[derive(Debug, Default)]
pub struct AccuracyMeter {
    n: usize,
    dx: f64,
    dy: f64,
    yaw: f64,
    horizons: Vec<usize>,
    path: Vec<(f64, usize)>,
}

impl AccuracyMeter {
    pub fn new(horizons: &[usize]) -> Self {
        Self { horizons: horizons.to_vec(), path: vec![(0.0, 0); horizons.len()], ..Default::default() }
    }

    /// Adds one clip: true poses and estimated steps between them (poses.len() - 1).
    pub fn add(&mut self, poses: &[Pose], estimated: &[RelPose]) {
        let truth = dw_data::clip::steps_of(poses);
        for (t, e) in truth.iter().skip(1).zip(estimated) {
            self.n += 1;
            self.dx += (t.dx - e.dx).abs();
            self.dy += (t.dy - e.dy).abs();
            self.yaw += dw_data::clip::wrap_angle(t.dyaw_rad - e.dyaw_rad).to_degrees().abs();
        }
        let path = integrate(poses[0], estimated);
        for (k, &h) in self.horizons.iter().enumerate() {
            if h >= 1 && h <= path.len() {
                let (p, q) = (path[h - 1], poses[h]);
                self.path[k].0 += ((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt();
                self.path[k].1 += 1;
            }
        }
    }

    pub fn finish(&self) -> MotionAccuracy {
        let n = self.n.max(1) as f64;
        MotionAccuracy {
            steps: self.n,
            dx_mae_m: self.dx / n,
            dy_mae_m: self.dy / n,
            yaw_mae_deg: self.yaw / n,
            path_error_m: self.horizons.iter().zip(&self.path).map(|(&h, &(s, c))| (h, s / c.max(1) as f64)).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Frames of a textured plane seen by a camera that slides sideways by `shift` pixels.
    fn shifted(shift: i32, cfg: &MotionConfig) -> RgbImage {
        RgbImage::from_fn(cfg.image_width as u32, cfg.image_height as u32, |x, y| {
            let u = x as i32 + shift;
            let v = ((u * 37 + y as i32 * 11) % 97) as u8;
            image::Rgb([v.wrapping_mul(2), v, 255 - v])
        })
    }

    #[test]
    fn learns_a_synthetic_motion_and_resumes_exactly() -> Result<()> {
        let cfg = MotionConfig::tiny();
        let device = Device::Cpu;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        // dy is proportional to the pixel shift between the frames.
        let batch = |rng: &mut rand_chacha::ChaCha8Rng| -> Result<(Tensor, Tensor)> {
            let mut frames = Vec::new();
            let mut steps = Vec::new();
            for _ in 0..8 {
                let s = rng.random_range(-3..=3);
                frames.push((shifted(0, &cfg), shifted(s, &cfg)));
                steps.push(RelPose { dx: 0.8, dy: s as f64 * 0.01, dyaw_rad: 0.0 });
            }
            let refs: Vec<(&RgbImage, &RgbImage)> = frames.iter().map(|(a, b)| (a, b)).collect();
            Ok((pairs_tensor(&refs, &cfg, &device)?, targets_tensor(&steps, &cfg, &device)?))
        };
        let mut tr = MotionTrainer::new(&cfg, 0, 3e-3, 300, &device)?;
        let (x0, y0) = batch(&mut rng)?;
        let first = tr.step(&x0, &y0)?.loss;
        let mut last = first;
        for _ in 0..150 {
            let (x, y) = batch(&mut rng)?;
            last = tr.step(&x, &y)?.loss;
        }
        assert!(last < first * 0.2, "loss {first} -> {last}");

        // Exact resume: the saved trainer takes the same next step.
        let dir = tempfile::tempdir()?;
        tr.save(dir.path())?;
        let mut again = MotionTrainer::resume(dir.path(), &device)?;
        let (x, y) = batch(&mut rng)?;
        assert_eq!(tr.step(&x, &y)?.loss, again.step(&x, &y)?.loss);
        let path = dir.path().join("m.safetensors");
        tr.save_weights(&path, DType::F32)?;
        let net = MotionNet::load(&path, &device)?;
        let frames = vec![shifted(0, &cfg), shifted(2, &cfg), shifted(4, &cfg)];
        let est = net.estimate(&frames)?;
        assert_eq!(est.len(), 2);
        assert_eq!(est, tr.net().estimate(&frames)?);

        // Fine-tuning starts from exactly the exported weights, and then moves them.
        let mut ft = MotionTrainer::init_from(&path, 1e-3, 10, &device)?;
        assert_eq!(ft.net().estimate(&frames)?, est);
        let (x, y) = batch(&mut rng)?;
        ft.step(&x, &y)?;
        assert_ne!(ft.net().estimate(&frames)?, est);
        Ok(())
    }

    #[test]
    fn accuracy_of_exact_steps_is_zero_and_bad_sizes_are_named() -> Result<()> {
        let poses: Vec<Pose> = (0..31).map(|i| Pose { x: i as f64 * 0.8, y: 0.01 * i as f64, yaw: 0.001 * i as f64 }).collect();
        let steps = dw_data::clip::steps_of(&poses)[1..].to_vec();
        let mut m = AccuracyMeter::new(&[10, 20, 30]);
        m.add(&poses, &steps);
        let acc = m.finish();
        assert_eq!(acc.steps, 30);
        assert!(acc.dx_mae_m < 1e-12 && acc.path_error_m.iter().all(|&(_, e)| e < 1e-9), "{acc:?}");
        let cfg = MotionConfig::tiny();
        let img = RgbImage::new(8, 8);
        let err = pairs_tensor(&[(&img, &img)], &cfg, &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("16x32 frames, got 8x8"), "{err}");
        Ok(())
    }
}
