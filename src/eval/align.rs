//! Aligning a ground-truth mesh to a reconstruction that lives in another frame (a COLMAP
//! or nerfstudio frame, another scale), as DTU and Tanks and Temples align before scoring.
//!
//! Two stages, both on area-uniform samples of the ground truth matched to the closest
//! points of the predicted surface:
//! 1. **Coarse** (`--align rigid|similarity`): the principal axes of both surfaces (the
//!    eigenvectors of their sample covariances, faer's self-adjoint eigensolver) give 24
//!    candidate rotations, every proper rotation that maps one set of axes onto the other
//!    (axis order and sign are ambiguous; reflections are never tried, so a mirror-symmetric
//!    shape cannot come out mirrored). Each candidate, with the centroids matched and the
//!    scale from the RMS radii, is refined by point-to-point ICP (Umeyama's closed form,
//!    SVD through faer) and scored by its truncated mean distance both ways; the best ones
//!    are refined further and the winner to convergence. The candidates are matched to the
//!    nearest vertex or sample of the other surface (cheap); without `--icp` the winner is
//!    refined on exact closest points.
//! 2. **Fine** (`--icp`): point-to-plane ICP (the target triangle's plane), linearised per
//!    iteration into a 6x6 (rigid) or 7x7 (similarity) normal system solved with faer,
//!    until the update falls below 1e-10.
//!
//! Both stages are trimmed: a match counts only when its distance is at most 2.5x the
//! median, so a prediction with holes, extra surfaces or noise still aligns.
//!
//! The estimated transform maps the **ground truth into the prediction's frame**, like
//! `eval --gt-transform`: distances and thresholds stay in the prediction's units.

use super::sample_surface;
use super::surface_index::SurfaceIndex;
use crate::error::{Error, Result};
use crate::fusion::Mesh;
use faer::prelude::*;
use glam::{DMat3, DMat4, DQuat, DVec3};
use rayon::prelude::*;

/// Which transform `eval` estimates between the ground truth and the prediction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum AlignMode {
    /// The ground truth is already in the prediction's frame (or `--gt-transform` puts it
    /// there).
    #[default]
    None,
    /// Rotation and translation.
    Rigid,
    /// Rotation, translation and one uniform scale.
    Similarity,
}

/// A similarity transform `x -> scale * rotation * x + translation` (f64).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    /// A proper rotation (determinant +1).
    pub rotation: DMat3,
    pub translation: DVec3,
    /// Uniform scale, > 0.
    pub scale: f64,
}

impl Similarity {
    pub const IDENTITY: Similarity = Similarity { rotation: DMat3::IDENTITY, translation: DVec3::ZERO, scale: 1.0 };

    /// Maps a point.
    pub fn apply(&self, p: DVec3) -> DVec3 {
        self.rotation * p * self.scale + self.translation
    }

