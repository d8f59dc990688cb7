//! Initial Gaussians for fitting: COLMAP `points3D`, random points in the cameras'
//! frusta coloured by the pixels they project to, or an existing scene.
//!
//! Like the INRIA trainer, each point becomes an isotropic Gaussian whose scale is the
//! RMS distance to its three nearest neighbours, opacity 0.1, identity rotation and the
//! point's colour as the SH DC term.

use super::dataset::FitView;
use crate::error::{Error, Result};
use crate::render::grad::{GaussianParams, SH_STORED};
use crate::scene::sh::rgb_to_dc;
use glam::Vec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::{Rng, SeedableRng};
use std::path::Path;

/// A coloured point.
#[derive(Debug, Clone, Copy)]
pub struct InitPoint {
    pub position: Vec3,
    /// RGB in `[0, 1]`.
    pub color: [f32; 3],
}

/// Isotropic Gaussians at `points` (see the module doc).
pub fn gaussians_from_points(points: &[InitPoint]) -> GaussianParams<f32> {
    let pts: Vec<[f32; 3]> = points.iter().map(|p| p.position.to_array()).collect();
    let tree = ImmutableKdTree::<f32, 3>::new_from_slice(&pts);
    let k = 4.min(points.len()).max(1);
    let mut out = GaussianParams::<f32>::zeros(0);
    let logit = (0.1f32 / 0.9).ln();
    for p in points {
        let nn = tree.nearest_n::<SquaredEuclidean>(&p.position.to_array(), std::num::NonZero::new(k).unwrap());
        // The first neighbour is the point itself.
        let d2: Vec<f32> = nn.iter().map(|n| n.distance).filter(|&d| d > 0.0).take(3).collect();
        let mean_d2 = if d2.is_empty() { 1e-4 } else { d2.iter().sum::<f32>() / d2.len() as f32 };
        let s = mean_d2.max(1e-7).sqrt().ln();
        out.means.push(p.position.to_array());
        out.log_scales.push([s; 3]);
        out.quats.push([1.0, 0.0, 0.0, 0.0]);
        out.opacity_logits.push(logit);
        let mut sh = [[0f32; 3]; SH_STORED];
        sh[0] = p.color.map(rgb_to_dc);
        out.sh.extend_from_slice(&sh);
    }
    out
}

/// Caps every Gaussian's scale at `max` (scene units). Random points in a large volume
/// have large nearest-neighbour distances: capped, the first iterations render small
/// Gaussians (fast) and density control grows them where the images need it.
pub fn cap_scales(params: &mut GaussianParams<f32>, max: f32) {
    let cap = max.max(1e-12).ln();
    for s in &mut params.log_scales {
        for v in s.iter_mut() {
            *v = v.min(cap);
        }
    }
}

/// The point the cameras look at (least-squares closest point to every optical axis) and
/// the largest camera distance from it.
pub fn camera_focus(views: &[FitView]) -> (Vec3, f32) {
    let focus = crate::camera::optical_axes_focus(views.iter().map(|v| &v.camera)).map_or(Vec3::ZERO, |f| f.point);
    let radius = views.iter().map(|v| (v.camera.centre() - focus).length()).fold(0f32, f32::max);
    (focus, radius.max(1e-3))
}

/// `count` random points on random pixel rays of the training views, at depths uniform
/// in `[0.3, 3] x` the camera's distance to the focus point (never right at a camera,
/// where a point would block neighbouring views unseen), coloured by that pixel.
pub fn random_frustum_points(views: &[FitView], count: usize, seed: u64) -> Vec<InitPoint> {
    let (focus, _) = camera_focus(views);
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
    (0..count)
        .map(|_| {
            let v = &views[rng.random_range(0..views.len())];
            let cam = &v.camera;
            let u = rng.random_range(0..cam.width);
            let w = rng.random_range(0..cam.height);
            let dist = (cam.centre() - focus).length().max(1e-3);
            let z = rng.random_range(0.3..3.0) * dist;
            let ray = cam.ray_cam(u as f32 + 0.5, w as f32 + 0.5);
            let p_cam = ray * (z / ray.z);
            let i = 3 * (w * cam.width + u) as usize;
            InitPoint { position: cam.to_world(p_cam), color: [v.image[i], v.image[i + 1], v.image[i + 2]] }
        })
        .collect()
}

