//! The INRIA 3DGS PLY layout (`x y z [nx ny nz] f_dc_0..2 f_rest_0..N opacity scale_0..2
//! rot_0..3`, any order): reader and exact writer.

use super::{GaussianScene, RawGaussians, sh};
use crate::error::{Error, Result};
use crate::ply::{ElementDecl, PlyData, ScalarType, scalar};
use std::path::Path;

/// Decodes the `vertex` element of an INRIA-style PLY into raw Gaussians (activated).
pub(super) fn decode(file: &Path, ply: &PlyData) -> Result<RawGaussians> {
    let v = ply.element("vertex").ok_or_else(|| Error::input(file, "PLY has no 'vertex' element (expected a 3DGS scene)"))?;
    let names: Vec<&str> = v.decl.properties.iter().map(|p| p.name.as_str()).collect();
    let col = |name: &str| -> Result<&[f64]> {
        v.scalar(name).ok_or_else(|| Error::input(file, format!("missing required property '{name}' in element 'vertex' (present: {})", names.join(" "))))
    };
    let (x, y, z) = (col("x")?, col("y")?, col("z")?);
    let s = [col("scale_0")?, col("scale_1")?, col("scale_2")?];
    let r = [col("rot_0")?, col("rot_1")?, col("rot_2")?, col("rot_3")?];
    let op = col("opacity")?;
    let n = v.decl.count;

    // Colour: SH DC, or 8/16-bit RGB as some exporters write.
    let dc: [Vec<f32>; 3] = if v.has("f_dc_0") {
        [col("f_dc_0")?, col("f_dc_1")?, col("f_dc_2")?].map(|c| c.iter().map(|&v| v as f32).collect())
    } else if v.has("red") {
        let scale = match v.decl.properties.iter().find(|p| p.name == "red").map(|p| p.kind) {
            Some(crate::ply::PropertyKind::Scalar(ScalarType::U16)) => 65535.0,
            Some(crate::ply::PropertyKind::Scalar(ScalarType::F32 | ScalarType::F64)) => 1.0,
            _ => 255.0,
        };
        [col("red")?, col("green")?, col("blue")?].map(|c| c.iter().map(|&v| sh::rgb_to_dc((v / scale) as f32)).collect())
    } else {
        return Err(Error::input(file, "missing required property 'f_dc_0' (or 'red') in element 'vertex': the scene has no colour"));
    };

    let n_rest = names.iter().filter(|p| p.starts_with("f_rest_")).count();
    let sh_degree = sh::degree_from_rest_count(n_rest)
        .ok_or_else(|| Error::input(file, format!("element 'vertex' has {n_rest} 'f_rest_*' properties; an SH degree 0-3 needs 0, 9, 24 or 45")))?;
    let rest: Vec<&[f64]> = (0..n_rest).map(|i| col(&format!("f_rest_{i}"))).collect::<Result<_>>()?;
    let k = sh::coeffs_for_degree(sh_degree);
    let per_ch = k - 1;
    let mut shv = Vec::with_capacity(n * k);
    for i in 0..n {
        shv.push([dc[0][i], dc[1][i], dc[2][i]]);
        // f_rest is planar per channel: all of R's coefficients, then G's, then B's.
        for c in 0..per_ch {
            shv.push([rest[c][i] as f32, rest[per_ch + c][i] as f32, rest[2 * per_ch + c][i] as f32]);
        }
    }
    Ok(RawGaussians {
        means: (0..n).map(|i| [x[i] as f32, y[i] as f32, z[i] as f32]).collect(),
        scales: (0..n).map(|i| [0, 1, 2].map(|a| activate_scale(s[a][i] as f32))).collect(),
        quats: (0..n).map(|i| [0, 1, 2, 3].map(|a| r[a][i] as f32)).collect(),
        opacities: op.iter().map(|&o| activate_opacity(o as f32)).collect(),
        sh_degree,
        sh: shv,
        field_names: ["x/y/z", "scale_*", "rot_*", "opacity", "f_dc_*/f_rest_*"],
    })
}

