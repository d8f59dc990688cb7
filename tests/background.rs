//! Captures with a background: the region of interest comes from the cameras, the object
//! is meshed at full resolution, and a background 100x the object's extent is meshed
//! coarsely within the default block budget (or dropped), without costing the object
//! accuracy.
//!
//! The scene is generated here: the sample object (mesh-to-splat, known geometry) inside
//! an inward-facing box room whose side is 100 object extents, splatted the same way;
//! 32 orbit cameras at 192x192 look at the object.

use anygs2mesh::camera::{Camera, OrbitSpec, orbit_cameras};
use anygs2mesh::eval::{EvalReport, EvalSettings, crop_to_box, evaluate, padded_bounds};
use anygs2mesh::fusion::{GridSpace, Mesh};
use anygs2mesh::render::RenderSettings;
use anygs2mesh::scene::GaussianScene;
use anygs2mesh::stream::roi::RoiSource;
use anygs2mesh::stream::{Background, BoundsFrom, BoundsPolicy, Reconstructor, RegionOfInterest, SessionConfig, ViewFrame};
use anygs2mesh::synth::{self, photo};
use glam::Vec3;

struct Capture {
    object: GaussianScene,
    with_background: GaussianScene,
    cameras: Vec<Camera>,
    gt: Mesh,
    object_extent: f32,
}

fn capture() -> Capture {
    let s = synth::sample_scene();
    let object = s.splats(&synth::SplatParams { count: 20_000, ..Default::default() });
    let (lo, hi) = object.robust_bounds(0.005);
    let object_extent = (hi - lo).max_element();
    // The room: side 100 object extents, around the object.
    let with_background = photo::in_room(&object, (lo + hi) * 0.5, 100.0 * object_extent, 40_000, 7).unwrap();
    let cameras = orbit_cameras(lo, hi, &OrbitSpec { count: 32, width: 192, height: 192, ..Default::default() });
    Capture { object, with_background, cameras, gt: s.ground_truth(192), object_extent }
}

fn reconstruct(scene: &GaussianScene, cfg: SessionConfig, cams: &[Camera]) -> (Mesh, usize) {
    eprintln!("{}", anygs2mesh::stream::describe_settings(&cfg));
    let mut s = Reconstructor::new(cfg).unwrap();
    s.set_scene(scene.clone());
    for (i, c) in cams.iter().enumerate() {
        s.push_view(ViewFrame { sequence: i as u64, camera: c.clone(), priors: None }).unwrap_or_else(|e| panic!("view {i}: {e}"));
    }
    (s.mesh(), s.block_count())
}

/// Chamfer and F-score of the part of `mesh` near the object (its ground truth's box,
/// padded by 5 %).
fn object_score(mesh: &Mesh, gt: &Mesh) -> EvalReport {
    let (lo, hi) = padded_bounds(gt, 0.05);
    evaluate(&crop_to_box(mesh, lo, hi), gt, &EvalSettings { samples: 100_000, threshold: 0.01, seed: 5 })
}

