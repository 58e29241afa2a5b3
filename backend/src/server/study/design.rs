//! What a study is: its conditions (a generator id, a label, optional sampling and a
//! post-processing degradation), scenes, path presets, questions and trial counts; how
//! an admin's form becomes one; and how each participant's trial list is drawn
//! (balanced over participants, order and sides randomised from a recorded seed).

use super::super::generator::{GeneratorInfo, Sampling};
use super::super::protocol::EgoPoint;
use super::super::scenes::SceneId;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Most conditions, scenes, paths and questions one study may have.
pub const MAX_CONDITIONS: usize = 8;
pub const MAX_SCENES: usize = 32;
pub const MAX_QUESTIONS: usize = 6;
/// Most future frames of a clip (60 = 6 s).
pub const MAX_FRAMES: usize = 60;
/// Most trials one participant is given (catch trials included).
pub const MAX_TRIALS: usize = 200;

/// One arm of the comparison: a generator of this server plus how it is run.
/// New model variants (w/o BA, w/o RMS, a GPT-2 baseline) are generators with their own
/// id; a condition names one, so they plug in without changes here.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Condition {
    /// Generator id (`ground-truth`, `tiny`, `drivingworld`, ...).
    pub generator: String,
    /// What the admin pages and exports call it (never shown to participants);
    /// default: the generator id.
    #[serde(default)]
    pub label: String,
    /// Gaussian noise (standard deviation, 0-255 scale) added to the generated frames:
    /// a known degradation for pilot runs and sanity checks. 0 = none.
    #[serde(default)]
    pub noise: f64,
    /// Sampler settings for stochastic generators (default: the generator's).
    #[serde(default)]
    pub sampling: Option<Sampling>,
    /// Sampling seed (default: derived from the study seed).
    #[serde(default)]
    pub seed: Option<u64>,
}

/// A question asked of every pair; answers are `left`, `right` or `tie`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Question {
    /// Short stable id used in exports (`quality`).
    pub id: String,
    /// What the participant reads.
    pub text: String,
}

/// The path presets a clip can follow, in the ego frame of the last context frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PathKind {
    Straight,
    CurveLeft,
    CurveRight,
    LaneLeft,
    LaneRight,
    /// What the recorded drive did after the context.
    Recorded,
}

impl PathKind {
    pub const ALL: [PathKind; 6] = [PathKind::Straight, PathKind::CurveLeft, PathKind::CurveRight, PathKind::LaneLeft, PathKind::LaneRight, PathKind::Recorded];

    /// The id used in forms and exports (`curve-left`).
    pub fn id(self) -> &'static str {
        match self {
            PathKind::Straight => "straight",
            PathKind::CurveLeft => "curve-left",
            PathKind::CurveRight => "curve-right",
            PathKind::LaneLeft => "lane-left",
            PathKind::LaneRight => "lane-right",
            PathKind::Recorded => "recorded",
        }
    }

    pub fn parse(s: &str) -> Option<PathKind> {
        PathKind::ALL.into_iter().find(|p| p.id() == s.trim())
    }

    /// The breakdown the results page groups by.
    pub fn path_type(self) -> &'static str {
        match self {
            PathKind::Straight => "straight",
            PathKind::CurveLeft | PathKind::CurveRight => "curve",
            PathKind::LaneLeft | PathKind::LaneRight => "lane change",
            PathKind::Recorded => "recorded drive",
        }
    }

    pub fn label(self) -> &'static str {
        match self {
            PathKind::Straight => "Straight",
            PathKind::CurveLeft => "Curve left",
            PathKind::CurveRight => "Curve right",
            PathKind::LaneLeft => "Lane change left",
            PathKind::LaneRight => "Lane change right",
            PathKind::Recorded => "Recorded drive",
        }
    }

    /// One ego-frame point per future frame (10 Hz) at `speed` m/s; the same shapes as
    /// the explorer's presets (frontend/js/paths.js): a 0.25 rad/s yaw rate for curves,
    /// a 3.5 m lane change over 3 s. `recorded` is the drive after the context.
    pub fn points(self, speed: f64, frames: usize, fps: f64, recorded: &[EgoPoint]) -> Vec<EgoPoint> {
        if self == PathKind::Recorded {
            return recorded.iter().take(frames).map(|p| EgoPoint { x: p.x, y: p.y, yaw: None }).collect();
        }
        const YAW_RATE: f64 = 0.25;
        let smoothstep = |t: f64| if t <= 0.0 { 0.0 } else if t >= 1.0 { 1.0 } else { t * t * (3.0 - 2.0 * t) };
        (1..=frames)
            .map(|k| {
                let t = k as f64 / fps;
                let (x, y) = match self {
                    PathKind::CurveLeft | PathKind::CurveRight => {
                        let side = if self == PathKind::CurveLeft { 1.0 } else { -1.0 };
                        ((speed / YAW_RATE) * (YAW_RATE * t).sin(), side * (speed / YAW_RATE) * (1.0 - (YAW_RATE * t).cos()))
                    }
                    PathKind::LaneLeft => (speed * t, 3.5 * smoothstep(t / 3.0)),
                    PathKind::LaneRight => (speed * t, -3.5 * smoothstep(t / 3.0)),
                    _ => (speed * t, 0.0),
                };
                EgoPoint { x, y, yaw: None }
            })
            .collect()
    }
}

