//! The seam between the server and whatever makes frames: a [`Generator`] starts a
//! rollout from a context clip along one or more branches, and its [`RolloutStream`]
//! yields one frame per branch per call. The server owns everything else (queueing,
//! cancellation, PNG encoding, ground truth, PSNR, storage for exports).

pub use dw_pipeline::Head;
use dw_data::{FrameSize, Pose};
use dw_world::World;
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// What a generator is and what it can do; sent to clients in `hello` and `/api/info`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GeneratorInfo {
    /// Short stable id that requests name (`ground-truth`, `drivingworld`, `tiny`).
    pub id: String,
    /// Human-readable name for the UI.
    pub name: String,
    /// One line on what it is.
    pub description: String,
    /// Content hash of the checkpoint (hex), or `None` when there is no checkpoint.
    /// Permalinks carry it so a replay can tell that the weights changed.
    pub checkpoint: Option<String>,
    /// Size of the frames it makes (and of the context frames it reads).
    pub frame_size: FrameSize,
    /// How many context frames it accepts.
    pub context: ContextLimits,
    /// The most future frames one rollout may ask for.
    pub max_frames: usize,
    /// The most branches one rollout may ask for (paths plus drive-itself).
    pub max_branches: usize,
    /// Whether `sampling` and `seed` change the output (false for ground truth).
    pub stochastic: bool,
    /// Whether it needs a scene of the bundled world (ground truth does; a model does not).
    pub needs_world: bool,
    /// Whether it can choose its own path (`BranchSpec::DriveItself`).
    pub supports_drive_itself: bool,
    /// The attention maps it can return, or `None` when it returns none.
    pub attention: Option<AttentionInfo>,
}

/// Accepted numbers of context frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ContextLimits {
    pub min: usize,
    pub max: usize,
    /// What the UI and requests without `context_frames` use.
    pub default: usize,
}

/// The attention maps a generator can expose (per layer and head).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AttentionInfo {
    /// Which attention blocks: temporal (across frames), fusion (pose/image), internal (within a frame).
    pub kinds: Vec<AttentionKind>,
    /// Layers of the temporal and fusion maps (DrivingWorld: the next-frame module's blocks).
    pub layers: u32,
    /// Layers of the internal maps (the internal-frame module's blocks; 0 without them).
    #[serde(default)]
    pub internal_layers: u32,
    pub heads: u32,
}

impl AttentionInfo {
    /// Layers a map of `kind` can come from.
    pub fn layers_of(&self, kind: AttentionKind) -> u32 {
        match kind {
            AttentionKind::Internal => self.internal_layers,
            AttentionKind::Temporal | AttentionKind::Fusion => self.layers,
        }
    }

    /// The map a request with `attention: true` and no `attention_map` gets: the first
    /// kind, layer 0, head 0.
    pub fn default_select(&self) -> AttentionSelect {
        AttentionSelect { kind: self.kinds.first().copied().unwrap_or(AttentionKind::Temporal), layer: 0, head: Head::Index(0) }
    }
}

/// Which attention map to return with every frame: block, layer (0-based) and head (an
/// index, or `"mean"` / `"max"` over the layer's heads).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AttentionSelect {
    pub kind: AttentionKind,
    pub layer: u32,
    pub head: Head,
}

/// The attention blocks of DrivingWorld that a map can come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AttentionKind {
    /// Next-frame module: attention across time (to past frames).
    Temporal,
    /// Fusion of pose and image tokens.
    Fusion,
    /// Internal-frame module: attention among the tokens of the frame being made.
    Internal,
}

/// The context a rollout continues: the first K frames of a drive, with their poses.
#[derive(Debug, Clone)]
pub struct Context {
    /// K frames at the generator's frame size, oldest first.
    pub frames: Vec<RgbImage>,
    /// One world pose per context frame.
    pub poses: Vec<Pose>,
    /// Frames per second (10 for the bundled world).
    pub fps: f64,
    /// World time of context frame 0, seconds (traffic in the bundled world depends on it).
    pub start_time: f64,
    /// The bundled world the scene lives in, when it has one (not for real data).
    pub world: Option<Arc<World>>,
    /// What the recorded drive (the data policy, or the dataset clip) did after the
    /// context, as world poses, one per future frame; `None` when unknown.
    pub recorded_future: Option<Vec<Pose>>,
}

impl Context {
    /// The pose of the last context frame: future paths are given in its ego frame.
    pub fn last_pose(&self) -> Pose {
        *self.poses.last().expect("a context has at least one frame")
    }

