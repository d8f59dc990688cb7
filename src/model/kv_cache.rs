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
    /// At most this many views cached, anchors included (`None`: the byte budget alone):
    /// a view beyond it evicts the oldest non-anchor view, whatever the policy.
    max_views: Option<usize>,
}

impl KvCache {
    /// An empty cache for `layers` causal layers of width `dim`.
    pub fn new(layers: usize, dim: usize, config: KvCacheConfig) -> Self {
        KvCache { layers: vec![LayerKv::default(); layers], views: vec![], config, bytes_per_token: (layers * 2 * dim * 4) as u64, evicted: 0, max_views: None }
    }

    /// Caps the views held (anchors included; at least the anchors and one more), or lifts
    /// the cap with `None`. Takes effect at the next [`KvCache::reserve`].
    pub fn set_max_views(&mut self, max_views: Option<usize>) {
        self.max_views = max_views.map(|m| m.max(self.anchor_views() + 1));
    }

    /// The views eviction never drops (the sliding window's anchors; the first view under
    /// [`KvPolicy::Reject`], for the view cap).
    fn anchor_views(&self) -> usize {
        match self.config.policy {
            KvPolicy::SlidingWindow { anchor_views } => anchor_views,
            KvPolicy::Reject => 1,
        }
    }

    /// Drops the views flagged in `drop` from every layer.
    fn evict(&mut self, drop: &[bool]) {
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
        if let Some(m) = self.max_views
            && self.views.len() + 1 > m
        {
            // The oldest non-anchor views, until the new one fits under the cap (under
            // `Reject`, only if the view then also fits the budget: a refused view changes
            // nothing).
            let excess = self.views.len() + 1 - m;
            let first = self.anchor_views().min(self.views.len());
            let drop: Vec<bool> = (0..self.views.len()).map(|i| i >= first && i < first + excess).collect();
            let left: usize = self.views.iter().zip(&drop).filter(|(_, d)| !**d).map(|(v, _)| v.tokens).sum();
            let needed = ((left + tokens) as u64) * self.bytes_per_token;
            if self.config.policy == KvPolicy::Reject && needed > self.config.budget_bytes {
                return Err(ModelError::KvBudget { view, needed, budget: self.config.budget_bytes });
            }
            self.evict(&drop);
        }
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
                self.evict(&drop);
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
