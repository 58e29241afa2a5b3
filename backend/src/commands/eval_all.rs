//! `drivingworld eval all`: the paper's results on the bundled world, from one command,
//! written as a report (README.md + results.json + PNG plots) into a folder.
//!
//! 1. Tokenizer (Table 1): temporal-aware vs per-frame tokenizer, FID / FVD / PSNR / SSIM.
//! 2. Controllability, path following and planning (Table 2): `eval world` on the model.
//! 3. Ablation (Table 3): FVD at 10 / 25 / 40 frames along new drives of the data policy
//!    (as the paper scores logged drives) for each ablation variant (`--variant`, else the
//!    shipped ones), the model under test and the tokenizer floor, with whether the
//!    paper's ordering holds.
//! 4. Compute (Fig. 6): FLOPs and cache memory per frame against context length, computed
//!    from the config and measured, DrivingWorld vs GPT-2.
//! 5. Attention dilution (Fig. 3): the pose tokens' share of image-token attention per
//!    layer, with balanced attention as trained and switched at inference, and for the
//!    GPT-2 baseline when its weights are given.
//! 6. Long rollouts: PSNR / FID / FVD per 40-frame window of 640-frame rollouts.
//! 7. The ruler of path following: the ego-motion estimator's own accuracy, on rendered
//!    and on tokenized test frames.
//!
//! Sections whose inputs are missing (no per-frame tokenizer, no variants) say so in the
//! report instead of being left out silently.

mod kept;

use super::eval::{quality, TokenizerQuality};
use super::bench::{measure_stream_fresh, StreamReport};
use super::eval_world::{evaluate, PathReport, WorldReport, FVD_HORIZONS};
use super::train::open_split;
use crate::cli::{EvalAllArgs, EvalWorldArgs};
use crate::plot::{line_plot, Series};
use crate::progress::Progress;
use crate::server::generator::Sampling;
use anyhow::{ensure, Context, Result};
use candle_core::Device;
use dw_motion::{MotionAccuracy, MotionNet};
use dw_pipeline::{Pipeline, PipelineSource};
use dw_worldmodel::dilution::{drivingworld_pose_share, gpt2_pose_share, PoseShare};
use dw_worldmodel::{cost, Gpt2Baseline};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Sizes of the quick (CI smoke) and full runs.
struct Plan {
    tokenizer_clips: usize,
    tokenizer_frames: usize,
    world_clips: usize,
    world_frames: usize,
    dilution_clips: usize,
    sweep_frames: usize,
    drift_clips: usize,
    drift_frames: usize,
    motion_clips: usize,
    ablation_clips: usize,
    ablation_frames: usize,
}

/// The ablation table's row of the tokenizer floor.
const FLOOR_ROW: &str = "tokenizer floor";

/// Frames per window of the drift curve.
const DRIFT_WINDOW: usize = 40;

