//! The Rerun sink: one time step (`view` sequence) per integrated view with the camera
//! pose and pinhole, the RGB prior, the prior depth, the fused depth, the partial mesh as
//! one `Mesh3D` per region (vertex colours and normals), and per-stage timings as scalars.
//!
//! Entities: `world/camera` (Transform3D + Pinhole, OpenCV RDF axes),
//! `world/camera/rgb`, `world/camera/depth_prior`, `world/camera/depth_fused`,
//! `world/mesh/<x>_<y>_<z>` (a region, [`crate::fusion::regions`]: re-logged only when it
//! changes, `Clear`ed when it becomes empty, so the latest value of every region entity at
//! any time is the mesh after that view; the final update is logged at the last view's
//! time), `timings/{priors,depth,fusion,meshing}_ms`, `stats/triangles`,
//! `stats/regions_sent`.

use crate::error::{Error, Result};
use crate::fusion::Mesh;
use crate::stream::pipeline::{MeshNeed, MeshUpdate, Sink, Step};
use std::path::PathBuf;

/// Where the recording goes.
#[derive(Debug, Clone)]
pub enum RerunTarget {
    /// An `.rrd` file to open later with `rerun FILE.rrd`.
    File(PathBuf),
    /// A running viewer (`rerun` started by the user) at this gRPC URL, or the default.
    Connect(Option<String>),
    /// Spawn a local viewer (needs the `rerun` binary on PATH).
    Spawn,
}

/// Logs every step to Rerun.
pub struct RerunSink {
    rec: rerun::RecordingStream,
    /// For a file target: the temporary file being written and the final name it is
    /// renamed to by `finish` (a run that fails leaves an existing recording untouched).
    file: Option<(PathBuf, PathBuf)>,
    /// The region of interest last drawn (re-drawn when a live region grows).
    logged_region: Option<(glam::Vec3, glam::Vec3)>,
}

pub(crate) fn rr(e: impl std::fmt::Display) -> Error {
    Error::Transport { transport: "rerun", what: "recording".into(), message: e.to_string() }
}

impl RerunSink {
    pub fn new(target: &RerunTarget) -> Result<Self> {
        let b = rerun::RecordingStreamBuilder::new("anygs2mesh");
        let mut file = None;
        let rec = match target {
            RerunTarget::File(p) => {
                let dir = p.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
                let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "recording.rrd".into());
                let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
                let rec = b.save(&tmp).map_err(rr)?;
                file = Some((tmp, p.clone()));
                rec
            }
            RerunTarget::Connect(url) => match url {
                Some(u) => b.connect_grpc_opts(u.clone()).map_err(rr)?,
                None => b.connect_grpc().map_err(rr)?,
            },
            RerunTarget::Spawn => b.spawn().map_err(rr)?,
        };
        rec.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Y_DOWN()).map_err(rr)?;
        layout().send(&rec, rerun::blueprint::BlueprintActivation::default()).map_err(rr)?;
        Ok(RerunSink { rec, file, logged_region: None })
    }

    fn depth(&self, path: &str, d: &[f32], w: u32, h: u32) -> Result<()> {
        let bytes: Vec<u8> = d.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.rec.log(path, &rerun::DepthImage::from_data_type_and_bytes(bytes, [w, h], rerun::ChannelDatatype::F32).with_meter(1.0)).map_err(rr)
    }

    /// Logs every region of `u` (a `Clear` for a removed one) at the current time.
    fn update(&self, u: &MeshUpdate) -> Result<()> {
        for (key, m) in &u.regions {
            let path = format!("world/mesh/{}", key.name());
            if m.triangles.is_empty() {
                self.rec.log(path, &rerun::Clear::flat()).map_err(rr)?;
            } else {
                self.rec.log(path, &mesh3d(m)).map_err(rr)?;
            }
        }
        Ok(())
    }
}

impl Sink for RerunSink {
    fn mesh_need(&self) -> MeshNeed {
        MeshNeed::Delta
    }

