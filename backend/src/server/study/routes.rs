//! The study router: admin pages and JSON API (behind the admin token), participant
//! pages and JSON API (behind each participant's secret token), clip and map files,
//! exports. Also the pieces every handler shares: the error type, authentication,
//! CSRF checks, cookies.
//!
//! Security model (docs/study.md):
//! - Admin: `Authorization: Bearer <token>` (scripts; not sent by browsers on their own,
//!   so no CSRF check), or the session cookie set by the login form (HttpOnly,
//!   SameSite=Lax); with the cookie, every form carries the session's CSRF token and
//!   every JSON POST an `X-CSRF-Token` header.
//! - Participant: the 128-bit token in their link is the only key to their session;
//!   answers must carry the session's CSRF token in `X-Study-Csrf` (a custom header also
//!   forces a CORS preflight, which this server never grants).
//! - Every study response has a strict Content-Security-Policy (no inline script), no
//!   framing, no Referer to other sites (links carry tokens) and no caching unless set
//!   otherwise.

use super::super::AppState;
use super::db::{ParticipantRow, StudyRow, VoteOutcome};
use super::design::StudySpec;
use super::stimuli::MapMeta;
use super::{ct_eq, pages, random_token, results, stimuli, Studies};
use axum::extract::rejection::JsonRejection;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::json;
use std::collections::BTreeMap;
use std::sync::Arc;
use tower_http::set_header::SetResponseHeaderLayer;

/// Every study route (merged into the app by `routes::app`).
pub fn router() -> Router<Arc<AppState>> {
    let csp = "default-src 'self'; img-src 'self' data: blob:; style-src 'self' 'unsafe-inline'; script-src 'self'; connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'; form-action 'self'";
    Router::new()
        // Admin pages.
        .route("/study/admin", get(pages::admin_index))
        .route("/study/admin/login", post(pages::admin_login))
        .route("/study/admin/logout", post(pages::admin_logout))
        .route("/study/admin/new", get(pages::admin_new).post(pages::admin_create))
        .route("/study/admin/{id}", get(pages::admin_study))
        .route("/study/admin/{id}/invites", post(pages::admin_invites))
        .route("/study/admin/{id}/exclude", post(pages::admin_exclude))
        .route("/study/admin/{id}/results", get(pages::admin_results))
        .route("/study/admin/{id}/stimuli/{file}", get(admin_stimulus))
        .route("/study/admin/{id}/export/{file}", get(export))
        // Admin JSON API.
        .route("/study/api/admin/studies", get(api_studies).post(api_create))
        .route("/study/api/admin/{id}", get(api_study))
        .route("/study/api/admin/{id}/invites", post(api_invites))
        // Participants.
        .route("/study/open/{token}", get(pages::open_consent).post(pages::open_join))
        .route("/study/p/{token}", get(pages::participant))
        .route("/study/p/{token}/consent", post(pages::participant_consent))
        .route("/study/p/{token}/clip/{pos}/{side}", get(clip))
        .route("/study/p/{token}/map/{pos}", get(map))
        .route("/study/api/p/{token}/state", get(api_state))
        .route("/study/api/p/{token}/consent", post(api_consent))
        .route("/study/api/p/{token}/answer", post(api_answer))
        .layer(SetResponseHeaderLayer::overriding(header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(csp)))
        .layer(SetResponseHeaderLayer::overriding(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY")))
        .layer(SetResponseHeaderLayer::overriding(header::REFERRER_POLICY, HeaderValue::from_static("same-origin")))
        .layer(SetResponseHeaderLayer::overriding(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff")))
        .layer(SetResponseHeaderLayer::if_not_present(header::CACHE_CONTROL, HeaderValue::from_static("no-store")))
}

// ---- errors

/// How an error is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shown {
    Json,
    /// A plain page that names nothing about the study's conditions.
    Page,
    /// The admin login page (for 401 on admin pages).
    Login,
}

/// One error type for study handlers.
#[derive(Debug)]
pub struct StudyError {
    pub status: StatusCode,
    pub message: String,
    pub shown: Shown,
}

impl StudyError {
    pub fn json(status: StatusCode, message: impl Into<String>) -> Self {
        StudyError { status, message: message.into(), shown: Shown::Json }
    }

    pub fn page(status: StatusCode, message: impl Into<String>) -> Self {
        StudyError { status, message: message.into(), shown: Shown::Page }
    }

    /// Show this error as a page instead of JSON.
    pub fn as_page(mut self) -> Self {
        if self.shown == Shown::Json {
            self.shown = Shown::Page;
        }
        self
    }
}

impl From<anyhow::Error> for StudyError {
    fn from(e: anyhow::Error) -> Self {
        tracing::error!(error = %format!("{e:#}"), "study request failed");
        StudyError::json(StatusCode::INTERNAL_SERVER_ERROR, format!("{e:#}"))
    }
}

impl IntoResponse for StudyError {
    fn into_response(self) -> Response {
        let mut res = match self.shown {
            Shown::Json => (self.status, Json(json!({ "error": self.message }))).into_response(),
            Shown::Page => (self.status, pages::MessagePage { title: "Sorry".into(), message: self.message, refresh: false }).into_response(),
            Shown::Login => (self.status, pages::LoginPage { message: self.message }).into_response(),
        };
        if self.status == StatusCode::UNAUTHORIZED {
            res.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer realm=\"study-admin\""));
        }
        res
    }
}

/// Run blocking work (SQLite, files) off the async runtime.
pub async fn blocking<T: Send + 'static>(f: impl FnOnce() -> anyhow::Result<T> + Send + 'static) -> Result<T, StudyError> {
    tokio::task::spawn_blocking(f).await.map_err(|e| StudyError::json(StatusCode::INTERNAL_SERVER_ERROR, format!("worker failed: {e}")))?.map_err(StudyError::from)
}

