//! From stored votes to what the results page, the figures and the exports show: catch
//! trial checks per participant, per question and condition pair win/tie/loss rates with
//! Wilson intervals (overall and per path type), and Bradley-Terry strengths with
//! participant-bootstrap intervals. Excluded participants are left out of every number
//! (but stay in the raw export, marked).

use super::db::{ParticipantRow, StudyRow, VoteRow};
use super::design::{PathKind, Question, TrialKind};
use super::stats::{bootstrap_bradley_terry, sign_test, wilson, zero_matrix, Interval, WinMatrix, Z95};
use serde::Serialize;
use std::collections::BTreeMap;

/// Bootstrap replicates and the fixed seed of the results (recorded in the summary).
pub const BOOTSTRAP_SAMPLES: usize = 1000;
pub const BOOTSTRAP_SEED: u64 = 20_241_007;

/// One participant's catch trials.
#[derive(Debug, Clone, Serialize)]
pub struct CatchCheck {
    pub participant: i64,
    pub participant_id: i64,
    pub excluded: bool,
    /// Catch trials answered and failed.
    pub answered: usize,
    pub failed: usize,
    /// The failed ones: `trial <n> (<kind>)`.
    pub failures: Vec<String>,
}

impl CatchCheck {
    pub fn flagged(&self) -> bool {
        self.failed > 0
    }
}

/// Votes on one condition pair (a < b) for one question.
#[derive(Debug, Clone, Serialize)]
pub struct PairResult {
    pub a: usize,
    pub b: usize,
    pub a_label: String,
    pub b_label: String,
    pub n: u64,
    pub a_wins: u64,
    pub ties: u64,
    pub b_wins: u64,
    /// `a_wins / n`, `ties / n`, `b_wins / n` with 95% Wilson intervals (None when n = 0).
    pub a_rate: Option<Interval>,
    pub tie_rate: Option<Interval>,
    pub b_rate: Option<Interval>,
    /// `a_wins / (a_wins + b_wins)`: a's share of the decided votes.
    pub a_share_decided: Option<Interval>,
    /// Two-sided exact sign test of a_wins against b_wins.
    pub sign_test_p: f64,
}

/// A condition's Bradley-Terry strength.
#[derive(Debug, Clone, Serialize)]
pub struct Strength {
    pub condition: usize,
    pub label: String,
    /// Normalised to sum to 1 over the conditions, with its bootstrap 95% interval.
    pub strength: f64,
    pub lo: f64,
    pub hi: f64,
}

/// The pairs of one path type.
#[derive(Debug, Clone, Serialize)]
pub struct PathBreakdown {
    pub path_type: String,
    pub pairs: Vec<PairResult>,
}

/// Everything about one question.
#[derive(Debug, Clone, Serialize)]
pub struct QuestionResult {
    pub id: String,
    pub text: String,
    pub pairs: Vec<PairResult>,
    pub strengths: Vec<Strength>,
    pub by_path: Vec<PathBreakdown>,
}

/// Participant counts.
#[derive(Debug, Clone, Serialize)]
pub struct Counts {
    pub participants: usize,
    pub consented: usize,
    pub finished: usize,
    pub flagged: usize,
    pub excluded: usize,
    /// Participants whose votes count.
    pub included: usize,
    /// Comparison votes (trials x questions) that count.
    pub votes: usize,
}

/// How the intervals were computed.
#[derive(Debug, Clone, Serialize)]
pub struct Method {
    pub interval: &'static str,
    pub ties: &'static str,
    pub bradley_terry: &'static str,
    pub bootstrap_unit: &'static str,
    pub bootstrap_samples: usize,
    pub bootstrap_seed: u64,
    pub level: f64,
}

/// The results of a study.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub study: i64,
    pub title: String,
    /// The study seed (item order, stimuli sampling seeds, corruption).
    pub seed: u64,
    pub conditions: Vec<String>,
    pub counts: Counts,
    pub method: Method,
    pub questions: Vec<QuestionResult>,
    pub catch: Vec<CatchCheck>,
}

