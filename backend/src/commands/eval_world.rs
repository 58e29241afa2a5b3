//! `drivingworld eval world`: what the world model does with held-out contexts of the
//! bundled world, measured against the world itself.
//!
//! - Controllability: for each context and path (straight, curves, lane change, stop) the
//!   model's future beside the TRUE future the world renders along the same path; PSNR and
//!   SSIM per horizon.
//! - Path following: the ego-motion estimator reads the path each generated video drives;
//!   its distance from the requested path at 1, 2, 3 s, next to the same estimate on the
//!   true frames (the estimator's own error under identical conditions) and on the true
//!   frames passed through the tokenizer (the floor of any world model on this tokenizer).
//! - Planning (paper Table 2): the model drives itself; L2 of its predicted poses to the
//!   logged drive at 1, 2, 3 s and the share of rollouts whose path hits a vehicle.
//!
//! The model and the ground truth run through the explorer's generators, so the numbers
//! are about exactly what users see.

use super::batches::images_tensor;
use crate::cli::EvalWorldArgs;
use crate::progress::Progress;
use crate::server::generator::{BranchFrame, BranchSpec, CancelToken, Context, Generator, RolloutRequest, Sampling};
use crate::server::protocol::{ego_to_world, mse};
use crate::server::scenes::{SceneCatalog, SceneId};
use crate::server::{load_model_generator, paths, GroundTruth};
use anyhow::{bail, ensure, Context as _, Result};
use candle_core::{DType, Device, D};
use dw_pipeline::{FrameTokens, Pipeline, PoseTokens};
use dw_data::clip::wrap_angle;
use dw_data::Pose;
use dw_motion::MotionNet;
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;

/// The path kind that replays the drive the clip recorded (the data policy's own path, so
/// in distribution, as the paper's evaluation on logged poses), beside the presets.
pub const RECORDED: &str = "recorded";

/// Horizons of the path errors, frames at 10 Hz (1 s, 2 s, 3 s).
const HORIZONS: [usize; 3] = [10, 20, 30];

/// Per-horizon means, accumulated.
#[derive(Debug, Default, Clone)]
struct Curve {
    sum: Vec<f64>,
    count: Vec<usize>,
}

impl Curve {
    fn add(&mut self, k: usize, v: f64) {
        if self.sum.len() <= k {
            self.sum.resize(k + 1, 0.0);
            self.count.resize(k + 1, 0);
        }
        self.sum[k] += v;
        self.count[k] += 1;
    }

    fn means(&self) -> Vec<f64> {
        self.sum.iter().zip(&self.count).map(|(s, &c)| s / c.max(1) as f64).collect()
    }

    fn mean(&self) -> f64 {
        let n: usize = self.count.iter().sum();
        self.sum.iter().sum::<f64>() / n.max(1) as f64
    }
}

/// Controllability and path following of one path kind.
#[derive(Debug, Serialize, Deserialize)]
pub struct PathReport {
    pub rollouts: usize,
    /// Mean PSNR (dB) of generated vs true frames over all horizons.
    pub psnr: f64,
    pub ssim: f64,
    /// Per future frame 1..N.
    pub psnr_per_frame: Vec<f64>,
    pub ssim_per_frame: Vec<f64>,
    /// Requested vs estimated-from-generated path, metres, at 1/2/3 s.
    pub path_error_m: BTreeMap<String, f64>,
    /// The same in heading, degrees: how much of the error is steering (a speed error
    /// moves the position, not the heading).
    pub heading_error_deg: BTreeMap<String, f64>,
    /// How much of the requested turn (heading change since the last context frame) the
    /// estimator reads in the generated frames, at 1/2/3 s, over the rollouts whose path
    /// turns by more than 2 degrees by then: 1 follows the curve, below 1 under-steers,
    /// negative turns the other way. Empty for paths that do not turn.
    pub turn_ratio: BTreeMap<String, f64>,
    /// The same read from the tokenized true frames: what a perfect world model reaches.
    pub tokenizer_turn_ratio: BTreeMap<String, f64>,
    /// Requested vs estimated-from-TRUE-frames path: the estimator's own floor.
    pub estimator_error_m: BTreeMap<String, f64>,
    pub estimator_heading_error_deg: BTreeMap<String, f64>,
    /// PSNR (dB) of the true future through the tokenizer (encoded, decoded as a rollout
    /// decodes) against the true future: the reference for `psnr` on this tokenizer.
    pub tokenizer_psnr: f64,
    /// Requested vs estimated-from-the-tokenized-true-frames path: the floor of
    /// `path_error_m` for a perfect world model on this tokenizer.
    pub tokenizer_error_m: BTreeMap<String, f64>,
    pub tokenizer_heading_error_deg: BTreeMap<String, f64>,
    /// Pose reading in likelihood terms (no sampling, no estimator): see [`PoseLikelihood`].
    pub pose_likelihood: PoseLikelihood,
}

