//! Mesh regions and deltas: the partial mesh leaves the session as the regions that
//! changed, not as the whole mesh after every view.
//!
//! A **region** is a cube of [`REGION_BLOCKS`]^3 TSDF blocks (with 8-voxel blocks, 32
//! voxels per side); region `(i, j, k)` holds the blocks whose key divided (flooring) by
//! [`REGION_BLOCKS`] is `(i, j, k)`. A region's mesh is the triangles of its blocks, welded
//! by their global edge keys; a vertex on a region's border appears in both regions with
//! bit-identical coordinates, so the union of all region meshes welded by position is the
//! session's mesh, triangle for triangle.
//!
//! The [`DeltaTracker`] remembers what it last published per region (shared block meshes,
//! no copies) and after each view publishes a region when its triangles changed, or when a
//! vertex moved more than the position tolerance, or a colour more than the colour
//! tolerance, since the region was last published; a region whose triangles all vanished
//! is published as removed. Small drifts of converged surfaces (the running mean moving
//! by a hundredth of a voxel) are so held back until they add up; [`DeltaTracker::flush`]
//! then publishes every region that differs in any way, so after the final update a
//! client's mesh equals the session's exactly.

use super::mesh::Mesh;
use super::mesher::{BlockMesh, EdgeKey, IncrementalMesher};
use super::tsdf::BlockKey;
use glam::IVec3;
use rustc_hash::FxHashMap as HashMap;
use std::collections::BTreeSet;
use std::sync::Arc;

/// Blocks per region side.
pub const REGION_BLOCKS: i32 = 4;

/// A region's integer coordinates (block key divided by [`REGION_BLOCKS`], floored).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct RegionKey(pub [i32; 3]);

impl RegionKey {
    /// The region holding block `b`.
    pub fn of_block(b: BlockKey) -> Self {
        RegionKey([b.x.div_euclid(REGION_BLOCKS), b.y.div_euclid(REGION_BLOCKS), b.z.div_euclid(REGION_BLOCKS)])
    }

    /// The region's blocks, in sorted (x, y, z) order.
    pub fn blocks(self) -> impl Iterator<Item = BlockKey> {
        let o = IVec3::from_array(self.0) * REGION_BLOCKS;
        (0..REGION_BLOCKS).flat_map(move |x| (0..REGION_BLOCKS).flat_map(move |y| (0..REGION_BLOCKS).map(move |z| o + IVec3::new(x, y, z))))
    }

    /// A stable name: `x_y_z` (e.g. `-1_0_3`), used for Rerun entity paths and MCAP
    /// entity ids.
    pub fn name(self) -> String {
        format!("{}_{}_{}", self.0[0], self.0[1], self.0[2])
    }
}

/// One region's blocks as the mesher holds them (shared, not copied), sorted by block key.
pub type RegionBlocks = Vec<(BlockKey, Arc<BlockMesh>)>;

/// A region to replace on the client; no blocks means the region is now empty (remove it).
#[derive(Debug, Clone)]
pub struct RegionUpdate {
    pub key: RegionKey,
    pub blocks: RegionBlocks,
}

impl RegionUpdate {
    pub fn is_removal(&self) -> bool {
        self.blocks.is_empty()
    }

    /// Welds the region's blocks by their edge keys (vertex normals area-weighted within
    /// the region; at a region border they differ slightly from the whole mesh's).
    pub fn assemble(&self) -> Mesh {
        weld(self.blocks.iter().map(|(_, b)| &**b))
    }
}