/// The server's studies, or 404 when this server runs without them.
pub fn studies(state: &AppState) -> Result<Arc<Studies>, StudyError> {
    state.study.clone().ok_or_else(|| StudyError::json(StatusCode::NOT_FOUND, "this server runs without user studies"))
}

// ---- cookies and authentication

pub const ADMIN_COOKIE: &str = "dw_study_admin";
/// Double-submit cookie of the open link's consent form.
pub const FORM_COOKIE: &str = "dw_study_form";

/// The value of cookie `name`.
pub fn cookie(headers: &HeaderMap, name: &str) -> Option<String> {
    headers.get_all(header::COOKIE).iter().filter_map(|v| v.to_str().ok()).flat_map(|v| v.split(';')).find_map(|kv| {
        let (k, v) = kv.trim().split_once('=')?;
        (k == name).then(|| v.trim().to_string())
    })
}

/// A `Set-Cookie` value scoped to the study pages.
pub fn set_cookie(name: &str, value: &str, max_age_s: u64, same_site: &str) -> HeaderValue {
    HeaderValue::from_str(&format!("{name}={value}; Path=/study; HttpOnly; SameSite={same_site}; Max-Age={max_age_s}")).expect("cookie values are hex")
}

/// How an admin request was authenticated.
#[derive(Debug, Clone)]
pub enum Admin {
    /// `Authorization: Bearer <admin token>`.
    Bearer,
    /// The login cookie; forms must return `csrf`.
    Session { id: String, csrf: String },
}

impl Admin {
    /// The CSRF token forms must carry (empty for bearer requests, which need none).
    pub fn csrf(&self) -> &str {
        match self {
            Admin::Bearer => "",
            Admin::Session { csrf, .. } => csrf,
        }
    }

    /// Check a form's or header's CSRF token.
    pub fn check_csrf(&self, given: Option<&str>) -> Result<(), StudyError> {
        match self {
            Admin::Bearer => Ok(()),
            Admin::Session { csrf, .. } if given.is_some_and(|g| ct_eq(g, csrf)) => Ok(()),
            Admin::Session { .. } => Err(StudyError::json(StatusCode::FORBIDDEN, "missing or wrong CSRF token: reload the page and try again")),
        }
    }
}

