//! Speed helpers for the CLI `bench` (never called by tests): training step time, rollout
//! frames/s and time to first frame, and per-frame time / cache size against context
//! length for DrivingWorld and the GPT-2 baseline (paper Fig. 6), and the GFLOP/s a
//! stream achieves against the machine's matmul peak.
//!
//! Thread count: candle's CPU matmul reads `RAYON_NUM_THREADS` on every call, so
//! [`set_matmul_threads`] switches it between runs (small decode matmuls are often faster
//! on one thread).

use std::time::Instant;

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::WorldModelConfig;
use crate::cost;
use crate::gpt2::Gpt2Baseline;
use crate::init::seeded_var_builder;
use crate::model::DrivingWorld;
use crate::rollout::{Rollout, RolloutConfig};
use crate::sampler::{Sampler, SamplerConfig};
use crate::tokens::PoseTokens;
use crate::train::{TrainConfig, Trainer, WorldModel};

/// The machine a figure was measured on: every speed depends on it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Host {
    /// The CPU's model name (`/proc/cpuinfo`), with its family and model numbers, which
    /// name the generation where a hypervisor shortens the name (AMD family 23: Zen 1/2,
    /// 25: Zen 3/4, 26: Zen 5).
    pub cpu: String,
    /// Cores this process may use.
    pub cores: usize,
    /// The widest SIMD the kernels use here: avx512, avx2 or baseline.
    pub simd: String,
}

impl Host {
    pub fn detect() -> Self {
        let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let field = |key: &str| {
            info.lines().find_map(|l| {
                let (k, v) = l.split_once(':')?;
                (k.trim() == key).then(|| v.trim().to_string())
            })
        };
        let mut cpu = field("model name").unwrap_or_else(|| std::env::consts::ARCH.to_string());
        if let (Some(family), Some(model)) = (field("cpu family"), field("model")) {
            let generation = match (field("vendor_id").as_deref(), family.as_str()) {
                (Some("AuthenticAMD"), "23") => ", Zen 1/2",
                (Some("AuthenticAMD"), "25") => ", Zen 3/4",
                (Some("AuthenticAMD"), "26") => ", Zen 5",
                _ => "",
            };
            cpu = format!("{cpu} (family {family} model {model}{generation})");
        }
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        Self { cpu, cores, simd: simd_level().to_string() }
    }
}

impl std::fmt::Display for Host {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}, {} cores, {}", self.cpu, self.cores, self.simd)
    }
}

/// The widest SIMD level gemm and the multiversioned kernels pick on this CPU.
fn simd_level() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return "avx512";
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return "avx2";
        }
    }
    "baseline"
}

/// Sets the number of threads candle's matmuls use from now on (`RAYON_NUM_THREADS`).
/// Call it from the main thread before other threads run candle ops.
pub fn set_matmul_threads(n: usize) {
    // SAFETY-free in edition 2021; racy only if another thread reads the environment now.
    std::env::set_var("RAYON_NUM_THREADS", n.max(1).to_string());
}

/// CPU time of this process in ms (all threads). On a shared machine it is a steadier
/// measure of our own work than wall time; with one thread it approximates the wall time
/// of an idle machine.
#[cfg(unix)]
pub fn process_cpu_ms() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime only writes the timespec we pass.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 * 1e3 + ts.tv_nsec as f64 / 1e6
}

/// CPU time is not measured off unix (NaN).
#[cfg(not(unix))]
pub fn process_cpu_ms() -> f64 {
    f64::NAN
}

/// Wall and CPU time of a closure, in ms.
fn timed<R>(f: impl FnOnce() -> Result<R>) -> Result<(R, f64, f64)> {
    let (wall, cpu) = (Instant::now(), process_cpu_ms());
    let r = f()?;
    Ok((r, wall.elapsed().as_secs_f64() * 1e3, process_cpu_ms() - cpu))
}

/// Threads candle's matmuls currently use.
pub fn matmul_threads() -> usize {
    candle_core::utils::get_num_threads()
}

/// Uniformly random valid (B, T, S) tokens (speed does not depend on the ids).
pub fn random_tokens(cfg: &WorldModelConfig, b: usize, t: usize, seed: u64, device: &Device) -> Result<Tensor> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = cfg.frame_tokens();
    let ids: Vec<u32> = (0..b * t * s).map(|i| rng.random_range(0..cfg.slot_vocab(i % s) as u32)).collect();
    Ok(Tensor::from_vec(ids, (b, t, s), device)?)
}