/// Welds block meshes by their global edge keys into one mesh with normals.
pub fn weld<'a>(blocks: impl Iterator<Item = &'a BlockMesh> + Clone) -> Mesh {
    let tris: usize = blocks.clone().map(|b| b.triangles.len()).sum();
    let mut mesh = Mesh { triangles: Vec::with_capacity(tris), ..Default::default() };
    let mut ids: HashMap<EdgeKey, u32> = HashMap::with_capacity_and_hasher(tris / 2 + 16, Default::default());
    for b in blocks {
        let map: Vec<u32> = (0..b.keys.len())
            .map(|i| {
                *ids.entry(b.keys[i]).or_insert_with(|| {
                    mesh.positions.push(b.positions[i]);
                    mesh.colors.push(b.colors[i]);
                    (mesh.positions.len() - 1) as u32
                })
            })
            .collect();
        mesh.triangles.extend(b.triangles.iter().map(|t| t.map(|i| map[i as usize])));
    }
    mesh.compute_normals();
    mesh
}

/// Why an update was sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeltaKind {
    /// After a view: regions that changed beyond the tolerances.
    View,
    /// After the last view: every region that differs at all; the client's mesh then
    /// equals the session's final mesh.
    Final,
}

/// The regions to replace after one view (or at the end).
#[derive(Debug, Clone)]
pub struct MeshDelta {
    /// Consecutive from 0 for one tracker: a client that sees a gap lost an update.
    pub update: u64,
    /// Sequence number of the view this update follows.
    pub sequence: u64,
    pub kind: DeltaKind,
    /// Sorted by region key; each key at most once.
    pub regions: Vec<RegionUpdate>,
}

/// When a changed region is published before the end.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeltaTolerance {
    /// Vertex displacement (scene units) below which a region with unchanged triangles is
    /// held back.
    pub position: f32,
    /// Largest colour change (0..1 per channel) held back.
    pub color: f32,
    /// Topology changes held back, as a fraction of the region's triangles: the change is
    /// counted per block as the difference in triangle and vertex counts (a surface that
    /// flickers by a cube here and there stays; a surface that grows or shrinks goes out).
    pub topology: f32,
    /// A region sent after view `v` is not sent again before `v + resend_after` views
    /// (removals excepted): a surface that keeps changing while the cameras sweep over it
    /// goes out every few views, not after every one. 1: no limit.
    pub resend_after: u64,
}

impl DeltaTolerance {
    /// Publish every change at once.
    pub const EXACT: DeltaTolerance = DeltaTolerance { position: 0.0, color: 0.0, topology: 0.0, resend_after: 1 };

    /// Defaults for voxels of `voxel` scene units, for a live preview: a tenth of a voxel,
    /// 2 % colour, 5 % of a region's triangles, a region at most every 6 views. A client's
    /// mesh lags the session's by at most that, and is exact after the final update.
    /// (Measured on a 48-view session, bunny 100k at 256x256, extent/512, 2.02M triangles:
    /// `.rrd` 330 MB at most every 4 views, 241 MB every 6, 195 MB every 8; the topology
    /// tolerance at 0.1 / 0.2 / 0.3 instead, every 4 views: 308 / 271 / 250 MB; the
    /// position tolerance at 0.3 voxel: 320 MB. A surface under a sweeping camera grows, so
    /// how often a region may go out is what sets the size.)
    pub fn for_voxel(voxel: f32) -> Self {
        DeltaTolerance { position: 0.1 * voxel, color: 0.02, topology: DEFAULT_TOPOLOGY, resend_after: DEFAULT_RESEND_AFTER }
    }
}

/// Views between two sends of a changing region by default ([`DeltaTolerance::for_voxel`],
/// `--region-every`).
pub const DEFAULT_RESEND_AFTER: u64 = 6;
/// Topology change held back by default, as a fraction of a region's triangles
/// ([`DeltaTolerance::for_voxel`], `--region-topology`).
pub const DEFAULT_TOPOLOGY: f32 = 0.05;

