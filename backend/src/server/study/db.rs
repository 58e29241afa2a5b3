//! The study database: one SQLite file (`studies.sqlite` in the study folder) in WAL
//! mode with `synchronous = FULL`, so a committed vote survives a killed process and a
//! power cut alike. The schema is versioned with `PRAGMA user_version` and upgraded by
//! the numbered migrations below, each in its own transaction.
//!
//! Calls are blocking: handlers run them on tokio's blocking pool. One connection behind
//! a mutex serialises writers (SQLite allows one at a time anyway); every call is short.

use super::design::{PlannedTrial, StudySpec, TrialKind};
use anyhow::{bail, Context as _, Result};
use rusqlite::{params, Connection, OptionalExtension, TransactionBehavior};
use std::path::Path;
use std::sync::Mutex;

/// The schema version this build writes; a newer database is refused.
pub const SCHEMA_VERSION: i64 = 1;

/// Migration `i` takes the schema from version `i` to `i + 1`.
const MIGRATIONS: &[&str] = &[r#"
CREATE TABLE studies (
    id INTEGER PRIMARY KEY,
    title TEXT NOT NULL,
    spec TEXT NOT NULL,                 -- the validated StudySpec as JSON
    seed INTEGER NOT NULL,
    open_token TEXT UNIQUE,             -- NULL: no open link
    status TEXT NOT NULL,               -- generating | ready | failed
    error TEXT,
    created_ms INTEGER NOT NULL
);
CREATE TABLE stimuli (
    id INTEGER PRIMARY KEY,
    study_id INTEGER NOT NULL REFERENCES studies(id),
    condition INTEGER NOT NULL,         -- index into spec.conditions
    scene INTEGER NOT NULL,             -- index into spec.scenes
    path INTEGER NOT NULL,              -- index into spec.paths
    corrupt INTEGER NOT NULL,           -- 1: the catch trials' corrupted copy
    done INTEGER NOT NULL DEFAULT 0,    -- 1 once its files are on disk
    frames INTEGER,                     -- frames in the strip (context + future)
    width INTEGER,
    height INTEGER,
    UNIQUE (study_id, condition, scene, path, corrupt)
);
CREATE TABLE participants (
    id INTEGER PRIMARY KEY,
    study_id INTEGER NOT NULL REFERENCES studies(id),
    number INTEGER NOT NULL,            -- joining order in the study, from 0 (balances items)
    token TEXT NOT NULL UNIQUE,         -- the secret in the participant's link
    csrf TEXT NOT NULL,                 -- must come back in a header with every answer
    seed INTEGER NOT NULL,              -- drew the trial order and sides
    source TEXT NOT NULL,               -- invite | open
    label TEXT NOT NULL DEFAULT '',
    created_ms INTEGER NOT NULL,
    consented_ms INTEGER,
    finished_ms INTEGER,
    excluded INTEGER NOT NULL DEFAULT 0,
    UNIQUE (study_id, number)
);
CREATE TABLE trials (
    participant_id INTEGER NOT NULL REFERENCES participants(id),
    pos INTEGER NOT NULL,               -- 0-based place in the participant's sequence
    kind TEXT NOT NULL,                 -- pair | catch_identical | catch_corrupt
    scene INTEGER NOT NULL,
    path INTEGER NOT NULL,
    left_condition INTEGER NOT NULL,
    left_corrupt INTEGER NOT NULL,
    right_condition INTEGER NOT NULL,
    right_corrupt INTEGER NOT NULL,
    PRIMARY KEY (participant_id, pos)
) WITHOUT ROWID;
CREATE TABLE responses (
    id INTEGER PRIMARY KEY,
    participant_id INTEGER NOT NULL REFERENCES participants(id),
    pos INTEGER NOT NULL,
    idem_key TEXT NOT NULL,             -- the client's idempotency key
    comment TEXT NOT NULL DEFAULT '',
    watch_ms INTEGER,                   -- how long the clips played before answering
    created_ms INTEGER NOT NULL,
    UNIQUE (participant_id, pos),
    UNIQUE (participant_id, idem_key)
);
CREATE TABLE answers (
    response_id INTEGER NOT NULL REFERENCES responses(id),
    question TEXT NOT NULL,             -- question id
    choice TEXT NOT NULL CHECK (choice IN ('left', 'right', 'tie')),
    PRIMARY KEY (response_id, question)
) WITHOUT ROWID;
CREATE TABLE admin_sessions (
    id TEXT PRIMARY KEY,
    csrf TEXT NOT NULL,
    created_ms INTEGER NOT NULL
);
"#];

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as i64)
}

