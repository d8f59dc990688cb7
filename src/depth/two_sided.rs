//! Surfaces seen from both sides: the thin-sheet test that decides where the network may
//! move the prior depth (`--model-fuse refined-one-sided`).
//!
//! On a closed solid the Gaussians of a photometric fit sit on and under the surface, and
//! the network's `D*` corrects the median depth for it; on a zero-thickness sheet they sit
//! on both faces of the same surface and the same correction moves the sheet off itself
//! (README, "The network on fitted 3DGS"). Which of the two a pixel sees shows in the
//! views already integrated: a point `X` on a sheet is seen by views on the *other* side of
//! its tangent plane at the depth it has (the sheet itself), while a point on a solid is
//! hidden from them by the solid's far side.
//!
//! A pixel of the current view is *two-sided* when some previous view `j` has its centre
//! behind the pixel's tangent plane (`n . (c_j - X) < -`[`BEHIND_COS`]` |c_j - X|`, `n` the
//! prior's normal, facing the current camera) and its own depth at `X`'s projection
//! (nearest pixel) lies within [`DEPTH_TOLERANCE`] (relative, the multi-view check's) of
//! `X`'s depth in `j`. Causal: only views already seen count. Conventions: OpenCV camera,
//! z-depth, pixel centres at +0.5, world-frame normals.

use super::consistency::{DEPTH_TOLERANCE, pixel_in};
use super::recent::RecentViews;
use crate::camera::Camera;
use glam::Vec3;
use rayon::prelude::*;

/// How far behind the tangent plane a previous camera must be (cosine of the angle between
/// the normal and the direction to the camera, below minus this), so that grazing views
/// of a solid's silhouette do not count.
pub const BEHIND_COS: f32 = 0.2;

/// Memory for the previous views' depths (4 bytes a pixel): the history holds as many
/// views as fit, between [`MIN_VIEWS`] and [`MAX_VIEWS`].
pub const HISTORY_BYTES: usize = 256 << 20;
pub const MIN_VIEWS: usize = 8;
pub const MAX_VIEWS: usize = 64;

/// The previous views' cameras and prior depths.
#[derive(Debug, Clone, Default)]
pub struct TwoSidedTest {
    history: Option<RecentViews<(Camera, Vec<f32>)>>,
}

impl TwoSidedTest {
    pub fn new() -> Self {
        Self::default()
    }

