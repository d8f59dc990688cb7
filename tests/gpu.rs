//! The GPU path equals the CPU: the WGSL rasterizer against `render::render` (and gsplat's
//! golden image), the WGSL TSDF integration against `Tsdf::integrate`, voxel for voxel,
//! and the meshes marching cubes makes of both.
//!
//! Runs on every machine: the test command installs Mesa's lavapipe (a Vulkan driver on
//! the CPU) where no GPU is present; these tests fail, naming the adapters found, when no
//! wgpu adapter exists at all.

mod common;

use anygs2mesh::camera::{Camera, OrbitSpec, orbit_cameras};
use anygs2mesh::fusion::{FreeSpace, GridSpace, IncrementalMesher, MeshSettings, Tsdf, TsdfConfig};
use anygs2mesh::gpu::{GpuContext, GpuIntegrator, GpuRasterizer};
use anygs2mesh::render::{GaussianDepth, RenderOutput, RenderSettings, render};
use anygs2mesh::scene::{GaussianScene, LoadOptions, load_scene};
use anygs2mesh::synth::{SplatParams, sample_scene};
use glam::{Mat3, Vec3};
use std::sync::Arc;

fn gpu() -> Arc<GpuContext> {
    let ctx = GpuContext::shared().unwrap_or_else(|e| panic!("{e} (the test command installs mesa-vulkan-drivers for a CPU adapter)"));
    eprintln!("adapter: {}", ctx.describe());
    ctx
}

fn bounds(s: &GaussianScene) -> (Vec3, Vec3) {
    s.means.iter().fold((Vec3::splat(f32::MAX), Vec3::splat(f32::MIN)), |(lo, hi), &m| (lo.min(m), hi.max(m)))
}

/// Per-plane agreement of two renders of the same view.
struct Agreement {
    rgb_max: f32,
    alpha_max: f32,
    /// Share of pixels whose median depth differs by more than 1e-4 relative (the
    /// Gaussian at the 0.5 crossing may differ where the transmittance lands on 0.5).
    median_off: f64,
    expected_max_rel: f32,
    normal_max: f32,
    mask_off: f64,
    alt_off: f64,
}

fn agreement(a: &RenderOutput, b: &RenderOutput) -> Agreement {
    let n = a.pixels();
    let max_diff = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
    let off = |x: &[f32], y: &[f32]| x.iter().zip(y).filter(|(p, q)| (*p - *q).abs() > 1e-4 * p.abs().max(1e-3)).count() as f64 / n as f64;
    let expected_max_rel = a
        .depth_expected
        .iter()
        .zip(&b.depth_expected)
        .zip(&a.alpha)
        .filter(|(_, a)| **a > 0.05)
        .map(|((p, q), _)| (p - q).abs() / p.abs().max(1e-3))
        .fold(0f32, f32::max);
    Agreement {
        rgb_max: max_diff(&a.rgb, &b.rgb),
        alpha_max: max_diff(&a.alpha, &b.alpha),
        median_off: off(&a.depth_median, &b.depth_median),
        expected_max_rel,
        normal_max: a
            .normal
            .iter()
            .zip(&b.normal)
            .zip(a.alpha.iter().flat_map(|&v| [v; 3]))
            .filter(|(_, a)| *a > 0.05)
            .map(|((p, q), _)| (p - q).abs())
            .fold(0f32, f32::max),
        mask_off: a.mask.iter().zip(&b.mask).filter(|(p, q)| p != q).count() as f64 / n as f64,
        alt_off: off(&a.depth_median_alt, &b.depth_median_alt),
    }
}

fn assert_same_render(name: &str, cpu: &RenderOutput, gpu: &RenderOutput) {
    assert_eq!((cpu.width, cpu.height), (gpu.width, gpu.height));
    assert_eq!(cpu.visible, gpu.visible, "{name}: Gaussians surviving culling");
    assert_eq!(cpu.intersections, gpu.intersections, "{name}: Gaussian-tile pairs");
    assert_eq!(cpu.depth_median_alt.len(), gpu.depth_median_alt.len(), "{name}: second median plane");
    let covered = cpu.alpha.iter().filter(|&&a| a > 0.5).count();
    assert!(covered > cpu.pixels() / 20, "{name}: the view is nearly empty ({covered} pixels)");
    let g = agreement(cpu, gpu);
    eprintln!(
        "{name}: rgb {:.2e}, alpha {:.2e}, median off {:.4}%, expected {:.2e} rel, normal {:.2e}, mask off {:.4}%, alt off {:.4}%",
        g.rgb_max,
        g.alpha_max,
        100.0 * g.median_off,
        g.expected_max_rel,
        g.normal_max,
        100.0 * g.mask_off,
        100.0 * g.alt_off
    );
    // Measured on lavapipe: colour 5e-7, expected depth 2e-6 relative, no median or mask
    // pixel off; the bounds leave room for other drivers' exp and division.
    assert!(g.rgb_max < 1e-4 && g.alpha_max < 1e-4, "{name}: colour/alpha differ by {} / {}", g.rgb_max, g.alpha_max);
    assert!(g.median_off < 1e-3 && g.alt_off < 1e-3, "{name}: median depth differs on {:.3}% / {:.3}% of pixels", 100.0 * g.median_off, 100.0 * g.alt_off);
    assert!(g.expected_max_rel < 1e-4, "{name}: expected depth differs by {} relative", g.expected_max_rel);
    assert!(g.normal_max < 1e-3, "{name}: normals differ by {}", g.normal_max);
    assert!(g.mask_off < 1e-3, "{name}: masks differ on {:.3}% of pixels", 100.0 * g.mask_off);
}

