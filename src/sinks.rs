//! Every sink in one place: what consumes the steps of a session (one integrated view,
//! its priors, the fused depth and the mesh update). The trait and the step are the
//! pipeline's; the implementations live with their transport.
//!
//! - [`RerunSink`]: a Rerun recording (file, viewer connection, spawned viewer), the mesh
//!   as regions, the camera, its images and timings, with a blueprint.
//! - [`MeshPublisher`]: the partial mesh over iceoryx2 (`NAME/mesh`, region samples and
//!   keyframes, `schemas/README.md`).
//! - [`MeshLog`]: the mesh updates as `foxglove.SceneUpdate` in an MCAP file.
//!
//! The whole mesh written at the end (`-o mesh.ply`) is not a sink: the pipeline returns
//! it and the caller writes it atomically.

pub use crate::stream::pipeline::{MeshNeed, MeshUpdate, Sink, Step};
pub use crate::transport::ipc::MeshPublisher;
pub use crate::transport::mcap_io::MeshLog;
pub use crate::viz::RerunSink;