/// Authenticate an admin request (401 otherwise, shown as `shown`).
pub async fn admin(state: &AppState, headers: &HeaderMap, shown: Shown) -> Result<(Arc<Studies>, Admin), StudyError> {
    let studies = studies(state)?;
    let unauthorised = |m: &str| StudyError { status: StatusCode::UNAUTHORIZED, message: m.into(), shown };
    if let Some(v) = headers.get(header::AUTHORIZATION) {
        let token = v.to_str().ok().and_then(|v| v.strip_prefix("Bearer ")).unwrap_or("");
        return if studies.is_admin_token(token) { Ok((studies, Admin::Bearer)) } else { Err(unauthorised("wrong admin token")) };
    }
    let Some(sid) = cookie(headers, ADMIN_COOKIE).filter(|s| s.len() == 32) else {
        return Err(unauthorised("the study admin pages need the admin token"));
    };
    let s2 = studies.clone();
    let sid2 = sid.clone();
    match blocking(move || s2.db.admin_session(&sid2)).await? {
        Some(csrf) => Ok((studies, Admin::Session { id: sid, csrf })),
        None => Err(unauthorised("your admin session has expired: log in again")),
    }
}

/// Refuse a state-changing request whose `Origin` is another site (belt and braces on
/// top of the CSRF tokens and SameSite cookies). An opaque `null` origin (privacy
/// settings) passes here; the CSRF token still has to match.
pub fn same_origin(headers: &HeaderMap) -> Result<(), StudyError> {
    let (Some(origin), Some(host)) = (headers.get(header::ORIGIN), headers.get(header::HOST)) else { return Ok(()) };
    let origin = origin.to_str().unwrap_or("");
    if origin == "null" {
        return Ok(());
    }
    let host = host.to_str().unwrap_or("");
    let bare = origin.strip_prefix("http://").or_else(|| origin.strip_prefix("https://")).unwrap_or(origin);
    if bare == host {
        Ok(())
    } else {
        Err(StudyError::json(StatusCode::FORBIDDEN, "cross-site request refused"))
    }
}

// ---- shared study operations

/// Validate and store a study, create its invites, start its stimuli job.
pub async fn create_study(state: &Arc<AppState>, studies: &Arc<Studies>, mut spec: StudySpec, invites: usize) -> Result<i64, StudyError> {
    let bad = |m: String| StudyError::json(StatusCode::UNPROCESSABLE_ENTITY, m);
    spec.validate(&state.engine().infos).map_err(bad)?;
    if invites > 500 {
        return Err(bad("at most 500 invites at once".into()));
    }
    // Scenes must exist, have a world (for the map), and be long enough.
    let engine = state.engine().clone();
    let scenes = spec.scenes.clone();
    let need = spec.context_frames + spec.frames;
    let problem = blocking(move || {
        for s in &scenes {
            let id = match super::super::scenes::SceneId::parse(s) {
                Ok(id) => id,
                Err(e) => return Ok(Some(e.to_string())),
            };
            match engine.catalog.poses(&id) {
                Err(e) => return Ok(Some(format!("scene {s}: {e:#}"))),
                Ok(p) if p.world.is_none() => return Ok(Some(format!("scene {s} has no bundled world, so no map to draw the path on"))),
                Ok(p) if p.poses.len() < need => return Ok(Some(format!("scene {s} has {} frames; the clips need {need}", p.poses.len()))),
                Ok(_) => {}
            }
        }
        Ok(None)
    })
    .await?;
    if let Some(p) = problem {
        return Err(bad(p));
    }
    let s2 = studies.clone();
    let id = blocking(move || {
        let open = spec.open_link.then(random_token);
        let id = s2.db.create_study(&spec, open.as_deref())?;
        for i in 0..invites {
            s2.db.create_participant(id, &spec, "invite", &format!("invite {}", i + 1), &random_token(), &random_token())?;
        }
        Ok(id)
    })
    .await?;
    stimuli::spawn_job(state, id);
    Ok(id)
}

