//! Per-Gaussian projection (EWA splatting with gsplat's clamped Jacobian, `eps2d`
//! dilation, opacity-aware extents, SH colour) and its vector-Jacobian product.

use super::math::{M3, V3, dot, mat_mul, mat_t_vec, mat_vec, normalize_vjp, quat_to_mat, quat_to_mat_vjp, transpose};
use super::raster::Grad2d;
use super::{CameraF, GaussianParams, GradSettings, Real, SH_STORED, SplatExtent, ViewDirGradient};
use crate::render::TILE;
use rayon::prelude::*;

const SH_C0: f64 = 0.282_094_791_773_878_14;
const SH_C1: f64 = 0.488_602_511_902_919_9;
const SH_C2: [f64; 5] = [1.092_548_430_592_079_2, -1.092_548_430_592_079_2, 0.315_391_565_252_520_05, -1.092_548_430_592_079_2, 0.546_274_215_296_039_6];
const SH_C3: [f64; 7] = [
    -0.590_043_589_926_643_5,
    2.890_611_442_640_554,
    -0.457_045_799_464_465_8,
    0.373_176_332_590_115_4,
    -0.457_045_799_464_465_8,
    1.445_305_721_320_277,
    -0.590_043_589_926_643_5,
];

/// A Gaussian projected into one view.
#[derive(Debug, Clone, Copy)]
pub struct Projected<F> {
    /// Centre, pixels.
    pub mean: [F; 2],
    /// Inverse 2D covariance `(a, b, c)`: `sigma = 0.5 (a dx^2 + c dy^2) + b dx dy`.
    pub conic: [F; 3],
    pub opacity: F,
    /// `ln(opacity / alpha_threshold)`.
    pub sigma_cut: F,
    /// RGB after the `max(., 0)` clamp.
    pub color: [F; 3],
    /// Camera z of the centre.
    pub z: F,
    /// Half extents, pixels.
    pub radius: [F; 2],
    /// Tile rectangle `[x0, x1) x [y0, y1)`.
    pub tiles: [u32; 4],
    /// Index in the parameters.
    pub index: u32,
}

/// Gradients of one Gaussian's raw parameters.
pub(super) struct ParamGrad<F> {
    pub mean: [F; 3],
    pub log_scale: [F; 3],
    pub quat: [F; 4],
    pub opacity_logit: F,
    pub sh: [[F; 3]; SH_STORED],
}

pub(super) fn project_all<F: Real>(params: &GaussianParams<F>, cam: &CameraF<F>, s: &GradSettings) -> Vec<Projected<F>> {
    (0..params.len()).into_par_iter().with_min_len(1024).filter_map(|i| project_one(params, i, cam, s)).collect()
}

/// The Jacobian limits of gsplat's `persp_proj` (field of view padded by 30 %).
struct FovLimits<F> {
    x_pos: F,
    x_neg: F,
    y_pos: F,
    y_neg: F,
}

fn fov_limits<F: Real>(cam: &CameraF<F>) -> FovLimits<F> {
    let (w, h) = (F::of(cam.width as f64), F::of(cam.height as f64));
    let half = F::of(0.5);
    let pad = F::of(0.3);
    let tan_fovx = half * w / cam.fx;
    let tan_fovy = half * h / cam.fy;
    FovLimits {
        x_pos: (w - cam.cx) / cam.fx + pad * tan_fovx,
        x_neg: cam.cx / cam.fx + pad * tan_fovx,
        y_pos: (h - cam.cy) / cam.fy + pad * tan_fovy,
        y_neg: cam.cy / cam.fy + pad * tan_fovy,
    }
}

#[inline]
fn sigmoid<F: Real>(x: F) -> F {
    F::one() / (F::one() + (-x).exp())
}

/// The unit quaternion, its norm, and the world rotation.
#[inline]
fn rotation<F: Real>(q: [F; 4]) -> ([F; 4], F, M3<F>) {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let u = q.map(|v| v / n);
    (u, n, quat_to_mat(u))
}

