//! The decoded-model cache of Predict: rebuilding an exact GP refactors its kernel matrix,
//! so decoded models are kept by id and version, least recently used first out, within a
//! byte budget.

use super::train::basis_vectors;
use super::{CACHE_BYTES, lock};
use crate::gp::{GpModel, Regressor};
use crate::proto;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// A decoded model in the Predict cache: its version, estimated bytes and last use.
struct Cached {
    version: u64,
    bytes: usize,
    used: Instant,
    model: Arc<(proto::ModelInfo, GpModel)>,
}

/// Rough memory of a decoded model: the exact GP's factor and rows, or the sparse GP's
/// B × B matrices.
fn model_bytes(model: &GpModel) -> usize {
    let n = basis_vectors(model) as usize;
    let width = model.input_dim() + model.output_dim();
    8 * (n * n * 3 + n * width)
}

/// A decoded model, shared by the requests that use it.
pub(crate) type Decoded = Arc<(proto::ModelInfo, GpModel)>;

/// Decoded models by id, each with the version it holds.
#[derive(Clone, Default)]
pub(super) struct ModelCache {
    entries: Arc<Mutex<HashMap<String, Cached>>>,
}

impl ModelCache {
    /// The cached model of `id` if it holds `version`.
    pub(super) fn get(&self, id: &str, version: u64) -> Option<Decoded> {
        let mut entries = lock(&self.entries);
        let hit = entries.get_mut(id).filter(|c| c.version == version)?;
        hit.used = Instant::now();
        Some(hit.model.clone())
    }

    /// Keeps `model` as version `version` of `id`, evicting the least recently used models
    /// until it fits the budget (a model larger than the whole budget is not kept).
    pub(super) fn insert(&self, id: &str, version: u64, model: Decoded) {
        let bytes = model_bytes(&model.1);
        let mut entries = lock(&self.entries);
        entries.remove(id);
        while !entries.is_empty()
            && entries.values().map(|c| c.bytes).sum::<usize>() + bytes > CACHE_BYTES
        {
            let lru = entries
                .iter()
                .min_by_key(|(_, c)| c.used)
                .map(|(k, _)| k.clone());
            if let Some(k) = lru {
                entries.remove(&k);
            }
        }
        if bytes <= CACHE_BYTES {
            entries.insert(
                id.to_string(),
                Cached {
                    version,
                    bytes,
                    used: Instant::now(),
                    model,
                },
            );
        }
    }

    pub(super) fn remove(&self, id: &str) {
        lock(&self.entries).remove(id);
    }
}
