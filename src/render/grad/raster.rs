//! Tile binning, front-to-back compositing of RGB + alpha, and its backward pass.
//!
//! Both passes visit a tile's Gaussians in list order (the forward front to back, the
//! backward back to front) and each Gaussian touches only the pixel centres inside its
//! `sigma_cut` ellipse, the same set the product rasterizer visits.

use super::{CameraF, Projected, Real};
use crate::render::{RenderSettings, TILE};
use rayon::prelude::*;

const PX: usize = (TILE * TILE) as usize;

/// Per-tile lists of splats, front to back, in CSR form.
#[derive(Debug, Clone)]
pub struct TileBins {
    /// Tile `t` (row-major, `tiles_x` per row) is `items[offsets[t]..offsets[t + 1]]`.
    pub offsets: Vec<u32>,
    /// Positions in the projected-splat list, one per Gaussian-tile intersection.
    pub items: Vec<u32>,
    pub tiles_x: u32,
}

/// The product rasterizer's binning: same depth order (z rounded to f32, then index).
pub(super) fn bin<F: Real>(splats: &[Projected<F>], tiles_x: u32, tiles_y: u32) -> TileBins {
    use crate::render::rasterize::{bin_by_depth, depth_key};
    let b = bin_by_depth(splats.len(), tiles_x, tiles_y, |i| depth_key(splats[i].z.f64() as f32, splats[i].index), |i| splats[i].tiles);
    TileBins { offsets: b.offsets, items: b.items, tiles_x }
}

/// Calls `f(l, dx, dy, vis)` for every pixel of the tile `[x0, x1) x [y0, y1)` whose
/// centre lies inside the splat's cut-off ellipse (`0 <= sigma <= sigma_cut`) and for
/// which `skip(l)` is false (checked before any per-pixel maths), with `l` the pixel's
/// index in the tile, `d = mean - centre` and `vis = exp(-sigma)`.
#[inline(always)]
fn for_each_pixel<F: Real>(sp: &Projected<F>, x0: u32, y0: u32, x1: u32, y1: u32, skip: impl Fn(usize) -> bool, mut f: impl FnMut(usize, F, F, F)) {
    let half = F::of(0.5);
    let one = F::one();
    // An infinite cut (three-sigma tiles) covers the whole tile.
    let reach = if sp.sigma_cut.is_finite() { sp.radius } else { [F::infinity(); 2] };
    let px_lo_f = (sp.mean[0] - reach[0] - half).ceil().max(F::of(x0 as f64));
    let px_hi_f = (sp.mean[0] + reach[0] - half).floor().min(F::of(x1 as f64) - one);
    let py_lo_f = (sp.mean[1] - reach[1] - half).ceil().max(F::of(y0 as f64));
    let py_hi_f = (sp.mean[1] + reach[1] - half).floor().min(F::of(y1 as f64) - one);
    if px_hi_f < px_lo_f || py_hi_f < py_lo_f {
        return;
    }
    let (px_lo, px_hi) = (px_lo_f.f64() as i64, px_hi_f.f64() as i64);
    let (py_lo, py_hi) = (py_lo_f.f64() as i64, py_hi_f.f64() as i64);
    let sigma_cut = sp.sigma_cut;
    let [ca, cb, cc] = sp.conic;
    if !(ca > F::zero()) {
        return;
    }
    let two = F::of(2.0);
    let slack = sigma_cut + F::of(1e-3);
    for y in py_lo..=py_hi {
        let py = F::of(y as f64) + half;
        let dy = sp.mean[1] - py;
        let half_b = cb * dy;
        let disc = half_b * half_b - ca * (cc * dy * dy - two * sigma_cut);
        if !(disc >= F::zero()) {
            continue;
        }
        let root = disc.sqrt();
        let dx_lo = (-half_b - root) / ca;
        let dx_hi = (-half_b + root) / ca;
        let x_lo = ((sp.mean[0] - dx_hi - one).ceil().f64() as i64).max(px_lo);
        let x_hi = ((sp.mean[0] - dx_lo).floor().f64() as i64).min(px_hi);
        let row = ((y as u32 - y0) * TILE) as usize;
        for x in x_lo..=x_hi {
            let l = row + (x as u32 - x0) as usize;
            if skip(l) {
                continue;
            }
            let px = F::of(x as f64) + half;
            let dx = sp.mean[0] - px;
            let sigma = half * (ca * dx * dx + cc * dy * dy) + cb * dx * dy;
            if sigma < F::zero() || sigma > slack {
                continue;
            }
            f(l, dx, dy, (-sigma).exp());
        }
    }
}

