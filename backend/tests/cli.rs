//! The `drivingworld` binary as a user runs it: outputs on disk, exit codes and messages.

use std::path::Path;
use std::process::{Command, Output};

fn dw(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_drivingworld")).args(args).output().expect("run drivingworld")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Each command fails with exit 1 and a message containing its needle, without a panic.
fn assert_fails_with(cases: Vec<(Vec<&str>, &str)>) {
    for (args, needle) in cases {
        let o = dw(&args);
        assert_eq!(o.status.code(), Some(1), "{args:?} should fail with exit 1");
        let err = stderr(&o);
        assert!(err.contains(needle), "{args:?}: `{err}` should mention `{needle}`");
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    }
}

#[test]
fn every_subcommand_has_help() {
    for args in [&["--help"][..], &["sim", "render", "--help"], &["sim", "bev", "--help"], &["data", "make", "--help"], &["data", "inspect", "--help"], &["bench", "--help"],
        &["data", "tokenize", "--help"], &["train", "tokenizer", "--help"], &["train", "world", "--help"], &["train", "motion", "--help"],
        &["eval", "tokenizer", "--help"], &["eval", "world", "--help"], &["eval", "motion", "--help"], &["eval", "setup", "--help"], &["eval", "all", "--help"],
        &["generate", "--help"], &["serve", "--help"], &["weights", "--help"]] {
        let o = dw(args);
        assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        assert!(String::from_utf8_lossy(&o.stdout).contains("Usage"), "{args:?}");
    }
}

#[test]
fn sim_render_writes_frames_and_poses_and_replays_a_path() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("clip");
    let o = dw(&["sim", "render", "--seed", "4", "--frames", "8", "--out", out.to_str().unwrap(), "--supersample", "1", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    for k in 0..8 {
        assert!(out.join(format!("{k:06}.png")).is_file());
    }
    let poses: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("poses.json")).unwrap()).unwrap();
    assert_eq!(poses["poses"].as_array().unwrap().len(), 8);
    assert_eq!(poses["relative"][0], serde_json::json!([0.0, 0.0, 0.0]));

    // Feeding the recorded poses back as a path renders the same frames (counterfactual).
    let path = dir.path().join("path.json");
    std::fs::write(&path, serde_json::to_string(&poses["poses"]).unwrap()).unwrap();
    let cf = dir.path().join("cf");
    let start = poses["start_time"].to_string();
    let o = dw(&["sim", "render", "--seed", "4", "--path", path.to_str().unwrap(), "--start-time", &start, "--out", cf.to_str().unwrap(), "--supersample", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    for k in 0..8 {
        let name = format!("{k:06}.png");
        assert_eq!(std::fs::read(out.join(&name)).unwrap(), std::fs::read(cf.join(&name)).unwrap(), "{name}");
    }
}

#[test]
fn sim_bev_writes_map_and_transform() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("map.png");
    let o = dw(&["sim", "bev", "--seed", "2", "--size", "64", "--out", png.to_str().unwrap(), "--with-path", "--frames", "10"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let img = image_size(&png);
    assert_eq!(img, (64, 64));
    let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.path().join("map.json")).unwrap()).unwrap();
    assert_eq!(meta["view"]["metres_per_px"], 0.25);
}

fn image_size(p: &Path) -> (u32, u32) {
    let bytes = std::fs::read(p).unwrap();
    // PNG IHDR: width and height are big-endian u32 at bytes 16..24.
    assert_eq!(&bytes[1..4], b"PNG");
    (u32::from_be_bytes(bytes[16..20].try_into().unwrap()), u32::from_be_bytes(bytes[20..24].try_into().unwrap()))
}

#[test]
fn data_make_then_inspect_reports_splits_by_world() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    let o = dw(&["data", "make", "--out", out.to_str().unwrap(), "--clips", "12", "--frames", "6", "--clips-per-world", "2", "--holdout", "0.2", "--supersample", "1", "--height", "32", "--width", "64", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = dw(&["data", "inspect", out.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(s["clips"], 12);
    assert_eq!(s["frames"], 72);
    // Turning shares each way, fewer past each higher threshold; the text names them too.
    let turning = s["pose_stats"]["turning"].as_array().unwrap();
    let shares: Vec<(f64, f64)> = turning.iter().map(|t| (t["left"].as_f64().unwrap(), t["right"].as_f64().unwrap())).collect();
    assert_eq!(shares.len(), 3, "{turning:?}");
    assert!(shares.windows(2).all(|w| w[1].0 <= w[0].0 && w[1].1 <= w[0].1) && shares[0].0 + shares[0].1 <= 1.0, "{shares:?}");
    let o = dw(&["data", "inspect", out.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("turning steps (|dyaw| > 0.5 / 1.0 / 1.5 deg): left "), "{}", String::from_utf8_lossy(&o.stdout));
    let splits = s["splits"].as_array().unwrap();
    let count = |name: &str| splits.iter().find(|x| x["name"] == name).map(|x| x["clips"].as_u64().unwrap()).unwrap();
    // 6 worlds, 20% held out each for val and test: 1 world (2 clips) each.
    assert_eq!((count("train"), count("val"), count("test")), (8, 2, 2));
    let manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("dataset.json")).unwrap()).unwrap();
    let seeds = |name: &str| {
        manifest["splits"].as_array().unwrap().iter().find(|x| x["name"] == name).unwrap()["world_seeds"].as_array().unwrap().clone()
    };
    for w in seeds("test") {
        assert!(!seeds("train").contains(&w) && !seeds("val").contains(&w), "world {w} shared across splits");
    }
}

/// `bench --what stream` times decoded frames through the explorer's generator: a fresh
/// context, the same context again, one and two branches.
#[test]
fn bench_stream_reports_what_the_explorer_streams() {
    let dir = tempfile::tempdir().unwrap();
    let tok = dw_pipeline::tiny_tokenizer_config();
    let ck = dir.path().join("tiny");
    dw_pipeline::write_random_checkpoint(&ck, &tok, &dw_pipeline::tiny_world_config(&tok), 0).unwrap();
    let o = dw(&["bench", "--what", "stream", "--checkpoint", ck.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let s = &v["stream"];
    let rows = s["rollouts"].as_array().unwrap();
    // One stream, two branches, and one stream under pose guidance.
    assert_eq!(rows.iter().map(|r| (r["branches"].as_u64().unwrap(), r["guidance"].as_f64().unwrap())).collect::<Vec<_>>(), [(1, 1.0), (2, 1.0), (1, 2.0)]);
    for r in rows {
        for key in ["ms_to_first_frame", "ms_to_first_frame_cached", "frames_per_s"] {
            assert!(r[key].as_f64().unwrap() > 0.0, "{key}: {r}");
        }
        assert_eq!(r["frames"], 40);
        // Medians of the repeats, inside their spread.
        assert!(r["repeats"].as_u64().unwrap() >= 3, "{r}");
        for key in ["ms_to_first_frame", "ms_to_first_frame_cached", "frames_per_s"] {
            let (lo, hi) = (r["spread"][key][0].as_f64().unwrap(), r["spread"][key][1].as_f64().unwrap());
            let m = r[key].as_f64().unwrap();
            assert!(lo <= m && m <= hi, "{key}: {m} outside [{lo}, {hi}]");
        }
        // Each stage's per-frame time: the world model's (its parts inside it) and decoding's.
        let st = &r["stages"];
        assert_eq!(st["frames"], 40, "{r}");
        for key in ["world_ms", "tokens_ms", "decode_ms"] {
            assert!(st[key].as_f64().unwrap() > 0.0, "{key}: {st}");
        }
        let parts: f64 = ["next_frame_ms", "tokens_ms", "sampling_ms"].iter().map(|k| st[*k].as_f64().unwrap()).sum();
        assert!(parts <= st["world_ms"].as_f64().unwrap() * 1.01, "the world model's parts fit inside it: {st}");
    }
    // Every figure names the host it was measured on.
    assert!(v["host"]["cores"].as_u64().unwrap() >= 1 && !v["host"]["cpu"].as_str().unwrap().is_empty(), "{}", v["host"]);
    assert!(["avx512", "avx2", "baseline"].contains(&v["host"]["simd"].as_str().unwrap()), "{}", v["host"]);
    assert_eq!(s["frames_per_s"], rows[0]["frames_per_s"]);
    assert_eq!(s["checkpoint"].as_str().unwrap().len(), 64);
}

#[test]
fn bad_input_gives_a_clear_error_and_exit_code() {
    let dir = tempfile::tempdir().unwrap();
    let nan = dir.path().join("nan.json");
    std::fs::write(&nan, r#"[{"x": 0, "y": 0, "yaw": 0}, {"x": 1, "y": 0, "yaw": 1e999}]"#).unwrap();
    let out = dir.path().join("o");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["sim", "render", "--frames", "0", "--out", out.to_str().unwrap()], "--frames"),
        (vec!["sim", "render", "--height", "2", "--out", out.to_str().unwrap()], "below 8x8"),
        (vec!["sim", "render", "--path", "/nonexistent/p.json", "--out", out.to_str().unwrap()], "/nonexistent/p.json"),
        (vec!["sim", "render", "--path", nan.to_str().unwrap(), "--out", out.to_str().unwrap()], "number out of range"),
        (vec!["data", "inspect", "/nonexistent/ds"], "does not exist"),
        (vec!["data", "inspect", dir.path().to_str().unwrap()], "dataset.json"),
        (vec!["bench", "--what", "nonsense"], "unknown benchmark"),
    ];
    assert_fails_with(cases);
}

/// The whole training path at test size: dataset -> tokenizer -> token cache -> world
/// model, resumed, with the bad inputs of each step.
#[test]
fn tokenize_then_train_world_model_and_resume() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let (ds, tok, cache, wm) = (p("ds"), p("tok"), p("cache"), p("wm"));
    let o = dw(&["data", "make", "--out", &ds, "--clips", "8", "--frames", "6", "--clips-per-world", "2", "--holdout", "0.25", "--supersample", "1", "--height", "16", "--width", "32"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = dw(&["train", "tokenizer", "--data", &ds, "--preset", "tiny", "--out", &tok, "--steps", "2", "--batch", "1", "--frames", "2", "--val-every", "2", "--val-windows", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let weights = format!("{tok}/tokenizer-f16.safetensors");
    // A warm start from the exported weights (a machine without the checkpoint) continues
    // the schedule at the given step; weights of another preset are refused by name.
    let warm = |out: &str, preset: &str| {
        dw(&["train", "tokenizer", "--data", &ds, "--preset", preset, "--out", out, "--steps", "3", "--batch", "1", "--frames", "2", "--val-every", "2", "--val-windows", "1", "--resume", "--init-from", &weights, "--init-step", "2"])
    };
    let o = warm(&p("tok-warm"), "tiny");
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("warm start") && stderr(&o).contains("2 -> 3 steps"), "{}", stderr(&o));
    assert!(Path::new(&p("tok-warm")).join("tokenizer-f16.safetensors").is_file());
    let o = warm(&p("tok-warm2"), "small");
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("not a small tokenizer"), "{}", stderr(&o));
    // Its quality, with a picture of where it loses detail: frames over reconstructions
    // over the error, one column per frame.
    let o = dw(&["eval", "tokenizer", "--checkpoint", &format!("t={weights}"), "--data", &ds, "--clips", "2", "--frames", "4", "--distribution", "false", "--save", &p("viz"), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let q: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let bands: Vec<f64> = q["variants"]["t"]["psnr_bands"].as_array().unwrap().iter().map(|b| b.as_f64().unwrap()).collect();
    assert!(bands.len() == 3 && bands.iter().all(|b| b.is_finite() && *b > 0.0), "{q}");
    // PSNR by position in the clip: one per frame, and their mean is the clip's PSNR.
    let by_frame: Vec<f64> = q["variants"]["t"]["psnr_by_frame"].as_array().unwrap().iter().map(|b| b.as_f64().unwrap()).collect();
    let mean = by_frame.iter().sum::<f64>() / by_frame.len() as f64;
    assert!(by_frame.len() == 4 && (mean - q["variants"]["t"]["psnr"].as_f64().unwrap()).abs() < 1e-6, "{q}");
    assert_eq!(image_size(&dir.path().join("viz/t.png")), (4 * 32, 3 * 16));
    let o = dw(&["data", "tokenize", "--data", &ds, "--tokenizer", &weights, "--out", &cache, "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let rep: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let frames: u64 = rep["splits"].as_array().unwrap().iter().map(|s| s["frames"].as_u64().unwrap()).sum();
    assert_eq!(frames, 48);
    let manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(format!("{cache}/tokens.json")).unwrap()).unwrap();
    assert_eq!((manifest["image_h"].as_u64(), manifest["image_w"].as_u64(), manifest["codebook_size"].as_u64()), (Some(8), Some(16), Some(64)));

    // A decoder-only fine-tune keeps the encoder and codebook: its cache holds the same
    // codes under the same owner, so world models and caches of the parent stay paired.
    let dec = p("tok-dec");
    let o = dw(&["train", "tokenizer", "--data", &ds, "--preset", "tiny", "--out", &dec, "--steps", "2", "--batch", "1", "--frames", "2", "--val-every", "2", "--val-windows", "1", "--init-from", &weights, "--init-step", "0", "--decoder-only"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("decoder only"), "{}", stderr(&o));
    let dec_weights = format!("{dec}/tokenizer-f16.safetensors");
    assert_ne!(std::fs::read(&dec_weights).unwrap(), std::fs::read(&weights).unwrap(), "the decoder trained");
    let o = dw(&["data", "tokenize", "--data", &ds, "--tokenizer", &dec_weights, "--out", &p("cache-dec")]);
    assert!(o.status.success(), "{}", stderr(&o));
    let dec_manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(format!("{}/tokens.json", p("cache-dec"))).unwrap()).unwrap();
    assert_eq!(dec_manifest["tokenizer_sha256"], manifest["tokenizer_sha256"]);
    let splits: Vec<_> = std::fs::read_dir(&cache).unwrap().map(|e| e.unwrap().file_name()).filter(|n| n.to_string_lossy().ends_with(".tok")).collect();
    assert!(splits.len() >= 2, "{splits:?}");
    for split in splits {
        let read = |c: &str| std::fs::read(Path::new(c).join(&split)).unwrap();
        assert!(read(&cache) == read(&p("cache-dec")), "{split:?}: the fine-tune's codes differ from its parent's");
    }
    // --log-mse-weight adds minus the PSNR to the loss: logged per step, kept by a resume.
    let lm = p("tok-logmse");
    let logmse = |extra: &[&str]| {
        // log.jsonl holds every 10th step.
        let mut args = vec!["train", "tokenizer", "--data", &ds, "--preset", "tiny", "--out", &lm, "--batch", "1", "--frames", "2", "--val-every", "10", "--val-windows", "1", "--init-from", &weights, "--init-step", "0", "--decoder-only"];
        args.extend_from_slice(extra);
        dw(&args)
    };
    let o = logmse(&["--log-mse-weight", "0.02", "--steps", "10"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let steps: Vec<serde_json::Value> = std::fs::read_to_string(format!("{lm}/log.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let last = &steps.last().expect("a logged step")["loss"];
    let (log_mse, charb) = (last["log_mse"].as_f64().unwrap(), last["charbonnier"].as_f64().unwrap());
    assert!(log_mse < -5.0 && log_mse > -60.0, "minus a PSNR in dB: {last}");
    let rest = charb + 0.2 * last["structural"].as_f64().unwrap() + last["codebook"].as_f64().unwrap() + 0.25 * last["commit"].as_f64().unwrap();
    assert!((last["total"].as_f64().unwrap() - (rest + 0.02 * log_mse)).abs() < 1e-3, "the total carries the weighted term: {last}");
    let o = logmse(&["--log-mse-weight", "0.05", "--resume", "--steps", "12"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("was started with --log-mse-weight 0.02, not 0.05"), "{}", stderr(&o));
    let o = dw(&["train", "tokenizer", "--data", &ds, "--preset", "tiny", "--out", &p("tok-logmse-bad"), "--steps", "2", "--log-mse-weight=-1"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("--log-mse-weight -1: must be a finite weight >= 0"), "{}", stderr(&o));
    // --grow-codebook adds codes the restarts place: the export and its token cache carry the
    // new size; a resume asking another size, or a decoder-only run growing, is refused.
    let gc = p("tok-grown-codebook");
    let grow_codes = |extra: &[&str]| {
        let mut args = vec!["train", "tokenizer", "--data", &ds, "--preset", "tiny", "--out", &gc, "--steps", "2", "--batch", "1", "--frames", "2", "--val-every", "2", "--val-windows", "1", "--init-from", &weights, "--init-step", "0"];
        args.extend_from_slice(extra);
        dw(&args)
    };
    let o = grow_codes(&["--grow-codebook", "128"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("codebook grown to 128 codes"), "{}", stderr(&o));
    let o = dw(&["data", "tokenize", "--data", &ds, "--tokenizer", &format!("{gc}/tokenizer-f16.safetensors"), "--out", &p("cache-grown-codebook")]);
    assert!(o.status.success(), "{}", stderr(&o));
    let gc_manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(format!("{}/tokens.json", p("cache-grown-codebook"))).unwrap()).unwrap();
    assert_eq!(gc_manifest["codebook_size"].as_u64(), Some(128));
    let o = grow_codes(&["--grow-codebook", "256", "--resume"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("a codebook of 128 codes, not --grow-codebook 256"), "{}", stderr(&o));
    let o = grow_codes(&["--grow-codebook", "128", "--decoder-only"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--decoder-only"), "{}", stderr(&o));
    // A grown decoder (--grow-decoder) makes the same codes too, and its weights carry the
    // grown config: they decode the parent's cache, and a resume must grow as it started.
    let grown = p("tok-grown");
    let grow = |extra: &[&str]| {
        let mut args = vec!["train", "tokenizer", "--data", &ds, "--preset", "tiny", "--out", &grown, "--steps", "2", "--batch", "1", "--frames", "2", "--val-every", "2", "--val-windows", "1", "--init-from", &weights, "--init-step", "0", "--decoder-only"];
        args.extend_from_slice(extra);
        dw(&args)
    };
    let o = grow(&["--grow-decoder", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("decoder grown by 1 ResBlock(s) per level"), "{}", stderr(&o));
    let grown_weights = format!("{grown}/tokenizer-f16.safetensors");
    let o = dw(&["data", "tokenize", "--data", &ds, "--tokenizer", &grown_weights, "--out", &p("cache-grown")]);
    assert!(o.status.success(), "{}", stderr(&o));
    let grown_manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(format!("{}/tokens.json", p("cache-grown"))).unwrap()).unwrap();
    assert_eq!(grown_manifest["tokenizer_sha256"], manifest["tokenizer_sha256"], "the grown decoder's codes are its parent's");
    let o = dw(&["eval", "tokenizer", "--checkpoint", &format!("g={grown_weights}"), "--data", &ds, "--clips", "2", "--frames", "4", "--distribution", "false", "--json"]);
    assert!(o.status.success(), "the grown weights load with the config they carry: {}", stderr(&o));
    // Two temporal tokenizers without names would share one report: refused up front.
    let o = dw(&["eval", "tokenizer", "--checkpoint", &grown_weights, "--checkpoint", &weights, "--data", &ds, "--clips", "2", "--frames", "4", "--distribution", "false", "--json"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("two --checkpoint tokenizers are named `temporal`"), "{}", stderr(&o));
    let o = dw(&["eval", "tokenizer", "--checkpoint", &format!("g={grown_weights}"), "--checkpoint", &format!("t={weights}"), "--data", &ds, "--clips", "2", "--frames", "4", "--distribution", "false", "--json"]);
    let both: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap_or_default();
    assert!(both["variants"]["g"]["psnr"].is_number() && both["variants"]["t"]["psnr"].is_number(), "named, both are reported: {both}");
    let o = grow(&["--grow-decoder", "2", "--resume"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("not --grow-decoder 2"), "{}", stderr(&o));
    let o = dw(&["train", "tokenizer", "--data", &ds, "--preset", "tiny", "--out", &p("tok-grow-nodec"), "--steps", "2", "--grow-decoder", "1"]);
    assert_eq!(o.status.code(), Some(2), "--grow-decoder needs --decoder-only: {}", stderr(&o));

    let o = dw(&["train", "tokenizer", "--data", &ds, "--preset", "tiny", "--out", &p("tok-dec2"), "--steps", "2", "--decoder-only"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("--decoder-only fine-tunes a trained tokenizer"), "{}", stderr(&o));

    // The motion estimator trains on a mix of rendered frames and the tokenizer's
    // reconstructions, reports both, fine-tunes from its export and evaluates on either.
    let motion = p("motion");
    let o = dw(&["train", "motion", "--data", &ds, "--out", &motion, "--preset", "tiny", "--steps", "2", "--batch", "4", "--val-every", "2", "--val-clips", "1", "--tokens", &cache, "--tokenizer", &weights]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("on the tokenizer's reconstructions"), "{}", stderr(&o));
    let log = std::fs::read_to_string(format!("{motion}/log.jsonl")).unwrap();
    let val: serde_json::Value = serde_json::from_str(log.lines().last().unwrap()).unwrap();
    assert!(val["val_reconstructed"]["dx_mae_m"].as_f64().unwrap().is_finite(), "{log}");
    let est = format!("{motion}/motion-f16.safetensors");
    let o = dw(&["train", "motion", "--data", &ds, "--out", &p("motion-ft"), "--steps", "2", "--batch", "4", "--val-every", "2", "--val-clips", "1", "--init-from", &est]);
    assert!(o.status.success() && stderr(&o).contains("fine-tuning"), "{}", stderr(&o));
    let o = dw(&["train", "motion", "--data", &ds, "--out", &p("motion-ft2"), "--steps", "2", "--init-from", &est, "--preset", "tiny"]);
    assert_eq!(o.status.code(), Some(2), "the weights bring their own size: {}", stderr(&o));
    assert!(stderr(&o).contains("--preset") && stderr(&o).contains("--init-from"), "{}", stderr(&o));
    let eval_motion = |extra: &[&str]| {
        let mut args = vec!["eval", "motion", "--weights", &est, "--data", &ds, "--clips", "2", "--json"];
        args.extend_from_slice(extra);
        dw(&args)
    };
    let (rendered, decoded) = (eval_motion(&[]), eval_motion(&["--tokens", &cache, "--tokenizer", &weights]));
    assert!(rendered.status.success() && decoded.status.success(), "{}{}", stderr(&rendered), stderr(&decoded));
    let dx = |o: &std::process::Output| serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()["dx_mae_m"].as_f64().unwrap();
    assert_ne!(dx(&rendered), dx(&decoded), "the decoded frames are other frames");
    // A cache read with another tokenizer is refused by name, not decoded into noise.
    let other = format!("{}/tokenizer-f16.safetensors", p("tok-warm"));
    let o = eval_motion(&["--tokens", &cache, "--tokenizer", &other]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("was made by tokenizer"), "{}", stderr(&o));
    let o = eval_motion(&["--tokens", &cache, "--tokenizer", &dec_weights]);
    assert!(o.status.success(), "a decoder fine-tune decodes its parent's cache: {}", stderr(&o));

    let train = |steps: &str, extra: &[&str]| {
        let mut args = vec!["train", "world", "--tokens", &cache, "--preset", "tiny", "--out", &wm, "--steps", steps, "--batch", "2", "--frames", "4", "--val-every", "2", "--val-windows", "2"];
        args.extend_from_slice(extra);
        dw(&args)
    };
    let o = train("4", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let vals = std::fs::read_to_string(format!("{wm}/val.jsonl")).unwrap();
    assert_eq!(vals.lines().count(), 2, "{vals}");
    assert!(Path::new(&format!("{wm}/loss.png")).is_file() && Path::new(&format!("{wm}/world-f16.safetensors")).is_file());
    // The export names the tokenizer whose codes it learned, so no loader pairs it with another.
    let meta = dw_worldmodel::read_meta(format!("{wm}/world-f16.safetensors")).unwrap();
    assert_eq!(meta.tokenizer_sha256.as_deref(), manifest["tokenizer_sha256"].as_str());
    assert!(meta.tokenizer_sha256.is_some());
    // A second fresh run into the same folder is refused; --resume of a finished run
    // takes no step and leaves the validation log alone.
    let o = train("4", &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--resume"), "{}", stderr(&o));
    let o = train("4", &["--resume"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("resumed") && stderr(&o).contains("at step 4"), "{}", stderr(&o));
    // Stopping early writes a snapshot that a fresh run warm-starts from at its step.
    let (wm2, wm3) = (p("wm2"), p("wm3"));
    let early = |out: &str, extra: &[&str]| {
        let mut args = vec!["train", "world", "--tokens", &cache, "--preset", "tiny", "--out", out, "--steps", "4", "--batch", "2", "--frames", "4", "--val-every", "2", "--val-windows", "2"];
        args.extend_from_slice(extra);
        dw(&args)
    };
    let o = early(&wm2, &["--until", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let snap = format!("{wm2}/world-f16-step2.safetensors");
    assert!(Path::new(&snap).is_file(), "{}", stderr(&o));
    let o = early(&wm3, &["--resume", "--init-from", &snap]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("warm start") && stderr(&o).contains("at step 2"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(format!("{wm}/val.jsonl")).unwrap(), vals);
    // The snapshot learned this tokenizer's codes: a cache of another tokenizer's is refused.
    let cache2 = p("cache2");
    let o = dw(&["data", "tokenize", "--data", &ds, "--tokenizer", &other, "--out", &cache2]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = dw(&["train", "world", "--tokens", &cache2, "--preset", "tiny", "--out", &p("wm4"), "--steps", "4", "--batch", "2", "--frames", "4", "--init-from", &snap]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("a warm start needs the same tokenizer"), "{}", stderr(&o));
    // --new-codes starts from it anyway, measures the start before any step, and the
    // export then names the new tokenizer's codes.
    let wm_new = p("wm-new-codes");
    let o = dw(&["train", "world", "--tokens", &cache2, "--preset", "tiny", "--out", &wm_new, "--steps", "4", "--batch", "2", "--frames", "4", "--val-every", "2", "--val-windows", "2", "--init-from", &snap, "--new-codes"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("--new-codes") && stderr(&o).contains("before training"), "{}", stderr(&o));
    let steps: Vec<u64> = std::fs::read_to_string(format!("{wm_new}/val.jsonl")).unwrap().lines().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, [2, 4], "the warm start's own loss, then the last step's");
    let meta = dw_worldmodel::read_meta(format!("{wm_new}/world-f16.safetensors")).unwrap();
    let cache2_sha = dw_worldmodel::TokenCache::open(&cache2).unwrap().manifest().tokenizer_sha256.clone();
    assert_eq!(meta.tokenizer_sha256, Some(cache2_sha));
    assert_ne!(meta.tokenizer_sha256.as_deref(), manifest["tokenizer_sha256"].as_str());
    // Onto a tokenizer whose codebook grew, the vocabulary grows with it, given the weights
    // that made the cache (each new code starts as its nearest old one).
    let grown_world = |out: &str, extra: &[&str]| {
        let cache = p("cache-grown-codebook");
        let mut args = vec!["train", "world", "--tokens", &cache, "--preset", "tiny", "--out", out, "--steps", "4", "--batch", "2", "--frames", "4", "--val-every", "2", "--val-windows", "2", "--init-from", &snap, "--new-codes"];
        args.extend_from_slice(extra);
        dw(&args)
    };
    let o = grown_world(&p("wm-grown-refused"), &[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("holds 128 codes") && stderr(&o).contains("needs --tokenizer"), "{}", stderr(&o));
    let o = grown_world(&p("wm-grown-wrong"), &["--tokenizer", &weights]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("but --tokens holds the codes of tokenizer"), "{}", stderr(&o));
    let wm_grown = p("wm-grown");
    let o = grown_world(&wm_grown, &["--tokenizer", &format!("{gc}/tokenizer-f16.safetensors")]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("image vocabulary grown 64 -> 128 codes"), "{}", stderr(&o));
    assert_eq!(dw_worldmodel::read_meta(format!("{wm_grown}/world-f16.safetensors")).unwrap().model.codebook_size, 128);

    // Mirror augmentation: the same clips flipped, so every yaw step changes sign about the
    // zero step and the image codes are other codes; they join the training windows.
    let mirror = p("cache-mirror");
    let o = dw(&["data", "tokenize", "--data", &ds, "--tokenizer", &weights, "--out", &mirror, "--splits", "train", "--mirror", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()["mirrored"], true);
    let (plain, flipped) = (dw_worldmodel::TokenCache::open(&cache).unwrap(), dw_worldmodel::TokenCache::open(&mirror).unwrap());
    assert!(flipped.manifest().mirrored && !plain.manifest().mirrored);
    let zero = plain.manifest().zero_pose.unwrap().phi as i64;
    let (plain, flipped) = (plain.split("train").unwrap(), flipped.split("train").unwrap());
    assert_eq!((flipped.len(), flipped.total_frames()), (plain.len(), plain.total_frames()));
    let (mut turning, mut codes_differ) = (0, false);
    for c in 0..plain.len() {
        for t in 0..plain.clip_len(c) {
            let (a, b) = (plain.frame(c, t).unwrap(), flipped.frame(c, t).unwrap());
            assert_eq!(a.pose.phi as i64 - zero, zero - b.pose.phi as i64, "clip {c} frame {t}");
            turning += usize::from(a.pose.phi as i64 != zero);
            codes_differ |= a.image != b.image;
        }
    }
    assert!(turning > 0 && codes_differ);
    let o = early(&p("wm5"), &["--extra-tokens", &mirror]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains(&format!("--extra-tokens {mirror}: {} mirrored train clips", plain.len())), "{}", stderr(&o));
    assert!(stderr(&o).contains(&format!("{} train clips", 2 * plain.len())), "{}", stderr(&o));
    let o = early(&p("wm6"), &["--extra-tokens", &cache2]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains(&format!("--extra-tokens {cache2}")) && stderr(&o).contains("made by tokenizer"), "{}", stderr(&o));
    assert!(!Path::new(&p("wm6")).join("run.json").exists(), "a refused run records nothing");

    // Bad inputs: wrong frame size for the tokenizer, not a cache, bad arch, bad frames.
    let big = p("big");
    let o = dw(&["data", "make", "--out", &big, "--clips", "3", "--frames", "3", "--supersample", "1", "--height", "32", "--width", "64"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let (c2, c3, w2, w3, w4, w5) = (p("c2"), p("c3"), p("w2"), p("w3"), p("w4"), p("w5"));
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["data", "tokenize", "--data", &big, "--tokenizer", &weights, "--out", &c2], "32x64 frames but the tokenizer takes 16x32"),
        (vec!["data", "tokenize", "--data", &ds, "--tokenizer", &ds, "--out", &c3], "ds"),
        (vec!["train", "world", "--tokens", &ds, "--out", &w2], "not a token cache"),
        (vec!["train", "world", "--tokens", &cache, "--arch", "lstm", "--out", &w3], "unknown --arch `lstm`"),
        (vec!["train", "world", "--tokens", &cache, "--preset", "tiny", "--frames", "40", "--out", &w4], "--frames must be in 2..=6"),
        (vec!["train", "world", "--tokens", &cache, "--preset", "huge", "--out", &w5], "huge"),
    ];
    assert_fails_with(cases);
}

/// `generate` with the default model (the tiny random one until weights ship): a GIF plus a
/// sidecar that replays the run exactly, PNG frames into a folder, and bad inputs named.
#[test]
fn generate_writes_a_gif_and_a_sidecar_that_reproduces_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let o = dw(&["generate", "--help"]);
    assert!(o.status.success() && String::from_utf8_lossy(&o.stdout).contains("--sampling-seed"));
    let gif = p("gen.gif");
    let o = dw(&["generate", "--seed", "3", "--path", "left", "--frames", "6", "--context", "4", "--sampling-seed", "2", "--out", &gif]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains(&gif), "says where it wrote: {}", String::from_utf8_lossy(&o.stdout));
    let bytes = std::fs::read(&gif).unwrap();
    let frames: Vec<_> = image::AnimationDecoder::into_frames(image::codecs::gif::GifDecoder::new(std::io::Cursor::new(&bytes)).unwrap()).collect();
    assert_eq!(frames.len(), 4 + 6, "context then generated frames");
    assert_eq!(frames[0].as_ref().unwrap().buffer().dimensions(), (128, 64));
    let side: serde_json::Value = serde_json::from_slice(&std::fs::read(p("gen.json")).unwrap()).unwrap();
    assert_eq!((side["format"].as_str(), side["scene"].as_str(), side["context_frames"].as_u64()), (Some("drivingworld-generate"), Some("w3-c0"), Some(4)));
    assert_eq!(side["checkpoint"].as_str().unwrap().len(), 64);
    assert_eq!((side["path"]["kind"].as_str(), side["path"]["preset"].as_str()), (Some("preset"), Some("left")));
    assert_eq!(side["path"]["world"].as_array().unwrap().len(), 6);
    assert_eq!(side["path"]["tokens"].as_array().unwrap().len(), 6);
    assert_eq!(side["sampling"]["seed"], 2);
    assert!(side["command"].as_array().unwrap().iter().any(|a| a == "generate"));
    assert!(side["ego"][5]["y"].as_f64().unwrap() > 0.0, "the left curve goes left");

    // The sidecar as the path, same seeds: the same frames, byte for byte.
    let again = p("again.gif");
    let o = dw(&["generate", "--seed", "3", "--path", &p("gen.json"), "--frames", "6", "--context", "4", "--sampling-seed", "2", "--out", &again]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read(&again).unwrap(), bytes);
    // The shipped world model given as a file runs with the shipped tokenizer: the same run.
    let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/weights");
    if dw_pipeline::files_exist(std::path::Path::new(shipped)) {
        let file = format!("{shipped}/world.safetensors");
        let o = dw(&["generate", "--checkpoint", &file, "--seed", "3", "--path", "left", "--frames", "6", "--context", "4", "--sampling-seed", "2", "--out", &again]);
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(std::fs::read(&again).unwrap(), bytes);
        let side2: serde_json::Value = serde_json::from_slice(&std::fs::read(p("again.json")).unwrap()).unwrap();
        assert_eq!(side2["checkpoint"], side["checkpoint"]);
    }

    // Pose guidance steers the same run differently, and the sidecar says so.
    let guided = p("guided.gif");
    let o = dw(&["generate", "--seed", "3", "--path", "left", "--frames", "6", "--context", "4", "--sampling-seed", "2", "--guidance", "2", "--out", &guided]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_ne!(std::fs::read(&guided).unwrap(), bytes);
    let side_guided: serde_json::Value = serde_json::from_slice(&std::fs::read(p("guided.json")).unwrap()).unwrap();
    assert_eq!((side["sampling"]["guidance"].as_f64(), side_guided["sampling"]["guidance"].as_f64()), (Some(1.0), Some(2.0)));

    // MP4 with ffmpeg on the machine (CI installs it), else a message saying how to get it.
    let mp4 = p("clip.mp4");
    let o = dw(&["generate", "--frames", "3", "--context", "2", "--out", &mp4]);
    if drivingworld::video::mp4_available() {
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(&std::fs::read(&mp4).unwrap()[4..8], b"ftyp", "an MP4 file");
        assert!(dir.path().join("clip.json").exists(), "the MP4's sidecar");
    } else {
        assert!(!o.status.success() && stderr(&o).contains("MP4 needs ffmpeg"), "{}", stderr(&o));
    }

    // The model drives itself into a folder of PNGs.
    let out = format!("{}/", p("frames"));
    let o = dw(&["generate", "--seed", "1", "--path", "drive", "--frames", "3", "--out", &out]);
    assert!(o.status.success(), "{}", stderr(&o));
    for k in 0..3 {
        assert_eq!(image_size(&dir.path().join(format!("frames/{k:06}.png"))), (128, 64));
    }
    let side: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.path().join("frames/sidecar.json")).unwrap()).unwrap();
    assert_eq!(side["pose_source"], "predicted");

    // Bad input: exit 1 and a message naming the problem.
    let nan = p("nan.json");
    std::fs::write(&nan, r#"[{"x": 1, "y": 0}, {"x": NaN, "y": 0}]"#).unwrap();
    let fast = p("fast.json");
    std::fs::write(&fast, r#"[{"x": 1, "y": 0}, {"x": 2, "y": 0}, {"x": 12, "y": 0}]"#).unwrap();
    let short = p("short.json");
    std::fs::write(&short, r#"[{"x": 1, "y": 0}]"#).unwrap();
    let bad = dir.path().join("mismatched");
    let tok = dw_pipeline::tiny_tokenizer_config();
    let world = dw_pipeline::WorldModelConfig { image_w: 16, ..dw_pipeline::tiny_world_config(&tok) };
    dw_pipeline::write_random_checkpoint(&bad, &tok, &world, 0).unwrap();
    let o_gif = p("o.gif");
    let base = |extra: &[&str]| -> Vec<String> { ["generate", "--frames", "3", "--out", o_gif.as_str()].iter().chain(extra).map(|s| s.to_string()).collect() };
    let bad_dir = bad.to_str().unwrap().to_string();
    let bad_world = bad.join("world.safetensors").to_str().unwrap().to_string();
    // A world model that names no tokenizer runs with the shipped one, whose grid it lacks.
    let unstamped = p("unstamped.safetensors");
    let trainer = dw_worldmodel::Trainer::<dw_worldmodel::DrivingWorld>::new(&dw_pipeline::tiny_world_config(&tok), Default::default(), &candle_core::Device::Cpu).unwrap();
    trainer.export_f16(&unstamped, None).unwrap();
    let own = |args: &[&str]| -> Vec<String> { args.iter().map(|s| s.to_string()).collect() };
    let cases: Vec<(Vec<String>, &str)> = vec![
        (base(&["--path", &nan]), "NaN and Infinity are not JSON"),
        (base(&["--path", &fast]), "point 2 of path 0 implies 100.0 m/s"),
        (base(&["--path", &short]), "1 points for 3 frames"),
        (base(&["--path", "zigzag"]), "unknown preset (expected one of straight, left, right, wide-left, wide-right, lane, stop"),
        (base(&["--path", "/nonexistent/p.json"]), "no such file"),
        (base(&["--speed", "500"]), "--speed must be in 0..=60"),
        (base(&["--checkpoint", &bad_dir]), "4x8 grid of image tokens per frame, but the world model"),
        (base(&["--checkpoint", "/nonexistent/weights"]), "does not exist"),
        (base(&["--checkpoint", &bad_world]), "which is not shipped: pass a checkpoint folder"),
        (base(&["--checkpoint", &unstamped]), "8x16 grid of image tokens per frame, but the world model"),
        (base(&["--checkpoint", "/nonexistent/w.safetensors"]), "world-model file /nonexistent/w.safetensors does not exist"),
        (base(&["--context", "99"]), "--context must be in 1..=15"),
        (base(&["--guidance", "11"]), "--guidance must be in 0..=10 (1: off), got 11"),
        (own(&["generate", "--frames", "641", "--out", &o_gif]), "--frames must be in 1..=640"),
    ];
    assert_fails_with(cases.iter().map(|(args, needle)| (args.iter().map(String::as_str).collect(), *needle)).collect());
}

/// `serve --variant ID=PATH` offers each variant as its own generator (for comparisons and
/// user studies); a bad variant stops the server at start with a message.
#[test]
fn serve_offers_model_variants() {
    use std::io::{BufRead, BufReader};
    let dir = tempfile::tempdir().unwrap();
    let tok = dw_pipeline::tiny_tokenizer_config();
    let world = dw_pipeline::tiny_world_config(&tok);
    let v = dir.path().join("v");
    dw_pipeline::write_random_checkpoint(&v, &tok, &world, 1).unwrap();
    let variant = format!("no-ba={}", v.display());
    // The server's startup line, which names the generators it offers.
    let listening = |extra: &[&str]| -> String {
        let studies = tempfile::tempdir().unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_drivingworld"))
            .args(["serve", "--addr", "127.0.0.1:0", "--study-dir", studies.path().to_str().unwrap()])
            .args(extra)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let mut line = String::new();
        let mut out = BufReader::new(child.stdout.take().unwrap());
        while !line.contains("explorer listening") {
            line.clear();
            if out.read_line(&mut line).unwrap() == 0 {
                break;
            }
        }
        child.kill().unwrap();
        child.wait().unwrap();
        line
    };
    let line = listening(&["--variant", &variant]);
    assert!(line.contains("generators: ") && line.contains("no-ba") && line.contains("ground-truth"), "{line}");
    // --ablations adds the shipped Table 3 variants, each under its own id.
    let ablations = drivingworld::shipped_ablations();
    if !ablations.is_empty() {
        let line = listening(&["--ablations"]);
        for (name, _) in &ablations {
            assert!(line.contains(&format!("ablation-{name}")), "{line}");
        }
    }
    let bad = format!("bad id!={}", v.display());
    assert_fails_with(vec![
        (vec!["serve", "--addr", "127.0.0.1:0", "--variant", "nodir"], "expected ID=PATH"),
        (vec!["serve", "--addr", "127.0.0.1:0", "--variant", &bad], "the id must be"),
        (vec!["serve", "--addr", "127.0.0.1:0", "--variant", "x=/nonexistent/w"], "--variant x=/nonexistent/w"),
    ]);
}

/// A 6-clip dataset of 16-frame clips (2 per world, a third held out) under `dir`: the
/// evaluation tests' test split.
fn tiny_dataset(dir: &Path) -> String {
    let ds = dir.join("ds").to_str().unwrap().to_string();
    let o = dw(&["data", "make", "--out", &ds, "--clips", "6", "--frames", "16", "--clips-per-world", "2", "--holdout", "0.34", "--supersample", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    ds
}

/// `eval all --quick` writes the whole report: every table, the plots and the JSON, with
/// the attention-dilution numbers showing what balanced attention does.
#[test]
fn eval_all_quick_writes_every_table() {
    let dir = tempfile::tempdir().unwrap();
    let ds = tiny_dataset(dir.path());
    let out = dir.path().join("report");
    let motion: &'static str = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/weights/motion.safetensors");
    let run = |extra: &[&str]| {
        let mut args = vec!["eval", "all", "--data", &ds, "--out", out.to_str().unwrap(), "--quick", "--distribution", "false", "--motion", motion];
        args.extend_from_slice(extra);
        dw(&args)
    };
    let o = run(&[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(out.join("README.md")).unwrap();
    for part in ["Tokenizer (paper Table 1)", "Controllability", "Planning (paper Table 2)", "Ablation (paper Table 3)", "Compute per generated frame", "Attention dilution", "Long rollouts", "ego-motion estimator accuracy", "quick mode"] {
        assert!(md.contains(part), "report lacks `{part}`:\n{md}");
    }
    // The headline table the project README quotes: a row per measure of each section.
    let summary = std::fs::read_to_string(out.join("summary.md")).unwrap();
    for part in ["| measure | value | reference |", "Tokenizer (Table 1)", "`recorded` path: path error", "Planning (Table 2)", "Compute (Fig. 6)", "Explorer stream", "Attention dilution (Fig. 3)", "Long rollouts (80 frames)", "Ego-motion estimator"] {
        assert!(summary.contains(part), "summary lacks `{part}`:\n{summary}");
    }
    let per_frame_shipped = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/weights/ablation/tokenizer-per-frame.safetensors")).is_file();
    assert_eq!(out.join("tokenizer_per_frame.png").is_file(), per_frame_shipped, "the shipped per-frame tokenizer is Table 1's baseline");
    // No equal-budget row unless one is given (the shipped baseline's, v2, is named by hand).
    assert!(!out.join("tokenizer_temporal_equal_budget.png").is_file() && !summary.contains("at the per-frame baseline's budget"), "{md}");
    for png in ["compute_ms.png", "compute_gflop.png", "controllability_psnr.png", "drift_psnr.png", "tokenizer_temporal.png"] {
        assert!(image::open(out.join(png)).is_ok(), "{png}");
    }
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
    let tok = &r["tokenizer"]["temporal"];
    assert!(tok["psnr"].as_f64().unwrap() > 0.0);
    // Decoding the latents before the codebook skips the quantization error.
    let (p, pu) = (tok["psnr"].as_f64().unwrap(), tok["psnr_unquantized"].as_f64().unwrap());
    assert!(pu > 0.0 && (pu - p).abs() > 1e-6, "{tok}");
    // The seven presets and the clip's recorded drive.
    let paths: Vec<&String> = r["world"]["paths"].as_object().unwrap().keys().collect();
    assert_eq!(paths, ["lane", "left", "recorded", "right", "stop", "straight", "wide-left", "wide-right"], "{paths:?}");
    // The turning paths again under pose guidance, with the share of the turn steered.
    let guided: Vec<&String> = r["world_guided"]["paths"].as_object().unwrap().keys().collect();
    assert_eq!(guided, ["lane", "left", "recorded", "wide-left", "wide-right"], "{guided:?}");
    assert_eq!(r["world_guided"]["sampling"]["guidance"], 2.0);
    assert!(r["world"]["paths"]["left"]["turn_ratio"].is_object(), "{}", r["world"]["paths"]["left"]);
    assert!(md.contains("pose guidance") && summary.contains("with pose guidance 2, `left` path"), "{summary}");
    let stream = r["stream"]["rollouts"].as_array().unwrap();
    assert_eq!(stream.iter().map(|b| (b["branches"].as_u64().unwrap(), b["guidance"].as_f64().unwrap())).collect::<Vec<_>>(), [(1, 1.0), (2, 1.0), (1, 2.0)]);
    let compute = r["compute"].as_array().unwrap();
    assert!(compute.len() >= 2);
    for c in compute {
        // The computed KV cache is what the rollout measured.
        assert!((c["ours_cache_mb"].as_f64().unwrap() - c["ours_measured_cache_mb"].as_f64().unwrap()).abs() < 1e-9, "{c}");
        assert!((c["gpt2_cache_mb"].as_f64().unwrap() - c["gpt2_measured_cache_mb"].as_f64().unwrap()).abs() < 1e-9, "{c}");
    }
    // Quick long rollouts: 80 frames = two 40-frame windows, each scored.
    let windows = r["drift"]["windows"].as_array().unwrap();
    assert_eq!(windows.len(), 2);
    assert!(windows.iter().all(|w| w["psnr"].as_f64().unwrap() > 0.0), "{windows:?}");
    // Without --variant, the shipped ablation variants are Table 3's rows (empty here:
    // with --distribution false there is no FVD, so they are not rolled out).
    let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/weights/ablation");
    for name in ["full", "no-ba", "no-rms", "neither"] {
        let there = std::path::Path::new(&format!("{shipped}/world-{name}.safetensors")).is_file();
        assert_eq!(r["ablation"]["rows"][name].is_object(), there, "{name}: {}", r["ablation"]);
        assert!(!there || r["ablation"]["rows"][name].as_object().unwrap().is_empty(), "{}", r["ablation"]);
    }
    // The estimator's accuracy on the same test clips, rendered and through the tokenizer
    // (whose frames differ, so its reading does too).
    let m = &r["motion"];
    assert_eq!(m["clips"], 2, "{m}");
    assert!(m["rendered"]["steps"].as_u64().unwrap() > 0 && m["rendered"]["steps"] == m["tokenized"]["steps"], "{m}");
    assert!(m["rendered"]["dx_mae_m"].as_f64().unwrap() > 0.0 && m["rendered"]["dx_mae_m"] != m["tokenized"]["dx_mae_m"], "{m}");
    // The explorer's stream as `bench --what stream`.
    let st = r["stream"]["rollouts"].as_array().unwrap();
    assert!(st.iter().all(|b| b["frames_per_s"].as_f64().unwrap() > 0.0), "{st:?}");
    let series = r["dilution"]["series"].as_object().unwrap();
    let first = |name: &str| series[name][0]["share"].as_f64().unwrap();
    assert!(first("with BA (as trained)") > first("without BA (switched at inference)"), "{series:?}");

    // A rerun reads back the sections kept by this one (a full report may span several
    // sittings), with the same numbers and commands; other arguments measure them again.
    let first = r;
    std::fs::remove_file(out.join("tokenizer_temporal.png")).unwrap();
    let o = run(&["--sections", "tokenizer,motion"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("[tokenizer] kept from an earlier run") && stderr(&o).contains("[motion] kept from an earlier run"), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
    assert_eq!((&r["tokenizer"], &r["motion"]), (&first["tokenizer"], &first["motion"]));
    assert_eq!(r["kept_sections"], serde_json::json!(["tokenizer", "motion"]));
    assert!(r["commands"].as_array().unwrap().iter().any(|c| c.as_str().unwrap().starts_with("drivingworld eval tokenizer")), "{r}");
    assert!(std::fs::read_to_string(out.join("README.md")).unwrap().contains("Finished over several runs: tokenizer, motion"));
    assert!(image::open(out.join("tokenizer_temporal.png")).is_ok(), "a kept section brings back the files it wrote");
    // Another seed: the long rollouts sample again; the estimator's accuracy reads no seed.
    let o = run(&["--sections", "motion,drift", "--seed", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("measured with another seed") && stderr(&o).contains("[drift] long rollouts"), "{}", stderr(&o));
    assert!(stderr(&o).contains("[motion] kept from an earlier run"), "{}", stderr(&o));
    // Another sampling (the explorer's top-k 30) rolls out again, and the report says which.
    let o = run(&["--sections", "drift", "--seed", "1", "--top-k", "30"]);
    assert!(o.status.success() && stderr(&o).contains("measured with another sampling"), "{}", stderr(&o));
    let md = std::fs::read_to_string(out.join("README.md")).unwrap();
    assert!(md.contains("(temperature 1, top-k 30)"), "{md}");
    let o = run(&["--sections", "drift", "--top-p", "0"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--top-p must be in (0, 1], got 0"), "{}", stderr(&o));
    let o = run(&["--sections", "motion", "--seed", "1", "--fresh"]);
    assert!(o.status.success() && stderr(&o).contains("[motion] the estimator's own accuracy"), "{}", stderr(&o));

    let o = run(&["--variant", "broken"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--variant `broken`: expected NAME=PATH"), "{}", stderr(&o));
    // --readme: the block between the markers takes the summary; a README without them
    // is refused before any work.
    let readme = dir.path().join("README.md");
    std::fs::write(&readme, "# x\n").unwrap();
    let o = run(&["--sections", "compute", "--readme", readme.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("<!-- eval all: begin -->") && !stderr(&o).contains("[compute]"), "{}", stderr(&o));
    std::fs::write(&readme, "# x\n<!-- eval all: begin -->\nold\n<!-- eval all: end -->\nend\n").unwrap();
    let o = run(&["--sections", "compute", "--readme", readme.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let quoted = std::fs::read_to_string(&readme).unwrap();
    let summary = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert_eq!(quoted, format!("# x\n<!-- eval all: begin -->\n{summary}<!-- eval all: end -->\nend\n"));
    assert!(summary.contains("Compute (Fig. 6)"), "{summary}");
    // --equal-budget-tokenizer: a temporal tokenizer of the baseline's budget gets a row of
    // its own (and a summary line beside the baseline); the tokenizer under test is no such row.
    let v1: &'static str = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/weights/ablation/tokenizer-v1.safetensors");
    let shipped_tokenizer: &'static str = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/weights/tokenizer.safetensors");
    if Path::new(v1).is_file() && per_frame_shipped {
        let o = run(&["--sections", "tokenizer", "--equal-budget-tokenizer", v1]);
        assert!(o.status.success(), "{}", stderr(&o));
        let summary = std::fs::read_to_string(out.join("summary.md")).unwrap();
        assert!(out.join("tokenizer_temporal_equal_budget.png").is_file() && summary.contains("Tokenizer (Table 1) at the per-frame baseline's budget"), "{summary}");
        let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
        assert!(r["tokenizer"]["temporal_equal_budget"]["psnr"].as_f64().unwrap() > 0.0, "{r}");
    }
    if Path::new(shipped_tokenizer).is_file() {
        let o = run(&["--sections", "tokenizer", "--tokenizer", shipped_tokenizer, "--equal-budget-tokenizer", shipped_tokenizer]);
        assert!(o.status.success(), "{}", stderr(&o));
        let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
        assert!(r["tokenizer"]["temporal"].is_object() && r["tokenizer"]["temporal_equal_budget"].is_null(), "{r}");
    }
    let o = run(&["--sections", "tokenizer,speed"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("unknown section `speed`"), "{}", stderr(&o));
    // Some sections only: the others say they were not run.
    let o = run(&["--sections", "compute"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(out.join("README.md")).unwrap();
    assert_eq!(md.matches("Not run in this report").count(), 7, "{md}");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
    assert!(r["tokenizer"].is_null() && r["compute"].is_array(), "{r}");
}

/// Table 3 with FVD: the model under test, the tokenizer floor and every shipped variant
/// follow the same new drives, and the floor (the true drives through the tokenizer) is
/// nearer the truth than any generated rollout.
#[test]
fn eval_all_ablation_scores_fvd_along_new_drives() {
    let dir = tempfile::tempdir().unwrap();
    let ds = tiny_dataset(dir.path());
    let out = dir.path().join("report");
    let o = dw(&["eval", "all", "--data", &ds, "--out", out.to_str().unwrap(), "--quick", "--sections", "ablation"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
    let t = &r["ablation"];
    assert_eq!((t["clips"].as_u64(), t["context_frames"].as_u64(), t["frames"].as_u64()), (Some(2), Some(10), Some(10)), "{t}");
    let fvd = |row: &str| t["rows"][row]["10"].as_f64().unwrap_or_else(|| panic!("{row}: {t}"));
    let floor = fvd("tokenizer floor");
    let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/weights/ablation");
    let mut rows = vec!["model"];
    rows.extend(["full", "no-ba", "no-rms", "neither"].into_iter().filter(|n| Path::new(&format!("{shipped}/world-{n}.safetensors")).is_file()));
    for row in rows {
        assert!(fvd(row) > floor && floor >= 0.0, "{row}: {t}");
    }
    let md = std::fs::read_to_string(out.join("README.md")).unwrap();
    assert!(md.contains("new drives of the data policy"), "{md}");
}

/// `eval world` on the default model (the shipped weights, else the tiny random model):
/// every table part is there and bad flags are named.
#[test]
fn eval_world_reports_controllability_path_following_and_planning() {
    let dir = tempfile::tempdir().unwrap();
    let ds = tiny_dataset(dir.path());
    let motion: &'static str = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/weights/motion.safetensors");
    let args = |paths: &'static str, context: &'static str, split: &'static str, motion: &'static str| -> Vec<String> {
        ["eval", "world", "--data", &ds, "--clips", "1", "--context", context, "--frames", "5", "--paths", paths, "--split", split]
            .iter()
            .chain(&["--distribution", "false", "--motion", motion, "--supersample", "1"])
            .map(|s| s.to_string())
            .collect()
    };
    let mut ok = args("straight,left", "4", "test", motion);
    ok.push("--json".into());
    let o = dw(&ok.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let shipped = dw_pipeline::files_exist(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/weights")));
    assert_eq!(r["generator"], if shipped { "drivingworld" } else { "tiny" });
    for k in ["straight", "left"] {
        let p = &r["paths"][k];
        assert_eq!(p["psnr_per_frame"].as_array().unwrap().len(), 5, "{p}");
        assert!(p["psnr"].as_f64().unwrap() > 0.0 && p["ssim"].as_f64().unwrap() <= 1.0, "{p}");
        // The tokenizer's floor: its reconstruction of the true future is closer to it
        // than the model's guess, and the estimator reads it at every horizon reached.
        if shipped {
            assert!(p["tokenizer_psnr"].as_f64().unwrap() > p["psnr"].as_f64().unwrap(), "{p}");
        }
        assert_eq!(p["tokenizer_error_m"].as_object().unwrap().len(), p["path_error_m"].as_object().unwrap().len(), "{p}");
        // Pose likelihood: the frames after a 4-frame context that fit the model's window
        // (all 5 here), scored under both paths' poses.
        let l = &p["pose_likelihood"];
        assert_eq!(l["frames"], 5, "{l}");
        let (own, other) = (l["nll_own_poses"].as_f64().unwrap(), l["nll_other_poses"].as_f64().unwrap());
        // The same frames under other pose tokens: the poses reach the image predictions.
        assert!(own > 0.0 && other > 0.0 && own != other, "{l}");
    }
    assert_eq!(r["planning"]["rollouts"], 1);
    // The recorded drive is a path too; past the clip's end (4 + 12 of 16 frames) it runs in
    // its own, shorter rollout while the presets go on.
    let mut long = args("recorded,straight", "4", "test", motion);
    let at = long.iter().position(|s| s == "--frames").unwrap();
    long[at + 1] = "14".into();
    long.extend(["--json".to_string(), "--planning".into(), "false".into()]);
    let o = dw(&long.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let frames = |k: &str| r["paths"][k]["psnr_per_frame"].as_array().map(|a| a.len());
    assert_eq!((frames("recorded"), frames("straight")), (Some(12), Some(14)), "{r}");
    // 14 frames reach the 1 s horizon: position and heading errors there, the heading
    // wrapped to [0, 180] degrees.
    let p = &r["paths"]["straight"];
    for k in ["path_error_m", "estimator_error_m", "tokenizer_error_m", "heading_error_deg", "estimator_heading_error_deg", "tokenizer_heading_error_deg"] {
        let m = p[k].as_object().unwrap();
        assert_eq!(m.keys().collect::<Vec<_>>(), ["1s"], "{k}: {p}");
        let v = m["1s"].as_f64().unwrap();
        let heading = k.contains("heading");
        assert!(v >= 0.0 && (!heading || v <= 180.0), "{k}: {p}");
    }
    assert!(r["planning"].is_null());
    // Without controllability (Table 3's variants roll out for FVD only; planning stands
    // in for it here): the recorded drive, shorter than --frames, is not rolled out, and
    // the straight rollout is the same one as above.
    let mut fvd_only = long.clone();
    let at = fvd_only.iter().position(|s| s == "--planning").unwrap();
    fvd_only[at + 1] = "true".into();
    fvd_only.extend(["--controllability".to_string(), "false".into()]);
    let o = dw(&fvd_only.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    let only: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(only["paths"].as_object().unwrap().is_empty() && only["ssim"].is_null(), "{only}");
    assert!((only["psnr"].as_f64().unwrap() - r["paths"]["straight"]["psnr"].as_f64().unwrap()).abs() < 1e-9, "{only} vs {r}");
    assert_eq!(only["planning"]["rollouts"], 1, "{only}");
    // FVD without controllability (as for Table 3's variants), with its tokenizer floor:
    // two 14-frame rollouts from one context.
    let mut fvd = args("recorded,straight,left", "4", "test", motion);
    let at = fvd.iter().position(|s| s == "--frames").unwrap();
    fvd[at + 1] = "14".into();
    let at = fvd.iter().position(|s| s == "--distribution").unwrap();
    fvd[at + 1] = "true".into();
    fvd.extend(["--controllability", "false", "--planning", "false", "--fid", "false", "--json"].map(String::from));
    let o = dw(&fvd.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    let f: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(f["fvd"].as_f64().unwrap() > 0.0 && f["tokenizer_fvd"].as_f64().unwrap() > 0.0 && f["fid"].is_null(), "{f}");
    assert_eq!(f["fvd_at"].as_object().unwrap().keys().collect::<Vec<_>>(), ["10"], "{f}");
    // Only the recorded drive, which ends before --frames: nothing would be rolled out.
    let mut short = long.clone();
    let at = short.iter().position(|s| s == "--paths").unwrap();
    short[at + 1] = "recorded".into();
    let at = short.iter().position(|s| s == "--distribution").unwrap();
    short[at + 1] = "true".into();
    short.extend(["--controllability".to_string(), "false".into()]);
    let mut nothing = args("straight", "4", "test", motion);
    nothing.extend(["--controllability", "false", "--planning", "false"].map(String::from));
    let bad = [
        (nothing, "nothing to measure"),
        (short, "no path reaches --frames 14"),
        (args("zigzag", "4", "test", motion), "unknown path preset `zigzag`"),
        (args("straight", "99", "test", motion), "--context must be in"),
        (args("straight", "4", "nope", motion), "nope"),
        (args("straight", "4", "test", "/nonexistent/m.safetensors"), "/nonexistent/m.safetensors"),
    ];
    assert_fails_with(bad.iter().map(|(a, n)| (a.iter().map(String::as_str).collect(), *n)).collect());
}

/// `weights` names what a file is and the hashes that pair files: the shipped world model
/// learned the codes the shipped tokenizer makes, and each hash is the manifest's.
#[test]
fn weights_names_each_file_and_the_hashes_that_pair_them() {
    let w = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/weights");
    let (tok, world, motion) = (format!("{w}/tokenizer.safetensors"), format!("{w}/world.safetensors"), format!("{w}/motion.safetensors"));
    let o = dw(&["weights", &tok, &world, &motion, "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let kinds: Vec<&str> = v.as_array().unwrap().iter().map(|i| i["kind"].as_str().unwrap()).collect();
    assert_eq!(kinds, ["tokenizer", "world", "motion"]);
    assert_eq!(v[0]["temporal"], true);
    assert_eq!(v[0]["codes_sha256"], v[1]["tokenizer_sha256"], "the world model reads the tokenizer's codes: {v}");
    let manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(format!("{w}/manifest.json")).unwrap()).unwrap();
    for (i, name) in ["tokenizer.safetensors", "world.safetensors", "motion.safetensors"].iter().enumerate() {
        assert_eq!(v[i]["sha256"], manifest[name]["sha256"], "{name}");
        assert!(v[i]["parameters"].as_u64().unwrap() > 1000, "{name}");
    }
    // Computed cost per frame: the tokenizer's each way, the world model's per generated frame.
    let (enc, dec) = (v[0]["tokenizer_gflop"]["encode_gflop"].as_f64().unwrap(), v[0]["tokenizer_gflop"]["decode_gflop"].as_f64().unwrap());
    assert!(enc > 0.1 && dec > 0.1, "{}", v[0]);
    assert!(v[1]["world_gflop_per_frame"].as_f64().unwrap() > 0.1, "{}", v[1]);
    // One field per line, for scripts.
    let o = dw(&["weights", "--field", "codes_sha256", &tok]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(String::from_utf8_lossy(&o.stdout).trim(), v[0]["codes_sha256"].as_str().unwrap());
    let o = dw(&["weights", &world]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("trained on  the codes of tokenizer"), "{}", String::from_utf8_lossy(&o.stdout));

    let dir = tempfile::tempdir().unwrap();
    let cut = dir.path().join("cut.safetensors");
    std::fs::write(&cut, &std::fs::read(&tok).unwrap()[..4000]).unwrap();
    let readme = concat!(env!("CARGO_MANIFEST_DIR"), "/../README.md");
    assert_fails_with(vec![
        (vec!["weights", cut.to_str().unwrap()], "is not a valid safetensors file"),
        (vec!["weights", readme], "is not a valid safetensors file"),
        (vec!["weights", "no/such.safetensors"], "cannot read no/such.safetensors"),
        (vec!["weights", "--field", "colour", &tok], "unknown field `colour`"),
        (vec!["weights", "--field", "step", &tok], "a tokenizer file has no step"),
    ]);
}