/// The study `id` (404 otherwise).
pub async fn study(studies: &Arc<Studies>, id: i64, shown: Shown) -> Result<StudyRow, StudyError> {
    let s2 = studies.clone();
    blocking(move || s2.db.study(id)).await?.ok_or(StudyError { status: StatusCode::NOT_FOUND, message: format!("there is no study {id}"), shown })
}

/// The participant with secret `token` (404 otherwise: a wrong token reveals nothing).
pub async fn participant(studies: &Arc<Studies>, token: String, shown: Shown) -> Result<(ParticipantRow, StudyRow), StudyError> {
    let s2 = studies.clone();
    let not_found = StudyError { status: StatusCode::NOT_FOUND, message: "This link is not valid. Check that you copied all of it.".into(), shown };
    if token.len() != 32 || !token.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(not_found);
    }
    let found = blocking(move || {
        let Some(p) = s2.db.participant_by_token(&token)? else { return Ok(None) };
        let s = s2.db.study(p.study_id)?.ok_or_else(|| anyhow::anyhow!("participant {} has no study", p.id))?;
        Ok(Some((p, s)))
    })
    .await?;
    found.ok_or(not_found)
}

/// Participant and admin links of a study.
pub fn participant_link(token: &str) -> String {
    format!("/study/p/{token}")
}

pub fn open_link(token: &str) -> String {
    format!("/study/open/{token}")
}

/// The summary and raw rows of a study's votes.
pub async fn analyse(studies: &Arc<Studies>, study: StudyRow, samples: usize) -> Result<(results::Summary, Vec<results::RawVote>, Vec<ParticipantRow>), StudyError> {
    let s2 = studies.clone();
    blocking(move || {
        let ps = s2.db.participants(study.id)?;
        let votes = s2.db.votes(study.id)?;
        let summary = results::summarise(&study, &ps, &votes, samples);
        let raw = results::raw_votes(&study, &summary.catch, &votes);
        Ok((summary, raw, ps))
    })
    .await
}

// ---- admin API

/// `GET /study/api/admin/studies`
async fn api_studies(State(state): State<Arc<AppState>>, headers: HeaderMap) -> Result<Response, StudyError> {
    let (studies, _) = admin(&state, &headers, Shown::Json).await?;
    let s2 = studies.clone();
    let rows = blocking(move || s2.db.studies()).await?;
    let list: Vec<_> = rows.iter().map(|s| json!({ "id": s.id, "title": s.title, "status": s.status, "created_ms": s.created_ms })).collect();
    Ok(Json(json!({ "studies": list })).into_response())
}

/// `POST /study/api/admin/studies` with a StudySpec: create a study.
async fn api_create(State(state): State<Arc<AppState>>, headers: HeaderMap, body: Result<Json<StudySpec>, JsonRejection>) -> Result<Response, StudyError> {
    same_origin(&headers)?;
    let (studies, who) = admin(&state, &headers, Shown::Json).await?;
    who.check_csrf(headers.get("x-csrf-token").and_then(|v| v.to_str().ok()))?;
    let Json(spec) = body.map_err(|e| StudyError::json(e.status(), e.body_text()))?;
    let id = create_study(&state, &studies, spec, 0).await?;
    let s = study(&studies, id, Shown::Json).await?;
    Ok((StatusCode::CREATED, Json(study_json(&studies, &s).await?)).into_response())
}

async fn study_json(studies: &Arc<Studies>, s: &StudyRow) -> Result<serde_json::Value, StudyError> {
    let s2 = studies.clone();
    let id = s.id;
    let (stim, ps) = blocking(move || Ok((s2.db.stimuli(id)?, s2.db.participants(id)?))).await?;
    Ok(json!({
        "id": s.id,
        "title": s.title,
        "status": s.status,
        "error": s.error,
        "seed": s.spec.seed(),
        "stimuli_done": stim.iter().filter(|x| x.done).count(),
        "stimuli_total": stim.len(),
        "activity": studies.activity(s.id),
        "participants": ps.len(),
        "finished": ps.iter().filter(|p| p.finished_ms.is_some()).count(),
        "open_url": s.open_token.as_deref().map(open_link),
        "admin_url": format!("/study/admin/{}", s.id),
        "results_url": format!("/study/admin/{}/results", s.id),
    }))
}