/// One trial's answers, grouped from the per-question rows.
struct Response<'a> {
    rows: Vec<&'a VoteRow>,
}

/// Group answer rows by response (rows come ordered by participant and trial).
fn responses(votes: &[VoteRow]) -> Vec<Response<'_>> {
    let mut out: Vec<Response<'_>> = Vec::new();
    for v in votes {
        match out.last_mut() {
            Some(r) if r.rows[0].response_id == v.response_id => r.rows.push(v),
            _ => out.push(Response { rows: vec![v] }),
        }
    }
    out
}

/// Whether a catch trial was passed: the same clip twice must be a tie on every
/// question; a corrupted copy must never be preferred.
pub fn catch_passed(kind: TrialKind, left_corrupt: bool, right_corrupt: bool, choices: &[&str]) -> bool {
    match kind {
        TrialKind::CatchIdentical => choices.iter().all(|c| *c == "tie"),
        TrialKind::CatchCorrupt => {
            let bad = if left_corrupt { "left" } else if right_corrupt { "right" } else { return true };
            !choices.contains(&bad)
        }
        TrialKind::Pair => true,
    }
}

/// The catch checks of every participant who answered a catch trial.
pub fn catch_checks(participants: &[ParticipantRow], votes: &[VoteRow]) -> Vec<CatchCheck> {
    let mut by: BTreeMap<i64, CatchCheck> = participants
        .iter()
        .map(|p| (p.id, CatchCheck { participant: p.number, participant_id: p.id, excluded: p.excluded, answered: 0, failed: 0, failures: Vec::new() }))
        .collect();
    for r in responses(votes) {
        let t = r.rows[0].trial;
        if t.kind == TrialKind::Pair {
            continue;
        }
        let choices: Vec<&str> = r.rows.iter().map(|v| v.choice.as_str()).collect();
        let Some(c) = by.get_mut(&r.rows[0].participant_id) else { continue };
        c.answered += 1;
        if !catch_passed(t.kind, t.left.1, t.right.1, &choices) {
            c.failed += 1;
            c.failures.push(format!("trial {} ({})", t.pos + 1, if t.kind == TrialKind::CatchIdentical { "identical pair" } else { "corrupted clip" }));
        }
    }
    by.into_values().filter(|c| c.answered > 0).collect()
}

fn pair_result(a: usize, b: usize, labels: &[String], a_wins: u64, ties: u64, b_wins: u64) -> PairResult {
    let n = a_wins + ties + b_wins;
    PairResult {
        a,
        b,
        a_label: labels[a].clone(),
        b_label: labels[b].clone(),
        n,
        a_wins,
        ties,
        b_wins,
        a_rate: wilson(a_wins, n, Z95),
        tie_rate: wilson(ties, n, Z95),
        b_rate: wilson(b_wins, n, Z95),
        a_share_decided: wilson(a_wins, a_wins + b_wins, Z95),
        sign_test_p: sign_test(a_wins, b_wins),
    }
}

