//! Streaming rollouts (paper sec. 3.3 and 4.3): a context of past frames, then one frame
//! per call, following a given path or driving itself, over any number of branches, with a
//! sliding window of the last `window` frames and memory that does not grow.
//!
//! `Rollout::new` prefills the temporal cache with the context; each `next_frame` first
//! feeds the previous output frame through the next-frame module (one cached step), then
//! decodes the new frame with the internal-frame module. A server can send each `FrameOut`
//! as it comes and stop between calls.

use std::collections::VecDeque;

use anyhow::{bail, Result};
use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::attention::{AttentionKind, AttentionRequest};
use crate::cache::{repeat_rows, FrameCache, TemporalCache};
use crate::fast_internal::FastInternal;
use crate::model::{DrivingWorld, StepOut};
use crate::sampler::{Sampler, SamplerConfig};
use crate::tokens::{check_tokens, FrameTokens, PoseTokens};

/// What happens to the temporal cache once the window is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WindowMode {
    /// The new frame overwrites the oldest cached frame: one next-frame step per frame.
    /// Equal to an uncached forward over the whole history with the temporal attention
    /// banded to `window` frames ([`DrivingWorld::logits_windowed`]); deeper layers thus
    /// see (indirectly) frames older than the window, as in sliding-window LLMs.
    Rolling,
    /// Re-encode the last `window` frames from their tokens for every new frame: exactly what
    /// the model saw in training (no information from older frames), about `window` times
    /// the next-frame cost.
    Reencode,
}

/// Settings of a rollout.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RolloutConfig {
    /// Token sampling.
    pub sampler: SamplerConfig,
    /// Frames in the sliding window (None: the model's context_frames).
    pub window: Option<usize>,
    /// Cache policy once the window is full.
    pub window_mode: WindowMode,
    /// Attention weights to return with every frame (None: nothing is captured).
    pub capture: Option<AttentionRequest>,
    /// Pose guidance scale w (1: off). Not in the paper: every branch is run a second time
    /// on the same image tokens but with reference poses (the caller's choice, e.g. the same
    /// speed without the turn), and image tokens are sampled from
    /// `l_ref + w * (l_path - l_ref)`, which amplifies what the path changes. Costs a second
    /// row per branch; see [`Rollout::next_frame_guided`].
    pub guidance: f64,
}

impl Default for RolloutConfig {
    fn default() -> Self {
        Self { sampler: SamplerConfig::default(), window: None, window_mode: WindowMode::Rolling, capture: None, guidance: 1.0 }
    }
}

impl RolloutConfig {
    /// Whether the rollout runs reference rows for pose guidance.
    pub fn guided(&self) -> bool {
        self.guidance != 1.0
    }

    /// Rows a rollout of `branches` branches runs: guidance adds a reference row to each.
    fn rows(&self, branches: usize) -> usize {
        if self.guided() { 2 * branches } else { branches }
    }
}

/// Attention weights captured for one output frame (head `request.head`, layer `request.layer`).
#[derive(Debug, Clone)]
pub struct CapturedAttention {
    /// What was captured.
    pub request: AttentionRequest,
    /// Temporal: (B, S, L) weights of the last input frame's token positions over the L
    /// window frames, oldest first (the attention that produced this frame's features).
    /// Fusion: (B, S, S) of that last input frame. Internal: (B, S, S) causal weights inside
    /// the new frame (query position j predicts slot j).
    pub weights: Tensor,
}

/// One generated frame for every branch.
#[derive(Debug, Clone)]
pub struct FrameOut {
    /// 0 for the first frame after the context.
    pub index: usize,
    /// One frame per branch (pose tokens and image tokens).
    pub frames: Vec<FrameTokens>,
    /// The requested attention, if any.
    pub attention: Option<CapturedAttention>,
}

impl FrameOut {
    /// The pose tokens of every branch.
    pub fn poses(&self) -> Vec<PoseTokens> {
        self.frames.iter().map(|f| f.pose).collect()
    }
}

/// Where a rollout's time went, summed over the frames it produced (ms of wall time).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimes {
    /// Frames produced (per branch).
    pub frames: usize,
    /// Feeding each finished frame through the next-frame module (one cached step).
    pub next_frame_ms: f64,
    /// The internal-frame loop: every token through its blocks and head.
    pub tokens_ms: f64,
    /// Drawing the tokens from the logits (guidance's combination included).
    pub sampling_ms: f64,
}

