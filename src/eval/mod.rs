//! Mesh evaluation: accuracy (prediction to ground truth), completeness (ground truth to
//! prediction), Chamfer (their mean) and F-score at a distance threshold.
//!
//! Both meshes are sampled area-uniformly (seeded, so results are reproducible); each
//! sample's distance to the other mesh is the exact point-to-triangle distance to the
//! best of the triangles owning its nearest samples there (a k-d tree of samples finds
//! the candidates), i.e. a point-to-surface distance without the sampling bias of
//! point-to-point Chamfer.

mod align;
mod error_mesh;
mod surface_index;
mod transform;
mod visibility;

pub use align::{AlignMode, AlignSettings, Alignment, Similarity, align, principal_frame, umeyama};
pub use error_mesh::{ErrorColormap, error_colored};
pub use transform::{MeshTransform, TransformFile, apply_matrix};
pub use visibility::{VISIBILITY_DEPTH_TOLERANCE, depth_buffer, visible_from};

use crate::fusion::Mesh;
use glam::Vec3;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::Serialize;
use surface_index::SurfaceIndex;

/// Evaluation settings.
#[derive(Debug, Clone, Copy)]
pub struct EvalSettings {
    /// Samples drawn on each mesh.
    pub samples: usize,
    /// F-score distance threshold, scene units.
    pub threshold: f32,
    /// RNG seed for sampling.
    pub seed: u64,
}

impl Default for EvalSettings {
    fn default() -> Self {
        EvalSettings { samples: 200_000, threshold: 0.01, seed: 7 }
    }
}

/// The metrics, in scene units.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct EvalReport {
    pub accuracy: f64,
    pub completeness: f64,
    pub chamfer: f64,
    pub precision: f64,
    pub recall: f64,
    pub fscore: f64,
    pub threshold: f32,
    /// Median accuracy and completeness distances.
    pub accuracy_median: f64,
    pub completeness_median: f64,
    pub pred_triangles: usize,
    pub gt_triangles: usize,
    /// Share of the ground-truth samples the cameras saw, when completeness was measured
    /// over the seen part only ([`Distances::measure_seen`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gt_seen_fraction: Option<f64>,
}

/// Area-uniform samples of `mesh` with the triangle each sample lies on.
pub fn sample_surface(mesh: &Mesh, n: usize, seed: u64) -> Vec<(Vec3, u32)> {
    let mut cdf = Vec::with_capacity(mesh.triangles.len());
    let mut acc = 0f64;
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| mesh.positions[i as usize]);
        acc += 0.5 * (b - a).cross(c - a).length() as f64;
        cdf.push(acc);
    }
    if acc <= 0.0 || n == 0 {
        return vec![];
    }
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let r = rng.random::<f64>() * acc;
            let ti = cdf.partition_point(|&c| c < r).min(cdf.len() - 1);
            let [a, b, c] = mesh.triangles[ti].map(|i| mesh.positions[i as usize]);
            let (mut u, mut v): (f32, f32) = (rng.random(), rng.random());
            if u + v > 1.0 {
                u = 1.0 - u;
                v = 1.0 - v;
            }
            (a + (b - a) * u + (c - a) * v, ti as u32)
        })
        .collect()
}

