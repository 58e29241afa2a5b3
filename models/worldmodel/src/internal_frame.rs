//! Internal-frame AR module (paper sec. 3.3, eq. 5, Fig. 4b): causal attention inside the
//! next frame over f_t + [sos, phi_{t+1}, v_{t+1}, q_{t+1}^1 .. q_{t+1}^{n-1}], predicting
//! token j of frame t+1 at position j. All positions run in parallel in training; sampling
//! decodes them one by one with an in-frame KV cache.

use anyhow::Result;
use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::attention::{AttnBias, Attention, Qkv};
use crate::cache::FrameCache;
use crate::config::WorldModelConfig;
use crate::layers::{LayerNorm, Mlp, Pass};

/// Output of one internal-frame block.
pub(crate) struct InternalOut {
    /// (N, L, C)
    pub x: Tensor,
    /// (N, H, L, Lk) attention weights, if wanted.
    pub weights: Option<Tensor>,
}

/// One internal-frame block: x + attn(ln(x)); x + mlp(ln(x)).
#[derive(Debug, Clone)]
pub(crate) struct InternalFrameBlock {
    pub(crate) ln_attn: LayerNorm,
    pub(crate) attn: Attention,
    pub(crate) ln_mlp: LayerNorm,
    pub(crate) mlp: Mlp,
}

impl InternalFrameBlock {
    pub fn new(cfg: &WorldModelConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            ln_attn: LayerNorm::new(cfg.n_embd, cfg.norm_eps, vb.pp("ln_attn"))?,
            attn: Attention::new(cfg, vb.pp("attn"))?,
            ln_mlp: LayerNorm::new(cfg.n_embd, cfg.norm_eps, vb.pp("ln_mlp"))?,
            mlp: Mlp::new(cfg, vb.pp("mlp"))?,
        })
    }

    /// All S positions of N frames at once. x: (N, S, C); bias: (1, S, S) causal + balanced.
    pub fn forward(&self, x: &Tensor, bias: &AttnBias, pass: Pass, want: bool) -> Result<InternalOut> {
        let a = self.attn.forward(&self.ln_attn.forward(x, pass)?, bias, pass, want)?;
        let x = (x + a.y)?;
        let x = (&x + self.mlp.forward(&self.ln_mlp.forward(&x, pass)?)?)?;
        Ok(InternalOut { x, weights: a.weights })
    }

    /// The next L positions of a frame being decoded. x: (B, L, C); `bias` is the rows of
    /// the (1, S, S) frame bias for these positions over all keys so far: (1, L, len+L).
    pub fn step(&self, x: &Tensor, bias: &AttnBias, cache: &mut FrameCache, layer: usize, want: bool) -> Result<InternalOut> {
        let h = self.ln_attn.forward(x, Pass::Infer)?;
        let Qkv { q, k, v } = self.attn.qkv(&h, Pass::Infer)?; // (B, H, L, D)
        let kv = cache.append(layer, &k, &v)?; // (B, H, len+L, D)
        let a = self.attn.attend(&q, &kv.k, &kv.v, bias, Pass::Infer, want)?;
        let x = (x + a.y)?;
        let x = (&x + self.mlp.forward(&self.ln_mlp.forward(&x, Pass::Infer)?)?)?;
        Ok(InternalOut { x, weights: a.weights })
    }
}
