//! Marching cubes on the GPU, reading the voxel pool of a [`GpuIntegrator`].
//!
//! The same cubes, cases (the CPU's generated table, packed into the shader's uniform),
//! false-surface test and interpolation as the CPU's [`IncrementalMesher`](crate::fusion::IncrementalMesher),
//! in two passes over the blocks to mesh, one workgroup per block: `count` gives each
//! block's triangle count, the CPU turns them into offsets, `emit` writes the triangles
//! in the CPU's order (cube rows z, y, then x). Per vertex the GPU sends its edge, the
//! interpolation parameter and the colour; the CPU welds a block's vertices by edge and
//! places them with the grid space's `to_world` (the code the CPU mesher uses), so the
//! block meshes equal the CPU's up to the rounding of one division per vertex, vertex
//! order included.
//!
//! The blocks and their seven positive neighbours are read in place when the pool has
//! one page; with several, the blocks a dispatch needs are first copied (on the device)
//! into one scratch buffer.

use super::context::GpuContext;
use super::integrate::{BLOCK_BYTES, GpuIntegrator};
use crate::error::{Error, Result};
use crate::fusion::{BLOCK, BlockKey, BlockMesh, EDGES, EdgeKey, MeshSettings, Tsdf, case_triangles};
use glam::IVec3;
use std::sync::Arc;

/// Words per triangle in the shader's output: per vertex edge code, `t`, colour.
const TRI_WORDS: usize = 15;
/// Padded block edge (the block plus its `+1` layer).
const P: i32 = 9;

/// Marching cubes on a wgpu device; see the module documentation.
pub struct GpuMesher {
    ctx: Arc<GpuContext>,
    count: wgpu::ComputePipeline,
    emit: wgpu::ComputePipeline,
    /// The triangle table and edges as the uniform's tail (`Params` after its first two
    /// vec4s).
    table: Vec<u32>,
}

/// The case table packed as the shader reads it: per case `words` u32 of 4-bit fields,
/// the triangle count first, then three edges per triangle. Returns `(words, data)`.
fn packed_table() -> (usize, Vec<u32>) {
    let max_fields = (0..=255u8).map(|c| 1 + 3 * case_triangles(c).len()).max().unwrap_or(1);
    // eight 4-bit fields per word
    let words = max_fields.div_ceil(8);
    let mut data = vec![0u32; 256 * words];
    for case in 0..=255u8 {
        let tris = case_triangles(case);
        let fields = std::iter::once(tris.len() as u32).chain(tris.iter().flatten().map(|&e| e as u32));
        for (i, f) in fields.enumerate() {
            data[case as usize * words + i / 8] |= f << ((i % 8) * 4);
        }
    }
    (words, data)
}

impl GpuMesher {
    /// Compiles both passes (an error if the device rejects the shader).
    pub fn new(ctx: Arc<GpuContext>) -> Result<Self> {
        let (words, packed) = packed_table();
        let vec4s = (packed.len()).div_ceil(4);
        let source = format!("const TABLE_WORDS: u32 = {words}u;\nconst TABLE_VEC4S: u32 = {vec4s}u;\n{}", include_str!("mesh.wgsl"));
        let (count, emit) = ctx.scoped("compiling the marching-cubes shader", || {
            Ok((ctx.pipeline_all_bindings("mc count", &source, "count", 5), ctx.pipeline_all_bindings("mc emit", &source, "emit", 5)))
        })?;
        let mut table: Vec<u32> = EDGES.iter().map(|&(c, axis)| c as u32 | (axis as u32) << 8).collect();
        table.resize(12, 0);
        table.extend(packed);
        table.resize(12 + vec4s * 4, 0);
        Ok(GpuMesher { ctx, count, emit, table })
    }

