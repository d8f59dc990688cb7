//! A persistent sparse TSDF of `8^3`-voxel blocks in a hash map (voxblox/nvblox style).
//!
//! Voxel `g` (a global integer index) samples the signed distance at grid position
//! `g * voxel_size`, which is the world position `space.to_world(g * voxel_size)` (the
//! same point wherever the [`GridSpace`] is uniform; see [`super::space`]); block `B`
//! holds voxels `8B .. 8B + 7`. Each voxel keeps a truncated signed distance along the
//! camera ray (grid units = scene units inside the region of interest, positive in front
//! of the surface, clamped to `+truncation`), an integration weight and a colour.
//!
//! Integration is projective: a voxel is projected into the depth map, and updated when
//! it lies within `-truncation` behind the observed surface or anywhere in front of it
//! up to `+truncation` (clamped). Every block whose voxels changed is reported dirty, and
//! so are the up to seven neighbours at `-x/-y/-z` whose marching cubes read the changed
//! voxels on this block's minimum faces.

use super::space::GridSpace;
use crate::camera::Camera;
use crate::error::{Error, Result};
use glam::{IVec3, Vec3};
use rayon::prelude::*;
use rustc_hash::FxHashMap as HashMap;
use wide::{f32x8, i32x8};

/// Voxels per block edge.
pub const BLOCK: i32 = 8;
/// Voxels per block row (`BLOCK` as an index).
const ROW: usize = BLOCK as usize;
pub(super) const BLOCK_VOXELS: usize = (BLOCK * BLOCK * BLOCK) as usize;

/// A block's integer coordinates (voxel index divided by [`BLOCK`], floored).
pub type BlockKey = IVec3;

/// How depth is read at a voxel's projection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DepthSampling {
    /// The pixel containing the projection.
    Nearest,
    /// Bilinear between the four surrounding pixel centres when all four are valid and
    /// within one truncation distance of each other (no blending across depth edges), else
    /// nearest.
    #[default]
    Bilinear,
}

/// Which voxels a view updates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum FreeSpace {
    /// The voxels of the blocks within the truncation band of the view's samples (as
    /// voxblox without voxel carving and Open3D do): a view changes nothing far in front
    /// of what it sees.
    #[default]
    Band,
    /// Also every allocated block in the view's frustum: voxels in front of the observed
    /// surface move towards free space, so a view that sees through a floater empties it
    /// ([`Tsdf::integrate_carving`], on the GPU too). Costs a pass over the frustum's
    /// blocks per view.
    Carve,
}

/// TSDF parameters, in scene units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TsdfConfig {
    /// Voxel edge length.
    pub voxel_size: f32,
    /// Truncation distance (typically 4 voxels).
    pub truncation: f32,
    /// Weights saturate here, so old observations fade slowly (a running average
    /// afterwards).
    pub max_weight: f32,
    /// Depths outside `[depth_min, depth_max]` are ignored.
    pub depth_min: f32,
    pub depth_max: f32,
    /// Upper bound on allocated blocks (memory: about [`VoxelBlock::BYTES`] each).
    pub max_blocks: usize,
    pub sampling: DepthSampling,
    /// Where the grid lies in the world (uniform, contracted outside a region of
    /// interest, or cropped to it); sizes above are in grid units.
    pub space: GridSpace,
    /// The highest weight threshold the volume is meshed with (`MeshSettings::min_weight`;
    /// a session sets it from its `MinWeight`). An update that leaves a voxel's distance and
    /// colour exactly as they were (a free-space voxel observed free again) and raises a
    /// weight already at least this cannot change the mesh, so it does not make the block
    /// dirty; it still counts in `voxels_updated`. With carving most of the frustum's
    /// blocks get only such updates. Default `f32::MAX`: every update makes its block dirty.
    pub mesh_weight_bound: f32,
}

impl TsdfConfig {
    /// Defaults for a scene whose extent (longest side of its bounds) is `extent`:
    /// voxel `extent / 512`, truncation 4 voxels, max weight 64, depths up to
    /// `depth_max`, a 4 GiB block budget and a uniform grid.
    pub fn for_extent(extent: f32, depth_max: f32) -> Self {
        let voxel = (extent / 512.0).max(1e-6);
        TsdfConfig {
            voxel_size: voxel,
            truncation: 4.0 * voxel,
            max_weight: 64.0,
            depth_min: 0.0,
            depth_max,
            max_blocks: (4usize << 30) / VoxelBlock::BYTES,
            sampling: DepthSampling::Bilinear,
            space: GridSpace::Uniform,
            mesh_weight_bound: f32::MAX,
        }
    }

    /// Checks the values are usable; the error names the setting (by its command-line
    /// flag) and the value.
    pub fn validate(&self) -> Result<()> {
        let bad = |flag: &str, v: String, need: &str| Err(Error::Config(format!("{flag} {v}: {need}")));
        if !(self.voxel_size.is_finite() && self.voxel_size > 0.0) {
            return bad("--voxel-size", self.voxel_size.to_string(), "must be a finite size > 0 (scene units)");
        }
        if !(self.truncation.is_finite() && self.truncation >= self.voxel_size) {
            return bad("--truncation", self.truncation.to_string(), &format!("must be finite and at least the voxel size {}", self.voxel_size));
        }
        if !(self.max_weight >= 1.0) {
            return bad("--max-weight", self.max_weight.to_string(), "must be at least 1");
        }
        if !(self.depth_min >= 0.0 && self.depth_min.is_finite()) {
            return bad("depth_min", self.depth_min.to_string(), "must be a finite depth >= 0");
        }
        if !(self.depth_max > self.depth_min) {
            return bad("--depth-max", self.depth_max.to_string(), &format!("must be above the near limit {}", self.depth_min));
        }
        if !(self.mesh_weight_bound > 0.0) {
            return bad("--min-weight", self.mesh_weight_bound.to_string(), "the mesh's weight threshold must be above 0");
        }
        if self.max_blocks == 0 {
            return bad("--max-blocks", "0".into(), "at least one block is needed");
        }
        match self.space {
            GridSpace::Uniform => {}
            GridSpace::Contracted { centre, radius } => {
                if !(centre.is_finite() && radius.is_finite() && radius > 0.0) {
                    return bad("--bounds", format!("{centre}, radius {radius}"), "the region of interest must be finite with a size > 0");
                }
            }
            GridSpace::Cropped { lo, hi } => {
                if !(lo.is_finite() && hi.is_finite() && hi.cmpgt(lo).all()) {
                    return bad("--bounds", format!("{lo}..{hi}"), "the region of interest must be finite with MIN < MAX on every axis");
                }
            }
        }
        Ok(())
    }
}

/// One block of voxels. Arrays are indexed `x + 8 y + 64 z` (local coordinates).
#[derive(Clone)]
pub struct VoxelBlock {
    pub sdf: [f32; BLOCK_VOXELS],
    pub weight: [f32; BLOCK_VOXELS],
    /// Colour (linear RGB in `[0, 1]`) and its weight (the observations that updated the
    /// colour: those within the truncation band), `[r, g, b, weight]` per voxel: packed so
    /// that a voxel's colour update reads and writes one cache line, not two.
    pub rgbw: [[f32; 4]; BLOCK_VOXELS],
}

impl VoxelBlock {
    /// Memory per block, bytes.
    pub const BYTES: usize = std::mem::size_of::<VoxelBlock>();

    pub(super) fn new() -> Box<Self> {
        Box::new(VoxelBlock { sdf: [0.0; BLOCK_VOXELS], weight: [0.0; BLOCK_VOXELS], rgbw: [[0.0; 4]; BLOCK_VOXELS] })
    }

    /// The colour of voxel `i` (linear RGB in `[0, 1]`).
    #[inline]
    pub fn color(&self, i: usize) -> [f32; 3] {
        let [r, g, b, _] = self.rgbw[i];
        [r, g, b]
    }

    /// The colour weight of voxel `i`.
    #[inline]
    pub fn color_weight(&self, i: usize) -> f32 {
        self.rgbw[i][3]
    }

    /// Local index of local coordinates.
    #[inline]
    pub fn index(x: i32, y: i32, z: i32) -> usize {
        (x + BLOCK * (y + BLOCK * z)) as usize
    }

    /// Local coordinates of local index `i` (the inverse of [`VoxelBlock::index`]).
    #[inline]
    pub fn local(i: usize) -> IVec3 {
        let i = i as i32;
        IVec3::new(i % BLOCK, (i / BLOCK) % BLOCK, i / (BLOCK * BLOCK))
    }
}

/// What one integration did.
#[derive(Debug, Clone, Default)]
pub struct IntegrationReport {
    /// Blocks whose voxels were visited.
    pub blocks_touched: usize,
    /// Blocks newly allocated.
    pub blocks_allocated: usize,
    /// Voxel updates.
    pub voxels_updated: usize,
    /// Blocks whose marching cubes must be re-run (changed blocks and the neighbours that
    /// read their minimum faces), sorted.
    pub dirty: Vec<BlockKey>,
}

/// The sparse TSDF volume.
#[derive(Clone)]
pub struct Tsdf {
    config: TsdfConfig,
    index: HashMap<BlockKey, u32>,
    keys: Vec<BlockKey>,
    blocks: Vec<Box<VoxelBlock>>,
    /// Bumped by every change of voxel data or block layout, so a device-resident mirror
    /// (`crate::gpu::GpuIntegrator`) knows when it must re-upload.
    generation: u64,
}

