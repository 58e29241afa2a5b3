//! The pipeline object: a tokenizer, a world model and the pose tokenizer that agree on
//! the image grid, the codebook and the pose vocabularies; loaded from a checkpoint folder
//! or built at random (tests, and the explorer when no weights exist).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use dw_data::{FrameSize, Pose, PoseTokenizer, PoseTokenizerConfig};
use dw_tokenizer::{TokenizerConfig, VideoTokenizer};
use dw_worldmodel::{DrivingWorld, FrameTokens, PoseTokens, TrainConfig, Trainer, WorldModelConfig};
use image::RgbImage;
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::images::{frames_to_tensor, tensor_to_frames};

/// Tokenizer weights inside a checkpoint folder (dw-tokenizer format, config in the metadata).
pub const TOKENIZER_FILE: &str = "tokenizer.safetensors";
/// World-model weights inside a checkpoint folder (dw-worldmodel export with `dw.meta`).
pub const WORLD_FILE: &str = "world.safetensors";
/// Optional description the trainer writes next to the weights (only shown, never required).
const MANIFEST_FILE: &str = "manifest.json";
/// Frames the tokenizer encodes per call; longer contexts go in overlapping chunks.
const ENCODE_CHUNK: usize = 16;

/// Where a pipeline's weights came from.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum PipelineSource {
    /// A checkpoint folder.
    Folder { dir: PathBuf },
    /// A world model's weights paired with a tokenizer's from elsewhere (an ablation
    /// variant trained on the shipped tokenizer's token cache).
    Files { tokenizer: PathBuf, world: PathBuf },
    /// Random weights from a seed ([`Pipeline::tiny_random`]).
    TinyRandom { seed: u64 },
}

/// What a pipeline is: its source, content hash and the parts' sizes.
#[derive(Debug, Clone, Serialize)]
pub struct PipelineInfo {
    pub source: PipelineSource,
    /// Hex SHA-256 naming the weights: of the two files' hashes for a folder or a pair of
    /// files, of the configs and seed for a random pipeline. Same weights, same hash.
    pub hash: String,
    /// Hex SHA-256 of the tokenizer weights (loaded pipelines only).
    pub tokenizer_sha256: Option<String>,
    /// Whose codes the tokenizer makes ([`codes_sha256`]): its own hash, or for a decoder
    /// fine-tune its parent's. World models and token caches are paired by this.
    pub codes_sha256: Option<String>,
    /// Hex SHA-256 of the world-model weights (loaded pipelines only).
    pub world_sha256: Option<String>,
    /// Training steps behind the world model (from its metadata).
    pub world_step: Option<usize>,
    /// `manifest.json` of the folder, if any (for display only).
    pub manifest: Option<serde_json::Value>,
    pub tokenizer: TokenizerConfig,
    pub world: WorldModelConfig,
    /// World-model parameters.
    pub world_params: usize,
}

/// World-pose steps turned into pose tokens.
#[derive(Debug, Clone, PartialEq)]
pub struct PathTokens {
    /// One pair per future step: the motion from the previous pose (the last context pose
    /// for step 0) in its ego frame.
    pub tokens: Vec<PoseTokens>,
    /// Steps with at least one axis outside the bins (clamped to the edge bin).
    pub clamped: Vec<usize>,
    /// The world poses the tokens decode to (what the model is told), from the start pose.
    pub quantized: Vec<Pose>,
}

/// Tokenizer + pose tokenizer + world model. Cheap to clone (weights are shared).
#[derive(Clone)]
pub struct Pipeline {
    tokenizer: Arc<VideoTokenizer>,
    world: DrivingWorld,
    poses: PoseTokenizer,
    info: PipelineInfo,
    device: Device,
}

impl std::fmt::Debug for Pipeline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pipeline").field("info", &self.info).finish_non_exhaustive()
    }
}

/// Whether `dir` holds both weight files of a checkpoint folder.
pub fn files_exist(dir: &Path) -> bool {
    dir.join(TOKENIZER_FILE).is_file() && dir.join(WORLD_FILE).is_file()
}

