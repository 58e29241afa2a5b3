//! The explorer's websocket protocol on loopback: each bad input gets a clear error or
//! a clean stop, generation stops within one frame of a cancel or a disconnect, a full
//! queue answers `busy`, and the server keeps serving everyone else.

mod support;

use drivingworld::protocol::{ErrorCode, ServerMessage};
use futures_util::SinkExt;
use drivingworld::{
    spawn, AttentionInfo, AttentionKind, AttentionMap, Head, BranchFrame, BranchSpec, ContextLimits, Generator, GeneratorInfo, Limits,
    PoseSource, RolloutRequest, RolloutStream,
};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};
use support::{gt_config, http_get, rollout, runtime, Got, WsClient};

fn done_status(m: &ServerMessage) -> Option<&str> {
    match m {
        ServerMessage::Done { status, .. } => Some(status),
        _ => None,
    }
}

#[test]
fn a_rollout_streams_every_frame_with_truth_then_a_summary_and_exports() {
    runtime().block_on(async {
        let server = spawn(gt_config(Limits::default()), "127.0.0.1:0").await.unwrap();
        let (mut c, hello) = WsClient::connect(&server.ws_url()).await.unwrap();
        let ServerMessage::Hello { generators, limits, protocol, .. } = hello else { unreachable!() };
        assert_eq!((protocol, generators[0].id.as_str(), limits.max_frames), (1, "ground-truth", 640));

        c.send_json(&rollout("a", "w2-c0", 6, &[0.0, 0.01])).await.unwrap();
        let (started, _) = c.until(|m| matches!(m, ServerMessage::Started { .. })).await.unwrap();
        let ServerMessage::Started { branches, frames, frame_size, .. } = started else { unreachable!() };
        assert_eq!((branches.len(), frames, frame_size.width, frame_size.height), (2, 6, 128, 64));
        assert!(branches.iter().all(|b| b.truth));
        let (done, got) = c.until(|m| done_status(m).is_some()).await.unwrap();
        assert_eq!(got.len(), 2 * 2 * 6, "generated + truth, per branch, per frame");
        let mut last_index = [0usize; 2];
        for (h, parts) in &got {
            assert_eq!(h.id, "a");
            assert!(h.index >= last_index[h.branch], "frames arrive in order");
            last_index[h.branch] = h.index;
            let img = image::load_from_memory(&parts[0]).unwrap();
            assert_eq!((img.width(), img.height()), (128, 64));
            if h.layer == "truth" {
                // The ground-truth generator IS the truth: identical, PSNR infinite (null).
                assert_eq!((h.mse, h.psnr_db), (Some(0.0), None));
            }
        }
        // Different paths give different frames once they diverge.
        let last = |b: usize| got.iter().rev().find(|(h, _)| h.branch == b && h.layer == "generated").unwrap().1[0].clone();
        assert_ne!(last(0), last(1));
        let ServerMessage::Done { status, frames, branches, exports, frames_per_s, .. } = done else { unreachable!() };
        assert_eq!((status.as_str(), frames), ("complete", 6));
        assert!(branches.iter().all(|b| b.identical_frames == 6 && b.mean_psnr_db.is_none()));
        assert!(frames_per_s.unwrap() > 0.0);

        let (st, ctype, gif) = http_get(server.addr, &format!("{}?branches=0,1", exports.gif)).await.unwrap();
        assert_eq!((st, ctype.as_str()), (200, "image/gif"));
        assert!(gif.starts_with(b"GIF89a"));
        let frames = image::codecs::gif::GifDecoder::new(std::io::Cursor::new(&gif)).unwrap();
        let n = image::AnimationDecoder::into_frames(frames).count();
        assert_eq!(n, 10 + 6, "context frames then the future");
        // The same frames as MP4 when the server has ffmpeg (CI installs it); 501 without.
        let mp4_url = format!("{}?branches=0,1", exports.gif.replace("export.gif", "export.mp4"));
        let (st, ctype, mp4) = http_get(server.addr, &mp4_url).await.unwrap();
        match &exports.mp4 {
            Some(url) => {
                assert_eq!(url, &exports.gif.replace("export.gif", "export.mp4"));
                assert_eq!((st, ctype.as_str(), &mp4[4..8]), (200, "video/mp4", &b"ftyp"[..]));
            }
            None => assert_eq!(st, 501, "{}", String::from_utf8_lossy(&mp4)),
        }
        let (st, _, json) = http_get(server.addr, &exports.sidecar).await.unwrap();
        assert_eq!(st, 200);
        let side: serde_json::Value = serde_json::from_slice(&json).unwrap();
        assert_eq!(side["branches"][1]["frames"].as_array().unwrap().len(), 6);
        assert_eq!(side["branches"][0]["frames"][0]["identical_to_truth"], true);
        assert_eq!(side["request"]["scene"], "w2-c0");
        server.stop().await.unwrap();
    });
}

