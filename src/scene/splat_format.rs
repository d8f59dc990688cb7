//! antimatter15 `.splat`: 32 bytes per Gaussian, little endian: position f32x3, linear
//! scale f32x3, RGBA u8x4 (alpha = opacity), quaternion u8x4 as `(w, x, y, z) * 128 + 128`.

use super::{RawGaussians, sh};
use crate::error::{Error, Result};
use std::path::Path;

const RECORD: usize = 32;

pub(super) fn decode(file: &Path, bytes: &[u8]) -> Result<RawGaussians> {
    if !bytes.len().is_multiple_of(RECORD) {
        let n = bytes.len() / RECORD;
        return Err(Error::input(
            file,
            format!(
                "truncated .splat: {} bytes is not a multiple of the {RECORD}-byte record; \
                 the partial record {n} starts at byte offset {} ({} of {RECORD} bytes present)",
                bytes.len(),
                n * RECORD,
                bytes.len() - n * RECORD
            ),
        ));
    }
    let n = bytes.len() / RECORD;
    let f = |b: &[u8], i: usize| f32::from_le_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]]);
    let mut raw = RawGaussians {
        means: Vec::with_capacity(n),
        scales: Vec::with_capacity(n),
        quats: Vec::with_capacity(n),
        opacities: Vec::with_capacity(n),
        sh_degree: 0,
        sh: Vec::with_capacity(n),
        field_names: ["position", "scale", "rotation", "alpha", "rgb"],
    };
    for rec in bytes.chunks_exact(RECORD) {
        raw.means.push([f(rec, 0), f(rec, 1), f(rec, 2)]);
        raw.scales.push([f(rec, 3), f(rec, 4), f(rec, 5)]);
        let c = &rec[24..28];
        raw.sh.push([0, 1, 2].map(|i| sh::rgb_to_dc(c[i] as f32 / 255.0)));
        raw.opacities.push(c[3] as f32 / 255.0);
        let q = &rec[28..32];
        raw.quats.push([0, 1, 2, 3].map(|i| (q[i] as f32 - 128.0) / 128.0));
    }
    Ok(raw)
}
