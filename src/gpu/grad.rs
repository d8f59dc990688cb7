//! The differentiable render's compositing and its backward on the GPU
//! ([`crate::render::grad::TileRaster`]), so `fit --device wgpu` runs the per-pixel work
//! (where a fitting step spends its time) in `grad_raster.wgsl`.
//!
//! Design: the CPU projects and bins (as for its own pass: the same tile lists in the same
//! depth order), uploads the splats and lists, and gets back the image, the per-pixel
//! final transmittance and last contributor (forward), or one gradient slot per
//! Gaussian-tile intersection (backward); it then sums the slots per Gaussian in list
//! order and back-propagates through the projection, as the CPU path does. No float
//! atomics: each slot is a fixed tree reduction over the tile's 256 pixels, so the
//! GPU's gradients are deterministic on a device and equal the CPU's up to float rounding
//! (`tests/gpu.rs`).

use super::context::GpuContext;
use crate::error::{Error, Result};
use crate::render::grad::{Composited, Grad2d, Projected, TileBins, TileRaster};
use crate::render::{RenderSettings, TILE};
use std::sync::Arc;

/// Floats per gradient slot (mean 2, conic 3, colour 3, opacity, weight).
const SLOT: usize = 10;

/// The compositing pipelines of the differentiable render on one device.
pub struct GpuTileRaster {
    ctx: Arc<GpuContext>,
    forward: wgpu::ComputePipeline,
    backward: wgpu::ComputePipeline,
}

/// A stand-in for an "infinite" cut (three-sigma tiles): the whole tile, no sigma cut.
const UNBOUNDED: f32 = 1e30;

impl GpuTileRaster {
    /// Compiles the two kernels (an error names the device's complaint).
    pub fn new(ctx: Arc<GpuContext>) -> Result<Self> {
        let source = include_str!("grad_raster.wgsl");
        let c = ctx.clone();
        c.scoped("compiling the differentiable compositing shaders", || {
            Ok(GpuTileRaster {
                forward: ctx.pipeline_all_bindings("grad forward", source, "forward", 7),
                backward: ctx.pipeline_all_bindings("grad backward", source, "backward", 7),
                ctx,
            })
        })
    }

    /// The device in use.
    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// The uniform words: size, cut-offs, background.
    fn settings(width: u32, height: u32, tiles_x: u32, has_v_alpha: bool, s: &RenderSettings) -> Vec<u32> {
        let f = |v: f32| v.to_bits();
        vec![
            width,
            height,
            tiles_x,
            has_v_alpha as u32,
            f(s.max_alpha),
            f(s.alpha_threshold),
            f(s.transmittance_stop),
            0,
            f(s.background[0]),
            f(s.background[1]),
            f(s.background[2]),
            0,
        ]
    }

    /// Three vec4 per splat: (mean, reach), (conic, opacity), (colour, sigma_cut).
    fn splat_words(splats: &[Projected<f32>]) -> Vec<[f32; 4]> {
        let mut out = Vec::with_capacity(3 * splats.len());
        for sp in splats {
            let bounded = sp.sigma_cut.is_finite();
            let reach = if bounded { sp.radius } else { [UNBOUNDED; 2] };
            let cut = if bounded { sp.sigma_cut } else { UNBOUNDED };
            out.push([sp.mean[0], sp.mean[1], reach[0], reach[1]]);
            out.push([sp.conic[0], sp.conic[1], sp.conic[2], sp.opacity]);
            out.push([sp.color[0], sp.color[1], sp.color[2], cut]);
        }
        out
    }

    /// Checks that what is bound fits the device and the image matches the bins.
    fn check(&self, splats: &[Projected<f32>], bins: &TileBins, width: u32, height: u32) -> Result<()> {
        let tiles = (width.div_ceil(TILE) * height.div_ceil(TILE)) as usize;
        if bins.tiles_x != width.div_ceil(TILE) || bins.offsets.len() != tiles + 1 {
            return Err(Error::Gpu(format!("tile bins of {} tiles do not fit a {width}x{height} image", bins.offsets.len().saturating_sub(1))));
        }
        let biggest = [splats.len() as u64 * 48, bins.items.len() as u64 * SLOT as u64 * 4, width as u64 * height as u64 * 16];
        let max = self.ctx.max_binding();
        if let Some(b) = biggest.iter().find(|&&b| b > max) {
            return Err(Error::Gpu(format!("the differentiable render needs a {} MiB buffer, the device binds at most {} MiB", b >> 20, max >> 20)));
        }
        Ok(())
    }
}