/// Teacher-forced NLL of this path's true future frames after the context, in nats per
/// image token, with this path's pose tokens and with each other path's.
#[derive(Debug, Serialize, Deserialize)]
pub struct PoseLikelihood {
    /// Future frames scored per context (what the model's window leaves after it, and at
    /// most the shortest path's future): the fewest in any context.
    pub frames: usize,
    pub nll_own_poses: f64,
    /// None when only one path is evaluated.
    pub nll_other_poses: Option<f64>,
    /// Share of (context, other path) pairs where the own poses made the frames likelier
    /// (a tie counts half); 0.5 is a model that ignores its poses.
    pub own_preferred: Option<f64>,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct PlanningReport {
    pub rollouts: usize,
    /// L2 of predicted to logged poses, metres, at 1/2/3 s.
    pub l2_m: BTreeMap<String, f64>,
    /// Share of rollouts whose predicted path touches a vehicle (world collision query).
    pub collision_rate: f64,
    /// The same for the logged drives over the same horizon (the data policy's rate).
    pub logged_collision_rate: f64,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct WorldReport {
    pub generator: String,
    pub checkpoint: Option<String>,
    pub split: String,
    pub clips: usize,
    pub context_frames: usize,
    pub frames: usize,
    pub seed: u64,
    pub sampling: Sampling,
    pub paths: BTreeMap<String, PathReport>,
    /// Mean over the paths rolled out: all of them, or without --controllability only those
    /// that reach --frames (so not comparable with a full run's).
    pub psnr: f64,
    /// None without --controllability.
    pub ssim: Option<f64>,
    /// FID of the generated frames against the true frames along the same paths, over the
    /// rollouts that reach --frames (a recorded drive may end sooner).
    pub fid: Option<f64>,
    /// FVD of the generated against the true clips, the same rollouts (None below 9 frames).
    pub fvd: Option<f64>,
    /// FVD of the first 10 / 25 / 40 frames (the horizons the rollouts reach).
    pub fvd_at: BTreeMap<String, f64>,
    /// The same three for the tokenizer's reconstructions of the true futures: the floor,
    /// where a perfect world model on this tokenizer would land (the sets are small, so
    /// neither is near 0).
    pub tokenizer_fid: Option<f64>,
    pub tokenizer_fvd: Option<f64>,
    pub tokenizer_fvd_at: BTreeMap<String, f64>,
    pub planning: Option<PlanningReport>,
}

fn horizon_map(curve: &Curve) -> BTreeMap<String, f64> {
    let m = curve.means();
    HORIZONS.iter().filter(|&&h| h <= m.len()).map(|&h| (format!("{:.0}s", h as f64 / 10.0), m[h - 1])).collect()
}

/// PSNR (dB, peak 255) of two 8-bit images, finite for identical ones.
pub fn psnr_u8(a: &RgbImage, b: &RgbImage) -> f64 {
    10.0 * (255.0f64 * 255.0 / mse(a, b).max(1e-10)).log10()
}

/// FID of all frames and FVD of the clips (None when clips are shorter than the 9 frames
/// the I3D needs) of `a` against `b`, each at least 2 clips.
pub(crate) fn fid_fvd(a: &[Vec<RgbImage>], b: &[Vec<RgbImage>]) -> Result<(f64, Option<f64>)> {
    let s = distribution_scores(b, &[a], &[], true)?.pop().context("one set scored")?;
    Ok((s.fid.context("FID was asked for")?, s.fvd))
}

/// FID and FVD of a set of rollouts against the true futures.
#[derive(Debug, Clone)]
pub(crate) struct DistributionScores {
    /// None when only FVD was asked for.
    pub fid: Option<f64>,
    /// FVD of the whole clips (None below the I3D's 9 frames).
    pub fvd: Option<f64>,
    /// FVD of the first h frames, for each of `horizons` the clips reach.
    pub fvd_at: BTreeMap<String, f64>,
}

/// Scores of each of `sets` against `truth` (at least 2 clips each; clips of one set may
/// differ in length only when no horizon is asked for), FID only `with_fid`. The networks
/// load once and the truth's features are taken once, however many sets are compared.
pub(crate) fn distribution_scores(truth: &[Vec<RgbImage>], sets: &[&[Vec<RgbImage>]], horizons: &[usize], with_fid: bool) -> Result<Vec<DistributionScores>> {
    let opts = dw_metrics::EvalOptions::default();
    let nets = opts.paths()?;
    let frames = |clips: &[Vec<RgbImage>]| clips.iter().flatten().cloned().collect::<Vec<_>>();
    let n_frames: usize = std::iter::once(truth).chain(sets.iter().copied()).map(|c| c.iter().map(Vec::len).sum::<usize>()).sum();
    let truth_key = set_key(truth);
    let mut fids = vec![None; sets.len()];
    if with_fid {
        let bar = Progress::new(n_frames as u64, "frames (FID)");
        let inception = dw_metrics::inception::InceptionV3::load(&nets.inception, &opts.device)?;
        let reference = truth_features(truth, truth_key, None, FeatureNet::Inception, &bar, || Ok(inception.features(&frames(truth), opts.batch, &mut ticker(&bar))?))?;
        for (set, out) in sets.iter().zip(&mut fids) {
            *out = Some(dw_metrics::frechet_distance_of(&inception.features(&frames(set), opts.batch, &mut ticker(&bar))?, &reference)?);
        }
        bar.finish();
    }

    let shortest = std::iter::once(truth).chain(sets.iter().copied()).flatten().map(Vec::len).min().unwrap_or(0);
    let longest = truth.iter().map(Vec::len).max().unwrap_or(0);
    let lengths = fvd_lengths(shortest, longest, horizons);
    let heads = |clips: &[Vec<RgbImage>], h: Option<usize>| clips.iter().map(|c| c[..h.unwrap_or(c.len())].to_vec()).collect::<Vec<_>>();
    let mut fvds: Vec<BTreeMap<Option<usize>, f64>> = vec![BTreeMap::new(); sets.len()];
    if !lengths.is_empty() {
        let n_clips = lengths.len() * (truth.len() + sets.iter().map(|s| s.len()).sum::<usize>());
        let bar = Progress::new(n_clips as u64, "clips (FVD)");
        let i3d = dw_metrics::i3d::I3d::load(&nets.i3d, &opts.device)?;
        for &h in &lengths {
            let reference = truth_features(truth, truth_key, h, FeatureNet::I3d, &bar, || Ok(i3d.features(&heads(truth, h), opts.batch, &mut ticker(&bar))?))?;
            for (set, out) in sets.iter().zip(&mut fvds) {
                out.insert(h, dw_metrics::frechet_distance_of(&i3d.features(&heads(set, h), opts.batch, &mut ticker(&bar))?, &reference)?);
            }
        }
        bar.finish();
    }
    Ok(fids
        .into_iter()
        .zip(fvds)
        .map(|(fid, fvd)| {
            let fvd_at = horizons.iter().filter_map(|&h| Some((h.to_string(), *fvd.get(&horizon_length(h, shortest, longest)?)?))).collect();
            DistributionScores { fid, fvd: fvd.get(&None).copied(), fvd_at }
        })
        .collect())
}

/// The clip lengths FVD is taken at: None for whole clips (when all reach the I3D's 9
/// frames), then each horizon that needs a cut of its own (see [`horizon_length`]).
fn fvd_lengths(shortest: usize, longest: usize, horizons: &[usize]) -> Vec<Option<usize>> {
    let whole = (shortest >= 9).then_some(None);
    whole.into_iter().chain(horizons.iter().filter_map(|&h| horizon_length(h, shortest, longest)).filter(Option::is_some)).collect()
}

/// Which FVD gives horizon `h`: the whole clips' (None) when all clips are `h` frames
/// long, the first `h` frames' when every clip reaches it, else none (I3D needs 9 frames).
fn horizon_length(h: usize, shortest: usize, longest: usize) -> Option<Option<usize>> {
    match h {
        _ if h < 9 || h > shortest => None,
        _ if h == longest => Some(None),
        _ => Some(Some(h)),
    }
}

/// The network whose features a cached true set holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum FeatureNet {
    Inception,
    I3d,
}

/// Features of a true set, kept for the life of the process: `eval all` scores the model
/// and then every ablation variant against the same true futures, so each variant's FVD
/// pass extracts only its own rollouts' features. `key` is the set's [`set_key`]; a cached
/// set moves `bar` on by what it would have counted (frames for FID, clips for FVD).
fn truth_features(truth: &[Vec<RgbImage>], key: u64, length: Option<usize>, net: FeatureNet, bar: &Progress, compute: impl FnOnce() -> Result<dw_metrics::Features>) -> Result<dw_metrics::Features> {
    static CACHE: std::sync::Mutex<BTreeMap<(u64, Option<usize>, FeatureNet), dw_metrics::Features>> = std::sync::Mutex::new(BTreeMap::new());
    let key = (key, length, net);
    if let Some(f) = CACHE.lock().map_err(|_| anyhow::anyhow!("feature cache poisoned"))?.get(&key) {
        bar.inc(match net {
            FeatureNet::Inception => truth.iter().map(Vec::len).sum::<usize>(),
            FeatureNet::I3d => truth.len(),
        } as u64);
        return Ok(f.clone());
    }
    let f = compute()?;
    CACHE.lock().map_err(|_| anyhow::anyhow!("feature cache poisoned"))?.insert(key, f.clone());
    Ok(f)
}

/// A hash of a set of clips' frames (sizes, pixels and clip lengths).
fn set_key(clips: &[Vec<RgbImage>]) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    for f in clips.iter().flatten() {
        (f.width(), f.height(), f.as_raw()).hash(&mut h);
    }
    clips.iter().map(Vec::len).collect::<Vec<_>>().hash(&mut h);
    h.finish()
}

