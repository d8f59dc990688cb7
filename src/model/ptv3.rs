//! Point Transformer V3-style encoder of the voxel tokens (no spconv, no flash-attn):
//! submanifold sparse convolution as a gather over the 27 neighbours followed by one
//! matmul, serialized attention in groups of `patch` tokens along z-order / Hilbert orders
//! (block `i` of a stage uses order `(i + shift) % 4`; `shift` is drawn per forward pass in
//! training, PTv3's order shuffle), stride-2 grid pooling as a max over a padded child
//! table (differentiable, unlike scatter-max), and unpooling with a skip projection.
//! BatchNorm is replaced by LayerNorm (batch statistics of a single scene are meaningless
//! at inference).

use super::attention::{Attention, Mlp};
use super::config::Ptv3Config;
use super::util::{boolean, float, int1};
use super::voxel::{Hierarchy, ORDERS, VOXEL_FEATURES, Voxels};
use burn::module::Param;
use burn::nn::{Gelu, Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;

/// Submanifold 3x3x3 sparse convolution: `out[i] = sum_o W_o f[nbr(i, o)] + b`.
#[derive(Module, Debug)]
pub struct SparseConv {
    /// `[27 * c_in, c_out]`, offset-major.
    pub weight: Param<Tensor<2>>,
    pub bias: Option<Param<Tensor<1>>>,
}

impl SparseConv {
    pub fn new(cin: usize, cout: usize, bias: bool, device: &Device) -> Self {
        let k = (1.0 / (27.0 * cin as f64)).sqrt();
        SparseConv {
            weight: Initializer::Uniform { min: -k, max: k }.init([27 * cin, cout], device),
            bias: bias.then(|| Initializer::Zeros.init([cout], device)),
        }
    }

    /// `x` `[N, c_in]`, `nbr` `[N * 27]` indices into `x` with `N` = the zero row.
    pub fn forward(&self, x: Tensor<2>, nbr: &Tensor<1, Int>) -> Tensor<2> {
        let [n, c] = x.dims();
        let ext = Tensor::cat(vec![x.clone(), Tensor::zeros([1, c], &x.device())], 0);
        let g = ext.select(0, nbr.clone()).reshape([n, 27 * c]);
        let y = g.matmul(self.weight.val());
        match &self.bias {
            Some(b) => y + b.val().unsqueeze_dim(0),
            None => y,
        }
    }
}

/// Device-side index tensors of one hierarchy level.
#[derive(Debug, Clone)]
pub struct LevelIndex {
    pub n: usize,
    pub neighbours: Tensor<1, Int>,
    /// Per order: padded order (`[G * K]`, pad = zero row `n`), inverse (`[n]`), key mask
    /// `[G, 1, 1, K]` and group size `K`.
    pub groups: Vec<(Tensor<1, Int>, Tensor<1, Int>, Tensor<4, Bool>, usize)>,
}

/// Device-side index tensors of a scene's hierarchy.
#[derive(Debug, Clone)]
pub struct HierarchyIndex {
    pub levels: Vec<LevelIndex>,
    /// Per pooling: children `[N_coarse * 8]` (pad = row `N_fine`), parent `[N_fine]`.
    pub pools: Vec<(Tensor<1, Int>, Tensor<1, Int>)>,
}

impl HierarchyIndex {
    pub fn new(h: &Hierarchy, patch: usize, device: &Device) -> Self {
        let levels = h
            .levels
            .iter()
            .map(|l| {
                let n = l.len();
                let k = patch.min(n).max(1);
                let groups = (0..ORDERS)
                    .map(|o| {
                        let g = n.div_ceil(k);
                        let mut ord = l.orders[o].clone();
                        ord.resize(g * k, n as u32);
                        let mask: Vec<bool> = (0..g * k).map(|i| i >= n).collect();
                        (int1(&ord, device), int1(&l.inverse[o], device), boolean(mask, [g, 1, 1, k], device), k)
                    })
                    .collect();
                LevelIndex { n, neighbours: int1(&l.neighbours, device), groups }
            })
            .collect();
        let pools = h.pools.iter().map(|p| (int1(&p.children, device), int1(&p.parent, device))).collect();
        HierarchyIndex { levels, pools }
    }
}

/// PTv3 block: `x + CPE(x)`, `x + attn(LN x)`, `x + mlp(LN x)`.
#[derive(Module, Debug)]
pub struct Ptv3Block {
    pub cpe_conv: SparseConv,
    pub cpe_linear: Linear,
    pub cpe_norm: LayerNorm,
    pub norm1: LayerNorm,
    pub attn: Attention,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
}

impl Ptv3Block {
    fn new(c: usize, heads: usize, device: &Device) -> Self {
        Ptv3Block {
            cpe_conv: SparseConv::new(c, c, true, device),
            cpe_linear: LinearConfig::new(c, c).init(device),
            cpe_norm: LayerNormConfig::new(c).init(device),
            norm1: LayerNormConfig::new(c).init(device),
            attn: Attention::new(c, heads, false, device),
            norm2: LayerNormConfig::new(c).init(device),
            mlp: Mlp::new(c, 4 * c, device),
        }
    }

    fn forward(&self, x: Tensor<2>, idx: &LevelIndex, order: usize) -> Tensor<2> {
        let x = x.clone() + self.cpe_norm.forward(self.cpe_linear.forward(self.cpe_conv.forward(x, &idx.neighbours)));
        let [n, c] = x.dims();
        let (ord, inv, mask, k) = &idx.groups[order % ORDERS];
        let g = ord.dims()[0] / k;
        let h = self.norm1.forward(x.clone());
        let ext = Tensor::cat(vec![h, Tensor::zeros([1, c], &x.device())], 0);
        let seq = ext.select(0, ord.clone()).reshape([g, *k, c]);
        let a = self.attn.forward(seq, None, Some(mask.clone())).reshape([g * k, c]).select(0, inv.clone());
        debug_assert_eq!(a.dims(), [n, c]);
        let x = x + a;
        x.clone() + self.mlp.forward(self.norm2.forward(x))
    }
}

/// Grid pooling: `proj` then max over the (at most 8) children, LN, GELU.
#[derive(Module, Debug)]
pub struct Pool {
    pub proj: Linear,
    pub norm: LayerNorm,
    act: Gelu,
}

/// Unpooling: `proj(coarse)[parent] + proj_skip(fine)`, each Linear + LN + GELU.
#[derive(Module, Debug)]
pub struct Unpool {
    pub proj: Linear,
    pub proj_norm: LayerNorm,
    pub proj_skip: Linear,
    pub skip_norm: LayerNorm,
    act: Gelu,
}

#[derive(Module, Debug)]
pub struct EncStage {
    pub pool: Option<Pool>,
    pub blocks: Vec<Ptv3Block>,
}

#[derive(Module, Debug)]
pub struct DecStage {
    pub unpool: Unpool,
    pub blocks: Vec<Ptv3Block>,
}

/// The encoder: embedding, encoder stages, decoder back to the finest level, output
/// projection to `out_dim`.
#[derive(Module, Debug)]
pub struct Ptv3 {
    pub embed: SparseConv,
    pub embed_norm: LayerNorm,
    pub enc: Vec<EncStage>,
    pub dec: Vec<DecStage>,
    pub out: Linear,
    act: Gelu,
}

impl Ptv3 {
    pub fn new(c: &Ptv3Config, device: &Device) -> Self {
        let ch = &c.channels;
        let enc = (0..ch.len())
            .map(|s| EncStage {
                pool: (s > 0).then(|| Pool {
                    proj: LinearConfig::new(ch[s - 1], ch[s]).init(device),
                    norm: LayerNormConfig::new(ch[s]).init(device),
                    act: Gelu::new(),
                }),
                blocks: (0..c.depths[s]).map(|_| Ptv3Block::new(ch[s], c.heads[s], device)).collect(),
            })
            .collect();
        // decoder stage s goes from level s+1 to level s; stored finest last
        let dec = (0..ch.len() - 1)
            .rev()
            .map(|s| DecStage {
                unpool: Unpool {
                    proj: LinearConfig::new(ch[s + 1], ch[s]).init(device),
                    proj_norm: LayerNormConfig::new(ch[s]).init(device),
                    proj_skip: LinearConfig::new(ch[s], ch[s]).init(device),
                    skip_norm: LayerNormConfig::new(ch[s]).init(device),
                    act: Gelu::new(),
                },
                blocks: (0..c.dec_depth).map(|_| Ptv3Block::new(ch[s], c.heads[s], device)).collect(),
            })
            .collect();
        Ptv3 {
            embed: SparseConv::new(VOXEL_FEATURES, ch[0], false, device),
            embed_norm: LayerNormConfig::new(ch[0]).init(device),
            enc,
            dec,
            out: LinearConfig::new(ch[0], c.out_dim).init(device),
            act: Gelu::new(),
        }
    }

    /// Levels the hierarchy must have.
    pub fn levels(&self) -> usize {
        self.enc.len()
    }

    /// `voxels` features in, `[N, out_dim]` 3-D tokens out. `shift` rotates the order
    /// assignment (0 at inference).
    pub fn forward(&self, voxels: &Voxels, idx: &HierarchyIndex, shift: usize, device: &Device) -> Tensor<2> {
        let n = voxels.len();
        let x = float(voxels.features.clone(), [n, VOXEL_FEATURES], device);
        let mut x = self.act.forward(self.embed_norm.forward(self.embed.forward(x, &idx.levels[0].neighbours)));
        let mut skips = vec![];
        for (s, stage) in self.enc.iter().enumerate() {
            if let Some(p) = &stage.pool {
                skips.push(x.clone());
                let (children, _) = &idx.pools[s - 1];
                let y = p.proj.forward(x);
                let c = y.dims()[1];
                let ext = Tensor::cat(vec![y.clone(), Tensor::full([1, c], -1e4, device)], 0);
                let m = children.dims()[0] / 8;
                x = ext.select(0, children.clone()).reshape([m, 8, c]).max_dim(1).reshape([m, c]);
                x = p.act.forward(p.norm.forward(x));
            }
            for (i, b) in stage.blocks.iter().enumerate() {
                x = b.forward(x, &idx.levels[s], i + shift);
            }
        }
        let levels = self.enc.len();
        for (d, stage) in self.dec.iter().enumerate() {
            let s = levels - 2 - d; // target level
            let (_, parent) = &idx.pools[s];
            let fine = skips.pop().expect("one skip per pooling");
            let u = &stage.unpool;
            let up = u.act.forward(u.proj_norm.forward(u.proj.forward(x))).select(0, parent.clone());
            x = up + u.act.forward(u.skip_norm.forward(u.proj_skip.forward(fine)));
            for (i, b) in stage.blocks.iter().enumerate() {
                x = b.forward(x, &idx.levels[s], i + shift);
            }
        }
        self.out.forward(x)
    }
}