    /// `next` after `self`: `x -> next(self(x))`.
    pub fn then(&self, next: &Similarity) -> Similarity {
        let rotation = orthonormalize(next.rotation * self.rotation);
        Similarity { rotation, translation: next.rotation * self.translation * next.scale + next.translation, scale: self.scale * next.scale }
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Similarity {
        let rt = self.rotation.transpose();
        Similarity { rotation: rt, translation: -(rt * self.translation) / self.scale, scale: 1.0 / self.scale }
    }

    /// The 4x4 affine matrix (column vectors).
    pub fn to_mat4(&self) -> DMat4 {
        let m = self.rotation * self.scale;
        DMat4::from_cols(m.x_axis.extend(0.0), m.y_axis.extend(0.0), m.z_axis.extend(0.0), self.translation.extend(1.0))
    }

    /// Rotation angle in radians (of the rotation part).
    pub fn angle(&self) -> f64 {
        ((self.rotation.x_axis.x + self.rotation.y_axis.y + self.rotation.z_axis.z - 1.0) * 0.5).clamp(-1.0, 1.0).acos()
    }
}

/// The nearest rotation to `m` (through a unit quaternion), so products of many small
/// updates stay orthonormal.
fn orthonormalize(m: DMat3) -> DMat3 {
    DMat3::from_quat(DQuat::from_mat3(&m).normalize())
}

fn faer3(f: impl Fn(usize, usize) -> f64) -> faer::Mat<f64> {
    faer::Mat::from_fn(3, 3, f)
}

fn dmat3_from_faer(m: faer::MatRef<'_, f64>) -> DMat3 {
    DMat3::from_cols(DVec3::new(m[(0, 0)], m[(1, 0)], m[(2, 0)]), DVec3::new(m[(0, 1)], m[(1, 1)], m[(2, 1)]), DVec3::new(m[(0, 2)], m[(1, 2)], m[(2, 2)]))
}

/// Umeyama's closed form: the similarity (or, with `with_scale` false, the rigid motion)
/// minimising `sum |dst_i - T(src_i)|^2` over matched points; the rotation comes from the
/// SVD of the cross-covariance (faer) with the reflection case corrected, so it is
/// always proper. `None` for fewer than 3 pairs, mismatched lengths or points that are
/// all the same.
pub fn umeyama(src: &[DVec3], dst: &[DVec3], with_scale: bool) -> Option<Similarity> {
    let n = src.len();
    if n < 3 || dst.len() != n {
        return None;
    }
    let inv = 1.0 / n as f64;
    let mu_s = src.iter().sum::<DVec3>() * inv;
    let mu_d = dst.iter().sum::<DVec3>() * inv;
    let mut cov = [[0f64; 3]; 3]; // (1/n) sum (d - mu_d)(s - mu_s)^T
    let mut var_s = 0.0;
    for (s, d) in src.iter().zip(dst) {
        let (a, b) = (*s - mu_s, *d - mu_d);
        var_s += a.length_squared();
        for (i, row) in cov.iter_mut().enumerate() {
            for (j, c) in row.iter_mut().enumerate() {
                *c += b[i] * a[j];
            }
        }
    }
    var_s *= inv;
    if !(var_s > 0.0) || !var_s.is_finite() {
        return None;
    }
    let svd = faer3(|i, j| cov[i][j] * inv).svd().ok()?;
    let (u, v) = (dmat3_from_faer(svd.U()), dmat3_from_faer(svd.V()));
    let sv = svd.S().column_vector();
    let d = if (u.determinant() * v.determinant()) < 0.0 { -1.0 } else { 1.0 };
    let sign = DMat3::from_diagonal(DVec3::new(1.0, 1.0, d));
    let rotation = orthonormalize(u * sign * v.transpose());
    let scale = if with_scale { (sv[0] + sv[1] + d * sv[2]) / var_s } else { 1.0 };
    if !(scale > 0.0) || !scale.is_finite() {
        return None;
    }
    Some(Similarity { rotation, translation: mu_d - rotation * mu_s * scale, scale })
}

/// The centroid of `points`, the eigenvectors of their covariance as the columns of a
/// rotation (largest eigenvalue first) and the eigenvalues (descending); faer's
/// self-adjoint eigensolver. `None` for fewer than 4 points.
pub fn principal_frame(points: &[DVec3]) -> Option<(DVec3, DMat3, DVec3)> {
    if points.len() < 4 {
        return None;
    }
    let inv = 1.0 / points.len() as f64;
    let mu = points.iter().sum::<DVec3>() * inv;
    let mut cov = [[0f64; 3]; 3];
    for p in points {
        let a = *p - mu;
        for (i, row) in cov.iter_mut().enumerate() {
            for (j, c) in row.iter_mut().enumerate() {
                *c += a[i] * a[j] * inv;
            }
        }
    }
    let evd = faer3(|i, j| cov[i][j]).self_adjoint_eigen(faer::Side::Lower).ok()?;
    let u = dmat3_from_faer(evd.U());
    let s = evd.S().column_vector();
    // faer sorts ascending; reverse to descending.
    let mut axes = DMat3::from_cols(u.z_axis, u.y_axis, u.x_axis);
    if axes.determinant() < 0.0 {
        axes.z_axis = -axes.z_axis;
    }
    Some((mu, axes, DVec3::new(s[2], s[1], s[0])))
}

/// Alignment settings.
#[derive(Debug, Clone, Copy)]
pub struct AlignSettings {
    /// The coarse stage's degrees of freedom; `None` skips it (then `icp` refines from the
    /// identity, rigidly).
    pub mode: AlignMode,
    /// Refine with point-to-plane ICP to convergence.
    pub icp: bool,
    /// Ground-truth samples matched per iteration (and prediction samples indexed).
    pub samples: usize,
    /// Iteration cap of each refinement.
    pub max_iterations: usize,
    pub seed: u64,
}

impl Default for AlignSettings {
    fn default() -> Self {
        AlignSettings { mode: AlignMode::Similarity, icp: true, samples: 20_000, max_iterations: 50, seed: 11 }
    }
}

/// The result: the transform taking the ground truth into the prediction's frame, and how
/// well it fits.
#[derive(Debug, Clone, Copy)]
pub struct Alignment {
    pub transform: Similarity,
    /// Coarse candidates tried (0 without the coarse stage).
    pub candidates: usize,
    /// Iterations of the last refinement that ran.
    pub iterations: usize,
    /// Whether that refinement stopped on a small update (not the iteration cap).
    pub converged: bool,
    /// RMS distance of the inlier matches, prediction units.
    pub rms: f64,
    /// Median distance of all matches.
    pub median: f64,
    /// Share of matches within the trimming distance.
    pub inlier_fraction: f64,
}

/// One ICP match: a transformed source point, its closest target point and the target
/// triangle's normal.
#[derive(Debug, Clone, Copy)]
struct Match {
    p: DVec3,
    q: DVec3,
    n: DVec3,
    d: f64,
}

/// Inlier rule: at most this many times the median match distance.
const TRIM: f64 = 2.5;

/// How a transformed point finds its match on the target.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Lookup {
    /// The exact closest surface point ([`SurfaceIndex::closest`]): the refinement and the
    /// reported fit.
    Exact,
    /// The nearest indexed vertex or sample ([`SurfaceIndex::nearest_point`]): the coarse
    /// stage, a few times cheaper, which only has to reach the right basin.
    NearestPoint,
}

