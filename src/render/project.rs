//! Per-Gaussian projection: EWA splatting of the 3D covariance to a 2D conic (gsplat's
//! clamped Jacobian, `eps2d` dilation), opacity-aware screen extent, SH colour, the
//! facing normal and the depth model.

use super::{GaussianDepth, RenderSettings, TILE};
use crate::camera::Camera;
use crate::scene::{GaussianScene, sh};
use glam::{Mat3, Vec2, Vec3};
use rayon::prelude::*;

/// A Gaussian projected into one view, ready to rasterize.
#[derive(Debug, Clone, Copy)]
pub struct ProjectedSplat {
    /// Centre in pixels.
    pub mean: Vec2,
    /// Inverse 2D covariance (a, b, c): `sigma = 0.5 (a dx^2 + c dy^2) + b dx dy`.
    pub conic: [f32; 3],
    pub opacity: f32,
    /// `ln(opacity / alpha_threshold)`: where `sigma` exceeds it, alpha is below the threshold.
    pub sigma_cut: f32,
    pub color: [f32; 3],
    /// Camera z of the centre.
    pub z: f32,
    /// Plane depth: `z(px, py) = numer / (da px + db py + dc)`, clamped to `z +- z_lim`.
    pub plane: [f32; 4],
    pub z_lim: f32,
    /// Unit normal facing the camera, world frame.
    pub normal: Vec3,
    /// Half extents in pixels (opacity-aware, `ceil`ed): outside them alpha < 1/255.
    pub radius: [f32; 2],
    /// Tile rectangle `[x0, x1) x [y0, y1)`, in tiles.
    pub tiles: [u32; 4],
    /// Index in the scene.
    pub index: u32,
}

impl ProjectedSplat {
    /// The Gaussian's depth at pixel position `(px, py)` under `model`.
    #[inline]
    pub fn depth_at(&self, px: f32, py: f32, model: GaussianDepth) -> f32 {
        match model {
            GaussianDepth::Center => self.z,
            GaussianDepth::Plane => {
                let den = self.plane[1] * px + self.plane[2] * py + self.plane[3];
                if den < -1e-6 { (self.plane[0] / den).clamp(self.z - self.z_lim, self.z + self.z_lim) } else { self.z }
            }
        }
    }
}

/// Projects every Gaussian; culled ones are omitted. Order follows the scene.
pub fn project_scene(scene: &GaussianScene, cam: &Camera, s: &RenderSettings) -> Vec<ProjectedSplat> {
    let centre = cam.centre();
    (0..scene.len()).into_par_iter().with_min_len(1024).filter_map(|i| project_one(scene, i, cam, centre, s)).collect()
}

fn project_one(scene: &GaussianScene, i: usize, cam: &Camera, cam_centre: Vec3, s: &RenderSettings) -> Option<ProjectedSplat> {
    let opacity = scene.opacities[i];
    if !(opacity >= s.alpha_threshold) {
        return None;
    }
    let mean_w = scene.means[i];
    let p = cam.to_camera(mean_w);
    if !(p.z >= s.near) {
        return None;
    }
    let rot = Mat3::from_quat(scene.rotations[i]);
    let sc = scene.scales[i];
    // Sigma = R S S^T R^T, in camera frame: W Sigma W^T.
    let m = cam.rotation * rot * Mat3::from_diagonal(sc);
    let cov_c = m * m.transpose();

    // gsplat persp_proj: clamp x/z, y/z to the (padded) field of view for the Jacobian.
    let (w, h) = (cam.width as f32, cam.height as f32);
    let tan_fovx = 0.5 * w / cam.fx;
    let tan_fovy = 0.5 * h / cam.fy;
    let lim_x_pos = (w - cam.cx) / cam.fx + 0.3 * tan_fovx;
    let lim_x_neg = cam.cx / cam.fx + 0.3 * tan_fovx;
    let lim_y_pos = (h - cam.cy) / cam.fy + 0.3 * tan_fovy;
    let lim_y_neg = cam.cy / cam.fy + 0.3 * tan_fovy;
    let rz = 1.0 / p.z;
    let rz2 = rz * rz;
    let tx = p.z * (p.x * rz).clamp(-lim_x_neg, lim_x_pos);
    let ty = p.z * (p.y * rz).clamp(-lim_y_neg, lim_y_pos);
    // J is 2x3: rows j0, j1.
    let j0 = Vec3::new(cam.fx * rz, 0.0, -cam.fx * tx * rz2);
    let j1 = Vec3::new(0.0, cam.fy * rz, -cam.fy * ty * rz2);
    let cj0 = cov_c * j0;
    let cj1 = cov_c * j1;
    let mut c00 = j0.dot(cj0);
    let c01 = j0.dot(cj1);
    let mut c11 = j1.dot(cj1);
    c00 += s.eps2d;
    c11 += s.eps2d;
    let det = c00 * c11 - c01 * c01;
    if !(det > 0.0) {
        return None;
    }
    let inv = 1.0 / det;
    let conic = [c11 * inv, -c01 * inv, c00 * inv];

    let extend = (2.0 * (opacity / s.alpha_threshold).ln()).sqrt().min(3.33);
    let rx = (extend * c00.sqrt()).ceil();
    let ry = (extend * c11.sqrt()).ceil();
    if rx <= 0.0 && ry <= 0.0 {
        return None;
    }
    let mean = Vec2::new(cam.fx * p.x * rz + cam.cx, cam.fy * p.y * rz + cam.cy);
    if mean.x + rx <= 0.0 || mean.x - rx >= w || mean.y + ry <= 0.0 || mean.y - ry >= h {
        return None;
    }
    let tiles_x = cam.width.div_ceil(TILE);
    let tiles_y = cam.height.div_ceil(TILE);
    let t = TILE as f32;
    let tile = |v: f32, n: u32| (v.max(0.0) as u32).min(n);
    let tiles = [
        tile(((mean.x - rx) / t).floor(), tiles_x),
        tile(((mean.x + rx) / t).ceil(), tiles_x),
        tile(((mean.y - ry) / t).floor(), tiles_y),
        tile(((mean.y + ry) / t).ceil(), tiles_y),
    ];
    if tiles[0] >= tiles[1] || tiles[2] >= tiles[3] {
        return None;
    }

    // Colour from SH, view direction from the camera centre to the Gaussian.
    let dir = (mean_w - cam_centre).normalize_or_zero();
    let color = sh::eval_sh(scene.sh_of(i), dir);

    // Normal: the shortest axis, turned to face the camera.
    let k = if sc.x <= sc.y && sc.x <= sc.z {
        0
    } else if sc.y <= sc.z {
        1
    } else {
        2
    };
    let mut n = rot.col(k);
    if n.dot(mean_w - cam_centre) > 0.0 {
        n = -n;
    }
    let n_c = cam.rotation * n;
    let plane = [n_c.dot(p), n_c.x / cam.fx, n_c.y / cam.fy, n_c.z - n_c.x * cam.cx / cam.fx - n_c.y * cam.cy / cam.fy];
    Some(ProjectedSplat {
        mean,
        conic,
        opacity,
        sigma_cut: (opacity / s.alpha_threshold).ln(),
        color,
        z: p.z,
        plane,
        z_lim: 3.0 * sc.max_element(),
        normal: n,
        radius: [rx, ry],
        tiles,
        index: i as u32,
    })
}
