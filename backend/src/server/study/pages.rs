//! The study's HTML pages (askama templates in frontend/templates/study/, which escape
//! everything by default): the admin's login, study list, new-study form, study page
//! (stimuli progress, previews, links, participants) and results; the participant's
//! consent page and trial page (whose JS talks to the participant API).
//!
//! Participant pages use their own neutral layout: no generator badge, no condition
//! names, nothing but the study's title and text.

use super::super::AppState;
use super::design::{condition_line, default_questions, parse_condition_line, parse_questions, Condition, PathKind, StudySpec};
use super::results::{PairResult, Summary};
use super::routes::{self, admin, blocking, cookie, same_origin, set_cookie, studies, Admin, Shown, StudyError, ADMIN_COOKIE, FORM_COOKIE};
use super::{ct_eq, random_token};
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{Form, Path, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use serde::Deserialize;
use std::sync::Arc;

// ---- templates

#[derive(Template, WebTemplate)]
#[template(path = "study/message.html")]
pub struct MessagePage {
    pub title: String,
    pub message: String,
    /// Reload every 10 s (while a study is being prepared).
    pub refresh: bool,
}

#[derive(Template, WebTemplate)]
#[template(path = "study/admin_login.html")]
pub struct LoginPage {
    pub message: String,
}

/// A study in the admin's list.
pub struct StudyItem {
    pub id: i64,
    pub title: String,
    pub status: String,
    pub conditions: usize,
    pub participants: usize,
    pub finished: usize,
}

#[derive(Template, WebTemplate)]
#[template(path = "study/admin_index.html")]
pub struct AdminIndexPage {
    pub csrf: String,
    pub studies: Vec<StudyItem>,
}

/// The new-study form's fields as typed (re-shown after an error).
#[derive(Debug, Clone, Default)]
pub struct NewForm {
    pub title: String,
    pub instructions: String,
    pub consent: String,
    pub conditions: String,
    pub scenes: String,
    pub paths: Vec<String>,
    pub frames: String,
    pub context_frames: String,
    pub questions: String,
    pub trials: String,
    pub catch_identical: String,
    pub catch_corrupt: String,
    pub invites: String,
    pub open_link: bool,
    pub seed: String,
    pub completion_code: String,
}

/// A path checkbox.
pub struct PathOption {
    pub id: &'static str,
    pub label: &'static str,
    pub kind: &'static str,
    pub checked: bool,
}

/// A generator the form can name.
pub struct GeneratorItem {
    pub id: String,
    pub name: String,
    pub description: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "study/admin_new.html")]
pub struct AdminNewPage {
    pub csrf: String,
    pub form: NewForm,
    pub paths: Vec<PathOption>,
    pub generators: Vec<GeneratorItem>,
    pub error: Option<String>,
}

/// A participant row on the study and results pages.
pub struct ParticipantItem {
    pub id: i64,
    pub number: i64,
    pub label: String,
    pub source: String,
    pub link: String,
    pub progress: String,
    pub state: &'static str,
    pub excluded: bool,
    pub flagged: bool,
    pub failures: String,
}

/// One cell row of the preview grid: a scene and path, one clip per condition.
pub struct PreviewRow {
    pub scene: String,
    pub path: String,
    /// Stimulus ids per condition (None: not made yet).
    pub cells: Vec<Option<i64>>,
}

#[derive(Template, WebTemplate)]
#[template(path = "study/admin_study.html")]
pub struct AdminStudyPage {
    pub csrf: String,
    pub id: i64,
    pub title: String,
    pub status: String,
    pub error: Option<String>,
    pub seed: u64,
    pub stimuli_done: usize,
    pub stimuli_total: usize,
    pub activity: String,
    pub conditions: Vec<String>,
    pub condition_lines: Vec<String>,
    pub scenes: String,
    pub paths: String,
    pub frames: usize,
    pub context_frames: usize,
    pub questions: Vec<(String, String)>,
    pub trials: usize,
    pub catch_identical: usize,
    pub catch_corrupt: usize,
    pub open_url: Option<String>,
    pub previews: Vec<PreviewRow>,
    pub participants: Vec<ParticipantItem>,
}

