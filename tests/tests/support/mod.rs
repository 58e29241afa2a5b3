//! Shared setup: in-process explorer servers, a websocket test client, raw HTTP GETs.
#![allow(dead_code)] // each test binary uses a different part

pub mod cdp;

use anyhow::{bail, Context as _, Result};
use drivingworld::protocol::{decode_frame, FrameHeader, ServerMessage};
use drivingworld::{GroundTruth, Limits, ServerConfig};
use futures_util::{SinkExt, StreamExt};
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_tungstenite::tungstenite::Message;

/// A fast camera for tests: the bundled size without supersampling.
pub fn test_camera() -> dw_world::Camera {
    dw_world::Camera { supersample: 1, ..dw_world::Camera::default() }
}

/// The ground-truth server config with a fast camera and `limits`.
pub fn gt_config(limits: Limits) -> ServerConfig {
    let camera = test_camera();
    let mut cfg = ServerConfig::ground_truth(camera.clone()).expect("config");
    cfg.generators = vec![Arc::new(GroundTruth::new(camera, limits.max_frames).expect("generator"))];
    cfg.limits = limits;
    cfg
}

pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime")
}

/// `n` ego-frame points at `v` m/s, curving with curvature `k` (1/m).
pub fn arc_points(n: usize, v: f64, k: f64) -> Vec<serde_json::Value> {
    (1..=n)
        .map(|i| {
            let s = v * i as f64 / 10.0;
            let (x, y) = if k.abs() < 1e-9 { (s, 0.0) } else { ((s * k).sin() / k, (1.0 - (s * k).cos()) / k) };
            serde_json::json!({ "x": x, "y": y })
        })
        .collect()
}

/// A rollout request on `scene` with one path per curvature.
pub fn rollout(id: &str, scene: &str, frames: usize, curvatures: &[f64]) -> serde_json::Value {
    let paths: Vec<_> = curvatures.iter().map(|&k| serde_json::json!({ "points": arc_points(frames, 8.0, k) })).collect();
    serde_json::json!({ "type": "rollout", "id": id, "scene": scene, "frames": frames, "paths": paths })
}

/// What a test client received.
#[derive(Debug)]
pub enum Got {
    Text(ServerMessage),
    Frame(FrameHeader, Vec<Vec<u8>>),
    Closed(Option<(u16, String)>),
}

/// A websocket test client.
pub struct WsClient {
    pub ws: tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>,
}

impl WsClient {
    /// Connect and read the `hello`.
    pub async fn connect(url: &str) -> Result<(WsClient, ServerMessage)> {
        let (ws, _) = tokio_tungstenite::connect_async(url).await?;
        let mut c = WsClient { ws };
        let hello = match c.next().await? {
            Got::Text(m @ ServerMessage::Hello { .. }) => m,
            other => bail!("expected hello, got {other:?}"),
        };
        Ok((c, hello))
    }

    pub async fn send_text(&mut self, s: impl Into<String>) -> Result<()> {
        self.ws.send(Message::Text(s.into().into())).await?;
        Ok(())
    }

    pub async fn send_json(&mut self, v: &serde_json::Value) -> Result<()> {
        self.send_text(v.to_string()).await
    }

    /// The next message (10 s timeout); pings and pongs are skipped.
    pub async fn next(&mut self) -> Result<Got> {
        loop {
            let m = tokio::time::timeout(Duration::from_secs(20), self.ws.next()).await.context("no message within 20 s")?;
            return Ok(match m {
                None => Got::Closed(None),
                Some(Err(e)) => {
                    let s = e.to_string();
                    if s.contains("Connection reset") || s.contains("closed") || s.contains("Broken pipe") {
                        Got::Closed(None)
                    } else {
                        bail!("websocket error: {e}")
                    }
                }
                Some(Ok(Message::Text(t))) => Got::Text(serde_json::from_str(&t).with_context(|| format!("bad server message {t}"))?),
                Some(Ok(Message::Binary(b))) => {
                    let (h, parts) = decode_frame(&b)?;
                    Got::Frame(h, parts.into_iter().map(|p| p.to_vec()).collect())
                }
                Some(Ok(Message::Close(f))) => Got::Closed(f.map(|f| (u16::from(f.code), f.reason.to_string()))),
                Some(Ok(_)) => continue,
            });
        }
    }

    /// Read until a text message matching `pred`, collecting frames on the way.
    pub async fn until(&mut self, mut pred: impl FnMut(&ServerMessage) -> bool) -> Result<(ServerMessage, Vec<(FrameHeader, Vec<Vec<u8>>)>)> {
        let mut frames = Vec::new();
        loop {
            match self.next().await? {
                Got::Text(m) if pred(&m) => return Ok((m, frames)),
                Got::Text(_) => {}
                Got::Frame(h, p) => frames.push((h, p)),
                Got::Closed(c) => bail!("closed ({c:?}) while waiting"),
            }
        }
    }

    /// The next error message.
    pub async fn error(&mut self) -> Result<drivingworld::protocol::ProtocolError> {
        match self.until(|m| matches!(m, ServerMessage::Error { .. } | ServerMessage::Done { .. })).await?.0 {
            ServerMessage::Error { error, .. } => Ok(error),
            m => bail!("expected an error, got {m:?}"),
        }
    }

    /// A ping/pong round trip: the connection still serves requests.
    pub async fn alive(&mut self) -> Result<()> {
        self.send_text(r#"{"type":"ping"}"#).await?;
        self.until(|m| matches!(m, ServerMessage::Pong)).await?;
        Ok(())
    }
}

/// A plain HTTP/1.1 GET: (status, content type, body).
pub async fn http_get(addr: std::net::SocketAddr, path: &str) -> Result<(u16, String, Vec<u8>)> {
    let mut s = tokio::net::TcpStream::connect(addr).await?;
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").as_bytes()).await?;
    let mut buf = Vec::new();
    tokio::time::timeout(Duration::from_secs(60), s.read_to_end(&mut buf)).await??;
    let end = buf.windows(4).position(|w| w == b"\r\n\r\n").context("no header end")?;
    let head = String::from_utf8_lossy(&buf[..end]).to_string();
    let status: u16 = head.split_whitespace().nth(1).context("no status")?.parse()?;
    let ctype = head.lines().find_map(|l| l.to_ascii_lowercase().strip_prefix("content-type:").map(|v| v.trim().to_string())).unwrap_or_default();
    let mut body = buf[end + 4..].to_vec();
    if head.to_ascii_lowercase().contains("transfer-encoding: chunked") {
        body = dechunk(&body)?;
    }
    Ok((status, ctype, body))
}

/// The body of a `Transfer-Encoding: chunked` response.
pub fn dechunk(mut b: &[u8]) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    loop {
        let nl = b.windows(2).position(|w| w == b"\r\n").context("bad chunk")?;
        let n = usize::from_str_radix(std::str::from_utf8(&b[..nl])?.trim(), 16)?;
        if n == 0 {
            return Ok(out);
        }
        out.extend_from_slice(&b[nl + 2..nl + 2 + n]);
        b = &b[nl + 4 + n..];
    }
}
