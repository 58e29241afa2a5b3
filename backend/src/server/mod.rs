//! The explorer server (`drivingworld serve`): an axum app with the web UI (askama
//! pages, static JS/CSS), a JSON API for scenes and maps, and a websocket that streams
//! generated frames as they are made (protocol: docs/protocol.md).
//!
//! This module is also the `drivingworld` library (see backend/Cargo.toml), so the
//! end-to-end tests and benchmarks can start the server in-process with [`spawn`].
//! Paths inside it are relative (`super::`, `self::`) so it builds as either root.
//!
//! Frames come from a [`Generator`]: [`ModelGenerator`] (the DrivingWorld pipeline: a
//! trained checkpoint, or the tiny random model when there is none) and [`GroundTruth`]
//! (the bundled world's renderer); [`load_generators`] picks them for `serve`.

pub mod bench;
pub mod export;
pub mod generator;
pub mod ground_truth;
pub mod jobs;
pub mod model;
pub mod pages;
pub mod paths;
pub mod protocol;
pub mod routes;
pub mod scenes;
pub mod store;
// User studies (issue #7).
pub mod study;
pub mod video;
pub mod ws;

pub use self::bench::{load_bench, load_bench_blocking, LoadBenchOptions, LoadBenchReport};
pub use self::generator::{
    AttentionInfo, AttentionKind, AttentionMap, AttentionSelect, BranchFrame, BranchSpec, CancelToken, Context, ContextLimits,
    Generator, GeneratorInfo, Gpt2Attention, Head, PoseShareReport, PoseShareRow, PoseSource, RolloutRequest, RolloutStream, Sampling,
};
pub use self::ground_truth::GroundTruth;
pub use self::model::ModelGenerator;
pub use self::protocol::Limits;
pub use self::routes::app;

use anyhow::{Context as _, Result};
use clap::Args;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{watch, Semaphore};

/// Arguments of `drivingworld serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Address to listen on (port 0 picks a free port; the chosen address is printed).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub addr: String,
    /// World-model checkpoint folder (tokenizer.safetensors + world.safetensors), or a world
    /// model's weights alone (run with the shipped tokenizer it names). Without it: the
    /// shipped weights in models/weights/ when both files are there, else the tiny random
    /// model. The ground-truth renderer is always offered too.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// More world models to offer beside the default, as `ID=PATH` (repeatable; a folder
    /// or a world model's weights, as --checkpoint): model variants (e.g.
    /// `no-ba=models/weights/ablation/world-no-ba.safetensors`) for comparisons and user studies.
    #[arg(long = "variant", value_name = "ID=PATH")]
    pub variants: Vec<String>,
    /// Also offer the shipped Table 3 ablation variants
    /// (models/weights/ablation/world-NAME.safetensors) as generators `ablation-NAME`.
    #[arg(long)]
    pub ablations: bool,
    /// A trained GPT-2 baseline (`train world --arch gpt2`) whose full attention matrix the
    /// attention panel shows beside the world model's (default: `models/weights/gpt2.safetensors`
    /// if it exists, else a random initialisation, labelled as such).
    #[arg(long)]
    pub gpt2: Option<PathBuf>,
    /// Dataset folder (from `data make`) whose clips become scenes `d-<split>-<index>`.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Folder holding `frontend/` and `static/` (default: this source tree).
    #[arg(long)]
    pub web: Option<PathBuf>,
    /// Worker threads that run rollouts (default: the number of cores, at most 4).
    #[arg(long)]
    pub workers: Option<usize>,
    /// Rollouts that may wait for a worker; more get a "busy" error.
    #[arg(long, default_value_t = 16)]
    pub queue: usize,
    /// Most future frames per rollout.
    #[arg(long, default_value_t = 640)]
    pub max_frames: usize,
    /// Most open websocket connections.
    #[arg(long, default_value_t = 256)]
    pub max_connections: usize,
    /// Supersamples per pixel of bundled-world renders (contexts and ground truth).
    #[arg(long, default_value_t = 2)]
    pub supersample: u32,
    // -- user studies (issue #7; docs/study.md)
    /// File holding the study admin token (created with a fresh one when missing);
    /// without it a token is made up for this run and printed at start.
    #[arg(long)]
    pub admin_token_file: Option<PathBuf>,
    /// Folder of the user studies: their database and stimuli (default: runs/studies).
    #[arg(long)]
    pub study_dir: Option<PathBuf>,
}

