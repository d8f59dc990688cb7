//! Photometric plane-sweep refinement of a rendered depth (multi-view stereo on the
//! Gaussians' own renders), causal like the rest of the stream.
//!
//! A fitted (rendering-oriented) 3DGS reproduces its training images, so its renders are
//! photometrically consistent where the *true* surface is, even where its median depth is
//! not: a Gaussian lying off the surface carries the texture that looked right from the
//! training views, and the depth at which the texture lines up across views is the
//! surface's. Of the last [`SweepSpec::pool`] views, the [`SweepSpec::sources`] whose
//! optical axes are closest in angle to the current one (between [`MIN_ANGLE_DEG`] and
//! [`SweepSpec::max_angle_deg`]: streams often come in a golden-angle order where the
//! previous view looks from the other side) are the sources. For every pixel with a prior
//! depth `d0` (camera z), depth hypotheses `z = d0 (1 + r)`, `|r| <= range`, are tested
//! against the sources' RGB renders: a
//! fronto-parallel patch of [`PATCH_SAMPLES`]² samples around the pixel (stride
//! [`PATCH_STRIDE`] px) is lifted to depth `z`, projected into each previous view, and
//! compared by zero-mean normalised cross-correlation of the grey values (bilinear). A
//! source counts for a hypothesis when the whole patch lands in its image and the patch
//! centre is not hidden behind the source's own prior depth (more than
//! [`OCCLUSION_MARGIN`] behind it); a hypothesis scores the mean NCC of the better half of
//! the sources that count (robust to what the visibility test misses); the best one is refined by a second, finer sweep about it and a
//! parabola through its neighbours. A pixel keeps `d0` where the render is sure of it (its
//! expected depth within [`SweepSpec::min_spread`] of the median: the opacity is
//! concentrated at one depth, as on mesh-to-splat disks, whose colours are *not*
//! consistent across views at the disk scale, so a sweep there only adds noise), where its
//! patch is textureless
//! (grey standard deviation below [`SweepSpec::min_texture`]), where no previous view sees
//! it, or where the best score is below [`SweepSpec::min_score`].

use super::recent::RecentViews;
use crate::camera::Camera;
use glam::{Mat3, Vec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Samples per patch side (odd; the patch is centred on the pixel).
pub const PATCH_SAMPLES: usize = 5;
/// Pixels between patch samples (a 5-sample side at stride 2 spans 9 px).
pub const PATCH_STRIDE: f32 = 2.0;
const N_SAMPLES: usize = PATCH_SAMPLES * PATCH_SAMPLES;
/// Sources closer in viewing direction than this (degrees) have too little parallax.
pub const MIN_ANGLE_DEG: f32 = 2.0;
/// Sources that must see a hypothesis for it to score (one source's NCC alone is too
/// easily fooled by texture that is not the surface's).
pub const MIN_SOURCES: usize = 2;
/// A patch centre this far (relative) behind a source's prior depth is hidden from it.
pub const OCCLUSION_MARGIN: f32 = 0.05;

/// Settings of the sweep.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SweepSpec {
    /// Previous views held to choose the sources from (each holds a grey image and a
    /// depth map: 8 bytes a pixel).
    pub pool: u32,
    /// Sources compared against per view (the pool's views closest in viewing direction).
    pub sources: u32,
    /// Sources whose optical axis differs by more than this (degrees) are not used.
    pub max_angle_deg: f32,
    /// Hypotheses span `d0 (1 +- range)` (relative).
    pub range: f32,
    /// Hypotheses on each side of `d0` in the coarse sweep (the fine sweep adds 3 on each
    /// side of the best, a quarter step apart).
    pub steps: u32,
    /// A patch whose grey values (in `[0, 1]`) vary less than this (standard deviation)
    /// keeps `d0`.
    pub min_texture: f32,
    /// A best score (mean NCC, `-1..=1`) below this keeps `d0`.
    pub min_score: f32,
    /// The best hypothesis must score this much more than `d0` itself for the depth to
    /// move (the prior stands unless the images clearly say otherwise).
    pub min_gain: f32,
    /// Pixels whose expected depth is within this fraction of the median depth keep it.
    /// Chosen on the validation scenes and the mesh-to-splat bunny (README): on the bunny
    /// 88 % of the pixels are below 0.1 % and nearly every move the sweep made there was
    /// wrong; on the fitted scenes most object pixels are above 1 %, where 70-80 % of its
    /// moves brought the depth closer to the truth.
    pub min_spread: f32,
}

