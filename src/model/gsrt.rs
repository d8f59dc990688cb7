//! GSRT, the Gaussian-guided spatial reasoning transformer: a VGGT-style 2-D stream
//! (`frame_blocks` within a view, `global_blocks` across views, causal with the KV cache;
//! same names as VGGT's aggregator) and the view-aligned fusion with the 3-D tokens, applied
//! once after the final attention group (the supplementary's design): each patch token
//! cross-attends to the (at most `k`) voxel tokens associated with it, patches without any
//! get no update, then patch-level attention over `[F; H]` (per local window) keeps the
//! first half.

use super::association::PatchAssociation;
use super::attention::{Block, BlockKind, CrossBlock};
use super::config::ModelConfig;
use super::spge::WindowLayout;
use super::util::{boolean, float, int1};
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;

#[derive(Module, Debug)]
pub struct GaussFusion {
    /// `C_g -> C` projection of the 3-D tokens.
    pub proj: Linear,
    pub cross: CrossBlock,
    pub patch_block: Block,
}

#[derive(Module, Debug)]
pub struct Gsrt {
    pub frame_blocks: Vec<Block>,
    pub global_blocks: Vec<Block>,
    pub fusion: GaussFusion,
}

impl Gsrt {
    pub fn new(c: &ModelConfig, device: &Device) -> Self {
        let blocks = || (0..c.gsrt_depth).map(|_| Block::new(c.dim, c.heads, c.mlp_ratio, BlockKind::Vggt, device)).collect::<Vec<_>>();
        Gsrt {
            frame_blocks: blocks(),
            global_blocks: blocks(),
            fusion: GaussFusion {
                proj: LinearConfig::new(c.ptv3.out_dim, c.dim).init(device),
                cross: CrossBlock::new(c.dim, c.heads, c.mlp_ratio, device),
                patch_block: Block::new(c.dim, c.heads, c.mlp_ratio, BlockKind::Vggt, device),
            },
        }
    }
}

impl GaussFusion {
    /// Projects the scene's 3-D tokens once: `[N + 1, C]` with a zero padding row.
    pub fn project_tokens(&self, f3d: Tensor<2>) -> Tensor<2> {
        let y = self.proj.forward(f3d);
        let c = y.dims()[1];
        Tensor::cat(vec![y.clone(), Tensor::zeros([1, c], &y.device())], 0)
    }

    /// Fuses `x` `[1, S + M, C]` with the projected 3-D tokens `g3` `[N + 1, C]` through
    /// `assoc`.
    pub fn forward(&self, x: Tensor<3>, g3: &Tensor<2>, assoc: &PatchAssociation, win: &WindowLayout, specials: usize) -> Tensor<3> {
        let device = x.device();
        let [_, t, c] = x.dims();
        let m = t - specials;
        assert_eq!(m, assoc.patches(), "association grid does not match the token grid");
        let k = assoc.k;
        let sp = x.clone().narrow(1, 0, specials);
        let patches = x.narrow(1, specials, m).reshape([m, c]);
        let ctx = g3.clone().select(0, int1(&assoc.idx, &device)).reshape([m, k, c]);
        // mask padding; an empty patch keeps slot 0 (the zero row) unmasked so no row is
        // fully masked, and its update is zeroed below
        let mut mask = vec![false; m * k];
        let mut nonempty = vec![0.0f32; m];
        for p in 0..m {
            let n = assoc.count[p] as usize;
            nonempty[p] = (n > 0) as u8 as f32;
            for j in n.max(1)..k {
                mask[p * k + j] = true;
            }
        }
        let h = self.cross.forward(patches.clone().reshape([m, 1, c]), ctx, Some(boolean(mask, [m, k], &device))).reshape([m, c]);
        let h = h * float(nonempty, [m, 1], &device);
        let per = win.side * win.side;
        let seq = Tensor::cat(vec![win.to_windows(patches), win.to_windows(h)], 1);
        let out = self.patch_block.forward(seq, Some(&win.pair_rope), Some(win.pair_mask.clone())).narrow(1, 0, per);
        let fused = win.from_windows(out).reshape([1, m, c]);
        Tensor::cat(vec![sp, fused], 1)
    }
}
