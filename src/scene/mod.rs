//! Gaussian scenes: the in-memory model and its file formats.
//!
//! Conventions (see the house plan): positions in scene units; `scales` are the
//! *activated* standard deviations (`exp(scale_i)` of the PLY); `opacities` are activated
//! (`sigmoid(opacity)` of the PLY), in `[0, 1]`; rotations are unit quaternions stored as
//! `glam::Quat` (its memory order is x, y, z, w; PLY `rot_0..3` is w, x, y, z); SH
//! coefficients are stored per Gaussian, coefficient-major, RGB innermost.

mod compressed_ply;
mod inria_ply;
pub mod sh;
mod splat_format;

pub use inria_ply::write_inria_ply;

use crate::error::{Error, Result};
use glam::{Quat, Vec3};
use std::path::Path;

/// A 3D Gaussian Splatting scene as a struct of arrays. All arrays have `len()` entries
/// except `sh`, which has `len() * sh_coeffs()` entries.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GaussianScene {
    /// Centres, scene units.
    pub means: Vec<Vec3>,
    /// Per-axis standard deviations (activated, > 0 for a non-degenerate Gaussian).
    pub scales: Vec<Vec3>,
    /// Unit rotations (local axes to world).
    pub rotations: Vec<Quat>,
    /// Opacities in `[0, 1]`.
    pub opacities: Vec<f32>,
    /// Spherical-harmonics degree, 0..=3.
    pub sh_degree: u32,
    /// SH coefficients, `sh[i * sh_coeffs() + k]` is coefficient `k` (RGB) of Gaussian `i`.
    pub sh: Vec<[f32; 3]>,
}

/// What to do with Gaussians holding non-finite values or zero-norm quaternions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum InvalidPolicy {
    /// Fail with an error naming the first offending Gaussian and field (the default).
    #[default]
    Reject,
    /// Drop such Gaussians and report how many were dropped.
    Drop,
}

/// Options for [`load_scene`].
#[derive(Debug, Clone, Copy, Default)]
pub struct LoadOptions {
    pub invalid: InvalidPolicy,
}

/// What loading found besides the scene.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LoadReport {
    /// The file format that was detected.
    pub format: String,
    /// Gaussians dropped for non-finite values (only with [`InvalidPolicy::Drop`]).
    pub dropped_non_finite: usize,
    /// Gaussians dropped for a zero-norm quaternion (only with [`InvalidPolicy::Drop`]).
    pub dropped_zero_quaternion: usize,
}

/// A raw Gaussian record as decoded from a file, before validation and activation
/// bookkeeping (already in scene conventions, quaternion not yet normalised).
pub(crate) struct RawGaussians {
    pub means: Vec<[f32; 3]>,
    pub scales: Vec<[f32; 3]>,
    /// (w, x, y, z), unnormalised.
    pub quats: Vec<[f32; 4]>,
    pub opacities: Vec<f32>,
    pub sh_degree: u32,
    pub sh: Vec<[f32; 3]>,
    /// Names used in error messages for each field: (means, scales, quats, opacity, sh).
    pub field_names: [&'static str; 5],
}

impl GaussianScene {
    /// Number of Gaussians.
    pub fn len(&self) -> usize {
        self.means.len()
    }

    /// Whether the scene has no Gaussian.
    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    /// SH coefficients per Gaussian: `(sh_degree + 1)^2`.
    pub fn sh_coeffs(&self) -> usize {
        sh::coeffs_for_degree(self.sh_degree)
    }

    /// The SH coefficients of Gaussian `i`.
    pub fn sh_of(&self, i: usize) -> &[[f32; 3]] {
        let k = self.sh_coeffs();
        &self.sh[i * k..(i + 1) * k]
    }

    /// Axis-aligned bounds of the Gaussian centres that drop the `trim` fraction of
    /// outliers on each side per axis (e.g. `0.01`): robust to floaters far from the
    /// object. Returns `(min, max)`; for an empty scene both are zero.
    pub fn robust_bounds(&self, trim: f32) -> (Vec3, Vec3) {
        if self.is_empty() {
            return (Vec3::ZERO, Vec3::ZERO);
        }
        let mut lo = [0f32; 3];
        let mut hi = [0f32; 3];
        let n = self.len();
        let k_lo = ((n as f32 * trim).floor() as usize).min(n - 1);
        let k_hi = (n - 1).saturating_sub(k_lo);
        for axis in 0..3 {
            let mut v: Vec<f32> = self.means.iter().map(|m| m[axis]).collect();
            let (_, a, _) = v.select_nth_unstable_by(k_lo, f32::total_cmp);
            lo[axis] = *a;
            let (_, b, _) = v.select_nth_unstable_by(k_hi, f32::total_cmp);
            hi[axis] = *b;
        }
        (Vec3::from(lo), Vec3::from(hi))
    }