impl Default for SweepSpec {
    fn default() -> Self {
        SweepSpec { pool: 24, sources: 4, max_angle_deg: 45.0, range: 0.03, steps: 10, min_texture: 0.02, min_score: 0.5, min_gain: 0.05, min_spread: 0.01 }
    }
}

/// What the sweep did to a view (counts of pixels).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SweepStats {
    /// Pixels with a prior depth.
    pub valid: usize,
    /// Pixels whose depth the sweep replaced.
    pub refined: usize,
    /// Pixels kept at `d0` because their patch is textureless.
    pub textureless: usize,
    /// Pixels kept at `d0` because the render is sure of it (see [`SweepSpec::min_spread`]).
    pub certain: usize,
}

/// What the sweep measured at every pixel it scored (`H x W` maps, for a learned model to
/// read beside the prior; [`PhotometricRefiner::measure`]). A pixel is
/// scored when it has a prior depth, its patch is textured and at least [`MIN_SOURCES`]
/// previous views see a hypothesis; elsewhere every map holds 0 and `scored` is false.
/// Unlike the refined depth, the evidence is not gated by [`SweepSpec::min_spread`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SweepEvidence {
    pub scored: Vec<bool>,
    /// The score (mean NCC of the better half of the sources, `-1..=1`) of the prior depth
    /// itself; the lowest score where no source saw the prior depth but one saw another.
    pub at_prior: Vec<f32>,
    /// The best hypothesis' score (`>= at_prior`).
    pub best: Vec<f32>,
    /// The best hypothesis relative to the prior: `z = d0 (1 + offset)`, `|offset| <=
    /// range` (plus a quarter step where the fine sweep ran).
    pub offset: Vec<f32>,
}

impl SweepEvidence {
    fn empty(n: usize) -> Self {
        SweepEvidence { scored: vec![false; n], at_prior: vec![0.0; n], best: vec![0.0; n], offset: vec![0.0; n] }
    }
}

/// One previous view: its camera, grey image (`H x W`, `[0, 1]`) and prior depth (`H x W`,
/// camera z, 0 = none).
#[derive(Debug, Clone)]
struct SourceView {
    cam: Camera,
    grey: Vec<f32>,
    depth: Vec<f32>,
}

/// The recent views' renders and the sweep over them.
#[derive(Debug, Clone)]
pub struct PhotometricRefiner {
    pub spec: SweepSpec,
    history: RecentViews<SourceView>,
}

/// Grey value of linear RGB (Rec. 601 weights), `H x W x 3` -> `H x W`.
pub fn grey(rgb: &[f32]) -> Vec<f32> {
    rgb.chunks_exact(3).map(|c| 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]).collect()
}

impl PhotometricRefiner {
    pub fn new(spec: SweepSpec) -> Self {
        PhotometricRefiner { spec, history: RecentViews::new(spec.pool as usize) }
    }

    /// The previous views held (the last [`SweepSpec::pool`]).
    pub fn history_len(&self) -> usize {
        self.history.len()
    }

    /// Forgets every previous view.
    pub fn clear(&mut self) {
        self.history.clear();
    }

