//! The differentiable 3DGS render used for fitting: the same forward pass as
//! [`crate::render::render`] (gsplat "classic": clamped-Jacobian EWA, `eps2d`, opacity-aware
//! extents, 16x16 depth-sorted tiles, alpha cap, 1/255 cut-off, transmittance stop) for
//! RGB + alpha, and its exact backward pass.
//!
//! Everything is generic over [`Real`] so one implementation runs in `f32` (fitting) and
//! in `f64` (finite-difference checks). Parameters are the raw quantities an optimiser
//! moves ([`GaussianParams`]): means, log-scales, unnormalised `(w, x, y, z)` quaternions,
//! opacity logits and 16 SH coefficients per Gaussian (the active degree is a setting).
//!
//! Determinism: the forward and backward run in parallel over bands of tiles; every
//! tile writes its per-Gaussian partial gradients into its own slots of the intersection
//! list, and the per-Gaussian sums are taken in list order afterwards, so the gradients
//! are bit-identical for any thread count.
//!
//! Devices: the per-pixel half (compositing and its backward) may run elsewhere through
//! [`TileRaster`] ([`forward_with`] / [`backward_with`]; the GPU's is
//! `crate::gpu::GpuTileRaster`); projection, binning and the per-Gaussian sums always run
//! here, so both devices share the tile lists and the projection's backward.
//!
//! Conventions as in [`crate::render`]: OpenCV camera, world-to-camera pose, pixel centres
//! at `(u + 0.5, v + 0.5)`, images `H x W x 3` row-major.

mod math;
mod project;
mod raster;

pub use project::Projected;
pub use raster::{Composited, Grad2d, TileBins};

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::render::{RenderSettings, TILE};
use crate::scene::{GaussianScene, sh};
use rayon::prelude::*;

/// A float type the differentiable renderer runs in (`f32` or `f64`).
pub trait Real: num_traits::Float + Send + Sync + std::fmt::Debug + Default + std::iter::Sum + 'static {
    /// Converts a constant.
    fn of(v: f64) -> Self;
    /// Widens to f64.
    fn f64(self) -> f64;
}

impl Real for f32 {
    #[inline(always)]
    fn of(v: f64) -> f32 {
        v as f32
    }
    #[inline(always)]
    fn f64(self) -> f64 {
        self as f64
    }
}

impl Real for f64 {
    #[inline(always)]
    fn of(v: f64) -> f64 {
        v
    }
    #[inline(always)]
    fn f64(self) -> f64 {
        self
    }
}

/// SH coefficients stored per Gaussian (degree 3), whatever degree is active.
pub const SH_STORED: usize = 16;

/// Trainable Gaussians in raw (unactivated) form, as INRIA 3DGS and gsplat optimise them.
/// Every array has `len()` entries except `sh` (`len() * SH_STORED`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GaussianParams<F> {
    /// Centres, scene units.
    pub means: Vec<[F; 3]>,
    /// Natural log of the per-axis standard deviations.
    pub log_scales: Vec<[F; 3]>,
    /// `(w, x, y, z)`, any non-zero norm: normalised inside the render.
    pub quats: Vec<[F; 4]>,
    /// `logit(opacity)`.
    pub opacity_logits: Vec<F>,
    /// `sh[i * 16 + k]` is coefficient `k` (RGB) of Gaussian `i`.
    pub sh: Vec<[F; 3]>,
}

impl<F: Real> GaussianParams<F> {
    /// Number of Gaussians.
    pub fn len(&self) -> usize {
        self.means.len()
    }

    /// Whether there is no Gaussian.
    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    /// Zeroed parameters (a gradient accumulator) for `n` Gaussians.
    pub fn zeros(n: usize) -> Self {
        let z = F::zero();
        GaussianParams {
            means: vec![[z; 3]; n],
            log_scales: vec![[z; 3]; n],
            quats: vec![[z; 4]; n],
            opacity_logits: vec![z; n],
            sh: vec![[z; 3]; n * SH_STORED],
        }
    }

