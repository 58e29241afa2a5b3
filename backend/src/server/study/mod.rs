//! User studies: blind pairwise (A/B) comparisons of generators, run from the explorer
//! server (issue #7; the experimenter's guide is docs/study.md).
//!
//! - [`design`]: what a study is (conditions = generator id + label + options, scenes,
//!   path presets, questions, catch trials) and how each participant's trials are drawn.
//! - [`db`]: SQLite storage (WAL, `synchronous = FULL`, versioned migrations); a vote is
//!   acknowledged only once committed and an idempotency key never counts twice.
//! - [`stimuli`]: the background job that renders every clip ahead of time through the
//!   server's worker pool, into PNG filmstrips (participants) and GIFs (admin previews).
//! - [`stats`]: Wilson intervals, the sign test, Bradley-Terry with a bootstrap.
//! - [`results`]: votes to summaries, CSV/JSON exports; [`chart`]: the SVG figures.
//! - [`routes`], [`pages`]: the admin pages (behind a token), the participant pages and
//!   their JSON API.
//!
//! Blinding: nothing a participant's browser receives names a condition. Clips, maps
//! and answers are addressed by the participant's secret token and the trial's place.

pub mod chart;
pub mod db;
pub mod design;
pub mod pages;
pub mod results;
pub mod routes;
pub mod stats;
pub mod stimuli;

use super::AppState;
use anyhow::{Context as _, Result};
use rand::Rng;
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// The study folder `serve` uses without `--study-dir` (relative to the working folder).
pub const DEFAULT_STUDY_DIR: &str = "runs/studies";

/// How studies are set up (what `serve` resolves `--study-dir` and
/// `--admin-token-file` into).
#[derive(Debug, Clone)]
pub struct StudyOptions {
    /// Holds `studies.sqlite` and one `study-<id>/` folder of stimuli per study.
    pub dir: PathBuf,
    /// The secret that opens the admin pages.
    pub admin_token: String,
    /// Print the token when the server starts (it was generated, not read from a file).
    pub print_token: bool,
}

impl StudyOptions {
    /// Resolve the `serve` flags: the token is read from `token_file` (created with a
    /// fresh token, readable by its owner only, when missing) or, without one, made up
    /// for this run and printed at start.
    pub fn from_flags(dir: Option<&Path>, token_file: Option<&Path>) -> Result<StudyOptions> {
        let dir = dir.map_or_else(|| PathBuf::from(DEFAULT_STUDY_DIR), Path::to_path_buf);
        let (admin_token, print_token) = match token_file {
            Some(f) if f.exists() => {
                let t = std::fs::read_to_string(f).with_context(|| format!("cannot read the admin token file {}", f.display()))?;
                let t = t.trim().to_string();
                anyhow::ensure!(t.len() >= 16 && t.chars().all(|c| c.is_ascii_graphic()), "{}: the admin token must be at least 16 printable characters without spaces", f.display());
                (t, false)
            }
            Some(f) => {
                let t = random_token();
                write_private(f, &format!("{t}\n")).with_context(|| format!("cannot write the admin token file {}", f.display()))?;
                eprintln!("study admin token written to {}", f.display());
                (t, false)
            }
            None => (random_token(), true),
        };
        Ok(StudyOptions { dir, admin_token, print_token })
    }
}

/// Write `text` to `path` readable by its owner only.
fn write_private(path: &Path, text: &str) -> std::io::Result<()> {
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d)?;
    }
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut o, 0o600);
    std::io::Write::write_all(&mut o.open(path)?, text.as_bytes())
}

/// The studies of one server: the database, the files, the running stimuli jobs.
pub struct Studies {
    pub db: db::Db,
    /// The study folder.
    pub dir: PathBuf,
    admin_token: String,
    print_token: bool,
    /// Studies whose stimuli job is running.
    running: Mutex<HashSet<i64>>,
    /// What each running job is doing, for the admin page.
    activity: Mutex<HashMap<i64, String>>,
}

