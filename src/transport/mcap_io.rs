//! MCAP recording and replay of scenes, views and meshes (protobuf, schemas embedded).
//!
//! Topics: `/scene` (`anygs2mesh.GaussianScene`), `/camera/pose`
//! (`foxglove.FrameTransform`), `/camera/rgb` and `/camera/depth` (`foxglove.RawImage`,
//! `rgb8` / `32FC1`), `/camera/calibration` (`foxglove.CameraCalibration`), `/mesh`
//! (`foxglove.SceneUpdate`). The messages of one view share the MCAP `sequence`; a view is
//! complete when both its pose and its calibration have been read (images must come
//! before the later of the two). Every view ends an MCAP chunk, so a recording cut off by a
//! crash keeps every complete view before the cut: the session log (`--record`) is a
//! write-ahead log.

use super::messages::*;
use super::proto::schema::descriptor_set_for;
use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::fusion::Mesh;
use crate::scene::GaussianScene;
use crate::stream::pipeline::{MeshNeed, MeshUpdate, Sink, Step};
use crate::stream::{Input, ViewFrame};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

pub const TOPIC_SCENE: &str = "/scene";
pub const TOPIC_POSE: &str = "/camera/pose";
pub const TOPIC_RGB: &str = "/camera/rgb";
pub const TOPIC_DEPTH: &str = "/camera/depth";
pub const TOPIC_CALIBRATION: &str = "/camera/calibration";
pub const TOPIC_MESH: &str = "/mesh";
/// The exact camera (`anygs2mesh.ViewInfo`); replays prefer it to pose + calibration.
pub const TOPIC_VIEW: &str = "/camera/view";

/// Writes an MCAP recording.
pub struct Recorder {
    path: PathBuf,
    /// `None` after a write error: the mcap writer is then forgotten, not dropped (its
    /// `Drop` finishes the file and panics on a writer left broken by the failed write).
    w: Option<mcap::Writer<BufWriter<File>>>,
    channels: HashMap<&'static str, u16>,
}

impl Recorder {
    /// Creates `path` (zstd chunks) with every channel declared.
    pub fn create(path: &Path) -> Result<Self> {
        let mcap_err = |e: mcap::McapError| Error::input(path, format!("MCAP write error: {e}"));
        let file = File::create(path).map_err(|e| Error::io(path, e))?;
        let mut w = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("")
            .library("anygs2mesh")
            .create(BufWriter::new(file))
            .map_err(mcap_err)?;
        let mut channels = HashMap::new();
        let mut declare = |w: &mut mcap::Writer<BufWriter<File>>| -> mcap::McapResult<()> {
            for (topic, schema) in [
                (TOPIC_SCENE, "anygs2mesh.GaussianScene"),
                (TOPIC_POSE, "foxglove.FrameTransform"),
                (TOPIC_RGB, "foxglove.RawImage"),
                (TOPIC_DEPTH, "foxglove.RawImage"),
                (TOPIC_CALIBRATION, "foxglove.CameraCalibration"),
                (TOPIC_MESH, "foxglove.SceneUpdate"),
                (TOPIC_VIEW, "anygs2mesh.ViewInfo"),
            ] {
                let sid = w.add_schema(schema, "protobuf", &descriptor_set_for(schema))?;
                let cid = w.add_channel(sid, topic, "protobuf", &BTreeMap::new())?;
                channels.insert(topic, cid);
            }
            Ok(())
        };
        if let Err(e) = declare(&mut w) {
            // Not dropped: the mcap writer's Drop panics once a write has failed.
            std::mem::forget(w);
            return Err(mcap_err(e));
        }
        Ok(Recorder { path: path.to_path_buf(), w: Some(w), channels })
    }

    /// Runs `f` on the writer; a failure (a full disk) disables the recorder for good.
    fn with_writer(&mut self, f: impl FnOnce(&mut mcap::Writer<BufWriter<File>>) -> mcap::McapResult<()>) -> Result<()> {
        let Some(w) = self.w.as_mut() else {
            return Err(Error::input(&self.path, "the recording stopped after an earlier write error"));
        };
        if let Err(e) = f(w) {
            std::mem::forget(self.w.take());
            return Err(Error::input(&self.path, format!("MCAP write error: {e}")));
        }
        Ok(())
    }