    /// Raw parameters of an activated scene (`log` of the scales, `logit` of the
    /// opacities clamped to `[1e-6, 1 - 1e-6]`, SH padded to 16 coefficients).
    pub fn from_scene(scene: &GaussianScene) -> Self {
        let n = scene.len();
        let mut sh = vec![[F::zero(); 3]; n * SH_STORED];
        for i in 0..n {
            for (j, c) in scene.sh_of(i).iter().enumerate().take(SH_STORED) {
                sh[i * SH_STORED + j] = c.map(|v| F::of(v as f64));
            }
        }
        GaussianParams {
            means: scene.means.iter().map(|m| m.to_array().map(|v| F::of(v as f64))).collect(),
            log_scales: scene.scales.iter().map(|s| s.to_array().map(|v| F::of((v.max(1e-12) as f64).ln()))).collect(),
            quats: scene.rotations.iter().map(|q| [q.w, q.x, q.y, q.z].map(|v| F::of(v as f64))).collect(),
            opacity_logits: scene
                .opacities
                .iter()
                .map(|&o| {
                    let o = (o as f64).clamp(1e-6, 1.0 - 1e-6);
                    F::of((o / (1.0 - o)).ln())
                })
                .collect(),
            sh,
        }
    }

    /// The activated scene, keeping SH coefficients up to `sh_degree`.
    pub fn to_scene(&self, sh_degree: u32) -> GaussianScene {
        let k = sh::coeffs_for_degree(sh_degree);
        let f = |v: F| v.f64() as f32;
        let mut scene = GaussianScene { sh_degree, ..Default::default() };
        for i in 0..self.len() {
            scene.means.push(glam::Vec3::from_array(self.means[i].map(f)));
            scene.scales.push(glam::Vec3::from_array(self.log_scales[i].map(|v| v.exp().f64() as f32)));
            let q = self.quats[i].map(f);
            scene.rotations.push(crate::scene::quat_from_wxyz_normalized(q[0], q[1], q[2], q[3]));
            let o = self.opacity_logits[i].f64();
            scene.opacities.push((1.0 / (1.0 + (-o).exp())) as f32);
            for j in 0..k {
                scene.sh.push(self.sh[i * SH_STORED + j].map(f));
            }
        }
        scene
    }

    /// Keeps the Gaussians where `keep[i]`, in order.
    pub fn retain(&mut self, keep: &[bool]) {
        fn filt<T: Copy>(v: &mut Vec<T>, keep: &[bool], per: usize) {
            let mut w = 0;
            for i in 0..keep.len() {
                if keep[i] {
                    for j in 0..per {
                        v[w * per + j] = v[i * per + j];
                    }
                    w += 1;
                }
            }
            v.truncate(w * per);
        }
        filt(&mut self.means, keep, 1);
        filt(&mut self.log_scales, keep, 1);
        filt(&mut self.quats, keep, 1);
        filt(&mut self.opacity_logits, keep, 1);
        filt(&mut self.sh, keep, SH_STORED);
    }

    /// Appends Gaussian `i` of `other`.
    pub fn push_from(&mut self, other: &GaussianParams<F>, i: usize) {
        self.means.push(other.means[i]);
        self.log_scales.push(other.log_scales[i]);
        self.quats.push(other.quats[i]);
        self.opacity_logits.push(other.opacity_logits[i]);
        self.sh.extend_from_slice(&other.sh[i * SH_STORED..(i + 1) * SH_STORED]);
    }

    /// Whether every value is finite.
    pub fn all_finite(&self) -> bool {
        self.means.iter().flatten().chain(self.log_scales.iter().flatten()).chain(self.quats.iter().flatten()).all(|v| v.is_finite())
            && self.opacity_logits.iter().all(|v| v.is_finite())
            && self.sh.iter().flatten().all(|v| v.is_finite())
    }
}