/// Everything an admin sets up; stored as JSON with the study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudySpec {
    /// Shown to participants (keep condition names out of it).
    pub title: String,
    /// Shown on the consent page and above the trials.
    #[serde(default)]
    pub instructions: String,
    /// What participants agree to before they start.
    #[serde(default = "default_consent")]
    pub consent: String,
    pub conditions: Vec<Condition>,
    /// Scene ids with a bundled world (`w3-c0`, or `d-*` clips that have a world seed).
    pub scenes: Vec<String>,
    pub paths: Vec<PathKind>,
    /// Future frames per clip.
    #[serde(default = "default_frames")]
    pub frames: usize,
    /// Context frames each generator is conditioned on; they open every clip.
    #[serde(default = "default_context")]
    pub context_frames: usize,
    #[serde(default = "default_questions")]
    pub questions: Vec<Question>,
    /// Comparisons per participant, catch trials not counted (default: every
    /// condition pair on every scene and path once).
    #[serde(default)]
    pub trials_per_participant: Option<usize>,
    /// Catch trials showing the same clip on both sides (expected answer: tie).
    #[serde(default = "one")]
    pub catch_identical: usize,
    /// Catch trials pairing a clip with an obviously corrupted copy of it.
    #[serde(default = "one")]
    pub catch_corrupt: usize,
    /// Whether an open link (anyone with it may join, after the consent page) exists.
    #[serde(default = "yes")]
    pub open_link: bool,
    /// Seed of the item order, stimuli sampling and corruption (default: random, recorded).
    #[serde(default)]
    pub seed: Option<u64>,
    /// Shown when a participant finishes (e.g. a crowd-sourcing completion code).
    #[serde(default)]
    pub completion_code: String,
}

/// What participants agree to unless the admin writes otherwise.
pub fn default_consent() -> String {
    "You will watch pairs of short driving videos and say which one is better. It takes about 10 minutes. Your answers are stored without your name and used for research only. You can stop at any time.".into()
}
fn default_frames() -> usize {
    30
}
fn default_context() -> usize {
    10
}
fn one() -> usize {
    1
}
fn yes() -> bool {
    true
}

/// The three default questions.
pub fn default_questions() -> Vec<Question> {
    vec![
        Question { id: "quality".into(), text: "Which video has the better visual quality (sharp, realistic frames)?".into() },
        Question { id: "consistency".into(), text: "Which video is more consistent over time (no flicker; cars, lanes and buildings keep their shape)?".into() },
        Question { id: "path".into(), text: "Which video follows the path drawn on the map more closely?".into() },
    ]
}

