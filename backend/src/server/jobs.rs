//! Generation off the async runtime: a fixed pool of worker threads takes rollouts
//! from one bounded queue. Clients learn their place in the queue; a full queue is a
//! `busy` error, never a wait. A rollout stops within one frame of being cancelled
//! (by message, by a newer rollout on the same connection, or by the socket closing).

use super::generator::{CancelToken, Context, Generator, GeneratorInfo, RolloutRequest};
use super::ground_truth::GroundTruth;
use super::protocol::{
    encode_frame, mse, psnr_db, world_to_ego, BranchInfo, BranchSummary, ErrorCode, Exports, FrameHeader, FramePart,
    ProtocolError, ServerMessage, ValidBranch, ValidRollout, BRANCH_COLOURS,
};
use super::scenes::SceneCatalog;
use super::store::{RolloutRecord, RolloutStore, StoredFrame};
use bytes::Bytes;
use std::collections::VecDeque;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// What a connection's send task forwards to its socket.
#[derive(Debug)]
pub enum Outgoing {
    Text(ServerMessage),
    /// A binary frame message; dropped unsent if its rollout was cancelled meanwhile.
    Frame { cancel: CancelToken, bytes: Bytes },
    /// Close the socket with this code and reason.
    Close(u16, String),
}

/// A rollout waiting for, or running on, a worker.
pub struct Job {
    /// Server key of the rollout (exports use it).
    pub key: String,
    pub rollout: ValidRollout,
    pub cancel: CancelToken,
    pub out: mpsc::Sender<Outgoing>,
    /// Last queue position sent, to send only changes.
    last_ahead: Option<usize>,
}

impl Job {
    pub fn new(key: String, rollout: ValidRollout, cancel: CancelToken, out: mpsc::Sender<Outgoing>) -> Job {
        Job { key, rollout, cancel, out, last_ahead: None }
    }
}

/// Counters for `/healthz` and tests.
#[derive(Debug, Default)]
pub struct Stats {
    pub rollouts_started: AtomicU64,
    pub rollouts_completed: AtomicU64,
    pub rollouts_cancelled: AtomicU64,
    pub rollouts_failed: AtomicU64,
    /// Generated images (all branches).
    pub frames_generated: AtomicU64,
    pub busy_rejections: AtomicU64,
}

/// What the workers share: generators, scenes, the rollout store.
pub struct Engine {
    pub generators: Vec<Arc<dyn Generator>>,
    /// `info()` of each generator, read once.
    pub infos: Vec<GeneratorInfo>,
    pub catalog: Arc<SceneCatalog>,
    pub store: Arc<RolloutStore>,
    pub stats: Stats,
}

struct QueueState {
    waiting: VecDeque<Job>,
    /// Cancel tokens of running jobs (for shutdown).
    running: Vec<(String, CancelToken)>,
    shutdown: bool,
}

struct Shared {
    q: Mutex<QueueState>,
    cv: Condvar,
    capacity: usize,
    workers: usize,
    engine: Arc<Engine>,
}

/// The worker pool and its queue.
pub struct Pool {
    shared: Arc<Shared>,
    threads: Mutex<Vec<JoinHandle<()>>>,
}

/// Queue occupancy, for `/healthz`.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct QueueStatus {
    pub waiting: usize,
    pub running: usize,
    pub capacity: usize,
    pub workers: usize,
}

impl Pool {
    /// Start `workers` threads serving a queue of `capacity` waiting rollouts.
    pub fn start(engine: Arc<Engine>, workers: usize, capacity: usize) -> std::io::Result<Pool> {
        let shared = Arc::new(Shared {
            q: Mutex::new(QueueState { waiting: VecDeque::new(), running: Vec::new(), shutdown: false }),
            cv: Condvar::new(),
            capacity,
            workers: workers.max(1),
            engine,
        });
        let mut threads = Vec::new();
        for i in 0..shared.workers {
            let s = shared.clone();
            threads.push(std::thread::Builder::new().name(format!("dw-worker-{i}")).spawn(move || worker(&s))?);
        }
        Ok(Pool { shared, threads: Mutex::new(threads) })
    }

