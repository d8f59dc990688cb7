//! Where the TSDF grid lies in the world: uniform, contracted outside a region of
//! interest, or cropped to it.
//!
//! The grid has one voxel size everywhere (`TsdfConfig::voxel_size`, in *grid* units).
//! A [`GridSpace`] maps grid coordinates to world coordinates (scene units):
//!
//! - [`GridSpace::Uniform`]: grid = world; every surface at full resolution.
//! - [`GridSpace::Contracted`]: grid = world inside the cube `centre ± radius` (the
//!   region of interest, full resolution); outside, normalised coordinates
//!   `u = (x - centre) / radius` with `n = |u|_inf > 1` are contracted to
//!   `u' = (2 - 1/n) u / n` (the mip-NeRF 360 contraction with the max-norm, so the
//!   inner region is an axis-aligned cube of whole blocks), `grid = centre + radius u'`.
//!   The whole world lands inside `centre ± 2 radius`: a grid step at max-norm radius
//!   `r = 1 / (2 - n)` (in radii) spans `r^2` grid steps' worth of world radially and `r / n`
//!   tangentially, so the background is meshed coarsely, in the same grid, and marching
//!   cubes never sees a seam between resolutions.
//! - [`GridSpace::Cropped`]: grid = world, but depth samples outside the box (plus the
//!   truncation band) allocate nothing: the background is dropped.
//!
//! Signed distances are stored in grid units: a voxel's world distance divided by
//! [`GridSpace::scale_at`] (1 inside the region), so the truncation and marching cubes'
//! jump rule keep their meaning in every part of the grid.

use glam::Vec3;

/// How grid coordinates map to the world; see the module documentation.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum GridSpace {
    /// Grid = world.
    #[default]
    Uniform,
    /// Grid = world inside `centre ± radius` (max-norm), contracted outside; the grid
    /// is bounded by `centre ± 2 radius`.
    Contracted { centre: Vec3, radius: f32 },
    /// Grid = world; nothing outside `[lo, hi]` is integrated.
    Cropped { lo: Vec3, hi: Vec3 },
}

/// Normalised max-norm radius below which a point counts as at infinity (a contracted
/// grid's outer shell is never reached).
const N_MAX: f32 = 2.0 - 1e-4;

impl GridSpace {
    /// Whether grid and world coordinates differ anywhere.
    pub fn is_warped(&self) -> bool {
        matches!(self, GridSpace::Contracted { .. })
    }

    /// For a point `p` (grid or world) in the contracted part: the centre, the radius, the
    /// normalised offset `u = (p - centre) / radius` and its max-norm `|u| > 1`. `None`
    /// where grid = world.
    #[inline]
    fn contracted_offset(&self, p: Vec3) -> Option<(Vec3, f32, Vec3, f32)> {
        let GridSpace::Contracted { centre, radius } = *self else { return None };
        let u = (p - centre) / radius;
        let n = u.abs().max_element();
        (n > 1.0).then_some((centre, radius, u, n))
    }

    /// World position (scene units) of grid position `q`.
    #[inline]
    pub fn to_world(&self, q: Vec3) -> Vec3 {
        let Some((centre, radius, u, n)) = self.contracted_offset(q) else { return q };
        // |u| = 2 - 1/r  =>  r = 1 / (2 - n); the direction u / n is kept.
        let r = 1.0 / (2.0 - n.min(N_MAX));
        centre + u * (radius * r / n)
    }

    /// Grid position of world position `x`; the inverse of [`GridSpace::to_world`]
    /// (points beyond about 10^4 radii land on the grid's outer shell).
    #[inline]
    pub fn to_grid(&self, x: Vec3) -> Vec3 {
        let Some((centre, radius, u, r)) = self.contracted_offset(x) else { return x };
        let n = (2.0 - 1.0 / r).min(N_MAX);
        centre + u * (radius * n / r)
    }

    /// The largest world length of a unit grid step at grid position `q` (`>= 1`; 1
    /// wherever grid = world). Stored signed distances are world distances divided by
    /// this, and the truncation band reaches this much farther in the world.
    #[inline]
    pub fn scale_at(&self, q: Vec3) -> f32 {
        let Some((_, _, _, n)) = self.contracted_offset(q) else { return 1.0 };
        let r = 1.0 / (2.0 - n.min(N_MAX));
        r * r
    }