/// `GET /study/api/admin/{id}`: status and progress (the admin page polls it).
async fn api_study(State(state): State<Arc<AppState>>, headers: HeaderMap, Path(id): Path<i64>) -> Result<Response, StudyError> {
    let (studies, _) = admin(&state, &headers, Shown::Json).await?;
    let s = study(&studies, id, Shown::Json).await?;
    Ok(Json(study_json(&studies, &s).await?).into_response())
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct InviteBody {
    count: usize,
    #[serde(default)]
    label: String,
}

/// `POST /study/api/admin/{id}/invites {"count": n}`: n personal links.
async fn api_invites(State(state): State<Arc<AppState>>, headers: HeaderMap, Path(id): Path<i64>, body: Result<Json<InviteBody>, JsonRejection>) -> Result<Response, StudyError> {
    same_origin(&headers)?;
    let (studies, who) = admin(&state, &headers, Shown::Json).await?;
    who.check_csrf(headers.get("x-csrf-token").and_then(|v| v.to_str().ok()))?;
    let Json(b) = body.map_err(|e| StudyError::json(e.status(), e.body_text()))?;
    let s = study(&studies, id, Shown::Json).await?;
    let links = create_invites(&studies, s, b.count, b.label).await?;
    Ok((StatusCode::CREATED, Json(json!({ "links": links }))).into_response())
}

/// Create `count` invites labelled `label 1..n`; returns their links.
pub async fn create_invites(studies: &Arc<Studies>, s: StudyRow, count: usize, label: String) -> Result<Vec<String>, StudyError> {
    if count == 0 || count > 500 {
        return Err(StudyError::json(StatusCode::UNPROCESSABLE_ENTITY, "create 1 to 500 invites at once"));
    }
    let label = if label.trim().is_empty() { "invite".to_string() } else { label.trim().chars().take(60).collect() };
    let s2 = studies.clone();
    blocking(move || {
        let first = s2.db.participants(s.id)?.len();
        (0..count)
            .map(|i| {
                let p = s2.db.create_participant(s.id, &s.spec, "invite", &format!("{label} {}", first + i + 1), &random_token(), &random_token())?;
                Ok(participant_link(&p.token))
            })
            .collect()
    })
    .await
}

/// `GET /study/admin/{id}/stimuli/{sid}.gif|png`: a stimulus, for the admin's preview.
async fn admin_stimulus(State(state): State<Arc<AppState>>, headers: HeaderMap, Path((id, file)): Path<(i64, String)>) -> Result<Response, StudyError> {
    let (studies, _) = admin(&state, &headers, Shown::Json).await?;
    let (sid, ext) = file.split_once('.').ok_or_else(|| StudyError::json(StatusCode::NOT_FOUND, "no such file"))?;
    let sid: i64 = sid.parse().map_err(|_| StudyError::json(StatusCode::NOT_FOUND, "no such file"))?;
    let mime = match ext {
        "gif" => "image/gif",
        "png" => "image/png",
        _ => return Err(StudyError::json(StatusCode::NOT_FOUND, "no such file")),
    };
    let path = studies.stimulus_file(id, sid, ext);
    let bytes = blocking(move || Ok(std::fs::read(&path).ok())).await?.ok_or_else(|| StudyError::json(StatusCode::NOT_FOUND, "not made yet"))?;
    Ok(([(header::CONTENT_TYPE, mime), (header::CACHE_CONTROL, "private, max-age=600")], bytes).into_response())
}

/// `GET /study/admin/{id}/export/{votes.csv|votes.json|summary.csv|summary.json|preference.svg|strengths.svg}`
async fn export(State(state): State<Arc<AppState>>, headers: HeaderMap, Path((id, file)): Path<(i64, String)>) -> Result<Response, StudyError> {
    let (studies, _) = admin(&state, &headers, Shown::Json).await?;
    let s = study(&studies, id, Shown::Json).await?;
    let (summary, raw, _) = analyse(&studies, s, results::BOOTSTRAP_SAMPLES).await?;
    let (mime, body) = match file.as_str() {
        "votes.csv" => ("text/csv; charset=utf-8", results::votes_csv(&raw)),
        "votes.json" => ("application/json", serde_json::to_string_pretty(&json!({ "study": id, "votes": raw })).map_err(anyhow::Error::from)?),
        "summary.csv" => ("text/csv; charset=utf-8", results::summary_csv(&summary)),
        "summary.json" => ("application/json", serde_json::to_string_pretty(&summary).map_err(anyhow::Error::from)?),
        "preference.svg" => ("image/svg+xml", super::chart::preference_svg(&summary)),
        "strengths.svg" => ("image/svg+xml", super::chart::strengths_svg(&summary)),
        _ => return Err(StudyError::json(StatusCode::NOT_FOUND, format!("no export `{file}` (votes.csv, votes.json, summary.csv, summary.json, preference.svg, strengths.svg)"))),
    };
    let disposition = format!("attachment; filename=\"study-{id}-{file}\"");
    Ok(([(header::CONTENT_TYPE, mime.to_string()), (header::CONTENT_DISPOSITION, disposition)], body).into_response())
}

// ---- participant API

/// What the participant page needs next: consent, wait, a trial, or the end. Nothing in
/// it names a condition; clips and the map are addressed by trial place only.
pub async fn participant_state(studies: &Arc<Studies>, p: &ParticipantRow, s: &StudyRow) -> Result<serde_json::Value, StudyError> {
    let base = json!({
        "title": s.title,
        "instructions": s.spec.instructions,
        "csrf": p.csrf,
        "total": p.trials,
        "answered": p.answered,
        "questions": s.spec.questions,
    });
    let with = |mut v: serde_json::Value, extra: serde_json::Value| {
        if let (Some(o), serde_json::Value::Object(e)) = (v.as_object_mut(), extra) {
            o.extend(e);
        }
        v
    };
    if p.consented_ms.is_none() {
        return Ok(with(base, json!({ "status": "consent" })));
    }
    if p.answered >= p.trials {
        return Ok(with(base, json!({ "status": "finished", "completion_code": s.spec.completion_code })));
    }
    if s.status != "ready" {
        let msg = if s.status == "failed" { "This study cannot run at the moment. Please contact the researcher." } else { "The study is being prepared. Please come back in a few minutes." };
        return Ok(with(base, json!({ "status": "waiting", "message": msg })));
    }
    let (s2, pid, sid, token) = (studies.clone(), p.id, s.id, p.token.clone());
    let spec = s.spec.clone();
    let trial = blocking(move || {
        let trials = s2.db.trials(pid)?;
        let Some((t, _)) = trials.into_iter().find(|(_, answered)| !answered) else { return Ok(None) };
        let left = s2.db.stimulus_for(sid, t.left.0, t.scene, t.path, t.left.1)?.ok_or_else(|| anyhow::anyhow!("a clip is missing"))?;
        let right = s2.db.stimulus_for(sid, t.right.0, t.scene, t.path, t.right.1)?.ok_or_else(|| anyhow::anyhow!("a clip is missing"))?;
        let meta: MapMeta = serde_json::from_slice(&std::fs::read(s2.map_file(sid, t.scene, "json"))?)?;
        let path = meta.paths.get(t.path).cloned().unwrap_or_default();
        let side = |which: &str, (_, frames, w, h): (i64, usize, u32, u32)| json!({ "url": format!("/study/p/{token}/clip/{}/{which}.png", t.pos), "frames": frames, "width": w, "height": h });
        Ok(Some(json!({
            "pos": t.pos,
            "fps": dw_world::FPS,
            "lead_in": spec.context_frames,
            "left": side("left", left),
            "right": side("right", right),
            "map": { "url": format!("/study/p/{token}/map/{}.png", t.pos), "size": meta.size, "ego": meta.ego, "path": path },
        })))
    })
    .await?;
    Ok(match trial {
        Some(t) => with(base, json!({ "status": "trial", "trial": t })),
        None => with(base, json!({ "status": "finished", "completion_code": s.spec.completion_code })),
    })
}

/// `GET /study/api/p/{token}/state`
async fn api_state(State(state): State<Arc<AppState>>, Path(token): Path<String>) -> Result<Response, StudyError> {
    let studies = studies(&state)?;
    let (p, s) = participant(&studies, token, Shown::Json).await?;
    Ok(Json(participant_state(&studies, &p, &s).await?).into_response())
}

fn check_participant_csrf(p: &ParticipantRow, headers: &HeaderMap) -> Result<(), StudyError> {
    let given = headers.get("x-study-csrf").and_then(|v| v.to_str().ok()).unwrap_or("");
    if ct_eq(given, &p.csrf) {
        Ok(())
    } else {
        Err(StudyError::json(StatusCode::FORBIDDEN, "missing or wrong X-Study-Csrf header: reload the page"))
    }
}

/// `POST /study/api/p/{token}/consent` (X-Study-Csrf): agree and start.
async fn api_consent(State(state): State<Arc<AppState>>, headers: HeaderMap, Path(token): Path<String>) -> Result<Response, StudyError> {
    same_origin(&headers)?;
    let studies = studies(&state)?;
    let (p, _) = participant(&studies, token.clone(), Shown::Json).await?;
    check_participant_csrf(&p, &headers)?;
    let s2 = studies.clone();
    blocking(move || s2.db.consent(p.id)).await?;
    let (p, s) = participant(&studies, token, Shown::Json).await?;
    Ok(Json(participant_state(&studies, &p, &s).await?).into_response())
}

/// Body of `POST /study/api/p/{token}/answer`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnswerBody {
    /// The trial's place (from the state).
    pub pos: usize,
    /// Idempotency key: the same key again is acknowledged without counting twice.
    pub key: String,
    /// Question id -> `left`, `right` or `tie`; every question must be answered.
    pub answers: BTreeMap<String, String>,
    #[serde(default)]
    pub comment: String,
    /// How long the clips played before the answer, ms.
    #[serde(default)]
    pub watch_ms: Option<i64>,
}

