//! TSDF integration on the GPU, with the voxel data resident in device memory.
//!
//! The pool mirrors [`Tsdf`]'s blocks slot for slot, in pages of at most 256 MiB (one
//! storage binding each; pages are added as the volume grows, never reallocated). Per
//! view: the CPU finds and allocates the touched blocks ([`Tsdf::prepare_view`]: the block
//! hash stays on the CPU), new slots are zeroed on the GPU, one workgroup per touched block
//! updates its 512 voxels, and the blocks that changed are copied back so the CPU's
//! incremental marching cubes reads exactly the volume the GPU holds. When the CPU
//! volume changed by other means (a regrid, `fill_sdf`, a CPU integration), detected by
//! [`Tsdf::generation`], the whole pool is uploaded again.

use super::context::{GpuContext, grid};
use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::fusion::{BlockKey, DepthSampling, GridSpace, IntegrationReport, Tsdf, VoxelBlock};
use std::sync::Arc;

/// Floats per block in the pool: sdf 512, weight 512, then `[r, g, b, colour weight]` for
/// each of the 512 voxels: the CPU [`VoxelBlock`]'s layout, field for field.
const FLOATS: usize = 3072;
pub(super) const BLOCK_BYTES: u64 = (FLOATS * 4) as u64;

/// When the blocks the GPU changed are copied back into the CPU's volume.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ReadBack {
    /// After every view: the CPU's volume is always complete (and survives a lost device).
    #[default]
    EveryView,
    /// Only on [`GpuIntegrator::download`]: a view costs no copy of its blocks (12 KiB
    /// each); marching cubes reads the GPU's pool ([`super::GpuMesher`]), and whoever
    /// reads the CPU's voxels downloads first.
    OnDemand,
}

/// TSDF integration on a wgpu device; see the module documentation.
pub struct GpuIntegrator {
    ctx: Arc<GpuContext>,
    pipeline: wgpu::ComputePipeline,
    pages: Vec<wgpu::Buffer>,
    slots_per_page: usize,
    /// Slots of the volume the pool holds, and the volume's generation when it matched.
    mirrored: usize,
    synced: Option<u64>,
    read_back: ReadBack,
    /// [`ReadBack::OnDemand`]: slots changed on the GPU since the last download (the
    /// pool holds newer voxels than the CPU there; may repeat).
    stale: Vec<u32>,
}

impl GpuIntegrator {
    /// Compiles the pipeline (an error if the device rejects the shader).
    pub fn new(ctx: Arc<GpuContext>) -> Result<Self> {
        let pipeline = ctx.scoped("compiling the TSDF shader", || Ok(ctx.pipeline("tsdf integrate", include_str!("integrate.wgsl"), "main")))?;
        let page_bytes = ctx.max_binding().min(256 << 20);
        let slots_per_page = (page_bytes / BLOCK_BYTES).max(1) as usize;
        Ok(GpuIntegrator { ctx, pipeline, pages: vec![], slots_per_page, mirrored: 0, synced: None, read_back: ReadBack::EveryView, stale: vec![] })
    }

    /// Sets when changed blocks come back to the CPU (from now on; blocks not yet read
    /// back stay pending until [`GpuIntegrator::download`]).
    pub fn set_read_back(&mut self, read_back: ReadBack) {
        self.read_back = read_back;
    }

    /// Blocks whose newest voxels are on the GPU only (counted with repeats until the
    /// next download).
    pub fn pending_blocks(&self) -> usize {
        self.stale.len()
    }

    /// Copies the blocks changed on the GPU since the last download into `tsdf` (the
    /// volume this integrator has been integrating), so its voxels equal the GPU's.
    pub fn download(&mut self, tsdf: &mut Tsdf) -> Result<()> {
        if self.stale.is_empty() {
            return Ok(());
        }
        if self.synced != Some(tsdf.generation()) {
            let n = self.stale.len();
            self.stale.clear();
            return Err(Error::Gpu(format!("the CPU volume changed while {n} block(s) integrated on the GPU were not read back; they are lost")));
        }
        let mut slots = std::mem::take(&mut self.stale);
        slots.sort_unstable();
        slots.dedup();
        let ctx = self.ctx.clone();
        let r = ctx.scoped("reading the voxels back", || {
            for page in 0..self.pages.len() {
                let lo = (page * self.slots_per_page) as u32;
                let hi = lo + self.slots_per_page as u32;
                let mine: Vec<u32> = slots.iter().copied().filter(|&s| s >= lo && s < hi).collect();
                self.copy_back(tsdf, page, &mine)?;
            }
            Ok(())
        });
        if r.is_err() {
            self.stale = slots;
        }
        r
    }

