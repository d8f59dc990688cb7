//! Network benchmark: ms per view (streaming, KV cache warm) and peak memory of the `tiny`
//! preset on the CPU (`flex`) at 640x480 and 1600x1200, and KV-cache bytes per view for the
//! `tiny` and `paper` presets (measured for tiny, from the config for paper, whose 1.3 B
//! parameters do not fit this benchmark's budget).
//!
//! Run: `cargo bench --bench model`. Each resolution runs in its own child process so the
//! peak RSS (VmHWM) belongs to that case alone. Scene: the generated sample (40k Gaussians),
//! randomly initialised weights (speed does not depend on the values).

use anygs2mesh::camera::{OrbitSpec, orbit_cameras};
use anygs2mesh::model::{ModelConfig, Network, StreamState, ViewInput};
use anygs2mesh::render::{DepthChoice, RenderSettings, render};
use anygs2mesh::synth::{SplatParams, sample_scene};
use burn::prelude::Device;
use std::time::Instant;

fn vm_hwm_mib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<f64>().ok()).map_or(f64::NAN, |kb| kb / 1024.0)
}

fn run_case(w: u32, h: u32, views: usize) {
    let scene = sample_scene().splats(&SplatParams::default());
    let (lo, hi) = scene.robust_bounds(0.005);
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: views, width: w, height: h, fov_y_deg: 45.0, margin: 1.05 });
    let priors: Vec<_> = cams.iter().map(|c| render(&scene, c, &RenderSettings::default())).collect();
    let depths: Vec<Vec<f32>> = priors.iter().map(|p| p.masked_depth(DepthChoice::Median)).collect();
    let base = vm_hwm_mib();
    let net = Network::new(ModelConfig::tiny(), Device::flex()).unwrap();
    let t = Instant::now();
    let ctx = net.encode_scene(&scene, 0).unwrap();
    let scene_ms = t.elapsed().as_secs_f64() * 1e3;
    let mut state = StreamState::new(&net.config);
    let mut ms = vec![];
    for (i, c) in cams.iter().enumerate() {
        let v = ViewInput { camera: c, rgb: &priors[i].rgb, depth: &depths[i], mask: &priors[i].mask, expected: &priors[i].depth_expected };
        let t = Instant::now();
        let p = net.forward_view(&v, &ctx, &mut state).unwrap();
        let _ = anygs2mesh::model::util::to_vec(p.depth);
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let st = state.cache.stats();
    let mut sorted = ms.clone();
    sorted.sort_by(f64::total_cmp);
    println!(
        "| {w}x{h} | {} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.2} |",
        views,
        scene_ms,
        ms[0],
        sorted[sorted.len() / 2],
        sorted[sorted.len() - 1],
        vm_hwm_mib(),
        st.total_bytes as f64 / st.views_cached as f64 / (1 << 20) as f64
    );
    eprintln!("(peak RSS before the network: {base:.0} MiB; scene voxels {})", ctx.voxels.len());
}

fn main() {
    if let Ok(case) = std::env::var("ANYGS2MESH_BENCH_CASE") {
        let v: Vec<u32> = case.split(['x', ',']).map(|s| s.parse().unwrap()).collect();
        run_case(v[0], v[1], v[2] as usize);
        return;
    }
    let quick = std::env::args().any(|a| a == "--test") || !std::env::args().any(|a| a == "--bench");
    let cases: &[(u32, u32, usize)] = if quick { &[(112, 84, 2)] } else { &[(640, 480, 6), (1600, 1200, 4)] };
    println!("| resolution | views | scene encode (ms) | first view (ms) | median view (ms) | max view (ms) | peak RSS (MiB) | KV MiB per view |");
    println!("|---|---|---|---|---|---|---|---|");
    let exe = std::env::current_exe().unwrap();
    for &(w, h, n) in cases {
        let st = std::process::Command::new(&exe).env("ANYGS2MESH_BENCH_CASE", format!("{w}x{h},{n}")).status().unwrap();
        assert!(st.success(), "case {w}x{h} failed");
    }
    println!();
    println!("| preset | params | KV bytes / token | KV MiB per 640x480 view | KV MiB per 1600x1200 view |");
    println!("|---|---|---|---|---|");
    for c in [ModelConfig::tiny(), ModelConfig::paper()] {
        let params = if c.preset == "tiny" {
            use burn::module::Module;
            Network::new(c.clone(), Device::flex()).unwrap().net.num_params().to_string()
        } else {
            "(not instantiated)".to_string()
        };
        let mib = |w, h| (c.kv_bytes_per_token() * c.tokens_per_view(w, h) as u64) as f64 / (1 << 20) as f64;
        println!("| {} | {} | {} | {:.1} | {:.1} |", c.preset, params, c.kv_bytes_per_token(), mib(640, 480), mib(1600, 1200));
    }
}