/// A pair's numbers as the results tables show them.
pub struct PairRow {
    pub a: String,
    pub b: String,
    pub n: u64,
    pub a_wins: u64,
    pub ties: u64,
    pub b_wins: u64,
    pub a_rate: String,
    pub tie_rate: String,
    pub b_rate: String,
    pub decided: String,
    pub p: String,
}

/// A condition's Bradley-Terry strength as shown.
pub struct StrengthRow {
    pub label: String,
    pub strength: String,
    pub interval: String,
}

pub struct PathRows {
    pub path_type: String,
    pub pairs: Vec<PairRow>,
}

pub struct QuestionView {
    pub id: String,
    pub text: String,
    pub pairs: Vec<PairRow>,
    pub strengths: Vec<StrengthRow>,
    pub by_path: Vec<PathRows>,
}

/// A participant's comment.
pub struct CommentItem {
    pub participant: i64,
    pub trial: usize,
    pub text: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "study/admin_results.html")]
pub struct AdminResultsPage {
    pub csrf: String,
    pub id: i64,
    pub title: String,
    pub summary: Summary,
    pub questions: Vec<QuestionView>,
    /// The figures, built by `chart` with every label escaped.
    pub preference_svg: String,
    pub strengths_svg: String,
    pub participants: Vec<ParticipantItem>,
    pub comments: Vec<CommentItem>,
}

#[derive(Template, WebTemplate)]
#[template(path = "study/consent.html")]
pub struct ConsentPage {
    pub title: String,
    pub instructions: String,
    pub consent: String,
    pub action: String,
    pub csrf: String,
    pub trials: usize,
}

#[derive(Template, WebTemplate)]
#[template(path = "study/take.html")]
pub struct TakePage {
    pub title: String,
    pub token: String,
    pub csrf: String,
}

// ---- helpers

fn pct_interval(i: Option<super::stats::Interval>) -> String {
    match i {
        Some(i) => format!("{:.0}% [{:.0}–{:.0}]", i.p * 100.0, i.lo * 100.0, i.hi * 100.0),
        None => "–".into(),
    }
}

fn pair_row(p: &PairResult) -> PairRow {
    PairRow {
        a: p.a_label.clone(),
        b: p.b_label.clone(),
        n: p.n,
        a_wins: p.a_wins,
        ties: p.ties,
        b_wins: p.b_wins,
        a_rate: pct_interval(p.a_rate),
        tie_rate: pct_interval(p.tie_rate),
        b_rate: pct_interval(p.b_rate),
        decided: pct_interval(p.a_share_decided),
        p: if p.n == 0 { "–".into() } else { format!("{:.3}", p.sign_test_p) },
    }
}

fn page_error(e: StudyError) -> StudyError {
    e.as_page()
}

/// `http(s)://host` of the request, for links the admin copies.
fn origin(headers: &HeaderMap) -> String {
    let host = headers.get(header::HOST).and_then(|h| h.to_str().ok()).unwrap_or("localhost");
    let https = headers.get("x-forwarded-proto").and_then(|h| h.to_str().ok()) == Some("https");
    format!("{}://{host}", if https { "https" } else { "http" })
}

/// A 303 to `to`, optionally setting a cookie.
fn redirect(to: &str, cookie: Option<HeaderValue>) -> Response {
    let mut r = Redirect::to(to).into_response();
    if let Some(c) = cookie {
        r.headers_mut().append(header::SET_COOKIE, c);
    }
    r
}

#[derive(Debug, Deserialize)]
pub struct CsrfForm {
    #[serde(default)]
    pub csrf: String,
}

// ---- admin

#[derive(Debug, Deserialize)]
pub struct LoginForm {
    pub token: String,
}

/// `GET /study/admin`: the studies (the login page, 401, without the token).
pub async fn admin_index(State(state): State<Arc<AppState>>, headers: HeaderMap) -> Result<Response, StudyError> {
    let (studies, who) = admin(&state, &headers, Shown::Login).await?;
    let s2 = studies.clone();
    let items = blocking(move || {
        let mut out = Vec::new();
        for s in s2.db.studies()? {
            let ps = s2.db.participants(s.id)?;
            out.push(StudyItem { id: s.id, title: s.title, status: s.status, conditions: s.spec.conditions.len(), participants: ps.len(), finished: ps.iter().filter(|p| p.finished_ms.is_some()).count() });
        }
        Ok(out)
    })
    .await
    .map_err(page_error)?;
    Ok(AdminIndexPage { csrf: who.csrf().to_string(), studies: items }.into_response())
}

