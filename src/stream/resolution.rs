//! The voxel a session settles on once it knows its splat.
//!
//! A region of interest from the cameras is meshed at its extent / 512. On a surface splat
//! (mesh-to-splat disks, a converged scene without haze) that pays even where it is finer
//! than the views' pixels: their median depth is accurate below a pixel. On a
//! rendering-oriented fit (haze, floaters) a voxel finer than the views resolve turns
//! fitting noise and floaters into surface. So such a region plans a coarser voxel,
//! [`super::SessionConfig::rendering_voxel`] (half the views' pixel at the region's
//! centre), which the session takes only when the multi-view check finds the splat
//! rendering-oriented ([`super::Agreement::Low`], after view 16; at once under `--splat
//! rendering`).
//!
//! Until that verdict the session keeps what it fused of each view ([`PendingVoxel`]:
//! the camera, the depth after its checks, the network's per-pixel weights and the
//! colours); on a rendering-oriented verdict it integrates them again into a volume at
//! the coarser voxel ([`PendingVoxel::rebuild`]), with the settings the verdict brings
//! (free space carved), and that volume replaces the old one. A surface-like verdict, or
//! none by view 16, drops them and the voxel stays. The kept views cost
//! `16 x pixels x 20` bytes at most (4 for a depth, 4 for a weight, 12 for a colour) and
//! exist only where the views resolve less than the region's extent / 512, i.e. at low
//! resolutions: 25 MB at 320x240. Past [`MAX_KEPT_BYTES`] the session stops keeping them
//! and its voxel stays (a log line says so).

use super::agreement::DECIDE_AFTER;
use crate::camera::Camera;
use crate::error::Result;
use crate::fusion::{FreeSpace, Tsdf, TsdfConfig};
use crate::gpu::VolumeIntegrator;

/// The most the kept views may take; past it the voxel stays ([`PendingVoxel::keep`]).
pub const MAX_KEPT_BYTES: usize = 1 << 30;

/// One view as it was fused: what a rebuilt volume integrates again.
#[derive(Debug, Clone)]
struct FusedView {
    camera: Camera,
    /// The depth fused (`H x W`, 0 = not fused), after the depth source's checks.
    depth: Vec<f32>,
    /// Per-pixel integration weights (the network's), `None`: 1 each.
    weight: Option<Vec<f32>>,
    /// Linear RGB, `H x W x 3`.
    rgb: Vec<f32>,
}

/// A coarser voxel the session may still move to, and the views fused until it knows.
#[derive(Debug, Clone)]
pub struct PendingVoxel {
    /// The voxel (scene units) to move to on a rendering-oriented verdict.
    pub voxel: f32,
    views: Vec<FusedView>,
    /// Bytes the kept views take.
    bytes: usize,
    /// A view did not fit [`MAX_KEPT_BYTES`]: no rebuild is possible.
    overflowed: bool,
}

impl PendingVoxel {
    pub fn new(voxel: f32) -> Self {
        PendingVoxel { voxel, views: Vec::new(), bytes: 0, overflowed: false }
    }

    /// How many views are kept so far.
    pub fn kept(&self) -> usize {
        self.views.len()
    }

    /// Whether every view fused so far is kept (false once one did not fit
    /// [`MAX_KEPT_BYTES`]: the volume can no longer be rebuilt).
    pub fn complete(&self) -> bool {
        !self.overflowed
    }

    /// Forgets the kept views (the volume was reset).
    pub fn clear(&mut self) {
        self.views.clear();
        self.bytes = 0;
        self.overflowed = false;
    }

    /// Keeps one fused view (the verdict comes after [`DECIDE_AFTER`] views: more are
    /// never kept); one that would take the kept views past [`MAX_KEPT_BYTES`] drops them
    /// all ([`PendingVoxel::complete`] is then false).
    pub fn keep(&mut self, camera: &Camera, depth: &[f32], weight: Option<&[f32]>, rgb: &[f32]) {
        if self.overflowed || (self.views.len() as u64) >= DECIDE_AFTER {
            return;
        }
        let bytes = 4 * (depth.len() + weight.map_or(0, <[f32]>::len) + rgb.len());
        if self.bytes + bytes > MAX_KEPT_BYTES {
            self.views = Vec::new();
            self.bytes = 0;
            self.overflowed = true;
            return;
        }
        self.bytes += bytes;
        self.views.push(FusedView { camera: camera.clone(), depth: depth.to_vec(), weight: weight.map(<[f32]>::to_vec), rgb: rgb.to_vec() });
    }

    /// A volume with configuration `config` (the old one's at [`PendingVoxel::voxel`])
    /// holding every kept view, integrated in order with `free_space` through
    /// `integrator`, which then holds that volume (on wgpu its newest voxels may be on the
    /// device, as after any view). `Err` (past the block budget, a lost device): the
    /// caller's volume is as it was, but `integrator` must forget its pool
    /// ([`VolumeIntegrator::forget`]) before it integrates into that volume again.
    pub fn rebuild(&self, config: TsdfConfig, integrator: &mut VolumeIntegrator, free_space: FreeSpace) -> Result<Tsdf> {
        let mut tsdf = Tsdf::new(config)?;
        integrator.forget();
        for v in &self.views {
            integrator.integrate(&mut tsdf, &v.camera, &v.depth, v.weight.as_deref(), Some(&v.rgb), free_space)?;
        }
        Ok(tsdf)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{Mat3, Vec3};

    #[test]
    fn views_are_kept_up_to_the_verdict_and_within_the_memory_cap() {
        let cam = Camera::from_cam_to_world("c".into(), 4, 2, [4.0, 4.0, 2.0, 1.0], Mat3::IDENTITY, Vec3::ZERO);
        let (depth, rgb) = (vec![1.0; 8], vec![0.5; 24]);
        let mut p = PendingVoxel::new(0.01);
        for _ in 0..DECIDE_AFTER + 3 {
            p.keep(&cam, &depth, None, &rgb);
        }
        assert_eq!((p.kept(), p.complete()), (DECIDE_AFTER as usize, true));
        // A view past the cap drops them all: no rebuild from some of the views.
        let huge = vec![0.0; MAX_KEPT_BYTES / 4];
        let mut p = PendingVoxel::new(0.01);
        p.keep(&cam, &depth, None, &rgb);
        p.keep(&cam, &huge, None, &rgb);
        assert_eq!((p.kept(), p.complete()), (0, false));
        p.keep(&cam, &depth, None, &rgb);
        assert_eq!(p.kept(), 0, "nothing is kept after an overflow");
        p.clear();
        p.keep(&cam, &depth, None, &rgb);
        assert_eq!((p.kept(), p.complete()), (1, true), "a reset starts over");
    }
}
