//! Transformer blocks in VGGT's layout (module and parameter names match the PyTorch
//! checkpoints: `norm1, attn.qkv, attn.q_norm, attn.k_norm, attn.proj, ls1.gamma, norm2,
//! mlp.fc1, mlp.fc2, ls2.gamma`), with the fused `attention` op, optional q/k LayerNorm and
//! 2-D RoPE, boolean key masks (`true` = masked) and a KV-cached causal variant.

use super::rope::RopeTables;
use burn::module::Param;
use burn::nn::{Gelu, Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;

/// The most attention scores (`B x heads x Nq x Nk` floats) one `attention` call may hold:
/// 16M floats, 64 MiB. Longer query sequences are attended in chunks of rows. Backends
/// that materialise the score matrix need one buffer of that size: Mesa's lavapipe binds
/// at most 128 MiB, which a 640x480 view with a few cached views exceeded (4 heads x 1615
/// queries x 6460 keys: 167 MB); the CPU's peak memory falls with it.
pub const MAX_ATTENTION_SCORES: usize = 16 << 20;

/// `softmax(q k^T / sqrt(dh) + mask) v` (`q` `[B, H, Nq, dh]`, `k`/`v` `[B, H, Nk, dh]`, `mask`
/// `[B, H, Nq, Nk]`, `true` = masked), in chunks of query rows so that no call holds more than
/// `max_scores` scores. Each row's softmax reads only its own scores, so the result is the
/// unchunked one (to the backends' float rounding).
pub fn chunked_attention(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>, mask: Option<Tensor<4, Bool>>, max_scores: usize) -> Tensor<4> {
    let [b, h, nq, _] = q.dims();
    let nk = k.dims()[2];
    let rows = (max_scores / (b * h * nk).max(1)).max(1);
    if rows >= nq {
        return attention(q, k, v, mask, None, AttentionModuleOptions::default());
    }
    let chunks = (0..nq)
        .step_by(rows)
        .map(|r0| {
            let n = rows.min(nq - r0);
            let m = mask.as_ref().map(|m| m.clone().narrow(2, r0, n));
            attention(q.clone().narrow(2, r0, n), k.clone(), v.clone(), m, None, AttentionModuleOptions::default())
        })
        .collect();
    Tensor::cat(chunks, 2)
}

/// Per-channel residual scale (`x * gamma`), CaiT/DINOv2's LayerScale.
#[derive(Module, Debug)]
pub struct LayerScale {
    pub gamma: Param<Tensor<1>>,
}

impl LayerScale {
    pub fn new(dim: usize, init: f32, device: &Device) -> Self {
        LayerScale { gamma: Initializer::Constant { value: init as f64 }.init([dim], device) }
    }
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let mut shape = [1usize; D];
        shape[D - 1] = self.gamma.dims()[0];
        x * self.gamma.val().reshape(shape)
    }
}

/// `fc1 -> GELU (exact erf) -> fc2`.
#[derive(Module, Debug)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
    act: Gelu,
}

impl Mlp {
    pub fn new(dim: usize, hidden: usize, device: &Device) -> Self {
        Mlp { fc1: LinearConfig::new(dim, hidden).init(device), fc2: LinearConfig::new(hidden, dim).init(device), act: Gelu::new() }
    }
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        self.fc2.forward(self.act.forward(self.fc1.forward(x)))
    }
}

/// Multi-head self-attention with a fused `qkv` projection.
#[derive(Module, Debug)]
pub struct Attention {
    pub qkv: Linear,
    pub proj: Linear,
    pub q_norm: Option<LayerNorm>,
    pub k_norm: Option<LayerNorm>,
    pub heads: usize,
}

/// Query, key and value heads `[B, heads, N, head_dim]` (q and k normed and rotated).
pub struct Qkv {
    pub q: Tensor<4>,
    pub k: Tensor<4>,
    pub v: Tensor<4>,
}