impl StageTimes {
    /// The time since `earlier`, an earlier reading of the same rollout.
    pub fn since(&self, earlier: &StageTimes) -> StageTimes {
        StageTimes {
            frames: self.frames - earlier.frames,
            next_frame_ms: self.next_frame_ms - earlier.next_frame_ms,
            tokens_ms: self.tokens_ms - earlier.tokens_ms,
            sampling_ms: self.sampling_ms - earlier.sampling_ms,
        }
    }

    /// Per-frame means of the three stages, in that order.
    pub fn per_frame(&self) -> [f64; 3] {
        let n = self.frames.max(1) as f64;
        [self.next_frame_ms / n, self.tokens_ms / n, self.sampling_ms / n]
    }
}

/// One context's prefill (its temporal KV cache and features), for rollouts that start
/// from it again and again ([`Rollout::from_prefilled`]).
#[derive(Debug, Clone)]
pub struct Prefilled {
    /// (1, T, S) tokens of the context frames inside the window.
    context: Tensor,
    window: usize,
    temporal: TemporalCache,
    /// (1, S, C) features of the newest context frame.
    f: Tensor,
}

impl Prefilled {
    /// Whether this is the prefill of the (1, T, S) context `context` (its last frames
    /// inside the window are the ones prefilled).
    pub fn is_of(&self, context: &Tensor) -> Result<bool> {
        if context.rank() != 3 || context.dim(0)? != 1 {
            return Ok(false);
        }
        let (t, keep) = (context.dim(1)?, self.context.dim(1)?);
        if t.min(self.window) != keep {
            return Ok(false);
        }
        let tail = context.narrow(1, t - keep, keep)?.flatten_all()?.to_vec1::<u32>()?;
        Ok(tail == self.context.flatten_all()?.to_vec1::<u32>()?)
    }
}

/// A streaming rollout over B branches.
pub struct Rollout {
    model: DrivingWorld,
    cfg: RolloutConfig,
    window: usize,
    sampler: Sampler,
    temporal: TemporalCache,
    frame_cache: FrameCache,
    /// The internal-frame loop on flat buffers (CPU f32 models; `DW_NO_FAST_STEP=1` turns
    /// it off), used whenever no internal-frame attention is captured.
    fast: Option<FastInternal>,
    /// Tokens of the last `window` frames fed to the next-frame module, (B, 1, S) each.
    recent: VecDeque<Tensor>,
    /// The last output frame, not yet fed to the next-frame module, (B, 1, S).
    pending: Option<Tensor>,
    /// f of the newest fed frame, (B, S, C).
    f: Tensor,
    /// Weights captured while computing `f`.
    f_weights: Option<Tensor>,
    produced: usize,
    times: StageTimes,
    /// Branches B; a guided rollout runs 2B rows, the reference rows after the branches.
    branches: usize,
}

/// Whether rollouts sample through [`FastInternal`] (unless `DW_NO_FAST_STEP=1`, kept to
/// compare the two on one host).
fn fast_step_enabled() -> bool {
    std::env::var("DW_NO_FAST_STEP").map_or(true, |v| v != "1")
}

/// The largest pose-guidance scale the front ends (CLI, protocol, studies) accept: 3 and 5
/// already over-steer, so beyond 10 only the sampler's numerics would change.
pub const MAX_GUIDANCE: f64 = 10.0;

/// Why `scale` is not a pose-guidance scale a user may ask for (0..=[`MAX_GUIDANCE`], 1: off).
pub fn guidance_error(scale: f64) -> Option<String> {
    let ok = scale.is_finite() && (0.0..=MAX_GUIDANCE).contains(&scale);
    (!ok).then(|| format!("guidance must be in 0..={MAX_GUIDANCE} (1: off), got {scale}"))
}