    pub fn engine(&self) -> &Arc<Engine> {
        &self.shared.engine
    }

    /// Queue a job; returns how many wait ahead of it, or `busy` when the queue is full.
    pub fn submit(&self, job: Job) -> Result<usize, ProtocolError> {
        let mut q = self.shared.q.lock().unwrap();
        if q.shutdown {
            return Err(ProtocolError::new(ErrorCode::Busy, "the server is shutting down"));
        }
        if q.waiting.len() >= self.shared.capacity {
            self.shared.engine.stats.busy_rejections.fetch_add(1, Ordering::Relaxed);
            return Err(ProtocolError::new(
                ErrorCode::Busy,
                format!("the server is busy: {} rollouts are waiting (the limit); try again in a moment", q.waiting.len()),
            ));
        }
        let ahead = q.waiting.len();
        q.waiting.push_back(job);
        self.shared.notify_positions(&mut q);
        self.shared.cv.notify_one();
        Ok(ahead)
    }

    /// Cancel rollout `key`: a waiting one leaves the queue at once (and gets its
    /// `done`), a running one stops before its next frame.
    pub fn cancel(&self, key: &str) {
        let mut q = self.shared.q.lock().unwrap();
        if let Some(i) = q.waiting.iter().position(|j| j.key == key) {
            let job = q.waiting.remove(i).expect("index from position");
            job.cancel.cancel();
            send_done_without_frames(&self.shared.engine, &job, "cancelled");
            self.shared.notify_positions(&mut q);
        } else if let Some((_, c)) = q.running.iter().find(|(k, _)| k == key) {
            c.cancel();
        }
    }

    pub fn status(&self) -> QueueStatus {
        let q = self.shared.q.lock().unwrap();
        QueueStatus { waiting: q.waiting.len(), running: q.running.len(), capacity: self.shared.capacity, workers: self.shared.workers }
    }

    /// Cancel everything and join the workers (each stops within one frame).
    pub fn shutdown(&self, timeout: Duration) {
        {
            let mut q = self.shared.q.lock().unwrap();
            q.shutdown = true;
            for job in std::mem::take(&mut q.waiting) {
                job.cancel.cancel();
                send_done_without_frames(&self.shared.engine, &job, "cancelled");
            }
            for (_, c) in &q.running {
                c.cancel();
            }
        }
        self.shared.cv.notify_all();
        let deadline = Instant::now() + timeout;
        let threads = std::mem::take(&mut *self.threads.lock().unwrap());
        for t in threads {
            while !t.is_finished() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(10));
            }
            if t.is_finished() {
                let _ = t.join();
            }
        }
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        self.shutdown(Duration::from_secs(2));
    }
}

impl Shared {
    /// Tell each waiting job its position when it changed (and only when it really waits).
    fn notify_positions(&self, q: &mut QueueState) {
        let free = self.workers.saturating_sub(q.running.len());
        for (i, job) in q.waiting.iter_mut().enumerate() {
            if i < free && job.last_ahead.is_none() {
                continue; // a worker takes it right away: no "queued" flash
            }
            if job.last_ahead != Some(i) {
                job.last_ahead = Some(i);
                let _ = job.out.try_send(Outgoing::Text(ServerMessage::Queued { id: job.rollout.id.clone(), ahead: i }));
            }
        }
    }
}

fn worker(s: &Shared) {
    loop {
        let job = {
            let mut q = s.q.lock().unwrap();
            loop {
                if q.shutdown {
                    return;
                }
                if let Some(j) = q.waiting.pop_front() {
                    q.running.push((j.key.clone(), j.cancel.clone()));
                    s.notify_positions(&mut q);
                    break j;
                }
                q = s.cv.wait(q).unwrap();
            }
        };
        let key = job.key.clone();
        if job.cancel.is_cancelled() {
            send_done_without_frames(&s.engine, &job, "cancelled");
        } else {
            // A panicking generator fails its rollout, not the worker.
            let out = job.out.clone();
            let id = job.rollout.id.clone();
            if std::panic::catch_unwind(AssertUnwindSafe(|| run_job(&s.engine, job))).is_err() {
                s.engine.stats.rollouts_failed.fetch_add(1, Ordering::Relaxed);
                let e = ProtocolError::new(ErrorCode::Internal, "the generator panicked; see the server log");
                let _ = out.blocking_send(Outgoing::Text(ServerMessage::Error { id: Some(id), error: e }));
            }
        }
        let mut q = s.q.lock().unwrap();
        q.running.retain(|(k, _)| k != &key);
        s.notify_positions(&mut q);
    }
}

