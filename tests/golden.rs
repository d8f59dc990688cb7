//! The CPU rasterizer reproduces gsplat's renders of brush's reference cases
//! (`../shared/data/golden`) to 1e-5.

mod common;

use anygs2mesh::camera::Camera;
use anygs2mesh::render::{RenderSettings, render};
use anygs2mesh::scene::{GaussianScene, quat_from_wxyz_normalized};
use glam::{Mat3, Vec3};

fn scene_from(t: &std::collections::HashMap<String, common::Tensor>) -> GaussianScene {
    let n = t["means"].shape[0];
    let v3 = |k: &str, i: usize| Vec3::from_slice(&t[k].data[3 * i..3 * i + 3]);
    let q = &t["quats"].data;
    let c = &t["coeffs"];
    assert_eq!(c.shape, vec![n, 16, 3]);
    GaussianScene {
        means: (0..n).map(|i| v3("means", i)).collect(),
        scales: (0..n).map(|i| v3("scales", i).exp()).collect(),
        rotations: (0..n).map(|i| quat_from_wxyz_normalized(q[4 * i], q[4 * i + 1], q[4 * i + 2], q[4 * i + 3])).collect(),
        opacities: t["opacities"].data.iter().map(|&o| 1.0 / (1.0 + (-o).exp())).collect(),
        sh_degree: 3,
        sh: c.data.chunks_exact(3).map(|v| [v[0], v[1], v[2]]).collect(),
    }
}

fn camera() -> Camera {
    // brush reference.rs: position (0.123, 0.456, -8.0), identity rotation, 90 degree
    // horizontal FoV, 123 x 82 pixels.
    Camera::from_cam_to_world("golden".into(), 123, 82, [61.5, 61.5, 61.5, 41.0], Mat3::IDENTITY, Vec3::new(0.123, 0.456, -8.0))
}

fn check(case: &str) {
    let t = common::read_safetensors(&common::data_dir().join("golden").join(format!("{case}.safetensors")));
    let scene = scene_from(&t);
    let out = render(&scene, &camera(), &RenderSettings { max_alpha: 0.99, ..Default::default() });
    let img = &t["out_img"];
    assert_eq!(img.shape, vec![82, 123, 4]);
    let mut worst = 0f32;
    let mut covered = 0;
    for p in 0..82 * 123 {
        for ch in 0..3 {
            worst = worst.max((out.rgb[3 * p + ch] - img.data[4 * p + ch]).abs());
        }
        worst = worst.max((out.alpha[p] - img.data[4 * p + 3]).abs());
        covered += (img.data[4 * p + 3] > 0.01) as usize;
    }
    assert!(covered > 200, "{case}: the reference image is nearly empty ({covered} pixels)");
    eprintln!("{case}: worst {worst}, covered {covered}");
    assert!(worst <= 1e-5, "{case}: max abs difference {worst} > 1e-5");
}

#[test]
fn tiny_case_matches_gsplat() {
    check("tiny_case");
}

#[test]
fn basic_case_matches_gsplat() {
    check("basic_case");
}