    /// Refines `depth` (`H x W`, camera z, 0 = invalid: the median depth) of `cam` against
    /// the previous views, `rgb` being the view's own render (`H x W x 3`) and `expected` its
    /// expected depth (`H x W`; where it is close to `depth` the pixel is kept, see
    /// [`SweepSpec::min_spread`]; an empty slice sweeps every pixel), then remembers the view
    /// for those that follow. Invalid pixels stay 0; the first view passes unchanged.
    pub fn refine(&mut self, cam: &Camera, rgb: &[f32], depth: &[f32], expected: &[f32]) -> (Vec<f32>, SweepStats) {
        let g = grey(rgb);
        let (out, stats, _) = self.sweep(cam, &g, depth, expected, false);
        self.history.push(SourceView { cam: cam.clone(), grey: g, depth: depth.to_vec() });
        (out, stats)
    }

    /// [`Self::refine`] without remembering the view ([`Self::remember`] does), that also
    /// scores the pixels the spread gate keeps and returns what it measured everywhere
    /// ([`SweepEvidence`]); the refined depth is the same.
    pub fn measure(&self, cam: &Camera, rgb: &[f32], depth: &[f32], expected: &[f32]) -> (Vec<f32>, SweepStats, SweepEvidence) {
        let (out, stats, ev) = self.sweep(cam, &grey(rgb), depth, expected, true);
        (out, stats, ev.unwrap_or_else(|| SweepEvidence::empty(depth.len())))
    }

    /// Holds a view (its render `rgb`, `H x W x 3`, and prior `depth`, camera z, 0 =
    /// none) for the views that follow, dropping the oldest beyond [`SweepSpec::pool`].
    pub fn remember(&mut self, cam: &Camera, rgb: &[f32], depth: &[f32]) {
        self.history.push(SourceView { cam: cam.clone(), grey: grey(rgb), depth: depth.to_vec() });
    }

    /// The sweep itself (the history is not changed); with `evidence`, every valid pixel is
    /// scored and the scores are returned.
    fn sweep(&self, cam: &Camera, grey: &[f32], depth: &[f32], expected: &[f32], evidence: bool) -> (Vec<f32>, SweepStats, Option<SweepEvidence>) {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let mut out = depth.to_vec();
        let valid = depth.iter().filter(|&&d| d > 0.0).count();
        if self.history.is_empty() || grey.len() != w * h || depth.len() != w * h {
            return (out, SweepStats { valid, ..Default::default() }, None);
        }
        let sources: Vec<Projector> = self.sources_for(cam).into_iter().map(|s| Projector::new(cam, s)).collect();
        let spec = self.spec;
        if sources.is_empty() {
            return (out, SweepStats { valid, ..Default::default() }, None);
        }
        let gated = expected.len() == depth.len();
        // Per row: the counts and, with `evidence`, the scores of the pixels it scored.
        let rows: Vec<((usize, usize, usize), Vec<(usize, PixelScores)>)> = out
            .par_chunks_mut(w)
            .enumerate()
            .map(|(y, row)| {
                let (mut refined, mut flat, mut certain, mut scored) = (0, 0, 0, vec![]);
                for (x, d) in row.iter_mut().enumerate() {
                    let d0 = *d;
                    if d0 <= 0.0 {
                        continue;
                    }
                    // Where the render is sure of its depth the pixel keeps it (and is
                    // swept only to measure the evidence).
                    let sure = gated && (expected[y * w + x] - d0).abs() < spec.min_spread * d0;
                    certain += usize::from(sure);
                    if sure && !evidence {
                        continue;
                    }
                    match sweep_pixel(&spec, &sources, grey, depth, w, h, x, y, d0) {
                        PixelSweep::Scored(p) => {
                            if p.moves && !sure {
                                *d = d0 * (1.0 + p.offset);
                                refined += 1;
                            }
                            if evidence {
                                scored.push((y * w + x, p));
                            }
                        }
                        PixelSweep::Textureless => flat += usize::from(!sure),
                        PixelSweep::Unseen => {}
                    }
                }
                ((refined, flat, certain), scored)
            })
            .collect();
        let (refined, textureless, certain) = rows.iter().fold((0, 0, 0), |(a, b, c), &((r, t, k), _)| (a + r, b + t, c + k));
        let ev = evidence.then(|| {
            let mut ev = SweepEvidence::empty(w * h);
            for (i, p) in rows.into_iter().flat_map(|(_, s)| s) {
                (ev.scored[i], ev.at_prior[i], ev.best[i], ev.offset[i]) = (true, p.at_prior, p.best, p.offset);
            }
            ev
        });
        (out, SweepStats { valid, refined, textureless, certain }, ev)
    }
}