/// A study row.
#[derive(Debug, Clone)]
pub struct StudyRow {
    pub id: i64,
    pub title: String,
    pub spec: StudySpec,
    pub open_token: Option<String>,
    pub status: String,
    pub error: Option<String>,
    pub created_ms: i64,
}

/// A study row as read: id, title, spec JSON, open token, status, error, created.
type StudyColumns = (i64, String, String, Option<String>, String, Option<String>, i64);

/// A stimulus row: one clip file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StimulusRow {
    pub id: i64,
    pub condition: usize,
    pub scene: usize,
    pub path: usize,
    pub corrupt: bool,
    pub done: bool,
}

/// A participant row with their progress.
#[derive(Debug, Clone)]
pub struct ParticipantRow {
    pub id: i64,
    pub study_id: i64,
    pub number: i64,
    pub token: String,
    pub csrf: String,
    pub seed: u64,
    pub source: String,
    pub label: String,
    pub created_ms: i64,
    pub consented_ms: Option<i64>,
    pub finished_ms: Option<i64>,
    pub excluded: bool,
    pub answered: usize,
    pub trials: usize,
}

/// A stored trial.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrialRow {
    pub pos: usize,
    pub kind: TrialKind,
    pub scene: usize,
    pub path: usize,
    pub left: (usize, bool),
    pub right: (usize, bool),
}

/// One answer to one question of one trial, with everything the analysis needs.
#[derive(Debug, Clone)]
pub struct VoteRow {
    pub response_id: i64,
    pub participant_id: i64,
    pub participant_number: i64,
    pub excluded: bool,
    pub trial: TrialRow,
    pub question: String,
    pub choice: String,
    pub comment: String,
    pub watch_ms: Option<i64>,
    pub created_ms: i64,
    pub idem_key: String,
    /// The seed that drew this participant's trial order and sides.
    pub participant_seed: u64,
}

/// What happened to a submitted vote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum VoteOutcome {
    /// Stored now (committed before this returns).
    Recorded,
    /// The same key with the same answers was stored before: nothing new.
    Duplicate,
    /// Refused: the key was used for other answers, or the trial was answered already.
    Conflict(String),
}

/// The database handle.
pub struct Db {
    conn: Mutex<Connection>,
}

