//! `dataset.json`: what a dataset directory holds, written last by the writer.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::clip::FrameSize;
use crate::error::{Error, Result};
use crate::pose_tokenizer::PoseTokenizerConfig;

/// File name of the manifest inside a dataset directory.
pub const MANIFEST_FILE: &str = "dataset.json";
/// Value of the manifest's `format` field.
pub const MANIFEST_FORMAT: &str = "dw-dataset";
/// Manifest version this build writes and reads.
pub const MANIFEST_VERSION: u32 = 1;

/// Contents of `dataset.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetManifest {
    /// Always [`MANIFEST_FORMAT`].
    pub format: String,
    /// Manifest version, [`MANIFEST_VERSION`].
    pub version: u32,
    /// Size shared by every frame of every split; `None` for an empty dataset.
    pub frame_size: Option<FrameSize>,
    /// Frame rate shared by every clip; `None` for an empty dataset.
    pub fps: Option<f64>,
    /// Bins the dataset was meant to be tokenized with, if the producer chose them.
    #[serde(default)]
    pub pose_tokenizer: Option<PoseTokenizerConfig>,
    /// Free text: generator, source, command line.
    #[serde(default)]
    pub description: String,
    /// The splits, in the order they were created.
    pub splits: Vec<SplitEntry>,
}

/// One split in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitEntry {
    /// Split name (`train`, `val`, `test`, ...).
    pub name: String,
    /// File name of its `.dwc`, relative to the dataset directory.
    pub file: String,
    /// Number of clips.
    pub clips: usize,
    /// Number of frames over all clips.
    pub frames: u64,
    /// Distinct procedural world seeds of its clips, ascending (empty for real data).
    #[serde(default)]
    pub world_seeds: Vec<u64>,
}

/// What the producer adds to the manifest when finishing a dataset.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DatasetInfo {
    /// Bins to record in the manifest, if any.
    pub pose_tokenizer: Option<PoseTokenizerConfig>,
    /// Free text for the manifest.
    pub description: String,
}

impl DatasetManifest {
    /// Reads and checks `dir/dataset.json`.
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST_FILE);
        if !path.is_file() {
            return Err(Error::invalid(
                dir,
                format!("missing {MANIFEST_FILE}: not a dataset directory"),
            ));
        }
        let bytes = std::fs::read(&path).map_err(Error::io(&path, "read"))?;
        let manifest: DatasetManifest =
            serde_json::from_slice(&bytes).map_err(|source| Error::Json {
                path: path.clone(),
                source,
            })?;
        manifest.check(&path)?;
        Ok(manifest)
    }

    /// Writes `dir/dataset.json` atomically (temporary file, then rename).
    pub fn write(&self, dir: &Path) -> Result<()> {
        let path = dir.join(MANIFEST_FILE);
        let tmp = dir.join(format!("{MANIFEST_FILE}.tmp"));
        let json = serde_json::to_vec_pretty(self).map_err(|source| Error::Json {
            path: path.clone(),
            source,
        })?;
        std::fs::write(&tmp, json).map_err(Error::io(&tmp, "write"))?;
        std::fs::rename(&tmp, &path).map_err(Error::io(&path, "rename the temporary manifest to"))
    }

    /// The entry of split `name`.
    pub fn split(&self, name: &str) -> Option<&SplitEntry> {
        self.splits.iter().find(|s| s.name == name)
    }

    fn check(&self, path: &Path) -> Result<()> {
        if self.format != MANIFEST_FORMAT {
            return Err(Error::invalid(
                path,
                format!("format is {:?}, expected {MANIFEST_FORMAT:?}", self.format),
            ));
        }
        if self.version != MANIFEST_VERSION {
            return Err(Error::Version {
                path: path.to_path_buf(),
                found: self.version,
                supported: MANIFEST_VERSION,
            });
        }
        if let Some(cfg) = &self.pose_tokenizer {
            cfg.validate()
                .map_err(|e| Error::invalid(path, e.to_string()))?;
        }
        for s in &self.splits {
            check_split_name(path, &s.name)?;
            if s.file.is_empty() || s.file.contains(['/', '\\']) || s.file.starts_with('.') {
                return Err(Error::invalid(
                    path,
                    format!(
                        "split `{}`: file {:?} is not a plain file name",
                        s.name, s.file
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// Split names become file names, so they are restricted to `[A-Za-z0-9_-]+`.
pub(crate) fn check_split_name(path: &Path, name: &str) -> Result<()> {
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    {
        return Err(Error::invalid(
            path,
            format!("split name {name:?} must be non-empty ASCII letters, digits, `_` or `-`"),
        ));
    }
    Ok(())
}
