//! Streaming writers: clips go to disk as they come, the index is written at the end.

use std::collections::BTreeSet;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::clip::{Clip, FrameSize};
use crate::error::{Error, Result};
use crate::format::layout::{self, ClipLoc, Footer, FrameLoc, FILE_HEADER_LEN, FRAME_PREFIX_LEN};
use crate::format::manifest::{
    check_split_name, DatasetInfo, DatasetManifest, SplitEntry, MANIFEST_FILE,
};
use crate::format::manifest::{MANIFEST_FORMAT, MANIFEST_VERSION};

/// Frame rates closer than this are the same rate.
const FPS_TOLERANCE: f64 = 1e-9;

/// Writes one `.dwc` split file, one clip at a time.
#[derive(Debug)]
pub struct SplitWriter {
    name: String,
    path: PathBuf,
    out: BufWriter<File>,
    /// Bytes written so far, i.e. the offset of the next record.
    pos: u64,
    clips: Vec<ClipLoc>,
    frame_size: Option<FrameSize>,
    fps: Option<f64>,
    frames: u64,
    world_seeds: BTreeSet<u64>,
    /// Reused buffers: the clip header and one compressed frame.
    header: Vec<u8>,
    compressed: Vec<u8>,
}

impl SplitWriter {
    /// Creates (or truncates) the split file at `path`; its name is the file stem.
    pub fn create(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let file = File::create(&path).map_err(Error::io(&path, "create"))?;
        let mut out = BufWriter::with_capacity(1 << 20, file);
        out.write_all(&layout::file_header())
            .map_err(Error::io(&path, "write"))?;
        Ok(SplitWriter {
            name,
            path,
            out,
            pos: FILE_HEADER_LEN,
            clips: Vec::new(),
            frame_size: None,
            fps: None,
            frames: 0,
            world_seeds: BTreeSet::new(),
            header: Vec::new(),
            compressed: Vec::new(),
        })
    }

