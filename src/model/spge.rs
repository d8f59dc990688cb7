//! SPGE, the streaming and patchwise geometry encoder: DINOv2-style patch stem on RGB plus
//! patch-embedding adapters for `[normalised depth, mask]` (2 ch) and `[normal, mask]`
//! (4 ch), summed; a camera token (learned first-view / other-view tokens plus an embedding
//! of the 9-d pose encoding) and register tokens; every view at its native resolution
//! (bottom/right zero padding to a multiple of the patch size); local-window attention,
//! cross-patch attention and causal view aggregation (the latter lives in the network,
//! which owns the KV cache).

use super::attention::{Block, BlockKind};
use super::config::ModelConfig;
use super::rope::{Positions, RopeTables, view_positions};
use super::util::{boolean, int1, resize};
use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::Distribution;

/// `k x k` conv with stride `k`: `[1, c_in, H, W]` -> `[1, M, C]` tokens (row-major).
#[derive(Module, Debug)]
pub struct PatchEmbed {
    pub proj: Conv2d,
}

impl PatchEmbed {
    pub fn new(cin: usize, dim: usize, patch: usize, device: &Device) -> Self {
        PatchEmbed { proj: Conv2dConfig::new([cin, dim], [patch, patch]).with_stride([patch, patch]).init(device) }
    }
    /// Adapter init (URGT): N(0, 1e-4) weights, zero bias, so adding an adapter to a
    /// pretrained stem starts as a no-op.
    pub fn new_adapter(cin: usize, dim: usize, patch: usize, device: &Device) -> Self {
        let mut p = Self::new(cin, dim, patch, device);
        p.proj.weight = p.proj.weight.init_mapper(|w| super::util::leaf(Tensor::random(w.shape(), Distribution::Normal(0.0, 1e-4), &w.device())));
        p.proj.bias = p.proj.bias.map(|b| b.init_mapper(|t| super::util::leaf(t.zeros_like())));
        p
    }
    pub fn forward(&self, x: Tensor<4>) -> Tensor<3> {
        let y = self.proj.forward(x);
        let [b, c, h, w] = y.dims();
        y.reshape([b, c, h * w]).swap_dims(1, 2)
    }
}

/// DINOv2 RGB encoder: the patch stem, optionally followed by DINOv2's transformer
/// (`cls_token`, learned `pos_embed` resampled to the view's grid, register tokens, blocks,
/// final norm). Key names follow DINOv2 (`patch_embed.proj`, `blocks.i`, `norm`, ...).
#[derive(Module, Debug)]
pub struct DinoStem {
    pub patch_embed: PatchEmbed,
    pub cls_token: Option<Param<Tensor<3>>>,
    pub pos_embed: Option<Param<Tensor<3>>>,
    pub register_tokens: Option<Param<Tensor<3>>>,
    pub blocks: Vec<Block>,
    pub norm: Option<LayerNorm>,
}

impl DinoStem {
    pub fn new(c: &ModelConfig, device: &Device) -> Self {
        let d = c.dim;
        let deep = c.stem_blocks > 0;
        let p = |shape: [usize; 3]| Initializer::Normal { mean: 0.0, std: 0.02 }.init(shape, device);
        DinoStem {
            patch_embed: PatchEmbed::new(3, d, c.patch_size, device),
            cls_token: deep.then(|| p([1, 1, d])),
            pos_embed: deep.then(|| p([1, 1 + c.stem_pos_grid * c.stem_pos_grid, d])),
            register_tokens: (deep && c.registers > 0).then(|| p([1, c.registers, d])),
            blocks: (0..c.stem_blocks).map(|_| Block::new(d, c.heads, c.mlp_ratio, BlockKind::Dino, device)).collect(),
            norm: deep.then(|| LayerNormConfig::new(d).with_epsilon(1e-6).init(device)),
        }
    }

