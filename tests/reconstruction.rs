//! End-to-end reconstruction on real splats with ground truth (`../shared/data`) and on
//! the generated sample with its analytic ground truth.
//!
//! Bunny: orbit cameras at 256x256; ground truth normalised to its bounding box (centre
//! at the origin, longest side 1) and turned 180 degrees about z, as the data README says.
//! Targets: Chamfer <= 0.004 and F-score@0.01 >= 0.9 (a third-party pipeline: 0.0089 /
//! 0.73 at 128x128).

mod common;

use anygs2mesh::camera::{OrbitSpec, orbit_cameras};
use anygs2mesh::eval::{EvalSettings, MeshTransform, evaluate};
use anygs2mesh::fusion::{Mesh, read_mesh};
use anygs2mesh::scene::{GaussianScene, LoadOptions, load_scene};
use anygs2mesh::stream::{Reconstructor, SessionConfig, ViewFrame};

fn reconstruct(scene: GaussianScene, views: usize, res: u32) -> Mesh {
    let (lo, hi) = scene.robust_bounds(0.005);
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: views, width: res, height: res, ..Default::default() });
    let cfg = SessionConfig::for_scene(&scene, &cams);
    let mut s = Reconstructor::new(cfg).unwrap();
    s.set_scene(scene);
    for (i, c) in cams.into_iter().enumerate() {
        let r = s.push_view(ViewFrame { sequence: i as u64, camera: c, priors: None }).unwrap();
        assert!(r.depth_pixels > 0, "view {i} fused no depth");
    }
    s.mesh()
}

fn bunny_gt() -> Mesh {
    let mut gt = read_mesh(&common::data_dir().join("gt/stanford-bunny.obj")).unwrap();
    for t in ["unit-bbox", "diag:-1,-1,1"] {
        t.parse::<MeshTransform>().unwrap().apply(&mut gt);
    }
    gt
}

fn bunny(file: &str) {
    let (scene, _) = load_scene(&common::data_dir().join("splats").join(file), LoadOptions::default()).unwrap();
    let mesh = reconstruct(scene, 48, 256);
    let r = evaluate(&mesh, &bunny_gt(), &EvalSettings { samples: 100_000, threshold: 0.01, seed: 3 });
    eprintln!("{file}: {}", serde_json::to_string(&r).unwrap());
    assert!(r.chamfer <= 0.004, "{file}: Chamfer {} > 0.004", r.chamfer);
    assert!(r.fscore >= 0.9, "{file}: F-score {} < 0.9", r.fscore);
}

#[test]
fn bunny_10k_meets_the_quality_bar() {
    bunny("stanford_bunny_10k.ply");
}

#[test]
fn bunny_100k_meets_the_quality_bar() {
    bunny("stanford_bunny_100k.ply");
}

#[test]
fn real_capture_plant_meshes_into_a_non_empty_mesh() {
    let (scene, _) = load_scene(&common::data_dir().join("splats/plant.ply"), LoadOptions::default()).unwrap();
    let (lo, hi) = scene.robust_bounds(0.01);
    let mesh = reconstruct(scene, 24, 256);
    assert!(mesh.triangles.len() > 10_000, "{} triangles", mesh.triangles.len());
    // Most of the surface lies inside the scene's robust bounds (plus a margin).
    let m = (hi - lo) * 0.1;
    let inside = mesh.positions.iter().filter(|p| p.cmpge(lo - m).all() && p.cmple(hi + m).all()).count();
    assert!(inside as f32 > 0.9 * mesh.positions.len() as f32);
    assert!(mesh.colors.iter().any(|c| c[1] > 0.2), "the plant mesh carries colours");
}

#[test]
fn generated_sample_matches_its_analytic_ground_truth() {
    let synth = anygs2mesh::synth::sample_scene();
    let scene = synth.splats(&anygs2mesh::synth::SplatParams::default());
    let mesh = reconstruct(scene, 24, 256);
    let r = evaluate(&mesh, &synth.ground_truth(192), &EvalSettings { samples: 100_000, threshold: 0.01, seed: 5 });
    eprintln!("sample: {}", serde_json::to_string(&r).unwrap());
    assert!(r.chamfer <= 0.003 && r.fscore >= 0.97, "{r:?}");
    // Vertex colours follow the checker texture: both colours of the sphere appear.
    let reds = mesh.colors.iter().filter(|c| c[0] > 0.7 && c[1] < 0.45).count();
    let creams = mesh.colors.iter().filter(|c| c[0] > 0.85 && c[1] > 0.75).count();
    assert!(reds > 1000 && creams > 1000, "{reds} red, {creams} cream vertices");
}

/// The second median depth a render can carry (`alt_depth`) is the other definition's
/// depth of the very same Gaussian: equal, bit for bit, to a render with that definition
/// alone, while the primary plane is unchanged; and the two definitions do differ.
#[test]
fn the_alternative_median_depth_is_the_other_definition_of_the_same_gaussian() {
    use anygs2mesh::render::{GaussianDepth, RenderSettings, render};
    let (scene, _) = load_scene(&common::data_dir().join("splats/stanford_bunny_10k.ply"), LoadOptions::default()).unwrap();
    let (lo, hi) = scene.robust_bounds(0.005);
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: 3, width: 96, height: 80, ..Default::default() });
    for cam in &cams {
        let s = |depth, alt_depth| RenderSettings { depth, alt_depth, ..Default::default() };
        let both = render(&scene, cam, &s(GaussianDepth::Plane, Some(GaussianDepth::Center)));
        let plane = render(&scene, cam, &s(GaussianDepth::Plane, None));
        let centre = render(&scene, cam, &s(GaussianDepth::Center, None));
        assert!(plane.depth_median_alt.is_empty() && plane.masked_alt_median().is_none());
        assert_eq!(both.depth_median, plane.depth_median);
        assert_eq!(both.depth_median_alt, centre.depth_median);
        let differ = plane.depth_median.iter().zip(&centre.depth_median).filter(|(a, b)| (*a - *b).abs() > 1e-4).count();
        assert!(differ > 100, "plane and centre depth differ at only {differ} pixels");
    }
}
