//! Streaming rollouts of the whole pipeline (paper sec. 4.3): from a tokenized context,
//! every call makes one frame for each branch: the world model's tokens, the frame decoded
//! from the last `temporal_window` frames of codes, the world pose (given, or predicted from
//! the sampled pose tokens) and the captured attention.
//!
//! Branches that follow a path are batched in one world-model rollout and branches that
//! drive themselves in another (the model's decoder takes the pose tokens of all rows or of
//! none); all branches are decoded by the tokenizer in one call. Memory does not grow with
//! the length: the world model's caches slide their window and each branch keeps only the
//! codes its next decode needs.

use std::collections::VecDeque;
use std::sync::OnceLock;

use anyhow::{ensure, Result};
use candle_core::{DType, IndexOp, Tensor};
use dw_data::Pose;
use dw_worldmodel::{AttentionRequest, FrameTokens, PoseTokens, Prefilled, Rollout, RolloutConfig, SamplerConfig, WindowMode};
use image::RgbImage;

use crate::images::tensor_to_frames;
use crate::pipeline::{PathTokens, Pipeline};

/// Candle's matmul threads for a rollout (`RAYON_NUM_THREADS`, which candle's matmuls read
/// at every call): half the cores, since a rollout runs two stages side by side (decode
/// frame k, sample frame k+1). A server that only streams should set it to this: with
/// both stages' matmuls asking for every core, 2 cores streamed ~9 frames/s against ~20.
pub fn stage_threads() -> usize {
    (std::thread::available_parallelism().map_or(1, |n| n.get()) / 2).max(1)
}

/// Runs `f` on a pool of every core: the work nothing else overlaps (encoding and
/// prefilling a new context) and a rollout's two stages, joined on it. The tokenizer's
/// kernels split frames over the pool they run in, so the stage that finishes first
/// steals the other's pieces: two branches decode two frames a step, about twice what
/// sampling them costs, and on 2 cores they streamed 9.4 frames/s each on this pool
/// against 8.3 with one pool per stage (interleaved medians, the same machine).
pub fn with_all_cores<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    static POOL: OnceLock<rayon::ThreadPool> = OnceLock::new();
    let pool = POOL.get_or_init(|| {
        let all = std::thread::available_parallelism().map_or(1, |n| n.get());
        rayon::ThreadPoolBuilder::new().num_threads(all).thread_name(|i| format!("dw-all-{i}")).build().expect("a rayon thread pool")
    });
    pool.install(f)
}

/// What one branch does.
#[derive(Debug, Clone, PartialEq)]
pub enum BranchPlan {
    /// Follow a path: one world pose and one token pair per future frame.
    Follow { poses: Vec<Pose>, tokens: Vec<PoseTokens> },
    /// Let the model sample its own pose tokens.
    DriveItself,
}

impl BranchPlan {
    /// Follow `poses`, whose tokens `planned` came from [`Pipeline::path_tokens`].
    pub fn follow(poses: Vec<Pose>, planned: &PathTokens) -> Self {
        BranchPlan::Follow { poses, tokens: planned.tokens.clone() }
    }
}

/// Settings of a rollout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RolloutSettings {
    /// Token sampling (temperature, top-k, top-p, seed, branch noise).
    pub sampler: SamplerConfig,
    /// Cache policy once the world model's window is full.
    pub window_mode: WindowMode,
    /// The attention to return with every frame (kind, layer, head), if any.
    pub capture: Option<AttentionRequest>,
    /// Pose guidance of the branches that follow a path (1: off): the world model's
    /// image logits are pushed away from the same speed without the turn
    /// ([`dw_worldmodel::RolloutConfig::guidance`]). Drive-itself branches are not guided.
    pub guidance: f64,
}

impl Default for RolloutSettings {
    fn default() -> Self {
        Self { sampler: SamplerConfig::default(), window_mode: WindowMode::Rolling, capture: None, guidance: 1.0 }
    }
}

