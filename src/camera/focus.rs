//! Where a set of cameras looks: the point their optical axes converge on.

use super::Camera;
use glam::Vec3;

/// The least-squares meeting point of the cameras' optical axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxesFocus {
    /// The point closest to all optical axes in the least-squares sense (scene units).
    pub point: Vec3,
    /// Root-mean-square distance from `point` to the axes.
    pub rms_miss: f32,
    /// Median distance from the camera centres to `point`.
    pub median_distance: f32,
    /// Fraction of cameras with `point` in front of them (positive depth).
    pub in_front: f32,
    /// Cameras used.
    pub cameras: usize,
}

impl AxesFocus {
    /// Whether the cameras look at a common point: it lies in front of at least 80 % of
    /// them and the axes pass within half the median viewing distance of it (an orbit
    /// or a forward-facing capture; a room scanned from inside fails both).
    pub fn converges(&self) -> bool {
        self.cameras >= 2 && self.in_front >= 0.8 && self.rms_miss <= 0.5 * self.median_distance
    }
}

/// Solves `sum_i (I - d_i d_i^T) x = sum_i (I - d_i d_i^T) c_i` (faer LU) for the point
/// `x` nearest to every optical axis (centre `c_i`, unit direction `d_i`), regularised
/// slightly towards the centroid of the centres so parallel axes stay solvable.
/// `None` without cameras.
pub fn optical_axes_focus<'a>(cameras: impl IntoIterator<Item = &'a Camera>) -> Option<AxesFocus> {
    use faer::prelude::*;
    let axes: Vec<(Vec3, Vec3)> = cameras.into_iter().map(|c| (c.centre(), (c.rotation.transpose() * Vec3::Z).normalize())).collect();
    if axes.is_empty() {
        return None;
    }
    let mut a = faer::Mat::<f64>::zeros(3, 3);
    let mut b = faer::Mat::<f64>::zeros(3, 1);
    for (c, d) in &axes {
        for i in 0..3 {
            for j in 0..3 {
                let m = (i == j) as i32 as f64 - (d[i] * d[j]) as f64;
                a[(i, j)] += m;
                b[(i, 0)] += m * c[j] as f64;
            }
        }
    }
    let n = axes.len() as f64;
    let centroid = axes.iter().map(|(c, _)| *c).sum::<Vec3>() / axes.len() as f32;
    for i in 0..3 {
        a[(i, i)] += 1e-6 * n;
        b[(i, 0)] += 1e-6 * n * centroid[i] as f64;
    }
    let x = a.full_piv_lu().solve(&b);
    let p = Vec3::new(x[(0, 0)] as f32, x[(1, 0)] as f32, x[(2, 0)] as f32);
    let point = if p.is_finite() { p } else { centroid };
    let miss2: f32 = axes.iter().map(|(c, d)| (point - *c).reject_from_normalized(*d).length_squared()).sum();
    let mut dist: Vec<f32> = axes.iter().map(|(c, _)| (point - *c).length()).collect();
    dist.sort_by(f32::total_cmp);
    let in_front = axes.iter().filter(|(c, d)| (point - *c).dot(*d) > 0.0).count();
    Some(AxesFocus {
        point,
        rms_miss: (miss2 / axes.len() as f32).sqrt(),
        median_distance: dist[dist.len() / 2],
        in_front: in_front as f32 / axes.len() as f32,
        cameras: axes.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{OrbitSpec, orbit_cameras};

    #[test]
    fn an_orbit_converges_on_its_centre() {
        let (lo, hi) = (Vec3::new(1.0, 2.0, 3.0), Vec3::new(2.0, 3.0, 4.5));
        let cams = orbit_cameras(lo, hi, &OrbitSpec { count: 12, width: 64, height: 48, ..Default::default() });
        let f = optical_axes_focus(&cams).unwrap();
        assert!((f.point - (lo + hi) * 0.5).length() < 1e-3, "{f:?}");
        assert!(f.converges() && f.rms_miss < 1e-3 && f.in_front == 1.0);
    }

    #[test]
    fn cameras_facing_outward_do_not_converge() {
        // A ring of cameras at the origin's side, each looking away from the centre.
        let cams: Vec<Camera> = (0..8)
            .map(|i| {
                let a = i as f32 * std::f32::consts::TAU / 8.0;
                let centre = Vec3::new(0.3 * a.cos(), 0.0, 0.3 * a.sin());
                let forward = centre.normalize();
                let down = Vec3::Y;
                let right = down.cross(forward).normalize();
                let c2w = glam::Mat3::from_cols(right, forward.cross(right), forward);
                Camera::from_cam_to_world(format!("out{i}"), 64, 48, [50.0, 50.0, 32.0, 24.0], c2w, centre)
            })
            .collect();
        let f = optical_axes_focus(&cams).unwrap();
        assert!(!f.converges(), "{f:?}");
        assert!(optical_axes_focus(&[]).is_none());
    }
}