/// `POST /study/admin/login`: check the token, start a session (cookie), go to the list.
pub async fn admin_login(State(state): State<Arc<AppState>>, headers: HeaderMap, Form(f): Form<LoginForm>) -> Result<Response, StudyError> {
    same_origin(&headers).map_err(page_error)?;
    let studies = studies(&state).map_err(page_error)?;
    if !studies.is_admin_token(&f.token) {
        return Ok((StatusCode::UNAUTHORIZED, LoginPage { message: "That is not the admin token.".into() }).into_response());
    }
    let (sid, csrf) = (random_token(), random_token());
    let sid2 = sid.clone();
    blocking(move || studies.db.create_admin_session(&sid2, &csrf)).await.map_err(page_error)?;
    Ok(redirect("/study/admin", Some(set_cookie(ADMIN_COOKIE, &sid, 7 * 24 * 3600, "Lax"))))
}

/// `POST /study/admin/logout`
pub async fn admin_logout(State(state): State<Arc<AppState>>, headers: HeaderMap, Form(f): Form<CsrfForm>) -> Result<Response, StudyError> {
    let (studies, who) = admin(&state, &headers, Shown::Login).await?;
    who.check_csrf(Some(&f.csrf)).map_err(page_error)?;
    if let Admin::Session { id, .. } = who {
        blocking(move || studies.db.delete_admin_session(&id)).await.map_err(page_error)?;
    }
    Ok(redirect("/study/admin", Some(set_cookie(ADMIN_COOKIE, "", 0, "Lax"))))
}

fn path_options(checked: &[String]) -> Vec<PathOption> {
    PathKind::ALL.iter().map(|p| PathOption { id: p.id(), label: p.label(), kind: p.path_type(), checked: checked.iter().any(|c| c == p.id()) }).collect()
}

fn generator_items(state: &AppState) -> Vec<GeneratorItem> {
    state.engine().infos.iter().map(|g| GeneratorItem { id: g.id.clone(), name: g.name.clone(), description: g.description.clone() }).collect()
}

/// The form as first shown: every generator of this server (plus a noisy ground truth
/// when there is only one), three scenes, three paths, the default questions.
fn default_form(state: &AppState) -> NewForm {
    let infos = &state.engine().infos;
    let mut conds: Vec<Condition> = infos.iter().map(|g| Condition { generator: g.id.clone(), label: g.name.clone(), noise: 0.0, sampling: None, seed: None }).collect();
    if conds.len() == 1 {
        conds.push(Condition { generator: infos[0].id.clone(), label: format!("{} + noise", infos[0].name), noise: 12.0, sampling: None, seed: None });
    }
    NewForm {
        title: "Which driving video is better?".into(),
        instructions: "Each page shows two short videos of the same drive, side by side, and the path the car takes on a map. Watch both (they play together), then answer each question: left, right, or no difference.".into(),
        consent: super::design::default_consent(),
        conditions: conds.iter().map(condition_line).collect::<Vec<_>>().join("\n"),
        scenes: "w1-c0 w2-c0 w3-c0".into(),
        paths: vec!["straight".into(), "curve-left".into(), "lane-left".into()],
        frames: "30".into(),
        context_frames: "10".into(),
        questions: default_questions().iter().map(|q| format!("{}: {}", q.id, q.text)).collect::<Vec<_>>().join("\n"),
        trials: String::new(),
        catch_identical: "1".into(),
        catch_corrupt: "1".into(),
        invites: "0".into(),
        open_link: true,
        seed: String::new(),
        completion_code: String::new(),
    }
}

