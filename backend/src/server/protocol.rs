//! The websocket protocol (docs/protocol.md): client messages, their validation, and
//! the server's messages. Client messages are JSON text; unknown fields are errors.
//! Frames go to the client as one binary message each: a little-endian u32 header
//! length, the JSON header, then the parts (PNG image, attention maps) it lists.

use super::generator::{AttentionSelect, BranchSpec, GeneratorInfo, Head, Sampling};
use super::scenes::SceneId;
use dw_data::Pose;
use serde::{Deserialize, Serialize};

/// Protocol version, sent in `hello`.
pub const PROTOCOL_VERSION: u32 = 1;

/// Speeds above this (m/s, between consecutive path points) are rejected.
pub const MAX_SPEED_MPS: f64 = 60.0;

/// Limits the server enforces (sent in `hello`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Limits {
    /// Future frames per rollout (also capped by each generator's own limit).
    pub max_frames: usize,
    /// Points per path.
    pub max_path_points: usize,
    /// Branches per rollout (paths plus drive-itself).
    pub max_branches: usize,
    /// Text messages above this get an error and are ignored.
    pub max_message_bytes: usize,
    /// Messages above this close the connection (code 1009).
    pub hard_message_bytes: usize,
    /// Rollouts waiting for a worker, over all clients; more get a `busy` error.
    pub queue_capacity: usize,
    /// Worker threads that run rollouts.
    pub workers: usize,
    /// Open websocket connections.
    pub max_connections: usize,
    pub max_speed_mps: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_frames: 640,
            max_path_points: 10_000,
            max_branches: 8,
            max_message_bytes: 2 << 20,
            hard_message_bytes: 8 << 20,
            queue_capacity: 16,
            workers: 2,
            max_connections: 256,
            max_speed_mps: MAX_SPEED_MPS,
        }
    }
}

/// A point of a requested path in the ego frame of the last context frame: metres
/// forward (`x`) and left (`y`); `yaw` (radians, CCW) defaults to the direction of travel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoPoint {
    pub x: f64,
    pub y: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub yaw: Option<f64>,
}

/// One requested path: point k is the ego pose at future frame k (10 Hz).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PathSpec {
    #[serde(default)]
    pub name: Option<String>,
    pub points: Vec<EgoPoint>,
}

/// `{"type": "rollout", ...}`: start a rollout (replacing this connection's current one).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutParams {
    /// Client-chosen id, echoed in every message about this rollout (1-64 chars).
    pub id: String,
    pub scene: String,
    /// Generator id (default: the server's first generator).
    #[serde(default)]
    pub generator: Option<String>,
    /// Context frames (default: the generator's default).
    #[serde(default)]
    pub context_frames: Option<usize>,
    /// Future frames per branch.
    pub frames: usize,
    #[serde(default)]
    pub paths: Vec<PathSpec>,
    /// Add a branch where the generator chooses the path.
    #[serde(default)]
    pub drive_itself: bool,
    #[serde(default)]
    pub sampling: Sampling,
    #[serde(default)]
    pub seed: u64,
    /// Ask for attention maps (generators that have them).
    #[serde(default)]
    pub attention: bool,
    /// Which map (block, layer, head) with `attention: true`; default: the generator's
    /// first kind, layer 0, head 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub attention_map: Option<AttentionSelect>,
    /// Also stream the true frames along each branch's poses (bundled-world scenes).
    #[serde(default = "yes")]
    pub ground_truth: bool,
}

fn yes() -> bool {
    true
}

/// `{"type": "cancel", "id": ...}`: stop that rollout (or, without an id, the current one).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CancelParams {
    #[serde(default)]
    pub id: Option<String>,
}

/// A parsed client message.
#[derive(Debug, Clone, PartialEq)]
pub enum ClientMessage {
    Rollout(Box<RolloutParams>),
    Cancel(CancelParams),
    Ping,
}

/// Error codes (the `code` of an `error` message).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// Not JSON (NaN and Infinity are not JSON either).
    BadJson,
    /// JSON, but not a valid message: unknown field, wrong type, bad value.
    BadRequest,
    /// The message is over the size limit.
    TooLarge,
    /// Unknown scene or generator.
    NotFound,
    /// The generator cannot do what was asked (drive-itself, attention, ground truth on real data).
    Unsupported,
    /// The queue is full: try again shortly.
    Busy,
    /// The generator failed.
    Internal,
}