#[test]
fn rasterizer_matches_the_cpu_on_the_sample_scene_for_every_depth_model() {
    let ctx = gpu();
    let raster = GpuRasterizer::new(ctx).unwrap();
    let scene = sample_scene().splats(&SplatParams { count: 30_000, ..Default::default() });
    let uploaded = raster.upload(&scene).unwrap();
    let (lo, hi) = bounds(&scene);
    // Odd sizes: partial tiles on the right and bottom.
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: 5, width: 203, height: 157, ..Default::default() });
    for (depth, alt) in [(GaussianDepth::Plane, Some(GaussianDepth::Center)), (GaussianDepth::Center, None), (GaussianDepth::Peak, Some(GaussianDepth::Plane))]
    {
        let s = RenderSettings { depth, alt_depth: alt, background: [0.1, 0.2, 0.3], ..Default::default() };
        for cam in &cams[..3] {
            let (c, g) = (render(&scene, cam, &s), raster.render(&uploaded, cam, &s).unwrap());
            assert_same_render(&format!("{depth:?} {}", cam.name), &c, &g);
        }
    }
}

#[test]
fn rasterizer_matches_the_cpu_on_a_real_capture_and_gsplat_with_sh_degree_3() {
    let ctx = gpu();
    let raster = GpuRasterizer::new(ctx).unwrap();
    let (scene, _) = load_scene(&common::data_dir().join("splats/plant.ply"), LoadOptions::default()).unwrap();
    let uploaded = raster.upload(&scene).unwrap();
    let (lo, hi) = bounds(&scene);
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: 4, width: 320, height: 240, ..Default::default() });
    let s = RenderSettings::default();
    for cam in &cams[..2] {
        let (c, g) = (render(&scene, cam, &s), raster.render(&uploaded, cam, &s).unwrap());
        assert_same_render(&format!("plant {}", cam.name), &c, &g);
    }
    // gsplat's golden image (brush's reference case, SH degree 3): the same 1e-5 bound the
    // CPU meets.
    let t = common::read_safetensors(&common::data_dir().join("golden/basic_case.safetensors"));
    let n = t["means"].shape[0];
    let v3 = |k: &str, i: usize| Vec3::from_slice(&t[k].data[3 * i..3 * i + 3]);
    let q = &t["quats"].data;
    let golden = GaussianScene {
        means: (0..n).map(|i| v3("means", i)).collect(),
        scales: (0..n).map(|i| v3("scales", i).exp()).collect(),
        rotations: (0..n).map(|i| anygs2mesh::scene::quat_from_wxyz_normalized(q[4 * i], q[4 * i + 1], q[4 * i + 2], q[4 * i + 3])).collect(),
        opacities: t["opacities"].data.iter().map(|&o| 1.0 / (1.0 + (-o).exp())).collect(),
        sh_degree: 3,
        sh: t["coeffs"].data.chunks_exact(3).map(|v| [v[0], v[1], v[2]]).collect(),
    };
    let cam = Camera::from_cam_to_world("golden".into(), 123, 82, [61.5, 61.5, 61.5, 41.0], Mat3::IDENTITY, Vec3::new(0.123, 0.456, -8.0));
    let out = raster.render(&raster.upload(&golden).unwrap(), &cam, &RenderSettings::default()).unwrap();
    assert_same_render("golden basic_case", &render(&golden, &cam, &RenderSettings::default()), &out);
    let img = &t["out_img"];
    let mut worst = 0f32;
    for p in 0..82 * 123 {
        for ch in 0..3 {
            worst = worst.max((out.rgb[3 * p + ch] - img.data[4 * p + ch]).abs());
        }
        worst = worst.max((out.alpha[p] - img.data[4 * p + 3]).abs());
    }
    eprintln!("golden basic_case on the GPU: worst {worst}");
    assert!(worst <= 1e-5, "GPU vs gsplat: max abs difference {worst}");
}

/// Integrates `views` into a CPU and a GPU volume, view by view; compares reports and
/// voxels after each, and the meshes at the end.
fn integrate_both(cfg: TsdfConfig, cams: &[Camera], depths: &[Vec<f32>], colors: &[Vec<f32>], mid: impl Fn(&mut Tsdf, &mut Tsdf, usize)) -> (Tsdf, Tsdf) {
    integrate_both_weighted(cfg, cams, depths, None, colors, mid)
}

/// [`integrate_both`] with per-pixel integration weights (one map per view).
fn integrate_both_weighted(
    cfg: TsdfConfig,
    cams: &[Camera],
    depths: &[Vec<f32>],
    weights: Option<&[Vec<f32>]>,
    colors: &[Vec<f32>],
    mid: impl Fn(&mut Tsdf, &mut Tsdf, usize),
) -> (Tsdf, Tsdf) {
    integrate_both_as(cfg, cams, depths, weights, colors, FreeSpace::Band, mid)
}

/// [`integrate_both_weighted`] with the voxels a view updates chosen by `free_space`.
fn integrate_both_as(
    cfg: TsdfConfig,
    cams: &[Camera],
    depths: &[Vec<f32>],
    weights: Option<&[Vec<f32>]>,
    colors: &[Vec<f32>],
    free_space: FreeSpace,
    mid: impl Fn(&mut Tsdf, &mut Tsdf, usize),
) -> (Tsdf, Tsdf) {
    let mut integrator = GpuIntegrator::new(gpu()).unwrap();
    let (mut cpu, mut gpu_t) = (Tsdf::new(cfg).unwrap(), Tsdf::new(cfg).unwrap());
    for (i, cam) in cams.iter().enumerate() {
        mid(&mut cpu, &mut gpu_t, i);
        let w = weights.map(|w| w[i].as_slice());
        let a = match free_space {
            FreeSpace::Band => cpu.integrate_weighted(cam, &depths[i], w, Some(&colors[i])).unwrap(),
            FreeSpace::Carve => cpu.integrate_carving(cam, &depths[i], w, Some(&colors[i])).unwrap(),
        };
        let b = integrator.integrate_view(&mut gpu_t, cam, &depths[i], w, Some(&colors[i]), free_space).unwrap();
        assert_eq!((a.blocks_touched, a.blocks_allocated), (b.blocks_touched, b.blocks_allocated), "view {i}");
        let rel = (a.voxels_updated as f64 - b.voxels_updated as f64).abs() / a.voxels_updated.max(1) as f64;
        assert!(a.voxels_updated > 1000 && rel < 1e-4, "view {i}: voxel updates {} vs {}", a.voxels_updated, b.voxels_updated);
        let same_dirty = a.dirty.iter().filter(|k| b.dirty.binary_search_by_key(&(k.x, k.y, k.z), |k| (k.x, k.y, k.z)).is_ok()).count();
        assert!(same_dirty as f64 >= 0.999 * a.dirty.len() as f64 && b.dirty.len() <= a.dirty.len() + a.dirty.len() / 1000 + 1, "view {i}: dirty blocks");
        compare_voxels(&cpu, &gpu_t, i);
    }
    (cpu, gpu_t)
}

