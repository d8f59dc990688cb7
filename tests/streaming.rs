//! Streaming end to end: MCAP record/replay, the staged pipeline, damaged recordings,
//! Rerun output, iceoryx2 (in-process, across processes, and from the Python example).

use anygs2mesh::camera::{Camera, OrbitSpec, orbit_cameras};
use anygs2mesh::fusion::{IncrementalMesher, Mesh, read_mesh};
use anygs2mesh::render::{RenderSettings, render};
use anygs2mesh::scene::GaussianScene;
use anygs2mesh::stream::pipeline::{self, PipelineConfig, PipelineReport, Sink};
use anygs2mesh::stream::{Input, Reconstructor, SessionConfig, ViewFrame};
use anygs2mesh::transport::ipc::{self, FrameHeader, TrainerPublisher};
use anygs2mesh::transport::mcap_io::{Recorder, replay};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::AtomicBool;

/// The checkout under test, as cargo sets it when it runs the test (the compiled-in `env!`
/// value can name an old checkout: cargo does not rebuild an unchanged test that moved).
fn repo_dir() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
}

fn scene() -> GaussianScene {
    anygs2mesh::synth::sample_scene().splats(&anygs2mesh::synth::SplatParams { count: 12_000, ..Default::default() })
}

/// The settings a streaming session derives when `cams` are its views (the region of
/// interest from the first `pipeline::REGION_VIEWS` of them and their priors, as
/// `SessionConfig::for_live_views` chooses it), for batch sessions that must equal a stream.
fn live_config(s: &GaussianScene, cams: &[Camera]) -> SessionConfig {
    let first = &cams[..cams.len().min(pipeline::REGION_VIEWS)];
    let priors: Vec<_> = first.iter().map(|c| render(s, c, &RenderSettings::default())).collect();
    let views: Vec<_> = first.iter().zip(&priors).map(|(c, p)| (c, Some(p))).collect();
    SessionConfig::for_live_views(Some(s), &views, &Default::default()).unwrap()
}

/// The settings a stream derived from its first view alone (`region_views` 1).
fn first_view_config(s: &GaussianScene, first: &Camera) -> SessionConfig {
    let priors = render(s, first, &RenderSettings::default());
    SessionConfig::for_first_view(Some(s), first, Some(&priors), &Default::default())
}

fn cams(s: &GaussianScene, n: usize) -> Vec<Camera> {
    let (lo, hi) = s.robust_bounds(0.005);
    orbit_cameras(lo, hi, &OrbitSpec { count: n, width: 96, height: 80, ..Default::default() })
}

fn record(path: &Path, s: &GaussianScene, cams: &[Camera], priors: bool) {
    let mut r = Recorder::create(path).unwrap();
    r.write_scene(s, 0, 0).unwrap();
    for (i, c) in cams.iter().enumerate() {
        let p = priors.then(|| render(s, c, &RenderSettings::default()));
        r.write_view(&ViewFrame { sequence: i as u64, camera: c.clone(), priors: p }, (i as u64 + 1) * 1000).unwrap();
    }
    r.finish().unwrap();
}

fn run_replay(path: &Path) -> (Mesh, PipelineReport, anygs2mesh::Result<()>) {
    let stop = AtomicBool::new(false);
    let p = path.to_path_buf();
    let mut sinks: Vec<Box<dyn Sink>> = vec![];
    let mut outcome = Ok(());
    let res = pipeline::run(
        move |tx, _| {
            let st = replay(&p, |i| tx.send(i).is_ok())?;
            match st.damaged {
                Some(d) => Err(anygs2mesh::Error::Config(d)),
                None => Ok(()),
            }
        },
        PipelineConfig::default(),
        &mut sinks,
        &stop,
    );
    let (mesh, report) = match res {
        Ok(r) => r,
        Err(e) => {
            outcome = Err(e);
            (Mesh::default(), PipelineReport::default())
        }
    };
    (mesh, report, outcome)
}

/// Runs the scene and one view per camera (internal renderer) through the pipeline into `sinks`.
fn run_views(s: &GaussianScene, cams: Vec<Camera>, sinks: &mut [Box<dyn Sink + '_>]) -> (Mesh, PipelineReport) {
    let stop = AtomicBool::new(false);
    pipeline::run(anygs2mesh::stream::sources::render_views(s.clone(), cams), PipelineConfig::default(), sinks, &stop).unwrap()
}

#[test]
fn the_session_log_keeps_each_scenes_sequence() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("session.mcap");
    let s = scene();
    let cs = cams(&s, 2);
    let stop = AtomicBool::new(false);
    let (sc, sc2) = (s.clone(), s.clone());
    let config = PipelineConfig { record: Some(Recorder::create(&log).unwrap()), ..Default::default() };
    let (_, report) = pipeline::run(
        move |tx, _| {
            // A trainer numbers its scenes by iteration.
            tx.send(Input::Scene { scene: sc, sequence: 1500 }).ok();
            tx.send(Input::View(ViewFrame { sequence: 0, camera: cs[0].clone(), priors: None })).ok();
            tx.send(Input::Scene { scene: sc2, sequence: 3000 }).ok();
            tx.send(Input::View(ViewFrame { sequence: 1, camera: cs[1].clone(), priors: None })).ok();
            Ok(())
        },
        config,
        &mut [],
        &stop,
    )
    .unwrap();
    assert_eq!(report.views_integrated, 2);
    let mut sequences = vec![];
    replay(&log, |i| {
        if let Input::Scene { sequence, .. } = i {
            sequences.push(sequence);
        }
        true
    })
    .unwrap();
    assert_eq!(sequences, vec![1500, 3000]);
}

