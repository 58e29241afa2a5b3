//! A small Chrome DevTools Protocol client: starts Debian's headless Chromium with a
//! fresh profile and drives pages with real input events (mouse, touch, keys), script
//! evaluation, screenshots and downloads. No chromedriver and no npm needed.

use anyhow::{anyhow, bail, Context as _, Result};
use base64::Engine as _;
use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, oneshot};
use tokio_tungstenite::tungstenite::Message;

/// The Chromium binary to use: `$DW_CHROMIUM`, else /usr/bin/chromium when present.
pub fn find_chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("DW_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    ["/usr/bin/chromium", "/usr/bin/chromium-browser"].iter().map(PathBuf::from).find(|p| p.exists())
}

type Pending = Arc<Mutex<HashMap<u64, oneshot::Sender<Value>>>>;

/// A running browser and its DevTools connection.
pub struct Browser {
    child: Child,
    _profile: tempfile::TempDir,
    out: mpsc::UnboundedSender<String>,
    pending: Pending,
    next_id: AtomicU64,
    /// Every event received (method, params, session), for exceptions and console checks.
    pub events: Arc<Mutex<Vec<Value>>>,
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Browser {
    /// Start headless Chromium with the flags CI uses and connect to it.
    pub async fn launch(binary: &Path) -> Result<Browser> {
        let profile = tempfile::tempdir()?;
        let child = Command::new(binary)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--no-first-run",
                "--no-default-browser-check",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--disable-quic",
                "--disable-extensions",
                "--mute-audio",
                "--hide-scrollbars",
                "--remote-debugging-port=0",
                "--window-size=1280,800",
            ])
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg("about:blank")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .with_context(|| format!("cannot start {}", binary.display()))?;
        // Chromium writes the chosen port and the browser target's path to this file.
        let port_file = profile.path().join("DevToolsActivePort");
        let deadline = Instant::now() + Duration::from_secs(30);
        let url = loop {
            if let Ok(s) = std::fs::read_to_string(&port_file) {
                let mut lines = s.lines();
                if let (Some(port), Some(path)) = (lines.next(), lines.next()) {
                    break format!("ws://127.0.0.1:{port}{path}");
                }
            }
            if Instant::now() > deadline {
                bail!("Chromium did not open its DevTools port within 30 s");
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        let (ws, _) = tokio_tungstenite::connect_async(&url).await.with_context(|| format!("cannot connect to {url}"))?;
        let (mut sink, mut stream) = ws.split();
        let (out, mut out_rx) = mpsc::unbounded_channel::<String>();
        tokio::spawn(async move {
            while let Some(m) = out_rx.recv().await {
                if sink.send(Message::Text(m.into())).await.is_err() {
                    break;
                }
            }
        });
        let pending: Pending = Arc::default();
        let events: Arc<Mutex<Vec<Value>>> = Arc::default();
        let (p2, e2) = (pending.clone(), events.clone());
        tokio::spawn(async move {
            while let Some(Ok(m)) = stream.next().await {
                let Message::Text(t) = m else { continue };
                let Ok(v) = serde_json::from_str::<Value>(&t) else { continue };
                if let Some(id) = v.get("id").and_then(Value::as_u64) {
                    if let Some(tx) = p2.lock().unwrap().remove(&id) {
                        let _ = tx.send(v);
                    }
                } else {
                    e2.lock().unwrap().push(v);
                }
            }
        });
        Ok(Browser { child, _profile: profile, out, pending, next_id: AtomicU64::new(1), events })
    }

    /// Send a command (to a page's session when given) and wait for its result.
    pub async fn call(&self, session: Option<&str>, method: &str, params: Value) -> Result<Value> {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let (tx, rx) = oneshot::channel();
        self.pending.lock().unwrap().insert(id, tx);
        let mut msg = json!({ "id": id, "method": method, "params": params });
        if let Some(s) = session {
            msg["sessionId"] = json!(s);
        }
        self.out.send(msg.to_string()).map_err(|_| anyhow!("the DevTools connection is closed"))?;
        let v = tokio::time::timeout(Duration::from_secs(60), rx).await.with_context(|| format!("{method}: no answer in 60 s"))??;
        if let Some(e) = v.get("error") {
            bail!("{method}: {e}");
        }
        Ok(v["result"].clone())
    }

    /// A new tab.
    pub async fn new_page(&self) -> Result<Page<'_>> {
        let t = self.call(None, "Target.createTarget", json!({ "url": "about:blank" })).await?;
        let target = t["targetId"].as_str().context("no targetId")?.to_string();
        let a = self.call(None, "Target.attachToTarget", json!({ "targetId": target, "flatten": true })).await?;
        let session = a["sessionId"].as_str().context("no sessionId")?.to_string();
        let page = Page { browser: self, session };
        page.call("Page.enable", json!({})).await?;
        page.call("Runtime.enable", json!({})).await?;
        Ok(page)
    }

