//! Sources for [`super::pipeline::run`]: a source sends [`Input`]s until its stream ends
//! or the stop flag is set. Live iceoryx2 input is [`crate::transport::ipc::serve`].

use super::{Input, ViewFrame};
use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::scene::GaussianScene;
use crate::transport::mcap_io::replay;
use crossbeam::channel::Sender;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

/// The internal renderer's source: the scene (sequence 0), then one view per camera with
/// sequence numbers `0..`, priors rendered by the pipeline.
pub fn render_views(scene: GaussianScene, cams: Vec<Camera>) -> impl FnOnce(Sender<Input>, &AtomicBool) -> Result<()> + Send {
    move |tx, stop| {
        if tx.send(Input::Scene { scene, sequence: 0 }).is_err() {
            return Ok(());
        }
        for (i, camera) in cams.into_iter().enumerate() {
            if stop.load(Ordering::SeqCst) || tx.send(Input::View(ViewFrame { sequence: i as u64, camera, priors: None })).is_err() {
                break;
            }
        }
        Ok(())
    }
}

/// An MCAP recording's source ([`replay`]): every intact scene and view in file order; a
/// damaged part ends the stream with an error naming the file (after everything intact
/// before and after it was sent).
pub fn replay_file(path: PathBuf) -> impl FnOnce(Sender<Input>, &AtomicBool) -> Result<()> + Send {
    move |tx, stop| {
        let st = replay(&path, |i| !stop.load(Ordering::SeqCst) && tx.send(i).is_ok())?;
        tracing::info!("replayed {} messages: {} scenes, {} views, {} rejected", st.messages, st.scenes, st.views, st.rejected);
        match st.damaged {
            Some(d) => Err(Error::input(&path, d)),
            None => Ok(()),
        }
    }
}

/// The session settings for replaying a whole recording, chosen as `mesh` chooses them for
/// a scene and its cameras: the region of interest from every camera in the file (where
/// their axes converge and what they see at their image centres) and the first scene,
/// instead of from the first view alone, as a live stream must (a first view of an object
/// in a room sees the wall behind it, and a region that large meshes at a coarse voxel).
/// `None` when the file holds no scene or no camera before any damage, or cannot be read:
/// the replay then decides from its first view, and reports the file's errors itself.
pub fn recording_config(path: &std::path::Path, policy: &super::BoundsPolicy, render: &crate::render::RenderSettings) -> Option<super::SessionConfig> {
    let mut scene: Option<GaussianScene> = None;
    let mut cameras: Vec<Camera> = Vec::new();
    // (A view's priors are decoded and dropped: only its camera is kept.)
    replay(path, |i| {
        match i {
            Input::Scene { scene: s, .. } => {
                scene.get_or_insert(s);
            }
            Input::View(v) => cameras.push(v.camera),
            Input::Rejected { .. } => {}
        }
        true
    })
    .ok()?;
    let scene = scene?;
    if cameras.is_empty() {
        return None;
    }
    Some(super::SessionConfig::for_cameras(&scene, &cameras, policy, render))
}
