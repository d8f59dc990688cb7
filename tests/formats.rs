//! Scene readers on every real file in `../shared/data/{splats,formats}`, the exact PLY
//! writer, and clear errors for bad input.

mod common;

use anygs2mesh::scene::{InvalidPolicy, LoadOptions, decode_scene, load_scene, write_inria_ply};
use std::path::Path;

fn load(p: &Path) -> anygs2mesh::Result<anygs2mesh::scene::GaussianScene> {
    load_scene(p, LoadOptions::default()).map(|(s, _)| s)
}

#[test]
fn every_shared_scene_file_loads_or_is_refused_clearly() {
    let d = common::data_dir();
    let expect: &[(&str, usize, u32)] = &[
        ("splats/stanford_bunny_10k.ply", 10_000, 0),
        ("splats/stanford_bunny_100k.ply", 100_000, 0),
        ("splats/plant.ply", 113_648, 0),
        ("splats/cube_10k.splat", 10_000, 0),
        ("formats/inria_sh3_iter7000.ply", 9_080, 3),
        ("formats/guitar.compressed.ply", 90_854, 0),
        ("formats/stanford_bunny_10k.splat", 10_000, 0),
        ("formats/minimal.splat", 4, 0),
    ];
    let mut seen = 0;
    for sub in ["splats", "formats"] {
        for entry in std::fs::read_dir(d.join(sub)).unwrap() {
            let p = entry.unwrap().path();
            let rel = format!("{sub}/{}", p.file_name().unwrap().to_str().unwrap());
            let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("");
            match ext {
                "ply" | "splat" => {
                    let s = load(&p).unwrap_or_else(|e| panic!("{rel}: {e}"));
                    s.validate().unwrap_or_else(|e| panic!("{rel}: {e}"));
                    let (n, deg) = expect.iter().find(|(f, ..)| *f == rel).map(|(_, n, d)| (*n, *d)).unwrap_or_else(|| panic!("no expectation for {rel}"));
                    assert_eq!((s.len(), s.sh_degree), (n, deg), "{rel}");
                    seen += 1;
                }
                "spz" | "ksplat" => {
                    let e = load(&p).unwrap_err().to_string();
                    assert!(e.contains("not supported") && e.contains(p.file_name().unwrap().to_str().unwrap()), "{rel}: {e}");
                    seen += 1;
                }
                _ => {}
            }
        }
    }
    assert!(seen >= 12, "only {seen} scene files were checked");
}

#[test]
fn splat_and_ply_versions_of_the_bunny_agree() {
    // The .splat quantises colour, opacity and rotation to 8 bits; geometry is f32 in both.
    let d = common::data_dir();
    let a = load(&d.join("formats/stanford_bunny_10k.splat")).unwrap();
    let b = load(&d.join("splats/stanford_bunny_10k.ply")).unwrap();
    assert_eq!(a.len(), b.len());
    for i in (0..a.len()).step_by(97) {
        assert!(a.means[i].abs_diff_eq(b.means[i], 1e-6), "{i}");
        assert!((a.scales[i] - b.scales[i]).abs().max_element() < 1e-3 * b.scales[i].max_element().max(1e-3), "{i}");
        assert!(a.rotations[i].dot(b.rotations[i]).abs() > 0.98, "{i}");
    }
}

#[test]
fn compressed_ply_decodes_to_a_plausible_scene() {
    let s = load(&common::data_dir().join("formats/guitar.compressed.ply")).unwrap();
    let (lo, hi) = s.robust_bounds(0.01);
    assert!((hi - lo).max_element() > 0.1 && (hi - lo).max_element() < 100.0);
    assert!(s.rotations.iter().all(|q| (q.length() - 1.0).abs() < 1e-3));
    let mean_opacity: f32 = s.opacities.iter().sum::<f32>() / s.len() as f32;
    assert!(mean_opacity > 0.05 && mean_opacity <= 1.0);
}

/// Field-by-field equality with a readable message on the first difference.
fn assert_same(a: &anygs2mesh::scene::GaussianScene, b: &anygs2mesh::scene::GaussianScene, what: &str) {
    assert_eq!((a.len(), a.sh_degree), (b.len(), b.sh_degree), "{what}");
    for i in 0..a.len() {
        assert_eq!(a.means[i], b.means[i], "{what}: mean {i}");
        assert_eq!(a.scales[i], b.scales[i], "{what}: scale {i}");
        assert_eq!(a.rotations[i], b.rotations[i], "{what}: rotation {i}");
        assert_eq!(a.opacities[i], b.opacities[i], "{what}: opacity {i}");
        assert_eq!(a.sh_of(i), b.sh_of(i), "{what}: sh {i}");
    }
}

#[test]
fn writing_then_reading_gives_identical_values() {
    let d = common::data_dir();
    let dir = tempfile::tempdir().unwrap();
    for f in ["formats/inria_sh3_iter7000.ply", "splats/stanford_bunny_10k.ply", "splats/plant.ply"] {
        let a = load(&d.join(f)).unwrap();
        let out = dir.path().join("rt.ply");
        write_inria_ply(&a, &out).unwrap();
        let b = load(&out).unwrap();
        assert_same(&a, &b, f);
    }
    // A scene not read from a PLY (generated) round-trips to within an ulp-scale tolerance.
    let g = anygs2mesh::synth::sample_scene().splats(&anygs2mesh::synth::SplatParams { count: 3000, ..Default::default() });
    let out = dir.path().join("g.ply");
    write_inria_ply(&g, &out).unwrap();
    let h = load(&out).unwrap();
    assert_eq!(g.means, h.means);
    assert_eq!(g.sh, h.sh);
    for i in 0..g.len() {
        assert!((g.scales[i] - h.scales[i]).abs().max_element() <= 1e-6 * g.scales[i].max_element());
        assert!((g.opacities[i] - h.opacities[i]).abs() <= 1e-6);
    }
}

