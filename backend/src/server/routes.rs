//! The router and the HTTP handlers: pages, the scene API (details, context frames,
//! thumbnails, the bird's-eye map, path checks), exports and `/healthz`.

use super::generator::GeneratorInfo;
use super::protocol::{check_path, ego_to_world, EgoPoint, Limits};
use super::scenes::{SceneCatalog, SceneId, MAP_AHEAD_M, MAP_METRES_PER_PX, MAP_SIZE};
use super::{export, pages, ws, AppState};
use axum::extract::{DefaultBodyLimit, Path, Query, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use bytes::Bytes;
use serde::{Deserialize, Serialize};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;
use tower_http::compression::CompressionLayer;
use tower_http::services::ServeDir;
use tower_http::set_header::SetResponseHeaderLayer;
use tower_http::timeout::TimeoutLayer;
use tower_http::trace::TraceLayer;

/// The whole app: pages, API, websocket and static files.
pub fn app(state: Arc<AppState>) -> Router {
    let no_cache = || SetResponseHeaderLayer::if_not_present(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    let http = Router::new()
        .route("/", get(pages::gallery))
        .route("/scene/{id}", get(pages::scene))
        .route("/healthz", get(healthz))
        .route("/api/info", get(info))
        .route("/api/scenes", get(list_scenes))
        .route("/api/scenes/{id}", get(scene_detail))
        .route("/api/scenes/{id}/context.png", get(context_png))
        .route("/api/scenes/{id}/thumb.png", get(thumb_png))
        .route("/api/scenes/{id}/map.png", get(map_png))
        .route("/api/scenes/{id}/check", post(check))
        .route("/api/scenes/{id}/pose-share", get(pose_share))
        .route("/api/scenes/{id}/gpt2-attention.png", get(gpt2_attention))
        .route("/api/rollouts/{key}/export.gif", get(export::gif))
        .route("/api/rollouts/{key}/export.mp4", get(export::mp4))
        .route("/api/rollouts/{key}/sidecar.json", get(export::sidecar))
        .layer(TimeoutLayer::with_status_code(StatusCode::REQUEST_TIMEOUT, Duration::from_secs(120)))
        .layer(DefaultBodyLimit::max(state.limits.max_message_bytes));
    let ui = ServeDir::new(state.web_root.join("frontend"));
    let assets = ServeDir::new(state.web_root.join("static"));
    Router::new()
        .merge(http)
        // User studies (issue #7): admin and participant pages under /study.
        .merge(super::study::routes::router())
        .route("/ws", get(ws::upgrade))
        .nest_service("/ui", tower::ServiceBuilder::new().layer(no_cache()).service(ui))
        .nest_service("/static", tower::ServiceBuilder::new().layer(no_cache()).service(assets))
        .fallback(pages::not_found)
        .layer(CompressionLayer::new())
        .layer(TraceLayer::new_for_http())
        .with_state(state)
}

/// One error type for handlers: a status and a message, sent as `{"error": ...}`.
#[derive(Debug)]
pub struct AppError {
    pub status: StatusCode,
    pub message: String,
}

impl AppError {
    pub fn new(status: StatusCode, message: impl Into<String>) -> Self {
        AppError { status, message: message.into() }
    }

    pub fn not_found(e: impl std::fmt::Display) -> Self {
        Self::new(StatusCode::NOT_FOUND, e.to_string())
    }

    pub fn bad_request(e: impl std::fmt::Display) -> Self {
        Self::new(StatusCode::BAD_REQUEST, e.to_string())
    }
}

impl From<anyhow::Error> for AppError {
    fn from(e: anyhow::Error) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, format!("{e:#}"))
    }
}

impl IntoResponse for AppError {
    fn into_response(self) -> Response {
        (self.status, Json(serde_json::json!({ "error": self.message }))).into_response()
    }
}

/// Run CPU-heavy work on the blocking pool, at most `AppState::heavy` at once.
pub async fn heavy<T: Send + 'static>(state: &AppState, f: impl FnOnce() -> Result<T, AppError> + Send + 'static) -> Result<T, AppError> {
    let _permit = state.heavy.acquire().await.map_err(|_| AppError::new(StatusCode::SERVICE_UNAVAILABLE, "shutting down"))?;
    tokio::task::spawn_blocking(f).await.map_err(|e| AppError::new(StatusCode::INTERNAL_SERVER_ERROR, format!("worker failed: {e}")))?
}