    /// Checks the invariants: equal array lengths, finite values, unit quaternions,
    /// opacities in `[0, 1]`, non-negative scales.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.len();
        if self.scales.len() != n || self.rotations.len() != n || self.opacities.len() != n {
            return Err("array lengths differ".into());
        }
        if self.sh_degree > 3 || self.sh.len() != n * self.sh_coeffs() {
            return Err(format!("sh has {} entries, expected {}", self.sh.len(), n * self.sh_coeffs()));
        }
        for i in 0..n {
            if !self.means[i].is_finite() || !self.scales[i].is_finite() || !self.opacities[i].is_finite() {
                return Err(format!("Gaussian {i} has a non-finite value"));
            }
            if (self.rotations[i].length() - 1.0).abs() > 1e-3 {
                return Err(format!("Gaussian {i} rotation is not unit"));
            }
            if !(0.0..=1.0).contains(&self.opacities[i]) || self.scales[i].min_element() < 0.0 {
                return Err(format!("Gaussian {i} opacity or scale out of range"));
            }
        }
        Ok(())
    }

    /// Keeps the Gaussians for which `keep(i)` is true, in order.
    pub fn retain_indices(&mut self, keep: impl Fn(usize) -> bool) {
        let k = self.sh_coeffs();
        let idx: Vec<usize> = (0..self.len()).filter(|&i| keep(i)).collect();
        self.means = idx.iter().map(|&i| self.means[i]).collect();
        self.scales = idx.iter().map(|&i| self.scales[i]).collect();
        self.rotations = idx.iter().map(|&i| self.rotations[i]).collect();
        self.opacities = idx.iter().map(|&i| self.opacities[i]).collect();
        self.sh = idx.iter().flat_map(|&i| self.sh[i * k..(i + 1) * k].iter().copied()).collect();
    }

    /// Appends the Gaussians of `other`, which must have the same SH degree.
    pub fn append(&mut self, other: &GaussianScene) -> Result<(), String> {
        if other.sh_degree != self.sh_degree && !other.is_empty() && !self.is_empty() {
            return Err(format!("SH degrees differ: {} and {}", self.sh_degree, other.sh_degree));
        }
        if self.is_empty() {
            self.sh_degree = other.sh_degree;
        }
        self.means.extend(&other.means);
        self.scales.extend(&other.scales);
        self.rotations.extend(&other.rotations);
        self.opacities.extend(&other.opacities);
        self.sh.extend(&other.sh);
        Ok(())
    }
}

