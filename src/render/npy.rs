//! Minimal NumPy `.npy` (format 1.0) writer and reader for little-endian float32 arrays in
//! C order (what this crate writes; the reader refuses anything else by name).

use crate::error::{Error, Result};
use std::path::Path;

/// Encodes `data` with `shape` as `.npy` bytes.
pub fn encode_npy_f32(shape: &[usize], data: &[f32]) -> Vec<u8> {
    assert_eq!(shape.iter().product::<usize>(), data.len(), "npy shape does not match the data");
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_s = if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_s}, }}");
    // magic(6) + version(2) + len(2) + header + '\n' must be a multiple of 64.
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Writes a float32 `.npy` file.
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    crate::error::write_atomic(path, &encode_npy_f32(shape, data))
}

/// Reads a float32 `.npy` file: its shape and values. Errors name the file and what is
/// wrong (magic, version, header field, size) with the byte offset where it applies.
pub fn read_npy_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let b = crate::error::read_file(path)?;
    decode_npy_f32(&b).map_err(|m| Error::input(path, m))
}

/// Decodes `.npy` bytes (see [`read_npy_f32`]).
pub fn decode_npy_f32(b: &[u8]) -> std::result::Result<(Vec<usize>, Vec<f32>), String> {
    if b.len() < 10 || &b[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (no \\x93NUMPY magic at offset 0)".into());
    }
    if b[6] != 1 {
        return Err(format!("npy format version {}.{} at offset 6 (this reader reads 1.0)", b[6], b[7]));
    }
    let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
    let header = b.get(10..10 + hl).ok_or_else(|| format!("header of {hl} bytes at offset 10 runs past the end ({} bytes)", b.len()))?;
    let header = std::str::from_utf8(header).map_err(|_| "header at offset 10 is not text".to_string())?;
    let field = |key: &str| -> std::result::Result<&str, String> {
        let at = header.find(&format!("'{key}':")).ok_or_else(|| format!("header has no '{key}' field"))?;
        Ok(header[at + key.len() + 3..].trim_start())
    };
    if !field("descr")?.starts_with("'<f4'") {
        return Err(format!("header field 'descr' is not '<f4' (little-endian float32): {header}"));
    }
    if !field("fortran_order")?.starts_with("False") {
        return Err("header field 'fortran_order' is not False".into());
    }
    let shape_s = field("shape")?;
    let close = shape_s.find(')').ok_or("header field 'shape' has no closing ')'")?;
    let shape: Vec<usize> = shape_s[1..close]
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| format!("header field 'shape': '{s}' is not a size")))
        .collect::<std::result::Result<_, _>>()?;
    let count = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).ok_or("header field 'shape' overflows")?;
    let data = &b[10 + hl..];
    if Some(data.len()) != count.checked_mul(4) {
        return Err(format!("shape {shape:?} needs {} data bytes after offset {}, the file has {}", count.saturating_mul(4), 10 + hl, data.len()));
    }
    Ok((shape, data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()))
}

#[cfg(test)]
mod tests {
    #[test]
    fn reads_back_what_it_writes_and_names_damage() {
        let b = super::encode_npy_f32(&[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, -6.5]);
        let (shape, v) = super::decode_npy_f32(&b).unwrap();
        assert_eq!(shape, vec![2, 3]);
        assert_eq!(v, vec![1.0, 2.0, 3.0, 4.0, 5.0, -6.5]);
        let e = super::decode_npy_f32(&b[..b.len() - 4]).unwrap_err();
        assert!(e.contains("needs 24 data bytes"), "{e}");
        assert!(super::decode_npy_f32(b"hello world").unwrap_err().contains("magic"));
        let mut f8 = b.clone();
        let at = f8.windows(3).position(|w| w == b"<f4").unwrap();
        f8[at + 2] = b'8';
        assert!(super::decode_npy_f32(&f8).unwrap_err().contains("descr"));
    }

    #[test]
    fn header_is_aligned() {
        let b = super::encode_npy_f32(&[2, 3], &[0.0; 6]);
        let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hl) % 64, 0);
        assert_eq!(b.len(), 10 + hl + 24);
        assert!(std::str::from_utf8(&b[10..10 + hl]).unwrap().contains("'shape': (2, 3)"));
    }
}
