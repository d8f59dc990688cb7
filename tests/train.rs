//! Training: fixed seeds give the same run, a resumed run equals an uninterrupted one, and
//! the generator is reproducible with disjoint train/eval splits.

mod common;

use anygs2mesh::model::{ModelConfig, weights};
use anygs2mesh::train::data::{DataConfig, Split, sample};
use anygs2mesh::train::{TrainConfig, train};
use burn::prelude::*;
use std::sync::atomic::AtomicBool;

/// burn's CPU backend has one global RNG: tests that seed it and initialise networks run
/// one at a time, or a seeded run would not be reproducible.
static RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn micro() -> ModelConfig {
    common::micro_config()
}

fn cfg(steps: u64) -> TrainConfig {
    let mut t = TrainConfig::new(micro());
    t.steps = steps;
    t.warmup = 10;
    t.lr = 1e-3;
    t.checkpoint_every = 1;
    t.views = (2, 2);
    t.side = (42, 56);
    t.gaussians = (1500, 2000);
    t
}

fn params(path: &std::path::Path) -> Vec<f32> {
    let net = weights::load(path, Device::flex()).unwrap();
    anygs2mesh::model::util::to_vec(net.net.gsrt.global_blocks[1].attn.qkv.weight.val())
        .into_iter()
        .chain(anygs2mesh::model::util::to_vec(net.net.shdr.fusion.out.weight.val()))
        .collect()
}

#[test]
fn same_seed_same_run_and_resume_equals_uninterrupted() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let stop = AtomicBool::new(false);
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let c = tempfile::tempdir().unwrap();
    let ra = train(&cfg(2), a.path(), None, false, &stop).unwrap();
    assert_eq!(ra.steps_run, 2);
    train(&cfg(2), b.path(), None, false, &stop).unwrap();
    // interrupted after one step, then resumed
    train(&cfg(1), c.path(), None, false, &stop).unwrap();
    let after_one = params(&c.path().join("weights.safetensors"));
    let rc = train(&cfg(2), c.path(), None, false, &stop).unwrap();
    assert_eq!(rc.steps_run, 1, "resume continues at step 1");
    let (pa, pb, pc) =
        (params(&a.path().join("weights.safetensors")), params(&b.path().join("weights.safetensors")), params(&c.path().join("weights.safetensors")));
    assert_eq!(pa, pb, "same seed, different runs");
    assert_eq!(pa, pc, "resumed run differs");
    let moved = after_one.iter().zip(&pc).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(moved > 1e-6, "the second step did not move the parameters ({moved})");
    let csv = std::fs::read_to_string(c.path().join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    assert!(csv.starts_with("step,lr,loss,depth,confidence,normal,consistency,prior_depth,kept,kept_outliers"), "{csv}");
    // another seed is another run, and the folder refuses to mix them
    let mut other = cfg(3);
    other.seed = 5;
    assert!(train(&other, c.path(), None, false, &stop).is_err());
    // so is another objective (here the object target's tolerance), and nothing trains
    let mut other = cfg(3);
    other.object_keep_tolerance = 0.02;
    let e = train(&other, c.path(), None, false, &stop).unwrap_err().to_string();
    assert!(e.contains("another objective"), "{e}");
    assert_eq!(params(&c.path().join("weights.safetensors")), pc, "a refused resume changed the weights");
}

#[test]
fn generator_is_reproducible_and_splits_are_disjoint() {
    let d = DataConfig { views: (2, 4), side: (40, 60), gaussians: (800, 1200), meshes: vec![] };
    let s1 = sample(Split::Train, 3, 7, &d);
    let s2 = sample(Split::Train, 3, 7, &d);
    assert_eq!(s1.scene.means, s2.scene.means);
    assert_eq!(s1.truth[0].depth, s2.truth[0].depth);
    let e = sample(Split::Eval, 3, 7, &d);
    assert_ne!(s1.scene.means, e.scene.means);
    for s in [&s1, &e] {
        assert!((2..=4).contains(&s.cameras.len()));
        assert_eq!(s.scene.sh_degree, 1, "view-dependent colour");
        for (c, t) in s.cameras.iter().zip(&s.truth) {
            let n = t.depth.iter().filter(|&&z| z > 0.0).count();
            assert!(n > (c.width * c.height) as usize / 20, "the mesh is visible: {n}");
        }
    }
}

