//! The explorer in a real browser (headless Chromium over the DevTools protocol):
//! draw paths with synthesised mouse and touch events, generate, check that frames
//! arrive and are drawn, compare two branches, export a GIF, replay a permalink, overlay
//! the tiny world model's attention maps, and take screenshots at 1280x800 and 390x844.
//!
//! Skipped, with a message, when /usr/bin/chromium is missing (CI installs it and sets
//! DW_REQUIRE_BROWSER=1 so that a missing browser fails instead).

mod support;

use anyhow::{ensure, Context as _, Result};
use drivingworld::{spawn, Limits};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::time::Duration;
use support::cdp::{find_chromium, Browser, Page};

fn screenshot_dir() -> PathBuf {
    std::env::var_os("DW_SCREENSHOTS").map(PathBuf::from).unwrap_or_else(|| Path::new(env!("CARGO_TARGET_TMPDIR")).join("screenshots"))
}

/// A cheap fingerprint of a canvas's pixels (changes when it is redrawn with other content).
fn canvas_hash(selector: &str) -> String {
    format!(
        "(() => {{ const c = document.querySelector({}); if (!c) return null; const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let h = 2166136261; for (let i = 0; i < d.length; i += 7) {{ h = Math.imul(h ^ d[i], 16777619) >>> 0; }} return h; }})()",
        serde_json::to_string(selector).unwrap()
    )
}

/// Viewport points of a path drawn on the map: from the car, forward and to the right.
async fn map_stroke(page: &Page<'_>, bend: f64) -> Result<Vec<(f64, f64)>> {
    let (l, t, w, h) = page.rect("#map").await?;
    // The ego sits at (320, 480) of the 640 x 640 map.
    let (x0, y0) = (l + w * 0.5, t + h * 0.75);
    Ok((0..=24).map(|i| {
        let s = i as f64 / 24.0;
        (x0 + bend * w * 0.25 * s * s, y0 - h * 0.55 * s)
    })
    .collect())
}

async fn frames_drawn(page: &Page<'_>, selector: &str, what: &str) -> Result<()> {
    // Pixels change over time while it plays.
    // From the first future frame when there is a rollout, else from the context's start.
    page.eval("(() => { const p = window.__dw.player; p.follow = false; p.index = p.rollout ? p.K : 0; p.play(); return true; })()").await?;
    tokio::time::sleep(Duration::from_millis(120)).await; // let it draw
    let a = page.eval(&canvas_hash(selector)).await?;
    tokio::time::sleep(Duration::from_millis(700)).await;
    let b = page.eval(&canvas_hash(selector)).await?;
    ensure!(!a.is_null() && a != b, "{what}: the canvas did not change while playing ({a} -> {b})");
    Ok(())
}