fn png(bytes: Bytes) -> Response {
    ([(header::CONTENT_TYPE, "image/png"), (header::CACHE_CONTROL, "public, max-age=3600")], bytes).into_response()
}

fn parse_scene(id: &str) -> Result<SceneId, AppError> {
    SceneId::parse(id).map_err(AppError::not_found)
}

/// `?context=K&generator=ID`: which context and which generator's frame size.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneQuery {
    pub context: Option<usize>,
    pub generator: Option<String>,
}

impl SceneQuery {
    fn generator<'a>(&self, infos: &'a [GeneratorInfo]) -> Result<&'a GeneratorInfo, AppError> {
        match &self.generator {
            None => Ok(&infos[0]),
            Some(g) => infos.iter().find(|i| &i.id == g).ok_or_else(|| AppError::not_found(format!("no generator `{g}`"))),
        }
    }

    /// The chosen generator itself, with its info.
    fn generator_arc(&self, e: &super::jobs::Engine) -> Result<(GeneratorInfo, Arc<dyn super::Generator>), AppError> {
        let info = self.generator(&e.infos)?;
        let i = e.infos.iter().position(|x| x.id == info.id).expect("the info came from this list");
        Ok((info.clone(), e.generators[i].clone()))
    }

    fn context(&self, info: &GeneratorInfo) -> usize {
        self.context.unwrap_or(info.context.default)
    }
}

#[derive(Serialize)]
struct Health {
    status: &'static str,
    version: &'static str,
    generators: Vec<String>,
    queue: super::jobs::QueueStatus,
    connections: usize,
    rollouts_started: u64,
    rollouts_completed: u64,
    rollouts_cancelled: u64,
    rollouts_failed: u64,
    frames_generated: u64,
    busy_rejections: u64,
    stored_rollouts: usize,
}

/// `GET /healthz`: liveness plus queue and counters.
pub async fn healthz(State(state): State<Arc<AppState>>) -> Json<serde_json::Value> {
    let e = state.engine();
    let s = &e.stats;
    let h = Health {
        status: "ok",
        version: env!("CARGO_PKG_VERSION"),
        generators: e.infos.iter().map(|i| i.id.clone()).collect(),
        queue: state.pool.status(),
        connections: state.connections.load(Ordering::Relaxed),
        rollouts_started: s.rollouts_started.load(Ordering::Relaxed),
        rollouts_completed: s.rollouts_completed.load(Ordering::Relaxed),
        rollouts_cancelled: s.rollouts_cancelled.load(Ordering::Relaxed),
        rollouts_failed: s.rollouts_failed.load(Ordering::Relaxed),
        frames_generated: s.frames_generated.load(Ordering::Relaxed),
        busy_rejections: s.busy_rejections.load(Ordering::Relaxed),
        stored_rollouts: e.store.len(),
    };
    Json(serde_json::to_value(h).expect("health serialises"))
}

#[derive(Serialize)]
struct Info<'a> {
    version: &'static str,
    protocol: u32,
    generators: &'a [GeneratorInfo],
    limits: &'a Limits,
    fps: f64,
}