    fn put(&mut self, topic: &str, sequence: u64, t_ns: u64, data: &[u8]) -> Result<()> {
        let header = mcap::records::MessageHeader { channel_id: self.channels[topic], sequence: sequence as u32, log_time: t_ns, publish_time: t_ns };
        self.with_writer(|w| w.write_to_known_channel(&header, data))
    }

    fn end_chunk(&mut self) -> Result<()> {
        self.with_writer(|w| w.flush())
    }

    pub fn write_scene(&mut self, scene: &GaussianScene, sequence: u64, t_ns: u64) -> Result<()> {
        self.put(TOPIC_SCENE, sequence, t_ns, &encode_scene(scene, sequence, t_ns))?;
        self.end_chunk()
    }

    /// Writes a view (pose, images if it carries priors, calibration) and ends the chunk.
    pub fn write_view(&mut self, v: &ViewFrame, t_ns: u64) -> Result<()> {
        let c = &v.camera;
        self.put(TOPIC_VIEW, v.sequence, t_ns, &encode_view_info(c, v.sequence, t_ns))?;
        self.put(TOPIC_POSE, v.sequence, t_ns, &encode_pose(c, t_ns))?;
        if let Some(p) = &v.priors {
            self.put(TOPIC_RGB, v.sequence, t_ns, &encode_image(c.width, c.height, "rgb8", c.width * 3, &p.rgb_u8(), t_ns))?;
            let d: Vec<u8> = p.masked_depth(crate::render::DepthChoice::Median).iter().flat_map(|x| x.to_le_bytes()).collect();
            self.put(TOPIC_DEPTH, v.sequence, t_ns, &encode_image(c.width, c.height, "32FC1", c.width * 4, &d, t_ns))?;
        }
        self.put(TOPIC_CALIBRATION, v.sequence, t_ns, &encode_calibration(c, t_ns))?;
        self.end_chunk()
    }

    pub fn write_mesh(&mut self, mesh: &Mesh, sequence: u64, t_ns: u64) -> Result<()> {
        self.put(TOPIC_MESH, sequence, t_ns, &encode_mesh(mesh, t_ns))?;
        self.end_chunk()
    }

    /// Writes the regions of one mesh update (`foxglove.SceneUpdate`, an entity per
    /// changed region, a deletion per emptied one) and ends the chunk.
    pub fn write_mesh_update(&mut self, u: &MeshUpdate, t_ns: u64) -> Result<()> {
        self.put(TOPIC_MESH, u.sequence, t_ns, &encode_mesh_regions(&u.regions, t_ns))?;
        self.end_chunk()
    }

    /// Writes a camera pose (`foxglove.FrameTransform`) without ending the chunk.
    pub fn write_pose(&mut self, c: &Camera, sequence: u64, t_ns: u64) -> Result<()> {
        self.put(TOPIC_POSE, sequence, t_ns, &encode_pose(c, t_ns))
    }

    /// Writes the summary and closes the file.
    pub fn finish(mut self) -> Result<()> {
        self.with_writer(|w| w.finish().map(|_| ()))?;
        // Make the log durable: it is the crash-recovery record of the session.
        if let Some(w) = self.w.take() {
            w.into_inner().into_inner().map_err(|e| Error::io(&self.path, e.into_error()))?.sync_all().map_err(|e| Error::io(&self.path, e))?;
        }
        Ok(())
    }
}

#[derive(Default)]
struct PendingView {
    exact: Option<Camera>,
    pose: Option<(glam::Mat3, glam::Vec3)>,
    intr: Option<(u32, u32, [f32; 4])>,
    rgb: Option<Vec<u8>>,
    depth: Option<Vec<f32>>,
}

/// What a replay did.
#[derive(Debug, Clone, Default)]
pub struct ReplayStats {
    pub messages: usize,
    pub scenes: usize,
    pub views: usize,
    pub rejected: usize,
    /// Set when the file is damaged: what went wrong and where; everything before it was
    /// delivered.
    pub damaged: Option<String>,
}

