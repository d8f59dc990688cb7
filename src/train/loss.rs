//! Training losses on the refined depth `D*` and its confidence `C`:
//! `L = 1.0 L_depth + 0.5 L_conf + 0.1 L_normal + 0.05 L_cons` with
//! * `L_depth`: a robust error that saturates near the TSDF truncation, as fusion does:
//!   `1 - exp(-|D* - D_gt| / tau)` with `tau` = [`TAU_REL`] x the view's scale `s` (mean
//!   prior depth), on every pixel with ground truth (not only where the prior was valid, so
//!   holes can be filled). A floater pixel far off costs at most 1 and pushes its
//!   confidence down instead of dragging `D*` through the volume (the paper's L1 weighed a
//!   floater pixel like any other while Chamfer after fusion is ruled by such outliers);
//! * `L_conf`: class-balanced binary cross-entropy of `C` against "this pixel's `D*` lies
//!   within `tau` of the truth" (detached): a pixel fusion should reject has target 0;
//! * `L_normal`: `1 - cos` between normals derived from `D*` (unprojected central
//!   differences) and the ground-truth normals;
//! * `L_cons`: PGSR's multi-view geometric consistency, the forward-backward reprojection
//!   error (pixels) through the neighbour's `D*`, occlusion-aware (errors >= 1 px ignored,
//!   weights `exp(-err)` detached), between consecutive views in both directions.

use crate::camera::Camera;
use crate::model::util::float;
use burn::prelude::*;
use burn::tensor::ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode};

/// The robust depth scale `tau` relative to the view scale `s`: 1 % of the mean depth,
/// about the TSDF truncation (4 voxels of extent/512) for an object seen from 2-3 extents.
pub const TAU_REL: f32 = 0.01;

/// Loss weights (paper: depth 1, normal 0.1, consistency 0.05; confidence is ours).
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
pub struct LossWeights {
    pub depth: f32,
    #[serde(default = "default_confidence_weight")]
    pub confidence: f32,
    pub normal: f32,
    pub consistency: f32,
}

fn default_confidence_weight() -> f32 {
    0.5
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights { depth: 1.0, confidence: default_confidence_weight(), normal: 0.1, consistency: 0.05 }
    }
}

/// One view's tensors for the losses.
pub struct LossView<'a> {
    pub camera: &'a Camera,
    /// `[H, W]` predicted metric depth.
    pub depth: Tensor<2>,
    /// `[H, W]` keep-probability `C` of the prediction.
    pub confidence: Tensor<2>,
    /// `[H, W]` 1 where the prediction is kept (`C >= 0.5`), detached.
    pub valid: Tensor<2>,
    /// `[H, W]` ground-truth depth (0 = none) and `[3, H, W]` camera-frame normals.
    pub gt_depth: Tensor<2>,
    pub gt_normal: Tensor<3>,
    pub scale: f32,
    /// `[H, W]` prior depth (0 = none) when the confidence vouches for the prior rather
    /// than for `depth` ([`keep_target`]).
    pub prior: Option<Tensor<2>>,
    /// How the confidence is judged: on which pixels, with which tolerance.
    pub judging: ConfidenceJudging,
}

/// Where and how strictly the confidence's keep target judges a view.
#[derive(Debug, Clone)]
pub struct ConfidenceJudging {
    /// `[H, W]` 1 where the confidence is judged, 0 where it is not (neither keep nor
    /// reject: the loss ignores the pixel); `None`: every pixel.
    pub region: Option<Tensor<2>>,
    /// A pixel is a keep when its judged depth lies within this distance of the truth
    /// (scene units).
    pub tolerance: f32,
}

impl ConfidenceJudging {
    /// Every pixel, within `tau` = [`TAU_REL`] x `scale` (the view's mean prior depth).
    pub fn whole_view(scale: f32) -> Self {
        ConfidenceJudging { region: None, tolerance: TAU_REL * scale }
    }
}

