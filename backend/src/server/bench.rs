//! Load benchmark of the websocket path: N concurrent clients on loopback each run one
//! rollout; we report frames/s per client, time to first frame and memory. Bounded in
//! clients (1..=64) and time (every client gives up at the deadline).

use super::protocol::{decode_frame, ServerMessage};
use super::{spawn, ServerConfig};
use anyhow::{Context as _, Result};
use futures_util::{SinkExt, StreamExt};
use serde::Serialize;
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;

/// What to run.
#[derive(Debug, Clone)]
pub struct LoadBenchOptions {
    /// Concurrent websocket clients (1..=64).
    pub clients: usize,
    /// Future frames per rollout.
    pub frames: usize,
    /// Paths per rollout (each is one branch).
    pub branches: usize,
    /// Scene every client starts from (the same one: contexts are cached after the warm-up).
    pub scene: String,
    /// Stream the ground truth too (doubles the images for a model generator).
    pub ground_truth: bool,
    /// Worker threads of the in-process server.
    pub workers: usize,
    /// Give up after this long.
    pub timeout: Duration,
    /// Supersampling of the in-process ground-truth renderer.
    pub supersample: u32,
    /// Benchmark a running server instead (`ws://host:port/ws`); `None` starts one in-process.
    pub url: Option<String>,
    /// Generator id to request (`None`: the server's default). In-process, `tiny` serves the
    /// tiny random world model first; anything else, the ground truth alone.
    pub generator: Option<String>,
}

impl Default for LoadBenchOptions {
    fn default() -> Self {
        LoadBenchOptions { clients: 8, frames: 40, branches: 1, scene: "w0-c0".into(), ground_truth: false, workers: 2, timeout: Duration::from_secs(120), supersample: 2, url: None, generator: None }
    }
}

/// One client's result.
#[derive(Debug, Clone, Serialize)]
pub struct ClientResult {
    pub client: usize,
    /// `complete`, `cancelled`, `failed`, `busy`, `timeout` or an error message.
    pub status: String,
    /// Generated frames received (all branches; truth frames not counted).
    pub frames: usize,
    /// From sending the request to the first frame, ms.
    pub first_frame_ms: Option<f64>,
    /// Frames received per second, from the request to the last frame (queue wait included).
    pub frames_per_s: f64,
    /// Frames received per second while streaming: from the first frame to the last.
    pub stream_frames_per_s: f64,
    /// Bytes received in frame messages.
    pub bytes: usize,
}

/// The report (JSON-serialisable; `Display` prints a summary).
#[derive(Debug, Clone, Serialize)]
pub struct LoadBenchReport {
    pub clients: usize,
    pub frames_per_rollout: usize,
    pub branches: usize,
    pub workers: Option<usize>,
    pub wall_s: f64,
    /// All generated frames received by all clients per wall-clock second.
    pub total_frames_per_s: f64,
    pub mean_client_frames_per_s: f64,
    /// Mean over clients of their frames/s while streaming (first to last frame).
    pub mean_stream_frames_per_s: f64,
    pub first_frame_ms_median: Option<f64>,
    pub first_frame_ms_max: Option<f64>,
    /// Resident memory of this process (the in-process server plus the clients), MiB.
    pub rss_before_mib: Option<f64>,
    pub rss_after_mib: Option<f64>,
    pub rss_peak_mib: Option<f64>,
    pub per_client: Vec<ClientResult>,
}

