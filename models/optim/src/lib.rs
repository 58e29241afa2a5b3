//! The optimiser side of training, shared by the tokenizer, world-model and motion trainers.
//!
//! - [`AdamW`]: candle_nn's AdamW update (a test checks they agree step for step) with the
//!   moments exposed, so a checkpoint can save them and `--resume` continues exactly;
//!   decoupled weight decay only where a predicate says (matrices by default); and
//!   [`AdamW::reset_rows`] for the tokenizer's dead-code restarts.
//! - [`Rewarm`]: the learning-rate ramp that follows a warm start from exported weights.

mod adamw;
mod rewarm;

pub use adamw::{AdamW, AdamWConfig};
pub use rewarm::Rewarm;
