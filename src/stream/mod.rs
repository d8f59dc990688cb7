//! The streaming session and its data types.

mod session;

pub use session::{MinWeight, Reconstructor, SessionConfig, StageTimings, StepReport, ViewFrame, describe_settings};
