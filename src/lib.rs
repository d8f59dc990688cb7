//! anygs2mesh: streaming incremental reconstruction of triangle meshes from 3D Gaussian
//! Splatting scenes.
//!
//! Data flows one way: a source yields views (cameras, optionally with priors), the
//! [`stream::Reconstructor`] session renders priors from the Gaussians, chooses a depth,
//! integrates it into a persistent sparse TSDF and re-meshes the blocks that changed;
//! sinks consume the step reports and mesh snapshots.
//!
//! Conventions: OpenCV camera frame (x right, y down, z forward), world-to-camera poses,
//! pixel centres at `(u + 0.5, v + 0.5)`, depth as camera z in scene units (0 = invalid),
//! normals in world frame, quaternions `(w, x, y, z)` in files, scales and opacities
//! activated in memory.

pub mod camera;
pub mod depth;
pub mod error;
pub mod eval;
pub mod fit;
pub mod fusion;
pub mod gpu;
pub mod model;
pub mod ply;
pub mod render;
pub mod scene;
pub mod sinks;
pub mod stream;
pub mod synth;
pub mod train;
pub mod transport;
pub mod viz;

pub use error::{Error, Result};