/// Remembers what was published per region and computes the next delta.
#[derive(Debug, Clone)]
pub struct DeltaTracker {
    tolerance: DeltaTolerance,
    published: HashMap<RegionKey, RegionBlocks>,
    /// The update at which each published region was last sent.
    sent_at: HashMap<RegionKey, u64>,
    /// Regions that changed while sent too recently: compared again at every update until
    /// they go out (or turn out to be within the tolerances).
    held: BTreeSet<RegionKey>,
    /// Regions to compare at the next update besides those holding re-meshed blocks (all
    /// published ones after a reset of the volume).
    pending: BTreeSet<RegionKey>,
    updates: u64,
    /// The voxel size (scene units) the position tolerance is a fraction of, when it is
    /// one ([`DeltaTracker::following_voxel`]): a regrid to another voxel rescales it.
    voxel: Option<f32>,
}

impl DeltaTracker {
    pub fn new(tolerance: DeltaTolerance) -> Self {
        DeltaTracker {
            tolerance,
            published: HashMap::default(),
            sent_at: HashMap::default(),
            held: BTreeSet::new(),
            pending: BTreeSet::new(),
            updates: 0,
            voxel: None,
        }
    }

    /// This tracker's position tolerance is a fraction of the session's voxel `voxel`
    /// (as [`DeltaTolerance::for_voxel`] makes it), not a length given by the user: when
    /// the volume moves to another voxel ([`DeltaTracker::update_regridded`]) it scales
    /// with it.
    pub fn following_voxel(mut self, voxel: f32) -> Self {
        self.voxel = Some(voxel);
        self
    }

    /// The tolerances later view updates use.
    pub fn tolerance(&self) -> DeltaTolerance {
        self.tolerance
    }

    /// The regions as last published (what a client holds), sorted: a keyframe.
    pub fn published(&self) -> Vec<RegionUpdate> {
        let mut v: Vec<RegionUpdate> = self.published.iter().map(|(k, b)| RegionUpdate { key: *k, blocks: b.clone() }).collect();
        v.sort_by_key(|r| r.key);
        v
    }

    /// Updates published so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Every published region is compared at the next update (call after the mesher was
    /// rebuilt or cleared: the volume reset, the weight threshold changed).
    pub fn invalidate_all(&mut self) {
        self.pending.extend(self.published.keys().copied());
    }

    /// The delta after view `sequence`, whose meshing re-meshed `remeshed` blocks of
    /// `mesher` (blocks outside them are unchanged since the last call).
    pub fn update(&mut self, mesher: &IncrementalMesher, remeshed: &[BlockKey], sequence: u64) -> MeshDelta {
        let mut candidates = std::mem::take(&mut self.pending);
        candidates.extend(remeshed.iter().map(|&b| RegionKey::of_block(b)));
        self.delta(mesher, candidates, sequence, DeltaKind::View, self.tolerance)
    }

    /// The delta after view `sequence` when the whole mesh may have changed (rebuilt or
    /// cleared): every published region and every region holding triangles is compared,
    /// within the tolerances.
    pub fn update_all(&mut self, mesher: &IncrementalMesher, sequence: u64) -> MeshDelta {
        let mut candidates = std::mem::take(&mut self.pending);
        candidates.extend(self.published.keys().copied());
        candidates.extend(mesher.block_keys().into_iter().map(RegionKey::of_block));
        self.delta(mesher, candidates, sequence, DeltaKind::View, self.tolerance)
    }

    /// The delta after view `sequence` when the volume moved into another grid (a
    /// coarser voxel, a grown region): block keys now name other places, so every region
    /// that differs in any way from what was published goes out now, none held back,
    /// and a client's mesh equals the session's after it (as after [`DeltaTracker::flush`],
    /// but a [`DeltaKind::View`] update: more follow). `voxel` is the new grid's voxel
    /// size: a position tolerance that follows the voxel scales to it.
    pub fn update_regridded(&mut self, mesher: &IncrementalMesher, sequence: u64, voxel: f32) -> MeshDelta {
        if let Some(old) = self.voxel.filter(|&old| old > 0.0 && voxel.is_finite() && voxel > 0.0) {
            self.tolerance.position *= voxel / old;
            self.voxel = Some(voxel);
        }
        let mut candidates = std::mem::take(&mut self.pending);
        candidates.extend(self.published.keys().copied());
        candidates.extend(mesher.block_keys().into_iter().map(RegionKey::of_block));
        self.delta(mesher, candidates, sequence, DeltaKind::View, DeltaTolerance::EXACT)
    }

