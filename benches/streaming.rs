//! Streaming benchmark: latency per view from receipt (the source hands the view to the
//! pipeline) to the published mesh update (the iceoryx2 mesh publisher has sent it), and
//! views per second, with the session's default depth (`consistent`: the median prior checked against the previous views).
//!
//! 1. Latency against mesh size: a sweep of voxel sizes (extent / 256, 480, 512, 640, 768; extent/480 gives the 1.7M triangles on the bunny) at
//!    640x480, one view in flight, publishing deltas (the product) side by side with
//!    welding and encoding the whole mesh after every view (what was published before
//!    deltas): the ratio is the point.
//! 2. Throughput and latency with all views queued at 640x480 and 1600x1200.
//!
//! Run: `cargo bench --bench streaming`. Scene: bunny 100k from `../shared/data` when
//! present, else the generated sample at 100k Gaussians; 24 orbit views.

use anygs2mesh::camera::{OrbitSpec, orbit_cameras};
use anygs2mesh::scene::{GaussianScene, LoadOptions, load_scene};
use anygs2mesh::stream::pipeline::{self, MeshNeed, PipelineConfig, Sink, Step};
use anygs2mesh::stream::{Input, SessionConfig, ViewFrame};
use anygs2mesh::transport::ipc::{MeshPublisher, encode_mesh};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// How the mesh leaves the session.
#[derive(Clone, Copy, PartialEq)]
enum Publish {
    /// Region deltas on iceoryx2 (the product).
    Deltas,
    /// The whole mesh welded and encoded after every view (before deltas).
    WholeMesh,
}

struct Timed {
    sent: Arc<Mutex<HashMap<u64, Instant>>>,
    done: crossbeam::channel::Sender<u64>,
    publish: Publish,
    publisher: MeshPublisher,
    latencies: Vec<f64>,
    stages: Vec<[f64; 4]>,
    triangles: usize,
    sent_regions: usize,
}

impl Sink for Timed {
    fn mesh_need(&self) -> MeshNeed {
        match self.publish {
            Publish::Deltas => MeshNeed::Delta,
            Publish::WholeMesh => MeshNeed::Whole,
        }
    }
    fn on_step(&mut self, s: &Step) -> anygs2mesh::Result<()> {
        match self.publish {
            Publish::Deltas => {
                self.publisher.on_step(s)?;
                self.sent_regions += s.update.as_ref().map_or(0, |u| u.regions.len());
            }
            Publish::WholeMesh => {
                let m = s.mesh.as_ref().expect("asked for the mesh");
                std::hint::black_box(encode_mesh(m, s.report.sequence));
            }
        }
        let t0 = self.sent.lock().unwrap()[&s.report.sequence];
        self.latencies.push(t0.elapsed().as_secs_f64() * 1e3);
        let t = &s.report.timings;
        self.stages.push([t.priors_ms, t.depth_ms, t.fusion_ms, t.meshing_ms]);
        self.triangles = s.report.mesh_triangles;
        let _ = self.done.send(s.report.sequence);
        Ok(())
    }
}