fn compare_voxels(a: &Tsdf, b: &Tsdf, view: usize) {
    assert_eq!(a.block_keys(), b.block_keys(), "view {view}: allocated blocks");
    let (mut voxels, mut weight_off, mut sdf_max, mut color_max) = (0usize, 0usize, 0f32, 0f32);
    let trunc = a.config().truncation;
    for k in a.block_keys() {
        let (x, y) = (a.block(k).unwrap(), b.block(k).unwrap());
        for i in 0..512 {
            if x.weight[i] == 0.0 && y.weight[i] == 0.0 {
                continue;
            }
            voxels += 1;
            if x.weight[i] != y.weight[i] {
                weight_off += 1;
                continue;
            }
            sdf_max = sdf_max.max((x.sdf[i] - y.sdf[i]).abs() / trunc);
            for c in 0..3 {
                color_max = color_max.max((x.rgbw[i][c] - y.rgbw[i][c]).abs());
            }
        }
    }
    assert!(voxels > 1000, "view {view}: {voxels} observed voxels");
    assert!((weight_off as f64) < 1e-4 * voxels as f64 + 1.0, "view {view}: {weight_off} of {voxels} voxels got a different weight");
    assert!(sdf_max < 1e-4 && color_max < 1e-4, "view {view}: sdf differs by {sdf_max} truncations, colour by {color_max}");
}

fn views(scene: &GaussianScene, n: usize) -> (Vec<Camera>, Vec<Vec<f32>>, Vec<Vec<f32>>) {
    let (lo, hi) = bounds(scene);
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: n, width: 160, height: 120, ..Default::default() });
    let renders: Vec<RenderOutput> = cams.iter().map(|c| render(scene, c, &RenderSettings::default())).collect();
    let depths = renders.iter().map(|r| r.masked_depth(anygs2mesh::render::DepthChoice::Median)).collect();
    let colors = renders.into_iter().map(|r| r.rgb).collect();
    (cams, depths, colors)
}

#[test]
fn tsdf_integration_matches_the_cpu_voxel_for_voxel_and_meshes_alike() {
    let scene = sample_scene().splats(&SplatParams { count: 20_000, ..Default::default() });
    let (cams, depths, colors) = views(&scene, 6);
    let cfg = TsdfConfig::for_extent(4.0, 10.0);
    let (cpu, gpu_t) = integrate_both(cfg, &cams, &depths, &colors, |_, _, _| {});
    let ms = MeshSettings::for_truncation(cfg.truncation);
    let (a, b) = (IncrementalMesher::full(&cpu, &ms).snapshot().assemble(), IncrementalMesher::full(&gpu_t, &ms).snapshot().assemble());
    eprintln!("meshes: {} vs {} triangles", a.triangles.len(), b.triangles.len());
    assert!(a.triangles.len() > 10_000);
    let rel = (a.triangles.len() as f64 - b.triangles.len() as f64).abs() / a.triangles.len() as f64;
    assert!(rel < 1e-3, "triangle counts {} vs {}", a.triangles.len(), b.triangles.len());
    // Same voxels up to rounding: the vertices (sorted) move by rounding only.
    let sorted = |m: &anygs2mesh::fusion::Mesh| {
        let mut v: Vec<[f32; 3]> = m.positions.iter().map(|p| p.to_array()).collect();
        v.sort_by(|p, q| p.partial_cmp(q).unwrap());
        v
    };
    let (va, vb) = (sorted(&a), sorted(&b));
    assert_eq!(va.len(), vb.len());
    let far = va.iter().zip(&vb).filter(|(p, q)| (Vec3::from(**p) - Vec3::from(**q)).length() > 0.01 * cfg.voxel_size).count();
    eprintln!("{far} of {} vertices differ by more than 1 % of a voxel", va.len());
    assert!((far as f64) < 1e-3 * va.len() as f64, "{far} of {} GPU vertices are off the CPU's", va.len());
}

#[test]
fn weighted_tsdf_integration_matches_the_cpu() {
    // Per-pixel weights as the network's confidence gives them (0 where a pixel is cut,
    // fractions, up to 2), on views whose depth is also 0 at some weight-0 pixels only.
    let scene = sample_scene().splats(&SplatParams { count: 20_000, ..Default::default() });
    let (cams, depths, colors) = views(&scene, 4);
    let weights: Vec<Vec<f32>> =
        depths.iter().enumerate().map(|(k, d)| (0..d.len()).map(|i| [0.0, 0.4, 1.0, 1.3, 2.0][(i * 3 + i / 160 + k) % 5]).collect()).collect();
    let mut cfg = TsdfConfig::for_extent(4.0, 10.0);
    cfg.max_weight = 5.0;
    let (cpu, _) = integrate_both_weighted(cfg, &cams, &depths, Some(&weights), &colors, |_, _, _| {});
    // The weights took effect: the volume differs from the unweighted one.
    let (plain, _) = integrate_both(cfg, &cams, &depths, &colors, |_, _, _| {});
    let k = cpu.block_keys()[cpu.block_keys().len() / 2];
    let (a, b) = (cpu.block(k).unwrap(), plain.block(k).unwrap());
    assert!((0..512).any(|i| a.weight[i] != b.weight[i]), "the weights changed nothing in block {k}");
}

