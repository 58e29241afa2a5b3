//! Random-access readers of split files and dataset directories.
//!
//! Reads are positional (`pread`), so one [`SplitReader`] is shared by any number of
//! loader threads without a lock or a shared cursor: a `Mutex<File>` would serialise
//! every read, and a cloned file handle per thread would still need seek + read pairs.

use std::fs::File;
use std::io;
use std::path::{Path, PathBuf};

use image::RgbImage;

use crate::clip::{Clip, ClipMeta, FrameSize, Pose};
use crate::error::{Error, Result};
use crate::format::layout::{self, ClipLoc, FrameLoc, FILE_HEADER_LEN, FOOTER_LEN};
use crate::format::manifest::{DatasetManifest, SplitEntry, MANIFEST_FILE};

/// Frame rates closer than this are the same rate.
const FPS_TOLERANCE: f64 = 1e-9;

/// One clip as held in memory: everything but the frames.
#[derive(Debug, Clone)]
struct ClipEntry {
    meta: ClipMeta,
    size: FrameSize,
    poses: Vec<Pose>,
    frames: Vec<FrameLoc>,
}

/// A `.dwc` split file opened for random access. Opening reads the index and every
/// clip header (meta and poses), checking their checksums; frames are read on demand.
#[derive(Debug)]
pub struct SplitReader {
    name: String,
    path: PathBuf,
    file: File,
    file_len: u64,
    clips: Vec<ClipEntry>,
    frame_size: Option<FrameSize>,
    total_frames: u64,
}

impl SplitReader {
    /// Opens and checks `path`; the split's name is the file stem.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let file = File::open(&path).map_err(Error::io(&path, "open"))?;
        let file_len = file.metadata().map_err(Error::io(&path, "stat"))?.len();
        let locs = read_index(&file, &path, file_len)?;
        let clips = read_clip_headers(&file, &path, locs)?;
        let frame_size = clips.first().map(|c| c.size);
        let total_frames = clips.iter().map(|c| c.frames.len() as u64).sum();
        Ok(SplitReader {
            name,
            path,
            file,
            file_len,
            clips,
            frame_size,
            total_frames,
        })
    }

    /// The split's name (its manifest name, or the file stem).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Size of the file on disk.
    pub fn file_bytes(&self) -> u64 {
        self.file_len
    }

    /// Number of clips.
    pub fn len(&self) -> usize {
        self.clips.len()
    }

    /// True when the split holds no clips.
    pub fn is_empty(&self) -> bool {
        self.clips.is_empty()
    }

    /// Frames over all clips.
    pub fn total_frames(&self) -> u64 {
        self.total_frames
    }

    /// Size of every frame; `None` for an empty split.
    pub fn frame_size(&self) -> Option<FrameSize> {
        self.frame_size
    }

    /// Frame rate of every clip; `None` for an empty split.
    pub fn fps(&self) -> Option<f64> {
        self.clips.first().map(|c| c.meta.fps)
    }

    /// Metadata of clip `clip`.
    pub fn clip_meta(&self, clip: usize) -> Result<&ClipMeta> {
        Ok(&self.entry(clip)?.meta)
    }

    /// Number of frames of clip `clip`.
    pub fn clip_len(&self, clip: usize) -> Result<usize> {
        Ok(self.entry(clip)?.frames.len())
    }

    /// Global poses of clip `clip`, one per frame.
    pub fn poses(&self, clip: usize) -> Result<&[Pose]> {
        Ok(&self.entry(clip)?.poses)
    }

    /// Frame `frame` of clip `clip`.
    pub fn read_frame(&self, clip: usize, frame: usize) -> Result<RgbImage> {
        let mut frames = self.read_frames(clip, frame, 1)?;
        Ok(frames.pop().expect("one frame requested"))
    }

    /// The whole clip `clip`.
    pub fn read_clip(&self, clip: usize) -> Result<Clip> {
        let len = self.clip_len(clip)?;
        self.read_window(clip, 0, len)
    }

    /// Frames `start..start + len` of clip `clip` with their poses, reading only those
    /// frames. The window's `start_time` is moved to its first frame.
    pub fn read_window(&self, clip: usize, start: usize, len: usize) -> Result<Clip> {
        let frames = self.read_frames(clip, start, len)?;
        let entry = &self.clips[clip];
        let mut meta = entry.meta.clone();
        meta.start_time += start as f64 / meta.fps;
        Ok(Clip {
            meta,
            frames,
            poses: entry.poses[start..start + len].to_vec(),
        })
    }

    /// Decodes frames `start..start + len` of `clip` with one positional read (a clip's
    /// frame records are contiguous).
    fn read_frames(&self, clip: usize, start: usize, len: usize) -> Result<Vec<RgbImage>> {
        let entry = self.entry(clip)?;
        let frames = entry.frames.len();
        let end = start.checked_add(len).filter(|&e| e <= frames && len > 0);
        let Some(end) = end else {
            let end = start.saturating_add(len);
            return Err(Error::Window {
                path: self.path.clone(),
                clip,
                start,
                end,
                frames,
            });
        };
        let locs = &entry.frames[start..end];
        let span_start = locs[0].offset;
        let span_end = locs[locs.len() - 1].offset + u64::from(locs[locs.len() - 1].len);
        let mut buf = vec![0u8; (span_end - span_start) as usize];
        read_exact_at(&self.file, &mut buf, span_start).map_err(Error::io(&self.path, "read"))?;

        let raw_len = entry.size.rgb_bytes() as usize;
        let mut out = Vec::with_capacity(len);
        for (k, loc) in locs.iter().enumerate() {
            let frame = start + k;
            let at = (loc.offset - span_start) as usize;
            let record = &buf[at..at + loc.len as usize];
            let payload = layout::frame_payload(&self.path, clip, frame, record)?;
            let mut raw = vec![0u8; raw_len];
            let n = lz4_flex::block::decompress_into(payload, &mut raw).map_err(|e| {
                Error::invalid(
                    &self.path,
                    format!("clip {clip} frame {frame}: lz4 payload does not decode: {e}"),
                )
            })?;
            if n != raw_len {
                return Err(Error::invalid(
                    &self.path,
                    format!("clip {clip} frame {frame}: decodes to {n} bytes, a {} RGB frame has {raw_len}", entry.size),
                ));
            }
            let image = RgbImage::from_raw(entry.size.width, entry.size.height, raw)
                .expect("buffer sized for the frame");
            out.push(image);
        }
        Ok(out)
    }

    fn entry(&self, clip: usize) -> Result<&ClipEntry> {
        self.clips.get(clip).ok_or_else(|| Error::ClipIndex {
            path: self.path.clone(),
            index: clip,
            len: self.clips.len(),
        })
    }
}

