//! `drivingworld bench`: numbers for rendering and dataset reading. Benchmarks print
//! measurements; they never assert timings.

use crate::cli::BenchArgs;
use anyhow::{bail, ensure, Context as _, Result};
use dw_world::{policy, Camera, Renderer, World};
use rand::SeedableRng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, Serialize)]
struct RenderBench {
    height: u32,
    width: u32,
    supersample: u32,
    frames: usize,
    /// One thread.
    frames_per_s_1_thread: f64,
    /// All worker threads, one frame each at a time.
    frames_per_s_all_threads: f64,
    threads: usize,
    world_build_ms: f64,
}

pub fn run(a: BenchArgs) -> Result<()> {
    let what: Vec<&str> = a.what.split(',').map(str::trim).collect();
    let known = ["all", "render", "data", "tokenizer", "world", "stream"];
    if let Some(w) = what.iter().find(|w| !known.contains(w)) {
        bail!("unknown benchmark `{w}`; choose from {}", known.join(", "));
    }
    if a.frames == 0 {
        bail!("--frames must be at least 1");
    }
    let all = what.contains(&"all");
    let mut report = serde_json::Map::new();
    let host = dw_worldmodel::bench::Host::detect();
    if !a.json {
        println!("host: {host}");
    }
    report.insert("host".into(), serde_json::to_value(&host)?);
    if all || what.contains(&"render") {
        let mut rows = Vec::new();
        for (h, w, ss) in [(64, 128, 1), (64, 128, 2), (128, 256, 2)] {
            rows.push(bench_render(h, w, ss, a.frames)?);
        }
        if !a.json {
            println!("render (world seed 0, the data policy's poses):");
            for r in &rows {
                println!(
                    "  {}x{} ss{}: {:.1} frames/s on 1 thread, {:.1} frames/s on {} threads (world built in {:.0} ms)",
                    r.height, r.width, r.supersample, r.frames_per_s_1_thread, r.frames_per_s_all_threads, r.threads, r.world_build_ms
                );
            }
        }
        report.insert("render".into(), serde_json::to_value(rows)?);
    }
    if all || what.contains(&"data") {
        let v = super::data::bench_read(a.data.as_deref(), !a.json)?;
        report.insert("data".into(), v);
    }
    if all || what.contains(&"tokenizer") {
        report.insert("tokenizer".into(), bench_tokenizer(a.tokenizer.as_deref(), !a.json)?);
    }
    if all || what.contains(&"world") {
        report.insert("world".into(), bench_world(a.world.as_deref(), !a.json)?);
    }
    if all || what.contains(&"stream") {
        report.insert("stream".into(), bench_stream(a.checkpoint.as_deref(), !a.json)?);
    }
    if a.json {
        super::print_json(&report)?;
    }
    Ok(())
}

/// One streamed rollout: decoded frames as the explorer sends them, timed over
/// [`STREAM_REPEATS`] fresh generators (medians, with the spread beside them).
#[derive(Debug, Serialize, Deserialize)]
pub(crate) struct StreamBench {
    pub branches: usize,
    /// Pose guidance scale of the rollout (1: off; a guided branch runs a second row).
    pub guidance: f64,
    pub frames: usize,
    /// Fresh generators timed (1 in reports from before repeats were kept).
    #[serde(default = "one")]
    pub repeats: usize,
    /// From the request to the first decoded frame of every branch: context encoding,
    /// prefill, the first frame's tokens and its decode (a scene not generated from before).
    pub ms_to_first_frame: f64,
    /// The same from a context met before: the explorer encodes and prefills a scene's
    /// context when the scene is opened and keeps the latest ones (other paths, seeds,
    /// sampling), so only the first frame's tokens and decode remain.
    pub ms_to_first_frame_cached: f64,
    /// Decoded frames per second per branch after the first (median over every rollout).
    pub frames_per_s: f64,
    /// Lowest and highest of the repeats, for each of the three.
    #[serde(default)]
    pub spread: Option<StreamSpread>,
    /// Per-frame ms of each stage (the median repeat's scene-open run), for generators
    /// that keep them.
    #[serde(default)]
    pub stages: Option<dw_pipeline::StreamStages>,
}

/// `[lowest, highest]` over a stream row's repeats.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub(crate) struct StreamSpread {
    pub ms_to_first_frame: [f64; 2],
    pub ms_to_first_frame_cached: [f64; 2],
    pub frames_per_s: [f64; 2],
}

