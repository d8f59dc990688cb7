//! Fitting speed: iterations per second at 256x256 for 20k / 50k / 100k Gaussians on this
//! machine, with the share of each part (forward render, L1 + SSIM with its gradient,
//! backward render, Adam + density bookkeeping).
//!
//! Scene: a photometric scene generated in-process (the sample's shapes in the textured
//! room, 16 views). Two kinds of Gaussians at each count, densification off so the count
//! stays fixed: `converged` (splats on the object's and room's surfaces, as a fitted
//! scene ends up: small, mostly opaque) and `random_init` (`fit`'s initialisation: random
//! points in the cameras' frusta with nearest-neighbour scales, opacity 0.1: large and
//! translucent, so every pixel composites hundreds of them; the slowest case).
//! No peer runs beside it: gsplat's PyTorch path rasterizes through a CUDA kernel, so there
//! is no CPU gsplat trainer to time (see the README).
//!
//! `FIT_BENCH_DEVICES=cpu,wgpu` times each case on both devices side by side (`fit
//! --device`: the compositing and its backward on the wgpu adapter, the rest on the CPU);
//! `FIT_BENCH_CASES=converged:20000,random_init:20000` picks cases.
//!
//! Output: one JSON line per case (also written to `$FIT_BENCH_OUT/ours.json` when set,
//! with the scenes, cameras and images).

use anygs2mesh::fit::dataset::FitView;
use anygs2mesh::fit::{FitConfig, Fitter, init};
use anygs2mesh::gpu::ComputeDevice;
use anygs2mesh::render::grad::GaussianParams;
use anygs2mesh::synth::photo::{self, PhotoSpec, Surface};
use rand::SeedableRng;
use std::time::Instant;

fn views() -> Vec<FitView> {
    let mut object = anygs2mesh::synth::sample_scene().ground_truth(64);
    photo::normalize_mesh(&mut object);
    let room = photo::room_mesh();
    let (to, tr) = photo::scene_textures(3);
    let surfaces =
        [Surface { mesh: &object, texture: to, specular: 0.35, is_object: true }, Surface { mesh: &room, texture: tr, specular: 0.0, is_object: false }];
    photo::photo_cameras(&PhotoSpec { views: 16, width: 256, height: 256, ..Default::default() })
        .into_iter()
        .map(|camera| {
            let v = photo::render_view(&surfaces, &camera);
            FitView { camera, image: v.rgb, path: Default::default() }
        })
        .collect()
}

