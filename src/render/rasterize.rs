//! Tile binning (depth-sorted per-tile lists) and per-pixel front-to-back compositing,
//! parallel over tiles.

use super::{ProjectedSplat, RenderOutput, RenderSettings, TILE};
use crate::camera::Camera;
use rayon::prelude::*;

/// Per-tile lists of splat indices (into `splats`), front to back, as a CSR structure.
struct TileBins {
    offsets: Vec<u32>,
    items: Vec<u32>,
}

fn bin(splats: &[ProjectedSplat], tiles_x: u32, tiles_y: u32) -> TileBins {
    let n_tiles = (tiles_x * tiles_y) as usize;
    // Depth order once over visible splats (ties broken by scene index: deterministic).
    let mut order: Vec<u32> = (0..splats.len() as u32).collect();
    order.par_sort_unstable_by_key(|&i| {
        let s = &splats[i as usize];
        ((s.z.to_bits() as u64) << 32) | s.index as u64
    });
    let mut counts = vec![0u32; n_tiles + 1];
    for s in splats {
        for ty in s.tiles[2]..s.tiles[3] {
            for tx in s.tiles[0]..s.tiles[1] {
                counts[(ty * tiles_x + tx) as usize + 1] += 1;
            }
        }
    }
    for i in 0..n_tiles {
        counts[i + 1] += counts[i];
    }
    let offsets = counts;
    let mut cursor: Vec<u32> = offsets[..n_tiles].to_vec();
    let mut items = vec![0u32; offsets[n_tiles] as usize];
    for &i in &order {
        let s = &splats[i as usize];
        for ty in s.tiles[2]..s.tiles[3] {
            for tx in s.tiles[0]..s.tiles[1] {
                let t = (ty * tiles_x + tx) as usize;
                items[cursor[t] as usize] = i;
                cursor[t] += 1;
            }
        }
    }
    TileBins { offsets, items }
}

/// What one tile produced: `TILE x TILE` pixel planes (clipped pixels left zero).
struct TileResult {
    rgb: Vec<[f32; 3]>,
    alpha: Vec<f32>,
    d_exp: Vec<f32>,
    d_med: Vec<f32>,
    normal: Vec<[f32; 3]>,
}

pub(super) fn rasterize(splats: &[ProjectedSplat], cam: &Camera, s: &RenderSettings) -> RenderOutput {
    let (w, h) = (cam.width, cam.height);
    let tiles_x = w.div_ceil(TILE);
    let tiles_y = h.div_ceil(TILE);
    let bins = bin(splats, tiles_x, tiles_y);
    let results: Vec<TileResult> = (0..tiles_x * tiles_y)
        .into_par_iter()
        .map(|t| {
            let (a, b) = (bins.offsets[t as usize] as usize, bins.offsets[t as usize + 1] as usize);
            render_tile(splats, &bins.items[a..b], t % tiles_x, t / tiles_x, w, h, s)
        })
        .collect();
    let npx = (w * h) as usize;
    let mut out = RenderOutput {
        width: w,
        height: h,
        rgb: vec![0.0; npx * 3],
        alpha: vec![0.0; npx],
        depth_expected: vec![0.0; npx],
        depth_median: vec![0.0; npx],
        normal: vec![0.0; npx * 3],
        mask: vec![false; npx],
        visible: splats.len(),
        intersections: bins.items.len(),
    };
    for (t, r) in results.iter().enumerate() {
        let (tx, ty) = (t as u32 % tiles_x, t as u32 / tiles_x);
        for ly in 0..TILE {
            let y = ty * TILE + ly;
            if y >= h {
                break;
            }
            for lx in 0..TILE {
                let x = tx * TILE + lx;
                if x >= w {
                    break;
                }
                let (p, l) = ((y * w + x) as usize, (ly * TILE + lx) as usize);
                out.rgb[3 * p..3 * p + 3].copy_from_slice(&r.rgb[l]);
                out.normal[3 * p..3 * p + 3].copy_from_slice(&r.normal[l]);
                out.alpha[p] = r.alpha[l];
                out.depth_expected[p] = r.d_exp[l];
                out.depth_median[p] = r.d_med[l];
                out.mask[p] = r.alpha[l] >= s.mask_alpha && r.d_med[l] > 0.0;
            }
        }
    }
    out
}

fn render_tile(splats: &[ProjectedSplat], list: &[u32], tx: u32, ty: u32, w: u32, h: u32, s: &RenderSettings) -> TileResult {
    let n = (TILE * TILE) as usize;
    let mut r = TileResult {
        rgb: vec![[0.0; 3]; n],
        alpha: vec![0.0; n],
        d_exp: vec![0.0; n],
        d_med: vec![0.0; n],
        normal: vec![[0.0; 3]; n],
    };
    // Gather this tile's splats contiguously (cache friendly inner loop).
    let local: Vec<&ProjectedSplat> = list.iter().map(|&i| &splats[i as usize]).collect();
    for ly in 0..TILE {
        let y = ty * TILE + ly;
        if y >= h {
            break;
        }
        for lx in 0..TILE {
            let x = tx * TILE + lx;
            if x >= w {
                break;
            }
            let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
            let mut t = 1.0f32;
            let mut c = [0f32; 3];
            let mut dsum = 0f32;
            let mut nsum = glam::Vec3::ZERO;
            let mut median = 0f32;
            for sp in &local {
                let dx = sp.mean.x - px;
                let dy = sp.mean.y - py;
                let sigma = 0.5 * (sp.conic[0] * dx * dx + sp.conic[2] * dy * dy) + sp.conic[1] * dx * dy;
                if sigma < 0.0 {
                    continue;
                }
                let alpha = (sp.opacity * (-sigma).exp()).min(s.max_alpha);
                if alpha < s.alpha_threshold {
                    continue;
                }
                let next_t = t * (1.0 - alpha);
                if next_t <= s.transmittance_stop {
                    break;
                }
                let wgt = alpha * t;
                for ch in 0..3 {
                    c[ch] += sp.color[ch] * wgt;
                }
                let z = sp.depth_at(px, py, s.depth);
                dsum += z * wgt;
                nsum += sp.normal * wgt;
                if t > 0.5 && next_t <= 0.5 {
                    median = z;
                }
                t = next_t;
            }
            let l = (ly * TILE + lx) as usize;
            let a = 1.0 - t;
            r.rgb[l] = [0, 1, 2].map(|ch| c[ch] + t * s.background[ch]);
            r.alpha[l] = a;
            if a > 0.0 {
                r.d_exp[l] = dsum / a;
                r.normal[l] = nsum.normalize_or_zero().to_array();
            }
            r.d_med[l] = median;
        }
    }
    r
}