impl StreamBench {
    /// The first frame of a new scene and of an open one (ms) and the frames/s, as text, each
    /// with ` [lowest-highest]` when the spread was kept.
    pub(crate) fn cells(&self) -> [String; 3] {
        let cell = |v: f64, range: Option<[f64; 2]>, d: usize| match range {
            Some([lo, hi]) => format!("{v:.d$} [{lo:.d$}-{hi:.d$}]"),
            None => format!("{v:.d$}"),
        };
        let sp = self.spread;
        [
            cell(self.ms_to_first_frame, sp.map(|s| s.ms_to_first_frame), 0),
            cell(self.ms_to_first_frame_cached, sp.map(|s| s.ms_to_first_frame_cached), 0),
            cell(self.frames_per_s, sp.map(|s| s.frames_per_s), 1),
        ]
    }
}

fn one() -> usize {
    1
}

/// The median and `[lowest, highest]` of some timings.
fn median_and_range(mut xs: Vec<f64>) -> (f64, [f64; 2]) {
    xs.sort_by(f64::total_cmp);
    let n = xs.len();
    let median = if n % 2 == 1 { xs[n / 2] } else { 0.5 * (xs[n / 2 - 1] + xs[n / 2]) };
    (median, [xs[0], xs[n - 1]])
}

/// Streamed rollouts of one stream and of two branches, by [`measure_stream`].
#[derive(Debug, Serialize, Deserialize)]
pub(crate) struct StreamReport {
    pub generator: String,
    pub checkpoint: Option<String>,
    pub rollouts: Vec<StreamBench>,
    /// The machine it ran on (absent in reports from before it was kept).
    #[serde(default)]
    pub host: Option<dw_worldmodel::bench::Host>,
}

/// Frames of each streamed rollout, as the explorer's default request.
const STREAM_FRAMES: usize = 40;

/// Fresh generators each stream row is timed with: one run alone moved by ~20% between
/// reports on the same weights, and the median of 3 by as much on this shared machine.
const STREAM_REPEATS: usize = 5;

/// Pose guidance of the guided row of the stream bench.
const STREAM_GUIDANCE: f64 = 2.0;

/// Sets `RAYON_NUM_THREADS` to one rollout stage's share of the cores while it lives,
/// unless the user set it: what `serve` does, so the stream is timed as the explorer runs.
struct StageThreads(bool);

impl StageThreads {
    fn set() -> Self {
        let unset = std::env::var_os("RAYON_NUM_THREADS").is_none();
        if unset {
            std::env::set_var("RAYON_NUM_THREADS", dw_pipeline::stage_threads().to_string());
        }
        Self(unset)
    }
}

impl Drop for StageThreads {
    fn drop(&mut self) {
        if self.0 {
            std::env::remove_var("RAYON_NUM_THREADS");
        }
    }
}