    /// Views held.
    pub fn len(&self) -> usize {
        self.history.as_ref().map_or(0, |h| h.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Forgets every view (a new stream).
    pub fn clear(&mut self) {
        self.history = None;
    }

    /// For every pixel of `depth` (`H x W` z-depth of `cam`, 0 = none) with its world-frame
    /// unit normal in `normals` (`H x W x 3`, zero = unknown: never two-sided): whether a
    /// previous view saw its point from behind (module doc). The history is not changed.
    pub fn two_sided(&self, cam: &Camera, depth: &[f32], normals: &[f32]) -> Vec<bool> {
        let mut out = vec![false; depth.len()];
        let Some(history) = self.history.as_ref() else { return out };
        let w = cam.width as usize;
        if w == 0 || normals.len() != 3 * depth.len() {
            return out;
        }
        out.par_chunks_mut(w).zip(depth.par_chunks(w)).enumerate().for_each(|(y, (row, drow))| {
            for (x, (flag, &d)) in row.iter_mut().zip(drow).enumerate() {
                if !(d > 0.0) || !d.is_finite() {
                    continue;
                }
                let i = 3 * (y * w + x);
                let n = Vec3::new(normals[i], normals[i + 1], normals[i + 2]);
                if !(n.length_squared() > 0.25) {
                    continue;
                }
                let p = cam.to_world(cam.ray_cam(x as f32 + 0.5, y as f32 + 0.5) * d);
                *flag = history.iter().any(|(cj, dj)| seen_from_behind(p, n, cj, dj));
            }
        });
        out
    }

    /// Adds a view's prior depth (`H x W` of `cam`, 0 = none) to the history.
    pub fn remember(&mut self, cam: &Camera, depth: &[f32]) {
        let pixels = depth.len().max(1);
        let history = self.history.get_or_insert_with(|| RecentViews::new((HISTORY_BYTES / (4 * pixels)).clamp(MIN_VIEWS, MAX_VIEWS)));
        history.push((cam.clone(), depth.to_vec()));
    }
}

/// Whether view `cj` (depth `dj`) lies behind the tangent plane of `p` (normal `n`) and saw
/// `p` itself there.
fn seen_from_behind(p: Vec3, n: Vec3, cj: &Camera, dj: &[f32]) -> bool {
    let to_cam = cj.centre() - p;
    let dist = to_cam.length();
    if !(dist > 0.0) || n.dot(to_cam) >= -BEHIND_COS * dist * n.length() {
        return false;
    }
    let Some((q, ui, vi)) = pixel_in(p, cj) else { return false };
    let dz = dj[vi * cj.width as usize + ui];
    dz > 0.0 && (dz - q.z).abs() <= DEPTH_TOLERANCE * q.z
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Mat3;

    /// A camera at `centre` looking at the origin (OpenCV axes), 64x48.
    fn looking_at_origin(centre: Vec3) -> Camera {
        let forward = (-centre).normalize();
        let right = forward.cross(Vec3::Y).normalize();
        let down = forward.cross(right);
        let cam_to_world = Mat3::from_cols(right, down, forward);
        Camera::from_cam_to_world("c".into(), 64, 48, [60.0, 60.0, 32.0, 24.0], cam_to_world, centre)
    }

    /// Depth of the plane z = 0 (a sheet through the origin) seen from `cam`, and its
    /// normals facing the camera; pixels whose ray misses the plane within `half` of the
    /// origin are empty.
    fn sheet(cam: &Camera, half: f32) -> (Vec<f32>, Vec<f32>) {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let (mut d, mut n) = (vec![0f32; w * h], vec![0f32; 3 * w * h]);
        let facing = if cam.centre().z > 0.0 { 1.0 } else { -1.0 };
        for y in 0..h {
            for x in 0..w {
                let ray = cam.to_world(cam.ray_cam(x as f32 + 0.5, y as f32 + 0.5)) - cam.centre();
                let t = -cam.centre().z / ray.z;
                let p = cam.centre() + ray * t;
                if t > 0.0 && p.x.abs() < half && p.y.abs() < half {
                    d[y * w + x] = cam.to_camera(p).z;
                    n[3 * (y * w + x) + 2] = facing;
                }
            }
        }
        (d, n)
    }

    #[test]
    fn a_sheet_seen_from_its_other_side_is_two_sided_a_solid_is_not() {
        let front = looking_at_origin(Vec3::new(0.3, 0.2, 2.0));
        let back = looking_at_origin(Vec3::new(-0.2, 0.1, -2.0));
        let (d_front, n_front) = sheet(&front, 0.6);
        let (d_back, _) = sheet(&back, 0.6);
        let mut test = TwoSidedTest::new();
        // Nothing seen yet: nothing is two-sided.
        assert!(test.two_sided(&front, &d_front, &n_front).iter().all(|&f| !f));
        test.remember(&back, &d_back);
        let flags = test.two_sided(&front, &d_front, &n_front);
        let on_sheet = d_front.iter().filter(|&&d| d > 0.0).count();
        let flagged = flags.iter().filter(|&&f| f).count();
        assert!(on_sheet > 500 && flagged as f32 > 0.9 * on_sheet as f32, "{flagged} of {on_sheet}");
        assert!(flags.iter().zip(&d_front).all(|(&f, &d)| !f || d > 0.0), "an empty pixel flagged");
        // A solid: the back view saw its far face (the plane z = -0.2 from behind), not
        // the front face: no pixel is two-sided.
        let far: Vec<f32> = {
            let shifted = looking_at_origin(Vec3::new(-0.2, 0.1, -2.0));
            let (mut d, _) = sheet(&shifted, 0.6);
            d.iter_mut().filter(|v| **v > 0.0).for_each(|v| *v -= 0.2);
            d
        };
        let mut solid = TwoSidedTest::new();
        solid.remember(&back, &far);
        assert!(solid.two_sided(&front, &d_front, &n_front).iter().all(|&f| !f));
        // A view from the same side never counts, even at the same depth.
        let mut same_side = TwoSidedTest::new();
        let beside = looking_at_origin(Vec3::new(-0.4, 0.0, 2.0));
        same_side.remember(&beside, &sheet(&beside, 0.6).0);
        assert!(same_side.two_sided(&front, &d_front, &n_front).iter().all(|&f| !f));
        // Unknown normals are never two-sided; a wrong-sized normal plane flags nothing.
        assert!(test.two_sided(&front, &d_front, &vec![0.0; n_front.len()]).iter().all(|&f| !f));
        assert!(test.two_sided(&front, &d_front, &n_front[..10]).iter().all(|&f| !f));
        test.clear();
        assert!(test.is_empty());
    }

    #[test]
    fn the_history_fits_its_memory() {
        let cam = looking_at_origin(Vec3::new(0.0, 0.0, 2.0));
        let mut test = TwoSidedTest::new();
        for _ in 0..(MAX_VIEWS + 5) {
            test.remember(&cam, &[0.0; 64 * 48]);
        }
        assert_eq!(test.len(), MAX_VIEWS);
    }
}