/// Exact distance from `p` to triangle `abc` (Ericson, Real-Time Collision Detection
/// 5.1.5), computed in f64 (the closest point on the triangle, as the surface index computes it).
pub fn point_triangle_distance(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> f32 {
    (p.as_dvec3() - surface_index::closest_point_on_triangle(p.as_dvec3(), a.as_dvec3(), b.as_dvec3(), c.as_dvec3())).length() as f32
}

/// Point-to-surface distances from `queries` to `target` (sampled as `target_samples`).
fn distances(queries: &[(Vec3, u32)], target: &Mesh, target_samples: &[(Vec3, u32)]) -> Vec<f32> {
    let index = SurfaceIndex::new(target, target_samples);
    queries.par_iter().map(|(q, _)| index.distance(*q)).collect()
}

fn mean(v: &[f32]) -> f64 {
    v.iter().map(|&x| x as f64).sum::<f64>() / v.len().max(1) as f64
}

fn median(v: &[f32]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    let mid = s.len() / 2;
    let (_, m, _) = s.select_nth_unstable_by(mid, f32::total_cmp);
    *m as f64
}

/// One F-score threshold's precision, recall and F-score.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct FScore {
    /// Distance threshold, scene units of the prediction.
    pub threshold: f32,
    /// Share of prediction samples within `threshold` of the ground truth.
    pub precision: f64,
    /// Share of ground-truth samples within `threshold` of the prediction.
    pub recall: f64,
    pub fscore: f64,
}

/// The sampled point-to-surface distances both ways, from which every metric follows
/// (several thresholds cost one measurement).
#[derive(Debug, Clone)]
pub struct Distances {
    /// Prediction samples to the ground-truth surface (accuracy side).
    pub accuracy: Vec<f32>,
    /// Ground-truth samples to the predicted surface (completeness side).
    pub completeness: Vec<f32>,
    pub pred_triangles: usize,
    pub gt_triangles: usize,
    /// See [`EvalReport::gt_seen_fraction`].
    pub gt_seen_fraction: Option<f64>,
}

impl Distances {
    /// Samples `samples` points on each mesh (seeded) and measures them to the other one.
    /// Either side is empty when its mesh has no area.
    pub fn measure(pred: &Mesh, gt: &Mesh, samples: usize, seed: u64) -> Self {
        let ps = sample_surface(pred, samples, seed);
        let gs = sample_surface(gt, samples, seed.wrapping_add(1));
        let (accuracy, completeness) = if ps.is_empty() || gs.is_empty() { (vec![], vec![]) } else { (distances(&ps, gt, &gs), distances(&gs, pred, &ps)) };
        Distances { accuracy, completeness, pred_triangles: pred.triangles.len(), gt_triangles: gt.triangles.len(), gt_seen_fraction: None }
    }

    /// Like [`Distances::measure`], but completeness (and recall) count only the
    /// ground-truth samples at least one of `cameras` sees ([`visible_from`]); accuracy is
    /// still the distance to the whole ground-truth surface. Both sides are empty when no
    /// camera sees any of it.
    pub fn measure_seen(pred: &Mesh, gt: &Mesh, samples: usize, seed: u64, cameras: &[crate::camera::Camera]) -> Self {
        let ps = sample_surface(pred, samples, seed);
        let gs = sample_surface(gt, samples, seed.wrapping_add(1));
        let points: Vec<Vec3> = gs.iter().map(|(p, _)| *p).collect();
        let seen = visible_from(gt, &points, cameras);
        let gs_seen: Vec<(Vec3, u32)> = gs.iter().zip(&seen).filter(|(_, s)| **s).map(|(g, _)| *g).collect();
        let fraction = gs_seen.len() as f64 / gs.len().max(1) as f64;
        let (accuracy, completeness) =
            if ps.is_empty() || gs_seen.is_empty() { (vec![], vec![]) } else { (distances(&ps, gt, &gs), distances(&gs_seen, pred, &ps)) };
        Distances { accuracy, completeness, pred_triangles: pred.triangles.len(), gt_triangles: gt.triangles.len(), gt_seen_fraction: Some(fraction) }
    }

    /// Precision, recall and F-score at `threshold` (all 0 when a side is empty).
    pub fn fscore(&self, threshold: f32) -> FScore {
        if self.accuracy.is_empty() || self.completeness.is_empty() {
            return FScore { threshold, precision: 0.0, recall: 0.0, fscore: 0.0 };
        }
        let within = |v: &[f32]| v.iter().filter(|&&d| d < threshold).count() as f64 / v.len() as f64;
        let (precision, recall) = (within(&self.accuracy), within(&self.completeness));
        let fscore = if precision + recall > 0.0 { 2.0 * precision * recall / (precision + recall) } else { 0.0 };
        FScore { threshold, precision, recall, fscore }
    }

