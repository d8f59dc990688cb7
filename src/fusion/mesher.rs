//! Incremental marching cubes over TSDF blocks.
//!
//! A block owns the cubes whose minimum corner lies in it; their `+1` corners come from
//! the up to seven positive neighbours. A cube is skipped when any corner's weight is
//! below `min_weight` (unobserved) or a crossing edge jumps by more than
//! `max_crossing_jump` (a false surface between clamped `+trunc` and `-trunc` values).
//! Every vertex is keyed by its global edge (minimum voxel, axis), so per-block meshes
//! weld exactly, and re-meshing the dirty blocks reproduces a full re-mesh.

use super::mc_table::{CORNERS, EDGES, case_triangles};
use super::mesh::Mesh;
use super::tsdf::{BLOCK, BlockKey, Tsdf, VoxelBlock};
use glam::{IVec3, Vec3};
use rayon::prelude::*;
use rustc_hash::FxHashMap as HashMap;
use std::sync::Arc;

/// A mesh vertex's identity: the grid edge it lies on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct EdgeKey {
    /// Global voxel index of the edge's lower end.
    pub voxel: [i32; 3],
    /// 0, 1 or 2.
    pub axis: u8,
}

/// Marching-cubes settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeshSettings {
    /// Corners with a smaller weight count as unobserved.
    pub min_weight: f32,
    /// Crossing edges whose signed distances differ by more than this (scene units) are
    /// false surfaces; `f32::INFINITY` disables the test.
    pub max_crossing_jump: f32,
}

impl MeshSettings {
    /// Defaults for a volume with truncation `trunc`: any observation counts, jumps above
    /// 1.5 truncations are rejected.
    pub fn for_truncation(trunc: f32) -> Self {
        MeshSettings { min_weight: 1.0, max_crossing_jump: 1.5 * trunc }
    }
}

/// The block meshes at one moment, in sorted block order.
#[derive(Clone, Default)]
pub struct MeshSnapshot {
    blocks: Vec<(BlockKey, Arc<BlockMesh>)>,
}

impl MeshSnapshot {
    /// Welds the block meshes by their global edge keys into one mesh with area-weighted
    /// vertex normals.
    pub fn assemble(&self) -> Mesh {
        super::regions::weld(self.blocks.iter().map(|(_, b)| &**b))
    }
}

/// One block's triangles with globally keyed vertices.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BlockMesh {
    pub keys: Vec<EdgeKey>,
    pub positions: Vec<Vec3>,
    pub colors: Vec<[f32; 3]>,
    /// Indices into this block's vertex arrays.
    pub triangles: Vec<[u32; 3]>,
}

const P: i32 = BLOCK + 1; // padded edge: the block plus the +1 layer

/// The per-block meshes, updated from dirty blocks.
#[derive(Default, Clone)]
pub struct IncrementalMesher {
    /// Shared so that a snapshot for the sinks costs a reference count per block.
    blocks: HashMap<BlockKey, Arc<BlockMesh>>,
}

impl IncrementalMesher {
    pub fn new() -> Self {
        Self::default()
    }

    /// Re-meshes `dirty` blocks of `tsdf` (in parallel). Returns the number of triangles
    /// in the re-meshed blocks.
    pub fn update(&mut self, tsdf: &Tsdf, dirty: &[BlockKey], settings: &MeshSettings) -> usize {
        let meshes: Vec<(BlockKey, BlockMesh)> = dirty.par_iter().map(|&k| (k, mesh_block(tsdf, k, settings))).collect();
        self.apply(meshes)
    }

    /// Replaces the meshes of the given blocks (made elsewhere, e.g. on the GPU, from the
    /// same volume); an empty mesh removes its block. Returns their triangle count.
    pub fn apply(&mut self, meshes: Vec<(BlockKey, BlockMesh)>) -> usize {
        let mut tris = 0;
        for (k, m) in meshes {
            tris += m.triangles.len();
            if m.triangles.is_empty() {
                self.blocks.remove(&k);
            } else if self.blocks.get(&k).is_none_or(|old| **old != m) {
                self.blocks.insert(k, Arc::new(m));
            }
        }
        tris
    }

    /// Meshes every block of `tsdf` from scratch.
    pub fn full(tsdf: &Tsdf, settings: &MeshSettings) -> Self {
        let mut m = IncrementalMesher::new();
        m.update(tsdf, &tsdf.block_keys(), settings);
        m
    }

    /// Blocks that currently hold triangles.
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// Triangles over all blocks.
    pub fn triangle_count(&self) -> usize {
        self.blocks.values().map(|b| b.triangles.len()).sum()
    }

    /// Keys of the blocks that hold triangles, sorted.
    pub fn block_keys(&self) -> Vec<BlockKey> {
        let mut k: Vec<BlockKey> = self.blocks.keys().copied().collect();
        k.sort_by_key(|k| (k.x, k.y, k.z));
        k
    }