/// An error reply; `at` names the offending field (`paths[0].points[12]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProtocolError {
    pub code: ErrorCode,
    pub message: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub at: Option<String>,
}

impl ProtocolError {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        ProtocolError { code, message: message.into(), at: None }
    }

    pub fn at(code: ErrorCode, at: impl Into<String>, message: impl Into<String>) -> Self {
        ProtocolError { code, message: message.into(), at: Some(at.into()) }
    }
}

impl std::fmt::Display for ProtocolError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.at {
            Some(at) => write!(f, "{:?} at {at}: {}", self.code, self.message),
            None => write!(f, "{:?}: {}", self.code, self.message),
        }
    }
}

/// Parse one text message. Errors name the field (`paths[0].points[3].x: invalid type ...`).
pub fn parse_client_message(text: &str, limits: &Limits) -> Result<ClientMessage, ProtocolError> {
    if text.len() > limits.max_message_bytes {
        return Err(ProtocolError::new(
            ErrorCode::TooLarge,
            format!("message is {} bytes; the limit is {} bytes", text.len(), limits.max_message_bytes),
        ));
    }
    let value: serde_json::Value = serde_json::from_str(text).map_err(|e| {
        let hint = if text.contains("NaN") || text.contains("Infinity") { " (NaN and Infinity are not JSON: send finite numbers)" } else { "" };
        ProtocolError::new(ErrorCode::BadJson, format!("malformed JSON: {e}{hint}"))
    })?;
    let serde_json::Value::Object(mut obj) = value else {
        return Err(ProtocolError::new(ErrorCode::BadRequest, "a message must be a JSON object with a \"type\""));
    };
    let kind = match obj.remove("type") {
        Some(serde_json::Value::String(s)) => s,
        Some(_) => return Err(ProtocolError::at(ErrorCode::BadRequest, "type", "\"type\" must be a string")),
        None => return Err(ProtocolError::new(ErrorCode::BadRequest, "missing \"type\" (one of rollout, cancel, ping)")),
    };
    let rest = serde_json::Value::Object(obj);
    match kind.as_str() {
        "rollout" => from_value(rest).map(|p| ClientMessage::Rollout(Box::new(p))),
        "cancel" => from_value(rest).map(ClientMessage::Cancel),
        "ping" => match rest.as_object().map(|o| o.len()) {
            Some(0) => Ok(ClientMessage::Ping),
            _ => Err(ProtocolError::new(ErrorCode::BadRequest, "ping takes no fields")),
        },
        other => Err(ProtocolError::at(
            ErrorCode::BadRequest,
            "type",
            format!("unknown message type `{}` (expected rollout, cancel or ping)", other.chars().take(40).collect::<String>()),
        )),
    }
}

fn from_value<T: serde::de::DeserializeOwned>(v: serde_json::Value) -> Result<T, ProtocolError> {
    serde_path_to_error::deserialize(v).map_err(|e| {
        let path = e.path().to_string();
        let msg = e.into_inner().to_string();
        if path == "." || path.is_empty() {
            ProtocolError::new(ErrorCode::BadRequest, msg)
        } else {
            ProtocolError::at(ErrorCode::BadRequest, path.clone(), format!("{path}: {msg}"))
        }
    })
}

/// A rollout request that passed validation (paths still in the ego frame).
#[derive(Debug, Clone, PartialEq)]
pub struct ValidRollout {
    pub id: String,
    pub scene: SceneId,
    pub generator: usize,
    pub context_frames: usize,
    pub frames: usize,
    /// One per path, in request order, then drive-itself if asked.
    pub branches: Vec<ValidBranch>,
    pub sampling: Sampling,
    pub seed: u64,
    pub attention: bool,
    /// The map to return when `attention` is set (resolved and checked).
    pub attention_map: Option<AttentionSelect>,
    pub ground_truth: bool,
    /// The request as the client sent it (for the sidecar and replays).
    pub params: RolloutParams,
}