/// Checks the file header and footer and returns the decoded index.
fn read_index(file: &File, path: &Path, file_len: u64) -> Result<Vec<ClipLoc>> {
    if file_len < FILE_HEADER_LEN {
        let what = format!("the file header needs {FILE_HEADER_LEN} bytes");
        return Err(Error::Truncated {
            path: path.to_path_buf(),
            at: file_len,
            what,
        });
    }
    let mut header = [0u8; 16];
    read_exact_at(file, &mut header, 0).map_err(Error::io(path, "read"))?;
    layout::check_file_header(path, &header)?;
    if file_len < FILE_HEADER_LEN + FOOTER_LEN {
        let what = "no room for the footer".to_string();
        return Err(Error::Truncated {
            path: path.to_path_buf(),
            at: file_len,
            what,
        });
    }

    let mut footer = [0u8; 32];
    read_exact_at(file, &mut footer, file_len - FOOTER_LEN).map_err(Error::io(path, "read"))?;
    let footer = layout::decode_footer(path, &footer, file_len)?;
    // decode_footer checked that the index lies inside the file.
    let mut index = vec![0u8; footer.index_len as usize];
    read_exact_at(file, &mut index, footer.index_offset).map_err(Error::io(path, "read"))?;
    let computed = crc32fast::hash(&index);
    if computed != footer.index_crc {
        let location = "index".to_string();
        return Err(Error::Checksum {
            path: path.to_path_buf(),
            location,
            stored: footer.index_crc,
            computed,
        });
    }
    let locs = layout::decode_index(path, &index, footer.index_offset)?;
    if locs.len() != footer.clip_count as usize {
        let problem = format!(
            "footer counts {} clips but the index lists {}",
            footer.clip_count,
            locs.len()
        );
        return Err(Error::invalid(path, problem));
    }
    Ok(locs)
}