impl StudySpec {
    /// Check the spec against this server's generators and fill defaults (labels, seed).
    /// Errors are sentences an admin can act on.
    pub fn validate(&mut self, generators: &[GeneratorInfo]) -> Result<(), String> {
        self.title = self.title.trim().to_string();
        if self.title.is_empty() || self.title.chars().count() > 200 {
            return Err("the title must be 1-200 characters".into());
        }
        if self.instructions.chars().count() > 5000 || self.consent.chars().count() > 5000 || self.completion_code.chars().count() > 200 {
            return Err("instructions and consent text are at most 5000 characters, the completion code 200".into());
        }
        if self.conditions.len() < 2 || self.conditions.len() > MAX_CONDITIONS {
            return Err(format!("give 2 to {MAX_CONDITIONS} conditions (got {})", self.conditions.len()));
        }
        for (i, c) in self.conditions.iter_mut().enumerate() {
            let Some(info) = generators.iter().find(|g| g.id == c.generator) else {
                let known: Vec<&str> = generators.iter().map(|g| g.id.as_str()).collect();
                return Err(format!("condition {}: no generator `{}` on this server (it has: {})", i + 1, c.generator, known.join(", ")));
            };
            c.label = c.label.trim().to_string();
            if c.label.is_empty() {
                c.label = c.generator.clone();
            }
            if c.label.chars().count() > 80 {
                return Err(format!("condition {}: labels are at most 80 characters", i + 1));
            }
            if !(c.noise.is_finite() && (0.0..=128.0).contains(&c.noise)) {
                return Err(format!("condition {}: noise must be in 0..=128", i + 1));
            }
            if let Some(sm) = &c.sampling {
                if let Some(e) = dw_worldmodel::guidance_error(sm.guidance) {
                    return Err(format!("condition {}: {e}", i + 1));
                }
            }
            if self.context_frames < info.context.min || self.context_frames > info.context.max {
                return Err(format!("context frames must be in {}..={} for {}", info.context.min, info.context.max, info.id));
            }
            if self.frames > info.max_frames {
                return Err(format!("{} makes at most {} frames", info.id, info.max_frames));
            }
            if self.paths.len() > info.max_branches {
                return Err(format!("{} renders at most {} paths at once", info.id, info.max_branches));
            }
        }
        for (i, c) in self.conditions.iter().enumerate() {
            if self.conditions[..i].iter().any(|d| d.label == c.label) {
                return Err(format!("two conditions are labelled `{}`: labels must differ", c.label));
            }
            if self.conditions[..i].iter().any(|d| d.generator == c.generator && d.noise == c.noise && d.sampling == c.sampling && d.seed == c.seed) {
                return Err(format!("conditions `{}` and an earlier one are the same setting", c.label));
            }
        }
        self.scenes = self.scenes.iter().map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect();
        if self.scenes.is_empty() || self.scenes.len() > MAX_SCENES {
            return Err(format!("give 1 to {MAX_SCENES} scenes"));
        }
        for (i, s) in self.scenes.iter().enumerate() {
            SceneId::parse(s).map_err(|e| e.to_string())?;
            if self.scenes[..i].contains(s) {
                return Err(format!("scene {s} is listed twice"));
            }
        }
        if self.paths.is_empty() {
            return Err("pick at least one path".into());
        }
        let mut seen = Vec::new();
        self.paths.retain(|p| {
            let new = !seen.contains(p);
            seen.push(*p);
            new
        });
        if self.frames == 0 || self.frames > MAX_FRAMES {
            return Err(format!("clips have 1 to {MAX_FRAMES} future frames"));
        }
        if self.questions.is_empty() || self.questions.len() > MAX_QUESTIONS {
            return Err(format!("ask 1 to {MAX_QUESTIONS} questions"));
        }
        for (i, q) in self.questions.iter_mut().enumerate() {
            q.id = q.id.trim().to_string();
            q.text = q.text.trim().to_string();
            let ok_id = !q.id.is_empty() && q.id.len() <= 32 && q.id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
            if !ok_id {
                return Err(format!("question {}: ids are 1-32 letters, digits, - or _", i + 1));
            }
            if q.text.is_empty() || q.text.chars().count() > 300 {
                return Err(format!("question {}: the text must be 1-300 characters", i + 1));
            }
        }
        for (i, q) in self.questions.iter().enumerate() {
            if self.questions[..i].iter().any(|p| p.id == q.id) {
                return Err(format!("two questions have the id `{}`", q.id));
            }
        }
        let items = self.items().len();
        let per = self.trials_per_participant.unwrap_or(items);
        if per == 0 || per + self.catch_identical + self.catch_corrupt > MAX_TRIALS {
            return Err(format!("each participant gets 1 to {MAX_TRIALS} trials, catch trials included"));
        }
        self.trials_per_participant = Some(per);
        if self.seed.is_none() {
            self.seed = Some(rand::rng().random::<u64>() >> 1);
        }
        Ok(())
    }