fn main() {
    // `cargo bench` passes --bench; `cargo test --all-targets` does not: then a smoke run
    // (two iterations of the smallest case) checks the benchmark still works.
    let full = std::env::args().any(|a| a == "--bench");
    let views = views();
    let out_dir = std::env::var_os("FIT_BENCH_OUT").map(std::path::PathBuf::from);
    let iters: u32 = if full { std::env::var("FIT_BENCH_ITERS").ok().and_then(|s| s.parse().ok()).unwrap_or(40) } else { 2 };
    let mut rows = vec![];
    let mut object = anygs2mesh::synth::sample_scene().ground_truth(64);
    photo::normalize_mesh(&mut object);
    let (to, tr) = photo::scene_textures(3);
    let mut world = object.clone();
    world.colors = object.positions.iter().map(|p| to.at(*p)).collect();
    let room = photo::room_mesh();
    let base = world.positions.len() as u32;
    world.colors.extend(room.positions.iter().map(|p| tr.at(*p)));
    world.positions.extend(&room.positions);
    world.triangles.extend(room.triangles.iter().map(|t| t.map(|i| i + base)));
    let all: &[(&str, usize)] = if full {
        &[("converged", 20_000), ("converged", 50_000), ("converged", 100_000), ("random_init", 20_000), ("random_init", 50_000), ("random_init", 100_000)]
    } else {
        &[("converged", 20_000)]
    };
    let picked: Vec<(String, usize)> = match std::env::var("FIT_BENCH_CASES") {
        Ok(list) => list
            .split(',')
            .map(|c| {
                let (k, n) = c.split_once(':').expect("FIT_BENCH_CASES: kind:count,...");
                (k.to_string(), n.parse().expect("FIT_BENCH_CASES: a count"))
            })
            .collect(),
        Err(_) => all.iter().map(|(k, n)| (k.to_string(), *n)).collect(),
    };
    let devices: Vec<ComputeDevice> = std::env::var("FIT_BENCH_DEVICES")
        .unwrap_or_else(|_| "cpu".into())
        .split(',')
        .map(|d| <ComputeDevice as clap::ValueEnum>::from_str(d, true).expect("FIT_BENCH_DEVICES: cpu and/or wgpu"))
        .collect();
    // Each case on every device in turn (side by side in one run).
    let runs: Vec<(&str, usize, ComputeDevice)> = picked.iter().flat_map(|(k, n)| devices.iter().map(move |&d| (k.as_str(), *n, d))).collect();
    for (kind, n, device) in runs {
        let params = if kind == "converged" {
            // Splats on the surfaces (object and room), as a fitted scene ends up.
            let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(n as u64);
            GaussianParams::from_scene(&anygs2mesh::train::data::splat_mesh(&world, n, &mut rng))
        } else {
            // `fit`'s initialisation: large, translucent, everywhere (the slowest case).
            init::gaussians_from_points(&init::random_frustum_points(&views, n, 1))
        };
        // A long nominal run: no densification within the timed steps; SH degree 3 from
        // the start is forced by the schedule of a 1000-iteration run being past it.
        let config = FitConfig { iterations: 1_000_000, test_every: 0, max_sh_degree: 3, ..Default::default() };
        let mut fitter = Fitter::new(config, &views, params).unwrap();
        fitter.set_device(device).unwrap();
        fitter.schedule.sh_every = 1;
        fitter.schedule.densify_from = u32::MAX;
        // Warm-up (allocations, page faults), then the timed steps.
        for _ in 0..3 {
            fitter.step(&views).unwrap();
        }
        let mut parts = [0f64; 4];
        let t = Instant::now();
        for _ in 0..iters {
            let r = fitter.step(&views).unwrap();
            for k in 0..4 {
                parts[k] += r.times[k];
            }
        }
        let total = t.elapsed().as_secs_f64();
        // The product forward pass (RGB, alpha, depths, normals) on the same Gaussians and
        // view, for scale, and the work per pixel.
        let scene = fitter.scene();
        let cam = &views[1].camera;
        let tr = Instant::now();
        let reps = 5;
        let mut inter = 0;
        for _ in 0..reps {
            inter = anygs2mesh::render::render(&scene, cam, &Default::default()).intersections;
        }
        let product_ms = 1e3 * tr.elapsed().as_secs_f64() / reps as f64;
        let row = serde_json::json!({
            "scene": kind,
            "device": format!("{device:?}").to_lowercase(),
            "gaussians": fitter.params.len(),
            "resolution": "256x256",
            "threads": rayon::current_num_threads(),
            "iterations": iters,
            "iterations_per_second": iters as f64 / total,
            "ms_per_iteration": 1e3 * total / iters as f64,
            "product_render_ms": product_ms,
            "tile_intersections": inter,
            "ms": {"forward": 1e3 * parts[0] / iters as f64, "loss_ssim": 1e3 * parts[1] / iters as f64, "backward": 1e3 * parts[2] / iters as f64, "optimizer": 1e3 * parts[3] / iters as f64},
        });
        println!("{row}");
        rows.push(row);
        if let Some(d) = &out_dir {
            std::fs::create_dir_all(d).unwrap();
            if device == ComputeDevice::Cpu {
                anygs2mesh::scene::write_inria_ply(&fitter.scene(), &d.join(format!("scene_{kind}_{n}.ply"))).unwrap();
            }
        }
    }
    if let Some(d) = &out_dir {
        let cams: Vec<_> = views.iter().map(|v| v.camera.clone()).collect();
        anygs2mesh::camera::write_cameras_json(&cams, &d.join("cameras.json")).unwrap();
        for (i, v) in views.iter().enumerate() {
            anygs2mesh::render::write_npy_f32(&d.join(format!("image_{i:03}.npy")), &[256, 256, 3], &v.image).unwrap();
        }
        std::fs::write(d.join("ours.json"), serde_json::to_string_pretty(&rows).unwrap()).unwrap();
    }
}
