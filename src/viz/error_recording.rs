//! The Rerun recording of `eval --rrd`: both error meshes, the colour scale and the metrics.
//!
//! Entities (static, no timeline): `eval/prediction` (the prediction coloured by its
//! distance to the ground truth: precision), `eval/ground_truth` (the ground truth coloured
//! by its distance to the prediction: recall), `eval/legend` (the scale as markdown),
//! `eval/colorbar` (the scale as an image, 0 on the left to 1.25x the threshold on the right),
//! `eval/metrics` (markdown table).

use super::rerun_sink::{mesh3d, rr};
use crate::error::Result;
use crate::eval::ErrorColormap;
use crate::fusion::Mesh;

/// The recording as `.rrd` bytes (written to disk by the caller, atomically).
pub fn error_recording(precision: &Mesh, recall: &Mesh, map: &ErrorColormap, metrics_markdown: &str) -> Result<Vec<u8>> {
    let (rec, storage) = rerun::RecordingStreamBuilder::new("anygs2mesh-eval").memory().map_err(rr)?;
    rec.log_static("eval", &rerun::ViewCoordinates::RIGHT_HAND_Y_DOWN()).map_err(rr)?;
    rec.log_static("eval/prediction", &mesh3d(precision)).map_err(rr)?;
    rec.log_static("eval/ground_truth", &mesh3d(recall)).map_err(rr)?;
    let legend = format!(
        "# Distance colour scale\n\n`eval/prediction`: each vertex of the prediction by its distance to the ground truth (precision).\n`eval/ground_truth`: each vertex of the ground truth by its distance to the prediction (recall).\n\n{}",
        map.legend()
    );
    rec.log_static("eval/legend", &rerun::TextDocument::from_markdown(legend)).map_err(rr)?;
    let (w, h) = (256u32, 16u32);
    rec.log_static("eval/colorbar", &rerun::Image::from_rgb24(map.colorbar(w, h), [w, h])).map_err(rr)?;
    rec.log_static("eval/metrics", &rerun::TextDocument::from_markdown(metrics_markdown.to_string())).map_err(rr)?;
    storage.drain_as_bytes().map_err(rr)
}
