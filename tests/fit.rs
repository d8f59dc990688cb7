//! The 3DGS trainer: it fits (held-out PSNR rises well above the initialisation, density
//! control acts), resumes bit for bit, and fails clearly on bad input; the `photo-scene`
//! and `fit` commands run end to end and the result meshes inside the object's box.

use anygs2mesh::fit::dataset::FitView;
use anygs2mesh::fit::{FitConfig, Fitter, init};
use anygs2mesh::synth::photo::{self, PhotoSpec, Surface};
use std::process::{Command, Output};

fn small_views(n: usize, size: u32, backdrop: bool) -> Vec<FitView> {
    let mut object = anygs2mesh::synth::sample_scene().ground_truth(48);
    photo::normalize_mesh(&mut object);
    let room = photo::room_mesh();
    let (to, tr) = photo::scene_textures(11);
    let mut surfaces = vec![Surface { mesh: &object, texture: to, specular: 0.3, is_object: true }];
    if backdrop {
        surfaces.push(Surface { mesh: &room, texture: tr, specular: 0.0, is_object: false });
    }
    photo::photo_cameras(&PhotoSpec { views: n, width: size, height: size, ..Default::default() })
        .into_iter()
        .map(|camera| {
            let v = photo::render_view(&surfaces, &camera);
            FitView { camera, image: v.rgb, path: Default::default() }
        })
        .collect()
}

fn fitter(views: &[FitView], iterations: u32) -> Fitter {
    let points = init::random_frustum_points(views, 3000, 5);
    let config = FitConfig { iterations, test_every: 4, seed: 3, ..Default::default() };
    Fitter::new(config, views, init::gaussians_from_points(&points)).unwrap()
}

#[test]
fn fitting_raises_held_out_psnr_and_densifies() {
    let views = small_views(12, 64, false);
    let mut f = fitter(&views, 600);
    let before = f.evaluate(&views).unwrap();
    let n0 = f.params.len();
    let mut densified = 0;
    while !f.done() {
        let r = f.step(&views).unwrap();
        if let Some(d) = r.densify {
            densified += d.cloned + d.split;
        }
    }
    let after = f.evaluate(&views).unwrap();
    eprintln!(
        "held-out PSNR {:.2} -> {:.2} dB, SSIM {:.3} -> {:.3}, Gaussians {n0} -> {}, {densified} cloned/split",
        before.mean_psnr,
        after.mean_psnr,
        before.mean_ssim,
        after.mean_ssim,
        f.params.len()
    );
    // Measured: 25.5 -> 27.4 dB, SSIM 0.51 -> 0.87 (a black background makes the
    // initial PSNR high; SSIM shows the structure that was learnt).
    assert_eq!(after.psnr.len(), 3, "views 0, 4, 8 are held out");
    assert!(after.mean_psnr > before.mean_psnr + 1.5, "PSNR {:.2} -> {:.2}", before.mean_psnr, after.mean_psnr);
    assert!(after.mean_ssim > 0.8 && after.mean_ssim > before.mean_ssim + 0.25, "SSIM {:.3} -> {:.3}", before.mean_ssim, after.mean_ssim);
    assert!(densified > 20, "density control cloned/split only {densified}");
    assert_eq!(f.sh_degree(), 3);
}

#[test]
fn a_resumed_fit_is_bit_identical_to_an_uninterrupted_one() {
    let views = small_views(6, 40, true);
    // 300 iterations: densification (75, 100, 125) and SH steps happen on both sides of the cut.
    let mut straight = fitter(&views, 300);
    while !straight.done() {
        straight.step(&views).unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ck");
    let mut first = fitter(&views, 300);
    for _ in 0..110 {
        first.step(&views).unwrap();
    }
    first.save_checkpoint(&ck, views.len()).unwrap();
    let mut resumed = fitter(&views, 300);
    resumed.load_checkpoint(&ck, views.len()).unwrap();
    assert_eq!(resumed.iteration, 110);
    while !resumed.done() {
        resumed.step(&views).unwrap();
    }
    assert!(resumed.params == straight.params, "the resumed run differs");
    assert!(resumed.adam.m == straight.adam.m && resumed.stats == straight.stats);
    assert_ne!(straight.params.len(), 3000, "density control ran");
    // A checkpoint from other settings is refused with a reason.
    let mut other = Fitter::new(FitConfig { iterations: 999, ..Default::default() }, &views, straight.params.clone()).unwrap();
    let e = other.load_checkpoint(&ck, views.len()).unwrap_err().to_string();
    assert!(e.contains("other fit settings"), "{e}");
    // A truncated one names the offset.
    let b = std::fs::read(&ck).unwrap();
    std::fs::write(&ck, &b[..b.len() / 2]).unwrap();
    let e = fitter(&views, 300).load_checkpoint(&ck, views.len()).unwrap_err().to_string();
    assert!(e.contains("truncated at byte"), "{e}");
}

#[test]
fn a_split_that_holds_out_every_view_is_an_error() {
    let views = small_views(4, 16, false);
    let points = init::random_frustum_points(&views, 100, 5);
    let config = FitConfig { iterations: 5, test_every: 1, ..Default::default() };
    let Err(err) = Fitter::new(config, &views, init::gaussians_from_points(&points)) else { panic!("no training view left, yet a fitter") };
    assert!(err.to_string().contains("holds out all 4 views"), "{err}");
}

#[test]
fn a_non_finite_loss_names_the_iteration() {
    let mut views = small_views(3, 24, false);
    let mut f = fitter(&views, 10);
    for v in &mut views {
        v.image[5] = f32::NAN;
    }
    let before = f.params.clone();
    let e = f.step(&views).unwrap_err().to_string();
    assert!(e.contains("iteration 1") && e.contains("not finite"), "{e}");
    assert!(f.params == before, "the failed step changed the parameters");
    assert_eq!(f.iteration, 0);
}

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_anygs2mesh")).args(args).output().expect("binary runs")
}

