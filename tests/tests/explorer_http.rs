//! The explorer's pages and JSON API, called on the router without a socket.

mod support;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use drivingworld::{app, AppState, Limits};
use std::sync::Arc;
use tower::ServiceExt;

async fn call(state: &Arc<AppState>, method: &str, uri: &str, body: Option<&str>) -> (StatusCode, String, Vec<u8>) {
    let mut req = Request::builder().method(method).uri(uri);
    if body.is_some() {
        req = req.header("content-type", "application/json");
    }
    let req = req.body(body.map_or_else(Body::empty, |b| Body::from(b.to_string()))).unwrap();
    let res = app(state.clone()).oneshot(req).await.unwrap();
    let status = res.status();
    let ctype = res.headers().get("content-type").map(|v| v.to_str().unwrap().to_string()).unwrap_or_default();
    let bytes = axum::body::to_bytes(res.into_body(), 64 << 20).await.unwrap().to_vec();
    (status, ctype, bytes)
}

/// A GET with the response headers (a lookup that gives "" for a missing header).
async fn call_h(state: &Arc<AppState>, uri: &str) -> (StatusCode, String, Vec<u8>, impl Fn(&str) -> String) {
    let req = Request::builder().method("GET").uri(uri).body(Body::empty()).unwrap();
    let res = app(state.clone()).oneshot(req).await.unwrap();
    let (status, headers) = (res.status(), res.headers().clone());
    let bytes = axum::body::to_bytes(res.into_body(), 64 << 20).await.unwrap().to_vec();
    let get = move |k: &str| headers.get(k).map(|v| v.to_str().unwrap().to_string()).unwrap_or_default();
    (status, get("content-type"), bytes, get)
}

fn json(b: &[u8]) -> serde_json::Value {
    serde_json::from_slice(b).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(b)))
}

