//! The shipped weights are what the manifest says they are, and each one loads for what
//! it is for: every file in models/weights/ has a manifest entry whose sha256 matches it,
//! and every world model runs with the shipped tokenizer (as `eval all` and `serve
//! --variant` run the ablation variants).

use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

fn weights() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/weights")
}

/// Every `.safetensors` under `dir`, as paths relative to `root`.
fn safetensors(root: &Path, dir: &Path, out: &mut Vec<String>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            safetensors(root, &p, out);
        } else if p.extension().is_some_and(|x| x == "safetensors") {
            out.push(p.strip_prefix(root).unwrap().to_string_lossy().replace('\\', "/"));
        }
    }
}

#[test]
fn every_shipped_file_has_a_manifest_entry_that_matches_it() {
    let root = weights();
    let manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(root.join("manifest.json")).unwrap()).unwrap();
    let mut files = Vec::new();
    safetensors(&root, &root, &mut files);
    assert!(!files.is_empty(), "no shipped weights in {}", root.display());
    for f in &files {
        let entry = &manifest[f.as_str()];
        assert!(entry.is_object(), "{f} has no entry in manifest.json");
        assert!(entry["what"].is_string() && entry["command"].is_string(), "{f}: the entry says what it is and how it was made");
        let want = entry["sha256"].as_str().unwrap_or_else(|| panic!("{f}: the entry has no sha256"));
        let got = format!("{:x}", Sha256::digest(std::fs::read(root.join(f)).unwrap()));
        assert_eq!(got, want, "{f}: the file is not the one the manifest describes");
        let mb = std::fs::metadata(root.join(f)).unwrap().len() as f64 / 1e6;
        assert!(mb < 40.0, "{f} is {mb:.1} MB: shipped files stay under 40 MB");
    }
    for name in manifest.as_object().unwrap().keys() {
        assert!(files.contains(name), "manifest.json describes {name}, which is not shipped");
    }
}

#[test]
fn every_shipped_world_model_runs_with_the_tokenizer_it_names() {
    let root = weights();
    if !dw_pipeline::files_exist(&root) {
        eprintln!("no trained weights shipped: nothing to check");
        return;
    }
    let folder = drivingworld::load_checkpoint(&root).unwrap();
    let mut files = Vec::new();
    safetensors(&root, &root, &mut files);
    for f in files.iter().filter(|f| f.starts_with("ablation/world-") || *f == dw_pipeline::WORLD_FILE) {
        let p = drivingworld::load_checkpoint(&root.join(f)).unwrap_or_else(|e| panic!("{f}: {e:#}"));
        // The file names its tokenizer (the one it was paired with), so no other can be.
        let meta = dw_worldmodel::read_meta(root.join(f)).unwrap();
        assert!(meta.tokenizer_sha256.is_some() && meta.tokenizer_sha256 == p.info().codes_sha256, "{f} does not name the tokenizer it was trained on");
    }
    // The shipped folder's world model alone is the same pipeline as the folder.
    assert_eq!(drivingworld::load_checkpoint(&root.join(dw_pipeline::WORLD_FILE)).unwrap().hash(), folder.hash());
}

