//! Procedural open sheets: zero-thickness surfaces, bent and rippled, seen from both sides.
//!
//! A photometric fit of a closed solid puts its Gaussians on and under the surface; a fit of
//! a sheet puts them on both faces of the same surface, so the two kinds of shape want
//! opposite corrections of the Gaussians' median depth (README, "The network on fitted
//! 3DGS"). The shapes in `../shared/data/gt/train/` are all closed solids; these sheets are
//! the training set's thin shapes (`photo-scene --mesh sheet:SEED`,
//! `scripts/gen-fitted-scenes.sh sheets`). Units are arbitrary (`photo-scene` normalises).

use crate::fusion::Mesh;
use glam::{Quat, Vec3};
use rand::{Rng, SeedableRng};

/// One sinusoidal ripple of the height field: `amplitude * sin(frequency * (u, v) . dir + phase)`.
#[derive(Debug, Clone, Copy)]
struct Ripple {
    amplitude: f32,
    frequency: f32,
    direction: (f32, f32),
    phase: f32,
}

/// The parameters a seed draws (all in the sheet's own units: the flat sheet spans
/// `[-1, 1]^2` before its outline is cut).
#[derive(Debug, Clone)]
struct SheetShape {
    ripples: Vec<Ripple>,
    /// Curvature of the bend around the sheet's v axis (1 / radius; 0 = flat).
    bend: f32,
    /// Exponent of the superellipse outline `|u|^p + |v|^p <= 1` (2: a disk, large: a square).
    outline: f32,
    /// Aspect of the outline: v spans `[-aspect, aspect]`.
    aspect: f32,
    rotation: Quat,
}

impl SheetShape {
    fn random(seed: u64) -> Self {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ 0x5ee7_5ee7);
        let ripples = (0..3)
            .map(|_| {
                let angle = rng.random_range(0.0..std::f32::consts::TAU);
                Ripple {
                    amplitude: rng.random_range(0.04..0.16),
                    frequency: rng.random_range(1.5..4.5),
                    direction: (angle.cos(), angle.sin()),
                    phase: rng.random_range(0.0..std::f32::consts::TAU),
                }
            })
            .collect();
        let bend = rng.random_range(0.4..1.6) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let axis = Vec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)).normalize_or(Vec3::Z);
        SheetShape {
            ripples,
            bend,
            outline: rng.random_range(1.6..5.0),
            aspect: rng.random_range(0.55..1.0),
            rotation: Quat::from_axis_angle(axis, rng.random_range(0.0..std::f32::consts::PI)),
        }
    }

    fn height(&self, u: f32, v: f32) -> f32 {
        self.ripples.iter().map(|r| r.amplitude * (r.frequency * (u * r.direction.0 + v * r.direction.1) + r.phase).sin()).sum()
    }

    fn inside(&self, u: f32, v: f32) -> bool {
        u.abs().powf(self.outline) + (v / self.aspect).abs().powf(self.outline) <= 1.0
    }

    /// The surface point of `(u, v)`: the rippled flat sheet `(u, v, h)` rolled around the v
    /// axis onto a cylinder of radius `1 / bend` (lengths along u are kept).
    fn point(&self, u: f32, v: f32) -> Vec3 {
        let h = self.height(u, v);
        let p = if self.bend.abs() < 1e-4 {
            Vec3::new(u, v, h)
        } else {
            let r = 1.0 / self.bend;
            let a = u * self.bend;
            Vec3::new((r - h) * a.sin(), v, r - (r - h) * a.cos())
        };
        self.rotation * p
    }
}

/// An open sheet with `segments` quads along each side of its parameter square (at least
/// 4): triangles whose centre lies inside the seed's outline, every vertex used, normals
/// from the triangles, grey. The same seed gives the same mesh.
pub fn sheet_mesh(seed: u64, segments: u32) -> Mesh {
    let shape = SheetShape::random(seed);
    let n = segments.max(4) as usize;
    let coord = |i: usize| -1.0 + 2.0 * i as f32 / n as f32;
    let index = |i: usize, j: usize| (j * (n + 1) + i) as u32;
    let mut triangles = Vec::new();
    for j in 0..n {
        for i in 0..n {
            let (uc, vc) = (0.5 * (coord(i) + coord(i + 1)), 0.5 * (coord(j) + coord(j + 1)) * shape.aspect);
            if !shape.inside(uc, vc) {
                continue;
            }
            let (a, b, c, d) = (index(i, j), index(i + 1, j), index(i + 1, j + 1), index(i, j + 1));
            triangles.push([a, b, c]);
            triangles.push([a, c, d]);
        }
    }
    // Keep only the vertices the triangles use, renumbered in order.
    let mut remap = vec![u32::MAX; (n + 1) * (n + 1)];
    let mut positions = Vec::new();
    for t in &mut triangles {
        for k in t.iter_mut() {
            let old = *k as usize;
            if remap[old] == u32::MAX {
                remap[old] = positions.len() as u32;
                let (i, j) = (old % (n + 1), old / (n + 1));
                positions.push(shape.point(coord(i), coord(j) * shape.aspect));
            }
            *k = remap[old];
        }
    }
    let colors = vec![[0.8, 0.8, 0.8]; positions.len()];
    let mut mesh = Mesh { positions, normals: vec![], colors, triangles };
    mesh.compute_normals();
    mesh
}

/// Parses a procedural shape name of `photo-scene --mesh`: `sheet:SEED` gives the seed.
pub fn parse_sheet(name: &str) -> Option<Result<u64, String>> {
    let seed = name.strip_prefix("sheet:")?;
    Some(seed.parse::<u64>().map_err(|_| format!("--mesh {name}: the sheet's seed must be a non-negative integer")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    #[test]
    fn a_sheet_is_open_uses_every_vertex_and_follows_its_seed() {
        let m = sheet_mesh(7, 48);
        assert!(m.triangles.len() > 48 * 48, "the outline keeps most of the square: {}", m.triangles.len());
        assert!(m.positions.iter().all(|p| p.is_finite()));
        let mut used = vec![false; m.positions.len()];
        // Open: some edge belongs to one triangle only (the outline), and no edge to more than two.
        let mut edges: HashMap<(u32, u32), u32> = HashMap::new();
        for t in &m.triangles {
            for k in 0..3 {
                used[t[k] as usize] = true;
                let (a, b) = (t[k], t[(k + 1) % 3]);
                *edges.entry((a.min(b), a.max(b))).or_default() += 1;
            }
        }
        assert!(used.iter().all(|&u| u), "an unused vertex");
        assert!(edges.values().any(|&c| c == 1), "no boundary: not a sheet");
        assert!(edges.values().all(|&c| c <= 2), "a non-manifold edge");
        // Deterministic by seed; another seed, another shape.
        let again = sheet_mesh(7, 48);
        assert_eq!(m.positions, again.positions);
        assert_eq!(m.triangles, again.triangles);
        let other = sheet_mesh(8, 48);
        assert!(other.positions.len() != m.positions.len() || other.positions != m.positions);
        // Bent: not all in one plane (the sheet's normals disagree).
        let n0 = m.normals[0];
        assert!(m.normals.iter().any(|n| n.dot(n0) < 0.9));
    }

    #[test]
    fn sheet_names_parse() {
        assert_eq!(parse_sheet("sheet:12"), Some(Ok(12)));
        assert!(parse_sheet("sheet:x").unwrap().unwrap_err().contains("sheet:x"));
        assert_eq!(parse_sheet("teapot.obj"), None);
    }
}