/// A validated branch.
#[derive(Debug, Clone, PartialEq)]
pub enum ValidBranch {
    Path { name: String, points: Vec<EgoPoint> },
    DriveItself { name: String },
}

impl ValidBranch {
    pub fn name(&self) -> &str {
        match self {
            ValidBranch::Path { name, .. } | ValidBranch::DriveItself { name } => name,
        }
    }

    /// The branch with world poses, given the last context pose.
    pub fn to_spec(&self, last: &Pose, frames: usize) -> BranchSpec {
        match self {
            ValidBranch::Path { name, points } => BranchSpec::Path { name: name.clone(), poses: ego_to_world(last, &points[..frames]) },
            ValidBranch::DriveItself { name } => BranchSpec::DriveItself { name: name.clone() },
        }
    }
}

/// Check a rollout request against the limits and the generators.
pub fn validate_rollout(p: RolloutParams, limits: &Limits, generators: &[GeneratorInfo]) -> Result<ValidRollout, ProtocolError> {
    use ErrorCode::*;
    let bad = |at: &str, msg: String| ProtocolError::at(BadRequest, at, msg);
    if p.id.is_empty() || p.id.chars().count() > 64 || p.id.chars().any(char::is_control) {
        return Err(bad("id", "id must be 1-64 printable characters".into()));
    }
    let scene = SceneId::parse(&p.scene).map_err(|e| ProtocolError::at(NotFound, "scene", e.to_string()))?;
    let generator = match &p.generator {
        None => 0,
        Some(g) => generators.iter().position(|i| &i.id == g).ok_or_else(|| {
            let known: Vec<&str> = generators.iter().map(|i| i.id.as_str()).collect();
            ProtocolError::at(NotFound, "generator", format!("no generator `{}` (this server has: {})", g.chars().take(40).collect::<String>(), known.join(", ")))
        })?,
    };
    let info = &generators[generator];
    let context_frames = p.context_frames.unwrap_or(info.context.default);
    if context_frames < info.context.min || context_frames > info.context.max {
        return Err(bad("context_frames", format!("context_frames must be in {}..={} for {}, got {context_frames}", info.context.min, info.context.max, info.id)));
    }
    let max_frames = limits.max_frames.min(info.max_frames);
    if p.frames == 0 || p.frames > max_frames {
        return Err(bad("frames", format!("frames must be in 1..={max_frames}, got {}", p.frames)));
    }
    let n_branches = p.paths.len() + usize::from(p.drive_itself);
    let max_branches = limits.max_branches.min(info.max_branches);
    if n_branches == 0 {
        return Err(bad("paths", "give at least one path, or drive_itself: true".into()));
    }
    if n_branches > max_branches {
        return Err(bad("paths", format!("{n_branches} branches asked; the limit is {max_branches}")));
    }
    if p.drive_itself && !info.supports_drive_itself {
        return Err(ProtocolError::at(Unsupported, "drive_itself", format!("generator {} cannot drive itself", info.id)));
    }
    if p.attention && info.attention.is_none() {
        return Err(ProtocolError::at(Unsupported, "attention", format!("generator {} has no attention maps", info.id)));
    }
    let attention_map = match (&info.attention, p.attention) {
        (Some(a), true) => {
            let sel = p.attention_map.unwrap_or_else(|| a.default_select());
            if !a.kinds.contains(&sel.kind) {
                return Err(ProtocolError::at(Unsupported, "attention_map.kind", format!("generator {} has no {:?} attention maps", info.id, sel.kind)));
            }
            let layers = a.layers_of(sel.kind);
            if sel.layer >= layers {
                return Err(bad("attention_map.layer", format!("layer {} out of range: {:?} maps of {} have layers 0..{layers}", sel.layer, sel.kind, info.id)));
            }
            if let Head::Index(h) = sel.head {
                if h >= a.heads as usize {
                    return Err(bad("attention_map.head", format!("head {h} out of range: {} has heads 0..{} (or \"mean\", \"max\")", info.id, a.heads)));
                }
            }
            Some(sel)
        }
        _ => None,
    };
    let s = &p.sampling;
    if !(s.temperature.is_finite() && (0.0..=10.0).contains(&s.temperature)) {
        return Err(bad("sampling.temperature", format!("temperature must be in 0..=10, got {}", s.temperature)));
    }
    if !(s.top_p.is_finite() && s.top_p > 0.0 && s.top_p <= 1.0) {
        return Err(bad("sampling.top_p", format!("top_p must be in (0, 1], got {}", s.top_p)));
    }
    if s.top_k > 1_000_000 {
        return Err(bad("sampling.top_k", format!("top_k must be at most 1000000, got {}", s.top_k)));
    }
    if let Some(e) = dw_worldmodel::guidance_error(s.guidance) {
        return Err(bad("sampling.guidance", e));
    }
    let mut branches = Vec::with_capacity(n_branches);
    for (i, path) in p.paths.iter().enumerate() {
        let name = match &path.name {
            Some(n) if n.chars().count() > 64 => return Err(bad(&format!("paths[{i}].name"), "names are at most 64 characters".into())),
            Some(n) if !n.trim().is_empty() => n.trim().to_string(),
            _ => format!("path {}", i + 1),
        };
        check_path(i, &path.points, p.frames, limits)?;
        branches.push(ValidBranch::Path { name, points: path.points.clone() });
    }
    if p.drive_itself {
        branches.push(ValidBranch::DriveItself { name: "drive itself".into() });
    }
    Ok(ValidRollout {
        id: p.id.clone(),
        scene,
        generator,
        context_frames,
        frames: p.frames,
        branches,
        sampling: p.sampling,
        seed: p.seed,
        attention: p.attention,
        attention_map,
        ground_truth: p.ground_truth,
        params: p,
    })
}