#[test]
fn carving_integration_matches_the_cpu_and_carves() {
    // A floater patch in front of the sample's objects in the first view; the later views
    // see through it. Carving on the GPU gives the CPU's voxels, and differs from the band.
    let scene = sample_scene().splats(&SplatParams { count: 20_000, ..Default::default() });
    let (cams, mut depths, colors) = views(&scene, 4);
    let (w, h) = (cams[0].width as usize, cams[0].height as usize);
    let near = depths[0].iter().copied().filter(|&d| d > 0.0).fold(f32::INFINITY, f32::min);
    for y in h / 3..h / 2 {
        for x in w / 3..w / 2 {
            depths[0][y * w + x] = 0.6 * near;
        }
    }
    let cfg = TsdfConfig::for_extent(4.0, 10.0);
    let (carved, _) = integrate_both_as(cfg, &cams, &depths, None, &colors, FreeSpace::Carve, |_, _, _| {});
    let (band, _) = integrate_both(cfg, &cams, &depths, &colors, |_, _, _| {});
    assert_eq!(carved.block_keys(), band.block_keys(), "carving allocates nothing");
    let changed: usize =
        band.block_keys().iter().map(|&k| (0..512).filter(|&i| carved.block(k).unwrap().weight[i] != band.block(k).unwrap().weight[i]).count()).sum();
    assert!(changed > 1000, "carving changed only {changed} voxels");
    // With a mesh weight bound (weight-only updates above it leave a block clean) the GPU
    // reports the CPU's dirty blocks (checked view by view inside), and the voxels are
    // those of the unbounded volume.
    let (bounded, _) = integrate_both_as(TsdfConfig { mesh_weight_bound: 1.0, ..cfg }, &cams, &depths, None, &colors, FreeSpace::Carve, |_, _, _| {});
    for k in carved.block_keys() {
        let (p, q) = (carved.block(k).unwrap(), bounded.block(k).unwrap());
        assert!(p.sdf == q.sdf && p.weight == q.weight && p.rgbw == q.rgbw, "block {k}: the bound changed voxels");
    }
}

#[test]
fn tsdf_integration_matches_in_a_contracted_grid_and_after_a_regrid() {
    let scene = sample_scene().splats(&SplatParams { count: 20_000, ..Default::default() });
    let (cams, depths, colors) = views(&scene, 4);
    // The region cuts through the scene: blocks on both sides, warped and affine.
    let mut cfg = TsdfConfig::for_extent(1.5, 10.0);
    cfg.space = GridSpace::Contracted { centre: Vec3::new(-0.2, 0.0, 0.1), radius: 0.35 };
    integrate_both(cfg, &cams, &depths, &colors, |cpu, gpu_t, i| {
        // Before the third view the region grows (the volume is resampled on the CPU:
        // the GPU pool must notice and upload it again).
        if i == 2 {
            let space = GridSpace::Contracted { centre: Vec3::new(-0.1, 0.0, 0.1), radius: 0.6 };
            cpu.regrid(space).unwrap();
            gpu_t.regrid(space).unwrap();
        }
    });
}

#[test]
fn gpu_integration_keeps_the_volume_when_the_budget_is_exceeded() {
    let scene = sample_scene().splats(&SplatParams { count: 5_000, ..Default::default() });
    let (cams, depths, colors) = views(&scene, 2);
    let mut cfg = TsdfConfig::for_extent(1.5, 10.0);
    let mut integrator = GpuIntegrator::new(gpu()).unwrap();
    let mut t = Tsdf::new(cfg).unwrap();
    let first = integrator.integrate(&mut t, &cams[0], &depths[0], Some(&colors[0])).unwrap();
    cfg.max_blocks = t.block_count() + 1;
    t.set_max_blocks(cfg.max_blocks);
    let before: Vec<f32> = t.block_keys().iter().flat_map(|k| t.block(*k).unwrap().sdf).collect();
    let e = integrator.integrate(&mut t, &cams[1], &depths[1], Some(&colors[1])).unwrap_err();
    assert!(e.to_string().contains("block budget"), "{e}");
    let after: Vec<f32> = t.block_keys().iter().flat_map(|k| t.block(*k).unwrap().sdf).collect();
    assert_eq!(before, after);
    assert!(first.voxels_updated > 0);
    // Wrong sizes are errors naming the camera, as on the CPU.
    let e = integrator.integrate(&mut t, &cams[0], &depths[0][..10], None).unwrap_err();
    assert!(e.to_string().contains(&cams[0].name), "{e}");
}

/// Streams `cams` through a default session (`SessionConfig::for_scene`) of `scene` on
/// `device`; the session after the last view.
fn streamed_session(scene: &GaussianScene, cams: &[Camera], device: anygs2mesh::gpu::ComputeDevice) -> anygs2mesh::stream::Reconstructor {
    use anygs2mesh::stream::{Reconstructor, SessionConfig, ViewFrame};
    let mut cfg = SessionConfig::for_scene(scene, cams);
    cfg.device = device;
    let mut s = Reconstructor::new(cfg).unwrap();
    s.set_scene(scene.clone());
    for (i, c) in cams.iter().enumerate() {
        s.push_view(ViewFrame { sequence: i as u64, camera: c.clone(), priors: None }).unwrap();
    }
    s
}

/// The meshes of one session on the CPU and on wgpu are alike: Chamfer against `gt`
/// within 1 %, triangle counts within 0.1 %. Returns the CPU's Chamfer.
fn assert_meshes_alike(cpu: &anygs2mesh::fusion::Mesh, wgpu: &anygs2mesh::fusion::Mesh, gt: &anygs2mesh::fusion::Mesh) -> f64 {
    use anygs2mesh::eval::{EvalSettings, evaluate};
    let settings = EvalSettings { threshold: 0.01, ..Default::default() };
    let (a, b) = (evaluate(cpu, gt, &settings), evaluate(wgpu, gt, &settings));
    eprintln!("cpu: {} triangles, Chamfer {:.5}; wgpu: {} triangles, Chamfer {:.5}", cpu.triangles.len(), a.chamfer, wgpu.triangles.len(), b.chamfer);
    assert!(!cpu.triangles.is_empty() && (a.chamfer - b.chamfer).abs() < 0.01 * a.chamfer, "Chamfer {} (cpu) vs {} (wgpu)", a.chamfer, b.chamfer);
    let rel = (cpu.triangles.len() as f64 - wgpu.triangles.len() as f64).abs() / cpu.triangles.len() as f64;
    assert!(rel < 1e-3, "triangles {} vs {}", cpu.triangles.len(), wgpu.triangles.len());
    a.chamfer
}

