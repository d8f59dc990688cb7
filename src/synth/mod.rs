//! Procedural scenes with known geometry: textured primitives turned into surface-aligned
//! 3DGS (thin disks on the surface, like mesh-to-splat converters and well-trained
//! surface splats), with the exact ground-truth mesh.
//!
//! The shipped sample (`anygs2mesh sample`, used by the README's main job and the tests)
//! is [`sample_scene`]: a sphere, a box and a torus with checker textures.

pub mod photo;
pub mod sheet;
pub mod surface;

use crate::fusion::Mesh;
use crate::scene::{GaussianScene, sh};
use glam::{Quat, Vec3};
use rand::{Rng, SeedableRng};
use std::f32::consts::{PI, TAU};

/// A primitive surface.
#[derive(Debug, Clone, Copy)]
pub enum Primitive {
    Sphere {
        centre: Vec3,
        radius: f32,
    },
    /// An oriented box: `half` extents in its local frame, rotated then translated.
    Cuboid {
        centre: Vec3,
        half: Vec3,
        rotation: Quat,
    },
    /// A torus around its local z axis.
    Torus {
        centre: Vec3,
        major: f32,
        minor: f32,
        rotation: Quat,
    },
}

/// A two-colour 3D checker texture.
#[derive(Debug, Clone, Copy)]
pub struct Checker {
    pub a: [f32; 3],
    pub b: [f32; 3],
    /// Checks per scene unit.
    pub frequency: f32,
}

impl Checker {
    pub fn at(&self, p: Vec3) -> [f32; 3] {
        let q = (p * self.frequency).floor();
        if (q.x + q.y + q.z).rem_euclid(2.0) < 1.0 { self.a } else { self.b }
    }
}

impl Primitive {
    /// Surface area.
    pub fn area(&self) -> f32 {
        match *self {
            Primitive::Sphere { radius, .. } => 4.0 * PI * radius * radius,
            Primitive::Cuboid { half, .. } => 8.0 * (half.x * half.y + half.y * half.z + half.x * half.z),
            Primitive::Torus { major, minor, .. } => 4.0 * PI * PI * major * minor,
        }
    }

    /// An area-uniform random point and its outward unit normal.
    pub fn sample(&self, rng: &mut impl Rng) -> (Vec3, Vec3) {
        match *self {
            Primitive::Sphere { centre, radius } => {
                let z: f32 = rng.random_range(-1.0..1.0);
                let phi: f32 = rng.random_range(0.0..TAU);
                let r = (1.0 - z * z).sqrt();
                let n = Vec3::new(r * phi.cos(), r * phi.sin(), z);
                (centre + n * radius, n)
            }
            Primitive::Cuboid { centre, half, rotation } => {
                let areas = [half.y * half.z, half.x * half.z, half.x * half.y];
                let total: f32 = areas.iter().sum();
                let mut r = rng.random_range(0.0..total);
                let mut axis = 0;
                while axis < 2 && r >= areas[axis] {
                    r -= areas[axis];
                    axis += 1;
                }
                let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
                let mut p = Vec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)) * half;
                p[axis] = sign * half[axis];
                let mut n = Vec3::ZERO;
                n[axis] = sign;
                (centre + rotation * p, rotation * n)
            }
            Primitive::Torus { centre, major, minor, rotation } => {
                let u: f32 = rng.random_range(0.0..TAU);
                // Area element is proportional to (R + r cos v): rejection sampling.
                let v = loop {
                    let v: f32 = rng.random_range(0.0..TAU);
                    if rng.random_range(0.0..major + minor) <= major + minor * v.cos() {
                        break v;
                    }
                };
                let ring = Vec3::new(u.cos(), u.sin(), 0.0);
                let n = ring * v.cos() + Vec3::Z * v.sin();
                let p = ring * major + n * minor;
                (centre + rotation * p, rotation * n)
            }
        }
    }

    /// A triangle mesh of the surface (outward winding).
    pub fn mesh(&self, segments: u32) -> Mesh {
        let mut m = Mesh::default();
        match *self {
            Primitive::Sphere { centre, radius } => {
                let (nu, nv) = (segments, segments / 2);
                grid(&mut m, nu, nv, false, |u, v| {
                    let (th, ph) = (u * TAU, v * PI);
                    let n = Vec3::new(ph.sin() * th.cos(), ph.sin() * th.sin(), ph.cos());
                    centre + n * radius
                });
            }
            Primitive::Torus { centre, major, minor, rotation } => {
                grid(&mut m, segments, segments / 2, true, |u, v| {
                    let (a, b) = (u * TAU, v * TAU);
                    let ring = Vec3::new(a.cos(), a.sin(), 0.0);
                    centre + rotation * (ring * major + (ring * b.cos() + Vec3::Z * b.sin()) * minor)
                });
                // The torus parameterisation runs the other way round: flip to outward.
                for t in &mut m.triangles {
                    t.swap(1, 2);
                }
            }
            Primitive::Cuboid { centre, half, rotation } => {
                for k in 0..8 {
                    let s = Vec3::new(if k & 1 == 0 { -1.0 } else { 1.0 }, if k & 2 == 0 { -1.0 } else { 1.0 }, if k & 4 == 0 { -1.0 } else { 1.0 });
                    m.positions.push(centre + rotation * (s * half));
                }
                // Outward-wound quads of the 8 corners (bit 0 = x, 1 = y, 2 = z).
                for q in [[0, 4, 6, 2], [1, 3, 7, 5], [0, 1, 5, 4], [2, 6, 7, 3], [0, 2, 3, 1], [4, 5, 7, 6]] {
                    m.triangles.push([q[0], q[1], q[2]]);
                    m.triangles.push([q[0], q[2], q[3]]);
                }
            }
        }
        m.compute_normals();
        m
    }
}

