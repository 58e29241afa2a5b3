//! Architecture config of the temporal-aware VQ tokenizer, with named presets.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// The architecture: everything that decides the checkpoint's tensor names and shapes.
/// Loss weights and optimiser settings live in `TrainConfig`, so changing them never
/// invalidates a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TokenizerConfig {
    /// Frame height in pixels (a multiple of the downsampling factor).
    pub image_height: usize,
    /// Frame width in pixels.
    pub image_width: usize,
    /// Width of the first conv level; level i has `channels * channel_mult[i]`.
    pub channels: usize,
    /// One entry per resolution level; `len() - 1` stride-2 downsamplings.
    pub channel_mult: Vec<usize>,
    /// ResBlocks per level in the encoder (the decoder has one more, as in VQGAN).
    pub num_res_blocks: usize,
    /// Width of the latent around the quantizer, where the temporal layers run.
    pub z_channels: usize,
    /// Spatial self-attention in the middle blocks (lowest resolution), as in VQGAN.
    pub mid_attention: bool,
    /// GroupNorm groups; must divide every channel count.
    pub norm_groups: usize,
    /// Number of codebook entries K.
    pub codebook_size: usize,
    /// Dimension of a code (the codebook is l2-normalised, LlamaGen style).
    pub code_dim: usize,
    /// Causal temporal attention before and after the quantizer (the paper's tokenizer);
    /// `false` gives the per-frame baseline of the ablation.
    pub temporal: bool,
    /// How many frames (including the current one) a temporal layer attends to.
    pub temporal_window: usize,
    /// Attention heads of the temporal layers.
    pub temporal_heads: usize,
    /// Hidden width of the temporal MLP as a multiple of `z_channels`.
    pub temporal_mlp_ratio: usize,
    /// ResBlocks each decoder level has beyond VQGAN's `num_res_blocks + 1`: capacity grown
    /// into a trained decoder (`train tokenizer --decoder-only --grow-decoder N`). Left out
    /// of the JSON when zero, so configs written before it read and hash as they did.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub decoder_extra_blocks: usize,
    /// A decoder laid out on its own instead of as the encoder's mirror: the real-time
    /// decoder ([`DecoderLayout::fast`]). Left out of the JSON when absent, so configs
    /// written before it read and hash as they did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decoder: Option<DecoderLayout>,
}

/// Widths, depths and upsamplers of a decoder that does not mirror the encoder. Lists run
/// over the levels as `channel_mult` does: index 0 is the full resolution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecoderLayout {
    /// Channels of each level.
    pub widths: Vec<usize>,
    /// ResBlocks of each level (0 is allowed: the level only resamples).
    pub blocks: Vec<usize>,
    /// Levels entered by pixel shuffle (a 1x1 conv at the lower resolution to 4x the new
    /// level's width, then depth-to-space) instead of nearest upsampling and a 3x3 conv at
    /// the higher resolution, which costs 9 x (4 x the width) as many multiplies.
    pub shuffle_into: Vec<usize>,
}

impl DecoderLayout {
    /// The real-time decoder (issue 41): capacity where pixels are few. `small`'s widths
    /// and conv upsamplers at the three low levels (so a trained `small` decoder's first
    /// blocks carry over), 3-4 ResBlocks there instead of v6's 10, and a thin
    /// full-resolution level (16 channels, one ResBlock) entered by pixel shuffle:
    /// 1.49 GFLOP per 64x128 frame against v6's 6.2 (`TokenizerCost`).
    pub fn fast() -> Self {
        Self { widths: vec![16, 32, 64, 128], blocks: vec![1, 3, 4, 3], shuffle_into: vec![0] }
    }

    /// A layout by name: "fast".
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "fast" => Ok(Self::fast()),
            _ => bail!("unknown decoder layout {name:?} (expected fast)"),
        }
    }
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

