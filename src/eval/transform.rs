//! Transforms applied to a ground-truth mesh before evaluation, given on the command line
//! as `--gt-transform OP` (repeatable, applied in order), and the transform files that
//! `eval --save-transform` writes and `--gt-transform FILE` reads back.

use crate::error::{Error, Result};
use crate::fusion::Mesh;
use glam::{DMat4, DVec3, DVec4, Mat4, Vec3};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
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
    /// A transform file (`eval --save-transform`): its 4x4 matrix, applied in f64.
    File(PathBuf, DMat4),
}

impl FromStr for MeshTransform {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (op, arg) = s.split_once(':').unwrap_or((s, ""));
        let nums = |n: usize| -> Result<Vec<f32>, String> {
            let v: Vec<f32> =
                arg.split(',').map(|t| t.trim().parse::<f32>()).collect::<Result<_, _>>().map_err(|_| format!("'{s}': arguments must be numbers"))?;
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
            _ if Path::new(s).is_file() || s.ends_with(".json") => {
                let f = TransformFile::read(Path::new(s)).map_err(|e| e.to_string())?;
                MeshTransform::File(PathBuf::from(s), f.matrix())
            }
            _ => {
                return Err(format!(
                    "unknown transform '{s}': use unit-bbox, scale:S, diag:A,B,C, translate:X,Y,Z, matrix:16 numbers or a transform file written by --save-transform"
                ));
            }
        })
    }
}

impl MeshTransform {
    /// Applies the step to `mesh` and returns the affine matrix it applied (column
    /// vectors), so a chain of steps can be saved as one transform. A step with a negative
    /// determinant (a reflection) also flips the winding, so normals still point outwards.
    pub fn apply(&self, mesh: &mut Mesh) -> DMat4 {
        let m = match self {
            MeshTransform::UnitBbox => {
                let (lo, hi) = mesh.bounds();
                let c = ((lo + hi) * 0.5).as_dvec3();
                let s = 1.0 / ((hi - lo).max_element() as f64).max(1e-12);
                DMat4::from_scale(DVec3::splat(s)) * DMat4::from_translation(-c)
            }
            MeshTransform::Scale(s) => DMat4::from_scale(DVec3::splat(*s as f64)),
            MeshTransform::Diag(d) => DMat4::from_scale(d.as_dvec3()),
            MeshTransform::Translate(t) => DMat4::from_translation(t.as_dvec3()),
            MeshTransform::Matrix(m) => m.as_dmat4(),
            MeshTransform::File(_, m) => *m,
        };
        apply_matrix(mesh, &m);
        m
    }
}

/// Applies the affine `m` to every vertex in f64 (normals re-computed), flipping the
/// winding when `m` reflects.
pub fn apply_matrix(mesh: &mut Mesh, m: &DMat4) {
    mesh.transform(|p| m.transform_point3(p.as_dvec3()).as_vec3());
    if glam::DMat3::from_mat4(*m).determinant() < 0.0 {
        for t in &mut mesh.triangles {
            t.swap(1, 2);
        }
        if !mesh.normals.is_empty() {
            mesh.compute_normals();
        }
    }
}

/// The transform file: a 4x4 matrix taking the ground truth into the prediction's frame,
/// with what produced it. Written by `eval --save-transform`, read by `--gt-transform FILE`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TransformFile {
    /// Always `anygs2mesh-transform`.
    pub format: String,
    /// Format version, 1.
    pub version: u32,
    /// Row-major 4x4 affine matrix (last row 0, 0, 0, 1): ground truth -> prediction frame.
    pub matrix: [[f64; 4]; 4],
    /// The uniform scale of the estimated part (1 for a rigid alignment), for reference.
    #[serde(default)]
    pub scale: Option<f64>,
    /// What estimated it (`similarity`, `rigid`, `none`) and whether ICP refined it.
    #[serde(default)]
    pub align: Option<String>,
    #[serde(default)]
    pub icp: Option<bool>,
    /// RMS distance of the inlier matches when it was estimated, prediction units.
    #[serde(default)]
    pub rms: Option<f64>,
}

/// The format name in [`TransformFile::format`].
pub const TRANSFORM_FORMAT: &str = "anygs2mesh-transform";