/// Appends a `(nu x nv)` parametric grid; `wrap_v` closes the v direction too (torus).
fn grid(m: &mut Mesh, nu: u32, nv: u32, wrap_v: bool, f: impl Fn(f32, f32) -> Vec3) {
    let base = m.positions.len() as u32;
    let rows = if wrap_v { nv } else { nv + 1 };
    for j in 0..rows {
        for i in 0..nu {
            m.positions.push(f(i as f32 / nu as f32, j as f32 / nv as f32));
        }
    }
    let id = |i: u32, j: u32| base + (j % rows) * nu + (i % nu);
    for j in 0..nv {
        for i in 0..nu {
            let (a, b, c, d) = (id(i, j), id(i + 1, j), id(i + 1, j + 1), id(i, j + 1));
            m.triangles.push([a, c, b]);
            m.triangles.push([a, d, c]);
        }
    }
}

/// A scene of textured primitives.
#[derive(Debug, Clone)]
pub struct SynthScene {
    pub parts: Vec<(Primitive, Checker)>,
}

/// How primitives become Gaussians.
#[derive(Debug, Clone, Copy)]
pub struct SplatParams {
    /// Total Gaussians, spread over the parts in proportion to area.
    pub count: usize,
    /// Disk standard deviation relative to the mean sample spacing.
    pub radius_factor: f32,
    /// Thickness relative to the disk standard deviation.
    pub thickness: f32,
    pub opacity: f32,
    pub seed: u64,
}

impl Default for SplatParams {
    fn default() -> Self {
        SplatParams { count: 40_000, radius_factor: 0.7, thickness: 0.05, opacity: 0.95, seed: 2024 }
    }
}

impl SynthScene {
    /// Thin surface-aligned disk Gaussians on every part.
    pub fn splats(&self, p: &SplatParams) -> GaussianScene {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(p.seed);
        let total: f32 = self.parts.iter().map(|(g, _)| g.area()).sum();
        let mut s = GaussianScene { sh_degree: 0, ..Default::default() };
        for (prim, tex) in &self.parts {
            let n = ((p.count as f32) * prim.area() / total).round() as usize;
            let spacing = (prim.area() / n.max(1) as f32).sqrt();
            let sigma = p.radius_factor * spacing;
            for _ in 0..n {
                let (pos, normal) = prim.sample(&mut rng);
                let roll = Quat::from_rotation_z(rng.random_range(0.0..TAU));
                let q = (Quat::from_rotation_arc(Vec3::Z, normal) * roll).normalize();
                s.means.push(pos);
                s.scales.push(Vec3::new(sigma, sigma, sigma * p.thickness));
                s.rotations.push(q);
                s.opacities.push(p.opacity);
                s.sh.push(tex.at(pos).map(sh::rgb_to_dc));
            }
        }
        s
    }

