//! DrivingWorld's temporal-aware VQ video tokenizer (arXiv 2412.19505, sec. 3.2): a
//! VQGAN conv encoder/decoder (Esser et al., arXiv 2012.09841) with a causal temporal
//! attention layer at every latent position before and after the quantizer, and an
//! l2-normalised codebook as in LlamaGen (arXiv 2406.06525).
//!
//! Differs from the official release: the two temporal layers have their own weights
//! (the release shares one block), and they use a learned relative-position bias instead
//! of absolute time embeddings, so a frame's output depends only on the frames inside its
//! window and not on where the window sits in the clip. That makes one-frame-at-a-time
//! decoding with a sliding window exact.

use crate::config::TokenizerConfig;
use crate::ops::{self, ConvSpec};
use anyhow::{bail, Result};
use candle_core::{DType, IndexOp, Tensor, D};
use candle_nn::{Init, VarBuilder};

const NORM_EPS: f64 = 1e-6;
/// Logit for masked attention pairs: exp underflows to exactly 0 in f32/f64.
const MASKED: f32 = -1e9;

/// Conv2d with bias through the im2col kernel of `ops` (fast exact backward on CPU).
struct Conv2d {
    weight: Tensor,
    bias: Tensor,
    spec: ConvSpec,
}

impl Conv2d {
    fn new(c_in: usize, c_out: usize, spec: ConvSpec, vb: VarBuilder) -> Result<Self> {
        // PyTorch's default conv init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
        let bound = 1.0 / ((c_in * spec.k * spec.k) as f64).sqrt();
        let init = Init::Uniform { lo: -bound, up: bound };
        let weight = vb.get_with_hints((c_out, c_in, spec.k, spec.k), "weight", init)?;
        let bias = vb.get_with_hints(c_out, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias, spec })
    }

    /// (N, C_in, H, W) -> (N, C_out, H', W')
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(ops::conv2d(x, &self.weight, &self.bias, self.spec)?)
    }
}

/// GroupNorm, optionally fused with the SiLU that follows it in every VQGAN ResBlock.
struct GroupNorm {
    gamma: Tensor,
    beta: Tensor,
    groups: usize,
}

impl GroupNorm {
    fn new(c: usize, groups: usize, vb: VarBuilder) -> Result<Self> {
        let gamma = vb.get_with_hints(c, "weight", Init::Const(1.0))?;
        let beta = vb.get_with_hints(c, "bias", Init::Const(0.0))?;
        Ok(Self { gamma, beta, groups })
    }

    fn forward(&self, x: &Tensor, silu: bool) -> Result<Tensor> {
        Ok(ops::group_norm(x, &self.gamma, &self.beta, self.groups, NORM_EPS, silu)?)
    }
}

struct ResBlock {
    norm1: GroupNorm,
    conv1: Conv2d,
    norm2: GroupNorm,
    conv2: Conv2d,
    shortcut: Option<Conv2d>,
}

impl ResBlock {
    fn new(c_in: usize, c_out: usize, groups: usize, vb: VarBuilder) -> Result<Self> {
        let shortcut = match c_in != c_out {
            true => Some(Conv2d::new(c_in, c_out, ConvSpec::same(1), vb.pp("nin_shortcut"))?),
            false => None,
        };
        Ok(Self {
            norm1: GroupNorm::new(c_in, groups, vb.pp("norm1"))?,
            conv1: Conv2d::new(c_in, c_out, ConvSpec::same(3), vb.pp("conv1"))?,
            norm2: GroupNorm::new(c_out, groups, vb.pp("norm2"))?,
            conv2: Conv2d::new(c_out, c_out, ConvSpec::same(3), vb.pp("conv2"))?,
            shortcut,
        })
    }

    /// (N, C_in, H, W) -> (N, C_out, H, W)
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.conv1.forward(&self.norm1.forward(x, true)?)?;
        let h = self.conv2.forward(&self.norm2.forward(&h, true)?)?;
        let skip = match &self.shortcut {
            Some(c) => c.forward(x)?,
            None => x.clone(),
        };
        Ok((skip + h)?)
    }
}

/// VQGAN's downsampler: pad right/bottom by one, 3x3 conv with stride 2.
const DOWNSAMPLE: ConvSpec = ConvSpec { k: 3, stride: 2, pad_lo: 0, pad_hi: 1 };


/// Single-head self-attention over the positions of one frame (VQGAN's AttnBlock).
struct SpatialAttention {
    norm: GroupNorm,
    qkv: Conv2d,
    proj: Conv2d,
}

impl SpatialAttention {
    fn new(c: usize, groups: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: GroupNorm::new(c, groups, vb.pp("norm"))?,
            qkv: Conv2d::new(c, 3 * c, ConvSpec::same(1), vb.pp("qkv"))?,
            proj: Conv2d::new(c, c, ConvSpec::same(1), vb.pp("proj_out"))?,
        })
    }

    /// (N, C, H, W) -> (N, C, H, W)
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        let qkv = self.qkv.forward(&self.norm.forward(x, false)?)?.reshape((n, 3, c, h * w))?;
        let q = qkv.i((.., 0))?.transpose(1, 2)?.contiguous()?; // (N, HW, C)
        let k = qkv.i((.., 1))?.contiguous()?; // (N, C, HW)
        let v = qkv.i((.., 2))?.contiguous()?; // (N, C, HW)
        let att = (q.matmul(&k)? * (c as f64).powf(-0.5))?; // (N, HW_q, HW_k)
        let att = candle_nn::ops::softmax(&att, D::Minus1)?;
        let out = v.matmul(&att.t()?)?.reshape((n, c, h, w))?; // (N, C, HW_q)
        Ok((x + self.proj.forward(&out)?)?)
    }
}

/// ResBlock, attention, ResBlock at the lowest resolution.
struct MidBlock {
    res1: ResBlock,
    attn: Option<SpatialAttention>,
    res2: ResBlock,
}

impl MidBlock {
    fn new(c: usize, cfg: &TokenizerConfig, vb: VarBuilder) -> Result<Self> {
        let g = cfg.norm_groups;
        let attn = match cfg.mid_attention {
            true => Some(SpatialAttention::new(c, g, vb.pp("attn_1"))?),
            false => None,
        };
        Ok(Self { res1: ResBlock::new(c, c, g, vb.pp("block_1"))?, attn, res2: ResBlock::new(c, c, g, vb.pp("block_2"))? })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = self.res1.forward(x)?;
        if let Some(a) = &self.attn {
            h = a.forward(&h)?;
        }
        self.res2.forward(&h)
    }
}

struct Level {
    blocks: Vec<ResBlock>,
    /// The stride-2 downsampling conv after the blocks, if any.
    resample: Option<Conv2d>,
}

