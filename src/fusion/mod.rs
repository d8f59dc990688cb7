//! Fusion: a persistent sparse block TSDF, incremental marching cubes over dirty blocks,
//! and the triangle mesh with its readers and writers.

pub mod gated;
mod mc_table;
mod mesh;
mod mesher;
pub mod regions;
mod regrid;
mod space;
mod tsdf;

pub use mc_table::{CORNERS, EDGES, case_triangles};
pub use mesh::{Mesh, read_mesh, write_mesh};
pub use mesher::{BlockMesh, EdgeKey, IncrementalMesher, MeshSettings, MeshSnapshot};
pub use regions::{DeltaKind, DeltaTolerance, DeltaTracker, MeshDelta, RegionKey, RegionUpdate};
pub use space::GridSpace;
pub use tsdf::{BLOCK, BlockKey, DepthSampling, DepthTiles, FreeSpace, IntegrationReport, PreparedView, Tsdf, TsdfConfig, VoxelBlock, check_weights};