impl Lookup {
    fn find(self, index: &SurfaceIndex, p: DVec3) -> Option<super::surface_index::Closest> {
        match self {
            Lookup::Exact => index.closest(p),
            Lookup::NearestPoint => index.nearest_point(p),
        }
    }
}

fn matches(points: &[DVec3], t: &Similarity, index: &SurfaceIndex, lookup: Lookup) -> Vec<Match> {
    points
        .par_iter()
        .filter_map(|p| {
            let p = t.apply(*p);
            lookup.find(index, p).map(|c| Match { p, q: c.point, n: c.normal, d: c.distance })
        })
        .collect()
}

/// The trimming rule of one stage: a match is kept when its distance is at most
/// `TRIM` x the median or `floor`, whichever is larger. A median rule alone is not enough:
/// on a shape whose sliding direction only a minority of the surface constrains (a slab's
/// end faces) it locks onto the state where the large faces coincide and calls the rest
/// outliers; so the floor starts at a share of the size and anneals (the stages below).
#[derive(Debug, Clone, Copy)]
struct Trim {
    /// Scene units.
    floor: f64,
}

/// Floors of the coarse candidates, of the coarse refinement and of the point-to-plane
/// stages, as shares of the target's RMS radius.
const COARSE_FLOOR: f64 = 0.1;
const COARSE_REFINE_FLOOR: f64 = 0.02;
const FINE_FLOORS: [f64; 3] = [0.02, 0.005, 0.001];

/// Extra coarse starts: each axis candidate turned by this many degrees about each of the
/// target's principal axes, both ways.
const START_TURN: f64 = 35.0;
/// Coarse candidates refined further after the first ranking.
const TOP_CANDIDATES: usize = 5;

fn median_of(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::INFINITY;
    }
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// The trimmed matches and the median distance of all of them.
fn inliers(m: Vec<Match>, trim: Trim) -> (Vec<Match>, f64) {
    let med = median_of(m.iter().map(|x| x.d).collect());
    let cut = (TRIM * med).max(trim.floor);
    (m.into_iter().filter(|x| x.d <= cut).collect(), med)
}