impl Db {
    /// Open (creating) the database at `path` and bring its schema up to date.
    pub fn open(path: &Path) -> Result<Db> {
        let mut conn = Connection::open(path).with_context(|| format!("cannot open the study database {}", path.display()))?;
        conn.busy_timeout(std::time::Duration::from_secs(10))?;
        let mode: String = conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))?;
        if !mode.eq_ignore_ascii_case("wal") {
            bail!("{}: SQLite refused WAL mode (got {mode})", path.display());
        }
        conn.execute_batch("PRAGMA synchronous = FULL; PRAGMA foreign_keys = ON;")?;
        migrate(&mut conn).with_context(|| format!("cannot migrate {}", path.display()))?;
        Ok(Db { conn: Mutex::new(conn) })
    }

    /// Run `f` with the connection.
    fn with<T>(&self, f: impl FnOnce(&mut Connection) -> Result<T>) -> Result<T> {
        let mut c = self.conn.lock().unwrap_or_else(|e| e.into_inner());
        f(&mut c)
    }

    /// The schema version on disk.
    pub fn schema_version(&self) -> Result<i64> {
        self.with(|c| Ok(c.query_row("PRAGMA user_version", [], |r| r.get(0))?))
    }

    // ---- admin sessions

    /// Store a new admin session; returns its (id, csrf).
    pub fn create_admin_session(&self, id: &str, csrf: &str) -> Result<()> {
        self.with(|c| {
            // Sessions last a week.
            c.execute("DELETE FROM admin_sessions WHERE created_ms < ?1", [now_ms() - 7 * 24 * 3600 * 1000])?;
            c.execute("INSERT INTO admin_sessions (id, csrf, created_ms) VALUES (?1, ?2, ?3)", params![id, csrf, now_ms()])?;
            Ok(())
        })
    }

    /// The CSRF token of admin session `id`, if it exists and has not expired.
    pub fn admin_session(&self, id: &str) -> Result<Option<String>> {
        self.with(|c| {
            Ok(c.query_row("SELECT csrf FROM admin_sessions WHERE id = ?1 AND created_ms >= ?2", params![id, now_ms() - 7 * 24 * 3600 * 1000], |r| r.get(0))
                .optional()?)
        })
    }

    pub fn delete_admin_session(&self, id: &str) -> Result<()> {
        self.with(|c| Ok(c.execute("DELETE FROM admin_sessions WHERE id = ?1", [id]).map(|_| ())?))
    }

    // ---- studies

    /// Insert a study and one pending stimulus row per clip it needs; returns its id.
    pub fn create_study(&self, spec: &StudySpec, open_token: Option<&str>) -> Result<i64> {
        let json = serde_json::to_string(spec)?;
        self.with(|c| {
            let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
            tx.execute(
                "INSERT INTO studies (title, spec, seed, open_token, status, created_ms) VALUES (?1, ?2, ?3, ?4, 'generating', ?5)",
                params![spec.title, json, spec.seed() as i64, open_token, now_ms()],
            )?;
            let id = tx.last_insert_rowid();
            let any_catch_corrupt = spec.catch_corrupt > 0;
            for condition in 0..spec.conditions.len() {
                for scene in 0..spec.scenes.len() {
                    for path in 0..spec.paths.len() {
                        for corrupt in [false, true] {
                            if corrupt && !any_catch_corrupt {
                                continue;
                            }
                            tx.execute(
                                "INSERT INTO stimuli (study_id, condition, scene, path, corrupt) VALUES (?1, ?2, ?3, ?4, ?5)",
                                params![id, condition as i64, scene as i64, path as i64, corrupt],
                            )?;
                        }
                    }
                }
            }
            tx.commit()?;
            Ok(id)
        })
    }

    fn study_from_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<StudyColumns> {
        Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?, r.get(5)?, r.get(6)?))
    }

    fn to_study(t: StudyColumns) -> Result<StudyRow> {
        let spec: StudySpec = serde_json::from_str(&t.2).with_context(|| format!("study {}: stored spec is not readable", t.0))?;
        Ok(StudyRow { id: t.0, title: t.1, spec, open_token: t.3, status: t.4, error: t.5, created_ms: t.6 })
    }

    /// Every study, newest first.
    pub fn studies(&self) -> Result<Vec<StudyRow>> {
        let rows = self.with(|c| {
            let mut st = c.prepare("SELECT id, title, spec, open_token, status, error, created_ms FROM studies ORDER BY id DESC")?;
            let rows = st.query_map([], Self::study_from_row)?.collect::<rusqlite::Result<Vec<_>>>()?;
            Ok(rows)
        })?;
        rows.into_iter().map(Self::to_study).collect()
    }

    pub fn study(&self, id: i64) -> Result<Option<StudyRow>> {
        let row = self.with(|c| {
            Ok(c.query_row("SELECT id, title, spec, open_token, status, error, created_ms FROM studies WHERE id = ?1", [id], Self::study_from_row).optional()?)
        })?;
        row.map(Self::to_study).transpose()
    }

    pub fn study_by_open_token(&self, token: &str) -> Result<Option<StudyRow>> {
        let row = self.with(|c| {
            Ok(c.query_row("SELECT id, title, spec, open_token, status, error, created_ms FROM studies WHERE open_token = ?1", [token], Self::study_from_row)
                .optional()?)
        })?;
        row.map(Self::to_study).transpose()
    }

    /// Set a study's status (`generating`, `ready`, `failed`) and error.
    pub fn set_status(&self, id: i64, status: &str, error: Option<&str>) -> Result<()> {
        self.with(|c| Ok(c.execute("UPDATE studies SET status = ?2, error = ?3 WHERE id = ?1", params![id, status, error]).map(|_| ())?))
    }

    /// Ids of the studies whose stimuli are still being made.
    pub fn generating(&self) -> Result<Vec<i64>> {
        self.with(|c| {
            let mut st = c.prepare("SELECT id FROM studies WHERE status = 'generating' ORDER BY id")?;
            let ids = st.query_map([], |r| r.get(0))?.collect::<rusqlite::Result<Vec<i64>>>()?;
            Ok(ids)
        })
    }

    // ---- stimuli

    pub fn stimuli(&self, study_id: i64) -> Result<Vec<StimulusRow>> {
        self.with(|c| {
            let mut st = c.prepare("SELECT id, condition, scene, path, corrupt, done FROM stimuli WHERE study_id = ?1 ORDER BY id")?;
            let rows = st
                .query_map([study_id], |r| {
                    Ok(StimulusRow {
                        id: r.get(0)?,
                        condition: r.get::<_, i64>(1)? as usize,
                        scene: r.get::<_, i64>(2)? as usize,
                        path: r.get::<_, i64>(3)? as usize,
                        corrupt: r.get(4)?,
                        done: r.get(5)?,
                    })
                })?
                .collect::<rusqlite::Result<Vec<_>>>()?;
            Ok(rows)
        })
    }

    /// Mark stimuli done (their files are already on disk).
    pub fn stimuli_done(&self, done: &[(i64, usize, u32, u32)]) -> Result<()> {
        self.with(|c| {
            let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
            for &(id, frames, w, h) in done {
                tx.execute("UPDATE stimuli SET done = 1, frames = ?2, width = ?3, height = ?4 WHERE id = ?1", params![id, frames as i64, w, h])?;
            }
            tx.commit()?;
            Ok(())
        })
    }

    /// The stimulus shown for one side of a trial: (id, frames, width, height) once made.
    pub fn stimulus_for(&self, study_id: i64, condition: usize, scene: usize, path: usize, corrupt: bool) -> Result<Option<(i64, usize, u32, u32)>> {
        self.with(|c| {
            Ok(c.query_row(
                "SELECT id, frames, width, height FROM stimuli WHERE study_id = ?1 AND condition = ?2 AND scene = ?3 AND path = ?4 AND corrupt = ?5 AND done = 1",
                params![study_id, condition as i64, scene as i64, path as i64, corrupt],
                |r| Ok((r.get(0)?, r.get::<_, i64>(1)? as usize, r.get(2)?, r.get(3)?)),
            )
            .optional()?)
        })
    }

    // ---- participants

    /// Create a participant with their trial list (drawn by `plan(spec, number, seed)`).
    pub fn create_participant(&self, study_id: i64, spec: &StudySpec, source: &str, label: &str, token: &str, csrf: &str) -> Result<ParticipantRow> {
        let seed = rand::random::<u64>() >> 1;
        let id = self.with(|c| {
            let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
            let number: i64 = tx.query_row("SELECT COALESCE(MAX(number) + 1, 0) FROM participants WHERE study_id = ?1", [study_id], |r| r.get(0))?;
            tx.execute(
                "INSERT INTO participants (study_id, number, token, csrf, seed, source, label, created_ms) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
                params![study_id, number, token, csrf, seed as i64, source, label, now_ms()],
            )?;
            let pid = tx.last_insert_rowid();
            let trials: Vec<PlannedTrial> = super::design::plan(spec, number as u64, seed);
            {
                let mut ins = tx.prepare(
                    "INSERT INTO trials (participant_id, pos, kind, scene, path, left_condition, left_corrupt, right_condition, right_corrupt) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
                )?;
                for (pos, t) in trials.iter().enumerate() {
                    ins.execute(params![
                        pid,
                        pos as i64,
                        t.kind.id(),
                        t.scene as i64,
                        t.path as i64,
                        t.left.condition as i64,
                        t.left.corrupt,
                        t.right.condition as i64,
                        t.right.corrupt
                    ])?;
                }
            }
            tx.commit()?;
            Ok(pid)
        })?;
        self.participant(id)?.context("the new participant vanished")
    }

    const PARTICIPANT_COLS: &'static str = "p.id, p.study_id, p.number, p.token, p.csrf, p.seed, p.source, p.label, p.created_ms, p.consented_ms, p.finished_ms, p.excluded, \
        (SELECT COUNT(*) FROM responses r WHERE r.participant_id = p.id), (SELECT COUNT(*) FROM trials t WHERE t.participant_id = p.id)";

    fn participant_from_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<ParticipantRow> {
        Ok(ParticipantRow {
            id: r.get(0)?,
            study_id: r.get(1)?,
            number: r.get(2)?,
            token: r.get(3)?,
            csrf: r.get(4)?,
            seed: r.get::<_, i64>(5)? as u64,
            source: r.get(6)?,
            label: r.get(7)?,
            created_ms: r.get(8)?,
            consented_ms: r.get(9)?,
            finished_ms: r.get(10)?,
            excluded: r.get(11)?,
            answered: r.get::<_, i64>(12)? as usize,
            trials: r.get::<_, i64>(13)? as usize,
        })
    }

    pub fn participant(&self, id: i64) -> Result<Option<ParticipantRow>> {
        let sql = format!("SELECT {} FROM participants p WHERE p.id = ?1", Self::PARTICIPANT_COLS);
        self.with(|c| Ok(c.query_row(&sql, [id], Self::participant_from_row).optional()?))
    }

    pub fn participant_by_token(&self, token: &str) -> Result<Option<ParticipantRow>> {
        let sql = format!("SELECT {} FROM participants p WHERE p.token = ?1", Self::PARTICIPANT_COLS);
        self.with(|c| Ok(c.query_row(&sql, [token], Self::participant_from_row).optional()?))
    }

    /// A study's participants in joining order.
    pub fn participants(&self, study_id: i64) -> Result<Vec<ParticipantRow>> {
        let sql = format!("SELECT {} FROM participants p WHERE p.study_id = ?1 ORDER BY p.number", Self::PARTICIPANT_COLS);
        self.with(|c| {
            let mut st = c.prepare(&sql)?;
            let rows = st.query_map([study_id], Self::participant_from_row)?.collect::<rusqlite::Result<Vec<_>>>()?;
            Ok(rows)
        })
    }

    /// Record consent (the first time only).
    pub fn consent(&self, participant_id: i64) -> Result<()> {
        self.with(|c| Ok(c.execute("UPDATE participants SET consented_ms = ?2 WHERE id = ?1 AND consented_ms IS NULL", params![participant_id, now_ms()]).map(|_| ())?))
    }

    pub fn set_excluded(&self, participant_id: i64, excluded: bool) -> Result<()> {
        self.with(|c| Ok(c.execute("UPDATE participants SET excluded = ?2 WHERE id = ?1", params![participant_id, excluded]).map(|_| ())?))
    }

    // ---- trials and votes

    fn trial_from_row(r: &rusqlite::Row<'_>, at: usize) -> rusqlite::Result<TrialRow> {
        let kind: String = r.get(at + 1)?;
        Ok(TrialRow {
            pos: r.get::<_, i64>(at)? as usize,
            kind: TrialKind::parse(&kind).unwrap_or(TrialKind::Pair),
            scene: r.get::<_, i64>(at + 2)? as usize,
            path: r.get::<_, i64>(at + 3)? as usize,
            left: (r.get::<_, i64>(at + 4)? as usize, r.get(at + 5)?),
            right: (r.get::<_, i64>(at + 6)? as usize, r.get(at + 7)?),
        })
    }

    /// A participant's trials in order, each with whether it is answered.
    pub fn trials(&self, participant_id: i64) -> Result<Vec<(TrialRow, bool)>> {
        self.with(|c| {
            let mut st = c.prepare(
                "SELECT t.pos, t.kind, t.scene, t.path, t.left_condition, t.left_corrupt, t.right_condition, t.right_corrupt, \
                 EXISTS (SELECT 1 FROM responses r WHERE r.participant_id = t.participant_id AND r.pos = t.pos) \
                 FROM trials t WHERE t.participant_id = ?1 ORDER BY t.pos",
            )?;
            let rows = st.query_map([participant_id], |r| Ok((Self::trial_from_row(r, 0)?, r.get::<_, bool>(8)?)))?.collect::<rusqlite::Result<Vec<_>>>()?;
            Ok(rows)
        })
    }

    /// Store a vote, exactly once per idempotency key and once per trial. Committed
    /// (and fsynced) before it returns `Recorded`.
    pub fn record_vote(&self, participant_id: i64, pos: usize, key: &str, answers: &[(String, String)], comment: &str, watch_ms: Option<i64>) -> Result<VoteOutcome> {
        self.with(|c| {
            let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
            let same_key: Option<(i64, i64)> =
                tx.query_row("SELECT id, pos FROM responses WHERE participant_id = ?1 AND idem_key = ?2", params![participant_id, key], |r| Ok((r.get(0)?, r.get(1)?))).optional()?;
            if let Some((rid, stored_pos)) = same_key {
                let mut st = tx.prepare("SELECT question, choice FROM answers WHERE response_id = ?1 ORDER BY question")?;
                let stored = st.query_map([rid], |r| Ok((r.get::<_, String>(0)?, r.get::<_, String>(1)?)))?.collect::<rusqlite::Result<Vec<_>>>()?;
                let mut given = answers.to_vec();
                given.sort();
                return Ok(if stored_pos as usize == pos && stored == given {
                    VoteOutcome::Duplicate
                } else {
                    VoteOutcome::Conflict("this idempotency key was used for a different answer".into())
                });
            }
            let answered: bool = tx.query_row("SELECT EXISTS (SELECT 1 FROM responses WHERE participant_id = ?1 AND pos = ?2)", params![participant_id, pos as i64], |r| r.get(0))?;
            if answered {
                return Ok(VoteOutcome::Conflict(format!("trial {} is answered already", pos + 1)));
            }
            let exists: bool = tx.query_row("SELECT EXISTS (SELECT 1 FROM trials WHERE participant_id = ?1 AND pos = ?2)", params![participant_id, pos as i64], |r| r.get(0))?;
            if !exists {
                return Ok(VoteOutcome::Conflict(format!("there is no trial {}", pos + 1)));
            }
            let now = now_ms();
            tx.execute(
                "INSERT INTO responses (participant_id, pos, idem_key, comment, watch_ms, created_ms) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                params![participant_id, pos as i64, key, comment, watch_ms, now],
            )?;
            let rid = tx.last_insert_rowid();
            for (q, choice) in answers {
                tx.execute("INSERT INTO answers (response_id, question, choice) VALUES (?1, ?2, ?3)", params![rid, q, choice])?;
            }
            tx.execute(
                "UPDATE participants SET finished_ms = ?2 WHERE id = ?1 AND finished_ms IS NULL AND \
                 (SELECT COUNT(*) FROM responses WHERE participant_id = ?1) >= (SELECT COUNT(*) FROM trials WHERE participant_id = ?1)",
                params![participant_id, now],
            )?;
            tx.commit()?;
            Ok(VoteOutcome::Recorded)
        })
    }

    /// Every answer of a study, in participant, trial and question order.
    pub fn votes(&self, study_id: i64) -> Result<Vec<VoteRow>> {
        self.with(|c| {
            let mut st = c.prepare(
                "SELECT t.pos, t.kind, t.scene, t.path, t.left_condition, t.left_corrupt, t.right_condition, t.right_corrupt, \
                 r.id, p.id, p.number, p.excluded, a.question, a.choice, r.comment, r.watch_ms, r.created_ms, r.idem_key, p.seed \
                 FROM responses r JOIN participants p ON p.id = r.participant_id \
                 JOIN trials t ON t.participant_id = r.participant_id AND t.pos = r.pos \
                 JOIN answers a ON a.response_id = r.id \
                 WHERE p.study_id = ?1 ORDER BY p.number, t.pos, a.question",
            )?;
            let rows = st
                .query_map([study_id], |r| {
                    Ok(VoteRow {
                        trial: Self::trial_from_row(r, 0)?,
                        response_id: r.get(8)?,
                        participant_id: r.get(9)?,
                        participant_number: r.get(10)?,
                        excluded: r.get(11)?,
                        question: r.get(12)?,
                        choice: r.get(13)?,
                        comment: r.get(14)?,
                        watch_ms: r.get(15)?,
                        created_ms: r.get(16)?,
                        idem_key: r.get(17)?,
                        participant_seed: r.get::<_, i64>(18)? as u64,
                    })
                })?
                .collect::<rusqlite::Result<Vec<_>>>()?;
            Ok(rows)
        })
    }
}

fn migrate(conn: &mut Connection) -> Result<()> {
    let version: i64 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
    if version > SCHEMA_VERSION {
        bail!("the database has schema version {version}; this build knows up to {SCHEMA_VERSION} (use a newer drivingworld)");
    }
    for (i, sql) in MIGRATIONS.iter().enumerate().skip(version as usize) {
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        tx.execute_batch(sql).with_context(|| format!("migration {} -> {}", i, i + 1))?;
        tx.pragma_update(None, "user_version", (i + 1) as i64)?;
        tx.commit()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn migrations_run_once_and_set_the_version() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.sqlite");
        let db = Db::open(&p).unwrap();
        assert_eq!(db.schema_version().unwrap(), SCHEMA_VERSION);
        drop(db);
        let db = Db::open(&p).unwrap();
        assert_eq!(db.schema_version().unwrap(), SCHEMA_VERSION);
        drop(db);
        let c = Connection::open(&p).unwrap();
        c.pragma_update(None, "user_version", 99).unwrap();
        drop(c);
        assert!(Db::open(&p).is_err(), "a newer schema is refused");
    }
}
