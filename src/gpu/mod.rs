//! The GPU path: the rasterizer's forward pass and TSDF integration as WGSL compute
//! shaders on wgpu (Vulkan, Metal, DX12; Mesa's lavapipe runs them on CPU-only machines).
//!
//! Design: the CPU keeps the data structures that need a hash map or variable-size
//! output (the TSDF block hash, the incremental mesher); the GPU does the per-pixel and
//! per-voxel arithmetic, which is where the time goes:
//!
//! - [`GpuRasterizer`]: projection of every Gaussian (EWA conic with the 0.3 dilation,
//!   opacity-aware extent, SH to degree 3, facing normal, plane/peak depth coefficients),
//!   tile binning with a GPU sort of (tile, depth, index) keys, and per-tile front-to-back
//!   compositing with the CPU's cut-offs. Every output of [`crate::render::render`].
//! - [`GpuIntegrator`]: the voxels of the TSDF live on the GPU, slot for slot as in the
//!   CPU's [`crate::fusion::Tsdf`]; per view the CPU finds and allocates the touched blocks
//!   ([`crate::fusion::Tsdf::prepare_view`]), the GPU updates their voxels, and the touched
//!   blocks come back to the CPU after every view or, in a session, only on demand
//!   ([`ReadBack`]: before a regrid, for [`crate::stream::Reconstructor::tsdf`], for the
//!   CPU fallback of meshing).
//! - [`GpuMesher`]: marching cubes over the dirty blocks, reading the GPU's voxel pool;
//!   only triangles come back, in the CPU mesher's order, and the incremental mesh
//!   (per-block meshes, welding, deltas) stays on the CPU.
//! - [`GpuTileRaster`]: the differentiable render's compositing and its backward for
//!   `fit` (projection, binning and the per-Gaussian sums stay on the CPU).
//!
//! Both give the CPU's results up to float rounding; `tests/gpu.rs` checks it on every
//! machine (the test command installs lavapipe).

mod context;
mod grad;
mod integrate;
mod mesh;
mod rasterize;
mod stages;

pub use context::{GpuContext, adapters};
pub use grad::GpuTileRaster;
pub use integrate::{GpuIntegrator, ReadBack};
pub use mesh::GpuMesher;
pub use rasterize::{GpuRasterizer, GpuRenderTimings, GpuScene};
pub use stages::{SceneRenderer, VolumeIntegrator};

/// Where the rasterizer and the TSDF run (the network's device is chosen alongside, see
/// [`crate::model::ModelDevice`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
pub enum ComputeDevice {
    /// Rayon over the CPU cores (default).
    #[default]
    Cpu,
    /// WGSL compute shaders on the wgpu adapter (`WGPU_ADAPTER_NAME`, `WGPU_BACKEND`
    /// choose among several).
    Wgpu,
}