/// Everything needed to build the app (what `serve` resolves its flags into).
pub struct ServerConfig {
    /// Generators, the default first.
    pub generators: Vec<Arc<dyn Generator>>,
    /// Dataset folder for `d-*` scenes.
    pub data: Option<PathBuf>,
    /// Camera of bundled-world renders (its size follows the generator's frames).
    pub camera: dw_world::Camera,
    pub limits: Limits,
    /// Folder holding `frontend/` and `static/`.
    pub web_root: PathBuf,
    /// Memory for finished rollouts kept for export, bytes.
    pub store_bytes: usize,
    /// User studies (issue #7): where they live and the admin token; `None` turns them off.
    pub study: Option<study::StudyOptions>,
}

impl ServerConfig {
    /// The ground-truth generator with `camera`, default limits, this source tree's UI.
    pub fn ground_truth(camera: dw_world::Camera) -> Result<Self> {
        let limits = Limits::default();
        Ok(ServerConfig {
            generators: vec![Arc::new(GroundTruth::new(camera.clone(), limits.max_frames)?)],
            data: None,
            camera,
            limits,
            web_root: default_web_root(),
            store_bytes: 256 << 20,
            study: None,
        })
    }
}

/// Shared state of the app: one per server, behind an `Arc`.
pub struct AppState {
    /// The worker pool; it owns the generators, the scenes and the rollout store.
    pub pool: jobs::Pool,
    /// Limits enforced on requests (also sent to clients).
    pub limits: Limits,
    /// Folder holding `frontend/` and `static/`.
    pub web_root: PathBuf,
    /// Bounds CPU-heavy HTTP work (maps, thumbnails, GIFs) so it cannot swamp the cores.
    pub heavy: Semaphore,
    /// Open websocket connections.
    pub connections: AtomicUsize,
    /// Flips to true on shutdown; connections close with code 1001.
    pub shutdown: watch::Receiver<bool>,
    shutdown_tx: watch::Sender<bool>,
    /// Source of rollout keys.
    next_key: AtomicU64,
    key_salt: u64,
    /// User studies (issue #7), when on.
    pub study: Option<Arc<study::Studies>>,
}

impl AppState {
    /// Build the state and start the worker pool.
    pub fn new(cfg: ServerConfig) -> Result<Arc<AppState>> {
        anyhow::ensure!(!cfg.generators.is_empty(), "the server needs at least one generator");
        let infos: Vec<GeneratorInfo> = cfg.generators.iter().map(|g| g.info()).collect();
        for (i, a) in infos.iter().enumerate() {
            anyhow::ensure!(!infos[..i].iter().any(|b| b.id == a.id), "two generators share the id `{}`", a.id);
        }
        let catalog = Arc::new(scenes::SceneCatalog::new(cfg.data.as_deref(), cfg.camera)?);
        let engine = Arc::new(jobs::Engine {
            generators: cfg.generators,
            infos,
            catalog,
            store: Arc::new(store::RolloutStore::new(64, cfg.store_bytes)),
            stats: jobs::Stats::default(),
        });
        let pool = jobs::Pool::start(engine, cfg.limits.workers, cfg.limits.queue_capacity).context("cannot start the worker threads")?;
        let (shutdown_tx, shutdown) = watch::channel(false);
        let heavy_permits = std::thread::available_parallelism().map_or(2, |n| n.get()).clamp(1, 4);
        Ok(Arc::new(AppState {
            pool,
            limits: cfg.limits,
            web_root: cfg.web_root,
            heavy: Semaphore::new(heavy_permits),
            connections: AtomicUsize::new(0),
            shutdown,
            shutdown_tx,
            next_key: AtomicU64::new(1),
            key_salt: rand::random(),
            study: cfg.study.map(study::Studies::open).transpose()?,
        }))
    }