    /// Forgets the pool (the CPU volume was replaced): the next view uploads everything.
    pub fn forget(&mut self) {
        self.stale.clear();
        self.synced = None;
    }

    /// Like [`GpuIntegrator::new`] with pages of `blocks` block slots at most (the pool
    /// then spans several pages sooner; for exercising that path on small volumes).
    pub fn with_page_blocks(ctx: Arc<GpuContext>, blocks: usize) -> Result<Self> {
        let mut g = Self::new(ctx)?;
        g.slots_per_page = g.slots_per_page.min(blocks.max(1));
        Ok(g)
    }

    /// The device in use.
    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Integrates one depth map (`H x W`, camera z, 0 = invalid) and optional colour
    /// (`H x W x 3`) into `tsdf`, as [`Tsdf::integrate`] does on the CPU (same checks, same
    /// report, the same voxels up to float rounding).
    pub fn integrate(&mut self, tsdf: &mut Tsdf, camera: &Camera, depth: &[f32], color: Option<&[f32]>) -> Result<IntegrationReport> {
        self.integrate_weighted(tsdf, camera, depth, None, color)
    }

    /// [`GpuIntegrator::integrate`] with a per-pixel integration weight, as
    /// [`Tsdf::integrate_weighted`] does on the CPU.
    pub fn integrate_weighted(
        &mut self,
        tsdf: &mut Tsdf,
        camera: &Camera,
        depth: &[f32],
        weight: Option<&[f32]>,
        color: Option<&[f32]>,
    ) -> Result<IntegrationReport> {
        self.integrate_view(tsdf, camera, depth, weight, color, crate::fusion::FreeSpace::Band)
    }

    /// [`GpuIntegrator::integrate_weighted`] that, with [`crate::fusion::FreeSpace::Carve`],
    /// also carves every allocated block in the frustum, as [`Tsdf::integrate_carving`]
    /// does on the CPU.
    pub fn integrate_view(
        &mut self,
        tsdf: &mut Tsdf,
        camera: &Camera,
        depth: &[f32],
        weight: Option<&[f32]>,
        color: Option<&[f32]>,
        free_space: crate::fusion::FreeSpace,
    ) -> Result<IntegrationReport> {
        crate::fusion::check_weights(camera, depth, weight)?;
        let in_sync = self.synced == Some(tsdf.generation()) && self.mirrored <= tsdf.block_count();
        let mut view = tsdf.prepare_view(camera, depth, color)?;
        if free_space == crate::fusion::FreeSpace::Carve {
            tsdf.add_frustum_blocks(&mut view, camera, depth);
        }
        // From here on the pool no longer matches until the write-back below completes.
        self.synced = None;
        self.mirror(tsdf, in_sync)?;
        let results = if view.touched.is_empty() {
            vec![]
        } else {
            let ctx = self.ctx.clone();
            match ctx.scoped(&format!("integrating '{}'", camera.name), || self.run(tsdf, camera, depth, weight, color, &view.touched, &view.slots)) {
                Ok(r) => r,
                Err(e) => {
                    // Earlier views' blocks still pending come back first (if the device
                    // still answers), so the CPU volume keeps them.
                    if !self.stale.is_empty() {
                        self.synced = Some(tsdf.generation());
                        if let Err(d) = self.download(tsdf) {
                            tracing::warn!("{d}");
                        }
                        self.synced = None;
                    }
                    return Err(e);
                }
            }
        };
        let report = tsdf.finish_view(&view, results);
        self.synced = Some(tsdf.generation());
        Ok(report)
    }

    /// Makes the pool hold `tsdf`'s blocks: pages added for new slots, then either the
    /// slots allocated since the last view zeroed (`in_sync`: the older ones already
    /// match) or the whole volume uploaded. A page the device cannot make (out of memory)
    /// is not kept, and the next call uploads everything again.
    fn mirror(&mut self, tsdf: &Tsdf, in_sync: bool) -> Result<()> {
        if !in_sync && !self.stale.is_empty() {
            let n = self.stale.len();
            self.stale.clear();
            return Err(Error::Gpu(format!(
                "the CPU volume changed while {n} block(s) integrated on the GPU were not read back (download first); they are lost"
            )));
        }
        let count = tsdf.block_count();
        let ctx = self.ctx.clone();
        let pages_before = self.pages.len();
        let grown = ctx.scoped("growing the voxel pool", || {
            while self.pages.len() * self.slots_per_page < count {
                let label = format!("tsdf page {}", self.pages.len());
                let page = self.ctx.storage(&label, self.slots_per_page as u64 * BLOCK_BYTES);
                self.pages.push(page);
            }
            if in_sync {
                self.zero_slots(self.mirrored, count);
            } else {
                self.upload_all(tsdf);
            }
            Ok(())
        });
        if let Err(e) = grown {
            self.pages.truncate(pages_before);
            self.synced = None;
            return Err(e);
        }
        self.mirrored = count;
        Ok(())
    }