#[test]
fn a_session_on_wgpu_meshes_like_one_on_the_cpu() {
    use anygs2mesh::gpu::ComputeDevice;
    let _ = gpu();
    let synth = sample_scene();
    let scene = synth.splats(&SplatParams { count: 20_000, ..Default::default() });
    let (lo, hi) = bounds(&scene);
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: 8, width: 160, height: 120, ..Default::default() });
    let (cpu, wgpu) = (streamed_session(&scene, &cams, ComputeDevice::Cpu).mesh(), streamed_session(&scene, &cams, ComputeDevice::Wgpu).mesh());
    let chamfer = assert_meshes_alike(&cpu, &wgpu, &synth.ground_truth(128));
    assert!(chamfer < 0.01, "Chamfer {chamfer}");
}

#[test]
fn a_rendering_oriented_splat_is_rebuilt_at_its_coarser_voxel_on_wgpu_as_on_the_cpu() {
    use anygs2mesh::gpu::ComputeDevice;
    use anygs2mesh::stream::{Agreement, SessionConfig};
    let _ = gpu();
    let synth = sample_scene();
    let scene = common::in_fog(&synth.splats(&SplatParams { count: 20_000, ..Default::default() }), 6000);
    let (lo, hi) = bounds(&scene);
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: 18, width: 96, height: 96, ..Default::default() });
    let coarse = SessionConfig::for_scene(&scene, &cams).rendering_voxel.expect("96x96 views plan a coarser voxel");
    let mesh_on = |device| {
        let s = streamed_session(&scene, &cams, device);
        assert_eq!(s.verdict(), Agreement::Low);
        assert_eq!(s.config().tsdf.voxel_size, coarse, "{device:?}: rebuilt at the coarser voxel");
        s.mesh()
    };
    let (cpu, wgpu) = (mesh_on(ComputeDevice::Cpu), mesh_on(ComputeDevice::Wgpu));
    assert_meshes_alike(&cpu, &wgpu, &synth.ground_truth(128));
}

#[test]
fn the_command_line_renders_and_meshes_on_wgpu_and_names_the_adapter() {
    let _ = gpu();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let run = |args: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_anygs2mesh")).args(args).output().unwrap();
        assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let sample = d.join("sample");
    run(&["sample", "-o", sample.to_str().unwrap()]);
    let scene = sample.join("scene.ply");
    let err = run(&["render", scene.to_str().unwrap(), "--orbit", "4", "--resolution", "96x64", "--device", "wgpu", "-o", d.join("r").to_str().unwrap()]);
    assert!(err.contains("device: wgpu on "), "the adapter is named: {err}");
    let png = image::open(d.join("r/rgb.png")).unwrap();
    assert_eq!((png.width(), png.height()), (96, 64));
    let (cpu, wgpu) = (d.join("cpu.ply"), d.join("wgpu.ply"));
    for (device, out) in [("cpu", &cpu), ("wgpu", &wgpu)] {
        let err = run(&[
            "mesh",
            scene.to_str().unwrap(),
            // Four views: the network on lavapipe costs about 3 s a view (12.8 s here
            // against 22.6 s for eight), and four already run the KV cache over past views.
            "--orbit",
            "4",
            "--resolution",
            "128x128",
            "--depth",
            "model",
            "--device",
            device,
            "-o",
            out.to_str().unwrap(),
        ]);
        // The network: without burn's wgpu backend it runs on the CPU, said once, and
        // rendering and fusion still run on wgpu.
        let note = err.matches("the network runs on the CPU").count();
        assert_eq!(note, usize::from(device == "wgpu" && !cfg!(feature = "gpu")), "{err}");
    }
    let (a, b) = (anygs2mesh::fusion::read_mesh(&cpu).unwrap(), anygs2mesh::fusion::read_mesh(&wgpu).unwrap());
    // An adapter that is not there: a clear error naming the ones that are, no output.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_anygs2mesh"))
        .args(["mesh", scene.to_str().unwrap(), "--orbit", "4", "--device", "wgpu", "-o", d.join("none.ply").to_str().unwrap()])
        .env("WGPU_ADAPTER_NAME", "no-such-gpu")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("no-such-gpu") && err.contains("adapters found:"), "{err}");
    assert!(!d.join("none.ply").exists());
    let rel = (a.triangles.len() as f64 - b.triangles.len() as f64).abs() / a.triangles.len() as f64;
    assert!(a.triangles.len() > 1000 && rel < 1e-3, "triangles {} (cpu) vs {} (wgpu)", a.triangles.len(), b.triangles.len());
    // `fit --device wgpu`: names the adapter, records the device in its report.
    let photo = d.join("photo");
    run(&["photo-scene", "--mesh", "sample", "-o", photo.to_str().unwrap(), "--views", "4", "--resolution", "32x32", "--render-only"]);
    let fitted = d.join("fitted.ply");
    let images = photo.join("images");
    let cams = photo.join("cameras.json");
    let err =
        run(&["fit", images.to_str().unwrap(), "--cameras", cams.to_str().unwrap(), "-o", fitted.to_str().unwrap(), "--iterations", "20", "--device", "wgpu"]);
    assert!(err.contains("device: wgpu on "), "the adapter is named: {err}");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("fitted.fit.json")).unwrap()).unwrap();
    assert_eq!(report["device"], "wgpu", "{report}");
    assert_eq!(report["iterations"], 20);
}

