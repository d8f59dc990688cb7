//! Tile binning (depth-sorted per-tile lists) and per-pixel front-to-back compositing,
//! parallel over tiles.

use super::{ProjectedSplat, RenderOutput, RenderSettings, TILE};
use crate::camera::Camera;
use rayon::prelude::*;

/// Per-tile lists of splat indices, front to back, as a CSR structure: tile `t` holds
/// `items[offsets[t]..offsets[t + 1]]`.
pub(crate) struct TileBins {
    pub offsets: Vec<u32>,
    pub items: Vec<u32>,
}

/// Bins `n` splats into `tiles_x x tiles_y` tiles. `key(i)` orders them front to back
/// (ties must be broken inside the key: the order is then deterministic); `rect(i)` is
/// splat `i`'s tile rectangle `[x0, x1) x [y0, y1)`.
pub(crate) fn bin_by_depth(n: usize, tiles_x: u32, tiles_y: u32, key: impl Fn(usize) -> u64 + Sync, rect: impl Fn(usize) -> [u32; 4]) -> TileBins {
    let n_tiles = (tiles_x * tiles_y) as usize;
    let mut order: Vec<u32> = (0..n as u32).collect();
    order.par_sort_unstable_by_key(|&i| key(i as usize));
    let mut counts = vec![0u32; n_tiles + 1];
    for i in 0..n {
        let r = rect(i);
        for ty in r[2]..r[3] {
            for tx in r[0]..r[1] {
                counts[(ty * tiles_x + tx) as usize + 1] += 1;
            }
        }
    }
    for i in 0..n_tiles {
        counts[i + 1] += counts[i];
    }
    let mut cursor: Vec<u32> = counts[..n_tiles].to_vec();
    let mut items = vec![0u32; counts[n_tiles] as usize];
    for &i in &order {
        let r = rect(i as usize);
        for ty in r[2]..r[3] {
            for tx in r[0]..r[1] {
                let t = (ty * tiles_x + tx) as usize;
                items[cursor[t] as usize] = i;
                cursor[t] += 1;
            }
        }
    }
    TileBins { offsets: counts, items }
}

/// Depth order key: camera z (positive, so its bits sort like the value), then the
/// scene index.
pub(crate) fn depth_key(z: f32, index: u32) -> u64 {
    ((z.to_bits() as u64) << 32) | index as u64
}

fn bin(splats: &[ProjectedSplat], tiles_x: u32, tiles_y: u32) -> TileBins {
    bin_by_depth(splats.len(), tiles_x, tiles_y, |i| depth_key(splats[i].z, splats[i].index), |i| splats[i].tiles)
}

/// Per-tile accumulation state, reused across the tiles of a row.
struct TileState {
    rgb: [[f32; 3]; PX],
    trans: [f32; PX],
    dsum: [f32; PX],
    dmed: [f32; PX],
    /// Median depth under `RenderSettings::alt_depth` (0 when not requested).
    dmed_alt: [f32; PX],
    nsum: [glam::Vec3; PX],
    done: [bool; PX],
}

const PX: usize = (TILE * TILE) as usize;

impl TileState {
    fn reset(&mut self) {
        self.rgb = [[0.0; 3]; PX];
        self.trans = [1.0; PX];
        self.dsum = [0.0; PX];
        self.dmed = [0.0; PX];
        self.dmed_alt = [0.0; PX];
        self.nsum = [glam::Vec3::ZERO; PX];
        self.done = [false; PX];
    }
}