/// Read the posted form into a spec and the number of invites.
fn read_form(fields: &[(String, String)]) -> (NewForm, Result<(StudySpec, usize), String>) {
    let get = |k: &str| fields.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone()).unwrap_or_default();
    let f = NewForm {
        title: get("title"),
        instructions: get("instructions"),
        consent: get("consent"),
        conditions: get("conditions"),
        scenes: get("scenes"),
        paths: fields.iter().filter(|(k, _)| k == "path").map(|(_, v)| v.clone()).collect(),
        frames: get("frames"),
        context_frames: get("context_frames"),
        questions: get("questions"),
        trials: get("trials"),
        catch_identical: get("catch_identical"),
        catch_corrupt: get("catch_corrupt"),
        invites: get("invites"),
        open_link: fields.iter().any(|(k, v)| k == "open_link" && !v.is_empty()),
        seed: get("seed"),
        completion_code: get("completion_code"),
    };
    let parsed = (|| {
        let whole = |name: &str, v: &str, default: usize| -> Result<usize, String> {
            if v.trim().is_empty() {
                Ok(default)
            } else {
                v.trim().parse().map_err(|_| format!("{name}: `{}` is not a whole number", v.trim()))
            }
        };
        let conditions = f.conditions.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).map(parse_condition_line).collect::<Result<Vec<_>, _>>()?;
        let paths = f.paths.iter().map(|p| PathKind::parse(p).ok_or_else(|| format!("unknown path `{p}`"))).collect::<Result<Vec<_>, _>>()?;
        let spec = StudySpec {
            title: f.title.clone(),
            instructions: f.instructions.trim().to_string(),
            consent: f.consent.trim().to_string(),
            conditions,
            scenes: f.scenes.split(|c: char| c.is_whitespace() || c == ',').filter(|s| !s.is_empty()).map(str::to_string).collect(),
            paths,
            frames: whole("rollout length", &f.frames, 30)?,
            context_frames: whole("context frames", &f.context_frames, 10)?,
            questions: parse_questions(&f.questions),
            trials_per_participant: if f.trials.trim().is_empty() { None } else { Some(whole("trials per participant", &f.trials, 0)?) },
            catch_identical: whole("identical-pair catch trials", &f.catch_identical, 1)?,
            catch_corrupt: whole("corrupted-clip catch trials", &f.catch_corrupt, 1)?,
            open_link: f.open_link,
            seed: if f.seed.trim().is_empty() { None } else { Some(f.seed.trim().parse().map_err(|_| "seed: not a whole number".to_string())?) },
            completion_code: f.completion_code.trim().to_string(),
        };
        if spec.consent.is_empty() {
            return Err("write what participants consent to".to_string());
        }
        Ok((spec, whole("invites", &f.invites, 0)?))
    })();
    (f, parsed)
}

/// `GET /study/admin/new`
pub async fn admin_new(State(state): State<Arc<AppState>>, headers: HeaderMap) -> Result<Response, StudyError> {
    let (_, who) = admin(&state, &headers, Shown::Login).await?;
    let form = default_form(&state);
    Ok(AdminNewPage { csrf: who.csrf().to_string(), paths: path_options(&form.paths), form, generators: generator_items(&state), error: None }.into_response())
}

/// `POST /study/admin/new`: create the study and go to its page (or show the form again
/// with what was wrong).
pub async fn admin_create(State(state): State<Arc<AppState>>, headers: HeaderMap, Form(fields): Form<Vec<(String, String)>>) -> Result<Response, StudyError> {
    same_origin(&headers).map_err(page_error)?;
    let (studies, who) = admin(&state, &headers, Shown::Login).await?;
    let csrf = fields.iter().find(|(k, _)| k == "csrf").map(|(_, v)| v.as_str());
    who.check_csrf(csrf).map_err(page_error)?;
    let (form, parsed) = read_form(&fields);
    let outcome = match parsed {
        Ok((spec, invites)) => routes::create_study(&state, &studies, spec, invites).await.map_err(|e| e.message),
        Err(e) => Err(e),
    };
    match outcome {
        Ok(id) => Ok(redirect(&format!("/study/admin/{id}"), None)),
        Err(error) => {
            let page = AdminNewPage { csrf: who.csrf().to_string(), paths: path_options(&form.paths), form, generators: generator_items(&state), error: Some(error) };
            Ok((StatusCode::UNPROCESSABLE_ENTITY, page).into_response())
        }
    }
}