/// `GET /api/info`: generators and limits (the same as the websocket's `hello`).
pub async fn info(State(state): State<Arc<AppState>>) -> Json<serde_json::Value> {
    let i = Info { version: env!("CARGO_PKG_VERSION"), protocol: super::protocol::PROTOCOL_VERSION, generators: &state.engine().infos, limits: &state.limits, fps: dw_world::FPS };
    Json(serde_json::to_value(i).expect("info serialises"))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ListQuery {
    pub page: Option<usize>,
    pub per_page: Option<usize>,
}

/// `GET /api/scenes?page=&per_page=`: featured bundled-world scenes and dataset clips.
pub async fn list_scenes(State(state): State<Arc<AppState>>, Query(q): Query<ListQuery>) -> Json<serde_json::Value> {
    let per_page = q.per_page.unwrap_or(24).clamp(1, 200);
    let page = q.page.unwrap_or(0);
    let cat = &state.engine().catalog;
    Json(serde_json::json!({
        "scenes": cat.featured(if page == 0 { 8 } else { 0 }, page, per_page),
        "data_total": cat.data_len(),
        "page": page,
        "per_page": per_page,
    }))
}

/// The scene as the scene page needs it.
#[derive(Debug, Serialize)]
pub struct SceneDetail {
    pub id: String,
    pub kind: &'static str,
    pub title: String,
    pub tags: Vec<String>,
    pub look: Option<String>,
    pub world_seed: Option<u64>,
    pub has_world: bool,
    pub fps: f64,
    pub generator: String,
    pub frame_size: dw_data::FrameSize,
    pub context_frames: usize,
    pub max_context: usize,
    /// World time of context frame 0, seconds.
    pub start_time: f64,
    /// World poses of the context frames.
    pub context_poses: Vec<dw_data::Pose>,
    /// The context poses in the ego frame of the last one (the past path on the map).
    pub past: Vec<EgoPoint>,
    /// Speed at the end of the context, m/s.
    pub ego_speed: f64,
    /// The recorded drive after the context, in the same ego frame.
    pub recorded_future: Vec<EgoPoint>,
    pub map: Option<MapInfo>,
    pub urls: SceneUrls,
}

/// The bird's-eye map and how ego-frame metres map to its pixels:
/// `col = ego_px[0] - y / metres_per_px`, `row = ego_px[1] - x / metres_per_px`.
#[derive(Debug, Serialize)]
pub struct MapInfo {
    pub url: String,
    pub width: u32,
    pub height: u32,
    pub metres_per_px: f64,
    pub ego_px: [f64; 2],
    pub view: dw_world::BevView,
}

#[derive(Debug, Serialize)]
pub struct SceneUrls {
    pub context: String,
    pub thumb: String,
    pub check: String,
    pub page: String,
}

/// `GET /api/scenes/{id}?context=K`
pub async fn scene_detail(State(state): State<Arc<AppState>>, Path(id): Path<String>, Query(q): Query<SceneQuery>) -> Result<Json<SceneDetail>, AppError> {
    let scene = parse_scene(&id)?;
    let e = state.engine().clone();
    let (info, generator) = q.generator_arc(&e)?;
    let k = q.context(&info);
    let (e2, state2, scene2, info2) = (e.clone(), state.clone(), scene.clone(), info.clone());
    let detail = heavy(&state, move || {
        let sp = e.catalog.poses(&scene).map_err(AppError::not_found)?;
        if k == 0 || k > sp.max_context() {
            return Err(AppError::bad_request(format!("context must be in 1..={} for {scene}", sp.max_context())));
        }
        let last = sp.poses[k - 1];
        let past = super::protocol::world_to_ego(&last, &sp.poses[..k]);
        let ego_speed = if k >= 2 {
            let (a, b) = (sp.poses[k - 2], sp.poses[k - 1]);
            (b.x - a.x).hypot(b.y - a.y) * sp.meta.fps
        } else {
            sp.poses.get(1).map_or(0.0, |b| (b.x - sp.poses[0].x).hypot(b.y - sp.poses[0].y) * sp.meta.fps)
        };
        let q = format!("?context={k}&generator={}", info.id);
        let map = sp.world.as_ref().map(|_| {
            let view = SceneCatalog::map_view(&last);
            MapInfo {
                url: format!("/api/scenes/{scene}/map.png?context={k}"),
                width: MAP_SIZE,
                height: MAP_SIZE,
                metres_per_px: MAP_METRES_PER_PX,
                ego_px: [MAP_SIZE as f64 / 2.0, MAP_SIZE as f64 / 2.0 + MAP_AHEAD_M / MAP_METRES_PER_PX],
                view,
            }
        });
        let (kind, title) = match &scene {
            SceneId::World { seed, clip } => ("world", format!("World {seed} · drive {clip}")),
            SceneId::Data { .. } => ("data", sp.meta.name.clone()),
        };
        Ok(Json(SceneDetail {
            id: scene.to_string(),
            kind,
            title,
            look: sp.world.as_ref().map(|w| w.palette.look.name().to_string()),
            tags: sp.meta.tags.clone(),
            world_seed: sp.meta.world_seed,
            has_world: sp.world.is_some(),
            fps: sp.meta.fps,
            generator: info.id.clone(),
            frame_size: info.frame_size,
            context_frames: k,
            max_context: sp.max_context().min(info.context.max),
            start_time: sp.meta.start_time,
            context_poses: sp.poses[..k].to_vec(),
            past,
            ego_speed,
            recorded_future: super::protocol::world_to_ego(&last, &sp.poses[k..]),
            map,
            urls: SceneUrls {
                context: format!("/api/scenes/{scene}/context.png{q}"),
                thumb: format!("/api/scenes/{scene}/thumb.png{q}"),
                check: format!("/api/scenes/{scene}/check"),
                page: format!("/scene/{scene}"),
            },
        }))
    })
    .await?;
    // While the person looks and draws a path, the generator gets ready for this context
    // (the world model encodes it), so the rollout's first frame skips that wait.
    tokio::spawn(async move {
        let prepared = heavy(&state2, move || {
            let ctx = e2.catalog.context(&scene2, k, info2.frame_size).map_err(AppError::not_found)?;
            generator.prepare(&ctx).map_err(AppError::from)
        });
        if let Err(e) = prepared.await {
            tracing::debug!(error = ?e, "preparing a context failed");
        }
    });
    Ok(detail)
}

/// `GET /api/scenes/{id}/context.png?context=K`: the context frames, stacked vertically.
pub async fn context_png(State(state): State<Arc<AppState>>, Path(id): Path<String>, Query(q): Query<SceneQuery>) -> Result<Response, AppError> {
    let scene = parse_scene(&id)?;
    let e = state.engine().clone();
    let info = q.generator(&e.infos)?.clone();
    let k = q.context(&info);
    let bytes = heavy(&state, move || e.catalog.filmstrip_png(&scene, k, info.frame_size).map_err(AppError::not_found)).await?;
    Ok(png(bytes))
}

/// `GET /api/scenes/{id}/thumb.png`: the last context frame.
pub async fn thumb_png(State(state): State<Arc<AppState>>, Path(id): Path<String>, Query(q): Query<SceneQuery>) -> Result<Response, AppError> {
    let scene = parse_scene(&id)?;
    let e = state.engine().clone();
    let info = q.generator(&e.infos)?.clone();
    let k = q.context(&info);
    let bytes = heavy(&state, move || e.catalog.thumbnail_png(&scene, k, info.frame_size).map_err(AppError::not_found)).await?;
    Ok(png(bytes))
}

/// `GET /api/scenes/{id}/map.png?context=K`: the bird's-eye map (404 without a world).
pub async fn map_png(State(state): State<Arc<AppState>>, Path(id): Path<String>, Query(q): Query<SceneQuery>) -> Result<Response, AppError> {
    let scene = parse_scene(&id)?;
    let e = state.engine().clone();
    let info = q.generator(&e.infos)?.clone();
    let k = q.context(&info);
    let s2 = scene.clone();
    let bytes = heavy(&state, move || e.catalog.map_png(&s2, k).map_err(AppError::not_found)).await?;
    bytes.map(png).ok_or_else(|| AppError::not_found(format!("scene {scene} has no bundled world, so no map")))
}

/// Body of `POST /api/scenes/{id}/check`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckRequest {
    #[serde(default)]
    pub context_frames: Option<usize>,
    pub points: Vec<EgoPoint>,
}

