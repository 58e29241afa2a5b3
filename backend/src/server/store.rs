//! Recent rollouts kept in memory (encoded frames and metadata) so that exports
//! (GIF, JSON sidecar) need no second generation. Bounded by count and bytes; the
//! oldest go first.

use super::generator::{Context, GeneratorInfo};
use super::protocol::{BranchInfo, FrameHeader, RolloutParams, ServerMessage};
use bytes::Bytes;
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

/// One frame of one branch, as streamed.
#[derive(Debug, Clone)]
pub struct StoredFrame {
    pub header: FrameHeader,
    pub png: Bytes,
    /// The ground-truth frame's header and PNG, when streamed.
    pub truth: Option<(FrameHeader, Bytes)>,
}

/// Everything about one rollout that exports need (cheap to clone: frames are `Bytes`).
#[derive(Debug, Clone)]
pub struct RolloutRecord {
    pub key: String,
    pub id: String,
    pub scene: String,
    pub created_unix_s: u64,
    pub generator: GeneratorInfo,
    pub params: RolloutParams,
    pub context: Arc<Context>,
    pub branches: Vec<BranchInfo>,
    /// Per branch, in frame order.
    pub frames: Vec<Vec<StoredFrame>>,
    /// The `done` message once finished.
    pub done: Option<ServerMessage>,
    pub bytes: usize,
}

/// The bounded store.
pub struct RolloutStore {
    max_items: usize,
    max_bytes: usize,
    items: Mutex<VecDeque<Arc<Mutex<RolloutRecord>>>>,
}

impl RolloutStore {
    pub fn new(max_items: usize, max_bytes: usize) -> Self {
        RolloutStore { max_items: max_items.max(1), max_bytes, items: Mutex::new(VecDeque::new()) }
    }

    /// Add a record, evicting the oldest ones over the limits.
    pub fn insert(&self, rec: RolloutRecord) -> Arc<Mutex<RolloutRecord>> {
        let rec = Arc::new(Mutex::new(rec));
        let mut items = self.items.lock().unwrap();
        items.push_back(rec.clone());
        loop {
            let total: usize = items.iter().map(|r| r.lock().unwrap().bytes).sum();
            if items.len() <= 1 || (items.len() <= self.max_items && total <= self.max_bytes) {
                break;
            }
            items.pop_front();
        }
        rec
    }

    /// The record of rollout `key`, if still kept.
    pub fn get(&self, key: &str) -> Option<Arc<Mutex<RolloutRecord>>> {
        self.items.lock().unwrap().iter().find(|r| r.lock().unwrap().key == key).cloned()
    }

    /// Number of records kept.
    pub fn len(&self) -> usize {
        self.items.lock().unwrap().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