    /// The study seed (set by `validate`).
    pub fn seed(&self) -> u64 {
        self.seed.unwrap_or(0)
    }

    /// Every comparison one could show: each condition pair on each scene and path.
    pub fn items(&self) -> Vec<Item> {
        let n = self.conditions.len();
        let mut out = Vec::new();
        for a in 0..n {
            for b in a + 1..n {
                for scene in 0..self.scenes.len() {
                    for path in 0..self.paths.len() {
                        out.push(Item { a, b, scene, path });
                    }
                }
            }
        }
        out
    }
}

/// One comparison: conditions `a < b` on scene and path (indices into the spec).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Item {
    pub a: usize,
    pub b: usize,
    pub scene: usize,
    pub path: usize,
}

/// What a trial is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrialKind {
    /// Two conditions: the data.
    Pair,
    /// The same clip twice; an attentive participant answers tie.
    CatchIdentical,
    /// A clip and a corrupted copy; an attentive participant never prefers the copy.
    CatchCorrupt,
}

impl TrialKind {
    pub fn id(self) -> &'static str {
        match self {
            TrialKind::Pair => "pair",
            TrialKind::CatchIdentical => "catch_identical",
            TrialKind::CatchCorrupt => "catch_corrupt",
        }
    }

    pub fn parse(s: &str) -> Option<TrialKind> {
        [TrialKind::Pair, TrialKind::CatchIdentical, TrialKind::CatchCorrupt].into_iter().find(|k| k.id() == s)
    }
}

/// One side of a trial: which clip (condition, scene, path) and whether it is the corrupted copy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Side {
    pub condition: usize,
    pub corrupt: bool,
}

/// A trial as drawn for a participant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlannedTrial {
    pub kind: TrialKind,
    pub scene: usize,
    pub path: usize,
    pub left: Side,
    pub right: Side,
}

/// The trials of the participant who is number `index` (0-based, in joining order) of
/// the study, drawn with `participant_seed`:
/// - comparisons: a window of `trials_per_participant` items of one study-wide shuffled
///   list, starting where the previous participant's ended, so items are covered evenly
///   over participants (every item once per `items / per` participants);
/// - catch trials on random items, at random places but never first;
/// - each trial's left/right order is a coin flip; the order of trials is shuffled.
pub fn plan(spec: &StudySpec, index: u64, participant_seed: u64) -> Vec<PlannedTrial> {
    let mut items = spec.items();
    let mut study_rng = ChaCha8Rng::seed_from_u64(spec.seed());
    items.shuffle(&mut study_rng);
    let n = items.len();
    let per = spec.trials_per_participant.unwrap_or(n).max(1);
    let mut rng = ChaCha8Rng::seed_from_u64(participant_seed);
    let start = ((index as usize) * per) % n;
    let mut trials: Vec<PlannedTrial> = (0..per)
        .map(|i| {
            let it = items[(start + i) % n];
            let (first, second) = if rng.random::<bool>() { (it.a, it.b) } else { (it.b, it.a) };
            PlannedTrial { kind: TrialKind::Pair, scene: it.scene, path: it.path, left: Side { condition: first, corrupt: false }, right: Side { condition: second, corrupt: false } }
        })
        .collect();
    trials.shuffle(&mut rng);
    let catches = std::iter::repeat_n(TrialKind::CatchIdentical, spec.catch_identical).chain(std::iter::repeat_n(TrialKind::CatchCorrupt, spec.catch_corrupt));
    for kind in catches.collect::<Vec<_>>() {
        let condition = rng.random_range(0..spec.conditions.len());
        let scene = rng.random_range(0..spec.scenes.len());
        let path = rng.random_range(0..spec.paths.len());
        let clean = Side { condition, corrupt: false };
        let other = Side { condition, corrupt: kind == TrialKind::CatchCorrupt };
        let (left, right) = if rng.random::<bool>() { (clean, other) } else { (other, clean) };
        let at = rng.random_range(1..=trials.len());
        trials.insert(at, PlannedTrial { kind, scene, path, left, right });
    }
    trials
}