    /// Meshes `keys` of `tsdf` from the voxels `pool` holds (uploaded first when they
    /// differ from `tsdf`'s). Returns one mesh per key, in `keys`' order (empty for a
    /// block without triangles or absent from the volume).
    pub fn mesh(&self, pool: &mut GpuIntegrator, tsdf: &Tsdf, keys: &[BlockKey], settings: &MeshSettings) -> Result<Vec<(BlockKey, BlockMesh)>> {
        pool.sync(tsdf)?;
        let ctx = self.ctx.clone();
        ctx.scoped("marching cubes", || {
            let (pages, per_page) = pool.pages();
            // One dispatch reads at most a page's worth of blocks (the scratch buffer).
            let chunk = (per_page / 8).max(1);
            let mut out = Vec::with_capacity(keys.len());
            for part in keys.chunks(chunk) {
                out.extend(self.mesh_chunk(pages, per_page, tsdf, part, settings)?);
            }
            Ok(out)
        })
    }

    fn mesh_chunk(&self, pages: &[wgpu::Buffer], per_page: usize, tsdf: &Tsdf, keys: &[BlockKey], s: &MeshSettings) -> Result<Vec<(BlockKey, BlockMesh)>> {
        let ctx = &self.ctx;
        let mut result: Vec<(BlockKey, BlockMesh)> = keys.iter().map(|&k| (k, BlockMesh::default())).collect();
        // Work items: blocks present in the volume, with their neighbours' slots.
        let mut items: Vec<usize> = vec![];
        let mut slots: Vec<[i32; 8]> = vec![];
        for (i, &k) in keys.iter().enumerate() {
            if tsdf.slot(k).is_none() {
                continue;
            }
            items.push(i);
            slots.push(std::array::from_fn(|d| {
                let n = k + IVec3::new(d as i32 & 1, (d as i32 >> 1) & 1, (d as i32 >> 2) & 1);
                tsdf.slot(n).map_or(-1, |s| s as i32)
            }));
        }
        if items.is_empty() {
            return Ok(result);
        }
        // The blocks read: in place from a single page, else gathered into scratch.
        let scratch;
        let pool: &wgpu::Buffer = if pages.len() == 1 {
            &pages[0]
        } else {
            let mut used: Vec<i32> = slots.iter().flatten().copied().filter(|&s| s >= 0).collect();
            used.sort_unstable();
            used.dedup();
            scratch = ctx.storage("mc scratch", used.len() as u64 * BLOCK_BYTES);
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            for (at, &slot) in used.iter().enumerate() {
                let (page, within) = (slot as usize / per_page, slot as usize % per_page);
                enc.copy_buffer_to_buffer(&pages[page], within as u64 * BLOCK_BYTES, &scratch, at as u64 * BLOCK_BYTES, BLOCK_BYTES);
            }
            ctx.queue.submit([enc.finish()]);
            for s in slots.iter_mut().flatten() {
                if *s >= 0 {
                    *s = used.binary_search(s).expect("every used slot was gathered") as i32;
                }
            }
            &scratch
        };
        let work: Vec<i32> = items
            .iter()
            .zip(&slots)
            .flat_map(|(&i, sl)| {
                let k = keys[i];
                [k.x, k.y, k.z, 0].into_iter().chain(sl.iter().copied())
            })
            .collect();
        let n = items.len();
        let work_buf = ctx.storage_with("mc work", bytemuck::cast_slice(&work));
        let counts_buf = ctx.storage("mc counts", 4 * n as u64);
        let none = ctx.storage("mc none", 4);
        let params = self.params(s, 0, n as u32);
        self.dispatch(&self.count, &params, &[&work_buf, pool, &counts_buf, &none, &none], n as u32);
        let counts: Vec<u32> = bytemuck::pod_collect_to_vec(&ctx.read(&counts_buf, 4 * n as u64)?);
        if counts.iter().any(|&c| c > 512 * 5) {
            return Err(Error::Gpu("the marching-cubes kernel counted more triangles than a block can hold (a driver fault)".into()));
        }
        // Emit in groups of items whose triangles fit one buffer binding.
        let limit = (ctx.max_binding().min(256 << 20) / (4 * TRI_WORDS as u64)).max(512 * 5) as usize;
        let mut start = 0;
        while start < n {
            let mut end = start;
            let mut total = 0usize;
            while end < n && (end == start || total + counts[end] as usize <= limit) {
                total += counts[end] as usize;
                end += 1;
            }
            if total > 0 {
                let mut offsets = vec![0u32; n];
                let mut at = 0u32;
                for j in start..end {
                    offsets[j] = at;
                    at += counts[j];
                }
                let offsets_buf = ctx.storage_with("mc offsets", bytemuck::cast_slice(&offsets));
                let tris_buf = ctx.storage("mc triangles", (total * TRI_WORDS * 4) as u64);
                let params = self.params(s, start as u32, end as u32);
                self.dispatch(&self.emit, &params, &[&work_buf, pool, &counts_buf, &offsets_buf, &tris_buf], (end - start) as u32);
                let words: Vec<u32> = bytemuck::pod_collect_to_vec(&ctx.read(&tris_buf, (total * TRI_WORDS * 4) as u64)?);
                for j in start..end {
                    let (o, c) = (offsets[j] as usize, counts[j] as usize);
                    let i = items[j];
                    result[i].1 = block_mesh(tsdf, keys[i], &words[o * TRI_WORDS..(o + c) * TRI_WORDS])?;
                }
            }
            start = end;
        }
        Ok(result)
    }