async fn run(chromium: &Path) -> Result<()> {
    let server = spawn(support::gt_config(Limits::default()), "127.0.0.1:0").await?;
    let base = server.url();
    let shots = screenshot_dir();
    let browser = Browser::launch(chromium).await?;
    let downloads = tempfile::tempdir()?;
    browser.allow_downloads(downloads.path()).await?;
    let page = browser.new_page().await?;
    page.viewport(1280, 800, false).await?;

    // Gallery.
    page.goto(&format!("{base}/")).await?;
    page.wait_for("[...document.images].length >= 8 && [...document.images].every(i => i.complete && i.naturalWidth > 0)", Duration::from_secs(60), "gallery thumbnails").await?;
    page.screenshot(&shots.join("gallery-1280x800.png")).await?;

    // A scene: the context plays before anything is generated.
    page.goto(&format!("{base}/scene/w3-c0")).await?;
    page.wait_for("window.__dw && window.__dw.ready", Duration::from_secs(60), "the scene to load").await?;
    frames_drawn(&page, "#views canvas", "context clip").await?;

    // The path geometry and permalink code the page uses.
    let checks = page
        .eval(
            r#"(async () => {
                const P = await import('/ui/js/paths.js');
                const L = await import('/ui/js/permalink.js');
                const r = P.resample([{x: 0, y: 0}, {x: 10, y: 0}], 1, 15);
                const stop = P.preset('stop', 10, 60);
                const rt = L.decodeReplay(L.encodeReplay({v: 1, p: [{n: 'Ünïcode ✓'}]}));
                return {
                    spacing: r.points[4].x, stopsAt: r.stopsAt, held: r.points[14].x,
                    stopAt: Math.round(stop[59].x * 1000) / 1000, left: P.preset('left', 10, 40)[39].y > 0, right: P.preset('right', 10, 40)[39].y < 0,
                    lane: P.preset('lane', 10, 40)[39].y, wide: Math.round(P.preset('wide-left', 10, 40)[39].y * 1000) / 1000,
                    wideRight: P.preset('wide-right', 10, 40)[39].y < 0, fast: P.maxSpeed([{x: 1, y: 0}, {x: 9, y: 0}]).at,
                    name: rt && rt.p[0].n, junk: L.decodeReplay('#r=!!!'),
                };
            })()"#,
        )
        .await?;
    let expect = serde_json::json!({ "spacing": 5, "stopsAt": 10, "held": 10, "stopAt": 15, "left": true, "right": true, "lane": 3.5, "wide": 7.894, "wideRight": true, "fast": 1, "name": "Ünïcode ✓", "junk": null });
    ensure!(checks == expect, "paths.js / permalink.js: {checks} != {expect}");

    // Draw a path with the mouse and one with a finger (both pointer events).
    page.mouse_drag(&map_stroke(&page, 0.0).await?).await?;
    page.wait_for("window.__dw.state.paths.length === 1", Duration::from_secs(5), "a drawn path").await?;
    page.touch_drag(&map_stroke(&page, 1.0).await?).await?;
    page.wait_for("window.__dw.state.paths.length === 2", Duration::from_secs(5), "a touch-drawn path").await?;
    let npts = page.eval("window.__dw.state.paths.map(p => p.points.length)").await?;
    ensure!(npts == serde_json::json!([40, 40]), "drawn paths resample to the horizon: {npts}");
    let bent = page.eval("(() => { const p = window.__dw.state.paths[1].points; return p[p.length - 1].y; })()").await?;
    ensure!(bent.as_f64().unwrap_or(0.0) < -0.5, "the touch path bends right (negative y), got {bent}");

    // Generate: frames stream in and are drawn.
    page.click("#generate").await?;
    page.wait_for("window.__dw.stats.done && window.__dw.stats.done.status === 'complete'", Duration::from_secs(120), "the rollout to finish").await?;
    let got = page.eval("window.__dw.stats.frames").await?;
    ensure!(got.as_u64() == Some(80), "2 branches x 40 frames arrived: {got}");
    let tiles = page.eval("document.querySelectorAll('#views .tile canvas').length").await?;
    ensure!(tiles.as_u64() == Some(4), "two generated and two ground-truth views: {tiles}");
    frames_drawn(&page, "#views .tile:nth-child(1) canvas", "branch 1").await?;
    frames_drawn(&page, "#views .tile:nth-child(2) canvas", "branch 2").await?;
    let psnr = page.eval("document.querySelector('#views .tile:nth-child(3) .metric').textContent").await?;
    ensure!(psnr.as_str().unwrap_or("").contains("∞"), "ground truth vs itself shows an infinite PSNR: {psnr}");
    page.eval("window.__dw.player.pause(); window.__dw.player.seek(window.__dw.player.K + 30); window.scrollTo(0, 0); document.querySelector('.side').scrollTop = 0; true").await?;
    tokio::time::sleep(Duration::from_millis(200)).await;
    page.screenshot(&shots.join("scene-1280x800.png")).await?;

    // Keyboard: space toggles playback, arrows step.
    let i0 = page.eval("window.__dw.player.index").await?.as_i64().unwrap_or(0);
    page.key("ArrowRight").await?;
    let i1 = page.eval("window.__dw.player.index").await?.as_i64().unwrap_or(0);
    ensure!(i1 == i0 + 1, "ArrowRight steps one frame ({i0} -> {i1})");
    let before = page.eval("window.__dw.player.playing").await?;
    page.key(" ").await?;
    let after = page.eval("window.__dw.player.playing").await?;
    ensure!(before != after, "space toggles play/pause");

    // Wipe and difference views draw.
    for mode in ["wipe", "diff"] {
        page.click(&format!("[data-mode={mode}]")).await?;
        let d0 = page.eval("window.__dw.player.draws").await?.as_u64().unwrap_or(0);
        page.eval("window.__dw.player.play(); true").await?;
        tokio::time::sleep(Duration::from_millis(400)).await;
        let d1 = page.eval("window.__dw.player.draws").await?.as_u64().unwrap_or(0);
        ensure!(d1 > d0, "{mode} view draws");
        if mode == "wipe" {
            page.eval("window.scrollTo(0, 0); document.querySelector('.side').scrollTop = 0; true").await?;
            page.screenshot(&shots.join("scene-wipe-1280x800.png")).await?;
        }
    }
    page.eval("window.__dw.player.pause(); window.__dw.player.seek(window.__dw.player.K + 25); window.scrollTo(0, 0); true").await?;
    tokio::time::sleep(Duration::from_millis(150)).await;
    page.screenshot(&shots.join("scene-diff-1280x800.png")).await?;
    page.click("[data-mode=grid]").await?;

    // Export the side-by-side GIF: a real download.
    page.click("#export-sbs").await?;
    let gif = wait_for_download(downloads.path(), "gif").await?;
    let bytes = std::fs::read(&gif)?;
    ensure!(bytes.starts_with(b"GIF89a"), "{} is not a GIF", gif.display());
    let n = image::AnimationDecoder::into_frames(image::codecs::gif::GifDecoder::new(std::io::Cursor::new(&bytes))?).count();
    ensure!(n == 10 + 40, "the GIF has the context and every future frame: {n}");
    // And as MP4 where the server has ffmpeg.
    if drivingworld::video::mp4_available() {
        page.click("#export-sbs-mp4").await?;
        let mp4 = wait_for_download(downloads.path(), "mp4").await?;
        let bytes = std::fs::read(&mp4)?;
        ensure!(bytes.len() > 8 && &bytes[4..8] == b"ftyp", "{} is not an MP4", mp4.display());
    } else {
        let off = page.eval("document.querySelector('#export-sbs-mp4').getAttribute('aria-disabled')").await?;
        ensure!(off == "true", "without ffmpeg the MP4 link is disabled: {off}");
    }

    // Straight vs curve in one click: two branches that differ (under a steering guidance
    // other than the default 2, which the permalink must carry).
    let guidance = page.eval("document.querySelector('#guidance').value").await?;
    ensure!(guidance == "2", "the explorer's default steering guidance: {guidance}");
    page.eval("document.querySelector('#guidance').value = '3'; true").await?;
    page.click("#straight-vs-curve").await?;
    page.wait_for("window.__dw.stats.done && window.__dw.stats.started && window.__dw.stats.started.branches[1].name === 'Curve left' && window.__dw.stats.done.id === window.__dw.stats.started.id", Duration::from_secs(120), "straight vs curve").await?;
    let differ = page
        .eval(&format!("(() => {{ window.__dw.player.pause(); window.__dw.player.seek(window.__dw.player.K + 39); return {} !== {}; }})()", canvas_hash("#views .tile:nth-child(1) canvas"), canvas_hash("#views .tile:nth-child(2) canvas")))
        .await?;
    ensure!(differ == Value::Bool(true), "straight and curve branches show different frames at the end");

    // The permalink replays the same rollout in a fresh tab.
    let href = page.eval("location.href").await?.as_str().context("no href")?.to_string();
    ensure!(href.contains("#r="), "the URL is a permalink: {href}");
    let replay = browser.new_page().await?;
    replay.viewport(1280, 800, false).await?;
    replay.goto(&href).await?;
    replay.wait_for("window.__dw && window.__dw.stats.done && window.__dw.stats.done.status === 'complete'", Duration::from_secs(120), "the replay").await?;
    let names = replay.eval("window.__dw.stats.started.branches.map(b => b.name)").await?;
    ensure!(names == serde_json::json!(["Straight", "Curve left"]), "replayed branches: {names}");
    let guidance = replay.eval("document.querySelector('#guidance').value").await?;
    ensure!(guidance == "3", "the replay's steering guidance: {guidance}");

    // A phone: the same page in one column, drawn with touch.
    let phone = browser.new_page().await?;
    phone.viewport(390, 844, true).await?;
    phone.goto(&format!("{base}/scene/w3-c0")).await?;
    phone.wait_for("window.__dw && window.__dw.ready", Duration::from_secs(60), "the scene on a phone").await?;
    phone.eval("document.querySelector('[data-preset=left]').click(); document.querySelector('[data-preset=straight]').click(); true").await?;
    phone.click("#generate").await?;
    phone.wait_for("window.__dw.stats.done && window.__dw.stats.done.status === 'complete'", Duration::from_secs(120), "the phone rollout").await?;
    phone.eval("window.__dw.player.pause(); window.__dw.player.seek(window.__dw.player.K + 30); window.scrollTo(0, 0); true").await?;
    tokio::time::sleep(Duration::from_millis(200)).await;
    phone.screenshot(&shots.join("scene-390x844.png")).await?;
    let fits = phone.eval("document.documentElement.scrollWidth <= window.innerWidth + 1").await?;
    ensure!(fits == Value::Bool(true), "the scene page scrolls sideways on a phone");
    phone.eval("document.querySelector('.map-card').scrollIntoView(); true").await?;
    tokio::time::sleep(Duration::from_millis(200)).await;
    phone.screenshot(&shots.join("scene-map-390x844.png")).await?;
    phone.goto(&format!("{base}/")).await?;
    phone.wait_for("[...document.images].slice(0, 2).every(i => i.complete && i.naturalWidth > 0)", Duration::from_secs(60), "gallery on a phone").await?;
    phone.screenshot(&shots.join("gallery-390x844.png")).await?;
    let wide = phone.eval("document.documentElement.scrollWidth <= window.innerWidth + 1").await?;
    ensure!(wide == Value::Bool(true), "no horizontal scrolling on a phone");

    server.stop().await?;
    model_attention(&browser, &shots).await?;
    shipped_model(&browser, &shots).await?;

    let errors = browser.page_errors();
    ensure!(errors.is_empty(), "the pages logged errors: {errors:#?}");
    println!("screenshots in {}", shots.display());
    Ok(())
}