/// `POST /study/api/p/{token}/answer` (X-Study-Csrf): record one trial's answers. The
/// reply comes after the commit; `recorded` or `duplicate` both mean it is stored.
async fn api_answer(State(state): State<Arc<AppState>>, headers: HeaderMap, Path(token): Path<String>, body: Result<Json<AnswerBody>, JsonRejection>) -> Result<Response, StudyError> {
    same_origin(&headers)?;
    let studies = studies(&state)?;
    let (p, s) = participant(&studies, token, Shown::Json).await?;
    check_participant_csrf(&p, &headers)?;
    let Json(b) = body.map_err(|e| StudyError::json(e.status(), e.body_text()))?;
    let bad = |m: String| StudyError::json(StatusCode::UNPROCESSABLE_ENTITY, m);
    if p.consented_ms.is_none() {
        return Err(StudyError::json(StatusCode::CONFLICT, "agree to the consent form first"));
    }
    if s.status != "ready" {
        return Err(StudyError::json(StatusCode::CONFLICT, "the study is not open yet"));
    }
    if !(8..=64).contains(&b.key.len()) || !b.key.bytes().all(|c| c.is_ascii_alphanumeric() || c == b'-' || c == b'_') {
        return Err(bad("key must be 8-64 letters, digits, - or _".into()));
    }
    if b.comment.chars().count() > 2000 {
        return Err(bad("comments are at most 2000 characters".into()));
    }
    let ids: Vec<&str> = s.spec.questions.iter().map(|q| q.id.as_str()).collect();
    if b.answers.len() != ids.len() || !ids.iter().all(|id| b.answers.contains_key(*id)) {
        return Err(bad(format!("answer every question: {}", ids.join(", "))));
    }
    if let Some((q, v)) = b.answers.iter().find(|(_, v)| !matches!(v.as_str(), "left" | "right" | "tie")) {
        return Err(bad(format!("{q}: `{}` is not left, right or tie", v.chars().take(20).collect::<String>())));
    }
    let answers: Vec<(String, String)> = b.answers.into_iter().collect();
    let watch = b.watch_ms.map(|w| w.clamp(0, 24 * 3600 * 1000));
    let s2 = studies.clone();
    let (pid, pos, key, comment) = (p.id, b.pos, b.key, b.comment.trim().to_string());
    let (outcome, after) = blocking(move || {
        let o = s2.db.record_vote(pid, pos, &key, &answers, &comment, watch)?;
        Ok((o, s2.db.participant(pid)?))
    })
    .await?;
    let answered = after.as_ref().map_or(0, |p| p.answered);
    match outcome {
        VoteOutcome::Recorded | VoteOutcome::Duplicate => {
            let status = if outcome == VoteOutcome::Recorded { "recorded" } else { "duplicate" };
            Ok(Json(json!({ "status": status, "answered": answered, "total": p.trials })).into_response())
        }
        VoteOutcome::Conflict(m) => Ok((StatusCode::CONFLICT, Json(json!({ "error": m, "status": "conflict", "answered": answered, "total": p.trials }))).into_response()),
    }
}