impl PhotometricRefiner {
    /// The held views `cam` is compared against: up to [`SweepSpec::sources`] of them,
    /// closest first in the angle between optical axes, within
    /// `[MIN_ANGLE_DEG, max_angle_deg]`.
    fn sources_for(&self, cam: &Camera) -> Vec<&SourceView> {
        let axis = |c: &Camera| c.rotation.row(2);
        let a = axis(cam);
        let (lo, hi) = (MIN_ANGLE_DEG.to_radians(), self.spec.max_angle_deg.to_radians());
        let mut by_angle: Vec<(f32, &SourceView)> =
            self.history.iter().map(|s| (a.dot(axis(&s.cam)).clamp(-1.0, 1.0).acos(), s)).filter(|&(t, _)| t >= lo && t <= hi).collect();
        by_angle.sort_by(|x, y| x.0.total_cmp(&y.0));
        by_angle.into_iter().take(self.spec.sources as usize).map(|(_, s)| s).collect()
    }
}

/// A previous view as a map from the current view's pixel and depth to its own pixels:
/// `h = z H [u, v, 1] + e`, pixel `(h.x / h.z, h.y / h.z)` (continuous, +0.5 centres).
struct Projector<'a> {
    h: Mat3,
    e: Vec3,
    width: f32,
    height: f32,
    stride: usize,
    grey: &'a [f32],
    depth: &'a [f32],
}

impl<'a> Projector<'a> {
    fn new(cam: &Camera, src: &'a SourceView) -> Self {
        let k_inv = Mat3::from_cols(Vec3::new(1.0 / cam.fx, 0.0, 0.0), Vec3::new(0.0, 1.0 / cam.fy, 0.0), Vec3::new(-cam.cx / cam.fx, -cam.cy / cam.fy, 1.0));
        let c = &src.cam;
        let k = Mat3::from_cols(Vec3::new(c.fx, 0.0, 0.0), Vec3::new(0.0, c.fy, 0.0), Vec3::new(c.cx, c.cy, 1.0));
        // Current camera frame -> world -> source camera frame.
        let m = c.rotation * cam.rotation.transpose();
        let b = c.translation - m * cam.translation;
        Projector { h: k * m * k_inv, e: k * b, width: c.width as f32, height: c.height as f32, stride: c.width as usize, grey: &src.grey, depth: &src.depth }
    }

    /// Bilinear grey value at continuous pixel `(u, v)`, `None` outside the pixel centres' hull.
    #[inline]
    fn sample(&self, u: f32, v: f32) -> Option<f32> {
        let (x, y) = (u - 0.5, v - 0.5);
        if !(x >= 0.0 && y >= 0.0 && x < self.width - 1.0 && y < self.height - 1.0) {
            return None;
        }
        let (x0, y0) = (x as usize, y as usize);
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let i = y0 * self.stride + x0;
        let g = self.grey;
        let top = g[i] + (g[i + 1] - g[i]) * fx;
        let bottom = g[i + self.stride] + (g[i + self.stride + 1] - g[i + self.stride]) * fx;
        Some(top + (bottom - top) * fy)
    }

    /// Whether a point at source-camera depth `z` seen at continuous pixel `(u, v)` lies more
    /// than [`OCCLUSION_MARGIN`] behind the source's own prior depth there (nearest pixel).
    #[inline]
    fn hidden(&self, u: f32, v: f32, z: f32) -> bool {
        let (x, y) = (u as usize, v as usize);
        let d = self.depth[y * self.stride + x];
        d > 0.0 && z > d * (1.0 + OCCLUSION_MARGIN)
    }
}

/// What the sweep found at one pixel.
enum PixelSweep {
    Scored(PixelScores),
    /// The patch is textureless ([`SweepSpec::min_texture`]).
    Textureless,
    /// No hypothesis was seen by [`MIN_SOURCES`] sources.
    Unseen,
}