    /// Save downloads into `dir`.
    pub async fn allow_downloads(&self, dir: &Path) -> Result<()> {
        self.call(None, "Browser.setDownloadBehavior", json!({ "behavior": "allow", "downloadPath": dir, "eventsEnabled": true })).await?;
        Ok(())
    }

    /// Uncaught exceptions and console errors seen so far, as text.
    pub fn page_errors(&self) -> Vec<String> {
        let ev = self.events.lock().unwrap();
        ev.iter()
            .filter_map(|e| match e["method"].as_str() {
                Some("Runtime.exceptionThrown") => Some(format!("exception: {}", e["params"]["exceptionDetails"])),
                Some("Runtime.consoleAPICalled") if e["params"]["type"] == "error" => Some(format!("console.error: {}", e["params"]["args"])),
                _ => None,
            })
            .collect()
    }
}

/// One tab.
pub struct Page<'b> {
    browser: &'b Browser,
    session: String,
}

impl Page<'_> {
    pub async fn call(&self, method: &str, params: Value) -> Result<Value> {
        self.browser.call(Some(&self.session), method, params).await
    }

    /// Evaluate `expr` (awaiting promises) and return its JSON value.
    pub async fn eval(&self, expr: &str) -> Result<Value> {
        let r = self.call("Runtime.evaluate", json!({ "expression": expr, "returnByValue": true, "awaitPromise": true })).await?;
        if let Some(e) = r.get("exceptionDetails") {
            bail!("`{}` threw: {}", expr.chars().take(80).collect::<String>(), e["exception"]["description"].as_str().unwrap_or(&e.to_string()));
        }
        Ok(r["result"]["value"].clone())
    }

    /// Poll `expr` until it is truthy, or fail after `timeout` with `what`.
    pub async fn wait_for(&self, expr: &str, timeout: Duration, what: &str) -> Result<Value> {
        let deadline = Instant::now() + timeout;
        loop {
            let v = self.eval(expr).await?;
            let truthy = !matches!(v, Value::Null | Value::Bool(false)) && v != json!(0) && v != json!("");
            if truthy {
                return Ok(v);
            }
            if Instant::now() > deadline {
                // The explorer's status line and errors say why, when it is the explorer.
                let why = self
                    .eval("(() => { const s = document.getElementById('status-text'); return s ? { status: s.textContent, errors: window.__dw && window.__dw.stats.errors } : null; })()")
                    .await
                    .unwrap_or_default();
                bail!("timed out after {timeout:?} waiting for {what} (`{expr}` = {v}; page: {why})");
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Load `url` and wait for the document to finish loading.
    pub async fn goto(&self, url: &str) -> Result<()> {
        self.call("Page.navigate", json!({ "url": url })).await?;
        tokio::time::sleep(Duration::from_millis(100)).await;
        self.wait_for("document.readyState === 'complete' && location.href !== 'about:blank'", Duration::from_secs(30), "the page to load").await?;
        Ok(())
    }

    /// Emulate a screen of `width` x `height` CSS pixels (mobile: touch and a phone viewport).
    pub async fn viewport(&self, width: u32, height: u32, mobile: bool) -> Result<()> {
        self.call("Emulation.setDeviceMetricsOverride", json!({ "width": width, "height": height, "deviceScaleFactor": if mobile { 2 } else { 1 }, "mobile": mobile })).await?;
        self.call("Emulation.setTouchEmulationEnabled", json!({ "enabled": mobile, "maxTouchPoints": 5 })).await?;
        Ok(())
    }

    /// The centre and size of the element matching `selector`, in CSS pixels of the viewport.
    pub async fn rect(&self, selector: &str) -> Result<(f64, f64, f64, f64)> {
        let v = self
            .eval(&format!(
                "(() => {{ const e = document.querySelector({s}); if (!e) return null; e.scrollIntoView({{block: 'center'}}); const r = e.getBoundingClientRect(); return [r.left, r.top, r.width, r.height]; }})()",
                s = serde_json::to_string(selector)?
            ))
            .await?;
        let a = v.as_array().with_context(|| format!("no element {selector}"))?;
        let f = |i: usize| a[i].as_f64().unwrap_or(0.0);
        Ok((f(0), f(1), f(2), f(3)))
    }

    async fn mouse(&self, kind: &str, x: f64, y: f64, buttons: u32) -> Result<()> {
        let button = if kind == "mouseMoved" && buttons == 0 { "none" } else { "left" };
        self.call("Input.dispatchMouseEvent", json!({ "type": kind, "x": x, "y": y, "button": button, "buttons": buttons, "clickCount": 1, "pointerType": "mouse" })).await?;
        Ok(())
    }

    /// A real mouse click at the centre of `selector`.
    pub async fn click(&self, selector: &str) -> Result<()> {
        let (l, t, w, h) = self.rect(selector).await?;
        let (x, y) = (l + w / 2.0, t + h / 2.0);
        self.mouse("mouseMoved", x, y, 0).await?;
        self.mouse("mousePressed", x, y, 1).await?;
        self.mouse("mouseReleased", x, y, 0).await
    }

    /// A real mouse click at a viewport point (CSS pixels).
    pub async fn click_at(&self, x: f64, y: f64) -> Result<()> {
        self.mouse("mouseMoved", x, y, 0).await?;
        self.mouse("mousePressed", x, y, 1).await?;
        self.mouse("mouseReleased", x, y, 0).await
    }

    /// Drag the mouse through `points` (viewport CSS pixels) with the left button down.
    pub async fn mouse_drag(&self, points: &[(f64, f64)]) -> Result<()> {
        let (x0, y0) = points[0];
        self.mouse("mouseMoved", x0, y0, 0).await?;
        self.mouse("mousePressed", x0, y0, 1).await?;
        for &(x, y) in &points[1..] {
            self.mouse("mouseMoved", x, y, 1).await?;
        }
        let (x1, y1) = *points.last().unwrap();
        self.mouse("mouseReleased", x1, y1, 0).await
    }

    /// Drag one finger through `points`.
    pub async fn touch_drag(&self, points: &[(f64, f64)]) -> Result<()> {
        let tp = |x: f64, y: f64| json!([{ "x": x, "y": y, "id": 1, "radiusX": 2, "radiusY": 2, "force": 1 }]);
        self.call("Input.dispatchTouchEvent", json!({ "type": "touchStart", "touchPoints": tp(points[0].0, points[0].1) })).await?;
        for &(x, y) in &points[1..] {
            self.call("Input.dispatchTouchEvent", json!({ "type": "touchMove", "touchPoints": tp(x, y) })).await?;
        }
        self.call("Input.dispatchTouchEvent", json!({ "type": "touchEnd", "touchPoints": [] })).await?;
        Ok(())
    }

    /// Press and release a key (`" "`, `"ArrowRight"`, ...).
    pub async fn key(&self, key: &str) -> Result<()> {
        let (code, vk, text) = match key {
            " " => ("Space", 32, " "),
            "ArrowRight" => ("ArrowRight", 39, ""),
            "ArrowLeft" => ("ArrowLeft", 37, ""),
            k => (k, 0, k),
        };
        let mut down = json!({ "type": "keyDown", "key": key, "code": code, "windowsVirtualKeyCode": vk });
        if !text.is_empty() {
            down["text"] = json!(text);
        }
        self.call("Input.dispatchKeyEvent", down).await?;
        self.call("Input.dispatchKeyEvent", json!({ "type": "keyUp", "key": key, "code": code, "windowsVirtualKeyCode": vk })).await?;
        Ok(())
    }

    /// Save a PNG screenshot of the viewport.
    pub async fn screenshot(&self, path: &Path) -> Result<()> {
        let r = self.call("Page.captureScreenshot", json!({ "format": "png" })).await?;
        let data = base64::engine::general_purpose::STANDARD.decode(r["data"].as_str().context("no screenshot data")?)?;
        if let Some(d) = path.parent() {
            std::fs::create_dir_all(d)?;
        }
        std::fs::write(path, data)?;
        Ok(())
    }
}