    pub fn engine(&self) -> &Arc<jobs::Engine> {
        self.pool.engine()
    }

    /// A fresh, hard-to-guess rollout key.
    pub fn new_key(&self) -> String {
        let n = self.next_key.fetch_add(1, Ordering::Relaxed);
        format!("{:016x}{n:x}", self.key_salt.rotate_left(n as u32 % 64) ^ n.wrapping_mul(0x9E37_79B9_7F4A_7C15))
    }

    /// Close websockets (1001), cancel and stop the workers.
    pub fn begin_shutdown(&self) {
        let _ = self.shutdown_tx.send(true);
        self.pool.shutdown(Duration::from_secs(3));
    }
}

/// The source tree's UI folder (holds `frontend/` and `static/`), else the current one.
pub fn default_web_root() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    if root.join("frontend").is_dir() {
        root
    } else {
        PathBuf::from(".")
    }
}

/// The shipped weights' folder: `models/weights` of this source tree, else of the
/// current folder.
pub fn default_weights_dir() -> PathBuf {
    let tree = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/weights");
    if dw_pipeline::files_exist(&tree) {
        // Relative to the working directory where it lies below it: reports and sidecars
        // then name `models/weights`, not this build's absolute path.
        let tree = tree.canonicalize().unwrap_or(tree);
        let cwd = std::env::current_dir().and_then(|d| d.canonicalize()).ok();
        match cwd.as_deref().and_then(|d| tree.strip_prefix(d).ok()) {
            Some(rel) if !rel.as_os_str().is_empty() => rel.to_path_buf(),
            _ => tree,
        }
    } else {
        PathBuf::from("models/weights")
    }
}

/// A checkpoint: a folder (tokenizer.safetensors + world.safetensors), or a world model's
/// weights alone (an ablation variant). Those run with the shipped tokenizer whose codes
/// they were trained on, as their metadata names it (the default tokenizer when it names
/// none, or none shipped is it: then the pipeline's check says so).
pub fn load_checkpoint(path: &Path) -> Result<dw_pipeline::Pipeline> {
    let cpu = candle_core::Device::Cpu;
    if !path.is_file() {
        anyhow::ensure!(path.extension().is_none_or(|x| x != "safetensors"), "world-model file {} does not exist", path.display());
        return dw_pipeline::Pipeline::load(path, &cpu);
    }
    let meta = dw_worldmodel::read_meta(path).with_context(|| format!("cannot load the world model {}", path.display()))?;
    let shipped = shipped_tokenizers();
    let named = match &meta.tokenizer_sha256 {
        Some(want) => {
            let found = shipped.iter().find(|t| dw_pipeline::codes_sha256(t).is_ok_and(|h| &h == want)).cloned();
            let hint = || format!("{} was trained on the codes of tokenizer {}, which is not shipped: pass a checkpoint folder holding that tokenizer.safetensors and the world model as world.safetensors", path.display(), &want[..want.len().min(12)]);
            Some(found.with_context(hint)?)
        }
        None => None,
    };
    let tokenizer = named.unwrap_or_else(|| default_weights_dir().join(dw_pipeline::TOKENIZER_FILE));
    dw_pipeline::Pipeline::load_files(&tokenizer, path, &cpu).context("a world-model file runs with the shipped tokenizer whose codes it was trained on")
}

