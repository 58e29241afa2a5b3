//! DrivingWorld world model (arXiv 2412.19505, sec. 3.3): token embeddings, the
//! next-frame AR module, the internal-frame AR module and the phi / v / image heads.
//!
//! Training is teacher-forced over all frames at once: frames 1..T-1 are the context,
//! f_t = NextFrame(frames <= t) and Internal(f_t + shifted frame t+1) predicts frame t+1.
//! Positions: pose slots have learned slot embeddings, image tokens learned factorised
//! 2D embeddings (row + column) added to the input; time is a learned relative bias
//! inside the temporal attention (next_frame.rs).

use anyhow::{bail, Result};
use candle_core::{DType, Device, IndexOp, Module, Tensor};
use candle_nn::{Embedding, Init, VarBuilder};

use crate::attention::{fusion_bias, internal_bias, AttnBias, AttentionKind, AttentionRequest, Head};
use crate::cache::{FrameCache, TemporalCache};
use crate::config::WorldModelConfig;
use crate::internal_frame::InternalFrameBlock;
use crate::layers::{linear, LayerNorm, Linear, Pass};
use crate::next_frame::{check_distances, NextFrameBlock, Want};
use crate::tokens::{check_poses, check_tokens, FrameTokens, PoseTokens};

/// Cross-entropy over pose and image tokens (paper eq. 7), with the parts reported apart.
#[derive(Debug, Clone)]
pub struct LossParts {
    /// Mean over every predicted token (phi, v and image) - the training objective.
    pub loss: Tensor,
    /// Mean over the phi and v tokens.
    pub pose_loss: Tensor,
    /// Mean over the image tokens.
    pub image_loss: Tensor,
}

/// Teacher-forced logits for frames 1..T-1 of a (B, T, S) batch (T' = T - 1).
#[derive(Debug, Clone)]
pub struct Logits {
    /// (B, T', phi_vocab)
    pub phi: Tensor,
    /// (B, T', v_vocab)
    pub v: Tensor,
    /// (B, T', n, codebook_size)
    pub image: Tensor,
}

/// Embedding tables shared by both modules, plus the position embeddings.
#[derive(Debug, Clone)]
pub(crate) struct TokenEmbedding {
    phi: Embedding,
    v: Embedding,
    image: Embedding,
    /// (C,) the [sos] token that opens every predicted frame (absent in the GPT-2 baseline,
    /// where the last token of a frame predicts the next frame's phi).
    pub(crate) sos: Option<Tensor>,
    /// (2, C) slot embeddings of phi and v.
    slot: Tensor,
    /// (h, C) and (w, C): factorised 2D position of an image token.
    row: Tensor,
    col: Tensor,
}

impl TokenEmbedding {
    pub(crate) fn new(cfg: &WorldModelConfig, with_sos: bool, vb: VarBuilder) -> candle_core::Result<Self> {
        let c = cfg.n_embd;
        let init = Init::Randn { mean: 0.0, stdev: cfg.init_std };
        let table = |vocab: usize, name: &str| -> candle_core::Result<Embedding> {
            Ok(Embedding::new(vb.pp(name).get_with_hints((vocab, c), "weight", init)?, c))
        };
        Ok(Self {
            phi: table(cfg.phi_vocab, "phi")?,
            v: table(cfg.v_vocab, "v")?,
            image: table(cfg.codebook_size, "image")?,
            sos: if with_sos { Some(vb.get_with_hints(c, "sos", init)?) } else { None },
            slot: vb.get_with_hints((2, c), "slot", init)?,
            row: vb.get_with_hints((cfg.image_h, c), "row", init)?,
            col: vb.get_with_hints((cfg.image_w, c), "col", init)?,
        })
    }

    /// Token embeddings without positions: (B, T, S) u32 -> (B, T, S, C).
    pub(crate) fn tokens(&self, tokens: &Tensor) -> candle_core::Result<Tensor> {
        let n = tokens.dim(2)? - 2;
        let phi = self.phi.forward(&tokens.narrow(2, 0, 1)?)?; // (B, T, 1, C)
        let v = self.v.forward(&tokens.narrow(2, 1, 1)?)?; // (B, T, 1, C)
        let image = self.image.forward(&tokens.narrow(2, 2, n)?)?; // (B, T, n, C)
        Tensor::cat(&[phi, v, image], 2)
    }

