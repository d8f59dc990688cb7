//! The 3DGS forward pass on the CPU, as gsplat does it, with geometry outputs.
//!
//! Per view it produces RGB, alpha, expected depth, median depth, world-frame normals and
//! a validity mask. Conventions: OpenCV camera, pixel centres at `(u + 0.5, v + 0.5)`,
//! depth is camera z in scene units, 0 where invalid; planes are row-major, `H x W`
//! (`H x W x 3` interleaved for RGB and normals).

pub mod grad;
mod npy;
mod project;
pub(crate) mod rasterize;

pub use npy::{decode_npy_f32, read_npy_f32, write_npy_f32};
pub use project::{ProjectedSplat, project_scene};

use crate::camera::Camera;
use crate::scene::GaussianScene;

/// How a Gaussian's depth at a pixel is defined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GaussianDepth {
    /// The depth where the pixel ray meets the plane through the Gaussian's centre
    /// spanned by its two largest axes (RaDe-GS style), clamped to within three standard
    /// deviations of the centre depth. Accurate for flat, surface-aligned Gaussians.
    #[default]
    Plane,
    /// The camera-frame z of the Gaussian's centre, constant over its footprint
    /// (gsplat's `"D"`/`"ED"` render modes).
    Center,
    /// The depth where the Gaussian's density peaks along the pixel ray (the ray-Gaussian
    /// intersection of Gaussian Opacity Fields): `t = (d' S^-1 mu) / (d' S^-1 d)` for the ray
    /// `t d` with `d.z = 1`, clamped like `Plane`. It becomes the plane intersection as a
    /// Gaussian flattens and the centre's projection onto the ray as it becomes round, so
    /// it needs no choice between the two per Gaussian.
    Peak,
}

/// Rasterizer constants. Defaults follow gsplat (`eps2d = 0.3`, near plane 0.01,
/// alpha cut-off 1/255, stop at transmittance 1e-4) with the INRIA alpha cap 0.99.
#[derive(Debug, Clone, Copy)]
pub struct RenderSettings {
    /// Upper bound of a Gaussian's alpha at a pixel.
    pub max_alpha: f32,
    /// Contributions with alpha below this are skipped.
    pub alpha_threshold: f32,
    /// A pixel stops once its transmittance would fall to or below this (that Gaussian
    /// excluded).
    pub transmittance_stop: f32,
    /// Low-pass dilation added to the 2D covariance diagonal, pixels^2.
    pub eps2d: f32,
    /// Gaussians with centre z below this are culled.
    pub near: f32,
    /// Background colour composited behind the splats.
    pub background: [f32; 3],
    /// Depth definition for the depth outputs.
    pub depth: GaussianDepth,
    /// A second definition whose median depth is rendered too
    /// ([`RenderOutput::depth_median_alt`]): the other hypothesis that the `consistent`
    /// depth chooses between per pixel. `None`: not rendered.
    pub alt_depth: Option<GaussianDepth>,
    /// The mask is set where accumulated alpha reaches this value.
    pub mask_alpha: f32,
}

impl Default for RenderSettings {
    fn default() -> Self {
        RenderSettings {
            max_alpha: 0.99,
            alpha_threshold: 1.0 / 255.0,
            transmittance_stop: 1e-4,
            eps2d: 0.3,
            near: 0.01,
            background: [0.0; 3],
            depth: GaussianDepth::Plane,
            alt_depth: None,
            mask_alpha: 0.5,
        }
    }
}

/// Tile edge, pixels.
pub const TILE: u32 = 16;