#[test]
fn a_background_100x_the_object_meshes_coarsely_within_the_budget_without_costing_the_object() {
    let cap = capture();
    let policy = BoundsPolicy::default();
    let render = RenderSettings::default();

    // The region comes from the cameras and is about the object, not the room.
    let roi = RegionOfInterest::choose(&cap.with_background, &cap.cameras, &policy, &render);
    eprintln!("{}", roi.describe());
    assert!(matches!(roi.source, RoiSource::Cameras { .. }), "{:?}", roi.source);
    assert!(roi.extent() < 1.5 * cap.object_extent && roi.extent() > 0.8 * cap.object_extent, "extent {} vs object {}", roi.extent(), cap.object_extent);
    let gaussian_roi = RegionOfInterest::choose(&cap.with_background, &cap.cameras, &BoundsPolicy { from: BoundsFrom::Gaussians, ..policy }, &render);
    assert!(gaussian_roi.extent() > 50.0 * cap.object_extent, "the trimmed Gaussian bounds hold the room: {}", gaussian_roi.extent());

    // Reference: the object alone, defaults.
    let alone_cfg = SessionConfig::for_scene(&cap.object, &cap.cameras);
    let alone_voxel = alone_cfg.tsdf.voxel_size;
    let (alone, alone_blocks) = reconstruct(&cap.object, alone_cfg, &cap.cameras);
    let r_alone = object_score(&alone, &cap.gt);

    // With the room, defaults: coarse background, default block budget.
    let cfg = SessionConfig::for_scene(&cap.with_background, &cap.cameras);
    assert!(matches!(cfg.tsdf.space, GridSpace::Contracted { .. }));
    assert!(cfg.tsdf.voxel_size < 1.2 * alone_voxel, "full resolution on the object: voxel {} vs {alone_voxel}", cfg.tsdf.voxel_size);
    let budget = cfg.tsdf.max_blocks;
    let (lo, hi) = (cfg.roi.lo, cfg.roi.hi);
    let (mesh, blocks) = reconstruct(&cap.with_background, cfg, &cap.cameras);
    let r = object_score(&mesh, &cap.gt);
    let far = mesh.positions.iter().filter(|p| (**p - (lo + hi) * 0.5).abs().max_element() > 10.0 * cap.object_extent).count();
    eprintln!(
        "object alone: Chamfer {:.5} F {:.4} ({alone_blocks} blocks); with the room: Chamfer {:.5} F {:.4} ({blocks} blocks of {budget}, {} triangles, {far} vertices beyond 10 extents)",
        r_alone.chamfer,
        r_alone.fscore,
        r.chamfer,
        r.fscore,
        mesh.triangles.len()
    );
    assert!(blocks <= budget);
    assert!(r.chamfer <= 1.1 * r_alone.chamfer, "object Chamfer {} with the background vs {} without", r.chamfer, r_alone.chamfer);
    assert!(r.fscore >= r_alone.fscore - 0.02, "object F-score {} vs {}", r.fscore, r_alone.fscore);
    assert!(far > 1000, "the room is meshed (coarsely): {far} vertices far out");
    // The room's walls are where they are: vertices beyond 10 extents lie near the walls
    // (within a few coarse voxels).
    let half = 50.0 * cap.object_extent;
    let c = (cap.object.robust_bounds(0.005).0 + cap.object.robust_bounds(0.005).1) * 0.5;
    let near_wall = mesh
        .positions
        .iter()
        .filter(|p| (**p - c).abs().max_element() > 10.0 * cap.object_extent)
        .filter(|p| {
            let d = **p - c;
            let floor = photo::ROOM_FLOOR * half / photo::ROOM_HALF;
            (d.x.abs() - half).abs() < 0.1 * half
                || (d.z.abs() - half).abs() < 0.1 * half
                || (d.y + half).abs() < 0.1 * half
                || (d.y - floor).abs() < 0.1 * half
        })
        .count();
    assert!(near_wall as f32 > 0.9 * far as f32, "{near_wall} of {far} far vertices near the walls");

    // Dropped: nothing outside the region (plus the band).
    let mut drop_cfg = SessionConfig::for_region(roi.clone(), Background::Drop, Some(&cap.with_background), &cap.cameras);
    drop_cfg.depth = Default::default();
    let margin = 2.0 * drop_cfg.tsdf.voxel_size * anygs2mesh::fusion::BLOCK as f32;
    let (dropped, drop_blocks) = reconstruct(&cap.with_background, drop_cfg, &cap.cameras);
    let rd = object_score(&dropped, &cap.gt);
    eprintln!("dropped: Chamfer {:.5} F {:.4} ({drop_blocks} blocks)", rd.chamfer, rd.fscore);
    let outside = dropped.positions.iter().filter(|p| !(p.cmpge(roi.lo - Vec3::splat(margin)).all() && p.cmple(roi.hi + Vec3::splat(margin)).all())).count();
    assert_eq!(outside, 0, "{outside} vertices outside the region with --background drop");
    // Dropping also cuts whatever part of the object pokes out of the region (the cube
    // around the focus is not the object's box), so only most of it is kept.
    assert!(rd.fscore >= 0.97, "dropped: object F-score {}", rd.fscore);
    assert!(drop_blocks < blocks);
}