impl Attention {
    pub fn new(dim: usize, heads: usize, qk_norm: bool, device: &Device) -> Self {
        let dh = dim / heads;
        let norm = || qk_norm.then(|| LayerNormConfig::new(dh).init(device));
        Attention { qkv: LinearConfig::new(dim, 3 * dim).init(device), proj: LinearConfig::new(dim, dim).init(device), q_norm: norm(), k_norm: norm(), heads }
    }

    /// Projects `x` `[B, N, C]` to heads; q/k get LayerNorm (if configured) then RoPE.
    pub fn qkv(&self, x: Tensor<3>, rope: Option<&RopeTables>) -> Qkv {
        let [b, n, c] = x.dims();
        let dh = c / self.heads;
        let qkv = self.qkv.forward(x).reshape([b, n, 3, self.heads, dh]);
        let part = |i: usize| qkv.clone().narrow(2, i, 1).reshape([b, n, self.heads, dh]).swap_dims(1, 2);
        let (mut q, mut k, v) = (part(0), part(1), part(2));
        if let Some(nq) = &self.q_norm {
            q = nq.forward(q);
        }
        if let Some(nk) = &self.k_norm {
            k = nk.forward(k);
        }
        if let Some(r) = rope {
            q = r.apply(q);
            k = r.apply(k);
        }
        Qkv { q, k, v }
    }

    /// `softmax(q k^T / sqrt(dh)) v`, heads merged, output projection. `mask`
    /// `[B|1, 1|heads, Nq, Nk]`, `true` = masked key.
    pub fn attend(&self, q: Tensor<4>, k: Tensor<4>, v: Tensor<4>, mask: Option<Tensor<4, Bool>>) -> Tensor<3> {
        let [b, h, n, dh] = q.dims();
        let mask = mask.map(|m| {
            let [_, _, nq, nk] = m.dims();
            m.expand([b, h, nq, nk])
        });
        let o = chunked_attention(q, k, v, mask, MAX_ATTENTION_SCORES);
        self.proj.forward(o.swap_dims(1, 2).reshape([b, n, h * dh]))
    }

    pub fn forward(&self, x: Tensor<3>, rope: Option<&RopeTables>, mask: Option<Tensor<4, Bool>>) -> Tensor<3> {
        let Qkv { q, k, v } = self.qkv(x, rope);
        self.attend(q, k, v, mask)
    }
}

/// Pre-norm transformer block: `x + ls1(attn(norm1 x)); x + ls2(mlp(norm2 x))`.
#[derive(Module, Debug)]
pub struct Block {
    pub norm1: LayerNorm,
    pub attn: Attention,
    pub ls1: LayerScale,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
    pub ls2: LayerScale,
}

/// The block kinds differ only in LayerNorm epsilon and q/k-norm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BlockKind {
    /// VGGT aggregator block: LN eps 1e-5, q/k LayerNorm, LayerScale init 0.01.
    Vggt,
    /// DINOv2 block: LN eps 1e-6, no q/k norm, LayerScale init 1.0.
    Dino,
}

impl Block {
    pub fn new(dim: usize, heads: usize, mlp_ratio: usize, kind: BlockKind, device: &Device) -> Self {
        let (eps, qk_norm, ls) = match kind {
            BlockKind::Vggt => (1e-5, true, 0.01),
            BlockKind::Dino => (1e-6, false, 1.0),
        };
        let ln = || LayerNormConfig::new(dim).with_epsilon(eps).init(device);
        Block {
            norm1: ln(),
            attn: Attention::new(dim, heads, qk_norm, device),
            ls1: LayerScale::new(dim, ls, device),
            norm2: ln(),
            mlp: Mlp::new(dim, dim * mlp_ratio, device),
            ls2: LayerScale::new(dim, ls, device),
        }
    }

    fn finish(&self, x: Tensor<3>, attn_out: Tensor<3>) -> Tensor<3> {
        let x = x + self.ls1.forward(attn_out);
        x.clone() + self.ls2.forward(self.mlp.forward(self.norm2.forward(x)))
    }

