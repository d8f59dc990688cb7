//! Property: after any sequence of integrations, re-meshing only the dirty blocks gives
//! exactly the mesh of a full re-mesh of the volume (same blocks, same triangles, same
//! vertices), and the welded mesh of a closed surface is watertight.

use anygs2mesh::camera::{Camera, OrbitSpec, orbit_cameras};
use anygs2mesh::fusion::{DepthSampling, GridSpace, IncrementalMesher, MeshSettings, Tsdf, TsdfConfig};
use anygs2mesh::render::{RenderOutput, RenderSettings, render};
use proptest::prelude::*;
use std::collections::HashMap;
use std::sync::OnceLock;

struct Views {
    cams: Vec<Camera>,
    renders: Vec<RenderOutput>,
    extent: f32,
}

fn views() -> &'static Views {
    static V: OnceLock<Views> = OnceLock::new();
    V.get_or_init(|| {
        let scene = anygs2mesh::synth::sample_scene().splats(&anygs2mesh::synth::SplatParams { count: 6000, ..Default::default() });
        let (lo, hi) = scene.robust_bounds(0.005);
        let cams = orbit_cameras(lo, hi, &OrbitSpec { count: 12, width: 48, height: 40, ..Default::default() });
        let renders = cams.iter().map(|c| render(&scene, c, &RenderSettings::default())).collect();
        Views { cams, renders, extent: (hi - lo).max_element() }
    })
}

fn assert_incremental_equals_full(inc: &IncrementalMesher, tsdf: &Tsdf, ms: &MeshSettings) {
    let full = IncrementalMesher::full(tsdf, ms);
    assert_eq!(inc.block_keys(), full.block_keys(), "meshed block sets differ");
    for k in full.block_keys() {
        assert!(inc.block(k) == full.block(k), "block {k:?} differs from a full re-mesh");
    }
    assert_eq!(inc.canonical_triangles(), full.canonical_triangles());
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn incremental_mesh_equals_full_remesh(
        order in proptest::collection::vec(0usize..12, 1..6),
        holes in proptest::collection::vec((0usize..48, 0usize..40, 1usize..12), 0..4),
        offset in -0.02f32..0.02,
        voxel_div in 48f32..96.0,
        nearest in any::<bool>(),
        contracted in any::<bool>(),
        carve in any::<bool>(),
        min_weight in 1f32..3.0,
    ) {
        let v = views();
        let voxel = v.extent / voxel_div;
        // A contracted grid whose full-resolution cube cuts through the scene.
        let space = if contracted { GridSpace::Contracted { centre: glam::Vec3::ZERO, radius: 0.25 * v.extent } } else { GridSpace::Uniform };
        let cfg = TsdfConfig {
            voxel_size: voxel,
            truncation: 4.0 * voxel,
            max_weight: 8.0,
            depth_min: 0.0,
            depth_max: 10.0,
            max_blocks: 1 << 20,
            sampling: if nearest { DepthSampling::Nearest } else { DepthSampling::Bilinear },
            space,
            mesh_weight_bound: min_weight,
        };
        // Meshed at `min_weight`, which the volume knows as its bound: updates that only
        // raise a free voxel's weight above it leave the block clean.
        let ms = MeshSettings { min_weight, ..MeshSettings::for_truncation(cfg.truncation) };
        let mut tsdf = Tsdf::new(cfg).unwrap();
        let mut inc = IncrementalMesher::new();
        for (step, &i) in order.iter().enumerate() {
            let r = &v.renders[i];
            let mut depth = r.masked_depth(anygs2mesh::render::DepthChoice::Median);
            // Perturb: a global offset on later views and rectangular holes.
            if step > 0 {
                for d in depth.iter_mut().filter(|d| **d > 0.0) {
                    *d += offset;
                }
            }
            for &(x, y, s) in &holes {
                for yy in y..(y + s).min(40) {
                    for xx in x..(x + s).min(48) {
                        depth[yy * 48 + xx] = 0.0;
                    }
                }
            }
            let rep = if carve {
                tsdf.integrate_carving(&v.cams[i], &depth, None, Some(&r.rgb)).unwrap()
            } else {
                tsdf.integrate(&v.cams[i], &depth, Some(&r.rgb)).unwrap()
            };
            inc.update(&tsdf, &rep.dirty, &ms);
            assert_incremental_equals_full(&inc, &tsdf, &ms);
        }
    }
}

