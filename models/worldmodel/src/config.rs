//! World-model configuration (DrivingWorld, sec. 3.3) and its named presets.
//!
//! One serde struct mirrors the checkpoint JSON; every field has a default so older
//! checkpoints keep loading. Presets are one-line factories with their parameter counts.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// Random masking strategy (paper sec. 3.3, "Random Masking Strategy").
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RmsConfig {
    /// Corrupt training inputs at all (the ablation switch).
    pub enabled: bool,
    /// Probability that a training sequence is corrupted at all (paper: 0.5).
    pub epsilon: f64,
    /// Probability that each input token of a corrupted sequence is replaced by a random
    /// index of its own vocabulary (paper: 0.3). There is no [MASK] token.
    pub eta: f64,
}

impl Default for RmsConfig {
    fn default() -> Self {
        Self { enabled: true, epsilon: 0.5, eta: 0.3 }
    }
}

/// The DrivingWorld world model: next-frame AR module + internal-frame AR module.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct WorldModelConfig {
    /// Orientation token vocabulary (phi); ours: 255 yaw bins.
    pub phi_vocab: usize,
    /// Location token vocabulary (v = x_bin * y_bins + y_bin); ours: 128 * 33.
    pub v_vocab: usize,
    /// Image codebook size (q).
    pub codebook_size: usize,
    /// Latent grid height h; a frame has n = h * w image tokens in raster order.
    pub image_h: usize,
    /// Latent grid width w.
    pub image_w: usize,
    /// Frames the model looks back over (paper: 15). Training samples have up to
    /// `context_frames + 1` frames; rollouts slide a window of this many frames.
    pub context_frames: usize,
    /// Width C of every block.
    pub n_embd: usize,
    /// Attention heads (head dim = n_embd / n_head).
    pub n_head: usize,
    /// Next-frame blocks (temporal + fusion attention + MLP); paper: 12.
    pub n_next_frame_layers: usize,
    /// Internal-frame blocks (causal in-frame attention + MLP); paper: 6.
    pub n_internal_layers: usize,
    /// MLP hidden width = mlp_ratio * n_embd (GELU).
    pub mlp_ratio: usize,
    /// Balanced attention (paper eq. 6) in the fusion and internal-frame attentions.
    pub balanced_attention: bool,
    /// Random masking strategy applied by the trainer.
    pub rms: RmsConfig,
    /// Epsilon of the LayerNorms and QK RMSNorms.
    pub norm_eps: f64,
    /// Std of the normal weight init (GPT-2: 0.02; residual projections are scaled down
    /// by 1/sqrt(2 * depth)).
    pub init_std: f64,
}

impl Default for WorldModelConfig {
    fn default() -> Self {
        Self::small()
    }
}

/// Parameter counts of the parts of a config, computed without allocating weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ParamCount {
    /// Token tables, [sos], slot and 2D position embeddings.
    pub embeddings: usize,
    /// All next-frame blocks.
    pub next_frame: usize,
    /// All internal-frame blocks.
    pub internal_frame: usize,
    /// Final norm and the phi / v / image heads.
    pub heads: usize,
    /// Sum of the above.
    pub total: usize,
}

impl WorldModelConfig {
    /// Unit tests: 2x3 image tokens, width 32, 5 context frames; a training step takes
    /// milliseconds. 48.7k parameters.
    pub fn tiny() -> Self {
        Self {
            phi_vocab: 11,
            v_vocab: 13,
            codebook_size: 17,
            image_h: 2,
            image_w: 3,
            context_frames: 5,
            n_embd: 32,
            n_head: 4,
            n_next_frame_layers: 2,
            n_internal_layers: 1,
            mlp_ratio: 4,
            balanced_attention: true,
            rms: RmsConfig::default(),
            norm_eps: 1e-5,
            init_std: 0.02,
        }
    }

    /// The shipped default, sized by measurement on the 2-core build machine (see the crate
    /// docs): 8x16 image tokens, 15 context frames, width 192, 6 heads, 4 + 2 blocks.
    /// 5.38M parameters (GPT-2 baseline at the same width/depth: 4.79M).
    pub fn small() -> Self {
        Self {
            phi_vocab: 255,
            v_vocab: 128 * 33,
            codebook_size: 1024,
            image_h: 8,
            image_w: 16,
            context_frames: 15,
            n_embd: 192,
            n_head: 6,
            n_next_frame_layers: 4,
            n_internal_layers: 2,
            mlp_ratio: 4,
            balanced_attention: true,
            rms: RmsConfig::default(),
            norm_eps: 1e-5,
            init_std: 0.02,
        }
    }