/// Reads and checks every clip header: checksums, pose counts, one frame size and fps.
fn read_clip_headers(file: &File, path: &Path, locs: Vec<ClipLoc>) -> Result<Vec<ClipEntry>> {
    let mut clips: Vec<ClipEntry> = Vec::with_capacity(locs.len());
    let mut header = Vec::new();
    for (i, loc) in locs.into_iter().enumerate() {
        header.resize(loc.header_len as usize, 0);
        read_exact_at(file, &mut header, loc.header_offset).map_err(Error::io(path, "read"))?;
        let h = layout::decode_clip_header(path, i, &header)?;
        if h.poses.len() != loc.frames.len() {
            let problem = format!(
                "clip {i}: header has {} poses but the index lists {} frames",
                h.poses.len(),
                loc.frames.len()
            );
            return Err(Error::invalid(path, problem));
        }
        if let Some(first) = clips.first() {
            if first.size != h.size {
                let location = format!("clip {i} (clip 0 sets the split's size)");
                return Err(Error::FrameSize {
                    path: path.to_path_buf(),
                    location,
                    expected: first.size,
                    found: h.size,
                });
            }
            if (first.meta.fps - h.meta.fps).abs() > FPS_TOLERANCE {
                let problem = format!(
                    "clip {i}: fps {} differs from clip 0's {}",
                    h.meta.fps, first.meta.fps
                );
                return Err(Error::invalid(path, problem));
            }
        }
        clips.push(ClipEntry {
            meta: h.meta,
            size: h.size,
            poses: h.poses,
            frames: loc.frames,
        });
    }
    Ok(clips)
}

/// A dataset directory: its manifest and one reader per split.
#[derive(Debug)]
pub struct Dataset {
    dir: PathBuf,
    manifest: DatasetManifest,
    splits: Vec<SplitReader>,
}

impl Dataset {
    /// Opens `dir`, reading `dataset.json` and opening every split it lists; checks that
    /// the split files agree with the manifest (clip and frame counts, frame size, fps).
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let manifest = DatasetManifest::read(&dir)?;
        let manifest_path = dir.join(MANIFEST_FILE);
        let mut splits = Vec::with_capacity(manifest.splits.len());
        for entry in &manifest.splits {
            let mut reader = SplitReader::open(dir.join(&entry.file))?;
            reader.name = entry.name.clone();
            check_against_manifest(&manifest_path, &manifest, entry, &reader)?;
            splits.push(reader);
        }
        Ok(Dataset {
            dir,
            manifest,
            splits,
        })
    }

    /// The dataset directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The parsed `dataset.json`.
    pub fn manifest(&self) -> &DatasetManifest {
        &self.manifest
    }

    /// Every split, in manifest order.
    pub fn splits(&self) -> &[SplitReader] {
        &self.splits
    }

    /// The split called `name`.
    pub fn split(&self, name: &str) -> Result<&SplitReader> {
        self.splits.iter().find(|s| s.name == name).ok_or_else(|| {
            let known: Vec<&str> = self.splits.iter().map(|s| s.name()).collect();
            Error::invalid(
                &self.dir,
                format!("no split `{name}` (the dataset has: {})", known.join(", ")),
            )
        })
    }
}

fn check_against_manifest(
    path: &Path,
    manifest: &DatasetManifest,
    entry: &SplitEntry,
    reader: &SplitReader,
) -> Result<()> {
    let file = reader.path().display();
    if entry.clips != reader.len() || entry.frames != reader.total_frames() {
        return Err(Error::invalid(
            path,
            format!(
                "split `{}` lists {} clips / {} frames but {file} holds {} / {}",
                entry.name,
                entry.clips,
                entry.frames,
                reader.len(),
                reader.total_frames()
            ),
        ));
    }
    if let (Some(expected), Some(found)) = (manifest.frame_size, reader.frame_size()) {
        if expected != found {
            let location = format!("split `{}` ({file})", entry.name);
            return Err(Error::FrameSize {
                path: path.to_path_buf(),
                location,
                expected,
                found,
            });
        }
    }
    if let (Some(expected), Some(found)) = (manifest.fps, reader.fps()) {
        if (expected - found).abs() > FPS_TOLERANCE {
            return Err(Error::invalid(
                path,
                format!(
                    "fps {expected}, but split `{}` ({file}) has {found}",
                    entry.name
                ),
            ));
        }
    }
    Ok(())
}

/// Reads exactly `buf.len()` bytes at `offset` without moving any shared cursor.
#[cfg(unix)]
fn read_exact_at(file: &File, buf: &mut [u8], offset: u64) -> io::Result<()> {
    std::os::unix::fs::FileExt::read_exact_at(file, buf, offset)
}

/// Reads exactly `buf.len()` bytes at `offset` (Windows moves the handle's cursor, but
/// every read names its offset, so concurrent readers still see the right bytes).
#[cfg(windows)]
fn read_exact_at(file: &File, mut buf: &mut [u8], mut offset: u64) -> io::Result<()> {
    use std::os::windows::fs::FileExt;
    while !buf.is_empty() {
        match file.seek_read(buf, offset)? {
            0 => {
                return Err(io::Error::new(
                    io::ErrorKind::UnexpectedEof,
                    "file ended early",
                ))
            }
            n => {
                buf = &mut buf[n..];
                offset += n as u64;
            }
        }
    }
    Ok(())
}