    /// The shader's `Params`: settings, the item range `first..end` (items.y, items.x),
    /// then the tables.
    fn params(&self, s: &MeshSettings, first: u32, end: u32) -> Vec<u32> {
        let mut u = vec![s.min_weight.to_bits(), s.max_crossing_jump.to_bits(), 0, 0, end, first, 0, 0];
        u.extend_from_slice(&self.table);
        u
    }

    fn dispatch(&self, pipeline: &wgpu::ComputePipeline, params: &[u32], buffers: &[&wgpu::Buffer], groups: u32) {
        let ctx = &self.ctx;
        let params_buf = ctx.uniform_with("mc params", bytemuck::cast_slice(params));
        let mut all: Vec<&wgpu::Buffer> = vec![&params_buf];
        all.extend_from_slice(buffers);
        ctx.submit_pass(pipeline, &all, groups);
    }
}

/// One block's mesh from the shader's triangles (in the CPU mesher's order): vertices
/// welded by edge in order of first use, placed as the CPU mesher places them.
fn block_mesh(tsdf: &Tsdf, key: BlockKey, words: &[u32]) -> Result<BlockMesh> {
    let vs = tsdf.config().voxel_size;
    let space = tsdf.config().space;
    let base = key * BLOCK;
    let mut out = BlockMesh::default();
    let mut slot = vec![u32::MAX; (P * P * P * 3) as usize];
    for tri in words.chunks_exact(TRI_WORDS) {
        let mut t = [0u32; 3];
        for (v, w) in tri.chunks_exact(5).enumerate() {
            let code = w[0] as usize;
            if code >= slot.len() {
                return Err(Error::Gpu(format!("the marching-cubes kernel wrote edge code {code} (at most {}): a driver fault", slot.len() - 1)));
            }
            if slot[code] == u32::MAX {
                let (cell, axis) = ((code / 3) as i32, (code % 3) as u8);
                let local = IVec3::new(cell % P, (cell / P) % P, cell / (P * P));
                let g = base + local;
                let s = f32::from_bits(w[1]);
                let mut p = g.as_vec3() * vs;
                p[axis as usize] += s * vs;
                out.keys.push(EdgeKey { voxel: g.to_array(), axis });
                out.positions.push(space.to_world(p));
                out.colors.push([f32::from_bits(w[2]), f32::from_bits(w[3]), f32::from_bits(w[4])]);
                slot[code] = (out.positions.len() - 1) as u32;
            }
            t[v] = slot[code];
        }
        out.triangles.push(t);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_packed_table_holds_every_case_and_edge() {
        let (words, data) = packed_table();
        let field = |case: usize, i: usize| (data[case * words + i / 8] >> ((i % 8) * 4)) & 15;
        for case in 0..=255u8 {
            let tris = case_triangles(case);
            assert_eq!(field(case as usize, 0) as usize, tris.len(), "case {case}");
            for (i, &e) in tris.iter().flatten().enumerate() {
                assert_eq!(field(case as usize, 1 + i), e as u32, "case {case} field {i}");
            }
        }
    }
}