/// COLMAP `points3D.txt` or `points3D.bin` in `dir`, if either exists.
pub fn colmap_points(dir: &Path) -> Result<Option<Vec<InitPoint>>> {
    let txt = dir.join("points3D.txt");
    let bin = dir.join("points3D.bin");
    if txt.is_file() {
        let s = String::from_utf8_lossy(&crate::error::read_file(&txt)?).into_owned();
        let mut pts = vec![];
        for (ln, line) in s.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let f: Vec<&str> = line.split_whitespace().collect();
            let num = |k: usize, what: &str| -> Result<f32> {
                f.get(k)
                    .and_then(|v| v.parse::<f32>().ok())
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| Error::input(&txt, format!("line {}: bad or missing {what}", ln + 1)))
            };
            let position = Vec3::new(num(1, "X")?, num(2, "Y")?, num(3, "Z")?);
            let color = [num(4, "R")? / 255.0, num(5, "G")? / 255.0, num(6, "B")? / 255.0];
            pts.push(InitPoint { position, color });
        }
        return Ok(Some(pts));
    }
    if bin.is_file() {
        let b = crate::error::read_file(&bin)?;
        let mut off = 0usize;
        let take = |off: &mut usize, n: usize, what: &str| -> Result<std::ops::Range<usize>> {
            if *off + n > b.len() {
                return Err(Error::input(&bin, format!("truncated at byte {} reading {what} ({n} bytes needed, {} left)", *off, b.len() - *off)));
            }
            let r = *off..*off + n;
            *off += n;
            Ok(r)
        };
        let n = u64::from_le_bytes(b[take(&mut off, 8, "point count")?].try_into().unwrap());
        let mut pts = Vec::with_capacity(n.min(10_000_000) as usize);
        for i in 0..n {
            take(&mut off, 8, "point id")?;
            let mut xyz = [0f32; 3];
            for x in &mut xyz {
                *x = f64::from_le_bytes(b[take(&mut off, 8, "XYZ")?].try_into().unwrap()) as f32;
            }
            let rgb = &b[take(&mut off, 3, "RGB")?];
            let color = [rgb[0] as f32 / 255.0, rgb[1] as f32 / 255.0, rgb[2] as f32 / 255.0];
            take(&mut off, 8, "error")?;
            let len = u64::from_le_bytes(b[take(&mut off, 8, "track length")?].try_into().unwrap());
            take(&mut off, (len as usize).saturating_mul(8), "track")?;
            if !xyz.iter().all(|v| v.is_finite()) {
                return Err(Error::input(&bin, format!("point {i}: non-finite XYZ")));
            }
            pts.push(InitPoint { position: Vec3::from_array(xyz), color });
        }
        return Ok(Some(pts));
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn knn_scales_follow_point_spacing() {
        let pts: Vec<InitPoint> =
            (0..100).map(|i| InitPoint { position: Vec3::new((i % 10) as f32 * 0.1, (i / 10) as f32 * 0.1, 0.0), color: [0.5; 3] }).collect();
        let g = gaussians_from_points(&pts);
        let s = g.log_scales[55][0].exp();
        assert!((s - 0.1).abs() < 0.01, "{s}");
        assert!(g.sh[55 * SH_STORED].iter().all(|v| v.abs() < 1e-6));
    }

    #[test]
    fn colmap_text_points_parse_and_errors_name_the_line() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("points3D.txt"), "# header\n1 0.5 1.0 -2.0 255 0 128 0.1 1 2\n").unwrap();
        let p = colmap_points(d.path()).unwrap().unwrap();
        assert_eq!(p.len(), 1);
        assert_eq!(p[0].position, Vec3::new(0.5, 1.0, -2.0));
        assert!((p[0].color[2] - 128.0 / 255.0).abs() < 1e-6);
        std::fs::write(d.path().join("points3D.txt"), "1 0.5 nan -2.0 255 0 128 0.1\n").unwrap();
        let e = colmap_points(d.path()).unwrap_err().to_string();
        assert!(e.contains("line 1") && e.contains("Y"), "{e}");
    }
}