impl TokenizerConfig {
    /// For unit tests: 16x32 frames, downsample 2, runs a training step in milliseconds.
    pub fn tiny() -> Self {
        Self {
            image_height: 16,
            image_width: 32,
            channels: 8,
            channel_mult: vec![1, 2],
            num_res_blocks: 1,
            z_channels: 16,
            mid_attention: true,
            norm_groups: 4,
            codebook_size: 64,
            code_dim: 8,
            temporal: true,
            temporal_window: 4,
            temporal_heads: 2,
            temporal_mlp_ratio: 2,
            decoder_extra_blocks: 0,
            decoder: None,
        }
    }

    /// The shipped default: 64x128 frames -> 8x16 = 128 tokens, 1024 codes, sized by
    /// measured step time to train in about 6 hours on 2 CPU cores. Against a plain VQGAN
    /// layout it keeps 32 channels down to 32x64 (`[1, 1, 2, 4]`): the decoder's full- and
    /// half-resolution convs are ~3/4 of the FLOPs. The temporal window equals the 4-frame
    /// training clips, so no relative distance is used at inference that was not trained.
    pub fn small() -> Self {
        Self {
            image_height: 64,
            image_width: 128,
            channels: 32,
            channel_mult: vec![1, 1, 2, 4],
            num_res_blocks: 1,
            z_channels: 128,
            mid_attention: true,
            norm_groups: 8,
            codebook_size: 1024,
            code_dim: 32,
            temporal: true,
            temporal_window: 4,
            temporal_heads: 4,
            temporal_mlp_ratio: 2,
            decoder_extra_blocks: 0,
            decoder: None,
        }
    }

    /// `small` half as wide again (48 channels at the two top levels, 192 at the lowest),
    /// the same 128 tokens and codebook: ~2.25x the convs' FLOPs, to measure what width
    /// buys against `small`'s schedule (its capacity, not the codebook, caps its PSNR).
    pub fn wide() -> Self {
        Self { channels: 48, ..Self::small() }
    }

    /// The paper's tokenizer (official release): 256x512, downsample 16 -> 16x32 = 512
    /// tokens, 16384 x 32 codes, LlamaGen VQ-16 trunk, 16-frame temporal window.
    /// Constructible for parameter counts; far too large to train on a CPU.
    pub fn paper() -> Self {
        Self {
            image_height: 256,
            image_width: 512,
            channels: 128,
            channel_mult: vec![1, 1, 2, 2, 4],
            num_res_blocks: 2,
            z_channels: 256,
            mid_attention: true,
            norm_groups: 32,
            codebook_size: 16384,
            code_dim: 32,
            temporal: true,
            temporal_window: 16,
            temporal_heads: 8,
            temporal_mlp_ratio: 4,
            decoder_extra_blocks: 0,
            decoder: None,
        }
    }

