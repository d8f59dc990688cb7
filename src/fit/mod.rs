//! `fit`: a 3DGS trainer on the CPU (the INRIA recipe on the product's differentiable
//! render), so the project has rendering-oriented splats of scenes with known geometry.
//!
//! One iteration renders one training view ([`crate::render::grad`]), scores it with
//! `(1 - 0.2) L1 + 0.2 (1 - SSIM)`, back-propagates to every Gaussian parameter and takes
//! an Adam step with per-group learning rates (positions scaled by the scene extent with
//! exponential decay). Adaptive density control clones and splits by view-space gradient,
//! prunes by opacity and size, and resets opacities; the SH degree rises step-wise to 3.
//! The schedule is INRIA's for 30k iterations, scaled to the requested count.
//!
//! Runs are deterministic for a given seed and thread count, and resume from a
//! checkpoint bit for bit ([`Fitter::save_checkpoint`]).

pub mod adam;
mod checkpoint;
pub mod dataset;
pub mod density;
pub mod init;
pub mod loss;

use crate::error::{Error, Result};
use crate::render::RenderSettings;
use crate::render::grad::{self, GaussianParams, GradSettings, ViewDirGradient};
use crate::scene::GaussianScene;
use adam::{Adam, LearningRates};
use dataset::FitView;
use density::{DensifyParams, DensityStats};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

/// What to fit and how. Learning rates are INRIA's defaults.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct FitConfig {
    /// Optimisation steps (one view each).
    pub iterations: u32,
    /// Final Gaussian count cap: importance pruning at the end keeps the most-used ones.
    pub max_gaussians: Option<usize>,
    /// Background colour composited behind the splats (and behind image alpha).
    pub background: [f32; 3],
    /// Every `test_every`-th view (0, k, 2k, ...) is held out and scored; 0 = none.
    pub test_every: usize,
    pub seed: u64,
    /// Weight of the D-SSIM term.
    pub lambda_dssim: f32,
    /// Highest SH degree (0..=3).
    pub max_sh_degree: u32,
    pub position_lr_init: f32,
    pub position_lr_final: f32,
    pub feature_lr: f32,
    pub opacity_lr: f32,
    pub scaling_lr: f32,
    pub rotation_lr: f32,
    /// Mean NDC gradient that triggers clone/split.
    pub densify_grad_threshold: f32,
    /// Clone below, split above this fraction of the scene extent.
    pub percent_dense: f32,
}

impl Default for FitConfig {
    fn default() -> Self {
        FitConfig {
            iterations: DEFAULT_ITERATIONS,
            max_gaussians: None,
            background: [0.0; 3],
            test_every: 8,
            seed: 0,
            lambda_dssim: 0.2,
            max_sh_degree: 3,
            position_lr_init: 1.6e-4,
            position_lr_final: 1.6e-6,
            feature_lr: 2.5e-3,
            opacity_lr: 2.5e-2,
            scaling_lr: 5e-3,
            rotation_lr: 1e-3,
            densify_grad_threshold: 2e-4,
            percent_dense: 0.01,
        }
    }
}

/// The default iteration count: about ten minutes on 2 cores for 64 views of 256x256
/// (measured in the README's fit benchmark).
pub const DEFAULT_ITERATIONS: u32 = 3000;

/// Hard cap on the Gaussian count during training when no `max_gaussians` is set.
const HARD_MAX_GAUSSIANS: usize = 3_000_000;

/// The INRIA schedule (30k iterations) scaled to `iterations`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schedule {
    pub iterations: u32,
    /// Densify at iterations in `(from, until)` that are multiples of `every`.
    pub densify_from: u32,
    pub densify_until: u32,
    pub densify_every: u32,
    /// Opacity reset at multiples of this (below `densify_until`).
    pub opacity_reset_every: u32,
    /// The SH degree rises by one at multiples of this.
    pub sh_every: u32,
}