#[test]
fn keeping_the_background_at_full_resolution_exhausts_a_budget_the_coarse_grid_fits() {
    let cap = capture();
    let render = RenderSettings::default();
    let roi = RegionOfInterest::choose(&cap.with_background, &cap.cameras, &BoundsPolicy::default(), &render);
    // A budget the coarse session fits in with room to spare (twice what it needs)...
    let cams = &cap.cameras[..8];
    let mut coarse = SessionConfig::for_region(roi.clone(), Background::Coarse, Some(&cap.with_background), cams);
    coarse.tsdf.max_blocks = 1 << 22;
    let (_, needed) = reconstruct(&cap.with_background, coarse, cams);
    // ...is exceeded by one uniform grid at the same resolution.
    let mut keep = SessionConfig::for_region(roi, Background::Keep, Some(&cap.with_background), cams);
    keep.tsdf.max_blocks = 2 * needed;
    let mut s = Reconstructor::new(keep).unwrap();
    s.set_scene(cap.with_background.clone());
    let err = cams
        .iter()
        .enumerate()
        .find_map(|(i, c)| s.push_view(ViewFrame { sequence: i as u64, camera: c.clone(), priors: None }).err())
        .expect("a full-resolution background must exceed twice the coarse session's blocks");
    assert!(err.to_string().contains("block budget"), "{err}");
    eprintln!("coarse: {needed} blocks for 8 views; keep: {err}");
}

#[test]
fn cameras_facing_outward_fall_back_to_the_gaussians_and_say_why() {
    let cap = capture();
    // Cameras at the object's centre looking out at the walls.
    let c = (cap.object.robust_bounds(0.005).0 + cap.object.robust_bounds(0.005).1) * 0.5;
    let cams: Vec<Camera> = (0..8)
        .map(|i| {
            let a = i as f32 * std::f32::consts::TAU / 8.0;
            let forward = Vec3::new(a.cos(), 0.0, a.sin());
            let right = Vec3::Y.cross(forward).normalize();
            let c2w = glam::Mat3::from_cols(right, forward.cross(right), forward);
            Camera::from_cam_to_world(format!("out{i}"), 64, 64, [40.0, 40.0, 32.0, 32.0], c2w, c + forward * 0.1)
        })
        .collect();
    let roi = RegionOfInterest::choose(&cap.with_background, &cams, &BoundsPolicy::default(), &RenderSettings::default());
    let RoiSource::Gaussians { reason } = &roi.source else { panic!("{:?}", roi.source) };
    assert!(reason.contains("outward"), "{reason}");
    assert!(roi.describe().contains("outward"));
}

#[test]
fn a_live_session_takes_its_region_from_the_first_view() {
    let cap = capture();
    let cam = &cap.cameras[0];
    let priors = anygs2mesh::render::render(&cap.with_background, cam, &RenderSettings::default());
    let cfg = SessionConfig::for_first_view(Some(&cap.with_background), cam, Some(&priors), &BoundsPolicy::default());
    eprintln!("{}", cfg.roi.describe());
    assert!(matches!(cfg.roi.source, RoiSource::FirstView { .. }), "{:?}", cfg.roi.source);
    let (lo, hi) = cap.object.robust_bounds(0.005);
    let centre = (lo + hi) * 0.5;
    assert!(cfg.roi.lo.cmple(centre).all() && cfg.roi.hi.cmpge(centre).all(), "the object's centre is inside the region");
    assert!(cfg.roi.extent() < 2.0 * cap.object_extent, "extent {} vs object {}", cfg.roi.extent(), cap.object_extent);
    assert!(matches!(cfg.tsdf.space, GridSpace::Contracted { .. }));
    // --bounds wins; without a scene or a usable view the depth range sizes the volume.
    let given = (Vec3::splat(-1.0), Vec3::splat(1.0));
    let cfg = SessionConfig::for_first_view(None, cam, Some(&priors), &BoundsPolicy { given: Some(given), ..Default::default() });
    assert_eq!((cfg.roi.lo, cfg.roi.hi, cfg.roi.source), (given.0, given.1, RoiSource::Given));
    let cfg = SessionConfig::for_first_view(None, cam, None, &BoundsPolicy::default());
    assert_eq!(cfg.roi.source, RoiSource::DepthRange);
    // With `drop` the crop box bounds what is integrated; no depth limit comes from the
    // first camera (later ones may stand farther away).
    let drop = BoundsPolicy { background: Background::Drop, ..Default::default() };
    let cfg = SessionConfig::for_first_view(Some(&cap.with_background), cam, Some(&priors), &drop);
    assert!(matches!(cfg.tsdf.space, GridSpace::Cropped { .. }) && cfg.tsdf.depth_max.is_infinite(), "{:?}", cfg.tsdf);
    assert_eq!(cfg.region_growth, anygs2mesh::stream::RegionGrowth::FromViews);
}