impl std::fmt::Display for LoadBenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let ms = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.0} ms"));
        let mib = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.0} MiB"));
        writeln!(
            f,
            "load bench: {} clients x {} frames x {} branch(es){}",
            self.clients,
            self.frames_per_rollout,
            self.branches,
            self.workers.map_or(String::new(), |w| format!(", {w} workers"))
        )?;
        writeln!(
            f,
            "  wall {:.2} s, {:.1} frames/s in total; per client (mean): {:.1} frames/s from request to last frame, {:.1} while streaming",
            self.wall_s, self.total_frames_per_s, self.mean_client_frames_per_s, self.mean_stream_frames_per_s
        )?;
        writeln!(f, "  time to first frame: median {}, max {}", ms(self.first_frame_ms_median), ms(self.first_frame_ms_max))?;
        write!(f, "  memory (RSS): {} before, {} after, {} peak", mib(self.rss_before_mib), mib(self.rss_after_mib), mib(self.rss_peak_mib))?;
        let bad: Vec<String> = self.per_client.iter().filter(|c| c.status != "complete").map(|c| format!("client {}: {}", c.client, c.status)).collect();
        if !bad.is_empty() {
            write!(f, "\n  not complete: {}", bad.join("; "))?;
        }
        Ok(())
    }
}

