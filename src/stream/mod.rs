//! Streaming: the session, the staged pipeline, and the edge adapters that feed it (MCAP
//! replay, iceoryx2, the internal renderer) or consume it (iceoryx2 mesh publisher, Rerun,
//! MCAP logs).

pub mod ipc;
pub mod mcap_io;
pub mod mcap_read;
pub mod messages;
pub mod pipeline;
pub mod proto;
pub mod roi;
mod session;
pub mod sources;

pub use roi::{Background, BoundsFrom, BoundsPolicy, RegionOfInterest};
pub use session::{MinWeight, Reconstructor, Remeshed, SceneUpdate, SessionConfig, StageTimings, StepReport, ViewFrame, describe_settings};

use crate::scene::GaussianScene;

/// What a source delivers to the pipeline.
pub enum Input {
    /// A (new or replacement) Gaussian scene, with the sequence its source gave it (a
    /// trainer's iteration; 0 for a scene file), kept in the session log.
    Scene { scene: GaussianScene, sequence: u64 },
    /// A view to integrate.
    View(ViewFrame),
    /// Something that arrived but could not be decoded: counted and reported, never
    /// silently dropped.
    Rejected { sequence: u64, reason: String },
}