fn ok(args: &[&str]) -> Output {
    let o = run(args);
    assert!(o.status.success(), "{args:?} failed:\n{}", String::from_utf8_lossy(&o.stderr));
    o
}

fn fails_with(args: &[&str], needle: &str) {
    let o = run(args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{args:?} succeeded");
    assert!(err.contains(needle), "{args:?}: expected '{needle}' in:\n{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn photo_scene_fit_mesh_eval_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().join("photo");
    let ds = d.to_str().unwrap();
    ok(&["photo-scene", "--mesh", "sample", "-o", ds, "--views", "10", "--resolution", "48x40", "--iterations", "200", "--json"]);
    for f in ["images/view_0000.png", "depth/view_0009.npy", "depth/view_0009_object.npy", "cameras.json", "gt.obj", "scene.ply", "scene.fit.json"] {
        assert!(d.join(f).is_file(), "{f} missing");
    }
    assert!(!d.join("scene.ply.fit-checkpoint").exists(), "checkpoint removed after success");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("scene.fit.json")).unwrap()).unwrap();
    assert_eq!(report["iterations"], 200);
    assert!(report["test_views"]["mean_psnr"].as_f64().unwrap() > 14.0, "{report}");
    let (scene, _) = anygs2mesh::scene::load_scene(&d.join("scene.ply"), Default::default()).unwrap();
    assert_eq!(scene.sh_degree, 3);
    assert_eq!(scene.len() as u64, report["gaussians"].as_u64().unwrap());

    // `fit` on the same images, capped, from the rendered cameras.
    let out2 = dir.path().join("refit.ply");
    ok(&[
        "fit",
        d.join("images").to_str().unwrap(),
        "--cameras",
        d.join("cameras.json").to_str().unwrap(),
        "-o",
        out2.to_str().unwrap(),
        "--iterations",
        "120",
        "--max-gaussians",
        "1500",
        "--test-every",
        "5",
    ]);
    let (s2, _) = anygs2mesh::scene::load_scene(&out2, Default::default()).unwrap();
    assert!(s2.len() <= 1500, "{}", s2.len());

    // Mesh it and score it cropped to the object.
    let mesh = dir.path().join("mesh.ply");
    ok(&[
        "mesh",
        d.join("scene.ply").to_str().unwrap(),
        "--cameras",
        d.join("cameras.json").to_str().unwrap(),
        "--depth",
        "median",
        "-o",
        mesh.to_str().unwrap(),
    ]);
    let o = ok(&[
        "eval",
        mesh.to_str().unwrap(),
        "--gt",
        d.join("gt.obj").to_str().unwrap(),
        "--crop-to-gt",
        "0.05",
        "--threshold",
        "0.02",
        "--samples",
        "20000",
        "--json",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("cropped the prediction"), "{err}");
    // The consistency-filtered depth (the default) keeps fewer pixels but still meshes.
    let cmesh = dir.path().join("consistent.ply");
    ok(&["mesh", d.join("scene.ply").to_str().unwrap(), "--cameras", d.join("cameras.json").to_str().unwrap(), "-o", cmesh.to_str().unwrap()]);
    let (a, b) = (anygs2mesh::fusion::read_mesh(&mesh).unwrap(), anygs2mesh::fusion::read_mesh(&cmesh).unwrap());
    assert!(b.triangles.len() > 100 && b.triangles.len() < a.triangles.len(), "{} vs {}", b.triangles.len(), a.triangles.len());
}

#[test]
fn fit_input_errors_are_clear() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().join("p");
    let ds = d.to_str().unwrap();
    ok(&["photo-scene", "--mesh", "sample", "-o", ds, "--views", "4", "--resolution", "24x24", "--render-only"]);
    let cams = d.join("cameras.json");
    let imgs = d.join("images");
    let out = dir.path().join("o.ply");
    let args = |images: &std::path::Path| -> Vec<String> {
        ["fit", images.to_str().unwrap(), "--cameras", cams.to_str().unwrap(), "-o", out.to_str().unwrap(), "--iterations", "5"].map(String::from).to_vec()
    };
    // An image of another size.
    let img2 = dir.path().join("imgs2");
    std::fs::create_dir_all(&img2).unwrap();
    for e in std::fs::read_dir(&imgs).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, img2.join(p.file_name().unwrap())).unwrap();
    }
    image::save_buffer(img2.join("view_0002.png"), &[0u8; 10 * 12 * 3], 10, 12, image::ColorType::Rgb8).unwrap();
    let a = args(&img2);
    fails_with(&a.iter().map(String::as_str).collect::<Vec<_>>(), "image is 10x12 but camera 'view_0002' is 24x24");
    // An unreadable image.
    std::fs::write(img2.join("view_0002.png"), b"not a png").unwrap();
    fails_with(&a.iter().map(String::as_str).collect::<Vec<_>>(), "cannot read image");
    // A missing image.
    std::fs::remove_file(img2.join("view_0002.png")).unwrap();
    fails_with(&a.iter().map(String::as_str).collect::<Vec<_>>(), "no image for camera 'view_0002'");
    // One view only.
    let one = dir.path().join("one.json");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&cams).unwrap()).unwrap();
    std::fs::write(&one, serde_json::to_string(&vec![v[0].clone()]).unwrap()).unwrap();
    fails_with(&["fit", imgs.to_str().unwrap(), "--cameras", one.to_str().unwrap(), "-o", out.to_str().unwrap()], "at least two views");
    // Every view held out (was a division by zero in the view schedule).
    let mut a = args(&imgs);
    a.extend(["--test-every", "1"].map(String::from));
    fails_with(&a.iter().map(String::as_str).collect::<Vec<_>>(), "--test-every 1 holds out every view");
    // Two cameras with one name: two poses trained on one image.
    let dup = dir.path().join("dup.json");
    let mut v2 = v.clone();
    v2[1]["img_name"] = v2[0]["img_name"].clone();
    std::fs::write(&dup, serde_json::to_string(&v2).unwrap()).unwrap();
    fails_with(&["fit", imgs.to_str().unwrap(), "--cameras", dup.to_str().unwrap(), "-o", out.to_str().unwrap()], "cameras 0 and 1 are both named 'view_0000'");
    assert!(!out.exists(), "no output on failure");
}