/// Attention weights of one branch for one frame: `rows x cols`, row-major.
/// Temporal: (S, L), the last input frame's token positions over the L window frames,
/// oldest first. Fusion: (S, S) of that frame. Internal: (S, S) causal weights inside the
/// new frame, query j predicting slot j, key j carrying token j-1 (key 0: [sos]).
#[derive(Debug, Clone, PartialEq)]
pub struct AttentionWeights {
    pub request: AttentionRequest,
    pub rows: usize,
    pub cols: usize,
    pub values: Vec<f32>,
}

/// One frame of one branch.
#[derive(Debug, Clone)]
pub struct BranchOutput {
    /// The decoded frame.
    pub image: RgbImage,
    /// World pose: the path's pose, or the previous pose composed with the decoded sampled step.
    pub pose: Pose,
    /// Whether the pose was predicted (drive-itself) rather than given.
    pub predicted: bool,
    /// The frame's tokens (pose tokens and image codes).
    pub tokens: FrameTokens,
    /// The requested attention, if any.
    pub attention: Option<AttentionWeights>,
}

/// One frame for every branch.
#[derive(Debug, Clone)]
pub struct StepOutput {
    /// 0 for the first frame after the context.
    pub index: usize,
    /// In the order of the plans.
    pub branches: Vec<BranchOutput>,
}

/// Branches batched in one world-model rollout.
struct Group {
    rollout: Rollout,
    /// Branch indices, in row order.
    members: Vec<usize>,
    follows: bool,
}

struct BranchState {
    plan: BranchPlan,
    /// World pose of the newest frame (the last context pose before the first).
    pose: Pose,
    /// Codes of the newest frames, at most `temporal_window` (what the next decode reads).
    codes: VecDeque<Vec<u32>>,
}

/// Tokens and captured attention of one branch's frame.
type Made = (FrameTokens, Option<AttentionWeights>);

/// A running pipeline rollout; see the module docs.
pub struct PipelineRollout {
    pipeline: Pipeline,
    groups: Vec<Group>,
    branches: Vec<BranchState>,
    frames: usize,
    produced: usize,
    capture: Option<AttentionRequest>,
    /// Frame `produced`'s tokens, sampled while the previous frame was decoding.
    lookahead: Option<Vec<Made>>,
    /// Wall ms spent sampling tokens and decoding frames, summed over the frames so far.
    sample_ms: f64,
    decode_ms: f64,
}

/// Per-frame ms of a streamed rollout's stages. Sampling frame k+1 and decoding frame k
/// run side by side, so the slower of `world_ms` and `decode_ms` sets the frame rate.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StreamStages {
    /// Frames the means are over.
    pub frames: usize,
    /// The world model's tokens of one frame for every branch ...
    pub world_ms: f64,
    /// ... of which the next-frame step, the token loop and sampling.
    pub next_frame_ms: f64,
    pub tokens_ms: f64,
    pub sampling_ms: f64,
    /// Decoding one frame of every branch into pixels.
    pub decode_ms: f64,
}

impl Pipeline {
    /// Starts a rollout of `frames` future frames from `context` (from
    /// [`Pipeline::tokenize_context`]) whose last pose is `last_pose`, one branch per plan.
    /// A `Follow` plan needs at least `frames` poses and tokens.
    pub fn rollout(&self, context: &[FrameTokens], last_pose: Pose, plans: Vec<BranchPlan>, frames: usize, settings: RolloutSettings) -> Result<PipelineRollout> {
        self.rollout_prefilled(context, None, last_pose, plans, frames, settings)
    }

    /// The world model's prefill of `context` ([`Rollout::prefilled`]) for
    /// [`Pipeline::rollout_prefilled`]: the explorer computes it once, when a scene opens.
    pub fn prefill(&self, context: &[FrameTokens]) -> Result<Prefilled> {
        ensure!(!context.is_empty(), "a context needs at least one frame");
        Rollout::prefilled(self.world(), &self.context_tensor(context)?, None)
    }

