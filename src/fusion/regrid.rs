//! Moving a volume into another grid space (a live region of interest that grows).
//!
//! A [`GridSpace::Contracted`] grid is world-aligned inside its region and contracted
//! outside; growing the region (same centre, larger radius, same voxel size) leaves the
//! old region's voxels where they are and changes what every voxel outside it means. So
//! [`Tsdf::regrid`] copies the blocks that lie where both spaces are the identity
//! verbatim and resamples the rest: each voxel of the new grid near an old block looks up
//! its world position in the old grid and takes the old field there (trilinear where the
//! eight surrounding voxels were observed, the nearest voxel otherwise), its signed
//! distance converted from the old grid's units to the new one's. The background that was
//! meshed coarsely thus becomes full-resolution voxels carrying the coarse field, which
//! later views refine; nothing observed is dropped.

use super::space::GridSpace;
use super::tsdf::{BLOCK, BLOCK_VOXELS, BlockKey, Tsdf, VoxelBlock};
use crate::error::Result;
use glam::{IVec3, Vec3};
use rayon::prelude::*;
use rustc_hash::FxHashSet as HashSet;

/// One voxel's stored values.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Voxel {
    sdf: f32,
    weight: f32,
    color: [f32; 3],
    color_weight: f32,
}

/// The voxel at grid index `g` of `t`, if observed.
fn voxel(t: &Tsdf, g: IVec3) -> Option<Voxel> {
    let (key, i) = Tsdf::split(g);
    let b = t.block(key)?;
    (b.weight[i] > 0.0).then(|| Voxel { sdf: b.sdf[i], weight: b.weight[i], color: b.color(i), color_weight: b.color_weight(i) })
}

/// The field of `t` at grid position `q` (grid units, voxel `g` at `g * voxel_size`):
/// exact at a voxel, trilinear between eight observed voxels, else the nearest observed
/// voxel; `None` where the nearest voxel was never observed.
fn sample(t: &Tsdf, q: Vec3) -> Option<Voxel> {
    let f = q / t.config().voxel_size;
    let nearest = f.round();
    if (f - nearest).abs().max_element() < 1e-3 {
        return voxel(t, nearest.as_ivec3());
    }
    let i0 = f.floor().as_ivec3();
    let w = f - i0.as_vec3();
    let mut acc = Voxel { sdf: 0.0, weight: 0.0, color: [0.0; 3], color_weight: 0.0 };
    for c in 0..8 {
        let o = IVec3::new(c & 1, (c >> 1) & 1, (c >> 2) & 1);
        let Some(v) = voxel(t, i0 + o) else { return voxel(t, nearest.as_ivec3()) };
        let k = [1.0 - w.x, w.x][o.x as usize] * [1.0 - w.y, w.y][o.y as usize] * [1.0 - w.z, w.z][o.z as usize];
        acc.sdf += k * v.sdf;
        acc.weight += k * v.weight;
        acc.color_weight += k * v.color_weight;
        for ch in 0..3 {
            acc.color[ch] += k * v.color[ch];
        }
    }
    Some(acc)
}

/// The grid box `[lo, hi]` of block `key` (voxel positions, grid units).
fn block_box(key: BlockKey, vs: f32) -> (Vec3, Vec3) {
    ((key * BLOCK).as_vec3() * vs, (key * BLOCK + IVec3::splat(BLOCK - 1)).as_vec3() * vs)
}