/// The SH basis (16 values; those above `degree` are zero) at unit direction `d`.
fn sh_basis<F: Real>(degree: u32, d: V3<F>) -> [F; 16] {
    let mut b = [F::zero(); 16];
    let c = F::of;
    let [x, y, z] = d;
    b[0] = c(SH_C0);
    if degree >= 1 {
        b[1] = -c(SH_C1) * y;
        b[2] = c(SH_C1) * z;
        b[3] = -c(SH_C1) * x;
    }
    if degree >= 2 {
        let (xx, yy, zz) = (x * x, y * y, z * z);
        b[4] = c(SH_C2[0]) * x * y;
        b[5] = c(SH_C2[1]) * y * z;
        b[6] = c(SH_C2[2]) * (c(2.0) * zz - xx - yy);
        b[7] = c(SH_C2[3]) * x * z;
        b[8] = c(SH_C2[4]) * (xx - yy);
        if degree >= 3 {
            b[9] = c(SH_C3[0]) * y * (c(3.0) * xx - yy);
            b[10] = c(SH_C3[1]) * x * y * z;
            b[11] = c(SH_C3[2]) * y * (c(4.0) * zz - xx - yy);
            b[12] = c(SH_C3[3]) * z * (c(2.0) * zz - c(3.0) * xx - c(3.0) * yy);
            b[13] = c(SH_C3[4]) * x * (c(4.0) * zz - xx - yy);
            b[14] = c(SH_C3[5]) * z * (xx - yy);
            b[15] = c(SH_C3[6]) * x * (xx - c(3.0) * yy);
        }
    }
    b
}

/// `d basis_k / d dir` (16 x 3) at unit direction `d`.
fn sh_basis_grad<F: Real>(degree: u32, d: V3<F>) -> [[F; 3]; 16] {
    let mut g = [[F::zero(); 3]; 16];
    let c = F::of;
    let z0 = F::zero();
    let [x, y, z] = d;
    if degree >= 1 {
        g[1] = [z0, -c(SH_C1), z0];
        g[2] = [z0, z0, c(SH_C1)];
        g[3] = [-c(SH_C1), z0, z0];
    }
    if degree >= 2 {
        let k = |i: usize, v: [F; 3]| v.map(|e| c(SH_C2[i]) * e);
        g[4] = k(0, [y, x, z0]);
        g[5] = k(1, [z0, z, y]);
        g[6] = k(2, [-c(2.0) * x, -c(2.0) * y, c(4.0) * z]);
        g[7] = k(3, [z, z0, x]);
        g[8] = k(4, [c(2.0) * x, -c(2.0) * y, z0]);
        if degree >= 3 {
            let (xx, yy, zz) = (x * x, y * y, z * z);
            let k = |i: usize, v: [F; 3]| v.map(|e| c(SH_C3[i]) * e);
            g[9] = k(0, [c(6.0) * x * y, c(3.0) * xx - c(3.0) * yy, z0]);
            g[10] = k(1, [y * z, x * z, x * y]);
            g[11] = k(2, [-c(2.0) * x * y, c(4.0) * zz - xx - c(3.0) * yy, c(8.0) * y * z]);
            g[12] = k(3, [-c(6.0) * x * z, -c(6.0) * y * z, c(6.0) * zz - c(3.0) * xx - c(3.0) * yy]);
            g[13] = k(4, [c(4.0) * zz - c(3.0) * xx - yy, -c(2.0) * x * y, c(8.0) * x * z]);
            g[14] = k(5, [c(2.0) * x * z, -c(2.0) * y * z, xx - yy]);
            g[15] = k(6, [c(3.0) * xx - c(3.0) * yy, -c(6.0) * x * y, z0]);
        }
    }
    g
}

/// The view direction from the camera centre to the mean, and the distance.
#[inline]
fn view_dir<F: Real>(mean: V3<F>, cam: &CameraF<F>) -> (V3<F>, F) {
    let v = [mean[0] - cam.centre[0], mean[1] - cam.centre[1], mean[2] - cam.centre[2]];
    let n = dot(v, v).sqrt();
    if n > F::zero() { (v.map(|e| e / n), n) } else { ([F::zero(); 3], F::one()) }
}