/// Per-frame conv encoder: (N, 3, H, W) -> (N, z_channels, H/ds, W/ds).
struct Encoder {
    conv_in: Conv2d,
    levels: Vec<Level>,
    mid: MidBlock,
    norm_out: GroupNorm,
    conv_out: Conv2d,
}

impl Encoder {
    fn new(cfg: &TokenizerConfig, vb: VarBuilder) -> Result<Self> {
        let (g, nl) = (cfg.norm_groups, cfg.channel_mult.len());
        let conv_in = Conv2d::new(3, cfg.channels, ConvSpec::same(3), vb.pp("conv_in"))?;
        let mut c = cfg.channels;
        let mut levels = Vec::with_capacity(nl);
        for (i, m) in cfg.channel_mult.iter().enumerate() {
            let vbl = vb.pp(format!("down.{i}"));
            let mut blocks = Vec::with_capacity(cfg.num_res_blocks);
            for j in 0..cfg.num_res_blocks {
                blocks.push(ResBlock::new(c, cfg.channels * m, g, vbl.pp(format!("block.{j}")))?);
                c = cfg.channels * m;
            }
            let resample = match i + 1 < nl {
                true => Some(Conv2d::new(c, c, DOWNSAMPLE, vbl.pp("downsample"))?),
                false => None,
            };
            levels.push(Level { blocks, resample });
        }
        Ok(Self {
            conv_in,
            levels,
            mid: MidBlock::new(c, cfg, vb.pp("mid"))?,
            norm_out: GroupNorm::new(c, g, vb.pp("norm_out"))?,
            conv_out: Conv2d::new(c, cfg.z_channels, ConvSpec::same(3), vb.pp("conv_out"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = self.conv_in.forward(x)?;
        for level in &self.levels {
            for b in &level.blocks {
                h = b.forward(&h)?;
            }
            if let Some(down) = &level.resample {
                h = down.forward(&h)?;
            }
        }
        let h = self.mid.forward(&h)?;
        self.conv_out.forward(&self.norm_out.forward(&h, true)?)
    }
}

/// How a decoder level's output reaches the next, higher resolution.
enum Upsample {
    /// Nearest 2x, then a 3x3 conv at the higher resolution (VQGAN's).
    Conv(Conv2d),
    /// A 1x1 conv to 4x the next width at the lower resolution, then depth-to-space.
    Shuffle(Conv2d),
}

impl Upsample {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Self::Conv(c) => c.forward(&ops::upsample2x(x)?),
            Self::Shuffle(c) => depth_to_space(&c.forward(x)?),
        }
    }
}

/// (N, 4C, H, W) -> (N, C, 2H, 2W): channel 4c + 2i + j becomes sub-pixel (i, j) of c.
fn depth_to_space(x: &Tensor) -> Result<Tensor> {
    let (n, c4, h, w) = x.dims4()?;
    let c = c4 / 4;
    let x = x.reshape(vec![n, c, 2, 2, h, w])?.permute(vec![0, 1, 4, 2, 5, 3])?;
    Ok(x.contiguous()?.reshape((n, c, 2 * h, 2 * w))?)
}

struct DecoderLevel {
    blocks: Vec<ResBlock>,
    /// Into the next higher resolution, if any.
    up: Option<Upsample>,
}

/// Per-frame conv decoder: (N, z_channels, h, w) -> (N, 3, H, W). Widths and depths per
/// level come from the config (the encoder's mirror, or a [`DecoderLayout`](crate::config::DecoderLayout)).
struct Decoder {
    conv_in: Conv2d,
    mid: MidBlock,
    /// In processing order, lowest resolution first.
    levels: Vec<DecoderLevel>,
    norm_out: GroupNorm,
    conv_out: Conv2d,
}

impl Decoder {
    fn new(cfg: &TokenizerConfig, vb: VarBuilder) -> Result<Self> {
        let g = cfg.norm_groups;
        let mut c = cfg.decoder_width(cfg.channel_mult.len() - 1);
        let conv_in = Conv2d::new(cfg.z_channels, c, ConvSpec::same(3), vb.pp("conv_in"))?;
        let mid = MidBlock::new(c, cfg, vb.pp("mid"))?;
        let mut levels = Vec::with_capacity(cfg.channel_mult.len());
        for i in (0..cfg.channel_mult.len()).rev() {
            let vbl = vb.pp(format!("up.{i}"));
            let mut blocks = Vec::with_capacity(cfg.decoder_blocks(i));
            for j in 0..cfg.decoder_blocks(i) {
                blocks.push(ResBlock::new(c, cfg.decoder_width(i), g, vbl.pp(format!("block.{j}")))?);
                c = cfg.decoder_width(i);
            }
            let up = match i {
                0 => None,
                _ if cfg.decoder_shuffles_into(i - 1) => {
                    let next = cfg.decoder_width(i - 1);
                    let conv = Conv2d::new(c, 4 * next, ConvSpec::same(1), vbl.pp("shuffle"))?;
                    c = next;
                    Some(Upsample::Shuffle(conv))
                }
                _ => Some(Upsample::Conv(Conv2d::new(c, c, ConvSpec::same(3), vbl.pp("upsample"))?)),
            };
            levels.push(DecoderLevel { blocks, up });
        }
        Ok(Self {
            conv_in,
            mid,
            levels,
            norm_out: GroupNorm::new(c, g, vb.pp("norm_out"))?,
            conv_out: Conv2d::new(c, 3, ConvSpec::same(3), vb.pp("conv_out"))?,
        })
    }

    fn forward(&self, z: &Tensor) -> Result<Tensor> {
        let mut h = self.mid.forward(&self.conv_in.forward(z)?)?;
        for level in &self.levels {
            for b in &level.blocks {
                h = b.forward(&h)?;
            }
            if let Some(up) = &level.up {
                h = up.forward(&h)?;
            }
        }
        self.conv_out.forward(&self.norm_out.forward(&h, true)?)
    }
}

/// LayerNorm through `layer_norm_slow`: the fused candle op has no backward (candle-notes).
struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    fn new(c: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(c, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(c, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, 1e-5)?)
    }
}

struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    /// `zero`: output projections of the temporal block start at zero, so the block starts
    /// as the identity and the per-frame autoencoder trains first.
    fn new(c_in: usize, c_out: usize, zero: bool, vb: VarBuilder) -> Result<Self> {
        let bound = 1.0 / (c_in as f64).sqrt();
        let init = match zero {
            true => Init::Const(0.0),
            false => Init::Uniform { lo: -bound, up: bound },
        };
        let weight = vb.get_with_hints((c_out, c_in), "weight", init)?;
        let bias = vb.get_with_hints(c_out, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias })
    }

    /// (..., C_in) -> (..., C_out)
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut dims = x.dims().to_vec();
        let c_in = dims.pop().unwrap_or(0);
        let y = x.reshape(((), c_in))?.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)?;
        dims.push(self.weight.dim(0)?);
        Ok(y.reshape(dims)?)
    }
}