#[test]
fn pages_api_maps_and_path_checks() {
    support::runtime().block_on(async {
        let state = AppState::new(support::gt_config(Limits::default())).unwrap();

        let (st, _, b) = call(&state, "GET", "/healthz", None).await;
        assert_eq!(st, StatusCode::OK);
        let h = json(&b);
        assert_eq!((h["status"].as_str(), h["queue"]["workers"].as_u64()), (Some("ok"), Some(2)));

        let (st, _, b) = call(&state, "GET", "/api/info", None).await;
        assert_eq!(st, StatusCode::OK);
        let info = json(&b);
        assert_eq!(info["generators"][0]["id"], "ground-truth");
        assert_eq!(info["generators"][0]["supports_drive_itself"], true);
        assert!(info["generators"][0]["attention"].is_null());

        let (st, ctype, b) = call(&state, "GET", "/", None).await;
        assert_eq!(st, StatusCode::OK);
        assert!(ctype.starts_with("text/html"), "{ctype}");
        let html = String::from_utf8(b).unwrap();
        assert!(html.contains("/scene/w0-c0") && html.contains("--data DIR"), "gallery lists worlds and explains --data");

        let (st, _, b) = call(&state, "GET", "/scene/w12-c3", None).await;
        assert_eq!(st, StatusCode::OK);
        let html = String::from_utf8(b).unwrap();
        assert!(html.contains(r#"data-scene="w12-c3""#) && html.contains("/ui/js/scene.js"));

        let (st, ctype, b) = call(&state, "GET", "/scene/bogus", None).await;
        assert_eq!(st, StatusCode::NOT_FOUND);
        assert!(ctype.starts_with("text/html") && String::from_utf8_lossy(&b).contains("not of the form"));
        let (st, ctype, _) = call(&state, "GET", "/api/nowhere", None).await;
        assert_eq!((st, ctype.as_str()), (StatusCode::NOT_FOUND, "application/json"));

        let (st, ctype, b) = call(&state, "GET", "/ui/js/scene.js", None).await;
        assert_eq!(st, StatusCode::OK);
        assert!(ctype.contains("javascript") && String::from_utf8_lossy(&b).contains("new Client"));
        let (st, _, _) = call(&state, "GET", "/static/logo.svg", None).await;
        assert_eq!(st, StatusCode::OK);

        let (st, _, b) = call(&state, "GET", "/api/scenes/w1-c2?context=8", None).await;
        assert_eq!(st, StatusCode::OK, "{}", String::from_utf8_lossy(&b));
        let scene = json(&b);
        assert_eq!((scene["context_frames"].as_u64(), scene["has_world"].as_bool()), (Some(8), Some(true)));
        assert_eq!(scene["past"].as_array().unwrap().len(), 8);
        let last = &scene["past"][7];
        assert!(last["x"].as_f64().unwrap().abs() < 1e-9 && last["y"].as_f64().unwrap().abs() < 1e-9, "the past ends at the ego");
        let future = scene["recorded_future"].as_array().unwrap();
        assert_eq!(future.len(), drivingworld::scenes::SCENE_FRAMES - 8);
        assert_eq!(scene["map"]["width"], 640);

        let (st, ctype, b) = call(&state, "GET", "/api/scenes/w1-c2/context.png?context=8", None).await;
        assert_eq!((st, ctype.as_str()), (StatusCode::OK, "image/png"));
        let strip = image::load_from_memory(&b).unwrap();
        assert_eq!((strip.width(), strip.height()), (128, 8 * 64));
        let (st, _, b) = call(&state, "GET", "/api/scenes/w1-c2/map.png?context=8", None).await;
        assert_eq!(st, StatusCode::OK);
        let map = image::load_from_memory(&b).unwrap();
        assert_eq!((map.width(), map.height()), (640, 640));
        let (st, _, _) = call(&state, "GET", "/api/scenes/w1-c2/thumb.png", None).await;
        assert_eq!(st, StatusCode::OK);
        let (st, _, b) = call(&state, "GET", "/api/scenes/w1-c2?context=999", None).await;
        assert_eq!(st, StatusCode::BAD_REQUEST, "{}", String::from_utf8_lossy(&b));
        let (st, _, _) = call(&state, "GET", "/api/scenes/d-val-0", None).await;
        assert_eq!(st, StatusCode::NOT_FOUND, "no dataset loaded");

        // The recorded drive is on the road; veering 30 m to the left is not.
        let on: Vec<_> = future.iter().take(20).map(|p| serde_json::json!({ "x": p["x"], "y": p["y"] })).collect();
        let body = serde_json::json!({ "context_frames": 8, "points": on }).to_string();
        let (st, _, b) = call(&state, "POST", "/api/scenes/w1-c2/check", Some(&body)).await;
        assert_eq!(st, StatusCode::OK, "{}", String::from_utf8_lossy(&b));
        let r = json(&b);
        assert_eq!((r["available"].as_bool(), r["off_road"].as_array().unwrap().len()), (Some(true), 0), "{r}");
        let off: Vec<_> = (1..=20).map(|k| serde_json::json!({ "x": k as f64 * 0.5, "y": k as f64 * 1.5 })).collect();
        let body = serde_json::json!({ "context_frames": 8, "points": off }).to_string();
        let (_, _, b) = call(&state, "POST", "/api/scenes/w1-c2/check", Some(&body)).await;
        assert!(!json(&b)["off_road"].as_array().unwrap().is_empty());
        let (st, _, b) = call(&state, "POST", "/api/scenes/w1-c2/check", Some(r#"{"points":[],"extra":1}"#)).await;
        assert_eq!(st, StatusCode::BAD_REQUEST);
        assert!(String::from_utf8_lossy(&b).contains("unknown field `extra`"));

        let (st, _, _) = call(&state, "GET", "/api/rollouts/nope/export.gif", None).await;
        assert_eq!(st, StatusCode::GONE);
        state.begin_shutdown();
    });
}

#[test]
fn the_tiny_model_is_listed_with_its_attention_and_context_limits() {
    support::runtime().block_on(async {
        let mut cfg = support::gt_config(Limits::default());
        cfg.generators.insert(0, Arc::new(drivingworld::ModelGenerator::tiny(0, 640).unwrap()));
        let state = AppState::new(cfg).unwrap();
        let (st, _, b) = call(&state, "GET", "/api/info", None).await;
        assert_eq!(st, StatusCode::OK);
        let info = json(&b);
        let g = &info["generators"][0];
        assert_eq!((g["id"].as_str(), info["generators"][1]["id"].as_str()), (Some("tiny"), Some("ground-truth")));
        assert_eq!(g["attention"], serde_json::json!({ "kinds": ["temporal", "fusion", "internal"], "layers": 2, "internal_layers": 1, "heads": 4 }));
        assert_eq!(g["context"], serde_json::json!({ "min": 1, "max": 15, "default": 10 }));
        assert_eq!((g["needs_world"].as_bool(), g["stochastic"].as_bool()), (Some(false), Some(true)));
        assert_eq!(g["frame_size"], serde_json::json!({ "height": 64, "width": 128 }));

        // The scene page defaults to the first generator; its context limit applies.
        let (st, _, b) = call(&state, "GET", "/scene/w1-c0", None).await;
        assert_eq!(st, StatusCode::OK);
        assert!(String::from_utf8_lossy(&b).contains(r#"data-generator="tiny""#));
        let (st, _, b) = call(&state, "GET", "/api/scenes/w1-c0?generator=tiny", None).await;
        assert_eq!(st, StatusCode::OK, "{}", String::from_utf8_lossy(&b));
        let scene = json(&b);
        assert_eq!((scene["context_frames"].as_u64(), scene["max_context"].as_u64()), (Some(10), Some(15)));

        // The pose share per layer (paper Fig. 3): every fusion and internal layer, shares
        // in (0, 1), and balanced attention raising the first fusion layer's share.
        let (st, _, b) = call(&state, "GET", "/api/scenes/w1-c0/pose-share?generator=tiny&context=4", None).await;
        assert_eq!(st, StatusCode::OK, "{}", String::from_utf8_lossy(&b));
        let r = json(&b);
        assert_eq!((r["trained_with_ba"].as_bool(), r["frames"].as_u64()), (Some(true), Some(4)));
        let layers = r["layers"].as_array().unwrap();
        let kinds: Vec<(&str, u64)> = layers.iter().map(|l| (l["kind"].as_str().unwrap(), l["layer"].as_u64().unwrap())).collect();
        assert_eq!(kinds, [("fusion", 0), ("fusion", 1), ("internal", 0)]);
        for l in layers {
            for k in ["with_ba", "without_ba", "uniform"] {
                let v = l[k].as_f64().unwrap();
                assert!(v > 0.0 && v < 1.0, "{k} = {v} in {l}");
            }
        }
        assert!(layers[0]["with_ba"].as_f64() > layers[0]["without_ba"].as_f64(), "{}", layers[0]);
        // The GPT-2 baseline's full matrix: 3 frames of 34 tokens (+6 px of edge strips);
        // random weights here, labelled so.
        let (st, ctype, b, h) = call_h(&state, "/api/scenes/w1-c0/gpt2-attention.png?generator=tiny&context=3&layer=1&head=mean").await;
        assert_eq!((st, ctype.as_str()), (StatusCode::OK, "image/png"), "{}", String::from_utf8_lossy(&b));
        let img = image::load_from_memory(&b).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (3 * 34 + 6, 3 * 34 + 6));
        assert_eq!((h("x-dw-trained").as_str(), h("x-dw-frames").as_str(), h("x-dw-frame-tokens").as_str(), h("x-dw-layers").as_str()), ("false", "3", "34", "3"));
        assert!(h("x-dw-source").contains("random"));
        let (share, uniform): (f64, f64) = (h("x-dw-pose-share").parse().unwrap(), h("x-dw-uniform").parse().unwrap());
        assert!(share > 0.0 && (share - uniform).abs() < 0.5 * uniform, "random weights attend about evenly: {share} vs {uniform}");
        let px = |k: u32, q: u32| img.get_pixel(6 + k, 6 + q).0;
        assert_eq!(px(3 * 34 - 1, 0), [11, 14, 19], "causal: nothing above the diagonal");
        assert!(px(0, 0)[0] == 255 && px(0, 0)[2] < 100, "the first query's only key is a pose token: full weight, tinted orange: {:?}", px(0, 0));
        assert!(px(5, 40)[0] == px(5, 40)[2] && px(5, 40)[0] > 0, "image keys are grey: {:?}", px(5, 40));
        for (uri, want) in [
            ("/api/scenes/w1-c0/gpt2-attention.png?generator=tiny&layer=3", StatusCode::BAD_REQUEST),
            ("/api/scenes/w1-c0/gpt2-attention.png?generator=tiny&head=4", StatusCode::BAD_REQUEST),
            ("/api/scenes/w1-c0/gpt2-attention.png?generator=tiny&head=median", StatusCode::BAD_REQUEST),
            ("/api/scenes/w1-c0/gpt2-attention.png?generator=tiny&context=9", StatusCode::BAD_REQUEST),
            ("/api/scenes/w1-c0/gpt2-attention.png?generator=ground-truth", StatusCode::BAD_REQUEST),
            ("/api/scenes/w1-c0/pose-share?generator=ground-truth", StatusCode::BAD_REQUEST),
            ("/api/scenes/w1-c0/pose-share?generator=tiny&context=1", StatusCode::BAD_REQUEST),
            ("/api/scenes/w1-c0/pose-share?generator=tiny&context=16", StatusCode::BAD_REQUEST),
            ("/api/scenes/w1-c0/pose-share?generator=nope", StatusCode::NOT_FOUND),
            ("/api/scenes/d-test-0/pose-share?generator=tiny", StatusCode::NOT_FOUND),
        ] {
            let (st, _, b) = call(&state, "GET", uri, None).await;
            assert_eq!(st, want, "{uri}: {}", String::from_utf8_lossy(&b));
            assert!(json(&b)["error"].as_str().is_some_and(|e| !e.is_empty()), "{uri}");
        }
        state.begin_shutdown();
    });
}
