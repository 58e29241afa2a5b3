//! The internal-frame token loop on flat f32 buffers: what [`DrivingWorld::decode_frame`]
//! computes, without candle's per-op dispatch and allocation.
//!
//! Sampling a frame runs its S tokens one at a time through the internal-frame blocks and a
//! vocabulary-sized head. Through candle each step is ~50 small ops, each allocating its
//! output; at one to a few rows per step that overhead, not the arithmetic, set the speed.
//! Here every row of a step (branches and guidance's reference rows) goes through each
//! weight matrix in one gemm call (gemm's GEMV kernel for a single row), and the norms,
//! attention over the in-frame KV cache, GELU and residual adds run in place on buffers
//! allocated once per rollout. The weights are f32 copies taken when the rollout starts,
//! so training that moves the model afterwards does not reach a running rollout.
//!
//! Used on CPU f32 models when no attention weights are captured; tests check its logits
//! against the candle path.

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};

use crate::config::WorldModelConfig;
use crate::model::{DecodedFrame, DrivingWorld};
use crate::ops;
use crate::tokens::{check_poses, FrameTokens, PoseTokens};

fn values(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
}

/// A row-major (in, out) f32 weight matrix. (f16 weights widened per row, at half the
/// bytes, measured 1.6x slower on a Zen 5 than gemm's f32 GEMV: the loop is not bound by
/// memory bandwidth at this size.)
struct Matrix {
    data: Vec<f32>,
    rows: usize,
    cols: usize,
}

impl Matrix {
    fn of(t: &Tensor) -> Result<Self> {
        let (rows, cols) = t.dims2()?;
        Ok(Self { data: values(t)?, rows, cols })
    }

    /// `y (m, cols) = x (m, rows) W`, or `y += x W` with `accumulate`: one gemm call.
    fn apply(&self, x: &[f32], m: usize, y: &mut [f32], accumulate: bool) {
        self.check(x, m, y);
        // SAFETY: the three row-major matrices are in bounds (asserted above) and y aliases
        // neither x nor the weights (distinct Vecs, borrowed shared vs mutable).
        unsafe { self.columns(x, m, y.as_mut_ptr(), accumulate, 0, self.cols) }
    }

    /// x holds m rows of the input and y m rows of the output.
    fn check(&self, x: &[f32], m: usize, y: &[f32]) {
        let (k, n) = (self.rows, self.cols);
        assert!(x.len() >= m * k && y.len() >= m * n, "matrix ({k}, {n}) applied to {m} rows of buffers {} / {}", x.len(), y.len());
    }

    /// [`apply`](Self::apply) for a wide matrix (the vocabulary head), its columns in two
    /// halves under `rayon::join`: a rollout samples beside the frame being decoded, and
    /// when the decode finishes first its thread takes the second half; otherwise both
    /// halves run here, one after the other, at the cost of one join. Outside a rayon
    /// worker a join would hand work to the pool and wait on it at every token (measured:
    /// the token loop 17 -> 31 ms a frame), so there it is one call.
    fn apply_split(&self, x: &[f32], m: usize, y: &mut [f32], accumulate: bool) {
        if rayon::current_thread_index().is_none() {
            return self.apply(x, m, y, accumulate);
        }
        self.check(x, m, y);
        let (n, half) = (self.cols, self.cols / 2);
        let dst = SendPtr(y.as_mut_ptr());
        // SAFETY: as in `apply`; the halves write disjoint columns of y.
        rayon::join(
            || unsafe { self.columns(x, m, dst.get(), accumulate, 0, half) },
            || unsafe { self.columns(x, m, dst.get(), accumulate, half, n - half) },
        );
    }