/// Analyse a study's votes.
pub fn summarise(study: &StudyRow, participants: &[ParticipantRow], votes: &[VoteRow], bootstrap_samples: usize) -> Summary {
    let spec = &study.spec;
    let m = spec.conditions.len();
    let labels: Vec<String> = spec.conditions.iter().map(|c| c.label.clone()).collect();
    let catch = catch_checks(participants, votes);
    let all = responses(votes);
    let pairs: Vec<&Response<'_>> = all.iter().filter(|r| r.rows[0].trial.kind == TrialKind::Pair && !r.rows[0].excluded).collect();
    let path_types: Vec<&'static str> = {
        let mut v: Vec<&'static str> = Vec::new();
        for p in &spec.paths {
            if !v.contains(&p.path_type()) {
                v.push(p.path_type());
            }
        }
        v
    };
    let questions = spec
        .questions
        .iter()
        .map(|q| question_result(q, &pairs, &labels, m, &path_types, &spec.paths, bootstrap_samples))
        .collect();
    Summary {
        study: study.id,
        title: study.title.clone(),
        seed: spec.seed(),
        conditions: labels,
        counts: Counts {
            participants: participants.len(),
            consented: participants.iter().filter(|p| p.consented_ms.is_some()).count(),
            finished: participants.iter().filter(|p| p.finished_ms.is_some()).count(),
            flagged: catch.iter().filter(|c| c.flagged()).count(),
            excluded: participants.iter().filter(|p| p.excluded).count(),
            included: participants.iter().filter(|p| !p.excluded && p.answered > 0).count(),
            votes: pairs.iter().map(|r| r.rows.len()).sum(),
        },
        method: Method {
            interval: "Wilson score, 95%",
            ties: "win rates count ties in n (a + tie + b = 1); Bradley-Terry counts a tie as half a win each",
            bradley_terry: "MM algorithm (Hunter 2004), prior of 0.1 wins each way per pair, strengths sum to 1",
            bootstrap_unit: "participant",
            bootstrap_samples,
            bootstrap_seed: BOOTSTRAP_SEED,
            level: 0.95,
        },
        questions,
        catch,
    }
}

/// Conditions a < b and a path type (None: all paths).
type PairKey<'a> = (usize, usize, Option<&'a str>);
/// A wins, ties, b wins.
type Tally = (u64, u64, u64);

fn question_result(q: &Question, pairs: &[&Response<'_>], labels: &[String], m: usize, path_types: &[&'static str], paths: &[PathKind], samples: usize) -> QuestionResult {
    // counts[(a, b, path type or None)] = (a wins, ties, b wins), a < b.
    let mut counts: BTreeMap<PairKey<'_>, Tally> = BTreeMap::new();
    let mut units: BTreeMap<i64, WinMatrix> = BTreeMap::new();
    for r in pairs {
        let Some(v) = r.rows.iter().find(|v| v.question == q.id) else { continue };
        let t = v.trial;
        let (l, rr) = (t.left.0, t.right.0);
        if l == rr || l >= m || rr >= m {
            continue;
        }
        let (a, b) = (l.min(rr), l.max(rr));
        let winner = match v.choice.as_str() {
            "left" => Some(l),
            "right" => Some(rr),
            _ => None,
        };
        let ptype = paths.get(t.path).map(|p| p.path_type());
        for key in [(a, b, None), (a, b, ptype)] {
            let e = counts.entry(key).or_default();
            match winner {
                Some(w) if w == a => e.0 += 1,
                Some(_) => e.2 += 1,
                None => e.1 += 1,
            }
        }
        let w = units.entry(v.participant_id).or_insert_with(|| zero_matrix(m));
        match winner {
            Some(x) => w[x][if x == a { b } else { a }] += 1.0,
            None => {
                w[a][b] += 0.5;
                w[b][a] += 0.5;
            }
        }
    }
    let all_pairs: Vec<(usize, usize)> = (0..m).flat_map(|a| (a + 1..m).map(move |b| (a, b))).collect();
    let get = |a: usize, b: usize, pt: Option<&str>| {
        let (x, t, y) = counts.get(&(a, b, pt)).copied().unwrap_or_default();
        pair_result(a, b, labels, x, t, y)
    };
    let units: Vec<WinMatrix> = units.into_values().collect();
    let strengths = bootstrap_bradley_terry(&units, m, samples, BOOTSTRAP_SEED, 0.95)
        .into_iter()
        .enumerate()
        .map(|(i, iv)| Strength { condition: i, label: labels[i].clone(), strength: iv.p, lo: iv.lo, hi: iv.hi })
        .collect();
    QuestionResult {
        id: q.id.clone(),
        text: q.text.clone(),
        pairs: all_pairs.iter().map(|&(a, b)| get(a, b, None)).collect(),
        strengths,
        by_path: path_types.iter().map(|pt| PathBreakdown { path_type: pt.to_string(), pairs: all_pairs.iter().map(|&(a, b)| get(a, b, Some(pt))).collect() }).collect(),
    }
}

