//! Multi-head attention with QK-norm, the balanced-attention bias (paper eq. 6) and the
//! masks used by the temporal, fusion and internal-frame layers.

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::config::WorldModelConfig;
use crate::layers::{linear_no_bias, Linear, residual_std, Pass, RmsNorm};
use crate::ops::softmax_bias;

/// Which attention of the model to capture.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttentionKind {
    /// Causal temporal attention of a next-frame block (each token position across frames).
    Temporal,
    /// Multimodal fusion attention of a next-frame block (all tokens of one frame).
    Fusion,
    /// Causal attention of an internal-frame block (inside the predicted frame).
    Internal,
    /// The GPT-2 baseline's causal attention over the flattened sequence.
    Gpt2,
}

/// How the heads of a layer are reduced to one map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeadReduce {
    /// The mean over heads: what the layer does as a whole.
    Mean,
    /// The element-wise max over heads: where any head looks.
    Max,
}

/// Which head's weights a capture returns: one head, or all heads reduced. In JSON a
/// head index is a number, a reduction `"mean"` or `"max"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(untagged, expecting = "a head index (0, 1, ...), \"mean\" or \"max\"")]
pub enum Head {
    Index(usize),
    Reduce(HeadReduce),
}

impl Head {
    pub const MEAN: Head = Head::Reduce(HeadReduce::Mean);
    pub const MAX: Head = Head::Reduce(HeadReduce::Max);

    /// Picks (or reduces) the head dimension `dim` of attention weights; the result lacks it.
    pub fn pick(self, w: &Tensor, dim: usize) -> Result<Tensor> {
        Ok(match self {
            Head::Index(h) => w.narrow(dim, h, 1)?.squeeze(dim)?,
            Head::Reduce(HeadReduce::Mean) => w.mean(dim)?,
            Head::Reduce(HeadReduce::Max) => w.max(dim)?,
        })
    }
}

impl From<usize> for Head {
    fn from(h: usize) -> Self {
        Head::Index(h)
    }
}

/// Parses what [`Head`]'s `Display` writes: an index, `mean` or `max` (e.g. from a URL query).
impl std::str::FromStr for Head {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "mean" => Ok(Head::MEAN),
            "max" => Ok(Head::MAX),
            _ => s.parse().map(Head::Index).map_err(|_| anyhow::anyhow!("a head is an index (0, 1, ...), mean or max; got `{s}`")),
        }
    }
}

impl std::fmt::Display for Head {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Head::Index(h) => write!(f, "{h}"),
            Head::Reduce(HeadReduce::Mean) => f.write_str("mean"),
            Head::Reduce(HeadReduce::Max) => f.write_str("max"),
        }
    }
}

/// A request to return the attention weights of one layer and head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct AttentionRequest {
    /// Which attention.
    pub kind: AttentionKind,
    /// Block index within its module (0-based).
    pub layer: usize,
    /// A head index (0-based) or a reduction over heads.
    pub head: Head,
}

impl AttentionRequest {
    /// Checks the request against a config (`layers` = blocks of the requested kind).
    pub(crate) fn check(&self, cfg: &WorldModelConfig, layers: usize) -> Result<()> {
        if self.layer >= layers {
            bail!("attention request {:?}: layer {} out of range ({layers} layers)", self.kind, self.layer);
        }
        if let Head::Index(h) = self.head {
            if h >= cfg.n_head {
                bail!("attention request {:?}: head {h} out of range ({} heads)", self.kind, cfg.n_head);
            }
        }
        Ok(())
    }
}

/// Queries, keys and values split into heads, each (N, H, L, D), QK-normed.
pub(crate) struct Qkv {
    pub q: Tensor,
    pub k: Tensor,
    pub v: Tensor,
}

/// Additive logit bias of an attention: masks, balanced attention, relative time.
#[derive(Debug, Clone)]
pub(crate) struct AttnBias {
    /// (Hb, Lqb, Lk) with Hb in {1, H} and Lqb in {1, Lq}; blocked keys are -inf.
    pub bias: Tensor,
    /// The bias is a learned parameter (its gradient is needed in training).
    pub learned: bool,
}

impl AttnBias {
    /// A constant bias (mask / balanced attention).
    pub fn fixed(bias: Tensor) -> Self {
        Self { bias, learned: false }
    }
}

/// Output of an attention layer.
pub(crate) struct AttnOut {
    /// (N, Lq, C), after the output projection.
    pub y: Tensor,
    /// (N, H, Lq, Lk) softmax weights, only when asked for.
    pub weights: Option<Tensor>,
}

/// Multi-head self-attention with a fused qkv projection and RMS QK-norm.
#[derive(Debug, Clone)]
pub(crate) struct Attention {
    pub(crate) qkv: Linear,
    pub(crate) proj: Linear,
    pub(crate) q_norm: RmsNorm,
    pub(crate) k_norm: RmsNorm,
    n_head: usize,
    head_dim: usize,
}

impl Attention {
    pub fn new(cfg: &WorldModelConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let c = cfg.n_embd;
        Ok(Self {
            qkv: linear_no_bias(c, 3 * c, cfg.init_std, vb.pp("qkv"))?,
            proj: linear_no_bias(c, c, residual_std(cfg), vb.pp("proj"))?,
            q_norm: RmsNorm::new(cfg.head_dim(), cfg.norm_eps, vb.pp("q_norm"))?,
            k_norm: RmsNorm::new(cfg.head_dim(), cfg.norm_eps, vb.pp("k_norm"))?,
            n_head: cfg.n_head,
            head_dim: cfg.head_dim(),
        })
    }