/// The tokenizer of the tiny random pipeline: the bundled camera's 64x128 frames, 8
/// channels, downsampling 16 -> a 4x8 grid of 64 codes; 4-frame temporal window as `small`.
pub fn tiny_tokenizer_config() -> TokenizerConfig {
    // The unit-test tokenizer, at the camera's size and downsampling 16.
    TokenizerConfig { image_height: 64, image_width: 128, channel_mult: vec![1, 1, 2, 2, 4], mid_attention: false, ..TokenizerConfig::tiny() }
}

/// A tiny world model (width 32, 2 + 1 blocks, 15 context frames as `small`) whose grid and
/// vocabularies match `tokenizer` and the default pose tokenizer.
pub fn tiny_world_config(tokenizer: &TokenizerConfig) -> WorldModelConfig {
    let (h, w) = tokenizer.latent_hw();
    let pose = PoseTokenizerConfig::default();
    WorldModelConfig {
        phi_vocab: pose.dyaw_deg.count as usize,
        v_vocab: (pose.dx.count * pose.dy.count) as usize,
        codebook_size: tokenizer.codebook_size,
        image_h: h,
        image_w: w,
        context_frames: 15,
        ..WorldModelConfig::tiny()
    }
}

/// Writes a checkpoint folder with random weights for these configs, without checking that
/// they fit together (tests of the loader's checks use it): the tokenizer in f32, the world
/// model as its f16 export.
pub fn write_random_checkpoint(dir: &Path, tokenizer: &TokenizerConfig, world: &WorldModelConfig, seed: u64) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let varmap = VarMap::new();
    VideoTokenizer::new(tokenizer, dw_tokenizer::seeded_var_builder(&varmap, seed, DType::F32, &Device::Cpu))?;
    dw_tokenizer::save_varmap(&dir.join(TOKENIZER_FILE), &varmap, tokenizer, DType::F32, None)?;
    let trainer = Trainer::<DrivingWorld>::new(world, TrainConfig { seed, ..TrainConfig::default() }, &Device::Cpu)?;
    trainer.export_f16(dir.join(WORLD_FILE), Some(&file_sha256(&dir.join(TOKENIZER_FILE))?))?;
    Ok(())
}

/// The first 12 hex digits of a hash, for messages.
fn short(sha: &str) -> &str {
    &sha[..sha.len().min(12)]
}

/// Hex SHA-256 of bytes already in memory ([`file_sha256`] for a file on disk).
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// Hex SHA-256 of a file's bytes (how weights are named in manifests and metadata), read in
/// pieces: callers also hash datasets and executables of hundreds of MB.
pub fn file_sha256(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h).with_context(|| format!("reading {}", path.display()))?;
    Ok(format!("{:x}", h.finalize()))
}

/// Whose codes a tokenizer file makes: the parent a decoder fine-tune names
/// ([`dw_tokenizer::read_codes_of`]), else the file's own SHA-256. Two tokenizers with the
/// same value encode every frame to the same codes.
pub fn codes_sha256(tokenizer: &Path) -> Result<String> {
    codes_owner(tokenizer, || file_sha256(tokenizer))
}

/// [`codes_sha256`] with the file's own hash supplied by the caller (asked for only when
/// the file names no parent), for callers that have hashed the file already.
pub fn codes_owner(tokenizer: &Path, own_sha256: impl FnOnce() -> Result<String>) -> Result<String> {
    match dw_tokenizer::read_codes_of(tokenizer)? {
        Some(parent) => Ok(parent),
        None => own_sha256(),
    }
}

/// Checks that the three parts agree; messages name both sides and both numbers.
fn check_compatible(tok: &TokenizerConfig, world: &WorldModelConfig, poses: &PoseTokenizer, files: Option<(&Path, &Path)>) -> Result<()> {
    let (tname, wname) = match files {
        Some((t, w)) => (format!("the tokenizer ({})", t.display()), format!("the world model ({})", w.display())),
        None => ("the tokenizer".to_string(), "the world model".to_string()),
    };
    let (h, w) = tok.latent_hw();
    if (h, w) != (world.image_h, world.image_w) {
        bail!("{tname} makes a {h}x{w} grid of image tokens per frame, but {wname} expects {}x{}", world.image_h, world.image_w);
    }
    if tok.codebook_size != world.codebook_size {
        bail!("{tname} has a codebook of {} codes, but {wname} expects {}", tok.codebook_size, world.codebook_size);
    }
    let (phi, v) = (poses.phi_vocab() as usize, poses.v_vocab() as usize);
    if phi != world.phi_vocab {
        bail!("the pose tokenizer (dw-data default) has {phi} yaw (phi) bins, but {wname} expects a phi vocabulary of {}", world.phi_vocab);
    }
    if v != world.v_vocab {
        bail!("the pose tokenizer (dw-data default) has {v} location (v) tokens, but {wname} expects a v vocabulary of {}", world.v_vocab);
    }
    Ok(())
}

