//! The crate's error type. Every variant that comes from a file names that file, and
//! every message says what is wrong with it, so a CLI can print it as is.

use std::io;
use std::path::{Path, PathBuf};

use crate::clip::FrameSize;
use crate::pose_tokenizer::TokenizerError;

/// Result with this crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

/// Everything that can go wrong reading, writing or loading clips.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system refused an operation on `path`.
    #[error("{}: cannot {action}: {source}", path.display())]
    Io {
        path: PathBuf,
        action: &'static str,
        #[source]
        source: io::Error,
    },

    /// The file ends before a record it promises.
    #[error("{}: truncated at byte {at}: {what}", path.display())]
    Truncated {
        path: PathBuf,
        at: u64,
        what: String,
    },

    /// The file does not start with the expected magic bytes.
    #[error("{}: wrong magic {found:?}, expected {expected:?}: not a {kind}", path.display())]
    BadMagic {
        path: PathBuf,
        found: String,
        expected: String,
        kind: &'static str,
    },

    /// The file was written by an incompatible format version.
    #[error("{}: format version {found} is not supported (this build reads version {supported})", path.display())]
    Version {
        path: PathBuf,
        found: u32,
        supported: u32,
    },

    /// A record's stored checksum does not match its bytes.
    #[error("{}: checksum mismatch in {location} (stored {stored:08x}, computed {computed:08x})", path.display())]
    Checksum {
        path: PathBuf,
        location: String,
        stored: u32,
        computed: u32,
    },

    /// A frame does not have the size its clip or dataset declares.
    #[error("{}: frame size mismatch in {location}: expected {expected}, found {found}", path.display())]
    FrameSize {
        path: PathBuf,
        location: String,
        expected: FrameSize,
        found: FrameSize,
    },

    /// A pose component is NaN or infinite.
    #[error("{}: non-finite pose in {location}", path.display())]
    NonFinitePose { path: PathBuf, location: String },

    /// A JSON file does not parse or misses a field.
    #[error("{}: invalid JSON: {source}", path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },

    /// An image file cannot be decoded.
    #[error("{}: cannot decode image: {source}", path.display())]
    Image {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },

    /// A clip index past the end of a split.
    #[error("{}: clip {index} out of range (the split has {len} clips)", path.display())]
    ClipIndex {
        path: PathBuf,
        index: usize,
        len: usize,
    },

    /// A frame window that does not fit inside its clip.
    #[error("{}: frames {start}..{end} out of range for clip {clip} with {frames} frames", path.display())]
    Window {
        path: PathBuf,
        clip: usize,
        start: usize,
        end: usize,
        frames: usize,
    },

    /// Any other structural problem with the contents of `path`.
    #[error("{}: {problem}", path.display())]
    Invalid { path: PathBuf, problem: String },

    /// A pose tokenizer configuration or input is invalid.
    #[error(transparent)]
    Tokenizer(#[from] TokenizerError),
}

impl Error {
    /// A closure for `map_err` that wraps an `io::Error` on `path`.
    pub(crate) fn io<'a>(
        path: &'a Path,
        action: &'static str,
    ) -> impl FnOnce(io::Error) -> Error + 'a {
        move |source| Error::Io {
            path: path.to_path_buf(),
            action,
            source,
        }
    }

    /// An [`Error::Invalid`] on `path`.
    pub(crate) fn invalid(path: &Path, problem: impl Into<String>) -> Error {
        Error::Invalid {
            path: path.to_path_buf(),
            problem: problem.into(),
        }
    }
}
