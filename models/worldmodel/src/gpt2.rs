//! GPT-2 style baseline (paper Fig. 3 and Fig. 6): the same tokens flattened into one
//! sequence [phi_1, v_1, q_1^1..q_1^n, phi_2, ...] with plain causal next-token prediction.
//!
//! Same width, heads, QK-norm, MLP and total depth (n_next_frame_layers + n_internal_layers
//! blocks) and the same token tables and heads as DrivingWorld; positions are a learned
//! absolute frame embedding plus the same slot / 2D embeddings. Every token attends to all
//! earlier tokens of all frames, so attention cost grows with (T n)^2 and the KV cache with
//! T n: the comparison the paper draws.

use anyhow::{bail, Result};
use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::attention::{causal_mask, AttnBias, Attention, AttentionKind, AttentionRequest, Head, Qkv, BLOCKED};
use crate::cache::LayerKv;
use crate::config::WorldModelConfig;
use crate::layers::{linear, LayerNorm, Linear, Mlp, Pass};
use crate::model::{frame_loss, LossParts, Logits, TokenEmbedding};
use crate::tokens::{check_poses, check_tokens, FrameTokens, PoseTokens};

/// One GPT-2 block: x + attn(ln(x)); x + mlp(ln(x)).
#[derive(Debug, Clone)]
struct Gpt2Block {
    ln_attn: LayerNorm,
    attn: Attention,
    ln_mlp: LayerNorm,
    mlp: Mlp,
}

impl Gpt2Block {
    fn new(cfg: &WorldModelConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            ln_attn: LayerNorm::new(cfg.n_embd, cfg.norm_eps, vb.pp("ln_attn"))?,
            attn: Attention::new(cfg, vb.pp("attn"))?,
            ln_mlp: LayerNorm::new(cfg.n_embd, cfg.norm_eps, vb.pp("ln_mlp"))?,
            mlp: Mlp::new(cfg, vb.pp("mlp"))?,
        })
    }

    /// x: (B, L, C); `kv` = cached keys/values to attend to besides x's own (decode).
    fn forward(&self, x: &Tensor, bias: &AttnBias, pass: Pass, want: bool, cache: Option<(&mut Gpt2Cache, usize)>) -> Result<(Tensor, Option<Tensor>)> {
        let h = self.ln_attn.forward(x, pass)?;
        let Qkv { q, k, v } = self.attn.qkv(&h, pass)?; // (B, H, L, D)
        let kv = match cache {
            Some((cache, layer)) => cache.append(layer, &k, &v)?,
            None => LayerKv { k, v },
        };
        let a = self.attn.attend(&q, &kv.k, &kv.v, bias, pass, want)?;
        let x = (x + a.y)?;
        let x = (&x + self.mlp.forward(&self.ln_mlp.forward(&x, pass)?)?)?;
        Ok((x, a.weights))
    }
}

/// The growing KV cache of the baseline: (B, H, max_len, D) per layer.
#[derive(Debug, Clone)]
pub struct Gpt2Cache {
    layers: Vec<LayerKv>,
    len: usize,
    capacity: usize,
}

impl Gpt2Cache {
    fn new(cfg: &WorldModelConfig, batch: usize, capacity: usize, dtype: DType, device: &Device) -> Result<Self> {
        let shape = (batch, cfg.n_head, capacity, cfg.head_dim());
        let layers = (0..cfg.depth())
            .map(|_| Ok(LayerKv { k: Tensor::zeros(shape, dtype, device)?, v: Tensor::zeros(shape, dtype, device)? }))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { layers, len: 0, capacity })
    }

    fn append(&mut self, layer: usize, k: &Tensor, v: &Tensor) -> Result<LayerKv> {
        let l = k.dim(2)?;
        if self.len + l > self.capacity {
            bail!("GPT-2 cache: {} + {l} tokens exceed its capacity {}", self.len, self.capacity);
        }
        let kv = &self.layers[layer];
        kv.k.slice_set(&k.contiguous()?, 2, self.len)?;
        kv.v.slice_set(&v.contiguous()?, 2, self.len)?;
        let end = self.len + l;
        Ok(LayerKv { k: kv.k.narrow(2, 0, end)?, v: kv.v.narrow(2, 0, end)? })
    }

    /// Tokens cached.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Bytes the keys/values of the cached tokens occupy (what a growing cache would hold).
    pub fn used_bytes(&self) -> usize {
        self.layers.iter().map(|l| 2 * l.k.elem_count() / self.capacity * self.len * l.k.dtype().size_in_bytes()).sum()
    }
}