/// Loss terms (scalars, `[1]`).
pub struct Losses {
    pub total: Tensor<1>,
    pub depth: Tensor<1>,
    pub confidence: Tensor<1>,
    pub normal: Tensor<1>,
    pub consistency: Tensor<1>,
}

fn rays(cam: &Camera, device: &Device) -> (Tensor<2>, Tensor<2>) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut rx = Vec::with_capacity(w * h);
    let mut ry = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            rx.push((x as f32 + 0.5 - cam.cx) / cam.fx);
            ry.push((y as f32 + 0.5 - cam.cy) / cam.fy);
        }
    }
    (float(rx, [h, w], device), float(ry, [h, w], device))
}

/// The robust depth term (see the module docs) over pixels with ground truth.
pub fn robust_depth(v: &LossView) -> Tensor<1> {
    let m = v.gt_depth.clone().greater_elem(0.0).float();
    let tau = TAU_REL * v.scale;
    let rho = ((v.depth.clone() - v.gt_depth.clone()).abs().div_scalar(tau).neg().exp().neg() + 1.0) * m.clone();
    rho.sum() / m.sum().clamp_min(1.0)
}

/// The keep target of every pixel: ground truth exists and the judged depth (`D*`, or
/// the prior when [`LossView::prior`] is given: then a pixel without a prior is a
/// reject) is within [`ConfidenceJudging::tolerance`] of it. Pixels outside the judged
/// region are 0 here too; [`confidence_bce`] leaves them out.
pub fn keep_target(v: &LossView) -> Tensor<2> {
    let judged = v.prior.clone().unwrap_or_else(|| v.depth.clone().detach());
    let close = (judged - v.gt_depth.clone()).abs().lower_elem(v.judging.tolerance).float();
    let t = close * v.gt_depth.clone().greater_elem(0.0).float();
    match &v.judging.region {
        Some(r) => t * r.clone(),
        None => t,
    }
}

/// Class-balanced binary cross-entropy of the confidence against [`keep_target`] over the
/// judged pixels ([`ConfidenceJudging::region`]): keep and reject pixels weigh half each
/// whatever their share, so `C >= 0.5` means "more like the pixels worth keeping than
/// like the others". Plain BCE on fitted scenes (most room pixels are off by more than
/// `tau`) learns the base rate and rejects everything. A view without judged pixels costs 0.
pub fn confidence_bce(v: &LossView) -> Tensor<1> {
    let t = keep_target(v);
    let region = v.judging.region.clone().unwrap_or_else(|| Tensor::ones(t.dims(), &t.device()));
    let judged = to_scalar(region.clone().sum());
    let share = (to_scalar(t.clone().sum()) / judged.max(1.0)).clamp(0.01, 0.99);
    let c = v.confidence.clone().clamp(1e-6, 1.0 - 1e-6);
    let keep = t.clone() * c.clone().log() * (0.5 / share);
    let reject = (region - t) * (c.neg() + 1.0).log() * (0.5 / (1.0 - share));
    (keep + reject).sum().neg() / judged.max(1.0)
}

fn to_scalar(t: Tensor<1>) -> f32 {
    crate::model::util::to_vec(t.detach())[0]
}

/// L1 depth in units of the view scale over pixels with prediction and ground truth.
pub fn depth_l1(v: &LossView) -> Tensor<1> {
    let m = v.valid.clone() * v.gt_depth.clone().greater_elem(0.0).float();
    let err = (v.depth.clone() - v.gt_depth.clone()).abs() * m.clone() / v.scale;
    err.sum() / m.sum().clamp_min(1.0)
}