/// Pre-norm transformer block whose attention runs along time at each latent position,
/// causal and limited to the last `window` frames.
struct TemporalBlock {
    norm1: LayerNorm,
    qkv: Linear,
    /// (heads, window): logit bias by distance in frames, 0 = the frame itself.
    rel_bias: Tensor,
    proj: Linear,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    heads: usize,
    window: usize,
}

impl TemporalBlock {
    fn new(cfg: &TokenizerConfig, vb: VarBuilder) -> Result<Self> {
        let (c, heads, window) = (cfg.z_channels, cfg.temporal_heads, cfg.temporal_window);
        let hidden = c * cfg.temporal_mlp_ratio;
        Ok(Self {
            norm1: LayerNorm::new(c, vb.pp("norm1"))?,
            qkv: Linear::new(c, 3 * c, false, vb.pp("qkv"))?,
            rel_bias: vb.get_with_hints((heads, window), "rel_bias", Init::Const(0.0))?,
            proj: Linear::new(c, c, true, vb.pp("proj"))?,
            norm2: LayerNorm::new(c, vb.pp("norm2"))?,
            fc1: Linear::new(c, hidden, false, vb.pp("fc1"))?,
            fc2: Linear::new(hidden, c, true, vb.pp("fc2"))?,
            heads,
            window,
        })
    }

    /// (B, T, C, h, w) -> (B, T, C, h, w)
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, c, h, w) = x.dims5()?;
        let s = x.permute((0, 3, 4, 1, 2))?.reshape((b * h * w, t, c))?; // (S, T, C), S = B*h*w
        let s = (&s + self.attention(&self.norm1.forward(&s)?)?)?;
        let mlp = self.fc2.forward(&self.fc1.forward(&self.norm2.forward(&s)?)?.gelu_erf()?)?;
        let s = (s + mlp)?;
        Ok(s.reshape((b, h, w, t, c))?.permute((0, 3, 4, 1, 2))?.contiguous()?)
    }

    /// (S, T, C) -> (S, T, C)
    fn attention(&self, x: &Tensor) -> Result<Tensor> {
        let (s, t, c) = x.dims3()?;
        let hd = c / self.heads;
        let qkv = self.qkv.forward(x)?.reshape((s, t, 3, self.heads, hd))?.permute((2, 0, 3, 1, 4))?;
        let q = qkv.i(0)?.contiguous()?; // (S, H, T, hd)
        let k = qkv.i(1)?.contiguous()?;
        let v_t = qkv.i(2)?.transpose(2, 3)?.contiguous()?; // (S, H, hd, T)
        // T is a handful of frames: S*H tiny matmuls cost more in dispatch than these
        // broadcast products, which run as a few large elementwise passes. Both reduce over
        // the last dim: candle's sum over an inner dim is several times slower.
        let att = q.unsqueeze(3)?.broadcast_mul(&k.unsqueeze(2)?)?.sum(D::Minus1)?; // (S, H, T_q, T_k)
        let att = (att * (hd as f64).powf(-0.5))?.broadcast_add(&self.bias(t, q.dtype())?)?;
        let att = candle_nn::ops::softmax(&att, D::Minus1)?;
        let y = att.unsqueeze(3)?.broadcast_mul(&v_t.unsqueeze(2)?)?.sum(D::Minus1)?; // (S, H, T_q, hd)
        self.proj.forward(&y.transpose(1, 2)?.reshape((s, t, c))?) // (S, T, C)
    }

    /// (H, T, T) logit bias: the learned bias by distance inside the causal window, a large
    /// negative value elsewhere. Built as rel_bias @ one-hot so its gradient is a matmul.
    fn bias(&self, t: usize, dtype: DType) -> Result<Tensor> {
        let (wn, dev) = (self.window, self.rel_bias.device());
        let mut onehot = vec![0f32; wn * t * t];
        let mut mask = vec![MASKED; t * t];
        for i in 0..t {
            for j in i.saturating_sub(wn - 1)..=i {
                onehot[(i - j) * t * t + i * t + j] = 1.0;
                mask[i * t + j] = 0.0;
            }
        }
        let onehot = Tensor::from_vec(onehot, (wn, t * t), dev)?.to_dtype(dtype)?;
        let mask = Tensor::from_vec(mask, (t, t), dev)?.to_dtype(dtype)?;
        let bias = self.rel_bias.matmul(&onehot)?.reshape((self.heads, t, t))?;
        Ok(bias.broadcast_add(&mask)?)
    }
}

/// Result of quantizing (N, D, h, w) latents.
struct Quantized {
    /// (N, D, h, w) codebook vectors with straight-through gradients to the encoder.
    z_q: Tensor,
    /// (N, h, w) u32 code indices.
    codes: Tensor,
    /// mean |z_q - sg(z)|^2: moves the codes towards the encoder outputs.
    codebook_loss: Tensor,
    /// mean |sg(z_q) - z|^2 (unweighted): keeps the encoder near its codes.
    commit_loss: Tensor,
    /// (N*h*w, D) the l2-normalised encoder outputs, detached (for dead-code restarts).
    latents: Tensor,
}

fn l2_normalize(x: &Tensor) -> Result<Tensor> {
    let norm = (x.sqr()?.sum_keepdim(D::Minus1)? + 1e-12)?.sqrt()?;
    Ok(x.broadcast_div(&norm)?)
}

/// Nearest-code lookup by cosine similarity in an l2-normalised codebook.
struct Quantizer {
    /// (K, D), normalised on use, so restarts and Adam never have to keep it on the sphere.
    embedding: Tensor,
}

impl Quantizer {
    fn nearest_among(&self, among: usize) -> Result<Vec<usize>> {
        let (k, _) = self.embedding.dims2()?;
        if among == 0 || among > k {
            bail!("the nearest of the first {among} codes: the codebook has {k}");
        }
        if among == k {
            return Ok((0..k).collect());
        }
        let e = l2_normalize(&self.embedding.detach())?;
        let rest = e.narrow(0, among, k - among)?.matmul(&e.narrow(0, 0, among)?.t()?)?.argmax(1)?.to_vec1::<u32>()?;
        Ok((0..among).chain(rest.into_iter().map(|c| c as usize)).collect())
    }

    fn new(cfg: &TokenizerConfig, vb: VarBuilder) -> Result<Self> {
        // Rows of norm ~1 (as LlamaGen, which normalises its init): Adam's step then moves a
        // code by about lr radians, whatever the codebook size.
        let init = Init::Randn { mean: 0.0, stdev: (cfg.code_dim as f64).powf(-0.5) };
        Ok(Self { embedding: vb.get_with_hints((cfg.codebook_size, cfg.code_dim), "embedding", init)? })
    }