impl Pipeline {
    /// Loads a checkpoint folder (`tokenizer.safetensors` + `world.safetensors`) and checks
    /// that the parts fit together. Errors name the file and the numbers that disagree.
    pub fn load(dir: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let dir = dir.as_ref();
        ensure!(dir.is_dir(), "checkpoint folder {} does not exist (it should hold {TOKENIZER_FILE} and {WORLD_FILE})", dir.display());
        let (tok_path, world_path) = (dir.join(TOKENIZER_FILE), dir.join(WORLD_FILE));
        for (p, what) in [(&tok_path, "dw-tokenizer weights"), (&world_path, "dw-worldmodel weights")] {
            ensure!(p.is_file(), "{} is missing: a checkpoint folder holds {TOKENIZER_FILE} and {WORLD_FILE} ({what})", p.display());
        }
        let mut p = Self::load_files(&tok_path, &world_path, device)?;
        p.info.source = PipelineSource::Folder { dir: dir.to_path_buf() };
        p.info.manifest = std::fs::read(dir.join(MANIFEST_FILE)).ok().and_then(|b| serde_json::from_slice(&b).ok());
        Ok(p)
    }

    /// Loads tokenizer and world-model weights from two files (e.g. an ablation variant's
    /// world model with the tokenizer whose token cache it was trained on), checked as
    /// [`Pipeline::load`] checks a folder. The hash is a folder's with the same two files.
    pub fn load_files(tok_path: &Path, world_path: &Path, device: &Device) -> Result<Self> {
        for (p, what) in [(tok_path, "dw-tokenizer weights"), (world_path, "dw-worldmodel weights")] {
            ensure!(p.is_file(), "{} ({what}) does not exist", p.display());
        }
        let tokenizer = dw_tokenizer::load_with_stored_config(tok_path, device)
            .with_context(|| format!("cannot load the tokenizer {}", tok_path.display()))?;
        let meta = dw_worldmodel::read_meta(world_path).with_context(|| format!("cannot load the world model {}", world_path.display()))?;
        let world: DrivingWorld = dw_worldmodel::load_model(world_path, device)
            .with_context(|| format!("cannot load the world model {}", world_path.display()))?;
        let poses = PoseTokenizer::new(PoseTokenizerConfig::default())?;
        check_compatible(tokenizer.config(), world.config(), &poses, Some((tok_path, world_path)))?;
        let (tok_sha, world_sha) = (file_sha256(tok_path)?, file_sha256(world_path)?);
        let codes_sha = codes_owner(tok_path, || Ok(tok_sha.clone()))?;
        if let Some(want) = meta.tokenizer_sha256.as_deref().filter(|w| *w != codes_sha) {
            let fine_tune = match codes_sha != tok_sha {
                true => format!(", a decoder fine-tune of {}", short(&codes_sha)),
                false => String::new(),
            };
            bail!(
                "the world model ({}) was trained on the codes of tokenizer {}, but the tokenizer ({}) is {}{fine_tune}: a world model reads only its own tokenizer's codes",
                world_path.display(), short(want), tok_path.display(), short(&tok_sha)
            );
        }
        let info = PipelineInfo {
            source: PipelineSource::Files { tokenizer: tok_path.to_path_buf(), world: world_path.to_path_buf() },
            hash: sha256_hex(format!("dw-pipeline/1\n{tok_sha}\n{world_sha}\n").as_bytes()),
            tokenizer_sha256: Some(tok_sha),
            codes_sha256: Some(codes_sha),
            world_sha256: Some(world_sha),
            world_step: Some(meta.step),
            manifest: None,
            tokenizer: tokenizer.config().clone(),
            world: world.config().clone(),
            world_params: world.config().param_count().total,
        };
        Ok(Self { tokenizer: Arc::new(tokenizer), world, poses, info, device: device.clone() })
    }