/// One point-to-point step (Umeyama on the trimmed matches). `None` when too few match.
fn point_to_point_step(points: &[DVec3], t: &Similarity, index: &SurfaceIndex, lookup: Lookup, with_scale: bool, trim: Trim) -> Option<Similarity> {
    let (inl, _) = inliers(matches(points, t, index, lookup), trim);
    let (p, q): (Vec<DVec3>, Vec<DVec3>) = inl.iter().map(|m| (m.p, m.q)).unzip();
    umeyama(&p, &q, with_scale).map(|delta| t.then(&delta))
}

/// The step size below which ICP stops (rotation in radians, translation and scale
/// relative to the points' RMS radius).
const CONVERGED: f64 = 1e-10;

/// One point-to-plane Gauss-Newton step. The update is
/// `x -> c + (1 + s) R(w) (x - c) + t` about the matched points' centroid `c`, linearised
/// with lever arms `u = (x - c) / L` (L their RMS radius) so the unknowns
/// `(w, t / L, s)` are of one magnitude; the 6x6 or 7x7 normal system is solved with faer.
/// Returns the new transform and the step's size.
fn point_to_plane_step(points: &[DVec3], t: &Similarity, index: &SurfaceIndex, lookup: Lookup, with_scale: bool, trim: Trim) -> Option<(Similarity, f64)> {
    let (inl, _) = inliers(matches(points, t, index, lookup), trim);
    if inl.len() < 7 {
        return None;
    }
    let c = inl.iter().map(|m| m.p).sum::<DVec3>() / inl.len() as f64;
    let l = (inl.iter().map(|m| (m.p - c).length_squared()).sum::<f64>() / inl.len() as f64).sqrt();
    if !(l > 0.0) {
        return None;
    }
    let k = if with_scale { 7 } else { 6 };
    let mut a = faer::Mat::<f64>::zeros(k, k);
    let mut b = faer::Mat::<f64>::zeros(k, 1);
    for m in &inl {
        let u = (m.p - c) / l;
        let r = m.n.dot(m.p - m.q) / l;
        let w = u.cross(m.n);
        let j = [w.x, w.y, w.z, m.n.x, m.n.y, m.n.z, m.n.dot(u)];
        for i in 0..k {
            b[(i, 0)] -= j[i] * r;
            for jj in 0..k {
                a[(i, jj)] += j[i] * j[jj];
            }
        }
    }
    // A tiny ridge keeps planar or symmetric surfaces (sliding directions) solvable.
    let ridge = 1e-12 * (0..k).map(|i| a[(i, i)]).sum::<f64>().max(1e-300);
    for i in 0..k {
        a[(i, i)] += ridge;
    }
    let x = a.full_piv_lu().solve(&b);
    let w = DVec3::new(x[(0, 0)], x[(1, 0)], x[(2, 0)]);
    let tt = DVec3::new(x[(3, 0)], x[(4, 0)], x[(5, 0)]) * l;
    let s = if with_scale { x[(6, 0)] } else { 0.0 };
    if !(w.is_finite() && tt.is_finite() && s.is_finite()) || s <= -0.5 {
        return None;
    }
    let angle = w.length();
    let rot = if angle > 0.0 { DMat3::from_axis_angle(w / angle, angle) } else { DMat3::IDENTITY };
    let scale = 1.0 + s;
    // x -> c + scale * rot (x - c) + tt
    let delta = Similarity { rotation: rot, translation: c + tt - rot * c * scale, scale };
    Some((t.then(&delta), angle + tt.length() / l + s.abs()))
}