fn participant_items(origin: &str, ps: &[super::db::ParticipantRow], catch: &[super::results::CatchCheck]) -> Vec<ParticipantItem> {
    ps.iter()
        .map(|p| {
            let c = catch.iter().find(|c| c.participant_id == p.id);
            ParticipantItem {
                id: p.id,
                number: p.number,
                label: if p.label.is_empty() { format!("participant {}", p.number + 1) } else { p.label.clone() },
                source: p.source.clone(),
                link: format!("{origin}{}", routes::participant_link(&p.token)),
                progress: format!("{}/{}", p.answered, p.trials),
                state: if p.finished_ms.is_some() {
                    "finished"
                } else if p.answered > 0 {
                    "in progress"
                } else if p.consented_ms.is_some() {
                    "started"
                } else {
                    "not started"
                },
                excluded: p.excluded,
                flagged: c.is_some_and(|c| c.flagged()),
                failures: c.map(|c| c.failures.join(", ")).unwrap_or_default(),
            }
        })
        .collect()
}

/// `GET /study/admin/{id}`: the study's set-up, stimuli progress and preview, links and
/// participants.
pub async fn admin_study(State(state): State<Arc<AppState>>, headers: HeaderMap, Path(id): Path<i64>) -> Result<Response, StudyError> {
    let (studies, who) = admin(&state, &headers, Shown::Login).await?;
    let s = routes::study(&studies, id, Shown::Page).await?;
    let s2 = studies.clone();
    let (stimuli, ps, votes) = blocking(move || Ok((s2.db.stimuli(id)?, s2.db.participants(id)?, s2.db.votes(id)?))).await.map_err(page_error)?;
    let catch = super::results::catch_checks(&ps, &votes);
    let spec = &s.spec;
    let mut previews = Vec::new();
    for (si, scene) in spec.scenes.iter().enumerate() {
        for (pi, path) in spec.paths.iter().enumerate() {
            let cells = (0..spec.conditions.len()).map(|c| stimuli.iter().find(|x| x.condition == c && x.scene == si && x.path == pi && !x.corrupt && x.done).map(|x| x.id)).collect();
            previews.push(PreviewRow { scene: scene.clone(), path: path.label().into(), cells });
        }
    }
    let o = origin(&headers);
    let page = AdminStudyPage {
        csrf: who.csrf().to_string(),
        id,
        title: s.title.clone(),
        status: s.status.clone(),
        error: s.error.clone(),
        seed: spec.seed(),
        stimuli_done: stimuli.iter().filter(|x| x.done).count(),
        stimuli_total: stimuli.len(),
        activity: studies.activity(id).unwrap_or_default(),
        conditions: spec.conditions.iter().map(|c| c.label.clone()).collect(),
        condition_lines: spec.conditions.iter().map(condition_line).collect(),
        scenes: spec.scenes.join(", "),
        paths: spec.paths.iter().map(|p| p.label()).collect::<Vec<_>>().join(", "),
        frames: spec.frames,
        context_frames: spec.context_frames,
        questions: spec.questions.iter().map(|q| (q.id.clone(), q.text.clone())).collect(),
        trials: spec.trials_per_participant.unwrap_or(0),
        catch_identical: spec.catch_identical,
        catch_corrupt: spec.catch_corrupt,
        open_url: s.open_token.as_deref().map(|t| format!("{o}{}", routes::open_link(t))),
        previews,
        participants: participant_items(&o, &ps, &catch),
    };
    Ok(page.into_response())
}

#[derive(Debug, Deserialize)]
pub struct InviteForm {
    #[serde(default)]
    pub csrf: String,
    pub count: usize,
    #[serde(default)]
    pub label: String,
}

/// `POST /study/admin/{id}/invites`
pub async fn admin_invites(State(state): State<Arc<AppState>>, headers: HeaderMap, Path(id): Path<i64>, Form(f): Form<InviteForm>) -> Result<Response, StudyError> {
    same_origin(&headers).map_err(page_error)?;
    let (studies, who) = admin(&state, &headers, Shown::Login).await?;
    who.check_csrf(Some(&f.csrf)).map_err(page_error)?;
    let s = routes::study(&studies, id, Shown::Page).await?;
    routes::create_invites(&studies, s, f.count, f.label).await.map_err(page_error)?;
    Ok(redirect(&format!("/study/admin/{id}#participants"), None))
}

#[derive(Debug, Deserialize)]
pub struct ExcludeForm {
    #[serde(default)]
    pub csrf: String,
    /// One participant (id) to set, or none with `flagged=1` for all flagged ones.
    #[serde(default)]
    pub participant: Option<i64>,
    #[serde(default)]
    pub excluded: String,
    #[serde(default)]
    pub flagged: String,
}