#[test]
fn mcap_round_trip_preserves_scene_cameras_and_priors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("r.mcap");
    let s = scene();
    let cs = cams(&s, 5);
    record(&p, &s, &cs, true);
    let mut got = vec![];
    let st = replay(&p, |i| {
        got.push(i);
        true
    })
    .unwrap();
    assert_eq!((st.scenes, st.views, st.rejected, st.damaged.is_none()), (1, 5, 0, true));
    let Input::Scene { scene: s2, .. } = &got[0] else { panic!("scene first") };
    assert_eq!(s2.means, s.means);
    assert_eq!(s2.sh, s.sh);
    for (k, c) in cs.iter().enumerate() {
        let Input::View(v) = &got[k + 1] else { panic!("view") };
        assert_eq!(v.sequence, k as u64);
        assert!(v.camera.rotation.abs_diff_eq(c.rotation, 1e-5) && v.camera.translation.abs_diff_eq(c.translation, 1e-5));
        assert_eq!((v.camera.fx, v.camera.cx, v.camera.width), (c.fx, c.cx, c.width));
        let want = render(&s, c, &RenderSettings::default());
        let pr = v.priors.as_ref().unwrap();
        assert_eq!(pr.depth_median, want.masked_depth(anygs2mesh::render::DepthChoice::Median));
        assert_eq!(pr.rgb.iter().map(|v| (v * 255.0).round() as u8).collect::<Vec<_>>(), want.rgb_u8());
    }
}

#[test]
fn replay_is_deterministic_and_equals_the_batch_session() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("r.mcap");
    let s = scene();
    let cs = cams(&s, 8);
    record(&p, &s, &cs, false);
    let (m1, r1, o1) = run_replay(&p);
    let (m2, _, _) = run_replay(&p);
    o1.unwrap();
    assert_eq!(r1.views_integrated, 8);
    assert!(m1.triangles.len() > 1000);
    assert!(m1 == m2, "two replays of one recording differ");
    // Batch: the same inputs (as recorded: poses pass through quaternions) pushed through
    // one session on this thread.
    let mut inputs = vec![];
    replay(&p, |i| {
        inputs.push(i);
        true
    })
    .unwrap();
    let Input::Scene { scene: s, .. } = inputs.remove(0) else { panic!() };
    assert_eq!(cs.len(), inputs.len());
    let recorded: Vec<Camera> = inputs.iter().map(|i| if let Input::View(v) = i { v.camera.clone() } else { panic!() }).collect();
    let mut sess = Reconstructor::new(live_config(&s, &recorded)).unwrap();
    sess.set_scene(s.clone());
    for i in inputs {
        let Input::View(v) = i else { panic!() };
        sess.push_view(v).unwrap();
    }
    assert!(sess.mesh() == m1, "streaming through the pipeline differs from batch");
    // And the incremental mesh equals a full re-mesh of the final volume.
    let settings = sess.config().mesh;
    let full = IncrementalMesher::full(sess.tsdf().unwrap(), &settings);
    assert_eq!(full.canonical_triangles(), sess.mesher().canonical_triangles());
}

#[test]
fn a_whole_recording_chooses_its_region_from_all_its_cameras() {
    // `replay --bounds-from cameras` and `demo`: the region `mesh` would choose for the
    // recorded scene and cameras (poses pass through quaternions: equal to rounding),
    // where a live stream decides from its first views (compared here with the first alone).
    use anygs2mesh::stream::{BoundsFrom, BoundsPolicy, RegionOfInterest, roi::RoiSource, sources::recording_config};
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("r.mcap");
    let s = scene();
    let cs = cams(&s, 8);
    record(&p, &s, &cs, false);
    let policy = BoundsPolicy { from: BoundsFrom::Cameras, given: None, background: Default::default() };
    let c = recording_config(&p, &policy, &RenderSettings::default()).expect("a scene and cameras");
    let want = RegionOfInterest::choose(&s, &cs, &policy, &RenderSettings::default());
    assert!(matches!(c.roi.source, RoiSource::Cameras { cameras: 8, .. }), "{:?}", c.roi.source);
    assert!((c.roi.lo - want.lo).abs().max_element() < 1e-3 && (c.roi.hi - want.hi).abs().max_element() < 1e-3, "{:?} vs {:?}", c.roi, want);
    let first = first_view_config(&s, &cs[0]);
    assert!((first.roi.extent() - c.roi.extent()).abs() > 1e-3, "the first view's region is the same: the test shows nothing");
    // Without a scene there is nothing to choose from: the replay decides from its first view.
    let bare = dir.path().join("bare.mcap");
    let mut r = Recorder::create(&bare).unwrap();
    for (i, c) in cs.iter().enumerate() {
        r.write_view(&ViewFrame { sequence: i as u64, camera: c.clone(), priors: Some(render(&s, c, &RenderSettings::default())) }, (i as u64 + 1) * 1000)
            .unwrap();
    }
    r.finish().unwrap();
    assert!(recording_config(&bare, &policy, &RenderSettings::default()).is_none());
    assert!(recording_config(&dir.path().join("missing.mcap"), &policy, &RenderSettings::default()).is_none());
}