#[test]
fn a_batch_region_from_the_cameras_plans_half_their_pixel_for_a_rendering_oriented_splat() {
    let cap = capture();
    let policy = BoundsPolicy::default();
    let render = RenderSettings::default();
    let cfg = SessionConfig::for_cameras(&cap.with_background, &cap.cameras, &policy, &render);
    assert!(matches!(cfg.roi.source, RoiSource::Cameras { cameras: 32, .. }), "{:?}", cfg.roi.source);
    // The voxel: extent / 512; half a pixel of the cameras at the centre once the splat
    // is found rendering-oriented (the session's part: tests/agreement.rs).
    let pixel = anygs2mesh::stream::pixel_footprint(&cap.cameras, cfg.roi.centre()).unwrap();
    let want = anygs2mesh::stream::VOXEL_PER_PIXEL * pixel;
    assert!(want > cfg.roi.extent() / 512.0, "192x192 views resolve less than extent / 512: the floor is not tested");
    assert!((cfg.tsdf.voxel_size - cfg.roi.extent() / 512.0).abs() < 1e-7, "{:?}", cfg.tsdf);
    assert!(cfg.rendering_voxel.is_some_and(|v| (v - want).abs() < 1e-7), "{:?}, pixel {pixel}", cfg.rendering_voxel);
    // Given as rendering-oriented (`--splat rendering`), the session takes it at once,
    // with its truncation and the mesher's false-surface rule.
    let given = anygs2mesh::stream::SessionConfig { splat: anygs2mesh::stream::SplatKind::Rendering, ..cfg.clone() };
    let s = Reconstructor::new(given).unwrap();
    let t = s.config().tsdf;
    assert!((t.voxel_size - want).abs() < 1e-7 && (t.truncation - 4.0 * want).abs() < 1e-6, "{t:?}");
    let rule = anygs2mesh::fusion::MeshSettings::for_truncation(t.truncation).max_crossing_jump;
    assert_eq!(s.config().mesh.max_crossing_jump, rule);
    // `for_scene` is the default policy.
    let default = SessionConfig::for_scene(&cap.with_background, &cap.cameras);
    assert_eq!((default.tsdf.voxel_size, default.roi.lo, default.roi.hi), (cfg.tsdf.voxel_size, cfg.roi.lo, cfg.roi.hi));
    // A region given (`--bounds`) or from the Gaussians plans nothing: the cameras' pixel
    // says nothing about a box they were not chosen for.
    let given = BoundsPolicy { given: Some((cfg.roi.lo, cfg.roi.hi)), ..policy };
    let g = SessionConfig::for_cameras(&cap.with_background, &cap.cameras, &given, &render);
    assert!((g.tsdf.voxel_size - cfg.roi.extent() / 512.0).abs() < 1e-7 && g.rendering_voxel.is_none(), "{:?}", g.rendering_voxel);
    let gaussians = SessionConfig::for_cameras(&cap.with_background, &cap.cameras, &BoundsPolicy { from: BoundsFrom::Gaussians, ..policy }, &render);
    assert!(gaussians.rendering_voxel.is_none());
}

