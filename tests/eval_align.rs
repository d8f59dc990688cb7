//! `eval` with ground truth in another frame: the Stanford bunny (`../shared/data`) under
//! random similarities, exact, with a fifth of its surface cut away and with noise, is
//! brought back by `--align similarity --icp`; the saved transform reads back; F-scores at
//! several thresholds; error meshes and their Rerun recording.

mod common;

use anygs2mesh::eval::{AlignMode, AlignSettings, MeshTransform, Similarity, align};
use anygs2mesh::fusion::{Mesh, read_mesh, write_mesh};
use glam::{DMat3, DQuat, DVec3, Vec3};
use rand::{Rng, SeedableRng};
use std::process::Command;

/// The bunny, its bounding box centred and its longest side 1.
fn bunny() -> Mesh {
    let mut m = read_mesh(&common::data_dir().join("gt/stanford-bunny.obj")).unwrap();
    "unit-bbox".parse::<MeshTransform>().unwrap().apply(&mut m);
    m
}

fn random_similarity(rng: &mut impl Rng) -> Similarity {
    let q = DQuat::from_xyzw(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5).normalize();
    let translation = DVec3::new(rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0));
    Similarity { rotation: DMat3::from_quat(q), translation, scale: rng.random_range(0.2..5.0) }
}

fn transformed(m: &Mesh, t: &Similarity) -> Mesh {
    let mut out = m.clone();
    out.transform(|p| t.apply(p.as_dvec3()).as_vec3());
    out
}

/// `m` without the triangles beyond the plane normal to `dir` that leaves `keep` of the
/// area (a fifth cut away for keep = 0.8): the prediction has a hole.
fn cut(m: &Mesh, dir: Vec3, keep: f64) -> Mesh {
    let mut tris: Vec<(f32, f64, [u32; 3])> = m
        .triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| m.positions[i as usize]);
            (((a + b + c) / 3.0).dot(dir), 0.5 * (b - a).cross(c - a).length() as f64, *t)
        })
        .collect();
    tris.sort_by(|x, y| x.0.total_cmp(&y.0));
    let total: f64 = tris.iter().map(|t| t.1).sum();
    let mut acc = 0.0;
    let mut out = Mesh { positions: m.positions.clone(), ..Default::default() };
    for (_, area, t) in tris {
        acc += area;
        if acc > keep * total {
            break;
        }
        out.triangles.push(t);
    }
    out
}

/// Gaussian noise of standard deviation `sigma` on every vertex.
fn noisy(m: &Mesh, sigma: f32, rng: &mut impl Rng) -> Mesh {
    let mut out = m.clone();
    let mut gauss = || {
        let (u, v): (f32, f32) = (rng.random::<f32>().max(1e-12), rng.random());
        (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
    };
    for p in &mut out.positions {
        *p += Vec3::new(gauss(), gauss(), gauss()) * sigma;
    }
    out
}

/// Largest displacement of `m`'s vertices under `t`, relative to the bounding-box diagonal.
fn relative_error(m: &Mesh, t: &Similarity) -> f64 {
    let (lo, hi) = m.bounds();
    let diag = (hi - lo).length() as f64;
    m.positions.iter().map(|p| (t.apply(p.as_dvec3()) - p.as_dvec3()).length()).fold(0.0, f64::max) / diag
}

#[test]
fn bunny_under_random_similarities_is_recovered() {
    let pred = bunny();
    // ALIGN_SEED / ALIGN_CASES widen the sweep by hand (measured: 28 of 28 cases pass at
    // seeds 2026 and 99, exact, holed and noisy).
    let seed = std::env::var("ALIGN_SEED").map_or(2026, |v| v.parse().expect("ALIGN_SEED: an integer"));
    let cases = std::env::var("ALIGN_CASES").map_or(3, |v| v.parse().expect("ALIGN_CASES: an integer"));
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
    let settings = AlignSettings { mode: AlignMode::Similarity, icp: true, ..Default::default() };
    for case in 0..cases {
        let truth = random_similarity(&mut rng);
        let gt = transformed(&pred, &truth);
        // Exact copy: to 1e-6 of the size.
        let al = align(&gt, &pred, &settings).unwrap();
        let err = relative_error(&pred, &truth.then(&al.transform));
        assert!(err < 1e-6, "case {case} exact: relative error {err:e} {al:?}");
        assert!((al.transform.rotation.determinant() - 1.0).abs() < 1e-9);

        // A fifth of the prediction cut away: the hole's ground truth is trimmed out.
        let dir = Vec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)).normalize();
        let holed = cut(&pred, dir, 0.8);
        let al = align(&gt, &holed, &settings).unwrap();
        let err = relative_error(&pred, &truth.then(&al.transform));
        assert!(err < 1e-4, "case {case} 20 % removed: relative error {err:e} {al:?}");

        // Noise of 0.2 % of the size on the prediction: recovered within the noise.
        let sigma = 0.002;
        let al = align(&gt, &noisy(&pred, sigma, &mut rng), &settings).unwrap();
        let err = relative_error(&pred, &truth.then(&al.transform));
        assert!(err < sigma as f64, "case {case} noise {sigma}: relative error {err:e} {al:?}");
    }
}

