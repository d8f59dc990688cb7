//! Multi-view geometric consistency (the non-learned baseline for refined depth): a pixel
//! of the current view's depth survives if enough of the previous views agree with it,
//! as MVS fusion and PGSR-style checks do, causally (only views already seen).
//!
//! Agreement with a previous view `j`: the pixel's 3-D point `X` projects into `j` at
//! `(u, v)` with depth `z_j`; `j`'s own depth there, `D_j(u, v)` (nearest pixel), lifted back
//! to 3-D and projected into the current view, lands within [`REPROJECTION_PX`] pixels of
//! the starting pixel, and `|z_j - D_j(u, v)| <= DEPTH_TOLERANCE x z_j`.
//!
//! A pixel without enough agreeing views is dropped, unless [`Unseen::Keep`] and no
//! previous view could have seen its point: in every previous view the point is outside
//! the image, behind the camera, or more than [`UNSEEN_MARGIN`] (relative) behind the
//! surface that view saw there (occluded). A view that saw nothing there, or a surface at
//! or behind the point, had its chance (it looked through the point or at it); a point in
//! front of every view's surface is a floater and still needs its confirmations.

use super::recent::RecentViews;
use crate::camera::Camera;
use glam::Vec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Forward-backward reprojection error allowed, pixels.
pub const REPROJECTION_PX: f32 = 1.0;
/// Relative depth disagreement allowed.
pub const DEPTH_TOLERANCE: f32 = 0.01;
/// How many more agreeing views the alternative depth hypothesis needs than the primary
/// to replace it at a pixel ([`ConsistencyFilter::filter_choosing`]). With 1 (any
/// majority) the centre depth replaced enough exact plane depths on the mesh-to-splat
/// bunny to make its Chamfer 1.8x worse; with 2 it is 6 % worse, with 3 unchanged
/// (README, "Which Gaussian depth").
pub const ALTERNATIVE_MARGIN: u16 = 2;

/// How far (relative to its depth in that view) a point must lie behind a previous view's
/// surface to count as hidden from that view under [`Unseen::Keep`]. Chosen on the fitted
/// training and validation scenes (0.02 / 0.05 / 0.1: README, "The network on fitted
/// 3DGS"); closer than this is the same surface's noise, not an occlusion.
pub const UNSEEN_MARGIN: f32 = 0.05;

/// What the check does with a pixel that lacks confirmations because no previous view
/// could see its point (surface seen for the first time, an underside).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Unseen {
    /// Dropped like any unconfirmed pixel (until later views confirm the surface).
    Drop,
    /// Kept: only pixels some previous view could have confirmed need confirmations
    /// (the default of `--depth consistent`; the network's check drops them).
    #[default]
    Keep,
}

/// The recent views' cameras and depths, and the filter over them.
#[derive(Debug, Clone)]
pub struct ConsistencyFilter {
    /// Agreeing views needed to keep a pixel (fewer while fewer views have been seen).
    pub min_agree: usize,
    /// What happens to pixels no previous view could see.
    pub unseen: Unseen,
    /// The previous views' cameras and (unfiltered or chosen) depths.
    history: RecentViews<(Camera, Vec<f32>)>,
}

impl ConsistencyFilter {
    /// The plain check (unseen pixels dropped; [`Self::with_unseen`] changes it).
    pub fn new(previous: usize, min_agree: usize) -> Self {
        ConsistencyFilter { min_agree: min_agree.max(1), unseen: Unseen::Drop, history: RecentViews::new(previous) }
    }

    /// The same filter with `unseen` pixels handled so.
    pub fn with_unseen(mut self, unseen: Unseen) -> Self {
        self.unseen = unseen;
        self
    }

    /// The previous views held (oldest dropped first beyond `previous`).
    pub fn history(&self) -> &RecentViews<(Camera, Vec<f32>)> {
        &self.history
    }

    /// Forgets every previous view (a new scene version with `--scene-update reset`).
    pub fn clear(&mut self) {
        self.history.clear();
    }