/// A scored pixel: see [`SweepEvidence`]; `moves` when the best hypothesis passes
/// [`SweepSpec::min_gain`] and [`SweepSpec::min_score`].
struct PixelScores {
    at_prior: f32,
    best: f32,
    offset: f32,
    moves: bool,
}

/// The sweep at one pixel `(x, y)` with prior depth `d0`: the coarse sweep; where its best
/// gains at least [`SweepSpec::min_gain`] over the prior, the fine sweep and the parabola.
#[allow(clippy::too_many_arguments)]
fn sweep_pixel(spec: &SweepSpec, sources: &[Projector], grey: &[f32], depth: &[f32], w: usize, h: usize, x: usize, y: usize, d0: f32) -> PixelSweep {
    // The reference patch (nearest pixels, clamped at the border), zero mean, unit norm.
    let half = (PATCH_SAMPLES / 2) as f32;
    let mut uv = [(0f32, 0f32); N_SAMPLES];
    let mut r = [0f32; N_SAMPLES];
    for sy in 0..PATCH_SAMPLES {
        for sx in 0..PATCH_SAMPLES {
            let u = x as f32 + 0.5 + (sx as f32 - half) * PATCH_STRIDE;
            let v = y as f32 + 0.5 + (sy as f32 - half) * PATCH_STRIDE;
            let (px, py) = ((u.max(0.0) as usize).min(w - 1), (v.max(0.0) as usize).min(h - 1));
            uv[sy * PATCH_SAMPLES + sx] = (u, v);
            r[sy * PATCH_SAMPLES + sx] = grey[py * w + px];
        }
    }
    let mean = r.iter().sum::<f32>() / N_SAMPLES as f32;
    let var = r.iter().map(|&g| (g - mean) * (g - mean)).sum::<f32>();
    if var < spec.min_texture * spec.min_texture * N_SAMPLES as f32 {
        return PixelSweep::Textureless;
    }
    let norm = var.sqrt();
    for g in &mut r {
        *g = (*g - mean) / norm;
    }
    // Each source's `H [u, v, 1]` per sample, times the sample's depth relative to the
    // centre's on the prior's local plane, computed once for all hypotheses.
    let shape = local_shape(depth, w, h, x, y, d0);
    let rays: Vec<[Vec3; N_SAMPLES]> = sources.iter().map(|s| std::array::from_fn(|i| s.h * Vec3::new(uv[i].0, uv[i].1, 1.0) * shape[i])).collect();
    let score = |z: f32| hypothesis_score(sources, &rays, &r, z);
    let step = spec.range / spec.steps.max(1) as f32;
    let n = spec.steps.max(1) as i32;
    let (mut best_r, mut best, mut at_prior, mut worst) = (0f32, f32::NEG_INFINITY, f32::NEG_INFINITY, f32::INFINITY);
    for k in -n..=n {
        let rr = k as f32 * step;
        if let Some(s) = score(d0 * (1.0 + rr)) {
            if k == 0 {
                at_prior = s;
            }
            worst = worst.min(s);
            if s > best {
                (best_r, best) = (rr, s);
            }
        }
    }
    if !best.is_finite() {
        return PixelSweep::Unseen;
    }
    let prior_score = if at_prior.is_finite() { at_prior } else { worst };
    if best < at_prior + spec.min_gain {
        return PixelSweep::Scored(PixelScores { at_prior: prior_score, best, offset: best_r, moves: false });
    }
    // The fine sweep: a quarter step apart about the best, then a parabola.
    let fine = step * 0.25;
    let mut scores = [f32::NEG_INFINITY; 7];
    for (i, s) in scores.iter_mut().enumerate() {
        let rr = best_r + (i as f32 - 3.0) * fine;
        *s = if i == 3 { best } else { score(d0 * (1.0 + rr)).unwrap_or(f32::NEG_INFINITY) };
    }
    let (bi, &bs) = scores.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).expect("7 scores");
    let mut rr = best_r + (bi as f32 - 3.0) * fine;
    if (1..6).contains(&bi) && scores[bi - 1].is_finite() && scores[bi + 1].is_finite() {
        let (a, c) = (scores[bi - 1], scores[bi + 1]);
        let denom = a - 2.0 * bs + c;
        if denom < 0.0 {
            rr += (0.5 * (a - c) / denom).clamp(-0.5, 0.5) * fine;
        }
    }
    PixelSweep::Scored(PixelScores { at_prior: prior_score, best: bs, offset: rr, moves: bs >= spec.min_score })
}