/// A generation stream of the baseline (no sliding window: it is a cost reference).
#[derive(Debug, Clone)]
pub struct Gpt2Stream {
    cache: Gpt2Cache,
    /// Final hidden state of the last token, (B, 1, C).
    last: Tensor,
    /// Frames in the cache.
    frames: usize,
}

impl Gpt2Stream {
    /// The KV cache.
    pub fn cache(&self) -> &Gpt2Cache {
        &self.cache
    }
}

/// The GPT-2 next-token baseline.
#[derive(Debug, Clone)]
pub struct Gpt2Baseline {
    cfg: WorldModelConfig,
    embed: TokenEmbedding,
    /// (context_frames + 1, C) learned absolute frame embedding.
    frame_pos: Tensor,
    blocks: Vec<Gpt2Block>,
    ln_f: LayerNorm,
    head_phi: Linear,
    head_v: Linear,
    head_image: Linear,
    device: Device,
    dtype: DType,
}

impl Gpt2Baseline {
    /// Builds the baseline with `cfg.depth()` blocks.
    pub fn new(cfg: &WorldModelConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let c = cfg.n_embd;
        let blocks = (0..cfg.depth())
            .map(|i| Gpt2Block::new(cfg, vb.pp(format!("blocks.{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            embed: TokenEmbedding::new(cfg, false, vb.pp("embed"))?,
            frame_pos: vb.pp("embed").get_with_hints(
                (cfg.context_frames + 1, c),
                "frame",
                Init::Randn { mean: 0.0, stdev: cfg.init_std },
            )?,
            blocks,
            ln_f: LayerNorm::new(c, cfg.norm_eps, vb.pp("ln_f"))?,
            head_phi: linear(c, cfg.phi_vocab, cfg.init_std, vb.pp("head_phi"))?,
            head_v: linear(c, cfg.v_vocab, cfg.init_std, vb.pp("head_v"))?,
            head_image: linear(c, cfg.codebook_size, cfg.init_std, vb.pp("head_image"))?,
            device: vb.device().clone(),
            dtype: vb.dtype(),
        })
    }

    /// The config.
    pub fn config(&self) -> &WorldModelConfig {
        &self.cfg
    }

    /// Parameters of the baseline for a config, without allocating it.
    pub fn param_count(cfg: &WorldModelConfig) -> usize {
        let c = cfg.n_embd;
        let attn = 4 * c * c + 2 * cfg.head_dim();
        let mlp = 2 * cfg.mlp_ratio * c * c;
        let block = 4 * c + attn + mlp;
        let vocab = cfg.phi_vocab + cfg.v_vocab + cfg.codebook_size;
        let embed = vocab * c + 2 * c + (cfg.image_h + cfg.image_w) * c + (cfg.context_frames + 1) * c;
        embed + cfg.depth() * block + 2 * c + (c + 1) * vocab
    }

    /// Embeds frames `first_frame..` of (B, T, S) tokens as one flat (B, T*S, C) sequence.
    fn embed_flat(&self, tokens: &Tensor, first_frame: usize) -> Result<Tensor> {
        let (b, t, s) = tokens.dims3()?;
        let c = self.cfg.n_embd;
        let frame = self.frame_pos.narrow(0, first_frame, t)?.unsqueeze(1)?; // (T, 1, C)
        let x = self.embed.tokens(tokens)?.broadcast_add(&self.embed.positions()?)?.broadcast_add(&frame)?;
        Ok(x.reshape((b, t * s, c))?)
    }

    /// Final hidden states (B, T*S, C) of an uncached causal forward, and the all-head
    /// weights of each layer in `capture`, in that order.
    fn hidden(&self, tokens: &Tensor, pass: Pass, capture: &[usize]) -> Result<(Tensor, Vec<Tensor>)> {
        let mut x = self.embed_flat(tokens, 0)?;
        let mask = AttnBias::fixed(causal_mask(x.dim(1)?, self.dtype, &self.device)?);
        let mut captured = Vec::new();
        for (i, block) in self.blocks.iter().enumerate() {
            let (y, w) = block.forward(&x, &mask, pass, capture.contains(&i), None)?;
            captured.extend(w.map(|w| (i, w)));
            x = y;
        }
        let weights = capture
            .iter()
            .map(|l| captured.iter().find(|(i, _)| i == l).map(|(_, w)| w.clone()).ok_or_else(|| anyhow::anyhow!("attention of layer {l} was not captured")))
            .collect::<Result<Vec<_>>>()?;
        Ok((self.ln_f.forward(&x, pass)?, weights))
    }

    fn check_frames(&self, t: usize) -> Result<()> {
        if t > self.cfg.context_frames + 1 {
            bail!("the GPT-2 baseline takes at most context_frames + 1 = {} frames, got {t}", self.cfg.context_frames + 1);
        }
        Ok(())
    }

    /// Loss of frames 1..T-1 (the frames DrivingWorld predicts too) given (possibly
    /// corrupted) `inputs` and clean `targets`, both (B, T, S).
    pub fn loss_parts(&self, inputs: &Tensor, targets: &Tensor, train: bool) -> Result<LossParts> {
        let dims = check_tokens(&self.cfg, inputs, 2)?;
        if targets.dims() != inputs.dims() {
            bail!("targets {:?} and inputs {:?} must have the same shape", targets.shape(), inputs.shape());
        }
        check_tokens(&self.cfg, targets, 2)?;
        self.check_frames(dims.t)?;
        let pass = if train { Pass::Train } else { Pass::Infer };
        let (h, _) = self.hidden(inputs, pass, &[])?;
        let logits = self.frame_logits(&h, dims.t)?;
        frame_loss(&self.cfg, &logits, &targets.narrow(1, 1, dims.t - 1)?)
    }

    /// Regroups next-token predictions into per-frame logits: hidden state p predicts
    /// token p+1, so frame t's phi comes from the last token of frame t-1.
    fn frame_logits(&self, h: &Tensor, t: usize) -> Result<Logits> {
        let b = h.dim(0)?;
        let (s, n) = (self.cfg.frame_tokens(), self.cfg.image_tokens());
        let rows = |offsets: &mut dyn Iterator<Item = usize>| -> Result<Tensor> {
            let idx: Vec<u32> = offsets.map(|p| p as u32).collect();
            Ok(h.index_select(&Tensor::new(idx.as_slice(), &self.device)?, 1)?)
        };
        let phi = rows(&mut (1..t).map(|f| f * s - 1))?; // (B, T', C)
        let v = rows(&mut (1..t).map(|f| f * s))?;
        let image = rows(&mut (1..t).flat_map(|f| (2..s).map(move |j| f * s + j - 1)))?; // (B, T'*n, C)
        Ok(Logits {
            phi: self.head_phi.forward(&phi)?,
            v: self.head_v.forward(&v)?,
            image: self.head_image.forward(&image)?.reshape((b, t - 1, n, ()))?,
        })
    }

    /// Teacher-forced logits of frames 1..T-1.
    pub fn logits(&self, tokens: &Tensor) -> Result<Logits> {
        let dims = check_tokens(&self.cfg, tokens, 2)?;
        self.check_frames(dims.t)?;
        let (h, _) = self.hidden(tokens, Pass::Infer, &[])?;
        self.frame_logits(&h, dims.t)
    }

    /// The full causal attention matrix of one layer and head: (B, T*S, T*S).
    pub fn attention(&self, tokens: &Tensor, request: AttentionRequest) -> Result<Tensor> {
        let dims = check_tokens(&self.cfg, tokens, 1)?;
        self.check_frames(dims.t)?;
        if request.kind != AttentionKind::Gpt2 {
            bail!("the GPT-2 baseline only has AttentionKind::Gpt2, got {:?}", request.kind);
        }
        request.check(&self.cfg, self.cfg.depth())?;
        request.head.pick(&self.attention_heads(tokens, request.layer)?, 1)
    }

    /// All heads of one layer's full causal attention: (B, H, T*S, T*S).
    pub fn attention_heads(&self, tokens: &Tensor, layer: usize) -> Result<Tensor> {
        Ok(self.attention_heads_of(tokens, &[layer])?.remove(0))
    }

    /// [`Gpt2Baseline::attention_heads`] of several layers from one forward pass.
    pub fn attention_heads_of(&self, tokens: &Tensor, layers: &[usize]) -> Result<Vec<Tensor>> {
        check_tokens(&self.cfg, tokens, 1)?;
        for &layer in layers {
            AttentionRequest { kind: AttentionKind::Gpt2, layer, head: Head::Index(0) }.check(&self.cfg, self.cfg.depth())?;
        }
        Ok(self.hidden(tokens, Pass::Infer, layers)?.1)
    }

    /// Causal bias of a chunk of `l` new tokens after `past` cached ones: (1, l, past+l).
    fn chunk_bias(&self, past: usize, l: usize) -> Result<AttnBias> {
        let total = past + l;
        let data: Vec<f32> = (0..l * total).map(|ij| if ij % total > past + ij / total { BLOCKED } else { 0.0 }).collect();
        Ok(AttnBias::fixed(Tensor::from_vec(data, (1, l, total), &self.device)?.to_dtype(self.dtype)?))
    }

    /// Runs a chunk of flat embeddings (B, l, C) through the blocks against the cache.
    fn run_chunk(&self, x: Tensor, cache: &mut Gpt2Cache) -> Result<Tensor> {
        let l = x.dim(1)?;
        let bias = self.chunk_bias(cache.len, l)?;
        let mut x = x;
        for (i, block) in self.blocks.iter().enumerate() {
            x = block.forward(&x, &bias, Pass::Infer, false, Some((cache, i)))?.0;
        }
        cache.len += l;
        Ok(self.ln_f.forward(&x.narrow(1, l - 1, 1)?, Pass::Infer)?)
    }

    /// Prefills a (B, T, S) context with room for `max_frames` frames in all.
    pub fn start(&self, context: &Tensor, max_frames: usize) -> Result<Gpt2Stream> {
        let dims = check_tokens(&self.cfg, context, 1)?;
        if max_frames <= dims.t {
            bail!("max_frames {max_frames} must exceed the {} context frames", dims.t);
        }
        self.check_frames(max_frames)?;
        let s = self.cfg.frame_tokens();
        let mut cache = Gpt2Cache::new(&self.cfg, dims.b, max_frames * s, self.dtype, &self.device)?;
        let last = self.run_chunk(self.embed_flat(context, 0)?, &mut cache)?;
        Ok(Gpt2Stream { cache, last, frames: dims.t })
    }

    /// Generates one frame per branch token by token; `choose(slot, logits (B, V))` picks
    /// ids (e.g. a sampler). With `poses`, phi and v are given and only image tokens chosen.
    pub fn next_frame(
        &self,
        stream: &mut Gpt2Stream,
        poses: Option<&[PoseTokens]>,
        choose: &mut dyn FnMut(usize, &Tensor) -> Result<Vec<u32>>,
    ) -> Result<Vec<FrameTokens>> {
        let b = stream.last.dim(0)?;
        let s = self.cfg.frame_tokens();
        let frame = stream.frames;
        self.check_frames(frame + 1)?;
        let pos = |slot: usize| -> Result<Tensor> {
            // Position embedding of `slot` in frame `frame`: (1, 1, C).
            let p = self.embed.positions()?.i(slot)?;
            Ok((p + self.frame_pos.i(frame)?)?.reshape((1, 1, ()))?)
        };
        let mut rows: Vec<Vec<u32>> = vec![Vec::with_capacity(s); b];
        let mut slot = 0;
        if let Some(p) = poses {
            check_poses(&self.cfg, p, b)?;
            let phi: Vec<u32> = p.iter().map(|p| p.phi).collect();
            let v: Vec<u32> = p.iter().map(|p| p.v).collect();
            for (row, pose) in rows.iter_mut().zip(p) {
                row.extend([pose.phi, pose.v]);
            }
            let phi = self.embed.slot_tokens(0, &Tensor::new(phi.as_slice(), &self.device)?)?.broadcast_add(&pos(0)?)?;
            let v = self.embed.slot_tokens(1, &Tensor::new(v.as_slice(), &self.device)?)?.broadcast_add(&pos(1)?)?;
            stream.last = self.run_chunk(Tensor::cat(&[phi, v], 1)?, &mut stream.cache)?;
            slot = 2;
        }
        while slot < s {
            let head = match slot {
                0 => &self.head_phi,
                1 => &self.head_v,
                _ => &self.head_image,
            };
            let logits = head.forward(&stream.last.squeeze(1)?)?; // (B, V)
            let ids = choose(slot, &logits)?;
            for (row, id) in rows.iter_mut().zip(&ids) {
                row.push(*id);
            }
            let x = self.embed.slot_tokens(slot, &Tensor::new(ids.as_slice(), &self.device)?)?.broadcast_add(&pos(slot)?)?;
            stream.last = self.run_chunk(x, &mut stream.cache)?;
            slot += 1;
        }
        stream.frames += 1;
        rows.iter().map(|r| FrameTokens::from_row(r)).collect()
    }
}
