//! No acknowledged vote is ever lost: the real `drivingworld serve` binary runs as a
//! child process, many participants answer at once, and the server is killed with
//! SIGKILL in the middle of it. After a restart on the same study folder, every vote the
//! server had acknowledged is there, with its answers, and nothing counts twice (votes
//! whose reply was lost are retried with their idempotency key).

mod study_support;
mod support;

use anyhow::{bail, Context as _, Result};
use rand::{Rng, SeedableRng};
use serde_json::Value;
use std::collections::{HashMap, HashSet};
use std::io::BufRead;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};
use study_support::*;

/// The `drivingworld` binary beside this test's folder (`target/<profile>/`), rebuilt
/// first when any backend source is newer than it (running the test alone, after an edit).
fn binary() -> Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let dir = exe.parent().and_then(Path::parent).context("no target folder")?.to_path_buf();
    let bin = dir.join(format!("drivingworld{}", std::env::consts::EXE_SUFFIX));
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let built = std::fs::metadata(&bin).and_then(|m| m.modified()).ok();
    // Sources and the askama templates compiled into it.
    let newest = ["backend/src", "models", "frontend/templates"].iter().filter_map(|d| newest_mtime(&root.join(d))).max();
    if built.is_none_or(|b| newest.is_some_and(|n| n > b)) {
        let mut cmd = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
        cmd.args(["build", "-p", "drivingworld", "--bin", "drivingworld"]).current_dir(&root);
        if dir.file_name().and_then(|n| n.to_str()) == Some("release") {
            cmd.arg("--release");
        }
        eprintln!("building {} (older than its sources)", bin.display());
        let status = cmd.status().context("cannot run cargo build")?;
        anyhow::ensure!(status.success(), "cargo build of the drivingworld binary failed");
    }
    anyhow::ensure!(bin.is_file(), "no {}", bin.display());
    Ok(bin)
}

fn newest_mtime(dir: &Path) -> Option<SystemTime> {
    let mut newest = None;
    for e in std::fs::read_dir(dir).ok()?.flatten() {
        let p = e.path();
        let t = if p.is_dir() {
            if p.file_name().is_some_and(|n| n == "target") {
                continue;
            }
            newest_mtime(&p)
        } else if p.extension().is_some_and(|x| x == "rs" || x == "toml" || x == "html") {
            e.metadata().ok().and_then(|m| m.modified().ok())
        } else {
            None
        };
        newest = newest.max(t);
    }
    newest
}

/// A server child process, killed when dropped.
struct ServerProcess {
    child: Child,
    addr: SocketAddr,
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Start `drivingworld serve` on a free port and wait for its address line.
fn start(bin: &Path, study_dir: &Path, token_file: &Path, log: &Path) -> Result<ServerProcess> {
    let mut child = Command::new(bin)
        .args(["serve", "--addr", "127.0.0.1:0", "--supersample", "1", "--workers", "2"])
        .arg("--study-dir")
        .arg(study_dir)
        .arg("--admin-token-file")
        .arg(token_file)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::from(std::fs::OpenOptions::new().create(true).append(true).open(log)?))
        .spawn()
        .with_context(|| format!("cannot start {}", bin.display()))?;
    let stdout = child.stdout.take().context("no stdout")?;
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout).lines().map_while(Result::ok) {
            if let Some(rest) = line.strip_prefix("explorer listening on http://") {
                let _ = tx.send(rest.split('/').next().unwrap_or("").to_string());
            }
        }
    });
    let addr = rx.recv_timeout(Duration::from_secs(60)).context("the server did not print its address within 60 s")?;
    Ok(ServerProcess { child, addr: addr.parse()? })
}

/// A vote as a participant sent it.
#[derive(Debug, Clone)]
struct Sent {
    token: String,
    pos: u64,
    key: String,
    answers: Vec<(String, String)>,
}

async fn vote(addr: SocketAddr, csrf: &str, s: &Sent) -> Result<String> {
    let answers: serde_json::Map<String, Value> = s.answers.iter().map(|(q, c)| (q.clone(), Value::from(c.as_str()))).collect();
    let body = serde_json::json!({ "pos": s.pos, "key": s.key, "answers": answers });
    let r = request(addr, "POST", &format!("/study/api/p/{}/answer", s.token), &[("X-Study-Csrf", csrf), ("Content-Type", "application/json")], body.to_string().as_bytes()).await?;
    if r.status != 200 {
        bail!("HTTP {}: {}", r.status, r.text());
    }
    Ok(r.json()?["status"].as_str().unwrap_or("").to_string())
}

