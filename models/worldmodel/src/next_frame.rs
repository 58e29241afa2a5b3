//! Next-frame AR module (paper sec. 3.3, eq. 3-4, Fig. 4a): blocks of causal temporal
//! attention (each token position attends to itself in past frames) followed by
//! multimodal fusion attention (all n+2 tokens of one frame), then a GELU MLP.
//!
//! Differs from the release: time enters as a learned per-head bias of the frame distance
//! (0 .. context_frames-1) instead of an absolute learned temporal embedding added to the
//! input. With absolute positions every cached key would change when the rollout window
//! slides; with distances a frame's keys never change, so the temporal KV cache stays
//! exact and a new frame costs one step.

use anyhow::Result;
use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};

use crate::attention::{AttnBias, Attention, Qkv, BLOCKED};
use crate::cache::TemporalCache;
use crate::config::WorldModelConfig;
use crate::layers::{LayerNorm, Mlp, Pass};

/// Which attention weights a block should hand back.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Want {
    pub temporal: bool,
    pub fusion: bool,
}

/// Output of one next-frame block.
pub(crate) struct BlockOut {
    /// (B, T, S, C)
    pub x: Tensor,
    /// (B*S, H, Tq, Tk) temporal weights, if wanted.
    pub temporal: Option<Tensor>,
    /// (B*T, H, S, S) fusion weights, if wanted.
    pub fusion: Option<Tensor>,
}

/// One next-frame block: x + temporal(ln(x)); x + fusion(ln(x)); x + mlp(ln(x)).
#[derive(Debug, Clone)]
pub(crate) struct NextFrameBlock {
    ln_temporal: LayerNorm,
    temporal: Attention,
    /// (H, context_frames): logit bias of a key `d` frames in the past.
    time_bias: Tensor,
    ln_fusion: LayerNorm,
    fusion: Attention,
    ln_mlp: LayerNorm,
    mlp: Mlp,
}