    /// A consistent pipeline with random weights from `seed` ([`tiny_tokenizer_config`],
    /// [`tiny_world_config`]): 64x128 frames, fast enough for tests and for serving when no
    /// trained weights exist. Same seed, same weights.
    pub fn tiny_random(seed: u64) -> Result<Self> {
        let tok_cfg = tiny_tokenizer_config();
        let world_cfg = tiny_world_config(&tok_cfg);
        let device = Device::Cpu;
        let tok_vars = VarMap::new();
        let tokenizer = VideoTokenizer::new(&tok_cfg, dw_tokenizer::seeded_var_builder(&tok_vars, seed, DType::F32, &device))?;
        let world_vars = VarMap::new();
        let world = DrivingWorld::new(&world_cfg, dw_worldmodel::seeded_var_builder(&world_vars, seed, DType::F32, &device))?;
        let poses = PoseTokenizer::new(PoseTokenizerConfig::default())?;
        check_compatible(&tok_cfg, &world_cfg, &poses, None)?;
        let described = format!("dw-pipeline/tiny-random/1\n{seed}\n{}\n{}\n", serde_json::to_string(&tok_cfg)?, serde_json::to_string(&world_cfg)?);
        let info = PipelineInfo {
            source: PipelineSource::TinyRandom { seed },
            hash: sha256_hex(described.as_bytes()),
            tokenizer_sha256: None,
            codes_sha256: None,
            world_sha256: None,
            world_step: None,
            manifest: None,
            tokenizer: tok_cfg,
            world_params: world_cfg.param_count().total,
            world: world_cfg,
        };
        Ok(Self { tokenizer: Arc::new(tokenizer), world, poses, info, device })
    }

    /// Source, hash and configs.
    pub fn info(&self) -> &PipelineInfo {
        &self.info
    }

    /// The content hash (hex SHA-256), see [`PipelineInfo::hash`].
    pub fn hash(&self) -> &str {
        &self.info.hash
    }

    /// Size of the frames it reads and makes.
    pub fn frame_size(&self) -> FrameSize {
        let c = self.tokenizer.config();
        FrameSize { height: c.image_height as u32, width: c.image_width as u32 }
    }

    /// The world model.
    pub fn world(&self) -> &DrivingWorld {
        &self.world
    }

    /// The video tokenizer.
    pub fn tokenizer(&self) -> &VideoTokenizer {
        &self.tokenizer
    }

    /// The world model's config (grid, vocabularies, context frames, layers, heads).
    pub fn world_config(&self) -> &WorldModelConfig {
        self.world.config()
    }

    /// The tokenizer's config.
    pub fn tokenizer_config(&self) -> &TokenizerConfig {
        self.tokenizer.config()
    }

    /// The pose tokenizer (dw-data default bins).
    pub fn pose_tokenizer(&self) -> &PoseTokenizer {
        &self.poses
    }

    pub(crate) fn device(&self) -> &Device {
        &self.device
    }

    /// Frames the tokenizer's temporal layers look back over (1 without them): a frame's
    /// codes and its decoding depend on this many frames, itself included.
    pub fn temporal_window(&self) -> usize {
        self.tokenizer.config().context_window()
    }

    /// Image codes of consecutive frames of one clip, raster order per frame. Causal with
    /// the tokenizer's sliding window, so long clips are encoded in overlapping chunks with
    /// the same result as one call.
    pub fn encode_frames(&self, frames: &[RgbImage]) -> Result<Vec<Vec<u32>>> {
        let size = self.frame_size();
        let n = self.world.config().image_tokens();
        let overlap = self.temporal_window() - 1;
        let mut out = Vec::with_capacity(frames.len());
        let mut start = 0;
        while start < frames.len() {
            let end = (start + ENCODE_CHUNK).min(frames.len());
            let from = start.saturating_sub(overlap);
            let x = frames_to_tensor(&frames[from..end], size.height, size.width, &self.device)
                .with_context(|| format!("frames {from}..{end}"))?;
            let codes = self.tokenizer.encode(&x)?.codes.flatten_all()?.to_vec1::<u32>()?; // (1, T, h, w)
            out.extend(codes.chunks(n).skip(start - from).map(|c| c.to_vec()));
            start = end;
        }
        Ok(out)
    }