/// Camera-frame normals from a depth map by unprojected central differences, interior
/// pixels only: `[3, H-2, W-2]`, facing the camera.
pub fn normals_from_depth(depth: Tensor<2>, cam: &Camera) -> Tensor<3> {
    let device = depth.device();
    let [h, w] = depth.dims();
    let (rx, ry) = rays(cam, &device);
    let px = depth.clone() * rx.clone();
    let py = depth.clone() * ry.clone();
    let pz = depth;
    let hd = |t: &Tensor<2>| t.clone().narrow(0, 1, h - 2).narrow(1, 2, w - 2) - t.clone().narrow(0, 1, h - 2).narrow(1, 0, w - 2);
    let vd = |t: &Tensor<2>| t.clone().narrow(0, 2, h - 2).narrow(1, 1, w - 2) - t.clone().narrow(0, 0, h - 2).narrow(1, 1, w - 2);
    let (ax, ay, az) = (hd(&px), hd(&py), hd(&pz));
    let (bx, by, bz) = (vd(&px), vd(&py), vd(&pz));
    let nx = ay.clone() * bz.clone() - az.clone() * by.clone();
    let ny = az * bx.clone() - ax.clone() * bz;
    let nz = ax * by - ay * bx;
    let len = (nx.clone().square() + ny.clone().square() + nz.clone().square() + 1e-20).sqrt();
    let n = Tensor::stack::<3>(vec![nx / len.clone(), ny / len.clone(), nz / len], 0);
    // face the camera: n . p < 0
    let centre = Tensor::stack::<3>(
        vec![px.narrow(0, 1, h - 2).narrow(1, 1, w - 2), py.narrow(0, 1, h - 2).narrow(1, 1, w - 2), pz.narrow(0, 1, h - 2).narrow(1, 1, w - 2)],
        0,
    );
    let facing = (n.clone() * centre).sum_dim(0).sign().neg().detach(); // [1, h-2, w-2]
    n * facing
}

/// `1 - cos(n(D*), n_gt)` over interior pixels whose 3x3 neighbourhood is valid and
/// continuous in the ground truth.
pub fn normal_loss(v: &LossView) -> Tensor<1> {
    let [h, w] = v.depth.dims();
    if h < 3 || w < 3 {
        return Tensor::zeros([1], &v.depth.device());
    }
    let n = normals_from_depth(v.depth.clone(), v.camera);
    let gt = v.gt_normal.clone().narrow(1, 1, h - 2).narrow(2, 1, w - 2);
    let ok = v.valid.clone() * v.gt_depth.clone().greater_elem(0.0).float();
    let g = v.gt_depth.clone();
    let c = g.clone().narrow(0, 1, h - 2).narrow(1, 1, w - 2);
    let mut m = ok.clone().narrow(0, 1, h - 2).narrow(1, 1, w - 2);
    for (dy, dx) in [(0usize, 1usize), (2, 1), (1, 0), (1, 2)] {
        let nb = g.clone().narrow(0, dy, h - 2).narrow(1, dx, w - 2);
        let okn = ok.clone().narrow(0, dy, h - 2).narrow(1, dx, w - 2);
        let cont = (nb - c.clone()).abs().lower_equal(c.clone().mul_scalar(0.05)).float();
        m = m * okn * cont;
    }
    let cos = (n * gt).sum_dim(0).reshape([h - 2, w - 2]);
    ((cos.neg() + 1.0) * m.clone()).sum() / m.sum().clamp_min(1.0)
}