#[test]
fn a_live_stream_holds_its_first_views_to_choose_its_region() {
    // The stream holds its first views and takes the region where their axes meet, as a
    // batch of cameras chooses it (`src/stream/roi.rs` tests that this keeps a room's wall
    // out, where the first view's region spans it); with `region_views` 1 the first view
    // decides, as before.
    use anygs2mesh::stream::roi::RoiSource;
    let s = scene();
    let (lo, hi) = s.robust_bounds(0.005);
    let (centre, extent) = ((lo + hi) * 0.5, (hi - lo).max_element());
    let cs = cams(&s, 8);
    type Regions = std::sync::Mutex<Vec<anygs2mesh::stream::RegionOfInterest>>;
    struct Seen<'a>(&'a Regions);
    impl Sink for Seen<'_> {
        fn mesh_need(&self) -> pipeline::MeshNeed {
            pipeline::MeshNeed::Nothing
        }
        fn on_step(&mut self, st: &pipeline::Step) -> anygs2mesh::Result<()> {
            self.0.lock().unwrap().push(st.region.clone());
            Ok(())
        }
    }
    let run = |region_views: usize| {
        let seen = Regions::default();
        let config =
            PipelineConfig { region_views, adjust: Box::new(|c| c.depth = anygs2mesh::depth::DepthMode::Consistent(Default::default())), ..Default::default() };
        let stop = AtomicBool::new(false);
        let mut sinks: Vec<Box<dyn Sink + '_>> = vec![Box::new(Seen(&seen))];
        let (_, report) = pipeline::run(anygs2mesh::stream::sources::render_views(s.clone(), cs.clone()), config, &mut sinks, &stop).unwrap();
        drop(sinks);
        assert_eq!(report.views_integrated, 8);
        seen.into_inner().unwrap()
    };
    let held = run(pipeline::REGION_VIEWS);
    let r = &held[0];
    eprintln!("{}", r.describe());
    assert!(matches!(r.source, RoiSource::Cameras { cameras: pipeline::REGION_VIEWS, .. }), "{:?}", r.source);
    assert!(r.lo.cmple(centre).all() && r.hi.cmpge(centre).all(), "the object's centre is inside {r:?}");
    assert!(r.extent() < 1.5 * extent, "extent {} vs object {extent}", r.extent());
    assert!(held.iter().all(|h| h == r), "a region from converging views stays fixed");
    // The same region a session over the first views' cameras chooses (what the batch
    // comparisons of the other tests build on).
    assert_eq!(live_config(&s, &cs).roi, *r);
    let first = run(1);
    eprintln!("{}", first[0].describe());
    assert!(matches!(first[0].source, RoiSource::FirstView { .. }), "{:?}", first[0].source);
    assert_eq!(first[0], first_view_config(&s, &cs[0]).roi);
}

#[test]
fn a_paused_source_gets_its_held_views_integrated_without_more_views() {
    // A publisher with a credit window smaller than `region_views` (or a slow trainer)
    // sends two views and waits for them to be processed: the session is made from the
    // two after `REGION_WAIT`, not when more views (or the end) come.
    let s = scene();
    let cs = cams(&s, 3);
    let started = std::sync::Arc::new(AtomicBool::new(false));
    struct Started(std::sync::Arc<AtomicBool>);
    impl Sink for Started {
        fn mesh_need(&self) -> pipeline::MeshNeed {
            pipeline::MeshNeed::Nothing
        }
        fn on_step(&mut self, _: &pipeline::Step) -> anygs2mesh::Result<()> {
            self.0.store(true, std::sync::atomic::Ordering::SeqCst);
            Ok(())
        }
    }
    let flag = started.clone();
    let waited = std::sync::Arc::new(std::sync::Mutex::new(None));
    let w = waited.clone();
    let stop = AtomicBool::new(false);
    let config = PipelineConfig { adjust: Box::new(|c| c.depth = anygs2mesh::depth::DepthMode::Consistent(Default::default())), ..Default::default() };
    let mut sinks: Vec<Box<dyn Sink>> = vec![Box::new(Started(started.clone()))];
    let (_, report) = pipeline::run(
        move |tx, _| {
            tx.send(Input::Scene { scene: s, sequence: 0 }).ok();
            for (i, c) in cs[..2].iter().enumerate() {
                tx.send(Input::View(ViewFrame { sequence: i as u64, camera: c.clone(), priors: None })).ok();
            }
            let t = std::time::Instant::now();
            while !flag.load(std::sync::atomic::Ordering::SeqCst) && t.elapsed().as_secs_f64() < 20.0 {
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
            *w.lock().unwrap() = Some(t.elapsed());
            tx.send(Input::View(ViewFrame { sequence: 2, camera: cs[2].clone(), priors: None })).ok();
            Ok(())
        },
        config,
        &mut sinks,
        &stop,
    )
    .unwrap();
    let waited = waited.lock().unwrap().expect("the source ran");
    assert!(started.load(std::sync::atomic::Ordering::SeqCst));
    assert!(waited < pipeline::REGION_WAIT + std::time::Duration::from_secs(5), "the held views waited {waited:?} for more views");
    assert!(waited >= pipeline::REGION_WAIT.mul_f64(0.9), "decided after {waited:?}, before the wait");
    assert_eq!(report.views_integrated, 3);
}

#[test]
fn damaged_recordings_keep_the_views_before_the_damage() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("r.mcap");
    // A small scene, so that the views (not the scene) make up most of the file.
    let s = anygs2mesh::synth::sample_scene().splats(&anygs2mesh::synth::SplatParams { count: 1500, ..Default::default() });
    record(&p, &s, &cams(&s, 10), true);
    let bytes = std::fs::read(&p).unwrap();
    // Truncated at 70 %.
    let t = dir.path().join("trunc.mcap");
    std::fs::write(&t, &bytes[..bytes.len() * 7 / 10]).unwrap();
    let mut views = 0;
    let st = replay(&t, |i| {
        views += matches!(i, Input::View(_)) as usize;
        true
    })
    .unwrap();
    let d = st.damaged.expect("truncation is reported");
    assert!(d.contains("trunc.mcap") && d.contains("views delivered"), "{d}");
    assert!((3..10).contains(&views), "{views} views before the cut");
    let (mesh, report, outcome) = run_replay(&t);
    outcome.unwrap();
    assert!(report.source_error.as_deref().is_some_and(|e| e.contains("trunc.mcap")), "the damage is reported: {:?}", report.source_error);
    assert_eq!(report.views_integrated as usize, views, "every view before the damage is integrated");
    assert!(!mesh.triangles.is_empty());
    // The command writes that mesh and still fails with the reason.
    let out = dir.path().join("t.ply");
    // (`--depth consistent`, as `run_replay`'s session: the same depth on both sides.)
    let o = Command::new(bin()).args(["replay", t.to_str().unwrap(), "--depth", "consistent", "-o", out.to_str().unwrap()]).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("stopped early"), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(read_mesh(&out).unwrap().triangles.len(), mesh.triangles.len());
    // Corrupted in the middle: an error or rejected views, never a panic.
    let mut c = bytes.clone();
    let mid = c.len() / 2;
    for b in &mut c[mid..mid + 64] {
        *b ^= 0x5a;
    }
    let cp = dir.path().join("corrupt.mcap");
    std::fs::write(&cp, &c).unwrap();
    let mut n = 0;
    let st = replay(&cp, |i| {
        n += matches!(i, Input::View(_)) as usize;
        true
    })
    .unwrap();
    assert!(st.damaged.is_some() || st.rejected > 0, "{st:?}");
    // Damage in one chunk loses that view only: the views after it still arrive.
    assert!(n >= 8, "{n} of 10 views delivered: {st:?}");
    // Not an MCAP file at all.
    let bad = dir.path().join("bad.mcap");
    std::fs::write(&bad, b"hello").unwrap();
    let e = replay(&bad, |_| true).unwrap_err().to_string();
    assert!(e.contains("bad.mcap"), "{e}");
}

