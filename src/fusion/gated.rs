//! Confidence-gated fusion: the pixels a depth network vouches for decide the surface
//! wherever they reach, and every pixel still counts as evidence.
//!
//! Cutting the pixels a confidence rejects drops floaters, but it also thins out surface
//! seen only through haze: voxels that kept too few pixels fall under the mesh's weight
//! threshold and leave holes (README, "The network on fitted 3DGS"). Here two volumes are
//! kept side by side with the same layout:
//!
//! - **evidence**: every fused pixel, as a plain TSDF integrates it (its weights, the
//!   truncation band only). Only its weights (and colours) are used: they are what the
//!   mesh's weight threshold counts, so a surface seen only by rejected pixels is as
//!   observed as without a cut;
//! - **distance**: the kept pixels with free-space carving ([`Tsdf::integrate_carving`]:
//!   a kept pixel empties every existing voxel in front of its surface, a floater's
//!   included, even where only rejected pixels made the block), and the rejected pixels
//!   at [`REJECTED_SHARE`] of their weight (band only). Where a kept pixel reached a
//!   voxel it dominates the voxel's distance; where none did, the rejected pixels' share
//!   cancels out of the running average and their distance stands.
//!
//! The volume that is meshed (the session's) holds the distance volume's signed distances
//! with the evidence volume's weights and colours. Its distance field is one running
//! average, so no seam appears where kept pixels stop reaching (a per-voxel switch
//! between two averages made false crossings there). Memory: three volumes of the same
//! blocks.

use super::GridSpace;
use super::tsdf::{BlockKey, IntegrationReport, Tsdf, TsdfConfig, VoxelBlock};
use crate::camera::Camera;
use crate::error::Result;

/// A rejected pixel counts this share of its weight in the distance volume (chosen before
/// measuring: ten rejected views weigh as much as one kept one).
pub const REJECTED_SHARE: f32 = 0.1;

/// The two volumes behind a gated session volume.
#[derive(Clone)]
pub struct GatedFusion {
    evidence: Tsdf,
    distance: Tsdf,
}

/// One view's depths for gated fusion (`H x W`, metric z-depth, 0 = none).
pub struct GatedView<'a> {
    /// Every pixel to fuse, and their weights (`None`: 1 each).
    pub all: &'a [f32],
    pub all_weight: Option<&'a [f32]>,
    /// The kept pixels: a subset of `all` (0 elsewhere), and their weights.
    pub kept: &'a [f32],
    pub kept_weight: Option<&'a [f32]>,
    /// `H x W x 3` colour in `[0, 1]`.
    pub color: Option<&'a [f32]>,
}

impl GatedFusion {
    /// Two empty volumes with the session's settings.
    pub fn new(config: TsdfConfig) -> Result<Self> {
        Ok(GatedFusion { evidence: Tsdf::new(config)?, distance: Tsdf::new(config)? })
    }

    /// The volume of every fused pixel (whose weights the mesh counts).
    pub fn evidence(&self) -> &Tsdf {
        &self.evidence
    }

    /// The volume whose distances the mesh takes.
    pub fn distance(&self) -> &Tsdf {
        &self.distance
    }