/// PGSR forward-backward reprojection error from view `r` through view `n`.
pub fn consistency(r: &LossView, n: &LossView) -> Tensor<1> {
    let device = r.depth.device();
    let (cr, cn) = (r.camera, n.camera);
    let [h, w] = r.depth.dims();
    let [hn, wn] = n.depth.dims();
    let (rx, ry) = rays(cr, &device);
    let d = r.depth.clone();
    // world points of r
    let pc = [d.clone() * rx, d.clone() * ry, d.clone()];
    let m3 = |m: glam::Mat3| m.to_cols_array(); // column-major
    let rrt = m3(cr.rotation.transpose());
    let tr = cr.translation;
    let apply = |m: &[f32; 9], p: &[Tensor<2>; 3], t: [f32; 3]| -> [Tensor<2>; 3] {
        // out_i = sum_j m[j*3+i] p_j + t_i
        [0, 1, 2].map(|i| p[0].clone().mul_scalar(m[i]) + p[1].clone().mul_scalar(m[3 + i]) + p[2].clone().mul_scalar(m[6 + i]) + t[i])
    };
    let rt_t = cr.rotation.transpose() * tr;
    let world = apply(&rrt, &pc, (-rt_t).to_array());
    let rn = m3(cn.rotation);
    let xn = apply(&rn, &world, cn.translation.to_array());
    let zn = xn[2].clone();
    let zsafe = zn.clone().clamp_min(1e-4);
    let un = xn[0].clone() / zsafe.clone() * cn.fx + cn.cx;
    let vn = xn[1].clone() / zsafe * cn.fy + cn.cy;
    // sample n's depth and validity at (un, vn); grid in [-1, 1] (align_corners = false)
    let gx = un.clone().mul_scalar(2.0 / wn as f32) - 1.0;
    let gy = vn.clone().mul_scalar(2.0 / hn as f32) - 1.0;
    let grid = Tensor::stack::<3>(vec![gx, gy], 2).reshape([1, h, w, 2]);
    let opts = || GridSampleOptions::new(InterpolateMode::Bilinear).with_padding_mode(GridSamplePaddingMode::Border).with_align_corners(false);
    let dn = n.depth.clone().reshape([1, 1, hn, wn]).grid_sample_2d(grid.clone(), opts()).reshape([h, w]);
    let vn_ok = n.valid.clone().reshape([1, 1, hn, wn]).grid_sample_2d(grid, opts()).reshape([h, w]).detach();
    // back along n's ray at the sampled depth, to world, into r
    let rxn = (un.clone() - cn.cx) / cn.fx;
    let ryn = (vn.clone() - cn.cy) / cn.fy;
    let pn = [dn.clone() * rxn, dn.clone() * ryn, dn];
    let rnt = m3(cn.rotation.transpose());
    let wt = apply(&rnt, &pn, (-(cn.rotation.transpose() * cn.translation)).to_array());
    let back = apply(&m3(cr.rotation), &wt, tr.to_array());
    let zb = back[2].clone().clamp_min(1e-4);
    let ub = back[0].clone() / zb.clone() * cr.fx + cr.cx;
    let vb = back[1].clone() / zb * cr.fy + cr.cy;
    let (ux, vy) = pixel_grid(w, h, &device);
    let err = ((ub - ux).square() + (vb - vy).square() + 1e-12).sqrt();
    let inside = un.clone().greater_equal_elem(0.0).float()
        * un.lower_elem(wn as f32).float()
        * vn.clone().greater_equal_elem(0.0).float()
        * vn.lower_elem(hn as f32).float()
        * zn.greater_elem(0.1 * r.scale).float();
    let m = (r.valid.clone() * inside * vn_ok.greater_elem(0.99).float() * err.clone().lower_elem(1.0).float()).detach();
    let wgt = err.clone().neg().exp().detach();
    (wgt * err * m.clone()).sum() / m.sum().clamp_min(1.0)
}

fn pixel_grid(w: usize, h: usize, device: &Device) -> (Tensor<2>, Tensor<2>) {
    let mut u = Vec::with_capacity(w * h);
    let mut v = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            u.push(x as f32 + 0.5);
            v.push(y as f32 + 0.5);
        }
    }
    (float(u, [h, w], device), float(v, [h, w], device))
}