/// `POST /study/admin/{id}/exclude`: exclude or re-include a participant, or exclude
/// every participant flagged by the catch trials; back to the results.
pub async fn admin_exclude(State(state): State<Arc<AppState>>, headers: HeaderMap, Path(id): Path<i64>, Form(f): Form<ExcludeForm>) -> Result<Response, StudyError> {
    same_origin(&headers).map_err(page_error)?;
    let (studies, who) = admin(&state, &headers, Shown::Login).await?;
    who.check_csrf(Some(&f.csrf)).map_err(page_error)?;
    let excluded = f.excluded == "1";
    let all_flagged = f.flagged == "1";
    let s2 = studies.clone();
    blocking(move || {
        let ps = s2.db.participants(id)?;
        if all_flagged {
            let votes = s2.db.votes(id)?;
            for c in super::results::catch_checks(&ps, &votes).iter().filter(|c| c.flagged()) {
                s2.db.set_excluded(c.participant_id, true)?;
            }
        } else if let Some(pid) = f.participant {
            anyhow::ensure!(ps.iter().any(|p| p.id == pid), "participant {pid} is not in study {id}");
            s2.db.set_excluded(pid, excluded)?;
        }
        Ok(())
    })
    .await
    .map_err(page_error)?;
    Ok(redirect(&format!("/study/admin/{id}/results#participants"), None))
}

/// `GET /study/admin/{id}/results`
pub async fn admin_results(State(state): State<Arc<AppState>>, headers: HeaderMap, Path(id): Path<i64>) -> Result<Response, StudyError> {
    let (studies, who) = admin(&state, &headers, Shown::Login).await?;
    let s = routes::study(&studies, id, Shown::Page).await?;
    let title = s.title.clone();
    let (summary, raw, ps) = routes::analyse(&studies, s, super::results::BOOTSTRAP_SAMPLES).await.map_err(page_error)?;
    let questions = summary
        .questions
        .iter()
        .map(|q| QuestionView {
            id: q.id.clone(),
            text: q.text.clone(),
            pairs: q.pairs.iter().map(pair_row).collect(),
            strengths: q.strengths.iter().map(|st| StrengthRow { label: st.label.clone(), strength: format!("{:.3}", st.strength), interval: format!("[{:.3}, {:.3}]", st.lo, st.hi) }).collect(),
            by_path: q.by_path.iter().map(|b| PathRows { path_type: b.path_type.clone(), pairs: b.pairs.iter().map(pair_row).collect() }).collect(),
        })
        .collect();
    let mut comments: Vec<CommentItem> = Vec::new();
    for r in &raw {
        if !r.comment.is_empty() && !comments.iter().any(|c| c.participant == r.participant && c.trial == r.trial) {
            comments.push(CommentItem { participant: r.participant + 1, trial: r.trial, text: r.comment.clone() });
        }
    }
    let o = origin(&headers);
    let page = AdminResultsPage {
        csrf: who.csrf().to_string(),
        id,
        title,
        preference_svg: super::chart::preference_svg(&summary),
        strengths_svg: super::chart::strengths_svg(&summary),
        participants: participant_items(&o, &ps, &summary.catch),
        summary,
        questions,
        comments,
    };
    Ok(page.into_response())
}

// ---- participants

fn participant_cookie(study: i64) -> String {
    format!("dw_study_{study}")
}

/// `GET /study/open/{token}`: the open link's consent page (or, for someone who joined
/// from this browser before, their session).
pub async fn open_consent(State(state): State<Arc<AppState>>, headers: HeaderMap, Path(token): Path<String>) -> Result<Response, StudyError> {
    let studies = studies(&state).map_err(page_error)?;
    let s2 = studies.clone();
    let t2 = token.clone();
    let found = blocking(move || s2.db.study_by_open_token(&t2)).await.map_err(page_error)?;
    let Some(s) = found.filter(|_| token.len() == 32) else {
        return Err(StudyError::page(StatusCode::NOT_FOUND, "This link is not valid or the study is closed."));
    };
    if let Some(mine) = cookie(&headers, &participant_cookie(s.id)) {
        if let Ok((p, _)) = routes::participant(&studies, mine, Shown::Page).await {
            if p.study_id == s.id {
                return Ok(redirect(&routes::participant_link(&p.token), None));
            }
        }
    }
    let csrf = random_token();
    let page = ConsentPage { title: s.title.clone(), instructions: s.spec.instructions.clone(), consent: s.spec.consent.clone(), action: routes::open_link(&token), csrf: csrf.clone(), trials: s.spec.trials_per_participant.unwrap_or(0) + s.spec.catch_identical + s.spec.catch_corrupt };
    let mut r = page.into_response();
    r.headers_mut().append(header::SET_COOKIE, set_cookie(FORM_COOKIE, &csrf, 3600, "Strict"));
    Ok(r)
}