    fn on_step(&mut self, s: &Step) -> Result<()> {
        let rec = &self.rec;
        rec.set_time_sequence("view", s.report.sequence as i64);
        if self.logged_region != Some((s.region.lo, s.region.hi)) {
            // The full-resolution box, when it is first known and after it grew.
            let r = &s.region;
            let boxes = rerun::Boxes3D::from_centers_and_half_sizes([r.centre()], [(r.hi - r.lo) * 0.5])
                .with_labels([format!("region of interest ({})", r.source_name())]);
            rec.log_static("world/region_of_interest", &boxes).map_err(rr)?;
            self.logged_region = Some((r.lo, r.hi));
        }
        let c = &s.camera;
        let c2w = glam::Quat::from_mat3(&c.rotation.transpose());
        rec.log("world/camera", &rerun::Transform3D::from_translation_rotation(c.centre(), c2w)).map_err(rr)?;
        rec.log(
            "world/camera",
            &rerun::Pinhole::from_focal_length_and_resolution([c.fx, c.fy], [c.width as f32, c.height as f32])
                .with_principal_point([c.cx, c.cy])
                .with_camera_xyz(rerun::components::ViewCoordinates::RDF)
                .with_image_plane_distance(0.2),
        )
        .map_err(rr)?;
        rec.log("world/camera/rgb", &rerun::Image::from_rgb24(s.priors.rgb_u8(), [c.width, c.height])).map_err(rr)?;
        self.depth("world/camera/depth_prior", &s.priors.depth_median, c.width, c.height)?;
        self.depth("world/camera/depth_fused", &s.fused_depth, c.width, c.height)?;
        if let Some(u) = &s.update {
            self.update(u)?;
            rec.log("stats/regions_sent", &rerun::Scalars::single(u.regions.len() as f64)).map_err(rr)?;
        }
        let t = &s.report.timings;
        for (name, v) in [("priors_ms", t.priors_ms), ("depth_ms", t.depth_ms), ("fusion_ms", t.fusion_ms), ("meshing_ms", t.meshing_ms)] {
            rec.log(format!("timings/{name}"), &rerun::Scalars::single(v)).map_err(rr)?;
        }
        rec.log("stats/triangles", &rerun::Scalars::single(s.report.mesh_triangles as f64)).map_err(rr)?;
        Ok(())
    }

    fn finish(&mut self, _mesh: &Mesh, final_update: Option<&MeshUpdate>) -> Result<()> {
        if let Some(u) = final_update {
            // At the last view's time: the viewer's last frame shows the final mesh.
            self.rec.set_time_sequence("view", u.sequence as i64);
            self.update(u)?;
        }
        self.rec.flush_blocking().map_err(rr)?;
        if let Some((tmp, path)) = self.file.take() {
            self.rec.disconnect();
            std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))?;
        }
        Ok(())
    }
}

impl Drop for RerunSink {
    /// A recording that was never finished (the run failed) is removed.
    fn drop(&mut self) {
        if let Some((tmp, _)) = self.file.take() {
            self.rec.disconnect();
            let _ = std::fs::remove_file(tmp);
        }
    }
}

/// The viewer layout sent with every recording (so `rerun file.rrd` opens on it): the 3-D
/// view of the mesh regions and the current camera on the left; on the right the RGB prior,
/// the prior depth and the fused depth side by side above the per-stage timings.
pub fn layout() -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{Blueprint, Horizontal, Spatial2DView, Spatial3DView, TimeSeriesView, Vertical};
    let images = Horizontal::new([
        Spatial2DView::new("RGB prior").with_origin("/world/camera/rgb").into(),
        Spatial2DView::new("prior depth").with_origin("/world/camera/depth_prior").into(),
        Spatial2DView::new("fused depth").with_origin("/world/camera/depth_fused").into(),
    ]);
    let right = Vertical::new([images.into(), TimeSeriesView::new("stage timings (ms)").with_origin("/timings").into()]);
    Blueprint::new(Horizontal::new([Spatial3DView::new("mesh").with_origin("/world").into(), right.into()]).with_column_shares([3.0, 2.0]))
}

/// A `Mesh3D` of `m` with its vertex normals and 8-bit vertex colours where it has them.
pub(crate) fn mesh3d(m: &Mesh) -> rerun::Mesh3D {
    let mut a = rerun::Mesh3D::new(m.positions.iter().map(|p| p.to_array())).with_triangle_indices(m.triangles.iter().copied());
    if m.normals.len() == m.positions.len() {
        a = a.with_vertex_normals(m.normals.iter().map(|n| n.to_array()));
    }
    if !m.colors.is_empty() && m.colors.len() == m.positions.len() {
        a = a.with_vertex_colors(m.colors.iter().map(|c| {
            let [r, g, b] = c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8);
            rerun::Color::from_rgb(r, g, b)
        }));
    }
    a
}