/// A world-model file runs with the shipped tokenizer it names, whichever that is; one
/// that names a tokenizer not shipped is refused by name.
#[test]
fn a_world_model_file_finds_the_tokenizer_it_names() {
    let root = weights();
    let per_frame = root.join("ablation/tokenizer-per-frame.safetensors");
    if !dw_pipeline::files_exist(&root) || !per_frame.is_file() {
        eprintln!("no trained weights shipped: nothing to check");
        return;
    }
    // The shipped world model's shape, on the per-frame tokenizer's vocabulary.
    let mut cfg = dw_worldmodel::read_meta(root.join(dw_pipeline::WORLD_FILE)).unwrap().model;
    cfg.codebook_size = dw_tokenizer::read_config(&per_frame).unwrap().expect("the per-frame tokenizer stores its config").codebook_size;
    let trainer = dw_worldmodel::Trainer::<dw_worldmodel::DrivingWorld>::new(&cfg, Default::default(), &candle_core::Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (on_per_frame, on_unknown) = (dir.path().join("a.safetensors"), dir.path().join("b.safetensors"));
    // A world model names the codes it learned: a decoder fine-tune's are its parent's.
    let codes = dw_pipeline::codes_sha256(&per_frame).unwrap();
    trainer.export_f16(&on_per_frame, Some(&codes)).unwrap();
    trainer.export_f16(&on_unknown, Some(&"0".repeat(64))).unwrap();
    let p = drivingworld::load_checkpoint(&on_per_frame).unwrap();
    assert_eq!(p.info().codes_sha256.as_deref(), Some(codes.as_str()));
    assert_eq!(p.info().tokenizer_sha256, Some(dw_pipeline::file_sha256(&per_frame).unwrap()), "the shipped per-frame file itself");
    assert!(!p.tokenizer().config().temporal, "the per-frame tokenizer");
    let e = format!("{:#}", drivingworld::load_checkpoint(&on_unknown).unwrap_err());
    assert!(e.contains("was trained on the codes of tokenizer 000000000000, which is not shipped"), "{e}");
}

/// Candidates (`models/candidates/`, weights measured but not yet shipped) are what their
/// manifest says; a tokenizer candidate that names a parent makes the codes the shipped
/// world model was trained on, so it can replace the shipped tokenizer alone; and a world
/// model candidate lies in a checkpoint folder with the tokenizer whose codes it learned,
/// so the folder is a pair to try (`serve --checkpoint DIR`) or to ship whole.
#[test]
fn every_candidate_is_described_and_pairs_with_what_it_replaces() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/candidates");
    let Ok(text) = std::fs::read(dir.join("manifest.json")) else {
        eprintln!("no candidates: nothing to check");
        return;
    };
    let manifest: serde_json::Value = serde_json::from_slice(&text).unwrap();
    let mut files = Vec::new();
    safetensors(&dir, &dir, &mut files);
    let shipped_world = weights().join(dw_pipeline::WORLD_FILE);
    let world_tok = dw_worldmodel::read_meta(&shipped_world).unwrap().tokenizer_sha256;
    for f in &files {
        let entry = &manifest[f.as_str()];
        assert!(entry["what"].is_string() && entry["command"].is_string(), "{f} has no manifest entry saying what it is and how it was made");
        let got = format!("{:x}", Sha256::digest(std::fs::read(dir.join(f)).unwrap()));
        assert_eq!(entry["sha256"].as_str(), Some(got.as_str()), "{f}: the file is not the one the manifest describes");
        if let Ok(meta) = dw_worldmodel::read_meta(dir.join(f)) {
            let folder = dir.join(f).parent().unwrap().to_path_buf();
            let pair = drivingworld::load_checkpoint(&folder).unwrap_or_else(|e| panic!("{f}: its folder is not a checkpoint folder that loads: {e:#}"));
            assert!(meta.tokenizer_sha256.is_some() && pair.info().codes_sha256 == meta.tokenizer_sha256, "{f} does not name the codes of the tokenizer beside it");
            continue;
        }
        let Some(parent) = dw_tokenizer::read_codes_of(&dir.join(f)).unwrap() else { continue };
        assert_eq!(entry["codes_of"].as_str(), Some(parent.as_str()), "{f}: the manifest names another parent");
        if world_tok.as_deref() == Some(parent.as_str()) {
            let p = dw_pipeline::Pipeline::load_files(&dir.join(f), &shipped_world, &candle_core::Device::Cpu).unwrap_or_else(|e| panic!("{f}: {e:#}"));
            assert_eq!(p.info().codes_sha256.as_deref(), Some(parent.as_str()));
        }
    }
    for name in manifest.as_object().unwrap().keys() {
        assert!(files.contains(name), "models/candidates/manifest.json describes {name}, which is not there");
    }
}