/// One checked point.
#[derive(Debug, Serialize)]
pub struct CheckedPoint {
    pub on_road: bool,
    pub collision: Option<String>,
}

/// `POST /api/scenes/{id}/check`: is each point of an ego-frame path on the road, and
/// does the ego hit anything there at that frame's time?
pub async fn check(State(state): State<Arc<AppState>>, Path(id): Path<String>, body: Result<Json<CheckRequest>, axum::extract::rejection::JsonRejection>) -> Result<Json<serde_json::Value>, AppError> {
    let Json(req) = body.map_err(|e| AppError::bad_request(e.body_text()))?;
    let scene = parse_scene(&id)?;
    let e = state.engine().clone();
    let k = req.context_frames.unwrap_or(e.infos[0].context.default);
    let limits = state.limits.clone();
    heavy(&state, move || {
        check_path(0, &req.points, 0, &limits).map_err(|e| AppError::bad_request(e.message))?;
        let sp = e.catalog.poses(&scene).map_err(AppError::not_found)?;
        if k == 0 || k > sp.max_context() {
            return Err(AppError::bad_request(format!("context_frames must be in 1..={}", sp.max_context())));
        }
        let Some(world) = &sp.world else {
            return Ok(Json(serde_json::json!({ "available": false, "points": [], "off_road": [], "collisions": [] })));
        };
        let poses = if req.points.is_empty() { Vec::new() } else { ego_to_world(&sp.poses[k - 1], &req.points) };
        let t = |i: usize| sp.meta.start_time + (k + i) as f64 / sp.meta.fps;
        let points: Vec<CheckedPoint> = poses
            .iter()
            .enumerate()
            .map(|(i, p)| CheckedPoint {
                on_road: world.on_road(p),
                collision: world.collision(p, t(i)).map(|c| match c {
                    dw_world::Collision::Vehicle { .. } => "vehicle".to_string(),
                    dw_world::Collision::Prop { prop, .. } => format!("{prop:?}").to_lowercase(),
                }),
            })
            .collect();
        let off_road: Vec<usize> = points.iter().enumerate().filter(|(_, p)| !p.on_road).map(|(i, _)| i).collect();
        let collisions: Vec<usize> = points.iter().enumerate().filter(|(_, p)| p.collision.is_some()).map(|(i, _)| i).collect();
        Ok(Json(serde_json::json!({ "available": true, "points": points, "off_road": off_road, "collisions": collisions })))
    })
    .await
}