/// A metric's `progress(done, total)` callback that moves `bar` on by what is new.
fn ticker(bar: &Progress) -> impl FnMut(usize, usize) + '_ {
    let mut seen = 0;
    move |done, _| {
        bar.inc(done.saturating_sub(seen) as u64);
        seen = seen.max(done);
    }
}

/// Image-token NLLs of one path kind's true futures, under its own and the other paths' poses.
#[derive(Debug, Default)]
struct NllSamples {
    own: Vec<f64>,
    others: Vec<f64>,
    /// One per (context, other path): 1 when the own poses made the frames likelier, 0.5
    /// for a tie, else 0.
    preferred: Vec<f64>,
    /// Fewest future frames scored in a context.
    frames: Option<usize>,
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Teacher-forced NLL (nats per image token) of each path's TRUE future frames (their codes,
/// `futures[own]`) after the context, under each path's pose tokens: `out[own][given]`. The
/// frames are the same in a row and only the pose tokens change, so a model that reads its
/// poses finds them likeliest under their own path's poses (the diagonal). Scores as many
/// future frames as the model's window leaves after the context (and the shortest future
/// has); returns that number with the matrix.
fn pose_likelihoods(p: &Pipeline, ctx: &Context, futures: &[Vec<Vec<u32>>], poses: &[Vec<PoseTokens>]) -> Result<(usize, Vec<Vec<f64>>)> {
    let cfg = p.world_config();
    let context = p.tokenize_context(&ctx.frames, &ctx.poses)?;
    let k = context.len();
    let n_future = (cfg.context_frames + 1).saturating_sub(k).min(futures.iter().map(|f| f.len()).min().unwrap_or(0));
    ensure!(n_future >= 1, "no future frame fits the model's {} frames after a {k}-frame context", cfg.context_frames + 1);
    let mut out = Vec::with_capacity(futures.len());
    for future in futures {
        let seqs: Vec<Vec<FrameTokens>> = poses
            .iter()
            .map(|given| context.iter().cloned().chain((0..n_future).map(|t| FrameTokens { pose: given[t], image: future[t].clone() })).collect())
            .collect();
        let tokens = dw_worldmodel::tokens::tokens_from_frames(cfg, &seqs, &Device::Cpu)?; // (P, k + n_future, S)
        // Logit row j predicts frame j + 1: the future frames are rows k - 1 ..
        let logits = p.world().logits(&tokens)?.image.narrow(1, k - 1, n_future)?; // (P, F, n, V)
        let targets = tokens.narrow(1, k, n_future)?.narrow(2, 2, cfg.image_tokens())?.contiguous()?; // (P, F, n)
        let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?.gather(&targets.unsqueeze(D::Minus1)?, D::Minus1)?;
        let row = logp.squeeze(D::Minus1)?.mean((1, 2))?.neg()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        out.push(row);
    }
    Ok((n_future, out))
}

/// Runs one rollout to the end, collecting every branch's frames.
pub(crate) fn collect(generator: &dyn Generator, req: &RolloutRequest) -> Result<Vec<Vec<BranchFrame>>> {
    let mut stream = generator.start(req)?;
    let mut out: Vec<Vec<BranchFrame>> = vec![Vec::new(); req.branches.len()];
    while let Some(step) = stream.next_frame()? {
        for (b, f) in step.into_iter().enumerate() {
            out[b].push(f);
        }
    }
    Ok(out)
}

fn distance(p: &Pose, q: &Pose) -> f64 {
    (p.x - q.x).hypot(p.y - q.y)
}

/// How far an estimated path is from the requested one at each horizon.
#[derive(Default)]
struct Following {
    /// Metres.
    position: Curve,
    /// Degrees, wrapped to [0, 180].
    heading: Curve,
    /// Estimated turn in the direction of the requested one, and the requested turn's
    /// size, radians, for requested turns above `MIN_TURN_RAD`.
    turned: Curve,
    requested_turn: Curve,
}

/// Turns smaller than this (2 degrees) are left out of the turn ratio.
const MIN_TURN_RAD: f64 = 0.035;

/// `turned / requested_turn` per horizon (see [`PathReport::turn_ratio`]).
fn turn_ratio(f: &Following) -> BTreeMap<String, f64> {
    let (turned, requested) = (horizon_map(&f.turned), horizon_map(&f.requested_turn));
    turned.into_iter().filter_map(|(h, t)| requested.get(&h).filter(|r| **r > 0.0).map(|r| (h, t / r))).collect()
}

/// The angle between two headings (radians), in degrees from 0 to 180.
fn heading_error_deg(a: f64, b: f64) -> f64 {
    let d = a - b;
    d.sin().atan2(d.cos()).abs().to_degrees()
}

/// Errors of the path the estimator reads from `frames` (after the last context frame)
/// against `requested`, at each horizon.
fn followed_error(motion: &MotionNet, last_frame: &RgbImage, last: Pose, frames: &[&RgbImage], requested: &[Pose], out: &mut Following) -> Result<()> {
    let mut seq: Vec<RgbImage> = Vec::with_capacity(frames.len() + 1);
    seq.push(last_frame.clone());
    seq.extend(frames.iter().map(|f| (*f).clone()));
    let est = dw_motion::integrate(last, &motion.estimate(&seq)?);
    for &h in &HORIZONS {
        if h <= est.len() && h <= requested.len() {
            let (e, r) = (&est[h - 1], &requested[h - 1]);
            out.position.add(h - 1, distance(e, r));
            out.heading.add(h - 1, heading_error_deg(e.yaw, r.yaw));
            let want = wrap_angle(r.yaw - last.yaw);
            if want.abs() > MIN_TURN_RAD {
                out.turned.add(h - 1, wrap_angle(e.yaw - last.yaw) * want.signum());
                out.requested_turn.add(h - 1, want.abs());
            }
        }
    }
    Ok(())
}

pub fn run(a: EvalWorldArgs) -> Result<()> {
    let report = evaluate(&a)?;
    if a.json {
        super::print_json(&report)
    } else {
        print_report(&report);
        Ok(())
    }
}

/// Prefix lengths of the FVD-over-horizon numbers (paper Table 3: 10, 25, 40 frames).
pub const FVD_HORIZONS: [usize; 3] = [10, 25, 40];

/// Everything `eval world` measures, as a report.
pub fn evaluate(a: &EvalWorldArgs) -> Result<WorldReport> {
    let model = load_model_generator(a.checkpoint.as_deref(), a.frames.max(1))?;
    let info = model.info();
    let camera = dw_world::Camera { supersample: a.supersample, ..dw_world::Camera::with_size(info.frame_size.height, info.frame_size.width) };
    let truth = GroundTruth::new(camera.clone(), a.frames.max(1))?;
    let motion = MotionNet::load(&a.motion, &Device::Cpu).with_context(|| format!("--motion {} (train one with `train motion`)", a.motion.display()))?;
    ensure!(
        motion.config().image_height == info.frame_size.height as usize && motion.config().image_width == info.frame_size.width as usize,
        "the motion estimator takes {}x{} frames but the model makes {}x{}",
        motion.config().image_height,
        motion.config().image_width,
        info.frame_size.height,
        info.frame_size.width
    );
    ensure!(a.frames >= 1 && a.frames <= info.max_frames, "--frames must be in 1..={}", info.max_frames);
    ensure!(a.context >= info.context.min && a.context <= info.context.max, "--context must be in {}..={}", info.context.min, info.context.max);
    let mut kinds: Vec<String> = Vec::new();
    for k in a.paths.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()) {
        if !kinds.contains(&k) {
            kinds.push(k);
        }
    }
    ensure!(!kinds.is_empty(), "--paths names no path");
    ensure!(a.controllability || a.planning || a.distribution, "--controllability, --planning and --distribution are all false: nothing to measure");
    for k in kinds.iter().filter(|k| *k != RECORDED) {
        paths::preset(k, 1.0, 1).map_err(|e| anyhow::anyhow!("{e}, or `{RECORDED}`"))?;
    }
    let catalog = SceneCatalog::new(Some(&a.data), camera)?;
    if let Some(e) = dw_worldmodel::guidance_error(a.guidance) {
        bail!("--{e}");
    }
    let sampling = a.sampling.with_guidance(a.guidance)?;
    let clips = a.clips.min(super::train::open_split(&a.data, &a.split)?.len());
    if clips == 0 {
        bail!("{}: split `{}` has no clips", a.data.display(), a.split);
    }
    let bar = Progress::new(clips as u64, "contexts");
    let (mut psnr, mut ssim, mut recon_psnr) = (BTreeMap::<String, Curve>::new(), BTreeMap::<String, Curve>::new(), BTreeMap::<String, Curve>::new());
    let (mut follow, mut floor, mut recon_floor) = (BTreeMap::<String, Following>::new(), BTreeMap::<String, Following>::new(), BTreeMap::<String, Following>::new());
    let mut counts = BTreeMap::<String, usize>::new();
    let mut nll = BTreeMap::<String, NllSamples>::new();
    // Every generated and true rollout, for FID (frames) and FVD (clips).
    let (mut gen_clips, mut true_clips, mut recon_clips): (Vec<Vec<RgbImage>>, Vec<Vec<RgbImage>>, Vec<Vec<RgbImage>>) = (Vec::new(), Vec::new(), Vec::new());
    let (mut l2, mut plans, mut hits, mut logged_drives, mut logged_hits) = (Curve::default(), 0usize, 0usize, 0usize, 0usize);
    for c in 0..clips {
        let id = SceneId::Data { split: a.split.clone(), index: c };
        let ctx: Arc<Context> = catalog.context(&id, a.context, info.frame_size)?;
        let Some(world) = ctx.world.clone() else { bail!("clip {c} of split {} is not from the bundled world (no world seed)", a.split) };
        let last = ctx.last_pose();
        let speed = paths::default_speed(&ctx.poses, ctx.fps);
        // The presets run `frames` frames in one batched call; the recorded drive runs as far
        // as the clip goes (its own call when that is shorter).
        let mut groups: Vec<(usize, Vec<BranchSpec>)> = vec![(a.frames, Vec::new())];
        for k in &kinds {
            match k.as_str() {
                RECORDED => {
                    let logged = ctx.recorded_future.as_deref().unwrap_or_default();
                    let n = logged.len().min(a.frames);
                    ensure!(n >= 1, "clip {c} of split {} has no recorded future after {} context frames", a.split, a.context);
                    let spec = BranchSpec::Path { name: k.clone(), poses: logged[..n].to_vec() };
                    match n == a.frames {
                        true => groups[0].1.push(spec),
                        // Shorter than the others, so only controllability scores it.
                        false if a.controllability => groups.push((n, vec![spec])),
                        false => {}
                    }
                }
                _ => groups[0].1.push(BranchSpec::Path { name: k.clone(), poses: ego_to_world(&last, &paths::preset(k, speed, a.frames)?) }),
            }
        }
        let req = |branches: Vec<BranchSpec>, frames: usize, seed: u64| RolloutRequest {
            context: ctx.clone(),
            branches,
            frames,
            sampling,
            seed,
            attention: false,
            attention_map: None,
            cancel: CancelToken::new(),
        };
        let seed = a.seed.wrapping_add(c as u64);
        let last_frame = ctx.frames.last().context("empty context")?;
        let (mut future_codes, mut path_poses, mut names) = (Vec::new(), Vec::new(), Vec::new());
        let mut runs = Vec::new();
        for (frames, branches) in groups.into_iter().filter(|(_, b)| !b.is_empty()) {
            let generated = collect(&model, &req(branches.clone(), frames, seed))?;
            let true_frames = collect(&truth, &req(branches.clone(), frames, seed))?;
            runs.extend(branches.into_iter().zip(generated.into_iter().zip(true_frames)));
        }
        for (spec, (generated, true_frames)) in &runs {
            let BranchSpec::Path { name, poses } = spec else { continue };
            names.push(name.clone());
            *counts.entry(name.clone()).or_default() += 1;
            let (gen, tru): (Vec<&RgbImage>, Vec<&RgbImage>) = (generated.iter().map(|f| &f.image).collect(), true_frames.iter().map(|f| &f.image).collect());
            for (k, (g, t)) in gen.iter().zip(&tru).enumerate() {
                psnr.entry(name.clone()).or_default().add(k, psnr_u8(g, t));
            }
            // FID / FVD compare rollouts of one length (the recorded drive may be shorter).
            let scored_set = a.distribution && gen.len() == a.frames;
            if scored_set {
                gen_clips.push(gen.iter().map(|f| (*f).clone()).collect());
                true_clips.push(tru.iter().map(|f| (*f).clone()).collect());
            }
            if !a.controllability && !(scored_set && a.floor) {
                continue;
            }
            // The same future through the tokenizer, with the context ahead of it as in a rollout.
            let clip: Vec<RgbImage> = ctx.frames.iter().cloned().chain(tru.iter().map(|f| (*f).clone())).collect();
            let codes = model.pipeline().encode_frames(&clip)?;
            let mut recon = model.pipeline().decode_frames(&codes)?;
            let recon_future = recon.split_off(ctx.frames.len());
            if scored_set && a.floor {
                recon_clips.push(recon_future.clone());
            }
            if !a.controllability {
                continue;
            }
            for (k, (g, t)) in gen.iter().zip(&tru).enumerate() {
                let v = dw_tokenizer::ssim(&images_tensor(&[g], &Device::Cpu)?, &images_tensor(&[t], &Device::Cpu)?, 11, 1.5)?.to_scalar::<f32>()? as f64;
                ssim.entry(name.clone()).or_default().add(k, v);
            }
            // Decoded video is read from the decoded last context frame, so the first step
            // does not cross from rendered to decoded frames.
            let decoded_last = recon.last().context("empty context")?;
            for (k, (r, t)) in recon_future.iter().zip(&tru).enumerate() {
                recon_psnr.entry(name.clone()).or_default().add(k, psnr_u8(r, t));
            }
            followed_error(&motion, decoded_last, last, &recon_future.iter().collect::<Vec<_>>(), poses, recon_floor.entry(name.clone()).or_default())?;
            followed_error(&motion, decoded_last, last, &gen, poses, follow.entry(name.clone()).or_default())?;
            followed_error(&motion, last_frame, last, &tru, poses, floor.entry(name.clone()).or_default())?;
            future_codes.push(codes[ctx.frames.len()..].to_vec());
            path_poses.push(model.pipeline().path_tokens(last, poses)?.tokens);
        }
        if a.controllability {
            let (scored, matrix) = pose_likelihoods(model.pipeline(), &ctx, &future_codes, &path_poses)?;
            for (own, row) in matrix.into_iter().enumerate() {
                let entry = nll.entry(names[own].clone()).or_default();
                entry.own.push(row[own]);
                entry.frames = Some(entry.frames.map_or(scored, |f| f.min(scored)));
                for (_, &v) in row.iter().enumerate().filter(|&(given, _)| given != own) {
                    entry.others.push(v);
                    entry.preferred.push(if row[own] < v { 1.0 } else if row[own] == v { 0.5 } else { 0.0 });
                }
            }
        }
        if a.planning && info.supports_drive_itself {
            let out = collect(&model, &req(vec![BranchSpec::DriveItself { name: "drive".into() }], a.frames, seed))?;
            let predicted: Vec<Pose> = out[0].iter().map(|f| f.pose).collect();
            if let Some(logged) = &ctx.recorded_future {
                for &h in &HORIZONS {
                    if h <= predicted.len() && h <= logged.len() {
                        l2.add(h - 1, distance(&predicted[h - 1], &logged[h - 1]));
                    }
                }
                let hit = |poses: &[Pose]| poses.iter().enumerate().any(|(k, p)| world.collision(p, ctx.future_time(k)).is_some());
                logged_hits += hit(&logged[..logged.len().min(a.frames)]) as usize;
                logged_drives += 1;
            }
            plans += 1;
            hits += predicted.iter().enumerate().any(|(k, p)| world.collision(p, ctx.future_time(k)).is_some()) as usize;
        }
        bar.inc(1);
    }
    bar.finish();
    ensure!(a.controllability || !psnr.is_empty() || plans > 0, "no path reaches --frames {}: without --controllability only those are rolled out", a.frames);
    // The tokenizer's reconstructions are the floor: what a perfect world model would score.
    let (model_scores, floor_scores) = match a.distribution && gen_clips.len() >= 2 {
        true => {
            let sets: Vec<&[Vec<RgbImage>]> = if a.floor { vec![&gen_clips, &recon_clips] } else { vec![&gen_clips] };
            let mut s = distribution_scores(&true_clips, &sets, &FVD_HORIZONS, a.fid)?.into_iter();
            (s.next(), s.next())
        }
        false => (None, None),
    };
    let mut paths_out = BTreeMap::new();
    for k in kinds.iter().filter(|_| a.controllability) {
        let (p, s) = (&psnr[k], &ssim[k]);
        paths_out.insert(
            k.clone(),
            PathReport {
                rollouts: counts[k],
                psnr: p.mean(),
                ssim: s.mean(),
                psnr_per_frame: p.means(),
                ssim_per_frame: s.means(),
                path_error_m: horizon_map(&follow[k].position),
                heading_error_deg: horizon_map(&follow[k].heading),
                turn_ratio: turn_ratio(&follow[k]),
                tokenizer_turn_ratio: turn_ratio(&recon_floor[k]),
                estimator_error_m: horizon_map(&floor[k].position),
                estimator_heading_error_deg: horizon_map(&floor[k].heading),
                tokenizer_psnr: recon_psnr[k].mean(),
                tokenizer_error_m: horizon_map(&recon_floor[k].position),
                tokenizer_heading_error_deg: horizon_map(&recon_floor[k].heading),
                pose_likelihood: PoseLikelihood {
                    frames: nll[k].frames.unwrap_or(0),
                    nll_own_poses: mean(&nll[k].own),
                    nll_other_poses: (!nll[k].others.is_empty()).then(|| mean(&nll[k].others)),
                    own_preferred: (!nll[k].preferred.is_empty()).then(|| mean(&nll[k].preferred)),
                },
            },
        );
    }
    // Means over the paths rolled out (without controllability, those that reach --frames).
    let n = psnr.len().max(1) as f64;
    let ssim_mean = a.controllability.then(|| ssim.values().map(Curve::mean).sum::<f64>() / n);
    let report = WorldReport {
        generator: info.id.clone(),
        checkpoint: info.checkpoint.clone(),
        split: a.split.clone(),
        clips,
        context_frames: a.context,
        frames: a.frames,
        seed: a.seed,
        sampling,
        psnr: psnr.values().map(Curve::mean).sum::<f64>() / n,
        ssim: ssim_mean,
        paths: paths_out,
        fid: model_scores.as_ref().and_then(|s| s.fid),
        fvd: model_scores.as_ref().and_then(|s| s.fvd),
        fvd_at: model_scores.map(|s| s.fvd_at).unwrap_or_default(),
        tokenizer_fid: floor_scores.as_ref().and_then(|s| s.fid),
        tokenizer_fvd: floor_scores.as_ref().and_then(|s| s.fvd),
        tokenizer_fvd_at: floor_scores.map(|s| s.fvd_at).unwrap_or_default(),
        planning: (plans > 0).then(|| PlanningReport {
            rollouts: plans,
            l2_m: horizon_map(&l2),
            collision_rate: hits as f64 / plans as f64,
            logged_collision_rate: logged_hits as f64 / logged_drives.max(1) as f64,
        }),
    };
    Ok(report)
}