    /// ImageNet-normalised RGB `[1, 3, Hp, Wp]` -> patch tokens `[1, M, C]`.
    pub fn forward(&self, rgb: Tensor<4>, rows: usize, cols: usize) -> Tensor<3> {
        let x = self.patch_embed.forward(rgb);
        let (Some(cls), Some(pos), Some(norm)) = (&self.cls_token, &self.pos_embed, &self.norm) else {
            return x;
        };
        let [_, m, d] = x.dims();
        let pos = pos.val();
        let g = ((pos.dims()[1] - 1) as f64).sqrt() as usize;
        let grid = pos.clone().narrow(1, 1, g * g).reshape([1, g, g, d]).permute([0, 3, 1, 2]);
        // DINOv2 resamples with antialiased bicubic (a = -0.5); burn has bicubic without
        // antialias (a = -0.75): identical at the 37x37 training grid, close elsewhere.
        let grid = if (rows, cols) == (g, g) { grid } else { resize(grid, rows, cols) };
        let patch_pos = grid.permute([0, 2, 3, 1]).reshape([1, m, d]);
        let cls = cls.val() + pos.narrow(1, 0, 1);
        let mut parts = vec![cls];
        if let Some(r) = &self.register_tokens {
            parts.push(r.val());
        }
        let specials = parts.iter().map(|t| t.dims()[1]).sum::<usize>();
        parts.push(x + patch_pos);
        let mut t = Tensor::cat(parts, 1);
        for b in &self.blocks {
            t = b.forward(t, None, None);
        }
        norm.forward(t).narrow(1, specials, m)
    }
}

/// How a view's patch grid is split into local windows.
#[derive(Debug, Clone)]
pub struct WindowLayout {
    pub rows: usize,
    pub cols: usize,
    pub side: usize,
    pub count: usize,
    /// `[count * side^2]` patch index per window slot (`M` = the zero row for padding).
    pub gather: Tensor<1, Int>,
    /// `[M]` window slot of each patch.
    pub scatter: Tensor<1, Int>,
    /// `[count, 1, 1, specials + side^2]` key mask (specials never masked).
    pub mask: Tensor<4, Bool>,
    /// `[count, 1, 1, 2 side^2]` key mask for `[F; H]` window pairs.
    pub pair_mask: Tensor<4, Bool>,
    pub rope: RopeTables,
    pub pair_rope: RopeTables,
}

impl WindowLayout {
    pub fn new(rows: usize, cols: usize, side: usize, specials: usize, head_dim: usize, base: f32, device: &Device) -> Self {
        let side_y = side.min(rows);
        let side_x = side.min(cols);
        let side = side_y.max(side_x);
        let (ny, nx) = (rows.div_ceil(side), cols.div_ceil(side));
        let count = ny * nx;
        let m = rows * cols;
        let per = side * side;
        let mut gather = vec![m as u32; count * per];
        let mut scatter = vec![0u32; m];
        let mut mask = vec![false; count * (specials + per)];
        let mut pair_mask = vec![false; count * 2 * per];
        let mut pos: Vec<Positions> = vec![];
        let mut pair_pos: Vec<Positions> = vec![];
        for wy in 0..ny {
            for wx in 0..nx {
                let wi = wy * nx + wx;
                let mut p = vec![[0.0, 0.0]; specials];
                let mut pp = vec![];
                for sy in 0..side {
                    for sx in 0..side {
                        let (r, c) = (wy * side + sy, wx * side + sx);
                        let slot = wi * per + sy * side + sx;
                        if r < rows && c < cols {
                            gather[slot] = (r * cols + c) as u32;
                            scatter[r * cols + c] = slot as u32;
                            pp.push([(r + 1) as f32, (c + 1) as f32]);
                        } else {
                            mask[wi * (specials + per) + specials + sy * side + sx] = true;
                            pair_mask[wi * 2 * per + sy * side + sx] = true;
                            pair_mask[wi * 2 * per + per + sy * side + sx] = true;
                            pp.push([0.0, 0.0]);
                        }
                    }
                }
                p.extend_from_slice(&pp);
                pos.push(p);
                let mut pair = pp.clone();
                pair.extend_from_slice(&pp);
                pair_pos.push(pair);
            }
        }
        WindowLayout {
            rows,
            cols,
            side,
            count,
            gather: int1(&gather, device),
            scatter: int1(&scatter, device),
            mask: boolean(mask, [count, 1, 1, specials + per], device),
            pair_mask: boolean(pair_mask, [count, 1, 1, 2 * per], device),
            rope: RopeTables::new(&pos, head_dim, base, device),
            pair_rope: RopeTables::new(&pair_pos, head_dim, base, device),
        }
    }

    /// `[M, C]` patch tokens -> `[count, side^2, C]` windows (padding = zeros).
    pub fn to_windows(&self, patches: Tensor<2>) -> Tensor<3> {
        let c = patches.dims()[1];
        let ext = Tensor::cat(vec![patches.clone(), Tensor::zeros([1, c], &patches.device())], 0);
        ext.select(0, self.gather.clone()).reshape([self.count, self.side * self.side, c])
    }