    /// [`Pipeline::rollout`] that starts from `prefilled`, the prefill of this very
    /// `context`, instead of prefilling it again (the same frames, less time). Rollouts that
    /// capture attention need the prefill's weights, so they prefill anyway.
    pub fn rollout_prefilled(
        &self,
        context: &[FrameTokens],
        prefilled: Option<&Prefilled>,
        last_pose: Pose,
        plans: Vec<BranchPlan>,
        frames: usize,
        settings: RolloutSettings,
    ) -> Result<PipelineRollout> {
        ensure!(!plans.is_empty(), "a rollout needs at least one branch");
        ensure!(frames >= 1, "a rollout needs at least one frame");
        ensure!(last_pose.is_finite(), "the last context pose is not finite: {last_pose:?}");
        for (b, plan) in plans.iter().enumerate() {
            if let BranchPlan::Follow { poses, tokens } = plan {
                ensure!(
                    poses.len() >= frames && tokens.len() >= frames,
                    "branch {b}: {} poses and {} pose tokens for {frames} frames",
                    poses.len(),
                    tokens.len()
                );
            }
        }
        let context_t = self.context_tensor(context)?;
        if let Some(p) = prefilled {
            ensure!(p.is_of(&context_t)?, "the prefill given is of another context");
        }
        let cfg = RolloutConfig { sampler: settings.sampler, window: None, window_mode: settings.window_mode, capture: settings.capture, guidance: settings.guidance };
        let mut groups = Vec::new();
        for follows in [true, false] {
            let members: Vec<usize> = plans.iter().enumerate().filter(|(_, p)| matches!(p, BranchPlan::Follow { .. }) == follows).map(|(b, _)| b).collect();
            if !members.is_empty() {
                let cfg = if follows { cfg } else { RolloutConfig { guidance: 1.0, ..cfg } };
                let rollout = match prefilled {
                    Some(p) if cfg.capture.is_none() => Rollout::from_prefilled(self.world(), p, members.len(), cfg)?,
                    _ => Rollout::branches(self.world(), &context_t, members.len(), cfg)?,
                };
                groups.push(Group { rollout, members, follows });
            }
        }
        let keep = self.temporal_window() - 1;
        let recent: VecDeque<Vec<u32>> = context[context.len().saturating_sub(keep)..].iter().map(|f| f.image.clone()).collect();
        let branches = plans.into_iter().map(|plan| BranchState { plan, pose: last_pose, codes: recent.clone() }).collect();
        Ok(PipelineRollout { pipeline: self.clone(), groups, branches, frames, produced: 0, capture: settings.capture, lookahead: None, sample_ms: 0.0, decode_ms: 0.0 })
    }
}

impl PipelineRollout {
    /// The world model's tokens (and captured attention) of frame `k` for every branch.
    fn sample(&mut self, k: usize) -> Result<Vec<Made>> {
        let start = std::time::Instant::now();
        let made = self.sample_untimed(k);
        self.sample_ms += start.elapsed().as_secs_f64() * 1e3;
        made
    }

    fn sample_untimed(&mut self, k: usize) -> Result<Vec<Made>> {
        let mut made: Vec<Option<Made>> = vec![None; self.branches.len()];
        for g in &mut self.groups {
            let poses: Option<Vec<PoseTokens>> = g.follows.then(|| {
                g.members
                    .iter()
                    .map(|&b| match &self.branches[b].plan {
                        BranchPlan::Follow { tokens, .. } => tokens[k],
                        BranchPlan::DriveItself => unreachable!("a following group holds only Follow plans"),
                    })
                    .collect()
            });
            let out = match poses {
                Some(p) if g.rollout.config().guided() => {
                    let reference: Vec<PoseTokens> = p.iter().map(|&t| self.pipeline.without_turn(t)).collect();
                    g.rollout.next_frame_guided(&p, &reference)?
                }
                p => g.rollout.next_frame(p.as_deref())?,
            };
            for (row, &b) in g.members.iter().enumerate() {
                let attention = match (&out.attention, self.capture) {
                    (Some(a), Some(request)) => {
                        let w = a.weights.i(row)?.to_dtype(DType::F32)?; // (rows, cols)
                        let (rows, cols) = w.dims2()?;
                        Some(AttentionWeights { request, rows, cols, values: w.flatten_all()?.to_vec1::<f32>()? })
                    }
                    _ => None,
                };
                made[b] = Some((out.frames[row].clone(), attention));
            }
        }
        Ok(made.into_iter().map(|m| m.expect("every branch is in a group")).collect())
    }