/// Whether the view direction feeding the SH colour is differentiated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ViewDirGradient {
    /// Colour gradients reach the means through the view direction too (INRIA 3DGS).
    #[default]
    Full,
    /// The view direction is a constant (gsplat's reference gradients, brush).
    Detached,
}

/// Which pixels a Gaussian may touch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SplatExtent {
    /// gsplat >= 1.0 (and the product forward pass): the opacity-aware ellipse outside
    /// which alpha < 1/255.
    #[default]
    OpacityAware,
    /// Early gsplat (and the reference gradients in `golden/grads`): every pixel of the
    /// tiles within `ceil(3 sigma_max)` of the centre.
    ThreeSigmaTiles,
}

/// Settings of the differentiable render.
#[derive(Debug, Clone, Copy)]
pub struct GradSettings {
    /// The rasterizer constants, as in the product forward pass (`depth`/`mask_alpha` unused).
    pub render: RenderSettings,
    /// SH degree in use (0..=3); higher stored coefficients get zero gradient.
    pub sh_degree: u32,
    pub view_dir: ViewDirGradient,
    pub extent: SplatExtent,
}

impl Default for GradSettings {
    fn default() -> Self {
        GradSettings { render: RenderSettings::default(), sh_degree: 3, view_dir: ViewDirGradient::Full, extent: SplatExtent::OpacityAware }
    }
}

/// A pinhole camera in the renderer's float type (world-to-camera pose).
#[derive(Debug, Clone, Copy)]
pub struct CameraF<F> {
    pub width: u32,
    pub height: u32,
    pub fx: F,
    pub fy: F,
    pub cx: F,
    pub cy: F,
    /// World-to-camera rotation, row-major.
    pub rotation: [[F; 3]; 3],
    pub translation: [F; 3],
    /// Camera centre, world frame.
    pub centre: [F; 3],
}

impl<F: Real> CameraF<F> {
    pub fn new(cam: &Camera) -> Self {
        let c = |v: f32| F::of(v as f64);
        let r = cam.rotation;
        // glam is column-major: row i, column j is col(j)[i]. Work in f64 for the centre.
        let rot64: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| r.col(j)[i] as f64));
        let t64 = cam.translation.to_array().map(|v| v as f64);
        let centre: [f64; 3] = std::array::from_fn(|j| -(0..3).map(|i| rot64[i][j] * t64[i]).sum::<f64>());
        CameraF {
            width: cam.width,
            height: cam.height,
            fx: c(cam.fx),
            fy: c(cam.fy),
            cx: c(cam.cx),
            cy: c(cam.cy),
            rotation: rot64.map(|row| row.map(F::of)),
            translation: t64.map(F::of),
            centre: centre.map(F::of),
        }
    }
}

/// The forward pass and what its backward needs.
pub struct Forward<F> {
    pub width: u32,
    pub height: u32,
    /// Composited RGB including the background, `H x W x 3`.
    pub rgb: Vec<F>,
    /// Accumulated opacity `1 - T`, `H x W`.
    pub alpha: Vec<F>,
    /// The projected (visible) Gaussians.
    pub splats: Vec<Projected<F>>,
    bins: raster::TileBins,
    /// Per pixel: transmittance after the last contributor.
    final_t: Vec<F>,
    /// Per pixel: one past the tile-list position of its last contributor.
    last: Vec<u32>,
    camera: CameraF<F>,
    settings: GradSettings,
}

impl<F> Forward<F> {
    /// Gaussian-tile pairs rasterized.
    pub fn intersections(&self) -> usize {
        self.bins.items.len()
    }

    /// The tile lists composited.
    pub fn bins(&self) -> &TileBins {
        &self.bins
    }

    /// Per pixel (`H x W`): the transmittance after the last contributor.
    pub fn final_transmittance(&self) -> &[F] {
        &self.final_t
    }