    /// The final delta after view `sequence`: every region that differs in any way from
    /// what was published.
    pub fn flush(&mut self, mesher: &IncrementalMesher, sequence: u64) -> MeshDelta {
        let mut candidates = std::mem::take(&mut self.pending);
        candidates.extend(self.published.keys().copied());
        candidates.extend(mesher.block_keys().into_iter().map(RegionKey::of_block));
        self.delta(mesher, candidates, sequence, DeltaKind::Final, DeltaTolerance::EXACT)
    }

    fn delta(&mut self, mesher: &IncrementalMesher, mut candidates: BTreeSet<RegionKey>, sequence: u64, kind: DeltaKind, tol: DeltaTolerance) -> MeshDelta {
        candidates.extend(self.held.iter().copied());
        let mut regions = vec![];
        for key in candidates {
            let now: RegionBlocks = key.blocks().filter_map(|b| mesher.block_arc(b).map(|m| (b, m))).collect();
            let before = self.published.get(&key);
            let recent = self.sent_at.get(&key).is_some_and(|&u| self.updates < u + tol.resend_after);
            let changed = match before {
                None => !now.is_empty(),
                Some(_) if now.is_empty() => true,
                // Held back for now: compared again when the camera next changes it, and
                // in any case by the final flush.
                Some(_) if recent => {
                    self.held.insert(key);
                    false
                }
                Some(old) => differs(old, &now, tol),
            };
            if !changed {
                if !recent {
                    self.held.remove(&key);
                }
                continue;
            }
            if now.is_empty() {
                self.published.remove(&key);
                self.sent_at.remove(&key);
            } else {
                self.published.insert(key, now.clone());
                self.sent_at.insert(key, self.updates);
            }
            self.held.remove(&key);
            regions.push(RegionUpdate { key, blocks: now });
        }
        let d = MeshDelta { update: self.updates, sequence, kind, regions };
        self.updates += 1;
        d
    }
}

/// Whether `now` must be published given `old` was: triangles changed, or geometry or
/// colour moved beyond `tol`.
fn differs(old: &RegionBlocks, now: &RegionBlocks, tol: DeltaTolerance) -> bool {
    let exact = tol == DeltaTolerance::EXACT;
    let tris: usize = old.iter().map(|(_, b)| b.triangles.len()).sum();
    let allowed = tol.topology * tris as f32;
    let mut topo = 0usize;
    let (mut i, mut j) = (0, 0);
    // Both lists are sorted by block key: walk them together.
    while i < old.len() || j < now.len() {
        let (ka, kb) = (old.get(i).map(|x| x.0), now.get(j).map(|x| x.0));
        let order = match (ka, kb) {
            (Some(a), Some(b)) => (a.x, a.y, a.z).cmp(&(b.x, b.y, b.z)),
            (Some(_), None) => std::cmp::Ordering::Less,
            _ => std::cmp::Ordering::Greater,
        };
        match order {
            std::cmp::Ordering::Less => {
                topo += old[i].1.triangles.len() + old[i].1.keys.len();
                i += 1;
            }
            std::cmp::Ordering::Greater => {
                topo += now[j].1.triangles.len() + now[j].1.keys.len();
                j += 1;
            }
            std::cmp::Ordering::Equal => {
                let (a, b) = (&old[i].1, &now[j].1);
                i += 1;
                j += 1;
                if Arc::ptr_eq(a, b) {
                    continue;
                }
                if a.keys != b.keys || a.triangles != b.triangles {
                    if exact {
                        return true;
                    }
                    topo += a.triangles.len().abs_diff(b.triangles.len()) + a.keys.len().abs_diff(b.keys.len());
                    continue;
                }
                let moved = a.positions.iter().zip(&b.positions).any(|(p, q)| (*p - *q).abs().max_element() > tol.position);
                let recoloured = a.colors.iter().zip(&b.colors).any(|(c, d)| (0..3).any(|k| (c[k] - d[k]).abs() > tol.color));
                if moved || recoloured {
                    return true;
                }
            }
        }
        if topo as f32 > allowed || (exact && topo > 0) {
            return true;
        }
    }
    topo as f32 > allowed || (exact && topo > 0)
}