pub(super) fn rasterize(splats: &[ProjectedSplat], cam: &Camera, s: &RenderSettings) -> RenderOutput {
    let (w, h) = (cam.width, cam.height);
    let tiles_x = w.div_ceil(TILE);
    let tiles_y = h.div_ceil(TILE);
    let bins = bin(splats, tiles_x, tiles_y);
    let npx = (w * h) as usize;
    let mut out = RenderOutput {
        width: w,
        height: h,
        rgb: vec![0.0; npx * 3],
        alpha: vec![0.0; npx],
        depth_expected: vec![0.0; npx],
        depth_median: vec![0.0; npx],
        depth_median_alt: Vec::new(),
        normal: vec![0.0; npx * 3],
        mask: vec![false; npx],
        visible: splats.len(),
        intersections: bins.items.len(),
    };
    // The second median depth only when asked for (no plane, no writes otherwise).
    let mut alt = vec![0.0f32; if s.alt_depth.is_some() { npx } else { 0 }];
    // Each band of TILE image rows is contiguous in every plane: render bands in parallel
    // straight into the output.
    let band = (TILE * w) as usize;
    let mut alt_bands: Vec<Option<&mut [f32]>> =
        if s.alt_depth.is_some() { alt.chunks_mut(band).map(Some).collect() } else { (0..tiles_y).map(|_| None).collect() };
    out.rgb
        .par_chunks_mut(band * 3)
        .zip(out.alpha.par_chunks_mut(band))
        .zip(out.depth_expected.par_chunks_mut(band))
        .zip(out.depth_median.par_chunks_mut(band))
        .zip(out.normal.par_chunks_mut(band * 3))
        .zip(out.mask.par_chunks_mut(band))
        .zip(alt_bands.par_iter_mut())
        .enumerate()
        .for_each(|(ty, ((((((rgb, alpha), d_exp), d_med), normal), mask), d_alt))| {
            let mut st = Box::new(TileState {
                rgb: [[0.0; 3]; PX],
                trans: [1.0; PX],
                dsum: [0.0; PX],
                dmed: [0.0; PX],
                dmed_alt: [0.0; PX],
                nsum: [glam::Vec3::ZERO; PX],
                done: [false; PX],
            });
            let ty = ty as u32;
            for tx in 0..tiles_x {
                let t = (ty * tiles_x + tx) as usize;
                let list = &bins.items[bins.offsets[t] as usize..bins.offsets[t + 1] as usize];
                st.reset();
                render_tile(splats, list, tx, ty, w, h, s, &mut st);
                // Write the tile's pixels into the band.
                let x0 = tx * TILE;
                for ly in 0..TILE.min(h - ty * TILE) {
                    for lx in 0..TILE.min(w - x0) {
                        let l = (ly * TILE + lx) as usize;
                        let p = (ly * w + x0 + lx) as usize;
                        let tr = st.trans[l];
                        let a = 1.0 - tr;
                        for ch in 0..3 {
                            rgb[3 * p + ch] = st.rgb[l][ch] + tr * s.background[ch];
                        }
                        alpha[p] = a;
                        if a > 0.0 {
                            d_exp[p] = st.dsum[l] / a;
                            let n = st.nsum[l].normalize_or_zero();
                            normal[3 * p..3 * p + 3].copy_from_slice(&n.to_array());
                        }
                        d_med[p] = st.dmed[l];
                        if let Some(d) = d_alt.as_deref_mut() {
                            d[p] = st.dmed_alt[l];
                        }
                        mask[p] = a >= s.mask_alpha && st.dmed[l] > 0.0;
                    }
                }
            }
        });
    drop(alt_bands);
    out.depth_median_alt = alt;
    out
}

/// Composites one tile. Splats are visited front to back and each touches only the
/// pixels inside its extent, which is the same per-pixel front-to-back sum as gsplat's
/// pixel-major loop (pixels outside a splat's extent have alpha below the threshold and
/// are skipped there too) at a fraction of the work on a CPU.
#[allow(clippy::too_many_arguments)]
fn render_tile(splats: &[ProjectedSplat], list: &[u32], tx: u32, ty: u32, w: u32, h: u32, s: &RenderSettings, st: &mut TileState) {
    let TileState { rgb, trans, dsum, dmed, dmed_alt, nsum, done } = st;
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
        if px_hi < px_lo as i64 || py_hi < py_lo as i64 {
            continue;
        }
        // Beyond sigma_cut the alpha is below the threshold: solve the conic per row for
        // the exact span of pixel centres inside it (half a pixel of slack each side).
        let sigma_cut = sp.sigma_cut;
        let [ca, cb, cc] = sp.conic;
        for y in py_lo..=py_hi as u32 {
            let py = y as f32 + 0.5;
            let dy = sp.mean.y - py;
            // 0.5 a dx^2 + (b dy) dx + (0.5 c dy^2 - cut) <= 0
            let half_b = cb * dy;
            let disc = half_b * half_b - ca * (cc * dy * dy - 2.0 * sigma_cut);
            if !(disc >= 0.0) || !(ca > 0.0) {
                continue;
            }
            let root = disc.sqrt();
            // dx = mean.x - px, so px = mean.x - dx.
            let dx_lo = (-half_b - root) / ca;
            let dx_hi = (-half_b + root) / ca;
            let x_lo = ((sp.mean.x - dx_hi - 1.0).ceil()).max(px_lo as f32) as u32;
            let x_hi = ((sp.mean.x - dx_lo).floor() as i64).min(px_hi);
            if x_hi < x_lo as i64 {
                continue;
            }
            for x in x_lo..=x_hi as u32 {
                let l = ((y - y0) * TILE + (x - x0)) as usize;
                if done[l] {
                    continue;
                }
                let px = x as f32 + 0.5;
                let dx = sp.mean.x - px;
                let sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy;
                if sigma < 0.0 || sigma > sigma_cut + 1e-3 {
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
                let c = &mut rgb[l];
                for ch in 0..3 {
                    c[ch] += sp.color[ch] * wgt;
                }
                let z = sp.depth_at(px, py, s.depth);
                dsum[l] += z * wgt;
                nsum[l] += sp.normal * wgt;
                if t > 0.5 && next_t <= 0.5 {
                    dmed[l] = z;
                    if let Some(alt) = s.alt_depth {
                        dmed_alt[l] = sp.depth_at(px, py, alt);
                    }
                }
                trans[l] = next_t;
            }
        }
    }
}