/// Every block mesh of `gpu` equals the CPU mesher's of the same volume: the same blocks,
/// vertex keys and triangles (topology exact), positions and colours up to rounding.
fn assert_same_block_meshes(tsdf: &Tsdf, gpu: &IncrementalMesher, settings: &MeshSettings, what: &str) -> usize {
    let cpu = IncrementalMesher::full(tsdf, settings);
    assert_eq!(cpu.block_keys(), gpu.block_keys(), "{what}: blocks with triangles");
    let vs = tsdf.config().voxel_size;
    let (mut pos, mut col) = (0f32, 0f32);
    for k in cpu.block_keys() {
        let (a, b) = (cpu.block(k).unwrap(), gpu.block(k).unwrap());
        assert_eq!(a.keys, b.keys, "{what}: vertex edges of block {k}");
        assert_eq!(a.triangles, b.triangles, "{what}: triangles of block {k}");
        for (p, q) in a.positions.iter().zip(&b.positions) {
            pos = pos.max((*p - *q).abs().max_element());
        }
        for (p, q) in a.colors.iter().zip(&b.colors) {
            col = col.max((0..3).map(|c| (p[c] - q[c]).abs()).fold(0.0, f32::max));
        }
    }
    eprintln!(
        "{what}: {} triangles in {} blocks; positions differ by {:.2e} voxels at most, colours by {col:.2e}",
        cpu.triangle_count(),
        cpu.block_count(),
        pos / vs
    );
    assert!(pos < 1e-3 * vs && col < 1e-4, "{what}: positions differ by {pos} (voxel {vs}), colours by {col}");
    cpu.triangle_count()
}

#[test]
fn gpu_marching_cubes_equals_the_cpu_mesher_block_for_block() {
    use anygs2mesh::gpu::GpuMesher;
    let scene = sample_scene().splats(&SplatParams { count: 20_000, ..Default::default() });
    let (cams, depths, colors) = views(&scene, 5);
    let ctx = gpu();
    let mc = GpuMesher::new(ctx.clone()).unwrap();
    // A uniform grid in one page; a contracted grid over pages of 64 blocks (the gather
    // path), regridded on the CPU after the third view (the pool must be re-uploaded).
    let mut contracted = TsdfConfig::for_extent(1.5, 10.0);
    contracted.space = GridSpace::Contracted { centre: Vec3::new(-0.2, 0.0, 0.1), radius: 0.35 };
    for (name, cfg, page_blocks) in [("uniform", TsdfConfig::for_extent(4.0, 10.0), None), ("contracted, 64-block pages", contracted, Some(64))] {
        let mut pool = match page_blocks {
            None => GpuIntegrator::new(ctx.clone()).unwrap(),
            Some(n) => GpuIntegrator::with_page_blocks(ctx.clone(), n).unwrap(),
        };
        let mut t = Tsdf::new(cfg).unwrap();
        let ms = MeshSettings::for_truncation(cfg.truncation);
        let mut inc = IncrementalMesher::new();
        for (i, cam) in cams.iter().enumerate() {
            if page_blocks.is_some() && i == 3 {
                t.regrid(GridSpace::Contracted { centre: Vec3::new(-0.1, 0.0, 0.1), radius: 0.6 }).unwrap();
                inc = IncrementalMesher::new();
                inc.apply(mc.mesh(&mut pool, &t, &t.block_keys(), &ms).unwrap());
                assert_same_block_meshes(&t, &inc, &ms, &format!("{name}, after the regrid"));
            }
            let r = pool.integrate(&mut t, cam, &depths[i], Some(&colors[i])).unwrap();
            // Incremental: only the dirty blocks are meshed on the GPU.
            inc.apply(mc.mesh(&mut pool, &t, &r.dirty, &ms).unwrap());
            assert_same_block_meshes(&t, &inc, &ms, &format!("{name}, view {i}"));
        }
        if page_blocks.is_some() {
            assert!(t.block_count() > 64 * 3, "{name}: {} blocks fill only a few pages", t.block_count());
        }
        // Other settings over the whole volume: a weight threshold and no jump test.
        let strict = MeshSettings { min_weight: 3.0, max_crossing_jump: f32::INFINITY };
        let mut all = IncrementalMesher::new();
        all.apply(mc.mesh(&mut pool, &t, &t.block_keys(), &strict).unwrap());
        let tris = assert_same_block_meshes(&t, &all, &strict, &format!("{name}, min weight 3, no jump test"));
        assert!(tris > 5_000, "{name}: {tris} triangles");
    }
}

#[test]
fn on_demand_read_back_keeps_the_voxels_on_the_gpu_until_downloaded() {
    use anygs2mesh::gpu::{GpuMesher, ReadBack};
    let scene = sample_scene().splats(&SplatParams { count: 20_000, ..Default::default() });
    let (cams, depths, colors) = views(&scene, 4);
    let ctx = gpu();
    let cfg = TsdfConfig::for_extent(4.0, 10.0);
    let (mut eager, mut lazy) = (GpuIntegrator::new(ctx.clone()).unwrap(), GpuIntegrator::with_page_blocks(ctx.clone(), 128).unwrap());
    lazy.set_read_back(ReadBack::OnDemand);
    let mc = GpuMesher::new(ctx).unwrap();
    let ms = MeshSettings::for_truncation(cfg.truncation);
    let (mut a, mut b) = (Tsdf::new(cfg).unwrap(), Tsdf::new(cfg).unwrap());
    let mut inc = IncrementalMesher::new();
    for (i, cam) in cams.iter().enumerate() {
        eager.integrate(&mut a, cam, &depths[i], Some(&colors[i])).unwrap();
        let r = lazy.integrate(&mut b, cam, &depths[i], Some(&colors[i])).unwrap();
        assert!(lazy.pending_blocks() > 0, "view {i}: the changed blocks wait on the GPU");
        // The CPU copy is behind (allocated blocks only, zero voxels on the first view)...
        if i == 0 {
            assert!(b.block_keys().iter().all(|k| b.block(*k).unwrap().weight.iter().all(|&w| w == 0.0)), "nothing came back yet");
        }
        // ... while marching cubes on the GPU sees the newest voxels.
        inc.apply(mc.mesh(&mut lazy, &b, &r.dirty, &ms).unwrap());
        assert_eq!(IncrementalMesher::full(&a, &ms).canonical_triangles(), inc.canonical_triangles(), "view {i}: the GPU mesh is the eager volume's");
        if i == 1 {
            // A download midway, then more views on top of it.
            lazy.download(&mut b).unwrap();
            assert_eq!(lazy.pending_blocks(), 0);
            compare_exact(&a, &b, i);
        }
    }
    lazy.download(&mut b).unwrap();
    compare_exact(&a, &b, cams.len());
    assert!(b.block_count() > 3 * 128, "the volume spans several pages ({} blocks)", b.block_count());
    // Changing the CPU volume under pending GPU blocks is refused, naming the loss.
    lazy.integrate(&mut b, &cams[0], &depths[0], Some(&colors[0])).unwrap();
    b.regrid(GridSpace::Contracted { centre: Vec3::ZERO, radius: 3.0 }).unwrap();
    let e = lazy.download(&mut b).unwrap_err();
    assert!(e.to_string().contains("not read back"), "{e}");
}