#[test]
fn a_live_session_takes_its_region_where_its_first_views_converge() {
    // What the stream holds before it makes the volume: its first four views.
    let cap = capture();
    let priors: Vec<_> = cap.cameras[..4].iter().map(|c| anygs2mesh::render::render(&cap.with_background, c, &RenderSettings::default())).collect();
    let views: Vec<_> = cap.cameras.iter().zip(&priors).map(|(c, p)| (c, Some(p))).collect();
    let cfg = SessionConfig::for_live_views(Some(&cap.with_background), &views, &BoundsPolicy::default()).unwrap();
    eprintln!("{}", cfg.roi.describe());
    assert!(matches!(cfg.roi.source, RoiSource::Cameras { cameras: 4, .. }), "{:?}", cfg.roi.source);
    let batch = RegionOfInterest::choose(&cap.with_background, &cap.cameras, &BoundsPolicy::default(), &RenderSettings::default());
    assert!((cfg.roi.centre() - batch.centre()).length() < 0.05 * cap.object_extent, "{:?} vs all cameras' {:?}", cfg.roi, batch);
    assert!((cfg.roi.extent() / batch.extent() - 1.0).abs() < 0.25, "extent {} vs all cameras' {}", cfg.roi.extent(), batch.extent());
    assert_eq!(cfg.region_growth, anygs2mesh::stream::RegionGrowth::Fixed);
    assert!(matches!(cfg.tsdf.space, GridSpace::Contracted { .. }));
    // The voxel: extent / 512; half a pixel of the views at the centre once the splat is
    // found rendering-oriented.
    let pixel = anygs2mesh::stream::pixel_footprint(&cap.cameras[..4], cfg.roi.centre()).unwrap();
    let want = anygs2mesh::stream::VOXEL_PER_PIXEL * pixel;
    assert!((cfg.tsdf.voxel_size - cfg.roi.extent() / 512.0).abs() < 1e-7 && (cfg.tsdf.truncation - 4.0 * cfg.tsdf.voxel_size).abs() < 1e-6, "{:?}", cfg.tsdf);
    assert!(cfg.rendering_voxel.is_some_and(|v| (v - want).abs() < 1e-7), "{:?}, pixel {pixel}", cfg.rendering_voxel);
    assert!(want > cfg.roi.extent() / 512.0, "192x192 views resolve less than extent / 512: the floor is not tested");
    // Views without priors (a stream that sends none) and a single view decide from the first.
    let one = SessionConfig::for_live_views(Some(&cap.with_background), &views[..1], &BoundsPolicy::default()).unwrap();
    assert!(matches!(one.roi.source, RoiSource::FirstView { .. }), "{:?}", one.roi.source);
    // --bounds and --bounds-from gaussians win over the views.
    let given = (Vec3::splat(-1.0), Vec3::splat(1.0));
    let cfg = SessionConfig::for_live_views(None, &views, &BoundsPolicy { given: Some(given), ..Default::default() }).unwrap();
    assert_eq!(cfg.roi.source, RoiSource::Given);
    let g = BoundsPolicy { from: BoundsFrom::Gaussians, ..Default::default() };
    let cfg = SessionConfig::for_live_views(Some(&cap.with_background), &views, &g).unwrap();
    assert!(matches!(cfg.roi.source, RoiSource::Gaussians { .. }), "{:?}", cfg.roi.source);
    assert!(SessionConfig::for_live_views(None, &[], &BoundsPolicy::default()).is_none());
}

/// A camera at `centre` looking at `target`, y down (OpenCV), `size` pixels square.
fn look_at(name: String, centre: Vec3, target: Vec3, size: u32) -> Camera {
    let f = (target - centre).normalize();
    let r = Vec3::Y.cross(f).normalize();
    let fl = size as f32 * 0.9;
    Camera::from_cam_to_world(name, size, size, [fl, fl, size as f32 * 0.5, size as f32 * 0.5], glam::Mat3::from_cols(r, f.cross(r), f), centre)
}

