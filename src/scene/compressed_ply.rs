//! SuperSplat / PlayCanvas compressed PLY: Gaussians quantised in chunks of 256 against
//! per-chunk bounds (`chunk` element), packed into four `uint`s (`vertex` element), with
//! optional 8-bit higher-order SH (`sh` element).
//!
//! Packing: position and log-scale 11-10-11 bits lerped in the chunk bounds; rotation
//! "largest component" (2 bits index + 3 x 10 bits, components in x, y, z, w order scaled
//! by `1/sqrt(2)`); colour 8-8-8-8 (RGB lerped in the chunk's colour bounds when present,
//! alpha = activated opacity); SH `(v + 0.5) / 256` mapped to `[-4, 4]`.

use super::{RawGaussians, sh};
use crate::error::{Error, Result};
use crate::ply::PlyData;
use std::path::Path;

const CHUNK: usize = 256;

fn unpack_111011(v: u32) -> [f32; 3] {
    [((v >> 21) & 0x7ff) as f32 / 2047.0, ((v >> 11) & 0x3ff) as f32 / 1023.0, (v & 0x7ff) as f32 / 2047.0]
}

fn unpack_8888(v: u32) -> [f32; 4] {
    [(v >> 24) & 0xff, (v >> 16) & 0xff, (v >> 8) & 0xff, v & 0xff].map(|c| c as f32 / 255.0)
}

/// Returns (w, x, y, z).
fn unpack_rotation(v: u32) -> [f32; 4] {
    let norm = std::f32::consts::SQRT_2;
    let a = (((v >> 20) & 0x3ff) as f32 / 1023.0 - 0.5) * norm;
    let b = (((v >> 10) & 0x3ff) as f32 / 1023.0 - 0.5) * norm;
    let c = ((v & 0x3ff) as f32 / 1023.0 - 0.5) * norm;
    let m = (1.0 - (a * a + b * b + c * c)).max(0.0).sqrt();
    let xyzw = match v >> 30 {
        0 => [m, a, b, c],
        1 => [a, m, b, c],
        2 => [a, b, m, c],
        _ => [a, b, c, m],
    };
    [xyzw[3], xyzw[0], xyzw[1], xyzw[2]]
}

fn lerp(a: f64, b: f64, t: f32) -> f32 {
    (a + (b - a) * t as f64) as f32
}