/// A client's copy of the mesh, rebuilt from deltas (what a subscriber does; tests use it).
#[derive(Debug, Clone, Default)]
pub struct RegionMeshes {
    pub regions: std::collections::BTreeMap<RegionKey, Mesh>,
}

impl RegionMeshes {
    /// Replaces (or, for an empty mesh, removes) one region.
    pub fn apply(&mut self, key: RegionKey, mesh: Mesh) {
        if mesh.triangles.is_empty() {
            self.regions.remove(&key);
        } else {
            self.regions.insert(key, mesh);
        }
    }

    /// All regions welded by exact vertex position into one mesh.
    pub fn assemble(&self) -> Mesh {
        let mut out = Mesh::default();
        let mut ids: HashMap<[u32; 3], u32> = HashMap::default();
        for m in self.regions.values() {
            let map: Vec<u32> = m
                .positions
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    *ids.entry(p.to_array().map(f32::to_bits)).or_insert_with(|| {
                        out.positions.push(*p);
                        if let Some(c) = m.colors.get(i) {
                            out.colors.push(*c);
                        }
                        (out.positions.len() - 1) as u32
                    })
                })
                .collect();
            out.triangles.extend(m.triangles.iter().map(|t| t.map(|i| map[i as usize])));
        }
        out.compute_normals();
        out
    }
}