    /// Per pixel (`H x W`): one past the tile-list position of its last contributor.
    pub fn last_contributor(&self) -> &[u32] {
        &self.last
    }
}

/// Gradients of a scalar loss with respect to the parameters, plus per-Gaussian screen
/// quantities for density control.
#[derive(Debug, Clone)]
pub struct Gradients<F> {
    /// Same layout as the parameters.
    pub params: GaussianParams<F>,
    /// Gradient w.r.t. each Gaussian's projected centre, pixels (zero if not visible).
    pub mean2d: Vec<[F; 2]>,
    /// Gradient w.r.t. each Gaussian's conic `(a, b, c)` (zero if not visible).
    pub conic: Vec<[F; 3]>,
    /// Sum over pixels of each Gaussian's blend weight `alpha * T` (its share of the image).
    pub weight: Vec<F>,
    /// Screen radius in pixels (max of the two half extents), 0 if not visible.
    pub radius: Vec<F>,
}

/// The per-pixel half of the differentiable render, which another device may run:
/// compositing the binned splats and its backward (one [`Grad2d`] per intersection).
/// Projection, binning, the per-Gaussian sums and the projection's backward stay on the
/// CPU ([`forward_with`], [`backward_with`]). An implementation gives the CPU's results up
/// to float rounding (the GPU's: `crate::gpu::GpuTileRaster`).
pub trait TileRaster {
    /// Composites `splats` (binned by `bins`) into a `width x height` image.
    fn composite(&self, splats: &[Projected<f32>], bins: &TileBins, width: u32, height: u32, s: &RenderSettings) -> Result<Composited<f32>>;

    /// The backward of [`TileRaster::composite`] from its `final_t` and `last`: `v_rgb` is
    /// dL/d(rgb) (`H x W x 3`), `v_alpha` dL/d(alpha) (`H x W`) if the loss reads alpha.
    #[allow(clippy::too_many_arguments)]
    fn composite_backward(
        &self,
        splats: &[Projected<f32>],
        bins: &TileBins,
        final_t: &[f32],
        last: &[u32],
        width: u32,
        height: u32,
        s: &RenderSettings,
        v_rgb: &[f32],
        v_alpha: Option<&[f32]>,
    ) -> Result<Vec<Grad2d<f32>>>;
}

/// Renders RGB and alpha of `params` from `cam`.
pub fn forward<F: Real>(params: &GaussianParams<F>, cam: &Camera, settings: &GradSettings) -> Forward<F> {
    let camera = CameraF::new(cam);
    let splats = project::project_all(params, &camera, settings);
    let bins = raster::bin(&splats, cam.width.div_ceil(TILE), cam.height.div_ceil(TILE));
    let c = raster::composite(&splats, &bins, &camera, &settings.render);
    Forward { width: cam.width, height: cam.height, rgb: c.rgb, alpha: c.alpha, splats, bins, final_t: c.final_t, last: c.last, camera, settings: *settings }
}

/// [`forward`] with the compositing on `raster` (a GPU); projection and binning on the CPU.
pub fn forward_with(params: &GaussianParams<f32>, cam: &Camera, settings: &GradSettings, raster: &dyn TileRaster) -> Result<Forward<f32>> {
    let camera = CameraF::new(cam);
    let splats = project::project_all(params, &camera, settings);
    let bins = raster::bin(&splats, cam.width.div_ceil(TILE), cam.height.div_ceil(TILE));
    let c = raster.composite(&splats, &bins, cam.width, cam.height, &settings.render)?;
    let npx = (cam.width * cam.height) as usize;
    if c.rgb.len() != 3 * npx || c.alpha.len() != npx || c.final_t.len() != npx || c.last.len() != npx {
        return Err(Error::Gpu(format!("the compositing of '{}' returned planes of the wrong size", cam.name)));
    }
    Ok(Forward {
        width: cam.width,
        height: cam.height,
        rgb: c.rgb,
        alpha: c.alpha,
        splats,
        bins,
        final_t: c.final_t,
        last: c.last,
        camera,
        settings: *settings,
    })
}

