//! The GPU path side by side with the CPU in one run: rendering (priors), TSDF
//! integration and marching cubes of the dirty blocks, milliseconds per view, on the same scene, views and depth maps.
//!
//! Scene: the Stanford bunny splat of `../shared/data` (100k Gaussians) if present, else
//! the generated sample (40k disks); 16 orbit views at 640x480; integration at extent/512
//! of the median depth. On a machine without a GPU the `wgpu` column is Mesa's lavapipe
//! (Vulkan on the CPU cores): a correctness path, not a fast one. The wgpu integration
//! runs as a session runs it (voxels read back on demand), with the read-back-every-view
//! mode beside it. The GPU render is also
//! broken down per stage (projection + scan, sort, compositing, readback).
//!
//! In a default build (the `gpu` feature) the network (the shipped weights) runs on the
//! same views on burn's CPU backend and on its wgpu backend, one after the other: ms per view over three
//! streamed views after a first one (which compiles the wgpu kernels), `D*` read back.
//!
//! Run: `cargo bench --bench gpu` (`cargo test` runs a smoke version: 2 views at 160x120;
//! a `--no-default-features` build leaves the network out).

use anygs2mesh::camera::{Camera, OrbitSpec, orbit_cameras};
use anygs2mesh::fusion::{IncrementalMesher, MeshSettings, Tsdf, TsdfConfig};
use anygs2mesh::gpu::{GpuContext, GpuIntegrator, GpuMesher, GpuRasterizer, GpuRenderTimings, ReadBack};
use anygs2mesh::render::{DepthChoice, RenderSettings, render};
use anygs2mesh::scene::{GaussianScene, LoadOptions, load_scene};
use std::time::Instant;