    /// World time of future frame `k` (0 = the first frame after the context).
    pub fn future_time(&self, k: usize) -> f64 {
        self.start_time + (self.poses.len() + k) as f64 / self.fps
    }
}

/// One branch of a rollout.
#[derive(Debug, Clone, PartialEq)]
pub enum BranchSpec {
    /// Follow these world poses, one per future frame (exactly `frames` of them).
    Path { name: String, poses: Vec<Pose> },
    /// Let the generator choose the path (it reports the poses it predicted).
    DriveItself { name: String },
}

impl BranchSpec {
    /// The branch's display name.
    pub fn name(&self) -> &str {
        match self {
            BranchSpec::Path { name, .. } | BranchSpec::DriveItself { name } => name,
        }
    }
}

/// Sampling settings of the world model's token sampler.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Sampling {
    /// Softmax temperature; 0 means greedy (argmax).
    pub temperature: f64,
    /// Keep only the k most likely tokens; 0 turns it off.
    pub top_k: u32,
    /// Keep the smallest set of tokens whose probability reaches p; 1 turns it off.
    pub top_p: f64,
    /// Pose guidance of path-following branches (1 turns it off): image tokens are drawn
    /// from the path's logits pushed away from those of the same speed without the turn.
    pub guidance: f64,
}

impl Default for Sampling {
    fn default() -> Self {
        Sampling { temperature: 1.0, top_k: 0, top_p: 1.0, guidance: 1.0 }
    }
}

/// A flag the server sets when the client cancels or goes away.
#[derive(Debug, Clone, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// Everything a generator needs to start a rollout (validated by the server).
#[derive(Debug, Clone)]
pub struct RolloutRequest {
    pub context: Arc<Context>,
    /// At least one; at most `GeneratorInfo::max_branches`.
    pub branches: Vec<BranchSpec>,
    /// Future frames per branch: 1..=`GeneratorInfo::max_frames`.
    pub frames: usize,
    pub sampling: Sampling,
    pub seed: u64,
    /// Whether the client wants attention maps (only when `GeneratorInfo::attention` is set).
    pub attention: bool,
    /// Which map, when `attention` is set (validated against `GeneratorInfo::attention`).
    pub attention_map: Option<AttentionSelect>,
    /// The server checks it between frames; a long `start` (prefill) may poll it too.
    pub cancel: CancelToken,
}

/// Where a frame's pose came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PoseSource {
    /// The pose of the requested path.
    Given,
    /// The pose the generator chose (drive-itself).
    Predicted,
}

/// One attention map: `values` is row-major `rows x cols` (any non-negative scale; the
/// server normalises it for display).
#[derive(Debug, Clone, PartialEq)]
pub struct AttentionMap {
    pub kind: AttentionKind,
    pub layer: u32,
    pub head: Head,
    pub rows: u32,
    pub cols: u32,
    pub values: Vec<f32>,
}

/// One frame of one branch.
#[derive(Debug, Clone)]
pub struct BranchFrame {
    /// At `GeneratorInfo::frame_size`.
    pub image: RgbImage,
    /// The world pose of this frame: the given one, or the predicted one.
    pub pose: Pose,
    pub pose_source: PoseSource,
    /// Empty unless the request asked for attention and the generator supports it.
    pub attention: Vec<AttentionMap>,
    /// The captured weights behind each map, for inspecting one token: `rows` = the S
    /// query tokens of the frame, `cols` = the keys (S, or the window frames for temporal).
    pub matrices: Vec<AttentionMap>,
}

/// Makes frames. Implementations must be cheap to share (`Arc<dyn Generator>`); the
/// server calls them from its worker threads, never from the async runtime.
pub trait Generator: Send + Sync {
    fn info(&self) -> GeneratorInfo;

    /// Start a rollout (the context is already at `info().frame_size`).
    fn start(&self, req: &RolloutRequest) -> anyhow::Result<Box<dyn RolloutStream>>;

    /// Get ready for rollouts from this context (the world model encodes and prefills
    /// it), so their first frame comes sooner; called when a scene is opened. Nothing by
    /// default.
    fn prepare(&self, _context: &Context) -> anyhow::Result<()> {
        Ok(())
    }

    /// Run the work of a rollout once, on a made-up context, before anyone asks: the first
    /// rollout of a process pays for its thread pools and buffers (its first frame of a new
    /// scene took 483-592 ms, against 285-376 ms after a warm-up, on 2 cores). Nothing by
    /// default.
    fn warm_up(&self) -> anyhow::Result<()> {
        Ok(())
    }

