//! Checkpoints: safetensors weights with the config in their metadata, the AdamW moments,
//! and a JSON file with the step and RNG state, so training resumes exactly. Also the f16
//! export for shipping (one self-describing safetensors file).
//!
//! Layout of a checkpoint directory:
//! - `model.safetensors`: f32 weights; metadata `dw.meta` = JSON [`CheckpointMeta`].
//! - `optimizer.safetensors`: AdamW moments `m.NAME`, `v.NAME`.
//! - `trainer.json`: [`TrainerState`] (meta, train config, step, RMS RNG position).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::WorldModelConfig;
use crate::init::seeded_var_builder;
use crate::train::{new_optimizer, TrainConfig, Trainer, WorldModel};
use dw_optim::Rewarm;

/// Version of the checkpoint layout.
pub const FORMAT_VERSION: u32 = 1;
pub const META_KEY: &str = "dw.meta";

/// What a weight file says about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Layout version.
    pub format: u32,
    /// `drivingworld` or `gpt2`.
    pub arch: String,
    /// The model config.
    pub model: WorldModelConfig,
    /// Training steps behind these weights.
    pub step: usize,
    /// Hex SHA-256 of the tokenizer file whose codes the weights were trained on, when
    /// known: a world model reads only its own tokenizer's codes, so loaders check it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tokenizer_sha256: Option<String>,
}

/// Trainer state beyond the weights and moments.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    pub meta: CheckpointMeta,
    pub train: TrainConfig,
    /// AdamW updates taken (bias correction).
    pub adam_steps: usize,
    /// RMS stream: seed (hex), stream id and word position (decimal u128).
    pub rng_seed: String,
    pub rng_stream: u64,
    pub rng_word_pos: String,
    #[serde(default)]
    pub rewarm: Option<Rewarm>,
}

