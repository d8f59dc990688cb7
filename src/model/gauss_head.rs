//! The Gaussian head (3-D tokens -> surface Gaussians around the voxel Gaussians) and a
//! differentiable depth compositor with RaDe-GS's plane depth.
//!
//! Each voxel token predicts residuals of its voxel's aggregated Gaussian: centre
//! `mu = mean + v * tanh(d_mu)` (stays within a voxel `v` of the aggregate), log-scales, a
//! quaternion and an opacity logit. Depth per pixel composites the `K` nearest Gaussians
//! front to back with 3DGS alpha (`min(0.99, o exp(-d^T S2D^-1 d / 2))`, EWA 2-D covariance
//! plus 0.3 px^2) and RaDe-GS's per-Gaussian plane depth `z(p) = (n . mu_c) / (n . r_p)`,
//! `n = S_cam^-1 mu_c`, clamped to `[0.5, 2] * z_centre`. The per-pixel lists are built on
//! the CPU from detached values (like the CUDA rasteriser's binning); everything after the
//! lists is differentiable.

use super::util::{float, int1, to_vec};
use super::voxel::Voxels;
use crate::camera::Camera;
use burn::nn::{Gelu, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::IndexingUpdateOp;
use glam::{Mat3, Quat, Vec3};

/// Predicted Gaussians, one per voxel token.
#[derive(Debug, Clone)]
pub struct PredictedGaussians {
    /// `[G, 3]` world centres.
    pub mean: Tensor<2>,
    /// `[G, 3]` natural-log standard deviations.
    pub log_scale: Tensor<2>,
    /// `[G, 4]` unit quaternions (x, y, z, w).
    pub rotation: Tensor<2>,
    /// `[G]` opacities in (0, 1).
    pub opacity: Tensor<1>,
}

#[derive(Module, Debug)]
pub struct GaussianHead {
    pub fc1: Linear,
    pub fc2: Linear,
    act: Gelu,
}

impl GaussianHead {
    pub fn new(dim_in: usize, hidden: usize, device: &Device) -> Self {
        let mut fc2 = LinearConfig::new(hidden, 11).init(device);
        // small outputs at init: the head starts at the voxel aggregates
        fc2.weight = fc2.weight.init_mapper(|w| super::util::leaf(w.mul_scalar(0.01)));
        GaussianHead { fc1: LinearConfig::new(dim_in, hidden).init(device), fc2, act: Gelu::new() }
    }

    /// `f3d` `[G, C_g]` -> Gaussians around `voxels`' aggregates.
    pub fn forward(&self, f3d: Tensor<2>, voxels: &Voxels, device: &Device) -> PredictedGaussians {
        let g = voxels.len();
        let raw = self.fc2.forward(self.act.forward(self.fc1.forward(f3d)));
        let flat3 = |v: &[Vec3]| float(v.iter().flat_map(|p| p.to_array()).collect(), [g, 3], device);
        let mean0 = flat3(&voxels.mean);
        let ls0 = flat3(&voxels.log_scale);
        let q0 = float(voxels.rotation.iter().flat_map(|q| q.to_array()).collect(), [g, 4], device);
        let o0: Vec<f32> = voxels.opacity.iter().map(|&o| (o / (1.0 - o)).ln()).collect();
        let o0 = float(o0, [g], device);
        let mean = mean0 + raw.clone().narrow(1, 0, 3).tanh().mul_scalar(voxels.voxel_size);
        let log_scale = (ls0 + raw.clone().narrow(1, 3, 3)).clamp(-20.0, 5.0);
        let q = q0 + raw.clone().narrow(1, 6, 4);
        let norm = (q.clone().square().sum_dim(1) + 1e-12).sqrt();
        let rotation = q / norm;
        let opacity = burn::tensor::activation::sigmoid(o0 + raw.narrow(1, 10, 1).reshape([g]));
        PredictedGaussians { mean, log_scale, rotation, opacity }
    }
}

/// A rendered depth map.
#[derive(Debug, Clone)]
pub struct RenderedDepth {
    /// `[H, W]` composited plane depth (z, scene units); 0 where nothing was hit.
    pub depth: Tensor<2>,
    /// `[H, W]` accumulated opacity.
    pub alpha: Tensor<2>,
}

struct Projected {
    u: f32,
    v: f32,
    conic: [f32; 3],
    radius: f32,
    z: f32,
}

fn project(cam: &Camera, mean: Vec3, log_scale: Vec3, q: Quat) -> Option<Projected> {
    let pc = cam.to_camera(mean);
    if !(pc.z > 1e-3) {
        return None;
    }
    let s = log_scale.exp();
    let a = cam.rotation * Mat3::from_quat(q.normalize());
    let iz = 1.0 / pc.z;
    let j1 = Vec3::new(cam.fx * iz, 0.0, -cam.fx * pc.x * iz * iz);
    let j2 = Vec3::new(0.0, cam.fy * iz, -cam.fy * pc.y * iz * iz);
    let m1 = (a.transpose() * j1) * s;
    let m2 = (a.transpose() * j2) * s;
    let (sa, sb, sc) = (m1.dot(m1) + 0.3, m1.dot(m2), m2.dot(m2) + 0.3);
    let det = sa * sc - sb * sb;
    if !(det > 1e-12) {
        return None;
    }
    let mid = 0.5 * (sa + sc);
    let lmax = mid + (mid * mid - det).max(0.0).sqrt();
    Some(Projected {
        u: cam.fx * pc.x * iz + cam.cx,
        v: cam.fy * pc.y * iz + cam.cy,
        conic: [sc / det, -sb / det, sa / det],
        radius: 3.0 * lmax.sqrt(),
        z: pc.z,
    })
}

/// Largest splat radius (pixels) considered; bigger footprints are skipped in the lists.
const MAX_RADIUS: f32 = 48.0;

/// Composites `g` into `cam`'s image (`k` nearest Gaussians per pixel).
pub fn render_depth(g: &PredictedGaussians, cam: &Camera, k: usize) -> RenderedDepth {
    let device = g.mean.device();
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mean = to_vec(g.mean.clone().detach());
    let ls = to_vec(g.log_scale.clone().detach());
    let rot = to_vec(g.rotation.clone().detach());
    let op = to_vec(g.opacity.clone().detach());
    let n = op.len();
    // per-pixel k nearest (z, gaussian)
    let mut lists = vec![(f32::INFINITY, u32::MAX); w * h * k];
    let mut used = vec![false; n];
    for i in 0..n {
        let m = Vec3::from_slice(&mean[3 * i..]);
        let l = Vec3::from_slice(&ls[3 * i..]);
        let q = Quat::from_slice(&rot[4 * i..]);
        let Some(p) = project(cam, m, l, q) else { continue };
        if p.radius > MAX_RADIUS {
            continue;
        }
        let x0 = ((p.u - p.radius).floor().max(0.0)) as usize;
        let y0 = ((p.v - p.radius).floor().max(0.0)) as usize;
        let x1 = ((p.u + p.radius).ceil().min(w as f32)) as usize;
        let y1 = ((p.v + p.radius).ceil().min(h as f32)) as usize;
        for y in y0..y1 {
            for x in x0..x1 {
                let dx = x as f32 + 0.5 - p.u;
                let dy = y as f32 + 0.5 - p.v;
                let power = -0.5 * (p.conic[0] * dx * dx + p.conic[2] * dy * dy) - p.conic[1] * dx * dy;
                if op[i] * power.exp() < 1.0 / 255.0 {
                    continue;
                }
                let slot = &mut lists[(y * w + x) * k..][..k];
                if p.z < slot[k - 1].0 {
                    let mut j = k - 1;
                    while j > 0 && slot[j - 1].0 > p.z {
                        slot[j] = slot[j - 1];
                        j -= 1;
                    }
                    slot[j] = (p.z, i as u32);
                    used[i] = true;
                }
            }
        }
    }
    // compact: visible Gaussians and covered pixels
    let mut local = vec![u32::MAX; n];
    let mut vis = vec![];
    for (i, &u) in used.iter().enumerate() {
        if u {
            local[i] = vis.len() as u32;
            vis.push(i as u32);
        }
    }
    let nv = vis.len();
    let mut pix = vec![];
    let mut idx = vec![];
    let mut rays = vec![];
    for p in 0..w * h {
        let slot = &lists[p * k..][..k];
        if slot[0].1 == u32::MAX {
            continue;
        }
        pix.push(p as u32);
        let (x, y) = ((p % w) as f32 + 0.5, (p / w) as f32 + 0.5);
        rays.extend_from_slice(&[x, y, (x - cam.cx) / cam.fx, (y - cam.cy) / cam.fy]);
        idx.extend(slot.iter().map(|&(_, gi)| if gi == u32::MAX { nv as u32 } else { local[gi as usize] }));
    }
    let zeros = || Tensor::<1>::zeros([w * h], &device);
    if pix.is_empty() {
        return RenderedDepth { depth: zeros().reshape([h, w]), alpha: zeros().reshape([h, w]) };
    }
    let np = pix.len();
    let params = gaussian_params(g, &int1(&vis, &device), cam); // [nv, 11]
    let mut pad = vec![0.0f32; 11];
    pad[8] = 1.0; // normal (0,0,1)
    pad[9] = 1.0; // n . mu
    pad[10] = 1.0; // z centre
    let table = Tensor::cat(vec![params, float(pad, [1, 11], &device)], 0);
    let e = table.select(0, int1(&idx, &device)).reshape([np, k, 11]);
    let col = |i: usize| e.clone().narrow(2, i, 1).reshape([np, k]);
    let rays = float(rays, [np, 4], &device);
    let r = |i: usize| rays.clone().narrow(1, i, 1); // [np, 1]
    let dx = r(0) - col(0);
    let dy = r(1) - col(1);
    let power = (col(2) * dx.clone().square() + col(4) * dy.clone().square()).mul_scalar(-0.5) - col(3) * dx * dy;
    let alpha = (col(5) * power.clamp_max(0.0).exp()).clamp_max(0.99);
    let denom = col(6) * r(2) + col(7) * r(3) + col(8);
    let num = col(9);
    let zc = col(10);
    let z = num.clone().abs() / (denom * num.sign()).clamp_min(1e-6);
    let z = z.max_pair(zc.clone().mul_scalar(0.5)).min_pair(zc.mul_scalar(2.0));
    let log1m = (alpha.clone().neg() + 1.0).log();
    let t = (log1m.clone().cumsum(1) - log1m).exp();
    let wgt = alpha * t;
    let acc = wgt.clone().sum_dim(1).reshape([np]);
    let dep = (wgt * z).sum_dim(1).reshape([np]) / acc.clone().clamp_min(1e-6);
    let pix = int1(&pix, &device);
    let depth = zeros().select_assign(0, pix.clone(), dep, IndexingUpdateOp::Add).reshape([h, w]);
    let alpha = zeros().select_assign(0, pix, acc, IndexingUpdateOp::Add).reshape([h, w]);
    RenderedDepth { depth, alpha }
}

/// Per-Gaussian screen parameters `[V, 11]`: `u, v, conic (a, b, c), opacity, n (3),
/// n . mu_c, z_centre` for the Gaussians `vis`.
fn gaussian_params(g: &PredictedGaussians, vis: &Tensor<1, Int>, cam: &Camera) -> Tensor<2> {
    let device = g.mean.device();
    let mean = g.mean.clone().select(0, vis.clone());
    let v = mean.dims()[0];
    let s = g.log_scale.clone().select(0, vis.clone()).exp(); // [v, 3]
    let q = g.rotation.clone().select(0, vis.clone());
    let o = g.opacity.clone().select(0, vis.clone()).reshape([v, 1]);
    let qc = |i: usize| q.clone().narrow(1, i, 1);
    let (x, y, z, w) = (qc(0), qc(1), qc(2), qc(3));
    let two = |t: Tensor<2>| t.mul_scalar(2.0);
    let one_minus = |t: Tensor<2>| t.neg() + 1.0;
    let rq = Tensor::cat(
        vec![
            one_minus(two(y.clone().square() + z.clone().square())),
            two(x.clone() * y.clone() - w.clone() * z.clone()),
            two(x.clone() * z.clone() + w.clone() * y.clone()),
            two(x.clone() * y.clone() + w.clone() * z.clone()),
            one_minus(two(x.clone().square() + z.clone().square())),
            two(y.clone() * z.clone() - w.clone() * x.clone()),
            two(x.clone() * z.clone() - w.clone() * y.clone()),
            two(y.clone() * z.clone() + w.clone() * x.clone()),
            one_minus(two(x.clone().square() + y.clone().square())),
        ],
        1,
    )
    .reshape([v, 3, 3]);
    let r = cam.rotation.to_cols_array(); // column-major
    let wrow: Vec<f32> = (0..3).flat_map(|i| (0..3).map(move |j| r[j * 3 + i])).collect();
    let wm = float(wrow, [1, 3, 3], &device).expand([v, 3, 3]);
    let a = wm.clone().matmul(rq); // [v,3,3] camera-from-local
    let t = float(cam.translation.to_array().to_vec(), [1, 3], &device);
    let mc = mean.matmul(wm.narrow(0, 0, 1).reshape([3, 3]).transpose()) + t; // [v, 3]
    let (cx, cy, cz) = (mc.clone().narrow(1, 0, 1), mc.clone().narrow(1, 1, 1), mc.clone().narrow(1, 2, 1).clamp_min(1e-3));
    let iz = cz.clone().recip();
    let zero = Tensor::<2>::zeros([v, 1], &device);
    let j1 = Tensor::cat(vec![iz.clone().mul_scalar(cam.fx as f64), zero.clone(), (cx.clone() * iz.clone().square()).mul_scalar(-cam.fx as f64)], 1);
    let j2 = Tensor::cat(vec![zero, iz.clone().mul_scalar(cam.fy as f64), (cy.clone() * iz.clone().square()).mul_scalar(-cam.fy as f64)], 1);
    let jm = Tensor::cat(vec![j1.unsqueeze_dim::<3>(1), j2.unsqueeze_dim::<3>(1)], 1); // [v,2,3]
    let m = jm.matmul(a.clone()) * s.clone().unsqueeze_dim::<3>(1); // [v,2,3]
    let m1 = m.clone().narrow(1, 0, 1).reshape([v, 3]);
    let m2 = m.narrow(1, 1, 1).reshape([v, 3]);
    let sa = m1.clone().square().sum_dim(1) + 0.3;
    let sb = (m1.clone() * m2.clone()).sum_dim(1);
    let sc = m2.square().sum_dim(1) + 0.3;
    let det = (sa.clone() * sc.clone() - sb.clone().square()).clamp_min(0.01);
    let u = cx.clone() * iz.clone() * cam.fx as f64 + cam.cx as f64;
    let vv = cy.clone() * iz * cam.fy as f64 + cam.cy as f64;
    // plane normal n = A diag(1/s^2) A^T mu_c
    let at_mu = a.clone().swap_dims(1, 2).matmul(mc.clone().unsqueeze_dim::<3>(2)); // [v,3,1]
    let inv_s2 = s.square().clamp_min(1e-12).recip().unsqueeze_dim::<3>(2);
    let nvec = a.matmul(at_mu * inv_s2).reshape([v, 3]);
    let ndotmu = (nvec.clone() * mc).sum_dim(1);
    Tensor::cat(vec![u, vv, sc / det.clone(), sb.neg() / det.clone(), sa / det, o, nvec, ndotmu, cz], 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_gaussian_renders_its_exact_plane_depth() {
        let dev = Device::flex();
        // camera at origin looking +z; a flat Gaussian at z=2 tilted about y
        let cam = Camera::from_cam_to_world("c".into(), 64, 48, [60.0, 60.0, 32.0, 24.0], Mat3::IDENTITY, Vec3::ZERO);
        let tilt = Quat::from_rotation_y(0.4);
        let mu = Vec3::new(0.05, -0.02, 2.0);
        let g = PredictedGaussians {
            mean: float(mu.to_array().to_vec(), [1, 3], &dev),
            log_scale: float(vec![0.3f32.ln(), 0.3f32.ln(), 1e-4f32.ln()], [1, 3], &dev),
            rotation: float(tilt.to_array().to_vec(), [1, 4], &dev),
            opacity: float(vec![0.99], [1], &dev),
        };
        let r = render_depth(&g, &cam, 4);
        let d = to_vec(r.depth);
        let a = to_vec(r.alpha);
        let n = tilt * Vec3::Z;
        let mut checked = 0;
        for y in 0..48 {
            for x in 0..64 {
                let i = y * 64 + x;
                if a[i] < 0.5 {
                    continue;
                }
                let ray = Vec3::new((x as f32 + 0.5 - 32.0) / 60.0, (y as f32 + 0.5 - 24.0) / 60.0, 1.0);
                let want = n.dot(mu) / n.dot(ray);
                assert!((d[i] - want).abs() < 1e-3 * want, "pixel {x},{y}: {} vs {want}", d[i]);
                checked += 1;
            }
        }
        assert!(checked > 100, "{checked}");
    }
}
