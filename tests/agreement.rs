//! The automatic fusion settings follow what the multi-view check keeps (`--free-space
//! auto`, `MinWeight::Auto`). A surface-like splat (the sample as mesh-to-splat disks)
//! keeps the band and the threshold of 3, and meshes exactly as with `--free-space band`.
//! The same object in a fog is found rendering-oriented after 16 views. The fog is
//! thousands of faint, large Gaussians through its box, so where a pixel's transmittance
//! crosses one half depends on the ray, and the previous views do not agree. From then on
//! that session is fused with carving and meshed from weight 1.5.

mod common;

use anygs2mesh::camera::{Camera, OrbitSpec, orbit_cameras};
use anygs2mesh::fusion::Mesh;
use anygs2mesh::scene::GaussianScene;
use anygs2mesh::stream::agreement::DECIDE_AFTER;
use anygs2mesh::stream::{Agreement, FreeSpaceRule, Reconstructor, SessionConfig, StepReport, ViewFrame};

fn object() -> GaussianScene {
    anygs2mesh::synth::sample_scene().splats(&anygs2mesh::synth::SplatParams { count: 20_000, ..Default::default() })
}

fn cameras(scene: &GaussianScene) -> Vec<Camera> {
    let (lo, hi) = scene.robust_bounds(0.005);
    orbit_cameras(lo, hi, &OrbitSpec { count: 24, width: 128, height: 128, ..Default::default() })
}

/// Streams every camera through a session of `scene` with `free_space`; the step reports
/// and the final mesh.
fn run(scene: &GaussianScene, cams: &[Camera], free_space: FreeSpaceRule) -> (Vec<StepReport>, Mesh, f32) {
    let mut cfg = SessionConfig::for_scene(scene, cams);
    cfg.free_space = free_space;
    let mut s = Reconstructor::new(cfg).unwrap();
    s.set_scene(scene.clone());
    let reports = cams
        .iter()
        .enumerate()
        .map(|(i, c)| s.push_view(ViewFrame { sequence: i as u64, camera: c.clone(), priors: None }).unwrap_or_else(|e| panic!("view {i}: {e}")))
        .collect();
    (reports, s.mesh(), s.config().mesh.min_weight)
}

#[test]
fn a_surface_like_splat_keeps_the_band_and_meshes_as_before() {
    let scene = object();
    let cams = cameras(&scene);
    let (auto, mesh, min_weight) = run(&scene, &cams, FreeSpaceRule::Auto);
    let (_, band_mesh, band_min_weight) = run(&scene, &cams, FreeSpaceRule::Band);
    let n = DECIDE_AFTER as usize;
    assert!(auto[..n - 1].iter().all(|r| r.agreement == Agreement::Undecided));
    assert!(auto[n - 1..].iter().all(|r| r.agreement == Agreement::High), "{:?}", auto.iter().map(|r| r.agreement).collect::<Vec<_>>());
    assert_eq!((min_weight, band_min_weight), (3.0, 3.0));
    assert_eq!(mesh.positions, band_mesh.positions);
    assert_eq!(mesh.triangles, band_mesh.triangles);
}

#[test]
fn a_rendering_oriented_splat_is_fused_with_carving_and_meshed_from_weight_one_and_a_half() {
    let scene = common::in_fog(&object(), 6000);
    let cams = cameras(&scene);
    let (auto, _, min_weight) = run(&scene, &cams, FreeSpaceRule::Auto);
    let (band, _, band_min_weight) = run(&scene, &cams, FreeSpaceRule::Band);
    let n = DECIDE_AFTER as usize;
    assert!(auto[..n - 1].iter().all(|r| r.agreement == Agreement::Undecided));
    assert!(auto[n - 1..].iter().all(|r| r.agreement == Agreement::Low), "{:?}", auto.iter().map(|r| r.agreement).collect::<Vec<_>>());
    // `band` reaches the same verdict (the check does not depend on the fusion) but keeps
    // its free space; the threshold follows the verdict under either.
    assert!(band[n - 1..].iter().all(|r| r.agreement == Agreement::Low));
    assert_eq!((min_weight, band_min_weight), (1.5, 1.5));
    // Up to the verdict the two sessions are the same; after it the automatic one carves:
    // each view also updates the frustum's other blocks.
    for (i, (a, b)) in auto.iter().zip(&band).enumerate() {
        if i < n {
            assert_eq!((a.blocks_touched, a.voxels_updated), (b.blocks_touched, b.voxels_updated), "view {i}");
        } else {
            assert!(a.blocks_touched > b.blocks_touched, "view {i}: {} blocks touched, band {}", a.blocks_touched, b.blocks_touched);
        }
    }
}

