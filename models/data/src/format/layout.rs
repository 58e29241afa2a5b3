//! Byte layout of a `.dwc` split file, without any I/O. All integers and floats are
//! little-endian; `docs/dataset-format.md` documents every field.

use std::path::Path;

use crate::clip::{ClipMeta, FrameSize, Pose};
use crate::error::{Error, Result};

/// First 8 bytes of every split file.
pub const FILE_MAGIC: [u8; 8] = *b"DWCLIPS\0";
/// Last 8 bytes of every finished split file.
pub const FOOTER_MAGIC: [u8; 8] = *b"DWCFOOT\0";
/// The version this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// Bytes of the file header: magic, version, reserved flags.
pub const FILE_HEADER_LEN: u64 = 16;
/// Bytes of the footer at the very end of the file.
pub const FOOTER_LEN: u64 = 32;

pub(crate) const CLIP_MAGIC: [u8; 4] = *b"CLIP";
pub(crate) const INDEX_MAGIC: [u8; 4] = *b"INDX";
/// Clip magic, meta length, frame count, height, width.
const CLIP_FIXED_LEN: usize = 20;
const POSE_LEN: usize = 24;
const CRC_LEN: usize = 4;
/// Stored length and CRC in front of each frame's payload.
pub(crate) const FRAME_PREFIX_LEN: usize = 8;
/// Header offset, header length, frame count.
const INDEX_CLIP_LEN: usize = 16;
/// Frame offset, frame record length.
const INDEX_FRAME_LEN: usize = 12;

/// The 16-byte file header.
pub(crate) fn file_header() -> [u8; 16] {
    let mut out = [0u8; 16];
    out[..8].copy_from_slice(&FILE_MAGIC);
    out[8..12].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    out
}

/// Checks the file header of `path`.
pub(crate) fn check_file_header(path: &Path, bytes: &[u8; 16]) -> Result<()> {
    if bytes[..8] != FILE_MAGIC {
        return Err(Error::BadMagic {
            path: path.to_path_buf(),
            found: String::from_utf8_lossy(&bytes[..8]).into_owned(),
            expected: String::from_utf8_lossy(&FILE_MAGIC).into_owned(),
            kind: ".dwc split file",
        });
    }
    let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if version != FORMAT_VERSION {
        return Err(Error::Version {
            path: path.to_path_buf(),
            found: version,
            supported: FORMAT_VERSION,
        });
    }
    Ok(())
}

/// Where one frame record lies in the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct FrameLoc {
    /// Byte offset of the record (its length prefix).
    pub offset: u64,
    /// Bytes of the whole record, prefix included.
    pub len: u32,
}

/// Where one clip lies in the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct ClipLoc {
    /// Byte offset of the clip header.
    pub header_offset: u64,
    /// Bytes of the clip header, CRC included.
    pub header_len: u32,
    /// Its frame records, in order.
    pub frames: Vec<FrameLoc>,
}

/// The decoded clip header.
#[derive(Debug, Clone)]
pub(crate) struct ClipHeader {
    pub meta: ClipMeta,
    pub size: FrameSize,
    pub poses: Vec<Pose>,
}

/// The footer: where the index is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Footer {
    pub index_offset: u64,
    pub index_len: u64,
    pub index_crc: u32,
    pub clip_count: u32,
}