/// Find trial `pos` of a participant and the stimulus of one side.
async fn trial_file(studies: &Arc<Studies>, p: &ParticipantRow, pos: usize, side: Option<&str>) -> Result<std::path::PathBuf, StudyError> {
    let (s2, pid, sid) = (studies.clone(), p.id, p.study_id);
    let side = side.map(str::to_string);
    let path = blocking(move || {
        let Some((t, _)) = s2.db.trials(pid)?.into_iter().find(|(t, _)| t.pos == pos) else { return Ok(None) };
        Ok(match side.as_deref() {
            None => Some(s2.map_file(sid, t.scene, "png")),
            Some(which) => {
                let (c, corrupt) = if which == "left" { t.left } else { t.right };
                s2.db.stimulus_for(sid, c, t.scene, t.path, corrupt)?.map(|st| s2.stimulus_file(sid, st.0, "png"))
            }
        })
    })
    .await?;
    path.ok_or_else(|| StudyError::json(StatusCode::NOT_FOUND, "no such clip"))
}

async fn send_png(path: std::path::PathBuf) -> Result<Response, StudyError> {
    let bytes = blocking(move || Ok(std::fs::read(&path).ok())).await?.ok_or_else(|| StudyError::json(StatusCode::NOT_FOUND, "not made yet"))?;
    Ok(([(header::CONTENT_TYPE, "image/png"), (header::CACHE_CONTROL, "private, max-age=86400")], bytes).into_response())
}

/// `GET /study/p/{token}/clip/{pos}/{left|right}.png`: one side's filmstrip.
async fn clip(State(state): State<Arc<AppState>>, Path((token, pos, side)): Path<(String, usize, String)>) -> Result<Response, StudyError> {
    let studies = studies(&state)?;
    let (p, _) = participant(&studies, token, Shown::Json).await?;
    let which = match side.as_str() {
        "left.png" => "left",
        "right.png" => "right",
        _ => return Err(StudyError::json(StatusCode::NOT_FOUND, "no such clip")),
    };
    send_png(trial_file(&studies, &p, pos, Some(which)).await?).await
}

/// `GET /study/p/{token}/map/{pos}.png`: the map of a trial's scene.
async fn map(State(state): State<Arc<AppState>>, Path((token, pos)): Path<(String, String)>) -> Result<Response, StudyError> {
    let studies = studies(&state)?;
    let (p, _) = participant(&studies, token, Shown::Json).await?;
    let pos: usize = pos.strip_suffix(".png").and_then(|n| n.parse().ok()).ok_or_else(|| StudyError::json(StatusCode::NOT_FOUND, "no such map"))?;
    send_png(trial_file(&studies, &p, pos, None).await?).await
}