fn send_done_without_frames(engine: &Engine, job: &Job, status: &str) {
    if status == "cancelled" {
        engine.stats.rollouts_cancelled.fetch_add(1, Ordering::Relaxed);
    }
    let _ = job.out.try_send(Outgoing::Text(ServerMessage::Done {
        id: job.rollout.id.clone(),
        rollout: job.key.clone(),
        status: status.into(),
        frames: 0,
        elapsed_ms: 0.0,
        first_frame_ms: None,
        ms_per_frame: None,
        frames_per_s: None,
        branches: Vec::new(),
        exports: Exports::default(),
    }));
}

/// Export URLs of rollout `key`.
pub fn exports_of(key: &str) -> Exports {
    Exports {
        gif: format!("/api/rollouts/{key}/export.gif"),
        mp4: super::video::mp4_available().then(|| format!("/api/rollouts/{key}/export.mp4")),
        sidecar: format!("/api/rollouts/{key}/sidecar.json"),
    }
}

fn run_job(engine: &Engine, job: Job) {
    let id = job.rollout.id.clone();
    let out = job.out.clone();
    if let Err(e) = run_job_inner(engine, job) {
        engine.stats.rollouts_failed.fetch_add(1, Ordering::Relaxed);
        tracing::warn!(rollout = %id, error = %e, "rollout failed");
        let _ = out.blocking_send(Outgoing::Text(ServerMessage::Error { id: Some(id), error: e }));
    }
}

fn internal(e: impl std::fmt::Display) -> ProtocolError {
    ProtocolError::new(ErrorCode::Internal, e.to_string())
}