impl RawGaussians {
    /// From flat float arrays: means `N x 3`, scales `N x 3`, rotations `N x 4` (w, x, y,
    /// z), opacities `N`, SH `N x K x 3` (callers check the lengths).
    pub(crate) fn from_flat(m: &[f32], s: &[f32], r: &[f32], o: &[f32], sh: &[f32], sh_degree: u32, field_names: [&'static str; 5]) -> Self {
        RawGaussians {
            means: m.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            scales: s.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            quats: r.chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect(),
            opacities: o.to_vec(),
            sh_degree,
            sh: sh.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            field_names,
        }
    }

    /// Validates, optionally drops bad rows, normalises quaternions and builds the scene.
    pub(crate) fn into_scene(self, file: &Path, policy: InvalidPolicy, report: &mut LoadReport) -> Result<GaussianScene> {
        let n = self.means.len();
        let k = sh::coeffs_for_degree(self.sh_degree);
        let [f_mean, f_scale, f_rot, f_op, f_sh] = self.field_names;
        let mut keep = vec![true; n];
        for i in 0..n {
            let bad_field = if !self.means[i].iter().all(|v| v.is_finite()) {
                Some(f_mean)
            } else if !self.scales[i].iter().all(|v| v.is_finite()) {
                Some(f_scale)
            } else if !self.quats[i].iter().all(|v| v.is_finite()) {
                Some(f_rot)
            } else if !self.opacities[i].is_finite() {
                Some(f_op)
            } else if !self.sh[i * k..(i + 1) * k].iter().flatten().all(|v| v.is_finite()) {
                Some(f_sh)
            } else {
                None
            };
            if let Some(field) = bad_field {
                match policy {
                    InvalidPolicy::Reject => {
                        return Err(Error::input(
                            file,
                            format!(
                                "Gaussian {i} has a non-finite value in '{field}' (NaN or infinity); \
                                 pass --drop-invalid to drop such Gaussians"
                            ),
                        ));
                    }
                    InvalidPolicy::Drop => {
                        keep[i] = false;
                        report.dropped_non_finite += 1;
                        continue;
                    }
                }
            }
            let q = self.quats[i];
            let norm2 = q.iter().map(|v| (*v as f64) * (*v as f64)).sum::<f64>();
            if norm2 < 1e-12 {
                match policy {
                    InvalidPolicy::Reject => {
                        return Err(Error::input(
                            file,
                            format!("Gaussian {i} has a zero-norm quaternion in '{f_rot}'; pass --drop-invalid to drop such Gaussians"),
                        ));
                    }
                    InvalidPolicy::Drop => {
                        keep[i] = false;
                        report.dropped_zero_quaternion += 1;
                    }
                }
            }
        }
        let kept = keep.iter().filter(|&&k| k).count();
        if kept == 0 {
            return Err(Error::input(
                file,
                if n == 0 { "the scene is empty (0 Gaussians)".to_string() } else { format!("the scene is empty after dropping {n} invalid Gaussians") },
            ));
        }
        let mut scene = GaussianScene { sh_degree: self.sh_degree, ..Default::default() };
        scene.means.reserve(kept);
        for i in (0..n).filter(|&i| keep[i]) {
            scene.means.push(Vec3::from(self.means[i]));
            scene.scales.push(Vec3::from(self.scales[i]).max(Vec3::ZERO));
            let [w, x, y, z] = self.quats[i];
            scene.rotations.push(quat_from_wxyz_normalized(w, x, y, z));
            scene.opacities.push(self.opacities[i].clamp(0.0, 1.0));
            scene.sh.extend_from_slice(&self.sh[i * k..(i + 1) * k]);
        }
        Ok(scene)
    }
}

/// Normalises a (w, x, y, z) quaternion in f64 and returns it as a glam `Quat`. A
/// quaternion that is already unit to f32 precision is kept bit for bit, so writing a
/// scene and reading it back is exact.
pub fn quat_from_wxyz_normalized(w: f32, x: f32, y: f32, z: f32) -> Quat {
    let (w, x, y, z) = (w as f64, x as f64, y as f64, z as f64);
    let n2 = w * w + x * x + y * y + z * z;
    if (n2 - 1.0).abs() < 1e-6 {
        return Quat::from_xyzw(x as f32, y as f32, z as f32, w as f32);
    }
    let n = n2.sqrt();
    Quat::from_xyzw((x / n) as f32, (y / n) as f32, (z / n) as f32, (w / n) as f32)
}

/// Loads a scene, detecting the format: INRIA 3DGS PLY (ASCII or binary, any property
/// order), SuperSplat compressed PLY (an element named `chunk`), or antimatter15 `.splat`.
pub fn load_scene(path: &Path, opts: LoadOptions) -> Result<(GaussianScene, LoadReport)> {
    let bytes = crate::error::read_file(path)?;
    decode_scene(path, &bytes, opts)
}

/// Decodes a scene held in memory (see [`load_scene`]); `file` names it in errors.
pub fn decode_scene(file: &Path, bytes: &[u8], opts: LoadOptions) -> Result<(GaussianScene, LoadReport)> {
    let ext = file.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let mut report = LoadReport::default();
    let raw = if bytes.starts_with(b"ply") {
        let ply = crate::ply::decode_ply(file, bytes)?;
        if ply.element("chunk").is_some() {
            report.format = "supersplat-compressed-ply".into();
            compressed_ply::decode(file, &ply)?
        } else {
            report.format = format!("inria-ply ({:?})", ply.header.format);
            inria_ply::decode(file, &ply)?
        }
    } else if ext == "splat" {
        report.format = "antimatter15-splat".into();
        splat_format::decode(file, bytes)?
    } else if ext == "spz" || ext == "ksplat" {
        return Err(Error::input(file, format!(".{ext} scenes are not supported; convert to PLY (e.g. with @playcanvas/splat-transform)")));
    } else {
        return Err(Error::input(file, "unknown scene format: expected a PLY file (starting with 'ply') or a .splat file"));
    };
    let scene = raw.into_scene(file, opts.invalid, &mut report)?;
    Ok((scene, report))
}