/// What a user of the explorer sees: the default world model (`checkpoint`, else the
/// shipped weights, else the tiny random model) generating and decoding frames through the
/// explorer's generator, from a bundled-world context along the straight preset, with the
/// left curve as a second branch, and the left curve alone under pose guidance. Unlike
/// `world`, which times the world model's tokens alone, this includes encoding the context
/// and decoding every frame. Candle's threads are sized as `serve` sizes them.
fn measure_stream(checkpoint: Option<&Path>) -> Result<StreamReport> {
    let _threads = StageThreads::set();
    use crate::server::generator::{BranchSpec, CancelToken, Generator, RolloutRequest, Sampling};
    use crate::server::scenes::{SceneCatalog, SceneId};
    let limits = crate::server::protocol::Limits::default();
    let load = || crate::server::load_model_generator(checkpoint, limits.max_frames);
    // The first rollout's generator is the one read for its info (its cache still empty).
    // It is warmed up as `serve` warms its default generator before it listens; what that
    // pays for (thread pools, buffers) is the process's, so later generators find it done.
    let mut unused = Some(load()?);
    unused.as_ref().expect("just loaded").warm_up()?;
    let info = unused.as_ref().expect("just loaded").info();
    let catalog = SceneCatalog::new(None, dw_world::Camera::default())?;
    let ctx = catalog.context(&SceneId::World { seed: 0, clip: 0 }, info.context.default, info.frame_size)?;
    let last = ctx.last_pose();
    let speed = crate::server::paths::default_speed(&ctx.poses[ctx.poses.len().saturating_sub(2)..], ctx.fps);
    let branch = |kind: &str| -> Result<BranchSpec> {
        let points = crate::server::paths::preset(kind, speed, STREAM_FRAMES)?;
        Ok(BranchSpec::Path { name: kind.into(), poses: crate::server::protocol::ego_to_world(&last, &points) })
    };
    let mut rows = Vec::new();
    for (kinds, guidance) in [(&["straight"][..], 1.0), (&["straight", "left"][..], 1.0), (&["left"][..], STREAM_GUIDANCE)] {
        let req = RolloutRequest {
            context: ctx.clone(),
            branches: kinds.iter().map(|k| branch(k)).collect::<Result<_>>()?,
            frames: STREAM_FRAMES,
            sampling: Sampling { guidance, ..Sampling::default() },
            seed: 0,
            attention: false,
            attention_map: None,
            cancel: CancelToken::new(),
        };
        let (mut cold, mut cached, mut rates, mut stages) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..STREAM_REPEATS {
            // A fresh generator, so the first run encodes the context and the second reuses it.
            let generator = match unused.take() {
                Some(g) => g,
                None => load()?,
            };
            for firsts in [&mut cold, &mut cached] {
                let t0 = Instant::now();
                let mut stream = generator.start(&req)?;
                stream.next_frame()?.context("the generator made no frame")?;
                let t1 = Instant::now();
                let mut n = 1;
                while stream.next_frame()?.is_some() {
                    n += 1;
                }
                ensure!(n == STREAM_FRAMES, "the generator stopped after {n} of {STREAM_FRAMES} frames");
                firsts.push((t1 - t0).as_secs_f64() * 1e3);
                rates.push((n - 1) as f64 / t1.elapsed().as_secs_f64());
                stages.extend(stream.stages());
            }
        }
        let (ms_to_first_frame, cold) = median_and_range(cold);
        let (ms_to_first_frame_cached, cached) = median_and_range(cached);
        // The stages of the run whose rate is the median.
        let median_stages = {
            let mut order: Vec<usize> = (0..rates.len()).collect();
            order.sort_by(|&a, &b| rates[a].total_cmp(&rates[b]));
            stages.get(order[order.len() / 2]).copied()
        };
        let (frames_per_s, rates) = median_and_range(rates);
        rows.push(StreamBench {
            branches: kinds.len(),
            guidance,
            frames: STREAM_FRAMES,
            repeats: STREAM_REPEATS,
            ms_to_first_frame,
            ms_to_first_frame_cached,
            frames_per_s,
            spread: Some(StreamSpread { ms_to_first_frame: cold, ms_to_first_frame_cached: cached, frames_per_s: rates }),
            stages: median_stages,
        });
    }
    Ok(StreamReport { generator: info.name, checkpoint: info.checkpoint, rollouts: rows, host: Some(dw_worldmodel::bench::Host::detect()) })
}

/// [`measure_stream`] in a fresh `drivingworld bench --what stream` process, as `serve`
/// would run: thread pools sized before anything else ran (a long-running evaluation's
/// pools slowed the stream by a third).
pub(crate) fn measure_stream_fresh(checkpoint: Option<&Path>) -> Result<StreamReport> {
    let exe = std::env::current_exe().context("the path of this program")?;
    let mut cmd = std::process::Command::new(exe);
    cmd.args(["bench", "--what", "stream", "--json"]);
    if let Some(c) = checkpoint {
        cmd.arg("--checkpoint").arg(c);
    }
    // Sized as a plain `serve` sizes them, whatever this process was given: an evaluation
    // run with RAYON_NUM_THREADS at every core would hand that to both of the rollout's stages.
    cmd.env("RAYON_NUM_THREADS", dw_pipeline::stage_threads().to_string());
    let out = cmd.stderr(std::process::Stdio::inherit()).output().context("running `bench --what stream`")?;
    ensure!(out.status.success(), "`bench --what stream` failed ({})", out.status);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).context("reading the JSON of `bench --what stream`")?;
    Ok(serde_json::from_value(v["stream"].clone()).context("the stream report of `bench --what stream`")?)
}