    /// Makes the pool equal `tsdf` (for reading it on the device: marching cubes), uploading
    /// what changed on the CPU since the last integration.
    pub(super) fn sync(&mut self, tsdf: &Tsdf) -> Result<()> {
        let in_sync = self.synced == Some(tsdf.generation()) && self.mirrored <= tsdf.block_count();
        if in_sync && self.mirrored == tsdf.block_count() {
            return Ok(());
        }
        self.synced = None;
        self.mirror(tsdf, in_sync)?;
        self.synced = Some(tsdf.generation());
        Ok(())
    }

    /// The voxel pool's pages and how many block slots each holds (slot `s` lives in
    /// page `s / slots_per_page`).
    pub(super) fn pages(&self) -> (&[wgpu::Buffer], usize) {
        (&self.pages, self.slots_per_page)
    }

    /// Zeroes slots `from..to` (blocks the CPU just allocated, all zero there too).
    fn zero_slots(&self, from: usize, to: usize) {
        if from >= to {
            return;
        }
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        let mut s = from;
        while s < to {
            let page = s / self.slots_per_page;
            let end = to.min((page + 1) * self.slots_per_page);
            let off = (s - page * self.slots_per_page) as u64 * BLOCK_BYTES;
            enc.clear_buffer(&self.pages[page], off, Some((end - s) as u64 * BLOCK_BYTES));
            s = end;
        }
        self.ctx.queue.submit([enc.finish()]);
    }

    /// Copies every block of `tsdf` into the pool.
    fn upload_all(&self, tsdf: &Tsdf) {
        let n = tsdf.block_count();
        for (page, buffer) in self.pages.iter().enumerate() {
            let lo = page * self.slots_per_page;
            if lo >= n {
                break;
            }
            let hi = n.min(lo + self.slots_per_page);
            let mut data: Vec<f32> = Vec::with_capacity((hi - lo) * FLOATS);
            for slot in lo..hi {
                let (_, b) = tsdf.block_in_slot(slot as u32);
                data.extend_from_slice(&b.sdf);
                data.extend_from_slice(&b.weight);
                data.extend_from_slice(bytemuck::cast_slice(&b.rgbw));
            }
            self.ctx.queue.write_buffer(buffer, 0, bytemuck::cast_slice(&data));
        }
    }

    /// Runs the kernel over the touched blocks, page by page, and writes the updated
    /// blocks back into `tsdf`. Returns `(key, voxels updated, neighbour mask)` per block.
    fn run(
        &mut self,
        tsdf: &mut Tsdf,
        cam: &Camera,
        depth: &[f32],
        weight: Option<&[f32]>,
        color: Option<&[f32]>,
        touched: &[BlockKey],
        slots: &[u32],
    ) -> Result<Vec<(BlockKey, usize, u8)>> {
        let ctx = &self.ctx;
        let cfg = *tsdf.config();
        let depth_buf = ctx.storage_with("depth", bytemuck::cast_slice(depth));
        let color_buf = ctx.storage_with("colour", color.map(bytemuck::cast_slice).unwrap_or(&[]));
        let weight_buf = ctx.storage_with("pixel weight", weight.map(bytemuck::cast_slice).unwrap_or(&[]));
        // Work items grouped by page; each dispatch at most as many blocks as one 256 MiB
        // staging buffer of changed blocks holds.
        let per_dispatch = ((ctx.max_binding().min(256 << 20) / BLOCK_BYTES) as usize).max(1);
        let mut by_page: Vec<Vec<usize>> = vec![vec![]; self.pages.len()];
        for (i, &s) in slots.iter().enumerate() {
            by_page[s as usize / self.slots_per_page].push(i);
        }
        let mut results = Vec::with_capacity(touched.len());
        let mut stale = vec![];
        for (page, items) in by_page.iter().enumerate() {
            for chunk in items.chunks(per_dispatch) {
                let work: Vec<[i32; 4]> = chunk
                    .iter()
                    .map(|&i| {
                        let k = touched[i];
                        [k.x, k.y, k.z, (slots[i] as usize - page * self.slots_per_page) as i32]
                    })
                    .collect();
                let uniform = view_uniform(cam, &cfg, color.is_some(), weight.is_some(), work.len() as u32);
                let view_buf = ctx.uniform_with("view", bytemuck::cast_slice(&uniform));
                let work_buf = ctx.storage_with("work", bytemuck::cast_slice(&work));
                let result_buf = ctx.storage("result", 8 * work.len() as u64);
                let bind = ctx.bind(&self.pipeline, &[&view_buf, &depth_buf, &color_buf, &work_buf, &self.pages[page], &result_buf, &weight_buf]);
                let mut enc = ctx.device.create_command_encoder(&Default::default());
                {
                    let mut pass = enc.begin_compute_pass(&Default::default());
                    pass.set_pipeline(&self.pipeline);
                    pass.set_bind_group(0, &bind, &[]);
                    let (gx, gy) = grid(work.len() as u32);
                    pass.dispatch_workgroups(gx, gy, 1);
                }
                ctx.queue.submit([enc.finish()]);
                let res: Vec<u32> = bytemuck::pod_collect_to_vec(&ctx.read(&result_buf, 8 * work.len() as u64)?);
                // Only the blocks that changed come back (now, or on the next download).
                let changed: Vec<u32> = (0..chunk.len()).filter(|&j| res[2 * j] > 0).map(|j| slots[chunk[j]]).collect();
                match self.read_back {
                    ReadBack::EveryView => self.copy_back(tsdf, page, &changed)?,
                    ReadBack::OnDemand => stale.extend(changed),
                }
                for (j, &i) in chunk.iter().enumerate() {
                    results.push((touched[i], res[2 * j] as usize, res[2 * j + 1] as u8));
                }
            }
        }
        self.stale.extend(stale);
        if results.iter().any(|r| r.1 > 512) {
            return Err(Error::Gpu("the integration kernel reported more than 512 voxels in a block (a driver fault)".into()));
        }
        Ok(results)
    }
}