    /// The smallest world length of a unit grid step at grid position `q` (the
    /// tangential `r / n`, `>= 1`).
    #[inline]
    pub fn min_scale_at(&self, q: Vec3) -> f32 {
        let Some((_, _, _, n)) = self.contracted_offset(q) else { return 1.0 };
        let n = n.min(N_MAX);
        (1.0 / (2.0 - n) / n).max(1.0)
    }

    /// Whether the grid box `[lo, hi]` lies where grid = world (so positions are affine
    /// in the voxel index there).
    #[inline]
    pub fn is_identity_on(&self, lo: Vec3, hi: Vec3) -> bool {
        match *self {
            // Per axis the farthest point of the box from the centre is one of its ends.
            GridSpace::Contracted { centre, radius } => (lo - centre).abs().max((hi - centre).abs()).max_element() <= radius,
            _ => true,
        }
    }

    /// Whether a world point may allocate blocks (everywhere but outside a crop box
    /// grown by `margin`).
    #[inline]
    pub fn admits(&self, x: Vec3, margin: f32) -> bool {
        match *self {
            GridSpace::Cropped { lo, hi } => x.cmpge(lo - Vec3::splat(margin)).all() && x.cmple(hi + Vec3::splat(margin)).all(),
            _ => true,
        }
    }

    /// The world box where the grid has full resolution and everything is kept, if any
    /// (`None`: everywhere).
    pub fn region(&self) -> Option<(Vec3, Vec3)> {
        match *self {
            GridSpace::Uniform => None,
            GridSpace::Contracted { centre, radius } => Some((centre - Vec3::splat(radius), centre + Vec3::splat(radius))),
            GridSpace::Cropped { lo, hi } => Some((lo, hi)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn space() -> GridSpace {
        GridSpace::Contracted { centre: Vec3::new(0.5, -0.2, 1.0), radius: 0.75 }
    }

    #[test]
    fn identity_inside_and_round_trip_outside() {
        let s = space();
        let inside = Vec3::new(0.9, 0.3, 1.6);
        assert_eq!(s.to_world(inside), inside);
        assert_eq!(s.scale_at(inside), 1.0);
        for x in [Vec3::new(3.0, 0.1, 1.0), Vec3::new(-40.0, 7.0, 100.0), Vec3::new(1.3, -0.97, 1.74)] {
            let q = s.to_grid(x);
            assert!(((q - Vec3::new(0.5, -0.2, 1.0)) / 0.75).abs().max_element() < 2.0, "{q}");
            let back = s.to_world(q);
            assert!((back - x).length() < 1e-4 * x.length().max(1.0), "{x} -> {q} -> {back}");
        }
    }

    #[test]
    fn continuous_at_the_region_boundary_and_scales_grow_outward() {
        let s = space();
        let c = Vec3::new(0.5, -0.2, 1.0);
        let edge = c + Vec3::new(0.75, 0.2, -0.1);
        let just_out = edge + Vec3::new(1e-4, 0.0, 0.0);
        assert!((s.to_world(just_out) - just_out).length() < 1e-3);
        // Radial scale r^2, tangential r / n: at n = 1.5 (r = 2) they are 4 and 4/3.
        let q = c + Vec3::new(1.5 * 0.75, 0.0, 0.0);
        assert!((s.scale_at(q) - 4.0).abs() < 1e-4);
        assert!((s.min_scale_at(q) - 4.0 / 3.0).abs() < 1e-4);
        // The numerical derivative agrees with the radial scale.
        let h = 1e-3;
        let d = (s.to_world(q + Vec3::new(h, 0.0, 0.0)) - s.to_world(q)).length() / h;
        assert!((d - 4.0).abs() < 0.02, "{d}");
        let d = (s.to_world(q + Vec3::new(0.0, h, 0.0)) - s.to_world(q)).length() / h;
        assert!((d - 4.0 / 3.0).abs() < 0.02, "{d}");
    }

    #[test]
    fn identity_boxes_and_crops() {
        let s = space();
        let c = Vec3::new(0.5, -0.2, 1.0);
        assert!(s.is_identity_on(c - Vec3::splat(0.7), c + Vec3::splat(0.7)));
        assert!(!s.is_identity_on(c - Vec3::splat(0.7), c + Vec3::new(0.7, 0.7, 0.8)));
        let crop = GridSpace::Cropped { lo: Vec3::ZERO, hi: Vec3::ONE };
        assert!(crop.admits(Vec3::splat(1.05), 0.1) && !crop.admits(Vec3::splat(1.2), 0.1));
        assert!(GridSpace::Uniform.admits(Vec3::splat(1e9), 0.0));
    }
}