/// Appends a clip header (meta JSON, frame size, poses, CRC) to `out`.
pub(crate) fn encode_clip_header(
    meta_json: &[u8],
    size: FrameSize,
    poses: &[Pose],
    out: &mut Vec<u8>,
) {
    let start = out.len();
    out.extend_from_slice(&CLIP_MAGIC);
    out.extend_from_slice(&(meta_json.len() as u32).to_le_bytes());
    out.extend_from_slice(&(poses.len() as u32).to_le_bytes());
    out.extend_from_slice(&size.height.to_le_bytes());
    out.extend_from_slice(&size.width.to_le_bytes());
    out.extend_from_slice(meta_json);
    for p in poses {
        for v in [p.x, p.y, p.yaw] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    let crc = crc32fast::hash(&out[start..]);
    out.extend_from_slice(&crc.to_le_bytes());
}

/// Total bytes of a clip header with `meta_len` bytes of JSON and `frames` poses.
pub(crate) fn clip_header_len(meta_len: usize, frames: usize) -> usize {
    CLIP_FIXED_LEN + meta_len + POSE_LEN * frames + CRC_LEN
}

/// Decodes clip `clip`'s header from exactly its bytes.
pub(crate) fn decode_clip_header(path: &Path, clip: usize, bytes: &[u8]) -> Result<ClipHeader> {
    let bad = |problem: String| Error::invalid(path, format!("clip {clip} header: {problem}"));
    if bytes.len() < CLIP_FIXED_LEN + CRC_LEN {
        return Err(bad(format!(
            "{} bytes, shorter than the fixed {} bytes",
            bytes.len(),
            CLIP_FIXED_LEN + CRC_LEN
        )));
    }
    let (body, crc) = bytes.split_at(bytes.len() - CRC_LEN);
    let stored = u32::from_le_bytes(crc.try_into().expect("4 bytes"));
    let computed = crc32fast::hash(body);
    if stored != computed {
        return Err(Error::Checksum {
            path: path.to_path_buf(),
            location: format!("clip {clip} header"),
            stored,
            computed,
        });
    }
    if body[..4] != CLIP_MAGIC {
        return Err(bad(format!(
            "wrong record magic {:?}",
            String::from_utf8_lossy(&body[..4])
        )));
    }
    let mut r = LeReader::new(&body[4..]);
    let meta_len = r.u32() as usize;
    let frames = r.u32() as usize;
    let size = FrameSize {
        height: r.u32(),
        width: r.u32(),
    };
    if bytes.len() != clip_header_len(meta_len, frames) {
        return Err(bad(format!(
            "{} bytes, but {meta_len} bytes of meta and {frames} poses need {}",
            bytes.len(),
            clip_header_len(meta_len, frames)
        )));
    }
    let meta: ClipMeta = serde_json::from_slice(r.take(meta_len))
        .map_err(|e| bad(format!("meta JSON does not parse: {e}")))?;
    let mut poses = Vec::with_capacity(frames);
    for frame in 0..frames {
        let pose = Pose {
            x: r.f64(),
            y: r.f64(),
            yaw: r.f64(),
        };
        if !pose.is_finite() {
            return Err(Error::NonFinitePose {
                path: path.to_path_buf(),
                location: format!("clip {clip} frame {frame} ({pose:?})"),
            });
        }
        poses.push(pose);
    }
    Ok(ClipHeader { meta, size, poses })
}

/// Encodes the index of all clips.
pub(crate) fn encode_index(clips: &[ClipLoc]) -> Vec<u8> {
    let frames: usize = clips.iter().map(|c| c.frames.len()).sum();
    let mut out = Vec::with_capacity(8 + clips.len() * INDEX_CLIP_LEN + frames * INDEX_FRAME_LEN);
    out.extend_from_slice(&INDEX_MAGIC);
    out.extend_from_slice(&(clips.len() as u32).to_le_bytes());
    for c in clips {
        out.extend_from_slice(&c.header_offset.to_le_bytes());
        out.extend_from_slice(&c.header_len.to_le_bytes());
        out.extend_from_slice(&(c.frames.len() as u32).to_le_bytes());
        for f in &c.frames {
            out.extend_from_slice(&f.offset.to_le_bytes());
            out.extend_from_slice(&f.len.to_le_bytes());
        }
    }
    out
}

/// Decodes the index and checks that every record lies, contiguously, in
/// `[FILE_HEADER_LEN, index_offset)`.
pub(crate) fn decode_index(path: &Path, bytes: &[u8], index_offset: u64) -> Result<Vec<ClipLoc>> {
    let bad = |problem: String| Error::invalid(path, format!("index: {problem}"));
    if bytes.len() < 8 || bytes[..4] != INDEX_MAGIC {
        return Err(bad("missing INDX magic".into()));
    }
    let mut r = LeReader::new(&bytes[4..]);
    let count = r.u32() as usize;
    let mut clips = Vec::with_capacity(count.min(bytes.len() / INDEX_CLIP_LEN));
    let mut expected_offset = FILE_HEADER_LEN;
    for clip in 0..count {
        if r.remaining() < INDEX_CLIP_LEN {
            return Err(bad(format!(
                "ends inside the entry of clip {clip} of {count}"
            )));
        }
        let header_offset = r.u64();
        let header_len = r.u32();
        let frames = r.u32() as usize;
        if header_offset != expected_offset {
            return Err(bad(format!(
                "clip {clip} header at byte {header_offset}, expected {expected_offset}"
            )));
        }
        if r.remaining() < frames * INDEX_FRAME_LEN {
            return Err(bad(format!("ends inside the frame table of clip {clip}")));
        }
        let mut next = header_offset + u64::from(header_len);
        let mut locs = Vec::with_capacity(frames);
        for frame in 0..frames {
            let loc = FrameLoc {
                offset: r.u64(),
                len: r.u32(),
            };
            if loc.offset != next || (loc.len as usize) < FRAME_PREFIX_LEN {
                return Err(bad(format!(
                    "clip {clip} frame {frame} at byte {} ({} bytes) does not follow the previous record ending at byte {next}",
                    loc.offset, loc.len
                )));
            }
            next = loc.offset + u64::from(loc.len);
            locs.push(loc);
        }
        if next > index_offset {
            return Err(bad(format!(
                "clip {clip} ends at byte {next}, past the index at byte {index_offset}"
            )));
        }
        expected_offset = next;
        clips.push(ClipLoc {
            header_offset,
            header_len,
            frames: locs,
        });
    }
    if expected_offset != index_offset {
        return Err(bad(format!(
            "records end at byte {expected_offset} but the index starts at byte {index_offset}"
        )));
    }
    if r.remaining() != 0 {
        return Err(bad(format!(
            "{} trailing bytes after the last clip",
            r.remaining()
        )));
    }
    Ok(clips)
}

/// Encodes the footer.
pub(crate) fn encode_footer(f: &Footer) -> [u8; 32] {
    let mut out = [0u8; 32];
    out[0..8].copy_from_slice(&f.index_offset.to_le_bytes());
    out[8..16].copy_from_slice(&f.index_len.to_le_bytes());
    out[16..20].copy_from_slice(&f.index_crc.to_le_bytes());
    out[20..24].copy_from_slice(&f.clip_count.to_le_bytes());
    out[24..32].copy_from_slice(&FOOTER_MAGIC);
    out
}

/// Decodes the footer of a file of `file_len` bytes.
pub(crate) fn decode_footer(path: &Path, bytes: &[u8; 32], file_len: u64) -> Result<Footer> {
    if bytes[24..32] != FOOTER_MAGIC {
        return Err(Error::Truncated {
            path: path.to_path_buf(),
            at: file_len,
            what: "no footer at the end (the writer did not finish, or the file was cut short)"
                .into(),
        });
    }
    let mut r = LeReader::new(bytes);
    let f = Footer {
        index_offset: r.u64(),
        index_len: r.u64(),
        index_crc: r.u32(),
        clip_count: r.u32(),
    };
    let end = f
        .index_offset
        .checked_add(f.index_len)
        .and_then(|e| e.checked_add(FOOTER_LEN));
    if f.index_offset < FILE_HEADER_LEN || end != Some(file_len) {
        return Err(Error::invalid(
            path,
            format!(
                "footer puts the index at byte {} ({} bytes), which does not end at the footer of a {file_len}-byte file",
                f.index_offset, f.index_len
            ),
        ));
    }
    Ok(f)
}

/// Splits a frame record into its payload after checking length and CRC.
pub(crate) fn frame_payload<'a>(
    path: &Path,
    clip: usize,
    frame: usize,
    record: &'a [u8],
) -> Result<&'a [u8]> {
    let stored_len = u32::from_le_bytes(record[0..4].try_into().expect("4 bytes")) as usize;
    let stored_crc = u32::from_le_bytes(record[4..8].try_into().expect("4 bytes"));
    let payload = &record[FRAME_PREFIX_LEN..];
    if stored_len != payload.len() {
        return Err(Error::invalid(
            path,
            format!(
                "clip {clip} frame {frame}: record says {stored_len} payload bytes, index says {}",
                payload.len()
            ),
        ));
    }
    let computed = crc32fast::hash(payload);
    if computed != stored_crc {
        return Err(Error::Checksum {
            path: path.to_path_buf(),
            location: format!("clip {clip} frame {frame}"),
            stored: stored_crc,
            computed,
        });
    }
    Ok(payload)
}

/// Little-endian reads from a slice whose length the caller has checked.
struct LeReader<'a> {
    buf: &'a [u8],
}

impl<'a> LeReader<'a> {
    fn new(buf: &'a [u8]) -> Self {
        LeReader { buf }
    }

    fn remaining(&self) -> usize {
        self.buf.len()
    }

    fn take(&mut self, n: usize) -> &'a [u8] {
        let (head, tail) = self.buf.split_at(n);
        self.buf = tail;
        head
    }

    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take(4).try_into().expect("4 bytes"))
    }

    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take(8).try_into().expect("8 bytes"))
    }

    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take(8).try_into().expect("8 bytes"))
    }
}