impl NextFrameBlock {
    pub fn new(cfg: &WorldModelConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            ln_temporal: LayerNorm::new(cfg.n_embd, cfg.norm_eps, vb.pp("ln_temporal"))?,
            temporal: Attention::new(cfg, vb.pp("temporal"))?,
            time_bias: vb.get_with_hints((cfg.n_head, cfg.context_frames), "time_bias", Init::Const(0.0))?,
            ln_fusion: LayerNorm::new(cfg.n_embd, cfg.norm_eps, vb.pp("ln_fusion"))?,
            fusion: Attention::new(cfg, vb.pp("fusion"))?,
            ln_mlp: LayerNorm::new(cfg.n_embd, cfg.norm_eps, vb.pp("ln_mlp"))?,
            mlp: Mlp::new(cfg, vb.pp("mlp"))?,
        })
    }

    /// Relative-time bias with the causal band mask for t frames: (H, t, t). Frame i sees
    /// frames i-window+1 ..= i.
    fn time_bias_full(&self, t: usize, window: usize) -> Result<AttnBias> {
        let h = self.time_bias.dim(0)?;
        let mut ids = Vec::with_capacity(t * t);
        let mut mask = Vec::with_capacity(t * t);
        for i in 0..t {
            for j in 0..t {
                let visible = j <= i && i - j < window;
                ids.push(if visible { (i - j) as u32 } else { 0 });
                mask.push(if visible { 0f32 } else { BLOCKED });
            }
        }
        let dev = self.time_bias.device();
        let ids = Tensor::from_vec(ids, t * t, dev)?;
        let mask = Tensor::from_vec(mask, (1, t, t), dev)?.to_dtype(self.time_bias.dtype())?;
        let bias = self.time_bias.index_select(&ids, 1)?.reshape((h, t, t))?;
        Ok(AttnBias { bias: bias.broadcast_add(&mask)?, learned: true })
    }

    /// All frames at once (training, eval, prefill). x: (B, T, S, C). With a cache, the
    /// temporal keys/values of the T frames are stored for `layer` (the cache must be empty).
    /// With `last_only`, only the last frame goes on past the temporal keys/values (the last
    /// block of a prefill: no later layer needs the other frames) and x comes out (B, 1, S, C).
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        x: &Tensor,
        window: usize,
        fusion_bias: &AttnBias,
        pass: Pass,
        want: Want,
        cache: Option<(&mut TemporalCache, usize)>,
        last_only: bool,
    ) -> Result<BlockOut> {
        let (b, t, s, c) = x.dims4()?;
        // Causal temporal attention: one sequence over time per (batch, token position).
        let h = self.ln_temporal.forward(x, pass)?.transpose(1, 2)?.reshape((b * s, t, c))?; // (B*S, T, C)
        let Qkv { q, k, v } = self.temporal.qkv(&h, pass)?; // (B*S, H, T, D)
        if let Some((cache, layer)) = cache {
            cache.write(layer, &k, &v)?;
        }
        let mut bias = self.time_bias_full(t, window)?;
        let (q, x, tq) = if last_only {
            bias.bias = bias.bias.narrow(1, t - 1, 1)?;
            (q.narrow(2, t - 1, 1)?.contiguous()?, x.narrow(1, t - 1, 1)?, 1)
        } else {
            (q, x.clone(), t)
        };
        let temporal = self.temporal.attend(&q, &k, &v, &bias, pass, want.temporal)?;
        let x = (x + temporal.y.reshape((b, s, tq, c))?.transpose(1, 2)?)?; // (B, Tq, S, C)
        self.fuse_and_mlp(x, fusion_bias, pass, want, temporal.weights)
    }

    /// Multimodal fusion (full attention inside each frame) and the MLP. x: (B, T, S, C).
    fn fuse_and_mlp(
        &self,
        x: Tensor,
        fusion_bias: &AttnBias,
        pass: Pass,
        want: Want,
        temporal: Option<Tensor>,
    ) -> Result<BlockOut> {
        let (b, t, s, c) = x.dims4()?;
        let h = self.ln_fusion.forward(&x, pass)?.reshape((b * t, s, c))?; // (B*T, S, C)
        let fusion = self.fusion.forward(&h, fusion_bias, pass, want.fusion)?;
        let x = (x + fusion.y.reshape((b, t, s, c))?)?;
        let x = (&x + self.mlp.forward(&self.ln_mlp.forward(&x, pass)?)?)?;
        Ok(BlockOut { x, temporal, fusion: fusion.weights })
    }

    /// Uncached forward over T frames.
    pub fn forward(&self, x: &Tensor, window: usize, fusion_bias: &AttnBias, pass: Pass, want: Want) -> Result<BlockOut> {
        self.run(x, window, fusion_bias, pass, want, None, false)
    }

    /// Forward over the T frames of an empty cache, storing their temporal keys/values;
    /// `last_only` as in `run`.
    pub fn prefill(
        &self,
        x: &Tensor,
        fusion_bias: &AttnBias,
        want: Want,
        cache: &mut TemporalCache,
        layer: usize,
        last_only: bool,
    ) -> Result<BlockOut> {
        let window = cache.window();
        self.run(x, window, fusion_bias, Pass::Infer, want, Some((cache, layer)), last_only)
    }

    /// One new frame x: (B, 1, S, C) against the cached past frames; `dist` holds the frame
    /// distance of each occupied cache slot (u32, one per slot).
    pub fn step(
        &self,
        x: &Tensor,
        fusion_bias: &AttnBias,
        want: Want,
        cache: &mut TemporalCache,
        layer: usize,
        dist: &Tensor,
    ) -> Result<BlockOut> {
        let (b, t, s, c) = x.dims4()?;
        if t != 1 {
            anyhow::bail!("next-frame step takes one frame, got x of shape {:?}", x.shape());
        }
        let frame = cache.frames_seen();
        let h = self.ln_temporal.forward(x, Pass::Infer)?.reshape((b * s, 1, c))?; // (B*S, 1, C)
        let Qkv { q, k, v } = self.temporal.qkv(&h, Pass::Infer)?; // (B*S, H, 1, D)
        cache.write(layer, &k, &v)?;
        let kv = cache.kv(layer, frame)?; // (B*S, H, L, D)
        let n_head = self.time_bias.dim(0)?;
        let bias = AttnBias::fixed(self.time_bias.index_select(dist, 1)?.reshape((n_head, 1, ()))?); // (H, 1, L)
        let temporal = self.temporal.attend(&q, &kv.k, &kv.v, &bias, Pass::Infer, want.temporal)?;
        let x = (x + temporal.y.reshape((b, 1, s, c))?)?;
        self.fuse_and_mlp(x, fusion_bias, Pass::Infer, want, temporal.weights)
    }
}

/// Checks that the frame-distance ids fit the bias table (a defensive guard for callers).
pub(crate) fn check_distances(dist: &[u32], context_frames: usize) -> Result<()> {
    if let Some(&d) = dist.iter().max() {
        if d as usize >= context_frames {
            anyhow::bail!("frame distance {d} exceeds the relative-time table ({context_frames} frames)");
        }
    }
    Ok(())
}
