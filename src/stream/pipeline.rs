//! The staged streaming pipeline: source -> priors -> fusion + meshing -> sinks, each on
//! its own thread, joined by bounded crossbeam channels (backpressure: a slow stage makes
//! the ones before it wait; nothing is queued without bound and nothing is dropped).
//! View i+1 renders while view i fuses.

use super::session::{Reconstructor, SessionConfig, StepReport};
use super::{Input, ViewFrame};
use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::fusion::regions::RegionKey;
use crate::fusion::{DeltaKind, DeltaTolerance, DeltaTracker, Mesh, MeshDelta};
use crate::render::{RenderOutput, RenderSettings};
use crate::scene::GaussianScene;
use crate::transport::mcap_io::Recorder;
use crossbeam::channel::{Receiver, Sender, bounded};
use rayon::prelude::*;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// One integrated view, as the sinks see it.
pub struct Step {
    pub report: StepReport,
    pub camera: Camera,
    pub priors: RenderOutput,
    /// The depth that was fused (`H x W`, 0 = invalid).
    pub fused_depth: Vec<f32>,
    /// The whole partial mesh after this view (when a sink asked for it).
    pub mesh: Option<Arc<Mesh>>,
    /// The regions that changed with this view (when a sink asked for deltas).
    pub update: Option<Arc<MeshUpdate>>,
    /// The session's region of interest (meshed at full resolution; fixed for the session).
    pub region: super::RegionOfInterest,
}

/// A mesh delta with its regions welded: what sinks publish ([`crate::fusion::regions`]
/// defines regions and when they are sent).
#[derive(Debug, Clone)]
pub struct MeshUpdate {
    /// Consecutive from 0 within a run.
    pub update: u64,
    /// The view this update follows.
    pub sequence: u64,
    pub kind: DeltaKind,
    /// Regions to replace, sorted by key; an empty mesh removes the region.
    pub regions: Vec<(RegionKey, Arc<Mesh>)>,
}

impl MeshUpdate {
    /// Welds the delta's regions (in parallel).
    pub fn from_delta(d: &MeshDelta) -> Self {
        let regions = d.regions.par_iter().map(|r| (r.key, Arc::new(r.assemble()))).collect();
        MeshUpdate { update: d.update, sequence: d.sequence, kind: d.kind, regions }
    }
}

/// What a sink reads of the mesh after each view.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MeshNeed {
    /// Nothing (progress, reports).
    Nothing,
    /// The regions that changed ([`Step::update`]); the cheap path for anything live.
    Delta,
    /// The whole welded mesh ([`Step::mesh`]) after every view.
    Whole,
}

/// What the fusion stage hands to the sink stage: the mesh still as block meshes, welded
/// on the sink thread while the next view fuses.
struct FusedStep {
    report: StepReport,
    camera: Camera,
    priors: RenderOutput,
    fused_depth: Vec<f32>,
    snapshot: Option<crate::fusion::MeshSnapshot>,
    delta: Option<MeshDelta>,
    region: super::RegionOfInterest,
}

/// A consumer of steps (iceoryx2 mesh publisher, Rerun, MCAP mesh log, ...).
pub trait Sink {
    /// What `on_step` reads of the mesh.
    fn mesh_need(&self) -> MeshNeed;
    fn on_step(&mut self, step: &Step) -> Result<()>;
    /// Called once at the end of the stream, when at least one view was integrated, with
    /// the final mesh and (when some sink reads deltas) the final update: every region
    /// that still differs from what was sent ([`DeltaKind::Final`]; after it a client's
    /// mesh equals `mesh`).
    fn finish(&mut self, _mesh: &Mesh, _final_update: Option<&MeshUpdate>) -> Result<()> {
        Ok(())
    }
}