/// Two volumes integrated by the same kernel: equal bit for bit.
fn compare_exact(a: &Tsdf, b: &Tsdf, view: usize) {
    assert_eq!(a.block_keys(), b.block_keys(), "view {view}: allocated blocks");
    for k in a.block_keys() {
        let (x, y) = (a.block(k).unwrap(), b.block(k).unwrap());
        assert!(x.sdf == y.sdf && x.weight == y.weight && x.rgbw == y.rgbw, "view {view}: block {k} differs");
    }
}

// ---- The differentiable render's compositing and its backward (fit --device wgpu) ----

fn all_grads(g: &anygs2mesh::render::grad::Gradients<f32>) -> Vec<(&'static str, Vec<f32>)> {
    let flat2 = |v: &[[f32; 2]]| v.iter().flatten().copied().collect::<Vec<_>>();
    let flat3 = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<_>>();
    vec![
        ("mean2d", flat2(&g.mean2d)),
        ("conic", flat3(&g.conic)),
        ("weight", g.weight.clone()),
        ("means", flat3(&g.params.means)),
        ("log_scales", flat3(&g.params.log_scales)),
        ("quats", g.params.quats.iter().flatten().copied().collect()),
        ("opacity_logits", g.params.opacity_logits.clone()),
        ("sh", flat3(&g.params.sh)),
    ]
}

/// Random Gaussians in front of a camera at z = -2 (some behind it, some translucent, some
/// opaque enough to stop the transmittance), SH degree 3.
fn random_gaussians(n: usize, seed: u64) -> anygs2mesh::render::grad::GaussianParams<f32> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
    let mut p = anygs2mesh::render::grad::GaussianParams::<f32>::zeros(0);
    for i in 0..n {
        p.means.push([rng.random_range(-1.3..1.3), rng.random_range(-1.0..1.0), rng.random_range(-2.5..3.0)]);
        p.log_scales.push(std::array::from_fn(|_| rng.random_range(-4.0f32..-1.8)));
        p.quats.push(std::array::from_fn(|_| rng.random_range(-1.0..1.0)));
        p.opacity_logits.push(if i % 3 == 0 { rng.random_range(2.0..6.0) } else { rng.random_range(-3.0..1.0) });
        for _ in 0..anygs2mesh::render::grad::SH_STORED {
            p.sh.push(std::array::from_fn(|_| rng.random_range(-0.6..0.6)));
        }
    }
    p
}

#[test]
fn differentiable_compositing_and_its_backward_on_the_gpu_equal_the_cpu() {
    use anygs2mesh::gpu::GpuTileRaster;
    use anygs2mesh::render::grad::{self, GradSettings};
    use rand::{Rng, SeedableRng};
    let raster = GpuTileRaster::new(gpu()).unwrap();
    let params = random_gaussians(4000, 7);
    // 150 x 90: partial tiles on the right and bottom edges.
    let cam = Camera::from_cam_to_world("grad".into(), 150, 90, [120.0, 120.0, 74.0, 46.0], Mat3::IDENTITY, Vec3::new(0.03, -0.02, -2.0));
    let settings = GradSettings { render: RenderSettings { background: [0.2, 0.5, 0.7], ..Default::default() }, ..Default::default() };
    let cpu = grad::forward(&params, &cam, &settings);
    let gpu_fwd = grad::forward_with(&params, &cam, &settings, &raster).unwrap();
    let npx = (cam.width * cam.height) as usize;
    assert!(cpu.intersections() > 20 * npx / 256, "a busy image: {} intersections", cpu.intersections());
    let stopped = cpu.final_transmittance().iter().filter(|&&t| t < 0.05).count();
    assert!(stopped > npx / 20, "some pixels reach the transmittance stop: {stopped}");
    let rgb_max = cpu.rgb.iter().zip(&gpu_fwd.rgb).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    let t_max = cpu.final_transmittance().iter().zip(gpu_fwd.final_transmittance()).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    let last_off = cpu.last_contributor().iter().zip(gpu_fwd.last_contributor()).filter(|(a, b)| a != b).count();
    eprintln!("forward: rgb max diff {rgb_max:.2e}, final T max diff {t_max:.2e}, last contributor differs on {last_off} of {npx} pixels");
    assert!(rgb_max < 1e-4 && t_max < 1e-4, "rgb {rgb_max}, T {t_max}");
    assert!(last_off * 1000 <= npx, "last contributor differs on {last_off} pixels");
    // The backward from the same forward (the CPU's), so only the backward is compared.
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(9);
    let v_rgb: Vec<f32> = (0..3 * npx).map(|_| rng.random_range(-1.0..1.0)).collect();
    let v_alpha: Vec<f32> = (0..npx).map(|_| rng.random_range(-1.0..1.0)).collect();
    for alpha in [None, Some(v_alpha.as_slice())] {
        let a = grad::backward(&params, &cpu, &v_rgb, alpha);
        let b = grad::backward_with(&params, &cpu, &v_rgb, alpha, &raster).unwrap();
        for ((name, x), (_, y)) in all_grads(&b).into_iter().zip(all_grads(&a)) {
            common::assert_close(&format!("{name} (alpha gradient: {})", alpha.is_some()), &x, &y, common::Tolerance::OfScale(2e-4));
        }
        // Deterministic on the device.
        let again = grad::backward_with(&params, &cpu, &v_rgb, alpha, &raster).unwrap();
        assert_eq!(again.params, b.params, "the GPU's gradients repeat bit for bit");
    }
}