    /// Full self-attention over `x` `[B, N, C]` with an optional key mask.
    pub fn forward(&self, x: Tensor<3>, rope: Option<&RopeTables>, mask: Option<Tensor<4, Bool>>) -> Tensor<3> {
        let a = self.attn.forward(self.norm1.forward(x.clone()), rope, mask);
        self.finish(x, a)
    }

    /// Causal step: the new tokens `x` `[1, N, C]` attend to `past` (cached keys/values of
    /// earlier views, `[1, heads, N_past, dh]`, already normed and rotated) and to
    /// themselves. Returns the output and the new tokens' keys/values for the cache.
    pub fn forward_cached(&self, x: Tensor<3>, rope: Option<&RopeTables>, past: Option<(Tensor<4>, Tensor<4>)>) -> (Tensor<3>, Tensor<4>, Tensor<4>) {
        let Qkv { q, k, v } = self.attn.qkv(self.norm1.forward(x.clone()), rope);
        let (ka, va) = match past {
            Some((pk, pv)) => (Tensor::cat(vec![pk, k.clone()], 2), Tensor::cat(vec![pv, v.clone()], 2)),
            None => (k.clone(), v.clone()),
        };
        let a = self.attn.attend(q, ka, va, None);
        (self.finish(x, a), k, v)
    }
}

/// Pre-norm cross-attention block: one query sequence attends to a key/value sequence.
#[derive(Module, Debug)]
pub struct CrossBlock {
    pub norm_q: LayerNorm,
    pub norm_kv: LayerNorm,
    pub q: Linear,
    pub kv: Linear,
    pub proj: Linear,
    pub ls1: LayerScale,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
    pub ls2: LayerScale,
    pub heads: usize,
}

impl CrossBlock {
    pub fn new(dim: usize, heads: usize, mlp_ratio: usize, device: &Device) -> Self {
        let ln = || LayerNormConfig::new(dim).init(device);
        CrossBlock {
            norm_q: ln(),
            norm_kv: ln(),
            q: LinearConfig::new(dim, dim).init(device),
            kv: LinearConfig::new(dim, 2 * dim).init(device),
            proj: LinearConfig::new(dim, dim).init(device),
            ls1: LayerScale::new(dim, 1.0, device),
            norm2: ln(),
            mlp: Mlp::new(dim, dim * mlp_ratio, device),
            ls2: LayerScale::new(dim, 1.0, device),
            heads,
        }
    }

    /// `x` `[B, Nq, C]` attends to `ctx` `[B, Nk, C]`; `key_mask` `[B, Nk]` (`true` = masked).
    /// Returns the attention output (with the block's MLP), *not* added to `x`.
    pub fn forward(&self, x: Tensor<3>, ctx: Tensor<3>, key_mask: Option<Tensor<2, Bool>>) -> Tensor<3> {
        let [b, nq, c] = x.dims();
        let nk = ctx.dims()[1];
        let h = self.heads;
        let dh = c / h;
        let q = self.q.forward(self.norm_q.forward(x)).reshape([b, nq, h, dh]).swap_dims(1, 2);
        let kv = self.kv.forward(self.norm_kv.forward(ctx)).reshape([b, nk, 2, h, dh]);
        let k = kv.clone().narrow(2, 0, 1).reshape([b, nk, h, dh]).swap_dims(1, 2);
        let v = kv.narrow(2, 1, 1).reshape([b, nk, h, dh]).swap_dims(1, 2);
        let mask = key_mask.map(|m| m.reshape([b, 1, 1, nk]).expand([b, h, nq, nk]));
        let o = chunked_attention(q, k, v, mask, MAX_ATTENTION_SCORES);
        let o = self.proj.forward(o.swap_dims(1, 2).reshape([b, nq, c]));
        let y = self.ls1.forward(o);
        y.clone() + self.ls2.forward(self.mlp.forward(self.norm2.forward(y)))
    }
}

