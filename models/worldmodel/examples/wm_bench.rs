//! Measures the world model on this machine: `cargo run -p dw-worldmodel --release
//! --example wm_bench -- [train|rollout|sweep] [key=value ...]` with keys preset, n_embd,
//! n_head, nf, if, batch, frames, steps, threads, branches.

use anyhow::Result;
use candle_core::Device;
use dw_worldmodel::bench::{bench_context_sweep, bench_rollout, bench_train_step, random_model, set_matmul_threads};
use dw_worldmodel::{DrivingWorld, Gpt2Baseline, WorldModelConfig};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mode = args.first().cloned().unwrap_or_else(|| "train".into());
    let get = |k: &str| args.iter().find_map(|a| a.strip_prefix(&format!("{k}=")).map(str::to_string));
    let num = |k: &str, d: usize| get(k).map(|v| v.parse().unwrap()).unwrap_or(d);
    let mut cfg = WorldModelConfig::preset(&get("preset").unwrap_or_else(|| "small".into()))?;
    cfg.n_embd = num("n_embd", cfg.n_embd);
    cfg.n_head = num("n_head", cfg.n_head);
    cfg.n_next_frame_layers = num("nf", cfg.n_next_frame_layers);
    cfg.n_internal_layers = num("if", cfg.n_internal_layers);
    if let Some(t) = get("threads") {
        set_matmul_threads(t.parse()?);
    }
    let dev = Device::Cpu;
    println!("config: C={} H={} nf={} if={} params={:.2}M", cfg.n_embd, cfg.n_head, cfg.n_next_frame_layers, cfg.n_internal_layers, cfg.param_count().total as f64 / 1e6);
    match mode.as_str() {
        "train" => {
            let (b, t, steps) = (num("batch", 4), num("frames", cfg.context_frames + 1), num("steps", 3));
            let r = bench_train_step::<DrivingWorld>(&cfg, b, t, steps, &dev)?;
            println!("ours train: {r:?}");
            if get("gpt2").is_some() {
                let r = bench_train_step::<Gpt2Baseline>(&cfg, b, t, steps, &dev)?;
                println!("gpt2 train: {r:?}");
            }
        }
        "rollout" => {
            let model: DrivingWorld = random_model(&cfg, 0, &dev)?;
            let frames = num("frames", 20);
            let only = get("only").map(|v| v.parse::<usize>().unwrap());
            for branches in [1, num("branches", 2)].into_iter().filter(|b| only.is_none_or(|o| o == *b)) {
                for follow in [true, false] {
                    let r = bench_rollout(&model, cfg.context_frames, branches, frames, follow)?;
                    println!("rollout: {r:?}");
                }
            }
        }
        "prefill" => {
            let model: DrivingWorld = random_model(&cfg, 0, &dev)?;
            let tokens = dw_worldmodel::bench::random_tokens(&cfg, 1, cfg.context_frames, 1, &dev)?;
            for _ in 0..num("reps", 10) {
                let t0 = (std::time::Instant::now(), dw_worldmodel::bench::process_cpu_ms());
                let _r = dw_worldmodel::Rollout::new(&model, &tokens, Default::default())?;
                println!("prefill wall {:.1} ms cpu {:.1} ms", t0.0.elapsed().as_secs_f64() * 1e3, dw_worldmodel::bench::process_cpu_ms() - t0.1);
            }
        }
        "sweep" => {
            let model: DrivingWorld = random_model(&cfg, 0, &dev)?;
            let gpt2: Gpt2Baseline = random_model(&cfg, 0, &dev)?;
            let contexts: Vec<usize> = (1..=cfg.context_frames).collect();
            for p in bench_context_sweep(&model, &gpt2, &contexts, num("frames", 2))? {
                println!("{p:?}");
            }
        }
        other => anyhow::bail!("unknown mode {other}"),
    }
    Ok(())
}