pub(super) fn decode(file: &Path, ply: &PlyData) -> Result<RawGaussians> {
    let chunk = ply.element("chunk").expect("caller checked");
    let vertex = ply.element("vertex").ok_or_else(|| Error::input(file, "compressed PLY has a 'chunk' element but no 'vertex' element"))?;
    let ccol = |name: &str| -> Result<&[f64]> {
        chunk.scalar(name).ok_or_else(|| Error::input(file, format!("compressed PLY: missing required property '{name}' in element 'chunk'")))
    };
    let vcol = |name: &str| -> Result<&[f64]> {
        vertex.scalar(name).ok_or_else(|| Error::input(file, format!("compressed PLY: missing required property '{name}' in element 'vertex'")))
    };
    let pmin = [ccol("min_x")?, ccol("min_y")?, ccol("min_z")?];
    let pmax = [ccol("max_x")?, ccol("max_y")?, ccol("max_z")?];
    let smin = [ccol("min_scale_x")?, ccol("min_scale_y")?, ccol("min_scale_z")?];
    let smax = [ccol("max_scale_x")?, ccol("max_scale_y")?, ccol("max_scale_z")?];
    let has_color_bounds = chunk.has("min_r");
    let (cmin, cmax) = if has_color_bounds {
        (Some([ccol("min_r")?, ccol("min_g")?, ccol("min_b")?]), Some([ccol("max_r")?, ccol("max_g")?, ccol("max_b")?]))
    } else {
        (None, None)
    };
    let pos = vcol("packed_position")?;
    let rot = vcol("packed_rotation")?;
    let scl = vcol("packed_scale")?;
    let col = vcol("packed_color")?;
    let n = vertex.decl.count;
    let need_chunks = n.div_ceil(CHUNK);
    if chunk.decl.count < need_chunks {
        return Err(Error::input(file, format!("compressed PLY: {n} vertices need {need_chunks} chunks of {CHUNK}, element 'chunk' has {}", chunk.decl.count)));
    }
    // Optional higher-order SH.
    let (sh_degree, sh_cols) = match ply.element("sh") {
        None => (0, vec![]),
        Some(e) => {
            if e.decl.count != n {
                return Err(Error::input(file, format!("compressed PLY: element 'sh' has {} rows, 'vertex' has {n}", e.decl.count)));
            }
            let m = e.decl.properties.len();
            let d = sh::degree_from_rest_count(m)
                .ok_or_else(|| Error::input(file, format!("compressed PLY: element 'sh' has {m} coefficients; expected 9, 24 or 45")))?;
            let cols: Vec<&[f64]> = (0..m)
                .map(|i| {
                    e.scalar(&format!("f_rest_{i}")).ok_or_else(|| Error::input(file, format!("compressed PLY: missing property 'f_rest_{i}' in element 'sh'")))
                })
                .collect::<Result<_>>()?;
            (d, cols)
        }
    };
    let k = sh::coeffs_for_degree(sh_degree);
    let per_ch = k - 1;
    let mut raw = RawGaussians {
        means: Vec::with_capacity(n),
        scales: Vec::with_capacity(n),
        quats: Vec::with_capacity(n),
        opacities: Vec::with_capacity(n),
        sh_degree,
        sh: Vec::with_capacity(n * k),
        field_names: ["packed_position", "packed_scale", "packed_rotation", "packed_color", "packed_color/sh"],
    };
    for i in 0..n {
        let c = i / CHUNK;
        let p = unpack_111011(pos[i] as u32);
        raw.means.push([0, 1, 2].map(|a| lerp(pmin[a][c], pmax[a][c], p[a])));
        let s = unpack_111011(scl[i] as u32);
        raw.scales.push([0, 1, 2].map(|a| lerp(smin[a][c], smax[a][c], s[a]).exp()));
        raw.quats.push(unpack_rotation(rot[i] as u32));
        let rgba = unpack_8888(col[i] as u32);
        let rgb = match (&cmin, &cmax) {
            (Some(lo), Some(hi)) => [0, 1, 2].map(|a| lerp(lo[a][c], hi[a][c], rgba[a])),
            _ => [rgba[0], rgba[1], rgba[2]],
        };
        raw.sh.push(rgb.map(sh::rgb_to_dc));
        raw.opacities.push(rgba[3]);
        for j in 0..per_ch {
            let q = |v: f64| ((v as f32 + 0.5) / 256.0 - 0.5) * 8.0;
            raw.sh.push([q(sh_cols[j][i]), q(sh_cols[per_ch + j][i]), q(sh_cols[2 * per_ch + j][i])]);
        }
    }
    Ok(raw)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The PlayCanvas encoder: largest component's index, the others scaled into 10 bits.
    fn pack_rotation(wxyz: [f32; 4]) -> u32 {
        let n = wxyz.iter().map(|v| v * v).sum::<f32>().sqrt();
        let mut a = [wxyz[1] / n, wxyz[2] / n, wxyz[3] / n, wxyz[0] / n]; // x, y, z, w
        let largest = (0..4).max_by(|&i, &j| a[i].abs().total_cmp(&a[j].abs())).unwrap();
        if a[largest] < 0.0 {
            a = a.map(|v| -v);
        }
        let mut r = largest as u32;
        for (i, v) in a.iter().enumerate() {
            if i != largest {
                r = (r << 10) | ((v * std::f32::consts::FRAC_1_SQRT_2 + 0.5) * 1023.0 + 0.5).clamp(0.0, 1023.0) as u32;
            }
        }
        r
    }

    #[test]
    fn rotation_round_trips_through_the_packing() {
        for q in [[1.0f32, 0.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.5], [0.1, 0.9, -0.3, 0.2], [-0.2, 0.1, 0.3, -0.9]] {
            let d = unpack_rotation(pack_rotation(q));
            let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
            let dot: f32 = q.iter().zip(d).map(|(a, b)| a / n * b).sum();
            assert!(dot.abs() > 0.999, "{q:?} -> {d:?}");
        }
    }
}