/// Aligns `source` (the ground truth) to `target` (the prediction): the transform that
/// maps the source into the target's frame. Errors name what is missing (a mesh without
/// area, too few samples).
pub fn align(source: &Mesh, target: &Mesh, s: &AlignSettings) -> Result<Alignment> {
    if s.samples < 100 {
        return Err(Error::Config(format!("alignment samples {}: at least 100 are needed", s.samples)));
    }
    let src_samples = sample_surface(source, s.samples, s.seed);
    let src: Vec<DVec3> = src_samples.iter().map(|(p, _)| p.as_dvec3()).collect();
    if src.is_empty() {
        return Err(Error::Config("cannot align: the ground-truth mesh has no surface area".into()));
    }
    let tgt_samples = sample_surface(target, s.samples, s.seed.wrapping_add(1));
    if tgt_samples.is_empty() {
        return Err(Error::Config("cannot align: the predicted mesh has no surface area".into()));
    }
    let index = SurfaceIndex::new(target, &tgt_samples);
    let tgt: Vec<DVec3> = tgt_samples.iter().map(|(p, _)| p.as_dvec3()).collect();
    let with_scale = s.mode == AlignMode::Similarity;
    let radius = principal_frame(&tgt).map_or(0.0, |(_, _, ev)| ev.element_sum().sqrt());
    let mut result = Alignment { transform: Similarity::IDENTITY, candidates: 0, iterations: 0, converged: true, rms: 0.0, median: 0.0, inlier_fraction: 0.0 };

    let clock = std::time::Instant::now();
    if s.mode != AlignMode::None {
        // The coarse winner's refinement: exact matches when it is the result, the cheap
        // ones when point-to-plane ICP follows (it starts from the basin either way).
        let coarse_last = if s.icp { Lookup::NearestPoint } else { Lookup::Exact };
        let (t, candidates, iterations, converged) =
            coarse(&src, &tgt, &index, &SurfaceIndex::new(source, &src_samples), with_scale, s.max_iterations, coarse_last)
                .ok_or_else(|| Error::Config("cannot align: a mesh's samples are degenerate (all on one point)".into()))?;
        result.transform = t;
        result.candidates = candidates;
        result.iterations = iterations;
        result.converged = converged;
        tracing::debug!("coarse alignment: {candidates} candidates, {iterations} refinement iterations, {:.2} s", clock.elapsed().as_secs_f64());
    }
    if s.icp {
        let mut t = result.transform;
        let mut iterations = 0;
        let mut converged = false;
        for share in FINE_FLOORS {
            let trim = Trim { floor: share * radius };
            converged = false;
            for _ in 0..s.max_iterations {
                iterations += 1;
                let Some((next, step)) = point_to_plane_step(&src, &t, &index, Lookup::Exact, with_scale, trim) else { break };
                t = next;
                if step < CONVERGED {
                    converged = true;
                    break;
                }
            }
        }
        result.transform = t;
        result.iterations = iterations;
        result.converged = converged;
        tracing::debug!("point-to-plane ICP: {iterations} iterations, {:.2} s in all", clock.elapsed().as_secs_f64());
    }
    let fine = Trim { floor: FINE_FLOORS[FINE_FLOORS.len() - 1] * radius };
    let m = matches(&src, &result.transform, &index, Lookup::Exact);
    let total = m.len().max(1);
    let (inl, median) = inliers(m, fine);
    result.median = median;
    result.inlier_fraction = inl.len() as f64 / total as f64;
    result.rms = (inl.iter().map(|m| m.d * m.d).sum::<f64>() / inl.len().max(1) as f64).sqrt();
    Ok(result)
}

/// The 24 proper rotations that map the axes of `from` onto the axes of `to` (every
/// axis order and sign with determinant +1).
fn axis_candidates(from: DMat3, to: DMat3) -> Vec<DMat3> {
    const PERMS: [[usize; 3]; 6] = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];
    let mut out = Vec::with_capacity(24);
    for p in PERMS {
        for signs in 0..8u32 {
            let sg = |i: u32| if signs & (1 << i) != 0 { -1.0 } else { 1.0 };
            let cols = [to.col(p[0]) * sg(0), to.col(p[1]) * sg(1), to.col(p[2]) * sg(2)];
            let mapped = DMat3::from_cols(cols[0], cols[1], cols[2]);
            let r = mapped * from.transpose();
            if r.determinant() > 0.0 {
                out.push(r);
            }
        }
    }
    out
}