/// What compositing gives: RGB (+ background, `H x W x 3`), alpha (`H x W`), and what the
/// backward needs per pixel: the final transmittance and one past the tile-list position
/// of the last contributor (0: none).
#[derive(Debug, Clone, Default)]
pub struct Composited<F> {
    pub rgb: Vec<F>,
    pub alpha: Vec<F>,
    pub final_t: Vec<F>,
    pub last: Vec<u32>,
}

/// Composites RGB (+ background) and alpha of the binned splats.
pub(super) fn composite<F: Real>(splats: &[Projected<F>], bins: &TileBins, cam: &CameraF<F>, s: &RenderSettings) -> Composited<F> {
    let (w, h) = (cam.width, cam.height);
    let tiles_x = bins.tiles_x;
    let npx = (w * h) as usize;
    let mut rgb = vec![F::zero(); npx * 3];
    let mut alpha = vec![F::zero(); npx];
    let mut final_t = vec![F::one(); npx];
    let mut last = vec![0u32; npx];
    let max_alpha = F::of(s.max_alpha as f64);
    let thr = F::of(s.alpha_threshold as f64);
    let stop = F::of(s.transmittance_stop as f64);
    let bg = s.background.map(|v| F::of(v as f64));
    let band = (TILE * w) as usize;
    rgb.par_chunks_mut(band * 3).zip(alpha.par_chunks_mut(band)).zip(final_t.par_chunks_mut(band)).zip(last.par_chunks_mut(band)).enumerate().for_each(
        |(ty, (((rgb, alpha), final_t), last))| {
            let ty = ty as u32;
            for tx in 0..tiles_x {
                let t = (ty * tiles_x + tx) as usize;
                let list = &bins.items[bins.offsets[t] as usize..bins.offsets[t + 1] as usize];
                let mut col = [[F::zero(); 3]; PX];
                let mut trans = [F::one(); PX];
                let mut lst = [0u32; PX];
                let mut done = [false; PX];
                let (x0, y0) = (tx * TILE, ty * TILE);
                let (x1, y1) = ((x0 + TILE).min(w), (y0 + TILE).min(h));
                let mut remaining = ((x1 - x0) * (y1 - y0)) as usize;
                for (k, &si) in list.iter().enumerate() {
                    if remaining == 0 {
                        break;
                    }
                    let sp = &splats[si as usize];
                    let done_now = done;
                    for_each_pixel(
                        sp,
                        x0,
                        y0,
                        x1,
                        y1,
                        |l| done_now[l],
                        |l, _dx, _dy, vis| {
                            let a = (sp.opacity * vis).min(max_alpha);
                            if a < thr {
                                return;
                            }
                            let tr = trans[l];
                            let next = tr * (F::one() - a);
                            if next <= stop {
                                done[l] = true;
                                remaining -= 1;
                                return;
                            }
                            let wgt = a * tr;
                            for ch in 0..3 {
                                col[l][ch] = col[l][ch] + sp.color[ch] * wgt;
                            }
                            trans[l] = next;
                            lst[l] = k as u32 + 1;
                        },
                    );
                }
                for ly in 0..(y1 - y0) {
                    for lx in 0..(x1 - x0) {
                        let l = (ly * TILE + lx) as usize;
                        let p = (ly * w + x0 + lx) as usize;
                        let tr = trans[l];
                        for ch in 0..3 {
                            rgb[3 * p + ch] = col[l][ch] + tr * bg[ch];
                        }
                        alpha[p] = F::one() - tr;
                        final_t[p] = tr;
                        last[p] = lst[l];
                    }
                }
            }
        },
    );
    Composited { rgb, alpha, final_t, last }
}

/// Gradients of one splat's screen quantities (per intersection, then summed).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Grad2d<F> {
    pub mean: [F; 2],
    pub conic: [F; 3],
    pub color: [F; 3],
    pub opacity: F,
    /// Sum of blend weights `alpha * T` (not a gradient: importance).
    pub weight: F,
}

impl<F: Real> Grad2d<F> {
    pub fn zero() -> Self {
        let z = F::zero();
        Grad2d { mean: [z; 2], conic: [z; 3], color: [z; 3], opacity: z, weight: z }
    }

    /// Adds `o` component-wise.
    pub fn add(&mut self, o: &Self) {
        for a in 0..2 {
            self.mean[a] = self.mean[a] + o.mean[a];
        }
        for a in 0..3 {
            self.conic[a] = self.conic[a] + o.conic[a];
            self.color[a] = self.color[a] + o.color[a];
        }
        self.opacity = self.opacity + o.opacity;
        self.weight = self.weight + o.weight;
    }
}