fn bench_stream(checkpoint: Option<&Path>, print: bool) -> Result<serde_json::Value> {
    let r = measure_stream(checkpoint)?;
    if print {
        println!("stream ({}: decoded frames through the explorer's generator, {STREAM_FRAMES} a rollout):", r.generator);
        for r in &r.rollouts {
            let guided = if r.guidance != 1.0 { format!(", guidance {}", r.guidance) } else { String::new() };
            let [cold, open, rate] = r.cells();
            println!(
                "  {} branch(es){guided}: first frame {cold} ms ({open} ms once the scene is open: its context encoded and prefilled), then {rate} frames/s per branch (medians of {} fresh generators [lowest-highest])",
                r.branches, r.repeats
            );
            if let Some(s) = &r.stages {
                println!(
                    "    per frame, side by side: world model {:.1} ms (next-frame step {:.1}, token loop {:.1}, sampling {:.1}), decode {:.1} ms",
                    s.world_ms, s.next_frame_ms, s.tokens_ms, s.sampling_ms, s.decode_ms
                );
            }
        }
    }
    let mut v = serde_json::to_value(&r)?;
    if let Some(one) = r.rollouts.iter().find(|r| r.branches == 1 && r.guidance == 1.0) {
        v["frames_per_s"] = one.frames_per_s.into();
        v["ms_to_first_frame"] = one.ms_to_first_frame.into();
        v["ms_to_first_frame_cached"] = one.ms_to_first_frame_cached.into();
    }
    Ok(v)
}

/// The shipped file if no path was given and it exists.
fn shipped(given: Option<&Path>, name: &str) -> Option<PathBuf> {
    given.map(Path::to_path_buf).or_else(|| Some(PathBuf::from("models/weights").join(name)).filter(|p| p.is_file()))
}

#[derive(Debug, Serialize)]
struct TokenizerBench {
    weights: String,
    threads: usize,
    /// Encoding a 16-frame clip, frames/s.
    encode_frames_per_s: f64,
    /// Decoding a 16-frame clip, frames/s.
    decode_frames_per_s: f64,
    /// Streaming decode (newest frame of a temporal window), frames/s.
    decode_last_frames_per_s: f64,
    /// Computed cost of a frame each way.
    gflop: dw_tokenizer::TokenizerCost,
}

fn bench_tokenizer(path: Option<&Path>, print: bool) -> Result<serde_json::Value> {
    let device = candle_core::Device::Cpu;
    let (model, weights) = match shipped(path, "tokenizer.safetensors") {
        Some(p) => (dw_tokenizer::load_with_stored_config(&p, &device)?, p.display().to_string()),
        None => {
            let vm = candle_nn::VarMap::new();
            let cfg = dw_tokenizer::TokenizerConfig::small();
            (dw_tokenizer::VideoTokenizer::new(&cfg, dw_tokenizer::seeded_var_builder(&vm, 0, candle_core::DType::F32, &device))?, "random small".into())
        }
    };
    let cfg = model.config().clone();
    let mut rows = Vec::new();
    for threads in [1, 2] {
        dw_worldmodel::bench::set_matmul_threads(threads);
        // The tokenizer's kernels split their work over the rayon pool they run in, so each
        // row runs in a pool of its own size: the global pool is sized once, by whatever ran
        // first, which gave both rows the same thread count.
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        let (tp, best) = pool.install(|| -> Result<_> {
            let tp = dw_tokenizer::bench::throughput(&model, 1, 16, 3)?;
            let window = cfg.temporal_window.max(1);
            let codes = candle_core::Tensor::zeros((1, window, cfg.latent_hw().0, cfg.latent_hw().1), candle_core::DType::U32, &device)?;
            model.decode_last(&codes)?;
            let mut best = f64::MAX;
            for _ in 0..5 {
                let t = Instant::now();
                model.decode_last(&codes)?;
                best = best.min(t.elapsed().as_secs_f64());
            }
            Ok((tp, best))
        })?;
        rows.push(TokenizerBench { weights: weights.clone(), threads, encode_frames_per_s: tp.encode_fps, decode_frames_per_s: tp.decode_fps, decode_last_frames_per_s: 1.0 / best, gflop: dw_tokenizer::TokenizerCost::of(&cfg) });
    }
    if print {
        let cost = dw_tokenizer::TokenizerCost::of(&cfg);
        println!(
            "tokenizer ({weights}, {}x{} -> {}x{} codes; {:.2} GFLOP to encode a frame, {:.2} to decode one):",
            cfg.image_height,
            cfg.image_width,
            cfg.latent_hw().0,
            cfg.latent_hw().1,
            cost.encode_gflop,
            cost.decode_gflop
        );
        for r in &rows {
            println!(
                "  {} thread(s): encode {:.1} frames/s, decode {:.1} frames/s, streaming decode of the newest frame {:.1} frames/s",
                r.threads, r.encode_frames_per_s, r.decode_frames_per_s, r.decode_last_frames_per_s
            );
        }
    }
    Ok(serde_json::to_value(rows)?)
}

