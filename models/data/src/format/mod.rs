//! The `.dwc` dataset format: a directory with `dataset.json` and one file per split.
//!
//! A split file is a header, the clip records (meta JSON, poses, then every frame as its
//! own lz4 block with a CRC-32), an index of every record's offset and a fixed footer
//! pointing at the index. Writing streams clips to disk; reading opens the index and
//! seeks straight to the frames of a window. The byte layout is in
//! `docs/dataset-format.md`.

mod layout;
mod manifest;
mod reader;
mod writer;

pub use layout::{FILE_HEADER_LEN, FILE_MAGIC, FOOTER_LEN, FOOTER_MAGIC, FORMAT_VERSION};
pub use manifest::{
    DatasetInfo, DatasetManifest, SplitEntry, MANIFEST_FILE, MANIFEST_FORMAT, MANIFEST_VERSION,
};
pub use reader::{Dataset, SplitReader};
pub use writer::{DatasetWriter, SplitWriter};

#[cfg(test)]
mod tests;