/// Every interior edge of a welded mesh of a closed, fully observed surface is shared by
/// exactly two triangles with opposite orientation.
#[test]
fn closed_surfaces_mesh_watertight() {
    sphere_meshes_watertight(GridSpace::Uniform, 0.02);
}

/// The same across the seam of a contracted grid: the sphere (radius 0.4) crosses the
/// boundary of the full-resolution cube (half-size 0.3) so its caps lie in the
/// contracted part, and the welded mesh is still closed and on the sphere.
#[test]
fn surfaces_crossing_the_region_boundary_mesh_watertight() {
    sphere_meshes_watertight(GridSpace::Contracted { centre: glam::Vec3::new(0.0, 0.05, 0.0), radius: 0.3 }, 0.03);
}

fn sphere_meshes_watertight(space: GridSpace, tolerance: f32) {
    // Integrate an analytic sphere seen from all around.
    let cams = orbit_cameras(glam::Vec3::splat(-0.5), glam::Vec3::splat(0.5), &OrbitSpec { count: 40, width: 96, height: 96, ..Default::default() });
    let voxel = 0.02;
    let cfg = TsdfConfig {
        voxel_size: voxel,
        truncation: 4.0 * voxel,
        max_weight: 64.0,
        depth_min: 0.0,
        depth_max: 10.0,
        max_blocks: 1 << 20,
        sampling: DepthSampling::Bilinear,
        space,
        mesh_weight_bound: f32::MAX,
    };
    let mut tsdf = Tsdf::new(cfg).unwrap();
    let radius = 0.4f32;
    for c in &cams {
        let mut depth = vec![0f32; 96 * 96];
        let o = c.centre();
        for y in 0..96 {
            for x in 0..96 {
                let r = c.ray_cam(x as f32 + 0.5, y as f32 + 0.5);
                let dw = (c.to_world(r) - o).normalize();
                // |o + t dw| = radius.
                let b = o.dot(dw);
                let disc = b * b - (o.length_squared() - radius * radius);
                if disc > 0.0 {
                    let t = -b - disc.sqrt();
                    depth[y * 96 + x] = t * dw.dot(c.rotation.row(2));
                }
            }
        }
        tsdf.integrate(c, &depth, None).unwrap();
    }
    let ms = MeshSettings::for_truncation(cfg.truncation);
    let mesh = IncrementalMesher::full(&tsdf, &ms).assemble();
    assert!(mesh.triangles.len() > 1000);
    let mut edges: HashMap<(u32, u32), i32> = HashMap::new();
    for t in &mesh.triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            *edges.entry((a.min(b), a.max(b))).or_default() += if a < b { 1 } else { -1 };
        }
    }
    let mut count: HashMap<(u32, u32), usize> = HashMap::new();
    for t in &mesh.triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            *count.entry((a.min(b), a.max(b))).or_default() += 1;
        }
    }
    let bad = count.values().filter(|&&c| c != 2).count();
    let misoriented = edges.values().filter(|&&s| s != 0).count();
    assert_eq!(bad, 0, "{bad} edges not shared by exactly two triangles");
    assert_eq!(misoriented, 0, "{misoriented} edges with inconsistent winding");
    // The surface is where the sphere is: vertices within a voxel of radius 0.4.
    let worst = mesh.positions.iter().map(|p| (p.length() - radius).abs()).fold(0f32, f32::max);
    assert!(worst < tolerance, "vertex off the sphere by {worst}");
    if let GridSpace::Contracted { centre, radius: r } = space {
        let outside = mesh.positions.iter().filter(|p| ((**p - centre) / r).abs().max_element() > 1.0).count();
        assert!(outside > mesh.positions.len() / 10, "the test must cross the seam: {outside} of {} vertices outside", mesh.positions.len());
    }
    // Normals point outward.
    let outward = mesh.positions.iter().zip(&mesh.normals).filter(|(p, n)| p.dot(**n) > 0.0).count();
    assert!(outward as f32 > 0.99 * mesh.positions.len() as f32);
}
