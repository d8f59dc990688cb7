//! The 3DGS forward pass on the GPU: [`crate::render::render`]'s outputs from WGSL
//! compute shaders.
//!
//! Stages (three command submissions: projection and the scan, then emission, the sort and
//! the ranges, then compositing; a 4-byte readback of the pair count between the first
//! two): `project.wgsl` (one thread per Gaussian: splat data, tile
//! rectangle, tile count), an exclusive scan of the counts (`bin.wgsl`, 256-wide blocks,
//! recursive), `emit` of `(tile, depth bits)` keys with the scene index as value (in index
//! order), a stable LSD radix sort of the keys (`radix.wgsl`, 4 bits per pass: equal keys
//! stay in index order, which is the CPU's depth key), each tile's range, then
//! `composite.wgsl` (one workgroup per 16x16 tile).

use super::context::{GpuContext, grid};
use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::render::{GaussianDepth, RenderOutput, RenderSettings, TILE};
use crate::scene::GaussianScene;
use std::sync::Arc;

/// A scene uploaded to the GPU (means + opacities, scales, rotations, SH).
pub struct GpuScene {
    means: wgpu::Buffer,
    scales: wgpu::Buffer,
    rotations: wgpu::Buffer,
    sh: wgpu::Buffer,
    len: u32,
    sh_coeffs: u32,
}