    /// The report at `threshold`; distances are infinite when a side is empty.
    pub fn report(&self, threshold: f32) -> EvalReport {
        let f = self.fscore(threshold);
        let empty = self.accuracy.is_empty() || self.completeness.is_empty();
        let inf_or = |x: f64| if empty { f64::INFINITY } else { x };
        let (a, c) = (mean(&self.accuracy), mean(&self.completeness));
        EvalReport {
            accuracy: inf_or(a),
            completeness: inf_or(c),
            chamfer: inf_or(0.5 * (a + c)),
            precision: f.precision,
            recall: f.recall,
            fscore: f.fscore,
            threshold,
            accuracy_median: inf_or(median(&self.accuracy)),
            completeness_median: inf_or(median(&self.completeness)),
            pred_triangles: self.pred_triangles,
            gt_triangles: self.gt_triangles,
            gt_seen_fraction: self.gt_seen_fraction,
        }
    }
}

/// Compares `pred` against `gt`.
pub fn evaluate(pred: &Mesh, gt: &Mesh, s: &EvalSettings) -> EvalReport {
    Distances::measure(pred, gt, s.samples, s.seed).report(s.threshold)
}

/// Distance from every vertex of `mesh` to the surface of `other` (exact to the nearest
/// candidate triangle; `other` is indexed with `samples` seeded samples of its surface).
/// `f32::MAX` everywhere when `other` has no triangles.
pub fn vertex_distances(mesh: &Mesh, other: &Mesh, samples: usize, seed: u64) -> Vec<f32> {
    let os = sample_surface(other, samples, seed);
    let index = SurfaceIndex::new(other, &os);
    mesh.positions.par_iter().map(|p| index.distance(*p)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quad(z: f32) -> Mesh {
        Mesh {
            positions: vec![Vec3::new(0.0, 0.0, z), Vec3::new(1.0, 0.0, z), Vec3::new(1.0, 1.0, z), Vec3::new(0.0, 1.0, z)],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            ..Default::default()
        }
    }

    #[test]
    fn identical_meshes_score_perfectly() {
        let r = evaluate(&quad(0.0), &quad(0.0), &EvalSettings { samples: 5000, ..Default::default() });
        assert!(r.chamfer < 1e-6, "{r:?}");
        assert_eq!(r.fscore, 1.0);
    }

    #[test]
    fn offset_plane_measures_the_offset() {
        let r = evaluate(&quad(0.02), &quad(0.0), &EvalSettings { samples: 5000, threshold: 0.01, seed: 1 });
        assert!((r.accuracy - 0.02).abs() < 1e-4 && (r.completeness - 0.02).abs() < 1e-4, "{r:?}");
        assert_eq!(r.fscore, 0.0);
    }

    #[test]
    fn completeness_over_the_seen_part_ignores_what_no_camera_saw() {
        // Ground truth: two parallel quads; the prediction has only the upper one, and the
        // only camera looks down on it (the lower quad is hidden behind the upper).
        let mut gt = quad(0.0);
        let low = quad(1.0);
        gt.triangles.extend(low.triangles.iter().map(|t| t.map(|i| i + 4)));
        gt.positions.extend(low.positions);
        let centre = Vec3::new(0.5, 0.5, -2.0);
        let cam = crate::camera::Camera::from_cam_to_world("c".into(), 64, 64, [40.0, 40.0, 32.0, 32.0], glam::Mat3::IDENTITY, centre);
        let full = Distances::measure(&quad(0.0), &gt, 4000, 3).report(0.01);
        let seen = Distances::measure_seen(&quad(0.0), &gt, 4000, 3, &[cam]).report(0.01);
        assert!((full.recall - 0.5).abs() < 0.05 && full.completeness > 0.4, "{full:?}");
        assert!(seen.recall > 0.999 && seen.completeness < 1e-4, "{seen:?}");
        assert!((seen.gt_seen_fraction.unwrap() - 0.5).abs() < 0.05);
        assert_eq!(seen.accuracy, full.accuracy, "accuracy is against the whole ground truth");
    }

    #[test]
    fn point_triangle_distance_regions() {
        let (a, b, c) = (Vec3::ZERO, Vec3::X, Vec3::Y);
        assert!((point_triangle_distance(Vec3::new(0.2, 0.2, 0.5), a, b, c) - 0.5).abs() < 1e-6);
        assert!((point_triangle_distance(Vec3::new(-1.0, 0.0, 0.0), a, b, c) - 1.0).abs() < 1e-6);
        assert!((point_triangle_distance(Vec3::new(1.0, 1.0, 0.0), a, b, c) - 0.5f32.sqrt()).abs() < 1e-6);
    }
}

/// The axis-aligned bounds of `mesh` grown by `margin x` its longest side on every side
/// (DTU-style evaluation masks: score only the region around the object).
pub fn padded_bounds(mesh: &Mesh, margin: f32) -> (glam::Vec3, glam::Vec3) {
    let (mut lo, mut hi) = (glam::Vec3::splat(f32::INFINITY), glam::Vec3::splat(f32::NEG_INFINITY));
    for p in &mesh.positions {
        lo = lo.min(*p);
        hi = hi.max(*p);
    }
    let pad = (hi - lo).max_element().max(0.0) * margin;
    (lo - glam::Vec3::splat(pad), hi + glam::Vec3::splat(pad))
}

/// The triangles of `mesh` whose centroid lies in `[lo, hi]` (vertices re-indexed,
/// unused ones dropped).
pub fn crop_to_box(mesh: &Mesh, lo: glam::Vec3, hi: glam::Vec3) -> Mesh {
    let mut remap = vec![u32::MAX; mesh.positions.len()];
    let mut out = Mesh::default();
    for t in &mesh.triangles {
        let c = (mesh.positions[t[0] as usize] + mesh.positions[t[1] as usize] + mesh.positions[t[2] as usize]) / 3.0;
        if !(c.cmpge(lo).all() && c.cmple(hi).all()) {
            continue;
        }
        let tri = t.map(|i| {
            let i = i as usize;
            if remap[i] == u32::MAX {
                remap[i] = out.positions.len() as u32;
                out.positions.push(mesh.positions[i]);
                if let Some(n) = mesh.normals.get(i) {
                    out.normals.push(*n);
                }
                if let Some(c) = mesh.colors.get(i) {
                    out.colors.push(*c);
                }
            }
            remap[i]
        });
        out.triangles.push(tri);
    }
    if out.normals.len() != out.positions.len() {
        out.normals.clear();
    }
    if out.colors.len() != out.positions.len() {
        out.colors.clear();
    }
    out
}

#[cfg(test)]
mod crop_tests {
    use super::*;

    #[test]
    fn cropping_keeps_triangles_inside_the_padded_box() {
        let mut m = Mesh::default();
        for x in 0..4 {
            let b = m.positions.len() as u32;
            let o = glam::Vec3::new(x as f32, 0.0, 0.0);
            m.positions.extend([o, o + glam::Vec3::new(0.5, 0.0, 0.0), o + glam::Vec3::new(0.0, 0.5, 0.0)]);
            m.triangles.push([b, b + 1, b + 2]);
        }
        let gt = Mesh { positions: vec![glam::Vec3::ZERO, glam::Vec3::new(1.0, 0.5, 0.0)], ..Default::default() };
        let (lo, hi) = padded_bounds(&gt, 0.1);
        let c = crop_to_box(&m, lo, hi);
        assert_eq!(c.triangles.len(), 1);
        assert_eq!(c.positions.len(), 3);
        let (lo, hi) = padded_bounds(&gt, 1.5);
        assert_eq!(crop_to_box(&m, lo, hi).triangles.len(), 3);
    }
}