impl Plan {
    fn new(quick: bool) -> Self {
        match quick {
            true => Plan { tokenizer_clips: 2, tokenizer_frames: 10, world_clips: 2, world_frames: 10, dilution_clips: 1, sweep_frames: 1, drift_clips: 2, drift_frames: 80, motion_clips: 2, ablation_clips: 2, ablation_frames: 10 },
            false => Plan { tokenizer_clips: 40, tokenizer_frames: 16, world_clips: 30, world_frames: 40, dilution_clips: 4, sweep_frames: 3, drift_clips: 4, drift_frames: 640, motion_clips: 60, ablation_clips: 30, ablation_frames: 40 },
        }
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct ComputeRow {
    context: usize,
    ours_gflop: f64,
    gpt2_gflop: f64,
    ours_cache_mb: f64,
    gpt2_cache_mb: f64,
    ours_ms: f64,
    gpt2_ms: f64,
    ours_measured_cache_mb: f64,
    gpt2_measured_cache_mb: f64,
}

#[derive(Debug, Serialize, Deserialize)]
struct DilutionTable {
    /// Series name -> one share per layer.
    series: BTreeMap<String, Vec<PoseShare>>,
    clips: usize,
    frames: usize,
}

/// One window of the long rollouts against the true drive.
#[derive(Debug, Serialize, Deserialize)]
struct DriftWindow {
    /// First and last future frame of the window (1-based).
    first: usize,
    last: usize,
    psnr: f64,
    fid: Option<f64>,
    fvd: Option<f64>,
}

/// Table 3: FVD by horizon of each world model's rollouts along new drives of the data
/// policy, against the true drives.
#[derive(Debug, Serialize, Deserialize)]
struct AblationTable {
    clips: usize,
    context_frames: usize,
    frames: usize,
    /// The rollouts' sampling (the default, temperature 1, in reports from before it was kept).
    #[serde(default)]
    sampling: Sampling,
    /// Row (model, tokenizer floor, variant) -> horizon (frames) -> FVD.
    rows: BTreeMap<String, BTreeMap<String, f64>>,
}

#[derive(Debug, Serialize, Deserialize)]
struct DriftReport {
    clips: usize,
    context_frames: usize,
    frames: usize,
    /// As [`AblationTable::sampling`].
    #[serde(default)]
    sampling: Sampling,
    windows: Vec<DriftWindow>,
}

/// The estimator that reads path following from video, scored on test clips against
/// their logged poses.
#[derive(Debug, Serialize, Deserialize)]
struct MotionSection {
    clips: usize,
    /// On the rendered frames.
    rendered: MotionAccuracy,
    /// On the same frames through the tokenizer (encoded, then decoded as a rollout is),
    /// which is what generated video is made of.
    tokenized: MotionAccuracy,
}

#[derive(Debug, Serialize)]
struct AllReport {
    quick: bool,
    model: String,
    /// The weights under test, so a committed report can be checked against the shipped files.
    world_sha256: Option<String>,
    tokenizer_sha256: Option<String>,
    /// SHA-256 of the drivingworld executable that measured it.
    build_sha256: String,
    /// The sections run (`--sections`); the others are None.
    sections: Vec<String>,
    /// Those read back from OUT/sections, measured by an earlier run of the same build on
    /// the same inputs (a report finished over several runs); `world_guided` is the guided
    /// half of `world`.
    kept_sections: Vec<String>,
    tokenizer: Option<BTreeMap<String, TokenizerQuality>>,
    world: Option<WorldReport>,
    /// The curve-following paths again with pose guidance [`GUIDANCE`] (controllability
    /// only): how much of the steering the guidance restores.
    world_guided: Option<WorldReport>,
    ablation: Option<AblationTable>,
    compute: Option<Vec<ComputeRow>>,
    /// Which world-model config the compute table measured.
    compute_config: String,
    /// What the explorer streams with the model under test (`bench --what stream`).
    stream: Option<StreamReport>,
    dilution: Option<DilutionTable>,
    drift: Option<DriftReport>,
    motion: Option<MotionSection>,
    commands: Vec<String>,
}

/// Table 1's per-frame tokenizer as shipped.
const SHIPPED_PER_FRAME_TOKENIZER: &str = "ablation/tokenizer-per-frame.safetensors";
/// Table 1's row of a temporal tokenizer trained with the per-frame baseline's budget.
const EQUAL_BUDGET_ROW: &str = "temporal_equal_budget";
/// The trained GPT-2 baseline as shipped (also what `serve` shows).
const SHIPPED_GPT2: &str = "gpt2.safetensors";

/// Whether world-model weights at `path` read the codes `pipe` makes: the same token
/// grid and codebook, and the same tokenizer when the file names one.
fn reads_codes_of(path: &Path, pipe: &Pipeline) -> bool {
    let Ok(meta) = dw_worldmodel::read_meta(path) else { return false };
    let (m, w) = (&meta.model, pipe.world_config());
    let same_tokenizer = meta.tokenizer_sha256.is_none() || meta.tokenizer_sha256 == pipe.info().codes_sha256;
    (m.image_h, m.image_w, m.codebook_size) == (w.image_h, w.image_w, w.codebook_size) && same_tokenizer
}

/// A file of the shipped weights folder, if it is there.
fn shipped_file(name: &str) -> Option<PathBuf> {
    Some(crate::server::default_weights_dir().join(name)).filter(|p| p.is_file())
}

/// The model the report is about: `--checkpoint`, else the shipped weights, else tiny random.
/// The model under test, the path it was loaded from (None for the tiny model) and a name
/// for the report.
fn pipeline(checkpoint: Option<&Path>) -> Result<(Pipeline, Option<PathBuf>, String)> {
    let (p, dir) = crate::server::default_pipeline(checkpoint)?;
    let name = match &dir {
        Some(d) => d.display().to_string(),
        None => "no trained world model shipped yet: the world-model sections use the tiny random pipeline".into(),
    };
    Ok((p, dir, name))
}

/// The pose guidance scale the report measures beside the paper's unguided sampling.
const GUIDANCE: f64 = 2.0;
/// The paths it measures them on: the logged drive and those that turn or side-step.
const GUIDED_PATHS: &str = "recorded,wide-left,wide-right,left,lane";

/// `eval world` on the model under test: every path, planning, FID / FVD and their floor.
fn world_args(a: &EvalAllArgs, plan: &Plan) -> EvalWorldArgs {
    EvalWorldArgs {
        checkpoint: a.checkpoint.clone(),
        data: a.data.clone(),
        split: "test".into(),
        clips: plan.world_clips,
        context: 10,
        frames: plan.world_frames,
        paths: "recorded,straight,left,right,wide-left,wide-right,lane,stop".into(),
        controllability: true,
        planning: true,
        distribution: a.distribution,
        floor: true,
        fid: true,
        motion: a.motion.clone(),
        sampling: a.sampling.clone(),
        guidance: 1.0,
        seed: a.seed,
        supersample: 2,
        json: false,
    }
}

/// Long rollouts (paper: drift over minutes): for worlds of the test split, a new long
/// drive of the data policy is recorded; the model gets its first frames as the context
/// and follows its path; each window of the rollout is scored against the same window of
/// the true drive (PSNR, and FID / FVD over all clips).
fn drift(a: &EvalAllArgs, plan: &Plan) -> Result<DriftReport> {
    use crate::server::generator::Generator;
    let model = crate::server::load_model_generator(a.checkpoint.as_deref(), plan.drift_frames)?;
    let drives = record_drives(&a.data, plan.drift_clips, DRIVE_CONTEXT, plan.drift_frames, DRIFT_DRIVES, model.info().frame_size)?;
    let gen_clips = follow_drives(&model, &drives, a, "long rollouts")?;
    let true_clips: Vec<Vec<image::RgbImage>> = drives.iter().map(|d| d.future.clone()).collect();
    let mut windows = Vec::new();
    for start in (0..plan.drift_frames).step_by(DRIFT_WINDOW) {
        let end = (start + DRIFT_WINDOW).min(plan.drift_frames);
        let cut = |clips: &[Vec<image::RgbImage>]| clips.iter().map(|c| c[start..end].to_vec()).collect::<Vec<_>>();
        let (g, t) = (cut(&gen_clips), cut(&true_clips));
        let pairs: Vec<f64> = g.iter().flatten().zip(t.iter().flatten()).map(|(x, y)| super::eval_world::psnr_u8(x, y)).collect();
        let psnr = pairs.iter().sum::<f64>() / pairs.len().max(1) as f64;
        let (fid, fvd) = match a.distribution && g.len() >= 2 {
            true => {
                let (fid, fvd) = super::eval_world::fid_fvd(&g, &t)?;
                (Some(fid), fvd)
            }
            false => (None, None),
        };
        windows.push(DriftWindow { first: start + 1, last: end, psnr, fid, fvd });
    }
    Ok(DriftReport { clips: plan.drift_clips, context_frames: DRIVE_CONTEXT, frames: plan.drift_frames, sampling: sampling(a)?, windows })
}

/// The sampling of every rollout the report makes (no pose guidance but the guided section's).
fn sampling(a: &EvalAllArgs) -> Result<Sampling> {
    a.sampling.with_guidance(1.0)
}

/// A sampling as the report names it: `temperature T`, then top-k / top-p where they cut.
fn sampling_of(s: &Sampling) -> String {
    let mut t = format!("temperature {}", s.temperature);
    if s.top_k > 0 {
        let _ = write!(t, ", top-k {}", s.top_k);
    }
    if s.top_p < 1.0 {
        let _ = write!(t, ", top-p {}", s.top_p);
    }
    t
}

/// Context frames of the drives that Table 3 and the long rollouts score.
const DRIVE_CONTEXT: usize = 10;
/// Clip indices of those drives, far above the dataset's so each drive is new; Table 3
/// and the long rollouts drive apart.
const DRIFT_DRIVES: u64 = 100_000;
const ABLATION_DRIVES: u64 = 200_000;

/// A new drive of the data policy: the context a model gets, the true frames after it, and
/// the path they follow.
struct Drive {
    context: Arc<crate::server::generator::Context>,
    future: Vec<image::RgbImage>,
}

/// `n` new drives of the data policy in the test split's worlds (round robin), rendered at
/// the dataset's supersampling: `context` frames given, `frames` after them.
fn record_drives(data: &Path, n: usize, context: usize, frames: usize, first_clip: u64, size: dw_data::FrameSize) -> Result<Vec<Drive>> {
    let camera = dw_world::Camera { supersample: 2, ..dw_world::Camera::with_size(size.height, size.width) };
    let ds = dw_data::Dataset::open(data)?;
    let seeds = ds.manifest().split("test").map(|s| s.world_seeds.clone()).unwrap_or_default();
    ensure!(!seeds.is_empty(), "{}: the test split names no bundled-world seeds", data.display());
    (0..n)
        .map(|i| {
            let world = Arc::new(dw_world::World::generate(seeds[i % seeds.len()]));
            let clip = dw_world::record_clip(&world, first_clip + i as u64, context + frames, &camera)?;
            let context = Arc::new(crate::server::generator::Context {
                frames: clip.frames[..context].to_vec(),
                poses: clip.poses[..context].to_vec(),
                fps: clip.meta.fps,
                start_time: clip.meta.start_time,
                world: Some(world),
                recorded_future: Some(clip.poses[context..].to_vec()),
            });
            Ok(Drive { context, future: clip.frames[clip.frames.len() - frames..].to_vec() })
        })
        .collect()
}

/// The generator's rollout along each drive's logged path, as many frames as the drive
/// has (the report's sampling, drive i seeded `seed + i`).
fn follow_drives(generator: &dyn crate::server::generator::Generator, drives: &[Drive], a: &EvalAllArgs, what: &'static str) -> Result<Vec<Vec<image::RgbImage>>> {
    use crate::server::generator::{BranchSpec, CancelToken, RolloutRequest};
    let bar = Progress::new(drives.len() as u64, what);
    let mut out = Vec::with_capacity(drives.len());
    for (i, d) in drives.iter().enumerate() {
        let path = d.context.recorded_future.clone().unwrap_or_default();
        let req = RolloutRequest {
            context: d.context.clone(),
            branches: vec![BranchSpec::Path { name: "policy".into(), poses: path }],
            frames: d.future.len(),
            sampling: sampling(a)?,
            seed: a.seed.wrapping_add(i as u64),
            attention: false,
            attention_map: None,
            cancel: CancelToken::new(),
        };
        let rollout = super::eval_world::collect(generator, &req)?;
        out.push(rollout[0].iter().map(|f| f.image.clone()).collect());
        bar.inc(1);
    }
    bar.finish();
    Ok(out)
}

/// Table 3 as the paper scores it, on logged (here: new data-policy) drives: the model under
/// test, the tokenizer's reconstructions of the true drives (the floor), and each variant
/// follow the same drives from the same contexts and seeds; FVD at 10 / 25 / 40 frames.
fn ablation_table(a: &EvalAllArgs, plan: &Plan, pipe: &Pipeline, variants: &[(String, PathBuf, Pipeline)]) -> Result<AblationTable> {
    let frames = plan.ablation_frames;
    let mut table = AblationTable { clips: plan.ablation_clips, context_frames: DRIVE_CONTEXT, frames, sampling: sampling(a)?, rows: BTreeMap::new() };
    if !a.distribution {
        // Table 3 is FVD: without it the rollouts would score nothing.
        for (name, _, _) in variants {
            table.rows.insert(name.clone(), BTreeMap::new());
        }
        return Ok(table);
    }
    let drives = record_drives(&a.data, plan.ablation_clips, DRIVE_CONTEXT, frames, ABLATION_DRIVES, pipe.frame_size())?;
    let truth: Vec<Vec<image::RgbImage>> = drives.iter().map(|d| d.future.clone()).collect();
    let mut sets: Vec<(String, Vec<Vec<image::RgbImage>>)> = Vec::new();
    // Generators over the pipelines already loaded (cheap clones: the weights are shared).
    let generator = |p: &Pipeline| crate::server::ModelGenerator::new(crate::server::ModelGenerator::ID, p.clone(), frames);
    sets.push(("model".into(), follow_drives(&generator(pipe), &drives, a, "model under test")?));
    let floor = drives.iter().map(|d| {
        let clip: Vec<image::RgbImage> = d.context.frames.iter().chain(&d.future).cloned().collect();
        Ok(pipe.reconstruct(&clip)?.split_off(d.context.frames.len()))
    });
    sets.push((FLOOR_ROW.into(), floor.collect::<Result<_>>()?));
    for (name, _, p) in variants {
        eprintln!("[ablation] variant {name}");
        sets.push((name.clone(), follow_drives(&generator(p), &drives, a, "variant rollouts")?));
    }
    let scores = super::eval_world::distribution_scores(&truth, &sets.iter().map(|(_, s)| s.as_slice()).collect::<Vec<_>>(), &FVD_HORIZONS, false)?;
    for ((name, _), score) in sets.into_iter().zip(scores) {
        table.rows.insert(name, score.fvd_at);
    }
    Ok(table)
}

/// Test-split clips as (B, T, S) tokens for the attention measurements.
fn test_tokens(p: &Pipeline, data: &Path, clips: usize) -> Result<candle_core::Tensor> {
    let split = open_split(data, "test")?;
    let frames = p.world_config().context_frames + 1;
    let n = clips.min(split.len());
    ensure!(n > 0, "{}: the test split has no clips", data.display());
    let mut rows = Vec::new();
    for c in 0..n {
        let len = split.clip_len(c)?.min(frames);
        let clip = split.read_window(c, 0, len)?;
        rows.push(p.tokenize_context(&clip.frames, &clip.poses)?);
    }
    let t = rows.iter().map(Vec::len).min().unwrap_or(0);
    ensure!(t >= 2, "test clips need at least 2 frames");
    let rows: Vec<_> = rows.into_iter().map(|mut r| {
        r.truncate(t);
        r
    }).collect();
    dw_worldmodel::tokens::tokens_from_frames(p.world_config(), &rows, &Device::Cpu)
}

/// Names of the inputs a kept section is checked against (see [`inputs`]).
const WORLD: &str = "world model";
const TABLE1: &str = "Table 1 tokenizer";
const PER_FRAME: &str = "per-frame tokenizer";
const EQUAL_BUDGET: &str = "equal-budget tokenizer";
const GPT2: &str = "GPT-2 baseline";
const MOTION: &str = "motion estimator";
/// A group: `variant/NAME` per ablation variant.
const VARIANT: &str = "variant";
const DATASET: &str = "dataset";
/// Cores and threads, which the timings depend on.
const MACHINE: &str = "machine";

/// SHA-256 and path of the files a pipeline was loaded from, read now.
fn source_now(p: &Pipeline) -> Result<String> {
    let files = match &p.info().source {
        PipelineSource::Folder { dir } => [dir.join(dw_pipeline::WORLD_FILE), dir.join(dw_pipeline::TOKENIZER_FILE)],
        PipelineSource::Files { tokenizer, world } => [world.clone(), tokenizer.clone()],
        PipelineSource::TinyRandom { seed } => return Ok(format!("tiny random, seed {seed}")),
    };
    let [w, t] = files.map(|f| dw_pipeline::file_sha256(&f).map(|h| format!("{h} ({})", f.display())));
    Ok(format!("world {}, tokenizer {}", w?, t?))
}

/// Every input of this run by name, as read now: the weights and data (SHA-256 and path),
/// the sizes, seed and switches, and the machine. The dataset is its manifest and the test
/// split it reads. The metric networks are not here: their hashes are fixed in the build.
fn inputs(a: &EvalAllArgs, plan: &Plan, pipe: &Pipeline, variants: &[(String, PathBuf, Pipeline)]) -> Result<BTreeMap<String, String>> {
    let mut m = BTreeMap::new();
    m.insert(WORLD.to_string(), source_now(pipe)?);
    for (name, file) in [(TABLE1, table1_tokenizer(a, pipe)), (PER_FRAME, a.per_frame_tokenizer.clone()), (EQUAL_BUDGET, a.equal_budget_tokenizer.clone()), (GPT2, a.gpt2.clone()), (MOTION, Some(a.motion.clone()))] {
        if let Some(f) = file.filter(|f| f.is_file()) {
            m.insert(name.to_string(), format!("{} ({})", dw_pipeline::file_sha256(&f)?, f.display()));
        }
    }
    for (name, _, p) in variants {
        m.insert(format!("{VARIANT}/{name}"), source_now(p)?);
    }
    let ds = dw_data::Dataset::open(&a.data)?;
    let test = ds.manifest().split("test").map(|s| a.data.join(&s.file));
    let test_sha = test.as_deref().map(dw_pipeline::file_sha256).transpose()?.unwrap_or_else(|| "none".into());
    let manifest_sha = dw_pipeline::file_sha256(&a.data.join(dw_data::format::MANIFEST_FILE))?;
    m.insert(DATASET.to_string(), format!("manifest {manifest_sha}, test split {test_sha} ({})", a.data.display()));
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let rayon = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "unset".into());
    m.insert(MACHINE.to_string(), format!("{cores} cores, RAYON_NUM_THREADS {rayon}, {} matmul thread(s)", dw_worldmodel::bench::matmul_threads()));
    let args = [
        ("tokenizer clips", plan.tokenizer_clips.to_string()),
        ("tokenizer frames", plan.tokenizer_frames.to_string()),
        ("world clips", plan.world_clips.to_string()),
        ("world frames", plan.world_frames.to_string()),
        ("dilution clips", plan.dilution_clips.to_string()),
        ("sweep frames", plan.sweep_frames.to_string()),
        ("drift clips", plan.drift_clips.to_string()),
        ("drift frames", plan.drift_frames.to_string()),
        ("motion clips", plan.motion_clips.to_string()),
        ("ablation clips", plan.ablation_clips.to_string()),
        ("ablation frames", plan.ablation_frames.to_string()),
        ("quick", a.quick.to_string()),
        ("seed", a.seed.to_string()),
        ("sampling", sampling_of(&sampling(a)?)),
        ("distribution", a.distribution.to_string()),
    ];
    m.extend(args.into_iter().map(|(k, v)| (k.to_string(), v)));
    Ok(m)
}

/// The report's sections, in order (`--sections` picks some).
pub const SECTIONS: [&str; 7] = ["tokenizer", "world", "ablation", "compute", "dilution", "drift", "motion"];

pub fn run(a: EvalAllArgs) -> Result<()> {
    let mut plan = Plan::new(a.quick);
    for (flag, value, slot) in [("--world-clips", a.world_clips, &mut plan.world_clips), ("--drift-clips", a.drift_clips, &mut plan.drift_clips)] {
        if let Some(n) = value {
            ensure!(n >= 1, "{flag} must be at least 1");
            *slot = n;
        }
    }
    // Bad sampling flags fail before any work.
    sampling(&a)?;
    let sections: Vec<String> = match &a.sections {
        None => SECTIONS.iter().map(|s| s.to_string()).collect(),
        Some(list) => list.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect(),
    };
    for s in &sections {
        ensure!(SECTIONS.contains(&s.as_str()), "--sections: unknown section `{s}` (known: {})", SECTIONS.join(", "));
    }
    let on = |name: &str| sections.iter().any(|s| s == name);
    // A README without the block fails now, not after the evaluation.
    if let Some(readme) = &a.readme {
        let text = std::fs::read_to_string(readme).with_context(|| format!("--readme {}", readme.display()))?;
        with_summary(&text, "").with_context(|| format!("--readme {}", readme.display()))?;
    }
    // The command as given, before the shipped defaults fill in.
    let mut commands = vec![reproduce(&a)];
    // Bad variants fail before any work is done.
    let mut variants = Vec::new();
    for v in &a.variant {
        let (name, dir) = v.split_once('=').with_context(|| format!("--variant `{v}`: expected NAME=PATH"))?;
        ensure!(!name.is_empty() && name != "model" && name != FLOOR_ROW, "--variant `{v}`: the name must be non-empty and neither `model` nor `{FLOOR_ROW}`");
        let p = crate::server::load_checkpoint(Path::new(dir)).with_context(|| format!("--variant {v}"))?;
        variants.push((name.to_string(), PathBuf::from(dir), p));
    }
    let (pipe, model_dir, model_name) = pipeline(a.checkpoint.as_deref())?;
    // The shipped defaults, where the sections that use them run. Table 3's variants are
    // scored against the true frames, so they count whatever the model under test is.
    if a.variant.is_empty() && (on("ablation") || on("dilution")) {
        for (name, file) in crate::server::shipped_ablations() {
            let p = crate::server::load_checkpoint(&file).with_context(|| format!("the shipped ablation variant {}", file.display()))?;
            variants.push((name, file, p));
        }
    }
    let a = EvalAllArgs {
        per_frame_tokenizer: a.per_frame_tokenizer.clone().or_else(|| shipped_file(SHIPPED_PER_FRAME_TOKENIZER).filter(|_| on("tokenizer"))),
        equal_budget_tokenizer: a.equal_budget_tokenizer.clone(),
        gpt2: a.gpt2.clone().or_else(|| shipped_file(SHIPPED_GPT2).filter(|g| on("dilution") && reads_codes_of(g, &pipe))),
        ..a
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let mut kept = kept::Kept::new(&a.out, kept::build_sha256()?, Box::new(|| inputs(&a, &plan, &pipe, &variants)), a.fresh)?;

    let tokenizer = match on("tokenizer") {
        true => Some(kept.section("tokenizer", &[TABLE1, PER_FRAME, EQUAL_BUDGET, DATASET, "tokenizer clips", "tokenizer frames", "distribution"], &mut commands, |x| {
            eprintln!("[tokenizer] reconstruction quality");
            tokenizer_table(&a, &plan, &pipe, x)
        })?),
        false => None,
    };
    let ck = a.checkpoint.as_ref().map_or(String::new(), |c| format!(" --checkpoint {}", c.display()));
    let world = match on("world") {
        true => Some(kept.section("world", &[WORLD, MOTION, DATASET, "world clips", "world frames", "seed", "sampling", "distribution"], &mut commands, |x| {
            eprintln!("[world] controllability, path following, planning");
            x.commands.push(format!("drivingworld eval world --data {}{ck} --clips {} --context 10 --frames {} --seed {} --distribution {} --json", a.data.display(), plan.world_clips, plan.world_frames, a.seed, a.distribution));
            evaluate(&world_args(&a, &plan))
        })?),
        false => None,
    };
    let world_guided = match on("world") {
        true => Some(kept.section("world_guided", &[WORLD, MOTION, DATASET, "world clips", "world frames", "seed", "sampling"], &mut commands, |x| {
            eprintln!("[world] path following with pose guidance {GUIDANCE}");
            x.commands.push(format!(
                "drivingworld eval world --data {}{ck} --clips {} --context 10 --frames {} --seed {} --paths {GUIDED_PATHS} --guidance {GUIDANCE} --planning false --distribution false --json",
                a.data.display(),
                plan.world_clips,
                plan.world_frames,
                a.seed
            ));
            let args = EvalWorldArgs { paths: GUIDED_PATHS.into(), guidance: GUIDANCE, planning: false, distribution: false, ..world_args(&a, &plan) };
            evaluate(&args)
        })?),
        false => None,
    };
    let ablation = match on("ablation") {
        true => Some(kept.section("ablation", &[WORLD, VARIANT, DATASET, "ablation clips", "ablation frames", "seed", "sampling", "distribution"], &mut commands, |_| {
            eprintln!("[ablation] FVD by horizon along new drives, per variant");
            ablation_table(&a, &plan, &pipe, &variants)
        })?),
        false => None,
    };
    let (compute, stream, compute_config) = match on("compute") {
        true => {
            let (compute, stream, config) = kept.section("compute", &[WORLD, MACHINE, "quick", "sweep frames"], &mut commands, |x| {
                eprintln!("[compute] per frame against context length, and the explorer's stream");
                x.commands.push(format!("drivingworld bench --what stream{ck} --json"));
                let threads = dw_worldmodel::bench::matmul_threads();
                // Speed depends on the architecture, not the weights: without a trained model
                // (the tiny fallback) the table is for the shipped default's, `small`.
                let (cfg, config) = match model_dir {
                    Some(_) => (pipe.world_config().clone(), format!("the model under test ({threads} matmul thread(s))")),
                    None => (dw_worldmodel::WorldModelConfig::small(), format!("the `small` preset ({threads} matmul thread(s); no trained world model yet, and speed does not depend on the weights)")),
                };
                Ok((compute_table(&cfg, a.quick, plan.sweep_frames)?, measure_stream_fresh(a.checkpoint.as_deref())?, config))
            })?;
            (Some(compute), Some(stream), config)
        }
        false => (None, None, String::new()),
    };
    let dilution = match on("dilution") {
        true => Some(kept.section("dilution", &[WORLD, VARIANT, GPT2, DATASET, "dilution clips"], &mut commands, |_| {
            eprintln!("[dilution] pose-token share of attention");
            dilution_table(&a, &plan, &pipe, &variants)
        })?),
        false => None,
    };
    let drift = match on("drift") {
        true => Some(kept.section("drift", &[WORLD, DATASET, "drift clips", "drift frames", "seed", "sampling", "distribution"], &mut commands, |_| {
            eprintln!("[drift] long rollouts");
            drift(&a, &plan)
        })?),
        false => None,
    };
    let motion = match on("motion") {
        true => Some(kept.section("motion", &[WORLD, MOTION, DATASET, "motion clips"], &mut commands, |x| {
            eprintln!("[motion] the estimator's own accuracy");
            // The tokenized row is `eval motion --tokens` on a token cache of this tokenizer.
            x.commands.push(format!("drivingworld eval motion --weights {} --data {} --clips {} --json  # add --tokens CACHE --tokenizer FILE for the tokenized row", a.motion.display(), a.data.display(), plan.motion_clips));
            motion_table(&a, &plan, &pipe)
        })?),
        false => None,
    };
    let (world_sha256, tokenizer_sha256) = (pipe.info().world_sha256.clone(), pipe.info().tokenizer_sha256.clone());
    let (build_sha256, kept_sections) = (kept.build().to_string(), kept.reused.clone());
    let report = AllReport { quick: a.quick, model: model_name, world_sha256, tokenizer_sha256, build_sha256, sections, kept_sections, tokenizer, world, world_guided, ablation, compute, compute_config, stream, dilution, drift, motion, commands };
    std::fs::write(a.out.join("results.json"), serde_json::to_string_pretty(&report)?)?;
    write_plots(&report, &a.out)?;
    std::fs::write(a.out.join("README.md"), markdown(&report))?;
    let summary = summary_md(&report);
    std::fs::write(a.out.join(SUMMARY_FILE), &summary)?;
    if let Some(readme) = &a.readme {
        let text = std::fs::read_to_string(readme).with_context(|| format!("--readme {}", readme.display()))?;
        let text = with_summary(&text, &summary).with_context(|| format!("--readme {}", readme.display()))?;
        std::fs::write(readme, text).with_context(|| format!("--readme {}", readme.display()))?;
    }
    if a.json {
        super::print_json(&report)?;
    } else {
        println!("report: {}", a.out.join("README.md").display());
    }
    Ok(())
}

/// Horizons (frames) of the estimator's integrated-path error: 1 / 2 / 3 s.
const MOTION_HORIZONS: [usize; 3] = [10, 20, 30];

/// The estimator on the first test clips, rendered and through the tokenizer.
fn motion_table(a: &EvalAllArgs, plan: &Plan, pipe: &Pipeline) -> Result<MotionSection> {
    let net = MotionNet::load(&a.motion, &Device::Cpu).with_context(|| format!("--motion {}", a.motion.display()))?;
    let split = open_split(&a.data, "test")?;
    let clips = plan.motion_clips.min(split.len());
    ensure!(clips > 0, "{}: the test split has no clips", a.data.display());
    let rendered = super::motion::accuracy(&net, &split, clips, &MOTION_HORIZONS, |_, frames| Ok(frames))?;
    let bar = Progress::new(clips as u64, "tokenized clips");
    let tokenized = super::motion::accuracy(&net, &split, clips, &MOTION_HORIZONS, |_, frames| {
        bar.inc(1);
        pipe.reconstruct(&frames)
    })?;
    bar.finish();
    Ok(MotionSection { clips, rendered, tokenized })
}

/// The command line that regenerates this report.
fn reproduce(a: &EvalAllArgs) -> String {
    let mut c = format!("drivingworld eval all --data {} --out {}", a.data.display(), a.out.display());
    let mut flag = |name: &str, v: Option<String>| {
        if let Some(v) = v {
            let _ = write!(c, " --{name} {v}");
        }
    };
    let path = |p: &Option<PathBuf>| p.as_ref().map(|p| p.display().to_string());
    flag("sections", a.sections.clone());
    flag("checkpoint", path(&a.checkpoint));
    flag("tokenizer", path(&a.tokenizer));
    flag("per-frame-tokenizer", path(&a.per_frame_tokenizer));
    flag("equal-budget-tokenizer", path(&a.equal_budget_tokenizer));
    for v in &a.variant {
        flag("variant", Some(v.clone()));
    }
    flag("gpt2", path(&a.gpt2));
    flag("motion", Some(a.motion.display().to_string()));
    flag("distribution", (!a.distribution).then(|| "false".into()));
    flag("world-clips", a.world_clips.map(|n| n.to_string()));
    flag("drift-clips", a.drift_clips.map(|n| n.to_string()));
    flag("seed", Some(a.seed.to_string()));
    let s = &a.sampling;
    flag("temperature", (s.temperature != 1.0).then(|| s.temperature.to_string()));
    flag("top-k", (s.top_k != 0).then(|| s.top_k.to_string()));
    flag("top-p", (s.top_p != 1.0).then(|| s.top_p.to_string()));
    flag("readme", path(&a.readme));
    if a.quick {
        c.push_str(" --quick");
    }
    c
}

/// Table 1's temporal tokenizer file: `--tokenizer`, else the checkpoint's, else the
/// shipped one (None: the tiny pipeline's random one).
fn table1_tokenizer(a: &EvalAllArgs, pipe: &Pipeline) -> Option<PathBuf> {
    let shipped = crate::server::default_weights_dir().join(dw_pipeline::TOKENIZER_FILE);
    let own = match &pipe.info().source {
        PipelineSource::Folder { dir } => Some(dir.join(dw_pipeline::TOKENIZER_FILE)),
        PipelineSource::Files { tokenizer, .. } => Some(tokenizer.clone()),
        PipelineSource::TinyRandom { .. } => None,
    };
    a.tokenizer.clone().or(own).or_else(|| shipped.is_file().then_some(shipped))
}

/// Table 1: the temporal tokenizer (`--tokenizer`, else the checkpoint's, else the shipped
/// one, else the pipeline's), the per-frame baseline when given, and a temporal tokenizer
/// of the baseline's budget when given and not the one under test.
fn tokenizer_table(a: &EvalAllArgs, plan: &Plan, pipe: &Pipeline, extras: &mut kept::Extras) -> Result<BTreeMap<String, TokenizerQuality>> {
    let split = open_split(&a.data, "test")?;
    ensure!(!split.is_empty(), "{}: the test split has no clips", a.data.display());
    let clips = plan.tokenizer_clips.min(split.len());
    let frames = (0..clips).map(|c| split.clip_len(c)).collect::<Result<Vec<_>, _>>()?.into_iter().min().unwrap_or(0).min(plan.tokenizer_frames);
    ensure!(frames >= 2, "{}: test clips are too short for the tokenizer table", a.data.display());
    let file = table1_tokenizer(a, pipe);
    let loaded = match &file {
        Some(f) => Some(dw_tokenizer::load_with_stored_config(f, &Device::Cpu).with_context(|| format!("tokenizer {}", f.display()))?),
        None => None,
    };
    let temporal = loaded.as_ref().unwrap_or(pipe.tokenizer());
    let same_file = |x: &Path, y: &Path| -> Result<bool> { Ok(dw_pipeline::file_sha256(x)? == dw_pipeline::file_sha256(y)?) };
    let equal_budget = match (&a.equal_budget_tokenizer, &file) {
        (Some(e), Some(f)) if same_file(e, f)? => None,
        (e, _) => e.clone(),
    };
    // The comparison rows given: (file, its flag, whether it must have temporal layers, its row).
    let extra: Vec<(&PathBuf, &str, bool, &str)> = [(&a.per_frame_tokenizer, "--per-frame-tokenizer", false, "per_frame"), (&equal_budget, "--equal-budget-tokenizer", true, EQUAL_BUDGET_ROW)]
        .into_iter()
        .filter_map(|(f, flag, temporal, row)| Some((f.as_ref()?, flag, temporal, row)))
        .collect();
    let mut out = BTreeMap::new();
    let bar = Progress::new((clips * (1 + extra.len())) as u64, "clips");
    let name = file.clone().unwrap_or_else(|| PathBuf::from("(tiny random)"));
    out.insert(if temporal.config().temporal { "temporal" } else { "per_frame" }.to_string(), quality(temporal, name, &split, clips, frames, a.distribution, &Device::Cpu, &bar)?);
    for &(f, flag, temporal, row) in &extra {
        let m = dw_tokenizer::load_with_stored_config(f, &Device::Cpu).with_context(|| format!("{flag} {}", f.display()))?;
        let has = if m.config().temporal { "has temporal layers" } else { "has no temporal layers" };
        ensure!(m.config().temporal == temporal, "{flag} {}: this tokenizer {has}", f.display());
        out.insert(row.to_string(), quality(&m, f.clone(), &split, clips, frames, a.distribution, &Device::Cpu, &bar)?);
    }
    bar.finish();
    extras.files = super::eval::save_montages(&a.out, "tokenizer_", &out)?;
    if let Some(f) = &file {
        let pf: String = extra.iter().map(|(p, ..)| format!(" --checkpoint {}", p.display())).collect();
        extras.commands.push(format!("drivingworld eval tokenizer --checkpoint {}{pf} --data {} --clips {clips} --frames {frames} --json", f.display(), a.data.display()));
    }
    Ok(out)
}

/// Fig. 6: computed and measured cost per frame for the model's config.
fn compute_table(cfg: &dw_worldmodel::WorldModelConfig, quick: bool, frames: usize) -> Result<Vec<ComputeRow>> {
    let contexts: Vec<usize> = match quick {
        true => vec![1, cfg.context_frames],
        false => (1..=cfg.context_frames).collect(),
    };
    let ours: dw_worldmodel::DrivingWorld = dw_worldmodel::bench::random_model(cfg, 0, &Device::Cpu)?;
    let gpt2: Gpt2Baseline = dw_worldmodel::bench::random_model(cfg, 0, &Device::Cpu)?;
    let measured = dw_worldmodel::bench::bench_context_sweep(&ours, &gpt2, &contexts, frames)?;
    Ok(measured
        .iter()
        .map(|m| {
            let (o, g) = (cost::drivingworld(cfg, m.context), cost::gpt2(cfg, m.context));
            ComputeRow {
                context: m.context,
                ours_gflop: o.flops / 1e9,
                gpt2_gflop: g.flops / 1e9,
                ours_cache_mb: o.cache_bytes as f64 / 1e6,
                gpt2_cache_mb: g.cache_bytes as f64 / 1e6,
                ours_ms: m.ours_ms,
                gpt2_ms: m.gpt2_ms,
                ours_measured_cache_mb: m.ours_cache_bytes as f64 / 1e6,
                gpt2_measured_cache_mb: m.gpt2_cache_bytes as f64 / 1e6,
            }
        })
        .collect())
}

/// Fig. 3: pose-token share per layer, as trained and with balanced attention switched.
fn dilution_table(a: &EvalAllArgs, plan: &Plan, pipe: &Pipeline, variants: &[(String, PathBuf, Pipeline)]) -> Result<DilutionTable> {
    let cfg = pipe.world_config();
    let tokens = test_tokens(pipe, &a.data, plan.dilution_clips)?;
    let trained_ba = cfg.balanced_attention;
    let model = pipe.world();
    let mut series = BTreeMap::new();
    let label = |on: bool, how: &str| format!("{} ({how})", if on { "with BA" } else { "without BA" });
    series.insert(label(trained_ba, "as trained"), drivingworld_pose_share(model, &tokens)?);
    series.insert(label(!trained_ba, "switched at inference"), drivingworld_pose_share(&model.with_balanced_attention(!trained_ba)?, &tokens)?);
    for (name, _, p) in variants {
        // Its attention on this model's test tokens means something only if it reads them.
        let same_codes = p.info().codes_sha256 == pipe.info().codes_sha256;
        if p.world_config().balanced_attention != trained_ba && p.world_config().frame_tokens() == cfg.frame_tokens() && same_codes {
            series.insert(format!("{} (variant {name})", label(!trained_ba, "trained")), drivingworld_pose_share(p.world(), &tokens)?);
        }
    }
    if let Some(g) = &a.gpt2 {
        let m: Gpt2Baseline = dw_worldmodel::load_model(g, &Device::Cpu).with_context(|| format!("--gpt2 {}", g.display()))?;
        ensure!(m.config().frame_tokens() == cfg.frame_tokens(), "--gpt2 {}: not trained on this model's token grid", g.display());
        series.insert("GPT-2 baseline".into(), gpt2_pose_share(&m, &tokens)?);
    }
    let dims = tokens.dims3()?;
    Ok(DilutionTable { series, clips: dims.0, frames: dims.1 })
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.digits$}"))
}

fn write_plots(r: &AllReport, out: &Path) -> Result<()> {
    if let Some(compute) = &r.compute {
        let pts = |f: &dyn Fn(&ComputeRow) -> f64| compute.iter().map(|c| (c.context as f64, f(c))).collect::<Vec<_>>();
        let (om, gm) = (pts(&|c| c.ours_ms), pts(&|c| c.gpt2_ms));
        line_plot(&out.join("compute_ms.png"), "time per generated frame", "context frames", "ms", &[Series { name: "DrivingWorld", points: &om }, Series { name: "GPT-2", points: &gm }], false)?;
        let (of, gf) = (pts(&|c| c.ours_gflop), pts(&|c| c.gpt2_gflop));
        line_plot(&out.join("compute_gflop.png"), "computed GFLOP per generated frame", "context frames", "GFLOP", &[Series { name: "DrivingWorld", points: &of }, Series { name: "GPT-2", points: &gf }], false)?;
    }
    if let Some(world) = &r.world {
        let curves: Vec<(String, Vec<(f64, f64)>)> = world.paths.iter().map(|(k, p)| (k.clone(), p.psnr_per_frame.iter().enumerate().map(|(i, &v)| ((i + 1) as f64, v)).collect())).collect();
        let series: Vec<Series> = curves.iter().map(|(k, p)| Series { name: k, points: p }).collect();
        line_plot(&out.join("controllability_psnr.png"), "generated vs true future along each path", "future frame", "PSNR (dB)", &series, false)?;
    }
    if let Some(drift) = &r.drift {
        let mid = |w: &DriftWindow| (w.first + w.last) as f64 / 2.0;
        let psnr: Vec<(f64, f64)> = drift.windows.iter().map(|w| (mid(w), w.psnr)).collect();
        line_plot(&out.join("drift_psnr.png"), "long rollouts vs the true drive", "future frame (window centre)", "PSNR (dB)", &[Series { name: "PSNR", points: &psnr }], false)?;
        let fvd: Vec<(f64, f64)> = drift.windows.iter().filter_map(|w| w.fvd.map(|v| (mid(w), v))).collect();
        let fid: Vec<(f64, f64)> = drift.windows.iter().filter_map(|w| w.fid.map(|v| (mid(w), v))).collect();
        if !fvd.is_empty() || !fid.is_empty() {
            line_plot(&out.join("drift_fid_fvd.png"), "long rollouts vs the true drive", "future frame (window centre)", "distance", &[Series { name: "FID", points: &fid }, Series { name: "FVD", points: &fvd }], false)?;
        }
    }
    Ok(())
}

/// What a report says of a section it did not run.
const NOT_RUN: &str = "Not run in this report (see `--sections`).\n";

/// Where the README quotes the summary (`--readme`).
pub const SUMMARY_BEGIN: &str = "<!-- eval all: begin -->";
pub const SUMMARY_END: &str = "<!-- eval all: end -->";

/// `text` with its block between the summary markers replaced by `summary`.
pub fn with_summary(text: &str, summary: &str) -> Result<String> {
    let (Some(begin), Some(end)) = (text.find(SUMMARY_BEGIN), text.find(SUMMARY_END)) else {
        anyhow::bail!("no `{SUMMARY_BEGIN}` ... `{SUMMARY_END}` block to put the summary in");
    };
    ensure!(begin < end, "`{SUMMARY_END}` comes before `{SUMMARY_BEGIN}`");
    Ok(format!("{}{SUMMARY_BEGIN}\n{summary}{}", &text[..begin], &text[end..]))
}

/// The headline numbers, one table for the project README to quote whole.
pub const SUMMARY_FILE: &str = "summary.md";

/// Ratios per horizon as percentages, `13% / 18% / 24%` (`-` when there are none).
fn join_percent(m: &BTreeMap<String, f64>) -> String {
    let v: Vec<String> = m.values().map(|x| format!("{:.0}%", 100.0 * x)).collect();
    if v.is_empty() { "-".into() } else { v.join(" / ") }
}

fn summary_md(r: &AllReport) -> String {
    let mut rows: Vec<[String; 3]> = Vec::new();
    let mut row = |what: &str, value: String, reference: String| rows.push([what.to_string(), value, reference]);
    let join = |m: &BTreeMap<String, f64>, digits: usize| -> String {
        let v: Vec<String> = m.values().map(|x| format!("{x:.digits$}")).collect();
        if v.is_empty() { "-".into() } else { v.join(" / ") }
    };
    // The horizons a map holds, `1 / 2 / 3 s` (short rollouts reach fewer).
    let horizons = |m: &BTreeMap<String, f64>| format!("{} s", m.keys().map(|k| k.trim_end_matches('s')).collect::<Vec<_>>().join(" / "));
    if let Some(t) = &r.tokenizer {
        let q = |q: &TokenizerQuality| format!("{:.2} dB / {:.3} / {:.2} / {:.1}% / {} / {}", q.psnr, q.ssim, q.flicker, 100.0 * q.code_usage, opt(q.fid, 1), opt(q.fvd, 0));
        if let Some(temporal) = t.get("temporal") {
            let base = t.get("per_frame").map_or("no per-frame baseline".into(), |b| format!("per-frame: {}", q(b)));
            row("Tokenizer (Table 1): PSNR / SSIM / flicker / code usage / FID / FVD", q(temporal), base);
        }
        if let (Some(equal), Some(base)) = (t.get(EQUAL_BUDGET_ROW), t.get("per_frame")) {
            row("Tokenizer (Table 1) at the per-frame baseline's budget: temporal", q(equal), format!("per-frame: {}", q(base)));
        }
    }
    if let Some(w) = &r.world {
        for (k, p) in w.paths.iter().filter(|(k, _)| ["recorded", "straight", "wide-left", "left"].contains(&k.as_str())) {
            row(&format!("World model, `{k}` path: PSNR against the true future"), format!("{:.2} dB", p.psnr), format!("tokenizer ceiling {:.2} dB", p.tokenizer_psnr));
            row(&format!("World model, `{k}` path: path error {}", horizons(&p.path_error_m)), format!("{} m", join(&p.path_error_m, 2)), format!("floor on tokenized true frames {} m", join(&p.tokenizer_error_m, 2)));
            row(&format!("World model, `{k}` path: heading error {}", horizons(&p.heading_error_deg)), format!("{} deg", join(&p.heading_error_deg, 1)), format!("floor {} deg", join(&p.tokenizer_heading_error_deg, 1)));
        }
        for (k, g) in r.world_guided.iter().flat_map(|g| &g.paths).filter(|(k, _)| ["recorded", "wide-left", "left"].contains(&k.as_str())) {
            let plain = w.paths.get(k);
            let steered = |p: &PathReport| match p.turn_ratio.is_empty() {
                true => format!("{} deg", join(&p.heading_error_deg, 1)),
                false => format!("{} deg, {} of the turn", join(&p.heading_error_deg, 1), join_percent(&p.turn_ratio)),
            };
            row(
                &format!("World model with pose guidance {GUIDANCE}, `{k}` path: heading error {}, share of the turn steered", horizons(&g.heading_error_deg)),
                steered(g),
                plain.map_or(String::new(), |p| format!("unguided {}", steered(p))),
            );
        }
        if w.fid.is_some() || w.fvd.is_some() {
            row(&format!("World model: FID / FVD ({} frames, the paths that reach them)", w.frames), format!("{} / {}", opt(w.fid, 1), opt(w.fvd, 0)), format!("tokenizer floor {} / {}", opt(w.tokenizer_fid, 1), opt(w.tokenizer_fvd, 0)));
        }
        if let Some(pl) = &w.planning {
            row(&format!("Planning (Table 2): L2 {}, collision rate", horizons(&pl.l2_m)), format!("{} m, {:.0}%", join(&pl.l2_m, 2), 100.0 * pl.collision_rate), format!("logged drives collide in {:.0}%", 100.0 * pl.logged_collision_rate));
        }
    }
    if let Some(ab) = r.ablation.as_ref().map(|t| &t.rows) {
        for name in PAPER_ORDER.iter().chain(&["model", FLOOR_ROW]) {
            if let Some(at) = ab.get(*name).filter(|at| !at.is_empty()) {
                let frames: Vec<&str> = at.keys().map(String::as_str).collect();
                row(&format!("Ablation (Table 3) `{name}`: FVD {} frames", frames.join(" / ")), join(at, 0), String::new());
            }
        }
        let verdicts: Vec<String> = FVD_HORIZONS.iter().filter_map(|&h| Some(format!("{h}f: {}", ranking(ab, h)?.join(" < ")))).collect();
        if !verdicts.is_empty() {
            row("Ablation (Table 3): ordering", verdicts.join("; "), "paper: full < no-rms < no-ba < neither".into());
        }
    }
    if let Some(c) = r.compute.as_ref().and_then(|c| c.last()) {
        row(&format!("Compute (Fig. 6) at {} context frames: GFLOP / ms per frame", c.context), format!("{:.2} / {:.0}", c.ours_gflop, c.ours_ms), format!("GPT-2 {:.2} / {:.0}", c.gpt2_gflop, c.gpt2_ms));
    }
    if let Some(one) = r.stream.as_ref().and_then(|st| st.rollouts.iter().find(|b| b.branches == 1 && b.guidance == 1.0)) {
        let two = r.stream.as_ref().and_then(|st| st.rollouts.iter().find(|b| b.branches == 2));
        let on = r.stream.as_ref().and_then(|st| st.host.as_ref()).map_or("this machine".to_string(), |h| h.to_string());
        row(&format!("Explorer stream (decoded frames, {on}): frames/s, first frame new scene / scene open"), format!("{:.1} frames/s, {:.0} / {:.0} ms", one.frames_per_s, one.ms_to_first_frame, one.ms_to_first_frame_cached), two.map_or(String::new(), |t| format!("two branches {:.1} frames/s each, {:.0} / {:.0} ms", t.frames_per_s, t.ms_to_first_frame, t.ms_to_first_frame_cached)));
    }
    if let Some(d) = &r.dilution {
        let mean = |name: &str| d.series.get(name).filter(|v| !v.is_empty()).map(|v| v.iter().map(|p| p.share).sum::<f64>() / v.len() as f64);
        if let (Some(on), Some(off)) = (mean("with BA (as trained)"), mean("without BA (switched at inference)")) {
            row("Attention dilution (Fig. 3): pose tokens' share of image-token attention, mean over layers", format!("{:.2}% with balanced attention", 100.0 * on), format!("{:.2}% without", 100.0 * off));
        }
    }
    if let Some(d) = &r.drift {
        if let (Some(first), Some(last)) = (d.windows.first(), d.windows.last()) {
            let w = |x: &DriftWindow| format!("{:.2} dB, FVD {}", x.psnr, opt(x.fvd, 0));
            row(&format!("Long rollouts ({} frames): frames {}-{} vs {}-{}", d.frames, first.first, first.last, last.first, last.last), w(first), w(last));
        }
    }
    if let Some(m) = &r.motion {
        let path = |a: &MotionAccuracy| a.path_error_m.iter().map(|(_, e)| format!("{e:.2}")).collect::<Vec<_>>().join(" / ");
        let at: Vec<String> = m.tokenized.path_error_m.iter().map(|(h, _)| format!("{}", *h as f64 / 10.0)).collect();
        row(&format!("Ego-motion estimator on tokenized test frames: dx error per step, path {} s", at.join(" / ")), format!("{:.3} m, {} m", m.tokenized.dx_mae_m, path(&m.tokenized)), format!("rendered frames {:.3} m, {} m", m.rendered.dx_mae_m, path(&m.rendered)));
    }
    let mut s = String::from("| measure | value | reference |\n|---|---|---|\n");
    for [what, value, reference] in rows {
        let _ = writeln!(s, "| {what} | {value} | {reference} |");
    }
    s
}

fn markdown(r: &AllReport) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# DrivingWorld Explorer: results on the bundled world\n");
    let hashes = match (&r.world_sha256, &r.tokenizer_sha256) {
        (Some(w), Some(t)) => format!(" (world model sha256 `{}`, tokenizer `{}`)", &w[..12.min(w.len())], &t[..12.min(t.len())]),
        _ => String::new(),
    };
    let _ = writeln!(s, "Model: `{}`{hashes}{}. Regenerate with:\n\n```\n{}\n```\n", r.model, if r.quick { " (**quick mode: few clips, smoke-test numbers only**)" } else { "" }, r.commands[0]);
    if !r.kept_sections.is_empty() {
        let _ = writeln!(s, "Finished over several runs: {} measured by an earlier run of the same build (sha256 `{}`) on the same weights, data and arguments, kept in `{}/`.\n", r.kept_sections.join(", "), &r.build_sha256[..12.min(r.build_sha256.len())], kept::KEPT_DIR);
    }
    if r.commands.len() > 1 {
        let _ = writeln!(s, "Parts on their own:\n\n```\n{}\n```\n", r.commands[1..].join("\n"));
    }
    tokenizer_md(&mut s, r);
    world_md(&mut s, r);
    ablation_md(&mut s, r);
    compute_md(&mut s, r);
    dilution_md(&mut s, r);
    drift_md(&mut s, r);
    motion_md(&mut s, r);
    s
}

