//! Background benchmark: memory and time per view when the capture has a background 100x
//! the object's extent, for each way of treating it, side by side with the object alone
//! and with the previous default (region = the Gaussians' trimmed bounds, one uniform
//! grid), in one run.
//!
//! Scene: the generated sample object (20k mesh-to-splat disks, known geometry) inside a
//! box room of side 100 object extents (40k disks); 32 orbit views at 256x256; the
//! default depth (`consistent`). Per mode: fusion + meshing ms per view (priors excluded:
//! the same for every mode), allocated blocks and MiB, triangles, and the object's
//! Chamfer / F-score@0.01 (mesh cropped to the ground truth's box + 5 %).
//!
//! Run: `cargo bench --bench background` (`cargo test` runs a smoke version: 8 views at 96x96).

use anygs2mesh::camera::{Camera, OrbitSpec, orbit_cameras};
use anygs2mesh::eval::{EvalSettings, crop_to_box, evaluate, padded_bounds};
use anygs2mesh::fusion::{Mesh, VoxelBlock};
use anygs2mesh::render::RenderSettings;
use anygs2mesh::scene::GaussianScene;
use anygs2mesh::stream::{Background, BoundsFrom, BoundsPolicy, Reconstructor, RegionOfInterest, SessionConfig, ViewFrame};
use anygs2mesh::synth::{self, photo};

struct Row {
    name: &'static str,
    voxel: f32,
    ms_per_view: f64,
    blocks: usize,
    triangles: usize,
    chamfer: f64,
    fscore: f64,
    note: String,
}

fn run(name: &'static str, scene: &GaussianScene, cfg: SessionConfig, cams: &[Camera], gt: &Mesh) -> Row {
    let voxel = cfg.tsdf.voxel_size;
    let mut s = Reconstructor::new(cfg).unwrap();
    s.set_scene(scene.clone());
    let (mut ms, mut views, mut note) = (0.0, 0usize, String::new());
    for (i, c) in cams.iter().enumerate() {
        match s.push_view(ViewFrame { sequence: i as u64, camera: c.clone(), priors: None }) {
            Ok(r) => {
                ms += r.timings.fusion_ms + r.timings.meshing_ms;
                views += 1;
            }
            Err(e) => {
                note = format!("stopped at view {i}: {e}");
                break;
            }
        }
    }
    let mesh = s.mesh();
    let (lo, hi) = padded_bounds(gt, 0.05);
    let r = evaluate(&crop_to_box(&mesh, lo, hi), gt, &EvalSettings { samples: 100_000, threshold: 0.01, seed: 5 });
    Row {
        name,
        voxel,
        ms_per_view: ms / views.max(1) as f64,
        blocks: s.block_count(),
        triangles: mesh.triangles.len(),
        chamfer: r.chamfer,
        fscore: r.fscore,
        note,
    }
}

fn main() {
    let sample = synth::sample_scene();
    let object = sample.splats(&synth::SplatParams { count: 20_000, ..Default::default() });
    let (lo, hi) = object.robust_bounds(0.005);
    let extent = (hi - lo).max_element();
    let room = photo::in_room(&object, (lo + hi) * 0.5, 100.0 * extent, 40_000, 7).unwrap();
    let gt = sample.ground_truth(192);
    // `cargo bench` passes --bench; `cargo test --all-targets` does not: then a smoke run
    // (8 views at 96x96) that exercises every mode quickly.
    let full = std::env::args().any(|a| a == "--bench");
    let (views, side) = if full { (32, 256) } else { (8, 96) };
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: views, width: side, height: side, ..Default::default() });
    let render = RenderSettings::default();
    let policy = BoundsPolicy::default();
    let roi = RegionOfInterest::choose(&room, &cams, &policy, &render);
    println!("{}", roi.describe());
    let for_mode = |b: Background| SessionConfig::for_region(roi.clone(), b, Some(&room), &cams);
    let old = SessionConfig::for_region(
        RegionOfInterest::choose(&room, &cams, &BoundsPolicy { from: BoundsFrom::Gaussians, background: Background::Keep, given: None }, &render),
        Background::Keep,
        Some(&room),
        &cams,
    );
    let rows = [
        run("object alone (default)", &object, SessionConfig::for_scene(&object, &cams), &cams, &gt),
        run("room, coarse (default)", &room, for_mode(Background::Coarse), &cams, &gt),
        run("room, drop", &room, for_mode(Background::Drop), &cams, &gt),
        run("room, keep", &room, for_mode(Background::Keep), &cams, &gt),
        run("room, previous default", &room, old, &cams, &gt),
    ];
    println!("| mode | voxel | fusion + meshing ms/view | blocks | MiB | triangles | object Chamfer | F@0.01 | note |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {:.5} | {:.1} | {} | {:.0} | {} | {:.5} | {:.4} | {} |",
            r.name,
            r.voxel,
            r.ms_per_view,
            r.blocks,
            (r.blocks * VoxelBlock::BYTES) as f64 / (1 << 20) as f64,
            r.triangles,
            r.chamfer,
            r.fscore,
            r.note
        );
    }
    let base = &rows[0];
    for r in &rows[1..] {
        println!(
            "{}: {:.2}x the blocks, {:.2}x the time per view, {:.2}x the object Chamfer of the object alone",
            r.name,
            r.blocks as f64 / base.blocks as f64,
            r.ms_per_view / base.ms_per_view,
            r.chamfer / base.chamfer
        );
    }
}
