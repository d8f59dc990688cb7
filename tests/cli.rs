//! The command line, run as a user would: sample, render, mesh, eval, and its errors.

use std::path::Path;
use std::process::{Command, Output};

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_anygs2mesh")).args(args).output().expect("binary runs")
}

fn ok(args: &[&str]) -> Output {
    let o = run(args);
    assert!(o.status.success(), "{args:?} failed:\n{}", String::from_utf8_lossy(&o.stderr));
    o
}

/// Shape of a float32 `.npy` file.
fn npy_shape(p: &Path) -> Vec<usize> {
    let b = std::fs::read(p).unwrap();
    assert_eq!(&b[..6], b"\x93NUMPY");
    let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
    let h = std::str::from_utf8(&b[10..10 + hl]).unwrap();
    assert!(h.contains("'<f4'"));
    let s = &h[h.find("'shape': (").unwrap() + 10..];
    let s = &s[..s.find(')').unwrap()];
    let shape: Vec<usize> = s.split(',').filter(|t| !t.trim().is_empty()).map(|t| t.trim().parse().unwrap()).collect();
    assert_eq!(b.len(), 10 + hl + 4 * shape.iter().product::<usize>());
    shape
}

#[test]
fn sample_render_mesh_eval() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let sample = d.join("sample");
    ok(&["sample", "-o", sample.to_str().unwrap()]);
    let scene = sample.join("scene.ply");
    for f in ["scene.ply", "gt.obj", "cameras.json"] {
        assert!(sample.join(f).is_file(), "{f}");
    }
    // render with loaded cameras, rescaled
    let r = d.join("r");
    ok(&[
        "render",
        scene.to_str().unwrap(),
        "--cameras",
        sample.join("cameras.json").to_str().unwrap(),
        "--resolution",
        "96x64",
        "--view",
        "2",
        "-o",
        r.to_str().unwrap(),
    ]);
    assert_eq!(npy_shape(&r.join("depth_median.npy")), vec![64, 96]);
    assert_eq!(npy_shape(&r.join("depth_expected.npy")), vec![64, 96]);
    assert_eq!(npy_shape(&r.join("alpha.npy")), vec![64, 96]);
    assert_eq!(npy_shape(&r.join("normal.npy")), vec![64, 96, 3]);
    let png = image::open(r.join("rgb.png")).unwrap();
    assert_eq!((png.width(), png.height()), (96, 64));
    // mesh with orbit cameras to OBJ, then evaluate against the analytic ground truth
    let m = d.join("m.obj");
    let o = ok(&["mesh", scene.to_str().unwrap(), "--orbit", "16", "--resolution", "160x160", "--depth", "expected", "-o", m.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("voxel") && err.contains("region of interest") && err.contains("from the cameras"), "settings are printed: {err}");
    // The automatic settings are said; `--depth expected` runs no multi-view check, so no
    // verdict is announced.
    assert!(err.contains("a rendering-oriented splat (the multi-view check keeps under 50 %"), "{err}");
    assert!(!err.contains("the multi-view check of views 9-16"), "{err}");
    let e = ok(&["eval", m.to_str().unwrap(), "--gt", sample.join("gt.obj").to_str().unwrap(), "--samples", "20000", "--json"]);
    let line = String::from_utf8_lossy(&e.stdout);
    let v: serde_json::Value = serde_json::from_str(line.trim()).unwrap();
    assert!(v["chamfer"].as_f64().unwrap() < 0.01, "{v}");
    assert!(v["fscore"].as_f64().unwrap() > 0.8, "{v}");
    // The same with free-space carving: said in the settings line, a mesh as good.
    let m = d.join("carved.obj");
    let o = ok(&[
        "mesh",
        scene.to_str().unwrap(),
        "--orbit",
        "16",
        "--resolution",
        "160x160",
        "--depth",
        "expected",
        "--free-space",
        "carve",
        "-o",
        m.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("views carve free space"), "{err}");
    let e = ok(&["eval", m.to_str().unwrap(), "--gt", sample.join("gt.obj").to_str().unwrap(), "--samples", "20000", "--json"]);
    let c: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&e.stdout).trim()).unwrap();
    assert!(c["chamfer"].as_f64().unwrap() < 0.01 && c["fscore"].as_f64().unwrap() > 0.8, "{c}");
    // `consistent` checks every view against the previous ones: after 16 views the
    // sample's disks are found surface-like and nothing adapts, so the mesh is the one of
    // `--splat surface`, byte for byte.
    let (auto, surface) = (d.join("auto.ply"), d.join("surface.ply"));
    let o = ok(&["mesh", scene.to_str().unwrap(), "--orbit", "20", "--resolution", "96x96", "--depth", "consistent", "-o", auto.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("after 16 views: the multi-view check of views 9-16 kept most pixels: a surface-like splat"), "{err}");
    let o = ok(&[
        "mesh",
        scene.to_str().unwrap(),
        "--orbit",
        "20",
        "--resolution",
        "96x96",
        "--depth",
        "consistent",
        "--splat",
        "surface",
        "-o",
        surface.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("kept most pixels: a surface-like splat (the automatic settings stay") && !err.contains("carving"), "{err}");
    assert_eq!(std::fs::read(&auto).unwrap(), std::fs::read(&surface).unwrap());
    // The default depth, the network, runs until that verdict and then stops (its rule
    // fuses a surface-like splat's median).
    let o = ok(&["mesh", scene.to_str().unwrap(), "--orbit", "20", "--resolution", "96x96", "-o", auto.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("depth: the AnyGS2Mesh network") && err.contains("after 16 views: the network stops"), "{err}");
}

#[test]
fn errors_are_clear_and_fail_the_command() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.ply");
    let o = run(&["mesh", missing.to_str().unwrap(), "--orbit", "4"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("nope.ply"));

    let trunc = dir.path().join("trunc.ply");
    let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\nend_header\n".to_vec();
    b.extend([0u8; 12]);
    std::fs::write(&trunc, b).unwrap();
    let o = run(&["render", trunc.to_str().unwrap(), "--orbit", "2"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("trunc.ply") && err.contains("truncated"), "{err}");

    let o = run(&["mesh", trunc.to_str().unwrap()]);
    assert!(!o.status.success());
    let o = run(&["eval", missing.to_str().unwrap(), "--gt", missing.to_str().unwrap()]);
    assert!(!o.status.success());

    // Numbers a user can get wrong are checked before anything runs.
    let sample = dir.path().join("sample");
    ok(&["sample", "-o", sample.to_str().unwrap()]);
    let scene = sample.join("scene.ply");
    for (args, needle) in [
        (vec!["--orbit", "4", "--fov", "180"], "--fov 180"),
        (vec!["--orbit", "4", "--fov", "-5"], "--fov -5"),
        (vec!["--orbit", "100000000"], "--orbit 100000000"),
        (vec!["--orbit", "4", "--resolution", "64xabc"], "'abc' is not a whole number"),
    ] {
        let mut a = vec!["render", scene.to_str().unwrap()];
        a.extend(args.iter());
        let o = run(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(needle) && !err.contains("panicked"), "{args:?}: {err}");
    }
    // Fusion settings name the flag and the value (negative numbers parse without '=').
    for (args, needle) in [
        (vec!["--voxel-size", "-0.01"], "--voxel-size -0.01"),
        (vec!["--voxel-size", "0.01", "--truncation", "0.001"], "--truncation 0.001"),
        (vec!["--gaussian-depth", "either", "--depth", "median"], "it needs --depth consistent"),
        (vec!["--min-weight", "-1"], "--min-weight -1: must be a finite weight > 0"),
        (vec!["--min-weight", "nan"], "--min-weight NaN"),
        (vec!["--min-weight", "1000"], "above the voxel weight cap --max-weight 64"),
    ] {
        let mut a = vec!["mesh", scene.to_str().unwrap(), "--orbit", "2", "--resolution", "32x32", "-o", "/tmp/never-written.ply"];
        a.extend(args.iter());
        let o = run(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        // Rejected before the settings line ("... block budget ...") describes them.
        assert!(!o.status.success() && err.contains(needle) && !err.contains("TsdfConfig") && !err.contains("block budget"), "{args:?}: {err}");
    }
    // Generated scenes: no empty scene, no silent single camera, no allocation abort.
    let gen_out = dir.path().join("gen");
    for (args, needle) in
        [(vec!["--gaussians", "0"], "--gaussians 0"), (vec!["--gaussians", "1000000000"], "--gaussians 1000000000"), (vec!["--views", "0"], "--views 0")]
    {
        let mut a = vec!["gen-scene", "-o", gen_out.to_str().unwrap()];
        a.extend(args.iter());
        let o = run(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(needle) && !err.contains("panicked"), "{args:?}: {err}");
    }
    assert!(!gen_out.exists(), "nothing written by a refused gen-scene");
    // Durations and rates of the live commands (a negative or NaN one panicked in
    // `Duration::from_secs_f64`); a publisher's input is checked before it waits.
    let not_mcap = sample.join("cameras.json");
    for (args, needle) in [
        (vec!["serve", "-o", "/tmp/never.ply", "--idle-timeout", "-1"], "-1 s: expected 0..=604800 seconds"),
        (vec!["serve", "-o", "/tmp/never.ply", "--idle-timeout", "nan"], "NaN s"),
        (vec!["serve", "-o", "/tmp/never.ply", "--region-views", "0"], "--region-views"),
        (vec!["replay", not_mcap.to_str().unwrap(), "-o", "/tmp/never.ply", "--region-views", "65"], "--region-views"),
        (vec!["publish", scene.to_str().unwrap(), "--orbit", "2", "--wait", "1e30"], "expected 0..=604800 seconds"),
        (vec!["publish", scene.to_str().unwrap(), "--orbit", "2", "--rate", "-1"], "-1 views/s"),
        (vec!["publish", scene.to_str().unwrap(), "--orbit", "2", "--rate", "nan"], "NaN views/s"),
        (vec!["publish", "--from", not_mcap.to_str().unwrap(), "--wait", "600"], "not an MCAP file"),
        (vec!["publish", "/nonexistent/scene.ply", "--orbit", "2", "--wait", "600"], "/nonexistent/scene.ply"),
    ] {
        let t = std::time::Instant::now();
        let o = run(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(needle) && !err.contains("panicked"), "{args:?}: {err}");
        assert!(t.elapsed().as_secs() < 60, "{args:?}: refused only after waiting");
    }
}

#[test]
fn depth_model_meshes_with_a_weight_file_and_reports_bad_ones() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let sample = d.join("sample");
    ok(&["sample", "-o", &s(&sample)]);
    let w = d.join("tiny.safetensors");
    let o = ok(&["weights", "init", "--config", "tiny", "-o", &s(&w)]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("3510041 parameters"));
    let info = String::from_utf8_lossy(&ok(&["weights", "info", &s(&w)]).stdout).to_string();
    assert!(info.contains("\"preset\": \"tiny\"") && info.contains("KV cache"), "{info}");
    let mesh = d.join("m.ply");
    let scene = s(&sample.join("scene.ply"));
    let o = ok(&["mesh", &scene, "--orbit", "3", "--resolution", "96x72", "--depth", "model", "--weights", &s(&w), "-o", &s(&mesh)]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("3 views in"), "{err}");
    let m = anygs2mesh::fusion::read_mesh(&mesh).unwrap();
    assert!(m.triangles.len() > 1000, "{} triangles", m.triangles.len());
    // without --weights: the shipped models/tiny.safetensors, built into the binary (run
    // from a folder with no checkout, as after `cargo install`)
    let o = Command::new(env!("CARGO_BIN_EXE_anygs2mesh"))
        .args(["mesh", &scene, "--orbit", "2", "--resolution", "96x72", "--depth", "model", "-o", &s(&mesh)])
        .current_dir(d)
        .env_remove("CARGO_MANIFEST_DIR")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("depth: the AnyGS2Mesh network (built-in models/tiny.safetensors weights"), "{err}");
    let shipped = anygs2mesh::fusion::read_mesh(&mesh).unwrap();
    assert!(shipped.triangles.len() > 500);
    let info = String::from_utf8_lossy(&ok(&["weights", "info"]).stdout).to_string();
    assert!(info.contains("\"preset\": \"tiny\"") && info.contains("KV cache"), "{info}");
    // the default is the network: no --depth gives its mesh, and the network runs on every
    // view; before a verdict on the splat (16 views) its rule fuses the prior through the
    // multi-view check, as `consistent` does, so those meshes are equal too
    let (dflt, cons) = (d.join("default.ply"), d.join("consistent.ply"));
    let o = ok(&["mesh", &scene, "--orbit", "2", "--resolution", "96x72", "--report-json", "-o", &s(&dflt)]);
    let reports: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(reports.len(), 2);
    assert!(reports.iter().all(|r| r["network_ran"] == true), "{reports:?}");
    let o = ok(&["mesh", &scene, "--orbit", "2", "--resolution", "96x72", "--depth", "consistent", "--report-json", "-o", &s(&cons)]);
    assert!(String::from_utf8_lossy(&o.stdout).lines().all(|l| l.contains("\"network_ran\":false")));
    let default_mesh = anygs2mesh::fusion::read_mesh(&dflt).unwrap().triangles;
    assert_eq!(default_mesh, shipped.triangles);
    assert_eq!(anygs2mesh::fusion::read_mesh(&cons).unwrap().triangles, default_mesh);
    // `photometric` runs from the command line and meshes (its effect: tests/reconstruction.rs)
    let photo = d.join("photometric.ply");
    ok(&["mesh", &scene, "--orbit", "4", "--resolution", "96x72", "--depth", "photometric", "-o", &s(&photo)]);
    assert!(anygs2mesh::fusion::read_mesh(&photo).unwrap().triangles.len() > 500);
    // a missing or foreign weight file is a clear error before any view
    let o = run(&["mesh", &scene, "--orbit", "2", "--depth", "model", "--weights", &s(&d.join("none.safetensors")), "-o", &s(&mesh)]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("none.safetensors"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&["mesh", &scene, "--orbit", "2", "--depth", "model", "--weights", &scene, "-o", &s(&mesh)]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("scene.ply"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&["weights", "info", &s(d)]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("is a folder, not a weights file"), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn failed_runs_leave_existing_outputs_untouched_and_fail() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let sample = d.join("sample");
    ok(&["sample", "-o", sample.to_str().unwrap()]);
    let scene = sample.join("scene.ply");
    let out = d.join("m.ply");
    std::fs::write(&out, b"a good mesh from an earlier run").unwrap();
    let before = std::fs::read(&out).unwrap();

    // Every view exceeds the block budget: the budget is the error, nothing is written.
    let rrd = d.join("r.rrd");
    std::fs::write(&rrd, b"an earlier recording").unwrap();
    let o = run(&[
        "mesh",
        scene.to_str().unwrap(),
        "--orbit",
        "4",
        "--resolution",
        "64x64",
        "--max-blocks",
        "1",
        "-o",
        out.to_str().unwrap(),
        "--rrd",
        rrd.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("no view was integrated") && err.contains("block budget exceeded"), "{err}");
    assert_eq!(std::fs::read(&out).unwrap(), before, "the earlier output survives");
    assert_eq!(std::fs::read(&rrd).unwrap(), b"an earlier recording");

    // Replaying a file that is not an MCAP recording.
    let bogus = d.join("bogus.mcap");
    std::fs::write(&bogus, b"this is not an MCAP file at all").unwrap();
    let o = run(&["replay", bogus.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    assert!(!o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read(&out).unwrap(), before);

    // An output that cannot be written is found before the run, not after it.
    let blocker = d.join("file");
    std::fs::write(&blocker, b"x").unwrap();
    let o = run(&["mesh", scene.to_str().unwrap(), "--orbit", "4", "-o", blocker.join("m.ply").to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("cannot create the folder"), "{err}");
    assert!(!err.contains("views in"), "no view should have been processed: {err}");
    // A full disk (Linux's /dev/full) is an error naming the file, never a panic.
    if Path::new("/dev/full").exists() {
        for args in [
            vec!["record", scene.to_str().unwrap(), "--orbit", "2", "--resolution", "32x32", "-o", "/dev/full"],
            vec!["mesh", scene.to_str().unwrap(), "--orbit", "2", "--resolution", "32x32", "-o", out.to_str().unwrap(), "--record", "/dev/full"],
        ] {
            let o = run(&args);
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(!o.status.success() && err.contains("/dev/full") && !err.contains("panicked"), "{args:?}: {err}");
        }
        assert_eq!(std::fs::read(&out).unwrap(), before);
    }
    // No temporary files are left behind by the runs above.
    let leftovers: Vec<_> =
        std::fs::read_dir(d).unwrap().filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| n.starts_with('.')).collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}
