//! A user study in a real browser (headless Chromium over the DevTools protocol, the
//! explorer's harness in support/cdp.rs): the admin logs in with the token, creates a
//! study with tiny stimuli (ground truth against noisy ground truth, a `<script>` in the
//! title), waits for the progress bar; one participant takes it from the open link on a
//! desktop (answers locked until the clips played, a reload in the middle resumes), one
//! from a personal invite on a phone; the results page flags the inattentive one, and
//! excluding them changes the numbers. Screenshots at 1280x800 and 390x844.
//!
//! Skipped, with a message, without /usr/bin/chromium (CI sets DW_REQUIRE_BROWSER=1).

mod study_support;
mod support;

use anyhow::{ensure, Context as _, Result};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::time::Duration;
use study_support::*;
use support::cdp::{find_chromium, Browser, Page};

fn screenshot_dir() -> PathBuf {
    std::env::var_os("DW_SCREENSHOTS").map(PathBuf::from).unwrap_or_else(|| Path::new(env!("CARGO_TARGET_TMPDIR")).join("screenshots"))
}

const TITLE: &str = "<script>window.__xss = 1</script> Which driving video is better?";
/// Names of the conditions: none may reach a participant's browser.
const SECRET: [&str; 5] = ["Ground truth", "Noisy", "ground-truth", "noise", "Pristine"];

/// Like `Page::wait_for`, for a condition reached through a navigation (a link or a form):
/// evaluations that race the page change are retried.
async fn wait_nav(p: &Page<'_>, expr: &str, timeout: Duration, what: &str) -> Result<Value> {
    let deadline = std::time::Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        match p.wait_for(expr, left.max(Duration::from_millis(100)), what).await {
            Ok(v) => return Ok(v),
            Err(e) if std::time::Instant::now() < deadline && !e.to_string().contains("timed out") => {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            Err(e) => return Err(e),
        }
    }
}

/// Everything the participant's browser holds: the page, the API state, every URL loaded.
async fn participant_view(p: &Page<'_>) -> Result<String> {
    let v = p.eval("document.documentElement.outerHTML + JSON.stringify(window.__study ? window.__study.state : null) + performance.getEntriesByType('resource').map(e => e.name).join(' ') + document.cookie").await?;
    Ok(v.as_str().unwrap_or("").to_string())
}

async fn check_blind(p: &Page<'_>, when: &str) -> Result<()> {
    let view = participant_view(p).await?;
    for s in SECRET {
        ensure!(!view.contains(s), "{when}: the participant's browser holds `{s}`");
    }
    Ok(())
}

/// Answer every trial with `choice`, checking the lock and the progress bar; reload the
/// page after `reload_after` answers (None: never).
async fn take(p: &Page<'_>, choice: &str, reload_after: Option<u64>, shot: Option<PathBuf>) -> Result<u64> {
    let mut answered = 0u64;
    loop {
        let st = wait_nav(p, "window.__study && window.__study.state && (window.__study.state.status === 'finished' || (window.__study.state.status === 'trial' && !document.getElementById('trial').hidden && !window.__study.saving)) && window.__study.state.status", Duration::from_secs(60), "a trial or the end").await?;
        if st == "finished" {
            break;
        }
        check_blind(p, "a trial").await?;
        let s = p.eval("window.__study.state").await?;
        let total = s["total"].as_u64().unwrap_or(0);
        ensure!(s["answered"].as_u64() == Some(answered), "progress {} after {answered} answers", s["answered"]);
        let bar = p.eval("[document.getElementById('progress').value, document.getElementById('progress').max]").await?;
        ensure!(bar == serde_json::json!([answered, total]), "progress bar {bar}");
        // Until both clips played once, answers and Next are locked.
        let locked = p.eval("(() => { const s = window.__study; if (s.playedOnce) return 'played'; return [...document.querySelectorAll('#answers input')].every(i => i.disabled) && document.getElementById('next').disabled; })()").await?;
        ensure!(locked == Value::Bool(true) || locked == "played", "answers unlocked before the clips played: {locked}");
        p.wait_for("window.__study.playedOnce", Duration::from_secs(30), "one full play").await?;
        let drawn = p.eval("['clip-left', 'clip-right', 'map'].map(id => { const c = document.getElementById(id); const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let s = 0; for (let i = 0; i < d.length; i += 16) s += d[i]; return s > 0; })").await?;
        ensure!(drawn == serde_json::json!([true, true, true]), "both clips and the map are drawn: {drawn}");
        for q in question_ids(&s) {
            p.click(&format!("#answers fieldset[data-question=\"{q}\"] input[value=\"{choice}\"]")).await?;
        }
        if answered == 0 {
            if let Some(path) = &shot {
                p.eval("window.scrollTo(0, 0); true").await?;
                p.screenshot(path).await?;
            }
        }
        p.wait_for("!document.getElementById('next').disabled", Duration::from_secs(5), "Next to unlock").await?;
        p.click("#next").await?;
        answered += 1;
        p.wait_for(&format!("window.__study.saved >= 1 && window.__study.state.answered === {answered}"), Duration::from_secs(30), "the answer to be saved").await?;
        if reload_after == Some(answered) {
            let href = p.eval("location.href").await?.as_str().context("no href")?.to_string();
            p.goto(&href).await?;
            p.wait_for("window.__study && window.__study.state", Duration::from_secs(30), "the page after a reload").await?;
            let s = p.eval("window.__study.state").await?;
            ensure!(s["answered"].as_u64() == Some(answered), "a reload resumes after the last answer: {}", s["answered"]);
        }
    }
    Ok(answered)
}