/// What a new user of `serve` sees: the shipped world model (skipped without its weights)
/// beside the ground truth. Straight vs curve is one click; each branch streams, gets its
/// true future with a PSNR, and the two futures end in different frames.
async fn shipped_model(browser: &Browser, shots: &Path) -> Result<()> {
    let model = drivingworld::load_model_generator(None, 640)?;
    if drivingworld::Generator::info(&model).id != drivingworld::ModelGenerator::ID {
        println!("no shipped world model: its browser check is skipped");
        return Ok(());
    }
    let mut cfg = support::gt_config(Limits::default());
    cfg.generators.insert(0, std::sync::Arc::new(model));
    let server = spawn(cfg, "127.0.0.1:0").await?;
    let page = browser.new_page().await?;
    page.viewport(1280, 800, false).await?;
    page.goto(&format!("{}/scene/w3-c0", server.url())).await?;
    page.wait_for("window.__dw && window.__dw.ready", Duration::from_secs(60), "the scene with the shipped model").await?;
    let generator = page.eval("document.querySelector('#generator').value").await?;
    ensure!(generator == "drivingworld", "the default generator is the shipped model: {generator}");
    page.click("#straight-vs-curve").await?;
    page.wait_for(
        "window.__dw.stats.done && window.__dw.stats.started && window.__dw.stats.started.branches[1].name === 'Curve left' && window.__dw.stats.done.id === window.__dw.stats.started.id && window.__dw.stats.done.status === 'complete'",
        Duration::from_secs(180),
        "straight vs curve on the shipped model",
    )
    .await?;
    let tiles = page.eval("document.querySelectorAll('#views .tile canvas').length").await?;
    ensure!(tiles.as_u64() == Some(4), "two generated and two ground-truth views: {tiles}");
    frames_drawn(&page, "#views .tile:nth-child(1) canvas", "the straight branch").await?;
    frames_drawn(&page, "#views .tile:nth-child(2) canvas", "the curve branch").await?;
    let psnr = page.eval("document.querySelector('#views .tile:nth-child(3) .metric').textContent").await?;
    let psnr = psnr.as_str().unwrap_or("");
    ensure!(psnr.contains("dB") && !psnr.contains("∞"), "the model against the true future shows a finite PSNR: {psnr}");
    let differ = page
        .eval(&format!("(() => {{ window.__dw.player.pause(); window.__dw.player.seek(window.__dw.player.K + 39); return {} !== {}; }})()", canvas_hash("#views .tile:nth-child(1) canvas"), canvas_hash("#views .tile:nth-child(2) canvas")))
        .await?;
    ensure!(differ == Value::Bool(true), "straight and curve end in different frames");
    page.eval("window.__dw.player.seek(window.__dw.player.K + 30); window.scrollTo(0, 0); document.querySelector('.side').scrollTop = 0; true").await?;
    tokio::time::sleep(Duration::from_millis(200)).await;
    page.screenshot(&shots.join("scene-shipped-model-1280x800.png")).await?;
    server.stop().await?;
    Ok(())
}