fn motion_md(s: &mut String, r: &AllReport) {
    let _ = writeln!(s, "## 8. The ruler of path following: ego-motion estimator accuracy\n");
    let Some(m) = &r.motion else {
        let _ = writeln!(s, "{NOT_RUN}");
        return;
    };
    let _ = writeln!(
        s,
        "The estimator that reads the driven path from video (section 2), against the logged poses of the first {} test clips: mean absolute error per step, and the error of the path integrated from its steps. Generated video is decoded by the tokenizer, so the tokenized row is the one that applies to it.\n",
        m.clips
    );
    let _ = writeln!(s, "| frames | steps | dx (m) | dy (m) | yaw (deg) | path 1 s / 2 s / 3 s (m) |\n|---|---|---|---|---|---|");
    for (name, acc) in [("rendered", &m.rendered), ("tokenized", &m.tokenized)] {
        let path: Vec<String> = acc.path_error_m.iter().map(|(_, e)| format!("{e:.2}")).collect();
        let _ = writeln!(s, "| {name} | {} | {:.3} | {:.4} | {:.3} | {} |", acc.steps, acc.dx_mae_m, acc.dy_mae_m, acc.yaw_mae_deg, path.join(" / "));
    }
    let _ = writeln!(s);
}

fn tokenizer_md(s: &mut String, r: &AllReport) {
    let _ = writeln!(s, "## 1. Tokenizer (paper Table 1)\n");
    let Some(tokenizer) = &r.tokenizer else {
        let _ = writeln!(s, "{NOT_RUN}");
        return;
    };
    let files: Vec<String> = tokenizer.iter().map(|(n, q)| format!("{n}: `{}`", q.checkpoint.display())).collect();
    let _ = writeln!(s, "Held-out test clips, reconstruction against the original frames ({}).\n", files.join(", "));
    let _ = writeln!(s, "| tokenizer | FVD | FID | PSNR (dB) | PSNR before the codebook (dB) | PSNR top / middle / bottom third (dB) | SSIM | flicker (8-bit levels) | code usage |\n|---|---|---|---|---|---|---|---|---|");
    for (name, q) in tokenizer {
        let _ = writeln!(
            s,
            "| {name} | {} | {} | {:.2} | {:.2} | {:.2} / {:.2} / {:.2} | {:.4} | {:.2} | {:.1}% |",
            opt(q.fvd, 1),
            opt(q.fid, 1),
            q.psnr,
            q.psnr_unquantized,
            q.psnr_bands[0],
            q.psnr_bands[1],
            q.psnr_bands[2],
            q.ssim,
            q.flicker,
            100.0 * q.code_usage
        );
    }
    if !tokenizer.contains_key("per_frame") {
        let _ = writeln!(s, "\nThe per-frame baseline was not given (`--per-frame-tokenizer`), so its row is missing.");
    }
    if tokenizer.contains_key(EQUAL_BUDGET_ROW) {
        let _ = writeln!(s, "\n`{EQUAL_BUDGET_ROW}` is a temporal tokenizer trained with the per-frame baseline's budget (`--equal-budget-tokenizer`): the temporal layers' effect is that row against `per_frame`; `temporal` is the tokenizer under test, trained longer.");
    }
    for name in tokenizer.keys() {
        let _ = writeln!(s, "\n{name}, the first test clip: frames, reconstructions and their error (x 4):\n\n![{name} reconstructions](tokenizer_{name}.png)");
    }
    let _ = writeln!(s);
}