    /// The exact surface as one mesh.
    pub fn ground_truth(&self, segments: u32) -> Mesh {
        let mut out = Mesh::default();
        for (prim, tex) in &self.parts {
            let m = prim.mesh(segments);
            let base = out.positions.len() as u32;
            out.colors.extend(m.positions.iter().map(|p| tex.at(*p)));
            out.positions.extend(&m.positions);
            out.triangles.extend(m.triangles.iter().map(|t| t.map(|i| i + base)));
        }
        out.compute_normals();
        out
    }
}

/// The object of `photo-scene --mesh sample` (and of the shipped recording, a fitted 3DGS
/// of it): the sample's ground truth at 96 segments, centred with longest side 1.
pub fn photo_sample_ground_truth() -> crate::fusion::Mesh {
    let mut m = sample_scene().ground_truth(96);
    photo::normalize_mesh(&mut m);
    m
}

/// The shipped sample: a sphere, a box and a torus, about 1.4 units across.
pub fn sample_scene() -> SynthScene {
    let c = |a: [f32; 3], b: [f32; 3]| Checker { a, b, frequency: 8.0 };
    SynthScene {
        parts: vec![
            (Primitive::Sphere { centre: Vec3::new(-0.4, 0.0, 0.0), radius: 0.25 }, c([0.85, 0.3, 0.2], [0.95, 0.85, 0.7])),
            (
                Primitive::Cuboid {
                    centre: Vec3::new(0.35, 0.05, -0.1),
                    half: Vec3::splat(0.18),
                    rotation: Quat::from_rotation_y(0.5) * Quat::from_rotation_x(0.25),
                },
                c([0.2, 0.45, 0.85], [0.9, 0.9, 0.95]),
            ),
            (
                Primitive::Torus { centre: Vec3::new(-0.05, 0.0, 0.5), major: 0.2, minor: 0.07, rotation: Quat::from_rotation_x(1.0) },
                c([0.25, 0.75, 0.3], [0.1, 0.2, 0.1]),
            ),
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_lie_on_the_ground_truth_and_areas_match() {
        let scene = sample_scene();
        let gt = scene.ground_truth(128);
        let expected: f32 = scene.parts.iter().map(|(p, _)| p.area()).sum();
        assert!((gt.area() as f32 / expected - 1.0).abs() < 0.01, "{} vs {expected}", gt.area());
        for (prim, _) in &scene.parts {
            let m = prim.mesh(64);
            let vol: f32 = m
                .triangles
                .iter()
                .map(|t| {
                    let [a, b, c] = t.map(|i| m.positions[i as usize]);
                    a.dot(b.cross(c)) / 6.0
                })
                .sum();
            assert!(vol > 0.0, "{prim:?} is wound inward ({vol})");
        }
        let splats = scene.splats(&SplatParams { count: 2000, ..Default::default() });
        assert!(splats.validate().is_ok());
        assert!((splats.len() as i64 - 2000).abs() < 5);
        for (prim, _) in &scene.parts {
            let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
            for _ in 0..200 {
                let (p, n) = prim.sample(&mut rng);
                assert!((n.length() - 1.0).abs() < 1e-4);
                // The sample lies on the ground-truth surface (up to its tessellation).
                let d = gt
                    .triangles
                    .iter()
                    .map(|t| {
                        let [a, b, c] = t.map(|i| gt.positions[i as usize]);
                        crate::eval::point_triangle_distance(p, a, b, c)
                    })
                    .fold(f32::MAX, f32::min);
                assert!(d < 1e-3, "{d}");
            }
        }
    }
}
