//! Visualisation: the Rerun sink of a session, and the Rerun recording of `eval`'s error
//! meshes.

mod error_recording;
mod rerun_sink;

pub use error_recording::error_recording;
pub use rerun_sink::{RerunSink, RerunTarget};
