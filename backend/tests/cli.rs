//! The `drivingworld` binary as a user runs it: outputs on disk, exit codes and messages.

use std::path::Path;
use std::process::{Command, Output};

fn dw(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_drivingworld")).args(args).output().expect("run drivingworld")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn every_subcommand_has_help() {
    for args in [&["--help"][..], &["sim", "render", "--help"], &["sim", "bev", "--help"], &["data", "make", "--help"], &["data", "inspect", "--help"], &["bench", "--help"]] {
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
    for (args, needle) in cases {
        let o = dw(&args);
        assert_eq!(o.status.code(), Some(1), "{args:?} should fail with exit 1");
        let err = stderr(&o);
        assert!(err.contains(needle), "{args:?}: `{err}` should mention `{needle}`");
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    }
}