/// Point count, finiteness and speed of one path (`i` is its index, for messages).
pub fn check_path(i: usize, points: &[EgoPoint], frames: usize, limits: &Limits) -> Result<(), ProtocolError> {
    let at = |k: usize| format!("paths[{i}].points[{k}]");
    let bad = |at: String, msg: String| ProtocolError::at(ErrorCode::BadRequest, at, msg);
    if points.len() > limits.max_path_points {
        return Err(ProtocolError::at(
            ErrorCode::TooLarge,
            format!("paths[{i}].points"),
            format!("path {i} has {} points; the limit is {}", points.len(), limits.max_path_points),
        ));
    }
    if points.len() < frames {
        return Err(bad(format!("paths[{i}].points"), format!("path {i} has {} points for {frames} frames: give one point per future frame", points.len())));
    }
    let (mut px, mut py) = (0.0, 0.0);
    for (k, q) in points.iter().enumerate() {
        if !(q.x.is_finite() && q.y.is_finite() && q.yaw.is_none_or(f64::is_finite)) {
            return Err(bad(at(k), format!("point {k} of path {i} is not finite")));
        }
        let speed = (q.x - px).hypot(q.y - py) * dw_world::FPS;
        if speed > limits.max_speed_mps {
            return Err(bad(
                at(k),
                format!("point {k} of path {i} implies {speed:.1} m/s (from the previous point in 0.1 s); the limit is {} m/s", limits.max_speed_mps),
            ));
        }
        (px, py) = (q.x, q.y);
    }
    Ok(())
}

/// World poses of ego-frame points. A point without `yaw` faces along the path: the
/// direction from the previous to the next point (the car keeps its heading while stopped).
pub fn ego_to_world(last: &Pose, points: &[EgoPoint]) -> Vec<Pose> {
    let pos = |k: isize| -> (f64, f64) {
        if k < 0 {
            (0.0, 0.0)
        } else {
            let q = points[(k as usize).min(points.len() - 1)];
            (q.x, q.y)
        }
    };
    let mut yaw = 0.0;
    points
        .iter()
        .enumerate()
        .map(|(k, q)| {
            let k = k as isize;
            yaw = match q.yaw {
                Some(y) => y,
                None => {
                    let (a, b) = (pos(k - 1), pos(k + 1));
                    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
                    if dx.hypot(dy) > 0.02 {
                        dy.atan2(dx)
                    } else {
                        yaw
                    }
                }
            };
            last.compose(q.x, q.y, yaw)
        })
        .collect()
}