    /// Embedding of one slot's ids: (B,) u32 -> (B, 1, C).
    pub(crate) fn slot_tokens(&self, slot: usize, ids: &Tensor) -> candle_core::Result<Tensor> {
        let table = match slot {
            0 => &self.phi,
            1 => &self.v,
            _ => &self.image,
        };
        table.forward(&ids.unsqueeze(1)?)
    }

    /// (S, C) position embeddings: phi/v slots, then row + column of each image token.
    pub(crate) fn positions(&self) -> candle_core::Result<Tensor> {
        let (h, c) = self.row.dims2()?;
        let w = self.col.dim(0)?;
        let grid = self.row.unsqueeze(1)?.broadcast_add(&self.col.unsqueeze(0)?)?.reshape((h * w, c))?; // raster order
        Tensor::cat(&[&self.slot, &grid], 0)
    }

    /// Next-frame module input: token + position embeddings, (B, T, S, C).
    pub(crate) fn frames(&self, tokens: &Tensor) -> candle_core::Result<Tensor> {
        self.tokens(tokens)?.broadcast_add(&self.positions()?)
    }
}

/// The DrivingWorld world model.
#[derive(Debug, Clone)]
pub struct DrivingWorld {
    cfg: WorldModelConfig,
    embed: TokenEmbedding,
    next_frame: Vec<NextFrameBlock>,
    internal: Vec<InternalFrameBlock>,
    ln_f: LayerNorm,
    head_phi: Linear,
    head_v: Linear,
    head_image: Linear,
    /// (1, 1, S) balanced key bias of the fusion layers.
    fusion_bias: AttnBias,
    /// (1, S, S) causal + balanced bias of the internal-frame layers.
    internal_bias: AttnBias,
    /// (C,) [sos].
    sos: Tensor,
    device: Device,
    dtype: DType,
}