    /// Inverse of [`Self::to_windows`].
    pub fn from_windows(&self, windows: Tensor<3>) -> Tensor<2> {
        let [n, l, c] = windows.dims();
        windows.reshape([n * l, c]).select(0, self.scatter.clone())
    }
}

/// SPGE parameters.
#[derive(Module, Debug)]
pub struct Spge {
    pub rgb: DinoStem,
    pub depth_embed: PatchEmbed,
    pub normal_embed: PatchEmbed,
    /// `[1, 2, 1, C]`: index 0 for the stream's first view, 1 for all later views (VGGT).
    pub camera_token: Param<Tensor<4>>,
    /// `[1, 2, R, C]`, same convention.
    pub register_token: Param<Tensor<4>>,
    /// 9-d pose encoding -> camera-token offset.
    pub pose_embed: Linear,
    pub local_blocks: Vec<Block>,
    pub cross_blocks: Vec<Block>,
    pub view_blocks: Vec<Block>,
}

impl Spge {
    pub fn new(c: &ModelConfig, device: &Device) -> Self {
        let d = c.dim;
        let blocks = |n: usize| (0..n).map(|_| Block::new(d, c.heads, c.mlp_ratio, BlockKind::Vggt, device)).collect::<Vec<_>>();
        let mut pose_embed = LinearConfig::new(9, d).init(device);
        pose_embed.weight = pose_embed.weight.init_mapper(|w| super::util::leaf(w.mul_scalar(0.1)));
        Spge {
            rgb: DinoStem::new(c, device),
            depth_embed: PatchEmbed::new_adapter(2, d, c.patch_size, device),
            normal_embed: PatchEmbed::new_adapter(4, d, c.patch_size, device),
            camera_token: Initializer::Normal { mean: 0.0, std: 1e-6 }.init([1, 2, 1, d], device),
            register_token: Initializer::Normal { mean: 0.0, std: 1e-6 }.init([1, 2, c.registers, d], device),
            pose_embed,
            local_blocks: blocks(c.spge_groups),
            cross_blocks: blocks(c.spge_groups),
            view_blocks: blocks(c.spge_groups),
        }
    }

    /// The view's initial token sequence `[1, 1 + R + M, C]`.
    pub fn embed(&self, rgb: Tensor<4>, depth: Tensor<4>, normal: Tensor<4>, pose: Tensor<2>, first: bool, rows: usize, cols: usize) -> Tensor<3> {
        let f = self.rgb.forward(rgb, rows, cols) + self.depth_embed.forward(depth) + self.normal_embed.forward(normal);
        let i = if first { 0 } else { 1 };
        let d = f.dims()[2];
        let cam = self.camera_token.val().narrow(1, i, 1).reshape([1, 1, d]) + self.pose_embed.forward(pose).reshape([1, 1, d]);
        let r = self.register_token.dims()[2];
        let reg = self.register_token.val().narrow(1, i, 1).reshape([1, r, d]);
        Tensor::cat(vec![cam, reg, f], 1)
    }

    /// Local-window attention: every window attends within itself plus the view's special
    /// tokens (a copy per window; their outputs are averaged over windows).
    pub fn local(&self, g: usize, x: Tensor<3>, win: &WindowLayout, specials: usize) -> Tensor<3> {
        let [_, t, c] = x.dims();
        let m = t - specials;
        let sp = x.clone().narrow(1, 0, specials);
        let patches = x.narrow(1, specials, m).reshape([m, c]);
        let w = win.to_windows(patches);
        let seq = Tensor::cat(vec![sp.expand([win.count, specials, c]), w], 1);
        let out = self.local_blocks[g].forward(seq, Some(&win.rope), Some(win.mask.clone()));
        let per = win.side * win.side;
        let sp = out.clone().narrow(1, 0, specials).mean_dim(0);
        let patches = win.from_windows(out.narrow(1, specials, per)).reshape([1, m, c]);
        Tensor::cat(vec![sp, patches], 1)
    }

    /// Cross-patch attention over the whole view.
    pub fn cross(&self, g: usize, x: Tensor<3>, rope: &RopeTables) -> Tensor<3> {
        self.cross_blocks[g].forward(x, Some(rope), None)
    }
}

/// RoPE tables of a whole view (specials + patches).
pub fn view_rope(specials: usize, rows: usize, cols: usize, head_dim: usize, base: f32, device: &Device) -> RopeTables {
    RopeTables::new(&[view_positions(specials, rows, cols)], head_dim, base, device)
}