fn run(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_anygs2mesh")).args(args).output().expect("binary runs")
}

fn json(o: &std::process::Output) -> serde_json::Value {
    assert!(o.status.success(), "failed:\n{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_str(String::from_utf8_lossy(&o.stdout).trim()).unwrap()
}

#[test]
fn cli_aligns_saves_the_transform_and_draws_error_meshes() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let pred = bunny();
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(7);
    let truth = random_similarity(&mut rng);
    let (pred_path, gt_path) = (d.join("pred.ply"), d.join("gt.obj"));
    // The prediction: the bunny with noise of 0.1 % of its size; the ground truth: the
    // clean bunny under a random similarity.
    write_mesh(&noisy(&pred, 0.001, &mut rng), &pred_path).unwrap();
    write_mesh(&transformed(&pred, &truth), &gt_path).unwrap();
    let (p, g) = (pred_path.to_str().unwrap(), gt_path.to_str().unwrap());
    let t = d.join("t.json");
    let err = d.join("err.ply");
    let rrd = d.join("err.rrd");
    let args = ["eval", p, "--gt", g, "--samples", "30000", "--thresholds", "0.002,0.005,0.01", "--align", "similarity", "--icp"];
    let mut first = args.to_vec();
    first.extend(["--save-transform", t.to_str().unwrap(), "--error-mesh", err.to_str().unwrap(), "--rrd", rrd.to_str().unwrap(), "--json"]);
    let a = json(&run(&first));
    assert!(a["chamfer"].as_f64().unwrap() < 0.002, "{a}");
    let fs = a["fscores"].as_array().unwrap();
    assert_eq!(fs.len(), 3, "{a}");
    let f: Vec<f64> = fs.iter().map(|x| x["fscore"].as_f64().unwrap()).collect();
    assert!(f[0] <= f[1] && f[1] <= f[2] && f[2] > 0.99, "F-scores grow with the threshold: {f:?}");
    assert_eq!(a["threshold"].as_f64().unwrap() as f32, 0.01f32);
    let al = &a["alignment"];
    assert!((al["scale"].as_f64().unwrap() * truth.scale - 1.0).abs() < 1e-3, "{al}");

    // The saved transform alone reproduces the aligned numbers.
    let b = json(&run(&["eval", p, "--gt", g, "--samples", "30000", "--gt-transform", t.to_str().unwrap(), "--json"]));
    assert!((b["chamfer"].as_f64().unwrap() - a["chamfer"].as_f64().unwrap()).abs() < 1e-9, "{a}\n{b}");
    assert!(b.get("alignment").is_none());

    // Error meshes: both coloured, same vertex counts as their sources.
    let e = read_mesh(&err).unwrap();
    let eg = read_mesh(&d.join("err.gt.ply")).unwrap();
    assert_eq!(e.positions.len(), read_mesh(&pred_path).unwrap().positions.len());
    assert_eq!(eg.positions.len(), pred.positions.len());
    assert!(e.colors.len() == e.positions.len() && eg.colors.len() == eg.positions.len());
    let bytes = std::fs::read(&rrd).unwrap();
    assert!(bytes.len() > 100_000 && bytes.starts_with(b"RRF"), "an .rrd of {} bytes", bytes.len());

    // Without alignment the frames do not match and the scores say so.
    let c = json(&run(&["eval", p, "--gt", g, "--samples", "30000", "--json"]));
    assert!(c["fscore"].as_f64().unwrap() < 0.2, "{c}");
}