impl Studies {
    /// Open (creating) the study folder and its database.
    pub fn open(opts: StudyOptions) -> Result<Arc<Studies>> {
        std::fs::create_dir_all(&opts.dir).with_context(|| format!("cannot create the study folder {}", opts.dir.display()))?;
        let db = db::Db::open(&opts.dir.join("studies.sqlite"))?;
        Ok(Arc::new(Studies {
            db,
            dir: opts.dir,
            admin_token: opts.admin_token,
            print_token: opts.print_token,
            running: Mutex::new(HashSet::new()),
            activity: Mutex::new(HashMap::new()),
        }))
    }

    /// Whether `token` is the admin token (compared in constant time).
    pub fn is_admin_token(&self, token: &str) -> bool {
        ct_eq(token.trim(), &self.admin_token)
    }

    /// Folder of one study's files.
    pub fn study_dir(&self, study: i64) -> PathBuf {
        self.dir.join(format!("study-{study}"))
    }

    /// A stimulus file: `<id>.png` (filmstrip) or `<id>.gif` (preview).
    pub fn stimulus_file(&self, study: i64, stimulus: i64, ext: &str) -> PathBuf {
        self.study_dir(study).join("stimuli").join(format!("{stimulus}.{ext}"))
    }

    /// A scene's map: `<scene index>.png` and its paths, `<scene index>.json`.
    pub fn map_file(&self, study: i64, scene: usize, ext: &str) -> PathBuf {
        self.study_dir(study).join("maps").join(format!("{scene}.{ext}"))
    }

    /// What the stimuli job of `study` is doing, if it runs.
    pub fn activity(&self, study: i64) -> Option<String> {
        if !self.running.lock().unwrap().contains(&study) {
            return None;
        }
        Some(self.activity.lock().unwrap().get(&study).cloned().unwrap_or_else(|| "starting".into()))
    }

    fn set_activity(&self, study: i64, what: impl Into<String>) {
        self.activity.lock().unwrap().insert(study, what.into());
    }
}

/// Called when the server starts serving: resume stimuli jobs a previous run left
/// unfinished, and say where the admin pages are.
pub fn start(state: &Arc<AppState>, addr: std::net::SocketAddr) {
    let Some(studies) = &state.study else { return };
    match studies.db.generating() {
        Ok(ids) => ids.into_iter().for_each(|id| stimuli::spawn_job(state, id)),
        Err(e) => tracing::error!(error = %e, "cannot list the studies to resume"),
    }
    if studies.print_token {
        println!("study admin: http://{addr}/study/admin (admin token: {})", studies.admin_token);
    } else {
        println!("study admin: http://{addr}/study/admin (admin token from --admin-token-file)");
    }
}

/// 128 random bits as 32 hex digits, from the thread's CSPRNG (ChaCha12 seeded by the OS).
pub fn random_token() -> String {
    let v: u128 = rand::rng().random();
    format!("{v:032x}")
}

/// Equality that takes the same time wherever the strings differ.
pub fn ct_eq(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_long_random_and_compared_exactly() {
        let (a, b) = (random_token(), random_token());
        assert_eq!(a.len(), 32);
        assert_ne!(a, b);
        assert!(ct_eq(&a, &a.clone()) && !ct_eq(&a, &b) && !ct_eq(&a, &a[..31]));
    }

    #[test]
    fn the_token_file_is_created_then_reused() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("sub/token");
        let a = StudyOptions::from_flags(Some(dir.path()), Some(&f)).unwrap();
        let b = StudyOptions::from_flags(Some(dir.path()), Some(&f)).unwrap();
        assert_eq!(a.admin_token, b.admin_token);
        assert!(!a.print_token);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            assert_eq!(std::fs::metadata(&f).unwrap().permissions().mode() & 0o777, 0o600);
        }
        std::fs::write(&f, "short").unwrap();
        assert!(StudyOptions::from_flags(None, Some(&f)).is_err());
        assert!(StudyOptions::from_flags(None, None).unwrap().print_token);
    }
}
