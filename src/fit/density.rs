//! Adaptive density control (INRIA 3DGS): statistics gathered per step, clone / split by
//! the mean view-space gradient, pruning by opacity and size, opacity reset, and
//! importance pruning to a target count.

use super::adam::Adam;
use crate::render::grad::{GaussianParams, Gradients};
use rand::Rng;

/// Per-Gaussian statistics between two densification steps.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DensityStats {
    /// Sum of `|dL/d mean_ndc|` over the steps where the Gaussian was visible.
    pub grad_accum: Vec<f32>,
    /// Number of such steps.
    pub count: Vec<f32>,
    /// Largest screen radius seen, pixels.
    pub max_radius: Vec<f32>,
}

impl DensityStats {
    pub fn new(n: usize) -> Self {
        DensityStats { grad_accum: vec![0.0; n], count: vec![0.0; n], max_radius: vec![0.0; n] }
    }

    /// Adds one step's gradients from a `width x height` view. The pixel-space gradient is
    /// converted to NDC units (`x W / 2`, `x H / 2`), as the INRIA threshold expects.
    pub fn record(&mut self, g: &Gradients<f32>, width: u32, height: u32) {
        let (sx, sy) = (width as f32 * 0.5, height as f32 * 0.5);
        for i in 0..self.grad_accum.len() {
            if g.radius[i] > 0.0 {
                let [gx, gy] = g.mean2d[i];
                self.grad_accum[i] += ((gx * sx).powi(2) + (gy * sy).powi(2)).sqrt();
                self.count[i] += 1.0;
                self.max_radius[i] = self.max_radius[i].max(g.radius[i]);
            }
        }
    }
}

/// Thresholds of one densification step.
#[derive(Debug, Clone, Copy)]
pub struct DensifyParams {
    /// Mean NDC gradient above which a Gaussian is cloned or split (INRIA 0.0002).
    pub grad_threshold: f32,
    /// Largest scale of a Gaussian that is cloned rather than split, scene units
    /// (`0.01 x extent`).
    pub clone_max_scale: f32,
    /// Opacities below this are pruned (INRIA 0.005).
    pub min_opacity: f32,
    /// Screen radius (pixels) above which a Gaussian is pruned, if set (INRIA 20 after the
    /// first opacity reset).
    pub max_screen_radius: Option<f32>,
    /// World scale above which a Gaussian is pruned, if set (`0.1 x extent`).
    pub max_world_scale: Option<f32>,
    /// Never grow beyond this many Gaussians: the highest-gradient candidates win.
    pub max_count: usize,
}

/// What one densification step did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DensifyReport {
    pub cloned: usize,
    pub split: usize,
    pub pruned: usize,
}