/// Block-causal mask over concatenated views: token `i` of view `a` may attend to token `j`
/// of view `b` iff `b <= a`. `lens` are the views' token counts. `[1, 1, N, N]`, `true` =
/// masked.
pub fn block_causal_mask(lens: &[usize], device: &Device) -> Tensor<4, Bool> {
    let n: usize = lens.iter().sum();
    let mut view_of = Vec::with_capacity(n);
    for (v, &l) in lens.iter().enumerate() {
        view_of.extend(std::iter::repeat_n(v, l));
    }
    let mut m = Vec::with_capacity(n * n);
    for i in 0..n {
        for j in 0..n {
            m.push(view_of[j] > view_of[i]);
        }
    }
    Tensor::from_data(TensorData::new(m, [1, 1, n, n]), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn zero_layerscale_makes_a_block_the_identity() {
        let dev = Device::flex();
        let mut b = Block::new(32, 4, 4, BlockKind::Vggt, &dev);
        b.ls1 = LayerScale::new(32, 0.0, &dev);
        b.ls2 = LayerScale::new(32, 0.0, &dev);
        let x = Tensor::<3>::random([2, 7, 32], Distribution::Normal(0.0, 1.0), &dev);
        let y = b.forward(x.clone(), None, None);
        let d: f32 = (y - x).abs().max().into_scalar();
        assert!(d < 1e-6);
    }

    #[test]
    fn attention_in_query_chunks_equals_one_call() {
        let dev = Device::flex();
        let r = |d| Tensor::<4>::random(d, Distribution::Normal(0.0, 1.0), &dev);
        let (q, k, v) = (r([2, 3, 37, 8]), r([2, 3, 29, 8]), r([2, 3, 29, 8]));
        let mask = Tensor::<4>::random([2, 3, 37, 29], Distribution::Uniform(0.0, 1.0), &dev).lower_elem(0.3);
        // Keep one key per row unmasked (a fully masked row has no softmax).
        let mask = mask
            .slice_assign([0..2, 0..3, 0..37, 0..1], Tensor::<4, Bool>::from_bool(burn::tensor::TensorData::new(vec![false; 2 * 3 * 37], [2, 3, 37, 1]), &dev));
        let whole = chunked_attention(q.clone(), k.clone(), v.clone(), Some(mask.clone()), usize::MAX);
        // 2 x 3 x 29 scores a row: 5 rows per chunk (the last chunk 2 rows), or one row.
        for max in [5 * 2 * 3 * 29, 1] {
            let parts = chunked_attention(q.clone(), k.clone(), v.clone(), Some(mask.clone()), max);
            assert_eq!(parts.dims(), [2, 3, 37, 8]);
            // (Unseeded inputs: a chunk's matmul may sum in another order, a few ulps at
            // values of a few units, measured up to 1.1e-6; a wrong chunk is off by O(1).)
            let d: f32 = (parts - whole.clone()).abs().max().into_scalar();
            assert!(d < 1e-5, "{max}: {d}");
        }
        let plain = attention(q, k, v, Some(mask), None, AttentionModuleOptions::default());
        let d: f32 = (plain - whole).abs().max().into_scalar();
        assert_eq!(d, 0.0);
    }

    #[test]
    fn cached_step_equals_block_causal_full_pass() {
        let dev = Device::flex();
        let b = Block::new(32, 4, 4, BlockKind::Vggt, &dev);
        let lens = [5usize, 3, 4];
        let xs: Vec<Tensor<3>> = lens.iter().map(|&l| Tensor::<3>::random([1, l, 32], Distribution::Normal(0.0, 1.0), &dev)).collect();
        let full = b.forward(Tensor::cat(xs.clone(), 1), None, Some(block_causal_mask(&lens, &dev)));
        let mut past: Option<(Tensor<4>, Tensor<4>)> = None;
        let mut outs = vec![];
        for x in xs {
            let (o, k, v) = b.forward_cached(x, None, past.clone());
            past = Some(match past {
                Some((pk, pv)) => (Tensor::cat(vec![pk, k], 2), Tensor::cat(vec![pv, v], 2)),
                None => (k, v),
            });
            outs.push(o);
        }
        let d: f32 = (full - Tensor::cat(outs, 1)).abs().max().into_scalar();
        assert!(d < 1e-5, "{d}");
    }
}
