//! Streaming benchmark: latency per view from receipt (the source hands the view to the
//! pipeline) to the published mesh update (the iceoryx2 mesh publisher has sent it), and
//! views per second, with the session's default depth (`consistent`: the median prior checked against the previous views).
//!
//! 1. Latency against mesh size: a sweep of voxel sizes (extent / 256, 480, 512, 640, 768; extent/480 gives the 1.7M triangles on the bunny) at
//!    640x480, one view in flight, publishing deltas (the product) side by side with
//!    welding and encoding the whole mesh after every view (what was published before
//!    deltas): the ratio is the point.
//!    Inside one session (extent/480) the same runs are read view by view: latency and the
//!    time outside the stages against the mesh so far, in thirds and as a slope.
//! 2. Throughput and latency with all views queued at 640x480 and 1600x1200.
//!
//! Run: `cargo bench --bench streaming` (`STREAM_BENCH_DIVS=480` sweeps only the listed
//! extent divisors). Scene: bunny 100k from `../shared/data` when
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
    /// The mesh's triangle count after each view, in step order.
    triangles_per_view: Vec<usize>,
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
        self.triangles_per_view.push(s.report.mesh_triangles);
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
    /// Per view, in step order: (mesh triangles after it, latency ms, time outside the
    /// four stages ms: publishing plus hand-offs).
    per_view: Vec<(usize, f64, f64)>,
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
        triangles_per_view: vec![],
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
    let per_view = (0..views).map(|i| (timed.triangles_per_view[i], timed.latencies[i], timed.latencies[i] - timed.stages[i].iter().sum::<f64>())).collect();
    Run {
        per_view,
        views,
        secs,
        median: med,
        p90,
        stages: [col(0), col(1), col(2), col(3)],
        triangles: timed.triangles,
        regions_per_view: timed.sent_regions as f64 / views.max(1) as f64,
    }
}

/// Least-squares slope of `y` against `x`.
fn slope(pts: &[(f64, f64)]) -> f64 {
    let n = pts.len() as f64;
    let (mx, my) = (pts.iter().map(|p| p.0).sum::<f64>() / n, pts.iter().map(|p| p.1).sum::<f64>() / n);
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum();
    if sxx > 0.0 { sxy / sxx } else { 0.0 }
}

/// Latency against the mesh's size inside one session at one voxel size: the mesh grows
/// from nothing while the per-view work (a view's voxels) stays about the same, so this
/// separates what follows the mesh from what follows the view. Views in thirds, and the
/// slope of the time outside the four stages (publishing, hand-offs) in ms per million
/// triangles of the mesh so far.
fn within_session(div: f32, deltas: &Run, whole: &Run) {
    println!();
    println!("Inside the extent/{div} session (views in thirds; \"outside stages\" = latency minus render, depth, fusion and meshing):");
    println!();
    println!("| views | mesh triangles (median) | deltas: latency / outside stages (ms, median) | whole mesh: latency / outside stages (ms, median) |");
    println!("|---|---|---|---|");
    let n = deltas.per_view.len().min(whole.per_view.len());
    for t in 0..3 {
        let (i0, i1) = (t * n / 3, ((t + 1) * n / 3).max(t * n / 3 + 1).min(n));
        let col = |r: &Run, k: usize| median(&mut r.per_view[i0..i1].iter().map(|v| if k == 0 { v.1 } else { v.2 }).collect::<Vec<_>>());
        let tris = median(&mut deltas.per_view[i0..i1].iter().map(|v| v.0 as f64).collect::<Vec<_>>());
        println!("| {}-{} | {:.0}k | {:.0} / {:.0} | {:.0} / {:.0} |", i0 + 1, i1, tris / 1e3, col(deltas, 0), col(deltas, 1), col(whole, 0), col(whole, 1));
    }
    let per_mtri = |r: &Run| slope(&r.per_view[..n].iter().map(|v| (v.0 as f64 / 1e6, v.2)).collect::<Vec<_>>());
    println!();
    println!(
        "Time outside the stages against the mesh so far: deltas {:.1} ms per million triangles, whole mesh {:.1} ms per million triangles.",
        per_mtri(deltas),
        per_mtri(whole)
    );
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
    let divs: Vec<f32> = match std::env::var("STREAM_BENCH_DIVS") {
        Ok(v) => v.split(',').map(|d| d.trim().parse().expect("STREAM_BENCH_DIVS: comma-separated extent divisors")).collect(),
        Err(_) if quick => vec![128.0],
        Err(_) => vec![256.0, 480.0, 512.0, 640.0, 768.0],
    };
    // The session at the size (or the finest swept) is also read view by view.
    let within = if divs.contains(&480.0) { 480.0 } else { divs.iter().copied().fold(0.0, f32::max) };
    let mut within_runs = None;
    println!("Latency against mesh size, {w}x{h}, one view in flight, {views} views:");
    println!();
    println!(
        "| voxel | final triangles | publish | latency median (ms) | p90 (ms) | regions sent / view | render | fusion | meshing (ms, median) | whole / deltas (median latency) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for &d in &divs {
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
        if d == within {
            within_runs = Some((a, b));
        }
    }
    if let Some((a, b)) = within_runs {
        within_session(within, &a, &b);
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
