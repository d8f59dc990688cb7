//! Camera loaders: INRIA cameras.json, NeRF/nerfstudio transforms.json (OpenGL to
//! OpenCV), COLMAP (see the unit tests for text/binary), orbit generation.

use anygs2mesh::camera::{Camera, OrbitSpec, load_cameras, orbit_cameras, write_cameras_json};
use glam::{Mat3, Vec3};

fn project(c: &Camera, p: Vec3) -> (f32, f32, f32) {
    let q = c.to_camera(p);
    (c.fx * q.x / q.z + c.cx, c.fy * q.y / q.z + c.cy, q.z)
}

#[test]
fn inria_cameras_json_round_trips() {
    let cams = orbit_cameras(Vec3::splat(-1.0), Vec3::splat(1.0), &OrbitSpec { count: 7, width: 80, height: 60, ..Default::default() });
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("cameras.json");
    write_cameras_json(&cams, &p).unwrap();
    let back = load_cameras(&p).unwrap();
    assert_eq!(back.len(), 7);
    for (a, b) in cams.iter().zip(&back) {
        assert!(a.rotation.abs_diff_eq(b.rotation, 1e-5) && a.translation.abs_diff_eq(b.translation, 1e-4));
        assert_eq!((a.width, a.height, a.fx, a.cx), (b.width, b.height, b.fx, b.cx));
    }
}

#[test]
fn inria_json_without_principal_point_uses_the_centre() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("cameras.json");
    // Camera at z = -3 looking down +z (identity camera-to-world).
    std::fs::write(&p, r#"[{"id":0,"img_name":"a","width":100,"height":50,"position":[0,0,-3],"rotation":[[1,0,0],[0,1,0],[0,0,1]],"fx":80,"fy":80}]"#)
        .unwrap();
    let c = &load_cameras(&p).unwrap()[0];
    let (u, v, z) = project(c, Vec3::ZERO);
    assert!((u - 50.0).abs() < 1e-4 && (v - 25.0).abs() < 1e-4 && (z - 3.0).abs() < 1e-5);
}

#[test]
fn transforms_json_converts_opengl_to_opencv() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("transforms.json");
    // OpenGL camera at (0, 0, 3) with identity rotation looks down -z at the origin;
    // a point above the origin (+y) must appear in the upper half of the image (v < cy).
    std::fs::write(
        &p,
        r#"{"fl_x": 100, "fl_y": 100, "cx": 64, "cy": 48, "w": 128, "h": 96,
            "frames": [{"file_path": "img0.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]}]}"#,
    )
    .unwrap();
    let c = &load_cameras(&p).unwrap()[0];
    let (u, v, z) = project(c, Vec3::ZERO);
    assert!((u - 64.0).abs() < 1e-4 && (v - 48.0).abs() < 1e-4 && (z - 3.0).abs() < 1e-5);
    let (_, v_up, _) = project(c, Vec3::new(0.0, 0.5, 0.0));
    assert!(v_up < 48.0, "world +y (OpenGL up) projects below the centre: {v_up}");
    let (u_right, _, _) = project(c, Vec3::new(0.5, 0.0, 0.0));
    assert!(u_right > 64.0);
    assert!(c.rotation.abs_diff_eq(Mat3::from_diagonal(Vec3::new(1.0, -1.0, -1.0)), 1e-6));
}

#[test]
fn transforms_json_errors_name_the_frame() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("transforms.json");
    std::fs::write(&p, r#"{"fl_x": 100, "w": 10, "h": 10, "k1": 0.2, "frames": [{"transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]}]}"#).unwrap();
    let e = load_cameras(&p).unwrap_err().to_string();
    assert!(e.contains("frames[0]") && e.contains("k1"), "{e}");
    std::fs::write(&p, r#"{"fl_x": 100, "w": 10, "h": 10, "frames": [{"transform_matrix": [[1,0,0],[0,1,0]]}]}"#).unwrap();
    let e = load_cameras(&p).unwrap_err().to_string();
    assert!(e.contains("frames[0]"), "{e}");
    std::fs::write(&p, "{ not json").unwrap();
    let e = load_cameras(&p).unwrap_err().to_string();
    assert!(e.contains("line 1"), "{e}");
}