    /// Integrates one view into both volumes and writes the changed blocks of the gated
    /// result into `merged` (which must hold only what this type wrote). Fails without
    /// changing anything if a size or weight is wrong or the block budget would be
    /// exceeded. The report's dirty blocks are both volumes' (sorted, unique).
    pub fn integrate(&mut self, merged: &mut Tsdf, camera: &Camera, view: &GatedView) -> Result<IntegrationReport> {
        if view.kept.len() != view.all.len() {
            return Err(crate::error::Error::Config(format!(
                "kept depth has {} pixels, the view's depth {} (camera '{}')",
                view.kept.len(),
                view.all.len(),
                camera.name
            )));
        }
        super::tsdf::check_weights(camera, view.kept, view.kept_weight)?;
        super::tsdf::check_weights(camera, view.all, view.all_weight)?;
        // The rejected pixels: in `all`, not kept, at their share of the weight.
        let rejected: Vec<f32> = view.all.iter().zip(view.kept).map(|(&a, &k)| if k > 0.0 { 0.0 } else { a }).collect();
        let rejected_weight: Vec<f32> = match view.all_weight {
            Some(w) => w.iter().map(|&w| w * REJECTED_SHARE).collect(),
            None => vec![REJECTED_SHARE; view.all.len()],
        };
        // Sizes and the budget are checked by the evidence volume first: the kept and the
        // rejected pixels together are `all`, so the distance volume (a mirror of the
        // evidence volume's blocks) and the merged one stay within the same budget.
        let mut report = self.evidence.integrate_weighted(camera, view.all, view.all_weight, view.color)?;
        // New blocks take the last slots ([`Tsdf::prepare_view`]): only those are mirrored.
        let n = self.evidence.block_count();
        let keys: Vec<BlockKey> = (n - report.blocks_allocated..n).map(|s| self.evidence.block_in_slot(s as u32).0).collect();
        self.distance.allocate(&keys)?;
        merged.allocate(&keys)?;
        let kept = self.distance.integrate_carving(camera, view.kept, view.kept_weight, None)?;
        let rej = self.distance.integrate_weighted(camera, &rejected, Some(&rejected_weight), None)?;
        report.voxels_updated += kept.voxels_updated + rej.voxels_updated;
        report.dirty.extend(kept.dirty);
        report.dirty.extend(rej.dirty);
        report.dirty.sort_unstable_by_key(|k| (k.x, k.y, k.z));
        report.dirty.dedup();
        for &key in &report.dirty {
            self.write_merged(merged, key)?;
        }
        Ok(report)
    }

    /// Writes the gated block at `key` into `merged`.
    fn write_merged(&self, merged: &mut Tsdf, key: BlockKey) -> Result<()> {
        let Some(evidence) = self.evidence.block(key) else { return Ok(()) };
        let out = merged.block_mut_or_insert(key)?;
        merge_block(evidence, self.distance.block(key), out);
        Ok(())
    }

    /// Rebuilds `merged` from the two volumes (after a regrid).
    pub fn rebuild(&self, merged: &mut Tsdf) -> Result<()> {
        merged.clear();
        for key in self.evidence.block_keys() {
            self.write_merged(merged, key)?;
        }
        Ok(())
    }

    /// Moves both volumes into grid space `space` ([`Tsdf::regrid`]); on error neither
    /// changed.
    pub fn regrid(&mut self, space: GridSpace) -> Result<()> {
        let (mut evidence, mut distance) = (self.evidence.clone(), self.distance.clone());
        evidence.regrid(space)?;
        distance.regrid(space)?;
        (self.evidence, self.distance) = (evidence, distance);
        Ok(())
    }

    /// Empties both volumes.
    pub fn clear(&mut self) {
        self.evidence.clear();
        self.distance.clear();
    }
}