/// `exp` of a raw log-scale, computed in f64 and rounded once.
pub fn activate_scale(raw: f32) -> f32 {
    (raw as f64).exp() as f32
}

/// `sigmoid` of a raw opacity logit, computed in f64 and rounded once.
pub fn activate_opacity(raw: f32) -> f32 {
    (1.0 / (1.0 + (-(raw as f64)).exp())) as f32
}

/// Finds a raw f32 whose activation is exactly `value`, starting from the f64 inverse and
/// searching a few ulps around it. For values that came from a PLY (activations of f32
/// raws) such a raw always exists, so write-then-read reproduces every value bit for bit.
fn exact_raw(value: f32, inverse: impl Fn(f64) -> f64, forward: impl Fn(f32) -> f32) -> f32 {
    let r0 = inverse(value as f64) as f32;
    if !r0.is_finite() {
        return r0;
    }
    if forward(r0) == value {
        return r0;
    }
    let (mut up, mut down) = (r0, r0);
    for _ in 0..16 {
        up = up.next_up();
        down = down.next_down();
        if forward(up) == value {
            return up;
        }
        if forward(down) == value {
            return down;
        }
    }
    r0
}

/// Raw log-scale for an activated scale (0 maps to a raw whose `exp` underflows to 0).
pub fn raw_scale(s: f32) -> f32 {
    if s <= 0.0 {
        return -104.0;
    }
    exact_raw(s, f64::ln, activate_scale)
}

/// Raw logit for an activated opacity.
pub fn raw_opacity(o: f32) -> f32 {
    let o = o.clamp(0.0, 1.0);
    if o == 0.0 {
        return -104.0;
    }
    if o == 1.0 {
        return 40.0;
    }
    exact_raw(o, |v| (v / (1.0 - v)).ln(), activate_opacity)
}

/// Writes `scene` as a binary little-endian INRIA 3DGS PLY (the layout the INRIA trainer
/// writes, normals zero), readable by every 3DGS viewer.
pub fn write_inria_ply(scene: &GaussianScene, path: &Path) -> Result<()> {
    let bytes = encode_inria_ply(scene);
    crate::error::write_atomic(path, &bytes)
}

/// Encodes `scene` as INRIA PLY bytes (see [`write_inria_ply`]).
pub fn encode_inria_ply(scene: &GaussianScene) -> Vec<u8> {
    let k = scene.sh_coeffs();
    let per_ch = k - 1;
    let mut props = vec![];
    for n in ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] {
        props.push(scalar(n, ScalarType::F32));
    }
    for i in 0..3 * per_ch {
        props.push(scalar(&format!("f_rest_{i}"), ScalarType::F32));
    }
    for n in ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"] {
        props.push(scalar(n, ScalarType::F32));
    }
    let decl = ElementDecl { name: "vertex".into(), count: scene.len(), properties: props };
    let mut out = Vec::with_capacity(256 + scene.len() * decl.properties.len() * 4);
    crate::ply::write_header(&mut out, &["written by anygs2mesh"], &[decl]);
    let mut put = |v: f32| out.extend_from_slice(&v.to_le_bytes());
    for i in 0..scene.len() {
        let m = scene.means[i];
        for v in [m.x, m.y, m.z, 0.0, 0.0, 0.0] {
            put(v);
        }
        let c = scene.sh_of(i);
        for ch in 0..3 {
            put(c[0][ch]);
        }
        for ch in 0..3 {
            for j in 0..per_ch {
                put(c[1 + j][ch]);
            }
        }
        put(raw_opacity(scene.opacities[i]));
        let s = scene.scales[i];
        for v in [s.x, s.y, s.z] {
            put(raw_scale(v));
        }
        let q = scene.rotations[i];
        for v in [q.w, q.x, q.y, q.z] {
            put(v);
        }
    }
    out
}
