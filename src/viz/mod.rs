//! Visualisation sinks.

mod rerun_sink;

pub use rerun_sink::{RerunSink, RerunTarget};