/// The backward of [`composite`]: one [`Grad2d`] per intersection (slot of `bins.items`).
#[allow(clippy::too_many_arguments)]
pub(super) fn rasterize_backward<F: Real>(
    splats: &[Projected<F>],
    bins: &TileBins,
    final_t: &[F],
    last: &[u32],
    cam: &CameraF<F>,
    s: &RenderSettings,
    v_rgb: &[F],
    v_alpha: Option<&[F]>,
) -> Vec<Grad2d<F>> {
    let (w, h) = (cam.width, cam.height);
    let tiles_x = bins.tiles_x;
    let tiles_y = h.div_ceil(TILE);
    let max_alpha = F::of(s.max_alpha as f64);
    let thr = F::of(s.alpha_threshold as f64);
    let bg = s.background.map(|v| F::of(v as f64));
    let mut slots = vec![Grad2d::<F>::zero(); bins.items.len()];
    // Split the slots into bands of tile rows (contiguous in the CSR).
    let mut bands: Vec<&mut [Grad2d<F>]> = Vec::with_capacity(tiles_y as usize);
    let mut rest = slots.as_mut_slice();
    for ty in 0..tiles_y {
        let a = bins.offsets[(ty * tiles_x) as usize] as usize;
        let b = bins.offsets[((ty + 1) * tiles_x) as usize] as usize;
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(b - a);
        bands.push(head);
        rest = tail;
    }
    let half = F::of(0.5);
    bands.into_par_iter().enumerate().for_each(|(ty, band)| {
        let ty = ty as u32;
        let band_start = bins.offsets[(ty * tiles_x) as usize] as usize;
        let mut trans = [F::one(); PX];
        let mut behind = [[F::zero(); 3]; PX];
        let mut v_c = [[F::zero(); 3]; PX];
        // dL/dalpha_i terms that only depend on the pixel: T_N (v_A - bg . v_C).
        let mut v_tail = [F::zero(); PX];
        let mut lst = [0u32; PX];
        for tx in 0..tiles_x {
            let t = (ty * tiles_x + tx) as usize;
            let (o0, o1) = (bins.offsets[t] as usize, bins.offsets[t + 1] as usize);
            let list = &bins.items[o0..o1];
            let (x0, y0) = (tx * TILE, ty * TILE);
            let (x1, y1) = ((x0 + TILE).min(w), (y0 + TILE).min(h));
            let mut max_last = 0u32;
            for ly in 0..(y1 - y0) {
                for lx in 0..(x1 - x0) {
                    let l = (ly * TILE + lx) as usize;
                    let p = ((y0 + ly) * w + x0 + lx) as usize;
                    trans[l] = final_t[p];
                    behind[l] = [F::zero(); 3];
                    v_c[l] = [v_rgb[3 * p], v_rgb[3 * p + 1], v_rgb[3 * p + 2]];
                    let va = v_alpha.map_or(F::zero(), |a| a[p]);
                    let bgv = bg[0] * v_c[l][0] + bg[1] * v_c[l][1] + bg[2] * v_c[l][2];
                    v_tail[l] = final_t[p] * (va - bgv);
                    lst[l] = last[p];
                    max_last = max_last.max(last[p]);
                }
            }
            for k in (0..max_last as usize).rev() {
                let sp = &splats[list[k] as usize];
                let mut g = Grad2d::<F>::zero();
                let [ca, cb, cc] = sp.conic;
                let lst_ref = &lst;
                for_each_pixel(
                    sp,
                    x0,
                    y0,
                    x1,
                    y1,
                    |l| k as u32 >= lst_ref[l],
                    |l, dx, dy, vis| {
                        let raw = sp.opacity * vis;
                        let a = raw.min(max_alpha);
                        if a < thr {
                            return;
                        }
                        let ra = F::one() / (F::one() - a);
                        let tr = trans[l] * ra;
                        trans[l] = tr;
                        let fac = a * tr;
                        let vc = v_c[l];
                        let mut v_a = v_tail[l] * ra;
                        for ch in 0..3 {
                            g.color[ch] = g.color[ch] + fac * vc[ch];
                            v_a = v_a + (sp.color[ch] * tr - behind[l][ch] * ra) * vc[ch];
                            behind[l][ch] = behind[l][ch] + sp.color[ch] * fac;
                        }
                        g.weight = g.weight + fac;
                        if raw <= max_alpha {
                            let v_sigma = -raw * v_a;
                            g.conic[0] = g.conic[0] + half * dx * dx * v_sigma;
                            g.conic[1] = g.conic[1] + dx * dy * v_sigma;
                            g.conic[2] = g.conic[2] + half * dy * dy * v_sigma;
                            g.mean[0] = g.mean[0] + v_sigma * (ca * dx + cb * dy);
                            g.mean[1] = g.mean[1] + v_sigma * (cb * dx + cc * dy);
                            g.opacity = g.opacity + vis * v_a;
                        }
                    },
                );
                band[o0 - band_start + k] = g;
            }
        }
    });
    slots
}
