//! Area-uniform random points on a triangle mesh.

use crate::fusion::Mesh;
use glam::Vec3;
use rand::Rng;

/// A point drawn on a mesh.
#[derive(Debug, Clone, Copy)]
pub struct SurfaceSample {
    pub position: Vec3,
    /// The triangle's unit normal (zero for a degenerate triangle).
    pub normal: Vec3,
    pub triangle: usize,
    /// Barycentric weights of the triangle's second and third vertex.
    pub bary: (f32, f32),
}

/// Draws area-uniform points on a mesh (a CDF over triangle areas).
pub struct SurfaceSampler<'a> {
    mesh: &'a Mesh,
    cdf: Vec<f32>,
    /// Total surface area, squared scene units.
    pub total_area: f32,
}

impl<'a> SurfaceSampler<'a> {
    /// `mesh` must have at least one triangle.
    pub fn new(mesh: &'a Mesh) -> Self {
        let areas: Vec<f32> = mesh
            .triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| mesh.positions[i as usize]);
                0.5 * (b - a).cross(c - a).length()
            })
            .collect();
        let total: f32 = areas.iter().sum::<f32>().max(1e-12);
        let mut cdf = Vec::with_capacity(areas.len());
        let mut acc = 0.0;
        for a in &areas {
            acc += a / total;
            cdf.push(acc);
        }
        SurfaceSampler { mesh, cdf, total_area: total }
    }

    pub fn sample(&self, rng: &mut impl Rng) -> SurfaceSample {
        let u: f32 = rng.random();
        let ti = self.cdf.partition_point(|&c| c < u).min(self.mesh.triangles.len() - 1);
        let [a, b, c] = self.mesh.triangles[ti].map(|i| self.mesh.positions[i as usize]);
        let (mut r1, mut r2): (f32, f32) = (rng.random(), rng.random());
        if r1 + r2 > 1.0 {
            (r1, r2) = (1.0 - r1, 1.0 - r2);
        }
        SurfaceSample { position: a + (b - a) * r1 + (c - a) * r2, normal: (b - a).cross(c - a).normalize_or_zero(), triangle: ti, bary: (r1, r2) }
    }
}