impl GpuIntegrator {
    /// Copies the blocks in `slots` (all in `page`) from the pool into `tsdf`, runs of
    /// consecutive slots in one copy each.
    fn copy_back(&self, tsdf: &mut Tsdf, page: usize, slots: &[u32]) -> Result<()> {
        let mut order = slots.to_vec();
        order.sort_unstable();
        let page_base = (page * self.slots_per_page) as u32;
        let mut runs: Vec<(u32, u32)> = vec![];
        for &slot in &order {
            match runs.last_mut() {
                Some((start, len)) if *start + *len == slot => *len += 1,
                _ => runs.push((slot, 1)),
            }
        }
        let bytes =
            self.ctx.gather(&self.pages[page], runs.iter().map(|&(start, len)| ((start - page_base) as u64 * BLOCK_BYTES, len as u64 * BLOCK_BYTES)))?;
        // (an empty or unaligned byte buffer is copied instead of cast: a cast would panic)
        let floats: std::borrow::Cow<[f32]> = match bytemuck::try_cast_slice(&bytes) {
            Ok(f) => std::borrow::Cow::Borrowed(f),
            Err(_) => std::borrow::Cow::Owned(bytemuck::pod_collect_to_vec(&bytes)),
        };
        for (n, &slot) in order.iter().enumerate() {
            write_block(tsdf.block_in_slot_mut(slot), &floats[n * FLOATS..(n + 1) * FLOATS]);
        }
        Ok(())
    }
}

/// Copies one pool block (the layout of `integrate.wgsl`) into a CPU block.
fn write_block(b: &mut VoxelBlock, data: &[f32]) {
    b.sdf.copy_from_slice(&data[..512]);
    b.weight.copy_from_slice(&data[512..1024]);
    bytemuck::cast_slice_mut::<[f32; 4], f32>(&mut b.rgbw).copy_from_slice(&data[1024..3072]);
}

/// The `View` uniform of `integrate.wgsl`: 10 vec4s.
fn view_uniform(cam: &Camera, cfg: &crate::fusion::TsdfConfig, has_color: bool, has_weight: bool, items: u32) -> Vec<u32> {
    let f = |v: f32| v.to_bits();
    let (space, centre, radius) = match cfg.space {
        GridSpace::Contracted { centre, radius } => (1u32, centre, radius),
        _ => (0, glam::Vec3::ZERO, 1.0),
    };
    let flags = has_color as u32 | (((cfg.sampling == DepthSampling::Bilinear) as u32) << 1) | ((has_weight as u32) << 2);
    let mut u = super::context::camera_words(cam, 0).to_vec();
    u.extend([
        cam.width,
        cam.height,
        flags,
        space,
        f(cfg.voxel_size),
        f(cfg.truncation),
        f(cfg.max_weight),
        f(cfg.depth_min),
        f(cfg.depth_max),
        f(radius),
        f(cfg.mesh_weight_bound.min(f32::MAX)),
        0,
        f(centre.x),
        f(centre.y),
        f(centre.z),
        0,
        items,
        0,
        0,
        0,
    ]);
    u
}