    /// The next frame of every branch, or `None` after the last one.
    ///
    /// Decoding frame k (tokenizer) and sampling frame k+1 (world model) are independent,
    /// so they run side by side ([`with_all_cores`]): the next call finds its tokens ready.
    /// The sampling order is unchanged, so the output is the same as one thread's.
    pub fn next_frame(&mut self) -> Result<Option<StepOutput>> {
        if self.produced >= self.frames {
            return Ok(None);
        }
        let k = self.produced;
        let made = match self.lookahead.take() {
            Some(m) => m,
            None => self.sample(k)?,
        };

        // Decode every branch's newest frame from its window of codes, in one call.
        let window = self.pipeline.temporal_window();
        for (state, (tokens, _)) in self.branches.iter_mut().zip(&made) {
            state.codes.push_back(tokens.image.clone());
            while state.codes.len() > window {
                state.codes.pop_front();
            }
        }
        let cfg = self.pipeline.world_config();
        let (h, w) = (cfg.image_h, cfg.image_w);
        let len = self.branches[0].codes.len();
        let flat: Vec<u32> = self.branches.iter().flat_map(|s| s.codes.iter().flatten().copied()).collect();
        let codes = Tensor::from_vec(flat, (self.branches.len(), len, h, w), self.pipeline.device())?;
        let pipeline = self.pipeline.clone();
        let decode = move || -> Result<(Vec<RgbImage>, f64)> {
            let start = std::time::Instant::now();
            let images = tensor_to_frames(&pipeline.tokenizer().decode_last(&codes)?)?;
            Ok((images, start.elapsed().as_secs_f64() * 1e3))
        };
        let (images, decode_ms) = if k + 1 < self.frames {
            let (images, next) = with_all_cores(|| rayon::join(decode, || self.sample(k + 1)));
            self.lookahead = Some(next?);
            images?
        } else {
            with_all_cores(decode)?
        };
        self.decode_ms += decode_ms;

        let mut branches = Vec::with_capacity(self.branches.len());
        for ((state, (tokens, attention)), image) in self.branches.iter_mut().zip(made).zip(images) {
            let (pose, predicted) = match &state.plan {
                BranchPlan::Follow { poses, .. } => (poses[k], false),
                BranchPlan::DriveItself => (self.pipeline.decode_poses(state.pose, &[tokens.pose])?[0], true),
            };
            state.pose = pose;
            branches.push(BranchOutput { image, pose, predicted, tokens, attention });
        }
        self.produced += 1;
        Ok(Some(StepOutput { index: k, branches }))
    }

    /// Per-frame means of each stage over the frames so far.
    pub fn stages(&self) -> StreamStages {
        let n = self.produced.max(1) as f64;
        let mut inner = [0.0; 3];
        for g in &self.groups {
            let t = g.rollout.stage_times();
            for (sum, v) in inner.iter_mut().zip([t.next_frame_ms, t.tokens_ms, t.sampling_ms]) {
                *sum += v;
            }
        }
        StreamStages {
            frames: self.produced,
            world_ms: self.sample_ms / n,
            next_frame_ms: inner[0] / n,
            tokens_ms: inner[1] / n,
            sampling_ms: inner[2] / n,
            decode_ms: self.decode_ms / n,
        }
    }

    /// Frames made so far (per branch).
    pub fn frames_generated(&self) -> usize {
        self.produced
    }

    /// Frames this rollout makes per branch.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Branches.
    pub fn branches(&self) -> usize {
        self.branches.len()
    }

    /// Bytes of rollout state that could grow with the length: the world model's KV caches
    /// (preallocated, constant) plus the code windows kept for decoding (bounded).
    pub fn state_bytes(&self) -> usize {
        let caches: usize = self.groups.iter().map(|g| g.rollout.cache_bytes()).sum();
        let codes: usize = self.branches.iter().map(|s| s.codes.iter().map(|c| c.len() * 4).sum::<usize>()).sum();
        caches + codes
    }

    /// Frames of codes each branch keeps for decoding (at most the tokenizer's window).
    pub fn code_window_len(&self) -> usize {
        self.branches.first().map_or(0, |s| s.codes.len())
    }
}