fn check_upstream<F>(fwd: &Forward<F>, v_rgb: &[F], v_alpha: Option<&[F]>) {
    let npx = (fwd.width * fwd.height) as usize;
    assert_eq!(v_rgb.len(), npx * 3, "v_rgb must be H x W x 3");
    if let Some(a) = v_alpha {
        assert_eq!(a.len(), npx, "v_alpha must be H x W");
    }
}

/// The backward pass: `v_rgb` is dL/d(rgb) (`H x W x 3`), `v_alpha` dL/d(alpha) (`H x W`)
/// if the loss reads alpha.
pub fn backward<F: Real>(params: &GaussianParams<F>, fwd: &Forward<F>, v_rgb: &[F], v_alpha: Option<&[F]>) -> Gradients<F> {
    check_upstream(fwd, v_rgb, v_alpha);
    let slots = raster::rasterize_backward(&fwd.splats, &fwd.bins, &fwd.final_t, &fwd.last, &fwd.camera, &fwd.settings.render, v_rgb, v_alpha);
    gradients_from_slots(params, fwd, &slots)
}

/// [`backward`] with the compositing's backward on `raster` (any forward, CPU or not).
pub fn backward_with(
    params: &GaussianParams<f32>,
    fwd: &Forward<f32>,
    v_rgb: &[f32],
    v_alpha: Option<&[f32]>,
    raster: &dyn TileRaster,
) -> Result<Gradients<f32>> {
    check_upstream(fwd, v_rgb, v_alpha);
    let slots = raster.composite_backward(&fwd.splats, &fwd.bins, &fwd.final_t, &fwd.last, fwd.width, fwd.height, &fwd.settings.render, v_rgb, v_alpha)?;
    if slots.len() != fwd.bins.items.len() {
        return Err(Error::Gpu(format!("the compositing's backward returned {} slots for {} intersections", slots.len(), fwd.bins.items.len())));
    }
    Ok(gradients_from_slots(params, fwd, &slots))
}

/// Sums the per-intersection slots per splat (in list order: deterministic whatever the
/// thread count) and back-propagates through the projection.
fn gradients_from_slots<F: Real>(params: &GaussianParams<F>, fwd: &Forward<F>, slots: &[Grad2d<F>]) -> Gradients<F> {
    let mut g2 = vec![Grad2d::<F>::default(); fwd.splats.len()];
    for (slot, &s) in slots.iter().zip(&fwd.bins.items) {
        g2[s as usize].add(slot);
    }
    let n = params.len();
    let mut out = Gradients {
        params: GaussianParams::zeros(n),
        mean2d: vec![[F::zero(); 2]; n],
        conic: vec![[F::zero(); 3]; n],
        weight: vec![F::zero(); n],
        radius: vec![F::zero(); n],
    };
    let per: Vec<project::ParamGrad<F>> = fwd
        .splats
        .par_iter()
        .zip(g2.par_iter())
        .with_min_len(256)
        .map(|(sp, g)| project::project_backward(params, sp, g, &fwd.camera, &fwd.settings))
        .collect();
    for ((sp, g), pg) in fwd.splats.iter().zip(&g2).zip(per) {
        let i = sp.index as usize;
        out.mean2d[i] = g.mean;
        out.conic[i] = g.conic;
        out.weight[i] = g.weight;
        out.radius[i] = sp.radius[0].max(sp.radius[1]);
        out.params.means[i] = pg.mean;
        out.params.log_scales[i] = pg.log_scale;
        out.params.quats[i] = pg.quat;
        out.params.opacity_logits[i] = pg.opacity_logit;
        out.params.sh[i * SH_STORED..(i + 1) * SH_STORED].copy_from_slice(&pg.sh);
    }
    out
}