fn run_job_inner(engine: &Engine, job: Job) -> Result<(), ProtocolError> {
    let t0 = Instant::now();
    let r = &job.rollout;
    let generator = engine.generators[r.generator].clone();
    let info = &engine.infos[r.generator];
    let size = info.frame_size;
    let ctx: Arc<Context> = engine
        .catalog
        .context(&r.scene, r.context_frames, size)
        .map_err(|e| ProtocolError::at(ErrorCode::NotFound, "scene", format!("{e:#}")))?;
    if info.needs_world && ctx.world.is_none() {
        return Err(ProtocolError::at(ErrorCode::Unsupported, "scene", format!("generator {} needs a scene of the bundled world; {} is real data", info.id, r.scene)));
    }
    let last = ctx.last_pose();
    let req = RolloutRequest {
        context: ctx.clone(),
        branches: r.branches.iter().map(|b| b.to_spec(&last, r.frames)).collect(),
        frames: r.frames,
        sampling: r.sampling,
        seed: r.seed,
        attention: r.attention,
        attention_map: r.attention_map,
        cancel: job.cancel.clone(),
    };
    let mut stream = generator.start(&req).map_err(|e| ProtocolError::new(ErrorCode::Unsupported, format!("{e:#}")))?;
    engine.stats.rollouts_started.fetch_add(1, Ordering::Relaxed);

    let world = ctx.world.clone();
    let truth_on = r.ground_truth && world.is_some();
    // The ground-truth generator's frames are the truth: no second render.
    let reuse_truth = info.id == GroundTruth::ID;
    let camera = engine.catalog.camera_for(size);
    let truth_renderer = match (&world, truth_on && !reuse_truth) {
        (Some(w), true) => Some(dw_world::Renderer::new(w, camera).map_err(internal)?),
        _ => None,
    };
    let branches: Vec<BranchInfo> = r
        .branches
        .iter()
        .enumerate()
        .map(|(i, b)| BranchInfo {
            index: i,
            name: b.name().to_string(),
            kind: match b {
                ValidBranch::Path { .. } => "path".into(),
                ValidBranch::DriveItself { .. } => "drive_itself".into(),
            },
            colour: BRANCH_COLOURS[i % BRANCH_COLOURS.len()].into(),
            truth: truth_on,
        })
        .collect();
    let context_resized = ctx.frames.first().is_some_and(|f| dw_data::FrameSize::of(f) != size);
    let record = engine.store.insert(RolloutRecord {
        key: job.key.clone(),
        id: r.id.clone(),
        scene: r.scene.to_string(),
        created_unix_s: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()),
        generator: info.clone(),
        params: r.params.clone(),
        context: ctx.clone(),
        branches: branches.clone(),
        frames: vec![Vec::new(); branches.len()],
        done: None,
        bytes: 0,
    });
    let send = |m: Outgoing| job.out.blocking_send(m).is_ok();
    let started = ServerMessage::Started {
        id: r.id.clone(),
        rollout: job.key.clone(),
        generator: info.id.clone(),
        checkpoint: info.checkpoint.clone(),
        scene: r.scene.to_string(),
        context_frames: r.context_frames,
        frames: r.frames,
        fps: ctx.fps,
        frame_size: size,
        branches: branches.clone(),
        context_resized,
    };
    let mut status = if send(Outgoing::Text(started)) { "complete" } else { "cancelled" };

    let mut summaries: Vec<BranchSummary> = (0..branches.len()).map(|i| BranchSummary { index: i, ..Default::default() }).collect();
    let mut psnr_sums = vec![(0.0f64, 0usize); branches.len()];
    let (mut steps, mut gen_time, mut first_frame_ms) = (0usize, Duration::ZERO, None);
    let mut failure = None;
    'frames: for k in 0..r.frames {
        if status != "complete" {
            break;
        }
        if job.cancel.is_cancelled() {
            status = "cancelled";
            break;
        }
        let ts = Instant::now();
        let frames = match stream.next_frame() {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => {
                failure = Some(internal(format!("the generator failed at frame {k}: {e:#}")));
                break;
            }
        };
        let dt = ts.elapsed();
        gen_time += dt;
        first_frame_ms.get_or_insert(t0.elapsed().as_secs_f64() * 1e3);
        if frames.len() != branches.len() {
            failure = Some(internal(format!("the generator returned {} frames for {} branches", frames.len(), branches.len())));
            break;
        }
        let t = ctx.future_time(k);
        for (b, f) in frames.into_iter().enumerate() {
            if dw_data::FrameSize::of(&f.image) != size {
                failure = Some(internal(format!("the generator made a {} frame; it declared {size}", dw_data::FrameSize::of(&f.image))));
                break 'frames;
            }
            let (on_road, collision) = match &world {
                Some(w) => (Some(w.on_road(&f.pose)), w.collision(&f.pose, t).map(collision_name)),
                None => (None, None),
            };
            if on_road == Some(false) {
                summaries[b].off_road.push(k);
            }
            if collision.is_some() {
                summaries[b].collisions.push(k);
            }
            let png = Bytes::from(super::encode_png(&f.image).map_err(internal)?);
            let mut parts = vec![FramePart { name: "image".into(), mime: "image/png".into(), bytes: png.len(), kind: None, layer: None, head: None, max: None }];
            let mut payload: Vec<Vec<u8>> = Vec::new();
            for a in f.attention.iter().filter(|_| r.attention) {
                let (bytes, max) = super::encode_attention(a).map_err(internal)?;
                parts.push(FramePart { name: "attention".into(), mime: "image/png".into(), bytes: bytes.len(), kind: Some(a.kind), layer: Some(a.layer), head: Some(a.head), max: Some(max) });
                payload.push(bytes);
            }
            for a in f.matrices.iter().filter(|_| r.attention) {
                let bytes = super::encode_attention_rows(a).map_err(internal)?;
                parts.push(FramePart { name: "attention_matrix".into(), mime: "image/png".into(), bytes: bytes.len(), kind: Some(a.kind), layer: Some(a.layer), head: Some(a.head), max: None });
                payload.push(bytes);
            }
            let ego = world_to_ego(&last, &[f.pose])[0];
            let header = FrameHeader {
                kind: "frame".into(),
                id: r.id.clone(),
                rollout: job.key.clone(),
                index: k,
                branch: b,
                layer: "generated".into(),
                pose: f.pose,
                ego,
                pose_source: f.pose_source,
                ms: dt.as_secs_f64() * 1e3,
                mse: None,
                psnr_db: None,
                on_road,
                collision: collision.clone(),
                parts,
            };
            let mut all: Vec<&[u8]> = vec![&png];
            all.extend(payload.iter().map(|p| p.as_slice()));
            let msg = Bytes::from(encode_frame(&header, &all));
            engine.stats.frames_generated.fetch_add(1, Ordering::Relaxed);
            if !send(Outgoing::Frame { cancel: job.cancel.clone(), bytes: msg }) {
                status = "cancelled";
                break 'frames;
            }
            let mut truth = None;
            if truth_on {
                let (truth_png, err) = if reuse_truth {
                    (png.clone(), 0.0)
                } else {
                    let img = truth_renderer.as_ref().expect("a renderer when truth is on").render(&f.pose, t);
                    let e = mse(&f.image, &img);
                    (Bytes::from(super::encode_png(&img).map_err(internal)?), e)
                };
                let p = psnr_db(err);
                match p {
                    Some(db) => {
                        psnr_sums[b].0 += db;
                        psnr_sums[b].1 += 1;
                        summaries[b].min_psnr_db = Some(summaries[b].min_psnr_db.map_or(db, |m: f64| m.min(db)));
                    }
                    None => summaries[b].identical_frames += 1,
                }
                let th = FrameHeader {
                    layer: "truth".into(),
                    mse: Some(err),
                    psnr_db: p,
                    parts: vec![FramePart { name: "image".into(), mime: "image/png".into(), bytes: truth_png.len(), kind: None, layer: None, head: None, max: None }],
                    ..header.clone()
                };
                let msg = Bytes::from(encode_frame(&th, &[&truth_png]));
                if !send(Outgoing::Frame { cancel: job.cancel.clone(), bytes: msg }) {
                    status = "cancelled";
                    break 'frames;
                }
                truth = Some((th, truth_png));
            }
            summaries[b].frames += 1;
            let mut rec = record.lock().unwrap();
            rec.bytes += png.len() + truth.as_ref().map_or(0, |t| t.1.len()) + 512;
            rec.frames[b].push(StoredFrame { header, png, truth });
        }
        steps += 1;
    }
    if let Some(e) = &failure {
        tracing::warn!(rollout = %r.id, error = %e, "generator failed");
        status = "failed";
    }
    for (s, (sum, n)) in summaries.iter_mut().zip(&psnr_sums) {
        s.mean_psnr_db = (*n > 0).then(|| sum / *n as f64);
    }
    let images = steps * branches.len();
    let gen_s = gen_time.as_secs_f64();
    let done = ServerMessage::Done {
        id: r.id.clone(),
        rollout: job.key.clone(),
        status: status.into(),
        frames: steps,
        elapsed_ms: t0.elapsed().as_secs_f64() * 1e3,
        first_frame_ms,
        ms_per_frame: (steps > 0).then(|| gen_s * 1e3 / steps as f64),
        frames_per_s: (gen_s > 0.0).then(|| images as f64 / gen_s),
        branches: summaries,
        exports: exports_of(&job.key),
    };
    record.lock().unwrap().done = Some(done.clone());
    let counter = match status {
        "complete" => &engine.stats.rollouts_completed,
        "cancelled" => &engine.stats.rollouts_cancelled,
        _ => &engine.stats.rollouts_failed,
    };
    counter.fetch_add(1, Ordering::Relaxed);
    if let Some(e) = failure {
        let _ = job.out.blocking_send(Outgoing::Text(ServerMessage::Error { id: Some(r.id.clone()), error: e }));
    }
    let _ = job.out.blocking_send(Outgoing::Text(done));
    Ok(())
}

/// A short name for what the ego hit (`vehicle`, `tree`, `building`, ...).
fn collision_name(c: dw_world::Collision) -> String {
    match c {
        dw_world::Collision::Vehicle { .. } => "vehicle".into(),
        dw_world::Collision::Prop { prop, .. } => format!("{prop:?}").to_lowercase(),
    }
}