fn sorted_vars(varmap: &VarMap) -> Result<Vec<(String, Tensor)>> {
    let data = varmap.data().lock().map_err(|_| anyhow::anyhow!("poisoned varmap"))?;
    let mut out: Vec<(String, Tensor)> = data.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// Writes named tensors as `dtype` with optional metadata.
fn write_tensors(tensors: Vec<(String, Tensor)>, dtype: DType, meta: Option<&CheckpointMeta>, path: &Path) -> Result<()> {
    let tensors = tensors
        .into_iter()
        .map(|(k, t)| Ok((k, t.to_dtype(dtype)?.contiguous()?)))
        .collect::<candle_core::Result<Vec<_>>>()?;
    let info = match meta {
        Some(m) => Some(HashMap::from([(META_KEY.to_string(), serde_json::to_string(m)?)])),
        None => None,
    };
    safetensors::serialize_to_file(tensors, info, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Reads a safetensors file (with its `dw.meta`, if any) into f32 tensors on `device`.
fn read_tensors(path: &Path, device: &Device) -> Result<(Option<CheckpointMeta>, HashMap<String, Tensor>)> {
    let buf = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&buf)
        .map_err(|e| anyhow::anyhow!("{} is not a valid safetensors file ({e}); truncated?", path.display()))?;
    let meta = match header.metadata().as_ref().and_then(|m| m.get(META_KEY)) {
        Some(json) => Some(serde_json::from_str(json).with_context(|| format!("{}: bad {META_KEY} metadata", path.display()))?),
        None => None,
    };
    let tensors = candle_core::safetensors::load_buffer(&buf, device)
        .map_err(|e| anyhow::anyhow!("{}: cannot read tensors ({e}); truncated?", path.display()))?;
    let tensors = tensors
        .into_iter()
        .map(|(k, t)| Ok((k, t.to_dtype(DType::F32)?)))
        .collect::<candle_core::Result<HashMap<_, _>>>()?;
    Ok((meta, tensors))
}

/// Copies `tensors` into the variables of `varmap`: same names, same shapes, or an error
/// naming the first mismatch.
fn set_vars(varmap: &VarMap, tensors: &HashMap<String, Tensor>, what: &str) -> Result<()> {
    let data = varmap.data().lock().map_err(|_| anyhow::anyhow!("poisoned varmap"))?;
    let mut missing: Vec<&String> = data.keys().filter(|k| !tensors.contains_key(*k)).collect();
    let mut extra: Vec<&String> = tensors.keys().filter(|k| !data.contains_key(*k)).collect();
    missing.sort();
    extra.sort();
    if !missing.is_empty() || !extra.is_empty() {
        bail!(
            "{what} does not match the config: {} tensors missing (first {:?}), {} unexpected (first {:?})",
            missing.len(),
            missing.first(),
            extra.len(),
            extra.first()
        );
    }
    for (name, var) in data.iter() {
        let t = &tensors[name];
        if t.dims() != var.dims() {
            bail!("{what}: tensor {name} has shape {:?}, the config expects {:?}", t.shape(), var.shape());
        }
        var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
    }
    Ok(())
}

/// Builds a model of `meta.model` and fills it with `tensors`.
fn model_from<M: WorldModel>(meta: &CheckpointMeta, tensors: &HashMap<String, Tensor>, device: &Device, what: &str) -> Result<(M, VarMap)> {
    if meta.format != FORMAT_VERSION {
        bail!("{what}: checkpoint format {} is not supported (this build reads {FORMAT_VERSION})", meta.format);
    }
    if meta.arch != M::ARCH {
        bail!("{what}: checkpoint holds a {:?} model, expected {:?}", meta.arch, M::ARCH);
    }
    meta.model.validate().with_context(|| format!("{what}: bad config"))?;
    let varmap = VarMap::new();
    let model = M::build(&meta.model, seeded_var_builder(&varmap, 0, DType::F32, device))?;
    set_vars(&varmap, tensors, what)?;
    Ok((model, varmap))
}

/// Loads a model from a weight file (`model.safetensors` of a checkpoint, or an f16 export)
/// or from a checkpoint directory.
pub fn load_model<M: WorldModel>(path: impl AsRef<Path>, device: &Device) -> Result<M> {
    let mut path = path.as_ref().to_path_buf();
    if path.is_dir() {
        path = path.join("model.safetensors");
    }
    let (meta, tensors) = read_tensors(&path, device)?;
    let meta = meta.ok_or_else(|| anyhow::anyhow!("{} has no {META_KEY} metadata (not a world-model checkpoint)", path.display()))?;
    Ok(model_from::<M>(&meta, &tensors, device, &path.display().to_string())?.0)
}

/// Loads weights from any safetensors file (ours or foreign, f32 or f16) into a model built
/// from `cfg`, checking every name and shape against it. A file's own metadata, if any,
/// must agree with `cfg`.
pub fn load_weights<M: WorldModel>(path: impl AsRef<Path>, cfg: &WorldModelConfig, device: &Device) -> Result<M> {
    let path = path.as_ref();
    let (meta, tensors) = read_tensors(path, device)?;
    if let Some(meta) = &meta {
        if &meta.model != cfg || meta.arch != M::ARCH {
            bail!("{}: its metadata describes a different model ({} {:?}) than the config given", path.display(), meta.arch, meta.model);
        }
    }
    let meta = CheckpointMeta { format: FORMAT_VERSION, arch: M::ARCH.to_string(), model: cfg.clone(), step: 0, tokenizer_sha256: None };
    Ok(model_from::<M>(&meta, &tensors, device, &path.display().to_string())?.0)
}

/// Reads only the metadata of a weight file.
pub fn read_meta(path: impl AsRef<Path>) -> Result<CheckpointMeta> {
    let path = path.as_ref();
    let (meta, _) = read_tensors(path, &Device::Cpu)?;
    meta.ok_or_else(|| anyhow::anyhow!("{} has no {META_KEY} metadata", path.display()))
}

impl<M: WorldModel> Trainer<M> {
    fn meta(&self) -> CheckpointMeta {
        CheckpointMeta { format: FORMAT_VERSION, arch: M::ARCH.to_string(), model: self.model.config().clone(), step: self.step, tokenizer_sha256: None }
    }

    /// Saves weights, AdamW moments and trainer state into `dir` (created if needed).
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let meta = self.meta();
        write_tensors(sorted_vars(&self.varmap)?, DType::F32, Some(&meta), &dir.join("model.safetensors"))?;
        let mut state: Vec<(String, Tensor)> = self.opt.state().into_iter().collect();
        state.sort_by(|a, b| a.0.cmp(&b.0));
        write_tensors(state, DType::F32, None, &dir.join("optimizer.safetensors"))?;
        let trainer = TrainerState {
            meta,
            train: self.cfg,
            adam_steps: self.opt.steps(),
            rng_seed: self.rng.get_seed().iter().map(|b| format!("{b:02x}")).collect(),
            rng_stream: self.rng.get_stream(),
            rng_word_pos: self.rng.get_word_pos().to_string(),
            rewarm: self.rewarm,
        };
        std::fs::write(dir.join("trainer.json"), serde_json::to_string_pretty(&trainer)?)?;
        Ok(())
    }

    /// Resumes a trainer saved by [`Trainer::save`]: the next step is the one that would
    /// have followed (same weights, moments, schedule position and RMS draws).
    pub fn resume(dir: impl AsRef<Path>, device: &Device) -> Result<Self> {
        use rand::SeedableRng;
        let dir = dir.as_ref();
        let state_path = dir.join("trainer.json");
        let text = std::fs::read_to_string(&state_path).with_context(|| format!("reading {}", state_path.display()))?;
        let state: TrainerState = serde_json::from_str(&text).with_context(|| format!("parsing {}", state_path.display()))?;
        let weights = dir.join("model.safetensors");
        let (meta, tensors) = read_tensors(&weights, device)?;
        if meta.as_ref() != Some(&state.meta) {
            bail!("{} and {} describe different checkpoints", weights.display(), state_path.display());
        }
        let (model, varmap) = model_from::<M>(&state.meta, &tensors, device, &weights.display().to_string())?;
        let mut opt = new_optimizer(&varmap, state.train.adamw)?;
        let (_, moments) = read_tensors(&dir.join("optimizer.safetensors"), device)?;
        opt.load_state(&moments, state.adam_steps)?;
        let seed = parse_seed(&state.rng_seed)?;
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(state.rng_stream);
        rng.set_word_pos(state.rng_word_pos.parse::<u128>().context("bad rng_word_pos")?);
        Ok(Self { model, varmap, opt, cfg: state.train, step: state.meta.step, rng, rewarm: state.rewarm })
    }

    /// Continues from exported weights (e.g. the shipped f16 file, whose metadata names
    /// the step it reached), for when the exact checkpoint is lost: the weights and the
    /// schedule position carry over; Adam moments start from zero, so the learning rate
    /// ramps back up over `rewarm_steps`, and the RMS stream restarts from `cfg.seed`
    /// offset by the step.
    pub fn warm_start(weights: impl AsRef<Path>, cfg: TrainConfig, rewarm_steps: usize, device: &Device) -> Result<Self> {
        use rand::SeedableRng;
        let weights = weights.as_ref();
        let what = weights.display().to_string();
        let (meta, tensors) = read_tensors(weights, device)?;
        let meta = meta.ok_or_else(|| anyhow::anyhow!("{what} has no {META_KEY} metadata"))?;
        if meta.step >= cfg.total_steps {
            bail!("{what} is at step {}, past the schedule's end ({})", meta.step, cfg.total_steps);
        }
        cfg.validate()?;
        let (model, varmap) = model_from::<M>(&meta, &tensors, device, &what)?;
        let opt = new_optimizer(&varmap, cfg.adamw)?;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ (meta.step as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
        rng.set_stream(1);
        Ok(Self { model, varmap, opt, cfg, step: meta.step, rng, rewarm: Some(Rewarm { from: meta.step, steps: rewarm_steps }) })
    }

    /// Grows the image vocabulary for a tokenizer whose codebook grew (`train tokenizer
    /// --grow-codebook`): code `j` starts as code `parents[j]`, its embedding and head row
    /// copied, and the head bias of the codes sharing a parent drops by ln(their number), so
    /// the model still gives each old code's meaning the probability it gave the code. The
    /// old codes are their own parents. Only before a run's first step (a warm start).
    pub fn grow_image_vocab(&mut self, parents: &[usize]) -> Result<()> {
        let old = self.model.config().codebook_size;
        if parents.len() <= old {
            bail!("the image vocabulary has {old} codes already: grow it to more than that, not {}", parents.len());
        }
        if self.opt.steps() > 0 {
            bail!("the image vocabulary can only grow before a run's first step ({} taken)", self.opt.steps());
        }
        if let Some((j, &p)) = parents.iter().enumerate().find(|&(j, &p)| if j < old { p != j } else { p >= old }) {
            bail!("code {j} cannot start as code {p}: old codes keep their own rows and new ones take an old code's (< {old})");
        }
        let mut copies = vec![0u32; old];
        for &p in parents {
            copies[p] += 1;
        }
        let device = self.varmap.all_vars().first().map(|v| v.device().clone()).unwrap_or(Device::Cpu);
        let index = Tensor::from_vec(parents.iter().map(|&p| p as u32).collect::<Vec<_>>(), parents.len(), &device)?;
        let shared = Tensor::from_vec(parents.iter().map(|&p| (copies[p] as f32).ln()).collect::<Vec<_>>(), parents.len(), &device)?;
        let mut tensors: HashMap<String, Tensor> = sorted_vars(&self.varmap)?.into_iter().collect();
        // Every tensor indexed by image code, and the axis that runs over the codes.
        for (name, axis) in [("embed.image.weight", 0), ("head_image.weight", 1), ("head_image.bias", 0)] {
            let t = tensors.get(name).ok_or_else(|| anyhow::anyhow!("a {} model has no {name}: its image vocabulary cannot grow", M::ARCH))?;
            let mut grown = t.index_select(&index, axis)?;
            if name == "head_image.bias" {
                grown = (grown - &shared)?;
            }
            tensors.insert(name.to_string(), grown);
        }
        let mut meta = self.meta();
        meta.model.codebook_size = parents.len();
        let (model, varmap) = model_from::<M>(&meta, &tensors, &device, "the grown world model")?;
        self.opt = new_optimizer(&varmap, self.cfg.adamw)?;
        self.model = model;
        self.varmap = varmap;
        Ok(())
    }

    /// Writes the weights as one f16 safetensors file with the config in its metadata
    /// (half the size; [`load_model`] reads it back as f32), naming the tokenizer whose
    /// codes they were trained on when given.
    pub fn export_f16(&self, path: impl AsRef<Path>, tokenizer_sha256: Option<&str>) -> Result<()> {
        let meta = CheckpointMeta { tokenizer_sha256: tokenizer_sha256.map(str::to_string), ..self.meta() };
        write_tensors(sorted_vars(&self.varmap)?, DType::F16, Some(&meta), path.as_ref())
    }
}

fn parse_seed(hex: &str) -> Result<[u8; 32]> {
    if hex.len() != 64 {
        bail!("rng_seed must be 64 hex digits, got {}", hex.len());
    }
    let mut seed = [0u8; 32];
    for (i, b) in seed.iter_mut().enumerate() {
        *b = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).context("bad rng_seed")?;
    }
    Ok(seed)
}
