//! Criterion benchmarks of the core stages: render (100k Gaussians at 640x480 and
//! 1600x1200), TSDF integration per view, incremental meshing per view, full extraction.
//!
//! Scene: `../shared/data/splats/stanford_bunny_100k.ply` when present, else the
//! generated sample at 100k Gaussians. Peers (Open3D, scikit-image) are compared side by
//! side by `scripts/bench-peers.sh`.

use anygs2mesh::camera::{Camera, OrbitSpec, orbit_cameras};
use anygs2mesh::fusion::{IncrementalMesher, MeshSettings, Tsdf, TsdfConfig};
use anygs2mesh::render::{DepthChoice, RenderSettings, render};
use anygs2mesh::scene::{GaussianScene, LoadOptions, load_scene};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use std::time::Duration;

fn scene() -> GaussianScene {
    let p = std::path::PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into()))
        .join("../shared/data/splats/stanford_bunny_100k.ply");
    match load_scene(&p, LoadOptions::default()) {
        Ok((s, _)) => s,
        Err(_) => anygs2mesh::synth::sample_scene().splats(&anygs2mesh::synth::SplatParams { count: 100_000, ..Default::default() }),
    }
}

fn cams(s: &GaussianScene, n: usize, w: u32, h: u32) -> Vec<Camera> {
    let (lo, hi) = s.robust_bounds(0.005);
    orbit_cameras(lo, hi, &OrbitSpec { count: n, width: w, height: h, ..Default::default() })
}

fn bench_render(c: &mut Criterion) {
    let s = scene();
    let mut g = c.benchmark_group("render_100k");
    g.sample_size(10).measurement_time(Duration::from_secs(6));
    for (w, h) in [(640u32, 480u32), (1600, 1200)] {
        let cam = cams(&s, 8, w, h).swap_remove(3);
        g.bench_with_input(BenchmarkId::from_parameter(format!("{w}x{h}")), &cam, |b, cam| b.iter(|| render(&s, cam, &RenderSettings::default())));
    }
    g.finish();
}

/// A volume that has integrated `n - 1` views, and the `n`-th view's depth and colour.
fn warm_volume(s: &GaussianScene, w: u32, h: u32, n: usize) -> (Tsdf, IncrementalMesher, Camera, Vec<f32>, Vec<f32>, MeshSettings) {
    let cs = cams(s, n, w, h);
    let (lo, hi) = s.robust_bounds(0.01);
    let mut cfg = TsdfConfig::for_extent((hi - lo).max_element(), 10.0);
    cfg.max_blocks = 1 << 22;
    let ms = MeshSettings::for_truncation(cfg.truncation);
    let mut tsdf = Tsdf::new(cfg).unwrap();
    let mut mesher = IncrementalMesher::new();
    let mut last = None;
    for (i, c) in cs.iter().enumerate() {
        let r = render(s, c, &RenderSettings::default());
        let d = r.masked_depth(DepthChoice::Median);
        if i + 1 == n {
            last = Some((c.clone(), d, r.rgb));
        } else {
            let rep = tsdf.integrate(c, &d, Some(&r.rgb)).unwrap();
            mesher.update(&tsdf, &rep.dirty, &ms);
        }
    }
    let (c, d, rgb) = last.unwrap();
    (tsdf, mesher, c, d, rgb, ms)
}

fn bench_fusion(c: &mut Criterion) {
    let s = scene();
    let mut g = c.benchmark_group("fusion");
    g.sample_size(10).measurement_time(Duration::from_secs(8));
    for (w, h) in [(640u32, 480u32), (1600, 1200)] {
        let (tsdf, mesher, cam, depth, rgb, ms) = warm_volume(&s, w, h, 12);
        g.bench_function(BenchmarkId::new("integrate_view", format!("{w}x{h}")), |b| {
            b.iter_batched_ref(|| tsdf.clone(), |t| t.integrate(&cam, &depth, Some(&rgb)).unwrap(), criterion::BatchSize::LargeInput)
        });
        let mut warm = tsdf.clone();
        g.bench_function(BenchmarkId::new("integrate_view_cache_warm", format!("{w}x{h}")), |b| b.iter(|| warm.integrate(&cam, &depth, Some(&rgb)).unwrap()));
        // `--free-space carve`: the same view also integrating every allocated block in its
        // frustum (the volume's twelve views around the scene), beside the band.
        let mut carving = tsdf.clone();
        g.bench_function(BenchmarkId::new("integrate_view_carving_cache_warm", format!("{w}x{h}")), |b| {
            b.iter(|| carving.integrate_carving(&cam, &depth, None, Some(&rgb)).unwrap())
        });
        let mut t2 = tsdf.clone();
        let rep = t2.integrate(&cam, &depth, Some(&rgb)).unwrap();
        g.bench_function(BenchmarkId::new("remesh_dirty_blocks", format!("{w}x{h}")), |b| {
            b.iter_batched_ref(|| mesher.clone(), |m| m.update(&t2, &rep.dirty, &ms), criterion::BatchSize::LargeInput)
        });
        // Marching cubes over the whole volume (what Open3D's extraction and scikit-image
        // do; `scripts/bench-peers.sh` compares them side by side).
        g.bench_function(BenchmarkId::new("full_mesh", format!("{w}x{h}")), |b| b.iter(|| IncrementalMesher::full(&t2, &ms)));
    }
    g.finish();
}

criterion_group!(benches, bench_render, bench_fusion);
criterion_main!(benches);