    /// (N, D, h, w) -> Quantized
    fn forward(&self, z: &Tensor) -> Result<Quantized> {
        let (n, d, h, w) = z.dims4()?;
        let zf = l2_normalize(&z.permute((0, 2, 3, 1))?.reshape((n * h * w, d))?)?; // (M, D)
        let codes = self.nearest(&zf)?; // (M,)
        let zq = l2_normalize(&self.embedding)?.index_select(&codes, 0)?; // (M, D)
        let codebook_loss = (&zq - zf.detach())?.sqr()?.mean_all()?;
        let commit_loss = (zq.detach() - &zf)?.sqr()?.mean_all()?;
        let st = (&zf + (&zq - &zf)?.detach())?;
        Ok(Quantized {
            z_q: st.reshape((n, h, w, d))?.permute((0, 3, 1, 2))?.contiguous()?,
            codes: codes.reshape((n, h, w))?,
            codebook_loss,
            commit_loss,
            latents: zf.detach(),
        })
    }

    /// (M, D) normalised latents -> (M,) u32 indices of the most similar codes.
    fn nearest(&self, zf: &Tensor) -> Result<Tensor> {
        let e = l2_normalize(&self.embedding.detach())?;
        Ok(zf.detach().matmul(&e.t()?)?.argmax(D::Minus1)?)
    }

    /// (...) u32 codes -> (..., D) normalised codebook vectors.
    fn lookup(&self, codes: &Tensor) -> Result<Tensor> {
        let mut dims = codes.dims().to_vec();
        let e = l2_normalize(&self.embedding)?.index_select(&codes.flatten_all()?, 0)?;
        dims.push(e.dim(1)?);
        Ok(e.reshape(dims)?)
    }
}

/// Codes of a clip and the codebook vectors they select.
#[derive(Debug, Clone)]
pub struct Encoded {
    /// (B, T, h, w) u32 code indices.
    pub codes: Tensor,
    /// (B, T, D, h, w) the codebook vectors (what the decoder consumes).
    pub quantized: Tensor,
    /// (B, T, D, h, w) l2-normalised encoder outputs before quantization.
    pub latents: Tensor,
}

/// Everything a training step needs from one forward pass.
#[derive(Debug, Clone)]
pub struct TrainOutput {
    /// (B, T, 3, H, W) reconstruction, in [-1, 1] when trained.
    pub recon: Tensor,
    /// (B, T, h, w) u32 codes.
    pub codes: Tensor,
    /// Scalar: mean squared distance of the selected codes to sg(latents).
    pub codebook_loss: Tensor,
    /// Scalar, unweighted: mean squared distance of the latents to sg(codes).
    pub commit_loss: Tensor,
    /// (B*T*h*w, D) detached normalised latents, the pool dead codes restart from.
    pub latents: Tensor,
}

/// The temporal-aware VQ video tokenizer: frames (B, T, 3, H, W) in [-1, 1] <-> codes
/// (B, T, h, w). Causal in time: frame t's codes depend on frames <= t only, and so does
/// the decoding of frame t on codes <= t.
pub struct VideoTokenizer {
    cfg: TokenizerConfig,
    encoder: Encoder,
    pre_temporal: Option<TemporalBlock>,
    quant_conv: Conv2d,
    quantizer: Quantizer,
    post_quant_conv: Conv2d,
    post_temporal: Option<TemporalBlock>,
    decoder: Decoder,
    dtype: DType,
}

impl VideoTokenizer {
    pub fn new(cfg: &TokenizerConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let temporal = |name: &str| -> Result<Option<TemporalBlock>> {
            match cfg.temporal {
                true => Ok(Some(TemporalBlock::new(cfg, vb.pp(name))?)),
                false => Ok(None),
            }
        };
        Ok(Self {
            cfg: cfg.clone(),
            encoder: Encoder::new(cfg, vb.pp("encoder"))?,
            pre_temporal: temporal("pre_temporal")?,
            quant_conv: Conv2d::new(cfg.z_channels, cfg.code_dim, ConvSpec::same(1), vb.pp("quant_conv"))?,
            quantizer: Quantizer::new(cfg, vb.pp("quantizer"))?,
            post_quant_conv: Conv2d::new(cfg.code_dim, cfg.z_channels, ConvSpec::same(1), vb.pp("post_quant_conv"))?,
            post_temporal: temporal("post_temporal")?,
            decoder: Decoder::new(cfg, vb.pp("decoder"))?,
            dtype: vb.dtype(),
        })
    }