// ---- exports

/// A CSV field: quoted when needed; text a person typed that a spreadsheet would run
/// as a formula (`=`, `+`, `-`, `@` first) gets a leading apostrophe.
fn csv_text(s: &str) -> String {
    let s = if s.starts_with(['=', '+', '-', '@', '\t', '\r']) { format!("'{s}") } else { s.to_string() };
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s
    }
}

fn num(x: Option<f64>) -> String {
    x.map_or(String::new(), |v| format!("{v:.6}"))
}

/// The preferred condition of one answer (its label), or `tie`.
fn preferred(v: &VoteRow, labels: &[String]) -> String {
    let side = match v.choice.as_str() {
        "left" => v.trial.left,
        "right" => v.trial.right,
        _ => return "tie".into(),
    };
    let l = labels.get(side.0).cloned().unwrap_or_default();
    if side.1 {
        format!("{l} (corrupted)")
    } else {
        l
    }
}

/// One answer as the raw export has it.
#[derive(Debug, Serialize)]
pub struct RawVote {
    pub participant: i64,
    pub participant_excluded: bool,
    pub participant_flagged: bool,
    pub trial: usize,
    pub trial_kind: &'static str,
    pub scene: String,
    pub path: String,
    pub path_type: String,
    pub left_condition: String,
    pub left_corrupted: bool,
    pub right_condition: String,
    pub right_corrupted: bool,
    pub question: String,
    pub choice: String,
    pub preferred: String,
    pub submitted_ms: i64,
    pub watch_ms: Option<i64>,
    pub comment: String,
    pub idempotency_key: String,
    pub participant_seed: u64,
}

/// Every answer, with labels resolved (what votes.csv and votes.json hold).
pub fn raw_votes(study: &StudyRow, catch: &[CatchCheck], votes: &[VoteRow]) -> Vec<RawVote> {
    let spec = &study.spec;
    let labels: Vec<String> = spec.conditions.iter().map(|c| c.label.clone()).collect();
    let flagged: std::collections::HashSet<i64> = catch.iter().filter(|c| c.flagged()).map(|c| c.participant_id).collect();
    votes
        .iter()
        .map(|v| {
            let t = v.trial;
            let path = spec.paths.get(t.path).copied();
            RawVote {
                participant: v.participant_number,
                participant_excluded: v.excluded,
                participant_flagged: flagged.contains(&v.participant_id),
                trial: t.pos + 1,
                trial_kind: t.kind.id(),
                scene: spec.scenes.get(t.scene).cloned().unwrap_or_default(),
                path: path.map_or("", |p| p.id()).to_string(),
                path_type: path.map_or("", |p| p.path_type()).to_string(),
                left_condition: labels.get(t.left.0).cloned().unwrap_or_default(),
                left_corrupted: t.left.1,
                right_condition: labels.get(t.right.0).cloned().unwrap_or_default(),
                right_corrupted: t.right.1,
                question: v.question.clone(),
                choice: v.choice.clone(),
                preferred: preferred(v, &labels),
                submitted_ms: v.created_ms,
                watch_ms: v.watch_ms,
                comment: v.comment.clone(),
                idempotency_key: v.idem_key.clone(),
                participant_seed: v.participant_seed,
            }
        })
        .collect()
}

