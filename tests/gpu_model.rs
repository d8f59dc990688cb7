//! The network on burn's wgpu backend gives the CPU's output: the shipped weights, three
//! streamed views (the KV cache grows and is read), `D*` and the confidence within 1e-3
//! relative; and the `paper` preset's architecture runs one view on wgpu (at reduced
//! width on a CPU adapter, the full preset where a real GPU is present: set
//! `ANYGS2MESH_PAPER_FULL=1`). `ANYGS2MESH_GPU_MODEL_VIEWS=5@640x480` streams more views at
//! the product's size (default `3@128x96`; minutes per view on lavapipe).
//!
//! In every default build (the `gpu` feature: burn's wgpu backend); the test command runs
//! it on lavapipe where there is no GPU.
#![cfg(feature = "gpu")]

use anygs2mesh::camera::{Camera, OrbitSpec, orbit_cameras};
use anygs2mesh::model::{ModelConfig, ModelDevice, Network, StreamState, ViewInput, util};
use anygs2mesh::render::{DepthChoice, RenderSettings, render};
use anygs2mesh::scene::GaussianScene;
use anygs2mesh::synth::{SplatParams, sample_scene};

fn scene_and_cameras(n: usize, w: u32, h: u32) -> (GaussianScene, Vec<Camera>) {
    let scene = sample_scene().splats(&SplatParams { count: 4000, ..Default::default() });
    let (lo, hi) = scene.robust_bounds(0.01);
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: n, width: w, height: h, ..Default::default() });
    (scene, cams)
}

/// `D*`, confidence and KV bytes per streamed view.
fn stream(net: &Network, scene: &GaussianScene, cams: &[Camera]) -> Vec<(Vec<f32>, Vec<f32>, u64)> {
    let ctx = net.encode_scene(scene, 0).unwrap();
    let mut state = StreamState::new(&net.config);
    cams.iter()
        .map(|c| {
            let out = render(scene, c, &RenderSettings::default());
            let depth = out.masked_depth(DepthChoice::Median);
            let view = ViewInput { camera: c, rgb: &out.rgb, depth: &depth, mask: &out.mask, expected: &out.depth_expected };
            let p = net.forward_view(&view, &ctx, &mut state).unwrap();
            (util::to_vec(p.depth), util::to_vec(p.confidence), state.cache.stats().total_bytes)
        })
        .collect()
}

/// Views and size of the shipped-weights test: `ANYGS2MESH_GPU_MODEL_VIEWS` (`N@WxH`), else 3 at 128x96.
fn views_and_size() -> (usize, u32, u32) {
    let Ok(spec) = std::env::var("ANYGS2MESH_GPU_MODEL_VIEWS") else { return (3, 128, 96) };
    let parse = || -> Option<(usize, u32, u32)> {
        let (n, wh) = spec.split_once('@')?;
        let (w, h) = wh.split_once('x')?;
        Some((n.parse().ok()?, w.parse().ok()?, h.parse().ok()?))
    };
    parse().filter(|&(n, w, h)| n >= 2 && w >= 14 && h >= 14).unwrap_or_else(|| panic!("ANYGS2MESH_GPU_MODEL_VIEWS={spec}: expected N@WxH, N >= 2"))
}

fn max_rel(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs() / x.abs().max(1e-3)).fold(0f32, f32::max)
}

#[test]
fn shipped_weights_on_wgpu_equal_the_cpu_kv_cache_included() {
    let weights = anygs2mesh::model::default_weights();
    let cpu = anygs2mesh::model::weights::load(&weights, ModelDevice::Cpu.device().unwrap()).unwrap();
    let gpu = anygs2mesh::model::weights::load(&weights, ModelDevice::Wgpu.device().unwrap()).unwrap();
    let (n, w, h) = views_and_size();
    let (scene, cams) = scene_and_cameras(n, w, h);
    let (a, b) = (stream(&cpu, &scene, &cams), stream(&gpu, &scene, &cams));
    for (i, ((da, ca, ka), (db, cb, kb))) in a.iter().zip(&b).enumerate() {
        let (dd, dc) = (max_rel(da, db), max_rel(ca, cb));
        eprintln!("view {i}: D* {dd:.2e} relative, confidence {dc:.2e}, KV {ka} vs {kb} bytes");
        assert!(dd < 1e-3 && dc < 1e-3, "view {i}: D* differs by {dd}, confidence by {dc} (relative)");
        assert_eq!(ka, kb, "view {i}: KV cache bytes");
        if i > 0 {
            assert!(*ka > a[i - 1].2, "the KV cache grows with the views");
        }
    }
}

#[test]
fn the_paper_architecture_runs_one_view_on_wgpu() {
    let full = std::env::var_os("ANYGS2MESH_PAPER_FULL").is_some();
    let mut c = ModelConfig::paper();
    if !full {
        // The same modules and depths' structure at a width a CPU adapter runs in minutes.
        c.dim = 64;
        c.heads = 4;
        c.stem_blocks = 2;
        c.gsrt_depth = 4;
        c.dpt.layers = [0, 1, 2, 3];
        c.dpt.out_channels = [32, 32, 64, 64];
        c.dpt.features = 32;
        c.dpt.head_features = 16;
        c.ptv3.channels = vec![8, 16, 16, 32, 32];
        c.ptv3.heads = vec![1, 2, 2, 4, 4];
        c.ptv3.out_dim = 16;
        c.gauss_head.hidden = 32;
        c.shdr.align_channels = vec![8, 16, 16, 16];
        c.shdr.fusion_channels = vec![8, 16, 16, 32];
    }
    let net = Network::new(c, ModelDevice::Wgpu.device().unwrap()).unwrap();
    let (scene, cams) = scene_and_cameras(1, 140, 112);
    let out = stream(&net, &scene, &cams);
    let (d, conf, kv) = &out[0];
    assert_eq!(d.len(), 140 * 112);
    assert!(d.iter().chain(conf).all(|v| v.is_finite()), "non-finite output");
    assert!(*kv > 0, "the view entered the KV cache");
}