impl Tsdf {
    /// Moves this volume into grid space `space` (voxel size, truncation and the rest of
    /// the configuration unchanged); see the module documentation. Blocks where both
    /// spaces are the identity stay as they are, bit for bit; only the others are
    /// resampled (the resampled blocks are built before the moved ones are dropped). Fails past the block budget without
    /// changing the volume.
    pub fn regrid(&mut self, space: GridSpace) -> Result<()> {
        let old_space = self.config().space;
        let vs = self.config().voxel_size;
        let trunc = self.config().truncation;
        let keys = self.block_keys();
        let identity_in_both = |k: BlockKey| {
            let (lo, hi) = block_box(k, vs);
            old_space.is_identity_on(lo, hi) && space.is_identity_on(lo, hi)
        };
        let (copied, moved): (Vec<BlockKey>, Vec<BlockKey>) = keys.iter().partition(|k| identity_in_both(**k));
        // New blocks that may receive moved voxels: the block box around the new grid
        // positions of each moved block's voxels, one voxel wider.
        let candidates: HashSet<BlockKey> = moved
            .par_iter()
            .flat_map_iter(|&k| {
                let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
                let b = self.block(k).expect("listed block");
                for i in 0..BLOCK_VOXELS {
                    if b.weight[i] <= 0.0 {
                        continue;
                    }
                    let l = VoxelBlock::local(i);
                    let q = space.to_grid(old_space.to_world((k * BLOCK + l).as_vec3() * vs));
                    lo = lo.min(q);
                    hi = hi.max(q);
                }
                let (blo, bhi) = if lo.x <= hi.x {
                    (Tsdf::split(((lo / vs).floor() - 1.0).as_ivec3()).0, Tsdf::split(((hi / vs).ceil() + 1.0).as_ivec3()).0)
                } else {
                    (IVec3::ONE, IVec3::ZERO) // nothing observed: no candidates
                };
                (blo.z..=bhi.z).flat_map(move |z| (blo.y..=bhi.y).flat_map(move |y| (blo.x..=bhi.x).map(move |x| IVec3::new(x, y, z))))
            })
            .collect();
        let copied_set: HashSet<BlockKey> = copied.iter().copied().collect();
        let mut fill: Vec<BlockKey> = candidates.into_iter().filter(|k| !copied_set.contains(k)).collect();
        fill.sort_unstable_by_key(|k| (k.x, k.y, k.z));
        let resampled: Vec<(BlockKey, Box<VoxelBlock>)> = fill
            .par_iter()
            .filter_map(|&k| {
                let mut b = VoxelBlock::new();
                let mut any = false;
                for i in 0..BLOCK_VOXELS {
                    let l = VoxelBlock::local(i);
                    let q_new = (k * BLOCK + l).as_vec3() * vs;
                    let world = space.to_world(q_new);
                    let q_old = old_space.to_grid(world);
                    let Some(v) = sample(self, q_old) else { continue };
                    // Stored distances are world distances over the local grid scale.
                    let sdf = (v.sdf * old_space.scale_at(q_old) / space.scale_at(q_new)).clamp(-trunc, trunc);
                    b.sdf[i] = sdf;
                    b.weight[i] = v.weight;
                    let [cr, cg, cb] = v.color;
                    b.rgbw[i] = [cr, cg, cb, v.color_weight];
                    any = true;
                }
                any.then_some((k, b))
            })
            .collect();
        self.replace_blocks(space, &moved, resampled)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::{IncrementalMesher, MeshSettings, TsdfConfig};

    fn sphere_volume(space: GridSpace, centre: Vec3, r: f32) -> Tsdf {
        let mut cfg = TsdfConfig::for_extent(2.0, 100.0);
        cfg.space = space;
        cfg.max_blocks = 1 << 20;
        let mut t = Tsdf::new(cfg).unwrap();
        // The grid box of the world box around the sphere (the image of a box under the
        // contraction is not the box of its corners' images: sample its points).
        let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
        for i in 0..11 * 11 * 11 {
            let f = Vec3::new((i % 11) as f32, ((i / 11) % 11) as f32, (i / 121) as f32) / 10.0;
            let q = space.to_grid(centre + (f * 2.0 - 1.0) * r * 1.2);
            (lo, hi) = (lo.min(q), hi.max(q));
        }
        t.fill_sdf(lo, hi, |p| (p - centre).length() - r, 4.0).unwrap();
        t
    }

    /// Mean distance of a mesh's vertices to the sphere.
    fn sphere_error(m: &crate::fusion::Mesh, centre: Vec3, r: f32) -> f32 {
        m.positions.iter().map(|p| ((*p - centre).length() - r).abs()).sum::<f32>() / m.positions.len().max(1) as f32
    }

    #[test]
    fn growing_a_region_keeps_the_inside_bit_for_bit_and_the_outside_in_place() {
        let space = GridSpace::Contracted { centre: Vec3::ZERO, radius: 0.5 };
        let grown = GridSpace::Contracted { centre: Vec3::ZERO, radius: 1.0 };
        // A sphere straddling the old region's boundary (x from 0.1 to 0.9).
        let (c, r) = (Vec3::new(0.5, 0.0, 0.0), 0.4);
        let t = sphere_volume(space, c, r);
        let mut g = t.clone();
        g.regrid(grown).unwrap();
        assert_eq!(g.config().space, grown);
        // Blocks well inside the old region are identical.
        let vs = t.config().voxel_size;
        let mut inner = 0;
        for k in t.block_keys() {
            let (lo, hi) = block_box(k, vs);
            if space.is_identity_on(lo, hi) {
                let (a, b) = (t.block(k).unwrap(), g.block(k).expect("inner block kept"));
                assert!(a.sdf == b.sdf && a.weight == b.weight, "block {k} changed");
                inner += 1;
            }
        }
        assert!(inner > 10, "{inner} inner blocks");
        // The mesh stays on the sphere: outside the old region it was coarse and is now
        // full-resolution voxels with the coarse field resampled.
        let ms = MeshSettings::for_truncation(t.config().truncation);
        let before = IncrementalMesher::full(&t, &ms).assemble();
        let after = IncrementalMesher::full(&g, &ms).assemble();
        let (eb, ea) = (sphere_error(&before, c, r), sphere_error(&after, c, r));
        assert!(after.triangles.len() > before.triangles.len(), "more triangles at full resolution: {} vs {}", after.triangles.len(), before.triangles.len());
        assert!(ea < 2.0 * eb + 0.5 * vs, "sphere error {ea} after vs {eb} before (voxel {vs})");
        let (lo, hi) = after.bounds();
        assert!((hi.x - 0.9).abs() < 0.02 && (lo.x - 0.1).abs() < 0.02, "{lo} {hi}");
        // Where the grown grid is the world but the old one was contracted, the resampled
        // distances are world distances again (the unit conversion).
        let (mut checked, trunc) = (0, t.config().truncation);
        for k in g.block_keys() {
            let (lo, hi) = block_box(k, vs);
            if space.is_identity_on(lo, hi) || !grown.is_identity_on(lo, hi) {
                continue;
            }
            let b = g.block(k).unwrap();
            for i in 0..BLOCK_VOXELS {
                let l = VoxelBlock::local(i);
                let p = (k * BLOCK + l).as_vec3() * vs;
                let truth = (p - c).length() - r;
                if b.weight[i] > 0.0 && truth.abs() < 0.5 * trunc {
                    assert!((b.sdf[i] - truth).abs() < 0.25 * vs, "voxel at {p}: {} vs {truth}", b.sdf[i]);
                    checked += 1;
                }
            }
        }
        assert!(checked > 1000, "{checked} voxels checked");
        // The same sphere written directly into the grown space meshes alike.
        let direct = IncrementalMesher::full(&sphere_volume(grown, c, r), &ms).assemble();
        assert!(ea < sphere_error(&direct, c, r) + 0.5 * vs, "{ea} vs direct {}", sphere_error(&direct, c, r));
    }

    #[test]
    fn regrid_to_the_same_space_is_the_identity_and_the_budget_holds() {
        let space = GridSpace::Contracted { centre: Vec3::ZERO, radius: 0.5 };
        let t = sphere_volume(space, Vec3::new(0.6, 0.0, 0.0), 0.3);
        let mut same = t.clone();
        same.regrid(space).unwrap();
        let ms = MeshSettings::for_truncation(t.config().truncation);
        let (a, b) = (IncrementalMesher::full(&t, &ms).assemble(), IncrementalMesher::full(&same, &ms).assemble());
        assert_eq!(a.triangles.len(), b.triangles.len());
        let err = a.positions.iter().zip(&b.positions).map(|(p, q)| (*p - *q).length()).fold(0f32, f32::max);
        assert!(err < 1e-4, "{err}");
        // A budget of exactly the blocks held: growing needs more (the shell at full
        // resolution) and fails with the budget error, leaving the volume as it was.
        let mut full = t.clone();
        full.set_max_blocks(t.block_count());
        let before = full.block_keys();
        let e = full.regrid(GridSpace::Contracted { centre: Vec3::ZERO, radius: 1.0 }).expect_err("over the budget");
        assert!(matches!(e, crate::error::Error::BlockBudget { .. }), "{e}");
        assert_eq!((full.block_keys(), full.config().space), (before, space));
    }
}