impl Rollout {
    /// Starts a rollout from (B, T, S) u32 context tokens (B = branches, T >= 1). Only the
    /// last `window` context frames are used.
    pub fn new(model: &DrivingWorld, context: &Tensor, cfg: RolloutConfig) -> Result<Self> {
        let mcfg = model.config();
        let dims = check_tokens(mcfg, context, 1)?;
        let window = Self::check_config(model, &cfg)?;
        let sampler = Sampler::new(cfg.sampler, dims.b)?;
        let keep = dims.t.min(window);
        let mut context = context.narrow(1, dims.t - keep, keep)?.to_device(model.device())?;
        if cfg.guided() {
            context = Tensor::cat(&[&context, &context], 0)?; // the reference rows share the context
        }
        let (temporal, out) = Self::prefill(model, &context, window, cfg.capture)?;
        Self::assemble(model, cfg, window, sampler, &context, temporal, out)
    }

    /// Starts `branches` rollouts from a context prefilled once ([`Rollout::prefilled`]),
    /// exactly as [`Rollout::branches`] would from that context, without its prefill. A
    /// prefill keeps no attention weights, so capturing rollouts start from the context.
    pub fn from_prefilled(model: &DrivingWorld, prefilled: &Prefilled, branches: usize, cfg: RolloutConfig) -> Result<Self> {
        if branches == 0 {
            bail!("need at least one branch");
        }
        if cfg.capture.is_some() {
            bail!("a prefilled context holds no attention weights: start a capturing rollout from the context tokens");
        }
        let window = Self::check_config(model, &cfg)?;
        if window != prefilled.window {
            bail!("the context was prefilled for a window of {} frames, the rollout asks for {window}", prefilled.window);
        }
        let sampler = Sampler::new(cfg.sampler, branches)?;
        let rows = cfg.rows(branches);
        let (_, t, s) = prefilled.context.dims3()?;
        let context = prefilled.context.broadcast_as((rows, t, s))?.contiguous()?;
        let out = StepOut { f: repeat_rows(&prefilled.f, rows)?, weights: None };
        Self::assemble(model, cfg, window, sampler, &context, prefilled.temporal.repeat_rows(rows)?, out)
    }

    /// The prefill of one (1, T, S) or (T, S) context for rollouts of `window` frames (None:
    /// the model's context_frames), which [`Rollout::from_prefilled`] starts from: the
    /// explorer prefills a scene's context once, when the scene is opened.
    pub fn prefilled(model: &DrivingWorld, context: &Tensor, window: Option<usize>) -> Result<Prefilled> {
        let context = match context.rank() {
            2 => context.unsqueeze(0)?,
            _ => context.clone(),
        };
        let dims = check_tokens(model.config(), &context, 1)?;
        if dims.b != 1 {
            bail!("a prefill is of one context, got {} rows", dims.b);
        }
        let window = Self::check_config(model, &RolloutConfig { window, ..RolloutConfig::default() })?;
        let keep = dims.t.min(window);
        let context = context.narrow(1, dims.t - keep, keep)?.to_device(model.device())?;
        let (temporal, out) = Self::prefill(model, &context, window, None)?;
        Ok(Prefilled { context, window, temporal, f: out.f })
    }

    /// Checks the settings against the model; returns the window.
    fn check_config(model: &DrivingWorld, cfg: &RolloutConfig) -> Result<usize> {
        let mcfg = model.config();
        let window = cfg.window.unwrap_or(mcfg.context_frames);
        if window == 0 || window > mcfg.context_frames {
            bail!("rollout window {window} must be in 1..={} (context_frames)", mcfg.context_frames);
        }
        if let Some(r) = cfg.capture {
            let layers = match r.kind {
                AttentionKind::Temporal | AttentionKind::Fusion => mcfg.n_next_frame_layers,
                AttentionKind::Internal => mcfg.n_internal_layers,
                AttentionKind::Gpt2 => bail!("a DrivingWorld rollout cannot capture GPT-2 attention"),
            };
            r.check(mcfg, layers)?;
        }
        if !(cfg.guidance.is_finite() && cfg.guidance >= 0.0) {
            bail!("pose guidance scale {} must be finite and >= 0 (1: off)", cfg.guidance);
        }
        Ok(window)
    }

