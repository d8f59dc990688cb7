//! Transforms applied to a ground-truth mesh before evaluation, given on the command line
//! as `--gt-transform OP` (repeatable, applied in order).

use crate::fusion::Mesh;
use glam::{Mat4, Vec3};
use std::str::FromStr;

/// One transform step.
#[derive(Debug, Clone, PartialEq)]
pub enum MeshTransform {
    /// `unit-bbox`: translate the bounding-box centre to the origin and scale the longest
    /// side to 1.
    UnitBbox,
    /// `scale:S`.
    Scale(f32),
    /// `diag:A,B,C`: multiply coordinates per axis (e.g. `diag:-1,-1,1`).
    Diag(Vec3),
    /// `translate:X,Y,Z`.
    Translate(Vec3),
    /// `matrix:m00,m01,...,m33`: a row-major 4x4 affine matrix.
    Matrix(Mat4),
}

impl FromStr for MeshTransform {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (op, arg) = s.split_once(':').unwrap_or((s, ""));
        let nums = |n: usize| -> Result<Vec<f32>, String> {
            let v: Vec<f32> = arg.split(',').map(|t| t.trim().parse::<f32>()).collect::<Result<_, _>>().map_err(|_| format!("'{s}': arguments must be numbers"))?;
            if v.len() != n || v.iter().any(|x| !x.is_finite()) {
                return Err(format!("'{s}': expected {n} finite numbers"));
            }
            Ok(v)
        };
        Ok(match op {
            "unit-bbox" => MeshTransform::UnitBbox,
            "scale" => MeshTransform::Scale(nums(1)?[0]),
            "diag" => MeshTransform::Diag(Vec3::from_slice(&nums(3)?)),
            "translate" => MeshTransform::Translate(Vec3::from_slice(&nums(3)?)),
            "matrix" => MeshTransform::Matrix(Mat4::from_cols_slice(&nums(16)?).transpose()),
            _ => return Err(format!("unknown transform '{s}': use unit-bbox, scale:S, diag:A,B,C, translate:X,Y,Z or matrix:16 numbers")),
        })
    }
}

impl MeshTransform {
    /// Applies the step to `mesh`.
    pub fn apply(&self, mesh: &mut Mesh) {
        match self {
            MeshTransform::UnitBbox => {
                let (lo, hi) = mesh.bounds();
                let c = (lo + hi) * 0.5;
                let s = 1.0 / (hi - lo).max_element().max(1e-12);
                mesh.transform(|p| (p - c) * s);
            }
            MeshTransform::Scale(s) => mesh.transform(|p| p * *s),
            MeshTransform::Diag(d) => {
                mesh.transform(|p| p * *d);
                // A reflection (odd number of negative factors) flips the winding.
                if d.x * d.y * d.z < 0.0 {
                    for t in &mut mesh.triangles {
                        t.swap(1, 2);
                    }
                }
            }
            MeshTransform::Translate(t) => mesh.transform(|p| p + *t),
            MeshTransform::Matrix(m) => mesh.transform(|p| m.transform_point3(p)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_and_apply() {
        let mut m = Mesh { positions: vec![Vec3::new(2.0, 0.0, 0.0), Vec3::new(4.0, 1.0, 1.0)], triangles: vec![], ..Default::default() };
        "unit-bbox".parse::<MeshTransform>().unwrap().apply(&mut m);
        assert!(m.positions[0].abs_diff_eq(Vec3::new(-0.5, -0.25, -0.25), 1e-6));
        "diag:-1,-1,1".parse::<MeshTransform>().unwrap().apply(&mut m);
        assert!(m.positions[0].abs_diff_eq(Vec3::new(0.5, 0.25, -0.25), 1e-6));
        assert!("diag:1,2".parse::<MeshTransform>().is_err());
        assert!("spin".parse::<MeshTransform>().is_err());
        let t = "matrix:1,0,0,5, 0,1,0,0, 0,0,1,0, 0,0,0,1".parse::<MeshTransform>().unwrap();
        t.apply(&mut m);
        assert!((m.positions[0].x - 5.5).abs() < 1e-6);
    }
}