/// Parse one condition line of the admin form: `Label = generator key=value ...` with
/// keys `noise`, `temperature`, `top_k`, `top_p`, `guidance`, `seed`; the label part is optional.
pub fn parse_condition_line(line: &str) -> Result<Condition, String> {
    // The label ends at an `=` with a space beside it (`GT + noise = ground-truth`), or at
    // an `=` inside the first word (`GT=ground-truth`); options (`noise=3`) come later.
    let spaced = line.char_indices().find(|&(i, c)| c == '=' && (line[..i].ends_with(char::is_whitespace) || line[i + 1..].starts_with(char::is_whitespace)));
    let first_word = line.split_whitespace().next().unwrap_or("");
    let (label, rest) = match spaced {
        Some((i, _)) => (line[..i].trim().to_string(), &line[i + 1..]),
        None => match first_word.split_once('=') {
            Some((l, _)) => {
                let i = line.find('=').expect("the first word has an =");
                (l.trim().to_string(), &line[i + 1..])
            }
            None => (String::new(), line),
        },
    };
    let mut words = rest.split_whitespace();
    let generator = words.next().ok_or_else(|| format!("`{line}`: name a generator after the label"))?.to_string();
    let mut c = Condition { generator, label, noise: 0.0, sampling: None, seed: None };
    for w in words {
        let (k, v) = w.split_once('=').ok_or_else(|| format!("`{w}`: options are key=value (noise, temperature, top_k, top_p, guidance, seed)"))?;
        let num = |v: &str| v.parse::<f64>().map_err(|_| format!("`{w}`: `{v}` is not a number"));
        match k {
            "noise" => c.noise = num(v)?,
            "temperature" => c.sampling.get_or_insert_with(Sampling::default).temperature = num(v)?,
            "top_p" => c.sampling.get_or_insert_with(Sampling::default).top_p = num(v)?,
            "guidance" => c.sampling.get_or_insert_with(Sampling::default).guidance = num(v)?,
            "top_k" => c.sampling.get_or_insert_with(Sampling::default).top_k = v.parse().map_err(|_| format!("`{w}`: top_k is a whole number"))?,
            "seed" => c.seed = Some(v.parse().map_err(|_| format!("`{w}`: seed is a whole number"))?),
            _ => return Err(format!("`{w}`: unknown option `{k}` (noise, temperature, top_k, top_p, guidance, seed)")),
        }
    }
    Ok(c)
}

/// A condition as one line of the admin form (the inverse of `parse_condition_line`).
pub fn condition_line(c: &Condition) -> String {
    let mut s = if c.label.is_empty() || c.label == c.generator { c.generator.clone() } else { format!("{} = {}", c.label, c.generator) };
    if c.noise > 0.0 {
        s.push_str(&format!(" noise={}", c.noise));
    }
    if let Some(sm) = &c.sampling {
        s.push_str(&format!(" temperature={} top_k={} top_p={}", sm.temperature, sm.top_k, sm.top_p));
        if sm.guidance != 1.0 {
            s.push_str(&format!(" guidance={}", sm.guidance));
        }
    }
    if let Some(seed) = c.seed {
        s.push_str(&format!(" seed={seed}"));
    }
    s
}