/// The weighted sum over all views (consecutive pairs for the consistency term).
pub fn total_loss(views: &[LossView], wts: LossWeights) -> Losses {
    let device = views[0].depth.device();
    let n = views.len() as f32;
    let mut ld = Tensor::<1>::zeros([1], &device);
    let mut lk = Tensor::<1>::zeros([1], &device);
    let mut ln = Tensor::<1>::zeros([1], &device);
    let mut lc = Tensor::<1>::zeros([1], &device);
    for v in views {
        ld = ld + robust_depth(v) / n;
        lk = lk + confidence_bce(v) / n;
        ln = ln + normal_loss(v) / n;
    }
    let mut pairs = 0.0;
    let mut cons = vec![];
    for i in 0..views.len().saturating_sub(1) {
        cons.push(consistency(&views[i], &views[i + 1]));
        cons.push(consistency(&views[i + 1], &views[i]));
        pairs += 2.0;
    }
    for c in cons {
        lc = lc + c / pairs;
    }
    let total = ld.clone() * wts.depth + lk.clone() * wts.confidence + ln.clone() * wts.normal + lc.clone() * wts.consistency;
    Losses { total, depth: ld, confidence: lk, normal: ln, consistency: lc }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{Mat3, Vec3};

    fn cam(centre: Vec3) -> Camera {
        Camera::from_cam_to_world("c".into(), 32, 24, [30.0, 30.0, 16.0, 12.0], Mat3::IDENTITY, centre)
    }

    /// Depth of the plane z = 2 + 0.2 x (world) seen from `c`.
    fn plane_depth(c: &Camera) -> Vec<f32> {
        let mut d = vec![];
        for y in 0..c.height {
            for x in 0..c.width {
                let r = c.ray_cam(x as f32 + 0.5, y as f32 + 0.5);
                let o = c.centre();
                // o + t r on z = 2 + 0.2 x
                let t = (2.0 + 0.2 * o.x - o.z) / (r.z - 0.2 * r.x);
                d.push(t * r.z);
            }
        }
        d
    }

    #[test]
    fn normal_from_depth_of_a_plane_is_the_plane_normal() {
        let dev = Device::flex();
        let c = cam(Vec3::ZERO);
        let d = float(plane_depth(&c), [24, 32], &dev);
        let n = crate::model::util::to_vec(normals_from_depth(d, &c));
        let want = Vec3::new(0.2, 0.0, -1.0).normalize();
        let m = 22 * 30;
        for i in 0..m {
            let got = Vec3::new(n[i], n[m + i], n[2 * m + i]);
            assert!((got - want).length() < 1e-3, "{got} vs {want}");
        }
    }

    #[test]
    fn consistency_is_zero_for_exact_depths_and_positive_for_wrong_ones() {
        let dev = Device::flex();
        let (ca, cb) = (cam(Vec3::ZERO), cam(Vec3::new(0.15, 0.0, 0.0)));
        fn mk<'a>(c: &'a Camera, bias: f32, dev: &Device) -> LossView<'a> {
            LossView {
                camera: c,
                depth: float(plane_depth(c).iter().map(|d| d * bias).collect(), [24, 32], dev),
                confidence: Tensor::ones([24, 32], dev),
                valid: Tensor::ones([24, 32], dev),
                gt_depth: float(plane_depth(c), [24, 32], dev),
                gt_normal: Tensor::zeros([3, 24, 32], dev),
                scale: 2.0,
                prior: None,
                judging: ConfidenceJudging::whole_view(2.0),
            }
        }
        let (a, b) = (mk(&ca, 1.0, &dev), mk(&cb, 1.0, &dev));
        let e: f32 = consistency(&a, &b).into_scalar();
        assert!(e < 1e-3, "{e}");
        let b2 = mk(&cb, 1.03, &dev);
        let e2: f32 = consistency(&a, &b2).into_scalar();
        assert!(e2 > 0.05, "{e2}");
        let l: f32 = depth_l1(&b2).into_scalar();
        assert!((l - 0.03 * 2.2 / 2.0).abs() < 0.02, "{l}");
    }

    #[test]
    fn robust_depth_saturates_and_the_keep_target_follows_tau() {
        let dev = Device::flex();
        let c = cam(Vec3::ZERO);
        let gt = plane_depth(&c);
        // half the pixels exact, half a floater 30 % in front
        let pred: Vec<f32> = gt.iter().enumerate().map(|(i, d)| if i % 2 == 0 { *d } else { 0.7 * d }).collect();
        let v = LossView {
            camera: &c,
            depth: float(pred, [24, 32], &dev),
            confidence: Tensor::full([24, 32], 0.5, &dev),
            valid: Tensor::ones([24, 32], &dev),
            gt_depth: float(gt, [24, 32], &dev),
            gt_normal: Tensor::zeros([3, 24, 32], &dev),
            scale: 2.0,
            prior: None,
            judging: ConfidenceJudging::whole_view(2.0),
        };
        let r: f32 = robust_depth(&v).into_scalar();
        // exact pixels cost 0, the floaters (error >> tau) cost ~1 each
        assert!((r - 0.5).abs() < 1e-3, "{r}");
        let t = crate::model::util::to_vec(keep_target(&v));
        assert!(t.iter().enumerate().all(|(i, &k)| k == if i % 2 == 0 { 1.0 } else { 0.0 }));
        // C = 0.5 everywhere: ln 2 whatever the balance
        let b: f32 = confidence_bce(&v).into_scalar();
        assert!((b - std::f32::consts::LN_2).abs() < 1e-4, "{b}");
        // Judging the prior instead: exact on the odd pixels, missing on every fourth.
        let gt = plane_depth(&c);
        let prior: Vec<f32> = gt
            .iter()
            .enumerate()
            .map(|(i, d)| {
                if i % 4 == 0 {
                    0.0
                } else if i % 2 == 1 {
                    *d
                } else {
                    1.3 * d
                }
            })
            .collect();
        let v = LossView { prior: Some(float(prior, [24, 32], &dev)), ..v };
        let t = crate::model::util::to_vec(keep_target(&v));
        assert!(t.iter().enumerate().all(|(i, &k)| k == if i % 2 == 1 { 1.0 } else { 0.0 }), "the prior's target");
    }

    #[test]
    fn the_confidence_loss_ignores_pixels_outside_the_judged_region() {
        let dev = Device::flex();
        let c = cam(Vec3::ZERO);
        let gt = plane_depth(&c);
        let n = gt.len();
        // Left half (x < 16): exact depth, confident. Right half: 30 % off, and confident too.
        let pred: Vec<f32> = gt.iter().enumerate().map(|(i, d)| if i % 32 < 16 { *d } else { 0.7 * d }).collect();
        let left: Vec<f32> = (0..n).map(|i| if i % 32 < 16 { 1.0 } else { 0.0 }).collect();
        let mk = |judging: ConfidenceJudging| LossView {
            camera: &c,
            depth: float(pred.clone(), [24, 32], &dev),
            confidence: Tensor::full([24, 32], 0.9, &dev),
            valid: Tensor::ones([24, 32], &dev),
            gt_depth: float(gt.clone(), [24, 32], &dev),
            gt_normal: Tensor::zeros([3, 24, 32], &dev),
            scale: 2.0,
            prior: None,
            judging,
        };
        // Judged everywhere: the confident wrong half costs -ln(0.1) at half weight.
        let all: f32 = confidence_bce(&mk(ConfidenceJudging::whole_view(2.0))).into_scalar();
        assert!((all - 0.5 * (-(0.9f32.ln()) - 0.1f32.ln())).abs() < 1e-3, "{all}");
        // Judged on the left half only: every judged pixel is a keep, confidently kept
        // (the share clamps at 0.99, so the keep weight is 0.5 / 0.99).
        let region = ConfidenceJudging { region: Some(float(left.clone(), [24, 32], &dev)), tolerance: 0.02 };
        let v = mk(region);
        let t = crate::model::util::to_vec(keep_target(&v));
        assert_eq!(t, left, "keeps only inside the region");
        let some: f32 = confidence_bce(&v).into_scalar();
        assert!((some - 0.5 / 0.99 * -(0.9f32.ln())).abs() < 1e-4, "{some}");
        // A region without pixels costs nothing.
        let none = ConfidenceJudging { region: Some(Tensor::zeros([24, 32], &dev)), tolerance: 0.02 };
        let z: f32 = confidence_bce(&mk(none)).into_scalar();
        assert_eq!(z, 0.0);
        // The tolerance decides: 30 % off at depth ~2.2 is within 1.0, so all keep.
        let loose = mk(ConfidenceJudging { region: None, tolerance: 1.0 });
        assert!(crate::model::util::to_vec(keep_target(&loose)).iter().all(|&k| k == 1.0));
    }
}