#[test]
fn cli_rejects_meaningless_eval_settings() {
    let dir = tempfile::tempdir().unwrap();
    let m = dir.path().join("m.ply");
    write_mesh(&bunny(), &m).unwrap();
    let m = m.to_str().unwrap();
    for (args, needle) in [
        (vec!["--threshold", "0"], "threshold 0"),
        (vec!["--thresholds", "0.01,-1"], "threshold -1"),
        (vec!["--samples", "0"], "--samples 0"),
        (vec!["--samples", "100000000000"], "at most 50000000"),
        (vec!["--crop-to-gt", "-1"], "--crop-to-gt -1"),
        (vec!["--gt-transform", "nothere.json"], "nothere.json"),
        (vec!["--error-mesh", "/nonexistent-folder/e.ply"], "/nonexistent-folder"),
    ] {
        let mut a = vec!["eval", m, "--gt", m];
        a.extend(args.iter());
        let o = run(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(needle), "{args:?}: {err}");
    }
}

#[test]
fn completeness_over_what_the_cameras_saw_ignores_the_far_side() {
    // The prediction lacks the fifth of the bunny facing +z; three cameras on the -z side
    // cannot see most of it, so masked completeness is far better and the seen share
    // is well below 1, while accuracy (against the whole ground truth) is unchanged.
    let dir = tempfile::tempdir().unwrap();
    let gt = bunny();
    let pred = cut(&gt, Vec3::Z, 0.8);
    let (g, p, c) = (dir.path().join("gt.ply"), dir.path().join("pred.ply"), dir.path().join("cams.json"));
    write_mesh(&gt, &g).unwrap();
    write_mesh(&pred, &p).unwrap();
    let cams: Vec<anygs2mesh::camera::Camera> = [-0.3f32, 0.0, 0.3]
        .iter()
        .enumerate()
        .map(|(i, &x)| {
            let centre = Vec3::new(x, 0.0, -2.5);
            let f = (-centre).normalize();
            let r = Vec3::Y.cross(f).normalize();
            anygs2mesh::camera::Camera::from_cam_to_world(
                format!("c{i}"),
                160,
                160,
                [200.0, 200.0, 80.0, 80.0],
                glam::Mat3::from_cols(r, f.cross(r), f),
                centre,
            )
        })
        .collect();
    anygs2mesh::camera::write_cameras_json(&cams, &c).unwrap();
    let (g, p, c) = (g.to_str().unwrap(), p.to_str().unwrap(), c.to_str().unwrap());
    let full = json(&run(&["eval", p, "--gt", g, "--samples", "30000", "--json"]));
    let seen = json(&run(&["eval", p, "--gt", g, "--samples", "30000", "--seen-from", c, "--json"]));
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap();
    assert!(full.get("gt_seen_fraction").is_none());
    assert!(f(&seen, "gt_seen_fraction") > 0.3 && f(&seen, "gt_seen_fraction") < 0.7, "{seen}");
    assert!(f(&full, "recall") < 0.85 && f(&seen, "recall") > 0.97, "{full}\n{seen}");
    assert!(f(&seen, "completeness") < 0.25 * f(&full, "completeness"), "{full}\n{seen}");
    assert_eq!(f(&seen, "accuracy"), f(&full, "accuracy"));
    // A cameras file that is not there is an error naming it.
    let o = run(&["eval", p, "--gt", g, "--seen-from", "/nonexistent/cams.json"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("/nonexistent/cams.json"));
}