/// Both-ways truncated mean distance of the pose `t`: source points to the target and
/// target points (mapped back by `t`'s inverse) to the source, each capped at `cap`
/// (target units). Scoring both ways tells a pose that covers only part of the target
/// (a partial prediction seen from the wrong side) from the right one.
fn pose_score(src: &[DVec3], tgt: &[DVec3], t: &Similarity, index: &SurfaceIndex, src_index: &SurfaceIndex, cap: f64) -> f64 {
    let lookup = Lookup::NearestPoint;
    let fwd = matches(src, t, index, lookup);
    let inv = t.inverse();
    let back: Vec<f64> = tgt.par_iter().filter_map(|q| lookup.find(src_index, inv.apply(*q)).map(|c| c.distance * t.scale)).collect();
    let mean = |v: &mut dyn Iterator<Item = f64>, n: usize| v.map(|d| d.min(cap)).sum::<f64>() / n.max(1) as f64;
    0.5 * (mean(&mut fwd.iter().map(|m| m.d), fwd.len()) + mean(&mut back.iter().copied(), back.len()))
}

/// The coarse stage: principal-axes candidates (and each turned by +-35 degrees), each
/// refined by ten point-to-point iterations on 300 points and scored both ways; the
/// `TOP_CANDIDATES` best refined further on 2000 points (twenty point-to-point, then up to
/// thirty point-to-plane iterations) and scored again; all of it matched to the nearest
/// indexed vertex or sample ([`Lookup::NearestPoint`]). The winner is refined on 5000
/// points, matched by `last` (exact when no ICP follows). The coarse stage only has to
/// land in the basin of the right pose (point-to-plane ICP converges from there in a few
/// iterations). Returns the transform, the candidates tried, the iterations of the last
/// refinement and whether it converged.
fn coarse(
    src: &[DVec3],
    tgt: &[DVec3],
    index: &SurfaceIndex,
    src_index: &SurfaceIndex,
    with_scale: bool,
    max_iterations: usize,
    last: Lookup,
) -> Option<(Similarity, usize, usize, bool)> {
    let (mu_s, axes_s, ev_s) = principal_frame(src)?;
    let (mu_t, axes_t, ev_t) = principal_frame(tgt)?;
    let (rs, rt) = (ev_s.element_sum().sqrt(), ev_t.element_sum().sqrt());
    if !(rs > 0.0 && rt > 0.0) {
        return None;
    }
    let scale = if with_scale { rt / rs } else { 1.0 };
    let every = |v: &[DVec3], n: usize| -> Vec<DVec3> { v.iter().step_by((v.len() / n).max(1)).copied().collect() };
    let (sub, sub_t) = (every(src, 300), every(tgt, 300));
    let (mid, mid_t) = (every(src, 2000), every(tgt, 2000));
    let cap = 0.1 * rt;
    let trim = Trim { floor: COARSE_FLOOR * rt };
    // Starts: the 24 axis candidates, and each turned by +-35 degrees about each of the
    // target's principal axes (the axes of a partial surface can be tens of degrees off).
    let mut starts = Vec::with_capacity(24 * 7);
    for r in axis_candidates(axes_s, axes_t) {
        starts.push(r);
        for k in 0..3 {
            for a in [-START_TURN, START_TURN] {
                starts.push(DMat3::from_axis_angle(axes_t.col(k), a.to_radians()) * r);
            }
        }
    }
    let refine = |mut t: Similarity, pts: &[DVec3], n: usize, trim: Trim| -> Option<Similarity> {
        for _ in 0..n {
            t = point_to_point_step(pts, &t, index, Lookup::NearestPoint, with_scale, trim)?;
        }
        Some(t)
    };
    let mut scored: Vec<(f64, Similarity)> = starts
        .iter()
        .filter_map(|r| {
            let t = refine(Similarity { rotation: *r, translation: mu_t - *r * mu_s * scale, scale }, &sub, 10, trim)?;
            let score = pose_score(&sub, &sub_t, &t, index, src_index, cap);
            score.is_finite().then_some((score, t))
        })
        .collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (_, mut t) = scored
        .iter()
        .take(TOP_CANDIDATES)
        .filter_map(|(_, t)| {
            let mut t = refine(*t, &mid, 20, trim)?;
            // Point-to-plane from there: a wider basin than point-to-point, which crawls
            // when the start is tens of degrees off.
            for _ in 0..30 {
                let Some((next, step)) = point_to_plane_step(&mid, &t, index, Lookup::NearestPoint, with_scale, Trim { floor: COARSE_REFINE_FLOOR * rt })
                else {
                    break;
                };
                t = next;
                if step < 1e-9 {
                    break;
                }
            }
            let score = pose_score(&mid, &mid_t, &t, index, src_index, cap);
            score.is_finite().then_some((score, t))
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))?;
    let fine_pts = every(src, 5000);
    let trim = Trim { floor: COARSE_REFINE_FLOOR * rt };
    let mut converged = false;
    let mut iterations = 0;
    for _ in 0..max_iterations {
        iterations += 1;
        let Some(next) = point_to_point_step(&fine_pts, &t, index, last, with_scale, trim) else { break };
        let step = next.rotation.transpose().mul_mat3(&t.rotation);
        let size = Similarity { rotation: step, ..Similarity::IDENTITY }.angle()
            + (next.translation - t.translation).length() / rt
            + (next.scale / t.scale - 1.0).abs();
        t = next;
        if size < 1e-9 {
            converged = true;
            break;
        }
    }
    Some((t, starts.len(), iterations, converged))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A random proper rotation (uniform quaternion).
    pub(crate) fn random_similarity(rng: &mut impl Rng, with_scale: bool) -> Similarity {
        let q = DQuat::from_xyzw(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5).normalize();
        let translation = DVec3::new(rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0));
        let scale = if with_scale { rng.random_range(0.3..3.0) } else { 1.0 };
        Similarity { rotation: DMat3::from_quat(q), translation, scale }
    }

    #[test]
    fn umeyama_recovers_an_exact_similarity() {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        let truth = random_similarity(&mut rng, true);
        let src: Vec<DVec3> = (0..50).map(|_| DVec3::new(rng.random(), rng.random(), rng.random())).collect();
        let dst: Vec<DVec3> = src.iter().map(|p| truth.apply(*p)).collect();
        let t = umeyama(&src, &dst, true).unwrap();
        assert!((t.scale - truth.scale).abs() < 1e-12 * truth.scale);
        assert!(t.rotation.abs_diff_eq(truth.rotation, 1e-12));
        assert!(t.translation.abs_diff_eq(truth.translation, 1e-10));
        // Rigid: scale stays 1 even when the data were scaled.
        assert_eq!(umeyama(&src, &dst, false).unwrap().scale, 1.0);
        assert!(umeyama(&src[..2], &dst[..2], true).is_none());
    }

    #[test]
    fn umeyama_never_returns_a_reflection() {
        let src = [DVec3::X, DVec3::Y, DVec3::Z, DVec3::ZERO, DVec3::ONE];
        let dst: Vec<DVec3> = src.iter().map(|p| DVec3::new(-p.x, p.y, p.z)).collect();
        let t = umeyama(&src, &dst, true).unwrap();
        assert!((t.rotation.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn compose_and_invert() {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(5);
        let (a, b) = (random_similarity(&mut rng, true), random_similarity(&mut rng, true));
        let p = DVec3::new(0.3, -1.0, 2.0);
        assert!(a.then(&b).apply(p).abs_diff_eq(b.apply(a.apply(p)), 1e-12));
        assert!(a.inverse().apply(a.apply(p)).abs_diff_eq(p, 1e-12));
        assert!(a.to_mat4().transform_point3(p).abs_diff_eq(a.apply(p), 1e-12));
    }

    #[test]
    fn principal_frame_orders_axes() {
        let pts: Vec<DVec3> = (0..1000)
            .map(|i| {
                let f = i as f64 / 1000.0 * std::f64::consts::TAU;
                DVec3::new(0.1 * (7.0 * f).sin(), 3.0 * f.cos(), 1.0 * (3.0 * f).sin())
            })
            .collect();
        let (_, axes, ev) = principal_frame(&pts).unwrap();
        assert!(ev.x >= ev.y && ev.y >= ev.z);
        assert!(axes.x_axis.y.abs() > 0.999 && axes.y_axis.z.abs() > 0.999);
        assert!((axes.determinant() - 1.0).abs() < 1e-9);
        assert_eq!(axis_candidates(axes, axes).len(), 24);
    }

    /// An axis-aligned box with outward winding.
    fn cuboid(lo: DVec3, hi: DVec3) -> Mesh {
        let c = |i: usize| {
            glam::Vec3::new(
                if i & 1 != 0 { hi.x } else { lo.x } as f32,
                if i & 2 != 0 { hi.y } else { lo.y } as f32,
                if i & 4 != 0 { hi.z } else { lo.z } as f32,
            )
        };
        let positions = (0..8).map(c).collect();
        let quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        let triangles = quads.iter().flat_map(|q: &[u32; 4]| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
        Mesh { positions, triangles, ..Default::default() }
    }

    fn merged(parts: &[Mesh]) -> Mesh {
        let mut out = Mesh::default();
        for p in parts {
            let base = out.positions.len() as u32;
            out.positions.extend(&p.positions);
            out.triangles.extend(p.triangles.iter().map(|t| t.map(|i| i + base)));
        }
        out
    }

    /// A slab with a bump at one end, centred on the slab's y mid-plane: mirror-symmetric
    /// about that plane, with no rotational symmetry.
    fn bumped_slab() -> Mesh {
        merged(&[cuboid(DVec3::ZERO, DVec3::new(2.0, 1.0, 0.5)), cuboid(DVec3::new(1.6, 0.3, 0.5), DVec3::new(2.0, 0.7, 0.8))])
    }

    fn transformed(m: &Mesh, t: &Similarity) -> Mesh {
        let mut out = m.clone();
        out.transform(|p| t.apply(p.as_dvec3()).as_vec3());
        out
    }

    /// Largest displacement of the mesh's vertices under `t`, relative to its extent.
    fn relative_error(m: &Mesh, t: &Similarity) -> f64 {
        let (lo, hi) = m.bounds();
        let extent = (hi - lo).length() as f64;
        m.positions.iter().map(|p| (t.apply(p.as_dvec3()) - p.as_dvec3()).length()).fold(0.0, f64::max) / extent
    }

    #[test]
    fn exact_copies_align_to_1e6_without_flipping() {
        let shape = bumped_slab();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(21);
        for (k, mode) in [AlignMode::Similarity, AlignMode::Rigid, AlignMode::Similarity].into_iter().enumerate() {
            let truth = random_similarity(&mut rng, mode == AlignMode::Similarity);
            let gt = transformed(&shape, &truth);
            let al = align(&gt, &shape, &AlignSettings { mode, samples: 8000, ..Default::default() }).unwrap();
            // gt -> shape must undo the truth: al.transform after truth is the identity.
            let err = relative_error(&shape, &truth.then(&al.transform));
            assert!(err < 1e-6, "case {k} {mode:?}: relative error {err:e} ({al:?})");
            assert!((al.transform.rotation.determinant() - 1.0).abs() < 1e-9);
            assert!(al.converged && al.inlier_fraction > 0.99, "{al:?}");
        }
    }

    #[test]
    fn icp_alone_refines_a_nearby_start_and_rigid_keeps_scale() {
        let shape = bumped_slab();
        let small = Similarity {
            rotation: DMat3::from_axis_angle(DVec3::new(1.0, 2.0, 0.5).normalize(), 0.08),
            translation: DVec3::new(0.05, -0.03, 0.02),
            scale: 1.0,
        };
        let gt = transformed(&shape, &small);
        let al = align(&gt, &shape, &AlignSettings { mode: AlignMode::None, icp: true, samples: 8000, ..Default::default() }).unwrap();
        assert_eq!(al.candidates, 0);
        assert_eq!(al.transform.scale, 1.0);
        assert!(relative_error(&shape, &small.then(&al.transform)) < 1e-6);
    }

    #[test]
    fn degenerate_inputs_are_errors_not_panics() {
        let shape = bumped_slab();
        let flat = Mesh { positions: vec![glam::Vec3::ZERO; 3], triangles: vec![[0, 1, 2]], ..Default::default() };
        assert!(align(&flat, &shape, &AlignSettings::default()).unwrap_err().to_string().contains("ground-truth mesh has no surface"));
        assert!(align(&shape, &flat, &AlignSettings::default()).unwrap_err().to_string().contains("predicted mesh has no surface"));
        assert!(align(&shape, &shape, &AlignSettings { samples: 10, ..Default::default() }).is_err());
    }
}