    /// The paper's scale (official release: 12 + 6 blocks, width 1536, 16 heads, 16x32
    /// image tokens, codebook 16384, 512 yaw bins, 128x128 location bins, 15 context
    /// frames). 0.725B parameters by our count (GPT-2 baseline: 0.612B); the paper says 1B.
    pub fn paper() -> Self {
        Self {
            phi_vocab: 512,
            v_vocab: 128 * 128,
            codebook_size: 16384,
            image_h: 16,
            image_w: 32,
            context_frames: 15,
            n_embd: 1536,
            n_head: 16,
            n_next_frame_layers: 12,
            n_internal_layers: 6,
            mlp_ratio: 4,
            balanced_attention: true,
            rms: RmsConfig::default(),
            norm_eps: 1e-5,
            init_std: 0.02,
        }
    }

    /// Names accepted by [`WorldModelConfig::preset`].
    pub const PRESETS: [&'static str; 3] = ["tiny", "small", "paper"];

    /// A preset by name: `tiny`, `small` or `paper`.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "tiny" => Ok(Self::tiny()),
            "small" => Ok(Self::small()),
            "paper" => Ok(Self::paper()),
            other => bail!("unknown world-model preset {other:?}; expected one of {:?}", Self::PRESETS),
        }
    }

    /// Image tokens per frame, n = h * w.
    pub fn image_tokens(&self) -> usize {
        self.image_h * self.image_w
    }

    /// Tokens per frame, n + 2 (phi, v, then the image tokens).
    pub fn frame_tokens(&self) -> usize {
        self.image_tokens() + 2
    }

    /// Head dimension.
    pub fn head_dim(&self) -> usize {
        self.n_embd / self.n_head
    }

    /// Total depth used for the residual-projection init scale and the GPT-2 baseline.
    pub fn depth(&self) -> usize {
        self.n_next_frame_layers + self.n_internal_layers
    }

    /// Vocabulary size of slot `s` of a frame (0: phi, 1: v, else image).
    pub fn slot_vocab(&self, slot: usize) -> usize {
        match slot {
            0 => self.phi_vocab,
            1 => self.v_vocab,
            _ => self.codebook_size,
        }
    }

    /// Checks the config is usable; every constructor calls this.
    pub fn validate(&self) -> Result<()> {
        let named = [
            ("phi_vocab", self.phi_vocab),
            ("v_vocab", self.v_vocab),
            ("codebook_size", self.codebook_size),
            ("image_h", self.image_h),
            ("image_w", self.image_w),
            ("context_frames", self.context_frames),
            ("n_embd", self.n_embd),
            ("n_head", self.n_head),
            ("n_next_frame_layers", self.n_next_frame_layers),
            ("n_internal_layers", self.n_internal_layers),
            ("mlp_ratio", self.mlp_ratio),
        ];
        for (name, value) in named {
            if value == 0 {
                bail!("world-model config: {name} must be > 0");
            }
        }
        if !self.n_embd.is_multiple_of(self.n_head) {
            bail!("world-model config: n_embd {} is not divisible by n_head {}", self.n_embd, self.n_head);
        }
        for (name, p) in [("rms.epsilon", self.rms.epsilon), ("rms.eta", self.rms.eta)] {
            if !(0.0..=1.0).contains(&p) {
                bail!("world-model config: {name} = {p} is not a probability");
            }
        }
        if !(self.norm_eps.is_finite() && self.norm_eps > 0.0 && self.init_std.is_finite() && self.init_std > 0.0) {
            bail!("world-model config: norm_eps and init_std must be > 0");
        }
        // Token ids travel as u32.
        let max_vocab = self.phi_vocab.max(self.v_vocab).max(self.codebook_size);
        if max_vocab > u32::MAX as usize {
            bail!("world-model config: vocabulary {max_vocab} does not fit u32 ids");
        }
        Ok(())
    }

    /// Parameter count of the DrivingWorld model built from this config, without
    /// allocating it (a test checks it against the built model).
    pub fn param_count(&self) -> ParamCount {
        let c = self.n_embd;
        let ln = 2 * c;
        // Block linears have no bias; QK-norm has a weight per head dim for q and k.
        let attn = 4 * c * c + 2 * self.head_dim();
        let mlp = 2 * self.mlp_ratio * c * c;
        // Temporal attention carries a learned relative-time bias per head.
        let temporal_bias = self.n_head * self.context_frames;
        let next_frame_block = 3 * ln + 2 * attn + temporal_bias + mlp;
        let internal_block = 2 * ln + attn + mlp;
        let embeddings = (self.phi_vocab + self.v_vocab + self.codebook_size) * c
            + c // [sos]
            + 2 * c // phi / v slot embeddings
            + (self.image_h + self.image_w) * c;
        let heads = ln + (c + 1) * (self.phi_vocab + self.v_vocab + self.codebook_size);
        let next_frame = self.n_next_frame_layers * next_frame_block;
        let internal_frame = self.n_internal_layers * internal_block;
        ParamCount {
            embeddings,
            next_frame,
            internal_frame,
            heads,
            total: embeddings + next_frame + internal_frame + heads,
        }
    }

    /// Parses a config from JSON (fields missing from the JSON take the `small` values).
    pub fn from_json(text: &str) -> Result<Self> {
        let cfg: Self = serde_json::from_str(text)?;
        cfg.validate()?;
        Ok(cfg)
    }
}
