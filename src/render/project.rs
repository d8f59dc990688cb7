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
    /// Peak depth (`GaussianDepth::Peak`), zeros under the other models: the first nine
    /// entries are the columns of `W`, the last three `m`, where `w = W (px, py, 1)` is the
    /// pixel ray `d` whitened by the Gaussian (`|w|^2 = d' S^-1 d` up to a constant
    /// factor) and `m` its centre whitened the same way; then `z = (w . m) / (w . w)`.
    pub peak: [f32; 12],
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
            GaussianDepth::Peak => {
                let c = &self.peak;
                let w = [c[0] * px + c[3] * py + c[6], c[1] * px + c[4] * py + c[7], c[2] * px + c[5] * py + c[8]];
                let ww = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
                let wm = w[0] * c[9] + w[1] * c[10] + w[2] * c[11];
                if ww > 1e-20 { (wm / ww).clamp(self.z - self.z_lim, self.z + self.z_lim) } else { self.z }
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
    let peak = if s.depth == GaussianDepth::Peak { peak_coefficients(cam, rot, sc, p) } else { [0.0; 12] };
    Some(ProjectedSplat {
        mean,
        conic,
        opacity,
        sigma_cut: (opacity / s.alpha_threshold).ln(),
        color,
        z: p.z,
        plane,
        peak,
        z_lim: 3.0 * sc.max_element(),
        normal: n,
        radius: [rx, ry],
        tiles,
        index: i as u32,
    })
}

/// The coefficients of [`GaussianDepth::Peak`] for a Gaussian with world rotation `rot`,
/// scales `sc` (scene units) and camera-frame centre `p`.
///
/// `M = diag(s_min / s) rot' R_cam'` whitens camera-frame vectors (scaled by the smallest
/// axis so every entry is at most 1 in magnitude; the peak depth is invariant to that
/// factor). The pixel ray is `d = K^-1 (px, py, 1)` (`d.z = 1`, so the ray parameter is the
/// camera z), and `M d` is folded into one 3x3 map of `(px, py, 1)`.
fn peak_coefficients(cam: &Camera, rot: Mat3, sc: Vec3, p: Vec3) -> [f32; 12] {
    let s_min = sc.min_element().max(1e-12);
    // Rows of M: axis k of the Gaussian in the camera frame, times s_min / s_k.
    let axes = cam.rotation * rot;
    let rows = [axes.col(0) * (s_min / sc.x.max(1e-12)), axes.col(1) * (s_min / sc.y.max(1e-12)), axes.col(2) * (s_min / sc.z.max(1e-12))];
    // M d = M[:,0] (px - cx) / fx + M[:,1] (py - cy) / fy + M[:,2]; column j of M is (rows[0][j], rows[1][j], rows[2][j]).
    let col = |j: usize| Vec3::new(rows[0][j], rows[1][j], rows[2][j]);
    let (c0, c1, c2) = (col(0) / cam.fx, col(1) / cam.fy, col(2));
    let c2 = c2 - c0 * cam.cx - c1 * cam.cy;
    let m = Vec3::new(rows[0].dot(p), rows[1].dot(p), rows[2].dot(p));
    [c0.x, c0.y, c0.z, c1.x, c1.y, c1.z, c2.x, c2.y, c2.z, m.x, m.y, m.z]
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Quat;

    fn camera() -> Camera {
        Camera::from_cam_to_world("c".into(), 64, 48, [60.0, 58.0, 31.0, 23.5], Mat3::IDENTITY, Vec3::ZERO)
    }

    fn one_gaussian(mean: Vec3, scale: Vec3, rotation: Quat) -> GaussianScene {
        GaussianScene { means: vec![mean], scales: vec![scale], rotations: vec![rotation], opacities: vec![0.9], sh_degree: 0, sh: vec![[0.5; 3]] }
    }

    fn project(scene: &GaussianScene, depth: GaussianDepth) -> ProjectedSplat {
        let s = RenderSettings { depth, ..Default::default() };
        project_scene(scene, &camera(), &s)[0]
    }

    /// The ray parameter (camera z) of the density maximum along the pixel ray, by a dense search.
    fn brute_force_peak(scene: &GaussianScene, px: f32, py: f32) -> f32 {
        let cam = camera();
        let d = Vec3::new((px - cam.cx) / cam.fx, (py - cam.cy) / cam.fy, 1.0);
        let r = cam.rotation * Mat3::from_quat(scene.rotations[0]);
        let inv = r * Mat3::from_diagonal(scene.scales[0].recip() * scene.scales[0].recip()) * r.transpose();
        let mu = cam.to_camera(scene.means[0]);
        let maha = |t: f32| (d * t - mu).dot(inv * (d * t - mu));
        let (mut best, mut best_t) = (f32::INFINITY, 0.0);
        for k in 0..=200_000 {
            let t = 1.0 + 2.0 * k as f32 / 200_000.0;
            let m = maha(t);
            if m < best {
                (best, best_t) = (m, t);
            }
        }
        best_t
    }

    #[test]
    fn peak_depth_is_the_density_maximum_along_the_ray() {
        let rot = Quat::from_euler(glam::EulerRot::XYZ, 0.7, -0.4, 0.3);
        let scene = one_gaussian(Vec3::new(0.1, -0.05, 2.0), Vec3::new(0.2, 0.05, 0.12), rot);
        let sp = project(&scene, GaussianDepth::Peak);
        for (px, py) in [(40.0, 20.0), (33.5, 22.0), (45.0, 30.0), (38.0, 15.5)] {
            let got = sp.depth_at(px, py, GaussianDepth::Peak);
            let want = brute_force_peak(&scene, px, py);
            assert!((got - want).abs() < 2e-4, "pixel ({px}, {py}): peak {got} vs brute force {want}");
            assert!((got - sp.z).abs() > 1e-3 || (px, py) == (sp.mean.x, sp.mean.y), "the peak should vary over the footprint");
        }
    }

    #[test]
    fn peak_depth_is_the_plane_for_a_flat_gaussian_and_the_centre_for_a_round_one() {
        let rot = Quat::from_euler(glam::EulerRot::XYZ, 0.5, 0.6, 0.0);
        let flat = one_gaussian(Vec3::new(0.0, 0.0, 2.0), Vec3::new(0.2, 0.15, 1e-5), rot);
        let (peak, plane) = (project(&flat, GaussianDepth::Peak), project(&flat, GaussianDepth::Plane));
        let round = one_gaussian(Vec3::new(0.05, 0.0, 2.0), Vec3::splat(0.1), rot);
        let round_peak = project(&round, GaussianDepth::Peak);
        let cam = camera();
        for (px, py) in [(36.0, 25.0), (28.0, 20.0), (31.5, 30.0)] {
            let (a, b) = (peak.depth_at(px, py, GaussianDepth::Peak), plane.depth_at(px, py, GaussianDepth::Plane));
            assert!((a - b).abs() < 1e-4 * b, "flat at ({px}, {py}): peak {a} vs plane {b}");
            let d = Vec3::new((px - cam.cx) / cam.fx, (py - cam.cy) / cam.fy, 1.0);
            let projection = d.dot(Vec3::new(0.05, 0.0, 2.0)) / d.dot(d);
            let c = round_peak.depth_at(px, py, GaussianDepth::Peak);
            assert!((c - projection).abs() < 1e-5, "round at ({px}, {py}): peak {c} vs the centre's projection {projection}");
        }
    }
}