/// A randomly initialised model for speed runs.
pub fn random_model<M: WorldModel>(cfg: &WorldModelConfig, seed: u64, device: &Device) -> Result<M> {
    let varmap = VarMap::new();
    M::build(cfg, seeded_var_builder(&varmap, seed, DType::F32, device))
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(|a, b| a.total_cmp(b));
    xs[xs.len() / 2]
}

/// Training-step speed at one batch shape.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrainBench {
    /// Sequences per step.
    pub batch: usize,
    /// Frames per sequence.
    pub frames: usize,
    /// Median wall time of forward + backward + AdamW.
    pub ms_per_step: f64,
    /// Median process CPU time per step (all threads).
    pub cpu_ms_per_step: f64,
    /// Input tokens (B * T * S) per second at that median.
    pub tokens_per_s: f64,
    /// Timed steps (after one warm-up step).
    pub steps: usize,
    /// Parameters of the model.
    pub params: usize,
    /// Matmul threads.
    pub threads: usize,
}

/// Times `steps` training steps of model type `M` on random (batch, frames, S) batches.
pub fn bench_train_step<M: WorldModel>(cfg: &WorldModelConfig, batch: usize, frames: usize, steps: usize, device: &Device) -> Result<TrainBench> {
    if steps == 0 {
        bail!("bench_train_step needs steps >= 1");
    }
    let mut trainer = Trainer::<M>::new(cfg, TrainConfig { warmup_steps: 1, ..TrainConfig::default() }, device)?;
    let tokens = random_tokens(cfg, batch, frames, 0, device)?;
    trainer.step(&tokens)?; // warm-up: allocations, page faults
    let times = (0..steps).map(|_| timed(|| trainer.step(&tokens))).collect::<Result<Vec<_>>>()?;
    let ms = median(times.iter().map(|t| t.1).collect());
    let cpu = median(times.iter().map(|t| t.2).collect());
    Ok(TrainBench {
        batch,
        frames,
        ms_per_step: ms,
        cpu_ms_per_step: cpu,
        tokens_per_s: (batch * frames * cfg.frame_tokens()) as f64 / (ms / 1e3),
        steps,
        params: M::param_count(cfg),
        threads: matmul_threads(),
    })
}

/// Rollout speed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RolloutBench {
    /// Branches decoded together.
    pub branches: usize,
    /// Context frames prefilled.
    pub context: usize,
    /// Frames generated per branch (the first included).
    pub frames: usize,
    /// Context prefill + first frame.
    pub first_frame_ms: f64,
    /// Mean time of one call after the first (one frame for every branch).
    pub per_frame_ms: f64,
    /// Process CPU ms of the first frame (prefill included) and per later frame.
    pub first_frame_cpu_ms: f64,
    pub per_frame_cpu_ms: f64,
    /// Calls per second after the first, i.e. frames/s of each stream.
    pub frames_per_s: f64,
    /// Frames per second summed over branches.
    pub total_frames_per_s: f64,
    /// KV cache bytes (constant over the rollout).
    pub cache_bytes: usize,
    /// Model followed given poses (true) or drove itself.
    pub follow_path: bool,
    /// Matmul threads.
    pub threads: usize,
    /// Per-frame ms of the next-frame step, the token loop and sampling (frames after the first).
    #[serde(default)]
    pub stage_ms: [f64; 3],
}

/// Times a rollout of `frames` frames for `branches` branches after `context` frames.
pub fn bench_rollout(model: &DrivingWorld, context: usize, branches: usize, frames: usize, follow_path: bool) -> Result<RolloutBench> {
    let cfg = model.config();
    if frames < 2 || context == 0 {
        bail!("bench_rollout needs frames >= 2 and context >= 1");
    }
    let tokens = random_tokens(cfg, 1, context, 1, model.device())?;
    let poses = vec![PoseTokens { phi: (cfg.phi_vocab / 2) as u32, v: (cfg.v_vocab / 2) as u32 }; branches];
    let poses = follow_path.then_some(poses.as_slice());
    let (mut rollout, first, first_cpu) = timed(|| {
        let mut rollout = Rollout::branches(model, &tokens, branches, RolloutConfig::default())?;
        rollout.next_frame(poses)?;
        Ok(rollout)
    })?;
    let first_times = rollout.stage_times();
    let ((), rest, rest_cpu) = timed(|| {
        for _ in 1..frames {
            rollout.next_frame(poses)?;
        }
        Ok(())
    })?;
    let later = rollout.stage_times().since(&first_times);
    let per_frame = rest / (frames - 1) as f64;
    Ok(RolloutBench {
        branches,
        context,
        frames,
        first_frame_ms: first,
        per_frame_ms: per_frame,
        first_frame_cpu_ms: first_cpu,
        per_frame_cpu_ms: rest_cpu / (frames - 1) as f64,
        frames_per_s: 1e3 / per_frame,
        total_frames_per_s: 1e3 * branches as f64 / per_frame,
        cache_bytes: rollout.cache_bytes(),
        follow_path,
        threads: matmul_threads(),
        stage_ms: later.per_frame(),
    })
}

