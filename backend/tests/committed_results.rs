//! The committed report is the shipped models' and the README quotes it: docs/results was
//! written by `eval all` from the weights in models/weights/ (the hashes it records are
//! the manifest's), and the README's numbers block is the report's summary, unedited.

use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn read(rel: &str) -> String {
    std::fs::read_to_string(root().join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

#[test]
fn the_committed_report_is_of_the_shipped_weights() {
    let report: serde_json::Value = serde_json::from_str(&read("docs/results/results.json")).unwrap();
    let manifest: serde_json::Value = serde_json::from_str(&read("models/weights/manifest.json")).unwrap();
    assert_eq!(report["quick"], false, "docs/results is a full run, not --quick");
    for (key, file) in [("world_sha256", "world.safetensors"), ("tokenizer_sha256", "tokenizer.safetensors")] {
        let shipped = manifest[file]["sha256"].as_str().unwrap_or_else(|| panic!("manifest.json: no sha256 for {file}"));
        assert_eq!(report[key].as_str(), Some(shipped), "docs/results/results.json `{key}` is not the shipped {file}: rerun `eval all` (README, Shipped models)");
    }
}

#[test]
fn the_readme_quotes_the_report_summary_unedited() {
    let (readme, summary) = (read("README.md"), read("docs/results/summary.md"));
    let (begin, end) = ("<!-- eval all: begin -->\n", "<!-- eval all: end -->");
    let start = readme.find(begin).expect("README.md has no `eval all: begin` marker") + begin.len();
    let stop = readme[start..].find(end).expect("README.md has no `eval all: end` marker after the begin marker") + start;
    assert!(summary.lines().count() > 5, "summary.md is nearly empty");
    assert_eq!(&readme[start..stop], summary, "README.md's block differs from docs/results/summary.md: rerun `eval all ... --readme README.md`");
}
