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

/// Composites one tile. Splats are visited front to back and each touches only the
/// pixels inside its extent, which is the same per-pixel front-to-back sum as gsplat's
/// pixel-major loop (pixels outside a splat's extent have alpha below the threshold and
/// are skipped there too) at a fraction of the work on a CPU.
fn render_tile(splats: &[ProjectedSplat], list: &[u32], tx: u32, ty: u32, w: u32, h: u32, s: &RenderSettings) -> TileResult {
    let n = (TILE * TILE) as usize;
    let mut r = TileResult {
        rgb: vec![[0.0; 3]; n],
        alpha: vec![0.0; n],
        d_exp: vec![0.0; n],
        d_med: vec![0.0; n],
        normal: vec![[0.0; 3]; n],
    };
    let mut trans = vec![1.0f32; n];
    let mut dsum = vec![0.0f32; n];
    let mut nsum = vec![glam::Vec3::ZERO; n];
    let mut done = vec![false; n];
    let (x0, y0) = (tx * TILE, ty * TILE);
    let (x1, y1) = ((x0 + TILE).min(w), (y0 + TILE).min(h));
    let mut remaining = ((x1 - x0) * (y1 - y0)) as usize;
    for &i in list {
        if remaining == 0 {
            break;
        }
        let sp = &splats[i as usize];
        // Pixels whose centre lies within the extent.
        let px_lo = ((sp.mean.x - sp.radius[0] - 0.5).ceil().max(x0 as f32)) as u32;
        let px_hi = ((sp.mean.x + sp.radius[0] - 0.5).floor().min(x1 as f32 - 1.0)) as i64;
        let py_lo = ((sp.mean.y - sp.radius[1] - 0.5).ceil().max(y0 as f32)) as u32;
        let py_hi = ((sp.mean.y + sp.radius[1] - 0.5).floor().min(y1 as f32 - 1.0)) as i64;
        if (px_hi as i64) < px_lo as i64 || (py_hi as i64) < py_lo as i64 {
            continue;
        }
        for y in py_lo..=py_hi as u32 {
            let py = y as f32 + 0.5;
            let dy = sp.mean.y - py;
            for x in px_lo..=px_hi as u32 {
                let l = ((y - y0) * TILE + (x - x0)) as usize;
                if done[l] {
                    continue;
                }
                let px = x as f32 + 0.5;
                let dx = sp.mean.x - px;
                let sigma = 0.5 * (sp.conic[0] * dx * dx + sp.conic[2] * dy * dy) + sp.conic[1] * dx * dy;
                if sigma < 0.0 {
                    continue;
                }
                let alpha = (sp.opacity * (-sigma).exp()).min(s.max_alpha);
                if alpha < s.alpha_threshold {
                    continue;
                }
                let t = trans[l];
                let next_t = t * (1.0 - alpha);
                if next_t <= s.transmittance_stop {
                    done[l] = true;
                    remaining -= 1;
                    continue;
                }
                let wgt = alpha * t;
                let c = &mut r.rgb[l];
                for ch in 0..3 {
                    c[ch] += sp.color[ch] * wgt;
                }
                let z = sp.depth_at(px, py, s.depth);
                dsum[l] += z * wgt;
                nsum[l] += sp.normal * wgt;
                if t > 0.5 && next_t <= 0.5 {
                    r.d_med[l] = z;
                }
                trans[l] = next_t;
            }
        }
    }
    for l in 0..n {
        let t = trans[l];
        let a = 1.0 - t;
        for ch in 0..3 {
            r.rgb[l][ch] += t * s.background[ch];
        }
        r.alpha[l] = a;
        if a > 0.0 {
            r.d_exp[l] = dsum[l] / a;
            r.normal[l] = nsum[l].normalize_or_zero().to_array();
        }
    }
    r
}