impl Schedule {
    pub fn for_iterations(iterations: u32) -> Self {
        let s = iterations as f64 / 30_000.0;
        let scaled = |v: f64, lo: u32| ((v * s).round() as u32).max(lo);
        Schedule {
            iterations,
            densify_from: scaled(500.0, 50),
            densify_until: scaled(15_000.0, 1),
            densify_every: scaled(100.0, 25).min(100),
            opacity_reset_every: scaled(3000.0, 200),
            sh_every: scaled(1000.0, 50),
        }
    }
}

/// One step's numbers.
#[derive(Debug, Clone, Copy, Default)]
pub struct StepReport {
    pub iteration: u32,
    pub loss: f32,
    pub psnr: f32,
    pub gaussians: usize,
    pub sh_degree: u32,
    pub densify: Option<density::DensifyReport>,
    /// Seconds in the forward render, the loss (L1 + SSIM and its gradient), the
    /// backward render, and the optimiser + density control.
    pub times: [f64; 4],
}

/// Scores of the held-out views.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct TestScores {
    pub views: Vec<String>,
    pub psnr: Vec<f32>,
    pub ssim: Vec<f32>,
    pub mean_psnr: f32,
    pub mean_ssim: f32,
}

/// Training state: parameters, optimiser, density statistics, the iteration reached.
pub struct Fitter {
    pub config: FitConfig,
    pub schedule: Schedule,
    pub params: GaussianParams<f32>,
    pub adam: Adam,
    pub stats: DensityStats,
    /// Iterations done.
    pub iteration: u32,
    /// Radius of the cameras around the point they look at (INRIA's "cameras extent").
    pub extent: f32,
    /// Indices of the training views (the rest are held out).
    pub train: Vec<usize>,
    pub test: Vec<usize>,
    /// Where the per-pixel compositing and its backward run (`None`: the CPU).
    raster: Option<crate::gpu::GpuTileRaster>,
}

/// Splits view indices into train and held-out test views.
pub fn split_views(n: usize, test_every: usize) -> (Vec<usize>, Vec<usize>) {
    if test_every == 0 || n < 3 {
        return ((0..n).collect(), vec![]);
    }
    let test: Vec<usize> = (0..n).filter(|i| i % test_every == 0).collect();
    let train: Vec<usize> = (0..n).filter(|i| i % test_every != 0).collect();
    (train, test)
}

impl Fitter {
    /// A fresh run from `init` Gaussians.
    pub fn new(config: FitConfig, views: &[FitView], init: GaussianParams<f32>) -> Result<Self> {
        if views.len() < 2 {
            return Err(Error::input("fit", format!("fitting needs at least two views, got {}", views.len())));
        }
        if init.is_empty() {
            return Err(Error::input("fit", "no initial Gaussians"));
        }
        if config.iterations == 0 {
            return Err(Error::input("fit", "--iterations must be at least 1"));
        }
        let (train, test) = split_views(views.len(), config.test_every);
        if train.is_empty() {
            return Err(Error::input("fit", format!("--test-every {} holds out all {} views, leaving none to train on", config.test_every, views.len())));
        }
        let train_views: Vec<FitView> = train.iter().map(|&i| views[i].clone()).collect();
        let (_, radius) = init::camera_focus(&train_views);
        let n = init.len();
        Ok(Fitter {
            schedule: Schedule::for_iterations(config.iterations),
            config,
            adam: Adam::new(n),
            stats: DensityStats::new(n),
            params: init,
            iteration: 0,
            extent: radius * 1.1,
            train,
            test,
            raster: None,
        })
    }

    /// Runs the render's compositing and its backward on `device` from now on (projection,
    /// binning, the loss and the optimiser stay on the CPU). `Wgpu` fails when no adapter
    /// opens or the shaders do not compile; the GPU's gradients equal the CPU's up to float
    /// rounding, so a checkpoint resumes on either device.
    pub fn set_device(&mut self, device: crate::gpu::ComputeDevice) -> Result<()> {
        self.raster = match device {
            crate::gpu::ComputeDevice::Cpu => None,
            crate::gpu::ComputeDevice::Wgpu => {
                let ctx = crate::gpu::GpuContext::shared()?;
                tracing::info!("fitting on the GPU: {}", ctx.describe());
                Some(crate::gpu::GpuTileRaster::new(ctx)?)
            }
        };
        Ok(())
    }