    /// How much of the attention of image-token queries goes to the pose tokens over this
    /// context, per layer, with balanced attention on and off (paper Fig. 3); `None` for
    /// generators without attention.
    fn pose_share(&self, _context: &Context) -> anyhow::Result<Option<PoseShareReport>> {
        Ok(None)
    }

    /// The GPT-2 baseline's full causal attention over this context flattened into one
    /// token sequence (paper Fig. 3), for one layer and head; `None` without a baseline.
    fn gpt2_attention(&self, _context: &Context, _layer: u32, _head: Head) -> anyhow::Result<Option<Gpt2Attention>> {
        Ok(None)
    }
}

/// [`Generator::gpt2_attention`]: the (L, L) weights of L = frames x frame_tokens tokens,
/// frame by frame `[phi, v, image tokens]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Gpt2Attention {
    /// Trained baseline weights, or a random initialisation of the same architecture.
    pub trained: bool,
    /// Where the weights come from (a file, or "random, seed N").
    pub source: String,
    pub layers: u32,
    pub heads: u32,
    pub frames: usize,
    pub frame_tokens: usize,
    /// Row-major (L, L), each row a query's weights over the keys (causal: zero above the diagonal).
    pub weights: Vec<f32>,
}

impl Gpt2Attention {
    /// Mean weight on pose keys of the queries that predict image tokens (the dilution
    /// measure of `dw_worldmodel::dilution`), and the same under equal weights. Each row
    /// counts as a fraction of its sum, so the max over heads gives a share too.
    pub fn pose_share(&self) -> (f64, f64) {
        let (s, l) = (self.frame_tokens, self.frames * self.frame_tokens);
        let is_pose = |k: usize| k % s < 2;
        let (mut share, mut uniform, mut n) = (0.0, 0.0, 0usize);
        for q in (0..l).filter(|q| (1..=s - 2).contains(&(q % s))) {
            let row = &self.weights[q * l..(q + 1) * l];
            let total = row[..=q].iter().map(|&w| w as f64).sum::<f64>().max(1e-12);
            share += (0..=q).filter(|&k| is_pose(k)).map(|k| row[k] as f64).sum::<f64>() / total;
            uniform += (0..=q).filter(|&k| is_pose(k)).count() as f64 / (q + 1) as f64;
            n += 1;
        }
        (share / n.max(1) as f64, uniform / n.max(1) as f64)
    }
}

/// The pose-token share of one attention layer, as a fraction of the attention mass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseShareRow {
    pub kind: AttentionKind,
    pub layer: u32,
    /// With balanced attention (eq. 6) in the logits.
    pub with_ba: f64,
    /// Without it: the same weights, the bias switched off (or on) at inference.
    pub without_ba: f64,
    /// The share if every visible key got equal weight.
    pub uniform: f64,
}

/// [`Generator::pose_share`] over one context.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseShareReport {
    /// Whether the model was trained with balanced attention (the other column is the
    /// same weights with it switched at inference, not a separately trained model).
    pub trained_with_ba: bool,
    /// Context frames the shares come from (fusion queries: the input frames 0..K-1;
    /// internal-frame queries: the predicted frames 1..K).
    pub frames: usize,
    pub layers: Vec<PoseShareRow>,
}

/// A running rollout: each call of `next_frame` yields one frame per branch, in the
/// order of `RolloutRequest::branches`; `None` when done.
pub trait RolloutStream: Send {
    fn next_frame(&mut self) -> anyhow::Result<Option<Vec<BranchFrame>>>;

    /// Per-frame ms of the stages so far, where the generator keeps them.
    fn stages(&self) -> Option<dw_pipeline::StreamStages> {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gpt2_pose_share_of_equal_causal_weights_is_the_reference() {
        // 2 frames of 4 tokens [phi, v, q1, q2]; every query spreads evenly over keys 0..=q.
        let (s, frames) = (4, 2);
        let l = s * frames;
        let mut weights = vec![0f32; l * l];
        for q in 0..l {
            for k in 0..=q {
                weights[q * l + k] = 1.0 / (q + 1) as f32;
            }
        }
        let a = Gpt2Attention { trained: false, source: String::new(), layers: 1, heads: 1, frames, frame_tokens: s, weights };
        let (share, uniform) = a.pose_share();
        // Queries 1, 2 (frame 0: predict q1, q2) and 5, 6 (frame 1): pose keys 2/2, 2/3, 4/6, 4/7.
        let want = (1.0 + 2.0 / 3.0 + 4.0 / 6.0 + 4.0 / 7.0) / 4.0;
        assert!((share - want).abs() < 1e-6 && (uniform - want).abs() < 1e-12, "{share} {uniform} {want}");
    }
}