/// Everything the projection computes that its backward reuses.
struct ProjectionCore<F> {
    p: V3<F>,
    q_unit: [F; 4],
    q_norm: F,
    rot: M3<F>,
    scale: V3<F>,
    /// `W R S`.
    m: M3<F>,
    cov_c: M3<F>,
    j: [V3<F>; 2],
    clamped: [bool; 2],
    cov2d: [F; 3],
}

#[inline]
fn core<F: Real>(params: &GaussianParams<F>, i: usize, cam: &CameraF<F>, lim: &FovLimits<F>) -> ProjectionCore<F> {
    let p = {
        let r = mat_vec(&cam.rotation, params.means[i]);
        [r[0] + cam.translation[0], r[1] + cam.translation[1], r[2] + cam.translation[2]]
    };
    let (q_unit, q_norm, rot) = rotation(params.quats[i]);
    let scale = params.log_scales[i].map(|v| v.exp());
    let wr = mat_mul(&cam.rotation, &rot);
    let m: M3<F> = std::array::from_fn(|r| std::array::from_fn(|c| wr[r][c] * scale[c]));
    let cov_c = mat_mul(&m, &transpose(&m));
    let rz = F::one() / p[2];
    let rz2 = rz * rz;
    let ux = p[0] * rz;
    let uy = p[1] * rz;
    let cx = ux < -lim.x_neg || ux > lim.x_pos;
    let cy = uy < -lim.y_neg || uy > lim.y_pos;
    let tx = p[2] * ux.max(-lim.x_neg).min(lim.x_pos);
    let ty = p[2] * uy.max(-lim.y_neg).min(lim.y_pos);
    let z0 = F::zero();
    let j = [[cam.fx * rz, z0, -cam.fx * tx * rz2], [z0, cam.fy * rz, -cam.fy * ty * rz2]];
    let cj0 = mat_vec(&cov_c, j[0]);
    let cj1 = mat_vec(&cov_c, j[1]);
    let cov2d = [dot(j[0], cj0), dot(j[0], cj1), dot(j[1], cj1)];
    ProjectionCore { p, q_unit, q_norm, rot, scale, m, cov_c, j, clamped: [cx, cy], cov2d }
}

fn project_one<F: Real>(params: &GaussianParams<F>, i: usize, cam: &CameraF<F>, s: &GradSettings) -> Option<Projected<F>> {
    let rs = &s.render;
    let thr = F::of(rs.alpha_threshold as f64);
    let opacity = sigmoid(params.opacity_logits[i]);
    if !(opacity >= thr) {
        return None;
    }
    // Cull before the heavier maths.
    let pz = dot(cam.rotation[2], params.means[i]) + cam.translation[2];
    if !(pz >= F::of(rs.near as f64)) {
        return None;
    }
    let lim = fov_limits(cam);
    let c = core(params, i, cam, &lim);
    let eps = F::of(rs.eps2d as f64);
    let c00 = c.cov2d[0] + eps;
    let c01 = c.cov2d[1];
    let c11 = c.cov2d[2] + eps;
    let det = c00 * c11 - c01 * c01;
    if !(det > F::zero()) {
        return None;
    }
    let inv = F::one() / det;
    let conic = [c11 * inv, -c01 * inv, c00 * inv];
    let (rx, ry) = match s.extent {
        SplatExtent::OpacityAware => {
            let extend = (F::of(2.0) * (opacity / thr).ln()).sqrt().min(F::of(3.33));
            ((extend * c00.sqrt()).ceil(), (extend * c11.sqrt()).ceil())
        }
        SplatExtent::ThreeSigmaTiles => {
            let b = F::of(0.5) * (c00 + c11);
            let v1 = b + (b * b - det).max(F::of(0.1)).sqrt();
            let r = (F::of(3.0) * v1.sqrt()).ceil();
            (r, r)
        }
    };
    if rx <= F::zero() && ry <= F::zero() {
        return None;
    }
    let rz = F::one() / c.p[2];
    let mean = [cam.fx * c.p[0] * rz + cam.cx, cam.fy * c.p[1] * rz + cam.cy];
    let (w, h) = (F::of(cam.width as f64), F::of(cam.height as f64));
    if mean[0] + rx <= F::zero() || mean[0] - rx >= w || mean[1] + ry <= F::zero() || mean[1] - ry >= h {
        return None;
    }
    let tiles_x = cam.width.div_ceil(TILE);
    let tiles_y = cam.height.div_ceil(TILE);
    let t = F::of(TILE as f64);
    let tile = |v: F, n: u32| (v.max(F::zero()).f64() as u32).min(n);
    let tiles = [
        tile(((mean[0] - rx) / t).floor(), tiles_x),
        tile(((mean[0] + rx) / t).ceil(), tiles_x),
        tile(((mean[1] - ry) / t).floor(), tiles_y),
        tile(((mean[1] + ry) / t).ceil(), tiles_y),
    ];
    if tiles[0] >= tiles[1] || tiles[2] >= tiles[3] {
        return None;
    }
    let (dir, _) = view_dir(params.means[i], cam);
    let basis = sh_basis(s.sh_degree, dir);
    let coeffs = &params.sh[i * SH_STORED..(i + 1) * SH_STORED];
    let mut color = [F::zero(); 3];
    for k in 0..SH_STORED {
        for ch in 0..3 {
            color[ch] = color[ch] + basis[k] * coeffs[k][ch];
        }
    }
    let color = color.map(|v| (v + F::of(0.5)).max(F::zero()));
    // Three-sigma tiles: every pixel of the tiles (the alpha threshold still applies).
    let sigma_cut = if s.extent == SplatExtent::OpacityAware { (opacity / thr).ln() } else { F::infinity() };
    Some(Projected { mean, conic, opacity, sigma_cut, color, z: c.p[2], radius: [rx, ry], tiles, index: i as u32 })
}