    /// The device the compositing runs on.
    pub fn device(&self) -> crate::gpu::ComputeDevice {
        if self.raster.is_some() { crate::gpu::ComputeDevice::Wgpu } else { crate::gpu::ComputeDevice::Cpu }
    }

    /// The differentiable forward render on the fitter's device.
    fn render(&self, camera: &crate::camera::Camera, settings: &GradSettings) -> Result<grad::Forward<f32>> {
        match &self.raster {
            None => Ok(grad::forward(&self.params, camera, settings)),
            Some(r) => grad::forward_with(&self.params, camera, settings, r),
        }
    }

    /// The backward of [`Fitter::render`] on the fitter's device.
    fn render_backward(&self, fwd: &grad::Forward<f32>, v_rgb: &[f32]) -> Result<grad::Gradients<f32>> {
        match &self.raster {
            None => Ok(grad::backward(&self.params, fwd, v_rgb, None)),
            Some(r) => grad::backward_with(&self.params, fwd, v_rgb, None, r),
        }
    }

    /// SH degree in use at the current iteration.
    pub fn sh_degree(&self) -> u32 {
        (self.iteration / self.schedule.sh_every).min(self.config.max_sh_degree)
    }

    fn settings(&self, sh_degree: u32) -> GradSettings {
        GradSettings {
            render: RenderSettings { background: self.config.background, ..Default::default() },
            sh_degree,
            view_dir: ViewDirGradient::Full,
            extent: Default::default(),
        }
    }

    fn learning_rates(&self) -> LearningRates {
        let t = (self.iteration as f32 / self.config.iterations.max(1) as f32).clamp(0.0, 1.0);
        let (a, b) = (self.config.position_lr_init * self.extent, self.config.position_lr_final * self.extent);
        let pos = (a.ln() * (1.0 - t) + b.ln() * t).exp();
        LearningRates {
            means: pos,
            log_scales: self.config.scaling_lr,
            quats: self.config.rotation_lr,
            opacity_logits: self.config.opacity_lr,
            sh_dc: self.config.feature_lr,
            sh_rest: self.config.feature_lr / 20.0,
        }
    }