fn world_md(s: &mut String, r: &AllReport) {
    let _ = writeln!(s, "## 2. Controllability against the true future\n");
    let Some(w) = &r.world else {
        let _ = writeln!(s, "{NOT_RUN}\n## 3. Planning (paper Table 2)\n\n{NOT_RUN}");
        return;
    };
    let _ = writeln!(
        s,
        "{} test contexts of {} frames, {} future frames per path, seed {}, {}. The world renders the TRUE future along the same path; path error is the ego-motion estimator's reading of the generated video against the requested path. In brackets: the same estimator on the true frames (its own floor) and on the true frames passed through the tokenizer (the floor of a perfect world model on this tokenizer); the tokenizer column is the PSNR of that reconstruction, the ceiling of the model's PSNR.\n",
        w.clips, w.context_frames, w.frames, w.seed, sampling_of(&w.sampling)
    );
    let _ = writeln!(s, "| path | PSNR (dB) | tokenizer PSNR (dB) | SSIM | path error 1 s / 2 s / 3 s (m) [true frames / tokenized] | heading error 1 s / 2 s / 3 s (deg) [true frames / tokenized] |\n|---|---|---|---|---|---|");
    // `1s 3.25 [1.54 / 2.15], ...`: the model's error at each horizon and its two floors.
    let errors = |model: &BTreeMap<String, f64>, truth: &BTreeMap<String, f64>, tokenized: &BTreeMap<String, f64>, digits: usize| -> String {
        let at = |m: &BTreeMap<String, f64>, h: &String| opt(m.get(h).copied(), digits);
        let parts: Vec<String> = model.iter().map(|(h, e)| format!("{h} {e:.digits$} [{} / {}]", at(truth, h), at(tokenized, h))).collect();
        if parts.is_empty() { "-".into() } else { parts.join(", ") }
    };
    for (k, p) in &w.paths {
        let position = errors(&p.path_error_m, &p.estimator_error_m, &p.tokenizer_error_m, 2);
        let heading = errors(&p.heading_error_deg, &p.estimator_heading_error_deg, &p.tokenizer_heading_error_deg, 1);
        let _ = writeln!(s, "| {k} | {:.2} | {:.2} | {:.3} | {position} | {heading} |", p.psnr, p.tokenizer_psnr, p.ssim);
    }
    let _ = writeln!(s, "| all | {:.2} | | {} | | |\n", w.psnr, opt(w.ssim, 3));
    if let Some(g) = &r.world_guided {
        let _ = writeln!(
            s,
            "Steering, and pose guidance (not in the paper): the share of each path's requested turn (heading change since the last context frame) that the estimator reads in the generated video, over the rollouts whose path turns by more than 2 degrees; in brackets the same on the tokenized true frames. Then the same paths with pose guidance {GUIDANCE}: every branch is run again with the same speed but no turn or side step, and image tokens are drawn from the path's logits pushed away from that reference's (`--guidance`, the explorer's \"Steering guidance\").\n"
        );
        let _ = writeln!(s, "| path | pose guidance | PSNR (dB) | path error 1 s / 2 s / 3 s (m) | heading error 1 s / 2 s / 3 s (deg) | share of the turn steered [tokenized true frames] |\n|---|---|---|---|---|---|");
        let turn = |p: &PathReport| -> String {
            let parts: Vec<String> = p.turn_ratio.iter().map(|(h, t)| format!("{h} {:.0}% [{}]", 100.0 * t, p.tokenizer_turn_ratio.get(h).map_or("-".into(), |v| format!("{:.0}%", 100.0 * v)))).collect();
            if parts.is_empty() { "-".into() } else { parts.join(", ") }
        };
        let values = |m: &BTreeMap<String, f64>, digits: usize| m.values().map(|x| format!("{x:.digits$}")).collect::<Vec<_>>().join(" / ");
        for (k, gp) in &g.paths {
            for (scale, p) in [("off".to_string(), w.paths.get(k)), (GUIDANCE.to_string(), Some(gp))] {
                if let Some(p) = p {
                    let _ = writeln!(s, "| {k} | {scale} | {:.2} | {} | {} | {} |", p.psnr, values(&p.path_error_m, 2), values(&p.heading_error_deg, 1), turn(p));
                }
            }
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(
        s,
        "Does the model read its poses? The teacher-forced NLL of each path's true future frames after the context (nats per image token, the first frames the model's window holds), under the path's own pose tokens and under the other paths'; a model that ignores its poses prefers its own in 50%.\n"
    );
    let _ = writeln!(s, "| path | frames | NLL own poses | NLL other poses | own likelier |\n|---|---|---|---|---|");
    for (k, p) in &w.paths {
        let l = &p.pose_likelihood;
        let _ = writeln!(s, "| {k} | {} | {:.4} | {} | {} |", l.frames, l.nll_own_poses, opt(l.nll_other_poses, 4), l.own_preferred.map_or("-".into(), |v| format!("{:.0}%", 100.0 * v)));
    }
    let _ = writeln!(s);
    let _ = writeln!(
        s,
        "FID {} and FVD {} of the generated against the true futures; the tokenizer's reconstructions of the same futures score FID {} and FVD {} (the floor: with this few clips neither is near 0).\n\n![PSNR per future frame](controllability_psnr.png)\n",
        opt(w.fid, 1),
        opt(w.fvd, 1),
        opt(w.tokenizer_fid, 1),
        opt(w.tokenizer_fvd, 1)
    );

    let _ = writeln!(s, "## 3. Planning (paper Table 2)\n");
    match &w.planning {
        Some(pl) => {
            let _ = writeln!(s, "The model drives itself from {} contexts; L2 of its poses to the logged drive, and the share of plans that hit a vehicle (world collision query).\n", pl.rollouts);
            let _ = writeln!(s, "| L2 1 s | L2 2 s | L2 3 s | collision rate | logged drives' rate |\n|---|---|---|---|---|");
            let l = |h: &str| opt(pl.l2_m.get(h).copied(), 2);
            let _ = writeln!(s, "| {} | {} | {} | {:.1}% | {:.1}% |", l("1s"), l("2s"), l("3s"), 100.0 * pl.collision_rate, 100.0 * pl.logged_collision_rate);
        }
        None => {
            let _ = writeln!(s, "The model does not drive itself: no planning numbers.");
        }
    }
    let _ = writeln!(s);
}

/// The paper's Table 3 ordering, best (lowest FVD) first.
const PAPER_ORDER: [&str; 4] = ["full", "no-rms", "no-ba", "neither"];

/// The four Table 3 rows from best (lowest FVD at `h` frames) to worst; None unless all have it.
fn ranking(ablation: &BTreeMap<String, BTreeMap<String, f64>>, h: usize) -> Option<Vec<&'static str>> {
    let mut ranked: Vec<(&'static str, f64)> = PAPER_ORDER.iter().map(|n| Some((*n, *ablation.get(*n)?.get(&h.to_string())?))).collect::<Option<_>>()?;
    ranked.sort_by(|a, b| a.1.total_cmp(&b.1));
    Some(ranked.iter().map(|r| r.0).collect())
}

/// Whether the four variants rank at horizon `h` as in the paper, in words; None unless
/// all four have an FVD there.
fn ordering_verdict(ablation: &BTreeMap<String, BTreeMap<String, f64>>, h: usize) -> Option<String> {
    let order = ranking(ablation, h)?;
    let paper = PAPER_ORDER.join(" < ");
    Some(if order == PAPER_ORDER {
        format!("{} (the paper's order)", order.join(" < "))
    } else {
        let best = if order[0] == "full" { "full is still best" } else { "full is not best" };
        format!("{}; the paper has {paper} ({best})", order.join(" < "))
    })
}

fn ablation_md(s: &mut String, r: &AllReport) {
    let _ = writeln!(s, "## 4. Ablation (paper Table 3): FVD by horizon\n");
    let Some(table) = &r.ablation else {
        let _ = writeln!(s, "{NOT_RUN}");
        return;
    };
    let ablation = &table.rows;
    let _ = writeln!(
        s,
        "As the paper scores logged drives: {} new drives of the data policy in test-split worlds; each model gets the first {} frames and follows the drive's logged path for {} frames ({}, the same seeds for every row); FVD of the first 10 / 25 / 40 frames against the true drives.\n",
        table.clips, table.context_frames, table.frames, sampling_of(&table.sampling)
    );
    let hs: Vec<String> = FVD_HORIZONS.iter().map(|h| format!("FVD {h}f")).collect();
    let _ = writeln!(s, "| variant | {} |\n|---|{}", hs.join(" | "), "---|".repeat(hs.len()));
    // The variants in the paper's order, then the model under test and the floor.
    let mut names: Vec<&String> = PAPER_ORDER.iter().filter_map(|n| ablation.get_key_value(*n).map(|(k, _)| k)).collect();
    names.extend(ablation.keys().filter(|k| !PAPER_ORDER.contains(&k.as_str()) && k.as_str() != FLOOR_ROW));
    names.extend(ablation.get_key_value(FLOOR_ROW).map(|(k, _)| k));
    for (name, at) in names.into_iter().map(|n| (n, &ablation[n])) {
        let cells: Vec<String> = FVD_HORIZONS.iter().map(|h| opt(at.get(&h.to_string()).copied(), 1)).collect();
        let _ = writeln!(s, "| {name} | {} |", cells.join(" | "));
    }
    let _ = writeln!(s, "\n`model` is the model under test; `{FLOOR_ROW}` is the tokenizer's reconstructions of the same true futures (what a perfect world model would score); the other rows are the ablation variants (`--variant`, else the shipped `models/weights/ablation/world-*.safetensors`; `scripts/ablations.sh` trains full / no-ba / no-rms / neither at one equal budget, so compare those rows with each other).");
    if !ablation.keys().any(|k| k != "model" && k != FLOOR_ROW) {
        let _ = writeln!(s, "No ablation variants were given (`--variant NAME=PATH`) or shipped.");
    }
    for h in FVD_HORIZONS {
        if let Some(line) = ordering_verdict(ablation, h) {
            let _ = writeln!(s, "- FVD {h}f: {line}");
        }
    }
    if ablation.values().all(|at| at.is_empty()) {
        let _ = writeln!(s, "No FVD was computed (`--distribution false`, or rollouts shorter than 10 frames).");
    }
    let _ = writeln!(s);
}

fn compute_md(s: &mut String, r: &AllReport) {
    let _ = writeln!(s, "## 5. Compute per generated frame (paper Fig. 6)\n");
    let Some(compute) = &r.compute else {
        let _ = writeln!(s, "{NOT_RUN}");
        return;
    };
    let _ = writeln!(s, "For {}: computed from the config (2 FLOPs per multiply-add of every matmul; f32 KV caches) and measured on this machine (random weights of the same config; one stream).\n", r.compute_config);
    let _ = writeln!(s, "| context | GFLOP ours | GFLOP GPT-2 | ms ours | ms GPT-2 | GFLOP/s ours | cache MB ours (measured) | cache MB GPT-2 (measured) |\n|---|---|---|---|---|---|---|---|");
    for c in compute {
        let _ = writeln!(
            s,
            "| {} | {:.3} | {:.3} | {:.1} | {:.1} | {:.1} | {:.2} ({:.2}) | {:.2} ({:.2}) |",
            c.context, c.ours_gflop, c.gpt2_gflop, c.ours_ms, c.gpt2_ms, c.ours_gflop / (c.ours_ms / 1e3), c.ours_cache_mb, c.ours_measured_cache_mb, c.gpt2_cache_mb, c.gpt2_measured_cache_mb
        );
    }
    let _ = writeln!(s, "\n![ms per frame](compute_ms.png) ![GFLOP per frame](compute_gflop.png)\n");
    if let Some(st) = &r.stream {
        let _ = writeln!(s, "What the explorer streams with the model under test ({}): decoded frames through its generator (context encoding, prefill, tokens and decode), {}-frame rollouts from a bundled-world scene along the straight preset, with the left curve as a second branch, and the left curve alone under pose guidance (twice the world-model rows); candle's threads sized as `serve` sizes them; the same as `bench --what stream`.\n", st.generator, st.rollouts.first().map_or(0, |r| r.frames));
        let repeats = st.rollouts.first().map_or(1, |r| r.repeats);
        if repeats > 1 {
            let _ = writeln!(s, "Medians of {repeats} fresh generators, [lowest-highest] beside them.\n");
        }
        let _ = writeln!(s, "| branches | pose guidance | first frame (ms), new scene | first frame (ms), scene open | frames/s per branch |\n|---|---|---|---|---|");
        for b in &st.rollouts {
            let [cold, open, rate] = b.cells();
            let guidance = if b.guidance == 1.0 { "off".to_string() } else { b.guidance.to_string() };
            let _ = writeln!(s, "| {} | {guidance} | {cold} | {open} | {rate} |", b.branches);
        }
        let _ = writeln!(s);
    }
}

fn dilution_md(s: &mut String, r: &AllReport) {
    let _ = writeln!(s, "## 6. Attention dilution (paper Fig. 3)\n");
    let Some(dilution) = &r.dilution else {
        let _ = writeln!(s, "{NOT_RUN}");
        return;
    };
    let _ = writeln!(s, "Share of the attention of image-token queries that goes to the pose tokens, mean over heads, on {} test clips of {} frames. `uniform` is the share if every visible key got equal weight.\n", dilution.clips, dilution.frames);
    // The DrivingWorld series share one layer layout (fusion, then internal); GPT-2 has its own.
    let ours = |rows: &[PoseShare]| rows.first().is_some_and(|p| p.kind != dw_worldmodel::AttentionKind::Gpt2);
    if let Some(first) = dilution.series.values().find(|rows| ours(rows)) {
        let layers: Vec<String> = first.iter().map(|p| format!("{:?} {}", p.kind, p.layer).to_lowercase()).collect();
        let _ = writeln!(s, "| series | {} |\n|---|{}", layers.join(" | "), "---|".repeat(layers.len()));
        let uni: Vec<String> = first.iter().map(|p| format!("{:.2}%", 100.0 * p.uniform)).collect();
        let _ = writeln!(s, "| uniform | {} |", uni.join(" | "));
        for (name, rows) in &dilution.series {
            if ours(rows) && rows.len() == first.len() {
                let cells: Vec<String> = rows.iter().map(|p| format!("{:.2}%", 100.0 * p.share)).collect();
                let _ = writeln!(s, "| {name} | {} |", cells.join(" | "));
            }
        }
    }
    for (name, rows) in dilution.series.iter().filter(|(_, rows)| !ours(rows)) {
        let cells: Vec<String> = rows.iter().map(|p| format!("layer {}: {:.2}% (uniform {:.2}%)", p.layer, 100.0 * p.share, 100.0 * p.uniform)).collect();
        let _ = writeln!(s, "\n{name} (queries that predict image tokens): {}", cells.join(", "));
    }
    let _ = writeln!(s);
}

fn drift_md(s: &mut String, r: &AllReport) {
    let _ = writeln!(s, "## 7. Long rollouts: drift\n");
    let Some(d) = &r.drift else {
        let _ = writeln!(s, "{NOT_RUN}");
        return;
    };
    let _ = writeln!(
        s,
        "{} new long drives of the data policy in test-split worlds; the model gets {} context frames and follows the drive's path for {} frames ({}). Each {DRIFT_WINDOW}-frame window is scored against the same window of the true drive.\n",
        d.clips, d.context_frames, d.frames, sampling_of(&d.sampling)
    );
    let _ = writeln!(s, "| frames | PSNR (dB) | FID | FVD |\n|---|---|---|---|");
    for w in &d.windows {
        let _ = writeln!(s, "| {}-{} | {:.2} | {} | {} |", w.first, w.last, w.psnr, opt(w.fid, 1), opt(w.fvd, 1));
    }
    let _ = writeln!(s, "\n![drift PSNR](drift_psnr.png){}", if d.windows.iter().any(|w| w.fid.is_some()) { " ![drift FID/FVD](drift_fid_fvd.png)" } else { "" });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(rows: &[(&str, f64)]) -> BTreeMap<String, BTreeMap<String, f64>> {
        rows.iter().map(|(n, f)| (n.to_string(), BTreeMap::from([("10".to_string(), *f)]))).collect()
    }

    #[test]
    fn the_summary_replaces_the_readme_block() {
        let readme = format!("# T\n\nbefore\n{SUMMARY_BEGIN}\nold | table\n{SUMMARY_END}\nafter\n");
        let new = with_summary(&readme, "| a | b |\n").unwrap();
        assert_eq!(new, format!("# T\n\nbefore\n{SUMMARY_BEGIN}\n| a | b |\n{SUMMARY_END}\nafter\n"));
        assert_eq!(with_summary(&new, "| a | b |\n").unwrap(), new, "idempotent");
        assert!(with_summary("no markers", "x").unwrap_err().to_string().contains(SUMMARY_BEGIN));
        assert!(with_summary(&format!("{SUMMARY_END} {SUMMARY_BEGIN}"), "x").is_err());
    }

    #[test]
    fn the_ordering_verdict_compares_with_the_paper() {
        let paper = table(&[("full", 1.0), ("no-rms", 2.0), ("no-ba", 3.0), ("neither", 4.0), ("model", 0.5)]);
        assert_eq!(ordering_verdict(&paper, 10).unwrap(), "full < no-rms < no-ba < neither (the paper's order)");
        let swapped = table(&[("full", 1.0), ("no-rms", 3.0), ("no-ba", 2.0), ("neither", 4.0)]);
        assert_eq!(ordering_verdict(&swapped, 10).unwrap(), "full < no-ba < no-rms < neither; the paper has full < no-rms < no-ba < neither (full is still best)");
        let lost = table(&[("full", 5.0), ("no-rms", 3.0), ("no-ba", 2.0), ("neither", 4.0)]);
        assert!(ordering_verdict(&lost, 10).unwrap().ends_with("(full is not best)"));
        // A missing variant or horizon: no verdict.
        assert!(ordering_verdict(&table(&[("full", 1.0), ("no-ba", 2.0), ("neither", 3.0)]), 10).is_none());
        assert!(ordering_verdict(&paper, 25).is_none());
    }
}
