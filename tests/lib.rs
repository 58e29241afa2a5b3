//! End-to-end tests across crates. Each module is one concern:
//! - `pipeline`: world -> clip -> dataset file -> reader -> pose tokens, bytes and bounds checked.