#[test]
fn a_live_region_grows_with_the_views_and_the_object_beyond_it_gets_full_resolution() {
    // Two copies of the sample object side by side in the 100x room; a live stream's
    // first view looks at the first copy only (its region: about that copy), later views
    // sweep over to the second, 1.2 extents away. With growth the second copy is meshed
    // at full resolution, without it coarsely; the first copy is the same either way.
    let checker = synth::Checker { a: [0.85, 0.3, 0.2], b: [0.95, 0.85, 0.7], frequency: 8.0 };
    let sphere = |x: f32| (synth::Primitive::Sphere { centre: Vec3::new(x, 0.0, 0.0), radius: 0.35 }, checker);
    let e = 0.7;
    let (a, shift) = (Vec3::ZERO, Vec3::new(1.1 * e, 0.0, 0.0));
    let two = synth::SynthScene { parts: vec![sphere(0.0), sphere(shift.x)] };
    let objects = two.splats(&synth::SplatParams { count: 20_000, ..Default::default() });
    let scene = photo::in_room(&objects, a + 0.5 * shift, 100.0 * e, 40_000, 7).unwrap();
    let gt_a = synth::SynthScene { parts: vec![sphere(0.0)] }.ground_truth(96);
    let gt_b = synth::SynthScene { parts: vec![sphere(shift.x)] }.ground_truth(96);
    let cams: Vec<Camera> = (0..16)
        .map(|i| {
            let t = a + shift * (i as f32 / 15.0);
            let wobble = Vec3::new(0.0, -0.4 * e, 0.0) + Vec3::new((i as f32).sin(), 0.0, (i as f32).cos()) * 0.3 * e;
            // Close enough that the image centre sees only the sphere in front.
            look_at(format!("sweep_{i:02}"), t + Vec3::new(0.0, 0.0, -1.8 * e) + wobble, t, 160)
        })
        .collect();
    let priors = anygs2mesh::render::render(&scene, &cams[0], &RenderSettings::default());
    let mut cfg = SessionConfig::for_first_view(Some(&scene), &cams[0], Some(&priors), &BoundsPolicy::default());
    assert_eq!(cfg.region_growth, anygs2mesh::stream::RegionGrowth::FromViews);
    // A coarser voxel than the region's extent / 512 keeps the test small.
    cfg.set_voxel_size(e / 160.0);
    let first = cfg.roi.clone();
    eprintln!("first: {}", first.describe());
    assert!(first.hi.x < a.x + shift.x - 0.2 * e, "the first region {first:?} already holds the second copy");
    let run = |cfg: SessionConfig| {
        let mut s = Reconstructor::new(cfg).unwrap();
        s.set_scene(scene.clone());
        for (i, c) in cams.iter().enumerate() {
            s.push_view(ViewFrame { sequence: i as u64, camera: c.clone(), priors: None }).unwrap();
        }
        s
    };
    let mut grown = run(cfg.clone());
    let fixed = run(SessionConfig { region_growth: anygs2mesh::stream::RegionGrowth::Fixed, ..cfg.clone() });
    let roi = &grown.config().roi;
    eprintln!("{}", roi.describe());
    assert!(matches!(roi.source, RoiSource::Grown { .. }), "{:?}", roi.source);
    let (blo, bhi) = padded_bounds(&gt_b, 0.0);
    assert!(roi.lo.cmple(blo).all() && roi.hi.cmpge(bhi).all(), "the grown region {roi:?} holds the second copy {blo}..{bhi}");
    assert!(roi.extent() <= anygs2mesh::stream::MAX_GROWTH * first.extent() * 1.0001);
    assert_eq!(grown.tsdf().unwrap().config().voxel_size, cfg.tsdf.voxel_size, "resolution inside never drops");
    // Incremental meshing after the regrid equals a full re-mesh.
    let settings = grown.config().mesh;
    let full = anygs2mesh::fusion::IncrementalMesher::full(grown.tsdf().unwrap(), &settings).assemble();
    assert_eq!(full, grown.mesh(), "incremental == full re-mesh after growing");
    // Scored over what the cameras saw (they only see the spheres' fronts).
    let seen_score = |mesh: &Mesh, gt: &Mesh| {
        let (lo, hi) = padded_bounds(gt, 0.05);
        anygs2mesh::eval::Distances::measure_seen(&crop_to_box(mesh, lo, hi), gt, 100_000, 5, &cams).report(0.01)
    };
    let (mg, mf) = (grown.mesh(), fixed.mesh());
    let (sb_g, sb_f) = (seen_score(&mg, &gt_b), seen_score(&mf, &gt_b));
    let (sa_g, sa_f) = (seen_score(&mg, &gt_a), seen_score(&mf, &gt_a));
    eprintln!("second copy: grown {sb_g:?}\n fixed {sb_f:?}\nfirst copy: grown {sa_g:?}\n fixed {sa_f:?}");
    assert!(sb_g.chamfer < 0.8 * sb_f.chamfer, "second copy: {} grown vs {} fixed", sb_g.chamfer, sb_f.chamfer);
    assert!(sa_g.chamfer < 1.1 * sa_f.chamfer, "first copy: {} grown vs {} fixed", sa_g.chamfer, sa_f.chamfer);
}