/// votes.csv
pub fn votes_csv(rows: &[RawVote]) -> String {
    let mut out = String::from("participant,participant_excluded,participant_flagged,trial,trial_kind,scene,path,path_type,left_condition,left_corrupted,right_condition,right_corrupted,question,choice,preferred,submitted_ms,watch_ms,comment,idempotency_key,participant_seed\n");
    for r in rows {
        let cols = [
            r.participant.to_string(),
            r.participant_excluded.to_string(),
            r.participant_flagged.to_string(),
            r.trial.to_string(),
            r.trial_kind.to_string(),
            csv_text(&r.scene),
            r.path.clone(),
            csv_text(&r.path_type),
            csv_text(&r.left_condition),
            r.left_corrupted.to_string(),
            csv_text(&r.right_condition),
            r.right_corrupted.to_string(),
            csv_text(&r.question),
            r.choice.clone(),
            csv_text(&r.preferred),
            r.submitted_ms.to_string(),
            r.watch_ms.map_or(String::new(), |w| w.to_string()),
            csv_text(&r.comment),
            csv_text(&r.idempotency_key),
            r.participant_seed.to_string(),
        ];
        out.push_str(&cols.join(","));
        out.push('\n');
    }
    out
}

/// summary.csv: one row per question, scope (all or a path type) and pair, then one per
/// question and condition with its Bradley-Terry strength.
pub fn summary_csv(s: &Summary) -> String {
    let mut out = String::from("kind,question,scope,condition_a,condition_b,n,a_wins,ties,b_wins,a_rate,a_lo,a_hi,tie_rate,tie_lo,tie_hi,b_rate,b_lo,b_hi,a_share_decided,sign_test_p,strength,strength_lo,strength_hi\n");
    let iv = |x: &Option<Interval>| [num(x.map(|i| i.p)), num(x.map(|i| i.lo)), num(x.map(|i| i.hi))];
    for q in &s.questions {
        let scopes = std::iter::once(("all".to_string(), &q.pairs)).chain(q.by_path.iter().map(|b| (b.path_type.clone(), &b.pairs)));
        for (scope, pairs) in scopes {
            for p in pairs {
                let mut cols = vec!["pair".to_string(), csv_text(&q.id), csv_text(&scope), csv_text(&p.a_label), csv_text(&p.b_label), p.n.to_string(), p.a_wins.to_string(), p.ties.to_string(), p.b_wins.to_string()];
                cols.extend(iv(&p.a_rate));
                cols.extend(iv(&p.tie_rate));
                cols.extend(iv(&p.b_rate));
                cols.push(num(p.a_share_decided.map(|i| i.p)));
                cols.push(format!("{:.6}", p.sign_test_p));
                cols.extend([String::new(), String::new(), String::new()]);
                out.push_str(&cols.join(","));
                out.push('\n');
            }
        }
        for st in &q.strengths {
            let mut cols = vec!["bradley_terry".to_string(), csv_text(&q.id), "all".into(), csv_text(&st.label)];
            cols.extend(std::iter::repeat_n(String::new(), 16));
            cols.extend([format!("{:.6}", st.strength), format!("{:.6}", st.lo), format!("{:.6}", st.hi)]);
            out.push_str(&cols.join(","));
            out.push('\n');
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_fields_are_quoted_and_defused() {
        assert_eq!(csv_text("plain"), "plain");
        assert_eq!(csv_text("a,b"), "\"a,b\"");
        assert_eq!(csv_text("say \"hi\"\nbye"), "\"say \"\"hi\"\"\nbye\"");
        assert_eq!(csv_text("=HYPERLINK(1)"), "'=HYPERLINK(1)");
    }

    #[test]
    fn catch_rules() {
        assert!(catch_passed(TrialKind::CatchIdentical, false, false, &["tie", "tie"]));
        assert!(!catch_passed(TrialKind::CatchIdentical, false, false, &["tie", "left"]));
        assert!(catch_passed(TrialKind::CatchCorrupt, true, false, &["right", "tie"]));
        assert!(!catch_passed(TrialKind::CatchCorrupt, true, false, &["right", "left"]));
        assert!(!catch_passed(TrialKind::CatchCorrupt, false, true, &["right"]));
    }
}