    /// A preset by name: "tiny", "small", "wide" or "paper".
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "tiny" => Ok(Self::tiny()),
            "small" => Ok(Self::small()),
            "wide" => Ok(Self::wide()),
            "paper" => Ok(Self::paper()),
            _ => bail!("unknown tokenizer preset {name:?} (expected tiny, small, wide or paper)"),
        }
    }

    /// The same architecture without the temporal layers (the per-frame ablation).
    pub fn per_frame(mut self) -> Self {
        self.temporal = false;
        self
    }

    /// ResBlocks of decoder level `level` (0: full resolution).
    pub fn decoder_blocks(&self, level: usize) -> usize {
        match &self.decoder {
            Some(d) => d.blocks[level],
            None => self.num_res_blocks + 1 + self.decoder_extra_blocks,
        }
    }

    /// Channels of decoder level `level` (0: full resolution).
    pub fn decoder_width(&self, level: usize) -> usize {
        match &self.decoder {
            Some(d) => d.widths[level],
            None => self.channels * self.channel_mult[level],
        }
    }

    /// Whether decoder level `level` is entered by pixel shuffle (else nearest + 3x3 conv).
    pub fn decoder_shuffles_into(&self, level: usize) -> bool {
        self.decoder.as_ref().is_some_and(|d| d.shuffle_into.contains(&level))
    }

    /// Spatial downsampling factor, 2^(levels - 1).
    pub fn downsample(&self) -> usize {
        1 << self.channel_mult.len().saturating_sub(1)
    }

    /// Latent grid (h, w) per frame.
    pub fn latent_hw(&self) -> (usize, usize) {
        (self.image_height / self.downsample(), self.image_width / self.downsample())
    }

    /// Frames the temporal layers look back over (1 without them): a frame's codes and its
    /// decoding depend on this many frames, itself included.
    pub fn context_window(&self) -> usize {
        if self.temporal {
            self.temporal_window.max(1)
        } else {
            1
        }
    }

    /// Tokens per frame, h * w.
    pub fn num_tokens_per_frame(&self) -> usize {
        let (h, w) = self.latent_hw();
        h * w
    }

    /// Checks the divisibility constraints the modules rely on.
    pub fn validate(&self) -> Result<()> {
        let ds = self.downsample();
        if self.channel_mult.is_empty() {
            bail!("channel_mult must have at least one level");
        }
        if self.image_height % ds != 0 || self.image_width % ds != 0 || self.image_height == 0 {
            bail!(
                "image {}x{} is not divisible by the downsampling factor {ds} (channel_mult {:?})",
                self.image_height,
                self.image_width,
                self.channel_mult
            );
        }
        for &m in &self.channel_mult {
            if m == 0 || (self.channels * m) % self.norm_groups != 0 {
                bail!("channels {} x mult {m} is not divisible by norm_groups {}", self.channels, self.norm_groups);
            }
        }
        if let Some(d) = &self.decoder {
            let n = self.channel_mult.len();
            if d.widths.len() != n || d.blocks.len() != n {
                bail!("the decoder layout lists {} widths and {} block counts for {n} levels", d.widths.len(), d.blocks.len());
            }
            if let Some(w) = d.widths.iter().find(|&&w| w == 0 || w % self.norm_groups != 0) {
                bail!("decoder width {w} is not a positive multiple of norm_groups {}", self.norm_groups);
            }
            if let Some(l) = d.shuffle_into.iter().find(|&&l| l + 1 >= n) {
                bail!("decoder level {l} is not entered by an upsampling (levels 0..{})", n - 1);
            }
        }
        if self.z_channels % self.norm_groups != 0 {
            bail!("z_channels {} is not divisible by norm_groups {}", self.z_channels, self.norm_groups);
        }
        if self.codebook_size < 2 || self.code_dim == 0 {
            bail!("codebook {} x {} is too small", self.codebook_size, self.code_dim);
        }
        if self.temporal
            && (self.temporal_window == 0 || self.temporal_heads == 0 || self.z_channels % self.temporal_heads != 0)
        {
            bail!(
                "temporal layers need window >= 1 and z_channels {} divisible by heads {}",
                self.z_channels,
                self.temporal_heads
            );
        }
        Ok(())
    }

    /// Human-readable list of the fields where `self` (the checkpoint) and `other` differ.
    pub fn differences(&self, other: &Self) -> Vec<String> {
        let (a, b) = (serde_json::to_value(self), serde_json::to_value(other));
        let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) = (a, b) else {
            return vec!["configs could not be compared".into()];
        };
        // Both sides' keys: a field left out of one JSON (a default) still shows.
        let mut keys: Vec<&String> = a.keys().chain(b.keys().filter(|k| !a.contains_key(*k))).collect();
        keys.sort();
        let shown = |m: &serde_json::Map<String, serde_json::Value>, k: &str| m.get(k).map_or("default".to_string(), |v| v.to_string());
        keys.into_iter()
            .filter(|k| a.get(*k) != b.get(*k))
            .map(|k| format!("{k}: checkpoint {}, requested {}", shown(&a, k), shown(&b, k)))
            .collect()
    }
}

impl Default for TokenizerConfig {
    fn default() -> Self {
        Self::small()
    }
}
