//! A nearest-triangle index over a mesh, for point-to-surface distances (evaluation,
//! error meshes) and closest points with their triangle normals (ICP).

use crate::fusion::Mesh;
use glam::{DVec3, Vec3};
use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// Candidate points looked up per query; each points to the triangles tested exactly.
const CANDIDATES: usize = 8;

/// A k-d tree of a mesh's vertices and of surface samples, each pointing to the triangles
/// to test exactly. Vertices catch the nearest triangle on finely tessellated meshes,
/// samples on coarse ones (large triangles).
pub(crate) struct SurfaceIndex<'a> {
    mesh: &'a Mesh,
    /// `None` for a mesh without triangles.
    tree: Option<ImmutableKdTree<f32, 3>>,
    /// For point `i`: `triangles[offsets[i]..offsets[i + 1]]`.
    offsets: Vec<u32>,
    triangles: Vec<u32>,
    /// The indexed points, in the tree's item order (for [`SurfaceIndex::nearest_point`]).
    points: Vec<Vec3>,
}

/// The closest surface point to a query, in f64.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Closest {
    pub point: DVec3,
    /// Unit normal of the triangle the point lies on (its winding's side).
    pub normal: DVec3,
    pub distance: f64,
}

impl<'a> SurfaceIndex<'a> {
    /// Indexes `mesh` with its vertices and `samples` (points on it with their triangle).
    pub fn new(mesh: &'a Mesh, samples: &[(Vec3, u32)]) -> Self {
        if mesh.triangles.is_empty() {
            return SurfaceIndex { mesh, tree: None, offsets: vec![0], triangles: vec![], points: vec![] };
        }
        let nv = mesh.positions.len();
        // Vertex -> incident triangles (CSR).
        let mut count = vec![0u32; nv + 1];
        for t in &mesh.triangles {
            for &v in t {
                count[v as usize + 1] += 1;
            }
        }
        for i in 0..nv {
            count[i + 1] += count[i];
        }
        let mut fill = count.clone();
        let mut inc = vec![0u32; count[nv] as usize];
        for (ti, t) in mesh.triangles.iter().enumerate() {
            for &v in t {
                inc[fill[v as usize] as usize] = ti as u32;
                fill[v as usize] += 1;
            }
        }
        // Only vertices that own triangles are indexed: an unreferenced vertex among a
        // query's nearest points would hide the real candidates.
        let mut offsets = vec![0u32];
        let mut triangles = Vec::with_capacity(inc.len() + samples.len());
        let mut pts: Vec<[f32; 3]> = Vec::with_capacity(nv + samples.len());
        for v in 0..nv {
            let (a, b) = (count[v] as usize, count[v + 1] as usize);
            if a == b {
                continue;
            }
            triangles.extend_from_slice(&inc[a..b]);
            offsets.push(triangles.len() as u32);
            pts.push(mesh.positions[v].to_array());
        }
        for (p, t) in samples {
            pts.push(p.to_array());
            triangles.push(*t);
            offsets.push(triangles.len() as u32);
        }
        let tree = ImmutableKdTree::new_from_slice(&pts);
        SurfaceIndex { mesh, tree: Some(tree), offsets, triangles, points: pts.into_iter().map(Vec3::from).collect() }
    }

    /// Calls `f` with each candidate triangle for `q` (possibly repeated).
    fn for_candidates(&self, q: Vec3, mut f: impl FnMut(u32)) {
        let Some(tree) = &self.tree else { return };
        let nn = tree.nearest_n::<SquaredEuclidean>(&q.to_array(), std::num::NonZero::new(CANDIDATES).unwrap());
        for n in &nn {
            let i = n.item as usize;
            for &tri in &self.triangles[self.offsets[i] as usize..self.offsets[i + 1] as usize] {
                f(tri);
            }
        }
    }

    /// Distance from `q` to the surface (exact to the best candidate triangle); `f32::MAX`
    /// on a mesh without triangles.
    pub fn distance(&self, q: Vec3) -> f32 {
        let mut best = f32::MAX;
        self.for_candidates(q, |tri| {
            let [a, b, c] = self.mesh.triangles[tri as usize].map(|v| self.mesh.positions[v as usize]);
            best = best.min(super::point_triangle_distance(q, a, b, c));
        });
        best
    }

    /// The indexed point nearest to `q` (a vertex or a surface sample) with the normal of
    /// a triangle it lies on: one k-d tree descent and no triangle test, so a few times
    /// cheaper than [`SurfaceIndex::closest`] and off the exact closest point by up to the
    /// spacing of the indexed points. For the coarse alignment stage, which only has to
    /// land in the basin of the right pose. `None` without triangles.
    pub fn nearest_point(&self, q: DVec3) -> Option<Closest> {
        let tree = self.tree.as_ref()?;
        let i = tree.nearest_one::<SquaredEuclidean>(&q.as_vec3().to_array()).item as usize;
        let point = self.points[i].as_dvec3();
        let [a, b, c] = self.mesh.triangles[self.triangles[self.offsets[i] as usize] as usize].map(|v| self.mesh.positions[v as usize].as_dvec3());
        let n = (b - a).cross(c - a);
        let normal = if n.length_squared() > 0.0 { n.normalize() } else { (q - point).normalize_or_zero() };
        Some(Closest { point, normal, distance: (q - point).length() })
    }