#[test]
fn gpu_gradients_match_gsplat_on_the_reference_cases() {
    use anygs2mesh::gpu::GpuTileRaster;
    use anygs2mesh::render::grad::{self, GradSettings, SplatExtent, ViewDirGradient};
    let raster = GpuTileRaster::new(gpu()).unwrap();
    for case in ["tiny_case", "basic_case"] {
        let t = common::read_safetensors(&common::data_dir().join("golden/grads").join(format!("{case}_grads.safetensors")));
        let params = common::golden_params(&t);
        // The reference's conventions: constant view direction, three-sigma tiles.
        let settings =
            GradSettings { render: RenderSettings::default(), sh_degree: 3, view_dir: ViewDirGradient::Detached, extent: SplatExtent::ThreeSigmaTiles };
        let cam = common::golden_camera();
        let fwd = grad::forward_with(&params, &cam, &settings, &raster).unwrap();
        let npx = 82 * 123;
        let img = &t["out_img"].data;
        let ours: Vec<f32> = (0..npx).flat_map(|p| [fwd.rgb[3 * p], fwd.rgb[3 * p + 1], fwd.rgb[3 * p + 2], fwd.alpha[p]]).collect();
        common::assert_close(&format!("{case} out_img"), &ours, img, common::Tolerance::Abs(1e-5));
        let v = &t["v_out_img"].data;
        let v_rgb: Vec<f32> = (0..npx).flat_map(|p| [v[4 * p], v[4 * p + 1], v[4 * p + 2]]).collect();
        let v_alpha: Vec<f32> = (0..npx).map(|p| v[4 * p + 3]).collect();
        let g = grad::backward_with(&params, &fwd, &v_rgb, Some(&v_alpha), &raster).unwrap();
        let flat = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<_>>();
        // gsplat's own values, with the CPU path's absolute tolerances (tests/gradients.rs).
        for (name, ours, key, atol) in [
            ("v_xy", g.mean2d.iter().flatten().copied().collect::<Vec<_>>(), "v_xy", 1e-6f32),
            ("v_conics", flat(&g.conic), "v_conics", 1e-5),
            ("v_means", flat(&g.params.means), "v_means", 1e-5),
            ("v_scales", flat(&g.params.log_scales), "v_scales", 1e-5),
            ("v_quats", g.params.quats.iter().flatten().copied().collect(), "v_quats", 1e-5),
            ("v_opacities", g.params.opacity_logits.clone(), "v_opacities", 1e-5),
            ("v_coeffs", flat(&g.params.sh), "v_coeffs", 1e-5),
        ] {
            common::assert_close(&format!("{case} {name}"), &ours, &t[key].data, common::Tolerance::Abs(atol));
        }
    }
}

#[test]
fn fitting_on_the_gpu_follows_the_cpu_step_for_step() {
    use anygs2mesh::fit::dataset::FitView;
    use anygs2mesh::fit::{FitConfig, Fitter, init};
    use anygs2mesh::gpu::ComputeDevice;
    use anygs2mesh::synth::photo::{self, PhotoSpec, Surface};
    let _ = gpu();
    let mut object = sample_scene().ground_truth(48);
    photo::normalize_mesh(&mut object);
    let (texture, _) = photo::scene_textures(11);
    let surfaces = [Surface { mesh: &object, texture, specular: 0.3, is_object: true }];
    let views: Vec<FitView> = photo::photo_cameras(&PhotoSpec { views: 8, width: 56, height: 48, ..Default::default() })
        .into_iter()
        .map(|camera| {
            let v = photo::render_view(&surfaces, &camera);
            FitView { camera, image: v.rgb, path: Default::default() }
        })
        .collect();
    let points = init::random_frustum_points(&views, 2000, 5);
    let config = FitConfig { iterations: 40, test_every: 4, seed: 3, ..Default::default() };
    let start = init::gaussians_from_points(&points);
    let mut cpu = Fitter::new(config.clone(), &views, start.clone()).unwrap();
    let mut wgpu = Fitter::new(config, &views, start.clone()).unwrap();
    wgpu.set_device(ComputeDevice::Wgpu).unwrap();
    assert_eq!(wgpu.device(), ComputeDevice::Wgpu);
    let mut worst = 0f32;
    while !cpu.done() {
        let (a, b) = (cpu.step(&views).unwrap(), wgpu.step(&views).unwrap());
        worst = worst.max((a.loss - b.loss).abs() / a.loss);
    }
    let moved = cpu.params.means.iter().zip(&start.means).filter(|(m, p)| (glam::Vec3::from_array(**m) - glam::Vec3::from_array(**p)).length() > 1e-5).count();
    let gap =
        cpu.params.means.iter().zip(&wgpu.params.means).map(|(a, b)| (glam::Vec3::from_array(*a) - glam::Vec3::from_array(*b)).length()).fold(0f32, f32::max);
    let (sa, sb) = (cpu.evaluate(&views).unwrap(), wgpu.evaluate(&views).unwrap());
    eprintln!(
        "40 steps: loss differs by at most {worst:.2e} (relative); {moved} means moved; mean positions differ by {gap:.2e}; held-out PSNR {:.3} vs {:.3}",
        sa.mean_psnr, sb.mean_psnr
    );
    assert!(moved > points.len() / 4, "the fit moved the Gaussians ({moved})");
    assert!(worst < 1e-3, "loss differs by {worst}");
    assert!(gap < 1e-3, "positions differ by {gap}");
    assert!((sa.mean_psnr - sb.mean_psnr).abs() < 0.05, "PSNR {} vs {}", sa.mean_psnr, sb.mean_psnr);
}