impl GpuScene {
    /// Gaussians in the scene.
    pub fn len(&self) -> usize {
        self.len as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// Milliseconds per stage of one GPU render ([`GpuRasterizer::render_profiled`]).
#[derive(Debug, Clone, Copy, Default)]
pub struct GpuRenderTimings {
    /// Projection, the scan of tile counts and the pair-count readback.
    pub project_ms: f64,
    /// Key emission, the radix sort and the tile ranges.
    pub sort_ms: f64,
    pub composite_ms: f64,
    /// Copying the output planes back.
    pub readback_ms: f64,
}

/// The rasterizer's pipelines on one device.
pub struct GpuRasterizer {
    ctx: Arc<GpuContext>,
    project: wgpu::ComputePipeline,
    scan_blocks: wgpu::ComputePipeline,
    add_sums: wgpu::ComputePipeline,
    emit: wgpu::ComputePipeline,
    radix_count: wgpu::ComputePipeline,
    radix_scatter: wgpu::ComputePipeline,
    ranges: wgpu::ComputePipeline,
    composite: wgpu::ComputePipeline,
}

fn depth_code(d: GaussianDepth) -> u32 {
    match d {
        GaussianDepth::Plane => 0,
        GaussianDepth::Center => 1,
        GaussianDepth::Peak => 2,
    }
}

impl GpuRasterizer {
    /// Compiles the pipelines (an error names the stage whose shader the device rejects).
    pub fn new(ctx: Arc<GpuContext>) -> Result<Self> {
        let bin = include_str!("bin.wgsl");
        let radix = include_str!("radix.wgsl");
        let c = ctx.clone();
        c.scoped("compiling the rasterizer's shaders", || {
            Ok(GpuRasterizer {
                project: ctx.pipeline("project", include_str!("project.wgsl"), "main"),
                scan_blocks: ctx.pipeline_all_bindings("scan", bin, "scan_blocks", 5),
                add_sums: ctx.pipeline_all_bindings("scan add", bin, "add_sums", 5),
                emit: ctx.pipeline_all_bindings("emit", bin, "emit", 5),
                radix_count: ctx.pipeline_all_bindings("radix count", radix, "radix_count", 5),
                radix_scatter: ctx.pipeline_all_bindings("radix scatter", radix, "radix_scatter", 5),
                ranges: ctx.pipeline_all_bindings("ranges", bin, "ranges", 5),
                composite: ctx.pipeline("composite", include_str!("composite.wgsl"), "main"),
                ctx,
            })
        })
    }

    /// The device in use.
    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Uploads `scene` (kept on the device until dropped). Fails when it does not fit one
    /// storage binding.
    pub fn upload(&self, scene: &GaussianScene) -> Result<GpuScene> {
        self.ctx.scoped("uploading the scene", || self.upload_unscoped(scene))
    }

    fn upload_unscoped(&self, scene: &GaussianScene) -> Result<GpuScene> {
        let n = scene.len();
        let need = n as u64 * 9 * 16;
        if need > self.ctx.max_binding() || n > u32::MAX as usize / 16 {
            return Err(Error::Gpu(format!(
                "{n} Gaussians need {} MiB of projected splats, the device binds at most {} MiB",
                need >> 20,
                self.ctx.max_binding() >> 20
            )));
        }
        let means: Vec<[f32; 4]> = scene.means.iter().zip(&scene.opacities).map(|(m, &o)| [m.x, m.y, m.z, o]).collect();
        let scales: Vec<[f32; 4]> = scene.scales.iter().map(|s| [s.x, s.y, s.z, 0.0]).collect();
        let rotations: Vec<[f32; 4]> = scene.rotations.iter().map(|q| [q.x, q.y, q.z, q.w]).collect();
        let ctx = &self.ctx;
        Ok(GpuScene {
            means: ctx.storage_with("means", bytemuck::cast_slice(&means)),
            scales: ctx.storage_with("scales", bytemuck::cast_slice(&scales)),
            rotations: ctx.storage_with("rotations", bytemuck::cast_slice(&rotations)),
            sh: ctx.storage_with("sh", bytemuck::cast_slice(&scene.sh)),
            len: n as u32,
            sh_coeffs: scene.sh_coeffs() as u32,
        })
    }

    /// Renders `scene` from `cam`: the outputs of [`crate::render::render`], equal up to
    /// float rounding.
    pub fn render(&self, scene: &GpuScene, cam: &Camera, s: &RenderSettings) -> Result<RenderOutput> {
        self.ctx.scoped(&format!("rendering '{}'", cam.name), || self.render_unscoped(scene, cam, s, None))
    }

    /// [`GpuRasterizer::render`], waiting for the device after each stage to time it
    /// (for benchmarks: the waits cost a little overlap).
    pub fn render_profiled(&self, scene: &GpuScene, cam: &Camera, s: &RenderSettings) -> Result<(RenderOutput, GpuRenderTimings)> {
        let mut t = GpuRenderTimings::default();
        let out = self.ctx.scoped(&format!("rendering '{}'", cam.name), || self.render_unscoped(scene, cam, s, Some(&mut t)))?;
        Ok((out, t))
    }

    fn render_unscoped(&self, scene: &GpuScene, cam: &Camera, s: &RenderSettings, mut profile: Option<&mut GpuRenderTimings>) -> Result<RenderOutput> {
        let mut clock = std::time::Instant::now();
        let mut lap = |ctx: &GpuContext, slot: fn(&mut GpuRenderTimings) -> &mut f64| {
            if let Some(p) = profile.as_deref_mut() {
                let _ = ctx.device.poll(wgpu::PollType::wait_indefinitely());
                *slot(p) += clock.elapsed().as_secs_f64() * 1e3;
                clock = std::time::Instant::now();
            }
        };
        let ctx = &self.ctx;
        let (w, h) = (cam.width, cam.height);
        let (tiles_x, tiles_y) = (w.div_ceil(TILE), h.div_ceil(TILE));
        let n_tiles = tiles_x * tiles_y;
        let n = scene.len.max(1);
        let f = |v: f32| v.to_bits();
        let c = cam.centre();
        let mut cam_u = super::context::camera_words(cam, f(scene.sh_coeffs as f32)).to_vec();
        cam_u.extend([
            w,
            h,
            tiles_x,
            tiles_y,
            f(c.x),
            f(c.y),
            f(c.z),
            0,
            f(s.alpha_threshold),
            f(s.eps2d),
            f(s.near),
            f(depth_code(s.depth) as f32),
            scene.len,
            0,
            0,
            0,
        ]);
        let cam_buf = ctx.uniform_with("camera", bytemuck::cast_slice(&cam_u));
        let splats = ctx.storage("splats", n as u64 * 9 * 16);
        let rects = ctx.storage("rects", n as u64 * 16);
        // Counts, then (scanned in place) offsets; element n receives the pair total,
        // element n + 1 the surviving Gaussians.
        let offsets = ctx.storage("offsets", (n as u64 + 2) * 4);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        enc.clear_buffer(&offsets, 0, None);
        if scene.len > 0 {
            let bind = ctx.bind(&self.project, &[&cam_buf, &scene.means, &scene.scales, &scene.rotations, &scene.sh, &splats, &rects, &offsets]);
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(&self.project);
            pass.set_bind_group(0, &bind, &[]);
            let (gx, gy) = grid(scene.len.div_ceil(128));
            pass.dispatch_workgroups(gx, gy, 1);
        }
        self.record_scan(&mut enc, &offsets, n + 1);
        ctx.queue.submit([enc.finish()]);
        let tail: Vec<u32> = bytemuck::pod_collect_to_vec(&ctx.read_range(&offsets, n as u64 * 4, 8)?);
        let (total, visible) = (tail[0], tail[1] as usize);
        lap(ctx, |t| &mut t.project_ms);

        let npx = (w * h) as usize;
        let pairs = total.max(1);
        if pairs as u64 * 8 > ctx.max_binding() {
            return Err(Error::Gpu(format!("{total} Gaussian-tile pairs exceed what the device binds ({} MiB)", ctx.max_binding() >> 20)));
        }
        let keys = ctx.storage("keys", pairs as u64 * 8);
        let vals = ctx.storage("vals", pairs as u64 * 4);
        let tile_ranges = ctx.storage("tile ranges", n_tiles as u64 * 8);
        let dummy = ctx.storage("dummy", 4);
        let params = |a: u32, b: u32, c: u32, d: u32| ctx.uniform_with("params", bytemuck::cast_slice(&[a, b, c, d]));
        // Emission, the sort and the ranges in one submission.
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        enc.clear_buffer(&tile_ranges, 0, None);
        if total > 0 {
            let p = params(scene.len, tiles_x, 0, 0);
            self.dispatch(&mut enc, &self.emit, &[&p, &offsets, &rects, &keys, &vals, &splats], scene.len.div_ceil(256));
        }
        let (keys, vals) = self.record_radix_sort(&mut enc, keys, vals, total, n_tiles);
        if total > 0 {
            let p = params(total, 0, 0, 0);
            self.dispatch(&mut enc, &self.ranges, &[&p, &dummy, &dummy, &keys, &vals, &tile_ranges], total.div_ceil(256));
        }
        ctx.queue.submit([enc.finish()]);
        lap(ctx, |t| &mut t.sort_ms);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        let alt = s.alt_depth.map(|d| depth_code(d) as f32).unwrap_or(-1.0);
        let set_u: [u32; 12] = [
            w,
            h,
            tiles_x,
            depth_code(s.depth),
            f(s.max_alpha),
            f(s.alpha_threshold),
            f(s.transmittance_stop),
            f(s.mask_alpha),
            f(s.background[0]),
            f(s.background[1]),
            f(s.background[2]),
            f(alt),
        ];
        let set_buf = ctx.uniform_with("settings", bytemuck::cast_slice(&set_u));
        let out = ctx.storage("render out", npx as u64 * 11 * 4);
        {
            let bind = ctx.bind(&self.composite, &[&set_buf, &splats, &vals, &tile_ranges, &out]);
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(&self.composite);
            pass.set_bind_group(0, &bind, &[]);
            let (gx, gy) = grid(n_tiles);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        ctx.queue.submit([enc.finish()]);
        lap(ctx, |t| &mut t.composite_ms);
        let planes: Vec<f32> = bytemuck::pod_collect_to_vec(&ctx.read(&out, npx as u64 * 11 * 4)?);
        lap(ctx, |t| &mut t.readback_ms);
        let plane = |from: usize, len: usize| planes[from * npx..from * npx + len].to_vec();
        Ok(RenderOutput {
            width: w,
            height: h,
            rgb: plane(0, 3 * npx),
            alpha: plane(3, npx),
            depth_expected: plane(4, npx),
            depth_median: plane(5, npx),
            depth_median_alt: if s.alt_depth.is_some() { plane(6, npx) } else { Vec::new() },
            normal: plane(7, 3 * npx),
            mask: planes[10 * npx..11 * npx].iter().map(|&m| m > 0.5).collect(),
            visible,
            intersections: total as usize,
        })
    }

    fn dispatch(&self, enc: &mut wgpu::CommandEncoder, pipeline: &wgpu::ComputePipeline, buffers: &[&wgpu::Buffer], groups: u32) {
        self.ctx.record(enc, pipeline, buffers, groups);
    }

    /// Sorts the first `n` `(tile, depth bits)` keys of `keys` (values alongside) by a
    /// stable LSD radix sort (`radix.wgsl`), 4 bits per pass: the depth word's 8 passes,
    /// then as many as the tile index of `n_tiles` tiles needs. Stable, so equal keys keep
    /// `emit`'s scene-index order. Recorded into `enc` (one submission for all passes: a
    /// submission costs tens of microseconds on a GPU); returns the buffers that will hold
    /// the result (the passes ping-pong between two pairs).
    fn record_radix_sort(&self, enc: &mut wgpu::CommandEncoder, keys: wgpu::Buffer, vals: wgpu::Buffer, n: u32, n_tiles: u32) -> (wgpu::Buffer, wgpu::Buffer) {
        const DIGITS: u32 = 16;
        // 256 threads x ITEMS of radix.wgsl.
        const BLOCK_KEYS: u32 = 256 * 32;
        if n <= 1 {
            return (keys, vals);
        }
        let ctx = &self.ctx;
        let tile_bits = 32 - n_tiles.saturating_sub(1).leading_zeros();
        let passes = 8 + tile_bits.div_ceil(4);
        let blocks = n.div_ceil(BLOCK_KEYS);
        let hist = ctx.storage("radix histogram", (DIGITS * blocks) as u64 * 4);
        let (mut src_k, mut src_v) = (keys, vals);
        let (mut dst_k, mut dst_v) = (ctx.storage("keys (sorted)", n as u64 * 8), ctx.storage("vals (sorted)", n as u64 * 4));
        for pass in 0..passes {
            // Digits 0..8 from the depth word, then the tile word's.
            let shift = if pass < 8 { 4 * pass } else { 32 + 4 * (pass - 8) };
            let p = ctx.uniform_with("radix params", bytemuck::cast_slice(&[n, shift, blocks, 0u32]));
            self.dispatch(enc, &self.radix_count, &[&p, &hist, &src_k, &src_v, &dst_k, &dst_v], blocks);
            self.record_scan(enc, &hist, DIGITS * blocks);
            self.dispatch(enc, &self.radix_scatter, &[&p, &hist, &src_k, &src_v, &dst_k, &dst_v], blocks);
            std::mem::swap(&mut src_k, &mut dst_k);
            std::mem::swap(&mut src_v, &mut dst_v);
        }
        (src_k, src_v)
    }

    /// Records into `enc` the exclusive prefix sum of `data[..n]` in place: each 256-wide
    /// block scanned with its total set aside, the totals scanned the same way
    /// (recursively), then added back. Passes of one encoder run in order.
    fn record_scan(&self, enc: &mut wgpu::CommandEncoder, data: &wgpu::Buffer, n: u32) {
        let ctx = &self.ctx;
        let blocks = n.div_ceil(256);
        let sums = ctx.storage("scan sums", blocks as u64 * 4);
        let dummy = ctx.storage("dummy", 4);
        let p = ctx.uniform_with("params", bytemuck::cast_slice(&[n, 0u32, 0, 0]));
        self.dispatch(enc, &self.scan_blocks, &[&p, data, &sums, &dummy, &dummy, &dummy], blocks);
        if blocks > 1 {
            self.record_scan(enc, &sums, blocks);
            self.dispatch(enc, &self.add_sums, &[&p, data, &sums, &dummy, &dummy, &dummy], blocks);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic generator (splitmix64).
    fn next(state: &mut u64) -> u64 {
        *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = *state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// The GPU radix sort against a stable sort on the CPU: keys with many exact ties
    /// (few tiles, few depths) so stability shows, counts around the block size and
    /// across several levels of the histogram scan, tile counts with an even and an odd
    /// number of passes, and depth words over the whole 32 bits.
    #[test]
    fn radix_sort_equals_a_stable_sort_on_the_cpu() {
        let raster = GpuRasterizer::new(GpuContext::shared().expect("a wgpu adapter (lavapipe: mesa-vulkan-drivers)")).unwrap();
        let ctx = raster.context().clone();
        let mut state = 7u64;
        for (n, n_tiles, depths) in
            [(1u32, 1u32, 1u64), (5, 3, 2), (1023, 37, 5), (1024, 37, 1 << 32), (1025, 70_000, 9), (300_001, 8160, 1 << 32), (70_000, 1, 3)]
        {
            let keys: Vec<[u32; 2]> = (0..n)
                .map(|_| [(next(&mut state) % n_tiles as u64) as u32, (next(&mut state) % depths) as u32 * if depths < 100 { 0x0101_0101 } else { 1 }])
                .collect();
            let vals: Vec<u32> = (0..n).collect();
            let kb = ctx.storage_with("test keys", bytemuck::cast_slice(&keys));
            let vb = ctx.storage_with("test vals", bytemuck::cast_slice(&vals));
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            let (ks, vs) = raster.record_radix_sort(&mut enc, kb, vb, n, n_tiles);
            ctx.queue.submit([enc.finish()]);
            let got_k: Vec<[u32; 2]> = bytemuck::pod_collect_to_vec(&ctx.read(&ks, n as u64 * 8).unwrap());
            let got_v: Vec<u32> = bytemuck::pod_collect_to_vec(&ctx.read(&vs, n as u64 * 4).unwrap());
            let mut want: Vec<([u32; 2], u32)> = keys.iter().copied().zip(vals.iter().copied()).collect();
            want.sort_by_key(|(k, _)| (k[0], k[1]));
            let mismatch = (0..n as usize).find(|&i| (got_k[i], got_v[i]) != want[i]);
            assert_eq!(mismatch, None, "n {n}, {n_tiles} tiles: first mismatch at {mismatch:?}");
        }
    }
}
