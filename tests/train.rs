//! Training: fixed seeds give the same run, a resumed run equals an uninterrupted one, and
//! the generator is reproducible with disjoint train/eval splits.

mod common;

use anygs2mesh::model::{ModelConfig, weights};
use anygs2mesh::train::data::{DataConfig, Split, sample};
use anygs2mesh::train::{TrainConfig, train};
use burn::prelude::*;
use std::sync::atomic::AtomicBool;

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
    let stop = AtomicBool::new(false);
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let c = tempfile::tempdir().unwrap();
    let ra = train(&cfg(2), a.path(), None, false, &stop).unwrap();
    assert_eq!(ra.steps_run, 2);
    train(&cfg(2), b.path(), None, false, &stop).unwrap();
    // interrupted after one step, then resumed
    train(&cfg(1), c.path(), None, false, &stop).unwrap();
    let rc = train(&cfg(2), c.path(), None, false, &stop).unwrap();
    assert_eq!(rc.steps_run, 1, "resume continues at step 1");
    let (pa, pb, pc) = (params(&a.path().join("weights.safetensors")), params(&b.path().join("weights.safetensors")), params(&c.path().join("weights.safetensors")));
    assert_eq!(pa, pb, "same seed, different runs");
    assert_eq!(pa, pc, "resumed run differs");
    let csv = std::fs::read_to_string(c.path().join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    assert!(csv.starts_with("step,lr,loss,depth,normal,consistency,prior_depth"));
    // another seed is another run, and the folder refuses to mix them
    let mut other = cfg(3);
    other.seed = 5;
    assert!(train(&other, c.path(), None, false, &stop).is_err());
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