fn bench_world(path: Option<&Path>, print: bool) -> Result<serde_json::Value> {
    let device = candle_core::Device::Cpu;
    let weights = shipped(path, "world.safetensors");
    let model: Option<dw_worldmodel::DrivingWorld> = weights.as_ref().map(|p| dw_worldmodel::load_model(p, &device)).transpose()?;
    let cfg = match &model {
        Some(m) => m.config().clone(),
        None => dw_worldmodel::WorldModelConfig::small(),
    };
    // Rollouts run on the weights themselves: f16-exact weights take the sampling loop's f16 path.
    let opts = dw_worldmodel::bench::BenchOptions { train_steps: 2, gpt2_train: false, ..Default::default() };
    let rep = dw_worldmodel::bench::run_bench(&cfg, &opts, model.as_ref(), &device)?;
    let one = rep.rollouts.iter().filter(|r| r.branches == 1).max_by(|a, b| a.frames_per_s.total_cmp(&b.frames_per_s));
    let mut v = serde_json::to_value(&rep)?;
    if let Some(one) = one {
        v["frames_per_s"] = one.frames_per_s.into();
        v["ms_to_first_frame"] = one.first_frame_ms.into();
    }
    if print {
        println!("world model ({} params, context {}):", cfg.param_count().total, cfg.context_frames);
        println!("  train step {}x{} frames: {:.0} ms ({:.0} tokens/s)", rep.train.batch, rep.train.frames, rep.train.ms_per_step, rep.train.tokens_per_s);
        for r in &rep.rollouts {
            let [next, tokens, sampling] = r.stage_ms;
            println!(
                "  {} branch(es), {} thread(s): {:.1} frames/s per stream, first frame {:.0} ms (prefill of {} frames), KV cache {:.1} MB; per frame: next-frame step {next:.1} ms, token loop {tokens:.1} ms, sampling {sampling:.1} ms",
                r.branches, r.threads, r.frames_per_s, r.first_frame_ms, r.context, r.cache_bytes as f64 / 1e6
            );
        }
        for c in &rep.compute {
            println!(
                "  one stream, {} thread(s): {:.2} GFLOP per frame x {:.1} frames/s = {:.1} GFLOP/s, {:.0}% of the machine's matmul peak ({:.0} GFLOP/s, 1024^3 f32)",
                c.threads,
                c.gflop_per_frame,
                c.frames_per_s,
                c.gflops,
                100.0 * c.share_of_peak,
                c.peak_gflops
            );
        }
        println!("  per-frame ms vs context (ours / GPT-2 baseline):");
        for p in &rep.sweep {
            println!("    {:>2} frames: {:.1} / {:.1} ms, cache {:.2} / {:.2} MB", p.context, p.ours_ms, p.gpt2_ms, p.ours_cache_bytes as f64 / 1e6, p.gpt2_cache_bytes as f64 / 1e6);
        }
    }
    Ok(v)
}

fn bench_render(height: u32, width: u32, supersample: u32, frames: usize) -> Result<RenderBench> {
    let t0 = Instant::now();
    let world = World::generate(0);
    let world_build_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let spec = policy::DriveSpec { frames, fps: dw_world::FPS, start_time: 0.0 };
    let drive = policy::drive(&world, &spec, &mut rng)?;
    let cam = Camera { supersample, ..Camera::with_size(height, width) };
    let r = Renderer::new(&world, cam)?;
    let t = Instant::now();
    for (k, p) in drive.poses.iter().enumerate() {
        std::hint::black_box(r.render(p, k as f64 / dw_world::FPS));
    }
    let one = frames as f64 / t.elapsed().as_secs_f64();
    let t = Instant::now();
    drive.poses.par_iter().enumerate().for_each(|(k, p)| {
        std::hint::black_box(r.render(p, k as f64 / dw_world::FPS));
    });
    let many = frames as f64 / t.elapsed().as_secs_f64();
    Ok(RenderBench {
        height,
        width,
        supersample,
        frames,
        frames_per_s_1_thread: one,
        frames_per_s_all_threads: many,
        threads: rayon::current_num_threads(),
        world_build_ms,
    })
}