/// A folder laid out like `photo-scene`'s output (scene.ply, cameras.json, depth/), from
/// the sample scene's splats and its exact mesh.
fn fitted_folder(dir: &std::path::Path) {
    use anygs2mesh::camera::{OrbitSpec, orbit_cameras, write_cameras_json};
    let synth = anygs2mesh::synth::sample_scene();
    let scene = synth.splats(&anygs2mesh::synth::SplatParams { count: 2000, ..Default::default() });
    let mesh = synth.ground_truth(24);
    let (lo, hi) = mesh.bounds();
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: 6, width: 48, height: 36, fov_y_deg: 50.0, margin: 1.05 });
    std::fs::create_dir_all(dir.join("depth")).unwrap();
    anygs2mesh::scene::write_inria_ply(&scene, &dir.join("scene.ply")).unwrap();
    write_cameras_json(&cams, &dir.join("cameras.json")).unwrap();
    for c in &cams {
        let gt = anygs2mesh::train::raster::rasterize_mesh(&mesh, c);
        anygs2mesh::render::write_npy_f32(&dir.join("depth").join(format!("{}.npy", c.name)), &[36, 48], &gt.depth).unwrap();
    }
}

/// A run of `steps` on one fitted folder written at `scene` (3 views per sample; SHDR
/// and the losses on a 20x16 window of each 48x36 view), starting from fresh micro
/// weights saved in `out`. Returns the config and those weights.
fn fitted_config(scene: &std::path::Path, out: &std::path::Path, steps: u64) -> (TrainConfig, anygs2mesh::model::network::Network) {
    fitted_folder(scene);
    let mut t = cfg(steps);
    t.scenes = vec![scene.to_path_buf()];
    t.views = (3, 3);
    t.crop = Some((20, 16));
    let init = anygs2mesh::model::network::Network::new(micro(), Device::flex()).unwrap();
    let init_path = out.join("init.safetensors");
    weights::save(&init, &init_path).unwrap();
    t.init = Some(init_path);
    (t, init)
}

#[test]
fn training_on_fitted_scene_folders_with_a_frozen_trunk_moves_only_the_heads() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let stop = AtomicBool::new(false);
    let scenes = tempfile::tempdir().unwrap();
    let s0 = scenes.path().join("a");
    let out = tempfile::tempdir().unwrap();
    let (mut t, init) = fitted_config(&s0, out.path(), 2);
    t.scope = anygs2mesh::train::TrainScope::Heads;
    let r = train(&t, &out.path().join("run"), None, false, &stop).unwrap();
    assert_eq!(r.steps_run, 2);
    let net = weights::load(&r.weights, Device::flex()).unwrap();
    let v = |n: &anygs2mesh::model::network::Network| {
        (
            anygs2mesh::model::util::to_vec(n.net.gsrt.global_blocks[1].attn.qkv.weight.val()),
            anygs2mesh::model::util::to_vec(n.net.shdr.fusion.out.weight.val()),
        )
    };
    let ((trunk0, head0), (trunk1, head1)) = (v(&init), v(&net));
    assert_eq!(trunk0, trunk1, "the frozen trunk moved");
    assert!(head0.iter().zip(&head1).any(|(a, b)| (a - b).abs() > 1e-7), "SHDR did not train");
    let csv = std::fs::read_to_string(out.path().join("run").join("metrics.csv")).unwrap();
    let row: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
    assert_eq!(row[12], "3", "three views per sample: {csv}");
    let pixels: usize = row[13].parse().unwrap();
    assert!(pixels > 0 && pixels <= 3 * 20 * 16, "the losses cover the windows only: {pixels} pixels");
    // a folder without ground truth is an error naming the file
    std::fs::remove_file(s0.join("depth").join("view_00000.npy")).ok();
    let first = anygs2mesh::camera::load_cameras(&s0.join("cameras.json")).unwrap()[0].name.clone();
    std::fs::remove_file(s0.join("depth").join(format!("{first}.npy"))).ok();
    let e = format!("{:#}", train(&t, &out.path().join("run2"), None, false, &stop).unwrap_err());
    assert!(e.contains(&first) && e.contains(".npy"), "{e}");
}

