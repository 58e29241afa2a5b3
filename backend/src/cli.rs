//! Command-line arguments.

use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

/// DrivingWorld Explorer: a driving world model (video GPT) and its procedural world.
#[derive(Debug, Parser)]
#[command(name = "drivingworld", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// The bundled procedural driving world: render clips and maps.
    #[command(subcommand)]
    Sim(SimCommand),
    /// Datasets: generate and inspect.
    #[command(subcommand)]
    Data(DataCommand),
    /// Train models (resumable, with progress, checkpoints and loss curves).
    #[command(subcommand)]
    Train(TrainCommand),
    /// Measure models on held-out data.
    #[command(subcommand)]
    Eval(EvalCommand),
    /// Benchmarks that print numbers (rendering, dataset reading).
    Bench(BenchArgs),
    /// The explorer: web UI and websocket streaming of generated frames.
    Serve(crate::server::ServeArgs),
}

#[derive(Debug, Subcommand)]
pub enum TrainCommand {
    /// The temporal-aware VQ video tokenizer.
    Tokenizer(TrainTokenizerArgs),
}

#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// Tokenizer reconstruction: PSNR, SSIM, flicker, code usage per checkpoint.
    Tokenizer(EvalTokenizerArgs),
}

#[derive(Debug, Args)]
pub struct EvalTokenizerArgs {
    /// Tokenizer checkpoints (`NAME=PATH` or `PATH`; the name defaults to temporal /
    /// per_frame from the stored config). Repeat to compare variants.
    #[arg(long, required = true)]
    pub checkpoint: Vec<String>,
    /// Dataset folder.
    #[arg(long)]
    pub data: PathBuf,
    /// Split to evaluate.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Clips to evaluate (the first N of the split).
    #[arg(long, default_value_t = 40)]
    pub clips: usize,
    /// Frames per clip (from the clip's start).
    #[arg(long, default_value_t = 16)]
    pub frames: usize,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct TrainTokenizerArgs {
    /// Dataset folder (from `data make`): trains on `train`, validates on `val`.
    #[arg(long)]
    pub data: PathBuf,
    /// Architecture preset: tiny, small (the shipped default) or paper.
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Turn the temporal layers off (the per-frame baseline of the ablation).
    #[arg(long)]
    pub no_temporal: bool,
    /// Run folder: checkpoint/, log.jsonl, val.jsonl, loss.png, the f16 export.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue the checkpoint in --out (the schedule and seed come from it).
    #[arg(long)]
    pub resume: bool,
    /// Total optimisation steps (the cosine schedule's length).
    #[arg(long, default_value_t = 20_000)]
    pub steps: usize,
    /// Clips per batch.
    #[arg(long, default_value_t = 2)]
    pub batch: usize,
    /// Frames per clip window.
    #[arg(long, default_value_t = 4)]
    pub frames: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 4e-4)]
    pub lr: f64,
    /// Seed of the weights and the batch order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Validate every this many steps.
    #[arg(long, default_value_t = 250)]
    pub val_every: usize,
    /// Validation windows (fixed, from the val split).
    #[arg(long, default_value_t = 16)]
    pub val_windows: usize,
    /// Checkpoint at least this often, minutes.
    #[arg(long, default_value_t = 5.0)]
    pub ckpt_minutes: f64,
}

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Drive the data policy in a world and write the frames as PNGs plus poses.json.
    Render(RenderArgs),
    /// Write a bird's-eye map of a world region (PNG plus its transform as JSON).
    Bev(BevArgs),
}

#[derive(Debug, Args)]
pub struct CameraArgs {
    /// Frame height in pixels.
    #[arg(long, default_value_t = 64)]
    pub height: u32,
    /// Frame width in pixels.
    #[arg(long, default_value_t = 128)]
    pub width: u32,
    /// Supersamples per pixel along each axis (anti-aliasing).
    #[arg(long, default_value_t = 2)]
    pub supersample: u32,
}

#[derive(Debug, Args)]
pub struct RenderArgs {
    /// World seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Which clip of the world to drive (each index starts elsewhere).
    #[arg(long, default_value_t = 0)]
    pub clip: u64,
    /// Number of frames (10 per second).
    #[arg(long, default_value_t = 40)]
    pub frames: usize,
    /// Follow this path instead of the policy: a JSON list of {"x","y","yaw"} poses
    /// (world frame, metres, radians), one per frame; renders the counterfactual video.
    #[arg(long)]
    pub path: Option<PathBuf>,
    /// World time of the first frame when --path is given, seconds.
    #[arg(long, default_value_t = 0.0)]
    pub start_time: f64,
    /// Output folder (created).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub camera: CameraArgs,
    /// Also write sheet.png: this many frames, evenly spaced, side by side.
    #[arg(long)]
    pub sheet: Option<usize>,
    /// Print a JSON summary instead of text.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct BevArgs {
    /// World seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Centre the map on the start of this clip's drive (ignored with --x/--y).
    #[arg(long, default_value_t = 0)]
    pub clip: u64,
    /// Map centre x in world metres (with --y).
    #[arg(long, requires = "y")]
    pub x: Option<f64>,
    /// Map centre y in world metres (with --x).
    #[arg(long, requires = "x")]
    pub y: Option<f64>,
    /// Metres per pixel.
    #[arg(long, default_value_t = 0.25)]
    pub scale: f64,
    /// Image size in pixels.
    #[arg(long, default_value_t = 512)]
    pub size: u32,
    /// Ego heading up (default) or north (+y) up.
    #[arg(long)]
    pub north_up: bool,
    /// World time for the traffic, seconds.
    #[arg(long, default_value_t = 0.0)]
    pub time: f64,
    /// Output PNG; the transform goes next to it as .json.
    #[arg(long)]
    pub out: PathBuf,
    /// Draw the recorded drive of --clip on the map.
    #[arg(long)]
    pub with_path: bool,
    /// Number of frames of the drawn drive.
    #[arg(long, default_value_t = 60)]
    pub frames: usize,
}

#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// Generate a dataset of clips from the bundled world, split by world seed.
    Make(MakeArgs),
    /// Summarise a dataset, a split file or a clip folder, or say what is wrong with it.
    Inspect(InspectArgs),
}

#[derive(Debug, Args)]
pub struct MakeArgs {
    /// Output dataset folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Total number of clips.
    #[arg(long, default_value_t = 100)]
    pub clips: usize,
    /// Frames per clip.
    #[arg(long, default_value_t = 32)]
    pub frames: usize,
    /// Dataset seed: world seeds and splits derive from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Clips recorded in each world (all in the same split).
    #[arg(long, default_value_t = 4)]
    pub clips_per_world: usize,
    /// Share of worlds held out for validation and for test (each).
    #[arg(long, default_value_t = 0.1)]
    pub holdout: f64,
    #[command(flatten)]
    pub camera: CameraArgs,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Print a JSON summary instead of text.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct InspectArgs {
    /// A dataset folder, a .dwc split file, or a clip folder (000000.png.., pose.npy, yaw.npy).
    pub path: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// What to measure: render, data (comma-separated), or all.
    #[arg(long, default_value = "all")]
    pub what: String,
    /// Frames to render for the render benchmark.
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    /// Dataset to read for the data benchmark (default: a small one made in a temp dir).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}