fn ply(props: &[&str], rows: &[Vec<f32>]) -> Vec<u8> {
    let mut h = format!("ply\nformat binary_little_endian 1.0\nelement vertex {}\n", rows.len());
    for p in props {
        h += &format!("property float {p}\n");
    }
    h += "end_header\n";
    let mut b = h.into_bytes();
    for r in rows {
        for v in r {
            b.extend(v.to_le_bytes());
        }
    }
    b
}

const PROPS: [&str; 14] = ["x", "y", "z", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3", "opacity", "f_dc_0", "f_dc_1", "f_dc_2"];

fn good_row() -> Vec<f32> {
    vec![0.0, 0.0, 0.0, -3.0, -3.0, -5.0, 1.0, 0.0, 0.0, 0.0, 2.0, 0.1, 0.2, 0.3]
}

#[test]
fn bad_input_gives_errors_that_name_the_problem() {
    let f = Path::new("bad.ply");
    let opts = LoadOptions::default();
    // Missing required property.
    let e = decode_scene(f, &ply(&PROPS[..13], &[good_row()[..13].to_vec()]), opts).unwrap_err().to_string();
    assert!(e.contains("bad.ply") && e.contains("f_dc_2"), "{e}");
    // Truncated data: expected vs actual bytes.
    let full = ply(&PROPS, &[good_row(), good_row()]);
    let e = decode_scene(f, &full[..full.len() - 9], opts).unwrap_err().to_string();
    assert!(e.contains("expected 112 bytes") && e.contains("103 bytes remain"), "{e}");
    // Non-finite value: rejected by default, dropped on request.
    let mut bad = good_row();
    bad[4] = f32::NAN;
    let rows = [good_row(), bad, good_row()];
    let e = decode_scene(f, &ply(&PROPS, &rows), opts).unwrap_err().to_string();
    assert!(e.contains("Gaussian 1") && e.contains("scale_*") && e.contains("--drop-invalid"), "{e}");
    let (s, rep) = decode_scene(f, &ply(&PROPS, &rows), LoadOptions { invalid: InvalidPolicy::Drop }).unwrap();
    assert_eq!((s.len(), rep.dropped_non_finite), (2, 1));
    // Zero-norm quaternion.
    let mut zq = good_row();
    zq[6] = 0.0;
    let e = decode_scene(f, &ply(&PROPS, &[good_row(), zq.clone()]), opts).unwrap_err().to_string();
    assert!(e.contains("Gaussian 1") && e.contains("zero-norm quaternion"), "{e}");
    let (s, rep) = decode_scene(f, &ply(&PROPS, &[good_row(), zq]), LoadOptions { invalid: InvalidPolicy::Drop }).unwrap();
    assert_eq!((s.len(), rep.dropped_zero_quaternion), (1, 1));
    // Empty scene.
    let e = decode_scene(f, &ply(&PROPS, &[]), opts).unwrap_err().to_string();
    assert!(e.contains("empty"), "{e}");
    // Wrong SH rest count.
    let mut props: Vec<&str> = PROPS.to_vec();
    props.extend(["f_rest_0", "f_rest_1"]);
    let mut row = good_row();
    row.extend([0.0, 0.0]);
    let e = decode_scene(f, &ply(&props, &[row]), opts).unwrap_err().to_string();
    assert!(e.contains("2 'f_rest_*'"), "{e}");
    // Truncated .splat names the offset of the partial record.
    let e = decode_scene(Path::new("t.splat"), &[0u8; 70], opts).unwrap_err().to_string();
    assert!(e.contains("t.splat") && e.contains("byte offset 64"), "{e}");
    // Not a scene at all.
    assert!(decode_scene(Path::new("x.bin"), b"hello", opts).is_err());
}

#[test]
fn ascii_and_big_endian_ply_scenes_load_like_binary() {
    let row = good_row();
    let mut ascii = "ply\nformat ascii 1.0\nelement vertex 1\n".to_string();
    // A different property order than the INRIA trainer's.
    let order = [10usize, 0, 1, 2, 13, 12, 11, 6, 7, 8, 9, 3, 4, 5];
    for &i in &order {
        ascii += &format!("property float {}\n", PROPS[i]);
    }
    ascii += "end_header\n";
    ascii += &order.iter().map(|&i| format!("{}", row[i])).collect::<Vec<_>>().join(" ");
    ascii += "\n";
    let mut be = b"ply\nformat binary_big_endian 1.0\nelement vertex 1\n".to_vec();
    for p in PROPS {
        be.extend(format!("property float {p}\n").as_bytes());
    }
    be.extend(b"end_header\n");
    for v in &row {
        be.extend(v.to_be_bytes());
    }
    let o = LoadOptions::default();
    let (a, _) = decode_scene(Path::new("a.ply"), ascii.as_bytes(), o).unwrap();
    let (b, _) = decode_scene(Path::new("b.ply"), &be, o).unwrap();
    let (c, _) = decode_scene(Path::new("c.ply"), &ply(&PROPS, &[row]), o).unwrap();
    assert_same(&a, &c, "ascii");
    assert_same(&b, &c, "big endian");
}
