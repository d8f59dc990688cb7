//! Side-by-side benchmark driver (see `scripts/bench-peers.sh`): renders the views of a
//! scene once, writes the depth maps, colours and cameras for the peers (Open3D,
//! scikit-image), then times anygs2mesh's TSDF integration and incremental meshing on the
//! very same depth maps (with bilinear depth, the default, and nearest, what Open3D reads)
//! and exports its final volume as a dense grid for scikit-image.
//!
//! Usage: peer_bench SCENE OUT_DIR VIEWS WIDTH HEIGHT VOXEL_DIVISOR [DENSE=1|0]

use anygs2mesh::camera::{OrbitSpec, orbit_cameras};
use anygs2mesh::fusion::{DepthSampling, IncrementalMesher, MeshSettings, Tsdf, TsdfConfig, write_mesh};
use anygs2mesh::render::{DepthChoice, RenderSettings, render, write_npy_f32};
use anygs2mesh::scene::{LoadOptions, load_scene};
use std::path::PathBuf;
use std::time::Instant;

/// Runs of every timed step; the best is kept (noisy shared machines).
const REPEATS: usize = 3;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(a.len() >= 7, "usage: peer_bench SCENE OUT_DIR VIEWS WIDTH HEIGHT VOXEL_DIVISOR [DENSE]");
    let (scene, _) = load_scene(std::path::Path::new(&a[1]), LoadOptions::default())?;
    let out = PathBuf::from(&a[2]);
    std::fs::create_dir_all(&out)?;
    let (n, w, h, div): (usize, u32, u32, f32) = (a[3].parse()?, a[4].parse()?, a[5].parse()?, a[6].parse()?);
    let dense = a.get(7).map(|s| s == "1").unwrap_or(true);
    let (lo, hi) = scene.robust_bounds(0.005);
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: n, width: w, height: h, ..Default::default() });
    let extent = (scene.robust_bounds(0.01).1 - scene.robust_bounds(0.01).0).max_element();
    let voxel = extent / div;
    let depth_max = 10.0 * extent;
    let mut cfg = TsdfConfig::for_extent(extent, depth_max);
    cfg.voxel_size = voxel;
    cfg.truncation = 4.0 * voxel;
    cfg.max_blocks = 1 << 22;
    let ms = MeshSettings::for_truncation(cfg.truncation);

    // Render once; every system integrates these exact depth maps.
    let mut views = vec![];
    let mut cam_json = vec![];
    for (i, c) in cams.iter().enumerate() {
        let r = render(&scene, c, &RenderSettings::default());
        let d = r.masked_depth(DepthChoice::Median);
        write_npy_f32(&out.join(format!("depth_{i:03}.npy")), &[h as usize, w as usize], &d)?;
        write_npy_f32(&out.join(format!("color_{i:03}.npy")), &[h as usize, w as usize, 3], &r.rgb)?;
        let m = glam::Mat4::from_cols(c.rotation.x_axis.extend(0.0), c.rotation.y_axis.extend(0.0), c.rotation.z_axis.extend(0.0), c.translation.extend(1.0));
        let rows: Vec<[f32; 4]> = (0..4).map(|k| m.row(k).to_array()).collect();
        cam_json.push(serde_json::json!({"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "width": w, "height": h, "world_to_camera": rows}));
        views.push((c.clone(), d, r.rgb));
    }

    // Ours: integrate + incremental meshing per view; the whole sequence three times into a
    // fresh volume, each view's best time kept (the peers are timed the same way). Both
    // depth samplings, alternating: bilinear (the default) and nearest (the pixel the
    // projection falls in, what Open3D's VoxelBlockGrid reads: the like-for-like row).
    let mut integ_ms = vec![f64::INFINITY; views.len()];
    let mut nearest_ms = vec![f64::INFINITY; views.len()];
    let mut mesh_ms = vec![f64::INFINITY; views.len()];
    let mut dirty = vec![];
    let mut tsdf = Tsdf::new(cfg)?;
    let nearest_cfg = TsdfConfig { sampling: DepthSampling::Nearest, ..cfg };
    let mut nearest = Tsdf::new(nearest_cfg)?;
    for _ in 0..REPEATS {
        tsdf = Tsdf::new(cfg)?;
        let mut mesher = IncrementalMesher::new();
        dirty.clear();
        for (i, (c, d, rgb)) in views.iter().enumerate() {
            let t = Instant::now();
            let rep = tsdf.integrate(c, d, Some(rgb))?;
            integ_ms[i] = integ_ms[i].min(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            mesher.update(&tsdf, &rep.dirty, &ms);
            mesh_ms[i] = mesh_ms[i].min(t.elapsed().as_secs_f64() * 1e3);
            dirty.push(rep.dirty.len());
        }
        nearest = Tsdf::new(nearest_cfg)?;
        for (i, (c, d, rgb)) in views.iter().enumerate() {
            let t = Instant::now();
            nearest.integrate(c, d, Some(rgb))?;
            nearest_ms[i] = nearest_ms[i].min(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    write_mesh(&IncrementalMesher::full(&nearest, &ms).assemble(), &out.join("ours-nearest.ply"))?;
    // Full extraction of the final volume (what Open3D and scikit-image do).
    // Best of three, as for scikit-image (benches/peers.py).
    let mut full_ms = f64::INFINITY;
    let mut full = IncrementalMesher::new();
    for _ in 0..REPEATS {
        let t = Instant::now();
        full = IncrementalMesher::full(&tsdf, &ms);
        full_ms = full_ms.min(t.elapsed().as_secs_f64() * 1e3);
    }
    let full_tris = full.triangle_count();
    let mesh = full.assemble();
    write_mesh(&mesh, &out.join("ours.ply"))?;

    // Dense export of the same field for scikit-image: sdf and a mask of observed voxels.
    let mut dense_info = serde_json::Value::Null;
    if dense {
        let keys = tsdf.block_keys();
        let bmin = keys.iter().fold(glam::IVec3::MAX, |a, k| a.min(*k));
        let bmax = keys.iter().fold(glam::IVec3::MIN, |a, k| a.max(*k));
        let dims = (bmax - bmin + glam::IVec3::ONE) * 8;
        let (dx, dy, dz) = (dims.x as usize, dims.y as usize, dims.z as usize);
        let mut sdf = vec![1.0f32; dx * dy * dz];
        let mut mask = vec![0.0f32; dx * dy * dz];
        for k in &keys {
            let b = tsdf.block(*k).unwrap();
            let o = (*k - bmin) * 8;
            for z in 0..8 {
                for y in 0..8 {
                    for x in 0..8 {
                        let i = anygs2mesh::fusion::VoxelBlock::index(x, y, z);
                        let g = ((o.x + x) as usize * dy + (o.y + y) as usize) * dz + (o.z + z) as usize;
                        sdf[g] = b.sdf[i];
                        mask[g] = (b.weight[i] >= ms.min_weight) as u8 as f32;
                    }
                }
            }
        }
        write_npy_f32(&out.join("dense_sdf.npy"), &[dx, dy, dz], &sdf)?;
        write_npy_f32(&out.join("dense_mask.npy"), &[dx, dy, dz], &mask)?;
        dense_info = serde_json::json!({"dims": [dx, dy, dz], "origin_voxel": (bmin * 8).to_array()});
    }
    let med = |v: &[f64]| {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        s[s.len() / 2]
    };
    let res = serde_json::json!({
        "views": n, "width": w, "height": h, "voxel": voxel, "truncation": 4.0 * voxel, "depth_max": depth_max,
        "cameras": cam_json,
        "ours": {
            "integrate_ms_median": med(&integ_ms), "integrate_ms": integ_ms,
            "integrate_nearest_ms_median": med(&nearest_ms), "integrate_nearest_ms": nearest_ms,
            "incremental_mesh_ms_median": med(&mesh_ms), "incremental_mesh_ms": mesh_ms, "dirty_blocks": dirty,
            "full_mesh_ms": full_ms, "full_mesh_triangles": full_tris, "blocks": tsdf.block_count(),
        },
        "dense": dense_info,
    });
    std::fs::write(out.join("run.json"), serde_json::to_string_pretty(&res)?)?;
    eprintln!(
        "ours: integrate {:.1} ms/view (median; nearest depth {:.1}), incremental mesh {:.1} ms/view, full mesh {:.0} ms ({} triangles)",
        med(&integ_ms),
        med(&nearest_ms),
        med(&mesh_ms),
        full_ms,
        full_tris
    );
    Ok(())
}
