//! The HTML pages (askama templates in frontend/templates): the scene gallery, the
//! scene page (the explorer itself; its JS talks to the API and the websocket), 404.

use super::routes::AppError;
use super::scenes::{SceneId, SceneSummary};
use super::AppState;
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use std::sync::Arc;

/// What every page's header shows.
pub struct Chrome {
    pub version: &'static str,
    /// The default generator's name and id.
    pub generator: String,
    pub generator_id: String,
    pub checkpoint: Option<String>,
}

impl Chrome {
    fn of(state: &AppState) -> Chrome {
        let g = &state.engine().infos[0];
        Chrome {
            version: env!("CARGO_PKG_VERSION"),
            generator: g.name.clone(),
            generator_id: g.id.clone(),
            checkpoint: g.checkpoint.as_ref().map(|c| c.chars().take(12).collect()),
        }
    }
}

#[derive(Template, WebTemplate)]
#[template(path = "gallery.html")]
pub struct GalleryPage {
    pub chrome: Chrome,
    pub worlds: Vec<SceneSummary>,
    pub data: Vec<SceneSummary>,
    pub data_total: usize,
    pub page: usize,
    pub pages: usize,
}

#[derive(Template, WebTemplate)]
#[template(path = "scene.html")]
pub struct ScenePage {
    pub chrome: Chrome,
    pub scene_id: String,
    pub title: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "not_found.html")]
pub struct NotFoundPage {
    pub chrome: Chrome,
    pub message: String,
}

#[derive(Debug, Deserialize)]
pub struct GalleryQuery {
    pub page: Option<usize>,
}

const PER_PAGE: usize = 12;

/// `GET /`: bundled-world scenes, a seed picker, and the dataset's clips.
pub async fn gallery(State(state): State<Arc<AppState>>, Query(q): Query<GalleryQuery>) -> GalleryPage {
    let cat = &state.engine().catalog;
    let data_total = cat.data_len();
    let pages = data_total.div_ceil(PER_PAGE).max(1);
    let page = q.page.unwrap_or(0).min(pages - 1);
    GalleryPage { chrome: Chrome::of(&state), worlds: cat.featured(8, 0, 0), data: cat.data_scenes(page, PER_PAGE), data_total, page, pages }
}

/// `GET /scene/{id}`: the explorer page of one scene.
pub async fn scene(State(state): State<Arc<AppState>>, Path(id): Path<String>) -> Result<ScenePage, Response> {
    let scene = SceneId::parse(&id).map_err(|e| not_found_page(&state, e.to_string()))?;
    let title = match &scene {
        SceneId::World { seed, clip } => format!("World {seed} · drive {clip}"),
        SceneId::Data { split, index } => format!("{split} clip {index}"),
    };
    Ok(ScenePage { chrome: Chrome::of(&state), scene_id: scene.to_string(), title })
}

fn not_found_page(state: &AppState, message: String) -> Response {
    (StatusCode::NOT_FOUND, NotFoundPage { chrome: Chrome::of(state), message }).into_response()
}

/// Anything else: a JSON 404 under `/api/`, the 404 page elsewhere.
pub async fn not_found(State(state): State<Arc<AppState>>, uri: axum::http::Uri) -> Response {
    if uri.path().starts_with("/api/") {
        AppError::not_found(format!("no API route {}", uri.path())).into_response()
    } else {
        not_found_page(&state, format!("There is no page at {}.", uri.path()))
    }
}