/// `GET /api/scenes/{id}/pose-share?context=K&generator=ID`: the pose-token share of the
/// generator's image-token attention over the scene's context, per layer, with balanced
/// attention on and off (paper Fig. 3). 400 for a generator without attention.
pub async fn pose_share(State(state): State<Arc<AppState>>, Path(id): Path<String>, Query(q): Query<SceneQuery>) -> Result<Json<super::PoseShareReport>, AppError> {
    let scene = parse_scene(&id)?;
    let e = state.engine().clone();
    let (info, generator) = q.generator_arc(&e)?;
    let k = q.context(&info);
    if info.attention.is_none() {
        return Err(AppError::bad_request(format!("generator {} has no attention, so no pose share", info.id)));
    }
    if k < 2 || k > info.context.max {
        return Err(AppError::bad_request(format!("context must be in 2..={} for the pose share of {}", info.context.max, info.id)));
    }
    heavy(&state, move || {
        let ctx = e.catalog.context(&scene, k, info.frame_size).map_err(AppError::not_found)?;
        let report = generator.pose_share(&ctx)?;
        report.map(Json).ok_or_else(|| AppError::bad_request(format!("generator {} has no pose share", info.id)))
    })
    .await
}

/// `?context=K&generator=ID&layer=L&head=H|mean|max`
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gpt2Query {
    pub context: Option<usize>,
    pub generator: Option<String>,
    pub layer: Option<u32>,
    pub head: Option<String>,
}

/// Most context frames the GPT-2 matrix is drawn for (L = 8 x 130 tokens: a 1040 px square).
const GPT2_MAX_FRAMES: usize = 8;
/// Width of the strips on the top and left edges that mark each token's kind.
const GPT2_MARGIN: u32 = 6;

