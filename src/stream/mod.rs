//! Streaming core: the session (priors -> depth -> fusion -> meshing of one view at a
//! time), the staged pipeline that runs it, the region of interest, and the sources that
//! render views internally. It never knows where a view came from: the transports that
//! feed it or consume it (iceoryx2, MCAP) are adapters in [`crate::transport`], and
//! every sink is listed in [`crate::sinks`].

pub mod agreement;
pub mod pipeline;
pub mod resolution;
pub mod roi;
mod session;
pub mod sources;

pub use agreement::{Agreement, FreeSpaceRule, SplatKind};
pub use roi::{Background, BoundsFrom, BoundsPolicy, RegionOfInterest};
pub use session::{
    GROWTH_TRIGGER, MAX_GROWTH, MinWeight, Reconstructor, RegionGrowth, Remeshed, SceneUpdate, SessionConfig, StageTimings, StepReport, VOXEL_PER_PIXEL,
    ViewFrame, describe_settings, pixel_footprint,
};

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