    /// The closest point to `q` on the best candidate triangle, computed in f64 (ICP needs
    /// residuals far below f32 rounding of the distance). `None` without triangles.
    pub fn closest(&self, q: DVec3) -> Option<Closest> {
        let mut best: Option<Closest> = None;
        self.for_candidates(q.as_vec3(), |tri| {
            let [a, b, c] = self.mesh.triangles[tri as usize].map(|v| self.mesh.positions[v as usize].as_dvec3());
            let p = closest_point_on_triangle(q, a, b, c);
            let d = (q - p).length();
            if best.is_none_or(|b| d < b.distance) {
                let n = (b - a).cross(c - a);
                let normal = if n.length_squared() > 0.0 { n.normalize() } else { (q - p).normalize_or_zero() };
                best = Some(Closest { point: p, normal, distance: d });
            }
        });
        best
    }
}

/// The point of triangle `abc` closest to `p` (Ericson, Real-Time Collision Detection
/// 5.1.5), in f64.
pub(crate) fn closest_point_on_triangle(p: DVec3, a: DVec3, b: DVec3, c: DVec3) -> DVec3 {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(ap);
    let d2 = ac.dot(ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = p - b;
    let d3 = ab.dot(bp);
    let d4 = ac.dot(bp);
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    let cp = p - c;
    let d5 = ab.dot(cp);
    let d6 = ac.dot(cp);
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let sum = va + vb + vc;
    if sum == 0.0 {
        return a; // degenerate (zero-area) triangle
    }
    let denom = 1.0 / sum;
    a + ab * (vb * denom) + ac * (vc * denom)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closest_point_matches_a_brute_force_search() {
        let (a, b, c) = (DVec3::new(0.1, -0.2, 0.3), DVec3::new(1.2, 0.1, -0.1), DVec3::new(0.3, 0.9, 0.4));
        let n = 300;
        let grid: Vec<DVec3> = (0..=n).flat_map(|i| (0..=n - i).map(move |j| a + (b - a) * (i as f64 / n as f64) + (c - a) * (j as f64 / n as f64))).collect();
        // Points over the face, beyond every edge and every vertex.
        for p in [
            DVec3::new(0.5, 0.3, 0.8),
            DVec3::new(-1.0, -1.0, 0.0),
            DVec3::new(2.0, 0.0, 0.0),
            DVec3::new(0.2, 2.0, 0.5),
            DVec3::new(0.7, -1.0, 0.2),
            DVec3::new(1.0, 1.0, 1.0),
        ] {
            let q = closest_point_on_triangle(p, a, b, c);
            let brute = grid.iter().map(|g| (p - *g).length()).fold(f64::MAX, f64::min);
            let d = (p - q).length();
            // Never farther than the best grid point, never closer than it by more than a cell.
            assert!(d <= brute + 1e-12 && d >= brute - 0.01, "{p}: {d} vs brute force {brute}");
            assert!((super::super::point_triangle_distance(p.as_vec3(), a.as_vec3(), b.as_vec3(), c.as_vec3()) as f64 - d).abs() < 1e-6);
        }
        // A degenerate triangle gives a point on it, not NaN.
        assert!(closest_point_on_triangle(DVec3::ONE, DVec3::ZERO, DVec3::ZERO, DVec3::ZERO).is_finite());
    }

    #[test]
    fn the_nearest_point_is_an_indexed_point_on_the_surface_never_closer_than_the_exact_one() {
        // A 2 x 1 rectangle of two triangles in z = 0, indexed with its four corners and a
        // grid of samples 0.1 apart.
        let positions = vec![Vec3::ZERO, Vec3::new(2.0, 0.0, 0.0), Vec3::new(2.0, 1.0, 0.0), Vec3::new(0.0, 1.0, 0.0)];
        let mesh = Mesh { positions, triangles: vec![[0, 1, 2], [0, 2, 3]], ..Default::default() };
        let samples: Vec<(Vec3, u32)> =
            (0..=20).flat_map(|i| (0..=10).map(move |j| (Vec3::new(i as f32 * 0.1, j as f32 * 0.1, 0.0), u32::from(j * 2 > i)))).collect();
        let index = SurfaceIndex::new(&mesh, &samples);
        for q in [DVec3::new(0.73, 0.41, 0.3), DVec3::new(1.96, 0.02, -0.2), DVec3::new(-0.5, 0.5, 0.0), DVec3::new(1.0, 0.55, 1e-3)] {
            let exact = index.closest(q).unwrap();
            let near = index.nearest_point(q).unwrap();
            assert!(near.distance >= exact.distance - 1e-9, "{q}: {} < exact {}", near.distance, exact.distance);
            // Within half a grid diagonal of the exact foot, and on the surface.
            assert!((near.point - exact.point).length() <= 0.0708, "{q}: {} vs {}", near.point, exact.point);
            assert!(near.point.z.abs() < 1e-9 && (near.normal.z.abs() - 1.0).abs() < 1e-9);
        }
        let empty = Mesh { positions: vec![Vec3::ZERO], ..Default::default() };
        assert!(SurfaceIndex::new(&empty, &[]).nearest_point(DVec3::ZERO).is_none());
    }

    #[test]
    fn unreferenced_vertices_do_not_hide_the_surface() {
        // One triangle far away, and a cloud of vertices no triangle uses right at the query.
        let mut positions = vec![Vec3::new(10.0, 0.0, 0.0), Vec3::new(11.0, 0.0, 0.0), Vec3::new(10.0, 1.0, 0.0)];
        positions.extend((0..50).map(|i| Vec3::new(0.0, i as f32 * 0.01, 0.0)));
        let mesh = Mesh { positions, triangles: vec![[0, 1, 2]], ..Default::default() };
        let index = SurfaceIndex::new(&mesh, &[]);
        assert!((index.distance(Vec3::ZERO) - 10.0).abs() < 1e-5);
        assert!(index.closest(DVec3::ZERO).is_some());
        let empty = Mesh { positions: vec![Vec3::ZERO], ..Default::default() };
        assert_eq!(SurfaceIndex::new(&empty, &[]).distance(Vec3::ZERO), f32::MAX);
    }
}