/// [`bench_rollout`] once per matmul thread count (e.g. `&[1, 2]`); leaves the last count set.
pub fn bench_rollout_threads(
    model: &DrivingWorld,
    context: usize,
    branches: usize,
    frames: usize,
    follow_path: bool,
    threads: &[usize],
) -> Result<Vec<RolloutBench>> {
    threads
        .iter()
        .map(|&t| {
            set_matmul_threads(t);
            bench_rollout(model, context, branches, frames, follow_path)
        })
        .collect()
}

/// Cost of one new frame at one context length, for both models.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ContextPoint {
    /// Context frames.
    pub context: usize,
    /// DrivingWorld: mean ms per frame with a window of `context` frames.
    pub ours_ms: f64,
    /// DrivingWorld: mean process CPU ms per frame.
    pub ours_cpu_ms: f64,
    /// DrivingWorld: KV cache bytes (temporal ring + in-frame cache).
    pub ours_cache_bytes: usize,
    /// GPT-2: ms to generate the frame after `context` frames (cached prefix).
    pub gpt2_ms: f64,
    /// GPT-2: process CPU ms for that frame.
    pub gpt2_cpu_ms: f64,
    /// GPT-2: KV cache bytes once the frame is generated.
    pub gpt2_cache_bytes: usize,
}

/// Per-frame time and cache size against context length (paper Fig. 6), following a path.
pub fn bench_context_sweep(model: &DrivingWorld, gpt2: &Gpt2Baseline, contexts: &[usize], frames: usize) -> Result<Vec<ContextPoint>> {
    let cfg = model.config();
    let poses = vec![PoseTokens { phi: 0, v: 0 }];
    let mut out = Vec::new();
    for &c in contexts {
        if c == 0 || c > cfg.context_frames {
            bail!("context {c} must be in 1..={}", cfg.context_frames);
        }
        let tokens = random_tokens(cfg, 1, c, 2, model.device())?;
        // Ours: steady state with a full window of c frames.
        let rcfg = RolloutConfig { window: Some(c), ..RolloutConfig::default() };
        let mut rollout = Rollout::new(model, &tokens, rcfg)?;
        rollout.next_frame(Some(&poses))?;
        let n = frames.max(1);
        let ((), ours_ms, ours_cpu) = timed(|| {
            for _ in 0..n {
                rollout.next_frame(Some(&poses))?;
            }
            Ok(())
        })?;
        // GPT-2: a cached prefix of c frames, then one frame token by token.
        let (mut wall, mut cpu) = (0.0, 0.0);
        let mut gpt2_bytes = 0;
        for _ in 0..n {
            let mut stream = gpt2.start(&tokens, c + 1)?;
            let mut sampler = Sampler::new(SamplerConfig::default(), 1)?;
            let mut choose = |_slot: usize, logits: &Tensor| sampler.sample(logits);
            let (_, w, c) = timed(|| gpt2.next_frame(&mut stream, Some(&poses), &mut choose))?;
            wall += w;
            cpu += c;
            gpt2_bytes = stream.cache().used_bytes();
        }
        out.push(ContextPoint {
            context: c,
            ours_ms: ours_ms / n as f64,
            ours_cpu_ms: ours_cpu / n as f64,
            ours_cache_bytes: rollout.cache_bytes(),
            gpt2_ms: wall / n as f64,
            gpt2_cpu_ms: cpu / n as f64,
            gpt2_cache_bytes: gpt2_bytes,
        });
    }
    Ok(out)
}

/// Convenience: DrivingWorld and GPT-2 training-step speed at the same shape.
pub fn bench_train_both(cfg: &WorldModelConfig, batch: usize, frames: usize, steps: usize, device: &Device) -> Result<(TrainBench, TrainBench)> {
    Ok((
        bench_train_step::<DrivingWorld>(cfg, batch, frames, steps, device)?,
        bench_train_step::<Gpt2Baseline>(cfg, batch, frames, steps, device)?,
    ))
}