    /// x: (N, L, C) -> q, k, v: (N, H, L, D); q carries the 1/sqrt(D) logit scale.
    pub fn qkv(&self, x: &Tensor, pass: Pass) -> candle_core::Result<Qkv> {
        let (n, l, _c) = x.dims3()?;
        let (h, d) = (self.n_head, self.head_dim);
        let qkv = self.qkv.forward(x)?.reshape((n, l, 3, h, d))?; // (N, L, 3, H, D)
        let split = |i: usize| qkv.narrow(2, i, 1)?.squeeze(2)?.transpose(1, 2)?.contiguous(); // (N, H, L, D)
        let q = self.q_norm.forward(&split(0)?, pass, 1.0 / (d as f64).sqrt())?;
        let k = self.k_norm.forward(&split(1)?, pass, 1.0)?;
        let v = split(2)?;
        Ok(Qkv { q, k, v })
    }

    /// softmax(q k^T + bias) v, then the output projection (q is pre-scaled).
    /// q: (N, H, Lq, D); k, v: (N, H, Lk, D).
    pub fn attend(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        bias: &AttnBias,
        pass: Pass,
        want_weights: bool,
    ) -> candle_core::Result<AttnOut> {
        let (n, h, lq, d) = q.dims4()?;
        let logits = q.matmul(&k.t()?)?; // (N, H, Lq, Lk)
        let weights = softmax_bias(&logits, &bias.bias, pass == Pass::Train && bias.learned)?;
        let y = weights.matmul(v)?; // (N, H, Lq, D)
        let y = y.transpose(1, 2)?.reshape((n, lq, h * d))?; // (N, Lq, C)
        let y = self.proj.forward(&y)?;
        Ok(AttnOut { y, weights: want_weights.then_some(weights) })
    }

    /// Full (uncached) self-attention over x: (N, L, C).
    pub fn forward(&self, x: &Tensor, bias: &AttnBias, pass: Pass, want_weights: bool) -> candle_core::Result<AttnOut> {
        let Qkv { q, k, v } = self.qkv(x, pass)?;
        self.attend(&q, &k, &v, bias, pass, want_weights)
    }
}

/// Balanced attention (paper eq. 6): a key of modality j gets the logit bias 1 / (m n_j),
/// where m is the number of modalities present and n_j the number of keys of modality j.
/// `None` marks a key that belongs to no modality (the [sos] slot), which gets no bias.
pub(crate) fn balanced_bias(modality: &[Option<usize>]) -> Vec<f32> {
    let mut counts = std::collections::BTreeMap::<usize, usize>::new();
    for j in modality.iter().flatten() {
        *counts.entry(*j).or_default() += 1;
    }
    let m = counts.len() as f64;
    modality
        .iter()
        .map(|j| match j {
            Some(j) => (1.0 / (m * counts[j] as f64)) as f32,
            None => 0.0,
        })
        .collect()
}

/// Modalities of the keys of a fusion layer: slot 0 phi, slot 1 v, then n image tokens.
pub(crate) fn fusion_key_modalities(cfg: &WorldModelConfig) -> Vec<Option<usize>> {
    (0..cfg.frame_tokens()).map(|s| Some(s.min(2))).collect()
}

/// Modalities of the keys of an internal-frame layer. Key j carries the next frame's token
/// j-1 ([sos] at j = 0), so keys 1 and 2 are the new pose tokens the image should follow.
pub(crate) fn internal_key_modalities(cfg: &WorldModelConfig) -> Vec<Option<usize>> {
    (0..cfg.frame_tokens()).map(|s| if s == 0 { None } else { Some((s - 1).min(2)) }).collect()
}

/// Additive mask value for a blocked key.
pub(crate) const BLOCKED: f32 = f32::NEG_INFINITY;

/// The (1, S, S) bias of an internal-frame layer: causal mask + balanced bias.
pub(crate) fn internal_bias(cfg: &WorldModelConfig, dtype: DType, device: &Device) -> candle_core::Result<Tensor> {
    let s = cfg.frame_tokens();
    let key_bias = if cfg.balanced_attention { balanced_bias(&internal_key_modalities(cfg)) } else { vec![0.0; s] };
    let mut data = vec![0f32; s * s];
    for i in 0..s {
        for j in 0..s {
            data[i * s + j] = if j > i { BLOCKED } else { key_bias[j] };
        }
    }
    Tensor::from_vec(data, (1, s, s), device)?.to_dtype(dtype)
}

/// The (1, 1, S) key bias of a fusion layer (balanced attention, or zeros).
pub(crate) fn fusion_bias(cfg: &WorldModelConfig, dtype: DType, device: &Device) -> candle_core::Result<Tensor> {
    let s = cfg.frame_tokens();
    let key_bias = if cfg.balanced_attention { balanced_bias(&fusion_key_modalities(cfg)) } else { vec![0.0; s] };
    Tensor::from_vec(key_bias, (1, 1, s), device)?.to_dtype(dtype)
}

/// A causal (L, L) mask as (1, L, L): 0 on and below the diagonal, blocked above.
pub(crate) fn causal_mask(l: usize, dtype: DType, device: &Device) -> candle_core::Result<Tensor> {
    let data: Vec<f32> = (0..l * l).map(|ij| if ij % l > ij / l { BLOCKED } else { 0.0 }).collect();
    Tensor::from_vec(data, (1, l, l), device)?.to_dtype(dtype)
}