impl TileRaster for GpuTileRaster {
    fn composite(&self, splats: &[Projected<f32>], bins: &TileBins, width: u32, height: u32, s: &RenderSettings) -> Result<Composited<f32>> {
        self.check(splats, bins, width, height)?;
        self.ctx.scoped("compositing for the differentiable render", || {
            let ctx = &self.ctx;
            let npx = (width * height) as usize;
            let tiles = bins.offsets.len() as u32 - 1;
            let set = ctx.uniform_with("grad settings", bytemuck::cast_slice(&Self::settings(width, height, bins.tiles_x, false, s)));
            let sp = ctx.storage_with("grad splats", bytemuck::cast_slice(&Self::splat_words(splats)));
            let items = ctx.storage_with("grad items", bytemuck::cast_slice(&bins.items));
            let offsets = ctx.storage_with("grad offsets", bytemuck::cast_slice(&bins.offsets));
            let pix = ctx.storage("grad pixels", npx as u64 * 16);
            let last = ctx.storage("grad last", npx as u64 * 4);
            let dummy = ctx.storage("dummy", 4);
            ctx.submit_pass(&self.forward, &[&set, &sp, &items, &offsets, &pix, &last, &dummy, &dummy], tiles);
            let planes: Vec<f32> = bytemuck::pod_collect_to_vec(&ctx.read(&pix, npx as u64 * 16)?);
            let last: Vec<u32> = bytemuck::pod_collect_to_vec(&ctx.read(&last, npx as u64 * 4)?);
            let final_t = planes[3 * npx..].to_vec();
            let alpha = final_t.iter().map(|t| 1.0 - t).collect();
            Ok(Composited { rgb: planes[..3 * npx].to_vec(), alpha, final_t, last })
        })
    }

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
    ) -> Result<Vec<Grad2d<f32>>> {
        self.check(splats, bins, width, height)?;
        let npx = (width * height) as usize;
        if final_t.len() != npx || last.len() != npx || v_rgb.len() != 3 * npx || v_alpha.is_some_and(|a| a.len() != npx) {
            return Err(Error::Gpu(format!("the backward of a {width}x{height} render got planes of the wrong size")));
        }
        if bins.items.is_empty() {
            return Ok(Vec::new());
        }
        self.ctx.scoped("the differentiable render's backward", || {
            let ctx = &self.ctx;
            let tiles = bins.offsets.len() as u32 - 1;
            let set = ctx.uniform_with("grad settings", bytemuck::cast_slice(&Self::settings(width, height, bins.tiles_x, v_alpha.is_some(), s)));
            let sp = ctx.storage_with("grad splats", bytemuck::cast_slice(&Self::splat_words(splats)));
            let items = ctx.storage_with("grad items", bytemuck::cast_slice(&bins.items));
            let offsets = ctx.storage_with("grad offsets", bytemuck::cast_slice(&bins.offsets));
            // Only the transmittance plane is read: rgb left zero.
            let mut pix_data = vec![0f32; 4 * npx];
            pix_data[3 * npx..].copy_from_slice(final_t);
            let pix = ctx.storage_with("grad pixels", bytemuck::cast_slice(&pix_data));
            let last_buf = ctx.storage_with("grad last", bytemuck::cast_slice(last));
            let mut up = Vec::with_capacity(4 * npx);
            up.extend_from_slice(v_rgb);
            up.extend_from_slice(v_alpha.unwrap_or(&[]));
            let upstream = ctx.storage_with("grad upstream", bytemuck::cast_slice(&up));
            let bytes = (bins.items.len() * SLOT * 4) as u64;
            let slots = ctx.storage("grad slots", bytes);
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            enc.clear_buffer(&slots, 0, None);
            ctx.queue.submit([enc.finish()]);
            ctx.submit_pass(&self.backward, &[&set, &sp, &items, &offsets, &pix, &last_buf, &upstream, &slots], tiles);
            let flat: Vec<f32> = bytemuck::pod_collect_to_vec(&ctx.read(&slots, bytes)?);
            Ok(flat
                .chunks_exact(SLOT)
                .map(|c| Grad2d { mean: [c[0], c[1]], conic: [c[2], c[3], c[4]], color: [c[5], c[6], c[7]], opacity: c[8], weight: c[9] })
                .collect())
        })
    }
}