impl Sink for &mut Timed {
    fn mesh_need(&self) -> MeshNeed {
        (**self).mesh_need()
    }
    fn on_step(&mut self, s: &Step) -> anygs2mesh::Result<()> {
        (**self).on_step(s)
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

struct Run {
    views: usize,
    secs: f64,
    median: f64,
    p90: f64,
    stages: [f64; 4],
    triangles: usize,
    regions_per_view: f64,
}

/// How the source feeds views.
#[derive(Clone, Copy, PartialEq)]
enum Feed {
    /// One view in flight: the next is sent when the previous one's update went out.
    OneInFlight,
    /// The documented flow control: at most `WINDOW` views sent but not processed
    /// (the pipeline's processed counter, what `serve` reports on `N/progress`).
    Window,
    /// Everything at once (only the pipeline's bounded channels hold the source back).
    AllQueued,
}

fn run(scene: &GaussianScene, cams: Vec<anygs2mesh::camera::Camera>, voxel_div: f32, publish: Publish, feed: Feed) -> Run {
    let sent = Arc::new(Mutex::new(HashMap::new()));
    let name = format!("a2m-bench-{}-{}", std::process::id(), cams[0].width);
    let (done_tx, done_rx) = crossbeam::channel::unbounded();
    let mut timed = Timed {
        sent: sent.clone(),
        done: done_tx,
        publish,
        publisher: MeshPublisher::new(&name).unwrap(),
        latencies: vec![],
        stages: vec![],
        triangles: 0,
        sent_regions: 0,
    };
    let mut cfg = SessionConfig::for_scene(scene, &cams);
    let (lo, hi) = scene.robust_bounds(0.01);
    cfg.scale_voxel((hi - lo).max_element() / voxel_div / cfg.tsdf.voxel_size);
    cfg.tsdf.max_blocks = 4_000_000;
    let stop = AtomicBool::new(false);
    let sc = scene.clone();
    let processed = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let done_count = processed.clone();
    let t = Instant::now();
    {
        let mut sinks: Vec<Box<dyn Sink + '_>> = vec![Box::new(&mut timed)];
        pipeline::run(
            move |tx, stop| {
                tx.send(Input::Scene { scene: sc, sequence: 0 }).ok();
                for (i, c) in cams.into_iter().enumerate() {
                    if stop.load(Ordering::SeqCst) {
                        break;
                    }
                    if feed == Feed::Window {
                        while i as u64 >= done_count.load(Ordering::SeqCst) + anygs2mesh::transport::ipc::WINDOW {
                            std::thread::sleep(std::time::Duration::from_millis(1));
                        }
                    }
                    sent.lock().unwrap().insert(i as u64, Instant::now());
                    tx.send(Input::View(ViewFrame { sequence: i as u64, camera: c, priors: None })).ok();
                    // Closed loop: one view in flight, so latency has no queueing in it.
                    if feed == Feed::OneInFlight {
                        let _ = done_rx.recv();
                    }
                }
                Ok(())
            },
            PipelineConfig { session: Some(cfg), processed: Some(processed), ..Default::default() },
            &mut sinks,
            &stop,
        )
        .unwrap();
    }
    let secs = t.elapsed().as_secs_f64();
    let views = timed.latencies.len();
    let mut lat = timed.latencies.clone();
    let med = median(&mut lat);
    let p90 = lat[(lat.len() * 9 / 10).min(lat.len() - 1)];
    let col = |k: usize| median(&mut timed.stages.iter().map(|s| s[k]).collect::<Vec<_>>());
    Run {
        views,
        secs,
        median: med,
        p90,
        stages: [col(0), col(1), col(2), col(3)],
        triangles: timed.triangles,
        regions_per_view: timed.sent_regions as f64 / views.max(1) as f64,
    }
}

fn main() {
    // `cargo test --benches` runs bench targets with --test-ish flags: keep that quick.
    let quick = std::env::args().any(|a| a == "--test") || !std::env::args().any(|a| a == "--bench");
    let p = std::path::PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into()))
        .join("../shared/data/splats/stanford_bunny_100k.ply");
    let scene = match load_scene(&p, LoadOptions::default()) {
        Ok((s, _)) => s,
        Err(_) => anygs2mesh::synth::sample_scene().splats(&anygs2mesh::synth::SplatParams { count: 100_000, ..Default::default() }),
    };
    let (lo, hi) = scene.robust_bounds(0.005);
    let views = if quick { 3 } else { 24 };
    let cams = |w: u32, h: u32| orbit_cameras(lo, hi, &OrbitSpec { count: views, width: w, height: h, ..Default::default() });
    let (w, h) = if quick { (160, 120) } else { (640, 480) };
    let divs: &[f32] = if quick { &[128.0] } else { &[256.0, 480.0, 512.0, 640.0, 768.0] };
    println!("Latency against mesh size, {w}x{h}, one view in flight, {views} views:");
    println!();
    println!(
        "| voxel | final triangles | publish | latency median (ms) | p90 (ms) | regions sent / view | render | fusion | meshing (ms, median) | whole / deltas (median latency) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for &d in divs {
        let a = run(&scene, cams(w, h), d, Publish::Deltas, Feed::OneInFlight);
        let b = run(&scene, cams(w, h), d, Publish::WholeMesh, Feed::OneInFlight);
        for (r, label) in [(&a, "deltas"), (&b, "whole mesh")] {
            println!(
                "| extent/{d} | {} | {label} | {:.0} | {:.0} | {} | {:.0} | {:.0} | {:.0} | {} |",
                r.triangles,
                r.median,
                r.p90,
                if label == "deltas" { format!("{:.0}", r.regions_per_view) } else { "-".into() },
                r.stages[0],
                r.stages[2],
                r.stages[3],
                if label == "deltas" { format!("{:.2}x", b.median / a.median) } else { String::new() }
            );
        }
    }
    println!();
    println!(
        "Throughput and latency with flow control (at most {} views in flight, as `serve` counts them) and with every view queued, deltas published, default voxel (extent/512):",
        anygs2mesh::transport::ipc::WINDOW
    );
    println!();
    println!("| resolution | feed | views | views/s | time per view (ms) | latency median (ms) | p90 (ms) | p90 / time per view |");
    println!("|---|---|---|---|---|---|---|---|");
    let sizes: &[(u32, u32)] = if quick { &[(160, 120)] } else { &[(640, 480), (1600, 1200)] };
    for &(w, h) in sizes {
        for (feed, label) in [(Feed::Window, "flow control"), (Feed::AllQueued, "all queued")] {
            let r = run(&scene, cams(w, h), 512.0, Publish::Deltas, feed);
            let per_view = r.secs * 1e3 / r.views as f64;
            println!(
                "| {w}x{h} | {label} | {} | {:.2} | {per_view:.0} | {:.0} | {:.0} | {:.1} |",
                r.views,
                r.views as f64 / r.secs,
                r.median,
                r.p90,
                r.p90 / per_view
            );
        }
    }
}