    /// A rollout over the (rows, T, S) context whose prefill is done; `sampler` draws for
    /// its branches (rows without guidance's reference rows).
    fn assemble(model: &DrivingWorld, cfg: RolloutConfig, window: usize, sampler: Sampler, context: &Tensor, temporal: TemporalCache, out: StepOut) -> Result<Self> {
        let mcfg = model.config();
        let rows = context.dim(0)?;
        let branches = if cfg.guided() { rows / 2 } else { rows };
        let recent = (0..context.dim(1)?).map(|i| context.narrow(1, i, 1)).collect::<candle_core::Result<VecDeque<_>>>()?;
        Ok(Self {
            model: model.clone(),
            cfg,
            window,
            sampler,
            temporal,
            frame_cache: FrameCache::new(mcfg, rows, model.dtype(), model.device())?,
            fast: match fast_step_enabled() {
                true => FastInternal::new(model, rows)?,
                false => None,
            },
            recent,
            pending: None,
            f: out.f,
            f_weights: out.weights,
            produced: 0,
            times: StageTimes::default(),
            branches,
        })
    }

    /// The temporal cache and f after the (rows, T, S) context. Rows that share one context
    /// (the branches of one scene, guidance's reference rows) share its prefill: it runs
    /// once, on one row, and every row starts from a copy, so a second branch or guidance
    /// costs no second prefill.
    fn prefill(model: &DrivingWorld, context: &Tensor, window: usize, capture: Option<AttentionRequest>) -> Result<(TemporalCache, StepOut)> {
        let (mcfg, rows) = (model.config(), context.dim(0)?);
        let ids = context.flatten_from(1)?.to_vec2::<u32>()?;
        if rows == 1 || ids.iter().any(|r| r != &ids[0]) {
            let mut temporal = TemporalCache::new(mcfg, rows, window, model.dtype(), model.device())?;
            let out = model.prefill(context, &mut temporal, capture)?;
            return Ok((temporal, out));
        }
        let mut one = TemporalCache::new(mcfg, 1, window, model.dtype(), model.device())?;
        let out = model.prefill(&context.narrow(0, 0, 1)?, &mut one, capture)?;
        let weights = out.weights.as_ref().map(|w| repeat_rows(w, rows)).transpose()?;
        Ok((one.repeat_rows(rows)?, StepOut { f: repeat_rows(&out.f, rows)?, weights }))
    }

    /// Starts `branches` rollouts from one (1, T, S) or (T, S) context.
    pub fn branches(model: &DrivingWorld, context: &Tensor, branches: usize, cfg: RolloutConfig) -> Result<Self> {
        let context = match context.rank() {
            2 => context.unsqueeze(0)?,
            3 if context.dim(0)? == 1 => context.clone(),
            _ => bail!("a shared context must be (T, S) or (1, T, S), got {:?}", context.shape()),
        };
        if branches == 0 {
            bail!("need at least one branch");
        }
        let (_, t, s) = context.dims3()?;
        let context = context.broadcast_as((branches, t, s))?.contiguous()?;
        Self::new(model, &context, cfg)
    }

    /// Generates the next frame of every branch. `poses`: one pose per branch to follow a
    /// given path (only image tokens are sampled), or None to let the model drive itself.
    pub fn next_frame(&mut self, poses: Option<&[PoseTokens]>) -> Result<FrameOut> {
        if self.cfg.guided() {
            bail!("a rollout with pose guidance {} needs reference poses: call next_frame_guided", self.cfg.guidance);
        }
        self.step(poses.map(<[PoseTokens]>::to_vec))
    }

    /// Generates the next frame of every branch following `poses`, guided against
    /// `reference` (one per branch; see [`RolloutConfig::guidance`]).
    pub fn next_frame_guided(&mut self, poses: &[PoseTokens], reference: &[PoseTokens]) -> Result<FrameOut> {
        if !self.cfg.guided() {
            bail!("next_frame_guided needs a rollout with a guidance scale other than 1");
        }
        if reference.len() != poses.len() {
            bail!("{} reference poses for {} branches", reference.len(), poses.len());
        }
        self.step(Some([poses, reference].concat()))
    }