fn scene() -> (GaussianScene, &'static str) {
    let bunny = std::path::PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into()))
        .join("../shared/data/splats/stanford_bunny_100k.ply");
    match load_scene(&bunny, LoadOptions::default()) {
        Ok((s, _)) => (s, "stanford_bunny_100k"),
        Err(_) => (anygs2mesh::synth::sample_scene().splats(&Default::default()), "sample (40k)"),
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn main() {
    let smoke = !std::env::args().any(|a| a == "--bench");
    let (views, (w, h)) = if smoke { (2, (160, 120)) } else { (16, (640, 480)) };
    let (scene, name) = scene();
    let (lo, hi) = scene.robust_bounds(0.005);
    let cams: Vec<Camera> = orbit_cameras(lo, hi, &OrbitSpec { count: views, width: w, height: h, ..Default::default() });
    let ctx = GpuContext::shared().expect("a wgpu adapter (install mesa-vulkan-drivers for lavapipe)");
    let raster = GpuRasterizer::new(ctx.clone()).unwrap();
    let uploaded = raster.upload(&scene).unwrap();
    let s = RenderSettings::default();
    // Warm-up: shader compilation happens on the first dispatch of each pipeline.
    let _ = raster.render(&uploaded, &cams[0], &s).unwrap();

    let (mut cpu_render, mut gpu_render, mut stages, mut pairs) = (0.0, 0.0, GpuRenderTimings::default(), 0usize);
    let (mut depths, mut masks) = (vec![], vec![]);
    for c in &cams {
        let t = Instant::now();
        let out = render(&scene, c, &s);
        cpu_render += ms(t);
        let t = Instant::now();
        let (g, st) = raster.render_profiled(&uploaded, c, &s).unwrap();
        gpu_render += ms(t);
        pairs += g.intersections;
        stages.project_ms += st.project_ms;
        stages.sort_ms += st.sort_ms;
        stages.composite_ms += st.composite_ms;
        stages.readback_ms += st.readback_ms;
        depths.push((out.masked_depth(DepthChoice::Median), out.rgb));
        masks.push(out.mask);
    }
    let extent = (hi - lo).max_element();
    let cfg = TsdfConfig::for_extent(extent, 100.0 * extent);
    let (mut cpu_t, mut gpu_t) = (Tsdf::new(cfg).unwrap(), Tsdf::new(cfg).unwrap());
    // As a `--device wgpu` session runs it: voxels read back only on demand (marching
    // cubes reads the GPU's pool); the eager mode is timed beside it.
    let mut integrator = GpuIntegrator::new(ctx.clone()).unwrap();
    integrator.set_read_back(ReadBack::OnDemand);
    let mut eager = GpuIntegrator::new(ctx.clone()).unwrap();
    let mut eager_t = Tsdf::new(cfg).unwrap();
    let mut eager_fuse = 0.0;
    let mc = GpuMesher::new(ctx.clone()).unwrap();
    let ms_settings = MeshSettings::for_truncation(cfg.truncation);
    let (mut cpu_mesher, mut gpu_mesher) = (IncrementalMesher::new(), IncrementalMesher::new());
    let (mut cpu_fuse, mut gpu_fuse, mut voxels) = (0.0, 0.0, 0usize);
    let (mut cpu_mc, mut gpu_mc, mut dirty) = (0.0, 0.0, 0usize);
    for (c, (d, rgb)) in cams.iter().zip(&depths) {
        let t = Instant::now();
        let r = cpu_t.integrate(c, d, Some(rgb)).unwrap();
        cpu_fuse += ms(t);
        voxels += r.voxels_updated;
        dirty += r.dirty.len();
        let t = Instant::now();
        cpu_mesher.update(&cpu_t, &r.dirty, &ms_settings);
        cpu_mc += ms(t);
        let t = Instant::now();
        let g = integrator.integrate(&mut gpu_t, c, d, Some(rgb)).unwrap();
        gpu_fuse += ms(t);
        let t = Instant::now();
        eager.integrate(&mut eager_t, c, d, Some(rgb)).unwrap();
        eager_fuse += ms(t);
        let t = Instant::now();
        gpu_mesher.apply(mc.mesh(&mut integrator, &gpu_t, &g.dirty, &ms_settings).unwrap());
        gpu_mc += ms(t);
    }
    let t = Instant::now();
    integrator.download(&mut gpu_t).unwrap();
    let download = ms(t);
    let n = views as f64;
    println!("scene {name} ({} Gaussians), {views} views at {w}x{h}, voxel extent/512; wgpu adapter: {}", scene.len(), ctx.describe());
    println!("| stage | cpu ms/view | wgpu ms/view | wgpu / cpu |");
    println!("| --- | --- | --- | --- |");
    println!(
        "| render (priors; {:.0}k Gaussian-tile pairs/view) | {:.1} | {:.1} | {:.2}x |",
        pairs as f64 / n / 1e3,
        cpu_render / n,
        gpu_render / n,
        gpu_render / cpu_render
    );
    println!(
        "| TSDF integration ({:.0}k voxel updates/view, {} blocks) | {:.1} | {:.1} | {:.2}x |",
        voxels as f64 / n / 1e3,
        cpu_t.block_count(),
        cpu_fuse / n,
        gpu_fuse / n,
        gpu_fuse / cpu_fuse
    );
    println!("| ... TSDF integration reading every changed block back (`ReadBack::EveryView`) | | {:.1} | {:.2}x |", eager_fuse / n, eager_fuse / cpu_fuse);
    println!("| ... reading the whole volume back once at the end (`download`) | | {download:.1} ms in all | |");
    println!(
        "| marching cubes of the dirty blocks ({:.0} blocks/view; {:.0}k triangles at the end) | {:.1} | {:.1} | {:.2}x |",
        dirty as f64 / n,
        cpu_mesher.triangle_count() as f64 / 1e3,
        cpu_mc / n,
        gpu_mc / n,
        gpu_mc / cpu_mc
    );
    #[cfg(feature = "gpu")]
    {
        let timed = if smoke { 1 } else { 3 };
        let [cpu_model, gpu_model] = model_ms(&scene, &cams, &depths, &masks, timed);
        println!(
            "| the network (shipped weights, `--depth model`; {timed} streamed views after a first) | {cpu_model:.0} | {gpu_model:.0} | {:.2}x |",
            gpu_model / cpu_model
        );
    }
    #[cfg(not(feature = "gpu"))]
    let _ = &masks;
    println!(
        "wgpu render stages, ms/view: projection + scan {:.1}, sort {:.1}, compositing {:.1}, readback {:.1}",
        stages.project_ms / n,
        stages.sort_ms / n,
        stages.composite_ms / n,
        stages.readback_ms / n
    );
}

/// The network's ms per view on burn's CPU and wgpu backends: views `1..=timed` of one
/// stream (view 0 warms up: the wgpu backend compiles its kernels there), `D*` read back
/// to the host as a session needs it for fusion. A backend that fails (an adapter's
/// allocation limit) gives NaN, its error printed.
#[cfg(feature = "gpu")]
fn model_ms(scene: &GaussianScene, cams: &[Camera], views: &[(Vec<f32>, Vec<f32>)], masks: &[Vec<bool>], timed: usize) -> [f64; 2] {
    use anygs2mesh::model::{ModelDevice, ModelError, StreamState, ViewInput, default_weights, util, weights};
    let path = default_weights();
    let run = |dev: ModelDevice| -> Result<f64, ModelError> {
        let net = weights::load(&path, dev.device()?)?;
        let ctx = net.encode_scene(scene, 0)?;
        let mut state = StreamState::new(&net.config);
        let mut total = 0.0;
        for (i, c) in cams.iter().enumerate().take(timed + 1) {
            let view = ViewInput { camera: c, rgb: &views[i].1, depth: &views[i].0, mask: &masks[i], expected: &[] };
            let t = Instant::now();
            let p = net.forward_view(&view, &ctx, &mut state)?;
            util::try_to_vec(p.depth)?;
            if i > 0 {
                total += ms(t);
            }
        }
        Ok(total / timed as f64)
    };
    [ModelDevice::Cpu, ModelDevice::Wgpu].map(|dev| {
        run(dev).unwrap_or_else(|e| {
            println!("the network on {dev:?}: {e}");
            f64::NAN
        })
    })
}