    /// The split's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Clips written so far.
    pub fn clips(&self) -> usize {
        self.clips.len()
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Appends `clip`. A clip that fails validation (no frames, frames and poses of
    /// different lengths, mixed frame sizes, non-finite poses, another frame rate) is
    /// rejected before anything is written, so the writer stays usable.
    pub fn write_clip(&mut self, clip: &Clip) -> Result<()> {
        let size = self.check_clip(clip)?;
        let meta_json = serde_json::to_vec(&clip.meta).map_err(|source| Error::Json {
            path: self.path.clone(),
            source,
        })?;
        if meta_json.len() > u32::MAX as usize {
            return Err(self.bad_clip(
                clip,
                format!("meta JSON is {} bytes, over the u32 limit", meta_json.len()),
            ));
        }

        let header_offset = self.pos;
        self.header.clear();
        layout::encode_clip_header(&meta_json, size, &clip.poses, &mut self.header);
        self.out
            .write_all(&self.header)
            .map_err(Error::io(&self.path, "write"))?;
        self.pos += self.header.len() as u64;

        let mut frames = Vec::with_capacity(clip.len());
        for frame in &clip.frames {
            let raw = frame.as_raw();
            self.compressed
                .resize(lz4_flex::block::get_maximum_output_size(raw.len()), 0);
            let n = lz4_flex::block::compress_into(raw, &mut self.compressed)
                .map_err(|e| Error::invalid(&self.path, format!("lz4 compression failed: {e}")))?;
            let payload = &self.compressed[..n];
            let record_len = FRAME_PREFIX_LEN + n;
            if record_len > u32::MAX as usize {
                return Err(self.bad_clip(
                    clip,
                    format!("a compressed frame of {n} bytes is over the u32 limit"),
                ));
            }
            self.out
                .write_all(&(n as u32).to_le_bytes())
                .map_err(Error::io(&self.path, "write"))?;
            self.out
                .write_all(&crc32fast::hash(payload).to_le_bytes())
                .map_err(Error::io(&self.path, "write"))?;
            self.out
                .write_all(payload)
                .map_err(Error::io(&self.path, "write"))?;
            frames.push(FrameLoc {
                offset: self.pos,
                len: record_len as u32,
            });
            self.pos += record_len as u64;
        }

        self.clips.push(ClipLoc {
            header_offset,
            header_len: self.header.len() as u32,
            frames,
        });
        self.frames += clip.len() as u64;
        self.frame_size = Some(size);
        self.fps = Some(clip.meta.fps);
        self.world_seeds.extend(clip.meta.world_seed);
        Ok(())
    }

    /// Writes the index and footer and flushes the file; returns the manifest entry.
    pub fn finish(mut self) -> Result<SplitEntry> {
        let index = layout::encode_index(&self.clips);
        let footer = layout::encode_footer(&Footer {
            index_offset: self.pos,
            index_len: index.len() as u64,
            index_crc: crc32fast::hash(&index),
            clip_count: self.clips.len() as u32,
        });
        self.out
            .write_all(&index)
            .map_err(Error::io(&self.path, "write"))?;
        self.out
            .write_all(&footer)
            .map_err(Error::io(&self.path, "write"))?;
        let file = self.out.into_inner().map_err(|e| Error::Io {
            path: self.path.clone(),
            action: "flush",
            source: e.into_error(),
        })?;
        file.sync_all().map_err(Error::io(&self.path, "sync"))?;
        let file_name = self
            .path
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        Ok(SplitEntry {
            name: self.name,
            file: file_name,
            clips: self.clips.len(),
            frames: self.frames,
            world_seeds: self.world_seeds.into_iter().collect(),
        })
    }

    fn bad_clip(&self, clip: &Clip, problem: String) -> Error {
        Error::invalid(
            &self.path,
            format!("clip {} `{}`: {problem}", self.clips.len(), clip.meta.name),
        )
    }

    /// Validates `clip` against itself and the clips already written; returns its frame size.
    fn check_clip(&self, clip: &Clip) -> Result<FrameSize> {
        let index = self.clips.len();
        let Some(first) = clip.frames.first() else {
            return Err(self.bad_clip(clip, "has no frames".into()));
        };
        if clip.frames.len() != clip.poses.len() {
            return Err(self.bad_clip(
                clip,
                format!(
                    "{} frames but {} poses",
                    clip.frames.len(),
                    clip.poses.len()
                ),
            ));
        }
        if clip.len() > u32::MAX as usize || index >= u32::MAX as usize {
            return Err(self.bad_clip(clip, "too many frames or clips for u32 counts".into()));
        }
        if !(clip.meta.fps.is_finite() && clip.meta.fps > 0.0) {
            return Err(self.bad_clip(
                clip,
                format!("fps must be finite and positive, got {}", clip.meta.fps),
            ));
        }
        if let Some(fps) = self.fps {
            if (fps - clip.meta.fps).abs() > FPS_TOLERANCE {
                return Err(self.bad_clip(
                    clip,
                    format!("fps {} differs from the split's {fps}", clip.meta.fps),
                ));
            }
        }
        let size = FrameSize::of(first);
        if let Some(expected) = self.frame_size {
            if expected != size {
                let location = format!(
                    "clip {index} `{}` (the split's earlier clips)",
                    clip.meta.name
                );
                return Err(Error::FrameSize {
                    path: self.path.clone(),
                    location,
                    expected,
                    found: size,
                });
            }
        }
        for (j, frame) in clip.frames.iter().enumerate() {
            if FrameSize::of(frame) != size {
                let location = format!("clip {index} `{}` frame {j}", clip.meta.name);
                return Err(Error::FrameSize {
                    path: self.path.clone(),
                    location,
                    expected: size,
                    found: FrameSize::of(frame),
                });
            }
        }
        if let Some(j) = clip.poses.iter().position(|p| !p.is_finite()) {
            let location = format!(
                "clip {index} `{}` frame {j} ({:?})",
                clip.meta.name, clip.poses[j]
            );
            return Err(Error::NonFinitePose {
                path: self.path.clone(),
                location,
            });
        }
        Ok(size)
    }
}

/// Writes a dataset directory: one [`SplitWriter`] per split, then `dataset.json`.
#[derive(Debug)]
pub struct DatasetWriter {
    dir: PathBuf,
    splits: Vec<SplitWriter>,
}

impl DatasetWriter {
    /// Creates `dir` if needed and one `<name>.dwc` per split. An existing `dataset.json`
    /// is removed first, so an interrupted rewrite is never read as the old dataset.
    pub fn create(dir: impl AsRef<Path>, split_names: &[&str]) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let mut seen = BTreeSet::new();
        for name in split_names {
            check_split_name(&dir, name)?;
            if !seen.insert(*name) {
                return Err(Error::invalid(&dir, format!("split `{name}` given twice")));
            }
        }
        std::fs::create_dir_all(&dir).map_err(Error::io(&dir, "create directory"))?;
        let manifest = dir.join(MANIFEST_FILE);
        if manifest.exists() {
            std::fs::remove_file(&manifest)
                .map_err(Error::io(&manifest, "remove the old manifest"))?;
        }
        let splits = split_names
            .iter()
            .map(|name| SplitWriter::create(dir.join(format!("{name}.dwc"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(DatasetWriter { dir, splits })
    }

    /// The writer of split `name`.
    pub fn split(&mut self, name: &str) -> Result<&mut SplitWriter> {
        let known: Vec<String> = self.splits.iter().map(|s| s.name.clone()).collect();
        match self.splits.iter_mut().find(|s| s.name == name) {
            Some(split) => Ok(split),
            None => Err(Error::invalid(
                &self.dir,
                format!("no split `{name}` (created: {})", known.join(", ")),
            )),
        }
    }

    /// Finishes every split, checks they share frame size and rate, and writes `dataset.json`.
    pub fn finish(self, info: DatasetInfo) -> Result<DatasetManifest> {
        if let Some(cfg) = &info.pose_tokenizer {
            cfg.validate()?;
        }
        let mut frame_size: Option<(String, FrameSize)> = None;
        let mut fps: Option<(String, f64)> = None;
        let mut entries = Vec::with_capacity(self.splits.len());
        for split in self.splits {
            let path = split.path.clone();
            let (size, rate) = (split.frame_size, split.fps);
            let entry = split.finish()?;
            if let Some(size) = size {
                match &frame_size {
                    Some((other, expected)) if *expected != size => {
                        let location = format!(
                            "split `{}` (split `{other}` has the expected size)",
                            entry.name
                        );
                        return Err(Error::FrameSize {
                            path,
                            location,
                            expected: *expected,
                            found: size,
                        });
                    }
                    Some(_) => {}
                    None => frame_size = Some((entry.name.clone(), size)),
                }
            }
            if let Some(rate) = rate {
                match &fps {
                    Some((other, expected)) if (expected - rate).abs() > FPS_TOLERANCE => {
                        return Err(Error::invalid(
                            &path,
                            format!("fps {rate} differs from split `{other}`'s {expected}"),
                        ));
                    }
                    Some(_) => {}
                    None => fps = Some((entry.name.clone(), rate)),
                }
            }
            entries.push(entry);
        }
        let manifest = DatasetManifest {
            format: MANIFEST_FORMAT.to_string(),
            version: MANIFEST_VERSION,
            frame_size: frame_size.map(|(_, s)| s),
            fps: fps.map(|(_, f)| f),
            pose_tokenizer: info.pose_tokenizer,
            description: info.description,
            splits: entries,
        };
        manifest.write(&self.dir)?;
        Ok(manifest)
    }
}
