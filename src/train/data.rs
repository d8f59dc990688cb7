//! Training data with known geometry: procedural arrangements of textured primitives (or
//! meshes loaded from OBJ/PLY) turned into *rendering-oriented* 3DGS the way real trainers
//! leave them: surface samples with random thickness, scale and orientation noise, floaters,
//! holes and view-dependent colour (SH degree 1). Ground-truth depth and normals come from
//! rasterising the mesh. View count and resolution vary per sample.
//!
//! Every sample is a pure function of `(split, seed, index)`, so a run is reproducible and
//! the held-out split (`Split::Eval`) never shares a scene with training.

use super::raster::{GroundTruth, rasterize_mesh};
use crate::camera::{Camera, OrbitSpec, orbit_cameras};
use crate::fusion::Mesh;
use crate::scene::{GaussianScene, sh};
use crate::synth::{Checker, Primitive};
use glam::{Mat3, Quat, Vec3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use std::f32::consts::TAU;

/// Which scene family a sample belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    Train,
    /// Held out: a disjoint seed stream, never used by `train`.
    Eval,
}

/// Ranges the generator draws from.
#[derive(Debug, Clone)]
pub struct DataConfig {
    /// Views per sample, inclusive range.
    pub views: (usize, usize),
    /// Image side range in pixels (width and height drawn independently).
    pub side: (u32, u32),
    /// Gaussians per scene, inclusive range.
    pub gaussians: (usize, usize),
    /// Meshes to draw shapes from besides the procedural primitives (OBJ/PLY).
    pub meshes: Vec<Mesh>,
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig { views: (2, 4), side: (84, 168), gaussians: (6_000, 14_000), meshes: vec![] }
    }
}

/// One training sample.
#[derive(Debug, Clone)]
pub struct Sample {
    pub scene: GaussianScene,
    pub mesh: Mesh,
    pub cameras: Vec<Camera>,
    pub truth: Vec<GroundTruth>,
}

/// A reproducible RNG for sample `index` of `split` under `seed`.
pub fn sample_rng(split: Split, seed: u64, index: u64) -> Pcg64Mcg {
    let salt = match split {
        Split::Train => 0x9e37_79b9_7f4a_7c15u64,
        Split::Eval => 0xd1b5_4a32_d192_ed03u64,
    };
    Pcg64Mcg::seed_from_u64(seed.wrapping_mul(0x2545_f491_4f6c_dd1d) ^ salt ^ index.wrapping_mul(0x1000_0000_01b3))
}

fn random_quat(rng: &mut impl Rng) -> Quat {
    Quat::from_euler(glam::EulerRot::XYZ, rng.random_range(0.0..TAU), rng.random_range(0.0..TAU), rng.random_range(0.0..TAU))
}

fn random_checker(rng: &mut impl Rng) -> Checker {
    let mut c = || [rng.random_range(0.05..0.95), rng.random_range(0.05..0.95), rng.random_range(0.05..0.95)];
    let (a, b) = (c(), c());
    Checker { a, b, frequency: rng.random_range(3.0..14.0) }
}

/// 1-4 random primitives (or a loaded mesh) in a unit-ish box, as one coloured mesh.
pub fn random_mesh(rng: &mut impl Rng, meshes: &[Mesh]) -> Mesh {
    let mut out = Mesh::default();
    let parts = rng.random_range(1..=4);
    for _ in 0..parts {
        let centre = Vec3::new(rng.random_range(-0.45..0.45), rng.random_range(-0.3..0.3), rng.random_range(-0.45..0.45));
        let tex = random_checker(rng);
        let mut m = if !meshes.is_empty() && rng.random_bool(0.35) {
            let src = &meshes[rng.random_range(0..meshes.len())];
            let (lo, hi) = src.bounds();
            let s = rng.random_range(0.3..0.7) / (hi - lo).max_element().max(1e-6);
            let r = Mat3::from_quat(random_quat(rng));
            let mid = (lo + hi) * 0.5;
            let mut m = src.clone();
            for p in &mut m.positions {
                *p = centre + r * ((*p - mid) * s);
            }
            m
        } else {
            let prim = match rng.random_range(0..3) {
                0 => Primitive::Sphere { centre, radius: rng.random_range(0.1..0.3) },
                1 => Primitive::Cuboid {
                    centre,
                    half: Vec3::new(rng.random_range(0.05..0.25), rng.random_range(0.05..0.25), rng.random_range(0.05..0.25)),
                    rotation: random_quat(rng),
                },
                _ => {
                    let major = rng.random_range(0.12..0.3);
                    Primitive::Torus { centre, major, minor: major * rng.random_range(0.2..0.45), rotation: random_quat(rng) }
                }
            };
            prim.mesh(48)
        };
        m.colors = m.positions.iter().map(|p| tex.at(*p)).collect();
        let base = out.positions.len() as u32;
        out.positions.extend(&m.positions);
        out.colors.extend(&m.colors);
        out.triangles.extend(m.triangles.iter().map(|t| t.map(|i| i + base)));
    }
    out.compute_normals();
    out
}