#[test]
fn malformed_json_unknown_fields_and_bad_numbers_get_clear_errors_on_a_live_socket() {
    runtime().block_on(async {
        let server = spawn(gt_config(Limits::default()), "127.0.0.1:0").await.unwrap();
        let (mut c, _) = WsClient::connect(&server.ws_url()).await.unwrap();
        let cases: Vec<(String, ErrorCode, &str)> = vec![
            ("{not json".into(), ErrorCode::BadJson, "malformed JSON"),
            ("[1,2]".into(), ErrorCode::BadRequest, "JSON object"),
            (r#"{"type":"teleport"}"#.into(), ErrorCode::BadRequest, "unknown message type"),
            (r#"{"id":"x"}"#.into(), ErrorCode::BadRequest, "missing \"type\""),
            (r#"{"type":"rollout","id":"x","scene":"w0-c0","frames":3,"paths":[],"warp":9}"#.into(), ErrorCode::BadRequest, "unknown field `warp`"),
            (
                r#"{"type":"rollout","id":"x","scene":"w0-c0","frames":1,"paths":[{"points":[{"x":1,"y":0,"z":2}]}]}"#.into(),
                ErrorCode::BadRequest,
                "paths[0].points[0]",
            ),
            (r#"{"type":"rollout","id":"x","scene":"w0-c0","frames":1,"paths":[{"points":[{"x":NaN,"y":0}]}]}"#.into(), ErrorCode::BadJson, "NaN"),
            (r#"{"type":"rollout","id":"x","scene":"w0-c0","frames":1,"paths":[{"points":[{"x":null,"y":0}]}]}"#.into(), ErrorCode::BadRequest, "paths[0].points[0].x"),
            (r#"{"type":"rollout","id":"x","scene":"w0-c0","frames":1,"paths":[{"points":[{"x":1e999,"y":0}]}]}"#.into(), ErrorCode::BadJson, "number out of range"),
            (rollout("x", "w0-c0", 641, &[0.0]).to_string(), ErrorCode::BadRequest, "frames must be in 1..=640"),
            (rollout("x", "nowhere", 3, &[0.0]).to_string(), ErrorCode::NotFound, "not of the form"),
            (r#"{"type":"rollout","id":"x","scene":"w0-c0","frames":2,"paths":[{"points":[{"x":1,"y":0},{"x":9,"y":0}]}]}"#.into(), ErrorCode::BadRequest, "point 1 of path 0 implies 80.0 m/s"),
            (r#"{"type":"rollout","id":"x","scene":"w0-c0","frames":5,"paths":[{"points":[{"x":1,"y":0}]}]}"#.into(), ErrorCode::BadRequest, "1 points for 5 frames"),
            (r#"{"type":"rollout","id":"x","scene":"w0-c0","frames":1,"paths":[{"points":[{"x":1,"y":0}]}],"sampling":{"top_p":0}}"#.into(), ErrorCode::BadRequest, "top_p"),
            (r#"{"type":"rollout","id":"x","scene":"w0-c0","frames":1,"paths":[{"points":[{"x":1,"y":0}]}],"attention":true}"#.into(), ErrorCode::Unsupported, "no attention"),
            (r#"{"type":"rollout","id":"x","scene":"w0-c0","frames":1,"generator":"gpt-9"}"#.into(), ErrorCode::NotFound, "no generator `gpt-9`"),
            (r#"{"type":"cancel","id":"nothing"}"#.into(), ErrorCode::NotFound, "no such rollout"),
        ];
        for (msg, code, needle) in cases {
            c.send_text(msg.clone()).await.unwrap();
            let e = c.error().await.unwrap();
            assert_eq!(e.code, code, "{msg}: {e:?}");
            let text = format!("{} {}", e.message, e.at.clone().unwrap_or_default());
            assert!(text.contains(needle), "{msg}: `{text}` lacks `{needle}`");
        }
        c.ws.send(tokio_tungstenite::tungstenite::Message::Binary(vec![1, 2, 3].into())).await.unwrap();
        assert_eq!(c.error().await.unwrap().code, ErrorCode::BadRequest);
        // Still serving, and a real rollout works on the same socket.
        c.alive().await.unwrap();
        c.send_json(&rollout("ok", "w0-c0", 2, &[0.0])).await.unwrap();
        let (done, _) = c.until(|m| done_status(m).is_some()).await.unwrap();
        assert_eq!(done_status(&done), Some("complete"));
        assert_eq!(server.state.engine().stats.rollouts_failed.load(Ordering::Relaxed), 0);
        server.stop().await.unwrap();
    });
}

#[test]
fn oversize_messages_and_a_million_point_path_stop_cleanly_and_others_keep_working() {
    runtime().block_on(async {
        let server = spawn(gt_config(Limits::default()), "127.0.0.1:0").await.unwrap();
        let (mut other, _) = WsClient::connect(&server.ws_url()).await.unwrap();

        // Over the soft limit: an error, and the socket stays open.
        let (mut c, _) = WsClient::connect(&server.ws_url()).await.unwrap();
        let big = format!(r#"{{"type":"ping","pad":"{}"}}"#, "x".repeat(3 << 20));
        c.send_text(big).await.unwrap();
        let e = c.error().await.unwrap();
        assert_eq!(e.code, ErrorCode::TooLarge, "{e:?}");
        assert!(e.message.contains("limit"), "{e:?}");
        c.alive().await.unwrap();

        // Too many points (but under the size limits): named and refused.
        let many: Vec<String> = (1..=20_000).map(|k| format!(r#"{{"x":{},"y":0}}"#, k as f64 * 0.001)).collect();
        c.send_text(format!(r#"{{"type":"rollout","id":"m","scene":"w0-c0","frames":10,"paths":[{{"points":[{}]}}]}}"#, many.join(","))).await.unwrap();
        let e = c.error().await.unwrap();
        assert_eq!((e.code, e.at.as_deref()), (ErrorCode::TooLarge, Some("paths[0].points")), "{e:?}");
        c.alive().await.unwrap();

        // 10^6 points: over the hard limit, the connection is closed with 1009.
        let pts: Vec<String> = (1..=1_000_000).map(|k| format!(r#"{{"x":{:.3},"y":0}}"#, k as f64 * 0.001)).collect();
        let huge = format!(r#"{{"type":"rollout","id":"h","scene":"w0-c0","frames":10,"paths":[{{"points":[{}]}}]}}"#, pts.join(","));
        assert!(huge.len() > Limits::default().hard_message_bytes);
        let _ = c.send_text(huge).await; // the server may close before it has read it all
        let t0 = Instant::now();
        loop {
            match c.next().await {
                Ok(Got::Closed(code)) => {
                    eprintln!("the 10^6-point message: closed with {code:?}");
                    if let Some((code, reason)) = code {
                        assert_eq!(code, 1009, "{reason}");
                        assert!(reason.contains("too big"), "{reason}");
                    }
                    break;
                }
                Ok(_) => assert!(t0.elapsed() < Duration::from_secs(10)),
                Err(e) => {
                    eprintln!("the 10^6-point message: connection reset ({e})");
                    break; // reset while writing: also a clean stop for the server
                }
            }
        }
        // The other client never noticed.
        other.alive().await.unwrap();
        other.send_json(&rollout("o", "w0-c0", 2, &[0.0])).await.unwrap();
        assert_eq!(done_status(&other.until(|m| done_status(m).is_some()).await.unwrap().0), Some("complete"));
        server.stop().await.unwrap();
    });
}

/// A world-free generator that makes flat-colour frames slowly (and can panic).
struct Slow {
    frame_ms: u64,
    panic_at: Option<usize>,
}

struct SlowStream {
    k: usize,
    frames: usize,
    frame_ms: u64,
    panic_at: Option<usize>,
    poses: Vec<Vec<dw_data::Pose>>,
    attention: bool,
}

impl Generator for Slow {
    fn info(&self) -> GeneratorInfo {
        GeneratorInfo {
            id: "slow".into(),
            name: "Slow test generator".into(),
            description: "flat frames".into(),
            checkpoint: Some("0123456789abcdef".into()),
            frame_size: dw_data::FrameSize { height: 16, width: 32 },
            context: ContextLimits { min: 1, max: 8, default: 2 },
            max_frames: 1000,
            max_branches: 4,
            stochastic: true,
            needs_world: false,
            supports_drive_itself: false,
            attention: Some(AttentionInfo { kinds: vec![AttentionKind::Temporal], layers: 2, internal_layers: 0, heads: 1 }),
        }
    }

    fn start(&self, req: &RolloutRequest) -> anyhow::Result<Box<dyn RolloutStream>> {
        let poses = req
            .branches
            .iter()
            .map(|b| match b {
                BranchSpec::Path { poses, .. } => poses.clone(),
                BranchSpec::DriveItself { .. } => vec![req.context.last_pose(); req.frames],
            })
            .collect();
        Ok(Box::new(SlowStream { k: 0, frames: req.frames, frame_ms: self.frame_ms, panic_at: self.panic_at, poses, attention: req.attention }))
    }
}

impl RolloutStream for SlowStream {
    fn next_frame(&mut self) -> anyhow::Result<Option<Vec<BranchFrame>>> {
        if self.k >= self.frames {
            return Ok(None);
        }
        if self.panic_at == Some(self.k) {
            panic!("test generator panics at frame {}", self.k);
        }
        std::thread::sleep(Duration::from_millis(self.frame_ms));
        let k = self.k;
        self.k += 1;
        Ok(Some(
            self.poses
                .iter()
                .map(|p| BranchFrame {
                    image: image::RgbImage::from_pixel(32, 16, image::Rgb([(k * 7) as u8, 100, 200])),
                    pose: p[k],
                    pose_source: PoseSource::Given,
                    attention: if self.attention {
                        (0..2).map(|layer| AttentionMap { kind: AttentionKind::Temporal, layer, head: Head::Index(0), rows: 4, cols: 8, values: (0..32).map(|v| v as f32 * 0.1).collect() }).collect()
                    } else {
                        Vec::new()
                    },
                    matrices: Vec::new(),
                })
                .collect(),
        ))
    }
}

fn slow_config(frame_ms: u64, workers: usize, queue: usize, panic_at: Option<usize>) -> drivingworld::ServerConfig {
    let mut cfg = gt_config(Limits { workers, queue_capacity: queue, ..Limits::default() });
    cfg.generators = vec![Arc::new(Slow { frame_ms, panic_at })];
    cfg
}

#[test]
fn cancel_and_disconnect_stop_generation_within_one_frame() {
    runtime().block_on(async {
        let server = spawn(slow_config(20, 2, 4, None), "127.0.0.1:0").await.unwrap();
        let stats = &server.state.engine().stats;

        // Cancel by message.
        let (mut c, _) = WsClient::connect(&server.ws_url()).await.unwrap();
        c.send_json(&rollout("c", "w0-c0", 400, &[0.0])).await.unwrap();
        let mut seen = 0;
        while seen < 3 {
            if let Got::Frame(..) = c.next().await.unwrap() {
                seen += 1;
            }
        }
        let at_cancel = stats.frames_generated.load(Ordering::Relaxed);
        c.send_text(r#"{"type":"cancel","id":"c"}"#).await.unwrap();
        let (done, _) = c.until(|m| done_status(m).is_some()).await.unwrap();
        assert_eq!(done_status(&done), Some("cancelled"));
        let after = stats.frames_generated.load(Ordering::Relaxed);
        assert!(after <= at_cancel + 2, "{} frames made after the cancel", after - at_cancel);

        // A new rollout replaces the running one.
        c.send_json(&rollout("r1", "w0-c0", 400, &[0.0])).await.unwrap();
        c.until(|m| matches!(m, ServerMessage::Started { .. })).await.unwrap();
        c.send_json(&rollout("r2", "w0-c0", 3, &[0.0])).await.unwrap();
        let (m, _) = c.until(|m| matches!(m, ServerMessage::Done { id, .. } if id == "r1")).await.unwrap();
        assert_eq!(done_status(&m), Some("cancelled"));
        let (m, _) = c.until(|m| matches!(m, ServerMessage::Done { id, .. } if id == "r2")).await.unwrap();
        assert_eq!(done_status(&m), Some("complete"));

        // Disconnect mid-stream: the worker notices within a frame.
        c.send_json(&rollout("d", "w0-c0", 400, &[0.0, 0.01])).await.unwrap();
        let mut seen = 0;
        while seen < 4 {
            if let Got::Frame(..) = c.next().await.unwrap() {
                seen += 1;
            }
        }
        drop(c);
        let t0 = Instant::now();
        while server.state.pool.status().running > 0 {
            assert!(t0.elapsed() < Duration::from_secs(3), "the rollout kept running after the disconnect");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        let settled = stats.frames_generated.load(Ordering::Relaxed);
        tokio::time::sleep(Duration::from_millis(200)).await;
        assert_eq!(stats.frames_generated.load(Ordering::Relaxed), settled);
        assert!(stats.rollouts_cancelled.load(Ordering::Relaxed) >= 3);
        server.stop().await.unwrap();
    });
}

#[test]
fn a_full_queue_answers_busy_and_reports_positions() {
    runtime().block_on(async {
        let server = spawn(slow_config(25, 1, 1, None), "127.0.0.1:0").await.unwrap();
        let url = server.ws_url();
        let (mut a, _) = WsClient::connect(&url).await.unwrap();
        let (mut b, _) = WsClient::connect(&url).await.unwrap();
        let (mut c, _) = WsClient::connect(&url).await.unwrap();
        a.send_json(&rollout("a", "w0-c0", 200, &[0.0])).await.unwrap();
        a.until(|m| matches!(m, ServerMessage::Started { .. })).await.unwrap();
        b.send_json(&rollout("b", "w0-c0", 3, &[0.0])).await.unwrap();
        let (q, _) = b.until(|m| matches!(m, ServerMessage::Queued { .. })).await.unwrap();
        assert_eq!(q, ServerMessage::Queued { id: "b".into(), ahead: 0 });
        c.send_json(&rollout("c", "w0-c0", 3, &[0.0])).await.unwrap();
        let e = c.error().await.unwrap();
        assert_eq!(e.code, ErrorCode::Busy, "{e:?}");
        assert!(e.message.contains("busy"), "{e:?}");
        // Freeing the worker lets the queued one run.
        a.send_text(r#"{"type":"cancel"}"#).await.unwrap();
        let (m, _) = b.until(|m| done_status(m).is_some()).await.unwrap();
        assert_eq!(done_status(&m), Some("complete"));
        c.send_json(&rollout("c2", "w0-c0", 2, &[0.0])).await.unwrap();
        assert_eq!(done_status(&c.until(|m| done_status(m).is_some()).await.unwrap().0), Some("complete"));
        assert!(server.state.engine().stats.busy_rejections.load(Ordering::Relaxed) >= 1);
        server.stop().await.unwrap();
    });
}

#[test]
fn attention_maps_travel_as_extra_parts_when_asked_for() {
    runtime().block_on(async {
        let server = spawn(slow_config(1, 1, 4, None), "127.0.0.1:0").await.unwrap();
        let (mut c, _) = WsClient::connect(&server.ws_url()).await.unwrap();
        let mut req = rollout("att", "w0-c0", 2, &[0.0]);
        req["attention"] = serde_json::json!(true);
        c.send_json(&req).await.unwrap();
        let (_, frames) = c.until(|m| done_status(m).is_some()).await.unwrap();
        let generated: Vec<_> = frames.iter().filter(|(h, _)| h.layer == "generated").collect();
        assert_eq!(generated.len(), 2);
        for (h, parts) in generated {
            assert_eq!(h.parts.len(), 3, "{:?}", h.parts);
            assert_eq!((h.parts[1].kind, h.parts[2].layer), (Some(AttentionKind::Temporal), Some(1)));
            assert!((h.parts[1].max.unwrap() - 3.1).abs() < 1e-5);
            let map = image::load_from_memory(&parts[1]).unwrap().to_luma8();
            assert_eq!((map.width(), map.height(), map.get_pixel(7, 3).0[0]), (8, 4, 255));
        }
        server.stop().await.unwrap();
    });
}

#[test]
fn a_panicking_generator_fails_its_rollout_and_the_worker_survives() {
    runtime().block_on(async {
        let server = spawn(slow_config(1, 1, 4, Some(2)), "127.0.0.1:0").await.unwrap();
        let (mut c, _) = WsClient::connect(&server.ws_url()).await.unwrap();
        c.send_json(&rollout("p", "w0-c0", 5, &[0.0])).await.unwrap();
        let e = c.error().await.unwrap();
        assert_eq!(e.code, ErrorCode::Internal);
        assert!(e.message.contains("panicked"), "{e:?}");
        // The single worker still runs rollouts (this one never reaches frame 2).
        c.send_json(&rollout("q", "w0-c0", 2, &[0.0])).await.unwrap();
        assert_eq!(done_status(&c.until(|m| done_status(m).is_some()).await.unwrap().0), Some("complete"));
        server.stop().await.unwrap();
    });
}

#[test]
fn ground_truth_drives_itself_along_the_recorded_drive() {
    runtime().block_on(async {
        let server = spawn(gt_config(Limits::default()), "127.0.0.1:0").await.unwrap();
        let (mut c, _) = WsClient::connect(&server.ws_url()).await.unwrap();
        c.send_json(&serde_json::json!({ "type": "rollout", "id": "di", "scene": "w4-c1", "frames": 5, "drive_itself": true, "ground_truth": false })).await.unwrap();
        let (done, frames) = c.until(|m| done_status(m).is_some()).await.unwrap();
        assert_eq!(done_status(&done), Some("complete"));
        assert_eq!(frames.len(), 5);
        let (st, _, body) = http_get(server.addr, "/api/scenes/w4-c1").await.unwrap();
        assert_eq!(st, 200);
        let scene: serde_json::Value = serde_json::from_slice(&body).unwrap();
        for (h, _) in &frames {
            assert_eq!(h.pose_source, PoseSource::Predicted);
            let rec = &scene["recorded_future"][h.index];
            assert!((h.ego.x - rec["x"].as_f64().unwrap()).abs() < 1e-6 && (h.ego.y - rec["y"].as_f64().unwrap()).abs() < 1e-6);
        }
        server.stop().await.unwrap();
    });
}

#[test]
fn dataset_clips_are_scenes() {
    let dir = tempfile::tempdir().unwrap();
    let cam = support::test_camera();
    let mut w = dw_data::DatasetWriter::create(dir.path(), &["val"]).unwrap();
    w.split("val").unwrap().write_clip(&dw_world::record_clip(&dw_world::World::generate(9), 0, 20, &cam).unwrap()).unwrap();
    w.finish(dw_data::DatasetInfo::default()).unwrap();
    runtime().block_on(async {
        let mut cfg = gt_config(Limits::default());
        cfg.data = Some(dir.path().to_path_buf());
        let server = spawn(cfg, "127.0.0.1:0").await.unwrap();
        let (st, _, body) = http_get(server.addr, "/api/scenes").await.unwrap();
        assert_eq!(st, 200);
        let list: serde_json::Value = serde_json::from_slice(&body).unwrap();
        assert!(list["scenes"].as_array().unwrap().iter().any(|s| s["id"] == "d-val-0"), "{list}");
        let (mut c, _) = WsClient::connect(&server.ws_url()).await.unwrap();
        c.send_json(&rollout("d", "d-val-0", 4, &[0.0])).await.unwrap();
        let (done, frames) = c.until(|m| done_status(m).is_some()).await.unwrap();
        assert_eq!(done_status(&done), Some("complete"), "{done:?}");
        assert_eq!(frames.len(), 8);
        c.send_json(&serde_json::json!({ "type": "rollout", "id": "e", "scene": "d-val-5", "frames": 1, "paths": [{ "points": [{ "x": 1, "y": 0 }] }] })).await.unwrap();
        let e = c.error().await.unwrap();
        assert!(e.message.contains("no clip 5"), "{e:?}");
        server.stop().await.unwrap();
    });
}

#[test]
fn shutdown_closes_open_websockets_and_stops_running_rollouts() {
    runtime().block_on(async {
        let server = spawn(slow_config(20, 1, 4, None), "127.0.0.1:0").await.unwrap();
        let (mut c, _) = WsClient::connect(&server.ws_url()).await.unwrap();
        c.send_json(&rollout("s", "w0-c0", 500, &[0.0])).await.unwrap();
        c.until(|m| matches!(m, ServerMessage::Started { .. })).await.unwrap();
        let t0 = Instant::now();
        server.stop().await.unwrap();
        assert!(t0.elapsed() < Duration::from_secs(8), "shutdown took {:?}", t0.elapsed());
        loop {
            match c.next().await {
                Ok(Got::Closed(code)) => {
                    if let Some((code, _)) = code {
                        assert_eq!(code, 1001);
                    }
                    break;
                }
                Ok(_) => {}
                Err(_) => break,
            }
        }
    });
}

/// The tiny random world model (first, the default) and the ground truth, fast camera.
fn tiny_config(limits: Limits) -> drivingworld::ServerConfig {
    let mut cfg = gt_config(limits.clone());
    cfg.generators.insert(0, Arc::new(drivingworld::ModelGenerator::tiny(0, limits.max_frames).unwrap()));
    cfg
}

#[test]
fn a_model_rollout_streams_frames_that_follow_the_path_with_truth_to_compare() {
    runtime().block_on(async {
        let server = spawn(tiny_config(Limits::default()), "127.0.0.1:0").await.unwrap();
        let (mut c, hello) = WsClient::connect(&server.ws_url()).await.unwrap();
        let ServerMessage::Hello { generators, .. } = hello else { unreachable!() };
        assert_eq!(generators.iter().map(|g| g.id.as_str()).collect::<Vec<_>>(), ["tiny", "ground-truth"]);
        let tiny = &generators[0];
        assert!(tiny.stochastic && tiny.supports_drive_itself && tiny.checkpoint.as_ref().is_some_and(|h| h.len() == 64));
        let att = tiny.attention.as_ref().unwrap();
        assert_eq!(att.kinds, vec![AttentionKind::Temporal, AttentionKind::Fusion, AttentionKind::Internal]);

        let req = rollout("m", "w2-c0", 6, &[0.0, 0.02]);
        c.send_json(&req).await.unwrap();
        let (started, _) = c.until(|m| matches!(m, ServerMessage::Started { .. })).await.unwrap();
        let ServerMessage::Started { generator, checkpoint, frame_size, branches, .. } = started else { unreachable!() };
        assert_eq!((generator.as_str(), checkpoint.as_ref(), frame_size.width, frame_size.height, branches.len()), ("tiny", tiny.checkpoint.as_ref(), 128, 64, 2));
        let (done, got) = c.until(|m| done_status(m).is_some()).await.unwrap();
        assert_eq!(got.len(), 2 * 2 * 6, "generated + truth, per branch, per frame");
        for (h, parts) in &got {
            let img = image::load_from_memory(&parts[0]).unwrap();
            assert_eq!((img.width(), img.height()), (128, 64));
            if h.layer == "generated" {
                // The given path, exactly: point k of the request is the ego pose of frame k.
                let want = &req["paths"][h.branch]["points"][h.index];
                assert_eq!(h.pose_source, PoseSource::Given);
                assert!((h.ego.x - want["x"].as_f64().unwrap()).abs() < 1e-9 && (h.ego.y - want["y"].as_f64().unwrap()).abs() < 1e-9, "{:?} vs {want}", h.ego);
                assert_eq!(parts.len(), 1, "no attention unless asked");
            } else {
                assert!(h.mse.unwrap() > 0.0 && h.psnr_db.unwrap().is_finite(), "a random model is not the truth");
            }
        }
        let ServerMessage::Done { status, frames, frames_per_s, branches, .. } = done else { unreachable!() };
        assert_eq!((status.as_str(), frames), ("complete", 6));
        assert!(frames_per_s.unwrap() > 0.0 && branches.iter().all(|b| b.mean_psnr_db.is_some()));
        server.stop().await.unwrap();
    });
}

#[test]
fn a_model_driving_itself_reports_predicted_poses_that_are_one_token_step_apart() {
    runtime().block_on(async {
        let server = spawn(tiny_config(Limits::default()), "127.0.0.1:0").await.unwrap();
        let (mut c, _) = WsClient::connect(&server.ws_url()).await.unwrap();
        let mut req = rollout("di", "w1-c0", 8, &[0.0]);
        req["drive_itself"] = serde_json::json!(true);
        req["ground_truth"] = serde_json::json!(false);
        c.send_json(&req).await.unwrap();
        let (done, got) = c.until(|m| done_status(m).is_some()).await.unwrap();
        assert_eq!(done_status(&done), Some("complete"));
        let driven: Vec<_> = got.iter().filter(|(h, _)| h.branch == 1).map(|(h, _)| h).collect();
        assert_eq!(driven.len(), 8);
        assert!(got.iter().filter(|(h, _)| h.branch == 0).all(|(h, _)| h.pose_source == PoseSource::Given));
        // Each predicted pose is the previous one moved by one pose-token step: forward
        // 0..3.2 m, sideways at most 3.3 cm, turning at most 6.4 degrees (the 10 Hz bins).
        let mut prev = dw_data::Pose::new(0.0, 0.0, 0.0); // the last context pose, in its ego frame
        for h in driven {
            assert_eq!(h.pose_source, PoseSource::Predicted);
            let now = dw_data::Pose::new(h.ego.x, h.ego.y, h.ego.yaw.unwrap());
            let (dx, dy, dyaw) = prev.relative(&now);
            assert!((-1e-9..=3.2).contains(&dx) && dy.abs() <= 0.033 && dyaw.abs().to_degrees() <= 6.4 + 1e-9, "step {dx} {dy} {dyaw}");
            prev = now;
        }
        server.stop().await.unwrap();
    });
}

#[test]
fn a_model_rollout_is_reproducible_by_seed_and_stops_on_cancel() {
    runtime().block_on(async {
        let server = spawn(tiny_config(Limits::default()), "127.0.0.1:0").await.unwrap();
        let stats = &server.state.engine().stats;
        let (mut c, _) = WsClient::connect(&server.ws_url()).await.unwrap();
        let run = |id: &str, seed: u64| {
            let mut r = rollout(id, "w0-c0", 4, &[0.01]);
            r["seed"] = serde_json::json!(seed);
            r["ground_truth"] = serde_json::json!(false);
            r
        };
        let mut pngs = Vec::new();
        for (id, seed) in [("s1", 5), ("s2", 5), ("s3", 6)] {
            c.send_json(&run(id, seed)).await.unwrap();
            let (_, got) = c.until(|m| done_status(m).is_some()).await.unwrap();
            pngs.push(got.into_iter().map(|(_, p)| p[0].clone()).collect::<Vec<_>>());
        }
        assert_eq!(pngs[0], pngs[1], "same seed, same frames");
        assert_ne!(pngs[0], pngs[2], "another seed, other frames");

        c.send_json(&rollout("long", "w0-c0", 400, &[0.0])).await.unwrap();
        let mut seen = 0;
        while seen < 3 {
            if let Got::Frame(..) = c.next().await.unwrap() {
                seen += 1;
            }
        }
        let at_cancel = stats.frames_generated.load(Ordering::Relaxed);
        c.send_text(r#"{"type":"cancel","id":"long"}"#).await.unwrap();
        let (done, _) = c.until(|m| done_status(m).is_some()).await.unwrap();
        assert_eq!(done_status(&done), Some("cancelled"));
        assert!(stats.frames_generated.load(Ordering::Relaxed) <= at_cancel + 2, "the model kept generating after the cancel");
        server.stop().await.unwrap();
    });
}

#[test]
fn model_attention_maps_arrive_for_the_chosen_block_layer_and_head() {
    runtime().block_on(async {
        let server = spawn(tiny_config(Limits::default()), "127.0.0.1:0").await.unwrap();
        let (mut c, _) = WsClient::connect(&server.ws_url()).await.unwrap();
        for (sel, want) in [
            (None, (AttentionKind::Temporal, 0, Head::Index(0))),
            (Some(serde_json::json!({ "kind": "internal", "layer": 0, "head": 3 })), (AttentionKind::Internal, 0, Head::Index(3))),
            (Some(serde_json::json!({ "kind": "fusion", "layer": 1, "head": 2 })), (AttentionKind::Fusion, 1, Head::Index(2))),
            (Some(serde_json::json!({ "kind": "fusion", "layer": 0, "head": "mean" })), (AttentionKind::Fusion, 0, Head::MEAN)),
            (Some(serde_json::json!({ "kind": "internal", "layer": 0, "head": "max" })), (AttentionKind::Internal, 0, Head::MAX)),
        ] {
            let mut req = rollout("att", "w0-c0", 3, &[0.0, 0.02]);
            req["attention"] = serde_json::json!(true);
            req["ground_truth"] = serde_json::json!(false);
            if let Some(s) = sel {
                req["attention_map"] = s;
            }
            c.send_json(&req).await.unwrap();
            let (done, got) = c.until(|m| done_status(m).is_some()).await.unwrap();
            assert_eq!(done_status(&done), Some("complete"), "{done:?}");
            assert_eq!(got.len(), 2 * 3);
            for (h, parts) in &got {
                assert_eq!(h.parts.len(), 3, "{:?}", h.parts);
                let p = &h.parts[1];
                assert_eq!((p.name.as_str(), p.kind, p.layer, p.head), ("attention", Some(want.0), Some(want.1), Some(want.2)));
                assert!(p.max.unwrap() > 0.0);
                let map = image::load_from_memory(&parts[1]).unwrap().to_luma8();
                assert_eq!((map.width(), map.height()), (8, 4), "one value per image token (4x8 grid)");
                assert!(map.pixels().any(|px| px.0[0] == 255));
                // The weights behind the map: one row per query token (2 pose + 32 image),
                // each row scaled to its own maximum.
                let p = &h.parts[2];
                assert_eq!((p.name.as_str(), p.kind, p.layer, p.head), ("attention_matrix", Some(want.0), Some(want.1), Some(want.2)));
                let m = image::load_from_memory(&parts[2]).unwrap().to_luma8();
                assert_eq!(m.height(), 34, "rows: the frame's query tokens");
                match want.0 {
                    AttentionKind::Temporal => assert!((1..=16).contains(&m.width()), "cols: window frames, got {}", m.width()),
                    _ => assert_eq!(m.width(), 34, "cols: the frame's key tokens"),
                }
                for q in 0..m.height() {
                    assert_eq!((0..m.width()).map(|k| m.get_pixel(k, q).0[0]).max(), Some(255), "row {q} peaks at white");
                    if want.0 == AttentionKind::Internal {
                        assert!((q + 1..m.width()).all(|k| m.get_pixel(k, q).0[0] == 0), "internal row {q} is causal");
                    }
                }
            }
        }
        // Selections the model does not have are errors naming the field.
        let mut req = rollout("bad", "w0-c0", 2, &[0.0]);
        req["attention"] = serde_json::json!(true);
        req["attention_map"] = serde_json::json!({ "kind": "internal", "layer": 1, "head": 0 });
        c.send_json(&req).await.unwrap();
        let e = c.error().await.unwrap();
        assert_eq!((e.code, e.at.as_deref()), (ErrorCode::BadRequest, Some("attention_map.layer")), "{e:?}");
        assert!(e.message.contains("layers 0..1"), "{e:?}");
        req["attention_map"] = serde_json::json!({ "kind": "temporal", "layer": 0, "head": 9 });
        c.send_json(&req).await.unwrap();
        assert_eq!(c.error().await.unwrap().at.as_deref(), Some("attention_map.head"));
        req["attention_map"] = serde_json::json!({ "kind": "temporal", "layer": 0, "head": "median" });
        c.send_json(&req).await.unwrap();
        let e = c.error().await.unwrap();
        assert!(e.code == ErrorCode::BadRequest && e.message.contains("\"mean\" or \"max\""), "{e:?}");
        c.alive().await.unwrap();
        server.stop().await.unwrap();
    });
}