/// Table 3's ablation variants as shipped, `ablation/world-NAME.safetensors`
/// for full, no-ba, no-rms and neither, those that are there.
pub fn shipped_ablations() -> Vec<(String, PathBuf)> {
    let dir = default_weights_dir().join("ablation");
    ["full", "no-ba", "no-rms", "neither"]
        .iter()
        .map(|n| (n.to_string(), dir.join(format!("world-{n}.safetensors"))))
        .filter(|(_, f)| f.is_file())
        .collect()
}

/// The shipped tokenizers: `tokenizer.safetensors`, then `ablation/tokenizer-*.safetensors`.
fn shipped_tokenizers() -> Vec<PathBuf> {
    let dir = default_weights_dir();
    let mut out = vec![dir.join(dw_pipeline::TOKENIZER_FILE)];
    if let Ok(entries) = std::fs::read_dir(dir.join("ablation")) {
        let mut more: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("tokenizer") && n.ends_with(".safetensors")))
            .collect();
        more.sort();
        out.extend(more);
    }
    out.retain(|p| p.is_file());
    out
}

/// The pipeline of the default world model: `checkpoint` if given (see
/// [`load_checkpoint`]), else the shipped weights when both files exist, else the tiny
/// random model (seed 0); with the path it was loaded from (None for the tiny model).
pub fn default_pipeline(checkpoint: Option<&Path>) -> Result<(dw_pipeline::Pipeline, Option<PathBuf>)> {
    match checkpoint {
        Some(path) => Ok((load_checkpoint(path).with_context(|| format!("--checkpoint {}", path.display()))?, Some(path.to_path_buf()))),
        None => {
            let shipped = default_weights_dir();
            if dw_pipeline::files_exist(&shipped) {
                let p = dw_pipeline::Pipeline::load(&shipped, &candle_core::Device::Cpu).with_context(|| format!("the shipped weights in {}", shipped.display()))?;
                Ok((p, Some(shipped)))
            } else {
                Ok((dw_pipeline::Pipeline::tiny_random(0).context("cannot build the tiny random model")?, None))
            }
        }
    }
}

/// The world model `serve` and `generate` use: the [`default_pipeline`] as a generator.
pub fn load_model_generator(checkpoint: Option<&Path>, max_frames: usize) -> Result<ModelGenerator> {
    let (pipeline, dir) = default_pipeline(checkpoint)?;
    let id = if dir.is_some() { ModelGenerator::ID } else { ModelGenerator::TINY_ID };
    Ok(ModelGenerator::new(id, pipeline, max_frames))
}

/// The generators `serve` offers for these flags, the default first: the world model
/// (see [`load_model_generator`]), then the ground-truth renderer.
pub fn load_generators(a: &ServeArgs, camera: &dw_world::Camera, limits: &Limits) -> Result<Vec<Arc<dyn Generator>>> {
    // Scenes render their contexts at each generator's frame size, so the sizes may differ.
    let mut model = load_model_generator(a.checkpoint.as_deref(), limits.max_frames)?;
    let shipped = default_weights_dir().join("gpt2.safetensors");
    if let Some(g) = &a.gpt2 {
        model.attach_gpt2(g)?;
    } else if shipped.exists() {
        // A shipped baseline that does not fit the model in use (e.g. the tiny random one)
        // is left out rather than stopping the server.
        if let Err(e) = model.attach_gpt2(&shipped) {
            tracing::warn!(error = %format!("{e:#}"), "the shipped GPT-2 baseline is not used");
        }
    }
    let mut out: Vec<Arc<dyn Generator>> = vec![Arc::new(model)];
    for v in &a.variants {
        let (id, dir) = v.split_once('=').with_context(|| format!("--variant `{v}`: expected ID=PATH"))?;
        let ok = !id.is_empty() && id.len() <= 40 && id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
        anyhow::ensure!(ok, "--variant `{v}`: the id must be 1-40 letters, digits, '-' or '_'");
        let pipeline = load_checkpoint(Path::new(dir)).with_context(|| format!("--variant {id}={dir}"))?;
        out.push(Arc::new(ModelGenerator::new(id, pipeline, limits.max_frames)));
    }
    if a.ablations {
        let shipped = shipped_ablations();
        anyhow::ensure!(!shipped.is_empty(), "--ablations: no ablation variants are shipped in {}", default_weights_dir().join("ablation").display());
        for (name, file) in shipped {
            let pipeline = load_checkpoint(&file).with_context(|| format!("--ablations: {}", file.display()))?;
            out.push(Arc::new(ModelGenerator::new(&format!("ablation-{name}"), pipeline, limits.max_frames)));
        }
    }
    out.push(Arc::new(GroundTruth::new(camera.clone(), limits.max_frames)?));
    Ok(out)
}