    pub fn config(&self) -> &TokenizerConfig {
        &self.cfg
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The codebook variable (K, D), unnormalised; the trainer restarts dead rows in it.
    pub fn codebook(&self) -> &Tensor {
        &self.quantizer.embedding
    }

    /// For each code, the nearest of the first `among` codes by cosine (the lookup's own
    /// measure); those map to themselves. A world model moving onto a grown codebook starts
    /// each new code as its nearest old one.
    pub fn nearest_codes(&self, among: usize) -> Result<Vec<usize>> {
        self.quantizer.nearest_among(among)
    }

    /// Checks frames are (B, T, 3, H, W) in the model's dtype; returns (B, T).
    fn check_frames(&self, frames: &Tensor) -> Result<(usize, usize)> {
        let (h, w) = (self.cfg.image_height, self.cfg.image_width);
        let (b, t) = match *frames.dims() {
            [b, t, 3, fh, fw] if fh == h && fw == w && t > 0 => (b, t),
            _ => bail!("expected frames (B, T, 3, {h}, {w}) in [-1, 1], got shape {:?}", frames.dims()),
        };
        if frames.dtype() != self.dtype {
            bail!("frames are {:?} but the tokenizer runs in {:?}", frames.dtype(), self.dtype);
        }
        Ok((b, t))
    }

    /// Checks codes are (B, T, h, w) integers below the codebook size; returns them as u32.
    fn check_codes(&self, codes: &Tensor) -> Result<Tensor> {
        let (h, w) = self.cfg.latent_hw();
        match *codes.dims() {
            [_, t, ch, cw] if ch == h && cw == w && t > 0 => {}
            _ => bail!("expected codes (B, T, {h}, {w}), got shape {:?}", codes.dims()),
        }
        if codes.dtype().is_float() {
            bail!("codes must be integers, got {:?}", codes.dtype());
        }
        let codes = codes.to_dtype(DType::U32)?;
        let max = codes.flatten_all()?.max(0)?.to_scalar::<u32>()? as usize;
        if max >= self.cfg.codebook_size {
            bail!("code {max} is out of range for a codebook of {}", self.cfg.codebook_size);
        }
        Ok(codes)
    }

    /// (B, T, 3, H, W) -> (B*T, D, h, w) pre-quantization latents.
    fn encode_latents(&self, frames: &Tensor, b: usize, t: usize) -> Result<Tensor> {
        let (h, w) = (self.cfg.image_height, self.cfg.image_width);
        let z = self.encoder.forward(&frames.reshape((b * t, 3, h, w))?)?; // (B*T, Cz, h, w)
        let z = match &self.pre_temporal {
            Some(tb) => {
                let (_, c, lh, lw) = z.dims4()?;
                tb.forward(&z.reshape((b, t, c, lh, lw))?)?.reshape((b * t, c, lh, lw))?
            }
            None => z,
        };
        self.quant_conv.forward(&z)
    }

    /// (B*T, D, h, w) code vectors -> (B*T, Cz, h, w) decoder input.
    fn pre_decoder(&self, zq: &Tensor, b: usize, t: usize) -> Result<Tensor> {
        let z = self.post_quant_conv.forward(zq)?;
        match &self.post_temporal {
            Some(tb) => {
                let (_, c, lh, lw) = z.dims4()?;
                Ok(tb.forward(&z.reshape((b, t, c, lh, lw))?)?.reshape((b * t, c, lh, lw))?)
            }
            None => Ok(z),
        }
    }

    /// Frames (B, T, 3, H, W) in [-1, 1] -> codes. Frames beyond the temporal window are
    /// masked out, so a long clip gives exactly the codes of a sliding window.
    pub fn encode(&self, frames: &Tensor) -> Result<Encoded> {
        let (b, t) = self.check_frames(frames)?;
        let q = self.quantizer.forward(&self.encode_latents(frames, b, t)?)?;
        let (lh, lw) = self.cfg.latent_hw();
        let d = self.cfg.code_dim;
        let codes = q.codes.reshape((b, t, lh, lw))?;
        let quantized = self.quantizer.lookup(&codes)?.permute((0, 1, 4, 2, 3))?.contiguous()?;
        let latents = q.latents.reshape((b, t, lh, lw, d))?.permute((0, 1, 4, 2, 3))?.contiguous()?;
        Ok(Encoded { codes, quantized, latents })
    }

    /// Codes (B, T, h, w) -> frames (B, T, 3, H, W).
    pub fn decode_codes(&self, codes: &Tensor) -> Result<Tensor> {
        let codes = self.check_codes(codes)?;
        self.decode_vectors(&self.quantizer.lookup(&codes)?.permute((0, 1, 4, 2, 3))?)
    }

    /// Code-space vectors (B, T, D, h, w) -> frames (B, T, 3, H, W). With `Encoded::latents`
    /// this decodes without quantization: the gap to `decode_codes` is the quantization loss.
    pub fn decode_vectors(&self, z: &Tensor) -> Result<Tensor> {
        let (lh, lw) = self.cfg.latent_hw();
        let (b, t) = match *z.dims() {
            [b, t, d, zh, zw] if d == self.cfg.code_dim && zh == lh && zw == lw => (b, t),
            _ => bail!("expected code vectors (B, T, {}, {lh}, {lw}), got shape {:?}", self.cfg.code_dim, z.dims()),
        };
        let z = z.reshape((b * t, self.cfg.code_dim, lh, lw))?;
        let recon = self.decoder.forward(&self.pre_decoder(&z, b, t)?)?;
        Ok(recon.reshape((b, t, 3, self.cfg.image_height, self.cfg.image_width))?)
    }

    /// Codes (B, T, h, w) of a window ending at the newest frame -> that frame (B, 3, H, W).
    /// Runs the conv decoder on the last frame only: the streaming decode of a world model.
    pub fn decode_last(&self, codes: &Tensor) -> Result<Tensor> {
        let codes = self.check_codes(codes)?;
        let (b, t, lh, lw) = codes.dims4()?;
        let zq = self.quantizer.lookup(&codes)?.permute((0, 1, 4, 2, 3))?;
        let zq = zq.reshape((b * t, self.cfg.code_dim, lh, lw))?;
        let z = self.pre_decoder(&zq, b, t)?; // (B*T, Cz, h, w)
        let (_, c, _, _) = z.dims4()?;
        let last = z.reshape((b, t, c, lh, lw))?.i((.., t - 1))?.contiguous()?;
        self.decoder.forward(&last)
    }

    /// Codes (B, T, h, w) -> frames `from..T` (B, T - from, 3, H, W), each decoded from the
    /// window of `context_window` codes ending at it: what a rollout shows, frame by frame.
    pub fn decode_streaming(&self, codes: &Tensor, from: usize) -> Result<Tensor> {
        let codes = self.check_codes(codes)?;
        let t = codes.dim(1)?;
        if from >= t {
            bail!("decode from frame {from} of a clip of {t} frames");
        }
        let window = self.cfg.context_window();
        let frames = (from..t)
            .map(|i| {
                let start = (i + 1).saturating_sub(window);
                self.decode_last(&codes.narrow(1, start, i + 1 - start)?)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::stack(&frames, 1)?)
    }

    /// One differentiable pass: encode, quantize with straight-through gradients, decode.
    pub fn forward_train(&self, frames: &Tensor) -> Result<TrainOutput> {
        let (b, t) = self.check_frames(frames)?;
        let q = self.quantizer.forward(&self.encode_latents(frames, b, t)?)?;
        let recon = self.decoder.forward(&self.pre_decoder(&q.z_q, b, t)?)?;
        let (lh, lw) = self.cfg.latent_hw();
        Ok(TrainOutput {
            recon: recon.reshape((b, t, 3, self.cfg.image_height, self.cfg.image_width))?,
            codes: q.codes.reshape((b, t, lh, lw))?,
            codebook_loss: q.codebook_loss,
            commit_loss: q.commit_loss,
            latents: q.latents,
        })
    }

    /// [`forward_train`](Self::forward_train) with gradients through the decoding path
    /// only: the encoder, the quantizer's codebook and the codes are constants, so a
    /// decoder fine-tune learns to draw the codes it is given, never to change them.
    pub fn forward_train_decoder(&self, frames: &Tensor) -> Result<TrainOutput> {
        let (b, t) = self.check_frames(frames)?;
        let q = self.quantizer.forward(&self.encode_latents(frames, b, t)?.detach())?;
        let recon = self.decoder.forward(&self.pre_decoder(&q.z_q.detach(), b, t)?)?;
        let (lh, lw) = self.cfg.latent_hw();
        Ok(TrainOutput {
            recon: recon.reshape((b, t, 3, self.cfg.image_height, self.cfg.image_width))?,
            codes: q.codes.reshape((b, t, lh, lw))?,
            codebook_loss: q.codebook_loss.detach(),
            commit_loss: q.commit_loss.detach(),
            latents: q.latents,
        })
    }

    /// Whether a variable belongs to the decoding path (what turns code vectors into
    /// frames) rather than to the encoder or the codebook, which decide the codes.
    pub fn is_decoding_path(name: &str) -> bool {
        ["post_quant_conv.", "post_temporal.", "decoder."].iter().any(|p| name.starts_with(p))
    }

    /// Code usage of a batch of codes (any shape) from this tokenizer.
    pub fn codebook_usage(&self, codes: &Tensor) -> Result<crate::usage::CodeUsage> {
        crate::usage::CodeUsage::from_codes(codes, self.cfg.codebook_size)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::random_var_builder;
    use crate::testutil::{check_grads, check_grads_against, check_module, project, randn, var};
    use candle_core::Var;
    use candle_nn::VarMap;

    fn vb64(vm: &VarMap, seed: u64) -> VarBuilder<'static> {
        random_var_builder(vm, seed, DType::F64)
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> Result<f64> {
        Ok((a - b)?.abs()?.flatten_all()?.max(0)?.to_dtype(DType::F64)?.to_scalar::<f64>()?)
    }

    /// The tiny preset with a 3-frame window, built with every weight random (no
    /// identity-initialised temporal layers), in f64.
    fn random_tiny(temporal: bool, seed: u64) -> Result<(VarMap, VideoTokenizer)> {
        let cfg = TokenizerConfig { temporal, temporal_window: 3, ..TokenizerConfig::tiny() };
        let vm = VarMap::new();
        let m = VideoTokenizer::new(&cfg, vb64(&vm, seed))?;
        Ok((vm, m))
    }

    fn frames(t: usize, seed: u64) -> Result<Tensor> {
        Ok(randn(&[1, t, 3, 16, 32], seed)?.tanh()?)
    }

    #[test]
    fn resblock_gradients() -> Result<()> {
        let vm = VarMap::new();
        let block = ResBlock::new(4, 6, 2, vb64(&vm, 1))?;
        let x = var(&[2, 4, 5, 6], 1.0, 2)?;
        check_module("resblock", &vm, &[&x], &|| project(&block.forward(&x)?, 3), 12)
    }

    #[test]
    fn downsample_and_upsample_gradients() -> Result<()> {
        let vm = VarMap::new();
        let down = Conv2d::new(3, 4, DOWNSAMPLE, vb64(&vm, 4).pp("down"))?;
        let up = Conv2d::new(4, 3, ConvSpec::same(3), vb64(&vm, 5).pp("up"))?;
        let x = var(&[2, 3, 6, 8], 1.0, 6)?;
        let f = || {
            let h = down.forward(&x)?;
            assert_eq!(h.dims(), &[2, 4, 3, 4]);
            project(&up.forward(&ops::upsample2x(&h)?)?, 7)
        };
        check_module("downsample + upsample", &vm, &[&x], &f, 12)
    }

    #[test]
    fn group_norm_module_gradients() -> Result<()> {
        let vm = VarMap::new();
        let norm = GroupNorm::new(6, 3, vb64(&vm, 8))?;
        let x = var(&[2, 6, 3, 3], 1.0, 9)?;
        check_module("group norm + silu", &vm, &[&x], &|| project(&norm.forward(&x, true)?, 10), 12)
    }

    #[test]
    fn spatial_attention_gradients() -> Result<()> {
        let vm = VarMap::new();
        let attn = SpatialAttention::new(4, 2, vb64(&vm, 11))?;
        let x = var(&[2, 4, 3, 3], 1.0, 12)?;
        check_module("spatial attention", &vm, &[&x], &|| project(&attn.forward(&x)?, 13), 12)
    }

    #[test]
    fn temporal_block_gradients() -> Result<()> {
        // T = 5 > window 3, so masked pairs and every relative distance are exercised.
        let cfg = TokenizerConfig { z_channels: 8, temporal_heads: 2, temporal_window: 3, ..TokenizerConfig::tiny() };
        let vm = VarMap::new();
        let block = TemporalBlock::new(&cfg, vb64(&vm, 14))?;
        let x = var(&[1, 5, 8, 2, 2], 1.0, 15)?;
        check_module("temporal block", &vm, &[&x], &|| project(&block.forward(&x)?, 16), 12)
    }

    #[test]
    fn encoder_and_decoder_gradients() -> Result<()> {
        let cfg = TokenizerConfig::tiny();
        let vm = VarMap::new();
        let enc = Encoder::new(&cfg, vb64(&vm, 17))?;
        let x = var(&[1, 3, 16, 32], 1.0, 18)?;
        check_module("encoder", &vm, &[&x], &|| project(&enc.forward(&x)?, 19), 3)?;
        let vm = VarMap::new();
        let dec = Decoder::new(&cfg, vb64(&vm, 20))?;
        let z = var(&[1, cfg.z_channels, 8, 16], 1.0, 21)?;
        check_module("decoder", &vm, &[&z], &|| project(&dec.forward(&z)?, 22), 3)
    }

    #[test]
    fn depth_to_space_puts_each_channel_quad_into_its_sub_pixels() -> Result<()> {
        let x = Tensor::arange(0f32, 32.0, &candle_core::Device::Cpu)?.reshape((1, 8, 2, 2))?; // 2 channels x 4
        let y = depth_to_space(&x)?.squeeze(0)?.to_vec3::<f32>()?; // (2, 4, 4)
        for (c, h, w, i, j) in (0..32).map(|k| (k / 16, (k / 8) % 2, (k / 4) % 2, (k / 2) % 2, k % 2)) {
            // input channel 4c + 2i + j at (h, w) is output (c, 2h + i, 2w + j)
            let want = ((4 * c + 2 * i + j) * 4 + h * 2 + w) as f32;
            assert_eq!(y[c][2 * h + i][2 * w + j], want, "c {c} h {h} w {w} i {i} j {j}");
        }
        Ok(())
    }

    #[test]
    fn a_laid_out_decoder_has_gradients_and_its_own_widths() -> Result<()> {
        use crate::config::DecoderLayout;
        // Two levels: the low one 16 wide with no blocks, the full one 8 wide, entered by shuffle.
        let layout = DecoderLayout { widths: vec![8, 16], blocks: vec![1, 0], shuffle_into: vec![0] };
        let cfg = TokenizerConfig { decoder: Some(layout), ..TokenizerConfig::tiny() };
        cfg.validate()?;
        let vm = VarMap::new();
        let dec = Decoder::new(&cfg, vb64(&vm, 23))?;
        let z = var(&[1, cfg.z_channels, 8, 16], 1.0, 24)?;
        assert_eq!(dec.forward(&z)?.dims(), &[1, 3, 16, 32]);
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        assert!(names.iter().any(|n| n == "up.1.shuffle.weight"), "{names:?}");
        assert!(!names.iter().any(|n| n.contains("upsample")), "{names:?}");
        assert_eq!(vm.data().lock().unwrap()["up.0.block.0.conv1.weight"].dims(), &[8, 8, 3, 3]);
        check_module("laid-out decoder", &vm, &[&z], &|| project(&dec.forward(&z)?, 25), 3)?;
        // Lists of the wrong length and widths the norm cannot split are refused.
        let bad = TokenizerConfig { decoder: Some(DecoderLayout { widths: vec![8], blocks: vec![1, 0], shuffle_into: vec![] }), ..TokenizerConfig::tiny() };
        assert!(bad.validate().is_err());
        let bad = TokenizerConfig { decoder: Some(DecoderLayout { widths: vec![6, 16], blocks: vec![1, 0], shuffle_into: vec![] }), ..TokenizerConfig::tiny() };
        assert!(bad.validate().is_err());
        let bad = TokenizerConfig { decoder: Some(DecoderLayout { widths: vec![8, 16], blocks: vec![1, 0], shuffle_into: vec![1] }), ..TokenizerConfig::tiny() };
        assert!(bad.validate().is_err());
        Ok(())
    }

    #[test]
    fn quantizer_gradients() -> Result<()> {
        let cfg = TokenizerConfig { codebook_size: 16, code_dim: 4, ..TokenizerConfig::tiny() };
        let vm = VarMap::new();
        let q = Quantizer::new(&cfg, vb64(&vm, 23))?;
        let emb = crate::testutil::vars_of(&vm).remove(0).1;
        let z = var(&[2, 4, 2, 3], 1.0, 24)?;
        // Codebook and commitment terms: ordinary derivatives while the codes stay fixed.
        check_grads("codebook loss", &[&emb], &|| Ok(q.forward(&z)?.codebook_loss), 20)?;
        check_grads("commit loss", &[&z], &|| Ok(q.forward(&z)?.commit_loss), 20)?;
        // Straight-through: d/dz of f(z_q) is d/dz of f(normalize(z)) evaluated at z_q.
        // With a linear f the two coincide, so finite differences of the surrogate check it.
        let st = || project(&q.forward(&z)?.z_q, 25);
        let surrogate = || {
            let zn = z.broadcast_div(&(z.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?)?;
            project(&zn, 25)
        };
        check_grads_against("straight-through", &[&z], &st, &surrogate, 20)?;
        // The quantizer never passes gradient from the reconstruction into the codebook.
        let g = st()?.backward()?;
        assert!(g.get(&emb).is_none(), "straight-through output must not depend on the codebook");
        Ok(())
    }

    #[test]
    fn full_model_gradients_reach_every_variable() -> Result<()> {
        // A fused candle op without backward drops gradients silently (candle-notes):
        // every variable must receive a non-zero gradient from the training loss.
        let (vm, m) = random_tiny(true, 39)?;
        let x = frames(3, 40)?;
        let loss_cfg = crate::loss::LossConfig { ssim_window: 7, ..Default::default() };
        let loss = || Ok(crate::loss::TokenizerLoss::compute(&m.forward_train(&x)?, &x, &loss_cfg)?.total);
        let grads = loss()?.backward()?;
        let vars = crate::testutil::vars_of(&vm);
        for (name, v) in &vars {
            let g = grads.get(v.as_tensor()).map(|g| g.abs()?.sum_all()?.to_scalar::<f64>()).transpose()?;
            assert!(g.unwrap_or(0.0) > 0.0, "{name} gets no gradient");
        }
        // Past the quantizer the loss is an ordinary function of the weights (the codes do
        // not move), so the decoder side checks against finite differences end to end.
        let picked: Vec<&Var> = vars
            .iter()
            .filter(|(n, _)| n.starts_with("post_temporal.qkv") || n.starts_with("decoder.conv_out") || n == "post_quant_conv.weight")
            .map(|(_, v)| v)
            .collect();
        assert_eq!(picked.len(), 5);
        check_grads("tokenizer loss, decoder side", &picked, &loss, 6)
    }

    #[test]
    fn each_code_finds_its_most_similar_among_the_first() -> Result<()> {
        let cfg = TokenizerConfig { codebook_size: 8, code_dim: 4, ..TokenizerConfig::tiny() };
        let vm = VarMap::new();
        let q = Quantizer::new(&cfg, vb64(&vm, 28))?;
        let nearest = q.nearest_among(3)?;
        assert_eq!(&nearest[..3], &[0, 1, 2]);
        let e = l2_normalize(&q.embedding)?;
        let sims = e.narrow(0, 3, 5)?.matmul(&e.narrow(0, 0, 3)?.t()?)?.to_vec2::<f64>()?;
        for (row, &code) in sims.iter().zip(&nearest[3..]) {
            assert_eq!(row[code], row.iter().cloned().fold(f64::MIN, f64::max));
        }
        assert_eq!(q.nearest_among(8)?, (0..8).collect::<Vec<_>>());
        assert!(q.nearest_among(0).is_err() && q.nearest_among(9).is_err());
        Ok(())
    }

    #[test]
    fn quantizer_picks_the_most_similar_code() -> Result<()> {
        let cfg = TokenizerConfig { codebook_size: 8, code_dim: 4, ..TokenizerConfig::tiny() };
        let vm = VarMap::new();
        let q = Quantizer::new(&cfg, vb64(&vm, 26))?;
        let z = randn(&[3, 4, 2, 2], 27)?;
        let out = q.forward(&z)?;
        let zf = l2_normalize(&z.permute((0, 2, 3, 1))?.reshape((12, 4))?)?;
        let sims = zf.matmul(&l2_normalize(&q.embedding)?.t()?)?.to_vec2::<f64>()?;
        for (row, code) in sims.iter().zip(out.codes.flatten_all()?.to_vec1::<u32>()?) {
            let best = row.iter().cloned().fold(f64::MIN, f64::max);
            assert_eq!(row[code as usize], best);
        }
        // z_q holds unit-norm codebook vectors.
        let norms = out.z_q.sqr()?.sum(1)?.flatten_all()?.to_vec1::<f64>()?;
        assert!(norms.iter().all(|n| (n - 1.0).abs() < 1e-9));
        Ok(())
    }

    #[test]
    fn encoding_is_causal_in_time() -> Result<()> {
        let (_vm, m) = random_tiny(true, 30)?;
        let x = frames(6, 31)?;
        let mut changed = x.i((.., 3..4))?;
        changed = (changed + 0.5)?.tanh()?;
        let y = Tensor::cat(&[&x.i((.., ..3))?, &changed, &x.i((.., 4..))?], 1)?;
        let (a, b) = (m.encode(&x)?, m.encode(&y)?);
        assert_eq!(max_diff(&a.latents.i((.., ..3))?, &b.latents.i((.., ..3))?)?, 0.0, "frames < 3 saw frame 3");
        let same_codes = a.codes.i((.., ..3))?.eq(&b.codes.i((.., ..3))?)?.to_dtype(DType::F64)?.mean_all()?;
        assert_eq!(same_codes.to_scalar::<f64>()?, 1.0);
        // ...while the temporal layer does carry frame 3 into frame 4.
        assert!(max_diff(&a.latents.i((.., 4))?, &b.latents.i((.., 4))?)? > 1e-6);
        // Window 3: frame 5 attends to frames 3..=5 only, so frame 2 cannot reach it.
        let z = Tensor::cat(&[&x.i((.., ..2))?, &changed, &x.i((.., 3..))?], 1)?;
        let c = m.encode(&z)?;
        assert!(max_diff(&a.latents.i((.., 4))?, &c.latents.i((.., 4))?)? > 1e-6);
        assert_eq!(max_diff(&a.latents.i((.., 5))?, &c.latents.i((.., 5))?)?, 0.0, "window leak");
        Ok(())
    }

    #[test]
    fn decoding_is_causal_and_slides_exactly() -> Result<()> {
        let (_vm, m) = random_tiny(true, 32)?;
        let codes = m.encode(&frames(7, 33)?)?.codes;
        let full = m.decode_codes(&codes)?;
        let other = Tensor::full(5u32, (1, 1, 8, 16), &candle_core::Device::Cpu)?;
        let edited = Tensor::cat(&[&codes.i((.., ..4))?, &other, &codes.i((.., 5..))?], 1)?;
        let dec = m.decode_codes(&edited)?;
        assert_eq!(max_diff(&full.i((.., ..4))?, &dec.i((.., ..4))?)?, 0.0);
        assert!(max_diff(&full.i((.., 5))?, &dec.i((.., 5))?)? > 1e-6);
        // Streaming: the last frame of each 3-frame window equals the full-clip decode.
        for t in 2..7 {
            let last = m.decode_last(&codes.i((.., t - 2..=t))?)?;
            assert!(max_diff(&last, &full.i((.., t))?)? < 1e-10, "window ending at {t}");
        }
        // decode_streaming is that sliding decode over a clip, from any frame on.
        for from in [0, 2] {
            let streamed = m.decode_streaming(&codes, from)?;
            assert_eq!(streamed.dims(), &[1, 7 - from, 3, 16, 32]);
            assert!(max_diff(&streamed, &full.i((.., from..))?)? < 1e-10, "from {from}");
        }
        assert!(m.decode_streaming(&codes, 7).is_err());
        Ok(())
    }

    /// The real-time decoder's streaming decode (what a rollout shows) is its training-time
    /// forward: the frame-by-frame sliding decode equals the reconstruction `forward_train`
    /// makes of the same clip, and the full-clip decode of the codes.
    #[test]
    fn a_laid_out_decoder_streams_what_it_trained_on() -> Result<()> {
        use crate::config::DecoderLayout;
        let layout = DecoderLayout { widths: vec![8, 16], blocks: vec![1, 2], shuffle_into: vec![0] };
        let cfg = TokenizerConfig { temporal_window: 3, decoder: Some(layout), ..TokenizerConfig::tiny() };
        let vm = VarMap::new();
        let m = VideoTokenizer::new(&cfg, vb64(&vm, 34))?;
        let x = frames(6, 35)?;
        let trained = m.forward_train(&x)?;
        let full = m.decode_codes(&trained.codes)?;
        assert!(max_diff(&full, &trained.recon)? < 1e-10);
        let streamed = m.decode_streaming(&trained.codes, 0)?;
        assert!(max_diff(&streamed, &trained.recon)? < 1e-10);
        Ok(())
    }

    #[test]
    fn per_frame_switch_makes_frames_independent() -> Result<()> {
        for temporal in [false, true] {
            let (_vm, m) = random_tiny(temporal, 34)?;
            let x = frames(3, 35)?;
            let y = Tensor::cat(&[&(x.i((.., ..1))? * -1.0)?, &x.i((.., 1..))?], 1)?;
            let (a, b) = (m.encode(&x)?, m.encode(&y)?);
            let d_latent = max_diff(&a.latents.i((.., 1..))?, &b.latents.i((.., 1..))?)?;
            let d_recon =
                max_diff(&m.decode_codes(&a.codes)?.i((.., 2))?, &m.decode_codes(&a.codes.i((.., 1..))?)?.i((.., 1))?)?;
            if temporal {
                assert!(d_latent > 1e-6 && d_recon > 1e-6, "temporal layers must mix frames");
            } else {
                assert_eq!((d_latent, d_recon), (0.0, 0.0), "per-frame model mixed frames");
            }
        }
        Ok(())
    }

    #[test]
    fn forward_train_shapes_and_bad_inputs() -> Result<()> {
        let (_vm, m) = random_tiny(true, 36)?;
        let out = m.forward_train(&frames(2, 37)?)?;
        assert_eq!(out.recon.dims(), &[1, 2, 3, 16, 32]);
        assert_eq!(out.codes.dims(), &[1, 2, 8, 16]);
        assert_eq!(out.latents.dims(), &[2 * 128, 8]);
        let err = m.encode(&randn(&[1, 2, 3, 16, 30], 1)?).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(err.contains("expected frames (B, T, 3, 16, 32)") && err.contains("[1, 2, 3, 16, 30]"), "{err}");
        let err = m.encode(&randn(&[2, 3, 16, 32], 1)?).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(err.contains("[2, 3, 16, 32]"), "{err}");
        let err = m.encode(&frames(1, 1)?.to_dtype(DType::F32)?).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(err.contains("F32") && err.contains("F64"), "{err}");
        let bad = Tensor::full(64u32, (1, 1, 8, 16), &candle_core::Device::Cpu)?;
        let err = m.decode_codes(&bad).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(err.contains("code 64 is out of range for a codebook of 64"), "{err}");
        let err = m.decode_codes(&bad.reshape((1, 8, 16))?).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(err.contains("expected codes (B, T, 8, 16)"), "{err}");
        // Decoding the codebook vectors themselves is exactly decode_codes.
        let enc = m.encode(&frames(2, 41)?)?;
        assert_eq!(max_diff(&m.decode_vectors(&enc.quantized)?, &m.decode_codes(&enc.codes)?)?, 0.0);
        assert_eq!(m.decode_vectors(&enc.latents)?.dims(), &[1, 2, 3, 16, 32]);
        let err = m.decode_vectors(&enc.codes).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(err.contains("expected code vectors (B, T, 8, 8, 16)"), "{err}");
        Ok(())
    }

    #[test]
    fn zero_initialised_temporal_layers_start_as_identity() -> Result<()> {
        let cfg = TokenizerConfig::tiny();
        let vm = VarMap::new();
        let block = TemporalBlock::new(&cfg, crate::params::seeded_var_builder(&vm, 0, DType::F64, &candle_core::Device::Cpu))?;
        let x = randn(&[1, 3, cfg.z_channels, 2, 2], 38)?;
        assert_eq!(max_diff(&block.forward(&x)?, &x)?, 0.0);
        Ok(())
    }
}