/// What [`run_bench`] measures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BenchOptions {
    /// Training batch (sequences of `context_frames + 1` frames).
    pub train_batch: usize,
    /// Timed training steps per model.
    pub train_steps: usize,
    /// Frames per rollout measurement.
    pub rollout_frames: usize,
    /// Matmul thread counts to try for rollouts.
    pub threads: Vec<usize>,
    /// Context lengths of the sweep (empty: 1..=context_frames).
    pub contexts: Vec<usize>,
    /// Also time a GPT-2 training step (slow: full attention over all frames).
    pub gpt2_train: bool,
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self { train_batch: 4, train_steps: 3, rollout_frames: 20, threads: vec![1, 2], contexts: Vec::new(), gpt2_train: true }
    }
}

/// Arithmetic rate of one stream against the machine's peak at one thread count.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ComputeRate {
    /// Matmul threads.
    pub threads: usize,
    /// FLOPs of one generated frame with a full window, from the config ([`cost::drivingworld`]).
    pub gflop_per_frame: f64,
    /// The one-stream rollout's frames/s at this thread count.
    pub frames_per_s: f64,
    /// gflop_per_frame * frames_per_s.
    pub gflops: f64,
    /// The machine's peak as candle reaches it: a 1024^3 f32 matmul ([`matmul_peak_gflops`]).
    pub peak_gflops: f64,
    /// gflops / peak_gflops.
    pub share_of_peak: f64,
}

/// GFLOP/s of candle's f32 matmul at its best on this machine: a 1024x1024 by 1024x1024
/// product on `threads` threads, the fastest of 5 after a warm-up. Token-by-token decoding
/// multiplies a few rows at a time and cannot come near it; this is the ceiling.
pub fn matmul_peak_gflops(threads: usize, device: &Device) -> Result<f64> {
    const N: usize = 1024;
    set_matmul_threads(threads);
    let a = Tensor::randn(0f32, 1f32, (N, N), device)?;
    let b = Tensor::randn(0f32, 1f32, (N, N), device)?;
    a.matmul(&b)?;
    let mut best = f64::MAX;
    for _ in 0..5 {
        let t = Instant::now();
        std::hint::black_box(a.matmul(&b)?);
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(2.0 * (N * N * N) as f64 / best / 1e9)
}

/// Everything the CLI `bench` prints (serialisable as JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchReport {
    /// The config measured.
    pub config: WorldModelConfig,
    /// DrivingWorld training step.
    pub train: TrainBench,
    /// GPT-2 training step at the same shape, if asked for.
    pub gpt2_train: Option<TrainBench>,
    /// Rollouts: one stream and two branches, each thread count, following a path.
    pub rollouts: Vec<RolloutBench>,
    /// Per-frame cost against context length, ours vs GPT-2 (at the last thread count).
    pub sweep: Vec<ContextPoint>,
    /// One stream's GFLOP/s against the matmul peak, per thread count.
    #[serde(default)]
    pub compute: Vec<ComputeRate>,
}

/// Runs the whole benchmark for a config, its rollouts on `weights` when given (the shipped
/// model, say) and on randomly initialised weights otherwise.
pub fn run_bench(cfg: &WorldModelConfig, opts: &BenchOptions, weights: Option<&DrivingWorld>, device: &Device) -> Result<BenchReport> {
    let frames = cfg.context_frames + 1;
    let train = bench_train_step::<DrivingWorld>(cfg, opts.train_batch, frames, opts.train_steps, device)?;
    let gpt2_train = match opts.gpt2_train {
        true => Some(bench_train_step::<Gpt2Baseline>(cfg, opts.train_batch, frames, opts.train_steps, device)?),
        false => None,
    };
    let model: DrivingWorld = match weights {
        Some(m) => m.clone(),
        None => random_model(cfg, 0, device)?,
    };
    let gpt2: Gpt2Baseline = random_model(cfg, 0, device)?;
    let mut rollouts = Vec::new();
    for branches in [1, 2] {
        rollouts.extend(bench_rollout_threads(&model, cfg.context_frames, branches, opts.rollout_frames, true, &opts.threads)?);
    }
    let contexts: Vec<usize> = if opts.contexts.is_empty() { (1..=cfg.context_frames).collect() } else { opts.contexts.clone() };
    let sweep = bench_context_sweep(&model, &gpt2, &contexts, 2)?;
    let gflop_per_frame = cost::drivingworld(cfg, cfg.context_frames).flops / 1e9;
    let mut compute = Vec::new();
    for r in rollouts.iter().filter(|r| r.branches == 1) {
        let peak_gflops = matmul_peak_gflops(r.threads, device)?;
        let gflops = gflop_per_frame * r.frames_per_s;
        compute.push(ComputeRate { threads: r.threads, gflop_per_frame, frames_per_s: r.frames_per_s, gflops, peak_gflops, share_of_peak: gflops / peak_gflops });
    }
    Ok(BenchReport { config: cfg.clone(), train, gpt2_train, rollouts, sweep, compute })
}
