//! The live causal KV cache: per causal layer, the keys and values (after q/k-norm and RoPE,
//! STream3R's convention) of every cached view's tokens, so a new view attends to all
//! earlier views without recomputing them. Token ranges are tracked per view so whole
//! views can be evicted.

use super::ModelError;
use super::config::{KvCacheConfig, KvPolicy};
use burn::prelude::*;

/// One cached view: its stream index and token count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CachedView {
    pub view: u64,
    pub tokens: usize,
}

/// Keys and values of one causal layer, `[1, heads, N_cached, head_dim]` each.
#[derive(Debug, Clone, Default)]
pub struct LayerKv {
    pub kv: Option<(Tensor<4>, Tensor<4>)>,
}

impl LayerKv {
    /// Bytes held (K and V, f32).
    pub fn bytes(&self) -> u64 {
        self.kv.as_ref().map_or(0, |(k, _)| 2 * 4 * k.shape().num_elements() as u64)
    }

    fn append(&mut self, k: Tensor<4>, v: Tensor<4>) {
        self.kv = Some(match self.kv.take() {
            Some((pk, pv)) => (Tensor::cat(vec![pk, k], 2), Tensor::cat(vec![pv, v], 2)),
            None => (k, v),
        });
    }

    /// Keeps only the token ranges `keep` (start, len) of the cache, in order.
    fn retain(&mut self, keep: &[(usize, usize)]) {
        if let Some((k, v)) = self.kv.take() {
            if keep.is_empty() {
                return;
            }
            let pick = |t: &Tensor<4>| Tensor::cat(keep.iter().map(|&(s, l)| t.clone().narrow(2, s, l)).collect(), 2);
            self.kv = Some((pick(&k), pick(&v)));
        }
    }
}

/// Memory report of the cache.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct KvCacheStats {
    pub per_layer_bytes: Vec<u64>,
    pub total_bytes: u64,
    pub budget_bytes: u64,
    pub views_cached: usize,
    pub tokens_cached: usize,
    pub views_evicted: u64,
}

/// The per-layer caches of all causal layers plus the view bookkeeping.
#[derive(Debug, Clone)]
pub struct KvCache {
    pub layers: Vec<LayerKv>,
    pub views: Vec<CachedView>,
    config: KvCacheConfig,
    bytes_per_token: u64,
    evicted: u64,
}

impl KvCache {
    /// An empty cache for `layers` causal layers of width `dim`.
    pub fn new(layers: usize, dim: usize, config: KvCacheConfig) -> Self {
        KvCache { layers: vec![LayerKv::default(); layers], views: vec![], config, bytes_per_token: (layers * 2 * dim * 4) as u64, evicted: 0 }
    }

    pub fn tokens(&self) -> usize {
        self.views.iter().map(|v| v.tokens).sum()
    }

    pub fn stats(&self) -> KvCacheStats {
        let per_layer_bytes: Vec<u64> = self.layers.iter().map(LayerKv::bytes).collect();
        KvCacheStats {
            total_bytes: per_layer_bytes.iter().sum(),
            per_layer_bytes,
            budget_bytes: self.config.budget_bytes,
            views_cached: self.views.len(),
            tokens_cached: self.tokens(),
            views_evicted: self.evicted,
        }
    }

    /// Makes room for a view of `tokens` tokens according to the policy. Must be called
    /// before the view's first causal layer. On `Reject` nothing changes.
    pub fn reserve(&mut self, view: u64, tokens: usize) -> Result<(), ModelError> {
        let need = |toks: usize| (toks as u64) * self.bytes_per_token;
        if need(self.tokens() + tokens) <= self.config.budget_bytes {
            return Ok(());
        }
        match self.config.policy {
            KvPolicy::Reject => Err(ModelError::KvBudget { view, needed: need(self.tokens() + tokens), budget: self.config.budget_bytes }),
            KvPolicy::SlidingWindow { anchor_views } => {
                let mut drop = vec![false; self.views.len()];
                let mut total = self.tokens() + tokens;
                for i in anchor_views.min(self.views.len())..self.views.len() {
                    if need(total) <= self.config.budget_bytes {
                        break;
                    }
                    drop[i] = true;
                    total -= self.views[i].tokens;
                }
                let mut keep = vec![];
                let mut start = 0;
                let mut kept_views = vec![];
                for (i, v) in self.views.iter().enumerate() {
                    if !drop[i] {
                        keep.push((start, v.tokens));
                        kept_views.push(*v);
                    } else {
                        self.evicted += 1;
                    }
                    start += v.tokens;
                }
                for l in &mut self.layers {
                    l.retain(&keep);
                }
                self.views = kept_views;
                Ok(())
            }
        }
    }

    /// The cached keys/values of causal layer `layer`.
    pub fn past(&self, layer: usize) -> Option<(Tensor<4>, Tensor<4>)> {
        self.layers[layer].kv.clone()
    }

    /// Appends a view's keys/values at causal layer `layer`.
    pub fn append(&mut self, layer: usize, k: Tensor<4>, v: Tensor<4>) {
        self.layers[layer].append(k, v);
    }

    /// Records that view `view` (with `tokens` tokens) is now in every layer.
    pub fn commit(&mut self, view: u64, tokens: usize) {
        self.views.push(CachedView { view, tokens });
    }
}