    /// The mesh of one block.
    pub fn block(&self, key: BlockKey) -> Option<&BlockMesh> {
        self.blocks.get(&key).map(|b| &**b)
    }

    /// The shared mesh of one block (a block re-meshed to the same triangles keeps its
    /// `Arc`, so pointer equality means "unchanged").
    pub fn block_arc(&self, key: BlockKey) -> Option<Arc<BlockMesh>> {
        self.blocks.get(&key).cloned()
    }

    /// The current block meshes in sorted block order, cheap to take (shared, not
    /// copied); welding them ([`MeshSnapshot::assemble`]) can then run on another thread.
    pub fn snapshot(&self) -> MeshSnapshot {
        let mut blocks: Vec<(BlockKey, Arc<BlockMesh>)> = self.blocks.iter().map(|(k, b)| (*k, b.clone())).collect();
        blocks.sort_by_key(|(k, _)| (k.x, k.y, k.z));
        MeshSnapshot { blocks }
    }

    /// Welds all block meshes into one mesh (blocks in sorted order, so the result is
    /// deterministic), with area-weighted vertex normals.
    pub fn assemble(&self) -> Mesh {
        self.snapshot().assemble()
    }

    /// Every triangle as its three edge keys, rotated so the smallest comes first, sorted:
    /// a canonical form for comparing meshes "up to order".
    pub fn canonical_triangles(&self) -> Vec<[EdgeKey; 3]> {
        let mut out: Vec<[EdgeKey; 3]> = self
            .blocks
            .values()
            .flat_map(|b| {
                b.triangles.iter().map(move |t| {
                    let k = t.map(|i| b.keys[i as usize]);
                    let m = (0..3).min_by_key(|&i| k[i]).unwrap();
                    [k[m], k[(m + 1) % 3], k[(m + 2) % 3]]
                })
            })
            .collect();
        out.sort();
        out
    }
}

/// Calls `f(padded index, block, local index)` for every voxel of a block's padded 9^3
/// field that exists: the block's own 8^3 (`nb[0]`) and the `+1` layers from its positive
/// neighbours (`nb[d]`, offset bits `d = x | 2y | 4z`), in memory order within each block.
/// The padded index is `x + 9 (y + 9 z)`.
#[inline]
fn for_each_padded_voxel(nb: &[Option<&VoxelBlock>; 8], mut f: impl FnMut(usize, &VoxelBlock, usize)) {
    for (d, b) in nb.iter().enumerate() {
        let Some(b) = b else { continue };
        let off = IVec3::new(d as i32 & 1, (d as i32 >> 1) & 1, (d as i32 >> 2) & 1);
        let r = |o: i32| if o == 0 { 0..BLOCK } else { 0..1 };
        for z in r(off.z) {
            for y in r(off.y) {
                for x in r(off.x) {
                    let (px, py, pz) = (x + off.x * BLOCK, y + off.y * BLOCK, z + off.z * BLOCK);
                    f((px + P * (py + P * pz)) as usize, b, VoxelBlock::index(x, y, z));
                }
            }
        }
    }
}