    /// y[:, from..from + cols] (+)= x W[:, from..from + cols], y (m, self.cols) row-major.
    ///
    /// # Safety
    /// `y` must point to m * self.cols writable floats that nothing else reads or writes in
    /// these columns meanwhile, and x must hold m * self.rows floats.
    unsafe fn columns(&self, x: &[f32], m: usize, y: *mut f32, accumulate: bool, from: usize, cols: usize) {
        let (k, n) = (self.rows, self.cols);
        gemm::gemm(
            m,
            cols,
            k,
            y.add(from),
            1,
            n as isize,
            accumulate,
            x.as_ptr(),
            1,
            k as isize,
            self.data.as_ptr().add(from),
            1,
            n as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// A raw output pointer shared by the two halves of [`Matrix::apply_split`], which write
/// disjoint columns.
#[derive(Clone, Copy)]
struct SendPtr(*mut f32);

// SAFETY: only used for disjoint writes inside one `rayon::join`.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    fn get(self) -> *mut f32 {
        self.0
    }
}

struct Norm {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

/// One internal-frame block's weights.
struct Block {
    ln_attn: Norm,
    qkv: Matrix,
    q_norm: Vec<f32>,
    k_norm: Vec<f32>,
    proj: Matrix,
    ln_mlp: Norm,
    fc: Matrix,
    fc_proj: Matrix,
}

/// Buffers of one step over up to `rows * chunk` positions, allocated once.
struct Scratch {
    x: Vec<f32>,
    h: Vec<f32>,
    qkv: Vec<f32>,
    att: Vec<f32>,
    hidden: Vec<f32>,
    scores: Vec<f32>,
    logits: Vec<f32>,
}

/// The internal-frame module, ln_f and the heads of a [`DrivingWorld`], ready to sample
/// frames for `rows` rows.
pub(crate) struct FastInternal {
    cfg: WorldModelConfig,
    rows: usize,
    blocks: Vec<Block>,
    ln_f: Norm,
    /// Heads of slot 0 (phi), 1 (v) and the image slots, with their biases.
    heads: [(Matrix, Vec<f32>); 3],
    /// Embedding tables of the same three kinds of slot, (vocab, C).
    tables: [Vec<f32>; 3],
    sos: Vec<f32>,
    /// (S, S) causal + balanced logit bias of the internal-frame attention.
    bias: Vec<f32>,
    /// Per block: keys and values of the frame so far, (rows, H, S, D) each.
    keys: Vec<Vec<f32>>,
    vals: Vec<Vec<f32>>,
    scratch: Scratch,
    device: Device,
}

/// Positions a step may carry per row: [sos, phi, v] opens a frame that follows a path.
const MAX_CHUNK: usize = 3;

impl FastInternal {
    /// Copies the weights of `model` for rollouts of `rows` rows. None where the fast path
    /// does not apply (weights off the CPU or not in f32).
    pub(crate) fn new(model: &DrivingWorld, rows: usize) -> Result<Option<Self>> {
        if !model.device().is_cpu() || model.dtype() != DType::F32 {
            return Ok(None);
        }
        let cfg = model.config().clone();
        let w = model.weights_for_fast_path()?;
        let norm = |(weight, bias): (&Tensor, &Tensor)| -> Result<Norm> { Ok(Norm { weight: values(weight)?, bias: values(bias)? }) };
        let blocks = w
            .blocks
            .iter()
            .map(|b| {
                Ok(Block {
                    ln_attn: norm(b.ln_attn)?,
                    qkv: Matrix::of(b.qkv)?,
                    q_norm: values(b.q_norm)?,
                    k_norm: values(b.k_norm)?,
                    proj: Matrix::of(b.proj)?,
                    ln_mlp: norm(b.ln_mlp)?,
                    fc: Matrix::of(b.fc)?,
                    fc_proj: Matrix::of(b.fc_proj)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let head = |(wt, b): (&Tensor, &Tensor)| -> Result<(Matrix, Vec<f32>)> { Ok((Matrix::of(wt)?, values(b)?)) };
        let (s, c) = (cfg.frame_tokens(), cfg.n_embd);
        let per_block = rows * cfg.n_head * s * cfg.head_dim();
        let m = rows * MAX_CHUNK;
        let vocab = cfg.phi_vocab.max(cfg.v_vocab).max(cfg.codebook_size);
        let scratch = Scratch {
            x: vec![0.0; m * c],
            h: vec![0.0; m * c],
            qkv: vec![0.0; m * 3 * c],
            att: vec![0.0; m * c],
            hidden: vec![0.0; m * cfg.mlp_ratio * c],
            scores: vec![0.0; s],
            logits: vec![0.0; rows * vocab],
        };
        Ok(Some(Self {
            rows,
            blocks,
            ln_f: norm(w.ln_f)?,
            heads: [head(w.heads[0])?, head(w.heads[1])?, head(w.heads[2])?],
            tables: [values(w.tables[0])?, values(w.tables[1])?, values(w.tables[2])?],
            sos: values(w.sos)?,
            bias: values(w.internal_bias)?,
            keys: (0..cfg.n_internal_layers).map(|_| vec![0.0; per_block]).collect(),
            vals: (0..cfg.n_internal_layers).map(|_| vec![0.0; per_block]).collect(),
            scratch,
            device: model.device().clone(),
            cfg,
        }))
    }

    /// [`DrivingWorld::decode_frame`] without attention capture: frame t+1 of every row from
    /// f_t (rows, S, C), token by token.
    pub(crate) fn decode_frame(
        &mut self,
        f: &Tensor,
        poses: Option<&[PoseTokens]>,
        choose: &mut dyn FnMut(usize, &Tensor) -> Result<Vec<u32>>,
    ) -> Result<DecodedFrame> {
        let (b, s, c) = f.dims3()?;
        if b != self.rows || s != self.cfg.frame_tokens() || c != self.cfg.n_embd {
            bail!("fast internal-frame path built for ({}, {}, {}) features, got {:?}", self.rows, self.cfg.frame_tokens(), self.cfg.n_embd, f.dims());
        }
        if let Some(p) = poses {
            check_poses(&self.cfg, p, b)?;
        }
        let f = values(f)?; // (B, S, C)
        let feature = |row: usize, pos: usize| &f[(row * s + pos) * c..(row * s + pos + 1) * c];
        let mut rows: Vec<Vec<u32>> = vec![Vec::with_capacity(s); b];

        // First chunk: [sos] alone, or [sos, phi, v] when the pose is given.
        let l = if poses.is_some() { 3 } else { 1 };
        for row in 0..b {
            for j in 0..l {
                let x = &mut self.scratch.x[(row * l + j) * c..(row * l + j + 1) * c];
                let token = match (j, poses) {
                    (0, _) => &self.sos[..],
                    (_, Some(p)) => {
                        let id = if j == 1 { p[row].phi } else { p[row].v } as usize;
                        &self.tables[j - 1][id * c..(id + 1) * c]
                    }
                    (_, None) => unreachable!("a chunk of one position"),
                };
                for ((v, &e), &g) in x.iter_mut().zip(token).zip(feature(row, j)) {
                    *v = e + g;
                }
            }
            if let Some(p) = poses {
                rows[row].extend([p[row].phi, p[row].v]);
            }
        }
        let (mut pos, mut l) = (0, l);
        loop {
            self.step(pos, l);
            let slot = pos + l - 1; // the chunk's last position predicts this slot
            let logits = self.logits(l, slot)?;
            let ids = choose(slot, &logits)?;
            if ids.len() != b {
                bail!("the sampler chose {} ids for {b} rows", ids.len());
            }
            pos += l;
            l = 1;
            for (row, &id) in ids.iter().enumerate() {
                rows[row].push(id);
            }
            if pos == s {
                break;
            }
            let kind = slot.min(2);
            let vocab = self.tables[kind].len() / c;
            for (row, &id) in ids.iter().enumerate() {
                let id = id as usize;
                if id >= vocab {
                    bail!("slot {slot}: id {id} out of range ({vocab} ids)");
                }
                let x = &mut self.scratch.x[row * c..(row + 1) * c];
                let e = &self.tables[kind][id * c..(id + 1) * c];
                for ((v, &e), &g) in x.iter_mut().zip(e).zip(feature(row, pos)) {
                    *v = e + g;
                }
            }
        }
        let frames = rows.iter().map(|r| FrameTokens::from_row(r)).collect::<Result<Vec<_>>>()?;
        Ok(DecodedFrame { frames, internal: None })
    }

    /// Runs positions `pos..pos + l` of every row (inputs in `scratch.x`, (rows, l, C))
    /// through the blocks, appending their keys and values to the cache.
    fn step(&mut self, pos: usize, l: usize) {
        let cfg = &self.cfg;
        let (c, nh, d, s) = (cfg.n_embd, cfg.n_head, cfg.head_dim(), cfg.frame_tokens());
        let (eps, m) = (cfg.norm_eps, self.rows * l);
        let q_scale = 1.0 / (d as f32).sqrt();
        let sc = &mut self.scratch;
        for (i, block) in self.blocks.iter().enumerate() {
            // x + attn(ln(x))
            ops::layer_norm_rows(&sc.x[..m * c], &block.ln_attn.weight, &block.ln_attn.bias, eps, &mut sc.h[..m * c]);
            block.qkv.apply(&sc.h, m, &mut sc.qkv, false);
            let (keys, vals) = (&mut self.keys[i], &mut self.vals[i]);
            for r in 0..m {
                let (row, j) = (r / l, r % l);
                let qkv = &mut sc.qkv[r * 3 * c..(r + 1) * 3 * c];
                ops::rms_norm_rows(&mut qkv[..c], &block.q_norm, eps, q_scale);
                ops::rms_norm_rows(&mut qkv[c..2 * c], &block.k_norm, eps, 1.0);
                for hd in 0..nh {
                    let at = ((row * nh + hd) * s + pos + j) * d;
                    keys[at..at + d].copy_from_slice(&qkv[c + hd * d..c + (hd + 1) * d]);
                    vals[at..at + d].copy_from_slice(&qkv[2 * c + hd * d..2 * c + (hd + 1) * d]);
                }
            }
            for r in 0..m {
                let (row, j) = (r / l, r % l);
                let len = pos + l; // keys past this query are blocked by the bias
                let bias = &self.bias[(pos + j) * s..(pos + j) * s + len];
                for hd in 0..nh {
                    let base = (row * nh + hd) * s * d;
                    ops::attend_cached(
                        &sc.qkv[r * 3 * c + hd * d..r * 3 * c + (hd + 1) * d],
                        &keys[base..base + len * d],
                        &vals[base..base + len * d],
                        bias,
                        &mut sc.scores[..len],
                        &mut sc.att[r * c + hd * d..r * c + (hd + 1) * d],
                    );
                }
            }
            block.proj.apply(&sc.att, m, &mut sc.x, true);
            // x + mlp(ln(x))
            ops::layer_norm_rows(&sc.x[..m * c], &block.ln_mlp.weight, &block.ln_mlp.bias, eps, &mut sc.h[..m * c]);
            block.fc.apply(&sc.h, m, &mut sc.hidden, false);
            ops::gelu_in_place(&mut sc.hidden[..m * block.fc.cols]);
            block.fc_proj.apply(&sc.hidden, m, &mut sc.x, true);
        }
    }

    /// (rows, V) logits of `slot` from the last of the `l` positions just run.
    fn logits(&mut self, l: usize, slot: usize) -> Result<Tensor> {
        let (c, b) = (self.cfg.n_embd, self.rows);
        let sc = &mut self.scratch;
        for row in 0..b {
            let last = (row * l + l - 1) * c;
            ops::layer_norm_rows(&sc.x[last..last + c], &self.ln_f.weight, &self.ln_f.bias, self.cfg.norm_eps, &mut sc.h[row * c..(row + 1) * c]);
        }
        let (head, bias) = &self.heads[slot.min(2)];
        let v = head.cols;
        for row in 0..b {
            sc.logits[row * v..(row + 1) * v].copy_from_slice(bias);
        }
        head.apply_split(&sc.h, b, &mut sc.logits, true);
        Ok(Tensor::from_slice(&sc.logits[..b * v], (b, v), &self.device)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cache::{FrameCache, TemporalCache};
    use crate::init::seeded_var_builder;
    use crate::rollout::{Rollout, RolloutConfig};
    use crate::sampler::SamplerConfig;

    /// A random model whose logits are far from uniform, so agreement means something.
    fn model(cfg: &WorldModelConfig) -> Result<DrivingWorld> {
        let varmap = candle_nn::VarMap::new();
        DrivingWorld::new(cfg, seeded_var_builder(&varmap, 3, DType::F32, &Device::Cpu))
    }

    fn config() -> WorldModelConfig {
        WorldModelConfig { n_internal_layers: 2, init_std: 0.3, ..WorldModelConfig::tiny() }
    }

    /// The same model with every weight rounded to f16 (as loaded from a shipped file).
    fn rounded(cfg: &WorldModelConfig) -> Result<DrivingWorld> {
        let varmap = candle_nn::VarMap::new();
        let model = DrivingWorld::new(cfg, seeded_var_builder(&varmap, 3, DType::F32, &Device::Cpu))?;
        for var in varmap.all_vars() {
            var.set(&var.as_tensor().to_dtype(DType::F16)?.to_dtype(DType::F32)?)?;
        }
        Ok(model)
    }

    #[test]
    fn fast_path_gives_the_candle_paths_logits() -> Result<()> {
        let cfg = config();
        logits_agree(&model(&cfg)?)?;
        logits_agree(&rounded(&cfg)?)
    }

    fn logits_agree(model: &DrivingWorld) -> Result<()> {
        let cfg = config();
        let rows = 3;
        let context = crate::bench::random_tokens(&cfg, rows, 3, 1, &Device::Cpu)?;
        let mut temporal = TemporalCache::new(&cfg, rows, cfg.context_frames, DType::F32, &Device::Cpu)?;
        let f = model.prefill(&context, &mut temporal, None)?.f;
        let poses = vec![PoseTokens { phi: 3, v: 4 }, PoseTokens { phi: 7, v: 1 }, PoseTokens { phi: 0, v: 12 }];
        for poses in [Some(poses), None] {
            // Teacher forcing with fixed ids, so both paths see the same prefix.
            let mut seen: [Vec<Vec<f32>>; 2] = [Vec::new(), Vec::new()];
            let mut frames = Vec::new();
            for (path, seen) in seen.iter_mut().enumerate() {
                let mut teacher = |slot: usize, logits: &Tensor| -> Result<Vec<u32>> {
                    seen.push(logits.flatten_all()?.to_vec1::<f32>()?);
                    Ok((0..rows).map(|r| ((slot * 7 + r * 3) % cfg.slot_vocab(slot)) as u32).collect())
                };
                let decoded = match path {
                    0 => model.decode_frame(&f, poses.as_deref(), &mut teacher, &mut FrameCache::new(&cfg, rows, DType::F32, &Device::Cpu)?, None)?,
                    _ => FastInternal::new(model, rows)?.expect("a CPU f32 model").decode_frame(&f, poses.as_deref(), &mut teacher)?,
                };
                frames.push(decoded.frames);
            }
            assert_eq!(frames[0], frames[1]);
            assert_eq!(seen[0].len(), seen[1].len());
            let spread = seen[0].iter().flatten().fold(0f32, |m, v| m.max(v.abs()));
            assert!(spread > 0.5, "logits of a random model should not be near zero (max |l| {spread})");
            for (slot, (a, b)) in seen[0].iter().zip(&seen[1]).enumerate() {
                let d = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
                assert!(d < 1e-4, "slot {slot}: logits differ by {d}");
            }
        }
        Ok(())
    }

    #[test]
    fn guided_rollouts_sample_the_same_frames_on_both_paths() -> Result<()> {
        let cfg = config();
        let model = rounded(&cfg)?;
        let context = crate::bench::random_tokens(&cfg, 1, 4, 2, &Device::Cpu)?;
        let rc = RolloutConfig { sampler: SamplerConfig { top_k: Some(5), seed: 9, ..SamplerConfig::default() }, guidance: 2.0, ..RolloutConfig::default() };
        let path = [PoseTokens { phi: 5, v: 6 }, PoseTokens { phi: 2, v: 3 }];
        let reference = [PoseTokens { phi: 4, v: 6 }, PoseTokens { phi: 4, v: 3 }];
        let mut out = Vec::new();
        for fast in [false, true] {
            let mut r = Rollout::branches(&model, &context, 2, rc)?;
            r.set_fast_path(fast)?;
            let frames = (0..6).map(|_| Ok(r.next_frame_guided(&path, &reference)?.frames)).collect::<Result<Vec<_>>>()?;
            out.push(frames);
        }
        // Same logits to ~1e-6 and the same seeded draws: the same tokens, frame after frame.
        assert_eq!(out[0], out[1]);
        Ok(())
    }

    #[test]
    fn refuses_features_of_another_shape() -> Result<()> {
        let cfg = config();
        let model = model(&cfg)?;
        let mut fast = FastInternal::new(&model, 2)?.expect("a CPU f32 model");
        let f = Tensor::zeros((3, cfg.frame_tokens(), cfg.n_embd), DType::F32, &Device::Cpu)?;
        let mut choose = |_: usize, l: &Tensor| -> Result<Vec<u32>> { Ok(vec![0; l.dim(0)?]) };
        assert!(fast.decode_frame(&f, None, &mut choose).is_err());
        let f = f.narrow(0, 0, 2)?;
        let bad = [PoseTokens { phi: 99, v: 0 }, PoseTokens { phi: 0, v: 0 }];
        assert!(fast.decode_frame(&f, Some(&bad), &mut choose).is_err(), "a pose out of range");
        Ok(())
    }
}
