//! User studies over HTTP on loopback (in-process server): the admin token and CSRF
//! checks, escaping, blinding, participant isolation, idempotent votes, results and
//! exports, exclusion, and a restart on the same study folder.

mod study_support;
mod support;

use serde_json::{json, Value};
use std::time::Duration;
use study_support::*;

#[test]
fn admin_pages_need_the_token_and_forms_need_csrf() {
    support::runtime().block_on(async {
        let dir = tempfile::tempdir().unwrap();
        let server = study_server(dir.path()).await.unwrap();
        let a = server.addr;

        // No token: 401 everywhere (the login page for pages, JSON for the API and exports).
        for path in ["/study/admin", "/study/admin/new", "/study/admin/1", "/study/admin/1/results"] {
            let r = request(a, "GET", path, &[], b"").await.unwrap();
            assert_eq!(r.status, 401, "{path}");
            assert!(r.text().contains("id=\"admin-token\""), "{path} shows the login form");
        }
        for path in ["/study/api/admin/studies", "/study/api/admin/1", "/study/admin/1/export/votes.csv", "/study/admin/1/export/summary.json", "/study/admin/1/stimuli/1.gif"] {
            let r = request(a, "GET", path, &[], b"").await.unwrap();
            assert_eq!(r.status, 401, "{path}");
            assert!(r.header("www-authenticate").is_some());
        }
        let r = request(a, "GET", "/study/api/admin/studies", &[("Authorization", "Bearer wrong-token-wrong-token")], b"").await.unwrap();
        assert_eq!(r.status, 401);
        let r = request(a, "POST", "/study/api/admin/studies", &[("Content-Type", "application/json")], tiny_spec("x", &["straight"], 4).to_string().as_bytes()).await.unwrap();
        assert_eq!(r.status, 401);
        let r = request(a, "GET", "/study/admin", &[("Cookie", "dw_study_admin=0123456789abcdef0123456789abcdef")], b"").await.unwrap();
        assert_eq!(r.status, 401, "a made-up session is refused");

        // Security headers on every study response.
        let csp = r.header("content-security-policy").unwrap_or("");
        let script_src = csp.split(';').map(str::trim).find(|d| d.starts_with("script-src")).unwrap_or("");
        assert_eq!(script_src, "script-src 'self'", "no inline scripts: {csp}");
        assert!(r.header("x-frame-options") == Some("DENY") && r.header("referrer-policy") == Some("same-origin"));

        // Log in with the form: a session cookie, HttpOnly and SameSite.
        let r = request(a, "POST", "/study/admin/login", &[("Content-Type", "application/x-www-form-urlencoded")], b"token=nope").await.unwrap();
        assert_eq!(r.status, 401);
        let body = format!("token={ADMIN_TOKEN}");
        let r = request(a, "POST", "/study/admin/login", &[("Content-Type", "application/x-www-form-urlencoded")], body.as_bytes()).await.unwrap();
        assert_eq!(r.status, 303, "{}", r.text());
        let set = r.headers.iter().find(|(k, _)| k.eq_ignore_ascii_case("set-cookie")).unwrap().1.clone();
        assert!(set.contains("HttpOnly") && set.contains("SameSite=Lax") && set.contains("Path=/study"), "{set}");
        let cookie = r.cookie("dw_study_admin").unwrap();
        let page = request(a, "GET", "/study/admin/new", &[("Cookie", &cookie)], b"").await.unwrap();
        assert_eq!(page.status, 200);
        let html = page.text();
        let csrf = html.split("name=\"csrf\" value=\"").nth(1).unwrap().split('"').next().unwrap().to_string();
        assert_eq!(csrf.len(), 32);

        // A study created through the form, with markup in its title: CSRF checked, title escaped.
        let form = |csrf: &str| {
            let fields = [
                ("csrf", csrf),
                ("title", "<script>alert('pwn')</script> & study"),
                ("consent", "ok"),
                ("conditions", "<b>GT</b> = ground-truth\nNoisy = ground-truth noise=25"),
                ("scenes", "w1-c0"),
                ("path", "straight"),
                ("frames", "4"),
                ("context_frames", "2"),
                ("questions", "quality: Which looks <i>better</i>?"),
                ("catch_identical", "1"),
                ("catch_corrupt", "1"),
                ("invites", "1"),
                ("open_link", "1"),
            ];
            fields.iter().map(|(k, v)| format!("{}={}", enc(k), enc(v))).collect::<Vec<_>>().join("&")
        };
        let ct = ("Content-Type", "application/x-www-form-urlencoded");
        let r = request(a, "POST", "/study/admin/new", &[("Cookie", &cookie), ct], form("0123456789abcdef0123456789abcdef").as_bytes()).await.unwrap();
        assert_eq!(r.status, 403, "a wrong CSRF token is refused");
        let r = request(a, "POST", "/study/admin/new", &[("Cookie", &cookie), ct], form("").as_bytes()).await.unwrap();
        assert_eq!(r.status, 403, "a missing CSRF token is refused");
        let r = request(a, "POST", "/study/admin/new", &[("Cookie", &cookie), ct, ("Origin", "http://evil.example")], form(&csrf).as_bytes()).await.unwrap();
        assert_eq!(r.status, 403, "another site's form is refused");
        let r = request(a, "POST", "/study/admin/new", &[("Cookie", &cookie), ct], form(&csrf).as_bytes()).await.unwrap();
        assert_eq!(r.status, 303, "{}", r.text());
        let loc = r.header("location").unwrap().to_string();
        assert_eq!(loc, "/study/admin/1");
        // The cookie-authenticated JSON API wants the CSRF header too.
        let r = request(a, "POST", "/study/api/admin/1/invites", &[("Cookie", &cookie), ("Content-Type", "application/json")], br#"{"count":1}"#).await.unwrap();
        assert_eq!(r.status, 403);
        let r = request(a, "POST", "/study/api/admin/1/invites", &[("Cookie", &cookie), ("Content-Type", "application/json"), ("X-CSRF-Token", &csrf)], br#"{"count":1}"#).await.unwrap();
        assert_eq!(r.status, 201, "{}", r.text());

        let page = request(a, "GET", &loc, &[("Cookie", &cookie)], b"").await.unwrap().text();
        assert!(!page.contains("<script>alert") && !page.contains("<b>GT</b>"), "typed markup is escaped");
        assert!(page.contains("&#60;script&#62;alert") || page.contains("&lt;script&gt;alert"), "the title is shown, escaped");

        // A form with a mistake comes back with the message and the typed values.
        let bad = form(&csrf).replace("scenes=w1-c0", "scenes=nowhere");
        let r = request(a, "POST", "/study/admin/new", &[("Cookie", &cookie), ct], bad.as_bytes()).await.unwrap();
        assert_eq!(r.status, 422);
        assert!(r.text().contains("id=\"form-error\"") && r.text().contains("nowhere"));

        // Wait for the clips; the results page and SVG escape labels and questions.
        for _ in 0..600 {
            if admin_get(a, "/study/api/admin/1").await.unwrap().json().unwrap()["status"] == "ready" {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let res = request(a, "GET", "/study/admin/1/results", &[("Cookie", &cookie)], b"").await.unwrap();
        assert_eq!(res.status, 200);
        let html = res.text();
        assert!(!html.contains("<script>alert") && !html.contains("<b>GT</b>") && !html.contains("<i>better</i>"), "results escape what admins typed");
        let svg = admin_get(a, "/study/admin/1/export/preference.svg").await.unwrap();
        assert_eq!(svg.header("content-type"), Some("image/svg+xml"));
        assert!(svg.text().contains("&lt;b&gt;GT&lt;/b&gt;") && !svg.text().contains("<b>"));

        // Logging out ends the session.
        let r = request(a, "POST", "/study/admin/logout", &[("Cookie", &cookie), ct], format!("csrf={csrf}").as_bytes()).await.unwrap();
        assert_eq!(r.status, 303);
        assert_eq!(request(a, "GET", "/study/admin", &[("Cookie", &cookie)], b"").await.unwrap().status, 401);
        server.stop().await.unwrap();
    });
}

fn enc(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => (b as char).to_string(),
            b' ' => "+".to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

#[test]
fn participants_are_blind_isolated_and_votes_count_once() {
    support::runtime().block_on(async {
        let dir = tempfile::tempdir().unwrap();
        let server = study_server(dir.path()).await.unwrap();
        let a = server.addr;
        let study = create_ready_study(a, &tiny_spec("Driving videos", &["straight", "curve-left"], 4), Duration::from_secs(120)).await.unwrap();
        let id = study["id"].as_i64().unwrap();
        let tokens = invites(a, id, 3).await.unwrap();
        let (t1, t2, t3) = (&tokens[0], &tokens[1], &tokens[2]);

        // Invited participants see the consent page first.
        let page = request(a, "GET", &format!("/study/p/{t1}"), &[], b"").await.unwrap();
        assert!(page.status == 200 && page.text().contains("id=\"consent\""));
        assert_eq!(state(a, t1).await.unwrap()["status"], "consent");
        let s1 = consent(a, t1).await.unwrap();
        assert_eq!(s1["status"], "trial");
        assert_eq!(s1["total"], 4, "2 comparisons + 2 catch trials");
        let take = request(a, "GET", &format!("/study/p/{t1}"), &[], b"").await.unwrap().text();

        // Blind: nothing the participant receives names a condition or a generator.
        let forbidden = ["Ground truth", "Noisy", "ground-truth", "noise", "GT"];
        for (what, text) in [("state", s1.to_string()), ("page", take.clone()), ("consent page", page.text())] {
            for f in forbidden {
                assert!(!text.contains(f), "the {what} names `{f}`: {text}");
            }
        }
        for side in ["left", "right"] {
            let url = s1["trial"][side]["url"].as_str().unwrap();
            assert!(!url.contains("ground") && !url.contains("noise"));
            let r = request(a, "GET", url, &[], b"").await.unwrap();
            assert_eq!((r.status, r.header("content-type")), (200, Some("image/png")));
            let img = image::load_from_memory(&r.body).unwrap();
            assert_eq!((img.width(), img.height()), (128, 64 * 7), "3 context + 4 future frames stacked");
        }
        let map = request(a, "GET", s1["trial"]["map"]["url"].as_str().unwrap(), &[], b"").await.unwrap();
        assert_eq!(map.status, 200);

        // Isolation: unknown tokens reveal nothing; one participant's CSRF token does not
        // work for another; no answers before consent.
        for bad in ["0123456789abcdef0123456789abcdef", "nope", "../../etc/passwd"] {
            let r = request(a, "GET", &format!("/study/api/p/{bad}/state"), &[], b"").await.unwrap();
            assert_eq!(r.status, 404, "{bad}");
        }
        let qs = question_ids(&s1);
        let csrf1 = s1["csrf"].as_str().unwrap().to_string();
        let r = answer(a, t2, &csrf1, 0, "key-of-p1-used-on-p2", &qs, "left").await.unwrap();
        assert_eq!(r.status, 403, "p1's CSRF token on p2's session");
        let csrf2 = state(a, t2).await.unwrap()["csrf"].as_str().unwrap().to_string();
        let r = answer(a, t2, &csrf2, 0, "before-consent-1", &qs, "left").await.unwrap();
        assert_eq!(r.status, 409, "{}", r.text());
        let r = answer(a, t1, "", 0, "no-csrf-header-1", &qs, "left").await.unwrap();
        assert_eq!(r.status, 403);
        let r = request(a, "POST", &format!("/study/api/p/{t1}/answer"), &[("X-Study-Csrf", &csrf1), ("Content-Type", "text/plain")], b"{}").await.unwrap();
        assert_eq!(r.status, 415, "JSON only");
        let r = answer(a, t1, &csrf1, 0, "incomplete-1", &qs[..1], "left").await.unwrap();
        assert_eq!(r.status, 422, "every question must be answered");
        let r = answer(a, t1, &csrf1, 0, "bad-choice-1", &qs, "both").await.unwrap();
        assert_eq!(r.status, 422);

        // Idempotency: the same key twice counts once; a reused key with other answers
        // and a second answer to the same trial are refused.
        let pos0 = s1["trial"]["pos"].as_u64().unwrap();
        let r = answer(a, t1, &csrf1, pos0, "first-answer-key", &qs, "left").await.unwrap();
        assert_eq!((r.status, r.json().unwrap()["status"].clone()), (200, json!("recorded")));
        let r = answer(a, t1, &csrf1, pos0, "first-answer-key", &qs, "left").await.unwrap();
        assert_eq!((r.status, r.json().unwrap()["status"].clone()), (200, json!("duplicate")));
        let r = answer(a, t1, &csrf1, pos0, "first-answer-key", &qs, "right").await.unwrap();
        assert_eq!(r.status, 409);
        let r = answer(a, t1, &csrf1, pos0, "another-key-same-trial", &qs, "right").await.unwrap();
        assert_eq!(r.status, 409);
        let after = state(a, t1).await.unwrap();
        assert_eq!(after["answered"], 1);
        assert_ne!(after["trial"]["pos"], json!(pos0), "the next trial comes up");

        // p1 finishes answering "left" everywhere (fails the identical catch); p3 answers
        // "tie" everywhere (passes both catches); p2 never starts.
        async fn finish(a: std::net::SocketAddr, t: &str, choice: &str) -> Value {
            let mut s = state(a, t).await.unwrap();
            if s["status"] == "consent" {
                s = consent(a, t).await.unwrap();
            }
            let csrf = s["csrf"].as_str().unwrap().to_string();
            let qs = question_ids(&s);
            let mut n = 0;
            while s["status"] == "trial" {
                let pos = s["trial"]["pos"].as_u64().unwrap();
                let r = answer(a, t, &csrf, pos, &format!("k-{t}-{pos}-{n}"), &qs, choice).await.unwrap();
                assert_eq!(r.status, 200, "{}", r.text());
                s = state(a, t).await.unwrap();
                n += 1;
            }
            s
        }
        let done = finish(a, t1, "left").await;
        assert_eq!((done["status"].as_str(), done["completion_code"].as_str()), (Some("finished"), Some("DONE-123")));
        finish(a, t3, "tie").await;

        // Results: counts, flags, exclusion.
        let summary = admin_get(a, &format!("/study/admin/{id}/export/summary.json")).await.unwrap().json().unwrap();
        assert_eq!(summary["counts"]["participants"], 3);
        assert_eq!(summary["counts"]["finished"], 2);
        assert_eq!(summary["counts"]["flagged"], 1, "{}", summary["catch"]);
        let flagged: Vec<&Value> = summary["catch"].as_array().unwrap().iter().filter(|c| c["failed"].as_u64() > Some(0)).collect();
        assert_eq!(flagged[0]["participant"], 0, "participant 1 (number 0) failed the identical pair");
        let q0 = &summary["questions"][0];
        assert_eq!(q0["pairs"][0]["n"], 4, "2 participants x 2 comparisons");
        assert_eq!(q0["pairs"][0]["ties"], 2);
        assert_eq!(q0["strengths"].as_array().unwrap().len(), 2);
        assert_eq!(summary["method"]["bootstrap_seed"], 20_241_007);
        let again = admin_get(a, &format!("/study/admin/{id}/export/summary.json")).await.unwrap().json().unwrap();
        assert_eq!(summary["questions"], again["questions"], "fixed bootstrap seed: same intervals");

        let csv = admin_get(a, &format!("/study/admin/{id}/export/votes.csv")).await.unwrap();
        assert!(csv.header("content-type").unwrap().starts_with("text/csv") && csv.header("content-disposition").unwrap().contains("votes.csv"));
        let lines: Vec<String> = csv.text().lines().map(str::to_string).collect();
        assert_eq!(lines.len(), 1 + 2 * 4 * qs.len(), "a header and one row per answer");
        assert!(lines[0].starts_with("participant,participant_excluded,participant_flagged,trial,trial_kind"));
        assert!(lines.iter().any(|l| l.contains("catch_identical")) && lines.iter().any(|l| l.contains("catch_corrupt")));
        let votes = admin_get(a, &format!("/study/admin/{id}/export/votes.json")).await.unwrap().json().unwrap();
        assert_eq!(votes["votes"].as_array().unwrap().len(), 2 * 4 * qs.len());
        let scsv = admin_get(a, &format!("/study/admin/{id}/export/summary.csv")).await.unwrap().text();
        assert!(scsv.starts_with("kind,question,scope") && scsv.contains("bradley_terry") && scsv.contains(",straight,"));

        // Exclude the flagged participant through the form (bearer: no CSRF needed).
        let r = request(a, "POST", &format!("/study/admin/{id}/exclude"), &[("Authorization", &format!("Bearer {ADMIN_TOKEN}")), ("Content-Type", "application/x-www-form-urlencoded")], b"flagged=1").await.unwrap();
        assert_eq!(r.status, 303);
        let summary = admin_get(a, &format!("/study/admin/{id}/export/summary.json")).await.unwrap().json().unwrap();
        assert_eq!((summary["counts"]["excluded"].as_u64(), summary["questions"][0]["pairs"][0]["n"].as_u64()), (Some(1), Some(2)));
        let votes = admin_get(a, &format!("/study/admin/{id}/export/votes.json")).await.unwrap().json().unwrap();
        assert!(votes["votes"].as_array().unwrap().iter().any(|v| v["participant_excluded"] == true), "the raw export keeps excluded votes, marked");
        server.stop().await.unwrap();

        // A restart on the same folder keeps everything.
        let server = study_server(dir.path()).await.unwrap();
        let s = state(server.addr, t1).await.unwrap();
        assert_eq!((s["status"].as_str(), s["answered"].as_u64()), (Some("finished"), Some(4)));
        let again = admin_get(server.addr, &format!("/study/admin/{id}/export/votes.json")).await.unwrap().json().unwrap();
        assert_eq!(again["votes"], votes["votes"]);
        server.stop().await.unwrap();
    });
}

#[test]
fn the_open_link_shows_consent_and_resumes_from_the_same_browser() {
    support::runtime().block_on(async {
        let dir = tempfile::tempdir().unwrap();
        let server = study_server(dir.path()).await.unwrap();
        let a = server.addr;
        let study = create_ready_study(a, &tiny_spec("Open study", &["straight"], 3), Duration::from_secs(120)).await.unwrap();
        let open = study["open_url"].as_str().unwrap().to_string();
        let page = request(a, "GET", &open, &[], b"").await.unwrap();
        assert_eq!(page.status, 200);
        let form_cookie = page.cookie("dw_study_form").unwrap();
        let csrf = page.text().split("name=\"csrf\" value=\"").nth(1).unwrap().split('"').next().unwrap().to_string();
        let ct = ("Content-Type", "application/x-www-form-urlencoded");
        // Double submit: the form without its cookie is refused.
        let r = request(a, "POST", &open, &[ct], format!("csrf={csrf}").as_bytes()).await.unwrap();
        assert_eq!(r.status, 403);
        let r = request(a, "POST", &open, &[ct, ("Cookie", &form_cookie)], format!("csrf={csrf}").as_bytes()).await.unwrap();
        assert_eq!(r.status, 303);
        let me = r.header("location").unwrap().to_string();
        assert!(me.starts_with("/study/p/"));
        let mine = r.cookie(&format!("dw_study_{}", study["id"])).unwrap();
        // Coming back to the open link from the same browser resumes that session.
        let back = request(a, "GET", &open, &[("Cookie", &mine)], b"").await.unwrap();
        assert_eq!((back.status, back.header("location")), (303, Some(me.as_str())));
        let token = me.rsplit('/').next().unwrap();
        assert_eq!(state(a, token).await.unwrap()["status"], "trial", "consent was given on the open link");
        // A new browser gets a new participant.
        let other = request(a, "GET", &open, &[], b"").await.unwrap();
        assert_eq!(other.status, 200);
        let r = request(a, "GET", "/study/open/0123456789abcdef0123456789abcdef", &[], b"").await.unwrap();
        assert_eq!(r.status, 404);
        server.stop().await.unwrap();
    });
}
