//! Streaming benchmark: latency per view from receipt (the source hands the view to the
//! pipeline) to the published mesh (the iceoryx2 mesh publisher has sent the snapshot), and
//! views per second, at 640x480 and 1600x1200, Gaussian-depth (median prior) mode.
//!
//! Run: `cargo bench --bench streaming`. Scene: bunny 100k from `../shared/data` when
//! present, else the generated sample at 100k Gaussians; 24 orbit views; default voxel.

use anygs2mesh::camera::{OrbitSpec, orbit_cameras};
use anygs2mesh::scene::{LoadOptions, load_scene};
use anygs2mesh::stream::ipc::MeshPublisher;
use anygs2mesh::stream::pipeline::{self, PipelineConfig, Sink, Step};
use anygs2mesh::stream::{Input, ViewFrame};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

struct Timed {
    sent: Arc<Mutex<HashMap<u64, Instant>>>,
    done: crossbeam::channel::Sender<u64>,
    publisher: MeshPublisher,
    latencies: Vec<f64>,
    stages: Vec<[f64; 4]>,
}

impl Sink for Timed {
    fn needs_mesh(&self) -> bool {
        true
    }
    fn on_step(&mut self, s: &Step) -> anygs2mesh::Result<()> {
        self.publisher.on_step(s)?;
        let t0 = self.sent.lock().unwrap()[&s.report.sequence];
        self.latencies.push(t0.elapsed().as_secs_f64() * 1e3);
        let t = &s.report.timings;
        self.stages.push([t.priors_ms, t.depth_ms, t.fusion_ms, t.meshing_ms]);
        let _ = self.done.send(s.report.sequence);
        Ok(())
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    // `cargo test --benches` runs bench targets with --test-ish flags: keep that quick.
    let quick = std::env::args().any(|a| a == "--test") || !std::env::args().any(|a| a == "--bench");
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/splats/stanford_bunny_100k.ply");
    let scene = match load_scene(&p, LoadOptions::default()) {
        Ok((s, _)) => s,
        Err(_) => anygs2mesh::synth::sample_scene().splats(&anygs2mesh::synth::SplatParams { count: 100_000, ..Default::default() }),
    };
    let (lo, hi) = scene.robust_bounds(0.005);
    let sizes: &[(u32, u32)] = if quick { &[(160, 120)] } else { &[(640, 480), (1600, 1200)] };
    let views = if quick { 3 } else { 24 };
    println!("| resolution | mode | views | views/s | latency median (ms) | latency p90 (ms) | render | fusion | meshing (ms, median) |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for &(w, h) in sizes {
        for closed_loop in [true, false] {
            let cams = orbit_cameras(lo, hi, &OrbitSpec { count: views, width: w, height: h, ..Default::default() });
            let sent = Arc::new(Mutex::new(HashMap::new()));
            let name = format!("a2m-bench-{}-{w}", std::process::id());
            let (done_tx, done_rx) = crossbeam::channel::unbounded();
            let mut timed = Timed { sent: sent.clone(), done: done_tx, publisher: MeshPublisher::new(&name).unwrap(), latencies: vec![], stages: vec![] };
            let stop = AtomicBool::new(false);
            let sc = scene.clone();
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
                            sent.lock().unwrap().insert(i as u64, Instant::now());
                            tx.send(Input::View(ViewFrame { sequence: i as u64, camera: c, priors: None })).ok();
                            // Closed loop: one view in flight, so latency has no queueing in it.
                            if closed_loop {
                                let _ = done_rx.recv();
                            }
                        }
                        Ok(())
                    },
                    PipelineConfig::default(),
                    &mut sinks,
                    &stop,
                )
                .unwrap();
            }
            let secs = t.elapsed().as_secs_f64();
            let n = timed.latencies.len();
            let mut lat = timed.latencies.clone();
            let med = median(&mut lat);
            let p90 = lat[(lat.len() * 9 / 10).min(lat.len() - 1)];
            let col = |k: usize| median(&mut timed.stages.iter().map(|s| s[k]).collect::<Vec<_>>());
            let (pr, fu, me) = (col(0), col(2), col(3));
            let mode = if closed_loop { "one view in flight" } else { "all views queued" };
            println!("| {w}x{h} | {mode} | {n} | {:.2} | {med:.0} | {p90:.0} | {pr:.0} | {fu:.0} | {me:.0} |", n as f64 / secs);
        }
    }
}

impl Sink for &mut Timed {
    fn needs_mesh(&self) -> bool {
        true
    }
    fn on_step(&mut self, s: &Step) -> anygs2mesh::Result<()> {
        (**self).on_step(s)
    }
}