/// The mesh regions of a Rerun file as the viewer shows them at the end (each region
/// entity's last row: a mesh, or a `Clear`), and the rows per entity.
fn rrd_regions(rrd: &Path) -> (anygs2mesh::fusion::regions::RegionMeshes, std::collections::BTreeMap<String, usize>) {
    use rerun::external::re_log_encoding::DecoderApp;
    use rerun::log::{Chunk, LogMsg};
    let mut rows = std::collections::BTreeMap::<String, usize>::new();
    let mut last = std::collections::BTreeMap::<String, Option<Mesh>>::new();
    let pos = rerun::Mesh3D::descriptor_vertex_positions().component;
    let idx = rerun::Mesh3D::descriptor_triangle_indices().component;
    for msg in DecoderApp::decode_lazy(std::io::BufReader::new(std::fs::File::open(rrd).unwrap())) {
        if let LogMsg::ArrowMsg(_, m) = msg.unwrap() {
            let c = Chunk::from_arrow_msg(&m).unwrap();
            let e = c.entity_path().to_string();
            *rows.entry(e.clone()).or_default() += c.num_rows();
            if !e.starts_with("/world/mesh/") {
                continue;
            }
            let cleared = c.component_descriptors().any(|d| d.archetype.as_ref().is_some_and(|a| a.as_str().contains("Clear")));
            if cleared {
                last.insert(e.clone(), None);
                continue;
            }
            let ps: Vec<Vec<[f32; 3]>> = c.iter_slices::<[f32; 3]>(pos).map(|s| s.to_vec()).collect();
            let ts: Vec<Vec<[u32; 3]>> = c.iter_slices::<[u32; 3]>(idx).map(|s| s.to_vec()).collect();
            if let (Some(p), Some(t)) = (ps.last(), ts.last()) {
                let m = Mesh { positions: p.iter().map(|&a| glam::Vec3::from_array(a)).collect(), triangles: t.clone(), ..Default::default() };
                last.insert(e.clone(), Some(m));
            }
        }
    }
    let mut out = anygs2mesh::fusion::regions::RegionMeshes::default();
    for (e, m) in last {
        let n: Vec<i32> = e.trim_start_matches("/world/mesh/").split('_').map(|x| x.parse().unwrap()).collect();
        if let Some(m) = m {
            out.apply(anygs2mesh::fusion::RegionKey([n[0], n[1], n[2]]), m);
        }
    }
    (out, rows)
}

#[test]
fn rrd_holds_mesh_regions_that_rebuild_the_final_mesh() {
    use anygs2mesh::fusion::regions::canonical_triangles;
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("t.rrd");
    let s = scene();
    let cs = cams(&s, 6);
    let (mesh, _) = {
        let mut sinks: Vec<Box<dyn Sink>> = vec![Box::new(anygs2mesh::viz::RerunSink::new(&anygs2mesh::viz::RerunTarget::File(rrd.clone())).unwrap())];
        run_views(&s, cs, &mut sinks)
    };
    let (regions, rows) = rrd_regions(&rrd);
    assert!(regions.regions.len() > 4, "{} regions", regions.regions.len());
    // Triangle for triangle: the regions as the viewer shows them at the end are the mesh.
    assert_eq!(canonical_triangles(&regions.assemble()), canonical_triangles(&mesh));
    // Regions are re-logged only when they change: fewer rows than regions x views.
    let region_rows: usize = rows.iter().filter(|(e, _)| e.starts_with("/world/mesh/")).map(|(_, n)| n).sum();
    assert!(region_rows < regions.regions.len() * 7, "{region_rows} rows for {} regions", regions.regions.len());
    for e in ["/world/camera/rgb", "/world/camera/depth_prior", "/world/camera/depth_fused", "/timings/fusion_ms"] {
        assert_eq!(rows.get(e), Some(&6), "{e}: {rows:?}");
    }
}

#[test]
fn rrd_decodes_with_the_rerun_python_sdk_and_carries_the_blueprint() {
    let python = std::env::var("ANYGS2MESH_PYTHON").unwrap_or_else(|_| "python3".into());
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("t.rrd");
    let s = scene();
    // The regions of interest the steps carried (a live region grows with the views).
    struct Regions<'a>(&'a std::sync::Mutex<Vec<(glam::Vec3, glam::Vec3)>>);
    impl Sink for Regions<'_> {
        fn mesh_need(&self) -> pipeline::MeshNeed {
            pipeline::MeshNeed::Nothing
        }
        fn on_step(&mut self, st: &pipeline::Step) -> anygs2mesh::Result<()> {
            let mut v = self.0.lock().unwrap();
            if v.last() != Some(&(st.region.lo, st.region.hi)) {
                v.push((st.region.lo, st.region.hi));
            }
            Ok(())
        }
    }
    let regions = std::sync::Mutex::new(vec![]);
    let (mesh, _) = {
        let mut sinks: Vec<Box<dyn Sink + '_>> =
            vec![Box::new(anygs2mesh::viz::RerunSink::new(&anygs2mesh::viz::RerunTarget::File(rrd.clone())).unwrap()), Box::new(Regions(&regions))];
        run_views(&s, cams(&s, 5), &mut sinks)
    };
    let regions = regions.into_inner().unwrap().len();
    let script = repo_dir().join("tests/py/read_rrd.py");
    let o = Command::new(&python).arg(script).arg(&rrd).output().unwrap();
    assert!(
        o.status.success(),
        "{python} could not decode {}: {} (run the tests with `bash scripts/test.sh`, which installs rerun-sdk)",
        rrd.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["sdk"], "0.36.3");
    assert_eq!(v["recordings"], 1);
    assert_eq!(v["blueprints"], 1, "the layout travels with the recording");
    assert!(v["blueprint_entities"].as_array().unwrap().iter().any(|e| e == "/viewport"), "{}", v["blueprint_entities"]);
    assert_eq!(v["rows"]["/world/camera/rgb"], 5);
    // Drawn when first known and again only when it grew.
    assert_eq!(v["rows"]["/world/region_of_interest"].as_u64(), Some(regions as u64), "one row per region of interest ({regions}): {}", v["rows"]);
    // Every triangle lives in exactly one region: the regions' last rows hold the mesh.
    assert_eq!(v["triangles"].as_u64().unwrap() as usize, mesh.triangles.len(), "regions: {}", v["mesh_regions"]);
}

