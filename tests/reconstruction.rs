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

/// `--depth photometric` through a session, on priors from outside with known geometry:
/// the exact textured render of a sphere in a room, its depth pushed 2 % towards the
/// camera on the object in every view (as a fitted Gaussian lying off the surface is, the
/// same from every view). `consistent` fuses that wrong surface (the views agree on it);
/// the photometric sweep brings the fused depth back to where the images agree.
#[test]
fn the_photometric_sweep_moves_a_consistently_wrong_prior_to_the_surface_the_images_agree_on() {
    use anygs2mesh::depth::{ConsistencySpec, DepthMode};
    use anygs2mesh::render::RenderOutput;
    use anygs2mesh::stream::roi::RoiSource;
    use anygs2mesh::stream::{Background, RegionOfInterest};
    use anygs2mesh::synth::Primitive;
    use anygs2mesh::synth::photo::{PhotoSpec, Surface, normalize_mesh, photo_cameras, render_view, room_mesh, scene_textures};
    let mut obj = Primitive::Sphere { centre: glam::Vec3::ZERO, radius: 0.5 }.mesh(64);
    normalize_mesh(&mut obj);
    let room = room_mesh();
    let (to, tr) = scene_textures(3);
    let surfaces = [Surface { mesh: &obj, texture: to, specular: 0.0, is_object: true }, Surface { mesh: &room, texture: tr, specular: 0.0, is_object: false }];
    let cams = photo_cameras(&PhotoSpec { views: 24, width: 192, height: 144, ..Default::default() });
    let views: Vec<_> = cams.iter().map(|c| render_view(&surfaces, c)).collect();
    // (mean relative error over object pixels fused, their count, the fraction within 0.5 % of the truth)
    let run = |depth: DepthMode| -> (f64, usize, f64) {
        let roi = RegionOfInterest { lo: glam::Vec3::splat(-0.6), hi: glam::Vec3::splat(0.6), source: RoiSource::Given };
        let mut cfg = SessionConfig::for_region(roi, Background::Drop, None, &cams);
        cfg.depth = depth;
        let mut s = Reconstructor::new(cfg).unwrap();
        let (mut err, mut n, mut close) = (0f64, 0usize, 0usize);
        for (i, (cam, v)) in cams.iter().zip(&views).enumerate() {
            let px = v.depth.len();
            let prior: Vec<f32> = v.depth.iter().zip(&v.object_coverage).map(|(&d, &o)| if o == 1.0 { d * 0.98 } else { d }).collect();
            let priors = RenderOutput {
                width: cam.width,
                height: cam.height,
                rgb: v.rgb.clone(),
                alpha: vec![1.0; px],
                // Haze in front of the object (the expected depth 5 % nearer than the median):
                // where the render is sure (expected = median) the sweep leaves a pixel alone.
                depth_expected: prior.iter().zip(&v.object_coverage).map(|(&d, &o)| if o == 1.0 { d * 0.95 } else { d }).collect(),
                depth_median: prior.clone(),
                depth_median_alt: vec![],
                normal: vec![0.0; 3 * px],
                mask: prior.iter().map(|&d| d > 0.0).collect(),
                visible: 0,
                intersections: 0,
            };
            s.push_view(ViewFrame { sequence: i as u64, camera: cam.clone(), priors: Some(priors) }).unwrap();
            // The second half of the stream (enough earlier views to compare against).
            if i >= 12 {
                for ((&f, &t), &o) in s.last_fused_depth().iter().zip(&v.depth).zip(&v.object_coverage) {
                    if o == 1.0 && f > 0.0 {
                        err += ((f - t).abs() / t) as f64;
                        n += 1;
                        close += usize::from((f - t).abs() < 0.005 * t);
                    }
                }
            }
        }
        (err / n.max(1) as f64, n, close as f64 / n.max(1) as f64)
    };
    let (e_cons, n_cons, c_cons) = run(DepthMode::Consistent(ConsistencySpec::default()));
    let (e_photo, n_photo, c_photo) = run(DepthMode::Consistent(ConsistencySpec { photometric: Some(Default::default()), ..Default::default() }));
    assert!(e_cons > 0.018 && c_cons < 0.01, "consistent keeps the views' common 2 % error: {e_cons}, {c_cons} within 0.5 %");
    // (Where the texture is smooth at this size a 2 % error is about a pixel of parallax and
    // the images do not clearly disagree: those pixels keep the prior. Measured: 0.0119.)
    assert!(e_photo < 0.7 * e_cons, "photometric: mean relative depth error {e_photo} on {n_photo} object pixels; consistent {e_cons} on {n_cons}");
    assert!(c_photo > 0.25, "{c_photo} of the fused object pixels within 0.5 % of the truth");
    assert!(n_photo > n_cons / 2, "the sweep keeps most object pixels: {n_photo} vs {n_cons}");
}