/// World poses to the ego frame of `last` (for drawing on the map).
pub fn world_to_ego(last: &Pose, poses: &[Pose]) -> Vec<EgoPoint> {
    poses
        .iter()
        .map(|p| {
            let (x, y, yaw) = last.relative(p);
            EgoPoint { x, y, yaw: Some(yaw) }
        })
        .collect()
}

/// A branch as announced in `started`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BranchInfo {
    pub index: usize,
    pub name: String,
    /// `path` or `drive_itself`.
    pub kind: String,
    /// Colour the UI and the GIF export use for it.
    pub colour: String,
    /// Whether ground-truth frames follow each generated one.
    pub truth: bool,
}

/// Branch colours, in order (shared by the UI, the map and GIF exports).
pub const BRANCH_COLOURS: [&str; 8] = ["#4c9aff", "#ff8b3d", "#36c98e", "#e05cf0", "#f5c542", "#ff5c7a", "#5ce1e6", "#b0b7c3"];

/// Per-branch results in `done`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BranchSummary {
    pub index: usize,
    pub frames: usize,
    /// Mean and minimum PSNR against the truth, dB, over frames that differ; `None`
    /// when there is no truth or every frame is identical.
    pub mean_psnr_db: Option<f64>,
    pub min_psnr_db: Option<f64>,
    /// Frames identical to the truth (PSNR infinite).
    pub identical_frames: usize,
    /// Future frame indices where the ego footprint leaves the carriageway.
    pub off_road: Vec<usize>,
    /// Future frame indices where it overlaps a vehicle or an obstacle.
    pub collisions: Vec<usize>,
}

/// Server messages sent as JSON text.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage {
    Hello {
        protocol: u32,
        server: String,
        generators: Vec<GeneratorInfo>,
        limits: Limits,
    },
    Queued {
        id: String,
        /// Rollouts ahead of this one (0: next to run).
        ahead: usize,
    },
    Started {
        id: String,
        /// Server key of the stored rollout (export URLs use it).
        rollout: String,
        generator: String,
        checkpoint: Option<String>,
        scene: String,
        context_frames: usize,
        frames: usize,
        fps: f64,
        frame_size: dw_data::FrameSize,
        branches: Vec<BranchInfo>,
        /// Whether the context frames were resized to the generator's frame size.
        context_resized: bool,
    },
    Done {
        id: String,
        rollout: String,
        /// `complete`, `cancelled` or `failed`.
        status: String,
        /// Steps made (each step is one frame per branch).
        frames: usize,
        elapsed_ms: f64,
        first_frame_ms: Option<f64>,
        /// Generator time per step.
        ms_per_frame: Option<f64>,
        /// Generated images per second (all branches).
        frames_per_s: Option<f64>,
        branches: Vec<BranchSummary>,
        exports: Exports,
    },
    Error {
        #[serde(skip_serializing_if = "Option::is_none")]
        id: Option<String>,
        #[serde(flatten)]
        error: ProtocolError,
    },
    Pong,
}

/// Where a finished rollout can be downloaded.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Exports {
    pub gif: String,
    /// Present when the server can encode MP4 (it has ffmpeg).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mp4: Option<String>,
    pub sidecar: String,
}

/// Header of a binary frame message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameHeader {
    #[serde(rename = "type")]
    pub kind: String,
    pub id: String,
    pub rollout: String,
    /// Future frame index (0 = the first frame after the context).
    pub index: usize,
    pub branch: usize,
    /// `generated` or `truth`.
    pub layer: String,
    /// World pose.
    pub pose: Pose,
    /// The same pose in the ego frame of the last context frame.
    pub ego: EgoPoint,
    pub pose_source: super::generator::PoseSource,
    /// Generator time of this step (all branches), ms.
    pub ms: f64,
    /// Truth frames: mean squared error of the generated frame against this one (0-255
    /// scale) and its PSNR in dB (`null` when identical: infinite).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mse: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub psnr_db: Option<f64>,
    /// Bundled-world scenes: is the ego footprint on the carriageway, and what does it hit.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub on_road: Option<bool>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub collision: Option<String>,
    pub parts: Vec<FramePart>,
}