fn print_report(r: &WorldReport) {
    println!(
        "{} ({}) on {} clips of `{}`, context {} frames, {} future frames, seed {}:",
        r.generator,
        r.checkpoint.as_deref().unwrap_or("no checkpoint"),
        r.clips,
        r.split,
        r.context_frames,
        r.frames,
        r.seed
    );
    if r.paths.is_empty() {
        println!("  (no controllability scores: --controllability false)");
    } else {
        println!("  path       PSNR dB [tokenizer]  SSIM   path error vs requested (m) [estimator on true frames | on tokenized true frames]");
    }
    for (k, p) in &r.paths {
        let at = |m: &BTreeMap<String, f64>, h: &str| m.get(h).copied().unwrap_or(f64::NAN);
        let errs: Vec<String> = p.path_error_m.iter().map(|(h, e)| format!("{h} {e:.2} [{:.2} | {:.2}]", at(&p.estimator_error_m, h), at(&p.tokenizer_error_m, h))).collect();
        let heading: Vec<String> = p.heading_error_deg.iter().map(|(h, e)| format!("{h} {e:.1} [{:.1} | {:.1}]", at(&p.estimator_heading_error_deg, h), at(&p.tokenizer_heading_error_deg, h))).collect();
        println!("  {k:<10} {:>7.2} [{:>5.2}]  {:.3}  {}; heading (deg) {}", p.psnr, p.tokenizer_psnr, p.ssim, errs.join(", "), heading.join(", "));
        if !p.turn_ratio.is_empty() {
            let turn: Vec<String> = p.turn_ratio.iter().map(|(h, t)| format!("{h} {t:.2} [{:.2}]", at(&p.tokenizer_turn_ratio, h))).collect();
            println!("  {:<10} share of the requested turn steered [tokenized true frames]: {}", "", turn.join(", "));
        }
    }
    if !r.paths.is_empty() {
        println!("  pose likelihood (teacher-forced NLL of the true future, nats/token, first frames after the context):");
    }
    for (k, p) in &r.paths {
        let l = &p.pose_likelihood;
        let other = l.nll_other_poses.map_or("-".into(), |v| format!("{v:.4}"));
        let pref = l.own_preferred.map_or("-".into(), |v| format!("{:.0}%", 100.0 * v));
        println!("  {k:<10} {} frames: own poses {:.4}, other paths' poses {other}; own likelier in {pref}", l.frames, l.nll_own_poses);
    }
    println!("  all paths  {:>7.2}          {}", r.psnr, r.ssim.map_or("-".into(), |v| format!("{v:.3}")));
    let num = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.1}"));
    if r.fid.is_some() || r.fvd.is_some() {
        println!("  FID {} (generated vs true frames), FVD {} (generated vs true clips)", num(r.fid), num(r.fvd));
        let at: Vec<String> = r.fvd_at.iter().map(|(h, v)| format!("{h} frames {v:.1}")).collect();
        if !at.is_empty() {
            println!("  FVD by horizon: {}", at.join(", "));
        }
    }
    if r.tokenizer_fid.is_some() || r.tokenizer_fvd.is_some() {
        let at: Vec<String> = r.tokenizer_fvd_at.iter().map(|(h, v)| format!("{h} frames {v:.1}")).collect();
        println!("  floor (the tokenizer's reconstructions of the true futures): FID {}, FVD {}; by horizon {}", num(r.tokenizer_fid), num(r.tokenizer_fvd), at.join(", "));
    }
    if let Some(pl) = &r.planning {
        let l2: Vec<String> = pl.l2_m.iter().map(|(h, e)| format!("{h} {e:.2} m")).collect();
        println!(
            "  planning (drive itself, {} rollouts): L2 to the logged drive {}; collision rate {:.1}% (logged drives {:.1}%)",
            pl.rollouts,
            l2.join(", "),
            100.0 * pl.collision_rate,
            100.0 * pl.logged_collision_rate
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn true_features_are_computed_once_per_set() -> Result<()> {
        let clips = |shade: u8| vec![vec![RgbImage::from_pixel(4, 2, image::Rgb([shade, 0, 0])); 3]; 2];
        let features = |v: f32| dw_metrics::Features { n: 1, dim: 1, data: vec![v] };
        let bar = Progress::new(0, "frames");
        let calls = std::cell::Cell::new(0);
        let (a, b) = (clips(7), clips(8));
        let first = truth_features(&a, set_key(&a), None, FeatureNet::Inception, &bar, || { calls.set(calls.get() + 1); Ok(features(1.0)) })?;
        let again = truth_features(&a, set_key(&a), None, FeatureNet::Inception, &bar, || { calls.set(calls.get() + 1); Ok(features(2.0)) })?;
        assert_eq!((calls.get(), &first, &again), (1, &features(1.0), &features(1.0)), "a second pass over the same frames is cached");
        // Other frames, another length or another network are other sets.
        truth_features(&b, set_key(&b), None, FeatureNet::Inception, &bar, || { calls.set(calls.get() + 1); Ok(features(3.0)) })?;
        truth_features(&a, set_key(&a), Some(2), FeatureNet::Inception, &bar, || { calls.set(calls.get() + 1); Ok(features(4.0)) })?;
        truth_features(&a, set_key(&a), None, FeatureNet::I3d, &bar, || { calls.set(calls.get() + 1); Ok(features(5.0)) })?;
        assert_eq!(calls.get(), 4);
        Ok(())
    }

    #[test]
    fn heading_error_is_the_angle_between_headings() {
        let deg = f64::to_radians;
        for (a, b, want) in [(10.0, 30.0, 20.0), (179.0, -179.0, 2.0), (0.0, 360.0, 0.0), (90.0, -90.0, 180.0), (-45.0, 45.0 + 720.0, 90.0)] {
            assert!((heading_error_deg(deg(a), deg(b)) - want).abs() < 1e-9, "{a} vs {b}");
        }
    }

    #[test]
    fn turn_ratio_is_the_share_of_the_requested_turn_in_its_direction() {
        let mut f = Following::default();
        // Two left turns of 20 and 40 degrees at 1 s, steered 10 and 10: (10 + 10) / 60.
        // A right turn of 30 steered 15 right and a straight one (left out) at 2 s.
        let deg = f64::to_radians;
        for (want, got) in [(20.0, 10.0), (40.0, 10.0)] {
            f.turned.add(9, deg(got) * deg(want).signum());
            f.requested_turn.add(9, deg(want));
        }
        f.turned.add(19, deg(15.0));
        f.requested_turn.add(19, deg(30.0));
        let r = turn_ratio(&f);
        assert!((r["1s"] - 1.0 / 3.0).abs() < 1e-12 && (r["2s"] - 0.5).abs() < 1e-12, "{r:?}");
        assert!(!r.contains_key("3s"));
        assert!(turn_ratio(&Following::default()).is_empty());
    }

    #[test]
    fn fvd_is_taken_at_each_horizon_the_clips_reach() {
        // 30-frame rollouts: whole clips, then the first 10 and 25 frames; 40 is out of reach.
        assert_eq!(fvd_lengths(30, 30, &FVD_HORIZONS), vec![None, Some(10), Some(25)]);
        // 40 frames: the 40-frame horizon is the whole clip, not a second pass.
        assert_eq!(fvd_lengths(40, 40, &FVD_HORIZONS), vec![None, Some(10), Some(25)]);
        // Below the I3D's 9 frames there is no FVD at all.
        assert_eq!(fvd_lengths(8, 8, &FVD_HORIZONS), Vec::<Option<usize>>::new());
        assert_eq!(fvd_lengths(16, 16, &[]), vec![None]);
        // Which pass each horizon reads: 40 of 40-frame clips is the whole clip's.
        assert_eq!(horizon_length(40, 40, 40), Some(None));
        assert_eq!(horizon_length(25, 40, 40), Some(Some(25)));
        assert_eq!(horizon_length(40, 30, 40), None, "a clip stops short of it");
        assert_eq!(horizon_length(8, 30, 30), None);
    }
}