impl DrivingWorld {
    /// Builds the model; weight names follow `vb.pp(...)` (embed, next_frame.i, internal.i,
    /// ln_f, head_phi, head_v, head_image).
    pub fn new(cfg: &WorldModelConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let embed = TokenEmbedding::new(cfg, true, vb.pp("embed"))?;
        let next_frame = (0..cfg.n_next_frame_layers)
            .map(|i| NextFrameBlock::new(cfg, vb.pp(format!("next_frame.{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let internal = (0..cfg.n_internal_layers)
            .map(|i| InternalFrameBlock::new(cfg, vb.pp(format!("internal.{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let c = cfg.n_embd;
        let (device, dtype) = (vb.device().clone(), vb.dtype());
        let sos = embed.sos.clone().ok_or_else(|| anyhow::anyhow!("embedding without [sos]"))?;
        Ok(Self {
            cfg: cfg.clone(),
            embed,
            sos,
            next_frame,
            internal,
            ln_f: LayerNorm::new(c, cfg.norm_eps, vb.pp("ln_f"))?,
            head_phi: linear(c, cfg.phi_vocab, cfg.init_std, vb.pp("head_phi"))?,
            head_v: linear(c, cfg.v_vocab, cfg.init_std, vb.pp("head_v"))?,
            head_image: linear(c, cfg.codebook_size, cfg.init_std, vb.pp("head_image"))?,
            fusion_bias: AttnBias::fixed(fusion_bias(cfg, dtype, &device)?),
            internal_bias: AttnBias::fixed(internal_bias(cfg, dtype, &device)?),
            device,
            dtype,
        })
    }

    /// The same weights with balanced attention switched on or off (it has no weights of
    /// its own, only the logit biases): the inference-time half of the Fig. 3 comparison.
    pub fn with_balanced_attention(&self, on: bool) -> Result<Self> {
        let cfg = WorldModelConfig { balanced_attention: on, ..self.cfg.clone() };
        Ok(Self {
            fusion_bias: AttnBias::fixed(fusion_bias(&cfg, self.dtype, &self.device)?),
            internal_bias: AttnBias::fixed(internal_bias(&cfg, self.dtype, &self.device)?),
            cfg,
            ..self.clone()
        })
    }

    /// The config the model was built from.
    pub fn config(&self) -> &WorldModelConfig {
        &self.cfg
    }

    /// Device of the weights.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Dtype of the weights.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Teacher-forced forward: (B, T, S) inputs -> final hidden states (B, T-1, S, C) of
    /// the internal-frame module (after ln_f), predicting frames 1..T-1, and the all-head
    /// attention weights of each `(kind, layer)` in `capture`, in that order.
    fn hidden(&self, inputs: &Tensor, window: usize, pass: Pass, capture: &[(AttentionKind, usize)]) -> Result<(Tensor, Vec<Tensor>)> {
        let (b, t, s) = inputs.dims3()?;
        let c = self.cfg.n_embd;
        let emb = self.embed.tokens(inputs)?; // (B, T, S, C)
        let x = emb.narrow(1, 0, t - 1)?.broadcast_add(&self.embed.positions()?)?; // context frames
        let mut captured: Vec<((AttentionKind, usize), Tensor)> = Vec::new();
        let wants = |kind: AttentionKind, i: usize| capture.contains(&(kind, i));

        // Next-frame AR module: f_t for every context frame t.
        let mut f = x;
        for (i, block) in self.next_frame.iter().enumerate() {
            let want = Want { temporal: wants(AttentionKind::Temporal, i), fusion: wants(AttentionKind::Fusion, i) };
            let out = block.forward(&f, window, &self.fusion_bias, pass, want)?;
            captured.extend(out.temporal.map(|w| ((AttentionKind::Temporal, i), w)));
            captured.extend(out.fusion.map(|w| ((AttentionKind::Fusion, i), w)));
            f = out.x;
        }

        // Internal-frame AR module: f_t + [sos, phi_{t+1}, v_{t+1}, q_{t+1}^1..q_{t+1}^{n-1}].
        let next = emb.narrow(1, 1, t - 1)?.narrow(2, 0, s - 1)?; // (B, T', S-1, C)
        let sos = self.sos.reshape((1, 1, 1, c))?.broadcast_as((b, t - 1, 1, c))?;
        let shifted = Tensor::cat(&[&sos, &next], 2)?; // (B, T', S, C)
        let mut h = (f + shifted)?.reshape((b * (t - 1), s, c))?; // (B*T', S, C)
        for (i, block) in self.internal.iter().enumerate() {
            let out = block.forward(&h, &self.internal_bias, pass, wants(AttentionKind::Internal, i))?;
            captured.extend(out.weights.map(|w| ((AttentionKind::Internal, i), w)));
            h = out.x;
        }
        let h = self.ln_f.forward(&h, pass)?.reshape((b, t - 1, s, c))?;
        let weights = capture
            .iter()
            .map(|want| captured.iter().find(|(got, _)| got == want).map(|(_, w)| w.clone()).ok_or_else(|| anyhow::anyhow!("attention {want:?} was not captured")))
            .collect::<Result<Vec<_>>>()?;
        Ok((h, weights))
    }

    /// Splits hidden states (B, T', S, C) into the three heads.
    fn heads(&self, h: &Tensor) -> Result<Logits> {
        let n = self.cfg.image_tokens();
        Ok(Logits {
            phi: self.head_phi.forward(&h.i((.., .., 0))?.contiguous()?)?,
            v: self.head_v.forward(&h.i((.., .., 1))?.contiguous()?)?,
            image: self.head_image.forward(&h.narrow(2, 2, n)?.contiguous()?)?,
        })
    }

    /// Teacher-forced logits of frames 1..T-1 of a (B, T, S) u32 batch, T >= 2.
    pub fn logits(&self, tokens: &Tensor) -> Result<Logits> {
        self.logits_windowed(tokens, self.cfg.context_frames)
    }

    /// As [`DrivingWorld::logits`], with the temporal attention limited to the last `window`
    /// frames (the semantics of a rolling-cache rollout over a long history).
    pub fn logits_windowed(&self, tokens: &Tensor, window: usize) -> Result<Logits> {
        check_tokens(&self.cfg, tokens, 2)?;
        self.check_window(window)?;
        let (h, _) = self.hidden(tokens, window, Pass::Infer, &[])?;
        self.heads(&h)
    }

    fn check_window(&self, window: usize) -> Result<()> {
        if window == 0 || window > self.cfg.context_frames {
            bail!("temporal window {window} must be in 1..={} (context_frames)", self.cfg.context_frames);
        }
        Ok(())
    }

    /// Loss of frames 1..T-1 given `inputs` (the same tokens, possibly RMS-corrupted) and
    /// clean `targets`, both (B, T, S). `train` selects differentiable kernels.
    pub fn loss_parts(&self, inputs: &Tensor, targets: &Tensor, train: bool) -> Result<LossParts> {
        let dims = check_tokens(&self.cfg, inputs, 2)?;
        if targets.dims() != inputs.dims() {
            bail!("targets {:?} and inputs {:?} must have the same shape", targets.shape(), inputs.shape());
        }
        if dims.t > self.cfg.context_frames + 1 {
            bail!("a training sample has at most context_frames + 1 = {} frames, got shape {:?}", self.cfg.context_frames + 1, inputs.shape());
        }
        check_tokens(&self.cfg, targets, 2)?;
        let pass = if train { Pass::Train } else { Pass::Infer };
        let (h, _) = self.hidden(inputs, self.cfg.context_frames, pass, &[])?;
        let logits = self.heads(&h)?;
        frame_loss(&self.cfg, &logits, &targets.narrow(1, 1, dims.t - 1)?)
    }

    /// Differentiable loss on clean inputs.
    pub fn loss(&self, tokens: &Tensor) -> Result<LossParts> {
        self.loss_parts(tokens, tokens, true)
    }

    /// Attention weights of one layer and head in a teacher-forced forward over (B, T, S)
    /// tokens: temporal (B, S, T-1, T-1) [query frame, key frame per token position],
    /// fusion (B, T-1, S, S), internal (B, T-1, S, S) [query, key inside the predicted frame].
    pub fn attention(&self, tokens: &Tensor, request: AttentionRequest) -> Result<Tensor> {
        request.check(&self.cfg, usize::MAX)?; // the head; attention_heads checks the layer
        let w = self.attention_heads(tokens, request.kind, request.layer)?;
        Ok(request.head.pick(&w, 2)?.contiguous()?)
    }

    /// All heads of one layer's attention in a teacher-forced forward: temporal
    /// (B, S, H, T-1, T-1), fusion and internal (B, T-1, H, S, S).
    pub fn attention_heads(&self, tokens: &Tensor, kind: AttentionKind, layer: usize) -> Result<Tensor> {
        Ok(self.attention_heads_of(tokens, &[(kind, layer)])?.remove(0))
    }

    /// [`DrivingWorld::attention_heads`] of several layers from one forward pass.
    pub fn attention_heads_of(&self, tokens: &Tensor, layers: &[(AttentionKind, usize)]) -> Result<Vec<Tensor>> {
        let dims = check_tokens(&self.cfg, tokens, 2)?;
        for &(kind, layer) in layers {
            let depth = match kind {
                AttentionKind::Temporal | AttentionKind::Fusion => self.cfg.n_next_frame_layers,
                AttentionKind::Internal => self.cfg.n_internal_layers,
                AttentionKind::Gpt2 => bail!("the Gpt2 attention kind belongs to the GPT-2 baseline"),
            };
            AttentionRequest { kind, layer, head: Head::Index(0) }.check(&self.cfg, depth)?;
        }
        let (_h, captured) = self.hidden(tokens, self.cfg.context_frames, Pass::Infer, layers)?; // each (N, H, Lq, Lk)
        let (s, t, h) = (self.cfg.frame_tokens(), dims.t - 1, self.cfg.n_head);
        layers
            .iter()
            .zip(captured)
            .map(|(&(kind, _), w)| {
                Ok(match kind {
                    AttentionKind::Temporal => w.reshape((dims.b, s, h, t, t))?,
                    _ => w.reshape((dims.b, t, h, s, s))?,
                })
            })
            .collect()
    }

    // ---- cached inference (used by the rollout) ----

    /// Runs the next-frame module over the T context frames of an empty cache, storing
    /// their temporal keys/values; returns f of the last frame, (B, S, C).
    pub(crate) fn prefill(&self, frames: &Tensor, cache: &mut TemporalCache, capture: Option<AttentionRequest>) -> Result<StepOut> {
        let (b, t, _s) = frames.dims3()?;
        if !cache.is_empty() || t > cache.window() || b != cache.batch() {
            bail!(
                "prefill of frames {:?} needs an empty cache for {} branches with window >= {t} (holds {}, window {})",
                frames.shape(),
                cache.batch(),
                cache.len(),
                cache.window()
            );
        }
        let mut x = self.embed.frames(frames)?; // (B, T, S, C)
        let mut weights = None;
        let last = self.next_frame.len() - 1;
        for (i, block) in self.next_frame.iter().enumerate() {
            let out = block.prefill(&x, &self.fusion_bias, want_for(capture, i), cache, i, i == last)?;
            weights = weights.or(out.temporal).or(out.fusion);
            x = out.x; // (B, 1, S, C) after the last block
        }
        cache.advance(t);
        let f = x.squeeze(1)?.contiguous()?; // (B, S, C)
        // Weights of the last frame's queries: temporal (B*S, H, Tq, T), fusion (B*Tq, H, S, S).
        let s = self.cfg.frame_tokens();
        let weights = match (capture, weights) {
            (Some(r), Some(w)) if r.kind == AttentionKind::Temporal => {
                let tq = w.dim(2)?;
                Some(r.head.pick(&w, 1)?.i((.., tq - 1, ..))?.reshape((b, s, t))?)
            }
            (Some(r), Some(w)) => {
                let tq = w.dim(0)? / b;
                Some(r.head.pick(&w, 1)?.reshape((b, tq, s, s))?.i((.., tq - 1))?)
            }
            _ => None,
        };
        Ok(StepOut { f, weights })
    }

    /// Feeds one frame (B, 1, S) through the next-frame module against the cache; returns f
    /// of that frame, (B, S, C). Captured temporal weights are (B, S, L) over the cached
    /// frames oldest first; fusion weights (B, S, S).
    pub(crate) fn advance(&self, frame: &Tensor, cache: &mut TemporalCache, capture: Option<AttentionRequest>) -> Result<StepOut> {
        let (b, t, _s) = frame.dims3()?;
        if t != 1 || b != cache.batch() {
            bail!("advance takes (B, 1, S) = ({}, 1, S) tokens, got {:?}", cache.batch(), frame.shape());
        }
        let cur = cache.frames_seen();
        let dist = cache.distances(cur);
        check_distances(&dist, self.cfg.context_frames)?;
        let dist_t = Tensor::new(dist.as_slice(), &self.device)?;
        let mut x = self.embed.frames(frame)?; // (B, 1, S, C)
        let mut weights = None;
        for (i, block) in self.next_frame.iter().enumerate() {
            let out = block.step(&x, &self.fusion_bias, want_for(capture, i), cache, i, &dist_t)?;
            weights = weights.or(out.temporal).or(out.fusion);
            x = out.x;
        }
        cache.advance(1);
        let f = x.squeeze(1)?; // (B, S, C)
        let weights = match (capture, weights) {
            (Some(r), Some(w)) if r.kind == AttentionKind::Temporal => {
                // Slot order -> oldest first.
                let mut order: Vec<u32> = (0..dist.len() as u32).collect();
                order.sort_by_key(|&p| std::cmp::Reverse(dist[p as usize]));
                let order = Tensor::new(order.as_slice(), &self.device)?;
                let w = r.head.pick(&w, 1)?.i((.., 0))?.contiguous()?.index_select(&order, 1)?; // (B*S, L)
                Some(w.reshape((b, self.cfg.frame_tokens(), dist.len()))?)
            }
            (Some(r), Some(w)) => Some(r.head.pick(&w, 1)?), // fusion: (B, S, S)
            _ => None,
        };
        Ok(StepOut { f, weights })
    }

    /// The weights the internal-frame token loop reads, for [`FastInternal`](crate::fast_internal::FastInternal).
    pub(crate) fn weights_for_fast_path(&self) -> Result<FastPathWeights<'_>> {
        fn pair(n: &LayerNorm) -> (&Tensor, &Tensor) {
            (&n.weight, &n.bias)
        }
        fn head(l: &Linear) -> Result<(&Tensor, &Tensor)> {
            Ok((&l.weight, l.bias.as_ref().ok_or_else(|| anyhow::anyhow!("an output head without its bias"))?))
        }
        Ok(FastPathWeights {
            blocks: self
                .internal
                .iter()
                .map(|b| FastBlockWeights {
                    ln_attn: pair(&b.ln_attn),
                    qkv: &b.attn.qkv.weight,
                    q_norm: &b.attn.q_norm.weight,
                    k_norm: &b.attn.k_norm.weight,
                    proj: &b.attn.proj.weight,
                    ln_mlp: pair(&b.ln_mlp),
                    fc: &b.mlp.fc.weight,
                    fc_proj: &b.mlp.proj.weight,
                })
                .collect(),
            ln_f: pair(&self.ln_f),
            heads: [head(&self.head_phi)?, head(&self.head_v)?, head(&self.head_image)?],
            tables: [self.embed.phi.embeddings(), self.embed.v.embeddings(), self.embed.image.embeddings()],
            sos: &self.sos,
            internal_bias: &self.internal_bias.bias,
        })
    }

    /// Logits of slot `slot` from a final-layer hidden state (B, 1, C) -> (B, V).
    fn slot_logits(&self, h: &Tensor, slot: usize) -> Result<Tensor> {
        let h = self.ln_f.forward(h, Pass::Infer)?.squeeze(1)?;
        let head = match slot {
            0 => &self.head_phi,
            1 => &self.head_v,
            _ => &self.head_image,
        };
        Ok(head.forward(&h)?)
    }

    /// Decodes frame t+1 token by token from f_t (B, S, C) with the internal-frame module.
    /// With `poses`, phi and v are taken from them (follow a path) and only the image tokens
    /// are sampled; without, the model samples its own phi and v first (drive itself).
    /// `choose(slot, logits (B, V))` picks the ids of each slot (the sampler, or a test's
    /// teacher forcing).
    pub(crate) fn decode_frame(
        &self,
        f: &Tensor,
        poses: Option<&[PoseTokens]>,
        choose: &mut dyn FnMut(usize, &Tensor) -> Result<Vec<u32>>,
        cache: &mut FrameCache,
        capture: Option<AttentionRequest>,
    ) -> Result<DecodedFrame> {
        let (b, s, c) = f.dims3()?;
        if let Some(p) = poses {
            check_poses(&self.cfg, p, b)?;
        }
        cache.reset();
        let want_layer = capture.filter(|r| r.kind == AttentionKind::Internal);
        let mut attn_rows = want_layer.map(|_| vec![0f32; b * s * s]);
        let mut rows: Vec<Vec<u32>> = vec![Vec::with_capacity(s); b];
        let sos = self.sos.reshape((1, 1, c))?.broadcast_as((b, 1, c))?;

        // First chunk: [sos] alone, or [sos, phi, v] when the pose is given.
        let mut x = match poses {
            Some(p) => {
                let phi: Vec<u32> = p.iter().map(|p| p.phi).collect();
                let v: Vec<u32> = p.iter().map(|p| p.v).collect();
                for (row, pose) in rows.iter_mut().zip(p) {
                    row.extend([pose.phi, pose.v]);
                }
                let phi = self.embed.slot_tokens(0, &Tensor::new(phi.as_slice(), &self.device)?)?;
                let v = self.embed.slot_tokens(1, &Tensor::new(v.as_slice(), &self.device)?)?;
                (Tensor::cat(&[&sos, &phi, &v], 1)? + f.narrow(1, 0, 3)?)?
            }
            None => (sos + f.narrow(1, 0, 1)?)?,
        };
        let mut pos = 0;
        loop {
            let l = x.dim(1)?;
            let bias = AttnBias::fixed(self.internal_bias.bias.narrow(1, pos, l)?.narrow(2, 0, pos + l)?); // (1, l, pos+l)
            let mut h = x;
            for (i, block) in self.internal.iter().enumerate() {
                let want = matches!(want_layer, Some(r) if r.layer == i);
                let out = block.step(&h, &bias, cache, i, want)?;
                if let (Some(buf), Some(w), Some(r)) = (attn_rows.as_mut(), out.weights, want_layer) {
                    let w = r.head.pick(&w, 1)?.to_dtype(DType::F32)?.to_vec3::<f32>()?; // (B, l, pos+l)
                    for (bi, rows_b) in w.iter().enumerate() {
                        for (qi, row) in rows_b.iter().enumerate() {
                            let at = (bi * s + pos + qi) * s;
                            buf[at..at + row.len()].copy_from_slice(row);
                        }
                    }
                }
                h = out.x;
            }
            cache.advance(l);
            let slot = pos + l - 1; // the last position predicts this slot
            let logits = self.slot_logits(&h.narrow(1, l - 1, 1)?, slot)?;
            let ids = choose(slot, &logits)?;
            for (row, id) in rows.iter_mut().zip(&ids) {
                row.push(*id);
            }
            pos += l;
            if pos == s {
                break;
            }
            let ids = Tensor::new(ids.as_slice(), &self.device)?;
            x = (self.embed.slot_tokens(slot, &ids)? + f.narrow(1, pos, 1)?)?;
        }
        let frames = rows.iter().map(|r| FrameTokens::from_row(r)).collect::<Result<Vec<_>>>()?;
        let internal = match attn_rows {
            Some(buf) => Some(Tensor::from_vec(buf, (b, s, s), &self.device)?),
            None => None,
        };
        Ok(DecodedFrame { frames, internal })
    }
}

/// Borrowed weights of the internal-frame path (see [`DrivingWorld::weights_for_fast_path`]).
pub(crate) struct FastPathWeights<'a> {
    pub blocks: Vec<FastBlockWeights<'a>>,
    pub ln_f: (&'a Tensor, &'a Tensor),
    /// (C, V) weights and (V,) biases of the phi, v and image heads.
    pub heads: [(&'a Tensor, &'a Tensor); 3],
    /// (V, C) embedding tables of phi, v and image tokens.
    pub tables: [&'a Tensor; 3],
    pub sos: &'a Tensor,
    /// (1, S, S)
    pub internal_bias: &'a Tensor,
}

pub(crate) struct FastBlockWeights<'a> {
    pub ln_attn: (&'a Tensor, &'a Tensor),
    pub qkv: &'a Tensor,
    pub q_norm: &'a Tensor,
    pub k_norm: &'a Tensor,
    pub proj: &'a Tensor,
    pub ln_mlp: (&'a Tensor, &'a Tensor),
    pub fc: &'a Tensor,
    pub fc_proj: &'a Tensor,
}

/// Output of a next-frame module pass over one new frame.
pub(crate) struct StepOut {
    /// (B, S, C) temporal-multimodal features f_t.
    pub f: Tensor,
    /// Captured weights (see `advance`).
    pub weights: Option<Tensor>,
}

/// One decoded frame per branch.
pub(crate) struct DecodedFrame {
    pub frames: Vec<FrameTokens>,
    /// (B, S, S) internal-frame weights, if requested.
    pub internal: Option<Tensor>,
}

/// Which weights next-frame block `i` should hand back for a request.
fn want_for(capture: Option<AttentionRequest>, i: usize) -> Want {
    match capture {
        Some(r) if r.layer == i => Want {
            temporal: r.kind == AttentionKind::Temporal,
            fusion: r.kind == AttentionKind::Fusion,
        },
        _ => Want::default(),
    }
}

/// Cross-entropy of the three heads against (B, T', S) targets.
pub(crate) fn frame_loss(cfg: &WorldModelConfig, logits: &Logits, targets: &Tensor) -> Result<LossParts> {
    let (b, t, _s) = targets.dims3()?;
    let n = cfg.image_tokens();
    let m = b * t;
    let ce = |logits: &Tensor, targets: Tensor, vocab: usize, count: usize| -> candle_core::Result<Tensor> {
        crate::ops::cross_entropy(&logits.reshape((count, vocab))?, &targets.flatten_all()?)
    };
    let phi = ce(&logits.phi, targets.i((.., .., 0))?.contiguous()?, cfg.phi_vocab, m)?;
    let v = ce(&logits.v, targets.i((.., .., 1))?.contiguous()?, cfg.v_vocab, m)?;
    let image = ce(&logits.image, targets.narrow(2, 2, n)?.contiguous()?, cfg.codebook_size, m * n)?;
    let pose_loss = ((&phi + &v)? * 0.5)?;
    let total = ((((&phi + &v)? + (&image * n as f64)?)?) / (n + 2) as f64)?;
    Ok(LossParts { loss: total, pose_loss, image_loss: image })
}