async fn run(chromium: &Path) -> Result<()> {
    let dir = tempfile::tempdir()?;
    let server = study_server(dir.path()).await?;
    let base = server.url();
    let shots = screenshot_dir();
    let browser = Browser::launch(chromium).await?;
    let admin = browser.new_page().await?;
    admin.viewport(1280, 800, false).await?;

    // The admin pages ask for the token.
    admin.goto(&format!("{base}/study/admin")).await?;
    admin.wait_for("document.getElementById('admin-token')", Duration::from_secs(10), "the login form").await?;
    admin.eval(&format!("document.getElementById('admin-token').value = {}; true", serde_json::to_string(ADMIN_TOKEN)?)).await?;
    admin.click("#login").await?;
    wait_nav(&admin, "document.getElementById('new-study')", Duration::from_secs(10), "the study list").await?;
    admin.click("#new-study").await?;
    wait_nav(&admin, "document.getElementById('new-study-form')", Duration::from_secs(10), "the new-study form").await?;

    // A tiny study: two conditions, one scene, two paths, a few frames.
    let fill = serde_json::json!({
        "f-title": TITLE,
        "f-conditions": "Ground truth = ground-truth\nNoisy = ground-truth noise=30",
        "f-scenes": "w1-c0",
        "f-frames": "8",
        "f-context": "3",
        "f-catch-identical": "1",
        "f-catch-corrupt": "1",
        "f-invites": "1",
    });
    admin
        .eval(&format!(
            "(() => {{ const f = {fill}; for (const [id, v] of Object.entries(f)) document.getElementById(id).value = v; document.querySelectorAll('input[name=path]').forEach(c => c.checked = c.value === 'straight' || c.value === 'curve-left'); document.getElementById('f-open').checked = true; return true; }})()"
        ))
        .await?;
    admin.screenshot(&shots.join("study-new-1280x800.png")).await?;
    admin.click("#create-study").await?;
    wait_nav(&admin, "location.pathname === '/study/admin/1' && document.getElementById('generation') && document.getElementById('generation').dataset.status === 'ready' && document.readyState === 'complete'", Duration::from_secs(120), "the stimuli").await?;
    let bar = admin.eval("(() => { const p = document.getElementById('gen-progress'); return [p.value, p.max]; })()").await?;
    ensure!(bar[0] == bar[1] && bar[1].as_f64() > Some(0.0), "the progress bar is full: {bar}");
    admin.wait_for("[...document.querySelectorAll('#preview img')].length === 4 && [...document.querySelectorAll('#preview img')].every(i => i.complete && i.naturalWidth > 0)", Duration::from_secs(30), "the GIF previews").await?;
    let xss = admin.eval("[window.__xss === undefined, document.getElementById('study-title').textContent]").await?;
    ensure!(xss[0] == true && xss[1].as_str().unwrap_or("").contains("<script>"), "the title is shown as text, not run: {xss}");
    admin.screenshot(&shots.join("study-admin-1280x800.png")).await?;
    let open = admin.eval("document.getElementById('open-link').value").await?.as_str().context("no open link")?.to_string();
    let invite = admin.eval("document.querySelector('.invite-link').value").await?.as_str().context("no invite")?.to_string();

    // Participant 1: the open link, on a desktop, pays attention (ties everywhere).
    let p1 = browser.new_page().await?;
    p1.viewport(1280, 800, false).await?;
    p1.goto(&open).await?;
    p1.wait_for("document.getElementById('consent')", Duration::from_secs(10), "the consent page").await?;
    check_blind(&p1, "the consent page").await?;
    p1.screenshot(&shots.join("study-consent-1280x800.png")).await?;
    p1.click("#consent").await?;
    let n1 = take(&p1, "tie", Some(2), Some(shots.join("study-trial-1280x800.png"))).await?;
    ensure!(n1 == 4, "2 comparisons + 2 catch trials: {n1}");
    p1.wait_for("!document.getElementById('done').hidden && document.getElementById('completion').hidden", Duration::from_secs(10), "the thank-you panel").await?;
    check_blind(&p1, "the end").await?;
    // Back to the open link from the same browser: the finished session, not a new one.
    p1.goto(&open).await?;
    p1.wait_for("window.__study && window.__study.state && window.__study.state.status === 'finished'", Duration::from_secs(10), "the same session").await?;

    // Participant 2: a personal invite, on a phone, always picks the left clip.
    let p2 = browser.new_page().await?;
    p2.viewport(390, 844, true).await?;
    p2.goto(&invite).await?;
    p2.wait_for("document.getElementById('consent')", Duration::from_secs(10), "the invite's consent page").await?;
    p2.click("#consent").await?;
    wait_nav(&p2, "window.__study && window.__study.state && window.__study.state.status === 'trial' && !document.getElementById('trial').hidden", Duration::from_secs(30), "a trial on the phone").await?;
    let fits = p2.eval("document.documentElement.scrollWidth <= window.innerWidth + 1").await?;
    ensure!(fits == Value::Bool(true), "the trial page scrolls sideways on a phone");
    let side_by_side = p2.eval("(() => { const l = document.getElementById('clip-left').getBoundingClientRect(), r = document.getElementById('clip-right').getBoundingClientRect(); return Math.abs(l.top - r.top) < 2 && l.right <= r.left; })()").await?;
    ensure!(side_by_side == Value::Bool(true), "left and right stay side by side on a phone");
    let n2 = take(&p2, "left", None, Some(shots.join("study-trial-390x844.png"))).await?;
    ensure!(n2 == 4, "phone participant answered {n2}");
    let fits = p2.eval("document.documentElement.scrollWidth <= window.innerWidth + 1").await?;
    ensure!(fits == Value::Bool(true), "the end page scrolls sideways on a phone");

    // Headless Chromium paints only the tab in front: bring the admin's back.
    admin.call("Page.bringToFront", serde_json::json!({})).await?;
    // Results: tables and figures; the phone participant (the invite, created with the
    // study: participant 1) failed the identical-pair catch.
    admin.goto(&format!("{base}/study/admin/1/results")).await?;
    admin.wait_for("document.querySelector('#figure-preference svg') && document.querySelector('#figure-strengths svg')", Duration::from_secs(10), "the results").await?;
    let r = admin
        .eval("({ xss: window.__xss === undefined, title: document.getElementById('results-title').textContent, flagged: [...document.querySelectorAll('#catch-table tr.flagged')].map(t => t.dataset.participant), rows: document.querySelectorAll('table.pairs tbody tr').length, head: document.querySelector('.page-head .muted').textContent })")
        .await?;
    ensure!(r["xss"] == true && r["title"].as_str().unwrap_or("").contains("<script>"), "results escape the title: {r}");
    ensure!(r["flagged"] == serde_json::json!(["1"]), "the invited participant is flagged: {r}");
    ensure!(r["head"].as_str().unwrap_or("").starts_with("2 participants counted"), "{r}");
    admin.screenshot(&shots.join("study-results-1280x800.png")).await?;
    admin.eval("document.getElementById('figure-strengths').scrollIntoView(); true").await?;
    tokio::time::sleep(Duration::from_millis(150)).await;
    admin.screenshot(&shots.join("study-results-bt-1280x800.png")).await?;
    let csv = admin.eval("fetch('/study/admin/1/export/votes.csv').then(r => r.text())").await?;
    ensure!(csv.as_str().unwrap_or("").lines().count() == 1 + 8 * 3, "votes.csv: a header and 8 trials x 3 questions");

    // Exclude the flagged participant: the numbers change.
    admin.click("#exclude-flagged button").await?;
    wait_nav(&admin, "document.querySelector('#catch-table tr.excluded') && document.querySelector('.page-head .muted').textContent.startsWith('1 participants counted')", Duration::from_secs(10), "the exclusion").await?;

    // The results page on a phone does not break the layout.
    let phone = browser.new_page().await?;
    phone.viewport(390, 844, true).await?;
    phone.goto(&format!("{base}/study/admin/1")).await?;
    phone.wait_for("document.getElementById('gen-status')", Duration::from_secs(10), "the admin page on a phone").await?;
    phone.screenshot(&shots.join("study-admin-390x844.png")).await?;

    let errors = browser.page_errors();
    let errors: Vec<&String> = errors.iter().filter(|e| !e.contains("401")).collect();
    ensure!(errors.is_empty(), "the pages logged errors: {errors:#?}");
    server.stop().await?;
    println!("screenshots in {}", shots.display());
    Ok(())
}

#[test]
fn a_study_is_created_taken_and_analysed_in_a_real_browser() {
    let Some(chromium) = find_chromium() else {
        let msg = "SKIPPED a_study_is_created_taken_and_analysed_in_a_real_browser: no /usr/bin/chromium (apt-get install chromium, or set DW_CHROMIUM)";
        assert!(std::env::var_os("DW_REQUIRE_BROWSER").is_none(), "{msg}, and DW_REQUIRE_BROWSER is set");
        eprintln!("{msg}");
        return;
    };
    support::runtime().block_on(run(&chromium)).unwrap();
}