/// Meshes the cubes owned by block `key`.
pub fn mesh_block(tsdf: &Tsdf, key: BlockKey, s: &MeshSettings) -> BlockMesh {
    let mut out = BlockMesh::default();
    if tsdf.block(key).is_none() {
        return out;
    }
    // The block and its seven positive neighbours, by offset bits x | 2y | 4z.
    let nb: [Option<&VoxelBlock>; 8] = std::array::from_fn(|d| tsdf.block(key + IVec3::new(d as i32 & 1, (d as i32 >> 1) & 1, (d as i32 >> 2) & 1)));
    // Gather the padded 9^3 field (sdf, and weight with unobserved = 0).
    let mut sdf = [0f32; (P * P * P) as usize];
    let mut wgt = [0f32; (P * P * P) as usize];
    let pidx = |x: i32, y: i32, z: i32| (x + P * (y + P * z)) as usize;
    let (mut lo, mut hi) = (f32::MAX, f32::MIN);
    for_each_padded_voxel(&nb, |p, b, i| {
        let w = b.weight[i];
        if w >= s.min_weight && w > 0.0 {
            sdf[p] = b.sdf[i];
            wgt[p] = w;
            lo = lo.min(b.sdf[i]);
            hi = hi.max(b.sdf[i]);
        }
    });
    // No observed sign change anywhere in reach: no surface.
    if !(lo < 0.0 && hi >= 0.0) {
        return out;
    }
    // The padded colours too (black where no block is), gathered in memory order: a
    // block's colours are usually cold, and the vertices would read them in scattered
    // order, so a sequential copy is cheaper than the misses it saves.
    let mut rgb = [[0f32; 3]; (P * P * P) as usize];
    for_each_padded_voxel(&nb, |p, b, i| rgb[p] = b.color(i));
    let color_at = |x: i32, y: i32, z: i32| -> [f32; 3] { rgb[pidx(x, y, z)] };
    let vs = tsdf.config().voxel_size;
    let space = tsdf.config().space;
    let base = key * BLOCK;
    // Vertex slots per local edge: index (padded voxel) * 3 + axis.
    let mut slot = [u32::MAX; (P * P * P * 3) as usize];
    // Per padded row (y, z): bit x set when voxel x is observed / negative.
    let mut obs_row = [0u16; (P * P) as usize];
    let mut neg_row = [0u16; (P * P) as usize];
    for z in 0..P {
        for y in 0..P {
            let (mut o, mut ng) = (0u16, 0u16);
            for x in 0..P {
                let p = pidx(x, y, z);
                o |= ((wgt[p] > 0.0) as u16) << x;
                ng |= ((sdf[p] < 0.0) as u16) << x;
            }
            obs_row[(y + P * z) as usize] = o;
            neg_row[(y + P * z) as usize] = ng & o;
        }
    }
    let pair = |m: u16| m & (m >> 1); // bit x: voxels x and x+1 both set
    let either = |m: u16| m | (m >> 1);
    // Per cube row (y, z): bit x set when cube x is observed and crossed.
    let mut cube_rows = [0u16; (BLOCK * BLOCK) as usize];
    for z in 0..BLOCK {
        for y in 0..BLOCK {
            let r = |dy: i32, dz: i32| ((y + dy) + P * (z + dz)) as usize;
            let (r00, r10, r01, r11) = (r(0, 0), r(1, 0), r(0, 1), r(1, 1));
            let observed = pair(obs_row[r00]) & pair(obs_row[r10]) & pair(obs_row[r01]) & pair(obs_row[r11]);
            let some_neg = either(neg_row[r00]) | either(neg_row[r10]) | either(neg_row[r01]) | either(neg_row[r11]);
            let all_neg = pair(neg_row[r00]) & pair(neg_row[r10]) & pair(neg_row[r01]) & pair(neg_row[r11]);
            cube_rows[(y + BLOCK * z) as usize] = observed & some_neg & !all_neg & ((1u16 << BLOCK) - 1);
        }
    }
    // Room for what a crossed cube typically makes (about two triangles and one new vertex
    // each), trimmed at the end: growing four vectors one doubling at a time cost more
    // than the marching itself.
    let crossed: usize = cube_rows.iter().map(|m| m.count_ones() as usize).sum();
    out.triangles.reserve(3 * crossed);
    out.keys.reserve(2 * crossed);
    out.positions.reserve(2 * crossed);
    out.colors.reserve(2 * crossed);
    for z in 0..BLOCK {
        for y in 0..BLOCK {
            let mut cubes = cube_rows[(y + BLOCK * z) as usize];
            while cubes != 0 {
                let x = cubes.trailing_zeros() as i32;
                cubes &= cubes - 1;
                let mut case = 0u8;
                let mut f = [0f32; 8];
                for (c, o) in CORNERS.iter().enumerate() {
                    let p = pidx(x + o[0] as i32, y + o[1] as i32, z + o[2] as i32);
                    f[c] = sdf[p];
                    case |= ((f[c] < 0.0) as u8) << c;
                }
                let tris = case_triangles(case);
                // Reject false surfaces.
                let jump = tris.iter().flatten().any(|&e| {
                    let (c0, axis) = EDGES[e as usize];
                    let c1 = c0 | (1 << axis);
                    (f[c0 as usize] - f[c1 as usize]).abs() > s.max_crossing_jump
                });
                if jump {
                    continue;
                }
                for t in tris {
                    let tri = t.map(|e| {
                        let (c0, axis) = EDGES[e as usize];
                        let o = CORNERS[c0 as usize];
                        let (ex, ey, ez) = (x + o[0] as i32, y + o[1] as i32, z + o[2] as i32);
                        let si = (pidx(ex, ey, ez)) * 3 + axis as usize;
                        if slot[si] == u32::MAX {
                            let c1 = c0 | (1 << axis);
                            let (f0, f1) = (f[c0 as usize], f[c1 as usize]);
                            let t = (f0 / (f0 - f1)).clamp(0.0, 1.0);
                            let g = base + IVec3::new(ex, ey, ez);
                            let mut p = g.as_vec3() * vs;
                            p[axis as usize] += t * vs;
                            let p = space.to_world(p);
                            let o1 = CORNERS[c1 as usize];
                            let ca = color_at(ex, ey, ez);
                            let cb = color_at(x + o1[0] as i32, y + o1[1] as i32, z + o1[2] as i32);
                            out.keys.push(EdgeKey { voxel: g.to_array(), axis });
                            out.positions.push(p);
                            out.colors.push([0, 1, 2].map(|k| ca[k] + (cb[k] - ca[k]) * t));
                            slot[si] = (out.positions.len() - 1) as u32;
                        }
                        slot[si]
                    });
                    out.triangles.push(tri);
                }
            }
        }
    }
    out.triangles.shrink_to_fit();
    out.keys.shrink_to_fit();
    out.positions.shrink_to_fit();
    out.colors.shrink_to_fit();
    out
}