/// `VmRSS` and `VmHWM` of this process in MiB (Linux), else `None`.
fn memory_mib() -> (Option<f64>, Option<f64>) {
    let Ok(s) = std::fs::read_to_string("/proc/self/status") else { return (None, None) };
    let field = |name: &str| {
        s.lines().find(|l| l.starts_with(name)).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<f64>().ok()).map(|kb| kb / 1024.0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

fn request(id: &str, o: &LoadBenchOptions) -> String {
    let paths: Vec<serde_json::Value> = (0..o.branches)
        .map(|b| {
            // Gentle curves of different radii: all on the road for a while.
            let curv = (b as f64 - (o.branches as f64 - 1.0) / 2.0) * 0.004;
            let pts: Vec<serde_json::Value> = (1..=o.frames)
                .map(|k| {
                    let s = 10.0 * k as f64 / 10.0;
                    let (x, y) = if curv.abs() < 1e-9 { (s, 0.0) } else { ((s * curv).sin() / curv, (1.0 - (s * curv).cos()) / curv) };
                    serde_json::json!({ "x": x, "y": y })
                })
                .collect();
            serde_json::json!({ "points": pts })
        })
        .collect();
    let mut req = serde_json::json!({
        "type": "rollout", "id": id, "scene": o.scene, "frames": o.frames, "paths": paths, "ground_truth": o.ground_truth,
    });
    if let Some(g) = &o.generator {
        req["generator"] = serde_json::json!(g);
    }
    req.to_string()
}

async fn one_client(i: usize, url: String, o: LoadBenchOptions, deadline: Instant) -> ClientResult {
    let mut r = ClientResult { client: i, status: String::new(), frames: 0, first_frame_ms: None, frames_per_s: 0.0, stream_frames_per_s: 0.0, bytes: 0 };
    let run = async {
        let (mut ws, _) = tokio_tungstenite::connect_async(&url).await.context("connect")?;
        let t0 = Instant::now();
        ws.send(Message::Text(request(&format!("bench-{i}"), &o).into())).await?;
        let (mut first, mut last) = (None, t0);
        while let Some(m) = ws.next().await {
            match m? {
                Message::Binary(b) => {
                    let (h, _) = decode_frame(&b)?;
                    if h.layer == "generated" {
                        r.frames += 1;
                        r.bytes += b.len();
                        last = Instant::now();
                        first.get_or_insert(last);
                        r.first_frame_ms.get_or_insert(t0.elapsed().as_secs_f64() * 1e3);
                    }
                }
                Message::Text(t) => match serde_json::from_str::<ServerMessage>(&t) {
                    Ok(ServerMessage::Done { status, .. }) => {
                        r.status = status;
                        break;
                    }
                    Ok(ServerMessage::Error { error, .. }) => {
                        r.status = format!("{:?}: {}", error.code, error.message).to_lowercase();
                        break;
                    }
                    _ => {}
                },
                Message::Close(_) => break,
                _ => {}
            }
        }
        let dt = (last - t0).as_secs_f64();
        r.frames_per_s = if dt > 0.0 { r.frames as f64 / dt } else { 0.0 };
        if let Some(f) = first {
            let ds = (last - f).as_secs_f64();
            r.stream_frames_per_s = if ds > 0.0 { (r.frames - 1) as f64 / ds } else { 0.0 };
        }
        let _ = ws.close(None).await;
        anyhow::Ok(())
    };
    match tokio::time::timeout_at(deadline.into(), run).await {
        Ok(Ok(())) if r.status.is_empty() => r.status = "closed".into(),
        Ok(Ok(())) => {}
        Ok(Err(e)) => r.status = format!("error: {e:#}"),
        Err(_) => r.status = "timeout".into(),
    }
    r
}

/// Run the benchmark (in the current tokio runtime).
pub async fn load_bench(o: LoadBenchOptions) -> Result<LoadBenchReport> {
    anyhow::ensure!((1..=64).contains(&o.clients), "clients must be in 1..=64, got {}", o.clients);
    anyhow::ensure!((1..=640).contains(&o.frames), "frames must be in 1..=640, got {}", o.frames);
    anyhow::ensure!((1..=8).contains(&o.branches), "branches must be in 1..=8, got {}", o.branches);
    let (rss_before, _) = memory_mib();
    let (server, url) = match &o.url {
        Some(u) => (None, u.clone()),
        None => {
            let camera = dw_world::Camera { supersample: o.supersample, ..dw_world::Camera::default() };
            let mut cfg = ServerConfig::ground_truth(camera)?;
            if o.generator.as_deref() == Some(super::ModelGenerator::TINY_ID) {
                cfg.generators.insert(0, std::sync::Arc::new(super::ModelGenerator::tiny(0, cfg.limits.max_frames)?));
            }
            cfg.limits.workers = o.workers.max(1);
            cfg.limits.queue_capacity = o.clients.max(16);
            let s = spawn(cfg, "127.0.0.1:0").await?;
            let url = s.ws_url();
            (Some(s), url)
        }
    };
    // Warm-up: builds the world and the context once, so clients measure generation.
    let warm = LoadBenchOptions { frames: 1, branches: 1, ..o.clone() };
    let w = one_client(usize::MAX, url.clone(), warm, Instant::now() + o.timeout).await;
    anyhow::ensure!(w.status == "complete", "warm-up rollout did not complete: {}", w.status);

    let t0 = Instant::now();
    let deadline = t0 + o.timeout;
    let tasks: Vec<_> = (0..o.clients).map(|i| tokio::spawn(one_client(i, url.clone(), o.clone(), deadline))).collect();
    let mut per_client = Vec::with_capacity(o.clients);
    for t in tasks {
        per_client.push(t.await?);
    }
    let wall_s = t0.elapsed().as_secs_f64();
    let (rss_after, rss_peak) = memory_mib();
    if let Some(s) = server {
        s.stop().await?;
    }
    let total: usize = per_client.iter().map(|c| c.frames).sum();
    let mut ttff: Vec<f64> = per_client.iter().filter_map(|c| c.first_frame_ms).collect();
    ttff.sort_by(f64::total_cmp);
    Ok(LoadBenchReport {
        clients: o.clients,
        frames_per_rollout: o.frames,
        branches: o.branches,
        workers: o.url.is_none().then_some(o.workers),
        wall_s,
        total_frames_per_s: total as f64 / wall_s,
        mean_client_frames_per_s: per_client.iter().map(|c| c.frames_per_s).sum::<f64>() / o.clients as f64,
        mean_stream_frames_per_s: per_client.iter().map(|c| c.stream_frames_per_s).sum::<f64>() / o.clients as f64,
        first_frame_ms_median: ttff.get(ttff.len() / 2).copied(),
        first_frame_ms_max: ttff.last().copied(),
        rss_before_mib: rss_before,
        rss_after_mib: rss_after,
        rss_peak_mib: rss_peak,
        per_client,
    })
}

/// [`load_bench`] on its own runtime, for synchronous callers (`drivingworld bench`).
pub fn load_bench_blocking(o: LoadBenchOptions) -> Result<LoadBenchReport> {
    tokio::runtime::Builder::new_multi_thread().enable_all().worker_threads(2).build()?.block_on(load_bench(o))
}