/// What the whole run did.
#[derive(Debug, Clone, Default)]
pub struct PipelineReport {
    pub views_integrated: u64,
    pub scenes: u64,
    /// `(sequence, reason)` of every view or scene that was not integrated.
    pub rejected: Vec<(u64, String)>,
    pub steps: Vec<StepReport>,
    /// Why the source stopped early (a damaged file, a lost connection), if it did.
    /// Everything before it was integrated and handed to the sinks.
    pub source_error: Option<String>,
    /// Why the session stopped taking views (the TSDF block budget), if it did. The views
    /// before it were integrated and the final mesh holds them; the run failed.
    pub session_error: Option<String>,
    /// Why the session log (`--record`) stopped being written, if it did (a full disk);
    /// the session itself went on.
    pub record_error: Option<String>,
}

/// Views a live session waits for before it chooses its region ([`PipelineConfig::region_views`]).
pub const REGION_VIEWS: usize = crate::transport::ipc::WINDOW as usize;
/// How long a held view waits for the next before the region is chosen without it.
pub const REGION_WAIT: std::time::Duration = std::time::Duration::from_secs(3);
// Views held at a publisher's end of stream are processed before `serve` stops waiting.
const _: () = assert!(REGION_WAIT.as_millis() < crate::transport::ipc::END_WAIT.as_millis());

/// Pipeline settings.
pub struct PipelineConfig {
    /// Fusion settings, or `None` to derive them from the first scene.
    pub session: Option<SessionConfig>,
    /// Applied to a derived configuration (CLI overrides).
    pub adjust: Box<dyn Fn(&mut SessionConfig) + Send>,
    /// How a derived configuration chooses its region of interest and background (from
    /// the first views: see [`SessionConfig::for_live_views`]).
    pub bounds: super::BoundsPolicy,
    pub render: RenderSettings,
    /// Where the priors stage renders (`--device`; the session's own device is in its
    /// configuration).
    pub device: crate::gpu::ComputeDevice,
    /// Views held while no scene has arrived (beyond that they are rejected).
    pub hold_views: usize,
    /// Views a derived configuration waits for before it chooses its region of interest
    /// ([`SessionConfig::for_live_views`]: where their axes converge, not what the first
    /// view happens to see behind the object); 1 decides at the first view. A view is
    /// held at most [`REGION_WAIT`] for the next: a slow or stalled source is decided
    /// with what came. The default, [`REGION_VIEWS`], equals the iceoryx2 publishers'
    /// credit window, so a live publisher never waits on views held here.
    pub region_views: usize,
    /// Write-ahead log of every received scene and view.
    pub record: Option<Recorder>,
    /// When a changed region goes out before the end; `None`: [`DeltaTolerance::for_voxel`]
    /// of the session's voxel size.
    pub delta_tolerance: Option<DeltaTolerance>,
    /// Overrides the tolerance's `resend_after` (views between two sends of a region).
    pub delta_resend_after: Option<u64>,
    /// Overrides the tolerance's `topology` (fraction of a region's triangles).
    pub delta_topology: Option<f32>,
    /// Counts views done (integrated or rejected, after every sink handled them): a live
    /// source reports it to its publisher for flow control.
    pub processed: Option<Arc<std::sync::atomic::AtomicU64>>,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig {
            session: None,
            adjust: Box::new(|_| {}),
            bounds: Default::default(),
            render: RenderSettings::default(),
            device: Default::default(),
            hold_views: 64,
            region_views: REGION_VIEWS,
            record: None,
            delta_tolerance: None,
            delta_resend_after: None,
            delta_topology: None,
            processed: None,
        }
    }
}

#[allow(clippy::large_enum_variant)] // a handful in flight (bounded channel)
enum Fused {
    Scene(Arc<GaussianScene>),
    /// A view with its priors, and the milliseconds spent rendering them (0 if it came with priors).
    View(ViewFrame, f64),
    Rejected(u64, String),
}