/// Streams `cams` through a session of `scene` with `cfg`; the voxel after each view and
/// the final mesh.
fn voxels_and_mesh(scene: &GaussianScene, cams: &[Camera], cfg: SessionConfig) -> (Vec<f32>, Mesh) {
    let mut s = Reconstructor::new(cfg).unwrap();
    s.set_scene(scene.clone());
    let voxels = cams
        .iter()
        .enumerate()
        .map(|(i, c)| {
            s.push_view(ViewFrame { sequence: i as u64, camera: c.clone(), priors: None }).unwrap_or_else(|e| panic!("view {i}: {e}"));
            s.config().tsdf.voxel_size
        })
        .collect();
    (voxels, s.mesh())
}

#[test]
fn a_rendering_oriented_splat_is_rebuilt_at_half_the_views_pixel_as_if_it_had_been_known_from_the_start() {
    let scene = common::in_fog(&object(), 6000);
    let cams = cameras(&scene);
    let cfg = SessionConfig::for_scene(&scene, &cams);
    let fine = cfg.tsdf.voxel_size;
    // 128x128 views of a unit object resolve less than its region's extent / 512.
    let coarse = cfg.rendering_voxel.expect("a coarser voxel is planned");
    assert!(coarse > 1.5 * fine, "{coarse} vs {fine}");
    let (voxels, mesh) = voxels_and_mesh(&scene, &cams, cfg.clone());
    let n = DECIDE_AFTER as usize;
    assert!(voxels[..n - 1].iter().all(|&v| v == fine), "{voxels:?}");
    assert!(voxels[n - 1..].iter().all(|&v| v == coarse), "{voxels:?}");
    // The same splat given as rendering-oriented (`--splat rendering`): that voxel, and
    // carving, from the first view. The rebuilt volume integrated the first 16 views
    // again at that voxel with carving, so the two end with the same mesh.
    let given = SessionConfig { splat: anygs2mesh::stream::SplatKind::Rendering, ..cfg };
    let (given_voxels, given_mesh) = voxels_and_mesh(&scene, &cams, given);
    assert!(given_voxels.iter().all(|&v| v == coarse), "{given_voxels:?}");
    assert!(!mesh.triangles.is_empty());
    assert_eq!(mesh.positions, given_mesh.positions);
    assert_eq!(mesh.triangles, given_mesh.triangles);
}

#[test]
fn a_surface_like_splat_keeps_the_finer_voxel() {
    let scene = object();
    let cams = cameras(&scene);
    let cfg = SessionConfig::for_scene(&scene, &cams);
    let fine = cfg.tsdf.voxel_size;
    assert!(cfg.rendering_voxel.is_some_and(|v| v > fine), "{:?} vs {fine}: the test shows nothing", cfg.rendering_voxel);
    let (voxels, _) = voxels_and_mesh(&scene, &cams, cfg.clone());
    assert!(voxels.iter().all(|&v| v == fine), "{voxels:?}");
    // An explicit voxel (`--voxel-size`) is final.
    let mut explicit = cfg;
    explicit.set_voxel_size(fine);
    assert_eq!(explicit.rendering_voxel, None);
}