/// `drivingworld serve`.
pub fn run(a: ServeArgs) -> Result<()> {
    init_tracing();
    let camera = dw_world::Camera { supersample: a.supersample, ..dw_world::Camera::default() };
    camera.validate()?;
    anyhow::ensure!(a.max_frames >= 1, "--max-frames must be at least 1");
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    let limits = Limits {
        max_frames: a.max_frames,
        queue_capacity: a.queue,
        workers: a.workers.unwrap_or(cores.min(4)).max(1),
        max_connections: a.max_connections.max(1),
        ..Limits::default()
    };
    let generators = load_generators(&a, &camera, &limits)?;
    // Before listening, so the first visitor's rollout is not the one that pays for it.
    let t = std::time::Instant::now();
    generators[0].warm_up().context("warming up the default generator")?;
    tracing::info!(ms = t.elapsed().as_millis() as u64, generator = %generators[0].info().id, "warmed up");
    let web_root = a.web.clone().unwrap_or_else(default_web_root);
    anyhow::ensure!(web_root.join("frontend").is_dir(), "{} has no frontend/ folder (give --web DIR)", web_root.display());
    let study = Some(study::StudyOptions::from_flags(a.study_dir.as_deref(), a.admin_token_file.as_deref())?);
    let cfg = ServerConfig { generators, data: a.data.clone(), camera, limits, web_root, store_bytes: 256 << 20, study };
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().worker_threads(cores.clamp(1, 4)).build()?;
    rt.block_on(async move {
        let state = AppState::new(cfg)?;
        let listener = tokio::net::TcpListener::bind(&a.addr).await.with_context(|| format!("cannot listen on {}", a.addr))?;
        let addr = listener.local_addr()?;
        let names: Vec<String> = state.engine().infos.iter().map(|i| i.id.clone()).collect();
        println!("explorer listening on http://{addr}/ (generators: {}; Ctrl-C stops)", names.join(", "));
        serve(listener, state, shutdown_signal()).await
    })
}

/// Serve `state` on `listener` until `shutdown` resolves, then close connections and stop.
pub async fn serve(listener: tokio::net::TcpListener, state: Arc<AppState>, shutdown: impl std::future::Future<Output = ()> + Send + 'static) -> Result<()> {
    let st = state.clone();
    let on_shutdown = async move {
        shutdown.await;
        tracing::info!("shutting down");
        // Websockets are upgraded connections the graceful shutdown would wait on:
        // tell them to close, and stop the workers.
        let st2 = st.clone();
        let _ = tokio::task::spawn_blocking(move || st2.begin_shutdown()).await;
    };
    // User studies: resume unfinished stimuli jobs, print the admin URL.
    study::start(&state, listener.local_addr()?);
    let server = axum::serve(listener, app(state.clone()).into_make_service()).with_graceful_shutdown(on_shutdown);
    server.await.context("the server failed")?;
    tracing::info!("stopped");
    Ok(())
}

/// A server running in the background (tests, benchmarks).
pub struct RunningServer {
    pub addr: SocketAddr,
    pub state: Arc<AppState>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<Result<()>>>,
}