fn max3(v: [f32; 3]) -> f32 {
    v[0].max(v[1]).max(v[2])
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// One INRIA `densify_and_prune` step. The statistics are reset afterwards.
pub fn densify_and_prune(params: &mut GaussianParams<f32>, adam: &mut Adam, stats: &mut DensityStats, p: &DensifyParams, rng: &mut impl Rng) -> DensifyReport {
    let n = params.len();
    let mean_grad: Vec<f32> = (0..n).map(|i| if stats.count[i] > 0.0 { stats.grad_accum[i] / stats.count[i] } else { 0.0 }).collect();
    let mut candidates: Vec<usize> = (0..n).filter(|&i| mean_grad[i] >= p.grad_threshold).collect();
    // Highest gradient first, then index: deterministic.
    candidates.sort_by(|&a, &b| mean_grad[b].total_cmp(&mean_grad[a]).then(a.cmp(&b)));
    let mut budget = p.max_count.saturating_sub(n);
    let mut report = DensifyReport::default();
    let mut split_src = vec![false; n];
    let mut added = GaussianParams::<f32>::zeros(0);
    for &i in &candidates {
        if budget == 0 {
            break;
        }
        let scale = params.log_scales[i].map(f32::exp);
        if max3(scale) <= p.clone_max_scale {
            added.push_from(params, i);
            report.cloned += 1;
        } else {
            // Two samples from the Gaussian, each with scale / 1.6, replacing it.
            let q = params.quats[i];
            let rot = glam::Quat::from_xyzw(q[1], q[2], q[3], q[0]).normalize();
            for _ in 0..2 {
                let local = glam::Vec3::from_array(std::array::from_fn(|a| scale[a] * standard_normal(rng)));
                let m = glam::Vec3::from_array(params.means[i]) + rot * local;
                added.push_from(params, i);
                let last = added.len() - 1;
                added.means[last] = m.to_array();
                added.log_scales[last] = scale.map(|s| (s / 1.6).ln());
            }
            split_src[i] = true;
            report.split += 1;
        }
        budget = budget.saturating_sub(1);
    }
    // Append, then prune (split sources, transparent, too big).
    let k = added.len();
    for j in 0..k {
        params.push_from(&added, j);
    }
    adam.extend_zeros(k);
    split_src.resize(n + k, false);
    let keep: Vec<bool> = (0..n + k)
        .map(|i| {
            let op = sigmoid(params.opacity_logits[i]);
            let big_screen = i < n && p.max_screen_radius.is_some_and(|r| stats.max_radius[i] > r);
            let big_world = p.max_world_scale.is_some_and(|s| max3(params.log_scales[i].map(f32::exp)) > s);
            !(split_src[i] || op < p.min_opacity || big_screen || big_world)
        })
        .collect();
    report.pruned = keep.iter().filter(|&&k| !k).count() - report.split;
    params.retain(&keep);
    adam.retain(&keep);
    *stats = DensityStats::new(params.len());
    report
}

/// Clamps every opacity to at most `max_opacity` and zeroes its Adam moments (INRIA
/// `reset_opacity`).
pub fn reset_opacity(params: &mut GaussianParams<f32>, adam: &mut Adam, max_opacity: f32) {
    let cap = (max_opacity / (1.0 - max_opacity)).ln();
    for (o, (m, v)) in params.opacity_logits.iter_mut().zip(adam.m.opacity_logits.iter_mut().zip(adam.v.opacity_logits.iter_mut())) {
        *o = o.min(cap);
        *m = 0.0;
        *v = 0.0;
    }
}

/// Keeps the `target` Gaussians of highest `importance` (ties by index).
pub fn prune_to_count(params: &mut GaussianParams<f32>, adam: &mut Adam, importance: &[f32], target: usize) -> usize {
    let n = params.len();
    if n <= target {
        return 0;
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| importance[b].total_cmp(&importance[a]).then(a.cmp(&b)));
    let mut keep = vec![false; n];
    for &i in &order[..target] {
        keep[i] = true;
    }
    params.retain(&keep);
    adam.retain(&keep);
    n - target
}

/// A standard normal sample (Box-Muller).
pub fn standard_normal(rng: &mut impl Rng) -> f32 {
    let u1: f32 = rng.random_range(f32::EPSILON..1.0);
    let u2: f32 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn one(scale: f32, opacity_logit: f32) -> GaussianParams<f32> {
        let mut p = GaussianParams::<f32>::zeros(1);
        p.log_scales[0] = [scale.ln(); 3];
        p.quats[0] = [1.0, 0.0, 0.0, 0.0];
        p.opacity_logits[0] = opacity_logit;
        p
    }

    #[test]
    fn small_gaussians_clone_large_split_transparent_prune() {
        let mut p = one(0.001, 2.0);
        p.push_from(&one(0.5, 2.0), 0);
        p.push_from(&one(0.01, -8.0), 0); // opacity 3e-4
        p.push_from(&one(0.001, 2.0), 0); // low gradient: untouched
        let mut adam = Adam::new(4);
        let mut stats = DensityStats::new(4);
        stats.grad_accum = vec![0.001, 0.001, 0.0, 0.00001];
        stats.count = vec![1.0; 4];
        let dp =
            DensifyParams { grad_threshold: 0.0002, clone_max_scale: 0.01, min_opacity: 0.005, max_screen_radius: None, max_world_scale: None, max_count: 100 };
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
        let r = densify_and_prune(&mut p, &mut adam, &mut stats, &dp, &mut rng);
        assert_eq!(r, DensifyReport { cloned: 1, split: 1, pruned: 1 });
        // 4 - split source - pruned + 1 clone + 2 halves = 5
        assert_eq!(p.len(), 5);
        assert_eq!(adam.m.len(), 5);
        let split: Vec<_> = p.log_scales.iter().filter(|s| (s[0].exp() - 0.5 / 1.6).abs() < 1e-5).collect();
        assert_eq!(split.len(), 2);
        assert_eq!(stats.count.len(), 5);
    }

    #[test]
    fn count_cap_and_importance_pruning() {
        let mut p = GaussianParams::<f32>::zeros(0);
        for _ in 0..10 {
            p.push_from(&one(0.001, 2.0), 0);
        }
        let mut adam = Adam::new(10);
        let mut stats = DensityStats::new(10);
        stats.grad_accum = vec![0.01; 10];
        stats.count = vec![1.0; 10];
        let dp =
            DensifyParams { grad_threshold: 0.0002, clone_max_scale: 0.01, min_opacity: 0.005, max_screen_radius: None, max_world_scale: None, max_count: 13 };
        let r = densify_and_prune(&mut p, &mut adam, &mut stats, &dp, &mut rand_pcg::Pcg64Mcg::seed_from_u64(1));
        assert_eq!((r.cloned, p.len()), (3, 13));
        let imp: Vec<f32> = (0..13).map(|i| i as f32).collect();
        p.means.iter_mut().enumerate().for_each(|(i, m)| m[0] = i as f32);
        assert_eq!(prune_to_count(&mut p, &mut adam, &imp, 5), 8);
        assert_eq!(p.means.iter().map(|m| m[0]).collect::<Vec<_>>(), vec![8.0, 9.0, 10.0, 11.0, 12.0]);
    }
}