#[test]
fn training_shdr_on_a_cached_stream_moves_only_shdr_and_needs_a_frozen_trunk() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let stop = AtomicBool::new(false);
    let scenes = tempfile::tempdir().unwrap();
    let s0 = scenes.path().join("a");
    let out = tempfile::tempdir().unwrap();
    let (mut t, init) = fitted_config(&s0, out.path(), 3);
    t.trunk = anygs2mesh::train::TrunkPass::CachedStream;
    t.keep_target = anygs2mesh::train::KeepTarget::Prior;
    // The cached part must be frozen.
    t.scope = anygs2mesh::train::TrainScope::Heads;
    let e = train(&t, &out.path().join("heads"), None, false, &stop).unwrap_err().to_string();
    assert!(e.contains("--scope shdr"), "{e}");
    t.scope = anygs2mesh::train::TrainScope::Shdr;
    let r = train(&t, &out.path().join("run"), None, false, &stop).unwrap();
    assert_eq!(r.steps_run, 3);
    let net = weights::load(&r.weights, Device::flex()).unwrap();
    let v = |n: &anygs2mesh::model::network::Network| {
        (
            anygs2mesh::model::util::to_vec(n.net.gsrt.global_blocks[1].attn.qkv.weight.val()),
            anygs2mesh::model::util::to_vec(n.net.shdr.align.scale.weight.val()),
            anygs2mesh::model::util::to_vec(n.net.shdr.fusion.out.weight.val()),
        )
    };
    let ((trunk0, align0, fusion0), (trunk1, align1, fusion1)) = (v(&init), v(&net));
    assert_eq!(trunk0, trunk1, "the frozen trunk moved");
    assert_eq!(align0, align1, "SHDR's frozen alignment moved");
    assert!(fusion0.iter().zip(&fusion1).any(|(a, b)| (a - b).abs() > 1e-7), "SHDR's fusion did not train");
    let csv = std::fs::read_to_string(out.path().join("run").join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 4, "{csv}");
    for line in csv.lines().skip(1) {
        let row: Vec<&str> = line.split(',').collect();
        assert_eq!(row[12], "3", "three views per sample: {csv}");
        let pixels: usize = row[13].parse().unwrap();
        assert!(pixels > 0 && pixels <= 3 * 20 * 16, "the losses cover the windows only: {pixels} pixels");
        assert!(row[2].parse::<f32>().unwrap().is_finite());
    }
    // The same run reading the sweep's cues: the agreement-only init is widened, the
    // confidence judges the swept prior, and the new inputs' weights train.
    t.model.shdr.cues = anygs2mesh::model::config::ShdrCues::AgreementAndSweep;
    t.keep_target = anygs2mesh::train::KeepTarget::Swept;
    let r = train(&t, &out.path().join("sweep"), None, false, &stop).unwrap();
    let wide = weights::load(&r.weights, Device::flex()).unwrap();
    assert_eq!(wide.config.shdr.cues, anygs2mesh::model::config::ShdrCues::AgreementAndSweep);
    let skip = anygs2mesh::model::util::to_vec(wide.net.shdr.fusion.confidence_skip.weight.val());
    let old = anygs2mesh::model::util::to_vec(init.net.shdr.fusion.confidence_skip.weight.val());
    assert_eq!(skip.len(), old.len() + 5, "five more input planes");
    assert!(skip[old.len()..].iter().any(|w| w.abs() > 1e-7), "the sweep planes' weights did not train: {skip:?}");
    // Without the sweep's cues there is no swept prior to judge.
    t.model.shdr.cues = anygs2mesh::model::config::ShdrCues::Agreement;
    let e = train(&t, &out.path().join("no-sweep"), None, false, &stop).unwrap_err().to_string();
    assert!(e.contains("--cues agreement-and-sweep"), "{e}");
}

#[test]
fn settings_that_train_nothing_are_refused_before_the_run_folder_is_made() {
    let dir = tempfile::tempdir().unwrap();
    let stop = AtomicBool::new(false);
    for (change, needle) in [
        (Box::new(|c: &mut TrainConfig| c.steps = 0) as Box<dyn Fn(&mut TrainConfig)>, "--steps 0"),
        (Box::new(|c: &mut TrainConfig| c.lr = -1e-3), "--lr -0.001"),
        (Box::new(|c: &mut TrainConfig| c.lr = f64::NAN), "--lr NaN"),
        (Box::new(|c: &mut TrainConfig| c.object_keep_tolerance = 0.0), "--keep-tolerance 0"),
        (Box::new(|c: &mut TrainConfig| c.object_keep_tolerance = f32::NAN), "--keep-tolerance NaN"),
        (Box::new(|c: &mut TrainConfig| c.object_keep_tolerance = 0.6), "--keep-tolerance 0.6"),
    ] {
        let mut c = cfg(1);
        change(&mut c);
        let out = dir.path().join("run");
        let Err(e) = train(&c, &out, None, false, &stop) else { panic!("{needle}: trained") };
        let e = e.to_string();
        assert!(e.contains(needle), "{e}");
        assert!(!out.exists(), "{needle}: the run folder was made");
    }
}