async fn run() -> Result<()> {
    let bin = binary()?;
    let tmp = tempfile::tempdir()?;
    let (dir, token_file, log) = (tmp.path().join("studies"), tmp.path().join("admin-token"), tmp.path().join("server.log"));
    std::fs::write(&token_file, format!("{ADMIN_TOKEN}\n"))?;
    let server = start(&bin, &dir, &token_file, &log)?;
    let a = server.addr;

    // 2 scenes x 5 paths = 10 comparisons + 2 catch trials per participant.
    let mut spec = tiny_spec("Crash test", &["straight", "curve-left", "curve-right", "lane-left", "lane-right"], 3);
    spec["scenes"] = serde_json::json!(["w1-c0", "w2-c0"]);
    spec["context_frames"] = serde_json::json!(2);
    let study = create_ready_study(a, &spec, Duration::from_secs(240)).await?;
    let id = study["id"].as_i64().context("no id")?;
    const PARTICIPANTS: usize = 16;
    let tokens = invites(a, id, PARTICIPANTS).await?;
    let mut sessions = Vec::new();
    for t in &tokens {
        let s = consent(a, t).await?;
        sessions.push((t.clone(), s["csrf"].as_str().context("no csrf")?.to_string(), question_ids(&s), s["total"].as_u64().unwrap_or(0)));
    }

    // Everyone answers as fast as they can; some votes are sent twice (a client retry).
    let acked: Arc<Mutex<Vec<Sent>>> = Arc::default();
    let unknown: Arc<Mutex<Vec<(Sent, String)>>> = Arc::default();
    let mut tasks = Vec::new();
    for (i, (token, csrf, qs, total)) in sessions.clone().into_iter().enumerate() {
        let (acked, unknown) = (acked.clone(), unknown.clone());
        tasks.push(tokio::spawn(async move {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(i as u64);
            for pos in 0..total {
                let answers = qs.iter().map(|q| (q.clone(), ["left", "right", "tie"][rng.random_range(0..3)].to_string())).collect();
                let s = Sent { token: token.clone(), pos, key: format!("p{i}-t{pos}-{:08x}", rng.random::<u32>()), answers };
                match vote(a, &csrf, &s).await {
                    Ok(st) if st == "recorded" => {
                        if pos % 3 == 0 {
                            // The same vote again, as a client that lost the reply would send it.
                            // (The server may die between the two: then there is no reply.)
                            if let Ok(st) = vote(a, &csrf, &s).await {
                                assert_eq!(st, "duplicate", "a resent vote is a duplicate");
                            }
                        }
                        acked.lock().unwrap().push(s);
                    }
                    Ok(other) => panic!("unexpected first status {other}"),
                    Err(_) => {
                        // No reply: stored or not, only a retry will tell.
                        unknown.lock().unwrap().push((s, csrf.clone()));
                        return;
                    }
                }
            }
        }));
    }

    // Kill the server (SIGKILL) in the middle of it.
    let deadline = Instant::now() + Duration::from_secs(120);
    while acked.lock().unwrap().len() < 60 {
        anyhow::ensure!(Instant::now() < deadline, "fewer than 60 votes acknowledged in 120 s");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let mut server = server;
    server.child.kill()?; // SIGKILL on Unix: no shutdown code runs
    server.child.wait()?;
    for t in tasks {
        t.await?;
    }
    let acked = acked.lock().unwrap().clone();
    let unknown = unknown.lock().unwrap().clone();
    let total_votes: u64 = sessions.iter().map(|s| s.3).sum();
    anyhow::ensure!((acked.len() as u64) < total_votes, "the kill came after every vote ({}): nothing was tested", acked.len());
    eprintln!("{} votes acknowledged, {} in flight when the server was killed", acked.len(), unknown.len());

    // Restart on the same folder: every acknowledged vote is there, with its answers.
    drop(server);
    let server = start(&bin, &dir, &token_file, &log)?;
    let a = server.addr;
    let export = |a| async move { admin_get(a, &format!("/study/admin/{id}/export/votes.json")).await?.json() };
    let stored = export(a).await?;
    let rows = stored["votes"].as_array().context("no votes")?;
    let mut by_key: HashMap<String, Vec<(String, String)>> = HashMap::new();
    for r in rows {
        by_key.entry(r["idempotency_key"].as_str().unwrap_or("").to_string()).or_default().push((r["question"].as_str().unwrap_or("").to_string(), r["choice"].as_str().unwrap_or("").to_string()));
    }
    for s in &acked {
        let mut want = s.answers.clone();
        want.sort();
        let mut got = by_key.get(&s.key).cloned().with_context(|| format!("acknowledged vote {} (trial {}) is missing after the restart", s.key, s.pos))?;
        got.sort();
        anyhow::ensure!(got == want, "vote {} changed: {got:?} != {want:?}", s.key);
    }
    let known: HashSet<&str> = acked.iter().map(|s| s.key.as_str()).chain(unknown.iter().map(|(s, _)| s.key.as_str())).collect();
    for k in by_key.keys() {
        anyhow::ensure!(known.contains(k.as_str()), "a vote nobody sent: {k}");
    }

    // Votes whose reply was lost, retried with the same key: stored exactly once.
    for (s, csrf) in &unknown {
        let st = vote(a, csrf, s).await?;
        anyhow::ensure!(st == "recorded" || st == "duplicate", "retry of {}: {st}", s.key);
        anyhow::ensure!(vote(a, csrf, s).await? == "duplicate");
    }
    let after = export(a).await?;
    let n_questions = sessions[0].2.len();
    let rows = after["votes"].as_array().context("no votes")?;
    anyhow::ensure!(rows.len() == (acked.len() + unknown.len()) * n_questions, "{} answer rows for {} votes", rows.len(), acked.len() + unknown.len());
    let mut per_trial: HashMap<(i64, i64), usize> = HashMap::new();
    for r in rows {
        *per_trial.entry((r["participant"].as_i64().unwrap_or(-1), r["trial"].as_i64().unwrap_or(-1))).or_default() += 1;
    }
    anyhow::ensure!(per_trial.values().all(|&n| n == n_questions), "every trial has one answer per question");
    let status = admin_get(a, &format!("/study/api/admin/{id}")).await?.json()?;
    anyhow::ensure!(status["status"] == "ready", "the study is still ready after the crash: {status}");
    let progress: u64 = {
        let mut n = 0;
        for (t, ..) in &sessions {
            n += state(a, t).await?["answered"].as_u64().unwrap_or(0);
        }
        n
    };
    anyhow::ensure!(progress as usize == acked.len() + unknown.len(), "participants resume after their last stored vote");
    drop(server);
    Ok(())
}

#[test]
fn no_acknowledged_vote_is_lost_when_the_server_is_killed() {
    support::runtime().block_on(run()).unwrap();
}