/// The patch's shape from the prior: each sample's depth over the centre's on the plane
/// fitted (least squares, in inverse depth, which is affine in pixels for a plane) to the
/// prior depths of the patch's samples within 10 % of `d0` (a depth edge's other side is
/// left out). Fronto-parallel (all 1) when fewer than 8 samples qualify or the fit is
/// degenerate; ratios clamped to `[0.8, 1.25]` (grazing planes).
fn local_shape(depth: &[f32], w: usize, h: usize, x: usize, y: usize, d0: f32) -> [f32; N_SAMPLES] {
    let half = (PATCH_SAMPLES / 2) as i64;
    let (mut ata, mut atb, mut n) = (Mat3::ZERO, Vec3::ZERO, 0);
    let mut offsets = [(0f32, 0f32); N_SAMPLES];
    for sy in 0..PATCH_SAMPLES {
        for sx in 0..PATCH_SAMPLES {
            let (dx, dy) = ((sx as i64 - half) as f32 * PATCH_STRIDE, (sy as i64 - half) as f32 * PATCH_STRIDE);
            offsets[sy * PATCH_SAMPLES + sx] = (dx, dy);
            let (px, py) = (x as i64 + dx as i64, y as i64 + dy as i64);
            if px < 0 || py < 0 || px >= w as i64 || py >= h as i64 {
                continue;
            }
            let d = depth[py as usize * w + px as usize];
            if d <= 0.0 || (d - d0).abs() > 0.1 * d0 {
                continue;
            }
            // Offsets in units of the stride keep the system well conditioned.
            let a = Vec3::new(dx / PATCH_STRIDE, dy / PATCH_STRIDE, 1.0);
            ata += Mat3::from_cols(a * a.x, a * a.y, a * a.z);
            atb += a * (d0 / d);
            n += 1;
        }
    }
    let flat = [1f32; N_SAMPLES];
    if n < 8 || ata.determinant().abs() < 1e-6 {
        return flat;
    }
    // Inverse depth relative to the centre's: d0 / z = p.x du + p.y dv + p.z.
    let p = ata.inverse() * atb;
    if !p.is_finite() || p.z <= 0.0 {
        return flat;
    }
    std::array::from_fn(|i| {
        let (dx, dy) = offsets[i];
        let inv = p.x * dx / PATCH_STRIDE + p.y * dy / PATCH_STRIDE + p.z;
        if inv > 0.0 { (p.z / inv).clamp(0.8, 1.25) } else { 1.0 }
    })
}