/// Parse the questions box: one `id: text` per line (a line without `id:` gets `q<n>`).
pub fn parse_questions(text: &str) -> Vec<Question> {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .enumerate()
        .map(|(i, l)| match l.split_once(':') {
            Some((id, t)) if !id.trim().is_empty() && !id.trim().contains(' ') => Question { id: id.trim().to_string(), text: t.trim().to_string() },
            _ => Question { id: format!("q{}", i + 1), text: l.to_string() },
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> StudySpec {
        StudySpec {
            title: "t".into(),
            instructions: String::new(),
            consent: default_consent(),
            conditions: vec![
                Condition { generator: "a".into(), label: "A".into(), noise: 0.0, sampling: None, seed: None },
                Condition { generator: "b".into(), label: "B".into(), noise: 0.0, sampling: None, seed: None },
                Condition { generator: "c".into(), label: "C".into(), noise: 0.0, sampling: None, seed: None },
            ],
            scenes: vec!["w1-c0".into(), "w2-c0".into()],
            paths: vec![PathKind::Straight, PathKind::CurveLeft],
            frames: 10,
            context_frames: 4,
            questions: default_questions(),
            trials_per_participant: Some(4),
            catch_identical: 1,
            catch_corrupt: 1,
            open_link: true,
            seed: Some(7),
            completion_code: String::new(),
        }
    }

    #[test]
    fn plans_cover_items_evenly_and_are_reproducible() {
        let s = spec();
        let n = s.items().len();
        assert_eq!(n, 3 * 2 * 2);
        // Three participants with 4 trials each see all 12 items exactly once.
        let mut seen = std::collections::HashMap::new();
        for p in 0..3u64 {
            let t = plan(&s, p, 100 + p);
            assert_eq!(t.len(), 6);
            assert_eq!(t, plan(&s, p, 100 + p), "same seed, same plan");
            assert_ne!(t[0].kind, TrialKind::CatchIdentical);
            assert_ne!(t[0].kind, TrialKind::CatchCorrupt);
            for tr in t.iter().filter(|t| t.kind == TrialKind::Pair) {
                let (a, b) = (tr.left.condition.min(tr.right.condition), tr.left.condition.max(tr.right.condition));
                *seen.entry((a, b, tr.scene, tr.path)).or_insert(0) += 1;
            }
            let identical = t.iter().find(|t| t.kind == TrialKind::CatchIdentical).unwrap();
            assert_eq!(identical.left, identical.right);
            let corrupt = t.iter().find(|t| t.kind == TrialKind::CatchCorrupt).unwrap();
            assert!(corrupt.left.corrupt != corrupt.right.corrupt && corrupt.left.condition == corrupt.right.condition);
        }
        assert_eq!(seen.len(), 12);
        assert!(seen.values().all(|&c| c == 1));
    }

    #[test]
    fn sides_are_randomised() {
        let s = spec();
        let lefts: usize = (0..50u64).map(|p| plan(&s, 0, p).iter().filter(|t| t.kind == TrialKind::Pair && t.left.condition < t.right.condition).count()).sum();
        assert!((60..140).contains(&lefts), "about half of 200 pairs show the lower condition left: {lefts}");
    }

    #[test]
    fn condition_lines_parse_and_round_trip() {
        let c = parse_condition_line("GT + noise = ground-truth noise=12 seed=3").unwrap();
        assert_eq!((c.label.as_str(), c.generator.as_str(), c.noise, c.seed), ("GT + noise", "ground-truth", 12.0, Some(3)));
        let c = parse_condition_line("ground-truth noise=4").unwrap();
        assert_eq!((c.label.as_str(), c.generator.as_str(), c.noise), ("", "ground-truth", 4.0));
        let c = parse_condition_line("tiny temperature=0.5").unwrap();
        assert_eq!(c.sampling.unwrap().temperature, 0.5);
        let guided = parse_condition_line("Guided = drivingworld guidance=3").unwrap();
        assert_eq!(guided.sampling.unwrap().guidance, 3.0);
        assert_eq!(parse_condition_line(&condition_line(&guided)).unwrap().sampling, guided.sampling);
        assert!(!condition_line(&c).contains("guidance"), "guidance 1 (off) is not written");
        assert!(parse_condition_line("x = tiny bogus=1").is_err());
        assert!(parse_condition_line("  ").is_err());
        let back = parse_condition_line(&condition_line(&parse_condition_line("Full = drivingworld noise=2").unwrap())).unwrap();
        assert_eq!((back.label.as_str(), back.generator.as_str(), back.noise), ("Full", "drivingworld", 2.0));
    }

    #[test]
    fn paths_match_the_explorer_presets() {
        let p = PathKind::LaneLeft.points(10.0, 40, 10.0, &[]);
        assert_eq!(p.len(), 40);
        assert!((p[39].y - 3.5).abs() < 1e-9 && (p[9].x - 10.0).abs() < 1e-9);
        let r = PathKind::CurveRight.points(10.0, 20, 10.0, &[]);
        assert!(r[19].y < -1.0);
        assert!(PathKind::Straight.points(5.0, 3, 10.0, &[]).iter().all(|q| q.y == 0.0));
    }
}