/// Runs `source` (which sends inputs until its stream ends or `stop` is set) through the
/// pipeline into `sinks`. Returns the final mesh and the report. Rejected inputs are
/// counted, logged with their sequence number and reason, and never stop the session; a
/// source that fails ends the stream and is reported in `source_error`. `Err` means the
/// session itself failed (a sink, the block budget, a panicked stage).
pub fn run(
    source: impl FnOnce(Sender<Input>, &AtomicBool) -> Result<()> + Send,
    config: PipelineConfig,
    sinks: &mut [Box<dyn Sink + '_>],
    stop: &AtomicBool,
) -> Result<(Mesh, PipelineReport)> {
    let (tx_in, rx_in) = bounded::<Input>(4);
    let (tx_fuse, rx_fuse) = bounded::<Fused>(2);
    let (tx_out, rx_out) = bounded::<std::result::Result<FusedStep, (u64, String)>>(2);
    let want_mesh = sinks.iter().any(|s| s.mesh_need() == MeshNeed::Whole);
    let want_delta = sinks.iter().any(|s| s.mesh_need() == MeshNeed::Delta);
    let PipelineConfig {
        session,
        adjust,
        bounds,
        render: rs,
        device,
        hold_views,
        region_views,
        record,
        delta_tolerance,
        delta_resend_after,
        delta_topology,
        processed,
    } = config;
    // The renderer is opened here, so a missing GPU fails the run before any thread starts.
    let renderer = crate::gpu::SceneRenderer::new(device)?;
    let done = |n: &Option<Arc<std::sync::atomic::AtomicU64>>| {
        if let Some(c) = n {
            c.fetch_add(1, Ordering::SeqCst);
        }
    };
    let wants = Wants { mesh: want_mesh, delta: want_delta.then_some((delta_tolerance, delta_resend_after, delta_topology)) };
    std::thread::scope(|sc| {
        let src = sc.spawn(move || source(tx_in, stop));
        let pri = sc.spawn(move || priors_stage(rx_in, tx_fuse, renderer, rs, hold_views, record));
        let fus = sc.spawn(move || fusion_stage(rx_fuse, tx_out, FusionSetup { config: session, adjust, bounds, region_views }, wants));
        // Sinks on this thread.
        let mut report = PipelineReport::default();
        let mut sink_err = None;
        for item in rx_out.iter() {
            match item {
                Ok(f) => {
                    let mesh = f.snapshot.map(|s| Arc::new(s.assemble()));
                    let update = f.delta.as_ref().map(|d| Arc::new(MeshUpdate::from_delta(d)));
                    let step = Step { report: f.report, camera: f.camera, priors: f.priors, fused_depth: f.fused_depth, mesh, update, region: f.region };
                    report.views_integrated += 1;
                    for s in sinks.iter_mut() {
                        if let Err(e) = s.on_step(&step) {
                            tracing::error!("sink failed at view {}: {e}", step.report.sequence);
                            sink_err.get_or_insert(e);
                        }
                    }
                    report.steps.push(step.report);
                    done(&processed);
                }
                Err((seq, reason)) => {
                    tracing::warn!("rejected input {seq}: {reason}");
                    report.rejected.push((seq, reason));
                    done(&processed);
                }
            }
        }
        let src_res = src.join().map_err(|_| Error::StagePanicked("source"))?;
        let (scenes, record_error) = pri.join().map_err(|_| Error::StagePanicked("priors"))??;
        report.record_error = record_error;
        let (session, tracker, fatal) = fus.join().map_err(|_| Error::StagePanicked("fusion"))??;
        report.scenes = scenes;
        if let Some(e) = fatal {
            tracing::error!("session stopped: {e}");
            report.session_error = Some(e.to_string());
        }
        let last_seq = report.steps.last().map(|s| s.sequence).unwrap_or(0);
        let final_update = match (&session, tracker) {
            (Some(s), Some(mut t)) => Some(MeshUpdate::from_delta(&t.flush(s.mesher(), last_seq))),
            _ => None,
        };
        let mesh = session.map(|s| s.mesh()).unwrap_or_default();
        // A run that integrated nothing has nothing to finish: sinks that write files
        // (the Rerun file) then leave an existing output untouched.
        if report.views_integrated > 0 {
            for s in sinks.iter_mut() {
                s.finish(&mesh, final_update.as_ref())?;
            }
        }
        if let Some(e) = sink_err {
            return Err(e);
        }
        // A source error (e.g. a damaged file) is reported after everything before it was
        // integrated and the final mesh was handed to the sinks.
        if let Err(e) = src_res {
            tracing::error!("source stopped: {e}");
            report.source_error = Some(e.to_string());
        }
        Ok((mesh, report))
    })
}

/// The priors stage: records every input (when asked), holds views until a scene, renders
/// priors. Returns the scenes seen and the recording's failure, if it failed: a failed
/// recording (a full disk) stops recording, never the session.
fn priors_stage(
    rx: Receiver<Input>,
    tx: Sender<Fused>,
    mut renderer: crate::gpu::SceneRenderer,
    rs: RenderSettings,
    hold: usize,
    mut record: Option<Recorder>,
) -> Result<(u64, Option<String>)> {
    let mut record_error: Option<String> = None;
    let mut log = |record: &mut Option<Recorder>, f: &mut dyn FnMut(&mut Recorder) -> Result<()>| {
        if let Some(r) = record.as_mut()
            && let Err(e) = f(r)
        {
            tracing::error!("recording stopped: {e}");
            record_error.get_or_insert(e.to_string());
            *record = None;
        }
    };
    let mut scene: Option<Arc<GaussianScene>> = None;
    let mut held: Vec<ViewFrame> = vec![];
    let mut scenes = 0;
    let t0 = std::time::Instant::now();
    let now = || t0.elapsed().as_nanos() as u64;
    let process = |v: ViewFrame, renderer: &mut crate::gpu::SceneRenderer, tx: &Sender<Fused>| -> bool {
        let mut v = v;
        let t = std::time::Instant::now();
        if v.priors.is_none() {
            match renderer.render(&v.camera, &rs) {
                Ok(Some(p)) => v.priors = Some(p),
                Ok(None) => return tx.send(Fused::Rejected(v.sequence, "no scene to render its priors from".into())).is_ok(),
                Err(e) => return tx.send(Fused::Rejected(v.sequence, format!("rendering its priors: {e}"))).is_ok(),
            }
        }
        tx.send(Fused::View(v, t.elapsed().as_secs_f64() * 1e3)).is_ok()
    };
    for input in rx.iter() {
        match input {
            Input::Scene { scene: s, sequence } => {
                log(&mut record, &mut |r| r.write_scene(&s, sequence, now()));
                scenes += 1;
                let s = Arc::new(s);
                scene = Some(s.clone());
                renderer.set_scene(s.clone());
                if tx.send(Fused::Scene(s)).is_err() {
                    break;
                }
                for v in held.drain(..) {
                    if !process(v, &mut renderer, &tx) {
                        break;
                    }
                }
            }
            Input::View(v) => {
                log(&mut record, &mut |r| r.write_view(&v, now()));
                if scene.is_none() && v.priors.is_none() {
                    if held.len() < hold {
                        tracing::info!("view {} arrived before any scene: held until the scene arrives", v.sequence);
                        held.push(v);
                    } else {
                        let _ = tx.send(Fused::Rejected(v.sequence, format!("no scene received yet and {hold} views already held: publish the scene first")));
                    }
                    continue;
                }
                if !process(v, &mut renderer, &tx) {
                    break;
                }
            }
            Input::Rejected { sequence, reason } => {
                let _ = tx.send(Fused::Rejected(sequence, reason));
            }
        }
    }
    for v in held {
        let _ = tx.send(Fused::Rejected(v.sequence, "the stream ended before any scene arrived".into()));
    }
    if let Some(r) = record
        && let Err(e) = r.finish()
    {
        record_error.get_or_insert(e.to_string());
    }
    Ok((scenes, record_error))
}

/// The session, its delta tracker (when sinks read deltas), and the error that made it
/// stop taking views (the block budget), if any.
type FusionOutcome = (Option<Reconstructor>, Option<DeltaTracker>, Option<Error>);

/// What the sinks read of the mesh: the whole mesh, and deltas (with their tolerance,
/// `None` inside: derived from the voxel size).
#[derive(Clone, Copy)]
struct Wants {
    mesh: bool,
    delta: Option<(Option<DeltaTolerance>, Option<u64>, Option<f32>)>,
}

impl Wants {
    /// The delta tracker for a session of `c` (when some sink reads deltas): the
    /// tolerance given, or the one of its voxel size (which then follows the voxel through a regrid).
    fn new_tracker(&self, c: &SessionConfig) -> Option<DeltaTracker> {
        self.delta.map(|(given, k, topology)| {
            let mut t = given.unwrap_or_else(|| DeltaTolerance::for_voxel(c.tsdf.voxel_size));
            if let Some(k) = k {
                t.resend_after = k.max(1);
            }
            if let Some(f) = topology {
                t.topology = f;
            }
            match given {
                Some(_) => DeltaTracker::new(t),
                None => DeltaTracker::new(t).following_voxel(c.tsdf.voxel_size),
            }
        })
    }
}

/// How the fusion stage gets its session: a configuration given up front, or one derived
/// from the first views (`bounds`, then `adjust`), chosen once `region_views` are held.
struct FusionSetup {
    config: Option<SessionConfig>,
    adjust: Box<dyn Fn(&mut SessionConfig) + Send>,
    bounds: super::BoundsPolicy,
    region_views: usize,
}

/// The fusion stage's state between inputs.
struct FusionState {
    setup: FusionSetup,
    wants: Wants,
    session: Option<Reconstructor>,
    tracker: Option<DeltaTracker>,
    /// The newest scene (the volume is made at the first views, which say where to look).
    scene: Option<Arc<GaussianScene>>,
    /// Views that arrived before the session exists, in order.
    held: Vec<(ViewFrame, f64)>,
    /// The error that ended the session (the block budget), if one did.
    failed: Option<Error>,
}

impl FusionState {
    /// Whether the session still waits for views to choose its region.
    fn waiting(&self) -> bool {
        self.session.is_none() && !self.held.is_empty()
    }

    /// Whether the views held are enough to make the session (a given configuration
    /// needs one).
    fn enough_held(&self) -> bool {
        let wanted = if self.setup.config.is_some() { 1 } else { self.setup.region_views.max(1) };
        self.session.is_some() || self.held.len() >= wanted
    }

    /// Makes the session if there is none (from the held views, when the configuration
    /// is derived) and integrates the held views in order. `Ok(false)`: stop (the
    /// consumer is gone, or the session failed: `failed` says why); `Err`: the session
    /// could not be made.
    fn start(&mut self, tx: &Sender<std::result::Result<FusedStep, (u64, String)>>) -> Result<bool> {
        if self.held.is_empty() {
            return Ok(true);
        }
        if self.session.is_none() {
            let c = match self.setup.config.take() {
                Some(c) => c,
                None => {
                    let views: Vec<(&Camera, Option<&RenderOutput>)> = self.held.iter().map(|(v, _)| (&v.camera, v.priors.as_ref())).collect();
                    let mut c = SessionConfig::for_live_views(self.scene.as_deref(), &views, &self.setup.bounds).expect("views are held");
                    (self.setup.adjust)(&mut c);
                    c
                }
            };
            c.validate()?;
            tracing::info!("{}", super::describe_settings(&c));
            self.tracker = self.wants.new_tracker(&c);
            let mut sess = Reconstructor::new(c)?;
            if let Some(s) = self.scene.as_ref()
                && matches!(sess.config().depth, crate::depth::DepthMode::Model(_))
            {
                sess.set_scene((**s).clone());
            }
            self.session = Some(sess);
        }
        let sess = self.session.as_mut().expect("made above");
        for (v, render_ms) in self.held.drain(..) {
            match push(sess, self.tracker.as_mut(), v, render_ms, tx, self.wants.mesh) {
                Ok(true) => {}
                Ok(false) => return Ok(false),
                Err(e) => {
                    self.failed = Some(e);
                    return Ok(false);
                }
            }
        }
        Ok(true)
    }

    /// A new scene: the views held from before it are integrated first, as they came;
    /// then a `Reset` session clears its volume, and a network session takes the scene.
    fn on_scene(&mut self, s: Arc<GaussianScene>, tx: &Sender<std::result::Result<FusedStep, (u64, String)>>) -> Result<bool> {
        if !self.start(tx)? {
            return Ok(false);
        }
        if let Some(sess) = self.session.as_mut() {
            if sess.config().scene_update == super::SceneUpdate::Reset && sess.views() > 0 {
                sess.reset_volume()?;
                // Every published region must be compared (and removed if empty).
                if let Some(t) = self.tracker.as_mut() {
                    t.invalidate_all();
                }
            }
            // The priors stage renders from the scene; the network also needs it (its
            // 3-D tokens), so only then does the session keep a copy.
            if matches!(sess.config().depth, crate::depth::DepthMode::Model(_)) {
                sess.set_scene((*s).clone());
            }
        }
        self.scene = Some(s);
        Ok(true)
    }

    fn outcome(self) -> FusionOutcome {
        (self.session, self.tracker, self.failed)
    }
}

fn fusion_stage(rx: Receiver<Fused>, tx: Sender<std::result::Result<FusedStep, (u64, String)>>, setup: FusionSetup, wants: Wants) -> Result<FusionOutcome> {
    let mut st = FusionState { setup, wants, session: None, tracker: None, scene: None, held: Vec::new(), failed: None };
    loop {
        let item = if st.waiting() {
            match rx.recv_timeout(REGION_WAIT) {
                Ok(item) => Some(item),
                Err(crossbeam::channel::RecvTimeoutError::Timeout) => None,
                Err(crossbeam::channel::RecvTimeoutError::Disconnected) => break,
            }
        } else {
            match rx.recv() {
                Ok(item) => Some(item),
                Err(_) => break,
            }
        };
        let go_on = match item {
            // The source paused with views held: the region is chosen from what came.
            None => st.start(&tx)?,
            Some(Fused::Scene(s)) => st.on_scene(s, &tx)?,
            Some(Fused::View(v, render_ms)) => {
                st.held.push((v, render_ms));
                !st.enough_held() || st.start(&tx)?
            }
            Some(Fused::Rejected(seq, r)) => {
                let _ = tx.send(Err((seq, r)));
                true
            }
        };
        if !go_on {
            return Ok(st.outcome());
        }
    }
    // The stream ended with views still held (fewer than the region waits for).
    st.start(&tx)?;
    Ok(st.outcome())
}

/// Integrates one view and hands the step on. `Ok(false)` when the consumer is gone;
/// `Err` for an error that ends the session (the block budget: every later view would
/// need more blocks too); any other failure rejects just this view.
fn push(
    sess: &mut Reconstructor,
    tracker: Option<&mut DeltaTracker>,
    v: ViewFrame,
    render_ms: f64,
    tx: &Sender<std::result::Result<FusedStep, (u64, String)>>,
    want_mesh: bool,
) -> Result<bool> {
    let camera = v.camera.clone();
    let seq = v.sequence;
    let priors = v.priors.clone().expect("priors stage fills priors");
    match sess.push_view(v) {
        Ok(mut report) => {
            // The priors were rendered by the priors stage, not inside push_view.
            report.timings.priors_ms += render_ms;
            let fused_depth = sess.last_fused_depth().to_vec();
            let snapshot = want_mesh.then(|| sess.mesher().snapshot());
            let delta = tracker.map(|t| match sess.remeshed() {
                super::Remeshed::Blocks(b) => t.update(sess.mesher(), b, seq),
                super::Remeshed::All => t.update_all(sess.mesher(), seq),
                super::Remeshed::Regridded => t.update_regridded(sess.mesher(), seq, sess.config().tsdf.voxel_size),
            });
            let region = sess.config().roi.clone();
            Ok(tx.send(Ok(FusedStep { report, camera, priors, fused_depth, snapshot, delta, region })).is_ok())
        }
        Err(e @ Error::BlockBudget { .. }) => Err(e),
        Err(e) => Ok(tx.send(Err((seq, e.to_string()))).is_ok()),
    }
}

/// A shared stop flag set by Ctrl-C (SIGINT/SIGTERM): sources end their stream, the
/// pipeline flushes and the final mesh is written.
pub fn install_ctrlc() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    let _ = ctrlc::set_handler(move || {
        if s.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!("\nstopping: finishing the views in flight and writing the mesh (Ctrl-C again to abort)");
    });
    stop
}