impl RunningServer {
    /// `http://addr`
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// `ws://addr/ws`
    pub fn ws_url(&self) -> String {
        format!("ws://{}/ws", self.addr)
    }

    /// Shut down gracefully and wait for it (at most 10 s).
    pub async fn stop(mut self) -> Result<()> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        match self.task.take() {
            Some(t) => tokio::time::timeout(Duration::from_secs(10), t).await.context("the server did not stop within 10 s")??,
            None => Ok(()),
        }
    }
}

impl Drop for RunningServer {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
    }
}

/// Start a server on `addr` (e.g. `127.0.0.1:0`) in the current tokio runtime.
pub async fn spawn(cfg: ServerConfig, addr: &str) -> Result<RunningServer> {
    let state = AppState::new(cfg)?;
    let listener = tokio::net::TcpListener::bind(addr).await.with_context(|| format!("cannot listen on {addr}"))?;
    let addr = listener.local_addr()?;
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(serve(listener, state.clone(), async move {
        let _ = rx.await;
    }));
    Ok(RunningServer { addr, state, stop: Some(tx), task: Some(task) })
}

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

/// Log to stderr; `RUST_LOG` overrides the default filter.
fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "drivingworld=info,tower_http=warn".into());
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}

/// PNG bytes of an RGB frame (fast compression: frames are small and streamed).
pub fn encode_png(img: &image::RgbImage) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let mut buf = Vec::with_capacity(img.as_raw().len() / 2);
    image::codecs::png::PngEncoder::new_with_quality(&mut buf, image::codecs::png::CompressionType::Fast, image::codecs::png::FilterType::Adaptive)
        .write_image(img.as_raw(), img.width(), img.height(), image::ExtendedColorType::Rgb8)?;
    Ok(buf)
}

/// Full attention weights as an 8-bit grey PNG, `cols` wide and `rows` high, each row
/// scaled so that its own maximum is white: a row then shows where that query looked and
/// what share each key got, whatever the row's peak.
pub fn encode_attention_rows(a: &AttentionMap) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let (rows, cols) = (a.rows as usize, a.cols as usize);
    anyhow::ensure!(a.values.len() == rows * cols, "attention matrix has {} values for {rows}x{cols}", a.values.len());
    let mut grey = Vec::with_capacity(rows * cols);
    for row in a.values.chunks(cols.max(1)) {
        let max = row.iter().copied().filter(|v| v.is_finite()).fold(0.0f32, f32::max);
        let scale = if max > 0.0 { 255.0 / max } else { 0.0 };
        grey.extend(row.iter().map(|v| if v.is_finite() { (v.max(0.0) * scale).round().min(255.0) as u8 } else { 0 }));
    }
    let mut buf = Vec::new();
    image::codecs::png::PngEncoder::new(&mut buf).write_image(&grey, a.cols, a.rows, image::ExtendedColorType::L8)?;
    Ok(buf)
}

/// An attention map as an 8-bit grey PNG scaled so that its maximum is white; returns
/// the PNG and that maximum.
pub fn encode_attention(a: &AttentionMap) -> Result<(Vec<u8>, f32)> {
    use image::ImageEncoder;
    anyhow::ensure!(a.values.len() == (a.rows * a.cols) as usize, "attention map has {} values for {}x{}", a.values.len(), a.rows, a.cols);
    let max = a.values.iter().copied().filter(|v| v.is_finite()).fold(0.0f32, f32::max);
    let scale = if max > 0.0 { 255.0 / max } else { 0.0 };
    let grey: Vec<u8> = a.values.iter().map(|v| if v.is_finite() { (v.max(0.0) * scale).round().min(255.0) as u8 } else { 0 }).collect();
    let mut buf = Vec::new();
    image::codecs::png::PngEncoder::new(&mut buf).write_image(&grey, a.cols, a.rows, image::ExtendedColorType::L8)?;
    Ok((buf, max))
}