/// Replays `path`, sending every scene and view to `emit` in recording order; a view that
/// cannot be decoded is sent as [`Input::Rejected`]. Stops early (returning what it
/// delivered) if `emit` returns false. A damaged file is read around its damage (a damaged
/// chunk is skipped, reading resumes at the next intact record; `stats.damaged` says
/// where); a file that is not MCAP at all is an error.
pub fn replay(path: &Path, mut emit: impl FnMut(Input) -> bool) -> Result<ReplayStats> {
    let bytes = crate::error::read_file(path)?;
    let mut st = ReplayStats::default();
    let mut pending: BTreeMap<u64, PendingView> = BTreeMap::new();
    let name = path.display().to_string();
    let mut stopped = false;
    // Damage-tolerant: a damaged chunk is skipped, the views after it still arrive.
    let read = super::mcap_read::read_messages(&bytes, |msg| {
        let go_on = on_message(msg, &mut st, &mut pending, &name, &mut emit);
        stopped |= !go_on;
        go_on
    })
    .map_err(|m| Error::input(path, m))?;
    if stopped {
        return Ok(st);
    }
    if let Some(first) = read.damage.first() {
        let more = if read.damage.len() > 1 { format!(" and {} more damaged spots", read.damage.len() - 1) } else { String::new() };
        st.damaged = Some(format!("{name}: damaged: {first}{more} ({} messages, {} views delivered; every intact view was read)", st.messages, st.views));
    } else if read.truncated {
        st.damaged = Some(format!("{name}: the file ends without its footer: cut off mid-write? ({} messages, {} views delivered)", st.messages, st.views));
    }
    for (seq, _) in pending {
        st.rejected += 1;
        emit(Input::Rejected { sequence: seq, reason: format!("{name}: view {seq} is incomplete (needs a pose and a calibration)") });
    }
    Ok(st)
}

/// One message of a replay: decodes it, completes views and hands scenes, views and
/// rejections to `emit`. Returns false when `emit` wants no more.
fn on_message(
    msg: super::mcap_read::RawMessage<'_>,
    st: &mut ReplayStats,
    pending: &mut BTreeMap<u64, PendingView>,
    name: &str,
    emit: &mut impl FnMut(Input) -> bool,
) -> bool {
    st.messages += 1;
    let seq = msg.sequence as u64;
    let topic = msg.topic;
    let reject = |reason: String| Input::Rejected { sequence: seq, reason: format!("{name}: {topic} sequence {seq}: {reason}") };
    if topic == TOPIC_SCENE {
        match decode_scene(&msg.data, name) {
            Ok(s) => {
                st.scenes += 1;
                if !emit(Input::Scene { scene: s, sequence: seq }) {
                    return false;
                }
            }
            Err(r) => {
                st.rejected += 1;
                if !emit(reject(r)) {
                    return false;
                }
            }
        }
        return true;
    }
    let pv = pending.entry(seq).or_default();
    let res: Result<(), String> = match topic {
        TOPIC_VIEW => decode_view_info(&msg.data, format!("view_{seq:05}")).map(|c| pv.exact = Some(c)),
        TOPIC_POSE => decode_pose(&msg.data).map(|p| pv.pose = Some(p)),
        TOPIC_CALIBRATION => decode_calibration(&msg.data).map(|k| pv.intr = Some(k)),
        TOPIC_RGB => decode_image(&msg.data).and_then(|im| {
            if im.encoding != "rgb8" {
                return Err(format!("expected rgb8, got {}", im.encoding));
            }
            pv.rgb = Some(im.data.to_vec());
            Ok(())
        }),
        TOPIC_DEPTH => decode_image(&msg.data).and_then(|im| {
            if im.encoding != "32FC1" {
                return Err(format!("expected 32FC1, got {}", im.encoding));
            }
            pv.depth = Some(im.data.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect());
            Ok(())
        }),
        _ => Ok(()), // other topics (our /mesh output, foreign channels) are not inputs
    };
    if let Err(r) = res {
        pending.remove(&seq);
        st.rejected += 1;
        if !emit(reject(r)) {
            return false;
        }
        return true;
    }
    let complete = pending.get(&seq).is_some_and(|p| p.pose.is_some() && p.intr.is_some());
    if complete {
        let p = pending.remove(&seq).unwrap();
        let ((rot, centre), (w, h, k)) = (p.pose.unwrap(), p.intr.unwrap());
        // The exact camera when the recording has it (ours do), else pose + calibration.
        let camera = match p.exact {
            Some(c) if c.width == w && c.height == h => c,
            _ => Camera::from_cam_to_world(format!("view_{seq:05}"), w, h, k, rot, centre),
        };
        if let Err(m) = camera.validate() {
            st.rejected += 1;
            if !emit(reject(format!("invalid camera: {m}"))) {
                return false;
            }
            return true;
        }
        let priors = match p.depth {
            Some(d) if d.len() == (w * h) as usize && p.rgb.as_ref().is_none_or(|r| r.len() == (w * h * 3) as usize) => {
                Some(super::priors_from_images(&camera, p.rgb.as_deref(), d))
            }
            Some(_) => {
                st.rejected += 1;
                if !emit(reject(format!("image size does not match the calibration ({w}x{h})"))) {
                    return false;
                }
                return true;
            }
            None => None,
        };
        st.views += 1;
        if !emit(Input::View(ViewFrame { sequence: seq, camera, priors })) {
            return false;
        }
    }
    true
}