/// `fit --publish` streams into `serve` while it trains; with `--scene-update reset` the
/// live mesh at the end is the mesh of the final scene (within 5 % Chamfer of meshing it
/// offline; measured: identical).
#[test]
fn live_fit_streams_into_serve_and_ends_with_the_final_scene_mesh() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().join("p");
    ok(&["photo-scene", "--mesh", "sample", "-o", d.to_str().unwrap(), "--views", "8", "--resolution", "48x48", "--render-only"]);
    let name = format!("ags2m-test-live-{}", std::process::id());
    let live = dir.path().join("live.ply");
    // The raw median depth: this tiny, briefly fitted scene is too rough for the
    // consistency filter's 1 % agreement, and the point here is live == offline.
    let mesh_opts = ["--voxel-size", "0.01", "--depth-max", "2.7", "--depth", "median"];
    let mut serve_args = vec!["serve", "--service", &name, "--idle-timeout", "60", "--scene-update", "reset", "-o", live.to_str().unwrap()];
    serve_args.extend(mesh_opts);
    let mut server = Command::new(env!("CARGO_BIN_EXE_anygs2mesh")).args(&serve_args).spawn().unwrap();
    let scene = dir.path().join("scene.ply");
    let o = run(&[
        "fit",
        d.join("images").to_str().unwrap(),
        "--cameras",
        d.join("cameras.json").to_str().unwrap(),
        "-o",
        scene.to_str().unwrap(),
        "--iterations",
        "150",
        "--publish",
        &name,
        "--publish-every",
        "50",
        "--publish-views",
        "3",
    ]);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    if !o.status.success() {
        let _ = server.kill();
        panic!("fit --publish failed:\n{err}");
    }
    // 2 scenes x 3 views during training, then the final scene and all 8 cameras.
    assert!(err.contains("published 14 live views"), "{err}");
    assert!(server.wait().unwrap().success());
    let offline = dir.path().join("offline.ply");
    let cams = d.join("cameras.json");
    let mut mesh_args = vec!["mesh", scene.to_str().unwrap(), "--cameras", cams.to_str().unwrap(), "-o", offline.to_str().unwrap()];
    mesh_args.extend(mesh_opts);
    ok(&mesh_args);
    let chamfer = |m: &std::path::Path| -> f64 {
        let o = ok(&["eval", m.to_str().unwrap(), "--gt", d.join("gt.obj").to_str().unwrap(), "--crop-to-gt", "0.05", "--samples", "20000", "--json"]);
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        v["chamfer"].as_f64().unwrap()
    };
    let (a, b) = (chamfer(&live), chamfer(&offline));
    eprintln!("live Chamfer {a:.5}, offline {b:.5}");
    assert!(a.is_finite() && b.is_finite());
    assert!((a - b).abs() <= 0.05 * b, "live {a} vs offline {b}");
}