/// The per-view render products.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOutput {
    pub width: u32,
    pub height: u32,
    /// Linear RGB in `[0, 1]` (plus background), `H x W x 3`.
    pub rgb: Vec<f32>,
    /// Accumulated opacity `1 - T`, `H x W`.
    pub alpha: Vec<f32>,
    /// `sum(w_i z_i) / sum(w_i)`, 0 where alpha is 0.
    pub depth_expected: Vec<f32>,
    /// Depth of the Gaussian at which accumulated opacity first reaches 0.5; 0 if never.
    pub depth_median: Vec<f32>,
    /// The median depth under [`RenderSettings::alt_depth`] (the same Gaussian as
    /// `depth_median`, another depth definition), `H x W`; empty when not requested (and
    /// for priors that arrive from outside).
    pub depth_median_alt: Vec<f32>,
    /// Alpha-blended unit normals (each Gaussian's shortest axis, facing the camera),
    /// world frame, `H x W x 3`; zero where alpha is 0.
    pub normal: Vec<f32>,
    /// Valid geometry: alpha >= `mask_alpha` and a median depth exists.
    pub mask: Vec<bool>,
    /// Gaussians that survived culling.
    pub visible: usize,
    /// Gaussian-tile pairs rasterized.
    pub intersections: usize,
}

impl RenderOutput {
    /// Pixel count.
    pub fn pixels(&self) -> usize {
        (self.width * self.height) as usize
    }

    /// RGB as 8-bit sRGB-agnostic bytes (values clamped to `[0, 1]`, rounded).
    pub fn rgb_u8(&self) -> Vec<u8> {
        self.rgb.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect()
    }

    /// The chosen depth plane, masked by `mask` (0 elsewhere).
    pub fn masked_depth(&self, which: DepthChoice) -> Vec<f32> {
        let d = match which {
            DepthChoice::Median => &self.depth_median,
            DepthChoice::Expected => &self.depth_expected,
        };
        d.iter().zip(&self.mask).map(|(&z, &m)| if m { z } else { 0.0 }).collect()
    }

    /// The expected depth where it says something of its own (`H x W`), or empty for priors
    /// that arrive from outside with one depth plane, where `depth_expected` is a copy of
    /// `depth_median` ([`crate::transport`]): there the spread between the two is
    /// unknown, not zero.
    pub fn known_expected_depth(&self) -> &[f32] {
        if self.depth_expected == self.depth_median { &[] } else { &self.depth_expected }
    }

    /// [`Self::depth_median_alt`] masked by `mask`, or `None` when it was not rendered.
    pub fn masked_alt_median(&self) -> Option<Vec<f32>> {
        (self.depth_median_alt.len() == self.mask.len()).then(|| self.depth_median_alt.iter().zip(&self.mask).map(|(&z, &m)| if m { z } else { 0.0 }).collect())
    }
}

/// Which rendered depth to fuse.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum DepthChoice {
    #[default]
    Median,
    Expected,
}

/// Renders `scene` from `camera`.
pub fn render(scene: &GaussianScene, camera: &Camera, settings: &RenderSettings) -> RenderOutput {
    let splats = project_scene(scene, camera, settings);
    rasterize::rasterize(&splats, camera, settings)
}

/// Writes `rgb.png` and the float planes as `.npy` into `dir`.
pub fn write_render_outputs(out: &RenderOutput, dir: &std::path::Path) -> crate::Result<()> {
    use crate::error::Error;
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let (w, h) = (out.width as usize, out.height as usize);
    let png = dir.join("rgb.png");
    image::save_buffer(&png, &out.rgb_u8(), out.width, out.height, image::ColorType::Rgb8).map_err(|e| Error::input(&png, format!("cannot write PNG: {e}")))?;
    write_npy_f32(&dir.join("depth_median.npy"), &[h, w], &out.depth_median)?;
    write_npy_f32(&dir.join("depth_expected.npy"), &[h, w], &out.depth_expected)?;
    write_npy_f32(&dir.join("normal.npy"), &[h, w, 3], &out.normal)?;
    write_npy_f32(&dir.join("alpha.npy"), &[h, w], &out.alpha)?;
    let mask: Vec<f32> = out.mask.iter().map(|&m| m as u8 as f32).collect();
    write_npy_f32(&dir.join("mask.npy"), &[h, w], &mask)?;
    Ok(())
}