/// `POST /study/open/{token}`: consent given on the open link: a new participant.
pub async fn open_join(State(state): State<Arc<AppState>>, headers: HeaderMap, Path(token): Path<String>, Form(f): Form<CsrfForm>) -> Result<Response, StudyError> {
    same_origin(&headers).map_err(page_error)?;
    let studies = studies(&state).map_err(page_error)?;
    let double = cookie(&headers, FORM_COOKIE).unwrap_or_default();
    if double.is_empty() || !ct_eq(&double, &f.csrf) {
        return Err(StudyError::page(StatusCode::FORBIDDEN, "Your browser did not send the form back as expected (cookies may be off). Reload the page and try again."));
    }
    let s2 = studies.clone();
    let joined = blocking(move || {
        let Some(s) = s2.db.study_by_open_token(&token)? else { return Ok(None) };
        let p = s2.db.create_participant(s.id, &s.spec, "open", "", &random_token(), &random_token())?;
        s2.db.consent(p.id)?;
        Ok(Some((s.id, p.token)))
    })
    .await
    .map_err(page_error)?;
    let Some((sid, ptoken)) = joined else {
        return Err(StudyError::page(StatusCode::NOT_FOUND, "This link is not valid or the study is closed."));
    };
    let mut r = redirect(&routes::participant_link(&ptoken), Some(set_cookie(&participant_cookie(sid), &ptoken, 60 * 24 * 3600, "Lax")));
    r.headers_mut().append(header::SET_COOKIE, set_cookie(FORM_COOKIE, "", 0, "Strict"));
    Ok(r)
}

/// `GET /study/p/{token}`: consent, a wait, or the trials.
pub async fn participant(State(state): State<Arc<AppState>>, Path(token): Path<String>) -> Result<Response, StudyError> {
    let studies = studies(&state).map_err(page_error)?;
    let (p, s) = routes::participant(&studies, token, Shown::Page).await?;
    if p.consented_ms.is_none() {
        let page = ConsentPage { title: s.title.clone(), instructions: s.spec.instructions.clone(), consent: s.spec.consent.clone(), action: format!("/study/p/{}/consent", p.token), csrf: p.csrf.clone(), trials: p.trials };
        return Ok(page.into_response());
    }
    if s.status != "ready" && p.answered < p.trials {
        let message = if s.status == "failed" { "This study cannot run at the moment. Please contact the researcher." } else { "The study is being prepared. This page reloads by itself; you can also come back later with the same link." };
        return Ok(MessagePage { title: s.title, message: message.into(), refresh: s.status != "failed" }.into_response());
    }
    Ok(TakePage { title: s.title, token: p.token, csrf: p.csrf }.into_response())
}

/// `POST /study/p/{token}/consent`: an invited participant agrees.
pub async fn participant_consent(State(state): State<Arc<AppState>>, headers: HeaderMap, Path(token): Path<String>, Form(f): Form<CsrfForm>) -> Result<Response, StudyError> {
    same_origin(&headers).map_err(page_error)?;
    let studies = studies(&state).map_err(page_error)?;
    let (p, _) = routes::participant(&studies, token, Shown::Page).await?;
    if !ct_eq(&f.csrf, &p.csrf) {
        return Err(StudyError::page(StatusCode::FORBIDDEN, "The form expired. Reload the page and try again."));
    }
    let s2 = studies.clone();
    let pid = p.id;
    blocking(move || s2.db.consent(pid)).await.map_err(page_error)?;
    Ok(redirect(&routes::participant_link(&p.token), Some(set_cookie(&participant_cookie(p.study_id), &p.token, 60 * 24 * 3600, "Lax"))))
}
