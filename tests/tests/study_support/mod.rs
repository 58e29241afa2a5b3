//! Shared setup of the user-study tests: an in-process server with studies on, a small
//! HTTP/1.1 client (methods, headers, cookies), and the admin and participant calls the
//! tests make.
#![allow(dead_code)] // each test binary uses a different part

use anyhow::{bail, ensure, Context as _, Result};
use drivingworld::study::StudyOptions;
use drivingworld::{spawn, Limits, RunningServer};
use serde_json::{json, Value};
use std::net::SocketAddr;
use std::path::Path;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

pub const ADMIN_TOKEN: &str = "test-admin-token-0123456789abcdef";

/// A ground-truth server (fast camera) with studies in `dir`, admin token [`ADMIN_TOKEN`].
pub async fn study_server(dir: &Path) -> Result<RunningServer> {
    let mut cfg = crate::support::gt_config(Limits::default());
    cfg.study = Some(StudyOptions { dir: dir.to_path_buf(), admin_token: ADMIN_TOKEN.into(), print_token: false });
    spawn(cfg, "127.0.0.1:0").await
}

/// An HTTP response.
#[derive(Debug, Clone)]
pub struct Res {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Res {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(k, _)| k.eq_ignore_ascii_case(name)).map(|(_, v)| v.as_str())
    }

    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }

    pub fn json(&self) -> Result<Value> {
        serde_json::from_slice(&self.body).with_context(|| format!("not JSON ({}): {}", self.status, self.text().chars().take(300).collect::<String>()))
    }

    /// The `name=value` part of a `Set-Cookie` for `name`.
    pub fn cookie(&self, name: &str) -> Option<String> {
        self.headers.iter().filter(|(k, _)| k.eq_ignore_ascii_case("set-cookie")).find_map(|(_, v)| {
            let kv = v.split(';').next()?.trim();
            kv.starts_with(&format!("{name}=")).then(|| kv.to_string())
        })
    }
}

/// One HTTP/1.1 request (`Connection: close`), `headers` as given.
pub async fn request(addr: SocketAddr, method: &str, path: &str, headers: &[(&str, &str)], body: &[u8]) -> Result<Res> {
    let mut s = tokio::net::TcpStream::connect(addr).await?;
    let mut head = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n", body.len());
    for (k, v) in headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    head.push_str("\r\n");
    s.write_all(head.as_bytes()).await?;
    s.write_all(body).await?;
    let mut buf = Vec::new();
    tokio::time::timeout(Duration::from_secs(60), s.read_to_end(&mut buf)).await.context("no reply in 60 s")??;
    parse_response(&buf)
}

fn parse_response(buf: &[u8]) -> Result<Res> {
    let end = buf.windows(4).position(|w| w == b"\r\n\r\n").context("no header end")?;
    let head = String::from_utf8_lossy(&buf[..end]).to_string();
    let mut lines = head.lines();
    let status: u16 = lines.next().context("no status line")?.split_whitespace().nth(1).context("no status")?.parse()?;
    let headers: Vec<(String, String)> = lines.filter_map(|l| l.split_once(':').map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))).collect();
    let mut body = buf[end + 4..].to_vec();
    if headers.iter().any(|(k, v)| k.eq_ignore_ascii_case("transfer-encoding") && v.contains("chunked")) {
        body = crate::support::dechunk(&body)?;
    }
    Ok(Res { status, headers, body })
}


/// `GET` with the admin token.
pub async fn admin_get(addr: SocketAddr, path: &str) -> Result<Res> {
    request(addr, "GET", path, &[("Authorization", &format!("Bearer {ADMIN_TOKEN}"))], b"").await
}

/// `POST` JSON with the admin token.
pub async fn admin_post(addr: SocketAddr, path: &str, body: &Value) -> Result<Res> {
    request(addr, "POST", path, &[("Authorization", &format!("Bearer {ADMIN_TOKEN}")), ("Content-Type", "application/json")], body.to_string().as_bytes()).await
}

/// A small study: ground truth against ground truth with noise, one scene, `paths`.
pub fn tiny_spec(title: &str, paths: &[&str], frames: usize) -> Value {
    json!({
        "title": title,
        "conditions": [
            { "generator": "ground-truth", "label": "Ground truth" },
            { "generator": "ground-truth", "label": "Noisy GT", "noise": 30.0 }
        ],
        "scenes": ["w1-c0"],
        "paths": paths,
        "frames": frames,
        "context_frames": 3,
        "catch_identical": 1,
        "catch_corrupt": 1,
        "seed": 5,
        "completion_code": "DONE-123"
    })
}

/// Create a study with the admin API and wait (at most `timeout`) until its clips are ready.
pub async fn create_ready_study(addr: SocketAddr, spec: &Value, timeout: Duration) -> Result<Value> {
    let r = admin_post(addr, "/study/api/admin/studies", spec).await?;
    ensure!(r.status == 201, "create: {} {}", r.status, r.text());
    let id = r.json()?["id"].as_i64().context("no id")?;
    let deadline = Instant::now() + timeout;
    loop {
        let s = admin_get(addr, &format!("/study/api/admin/{id}")).await?.json()?;
        match s["status"].as_str() {
            Some("ready") => return Ok(s),
            Some("failed") => bail!("the stimuli job failed: {}", s["error"]),
            _ if Instant::now() > deadline => bail!("stimuli not ready after {timeout:?}: {s}"),
            _ => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
}

/// `n` personal invite tokens of study `id`.
pub async fn invites(addr: SocketAddr, id: i64, n: usize) -> Result<Vec<String>> {
    let r = admin_post(addr, &format!("/study/api/admin/{id}/invites"), &json!({ "count": n })).await?;
    ensure!(r.status == 201, "invites: {} {}", r.status, r.text());
    Ok(r.json()?["links"].as_array().context("no links")?.iter().map(|l| l.as_str().unwrap_or("").rsplit('/').next().unwrap_or("").to_string()).collect())
}

/// A participant's state.
pub async fn state(addr: SocketAddr, token: &str) -> Result<Value> {
    let r = request(addr, "GET", &format!("/study/api/p/{token}/state"), &[], b"").await?;
    ensure!(r.status == 200, "state: {} {}", r.status, r.text());
    r.json()
}

/// Consent through the JSON API; returns the state after it.
pub async fn consent(addr: SocketAddr, token: &str) -> Result<Value> {
    let csrf = state(addr, token).await?["csrf"].as_str().context("no csrf")?.to_string();
    let r = request(addr, "POST", &format!("/study/api/p/{token}/consent"), &[("X-Study-Csrf", &csrf)], b"").await?;
    ensure!(r.status == 200, "consent: {} {}", r.status, r.text());
    r.json()
}

/// Answer trial `pos` with `choice` on every question, with idempotency key `key`.
pub async fn answer(addr: SocketAddr, token: &str, csrf: &str, pos: u64, key: &str, questions: &[String], choice: &str) -> Result<Res> {
    let answers: serde_json::Map<String, Value> = questions.iter().map(|q| (q.clone(), json!(choice))).collect();
    let body = json!({ "pos": pos, "key": key, "answers": answers, "comment": "" });
    request(addr, "POST", &format!("/study/api/p/{token}/answer"), &[("X-Study-Csrf", csrf), ("Content-Type", "application/json")], body.to_string().as_bytes()).await
}

/// The question ids of a participant state.
pub fn question_ids(state: &Value) -> Vec<String> {
    state["questions"].as_array().map(|qs| qs.iter().filter_map(|q| q["id"].as_str().map(str::to_string)).collect()).unwrap_or_default()
}