#[test]
fn the_mesh_log_rebuilds_the_final_mesh_from_scene_updates() {
    use anygs2mesh::fusion::regions::{RegionMeshes, canonical_triangles};
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("mesh.mcap");
    std::fs::write(&log, b"an older log").unwrap();
    let s = scene();
    let (mesh, _) = {
        let mut sinks: Vec<Box<dyn Sink>> = vec![Box::new(anygs2mesh::transport::mcap_io::MeshLog::create(&log).unwrap())];
        run_views(&s, cams(&s, 6), &mut sinks)
    };
    let bytes = std::fs::read(&log).unwrap();
    let mut client = RegionMeshes::default();
    let (mut updates, mut deletions, mut poses) = (0, 0, 0);
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        match m.channel.topic.as_str() {
            "/mesh" => {
                assert_eq!(m.channel.schema.as_ref().unwrap().name, "foxglove.SceneUpdate");
                updates += 1;
                let (deleted, entities) = anygs2mesh::transport::messages::decode_mesh_update(&m.data).unwrap();
                let key = |id: &str| {
                    let n: Vec<i32> = id.trim_start_matches("mesh/").split('_').map(|x| x.parse().unwrap()).collect();
                    anygs2mesh::fusion::RegionKey([n[0], n[1], n[2]])
                };
                deletions += deleted.len();
                for id in deleted {
                    client.apply(key(&id), Mesh::default());
                }
                for (id, e) in entities {
                    client.apply(key(&id), e);
                }
            }
            "/camera/pose" => poses += 1,
            _ => {}
        }
    }
    assert_eq!(poses, 6);
    assert_eq!(updates, 7, "one update per view and the final one");
    let _ = deletions;
    assert_eq!(canonical_triangles(&client.assemble()), canonical_triangles(&mesh));
}

#[test]
fn a_failed_run_leaves_an_existing_mesh_log_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("mesh.mcap");
    std::fs::write(&log, b"an older log").unwrap();
    {
        let _sink = anygs2mesh::transport::mcap_io::MeshLog::create(&log).unwrap();
        // dropped without finishing: the run failed
    }
    assert_eq!(std::fs::read(&log).unwrap(), b"an older log");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "no temporary file left behind");
}

fn service_name(tag: &str) -> String {
    format!("a2m-test-{}-{tag}", std::process::id())
}

/// Runs `serve` on `name` inside a pipeline on this thread while `publish` runs on another
/// thread once the server is starting; returns the final mesh and the report.
fn serve_in_process(name: &str, publish: impl FnOnce(String) + Send + 'static) -> (Mesh, PipelineReport) {
    let stop = AtomicBool::new(false);
    let mut sinks: Vec<Box<dyn Sink>> = vec![];
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let n2 = name.to_string();
    let publisher = std::thread::spawn(move || {
        ready_rx.recv().unwrap();
        publish(n2);
    });
    let n3 = name.to_string();
    let processed = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let c2 = processed.clone();
    let res = pipeline::run(
        move |tx, stop| {
            ready_tx.send(()).unwrap();
            ipc::serve(&n3, tx, stop, ipc::ServeOptions { idle_timeout: Some(std::time::Duration::from_secs(20)) }, Some(c2))
        },
        PipelineConfig { processed: Some(processed), ..Default::default() },
        &mut sinks,
        &stop,
    )
    .unwrap();
    publisher.join().unwrap();
    res
}

#[test]
fn malformed_iceoryx2_samples_are_rejected_and_counted() {
    let name = service_name("malformed");
    let s = scene();
    let cs = cams(&s, 3);
    let (mesh, report) = serve_in_process(&name, move |n2| {
        let p = TrainerPublisher::new(&n2).unwrap();
        assert!(p.waiting_for_subscriber(std::time::Duration::from_secs(10)));
        p.publish_scene(&s, 0).unwrap();
        let (h, pl) = ipc::encode_view(&ViewFrame { sequence: 0, camera: cs[0].clone(), priors: None });
        p.publish_raw_view(h, &pl).unwrap();
        p.publish_raw_view(FrameHeader { magic: 0xdead_beef, ..h }, &pl).unwrap();
        p.publish_raw_view(FrameHeader { version: 9, sequence: 11, ..h }, &pl).unwrap();
        p.publish_raw_view(FrameHeader { planes: ipc::PLANE_DEPTH_F32, sequence: 12, ..h }, &[0u8; 17]).unwrap();
        let mut nan = h;
        nan.intrinsics[0] = f32::NAN;
        nan.sequence = 13;
        p.publish_raw_view(nan, &pl).unwrap();
        // Oversized: a 16000 x 16000 view (no planes, so a tiny payload) would need GBs.
        p.publish_raw_view(FrameHeader { width: 16000, height: 16000, sequence: 14, ..h }, &pl).unwrap();
        for (i, c) in cs.iter().enumerate().skip(1) {
            p.publish_view(&ViewFrame { sequence: i as u64, camera: c.clone(), priors: None }).unwrap();
        }
        assert!(p.end(std::time::Duration::from_secs(20)).unwrap(), "serve acknowledges the end");
    });
    assert_eq!(report.views_integrated, 3, "{:?}", report.rejected);
    assert_eq!(report.rejected.len(), 5, "{:?}", report.rejected);
    let reasons: String = report.rejected.iter().map(|r| r.1.clone()).collect::<Vec<_>>().join("\n");
    for want in ["magic", "version", "payload", "camera", "pixel limit"] {
        assert!(reasons.contains(want), "no '{want}' in {reasons}");
    }
    assert!(!mesh.triangles.is_empty());
}

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_anygs2mesh")
}