/// An output log (`--mesh-log FILE.mcap`): after every view the camera pose
/// (`/camera/pose`) and the mesh regions that changed (`/mesh`, `foxglove.SceneUpdate`: an
/// entity `mesh/<x>_<y>_<z>` per changed region, a deletion per emptied one), then the
/// final update; Foxglove shows the whole mesh at every time. Written under a temporary
/// name and renamed when the run succeeds.
pub struct MeshLog {
    rec: Option<Recorder>,
    staging: Option<PathBuf>,
    path: PathBuf,
    t0: std::time::Instant,
}

impl MeshLog {
    pub fn create(path: &Path) -> Result<Self> {
        let staging = crate::error::staging_path(path);
        let rec = Recorder::create(staging.as_deref().unwrap_or(path))?;
        Ok(MeshLog { rec: Some(rec), staging, path: path.to_path_buf(), t0: std::time::Instant::now() })
    }

    fn now(&self) -> u64 {
        self.t0.elapsed().as_nanos() as u64
    }

    fn rec(&mut self) -> Result<&mut Recorder> {
        self.rec.as_mut().ok_or_else(|| Error::input(&self.path, "the mesh log was already finished"))
    }
}

impl Sink for MeshLog {
    fn mesh_need(&self) -> MeshNeed {
        MeshNeed::Delta
    }

    fn on_step(&mut self, s: &Step) -> Result<()> {
        let t = self.now();
        let r = self.rec()?;
        r.write_pose(&s.camera, s.report.sequence, t)?;
        match &s.update {
            Some(u) => r.write_mesh_update(u, t),
            None => r.end_chunk(),
        }
    }

    fn finish(&mut self, _mesh: &Mesh, final_update: Option<&MeshUpdate>) -> Result<()> {
        let t = self.now();
        if let Some(u) = final_update {
            self.rec()?.write_mesh_update(u, t)?;
        }
        self.rec.take().expect("finished once").finish()?;
        if let Some(tmp) = self.staging.take() {
            std::fs::rename(&tmp, &self.path).map_err(|e| Error::io(&self.path, e))?;
        }
        Ok(())
    }
}

impl Drop for MeshLog {
    /// A log that was never finished (the run failed) is removed; an existing file at
    /// the output path stays untouched.
    fn drop(&mut self) {
        if let Some(tmp) = self.staging.take() {
            if let Some(r) = self.rec.take() {
                let _ = r.finish();
            }
            let _ = std::fs::remove_file(tmp);
        }
    }
}
