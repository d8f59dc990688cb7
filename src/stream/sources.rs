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