#[test]
fn iceoryx2_across_processes_gives_the_same_mesh_as_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let sample = d.join("sample");
    assert!(Command::new(bin()).args(["sample", "-o", sample.to_str().unwrap()]).status().unwrap().success());
    let (scene, cams) = (sample.join("scene.ply"), sample.join("cameras.json"));
    let name = service_name("procs");
    // Record the views once; replay that recording (MCAP) and publish it over iceoryx2 to
    // a server in another process: the same inputs through both transports.
    let rec = d.join("r.mcap");
    let r = Command::new(bin())
        .args(["record", scene.to_str().unwrap(), "--cameras", cams.to_str().unwrap(), "--resolution", "120x90", "-o", rec.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let served = d.join("served.ply");
    let log = d.join("session.mcap");
    let mut server = Command::new(bin())
        .args(["serve", "--service", &name, "--idle-timeout", "30", "-o", served.to_str().unwrap(), "--record", log.to_str().unwrap()])
        .spawn()
        .unwrap();
    let p = Command::new(bin()).args(["publish", "--from", rec.to_str().unwrap(), "--service", &name]).output().unwrap();
    assert!(p.status.success(), "publish: {}", String::from_utf8_lossy(&p.stderr));
    assert!(String::from_utf8_lossy(&p.stderr).contains("published 24 views"), "{}", String::from_utf8_lossy(&p.stderr));
    assert!(server.wait().unwrap().success());
    let replayed = d.join("replayed.ply");
    let o = Command::new(bin()).args(["replay", rec.to_str().unwrap(), "-o", replayed.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let a = read_mesh(&served).unwrap();
    let b = read_mesh(&replayed).unwrap();
    assert!(a.triangles.len() > 1000);
    assert!(
        a.positions == b.positions && a.triangles == b.triangles,
        "iceoryx2 and MCAP meshes differ ({} vs {} triangles)",
        a.triangles.len(),
        b.triangles.len()
    );
    // The server's session log replays to the same mesh (the write-ahead log after a crash).
    let relog = d.join("relog.ply");
    let o = Command::new(bin()).args(["replay", log.to_str().unwrap(), "-o", relog.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let c = read_mesh(&relog).unwrap();
    assert!(a.positions == c.positions && a.triangles == c.triangles, "the session log does not reproduce the mesh");
}

#[test]
fn python_trainer_example_streams_into_serve() {
    let python = std::env::var("ANYGS2MESH_PYTHON").unwrap_or_else(|_| "python3".into());
    let probe = Command::new(&python).args(["-c", "import iceoryx2, numpy"]).output();
    assert!(
        probe.as_ref().is_ok_and(|o| o.status.success()),
        "{python} cannot import iceoryx2 and numpy: run the tests with `bash scripts/test.sh`, which installs them in .venv-test"
    );
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let sample = d.join("sample");
    assert!(Command::new(bin()).args(["sample", "-o", sample.to_str().unwrap()]).status().unwrap().success());
    let name = service_name("python");
    let out = d.join("py.ply");
    let server = Command::new(bin())
        .args(["serve", "--service", &name, "--idle-timeout", "30", "-o", out.to_str().unwrap()])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // A mesh client beside the trainer: it rebuilds the mesh from the updates.
    let rebuilt = d.join("rebuilt.ply");
    let subscriber = Command::new(&python)
        .arg(repo_dir().join("examples/mesh_subscriber.py"))
        .args(["--service", &name, "--out", rebuilt.to_str().unwrap(), "--timeout", "60"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let example = repo_dir().join("examples/trainer_publisher.py");
    let py = Command::new(&python)
        .arg(example)
        .args(["--service", &name, "--scene", sample.join("scene.ply").to_str().unwrap(), "--cameras", sample.join("cameras.json").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(py.status.success(), "python: {}", String::from_utf8_lossy(&py.stderr));
    let so = server.wait_with_output().unwrap();
    let log = String::from_utf8_lossy(&so.stderr);
    assert!(so.status.success() && log.contains("24 views in"), "serve: {log}");
    let m = read_mesh(&out).unwrap();
    let sub = subscriber.wait_with_output().unwrap();
    assert!(sub.status.success(), "mesh_subscriber.py: {}", String::from_utf8_lossy(&sub.stderr));
    let r = read_mesh(&rebuilt).unwrap();
    use anygs2mesh::fusion::regions::canonical_triangles;
    assert_eq!(canonical_triangles(&r), canonical_triangles(&m), "the Python client's mesh differs from serve's");
    let gt = anygs2mesh::synth::sample_scene().ground_truth(128);
    let r = anygs2mesh::eval::evaluate(&m, &gt, &anygs2mesh::eval::EvalSettings { samples: 30_000, ..Default::default() });
    assert!(r.fscore > 0.9, "{r:?}");
}

#[test]
fn a_killed_server_is_detected_by_its_publisher_and_its_log_replays_what_it_processed() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let name = service_name("kill9");
    let (log, out) = (d.join("log.mcap"), d.join("out.ply"));
    let mut server = Command::new(bin())
        .args(["serve", "--service", &name, "--idle-timeout", "60", "--record", log.to_str().unwrap(), "-o", out.to_str().unwrap()])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let s = scene();
    let cs = cams(&s, 40);
    let p = TrainerPublisher::new(&name).unwrap();
    assert!(p.waiting_for_subscriber(std::time::Duration::from_secs(20)));
    p.publish_scene(&s, 0).unwrap();
    for (i, c) in cs.iter().take(3).enumerate() {
        p.publish_view(&ViewFrame { sequence: i as u64, camera: c.clone(), priors: None }).unwrap();
    }
    let t = std::time::Instant::now();
    while p.processed().unwrap() < 3 {
        assert!(t.elapsed().as_secs() < 60, "the server processed no views");
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    // kill -9: no cleanup, no final mesh, no acknowledgement.
    server.kill().unwrap();
    server.wait().unwrap();
    let t = std::time::Instant::now();
    let mut failed = None;
    for (i, c) in cs.iter().enumerate().skip(3) {
        if let Err(e) = p.publish_view(&ViewFrame { sequence: i as u64, camera: c.clone(), priors: None }) {
            failed = Some(e.to_string());
            break;
        }
    }
    let e = failed.expect("publishing into a dead server must fail, not hang or succeed");
    assert!(e.contains("heartbeat"), "{e}");
    assert!(t.elapsed().as_secs_f64() < 10.0, "detected after {:.1} s", t.elapsed().as_secs_f64());
    assert!(!out.exists(), "a killed server wrote no mesh");
    // The session log is a write-ahead log: its views replay to the batch mesh of the same views.
    let (mesh, report, res) = run_replay(&log);
    res.unwrap();
    let k = report.views_integrated as usize;
    assert!(k >= 3, "{k} views in the log");
    let mut batch = Reconstructor::new(live_config(&s, &cs[..k])).unwrap();
    batch.set_scene(s.clone());
    for (i, c) in cs.iter().take(k).enumerate() {
        batch.push_view(ViewFrame { sequence: i as u64, camera: c.clone(), priors: None }).unwrap();
    }
    let b = batch.mesh();
    assert!(mesh.positions == b.positions && mesh.triangles == b.triangles, "the log of the killed server does not replay to the batch mesh");
}

#[test]
fn serve_survives_a_restarting_publisher_and_holds_views_sent_before_the_scene() {
    let name = service_name("restart");
    let s = scene();
    let cs = cams(&s, 6);
    let (mesh, report) = serve_in_process(&name, move |n2| {
        // First trainer process: two views before any scene, then it dies (no end).
        {
            let p = TrainerPublisher::new(&n2).unwrap();
            assert!(p.waiting_for_subscriber(std::time::Duration::from_secs(10)));
            for (i, c) in cs.iter().enumerate().take(2) {
                p.publish_view(&ViewFrame { sequence: i as u64, camera: c.clone(), priors: None }).unwrap();
            }
            std::thread::sleep(std::time::Duration::from_millis(300));
        }
        // The trainer restarts: a new publisher sends the scene and the remaining views.
        let p = TrainerPublisher::new(&n2).unwrap();
        assert!(p.waiting_for_subscriber(std::time::Duration::from_secs(10)));
        p.publish_scene(&s, 0).unwrap();
        for (i, c) in cs.iter().enumerate().skip(2) {
            p.publish_view(&ViewFrame { sequence: i as u64, camera: c.clone(), priors: None }).unwrap();
        }
        assert!(p.end(std::time::Duration::from_secs(20)).unwrap());
    });
    assert_eq!(report.views_integrated, 6, "held views are integrated once the scene arrives: {:?}", report.rejected);
    assert!(report.rejected.is_empty());
    assert!(!mesh.triangles.is_empty());
}

#[test]
fn ctrl_c_stops_serve_writes_the_mesh_and_exits_130() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m.ply");
    let name = service_name("ctrlc");
    let s = scene();
    let cs = cams(&s, 3);
    let mut server = Command::new(bin()).args(["serve", "--service", &name, "-o", out.to_str().unwrap()]).spawn().unwrap();
    let p = TrainerPublisher::new(&name).unwrap();
    assert!(p.waiting_for_subscriber(std::time::Duration::from_secs(20)));
    p.publish_scene(&s, 0).unwrap();
    for (i, c) in cs.iter().enumerate() {
        p.publish_view(&ViewFrame { sequence: i as u64, camera: c.clone(), priors: None }).unwrap();
    }
    std::thread::sleep(std::time::Duration::from_secs(2));
    // No end of stream: the user presses Ctrl-C.
    assert!(Command::new("kill").args(["-INT", &server.id().to_string()]).status().unwrap().success());
    let st = server.wait().unwrap();
    // Interrupted is not success: the partial mesh is written, the status says 130.
    assert_eq!(st.code(), Some(130), "{st:?}");
    let m = read_mesh(&out).unwrap();
    assert!(m.triangles.len() > 100);
}

#[test]
fn proto_files_in_schemas_match_the_embedded_descriptors() {
    let root = repo_dir().join("schemas");
    for file in anygs2mesh::transport::proto::schema::all() {
        let text = std::fs::read_to_string(root.join(file.path)).unwrap_or_else(|e| panic!("schemas/{}: {e}", file.path));
        assert!(text.contains(&format!("package {};", file.package)), "{}", file.path);
        for m in &file.messages {
            assert!(text.contains(&format!("message {} {{", m.name)), "{}: message {}", file.path, m.name);
            for f in &m.fields {
                let needle = format!(" {} = {};", f.name, f.number);
                assert!(text.contains(&needle), "schemas/{}: field '{}' = {} not declared", file.path, f.name, f.number);
            }
            // And nothing declared in the file is missing from the descriptor.
            let declared = text.lines().filter(|l| l.trim_end().ends_with(';') && l.contains(" = ") && !l.trim_start().starts_with("syntax")).count();
            assert_eq!(declared, file.messages.iter().map(|m| m.fields.len()).sum::<usize>(), "schemas/{}", file.path);
        }
    }
}

/// The standard Python MCAP tools' reading of a recording (`tests/py/read_mcap.py`).
fn python_read_mcap(rec: &Path) -> serde_json::Value {
    let python = std::env::var("ANYGS2MESH_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = repo_dir().join("tests/py/read_mcap.py");
    let o = Command::new(&python).arg(&script).arg(rec).output().expect("python runs");
    assert!(
        o.status.success(),
        "{python} could not decode {}: {} (run the tests with `bash scripts/test.sh`, which installs mcap-protobuf-support)",
        rec.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn recordings_decode_with_the_standard_python_mcap_tools() {
    // The shipped recording: a fitted scene and its cameras (views rendered on replay).
    let v = python_read_mcap(&repo_dir().join("recordings/sample.mcap"));
    assert_eq!(v["counts"]["/camera/calibration"], 64, "{v}");
    assert_eq!(v["counts"]["/camera/pose"], 64, "{v}");
    assert_eq!(v["counts"]["/scene"], 1);
    assert!(v["counts"]["/camera/rgb"].is_null(), "{v}");
    assert_eq!(v["first"]["/camera/pose"]["schema"], "foxglove.FrameTransform");
    assert_eq!(v["first"]["/scene"]["count"], 40000);
    let k: Vec<f64> = v["first"]["/camera/calibration"]["K"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert_eq!(k.len(), 9);
    assert!(k[0] > 0.0 && k[8] == 1.0);
    // A recording with rendered priors carries them as Foxglove raw images.
    let dir = tempfile::tempdir().unwrap();
    let sample = dir.path().join("sample");
    let rec = dir.path().join("priors.mcap");
    let run = |args: &[&str]| {
        let o = Command::new(bin()).args(args).output().unwrap();
        assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    };
    run(&["sample", "-o", sample.to_str().unwrap()]);
    run(&["record", sample.join("scene.ply").to_str().unwrap(), "--orbit", "3", "--resolution", "40x30", "-o", rec.to_str().unwrap()]);
    let v = python_read_mcap(&rec);
    assert_eq!(v["counts"]["/camera/rgb"], 3, "{v}");
    assert_eq!(v["first"]["/camera/rgb"]["encoding"], "rgb8");
    assert_eq!(v["first"]["/camera/rgb"]["size"], serde_json::json!([40, 30]));
    assert_eq!(v["first"]["/camera/depth"]["encoding"], "32FC1");
}

#[test]
fn mesh_updates_over_iceoryx2_rebuild_the_mesh_and_a_late_client_converges() {
    use anygs2mesh::fusion::regions::canonical_triangles;
    let name = service_name("meshpub");
    let s = scene();
    let cs = cams(&s, 8);
    let early = std::sync::Mutex::new(ipc::MeshClient::new(&name).unwrap());
    let late = std::sync::Mutex::new(None::<ipc::MeshClient>);
    // A sink beside the publisher that polls both clients after every view; the late one
    // joins after view 4 and asks for a keyframe.
    struct Clients<'a> {
        early: &'a std::sync::Mutex<ipc::MeshClient>,
        late: &'a std::sync::Mutex<Option<ipc::MeshClient>>,
        name: String,
    }
    impl Sink for Clients<'_> {
        fn mesh_need(&self) -> pipeline::MeshNeed {
            pipeline::MeshNeed::Nothing
        }
        fn on_step(&mut self, st: &pipeline::Step) -> anygs2mesh::Result<()> {
            self.early.lock().unwrap().poll()?;
            let mut l = self.late.lock().unwrap();
            if st.report.sequence == 4 {
                let mut c = ipc::MeshClient::new(&self.name)?;
                c.join()?;
                *l = Some(c);
            } else if let Some(c) = l.as_mut() {
                c.poll()?;
            }
            Ok(())
        }
    }
    let (mesh, report) = {
        let mut sinks: Vec<Box<dyn Sink + '_>> =
            vec![Box::new(ipc::MeshPublisher::new(&name).unwrap()), Box::new(Clients { early: &early, late: &late, name: name.clone() })];
        run_views(&s, cs, &mut sinks)
    };
    assert_eq!(report.views_integrated, 8);
    let mut early = early.into_inner().unwrap();
    early.poll().unwrap();
    assert!(early.is_final(), "the final update arrived");
    assert_eq!(early.sequence(), 7, "it follows the last view");
    assert_eq!(canonical_triangles(&early.mesh()), canonical_triangles(&mesh));
    // Colours travel as 8-bit.
    let got = early.mesh();
    assert_eq!(got.colors.len(), got.positions.len());
    let mut late = late.into_inner().unwrap().expect("joined");
    late.poll().unwrap();
    assert!(late.update().is_some(), "the late client synchronised from a keyframe");
    assert!(late.is_final());
    assert_eq!(canonical_triangles(&late.mesh()), canonical_triangles(&mesh));
}

#[test]
fn mesh_region_samples_are_validated() {
    use anygs2mesh::fusion::RegionKey;
    let m =
        Mesh { positions: vec![glam::Vec3::ZERO, glam::Vec3::X, glam::Vec3::Y], colors: vec![[1.0, 0.0, 0.0]; 3], triangles: vec![[0, 1, 2]], normals: vec![] };
    let (h, p) = ipc::encode_mesh_regions(9, 3, ipc::MESH_FINAL, &[(RegionKey([1, -2, 3]), &m), (RegionKey([0, 0, 0]), &Mesh::default())]);
    let d = ipc::decode_mesh_regions(&h, &p).unwrap();
    assert_eq!((d.update, d.sequence, d.final_, d.keyframe), (9, 3, true, false));
    assert_eq!(d.regions.len(), 2);
    assert_eq!(d.regions[0].0, RegionKey([1, -2, 3]));
    assert_eq!(d.regions[0].1.triangles, m.triangles);
    assert!(d.regions[1].1.triangles.is_empty());
    // Cut anywhere: an error naming the byte, never a panic.
    for cut in 0..p.len() {
        let mut h2 = h;
        h2.payload_len = cut as u64;
        let e = ipc::decode_mesh_regions(&h2, &p[..cut]).unwrap_err();
        assert!(e.contains("byte") || e.contains("bytes"), "{e}");
    }
    let mut bad = p.clone();
    bad[20 + 36] = 7; // first index of the first triangle: out of range
    assert!(ipc::decode_mesh_regions(&h, &bad).unwrap_err().contains("out of range"));
}