/// A byte range of a binary frame message after the header.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FramePart {
    /// `image`, `attention` (the map over the image grid) or `attention_matrix` (the
    /// weights behind it, one row per query token).
    pub name: String,
    pub mime: String,
    pub bytes: usize,
    /// Attention maps: which block, layer and head, and the value that maps to white.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kind: Option<super::generator::AttentionKind>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub layer: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub head: Option<Head>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max: Option<f32>,
}

/// Pack a frame message: u32 LE header length, header JSON, parts.
pub fn encode_frame(header: &FrameHeader, parts: &[&[u8]]) -> Vec<u8> {
    let json = serde_json::to_vec(header).expect("frame headers serialise");
    let mut out = Vec::with_capacity(4 + json.len() + parts.iter().map(|p| p.len()).sum::<usize>());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    for p in parts {
        out.extend_from_slice(p);
    }
    out
}

/// Unpack a frame message into its header and parts (what clients do).
pub fn decode_frame(bytes: &[u8]) -> anyhow::Result<(FrameHeader, Vec<&[u8]>)> {
    anyhow::ensure!(bytes.len() >= 4, "frame message of {} bytes has no header length", bytes.len());
    let n = u32::from_le_bytes(bytes[..4].try_into().unwrap()) as usize;
    anyhow::ensure!(bytes.len() >= 4 + n, "frame header of {n} bytes overruns the {}-byte message", bytes.len());
    let header: FrameHeader = serde_json::from_slice(&bytes[4..4 + n])?;
    let mut parts = Vec::with_capacity(header.parts.len());
    let mut at = 4 + n;
    for p in &header.parts {
        anyhow::ensure!(at + p.bytes <= bytes.len(), "part `{}` overruns the message", p.name);
        parts.push(&bytes[at..at + p.bytes]);
        at += p.bytes;
    }
    Ok((header, parts))
}

/// PSNR (dB) for a mean squared error on the 0-255 scale; `None` (infinite) for 0.
pub fn psnr_db(mse: f64) -> Option<f64> {
    (mse > 0.0).then(|| 10.0 * (255.0f64 * 255.0 / mse).log10())
}