    /// One frame over all rows; `poses` covers every row (branches, then references).
    fn step(&mut self, poses: Option<Vec<PoseTokens>>) -> Result<FrameOut> {
        let start = std::time::Instant::now();
        if let Some(frame) = self.pending.take() {
            self.feed(frame)?;
        }
        let fed = std::time::Instant::now();
        let mut sampling = std::time::Duration::ZERO;
        let capture = self.cfg.capture;
        let (b, w) = (self.branches, self.cfg.guidance);
        let sampler = &mut self.sampler;
        let mut choose = |_slot: usize, logits: &Tensor| -> Result<Vec<u32>> {
            let t = std::time::Instant::now();
            let ids = if logits.dim(0)? == b {
                sampler.sample(logits)?
            } else {
                // Guided: one draw per branch from the combined logits, fed to both its rows.
                let (path, reference) = (logits.narrow(0, 0, b)?, logits.narrow(0, b, b)?);
                let ids = sampler.sample(&(&reference + ((&path - &reference)? * w)?)?)?;
                [ids.as_slice(), ids.as_slice()].concat()
            };
            sampling += t.elapsed();
            Ok(ids)
        };
        let decoded = match &mut self.fast {
            Some(fast) if capture.is_none_or(|r| r.kind != AttentionKind::Internal) => fast.decode_frame(&self.f, poses.as_deref(), &mut choose)?,
            _ => self.model.decode_frame(&self.f, poses.as_deref(), &mut choose, &mut self.frame_cache, capture)?,
        };
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        self.times.frames += 1;
        self.times.next_frame_ms += ms(fed - start);
        self.times.tokens_ms += ms(fed.elapsed() - sampling);
        self.times.sampling_ms += ms(sampling);
        let rows: Vec<u32> = decoded.frames.iter().flat_map(|f| f.to_row()).collect();
        let (n, s) = (decoded.frames.len(), self.model.config().frame_tokens());
        self.pending = Some(Tensor::from_vec(rows, (n, 1, s), self.model.device())?);
        let attention = match capture {
            Some(r) if r.kind == AttentionKind::Internal => decoded.internal,
            Some(_) => self.f_weights.clone(),
            None => None,
        }
        .map(|weights| weights.narrow(0, 0, b))
        .transpose()?
        .zip(capture)
        .map(|(weights, request)| CapturedAttention { request, weights });
        let index = self.produced;
        self.produced += 1;
        let mut frames = decoded.frames;
        frames.truncate(b);
        Ok(FrameOut { index, frames, attention })
    }

    /// Feeds a finished frame (B, 1, S) to the next-frame module.
    fn feed(&mut self, frame: Tensor) -> Result<()> {
        if self.recent.len() == self.window {
            self.recent.pop_front();
        }
        self.recent.push_back(frame.clone());
        let full = self.temporal.len() == self.window;
        let out = if self.cfg.window_mode == WindowMode::Reencode && full {
            self.temporal.clear();
            let frames = Tensor::cat(&self.recent.iter().collect::<Vec<_>>(), 1)?; // (B, window, S)
            self.model.prefill(&frames, &mut self.temporal, self.cfg.capture)?
        } else {
            self.model.advance(&frame, &mut self.temporal, self.cfg.capture)?
        };
        self.f = out.f;
        self.f_weights = out.weights;
        Ok(())
    }

    /// Switches the flat-buffer internal-frame loop on or off (between frames; both give
    /// the same logits to f32 rounding). On is the default where it applies.
    pub fn set_fast_path(&mut self, on: bool) -> Result<()> {
        self.fast = match on {
            true => FastInternal::new(&self.model, self.cfg.rows(self.branches))?,
            false => None,
        };
        Ok(())
    }

    /// The rollout's settings.
    pub fn config(&self) -> &RolloutConfig {
        &self.cfg
    }

    /// Where the time of the frames so far went.
    pub fn stage_times(&self) -> StageTimes {
        self.times
    }

    /// Frames generated so far.
    pub fn frames_generated(&self) -> usize {
        self.produced
    }

    /// Frames currently in the temporal window.
    pub fn window_len(&self) -> usize {
        self.temporal.len()
    }

    /// The window size.
    pub fn window(&self) -> usize {
        self.window
    }

    /// Bytes held by the KV caches (constant over the rollout: both are preallocated).
    pub fn cache_bytes(&self) -> usize {
        self.temporal.bytes() + self.frame_cache.bytes()
    }

    /// Branches (without the reference rows of pose guidance).
    pub fn branches_len(&self) -> usize {
        self.branches
    }
}
