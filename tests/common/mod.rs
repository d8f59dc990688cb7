//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

/// The checkout under test: `CARGO_MANIFEST_DIR` as cargo sets it when it runs a test (the
/// compiled-in `env!` value can name an old checkout: cargo does not rebuild a test whose
/// checkout moved with unchanged sources).
pub fn repo_dir() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
}

/// `../shared/data` next to the project. The real test material is required: tests that
/// need it fail loudly when it is missing rather than passing without checking anything.
pub fn data_dir() -> PathBuf {
    let d = repo_dir().join("../shared/data");
    assert!(d.is_dir(), "test data not found at {} (the project expects ../shared/data)", d.display());
    d
}

/// A float32 tensor from a safetensors file.
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Reads every F32 tensor of a `.safetensors` file (8-byte header length, JSON header,
/// raw little-endian data).
pub fn read_safetensors(path: &std::path::Path) -> HashMap<String, Tensor> {
    let b = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&b[8..8 + n]).unwrap();
    let data = &b[8 + n..];
    let mut out = HashMap::new();
    for (k, v) in header.as_object().unwrap() {
        if k == "__metadata__" {
            continue;
        }
        assert_eq!(v["dtype"], "F32", "{k}");
        let shape: Vec<usize> = v["shape"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as usize).collect();
        let off: Vec<usize> = v["data_offsets"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as usize).collect();
        let vals = data[off[0]..off[1]].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        out.insert(k.clone(), Tensor { shape, data: vals });
    }
    out
}

/// A network config small enough for fast tests with every module present (a 1-block
/// DINOv2 stem, 2 GSRT pairs, 2 PTv3 stages).
pub fn micro_config() -> anygs2mesh::model::ModelConfig {
    use anygs2mesh::model::config::Ptv3Config;
    let mut c = anygs2mesh::model::ModelConfig::tiny();
    c.preset = "micro".into();
    c.dim = 32;
    c.heads = 2;
    c.window = 3;
    c.stem_blocks = 1;
    c.stem_pos_grid = 4;
    c.gsrt_depth = 2;
    c.dpt.layers = [0, 0, 1, 1];
    c.dpt.out_channels = [8, 8, 16, 16];
    c.dpt.features = 8;
    c.dpt.head_features = 8;
    c.ptv3 = Ptv3Config { grid: 20, channels: vec![8, 16], depths: vec![1, 1], heads: vec![2, 2], dec_depth: 1, patch: 32, out_dim: 8 };
    c.gauss_head.hidden = 16;
    c.shdr.align_channels = vec![8, 8];
    c.shdr.fusion_channels = vec![8, 8];
    c
}

/// The camera of brush's gradient reference cases (`golden/grads`): 123x82, at z = -8.
pub fn golden_camera() -> anygs2mesh::camera::Camera {
    anygs2mesh::camera::Camera::from_cam_to_world("golden".into(), 123, 82, [61.5, 61.5, 61.5, 41.0], glam::Mat3::IDENTITY, glam::Vec3::new(0.123, 0.456, -8.0))
}

/// The raw Gaussians of a gradient reference case.
pub fn golden_params(t: &HashMap<String, Tensor>) -> anygs2mesh::render::grad::GaussianParams<f32> {
    let n = t["means"].shape[0];
    let v3 = |k: &str, i: usize| -> [f32; 3] { t[k].data[3 * i..3 * i + 3].try_into().unwrap() };
    anygs2mesh::render::grad::GaussianParams {
        means: (0..n).map(|i| v3("means", i)).collect(),
        log_scales: (0..n).map(|i| v3("scales", i)).collect(),
        quats: (0..n).map(|i| t["quats"].data[4 * i..4 * i + 4].try_into().unwrap()).collect(),
        opacity_logits: t["opacities"].data.clone(),
        sh: t["coeffs"].data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
    }
}

/// How far `ours` may be from `reference`: an absolute bound, or a fraction of the
/// reference's largest magnitude.
#[derive(Clone, Copy)]
pub enum Tolerance {
    Abs(f32),
    OfScale(f32),
}

/// Asserts `ours` equals `reference` within `tol` (largest absolute difference), and that
/// the reference is not all zeros (so the check cannot pass trivially). Prints both.
pub fn assert_close(name: &str, ours: &[f32], reference: &[f32], tol: Tolerance) {
    assert_eq!(ours.len(), reference.len(), "{name}: length");
    let worst = ours.iter().zip(reference).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    let scale = reference.iter().map(|v| v.abs()).fold(0f32, f32::max);
    eprintln!("{name}: max |diff| {worst:.3e}, max |ref| {scale:.3e}");
    assert!(scale > 0.0, "{name}: the reference is all zeros");
    let bound = match tol {
        Tolerance::Abs(a) => a,
        Tolerance::OfScale(r) => r * scale,
    };
    assert!(worst.is_finite() && worst <= bound, "{name}: max abs difference {worst:e} > {bound:e}");
}

/// `object` in a fog (a rendering-oriented splat: the multi-view check keeps few of its
/// pixels, tests/agreement.rs): `n` faint isotropic Gaussians (opacity 0.12, sigma 4 % of its extent)
/// spread uniformly through its bounds, grey (SH DC only). Deterministic.
pub fn in_fog(object: &anygs2mesh::scene::GaussianScene, n: usize) -> anygs2mesh::scene::GaussianScene {
    let (lo, hi) = object.robust_bounds(0.005);
    let extent = (hi - lo).max_element();
    let k = object.sh_coeffs();
    let mut fog = anygs2mesh::scene::GaussianScene { sh_degree: object.sh_degree, ..Default::default() };
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut unit = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32
    };
    for _ in 0..n {
        let t = glam::Vec3::new(unit(), unit(), unit());
        fog.means.push(lo + (hi - lo) * t);
        fog.scales.push(glam::Vec3::splat(0.04 * extent));
        fog.rotations.push(glam::Quat::IDENTITY);
        fog.opacities.push(0.12);
        fog.sh.push([0.3, 0.3, 0.3]);
        fog.sh.extend(std::iter::repeat_n([0.0; 3], k - 1));
    }
    let mut s = object.clone();
    s.append(&fog).unwrap();
    s
}