    /// Filters `depth` (`H x W`, camera z, 0 = invalid) of `cam` against the previous views,
    /// then remembers the unfiltered depth for the views that follow. A pixel needs
    /// `min(min_agree, views held)` agreeing views; the first view passes unchanged.
    pub fn filter(&mut self, cam: &Camera, depth: &[f32]) -> Vec<f32> {
        let need = self.min_agree.min(self.history.len());
        let out = if need == 0 {
            depth.to_vec()
        } else {
            let agree = self.agreement(cam, depth);
            let unseen = self.unseen_pixels(cam, depth);
            depth.iter().zip(&agree).zip(&unseen).map(|((&d, &a), &u)| if (a as usize) < need && !u { 0.0 } else { d }).collect()
        };
        self.remember(cam, depth);
        out
    }

    /// Like [`Self::filter`] with two depth hypotheses per pixel (`primary` and
    /// `alternative`, both `H x W` of `cam`, e.g. the plane and the centre median depth):
    /// each pixel takes the alternative where at least [`ALTERNATIVE_MARGIN`] more
    /// previous views agree with it than with the primary (the primary elsewhere and in
    /// the first view), then needs `min(min_agree, views held)` agreeing views
    /// like [`Self::filter`]. The chosen map (before the agreement threshold) is
    /// remembered for the views that follow.
    pub fn filter_choosing(&mut self, cam: &Camera, primary: &[f32], alternative: &[f32]) -> Vec<f32> {
        if self.history.is_empty() || alternative.len() != primary.len() {
            return self.filter(cam, primary);
        }
        let need = self.min_agree.min(self.history.len());
        let (a0, a1) = (self.agreement(cam, primary), self.agreement(cam, alternative));
        let (chosen, agree): (Vec<f32>, Vec<u16>) =
            (0..primary.len()).map(|i| if a1[i] >= a0[i] + ALTERNATIVE_MARGIN { (alternative[i], a1[i]) } else { (primary[i], a0[i]) }).unzip();
        // Whether the previous views could see the point is asked of the depth chosen.
        let unseen = self.unseen_pixels(cam, &chosen);
        let out = chosen.iter().zip(&agree).zip(&unseen).map(|((&d, &a), &u)| if (a as usize) < need && !u { 0.0 } else { d }).collect();
        self.remember(cam, &chosen);
        out
    }

    /// For every pixel of `depth` (`H x W`, camera z, 0 = invalid) of `cam`: how many of the
    /// previous views held agree with it (0 where the depth is invalid). The history is
    /// not changed.
    pub fn agreement(&self, cam: &Camera, depth: &[f32]) -> Vec<u16> {
        let w = cam.width as usize;
        let history = &self.history;
        let mut out = vec![0u16; depth.len()];
        out.par_chunks_mut(w).zip(depth.par_chunks(w)).enumerate().for_each(|(y, (row, drow))| {
            for (x, (a, &d)) in row.iter_mut().zip(drow).enumerate() {
                if d <= 0.0 {
                    continue;
                }
                let (u0, v0) = (x as f32 + 0.5, y as f32 + 0.5);
                let p = cam.to_world(cam.ray_cam(u0, v0) * d);
                *a = history.iter().filter(|(cj, dj)| agrees(cam, u0, v0, p, cj, dj)).count() as u16;
            }
        });
        out
    }

    /// For every pixel of `depth` (`H x W`, camera z, 0 = invalid) of `cam`: whether it is
    /// kept without confirmations under [`Self::unseen`] (always `false` with
    /// [`Unseen::Drop`]; see the module doc for "could not be seen").
    pub fn unseen_pixels(&self, cam: &Camera, depth: &[f32]) -> Vec<bool> {
        let mut out = vec![false; depth.len()];
        if self.unseen == Unseen::Drop {
            return out;
        }
        let w = cam.width as usize;
        let history = &self.history;
        out.par_chunks_mut(w).zip(depth.par_chunks(w)).enumerate().for_each(|(y, (row, drow))| {
            for (x, (u, &d)) in row.iter_mut().zip(drow).enumerate() {
                if d > 0.0 {
                    let p = cam.to_world(cam.ray_cam(x as f32 + 0.5, y as f32 + 0.5) * d);
                    *u = history.iter().all(|(cj, dj)| hidden_from(p, cj, dj));
                }
            }
        });
        out
    }

    /// Adds a view (its unfiltered depth) to the history, dropping the oldest beyond
    /// `previous`.
    pub fn remember(&mut self, cam: &Camera, depth: &[f32]) {
        self.history.push((cam.clone(), depth.to_vec()));
    }
}