/// Mean squared error of two equally sized RGB images.
pub fn mse(a: &image::RgbImage, b: &image::RgbImage) -> f64 {
    debug_assert_eq!(a.dimensions(), b.dimensions());
    let sum: f64 = a.as_raw().iter().zip(b.as_raw()).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum();
    sum / a.as_raw().len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::super::generator::ContextLimits;
    use super::*;

    fn gt_info() -> Vec<GeneratorInfo> {
        vec![GeneratorInfo {
            id: "ground-truth".into(),
            name: "GT".into(),
            description: String::new(),
            checkpoint: None,
            frame_size: dw_data::FrameSize { height: 64, width: 128 },
            context: ContextLimits { min: 1, max: 64, default: 10 },
            max_frames: 640,
            max_branches: 8,
            stochastic: false,
            needs_world: true,
            supports_drive_itself: true,
            attention: None,
        }]
    }

    fn straight(n: usize, v: f64) -> String {
        let pts: Vec<String> = (1..=n).map(|k| format!("{{\"x\":{},\"y\":0}}", v * k as f64 / 10.0)).collect();
        format!("[{}]", pts.join(","))
    }

    fn rollout(extra: &str) -> Result<ValidRollout, ProtocolError> {
        let msg = format!("{{\"type\":\"rollout\",\"id\":\"r\",\"scene\":\"w0-c0\",\"frames\":5,\"paths\":[{{\"points\":{}}}]{extra}}}", straight(5, 10.0));
        match parse_client_message(&msg, &Limits::default())? {
            ClientMessage::Rollout(p) => validate_rollout(*p, &Limits::default(), &gt_info()),
            m => panic!("{m:?}"),
        }
    }

    #[test]
    fn a_good_rollout_validates_with_defaults() {
        let r = rollout("").unwrap();
        assert_eq!((r.context_frames, r.frames, r.branches.len(), r.ground_truth), (10, 5, 1, true));
        assert_eq!(r.branches[0].name(), "path 1");
    }

    #[test]
    fn errors_name_the_field() {
        let e = rollout(",\"bogus\":1").unwrap_err();
        assert!(e.message.contains("unknown field `bogus`"), "{e}");
        let e = rollout(",\"sampling\":{\"temperature\":1,\"top_q\":2}").unwrap_err();
        assert_eq!(e.at.as_deref(), Some("sampling.top_q"), "{e}");
        let e = rollout(",\"sampling\":{\"guidance\":11}").unwrap_err();
        assert_eq!(e.at.as_deref(), Some("sampling.guidance"), "{e}");
        assert_eq!(rollout(",\"sampling\":{\"guidance\":2.5}").unwrap().sampling.guidance, 2.5);
        let e = parse_client_message("{\"type\":\"rollout\",\"id\":\"r\",\"scene\":\"w0-c0\",\"frames\":1,\"paths\":[{\"points\":[{\"x\":null,\"y\":0}]}]}", &Limits::default()).unwrap_err();
        assert_eq!(e.at.as_deref(), Some("paths[0].points[0].x"), "{e}");
        let e = parse_client_message("{\"type\":\"rollout\",\"x\":NaN}", &Limits::default()).unwrap_err();
        assert_eq!(e.code, ErrorCode::BadJson);
        assert!(e.message.contains("NaN"), "{e}");
        let e = rollout(",\"frames\":641").unwrap_err();
        assert!(e.message.contains("duplicate field") || e.at.as_deref() == Some("frames"), "{e}");
    }

    #[test]
    fn speed_and_count_limits_give_the_point_index() {
        let l = Limits::default();
        let mut pts: Vec<EgoPoint> = (1..=10).map(|k| EgoPoint { x: k as f64, y: 0.0, yaw: None }).collect();
        assert!(check_path(0, &pts, 10, &l).is_ok());
        pts[6].x = 100.0;
        let e = check_path(2, &pts, 10, &l).unwrap_err();
        assert_eq!(e.at.as_deref(), Some("paths[2].points[6]"), "{e}");
        assert!(check_path(0, &pts[..3], 10, &l).unwrap_err().message.contains("3 points for 10 frames"));
        pts[6].x = f64::NAN;
        assert!(check_path(0, &pts, 10, &l).unwrap_err().message.contains("not finite"));
    }

    #[test]
    fn ego_points_become_world_poses_facing_along_the_path() {
        let last = Pose::new(10.0, 5.0, std::f64::consts::FRAC_PI_2);
        let pts = [EgoPoint { x: 1.0, y: 0.0, yaw: None }, EgoPoint { x: 2.0, y: 0.0, yaw: None }, EgoPoint { x: 2.0, y: 0.0, yaw: None }];
        let w = ego_to_world(&last, &pts);
        assert!((w[0].x - 10.0).abs() < 1e-9 && (w[0].y - 6.0).abs() < 1e-9);
        assert!((w[1].y - 7.0).abs() < 1e-9);
        for p in &w {
            assert!((p.yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-9, "{p:?}");
        }
        let back = world_to_ego(&last, &w);
        assert!((back[1].x - 2.0).abs() < 1e-9 && back[1].y.abs() < 1e-9);
    }

    #[test]
    fn frame_messages_round_trip() {
        let h = FrameHeader {
            kind: "frame".into(),
            id: "a".into(),
            rollout: "r".into(),
            index: 3,
            branch: 1,
            layer: "truth".into(),
            pose: Pose::new(1.0, 2.0, 0.5),
            ego: EgoPoint { x: 1.0, y: 0.0, yaw: Some(0.0) },
            pose_source: super::super::generator::PoseSource::Given,
            ms: 1.5,
            mse: Some(0.0),
            psnr_db: None,
            on_road: Some(true),
            collision: None,
            parts: vec![FramePart { name: "image".into(), mime: "image/png".into(), bytes: 3, kind: None, layer: None, head: None, max: None }],
        };
        let bytes = encode_frame(&h, &[&[1, 2, 3]]);
        let (back, parts) = decode_frame(&bytes).unwrap();
        assert_eq!(back, h);
        assert_eq!(parts, vec![&[1u8, 2, 3][..]]);
        assert_eq!(psnr_db(0.0), None);
        assert!((psnr_db(255.0 * 255.0).unwrap()).abs() < 1e-12);
    }
}
