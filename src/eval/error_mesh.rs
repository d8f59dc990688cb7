//! Error pictures: a mesh coloured by each vertex's distance to the other mesh, on a fixed
//! scale up to the F-score threshold (Tanks and Temples shows precision and recall this
//! way): the prediction coloured by its distance to the ground truth shows where it is
//! wrong (precision), the ground truth coloured by its distance to the prediction shows
//! what is missing (recall).

use crate::fusion::Mesh;

/// The fixed colour scale: distances in `[0, threshold]` run through viridis (dark purple
/// at 0, teal at half the threshold, yellow at the threshold); beyond the threshold a
/// vertex is red; a vertex with no surface to measure against is grey.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorColormap {
    /// The distance coloured yellow, scene units; larger distances are red.
    pub threshold: f32,
}

/// viridis at 0, 1/4, 1/2, 3/4, 1 (sRGB 8-bit, matplotlib's table).
const VIRIDIS: [[u8; 3]; 5] = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
/// Beyond the threshold.
pub const BEYOND: [u8; 3] = [220, 30, 30];
/// No distance (the other mesh is empty).
pub const MISSING: [u8; 3] = [128, 128, 128];

impl ErrorColormap {
    /// The 8-bit colour of `distance`.
    pub fn color(&self, distance: f32) -> [u8; 3] {
        if !distance.is_finite() || distance == f32::MAX {
            return MISSING;
        }
        if distance > self.threshold {
            return BEYOND;
        }
        let x = (distance / self.threshold).clamp(0.0, 1.0) * (VIRIDIS.len() - 1) as f32;
        let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
        let f = x - i as f32;
        let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
        [0, 1, 2].map(|k| (a[k] as f32 + (b[k] as f32 - a[k] as f32) * f).round() as u8)
    }

    /// A horizontal colour bar `width x height` (RGB8, row-major) from 0 on the left to
    /// 1.25x the threshold on the right (the last fifth is the "beyond" colour).
    pub fn colorbar(&self, width: u32, height: u32) -> Vec<u8> {
        let row: Vec<[u8; 3]> = (0..width).map(|x| self.color((x as f32 + 0.5) / width as f32 * 1.25 * self.threshold)).collect();
        (0..height).flat_map(|_| row.iter().flatten().copied().collect::<Vec<u8>>()).collect()
    }

    /// A markdown legend of the scale.
    pub fn legend(&self) -> String {
        let t = self.threshold;
        format!(
            "| colour | distance |\n|---|---|\n| dark purple | 0 |\n| blue | {:.4} |\n| teal | {:.4} |\n| green | {:.4} |\n| yellow | {t:.4} (the threshold) |\n| red | > {t:.4} |\n| grey | nothing to measure against |\n",
            0.25 * t,
            0.5 * t,
            0.75 * t
        )
    }
}

/// `mesh` with every vertex coloured by `distances[i]` (one per vertex) on `map`'s scale;
/// normals are kept (or computed) so the picture shades.
pub fn error_colored(mesh: &Mesh, distances: &[f32], map: &ErrorColormap) -> Mesh {
    assert_eq!(distances.len(), mesh.positions.len(), "one distance per vertex");
    let mut out = mesh.clone();
    out.colors = distances.iter().map(|&d| map.color(d).map(|c| c as f32 / 255.0)).collect();
    if out.normals.len() != out.positions.len() {
        out.compute_normals();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scale_is_fixed_to_the_threshold() {
        let m = ErrorColormap { threshold: 0.01 };
        assert_eq!(m.color(0.0), VIRIDIS[0]);
        assert_eq!(m.color(0.005), VIRIDIS[2]);
        assert_eq!(m.color(0.01), VIRIDIS[4]);
        assert_eq!(m.color(0.0100001), BEYOND);
        assert_eq!(m.color(f32::MAX), MISSING);
        assert_eq!(m.color(f32::NAN), MISSING);
        let bar = m.colorbar(100, 4);
        assert_eq!(bar.len(), 100 * 4 * 3);
        assert_eq!(&bar[99 * 3..100 * 3], &BEYOND);
    }
}