impl TransformFile {
    /// A version-1 file for `m` (column vectors).
    pub fn new(m: &DMat4) -> Self {
        let r = m.transpose();
        TransformFile {
            format: TRANSFORM_FORMAT.into(),
            version: 1,
            matrix: [r.x_axis.to_array(), r.y_axis.to_array(), r.z_axis.to_array(), r.w_axis.to_array()],
            scale: None,
            align: None,
            icp: None,
            rms: None,
        }
    }

    /// The matrix (column vectors).
    pub fn matrix(&self) -> DMat4 {
        let rows = self.matrix.map(DVec4::from_array);
        DMat4::from_cols(rows[0], rows[1], rows[2], rows[3]).transpose()
    }

    /// Reads and checks a transform file; errors name the file and the field.
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = crate::error::read_file(path)?;
        let f: TransformFile = serde_json::from_slice(&bytes).map_err(|e| Error::input(path, format!("not a transform file: {e}")))?;
        if f.format != TRANSFORM_FORMAT {
            return Err(Error::input(path, format!("field format is '{}', expected '{TRANSFORM_FORMAT}'", f.format)));
        }
        if f.version != 1 {
            return Err(Error::input(path, format!("unknown version {} (this build reads version 1)", f.version)));
        }
        if let Some((i, j)) = (0..4).flat_map(|i| (0..4).map(move |j| (i, j))).find(|&(i, j)| !f.matrix[i][j].is_finite()) {
            return Err(Error::input(path, format!("matrix[{i}][{j}] is not finite")));
        }
        if f.matrix[3] != [0.0, 0.0, 0.0, 1.0] {
            return Err(Error::input(path, format!("matrix row 3 is {:?}, expected [0, 0, 0, 1] (an affine transform)", f.matrix[3])));
        }
        let det = glam::DMat3::from_mat4(f.matrix()).determinant();
        if !(det.abs() > 1e-300) {
            return Err(Error::input(path, "matrix is singular (determinant 0)"));
        }
        Ok(f)
    }

    /// Writes the file atomically (pretty JSON).
    pub fn write(&self, path: &Path) -> Result<()> {
        let mut text = serde_json::to_string_pretty(self).map_err(|e| Error::Config(format!("transform file: {e}")))?;
        text.push('\n');
        crate::error::write_atomic(path, text.as_bytes())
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

    #[test]
    fn reflections_flip_the_winding_and_chains_compose() {
        let mut m = Mesh { positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y], triangles: vec![[0, 1, 2]], ..Default::default() };
        let orig = m.clone();
        let a = "diag:-1,1,1".parse::<MeshTransform>().unwrap().apply(&mut m);
        assert_eq!(m.triangles[0], [0, 2, 1]);
        let b = "translate:1,2,3".parse::<MeshTransform>().unwrap().apply(&mut m);
        let mut again = orig.clone();
        apply_matrix(&mut again, &(b * a));
        assert_eq!(again, m);
    }

    #[test]
    fn transform_files_round_trip_and_reject_damage() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.json");
        let m = DMat4::from_scale_rotation_translation(DVec3::splat(2.0), glam::DQuat::from_rotation_z(0.3), DVec3::new(1.0, -2.0, 0.5));
        TransformFile::new(&m).write(&p).unwrap();
        let back = TransformFile::read(&p).unwrap().matrix();
        assert!(back.abs_diff_eq(m, 1e-15));
        match p.to_str().unwrap().parse::<MeshTransform>().unwrap() {
            MeshTransform::File(_, mm) => assert!(mm.abs_diff_eq(m, 1e-15)),
            other => panic!("{other:?}"),
        }
        let text = std::fs::read_to_string(&p).unwrap();
        std::fs::write(&p, text.replace("\"version\": 1", "\"version\": 9")).unwrap();
        assert!(TransformFile::read(&p).unwrap_err().to_string().contains("unknown version 9"));
        std::fs::write(&p, "{\"format\": \"anygs2mesh-transform\"}").unwrap();
        let e = TransformFile::read(&p).unwrap_err().to_string();
        assert!(e.contains("t.json") && e.contains("missing field"), "{e}");
        assert!("missing.json".parse::<MeshTransform>().unwrap_err().contains("missing.json"));
    }
}