/// The tiny world model as the default generator: pick an attention block, layer and head,
/// generate, and the chosen map arrives with every frame and is laid over it.
async fn model_attention(browser: &Browser, shots: &Path) -> Result<()> {
    let mut cfg = support::gt_config(Limits::default());
    cfg.generators.insert(0, std::sync::Arc::new(drivingworld::ModelGenerator::tiny(0, 640)?));
    let server = spawn(cfg, "127.0.0.1:0").await?;
    let page = browser.new_page().await?;
    page.viewport(1280, 800, false).await?;
    page.goto(&format!("{}/scene/w3-c0", server.url())).await?;
    page.wait_for("window.__dw && window.__dw.ready", Duration::from_secs(60), "the scene with the tiny model").await?;
    let ui = page
        .eval(
            r#"(() => {
                document.querySelector('#attention-panel').open = true;
                document.querySelector('[data-kind=internal]').click();
                const layers = document.querySelectorAll('#attention-layer option').length;
                const s = document.querySelector('#attention-head'); s.value = '2'; s.dispatchEvent(new Event('change'));
                document.querySelector('#attention-on').click();
                document.querySelector('[data-preset=straight]').click();
                document.querySelector('#drive-itself').click();
                return { generator: document.querySelector('#generator').value, layers, heads: s.options.length, on: document.querySelector('#attention-on').checked };
            })()"#,
        )
        .await?;
    ensure!(ui == serde_json::json!({ "generator": "tiny", "layers": 1, "heads": 6, "on": true }), "attention controls for the tiny model (4 heads, mean, max): {ui}");
    // Opening the panel loads the pose-token share of every fusion and internal layer.
    page.wait_for("document.querySelectorAll('#pose-share-table tbody tr').length === 3 && !document.querySelector('#pose-share').hidden", Duration::from_secs(60), "the pose-share table").await?;
    let share = page.eval("[...document.querySelectorAll('#pose-share-table tbody tr')].map(r => r.cells[0].textContent + ' ' + r.cells.length)").await?;
    ensure!(share == serde_json::json!(["fusion 0 4", "fusion 1 4", "internal 0 4"]), "pose-share rows: {share}");
    // And the GPT-2 baseline's full matrix over 3 context frames (3 x 34 tokens + edge strips).
    page.wait_for("(() => { const i = document.querySelector('#gpt2-img'); return !i.hidden && i.complete && i.naturalWidth === 108; })()", Duration::from_secs(60), "the GPT-2 matrix").await?;
    let note = page.eval("document.querySelector('#gpt2-note').textContent + ' | layers ' + document.querySelectorAll('#gpt2-layer option').length").await?;
    ensure!(note.as_str().is_some_and(|n| n.contains("random initialisation") && n.ends_with("layers 3")), "GPT-2 note: {note}");
    page.click("#generate").await?;
    page.wait_for("window.__dw.stats.done && window.__dw.stats.done.status === 'complete'", Duration::from_secs(120), "the model rollout").await?;
    let got = page
        .eval(
            r#"(() => {
                const r = window.__dw.player.rollout;
                const hs = r.genH.flat();
                return { frames: hs.length, maps: hs.filter(h => h._attention && h._attention['internal/0/2']).length,
                         predicted: r.genH[1].every(h => h.pose_source === 'predicted'), given: r.genH[0].every(h => h.pose_source === 'given') };
            })()"#,
        )
        .await?;
    ensure!(got == serde_json::json!({ "frames": 80, "maps": 80, "predicted": true, "given": true }), "model frames with attention maps: {got}");
    // The overlay changes the drawn pixels of a generated frame.
    let tile = "#views .tile:nth-child(1) canvas";
    let with = page.eval(&format!("(() => {{ const p = window.__dw.player; p.pause(); p.seek(p.K + 20); return {}; }})()", canvas_hash(tile))).await?;
    page.eval("document.querySelector('#attention-panel').scrollIntoView(); true").await?;
    page.screenshot(&shots.join("scene-attention-1280x800.png")).await?;
    // Click an image-token cell: the inspector draws where that token's prediction looked.
    let inspect = |fx: f64, fy: f64| {
        let page = &page;
        async move {
            let (l, t, w, h) = page.rect(tile).await?;
            page.click_at(l + fx * w, t + fy * h).await?;
            page.eval(&format!(
                "(() => {{ const p = window.__dw.player; p.render(); return {{ cell: p.inspect, hidden: document.querySelector('#attention-inspector').hidden, info: document.querySelector('#inspector-info').textContent, hash: {} }}; }})()",
                canvas_hash("#inspector-canvas")
            ))
            .await
        }
    };
    let a = inspect(0.8, 0.7).await?;
    ensure!(a["cell"] == serde_json::json!({ "branch": 0, "row": 2, "col": 6 }) && a["hidden"] == false, "the clicked cell (4x8 grid): {a}");
    let info = a["info"].as_str().unwrap_or("");
    ensure!(info.contains("internal layer 0 head 2") && info.contains("of its attention on the pose tokens"), "inspector text: {a}");
    page.eval("document.querySelector('#attention-inspector').scrollIntoView(); true").await?;
    page.screenshot(&shots.join("scene-attention-inspector-1280x800.png")).await?;
    let b = inspect(0.1, 0.1).await?;
    ensure!(b["cell"] == serde_json::json!({ "branch": 0, "row": 0, "col": 0 }) && b["hash"] != a["hash"], "another cell draws another row: {b} vs {a}");
    let without = page.eval(&format!("(() => {{ const p = window.__dw.player; p.attention.on = false; p.seek(p.K + 20); return {}; }})()", canvas_hash(tile))).await?;
    ensure!(!with.is_null() && with != without, "the attention overlay changes the frame ({with} vs {without})");
    let hidden = page.eval("document.querySelector('#attention-inspector').hidden").await?;
    ensure!(hidden == true, "the inspector hides with the overlay off");
    // The mean over heads is a map of its own: generate again with it and inspect a cell.
    page.eval("(() => { const p = window.__dw.player; const s = document.querySelector('#attention-head'); s.value = 'mean'; s.dispatchEvent(new Event('change')); document.querySelector('#attention-on').checked = true; p.attention.on = true; return true; })()").await?;
    page.click("#generate").await?;
    page.wait_for("window.__dw.stats.done && window.__dw.stats.done.status === 'complete' && window.__dw.player.rollout.genH.flat().every(h => h && h._attention && h._attention['internal/0/mean'])", Duration::from_secs(120), "the rollout with the head mean").await?;
    page.eval("(() => { const p = window.__dw.player; p.pause(); p.seek(p.K + 5); return true; })()").await?;
    let m = inspect(0.5, 0.5).await?;
    ensure!(m["info"].as_str().unwrap_or("").contains("internal layer 0 mean of heads"), "inspector text for the head mean: {m}");
    server.stop().await?;
    Ok(())
}

async fn wait_for_download(dir: &Path, ext: &str) -> Result<PathBuf> {
    for _ in 0..600 {
        for e in std::fs::read_dir(dir)? {
            let p = e?.path();
            if p.extension().and_then(|e| e.to_str()) == Some(ext) {
                return Ok(p);
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    anyhow::bail!("no .{ext} download in {} after 60 s", dir.display())
}

#[test]
fn the_explorer_works_in_a_real_browser() {
    let Some(chromium) = find_chromium() else {
        let msg = "SKIPPED the_explorer_works_in_a_real_browser: no /usr/bin/chromium (apt-get install chromium, or set DW_CHROMIUM)";
        assert!(std::env::var_os("DW_REQUIRE_BROWSER").is_none(), "{msg}, and DW_REQUIRE_BROWSER is set");
        eprintln!("{msg}");
        return;
    };
    support::runtime().block_on(run(&chromium)).unwrap();
}