/// The score of depth `z` for the reference patch `r` (zero mean, unit norm): the mean NCC
/// over the better half (at least [`MIN_SOURCES`]) of the sources that see every sample;
/// `None` if fewer than [`MIN_SOURCES`] do.
fn hypothesis_score(sources: &[Projector], rays: &[[Vec3; N_SAMPLES]], r: &[f32; N_SAMPLES], z: f32) -> Option<f32> {
    let mut nccs = [0f32; 16];
    let mut n = 0;
    'src: for (s, ray) in sources.iter().zip(rays).take(nccs.len()) {
        let c = ray[N_SAMPLES / 2] * z + s.e;
        if c.z <= 1e-6 || s.sample(c.x / c.z, c.y / c.z).is_none() || s.hidden(c.x / c.z, c.y / c.z, c.z) {
            continue;
        }
        let (mut sum, mut sum2, mut dot) = (0f32, 0f32, 0f32);
        for (a, &ri) in ray.iter().zip(r) {
            let q = *a * z + s.e;
            if q.z <= 1e-6 {
                continue 'src;
            }
            let Some(g) = s.sample(q.x / q.z, q.y / q.z) else { continue 'src };
            sum += g;
            sum2 += g * g;
            dot += ri * g;
        }
        let var = sum2 - sum * sum / N_SAMPLES as f32;
        nccs[n] = if var > 1e-8 { dot / var.sqrt() } else { 0.0 };
        n += 1;
    }
    if n < MIN_SOURCES {
        return None;
    }
    let v = &mut nccs[..n];
    v.sort_unstable_by(|a, b| b.total_cmp(a));
    let keep = n.div_ceil(2).max(MIN_SOURCES);
    Some(v[..keep].iter().sum::<f32>() / keep as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A textured wall at world z = 2 seen by `cam`: its depth and a render of it (the
    /// texture a function of the wall's world x, y, so views agree where the depth is right).
    fn wall(cam: &Camera) -> (Vec<f32>, Vec<f32>) {
        let n = (cam.width * cam.height) as usize;
        let (mut d, mut rgb) = (vec![0f32; n], vec![0f32; 3 * n]);
        for y in 0..cam.height {
            for x in 0..cam.width {
                let ray = cam.to_world(cam.ray_cam(x as f32 + 0.5, y as f32 + 0.5)) - cam.centre();
                let t = (2.0 - cam.centre().z) / ray.z;
                let p = cam.centre() + ray * t;
                let i = (y * cam.width + x) as usize;
                d[i] = cam.to_camera(p).z;
                let g = 0.5 + 0.25 * (61.0 * p.x).sin() * (47.0 * p.y).cos() + 0.15 * (97.0 * (p.x + 0.6 * p.y)).sin();
                rgb[3 * i..3 * i + 3].copy_from_slice(&[g, g, g]);
            }
        }
        (d, rgb)
    }

    /// A 128x96 camera at `(x, 0, 0)` looking at the wall's point `(0, 0, 2)` (converging
    /// views, as the sources are chosen by the angle between optical axes; 0.4 apart in x
    /// is about 11 degrees, where a 2 % depth error is about a pixel of parallax).
    fn cam_at(x: f32) -> Camera {
        let eye = Vec3::new(x, 0.0, 0.0);
        let forward = (Vec3::new(0.0, 0.0, 2.0) - eye).normalize();
        let down = (Vec3::Y - forward * forward.y).normalize();
        let c2w = Mat3::from_cols(down.cross(forward), down, forward);
        Camera::from_cam_to_world(format!("c{x}"), 128, 96, [120.0, 120.0, 64.0, 48.0], c2w, eye)
    }

    #[test]
    fn a_wrong_prior_depth_moves_to_where_the_texture_agrees() {
        let mut f = PhotometricRefiner::new(SweepSpec::default());
        for x in [-0.8, -0.4, 0.4, 0.8] {
            let c = cam_at(x);
            let (d, rgb) = wall(&c);
            let (out, _) = f.refine(&c, &rgb, &d, &[]);
            if x == -0.8 {
                assert_eq!(out, d, "the first view passes unchanged");
            }
        }
        let c = cam_at(0.0);
        let (truth, rgb) = wall(&c);
        // The prior is 2 % too near on the left half, right on the right half.
        let w = c.width as usize;
        let prior: Vec<f32> = truth.iter().enumerate().map(|(i, &d)| if i % w < w / 2 { d * 0.98 } else { d }).collect();
        // Where the render is sure of its depth (expected = median) nothing moves.
        let (sure, st) = f.clone().refine(&c, &rgb, &prior, &prior);
        assert!(sure == prior && st.certain == st.valid && st.refined == 0, "{st:?}");
        // ... but the evidence is measured there too: the right half's prior scores high
        // and is the best hypothesis, the left half's prior scores lower and its best lies
        // about 1 / 0.98 - 1 = +2 % behind it.
        let (same, st_ev, ev) = f.measure(&c, &rgb, &prior, &prior);
        assert_eq!((same, st_ev), (sure, st));
        let inner_px: Vec<usize> =
            (0..prior.len()).filter(|&i| (20..w - 20).contains(&(i % w)) && (20..76).contains(&(i / w)) && (i % w).abs_diff(w / 2) > 8).collect();
        assert!(inner_px.iter().all(|&i| ev.scored[i]), "every textured inner pixel is scored");
        let mean = |f: &dyn Fn(usize) -> f32, left: bool| {
            let v: Vec<f32> = inner_px.iter().filter(|&&i| (i % w < w / 2) == left).map(|&i| f(i)).collect();
            v.iter().sum::<f32>() / v.len() as f32
        };
        let (right_prior, left_prior) = (mean(&|i| ev.at_prior[i], false), mean(&|i| ev.at_prior[i], true));
        assert!(right_prior > 0.9 && left_prior < right_prior - 0.1, "NCC at the prior: right {right_prior}, left {left_prior}");
        assert!(mean(&|i| ev.offset[i], false).abs() < 0.002, "the right half's best is its prior: {}", mean(&|i| ev.offset[i], false));
        assert!((mean(&|i| ev.offset[i], true) - 0.0204).abs() < 0.003, "the left half's best offset: {}", mean(&|i| ev.offset[i], true));
        assert!(inner_px.iter().all(|&i| ev.best[i] >= ev.at_prior[i]));
        // Hazy (the expected depth 5 % nearer): the sweep runs.
        let hazy: Vec<f32> = prior.iter().map(|&d| d * 0.95).collect();
        let (out, stats) = f.refine(&c, &rgb, &prior, &hazy);
        // Away from the image border (patches there may leave the source images).
        let inner = |i: usize| (16..w - 16).contains(&(i % w)) && (16..80).contains(&(i / w));
        let err = |v: &[f32]| {
            let e: Vec<f32> = (0..v.len()).filter(|&i| inner(i)).map(|i| (v[i] - truth[i]).abs() / truth[i]).collect();
            e.iter().sum::<f32>() / e.len() as f32
        };
        assert!(err(&prior) > 0.009, "the test's prior is off");
        // (Patches across the prior's 2 % step fit a slanted plane: a little error stays there.)
        assert!(err(&out) < 0.002, "mean relative error after the sweep: {} (before {}); {stats:?}", err(&out), err(&prior));
        // The wrong left half moves (less its border); the right half's prior is already
        // the best hypothesis.
        assert!(stats.refined > stats.valid / 3, "{stats:?}");
        assert_eq!(f.history_len(), 5);
        // A view looking the same way as every held one has no parallax: no sources.
        let mut one = PhotometricRefiner::new(SweepSpec::default());
        one.refine(&c, &rgb, &truth, &[]);
        let (_, st) = one.refine(&c, &rgb, &prior, &[]);
        assert_eq!(st.refined, 0);
    }

    #[test]
    fn textureless_and_unseen_pixels_keep_their_prior() {
        let mut f = PhotometricRefiner::new(SweepSpec::default());
        let c0 = cam_at(0.0);
        let (d0, _) = wall(&c0);
        let flat = vec![0.5f32; d0.len() * 3];
        f.refine(&c0, &flat, &d0, &[]);
        let c1 = cam_at(0.4);
        let (d1, _) = wall(&c1);
        let prior: Vec<f32> = d1.iter().map(|&d| d * 0.98).collect();
        let (out, stats) = f.refine(&c1, &vec![0.5f32; d1.len() * 3], &prior, &[]);
        assert_eq!(out, prior);
        assert_eq!(stats.textureless, stats.valid);
        // Invalid pixels stay invalid.
        let mut holes = prior.clone();
        holes[100] = 0.0;
        let (_, rgb) = wall(&c1);
        let (out, _) = f.refine(&c1, &rgb, &holes, &[]);
        assert_eq!(out[100], 0.0);
    }
}