    /// Frames through the tokenizer and back, each decoded from the sliding window of codes
    /// ending at it, exactly as a rollout decodes its frames. On a true future this is the
    /// best any world model on this tokenizer can show.
    pub fn reconstruct(&self, frames: &[RgbImage]) -> Result<Vec<RgbImage>> {
        self.decode_frames(&self.encode_frames(frames)?)
    }

    /// Frames of consecutive code rows (raster order per frame), each decoded from the
    /// sliding window of codes ending at it, as a rollout decodes.
    pub fn decode_frames(&self, codes: &[Vec<u32>]) -> Result<Vec<RgbImage>> {
        let (lh, lw) = self.tokenizer.config().latent_hw();
        if let Some((k, row)) = codes.iter().enumerate().find(|(_, r)| r.len() != lh * lw) {
            bail!("frame {k} has {} codes, the tokenizer's grid has {}", row.len(), lh * lw);
        }
        if codes.is_empty() {
            return Ok(Vec::new());
        }
        let t = Tensor::from_vec(codes.concat(), (1, codes.len(), lh, lw), &self.device)?;
        tensor_to_frames(&self.tokenizer.decode_streaming(&t, 0)?.squeeze(0)?)
    }

    /// The token rows of a context clip: image codes from the tokenizer over the whole
    /// context, pose tokens from `encode_clip` (the first frame carries the zero step, as in
    /// the token cache the world model trains on).
    pub fn tokenize_context(&self, frames: &[RgbImage], poses: &[Pose]) -> Result<Vec<FrameTokens>> {
        ensure!(!frames.is_empty(), "a context needs at least one frame");
        ensure!(frames.len() == poses.len(), "the context has {} frames but {} poses", frames.len(), poses.len());
        let enc = self.poses.encode_clip(poses).map_err(|e| anyhow::anyhow!("context poses: {e}"))?;
        let codes = self.encode_frames(frames)?;
        Ok(codes
            .into_iter()
            .zip(enc.tokens)
            .map(|(image, p)| FrameTokens { pose: PoseTokens { phi: p.phi, v: p.v }, image })
            .collect())
    }

    /// Pose tokens of a world-pose path: step k is the motion from pose k-1 (from `start`,
    /// the last context pose, for k = 0) in that pose's ego frame. Steps outside the bins
    /// are clamped and listed.
    pub fn path_tokens(&self, start: Pose, path: &[Pose]) -> Result<PathTokens> {
        ensure!(start.is_finite(), "the start pose is not finite: {start:?}");
        let mut tokens = Vec::with_capacity(path.len());
        let mut clamped = Vec::new();
        let mut prev = start;
        for (k, p) in path.iter().enumerate() {
            ensure!(p.is_finite(), "path pose {k} is not finite: {p:?}");
            let enc = self.poses.encode(prev.step_to(p)).map_err(|e| anyhow::anyhow!("path step {k}: {e}"))?;
            if enc.clamped.any() {
                clamped.push(k);
            }
            tokens.push(PoseTokens { phi: enc.tokens.phi, v: enc.tokens.v });
            prev = *p;
        }
        let quantized = self.decode_poses(start, &tokens)?;
        Ok(PathTokens { tokens, clamped, quantized })
    }

    /// The reference of pose guidance for a step: the same speed, no turn, no side step.
    pub fn without_turn(&self, tokens: PoseTokens) -> PoseTokens {
        let t = self.poses.without_turn(dw_data::PoseTokens { phi: tokens.phi, v: tokens.v });
        PoseTokens { phi: t.phi, v: t.v }
    }

    /// World poses from composing the decoded steps of `tokens` onto `start` (eq. 8).
    pub fn decode_poses(&self, start: Pose, tokens: &[PoseTokens]) -> Result<Vec<Pose>> {
        let t: Vec<dw_data::PoseTokens> = tokens.iter().map(|p| dw_data::PoseTokens { phi: p.phi, v: p.v }).collect();
        self.poses.decode_to_global(start, &t).map_err(|e| anyhow::anyhow!("{e}"))
    }

    /// Token rows -> a (1, T, n+2) tensor on the model's device, range-checked.
    pub(crate) fn context_tensor(&self, context: &[FrameTokens]) -> Result<Tensor> {
        dw_worldmodel::tokens_from_frames(self.world.config(), &[context.to_vec()], &self.device)
    }
}