/// A fresh value for [`Tsdf::generation`].
fn next_generation() -> u64 {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
    NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

/// One view's blocks, allocated and ready to be integrated ([`Tsdf::prepare_view`]).
#[derive(Debug, Clone)]
pub struct PreparedView {
    /// Blocks within the truncation band of a valid depth sample, sorted, unique.
    pub touched: Vec<BlockKey>,
    /// Their slots ([`Tsdf::slot`]), in the same order.
    pub slots: Vec<u32>,
    /// How many of them were newly allocated (the last slots of the volume).
    pub allocated: usize,
}

impl Tsdf {
    /// An empty volume.
    pub fn new(config: TsdfConfig) -> Result<Self> {
        config.validate()?;
        Ok(Tsdf { config, index: HashMap::default(), keys: vec![], blocks: vec![], generation: next_generation() })
    }

    pub fn config(&self) -> &TsdfConfig {
        &self.config
    }

    /// Allocated blocks.
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// Approximate memory held by voxel data, bytes.
    pub fn memory_bytes(&self) -> usize {
        self.blocks.len() * VoxelBlock::BYTES
    }

    /// The block at `key`, if allocated.
    pub fn block(&self, key: BlockKey) -> Option<&VoxelBlock> {
        self.index.get(&key).map(|&i| &*self.blocks[i as usize])
    }

    /// All allocated block keys, sorted.
    pub fn block_keys(&self) -> Vec<BlockKey> {
        let mut k = self.keys.clone();
        k.sort_by_key(|k| (k.x, k.y, k.z));
        k
    }

    /// The block containing voxel `g`, and the voxel's local index.
    #[inline]
    pub fn split(g: IVec3) -> (BlockKey, usize) {
        let b = IVec3::new(g.x.div_euclid(BLOCK), g.y.div_euclid(BLOCK), g.z.div_euclid(BLOCK));
        let l = g - b * BLOCK;
        (b, VoxelBlock::index(l.x, l.y, l.z))
    }

    /// Integrates one depth map (`H x W`, camera z in scene units, 0 = invalid) and an
    /// optional colour image (`H x W x 3` in `[0, 1]`) seen from `camera`.
    ///
    /// Fails without changing the volume if the depth or colour size is wrong or the
    /// block budget would be exceeded.
    pub fn integrate(&mut self, camera: &Camera, depth: &[f32], color: Option<&[f32]>) -> Result<IntegrationReport> {
        self.integrate_weighted(camera, depth, None, color)
    }

    /// [`Tsdf::integrate`] with a per-pixel integration weight (`H x W`, finite, `>= 0`;
    /// `None`: 1 everywhere). A voxel's sample from pixel `p` counts `weight[p]` times in
    /// its running average: `W' = min(W + w_p, max_weight)`, `D' = D + (d - D) w_p / W'`
    /// (the colour likewise); weight 0 leaves the voxel as it is. Pixels of weight 0 should
    /// carry depth 0 too, so they allocate no block. Weight 1 everywhere gives exactly what
    /// [`Tsdf::integrate`] gives, bit for bit.
    pub fn integrate_weighted(&mut self, camera: &Camera, depth: &[f32], weight: Option<&[f32]>, color: Option<&[f32]>) -> Result<IntegrationReport> {
        check_weights(camera, depth, weight)?;
        let view = self.prepare_view(camera, depth, color)?;
        Ok(self.integrate_prepared(&view, camera, depth, weight, color))
    }

    /// [`Tsdf::integrate_weighted`] that also carves free space: every allocated block the
    /// camera's frustum reaches (up to `depth_max`) is integrated, not only the blocks
    /// within the truncation band of this view's samples, so a voxel in front of the
    /// observed surface gets `+truncation` (free) wherever its block already exists
    /// (voxblox's voxel carving, restricted to allocated blocks: free space allocates
    /// nothing). Fails without changing the volume as [`Tsdf::integrate_weighted`] does.
    pub fn integrate_carving(&mut self, camera: &Camera, depth: &[f32], weight: Option<&[f32]>, color: Option<&[f32]>) -> Result<IntegrationReport> {
        check_weights(camera, depth, weight)?;
        let mut view = self.prepare_view(camera, depth, color)?;
        self.add_frustum_blocks(&mut view, camera, depth);
        Ok(self.integrate_prepared(&view, camera, depth, weight, color))
    }

    /// Adds to a prepared view every allocated block `camera`'s frustum may reach (what
    /// [`FreeSpace::Carve`] integrates; on any device), less the blocks that lie wholly
    /// behind what `depth` sees (more than two truncation distances behind the deepest
    /// sample over the block's footprint: no voxel there would take the view, see
    /// [`DepthTiles`]). Keeps `touched` and `slots` in step, ordered by slot.
    pub fn add_frustum_blocks(&self, view: &mut PreparedView, camera: &Camera, depth: &[f32]) {
        let tiles = DepthTiles::new(depth, camera, &self.config);
        let frustum = self.frustum_slots(camera, tiles.as_ref());
        self.merge_slots(view, frustum);
    }

    /// Adds `extra` slots to a prepared view (sorted, unique; `touched` in step).
    fn merge_slots(&self, view: &mut PreparedView, extra: Vec<u32>) {
        let mut slots: Vec<u32> = view.slots.iter().copied().chain(extra).collect();
        slots.sort_unstable();
        slots.dedup();
        view.touched = slots.iter().map(|&s| self.keys[s as usize]).collect();
        view.slots = slots;
    }

    /// Slots of the allocated blocks whose box may project into `camera`'s image within
    /// its depth range (conservative: the bounding box of the projected corners; a block
    /// straddling the camera plane counts). With `hidden_behind`, a block where grid =
    /// world whose nearest corner is more than [`DepthTiles::HIDDEN_MARGIN`] truncation
    /// distances behind the deepest sample of every tile its footprint (grown by a pixel)
    /// meets is left out: `integrate_block` would update none of its voxels.
    fn frustum_slots(&self, camera: &Camera, hidden_behind: Option<&DepthTiles>) -> Vec<u32> {
        let cfg = &self.config;
        let (w, h) = (camera.width as f32, camera.height as f32);
        let side = (BLOCK as f32) * cfg.voxel_size;
        let hidden_margin = DepthTiles::HIDDEN_MARGIN * cfg.truncation;
        self.keys
            .par_iter()
            .enumerate()
            .filter_map(|(slot, key)| {
                let q0 = key.as_vec3() * side;
                let (mut zmin, mut zmax) = (f32::INFINITY, f32::NEG_INFINITY);
                let (mut umin, mut umax, mut vmin, mut vmax) = (f32::INFINITY, f32::NEG_INFINITY, f32::INFINITY, f32::NEG_INFINITY);
                let mut behind = false;
                for c in 0..8 {
                    let corner = q0 + Vec3::new((c & 1) as f32, ((c >> 1) & 1) as f32, ((c >> 2) & 1) as f32) * side;
                    let p = camera.to_camera(cfg.space.to_world(corner));
                    zmin = zmin.min(p.z);
                    zmax = zmax.max(p.z);
                    if p.z <= 1e-6 {
                        behind = true;
                        continue;
                    }
                    let (u, v) = (camera.fx * p.x / p.z + camera.cx, camera.fy * p.y / p.z + camera.cy);
                    (umin, umax, vmin, vmax) = (umin.min(u), umax.max(u), vmin.min(v), vmax.max(v));
                }
                let in_range = zmax > cfg.depth_min.max(1e-6) && zmin <= cfg.depth_max;
                let on_image = behind || (umax >= 0.0 && umin < w && vmax >= 0.0 && vmin < h);
                let hidden = !behind
                    && hidden_behind.is_some_and(|tiles| {
                        cfg.space.is_identity_on(q0, q0 + Vec3::splat(side))
                            && tiles.deepest_in(umin - 1.0, umax + 1.0, vmin - 1.0, vmax + 1.0) < zmin - hidden_margin
                    });
                (in_range && on_image && !hidden).then_some(slot as u32)
            })
            .collect()
    }

    /// Allocates empty blocks at `keys` where none is (a volume mirroring another's
    /// layout). Fails past the block budget without changing anything.
    pub fn allocate(&mut self, keys: &[BlockKey]) -> Result<()> {
        let new: Vec<BlockKey> = keys.iter().filter(|k| !self.index.contains_key(k)).copied().collect();
        if self.blocks.len() + new.len() > self.config.max_blocks {
            let budget = self.config.max_blocks;
            return Err(Error::BlockBudget {
                needed: self.blocks.len() + new.len(),
                budget,
                budget_mib: (budget * VoxelBlock::BYTES) as f64 / (1 << 20) as f64,
            });
        }
        for k in new {
            if self.index.contains_key(&k) {
                continue;
            }
            self.index.insert(k, self.blocks.len() as u32);
            self.keys.push(k);
            self.blocks.push(VoxelBlock::new());
        }
        self.generation = next_generation();
        Ok(())
    }

    /// The block at `key`, allocated (empty) if absent, for writing. Fails past the block
    /// budget without changing anything.
    pub fn block_mut_or_insert(&mut self, key: BlockKey) -> Result<&mut VoxelBlock> {
        self.allocate(&[key])?;
        let slot = self.index[&key];
        Ok(self.block_in_slot_mut(slot))
    }

    /// Integrates the blocks of a prepared view (allocated, their slots in `view`).
    fn integrate_prepared(&mut self, view: &PreparedView, camera: &Camera, depth: &[f32], weight: Option<&[f32]>, color: Option<&[f32]>) -> IntegrationReport {
        let cfg = self.config;
        // Disjoint mutable access to the touched blocks.
        let mut mark = vec![false; self.blocks.len()];
        for &s in &view.slots {
            mark[s as usize] = true;
        }
        let keys = &self.keys;
        let mut work: Vec<(BlockKey, &mut Box<VoxelBlock>)> = self.blocks.iter_mut().enumerate().filter(|(i, _)| mark[*i]).map(|(i, b)| (keys[i], b)).collect();
        let ctx = ProjectCtx::new(camera, depth, weight, color, &cfg);
        // Runs of blocks in slot order, each block integrated while the next one's voxels
        // are prefetched (its memory is not adjacent: blocks are allocated one by one).
        let results: Vec<(BlockKey, usize, u8)> = work
            .par_chunks_mut(PREFETCH_RUN)
            .flat_map_iter(|run| {
                let mut out = Vec::with_capacity(run.len());
                for i in 0..run.len() {
                    let (head, tail) = run.split_at_mut(i + 1);
                    let (key, block) = &mut head[i];
                    let next = tail.first().map(|(_, b)| &***b);
                    let (n, m) = integrate_block(&ctx, *key, block, next);
                    out.push((*key, n, m));
                }
                out
            })
            .collect();
        self.finish_view(view, results)
    }

    /// The first half of [`Tsdf::integrate`]: checks the sizes, finds the blocks the view
    /// touches and allocates the new ones (empty) at the end of the slot list. Fails
    /// without changing the volume if a size is wrong or the block budget would be
    /// exceeded. The caller updates the voxels of `touched` (on any device), then calls
    /// [`Tsdf::finish_view`].
    pub fn prepare_view(&mut self, camera: &Camera, depth: &[f32], color: Option<&[f32]>) -> Result<PreparedView> {
        let (w, h) = (camera.width as usize, camera.height as usize);
        if depth.len() != w * h {
            return Err(Error::Config(format!("depth map has {} pixels, camera '{}' is {w}x{h}", depth.len(), camera.name)));
        }
        if let Some(c) = color
            && c.len() != w * h * 3
        {
            return Err(Error::Config(format!("colour image has {} values, camera '{}' needs {}", c.len(), camera.name, w * h * 3)));
        }
        let cfg = self.config;
        let touched = self.candidate_blocks(camera, depth);
        let new: Vec<BlockKey> = touched.iter().filter(|k| !self.index.contains_key(k)).copied().collect();
        if self.blocks.len() + new.len() > cfg.max_blocks {
            return Err(Error::BlockBudget {
                needed: self.blocks.len() + new.len(),
                budget: cfg.max_blocks,
                budget_mib: (cfg.max_blocks * VoxelBlock::BYTES) as f64 / (1 << 20) as f64,
            });
        }
        for k in &new {
            self.index.insert(*k, self.blocks.len() as u32);
            self.keys.push(*k);
            self.blocks.push(VoxelBlock::new());
        }
        self.generation = next_generation();
        let slots = touched.iter().map(|k| self.index[k]).collect();
        Ok(PreparedView { touched, slots, allocated: new.len() })
    }

    /// The second half of [`Tsdf::integrate`]: the report with the dirty blocks, from each
    /// touched block's `(key, voxels updated, mask)`. Bit 0 of the mask says that a voxel
    /// changed in a way the mesh may read (see [`TsdfConfig::mesh_weight_bound`]); the
    /// block is dirty then. Bit `d` (`d = x | 2y | 4z`, `1..8`) is set when such a voxel
    /// lies at local 0 on the axes of `d` (so the backward neighbour `key - d` reads it).
    pub fn finish_view(&self, view: &PreparedView, results: Vec<(BlockKey, usize, u8)>) -> IntegrationReport {
        let updated = results.iter().map(|r| r.1).sum();
        let mut dirty: Vec<BlockKey> = results
            .par_iter()
            .filter(|r| r.2 & 1 != 0)
            .flat_map_iter(|&(key, _, neg_mask)| {
                let backward = (1..8u8)
                    .filter(move |d| neg_mask & (1 << d) != 0)
                    .map(move |d| key - IVec3::new((d & 1) as i32, ((d >> 1) & 1) as i32, ((d >> 2) & 1) as i32));
                std::iter::once(key).chain(backward.filter(|nb| self.index.contains_key(nb)))
            })
            .collect();
        sort_block_keys(&mut dirty);
        IntegrationReport { blocks_touched: view.touched.len(), blocks_allocated: view.allocated, voxels_updated: updated, dirty }
    }

    /// The slot (dense index, `0..block_count()`) of the block at `key`. Slots are stable
    /// while the volume only grows; [`Tsdf::generation`] changes whenever they may not be.
    pub fn slot(&self, key: BlockKey) -> Option<u32> {
        self.index.get(&key).copied()
    }

    /// The block in `slot`, mutable (counts as a change of the volume).
    pub fn block_in_slot_mut(&mut self, slot: u32) -> &mut VoxelBlock {
        self.generation = next_generation();
        &mut self.blocks[slot as usize]
    }

    /// The block in `slot` and its key.
    pub fn block_in_slot(&self, slot: u32) -> (BlockKey, &VoxelBlock) {
        (self.keys[slot as usize], &self.blocks[slot as usize])
    }

    /// A stamp that changes with every change of voxel data or slots (unique across the
    /// volumes of the process, so a clone that diverges never matches its original).
    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// Blocks within the truncation band of any valid depth sample, sorted, unique.
    fn candidate_blocks(&self, cam: &Camera, depth: &[f32]) -> Vec<BlockKey> {
        let cfg = &self.config;
        let (w, h) = (cam.width as usize, cam.height as usize);
        let block_m = cfg.voxel_size * BLOCK as f32;
        // Pixel stride: neighbouring samples stay well inside one block at the farthest depth.
        let far = depth
            .par_chunks(w.max(1) * 16)
            .map(|c| c.iter().fold(0f32, |m, &d| if d > cfg.depth_min && d <= cfg.depth_max && d > m { d } else { m }))
            .reduce(|| 0.0, f32::max);
        if far <= 0.0 {
            return vec![];
        }
        // Outside a contracted region blocks grow faster with distance than pixel
        // footprints (see `GridSpace`), so twice the far side of the region bounds the
        // stride everywhere.
        let far = match cfg.space.region() {
            Some((lo, hi)) => far.min(2.0 * ((cam.centre() - (lo + hi) * 0.5).length() + (hi - lo).length() * 0.5)),
            None => far,
        };
        let stride = ((0.5 * block_m * cam.fx.min(cam.fy) / far).floor() as usize).clamp(1, 8);
        let step = 0.5 * block_m;
        let inv_voxel = 1.0 / cfg.voxel_size;
        let space = cfg.space;
        let mut keys: Vec<BlockKey> = (0..h)
            .into_par_iter()
            .step_by(stride)
            .flat_map_iter(|y| {
                let mut out = RecentKeys::default();
                for x in (0..w).step_by(stride) {
                    let d = depth[y * w + x];
                    if !(d > cfg.depth_min && d <= cfg.depth_max) {
                        continue;
                    }
                    let ray = cam.ray_cam(x as f32 + 0.5, y as f32 + 0.5);
                    let surface = cam.to_world(ray * d);
                    if !space.admits(surface, cfg.truncation) {
                        continue;
                    }
                    if !space.is_warped() {
                        let (z0, z1) = ((d - cfg.truncation).max(cfg.depth_min.max(1e-6)), d + cfg.truncation);
                        let n = ((z1 - z0) / step).ceil().max(1.0) as usize;
                        for k in 0..=n {
                            let z = z0 + (z1 - z0) * k as f32 / n as f32;
                            let p = cam.to_world(ray * z) * inv_voxel;
                            let g = p.floor().as_ivec3();
                            out.push(Tsdf::split(g).0);
                        }
                        continue;
                    }
                    // Contracted: the band is `truncation` grid units either side of
                    // the surface's grid point, walked along the ray's image in the grid
                    // with steps of about half a block (adapted to the local scale).
                    let ray_len = ray.length();
                    let qs = space.to_grid(surface);
                    out.push(Tsdf::split((qs * inv_voxel).floor().as_ivec3()).0);
                    for dir in [-1.0f32, 1.0] {
                        let (mut z, mut q) = (d, qs);
                        let mut dz = step * space.min_scale_at(qs) / ray_len;
                        for _ in 0..256 {
                            let z1 = z + dir * dz;
                            if z1 <= cfg.depth_min.max(1e-6) {
                                break;
                            }
                            let q1 = space.to_grid(cam.to_world(ray * z1));
                            out.push(Tsdf::split((q1 * inv_voxel).floor().as_ivec3()).0);
                            if (q1 - qs).length() >= cfg.truncation {
                                break;
                            }
                            let moved = (q1 - q).length().max(1e-12);
                            dz *= (step / moved).clamp(0.25, 4.0);
                            (z, q) = (z1, q1);
                        }
                    }
                }
                out.keys
            })
            .collect();
        sort_block_keys(&mut keys);
        keys
    }

    /// Writes an analytic signed distance field `f` (world units, negative inside) into the
    /// voxels of the grid box `[lo, hi]` (grid coordinates; the world box where the grid
    /// is uniform): each voxel within the truncation band gets `f` at its world position
    /// (in grid units: divided by the local scale), the weight `weight` and a grey colour; blocks with no
    /// voxel in the band are not allocated. For tests and benchmarks of meshing without
    /// cameras. Fails without changing the volume past the block budget.
    pub fn fill_sdf(&mut self, lo: Vec3, hi: Vec3, f: impl Fn(Vec3) -> f32, weight: f32) -> Result<()> {
        let vs = self.config.voxel_size;
        let tr = self.config.truncation;
        let space = self.config.space;
        let (glo, ghi) = ((lo / vs).floor().as_ivec3(), (hi / vs).ceil().as_ivec3());
        let (blo, bhi) = (Tsdf::split(glo).0, Tsdf::split(ghi).0);
        let mut filled = vec![];
        for bz in blo.z..=bhi.z {
            for by in blo.y..=bhi.y {
                for bx in blo.x..=bhi.x {
                    let key = IVec3::new(bx, by, bz);
                    let mut b = VoxelBlock::new();
                    let mut any = false;
                    for z in 0..BLOCK {
                        for y in 0..BLOCK {
                            for x in 0..BLOCK {
                                let g = key * BLOCK + IVec3::new(x, y, z);
                                let q = g.as_vec3() * vs;
                                let d = f(space.to_world(q)) / space.scale_at(q);
                                if d.abs() < tr {
                                    let i = VoxelBlock::index(x, y, z);
                                    b.sdf[i] = d;
                                    b.weight[i] = weight;
                                    b.rgbw[i] = [0.5, 0.5, 0.5, weight];
                                    any = true;
                                }
                            }
                        }
                    }
                    if any {
                        filled.push((key, b));
                    }
                }
            }
        }
        let new = filled.iter().filter(|(k, _)| !self.index.contains_key(k)).count();
        if self.blocks.len() + new > self.config.max_blocks {
            let budget = self.config.max_blocks;
            return Err(Error::BlockBudget { needed: self.blocks.len() + new, budget, budget_mib: (budget * VoxelBlock::BYTES) as f64 / (1 << 20) as f64 });
        }
        self.generation = next_generation();
        for (k, b) in filled {
            match self.index.get(&k) {
                Some(&i) => self.blocks[i as usize] = b,
                None => {
                    self.index.insert(k, self.blocks.len() as u32);
                    self.keys.push(k);
                    self.blocks.push(b);
                }
            }
        }
        Ok(())
    }

    /// Changes the block budget (blocks already held stay, even past it).
    pub fn set_max_blocks(&mut self, max_blocks: usize) {
        self.config.max_blocks = max_blocks.max(1);
    }

    /// Moves the volume into grid space `space`: drops the blocks `remove`, then adds
    /// `insert` (unique keys, replacing any block of the same key). Fails past the block
    /// budget without changing anything.
    pub(super) fn replace_blocks(&mut self, space: GridSpace, remove: &[BlockKey], insert: Vec<(BlockKey, Box<VoxelBlock>)>) -> Result<()> {
        let gone: rustc_hash::FxHashSet<BlockKey> = remove.iter().chain(insert.iter().map(|(k, _)| k)).copied().collect();
        let kept = self.keys.iter().filter(|k| !gone.contains(k)).count();
        if kept + insert.len() > self.config.max_blocks {
            let budget = self.config.max_blocks;
            return Err(Error::BlockBudget { needed: kept + insert.len(), budget, budget_mib: (budget * VoxelBlock::BYTES) as f64 / (1 << 20) as f64 });
        }
        self.generation = next_generation();
        let (keys, blocks) = (std::mem::take(&mut self.keys), std::mem::take(&mut self.blocks));
        self.index.clear();
        for (k, b) in keys.into_iter().zip(blocks).filter(|(k, _)| !gone.contains(k)).chain(insert) {
            self.index.insert(k, self.blocks.len() as u32);
            self.keys.push(k);
            self.blocks.push(b);
        }
        self.config.space = space;
        Ok(())
    }

    /// Removes every voxel (keeps the configuration).
    pub fn clear(&mut self) {
        self.generation = next_generation();
        self.index.clear();
        self.keys.clear();
        self.blocks.clear();
    }
}

/// The block keys one image row's samples touch, without the repeats of its recent
/// samples (neighbouring pixels march through mostly the same blocks, so this removes
/// most duplicates before the global sort).
struct RecentKeys {
    keys: Vec<BlockKey>,
    /// A direct-mapped cache of pushed keys: slot `hash(key) % RECENT_SLOTS` holds the
    /// latest key that hashed there (valid where its bit of `filled` is set).
    recent: [BlockKey; RECENT_SLOTS],
    filled: u64,
}

/// Slots of [`RecentKeys`]' cache (one bit each in a `u64`).
const RECENT_SLOTS: usize = 64;

impl Default for RecentKeys {
    fn default() -> Self {
        RecentKeys { keys: Vec::new(), recent: [BlockKey::ZERO; RECENT_SLOTS], filled: 0 }
    }
}

impl RecentKeys {
    /// Records `key` unless the cache holds it: one hash and one compare, where a linear
    /// scan of the last 16 keys cost 16 (a view pushes hundreds of thousands of keys).
    #[inline]
    fn push(&mut self, key: BlockKey) {
        let h = (key.x as u32).wrapping_mul(0x9e37_79b1) ^ (key.y as u32).wrapping_mul(0x85eb_ca77) ^ (key.z as u32).wrapping_mul(0xc2b2_ae3d);
        let slot = (h >> 26) as usize;
        if self.filled & (1 << slot) != 0 && self.recent[slot] == key {
            return;
        }
        self.keys.push(key);
        self.recent[slot] = key;
        self.filled |= 1 << slot;
    }
}

/// Sorts block keys by `(x, y, z)` and removes repeats. Keys within `±2^20` on every axis
/// (all but absurd volumes) sort as one packed `u64` each, which orders the same way and
/// compares in one instruction instead of three.
fn sort_block_keys(keys: &mut Vec<BlockKey>) {
    const HALF: i32 = 1 << 20;
    let packable = keys.iter().all(|k| k.to_array().iter().all(|c| c.unsigned_abs() < HALF as u32));
    if !packable {
        keys.par_sort_unstable_by_key(|k| (k.x, k.y, k.z));
        keys.dedup();
        return;
    }
    let field = |c: i32| (c + HALF) as u64;
    let mut packed: Vec<u64> = keys.par_iter().map(|k| (field(k.x) << 42) | (field(k.y) << 21) | field(k.z)).collect();
    packed.par_sort_unstable();
    packed.dedup();
    let mask = (1u64 << 21) - 1;
    let unfield = |p: u64| (p & mask) as i32 - HALF;
    *keys = packed.par_iter().map(|&p| BlockKey::new(unfield(p >> 42), unfield(p >> 21), unfield(p))).collect();
}

/// Checks a per-pixel integration weight map against its depth map: one value per pixel,
/// each finite and `>= 0`; the error names the camera and the first bad pixel.
pub fn check_weights(camera: &Camera, depth: &[f32], weight: Option<&[f32]>) -> Result<()> {
    let Some(wt) = weight else { return Ok(()) };
    if wt.len() != depth.len() {
        return Err(Error::Config(format!("weight map has {} pixels, camera '{}' depth map has {}", wt.len(), camera.name, depth.len())));
    }
    if let Some(i) = wt.iter().position(|w| !(w.is_finite() && *w >= 0.0)) {
        let x = i % camera.width.max(1) as usize;
        let y = i / camera.width.max(1) as usize;
        return Err(Error::Config(format!("weight map of camera '{}' has {} at pixel ({x}, {y}); weights must be finite and >= 0", camera.name, wt[i])));
    }
    Ok(())
}

/// The deepest valid sample (camera z, scene units) in each [`DepthTiles::TILE`]-pixel
/// square tile of a view's depth map: what carving needs to skip the blocks that lie
/// wholly behind the view's surface. A tile without a depth in `(depth_min, depth_max]`
/// holds `-inf` (no pixel there updates anything).
///
/// Why a block behind every tile's deepest sample by more than `2 * truncation` takes
/// nothing (where grid = world, so a voxel's ray length `r = |p| / z >= 1`): a voxel at
/// camera depth `z` updates from its nearest pixel's depth `d` only if
/// `(d - z) * r >= -truncation * (1 + r)`, i.e. `d - z >= -truncation * (1 + 1 / r) >=
/// -2 * truncation`. The nearest pixel lies in the bounding box of the projected block
/// corners (perspective keeps a box in front of the camera inside their convex hull),
/// and `z` is at least the corners' smallest.
pub struct DepthTiles {
    /// Tiles across and down.
    nx: usize,
    ny: usize,
    /// Row-major, `nx * ny`.
    deepest: Vec<f32>,
}

impl DepthTiles {
    /// Tile edge, pixels.
    pub const TILE: usize = 16;
    /// How far behind the deepest sample a block must lie to be skipped, in truncation
    /// distances: the bound 2 of the type's doc, with room for rounding.
    pub const HIDDEN_MARGIN: f32 = 2.5;

    /// The tiles of `depth` (row-major, `camera.width * camera.height`); `None` when the
    /// sizes do not match (then nothing is skipped).
    pub fn new(depth: &[f32], camera: &Camera, cfg: &TsdfConfig) -> Option<Self> {
        let (w, h) = (camera.width as usize, camera.height as usize);
        if w == 0 || h == 0 || depth.len() != w * h {
            return None;
        }
        let (near, far) = (cfg.depth_min, cfg.depth_max);
        let t = Self::TILE;
        let (nx, ny) = (w.div_ceil(t), h.div_ceil(t));
        let deepest: Vec<f32> = depth
            .par_chunks(t * w)
            .flat_map_iter(|band| {
                let mut row = vec![f32::NEG_INFINITY; nx];
                for line in band.chunks_exact(w) {
                    for (m, px) in row.iter_mut().zip(line.chunks(t)) {
                        for &d in px {
                            // (NaN fails both comparisons.)
                            if d > near && d <= far && d > *m {
                                *m = d;
                            }
                        }
                    }
                }
                row
            })
            .collect();
        Some(DepthTiles { nx, ny, deepest })
    }

    /// The deepest sample over the tiles that meet the pixel box `[u0, u1] x [v0, v1]`
    /// (pixel coordinates; clamped to the image, so a box off the image reads its edge
    /// tiles: callers test `on_image` first).
    pub fn deepest_in(&self, u0: f32, u1: f32, v0: f32, v1: f32) -> f32 {
        let t = Self::TILE as f32;
        let tile = |x: f32, n: usize| -> usize { ((x / t).floor().max(0.0) as usize).min(n - 1) };
        let (x0, x1) = (tile(u0, self.nx), tile(u1, self.nx));
        let (y0, y1) = (tile(v0, self.ny), tile(v1, self.ny));
        let mut m = f32::NEG_INFINITY;
        for y in y0..=y1 {
            for &d in &self.deepest[y * self.nx + x0..=y * self.nx + x1] {
                m = m.max(d);
            }
        }
        m
    }
}

/// Blocks per run of [`Tsdf::integrate`]'s parallel loop: a thread takes a run and
/// prefetches each block's successor in it.
const PREFETCH_RUN: usize = 32;

/// Asks the CPU to bring the cache lines `3 row .. 3 row + 3` of `block` (192 lines of 64
/// bytes in all) into the cache, so that the 64 rows of one block prefetch the whole of the
/// next. A hint only: it reads nothing the program sees and never faults.
#[inline(always)]
fn prefetch_block_part(block: &VoxelBlock, row: usize) {
    const LINES: usize = VoxelBlock::BYTES.div_ceil(64);
    let base: *const u8 = (block as *const VoxelBlock).cast();
    for line in (3 * row..3 * row + 3).filter(|&l| l < LINES) {
        prefetch_line(base.wrapping_add(line * 64));
    }
}

/// `prefetcht0` of the cache line at `p` (nothing on other architectures).
#[inline(always)]
#[allow(unsafe_code)]
fn prefetch_line(p: *const u8) {
    // SAFETY: a prefetch is a hint; it does not access memory as far as the program can
    // observe and does not fault on any address (the pointer is never dereferenced).
    #[cfg(target_arch = "x86_64")]
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(p.cast())
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// Per-view constants for voxel projection.
struct ProjectCtx<'a> {
    cam: &'a Camera,
    depth: &'a [f32],
    /// Per-pixel integration weight (`None`: 1).
    weight: Option<&'a [f32]>,
    color: Option<&'a [f32]>,
    cfg: &'a TsdfConfig,
}

impl<'a> ProjectCtx<'a> {
    fn new(cam: &'a Camera, depth: &'a [f32], weight: Option<&'a [f32]>, color: Option<&'a [f32]>, cfg: &'a TsdfConfig) -> Self {
        ProjectCtx { cam, depth, weight, color, cfg }
    }

    /// Bilinear depth for a row of voxels, branch free (all four loads are made for every
    /// lane, from clamped indices): lane `k` is the bilinear depth between the four pixel
    /// centres around `(u[k], v[k])` when all four are valid and within one truncation
    /// distance of each other (no blending across depth edges), else `nearest[k]`. The
    /// result differs from `nearest[k]` by at most `truncation`.
    #[inline]
    fn bilinear_row(&self, u: f32x8, v: f32x8, nearest: f32x8) -> f32x8 {
        let (w, h) = (self.cam.width as i32, self.cam.height as i32);
        let wu = w as usize;
        let last = self.depth.len() - 1;
        let (near, far, trunc) = (f32x8::splat(self.cfg.depth_min), f32x8::splat(self.cfg.depth_max), f32x8::splat(self.cfg.truncation));
        let half = f32x8::splat(0.5);
        let (fu, fv) = (u - half, v - half);
        let (x0f, y0f) = (fu.floor(), fv.floor());
        let (x0, y0) = (x0f.trunc_int(), y0f.trunc_int());
        let zero = i32x8::splat(0);
        // `x0 + 1 < w` as `x0 < w - 1` (no overflow where a projection saturates).
        let inb: f32x8 = wide::bytemuck::cast(x0.simd_ge(zero) & y0.simd_ge(zero) & x0.simd_lt(i32x8::splat(w - 1)) & y0.simd_lt(i32x8::splat(h - 1)));
        let i = (y0.max(zero).min(i32x8::splat((h - 2).max(0))) * i32x8::splat(w) + x0.max(zero).min(i32x8::splat((w - 2).max(0)))).to_array();
        let gather = |off: usize| f32x8::from(std::array::from_fn::<f32, ROW, _>(|k| self.depth[(i[k] as usize + off).min(last)]));
        let (q0, q1, q2, q3) = (gather(0), gather(1), gather(wu), gather(wu + 1));
        let lo = q0.min(q1).min(q2).min(q3);
        let hi = q0.max(q1).max(q2).max(q3);
        let good = inb & lo.simd_gt(near) & hi.simd_le(far) & (hi - lo).simd_le(trunc);
        let (tx, ty) = (fu - x0f, fv - y0f);
        let top = q0 + (q1 - q0) * tx;
        let bot = q2 + (q3 - q2) * tx;
        let b = top + (bot - top) * ty;
        good.select(b, nearest)
    }
}

/// Integrates the view into one block. Returns the voxels updated and the mask of
/// [`Tsdf::finish_view`]: bit 0 when a voxel changed as the mesh may see it, bit `d`
/// (`d = x | 2y | 4z`) for the backward neighbours whose cubes read such a voxel.
///
/// A block row (8 voxels along x, contiguous in memory) is one 8-lane vector (`wide`, AVX2
/// under the crate's x86-64-v3 target): projection, masks and the running averages are
/// vector operations; only the depth, weight and colour reads are per lane. The result is
/// the same bit for bit as the plain per-voxel update (tested). `next`: the block the
/// caller integrates next, prefetched row by row meanwhile.
fn integrate_block(ctx: &ProjectCtx, key: BlockKey, block: &mut VoxelBlock, next: Option<&VoxelBlock>) -> (usize, u8) {
    let cam = ctx.cam;
    let cfg = ctx.cfg;
    let vs = cfg.voxel_size;
    let trunc = cfg.truncation;
    let base = key * BLOCK;
    let mut updated = 0;
    let mut neg_mask = 0u8;
    // The camera-frame position is affine in the local voxel index.
    let origin = cam.to_camera(base.as_vec3() * vs);
    let ax = cam.rotation * Vec3::new(vs, 0.0, 0.0);
    let ay = cam.rotation * Vec3::new(0.0, vs, 0.0);
    let az = cam.rotation * Vec3::new(0.0, 0.0, vs);
    let (w, h) = (cam.width as i32, cam.height as i32);
    let last = (w * h - 1) as usize;
    // Where the grid is warped, positions are mapped voxel by voxel and distances are
    // divided by the local scale (grid units, see `GridSpace`).
    let space = cfg.space;
    let warped = !space.is_identity_on(base.as_vec3() * vs, (base + IVec3::splat(BLOCK - 1)).as_vec3() * vs);
    let (wf, hf) = (w as f32, h as f32);
    let (near, far) = (cfg.depth_min, cfg.depth_max);
    let t_lane = f32x8::from([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]);
    let (fx, fy, cx, cy) = (f32x8::splat(cam.fx), f32x8::splat(cam.fy), f32x8::splat(cam.cx), f32x8::splat(cam.cy));
    let (zero, one, eps) = (f32x8::splat(0.0), f32x8::splat(1.0), f32x8::splat(1e-6));
    let (trunc_v, neg_trunc) = (f32x8::splat(trunc), f32x8::splat(-trunc));
    let (near_v, far_v) = (f32x8::splat(near), f32x8::splat(far));
    let (wf_v, hf_v, wf1, hf1) = (f32x8::splat(wf), f32x8::splat(hf), f32x8::splat(wf - 1.0), f32x8::splat(hf - 1.0));
    let (max_w, bound) = (f32x8::splat(cfg.max_weight), f32x8::splat(cfg.mesh_weight_bound));
    let w_i = i32x8::splat(w);
    for lz in 0..BLOCK {
        for ly in 0..BLOCK {
            if let Some(next) = next {
                prefetch_block_part(next, (lz * BLOCK + ly) as usize);
            }
            // Camera-frame positions of the row's voxels, one lane per voxel (x).
            let (px, py, pz, inv_scale) = if warped {
                let (mut ax_, mut ay_, mut az_, mut is_) = ([0f32; ROW], [0f32; ROW], [0f32; ROW], [1f32; ROW]);
                for lx in 0..ROW {
                    let q = (base + IVec3::new(lx as i32, ly, lz)).as_vec3() * vs;
                    is_[lx] = 1.0 / space.scale_at(q);
                    let p = cam.to_camera(space.to_world(q));
                    (ax_[lx], ay_[lx], az_[lx]) = (p.x, p.y, p.z);
                }
                (f32x8::from(ax_), f32x8::from(ay_), f32x8::from(az_), f32x8::from(is_))
            } else {
                let row = origin + ay * ly as f32 + az * lz as f32;
                (
                    f32x8::splat(row.x) + f32x8::splat(ax.x) * t_lane,
                    f32x8::splat(row.y) + f32x8::splat(ax.y) * t_lane,
                    f32x8::splat(row.z) + f32x8::splat(ax.z) * t_lane,
                    one,
                )
            };
            // Project; the nearest pixel's index (clamped into the image; `inside` says
            // whether it was).
            let inv_z = one / pz.max(eps);
            let (xn, yn) = (px * inv_z, py * inv_z);
            let u = fx * xn + cx;
            let v = fy * yn + cy;
            let (fu, fv) = (u.floor(), v.floor());
            let inside = pz.simd_gt(eps) & fu.simd_ge(zero) & fv.simd_ge(zero) & fu.simd_lt(wf_v) & fv.simd_lt(hf_v);
            let (cu, cv) = (fu.max(zero).min(wf1).trunc_int(), fv.max(zero).min(hf1).trunc_int());
            let pix = (cv * w_i + cu).to_array();
            // `ray_len` converts a z difference into a grid-unit distance along the ray.
            let rl = (one + xn * xn + yn * yn).sqrt() * inv_scale;
            // The depths and the pixels' weights (gathers, scalar).
            let dn = f32x8::from(std::array::from_fn::<f32, ROW, _>(|k| ctx.depth[(pix[k] as usize).min(last)]));
            let wp = match ctx.weight {
                Some(wt) => f32x8::from(std::array::from_fn::<f32, ROW, _>(|k| wt[(pix[k] as usize).min(last)])),
                None => one,
            };
            // Which voxels get an update. A voxel farther behind the nearest pixel's
            // surface than `trunc` plus what bilinear can move it (`trunc * ray_len`) is
            // skipped without interpolating.
            let sdf_near = (dn - pz) * rl;
            let trunc_rl = trunc_v * rl;
            let ok = inside & dn.simd_gt(near_v) & dn.simd_le(far_v) & wp.simd_gt(zero) & sdf_near.simd_ge(neg_trunc - trunc_rl);
            let todo = ok.to_bitmask();
            if todo == 0 {
                continue;
            }
            let band = (ok & (sdf_near - trunc_rl).simd_lt(trunc_v)).to_bitmask();
            // The truncated distance each voxel integrates. Bilinear moves the depth by at
            // most `trunc` (so the grid distance by at most `trunc * ray_len`): a voxel that
            // far in front of the nearest pixel's surface takes `+trunc` as it is; the
            // others interpolate (only rows with a voxel near the surface do).
            let depth_at = match cfg.sampling {
                DepthSampling::Bilinear if band != 0 => ctx.bilinear_row(u, v, dn),
                _ => dn,
            };
            let free = (sdf_near - trunc_rl).simd_ge(trunc_v);
            let sdf = (depth_at - pz) * rl;
            let s = (free | sdf.simd_gt(trunc_v)).select(trunc_v, sdf);
            let upd = ok & (free | sdf.simd_ge(neg_trunc));
            let in_band = s.simd_lt(trunc_v);
            // The running average with the new sample's share w_p / (w0 + w_p)
            // (saturating), over the row's contiguous voxels.
            let i0 = VoxelBlock::index(0, ly, lz);
            let sdf_row: &mut [f32; ROW] = (&mut block.sdf[i0..i0 + ROW]).try_into().expect("a block row is ROW voxels");
            let weight_row: &mut [f32; ROW] = (&mut block.weight[i0..i0 + ROW]).try_into().expect("a block row is ROW voxels");
            let (s0, w0) = (f32x8::from(*sdf_row), f32x8::from(*weight_row));
            let w1 = (w0 + wp).min(max_w);
            let a = wp / w1;
            let s1 = s0 + (s - s0) * a;
            *sdf_row = upd.select(s1, s0).to_array();
            *weight_row = upd.select(w1, w0).to_array();
            let row_mask = upd.to_bitmask();
            if row_mask == 0 {
                continue;
            }
            // `seen`: the updates the mesh may see. A voxel that was free (+trunc) and is
            // observed free again keeps its distance bit for bit and gets no colour; only
            // its weight grows, which the mesh cannot see once it is at the bound.
            let unseen = s0.simd_eq(trunc_v) & w0.simd_ge(bound) & !in_band;
            let seen = (upd & !unseen).to_bitmask();
            // Colour only matters near the surface (voxblox does the same).
            if let Some(col) = ctx.color {
                let (wpa, mut near_mask) = (wp.to_array(), (upd & in_band).to_bitmask());
                while near_mask != 0 {
                    let lx = near_mask.trailing_zeros() as usize;
                    near_mask &= near_mask - 1;
                    let v = &mut block.rgbw[i0 + lx];
                    let cw = (v[3] + wpa[lx]).min(cfg.max_weight);
                    let ca = wpa[lx] / cw;
                    let px = pix[lx] as usize * 3;
                    for ch in 0..3 {
                        v[ch] += (col[px + ch] - v[ch]) * ca;
                    }
                    v[3] = cw;
                }
            }
            updated += row_mask.count_ones() as usize;
            if seen == 0 {
                continue;
            }
            neg_mask |= 1;
            // Every non-empty subset of the axes at local 0, for the row's changed voxels
            // (local x 0 adds the x axis).
            let m_row = (((ly == 0) as u8) << 1) | (((lz == 0) as u8) << 2);
            for m in [m_row, if seen & 1 != 0 { m_row | 1 } else { 0 }] {
                let mut d = m;
                while d != 0 {
                    neg_mask |= 1 << d;
                    d = (d - 1) & m;
                }
            }
        }
    }
    (updated, neg_mask)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> Camera {
        crate::camera::Camera::from_cam_to_world("t".into(), 32, 32, [32.0, 32.0, 16.0, 16.0], glam::Mat3::IDENTITY, Vec3::ZERO)
    }

    /// Voxel 0.05, truncation 0.2, nearest-pixel depth, depths up to 5.
    fn small(max_blocks: usize, space: GridSpace) -> TsdfConfig {
        TsdfConfig {
            voxel_size: 0.05,
            truncation: 0.2,
            max_weight: 10.0,
            depth_min: 0.0,
            depth_max: 5.0,
            max_blocks,
            sampling: DepthSampling::Nearest,
            space,
            mesh_weight_bound: f32::MAX,
        }
    }

    /// The per-voxel update written plainly (one voxel at a time, the definitions of
    /// `integrate_block`'s doc): the row-vectorised version must give exactly this.
    fn reference_update(cam: &Camera, depth: &[f32], weight: Option<&[f32]>, color: Option<&[f32]>, cfg: &TsdfConfig, key: BlockKey, block: &mut VoxelBlock) {
        let (w, h) = (cam.width as i32, cam.height as i32);
        let valid = |d: f32| d > cfg.depth_min && d <= cfg.depth_max;
        let trunc = cfg.truncation;
        for i in 0..BLOCK_VOXELS {
            let l = IVec3::new(i as i32 % BLOCK, (i as i32 / BLOCK) % BLOCK, i as i32 / (BLOCK * BLOCK));
            // Camera-frame position, affine in the local index (the same sums as the rows).
            let origin = cam.to_camera((key * BLOCK).as_vec3() * cfg.voxel_size);
            let axis = |a: Vec3| cam.rotation * (a * cfg.voxel_size);
            let p = origin + axis(Vec3::Y) * l.y as f32 + axis(Vec3::Z) * l.z as f32 + axis(Vec3::X) * l.x as f32;
            if p.z <= 1e-6 {
                continue;
            }
            let inv_z = 1.0 / p.z;
            let (xn, yn) = (p.x * inv_z, p.y * inv_z);
            let (u, v) = (cam.fx * xn + cam.cx, cam.fy * yn + cam.cy);
            let (fu, fv) = (u.floor(), v.floor());
            if !(fu >= 0.0 && fv >= 0.0 && fu < w as f32 && fv < h as f32) {
                continue;
            }
            let px = (fv as i32 * w + fu as i32) as usize;
            let d_near = depth[px];
            let wp = weight.map_or(1.0, |w| w[px]);
            if !valid(d_near) || wp <= 0.0 {
                continue;
            }
            let ray_len = (1.0 + xn * xn + yn * yn).sqrt();
            let sdf_near = (d_near - p.z) * ray_len;
            if sdf_near < -trunc - trunc * ray_len {
                continue;
            }
            let s = if sdf_near - trunc * ray_len >= trunc {
                trunc
            } else {
                let (gu, gv) = (u - 0.5, v - 0.5);
                let (x0, y0) = (gu.floor() as i32, gv.floor() as i32);
                let mut d = d_near;
                if cfg.sampling == DepthSampling::Bilinear && x0 >= 0 && y0 >= 0 && x0 + 1 < w && y0 + 1 < h {
                    let at = |x: i32, y: i32| depth[(y * w + x) as usize];
                    let q = [at(x0, y0), at(x0 + 1, y0), at(x0, y0 + 1), at(x0 + 1, y0 + 1)];
                    let lo = q.iter().copied().fold(f32::MAX, f32::min);
                    let hi = q.iter().copied().fold(f32::MIN, f32::max);
                    if valid(lo) && valid(hi) && hi - lo <= trunc {
                        let (tx, ty) = (gu - x0 as f32, gv - y0 as f32);
                        let top = q[0] + (q[1] - q[0]) * tx;
                        let bot = q[2] + (q[3] - q[2]) * tx;
                        d = top + (bot - top) * ty;
                    }
                }
                let sdf = (d - p.z) * ray_len;
                if sdf < -trunc {
                    continue;
                }
                sdf.min(trunc)
            };
            let w1 = (block.weight[i] + wp).min(cfg.max_weight);
            block.sdf[i] += (s - block.sdf[i]) * (wp / w1);
            block.weight[i] = w1;
            if s < trunc
                && let Some(col) = color
            {
                let cw = (block.rgbw[i][3] + wp).min(cfg.max_weight);
                for ch in 0..3 {
                    block.rgbw[i][ch] += (col[px * 3 + ch] - block.rgbw[i][ch]) * (wp / cw);
                }
                block.rgbw[i][3] = cw;
            }
        }
    }

    #[test]
    fn row_vectorised_integration_equals_the_plain_per_voxel_update_bit_for_bit() {
        // A tilted, rotated camera over a wavy surface with a depth edge, invalid pixels
        // (holes, too far), image-border cuts and colour; three views so running averages
        // and saturation (max weight 2) are exercised.
        let (w, h) = (61u32, 47u32);
        let views: Vec<(Camera, Vec<f32>, Vec<f32>)> = (0..3)
            .map(|k| {
                let rot = glam::Mat3::from_rotation_y(0.3 * k as f32 - 0.2) * glam::Mat3::from_rotation_x(0.15);
                let cam = Camera::from_cam_to_world(format!("v{k}"), w, h, [50.0, 52.0, 30.3, 22.8], rot, Vec3::new(0.1 * k as f32, -0.05, 0.0));
                let mut depth = vec![0f32; (w * h) as usize];
                let mut rgb = vec![0f32; (w * h * 3) as usize];
                for y in 0..h as usize {
                    for x in 0..w as usize {
                        let i = y * w as usize + x;
                        depth[i] = match (x + 3 * y + k) % 17 {
                            0 => 0.0,
                            1 => 9.0,
                            _ if x > 40 => 1.1 + 0.002 * y as f32,
                            _ => 1.5 + 0.05 * ((x as f32) * 0.3).sin() + 0.01 * y as f32,
                        };
                        rgb[i * 3..i * 3 + 3].copy_from_slice(&[x as f32 / w as f32, y as f32 / h as f32, 0.25 * k as f32]);
                    }
                }
                (cam, depth, rgb)
            })
            .collect();
        // Per-pixel weights: 0 on some pixels (with depth), fractions and values above 1.
        let weights: Vec<f32> = (0..(w * h) as usize).map(|i| [0.0, 0.3, 1.0, 1.7, 0.05][(i * 7 + i / 13) % 5]).collect();
        for (sampling, weight) in [
            (DepthSampling::Bilinear, None),
            (DepthSampling::Nearest, None),
            (DepthSampling::Bilinear, Some(weights.as_slice())),
            (DepthSampling::Nearest, Some(weights.as_slice())),
        ] {
            let cfg = TsdfConfig {
                voxel_size: 0.013,
                truncation: 0.04,
                max_weight: 2.0,
                depth_min: 0.1,
                depth_max: 5.0,
                max_blocks: 1 << 20,
                sampling,
                space: GridSpace::Uniform,
                mesh_weight_bound: f32::MAX,
            };
            let mut fast = Tsdf::new(cfg).unwrap();
            let mut plain = Tsdf::new(cfg).unwrap();
            for (k, (cam, depth, rgb)) in views.iter().enumerate() {
                let colour = (k != 1).then_some(rgb.as_slice());
                let rep = fast.integrate_weighted(cam, depth, weight, colour).unwrap();
                let view = plain.prepare_view(cam, depth, colour).unwrap();
                for &slot in &view.slots {
                    let key = plain.keys[slot as usize];
                    reference_update(cam, depth, weight, colour, &cfg, key, &mut plain.blocks[slot as usize]);
                }
                assert!(rep.voxels_updated > 1000, "{sampling:?} view {k}: {} voxels", rep.voxels_updated);
                assert_eq!(fast.keys, plain.keys);
                for (slot, (a, b)) in fast.blocks.iter().zip(&plain.blocks).enumerate() {
                    for i in 0..BLOCK_VOXELS {
                        let same = a.sdf[i].to_bits() == b.sdf[i].to_bits()
                            && a.weight[i].to_bits() == b.weight[i].to_bits()
                            && (0..4).all(|ch| a.rgbw[i][ch].to_bits() == b.rgbw[i][ch].to_bits());
                        assert!(
                            same,
                            "{sampling:?} weighted {} view {k}: block {} voxel {i} differs: {} / {} vs {} / {}",
                            weight.is_some(),
                            fast.keys[slot],
                            a.sdf[i],
                            a.weight[i],
                            b.sdf[i],
                            b.weight[i]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn carving_empties_existing_voxels_in_front_of_the_surface_and_allocates_nothing() {
        // A patch at z = 1 makes its blocks; a later view of a wall at z = 3 sees through
        // it. Plain integration leaves the patch (outside the wall's band); carving moves
        // its voxels towards free space. Everywhere else the two agree bit for bit.
        let c = cam();
        let patch = vec![1.0f32; 32 * 32];
        let wall = vec![3.0f32; 32 * 32];
        let mut plain = Tsdf::new(small(1 << 16, GridSpace::Uniform)).unwrap();
        plain.integrate(&c, &patch, None).unwrap();
        let mut carved = plain.clone();
        let patch_keys = plain.block_keys();
        let a = plain.integrate(&c, &wall, None).unwrap();
        let b = carved.integrate_carving(&c, &wall, None, None).unwrap();
        assert_eq!(plain.block_keys(), carved.block_keys(), "carving allocated blocks");
        assert!(b.voxels_updated > a.voxels_updated && b.dirty.len() > a.dirty.len());
        let (g, _) = Tsdf::split((Vec3::new(0.0, 0.0, 1.0) / 0.05).floor().as_ivec3());
        let mut moved = 0;
        for k in plain.block_keys() {
            let (p, q) = (plain.block(k).unwrap(), carved.block(k).unwrap());
            if !patch_keys.contains(&k) || k.z > g.z + 1 {
                assert_eq!((p.sdf, p.weight), (q.sdf, q.weight), "block {k} away from the patch changed");
                continue;
            }
            for i in 0..BLOCK_VOXELS {
                if p.weight[i] > 0.0 && q.weight[i] > p.weight[i] {
                    // One more observation, at +truncation (free).
                    assert!((q.sdf[i] - (p.sdf[i] + 0.2) * 0.5).abs() < 1e-5, "block {k} voxel {i}: {} -> {}", p.sdf[i], q.sdf[i]);
                    moved += 1;
                }
            }
        }
        assert!(moved > 1000, "{moved} patch voxels carved");
    }

    #[test]
    fn carving_skips_blocks_wholly_behind_the_surface_and_changes_nothing() {
        // A patch at z = 1 in front of a wall at z = 3 (carved), a surface at z = 4.3 behind
        // the wall (its blocks skipped), and the image's upper half without depth (blocks
        // seen only there take nothing either: its tiles are empty). Skipping must change nothing: the voxels, the
        // updates and the dirty blocks equal those of carving every frustum block.
        let c = cam();
        let cfg = small(1 << 16, GridSpace::Uniform);
        let mut t = Tsdf::new(cfg).unwrap();
        t.integrate(&c, &vec![1.0f32; 32 * 32], None).unwrap();
        t.fill_sdf(Vec3::new(-1.5, -1.5, 4.0), Vec3::new(1.5, 1.5, 4.6), |p| p.z - 4.3, 2.0).unwrap();
        let mut wall = vec![3.0f32; 32 * 32];
        wall[..32 * 16].fill(0.0);
        let rgb = vec![0.5f32; 32 * 32 * 3];
        let mut reference = t.clone();
        let a = t.integrate_carving(&c, &wall, None, Some(&rgb)).unwrap();

        let mut view = reference.prepare_view(&c, &wall, Some(&rgb)).unwrap();
        let every = reference.frustum_slots(&c, None);
        let tiles = DepthTiles::new(&wall, &c, &cfg).unwrap();
        let kept = reference.frustum_slots(&c, Some(&tiles));
        let skipped: Vec<BlockKey> = every.iter().filter(|s| !kept.contains(s)).map(|&s| reference.keys[s as usize]).collect();
        let (hidden, _) = Tsdf::split((Vec3::new(0.0, 0.0, 4.0) / 0.05).floor().as_ivec3());
        let (patch, _) = Tsdf::split((Vec3::new(0.0, 0.0, 1.0) / 0.05).floor().as_ivec3());
        assert!(skipped.iter().filter(|k| k.z >= hidden.z && k.y >= 0).count() > 20, "hidden blocks skipped: {skipped:?}");
        assert!(skipped.iter().all(|k| k.z >= hidden.z || k.y < 0), "only hidden blocks or the half without depth: {skipped:?}");
        assert!(kept.iter().any(|&s| reference.keys[s as usize].z == patch.z), "the patch in front is carved");
        assert!(kept.iter().all(|&s| reference.keys[s as usize].z < hidden.z), "a hidden block was kept");
        reference.merge_slots(&mut view, every);
        let b = reference.integrate_prepared(&view, &c, &wall, None, Some(&rgb));

        assert_eq!(a.voxels_updated, b.voxels_updated);
        assert_eq!(a.dirty, b.dirty);
        assert_eq!(a.blocks_touched + skipped.len(), b.blocks_touched);
        for k in reference.block_keys() {
            let (p, q) = (t.block(k).unwrap(), reference.block(k).unwrap());
            let bits = |b: &VoxelBlock| (b.sdf.map(f32::to_bits), b.weight.map(f32::to_bits), b.rgbw.map(|v| v.map(f32::to_bits)));
            assert!(bits(p) == bits(q), "block {k} differs");
        }
    }

    #[test]
    fn packed_key_sort_orders_and_dedups_like_the_tuple_sort() {
        // Negative and positive coordinates up to the packing's edge (2^20 - 1), repeats,
        // and a set with one key past the edge (which takes the tuple sort instead).
        let edge = (1 << 20) - 1;
        let mut keys: Vec<BlockKey> = (0..5000)
            .map(|i: i32| {
                let h = (i as u32).wrapping_mul(0x9e37_79b1);
                IVec3::new((h % 7) as i32 - 3, ((h >> 8) % 5) as i32 - 2, ((h >> 16) % 11) as i32 - 5)
            })
            .collect();
        keys.extend([IVec3::new(edge, -edge, 0), IVec3::new(-edge, edge, -edge), IVec3::new(edge, -edge, 0), IVec3::splat(-edge)]);
        for extra in [None, Some(IVec3::new(0, 1 << 20, 0)), Some(IVec3::new(-(1 << 21), 3, 3)), Some(IVec3::new(i32::MIN, 0, i32::MAX))] {
            let mut k = keys.clone();
            k.extend(extra);
            let mut expected = k.clone();
            expected.sort_unstable_by_key(|k| (k.x, k.y, k.z));
            expected.dedup();
            sort_block_keys(&mut k);
            assert_eq!(k, expected, "extra key {extra:?}");
        }
    }

    #[test]
    fn depth_tiles_hold_each_tiles_deepest_valid_sample() {
        let c = crate::camera::Camera::from_cam_to_world("t".into(), 40, 20, [32.0, 32.0, 20.0, 10.0], glam::Mat3::IDENTITY, Vec3::ZERO);
        let cfg = small(16, GridSpace::Uniform);
        let mut depth = vec![1.0f32; 40 * 20];
        depth[3 * 40 + 5] = 2.0; // tile (0, 0)
        depth[19 * 40 + 39] = 4.5; // tile (2, 1), the partial corner tile
        depth[19 * 40 + 38] = 9.0; // beyond depth_max: ignored
        depth[2 * 40 + 20] = f32::NAN; // ignored
        let t = DepthTiles::new(&depth, &c, &cfg).unwrap();
        assert_eq!((t.nx, t.ny), (3, 2));
        assert_eq!(t.deepest, vec![2.0, 1.0, 1.0, 1.0, 1.0, 4.5]);
        assert_eq!(t.deepest_in(17.0, 30.0, 0.0, 15.0), 1.0);
        assert_eq!(t.deepest_in(-5.0, 100.0, 12.0, 100.0), 4.5);
        assert!(DepthTiles::new(&depth[1..], &c, &cfg).is_none(), "a wrong size skips nothing");
        let empty = DepthTiles::new(&vec![0.0; 40 * 20], &c, &cfg).unwrap();
        assert_eq!(empty.deepest_in(0.0, 40.0, 0.0, 20.0), f32::NEG_INFINITY);
    }

    #[test]
    fn updates_the_mesh_cannot_see_leave_blocks_clean_and_change_voxels_alike() {
        // A block of free space (every voxel +truncation, weight 3) at z = 1 in front of a
        // wall at z = 3, carved by views of the wall: its voxels only gain weight. With a
        // mesh weight bound of 2 (the weights are above it) the block stays clean; without
        // one it is dirty. The wall's blocks are dirty either way, and the voxels are the
        // same bit for bit.
        let c = cam();
        let wall = vec![3.0f32; 32 * 32];
        let rgb = vec![0.5f32; 32 * 32 * 3];
        let (free_key, _) = Tsdf::split((Vec3::new(0.0, 0.0, 1.0) / 0.05).floor().as_ivec3());
        let mut every = Tsdf::new(small(1 << 16, GridSpace::Uniform)).unwrap();
        let b = every.block_mut_or_insert(free_key).unwrap();
        b.sdf = [0.2; BLOCK_VOXELS];
        b.weight = [3.0; BLOCK_VOXELS];
        let mut bounded = every.clone();
        bounded.config.mesh_weight_bound = 2.0;
        for _ in 0..2 {
            let a = every.integrate_carving(&c, &wall, None, Some(&rgb)).unwrap();
            let b = bounded.integrate_carving(&c, &wall, None, Some(&rgb)).unwrap();
            assert_eq!(a.voxels_updated, b.voxels_updated);
            assert!(a.dirty.contains(&free_key), "without a bound the carved block is dirty");
            assert!(!b.dirty.contains(&free_key), "the carved block is dirty under the bound");
            let wall_blocks: Vec<BlockKey> = a.dirty.iter().copied().filter(|k| *k != free_key).collect();
            assert!(!wall_blocks.is_empty());
            assert_eq!(b.dirty, wall_blocks, "the wall's blocks are dirty either way");
        }
        assert!(every.block(free_key).unwrap().weight[0] > 3.0, "the free block was carved");
        for k in every.block_keys() {
            let (p, q) = (every.block(k).unwrap(), bounded.block(k).unwrap());
            assert!(p.sdf == q.sdf && p.weight == q.weight && p.rgbw == q.rgbw, "block {k} differs");
        }
    }

    #[test]
    fn flat_wall_gives_signed_distances() {
        let mut t = Tsdf::new(small(10_000, GridSpace::Uniform)).unwrap();
        let depth = vec![2.0f32; 32 * 32];
        let r = t.integrate(&cam(), &depth, None).unwrap();
        assert!(r.voxels_updated > 0 && !r.dirty.is_empty());
        // The voxel on the optical axis at z = 1.9 is 0.1 in front of the wall.
        let (b, l) = Tsdf::split(IVec3::new(0, 0, 38));
        let blk = t.block(b).unwrap();
        assert!((blk.sdf[l] - 0.1).abs() < 1e-4, "{}", blk.sdf[l]);
        assert_eq!(blk.weight[l], 1.0);
    }

    #[test]
    fn a_wall_in_the_contracted_part_stores_grid_unit_distances() {
        // Region: the cube of radius 0.5 around z = 0.5; a wall at z = 3 (r = 5 radii,
        // grid radius 2 - 1/5 = 1.8, grid z = 0.5 + 0.9 = 1.4).
        let space = GridSpace::Contracted { centre: Vec3::new(0.0, 0.0, 0.5), radius: 0.5 };
        let mut t = Tsdf::new(small(10_000, space)).unwrap();
        t.integrate(&cam(), &vec![3.0f32; 32 * 32], None).unwrap();
        // On the optical axis, the grid point 0.05 (one voxel) before the wall's image.
        let q = Vec3::new(0.0, 0.0, 1.35);
        let (b, l) = Tsdf::split((q / 0.05).round().as_ivec3());
        let blk = t.block(b).expect("the wall's band is allocated");
        let expected = (3.0 - space.to_world(q).z) / space.scale_at(q);
        assert!(blk.weight[l] == 1.0 && (blk.sdf[l] - expected).abs() < 1e-3, "{} vs {expected}", blk.sdf[l]);
        // The mesh of the wall is at z = 3 in the world.
        let m = super::super::IncrementalMesher::full(&t, &super::super::MeshSettings::for_truncation(0.2)).assemble();
        assert!(!m.positions.is_empty());
        let off = m.positions.iter().filter(|p| p.x.abs() < 0.5 && p.y.abs() < 0.5).map(|p| (p.z - 3.0).abs()).fold(0f32, f32::max);
        assert!(off < 0.05, "wall vertices off by {off}");
    }

    #[test]
    fn budget_error_leaves_volume_untouched() {
        let mut t = Tsdf::new(small(3, GridSpace::Uniform)).unwrap();
        let e = t.integrate(&cam(), &vec![2.0f32; 32 * 32], None).unwrap_err();
        assert!(matches!(e, Error::BlockBudget { .. }), "{e}");
        assert_eq!(t.block_count(), 0);
    }

    #[test]
    fn wrong_sizes_are_errors() {
        let mut t = Tsdf::new(TsdfConfig::for_extent(1.0, 5.0)).unwrap();
        assert!(t.integrate(&cam(), &[1.0; 10], None).is_err());
        assert!(t.integrate(&cam(), &vec![1.0; 32 * 32], Some(&[0.0; 5])).is_err());
    }

    #[test]
    fn a_pixel_weight_of_two_counts_like_the_view_integrated_twice() {
        // Two different views first (so the voxels hold a running average), then view B
        // once with weight 2 on the left half, 0 on the right: the left equals B
        // integrated twice (up to rounding), the right is untouched.
        let cfg = TsdfConfig { max_weight: 100.0, ..small(1 << 16, GridSpace::Uniform) };
        let a: Vec<f32> = (0..32 * 32).map(|i| 2.0 + 0.01 * (i % 32) as f32).collect();
        let b: Vec<f32> = (0..32 * 32).map(|i| 2.05 + 0.004 * (i / 32) as f32).collect();
        let wt: Vec<f32> = (0..32 * 32).map(|i| if i % 32 < 16 { 2.0 } else { 0.0 }).collect();
        let base = |t: &mut Tsdf| {
            t.integrate(&cam(), &a, None).unwrap();
            t.integrate(&cam(), &a, None).unwrap();
        };
        let (mut twice, mut weighted, mut before) = (Tsdf::new(cfg).unwrap(), Tsdf::new(cfg).unwrap(), Tsdf::new(cfg).unwrap());
        base(&mut twice);
        base(&mut weighted);
        base(&mut before);
        twice.integrate(&cam(), &b, None).unwrap();
        twice.integrate(&cam(), &b, None).unwrap();
        weighted.integrate_weighted(&cam(), &b, Some(&wt), None).unwrap();
        let (mut left, mut right) = (0, 0);
        for (slot, key) in weighted.keys.iter().enumerate() {
            let empty = VoxelBlock::new();
            let wb = &weighted.blocks[slot];
            let pb = before.index.get(key).map_or(&*empty, |&s| &*before.blocks[s as usize]);
            let tb = &twice.blocks[twice.index[key] as usize];
            for i in 0..BLOCK_VOXELS {
                let g = *key * BLOCK + IVec3::new(i as i32 % BLOCK, (i as i32 / BLOCK) % BLOCK, i as i32 / (BLOCK * BLOCK));
                let p = cam().to_camera(g.as_vec3() * cfg.voxel_size);
                let u = cam().fx * p.x / p.z + cam().cx;
                if wb.weight[i] == pb.weight[i] {
                    assert_eq!(wb.sdf[i].to_bits(), pb.sdf[i].to_bits(), "voxel {g} moved without weight");
                    right += (u >= 17.0) as usize;
                } else {
                    assert!(u < 16.0 + 1e-3, "voxel {g} (u {u}) updated from a weight-0 pixel");
                    assert_eq!(wb.weight[i], tb.weight[i], "voxel {g}");
                    assert!((wb.sdf[i] - tb.sdf[i]).abs() <= 1e-6, "voxel {g}: {} vs twice {}", wb.sdf[i], tb.sdf[i]);
                    left += 1;
                }
            }
        }
        assert!(left > 500 && right > 500, "{left} weighted, {right} untouched voxels");
        // weights of 1 are the unweighted integration, bit for bit
        let (mut ones, mut plain) = (Tsdf::new(cfg).unwrap(), Tsdf::new(cfg).unwrap());
        ones.integrate_weighted(&cam(), &b, Some(&vec![1.0; 32 * 32]), None).unwrap();
        plain.integrate(&cam(), &b, None).unwrap();
        assert!(ones.blocks.iter().zip(&plain.blocks).all(|(x, y)| x.sdf.iter().zip(&y.sdf).all(|(p, q)| p.to_bits() == q.to_bits())));
    }

    #[test]
    fn bad_weight_maps_are_errors_that_name_the_pixel_and_change_nothing() {
        let mut t = Tsdf::new(small(1 << 16, GridSpace::Uniform)).unwrap();
        let d = vec![2.0f32; 32 * 32];
        let e = t.integrate_weighted(&cam(), &d, Some(&[1.0; 7]), None).unwrap_err().to_string();
        assert!(e.contains("7 pixels") && e.contains("'t'"), "{e}");
        let mut wt = vec![1.0f32; 32 * 32];
        wt[3 * 32 + 5] = f32::NAN;
        let e = t.integrate_weighted(&cam(), &d, Some(&wt), None).unwrap_err().to_string();
        assert!(e.contains("(5, 3)") && e.contains("NaN"), "{e}");
        wt[3 * 32 + 5] = -1.0;
        assert!(t.integrate_weighted(&cam(), &d, Some(&wt), None).is_err());
        assert_eq!(t.block_count(), 0);
    }
}