/// Triangles as sorted position triples, rotated to start at the smallest: compares two
/// meshes up to vertex and triangle order (and up to how vertices were welded).
pub fn canonical_triangles(m: &Mesh) -> Vec<[[u32; 3]; 3]> {
    let mut v: Vec<[[u32; 3]; 3]> = m
        .triangles
        .iter()
        .map(|t| {
            let p = t.map(|i| m.positions[i as usize].to_array().map(f32::to_bits));
            let k = (0..3).min_by_key(|&i| p[i]).unwrap();
            [p[k], p[(k + 1) % 3], p[(k + 2) % 3]]
        })
        .collect();
    v.sort();
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::{MeshSettings, Tsdf, TsdfConfig};

    /// A sphere's signed distances, each pushed `nudge` away from zero (signs, and so the
    /// triangles, stay; vertices move by about `nudge`).
    fn nudged_sphere(r: f32, centre: glam::Vec3, nudge: f32) -> Tsdf {
        let cfg = TsdfConfig { voxel_size: 0.01, truncation: 0.03, ..TsdfConfig::for_extent(2.0, 10.0) };
        let mut t = Tsdf::new(cfg).unwrap();
        let f = |p: glam::Vec3| {
            let d = (p - centre).length() - r;
            d + nudge * d.signum()
        };
        t.fill_sdf(centre - glam::Vec3::splat(r + 0.1), centre + glam::Vec3::splat(r + 0.1), f, 2.0).unwrap();
        t
    }

    fn sphere_tsdf(r: f32, centre: glam::Vec3) -> Tsdf {
        nudged_sphere(r, centre, 0.0)
    }

    #[test]
    fn regions_floor_negative_blocks() {
        assert_eq!(RegionKey::of_block(IVec3::new(-1, 0, 7)), RegionKey([-1, 0, 1]));
        assert_eq!(RegionKey::of_block(IVec3::new(-4, -5, 3)), RegionKey([-1, -2, 0]));
        assert_eq!(RegionKey([1, -1, 0]).blocks().count(), 64);
        assert!(RegionKey([1, -1, 0]).blocks().all(|b| RegionKey::of_block(b) == RegionKey([1, -1, 0])));
    }

    #[test]
    fn deltas_rebuild_the_mesh_and_the_final_flush_is_exact() {
        let settings = MeshSettings::for_truncation(0.05);
        let tsdf = sphere_tsdf(0.5, glam::Vec3::ZERO);
        let mesher = IncrementalMesher::full(&tsdf, &settings);
        let mut tr = DeltaTracker::new(DeltaTolerance::for_voxel(tsdf.config().voxel_size));
        let mut client = RegionMeshes::default();
        let d = tr.update(&mesher, &tsdf.block_keys(), 0);
        assert!(d.regions.len() > 8, "a sphere spans many regions: {}", d.regions.len());
        for r in &d.regions {
            client.apply(r.key, r.assemble());
        }
        assert_eq!(canonical_triangles(&client.assemble()), canonical_triangles(&mesher.assemble()));
        // A tiny move of the surface: every vertex shifts by far less than the tolerance,
        // so nothing is sent, until the final flush sends it exactly.
        let tsdf2 = nudged_sphere(0.5, glam::Vec3::ZERO, 1e-5);
        let mut m2 = mesher.clone();
        m2.update(&tsdf2, &tsdf2.block_keys(), &settings);
        let d = tr.update(&m2, &tsdf2.block_keys(), 1);
        assert!(d.regions.is_empty(), "{} regions sent for a 1e-4 move", d.regions.len());
        let f = tr.flush(&m2, 1);
        assert_eq!(f.kind, DeltaKind::Final);
        assert!(!f.regions.is_empty());
        for r in &f.regions {
            client.apply(r.key, r.assemble());
        }
        assert_eq!(canonical_triangles(&client.assemble()), canonical_triangles(&m2.assemble()));
        // A flush with nothing new sends nothing.
        assert!(tr.flush(&m2, 1).regions.is_empty());
        assert_eq!(tr.updates(), 4);
    }

    #[test]
    fn a_region_goes_out_at_most_every_resend_after_views_and_then_without_a_touch() {
        let settings = MeshSettings::for_truncation(0.03);
        let a = sphere_tsdf(0.5, glam::Vec3::ZERO);
        let ma = IncrementalMesher::full(&a, &settings);
        let mut tr = DeltaTracker::new(DeltaTolerance { resend_after: 3, ..DeltaTolerance::EXACT });
        let all = tr.update(&ma, &a.block_keys(), 0).regions.len();
        assert!(all > 8);
        let b = sphere_tsdf(0.52, glam::Vec3::ZERO);
        let mb = IncrementalMesher::full(&b, &settings);
        assert!(tr.update(&mb, &b.block_keys(), 1).regions.is_empty(), "sent one view after the last send");
        assert!(tr.update(&mb, &[], 2).regions.is_empty());
        // Three updates after the first send the held regions go out, though no block of
        // theirs was re-meshed in this view.
        let d = tr.update(&mb, &[], 3);
        assert!(d.regions.len() >= all * 9 / 10, "{} of {all}", d.regions.len());
        assert!(tr.flush(&mb, 3).regions.is_empty(), "nothing left after they went out");
    }

    #[test]
    fn growth_below_the_topology_tolerance_is_held_back_until_the_final_flush() {
        // A sphere grown by a third of a voxel: some cubes change their triangles, the
        // counts per region change by a few per cent at most.
        let settings = MeshSettings::for_truncation(0.03);
        let a = sphere_tsdf(0.5, glam::Vec3::ZERO);
        let b = sphere_tsdf(0.5033, glam::Vec3::ZERO);
        let (ma, mb) = (IncrementalMesher::full(&a, &settings), IncrementalMesher::full(&b, &settings));
        let sent_with = |topology: f32| {
            let mut tr = DeltaTracker::new(DeltaTolerance { topology, position: f32::INFINITY, color: 1.0, resend_after: 1 });
            tr.update(&ma, &a.block_keys(), 0);
            let sent = tr.update(&mb, &b.block_keys(), 1).regions.len();
            (sent, tr.flush(&mb, 1).regions.len())
        };
        let (held, flushed) = sent_with(0.5);
        let (sent, after) = sent_with(0.0);
        assert!(flushed > 8 && held * 10 <= flushed, "half the triangles tolerated: {held} sent, {flushed} left for the final update");
        assert!(sent > 8 && after * 10 <= sent, "no change tolerated: {sent} sent, {after} left");
    }

    #[test]
    fn after_a_regrid_every_region_goes_out_at_once() {
        let settings = MeshSettings::for_truncation(0.03);
        let a = sphere_tsdf(0.5, glam::Vec3::ZERO);
        let ma = IncrementalMesher::full(&a, &settings);
        let mut tr = DeltaTracker::new(DeltaTolerance { resend_after: 6, ..DeltaTolerance::for_voxel(0.01) });
        let mut client = RegionMeshes::default();
        for r in tr.update(&ma, &a.block_keys(), 0).regions {
            client.apply(r.key, r.assemble());
        }
        // Another surface under the same keys one view later: `update_all` holds the
        // regions sent a view ago; after a regrid they all go out.
        let b = sphere_tsdf(0.3, glam::Vec3::new(0.1, 0.0, 0.0));
        let mb = IncrementalMesher::full(&b, &settings);
        let mut held = tr.clone();
        let d = held.update_all(&mb, 1);
        assert!(d.regions.iter().all(|r| r.is_removal()), "only removals go out at once");
        let d = tr.update_regridded(&mb, 1, 0.02);
        assert_eq!(d.kind, DeltaKind::View);
        assert_eq!(tr.tolerance().position, 0.1 * 0.01, "a tolerance given as a length stays");
        for r in d.regions {
            client.apply(r.key, r.assemble());
        }
        assert_eq!(canonical_triangles(&client.assemble()), canonical_triangles(&mb.assemble()));
        assert!(tr.flush(&mb, 1).regions.is_empty(), "nothing left for the final flush");
        // One that follows the voxel scales with it.
        let mut follows = DeltaTracker::new(DeltaTolerance::for_voxel(0.01)).following_voxel(0.01);
        follows.update_regridded(&mb, 0, 0.02);
        assert!((follows.tolerance().position - DeltaTolerance::for_voxel(0.02).position).abs() < 1e-9);
    }

    #[test]
    fn a_moved_object_removes_its_old_regions() {
        let settings = MeshSettings::for_truncation(0.05);
        let a = sphere_tsdf(0.2, glam::Vec3::new(-0.6, 0.0, 0.0));
        let ma = IncrementalMesher::full(&a, &settings);
        let mut tr = DeltaTracker::new(DeltaTolerance::EXACT);
        let mut client = RegionMeshes::default();
        for r in tr.update(&ma, &a.block_keys(), 0).regions {
            client.apply(r.key, r.assemble());
        }
        let b = sphere_tsdf(0.2, glam::Vec3::new(0.6, 0.0, 0.0));
        let mb = IncrementalMesher::full(&b, &settings);
        tr.invalidate_all();
        let d = tr.update(&mb, &b.block_keys(), 1);
        assert!(d.regions.iter().any(|r| r.is_removal()));
        for r in d.regions {
            client.apply(r.key, r.assemble());
        }
        assert_eq!(canonical_triangles(&client.assemble()), canonical_triangles(&mb.assemble()));
        assert_eq!(tr.published().len(), client.regions.len());
    }
}