/// Rendering-oriented 3DGS of `mesh`.
pub fn splat_mesh(mesh: &Mesh, count: usize, rng: &mut impl Rng) -> GaussianScene {
    let sampler = crate::synth::surface::SurfaceSampler::new(mesh);
    let spacing = (sampler.total_area / count as f32).sqrt();
    // per-scene noise levels
    let thickness = spacing * rng.random_range(0.0..1.2);
    let scale_noise = rng.random_range(0.05..0.5f32);
    let tilt = rng.random_range(0.0..0.45f32);
    let radius = rng.random_range(0.6..1.1) * spacing;
    let floaters = rng.random_range(0.0..0.03f32);
    let holes: Vec<(Vec3, f32)> = (0..rng.random_range(0..4))
        .map(|_| {
            let t = mesh.triangles[rng.random_range(0..mesh.triangles.len())];
            (mesh.positions[t[0] as usize], rng.random_range(0.02..0.08))
        })
        .collect();
    let (lo, hi) = mesh.bounds();
    let mut s = GaussianScene { sh_degree: 1, ..Default::default() };
    let push = |s: &mut GaussianScene, pos: Vec3, scale: Vec3, q: Quat, o: f32, rgb: [f32; 3], rng: &mut dyn rand::RngCore| {
        s.means.push(pos);
        s.scales.push(scale);
        s.rotations.push(q.normalize());
        s.opacities.push(o);
        s.sh.push(rgb.map(sh::rgb_to_dc));
        for _ in 0..3 {
            let v = 0.15;
            s.sh.push([rng.random_range(-v..v), rng.random_range(-v..v), rng.random_range(-v..v)]);
        }
    };
    for _ in 0..count {
        let smp = sampler.sample(rng);
        let (p, n, (r1, r2)) = (smp.position, smp.normal, smp.bary);
        let t = mesh.triangles[smp.triangle];
        if holes.iter().any(|(h, r)| (p - *h).length() < *r) {
            continue;
        }
        let off: f32 = rng.sample::<f32, _>(rand_distr_normal()) * thickness;
        let axis = n.any_orthonormal_vector();
        let q = Quat::from_axis_angle(axis, rng.random_range(-tilt..tilt))
            * Quat::from_rotation_arc(Vec3::Z, n)
            * Quat::from_rotation_z(rng.random_range(0.0..TAU));
        let f = |rng: &mut dyn rand::RngCore| (rng.sample::<f32, _>(rand_distr_normal()) * scale_noise).exp();
        let scale = Vec3::new(radius * f(rng), radius * f(rng), radius * 0.05 * f(rng));
        let colors = [t[0], t[1], t[2]].map(|i| mesh.colors.get(i as usize).copied().unwrap_or([0.7; 3]));
        let rgb = [0, 1, 2].map(|k| colors[0][k] * (1.0 - r1 - r2) + colors[1][k] * r1 + colors[2][k] * r2);
        let o = rng.random_range(0.5..1.0);
        push(&mut s, p + n * off, scale, q, o, rgb, rng);
    }
    let nf = (count as f32 * floaters) as usize;
    let margin = (hi - lo) * 0.15;
    for _ in 0..nf {
        let p = Vec3::new(
            rng.random_range(lo.x - margin.x..hi.x + margin.x),
            rng.random_range(lo.y - margin.y..hi.y + margin.y),
            rng.random_range(lo.z - margin.z..hi.z + margin.z),
        );
        let r = spacing * rng.random_range(0.5..3.0);
        let rgb = [rng.random(), rng.random(), rng.random()];
        let o = rng.random_range(0.1..0.8);
        push(&mut s, p, Vec3::splat(r), random_quat(rng), o, rgb, rng);
    }
    s
}

/// Standard normal sampler (Box-Muller) without pulling in rand_distr.
fn rand_distr_normal() -> impl rand::distr::Distribution<f32> {
    struct N;
    impl rand::distr::Distribution<f32> for N {
        fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> f32 {
            let u1: f32 = rng.random_range(1e-7..1.0);
            let u2: f32 = rng.random();
            (-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()
        }
    }
    N
}

/// Orbit cameras at a random distance, resolution and count.
fn random_cameras(mesh: &Mesh, cfg: &DataConfig, rng: &mut impl Rng) -> Vec<Camera> {
    let (lo, hi) = mesh.bounds();
    let n = rng.random_range(cfg.views.0..=cfg.views.1);
    let w = rng.random_range(cfg.side.0..=cfg.side.1);
    let h = rng.random_range(cfg.side.0..=cfg.side.1);
    let spec = OrbitSpec { count: 24, width: w, height: h, fov_y_deg: rng.random_range(40.0..60.0), margin: rng.random_range(0.8..1.3) };
    let all = orbit_cameras(lo, hi, &spec);
    // a run of neighbouring orbit views (overlap for the multi-view loss)
    let start = rng.random_range(0..all.len());
    let step = rng.random_range(1..=3);
    (0..n).map(|i| all[(start + i * step) % all.len()].clone()).collect()
}

/// Sample `index` of `split`.
pub fn sample(split: Split, seed: u64, index: u64, cfg: &DataConfig) -> Sample {
    let mut rng = sample_rng(split, seed, index);
    let mesh = random_mesh(&mut rng, &cfg.meshes);
    let count = rng.random_range(cfg.gaussians.0..=cfg.gaussians.1);
    let scene = splat_mesh(&mesh, count, &mut rng);
    let cameras = random_cameras(&mesh, cfg, &mut rng);
    let truth = cameras.iter().map(|c| rasterize_mesh(&mesh, c)).collect();
    Sample { scene, mesh, cameras, truth }
}