/// The vector-Jacobian product of [`project_one`] for one visible Gaussian, given the
/// gradients `g` of its screen quantities.
pub(super) fn project_backward<F: Real>(params: &GaussianParams<F>, sp: &Projected<F>, g: &Grad2d<F>, cam: &CameraF<F>, s: &GradSettings) -> ParamGrad<F> {
    let i = sp.index as usize;
    let z0 = F::zero();
    let two = F::of(2.0);
    let lim = fov_limits(cam);
    let c = core(params, i, cam, &lim);

    // Colour: SH coefficients (through the max(., 0) clamp) and the view direction.
    let (dir, dist) = view_dir(params.means[i], cam);
    let basis = sh_basis(s.sh_degree, dir);
    let coeffs = &params.sh[i * SH_STORED..(i + 1) * SH_STORED];
    let mut raw = [z0; 3];
    for k in 0..SH_STORED {
        for ch in 0..3 {
            raw[ch] = raw[ch] + basis[k] * coeffs[k][ch];
        }
    }
    let v_color: [F; 3] = std::array::from_fn(|ch| if raw[ch] + F::of(0.5) > z0 { g.color[ch] } else { z0 });
    let mut sh = [[z0; 3]; SH_STORED];
    for k in 0..SH_STORED {
        sh[k] = v_color.map(|v| v * basis[k]);
    }
    let mut v_mean = [z0; 3];
    if s.view_dir == ViewDirGradient::Full && s.sh_degree > 0 {
        let bg = sh_basis_grad(s.sh_degree, dir);
        let mut v_dir = [z0; 3];
        for k in 1..SH_STORED {
            let vk = (0..3).map(|ch| v_color[ch] * coeffs[k][ch]).fold(z0, |a, b| a + b);
            for a in 0..3 {
                v_dir[a] = v_dir[a] + vk * bg[k][a];
            }
        }
        let vd = normalize_vjp(dir, dist, v_dir);
        v_mean = vd;
    }

    // Opacity (its extent does not move the image: the cut-off is below 1/255).
    let opacity_logit = g.opacity * sp.opacity * (F::one() - sp.opacity);

    // Conic -> 2D covariance: conic = inv(C), dL/dC = -X G X with G the symmetric
    // gradient of the conic matrix (off-diagonal b appears twice: G01 = v_b / 2).
    let x = [[sp.conic[0], sp.conic[1]], [sp.conic[1], sp.conic[2]]];
    let gm = [[g.conic[0], g.conic[1] / two], [g.conic[1] / two, g.conic[2]]];
    let xg: [[F; 2]; 2] = std::array::from_fn(|r| std::array::from_fn(|cc| x[r][0] * gm[0][cc] + x[r][1] * gm[1][cc]));
    let v_c2: [[F; 2]; 2] = std::array::from_fn(|r| std::array::from_fn(|cc| -(xg[r][0] * x[0][cc] + xg[r][1] * x[1][cc])));

    // C = J cov_c J^T (+ eps): v_cov_c = J^T V J, v_J = 2 V J cov_c.
    let j = c.j;
    let v_cov_c: M3<F> = std::array::from_fn(|a| {
        std::array::from_fn(|b| (0..2).map(|r| (0..2).map(|q| j[r][a] * v_c2[r][q] * j[q][b]).fold(z0, |x, y| x + y)).fold(z0, |x, y| x + y))
    });
    let vj_row = |r: usize| -> V3<F> {
        let row = [v_c2[r][0] * j[0][0] + v_c2[r][1] * j[1][0], v_c2[r][0] * j[0][1] + v_c2[r][1] * j[1][1], v_c2[r][0] * j[0][2] + v_c2[r][1] * j[1][2]];
        mat_t_vec(&c.cov_c, row).map(|v| two * v)
    };
    let v_j = [vj_row(0), vj_row(1)];

    // Camera-frame mean: the pixel mean and the Jacobian.
    let p = c.p;
    let rz = F::one() / p[2];
    let rz2 = rz * rz;
    let rz3 = rz2 * rz;
    let mut v_p = [cam.fx * rz * g.mean[0], cam.fy * rz * g.mean[1], -(cam.fx * p[0] * g.mean[0] + cam.fy * p[1] * g.mean[1]) * rz2];
    let tx = p[2] * (p[0] * rz).max(-lim.x_neg).min(lim.x_pos);
    let ty = p[2] * (p[1] * rz).max(-lim.y_neg).min(lim.y_pos);
    // J00 = fx/z, J11 = fy/z, J02 = -fx tx/z^2, J12 = -fy ty/z^2, tx = x unless clamped.
    v_p[2] = v_p[2] - cam.fx * rz2 * v_j[0][0] - cam.fy * rz2 * v_j[1][1];
    if c.clamped[0] {
        v_p[2] = v_p[2] + cam.fx * tx * rz3 * v_j[0][2];
    } else {
        v_p[0] = v_p[0] - cam.fx * rz2 * v_j[0][2];
        v_p[2] = v_p[2] + two * cam.fx * tx * rz3 * v_j[0][2];
    }
    if c.clamped[1] {
        v_p[2] = v_p[2] + cam.fy * ty * rz3 * v_j[1][2];
    } else {
        v_p[1] = v_p[1] - cam.fy * rz2 * v_j[1][2];
        v_p[2] = v_p[2] + two * cam.fy * ty * rz3 * v_j[1][2];
    }
    let vw = mat_t_vec(&cam.rotation, v_p);
    for a in 0..3 {
        v_mean[a] = v_mean[a] + vw[a];
    }

    // cov_c = M M^T with M = W R S: v_M = 2 v_cov_c M (v_cov_c symmetric).
    let v_m = mat_mul(&v_cov_c, &c.m).map(|r| r.map(|v| two * v));
    let wr = mat_mul(&cam.rotation, &c.rot);
    let v_scale: V3<F> = std::array::from_fn(|col| (0..3).map(|r| wr[r][col] * v_m[r][col]).fold(z0, |a, b| a + b));
    let log_scale = std::array::from_fn(|a| v_scale[a] * c.scale[a]);
    let v_wr: M3<F> = std::array::from_fn(|r| std::array::from_fn(|col| v_m[r][col] * c.scale[col]));
    let v_rot = mat_mul(&transpose(&cam.rotation), &v_wr);
    let v_qu = quat_to_mat_vjp(c.q_unit, &v_rot);
    let quat = normalize_vjp(c.q_unit, c.q_norm, v_qu);
    ParamGrad { mean: v_mean, log_scale, quat, opacity_logit, sh }
}