/// Where world point `p` falls in view `cj`: its camera-frame position (z > 0) and the
/// pixel `(x, y)` it lands in; `None` behind the camera or outside the image.
pub(crate) fn pixel_in(p: Vec3, cj: &Camera) -> Option<(Vec3, usize, usize)> {
    let q = cj.to_camera(p);
    if q.z <= 1e-6 {
        return None;
    }
    let u = cj.fx * q.x / q.z + cj.cx;
    let v = cj.fy * q.y / q.z + cj.cy;
    (u >= 0.0 && v >= 0.0 && u < cj.width as f32 && v < cj.height as f32).then_some((q, u as usize, v as usize))
}

/// Whether view `cj` with depth `dj` could not have seen world point `p`: behind its
/// camera, outside its image, or more than [`UNSEEN_MARGIN`] behind its surface there.
fn hidden_from(p: Vec3, cj: &Camera, dj: &[f32]) -> bool {
    let Some((q, ui, vi)) = pixel_in(p, cj) else { return true };
    let dz = dj[vi * cj.width as usize + ui];
    dz > 0.0 && dz < q.z * (1.0 - UNSEEN_MARGIN)
}

/// Whether view `cj` with depth `dj` confirms world point `p` seen at pixel `(u0, v0)` of `cam`.
fn agrees(cam: &Camera, u0: f32, v0: f32, p: Vec3, cj: &Camera, dj: &[f32]) -> bool {
    let Some((q, ui, vi)) = pixel_in(p, cj) else { return false };
    let dz = dj[vi * cj.width as usize + ui];
    if dz <= 0.0 || (dz - q.z).abs() > DEPTH_TOLERANCE * q.z {
        return false;
    }
    // Back from j's own surface point into the current view.
    let pj = cj.to_world(cj.ray_cam(ui as f32 + 0.5, vi as f32 + 0.5) * dz);
    let r = cam.to_camera(pj);
    if r.z <= 1e-6 {
        return false;
    }
    let du = cam.fx * r.x / r.z + cam.cx - u0;
    let dv = cam.fy * r.y / r.z + cam.cy - v0;
    du * du + dv * dv <= REPROJECTION_PX * REPROJECTION_PX
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Mat3;

    /// Depth of the plane z = 0 seen from a camera at `centre` looking down +z... (a
    /// fronto-parallel wall at world z = 2).
    fn wall(cam: &Camera) -> Vec<f32> {
        let mut d = vec![0f32; (cam.width * cam.height) as usize];
        for y in 0..cam.height {
            for x in 0..cam.width {
                let ray = cam.to_world(cam.ray_cam(x as f32 + 0.5, y as f32 + 0.5)) - cam.centre();
                let t = (2.0 - cam.centre().z) / ray.z;
                let p = cam.centre() + ray * t;
                d[(y * cam.width + x) as usize] = cam.to_camera(p).z;
            }
        }
        d
    }

    fn cam_at(centre: Vec3) -> Camera {
        Camera::from_cam_to_world(format!("c{}", centre.x), 40, 30, [40.0, 40.0, 20.0, 15.0], Mat3::IDENTITY, centre)
    }

    #[test]
    fn each_pixel_takes_the_hypothesis_the_previous_views_confirm() {
        let cams: Vec<Camera> = (0..4).map(|i| cam_at(Vec3::new(0.05 * i as f32, 0.0, 0.0))).collect();
        let mut f = ConsistencyFilter::new(8, 2);
        for c in &cams[..3] {
            f.remember(c, &wall(c));
        }
        let c = &cams[3];
        let truth = wall(c);
        let n = truth.len();
        // The primary hypothesis is right on the left half and 5 % off on the right half;
        // the alternative the other way round.
        let w = c.width as usize;
        let off = |right: bool| truth.iter().enumerate().map(|(i, &d)| if ((i % w) >= w / 2) == right { d * 1.05 } else { d }).collect::<Vec<f32>>();
        let (primary, alternative) = (off(true), off(false));
        let out = f.filter_choosing(c, &primary, &alternative);
        let right_kept = (0..n).filter(|&i| out[i] > 0.0 && (out[i] - truth[i]).abs() < 1e-4 * truth[i]).count();
        assert!(right_kept > n * 8 / 10, "{right_kept} of {n} pixels kept at the true depth");
        assert!(out.iter().zip(&truth).all(|(&o, &t)| o == 0.0 || (o - t).abs() < 1e-4 * t), "a wrong hypothesis was kept");
        // The map remembered is the chosen one: a fifth view sees the true wall confirmed.
        let c5 = cam_at(Vec3::new(0.25, 0.0, 0.0));
        let agree = f.agreement(&c5, &wall(&c5));
        let confirmed = agree.iter().filter(|&&a| a >= 4).count();
        assert!(confirmed > n * 7 / 10, "{confirmed} of {n} pixels confirmed by all 4 views (the chosen map included)");
    }

    #[test]
    fn consistent_surfaces_pass_and_a_floater_is_dropped() {
        let cam = |x: f32| Camera::from_cam_to_world(format!("c{x}"), 40, 30, [40.0, 40.0, 20.0, 15.0], Mat3::IDENTITY, Vec3::new(x, 0.0, 0.0));
        let mut f = ConsistencyFilter::new(4, 2);
        let c0 = cam(0.0);
        let first = f.filter(&c0, &wall(&c0));
        assert!(first.iter().all(|&d| d > 0.0), "the first view passes unchanged");
        let c1 = cam(0.1);
        let d1 = f.filter(&c1, &wall(&c1));
        let kept = d1.iter().filter(|&&d| d > 0.0).count();
        assert!(kept > 1000, "a consistent wall is kept ({kept} of 1200)");
        // A third view with a floater patch at half the depth.
        let c2 = cam(0.2);
        let mut d2 = wall(&c2);
        for y in 10..20 {
            for x in 10..20 {
                d2[y * 40 + x] *= 0.5;
            }
        }
        let out = f.filter(&c2, &d2);
        assert!((10..20).all(|y| (10..20).all(|x| out[y * 40 + x] == 0.0)), "the floater is dropped");
        assert!(out.iter().filter(|&&d| d > 0.0).count() > 900);
        assert_eq!(f.history().len(), 3);
    }

    #[test]
    fn kept_unseen_pixels_are_those_hidden_behind_every_previous_surface() {
        let cam = |x: f32| Camera::from_cam_to_world(format!("c{x}"), 40, 30, [40.0, 40.0, 20.0, 15.0], Mat3::IDENTITY, Vec3::new(x, 0.0, 0.0));
        // Three patches in the third view: a floater at half the depth (in front of what
        // the previous views saw), a surface 50 % behind the wall (hidden from them) and
        // one 2 % behind it (within UNSEEN_MARGIN: the same surface's noise).
        let patch = |d: &mut [f32], x0: usize, k: f32| {
            for y in 10..20 {
                for x in x0..x0 + 6 {
                    d[y * 40 + x] *= k;
                }
            }
        };
        let c2 = cam(0.2);
        let mut d2 = wall(&c2);
        patch(&mut d2, 6, 0.5);
        patch(&mut d2, 16, 1.5);
        patch(&mut d2, 26, 1.02);
        let run = |unseen: Unseen| {
            let mut f = ConsistencyFilter::new(4, 2).with_unseen(unseen);
            for c in [cam(0.0), cam(0.1)] {
                f.filter(&c, &wall(&c));
            }
            f.filter(&c2, &d2)
        };
        let (keep, drop) = (run(Unseen::Keep), run(Unseen::Drop));
        let all = |out: &[f32], x0: usize, kept: bool| (10..20).all(|y| (x0..x0 + 6).all(|x| (out[y * 40 + x] > 0.0) == kept));
        assert!(all(&keep, 6, false) && all(&drop, 6, false), "the floater is dropped either way");
        assert!(all(&keep, 16, true), "the hidden surface is kept under Keep");
        assert!(all(&drop, 16, false), "and dropped under Drop");
        assert!(all(&keep, 26, false) && all(&drop, 26, false), "a surface 2 % off is no occlusion: dropped");
        // Every pixel Drop keeps, Keep keeps too; Keep adds the wall's strip at the right
        // border, outside the previous views' images (seen for the first time).
        assert!(drop.iter().zip(&keep).all(|(&d, &k)| d == 0.0 || k == d));
        let extra: Vec<usize> = (0..keep.len()).filter(|&i| keep[i] > 0.0 && drop[i] == 0.0 && !(10..20).contains(&(i / 40))).collect();
        assert!(!extra.is_empty() && extra.iter().all(|&i| i % 40 >= 36), "extra wall pixels only at the right border: {extra:?}");
    }
}