/// The meshed block: the distance volume's signed distances (where it has the block),
/// the evidence volume's weights and colours.
pub fn merge_block(evidence: &VoxelBlock, distance: Option<&VoxelBlock>, out: &mut VoxelBlock) {
    out.clone_from(evidence);
    if let Some(d) = distance {
        out.sdf = d.sdf;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::{DepthSampling, IncrementalMesher, MeshSettings};
    use glam::{Mat3, Vec3};

    fn config() -> TsdfConfig {
        TsdfConfig {
            voxel_size: 0.02,
            truncation: 0.08,
            max_weight: 64.0,
            depth_min: 0.0,
            depth_max: 5.0,
            max_blocks: 1 << 16,
            sampling: DepthSampling::Nearest,
            space: GridSpace::Uniform,
            mesh_weight_bound: f32::MAX,
        }
    }

    /// A 64x64 camera at `centre` looking along +z (the world's axes as the camera's).
    fn cam(centre: Vec3) -> Camera {
        Camera::from_cam_to_world("t".into(), 64, 64, [64.0, 64.0, 32.0, 32.0], Mat3::IDENTITY, centre)
    }

    /// Mesh vertices of a volume (triangles at weight >= 1).
    fn vertices(t: &Tsdf) -> Vec<Vec3> {
        let mut s = MeshSettings::for_truncation(t.config().truncation);
        s.min_weight = 1.0;
        IncrementalMesher::full(t, &s).assemble().positions
    }

    #[test]
    fn a_floater_a_kept_view_looks_through_is_carved_and_a_rejected_surface_stays() {
        // A wall at z = 2 seen from the origin. View A sees it everywhere, but a "floater"
        // patch at z = 1.2 covers its left half, and the network rejects every pixel there.
        // View B, shifted right, sees the wall through the floater's place (kept).
        let (w, h) = (64usize, 64usize);
        let a = cam(Vec3::ZERO);
        let mut all_a = vec![2.0f32; w * h];
        let mut kept_a = vec![2.0f32; w * h];
        for y in 16..48 {
            for x in 8..24 {
                all_a[y * w + x] = 1.2;
                kept_a[y * w + x] = 0.0;
            }
        }
        let b = cam(Vec3::new(-0.4, 0.0, 0.0));
        let wall = vec![2.0f32; w * h];
        let mut g = GatedFusion::new(config()).unwrap();
        let mut merged = Tsdf::new(config()).unwrap();
        let mut plain = Tsdf::new(config()).unwrap();
        for (c, all, kept) in [(&a, &all_a, &kept_a), (&b, &wall, &wall)] {
            g.integrate(&mut merged, c, &GatedView { all, all_weight: None, kept, kept_weight: None, color: None }).unwrap();
            plain.integrate(c, all, None).unwrap();
        }
        let near = |v: &[Vec3]| v.iter().filter(|p| (p.z - 1.2).abs() < 0.1).count();
        let wall_n = |v: &[Vec3]| v.iter().filter(|p| (p.z - 2.0).abs() < 0.05).count();
        let (pv, mv) = (vertices(&plain), vertices(&merged));
        assert!(near(&pv) > 50, "the plain volume keeps the floater: {}", near(&pv));
        assert_eq!(near(&mv), 0, "the gated volume carved it");
        assert!(wall_n(&mv) as f32 > 0.9 * wall_n(&pv) as f32, "the wall stays: {} vs {}", wall_n(&mv), wall_n(&pv));
        // The evidence volume is the plain one, and the merged blocks take its weights
        // with the distance volume's distances.
        for key in plain.block_keys() {
            let (e, p, m) = (g.evidence().block(key).unwrap(), plain.block(key).unwrap(), merged.block(key).unwrap());
            assert_eq!((e.sdf, e.weight), (p.sdf, p.weight), "block {key}");
            assert_eq!((m.sdf, m.weight), (g.distance().block(key).unwrap().sdf, e.weight), "block {key}");
        }
    }

    #[test]
    fn a_surface_only_rejected_pixels_saw_is_kept_where_a_cut_leaves_a_hole() {
        // One view: the right half rejected. A cut volume (kept pixels only) has a hole
        // there; the gated volume falls back to every pixel.
        let (w, h) = (64usize, 64usize);
        let c = cam(Vec3::ZERO);
        let all = vec![2.0f32; w * h];
        let kept: Vec<f32> = (0..w * h).map(|i| if i % w >= 32 { 0.0 } else { 2.0 }).collect();
        let mut g = GatedFusion::new(config()).unwrap();
        let mut merged = Tsdf::new(config()).unwrap();
        let mut cut = Tsdf::new(config()).unwrap();
        g.integrate(&mut merged, &c, &GatedView { all: &all, all_weight: None, kept: &kept, kept_weight: None, color: None }).unwrap();
        cut.integrate(&c, &kept, None).unwrap();
        let right = |v: &[Vec3]| v.iter().filter(|p| p.x > 0.2).count();
        assert_eq!(right(&vertices(&cut)), 0);
        assert!(right(&vertices(&merged)) > 50, "{}", right(&vertices(&merged)));
    }

    #[test]
    fn a_kept_depth_of_another_size_is_refused_and_nothing_changes() {
        let c = cam(Vec3::ZERO);
        let mut g = GatedFusion::new(config()).unwrap();
        let mut merged = Tsdf::new(config()).unwrap();
        let all = vec![2.0f32; 64 * 64];
        let e = g.integrate(&mut merged, &c, &GatedView { all: &all, all_weight: None, kept: &all[..10], kept_weight: None, color: None }).unwrap_err();
        assert!(e.to_string().contains("kept depth has 10 pixels"), "{e}");
        assert_eq!((g.evidence().block_count(), merged.block_count()), (0, 0));
    }
}