/// `GET /api/scenes/{id}/gpt2-attention.png?context=K&generator=ID&layer=L&head=H`: the GPT-2
/// baseline's full causal attention over the scene's context flattened into one sequence
/// (paper Fig. 3). One pixel per (query row, key column), each row scaled to its own
/// maximum; pose-token columns tinted orange, and the edge strips mark pose tokens
/// (orange) and each frame's image tokens (alternating greys). Headers: `x-dw-trained`,
/// `x-dw-source`, `x-dw-pose-share`, `x-dw-uniform`, `x-dw-layers`, `x-dw-heads`,
/// `x-dw-frames`, `x-dw-frame-tokens`.
pub async fn gpt2_attention(State(state): State<Arc<AppState>>, Path(id): Path<String>, Query(q): Query<Gpt2Query>) -> Result<Response, AppError> {
    let scene = parse_scene(&id)?;
    let e = state.engine().clone();
    let (info, generator) = SceneQuery { context: q.context, generator: q.generator.clone() }.generator_arc(&e)?;
    let k = q.context.unwrap_or(4);
    if info.attention.is_none() {
        return Err(AppError::bad_request(format!("generator {} has no attention, so no GPT-2 baseline beside it", info.id)));
    }
    if k == 0 || k > GPT2_MAX_FRAMES.min(info.context.max) {
        return Err(AppError::bad_request(format!("context must be in 1..={} for the GPT-2 matrix", GPT2_MAX_FRAMES.min(info.context.max))));
    }
    let head = match q.head.as_deref() {
        None => super::Head::Index(0),
        Some(h) => h.parse().map_err(AppError::bad_request)?,
    };
    let layer = q.layer.unwrap_or(0);
    let (png, a) = heavy(&state, move || {
        let ctx = e.catalog.context(&scene, k, info.frame_size).map_err(AppError::not_found)?;
        let a = generator.gpt2_attention(&ctx, layer, head).map_err(|err| AppError::bad_request(format!("{err:#}")))?;
        let a = a.ok_or_else(|| AppError::bad_request(format!("generator {} has no GPT-2 baseline", info.id)))?;
        Ok((gpt2_png(&a)?, a))
    })
    .await?;
    let (share, uniform) = a.pose_share();
    let ascii = |s: &str| s.chars().map(|c| if c.is_ascii_graphic() || c == ' ' { c } else { '_' }).collect::<String>();
    let headers = [
        ("x-dw-trained", a.trained.to_string()),
        ("x-dw-source", ascii(&a.source)),
        ("x-dw-pose-share", format!("{share:.6}")),
        ("x-dw-uniform", format!("{uniform:.6}")),
        ("x-dw-layers", a.layers.to_string()),
        ("x-dw-heads", a.heads.to_string()),
        ("x-dw-frames", a.frames.to_string()),
        ("x-dw-frame-tokens", a.frame_tokens.to_string()),
    ];
    let mut res = ([(header::CONTENT_TYPE, "image/png"), (header::CACHE_CONTROL, "no-cache")], png).into_response();
    for (k, v) in headers {
        res.headers_mut().insert(k, HeaderValue::from_str(&v).map_err(|e| AppError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?);
    }
    Ok(res)
}

/// Draws the matrix of [`gpt2_attention`].
fn gpt2_png(a: &super::Gpt2Attention) -> Result<Vec<u8>, AppError> {
    let (s, l) = (a.frame_tokens, a.frames * a.frame_tokens);
    if a.weights.len() != l * l {
        return Err(AppError::new(StatusCode::INTERNAL_SERVER_ERROR, format!("GPT-2 weights: {} values for {l}x{l}", a.weights.len())));
    }
    let m = GPT2_MARGIN;
    let side = l as u32 + m;
    let kind_colour = |t: usize| if t % s < 2 { image::Rgb([255, 139, 61]) } else if (t / s) % 2 == 0 { image::Rgb([120, 126, 138]) } else { image::Rgb([70, 75, 86]) };
    let mut img = image::RgbImage::from_pixel(side, side, image::Rgb([11, 14, 19]));
    for t in 0..l {
        for d in 0..m - 1 {
            img.put_pixel(m + t as u32, d, kind_colour(t));
            img.put_pixel(d, m + t as u32, kind_colour(t));
        }
    }
    for q in 0..l {
        let row = &a.weights[q * l..(q + 1) * l];
        let max = row.iter().copied().fold(0f32, f32::max).max(1e-12);
        for (k, &w) in row.iter().enumerate().take(q + 1) {
            let v = (w / max).clamp(0.0, 1.0).sqrt(); // sqrt: small weights stay visible
            let px = if k % s < 2 { [255.0 * v, 160.0 * v, 60.0 * v] } else { [255.0 * v; 3] };
            img.put_pixel(m + k as u32, m + q as u32, image::Rgb(px.map(|c| c.round() as u8)));
        }
    }
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).map_err(|e| AppError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
    Ok(out.into_inner())
}