    /// The training view of the next iteration: a fresh shuffle of the training views per
    /// epoch, seeded by (seed, epoch).
    fn next_view(&self) -> usize {
        let n = self.train.len();
        let epoch = self.iteration as usize / n;
        let mut order = self.train.clone();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(self.config.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        order.shuffle(&mut rng);
        order[self.iteration as usize % n]
    }

    /// Whether the run is complete.
    pub fn done(&self) -> bool {
        self.iteration >= self.config.iterations
    }

    /// One iteration. A non-finite loss or gradient is an error naming the iteration and
    /// the view; the state is then left as it was before the step.
    pub fn step(&mut self, views: &[FitView]) -> Result<StepReport> {
        use std::time::Instant;
        let it = self.iteration + 1;
        let view = &views[self.next_view()];
        let (w, h) = (view.camera.width, view.camera.height);
        let sh_degree = self.sh_degree();
        let settings = self.settings(sh_degree);
        let t0 = Instant::now();
        let fwd = self.render(&view.camera, &settings)?;
        let t1 = Instant::now();
        let loss = loss::photometric_loss(&fwd.rgb, &view.image, w as usize, h as usize, self.config.lambda_dssim);
        if !loss.total.is_finite() {
            return Err(Error::input("fit", format!("iteration {it}: the loss is not finite ({}) on view '{}'", loss.total, view.camera.name)));
        }
        let psnr = loss::psnr(&fwd.rgb, &view.image);
        let t2 = Instant::now();
        let g = self.render_backward(&fwd, &loss.grad)?;
        drop(fwd);
        let t3 = Instant::now();
        let sch = self.schedule;
        if it < sch.densify_until {
            self.stats.record(&g, w, h);
        }
        if !g.params.all_finite() {
            return Err(Error::input("fit", format!("iteration {it}: non-finite gradients on view '{}'", view.camera.name)));
        }
        let lr = self.learning_rates();
        self.adam.step(&mut self.params, &g.params, &lr);
        drop(g);
        let mut densify = None;
        if it < sch.densify_until && it > sch.densify_from && it.is_multiple_of(sch.densify_every) {
            let after_reset = it > sch.opacity_reset_every;
            let max_count = self.config.max_gaussians.map_or(HARD_MAX_GAUSSIANS, |m| m + m / 4);
            let dp = DensifyParams {
                grad_threshold: self.config.densify_grad_threshold,
                clone_max_scale: self.config.percent_dense * self.extent,
                min_opacity: 0.005,
                max_screen_radius: after_reset.then_some(20.0),
                max_world_scale: after_reset.then_some(0.1 * self.extent),
                max_count,
            };
            let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(self.config.seed.wrapping_add((it as u64).wrapping_mul(0xD1B5_4A32_D192_ED03)));
            densify = Some(density::densify_and_prune(&mut self.params, &mut self.adam, &mut self.stats, &dp, &mut rng));
        }
        if it < sch.densify_until && it.is_multiple_of(sch.opacity_reset_every) {
            density::reset_opacity(&mut self.params, &mut self.adam, 0.01);
        }
        self.iteration = it;
        let t4 = Instant::now();
        Ok(StepReport {
            iteration: it,
            loss: loss.total,
            psnr,
            gaussians: self.params.len(),
            sh_degree,
            densify,
            times: [(t1 - t0).as_secs_f64(), (t2 - t1).as_secs_f64(), (t3 - t2).as_secs_f64(), (t4 - t3).as_secs_f64()],
        })
    }

    /// Each Gaussian's total blend weight over the training views (how much of the
    /// images it makes): the importance used to prune to a target count.
    pub fn importance(&self, views: &[FitView]) -> Result<Vec<f32>> {
        let settings = self.settings(self.sh_degree());
        let mut total = vec![0f32; self.params.len()];
        for &i in &self.train {
            let v = &views[i];
            let fwd = self.render(&v.camera, &settings)?;
            let zero = vec![0f32; fwd.rgb.len()];
            let g = self.render_backward(&fwd, &zero)?;
            for (t, w) in total.iter_mut().zip(&g.weight) {
                *t += w;
            }
        }
        Ok(total)
    }

    /// Prunes to `max_gaussians` by importance, if over it. Returns how many were removed.
    pub fn prune_to_max(&mut self, views: &[FitView]) -> Result<usize> {
        Ok(match self.config.max_gaussians {
            Some(m) if self.params.len() > m => {
                let imp = self.importance(views)?;
                density::prune_to_count(&mut self.params, &mut self.adam, &imp, m)
            }
            _ => 0,
        })
    }

    /// PSNR and SSIM of the held-out views.
    pub fn evaluate(&self, views: &[FitView]) -> Result<TestScores> {
        let settings = self.settings(self.sh_degree());
        let mut s = TestScores::default();
        for &i in &self.test {
            let v = &views[i];
            let fwd = self.render(&v.camera, &settings)?;
            let rgb: Vec<f32> = fwd.rgb.iter().map(|x| x.clamp(0.0, 1.0)).collect();
            s.views.push(v.camera.name.clone());
            s.psnr.push(loss::psnr(&rgb, &v.image));
            s.ssim.push(loss::ssim_with_grad(&rgb, &v.image, v.camera.width as usize, v.camera.height as usize).0);
        }
        let n = s.psnr.len().max(1) as f32;
        s.mean_psnr = s.psnr.iter().sum::<f32>() / n;
        s.mean_ssim = s.ssim.iter().sum::<f32>() / n;
        Ok(s)
    }

    /// The current Gaussians as a scene (SH up to the degree in use).
    pub fn scene(&self) -> GaussianScene {
        self.params.to_scene(self.sh_degree())
    }
}
