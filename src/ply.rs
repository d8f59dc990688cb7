//! A general PLY (Polygon File Format) reader and writer helpers.
//!
//! Supports `ascii`, `binary_little_endian` and `binary_big_endian`, all scalar types
//! (`char/int8 … double/float64`) and list properties, any property order. Scalars are
//! decoded into `f64` columns (exact for every PLY scalar type), lists into flat `u32`
//! index buffers with row offsets. Errors name the file, element, row, property and byte
//! offset.

use crate::error::{Error, Result};
use std::path::Path;

/// The encoding of the PLY body.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyFormat {
    Ascii,
    BinaryLittleEndian,
    BinaryBigEndian,
}

/// A PLY scalar type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScalarType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl ScalarType {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }

    /// Size in bytes.
    pub fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }

    /// The PLY header name.
    pub fn name(self) -> &'static str {
        match self {
            Self::I8 => "char",
            Self::U8 => "uchar",
            Self::I16 => "short",
            Self::U16 => "ushort",
            Self::I32 => "int",
            Self::U32 => "uint",
            Self::F32 => "float",
            Self::F64 => "double",
        }
    }

    #[inline]
    fn decode(self, b: &[u8], big_endian: bool) -> f64 {
        macro_rules! rd {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                (if big_endian { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) }) as f64
            }};
        }
        match self {
            Self::I8 => b[0] as i8 as f64,
            Self::U8 => b[0] as f64,
            Self::I16 => rd!(i16, 2),
            Self::U16 => rd!(u16, 2),
            Self::I32 => rd!(i32, 4),
            Self::U32 => rd!(u32, 4),
            Self::F32 => rd!(f32, 4),
            Self::F64 => rd!(f64, 8),
        }
    }
}

/// A property's type: a scalar, or a list with a count type and an item type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PropertyKind {
    Scalar(ScalarType),
    List { count: ScalarType, item: ScalarType },
}

/// One property declaration of an element.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PropertyDecl {
    pub name: String,
    pub kind: PropertyKind,
}

/// One element declaration (`element vertex 1000`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ElementDecl {
    pub name: String,
    pub count: usize,
    pub properties: Vec<PropertyDecl>,
}

impl ElementDecl {
    /// Row size in bytes if every property is a scalar.
    pub fn fixed_row_size(&self) -> Option<usize> {
        self.properties
            .iter()
            .map(|p| match p.kind {
                PropertyKind::Scalar(t) => Some(t.size()),
                PropertyKind::List { .. } => None,
            })
            .sum()
    }
}

/// A parsed PLY header.
#[derive(Debug, Clone)]
pub struct PlyHeader {
    pub format: PlyFormat,
    pub elements: Vec<ElementDecl>,
    pub comments: Vec<String>,
    /// Byte length of the header including the `end_header` line terminator.
    pub body_offset: usize,
}

/// A decoded property column.
#[derive(Debug, Clone)]
pub enum Column {
    /// One value per row.
    Scalar(Vec<f64>),
    /// Row `i` holds `items[offsets[i]..offsets[i + 1]]`.
    List { offsets: Vec<usize>, items: Vec<u32> },
}

/// A decoded element: its declaration and one column per property.
#[derive(Debug, Clone)]
pub struct ElementData {
    pub decl: ElementDecl,
    pub columns: Vec<Column>,
}

impl ElementData {
    /// The scalar column named `name`, if any.
    pub fn scalar(&self, name: &str) -> Option<&[f64]> {
        let i = self.decl.properties.iter().position(|p| p.name == name)?;
        match &self.columns[i] {
            Column::Scalar(v) => Some(v),
            Column::List { .. } => None,
        }
    }

    /// The list column named `name`, if any.
    pub fn list(&self, name: &str) -> Option<(&[usize], &[u32])> {
        let i = self.decl.properties.iter().position(|p| p.name == name)?;
        match &self.columns[i] {
            Column::List { offsets, items } => Some((offsets, items)),
            Column::Scalar(_) => None,
        }
    }

    /// Whether a property named `name` exists.
    pub fn has(&self, name: &str) -> bool {
        self.decl.properties.iter().any(|p| p.name == name)
    }
}

/// A fully decoded PLY file.
#[derive(Debug, Clone)]
pub struct PlyData {
    pub header: PlyHeader,
    pub elements: Vec<ElementData>,
}

impl PlyData {
    /// The element named `name`, if any.
    pub fn element(&self, name: &str) -> Option<&ElementData> {
        self.elements.iter().find(|e| e.decl.name == name)
    }
}

/// Largest element count accepted (guards against absurd headers before allocating).
const MAX_ROWS: usize = 1 << 31;

/// Parses the header of `bytes` (the whole file). `file` names the file in errors.
pub fn parse_header(file: &Path, bytes: &[u8]) -> Result<PlyHeader> {
    let err = |m: String| Error::input(file, m);
    if !bytes.starts_with(b"ply") {
        return Err(err("not a PLY file: it does not start with the magic 'ply'".into()));
    }
    // Find "end_header" followed by \n or \r\n.
    let needle = b"end_header";
    let pos = bytes
        .windows(needle.len())
        .take(1 << 20)
        .position(|w| w == needle)
        .ok_or_else(|| err("PLY header has no 'end_header' line within the first MiB".into()))?;
    let mut body = pos + needle.len();
    if bytes.get(body) == Some(&b'\r') {
        body += 1;
    }
    if bytes.get(body) == Some(&b'\n') {
        body += 1;
    } else {
        return Err(err(format!("'end_header' at byte {pos} is not followed by a newline")));
    }
    let text = std::str::from_utf8(&bytes[..pos]).map_err(|e| err(format!("PLY header is not UTF-8 (byte {})", e.valid_up_to())))?;
    let mut format = None;
    let mut elements: Vec<ElementDecl> = Vec::new();
    let mut comments = Vec::new();
    for (lineno, line) in text.lines().enumerate().skip(1) {
        let line = line.trim();
        let mut tok = line.split_whitespace();
        let at = |m: &str| err(format!("header line {}: {m}: '{line}'", lineno + 1));
        match tok.next() {
            None => {}
            Some("comment") | Some("obj_info") => comments.push(line.split_once(' ').map(|x| x.1).unwrap_or("").to_string()),
            Some("format") => {
                format = Some(match tok.next() {
                    Some("ascii") => PlyFormat::Ascii,
                    Some("binary_little_endian") => PlyFormat::BinaryLittleEndian,
                    Some("binary_big_endian") => PlyFormat::BinaryBigEndian,
                    _ => return Err(at("unknown format")),
                });
                match tok.next() {
                    Some("1.0") | Some("1") => {}
                    _ => return Err(at("unsupported PLY version (expected 1.0)")),
                }
            }
            Some("element") => {
                let name = tok.next().ok_or_else(|| at("element without a name"))?;
                let count: usize = tok.next().and_then(|c| c.parse().ok()).ok_or_else(|| at("element count is not a non-negative integer"))?;
                if count > MAX_ROWS {
                    return Err(at("element count is implausibly large"));
                }
                if elements.iter().any(|e| e.name == name) {
                    return Err(at(&format!("element '{name}' is declared twice")));
                }
                elements.push(ElementDecl { name: name.into(), count, properties: vec![] });
            }
            Some("property") => {
                let el = elements.last_mut().ok_or_else(|| at("property before any element"))?;
                let t = tok.next().ok_or_else(|| at("property without a type"))?;
                let kind = if t == "list" {
                    let c = tok.next().and_then(ScalarType::parse);
                    let i = tok.next().and_then(ScalarType::parse);
                    match (c, i) {
                        (Some(count), Some(item)) => PropertyKind::List { count, item },
                        _ => return Err(at("list property with unknown types")),
                    }
                } else {
                    PropertyKind::Scalar(ScalarType::parse(t).ok_or_else(|| at("unknown property type"))?)
                };
                let name = tok.next().ok_or_else(|| at("property without a name"))?;
                if el.properties.iter().any(|p| p.name == name) {
                    return Err(at(&format!("property '{name}' is declared twice in element '{}'", el.name)));
                }
                el.properties.push(PropertyDecl { name: name.into(), kind });
            }
            Some(other) => return Err(at(&format!("unknown header keyword '{other}'"))),
        }
    }
    let format = format.ok_or_else(|| err("PLY header has no 'format' line".into()))?;
    Ok(PlyHeader { format, elements, comments, body_offset: body })
}

/// Reads and decodes the PLY file at `path`.
pub fn read_ply(path: &Path) -> Result<PlyData> {
    let bytes = crate::error::read_file(path)?;
    decode_ply(path, &bytes)
}

/// Decodes a whole PLY file held in memory; `file` names it in errors.
pub fn decode_ply(file: &Path, bytes: &[u8]) -> Result<PlyData> {
    let header = parse_header(file, bytes)?;
    let body = &bytes[header.body_offset..];
    let elements = match header.format {
        PlyFormat::Ascii => decode_ascii(file, &header, body)?,
        PlyFormat::BinaryLittleEndian => decode_binary(file, &header, body, false)?,
        PlyFormat::BinaryBigEndian => decode_binary(file, &header, body, true)?,
    };
    Ok(PlyData { header, elements })
}

/// Empty columns for `decl`, with room reserved for at most `max_rows` rows: a header's
/// row count is not trusted for allocation before the body is known to hold that many
/// (every row takes at least one byte, so the body's length bounds them).
fn empty_columns(decl: &ElementDecl, max_rows: usize) -> Vec<Column> {
    let rows = decl.count.min(max_rows);
    decl.properties
        .iter()
        .map(|p| match p.kind {
            PropertyKind::Scalar(_) => Column::Scalar(Vec::with_capacity(rows)),
            PropertyKind::List { .. } => Column::List { offsets: vec![0], items: Vec::new() },
        })
        .collect()
}

fn decode_binary(file: &Path, header: &PlyHeader, body: &[u8], be: bool) -> Result<Vec<ElementData>> {
    let mut at = 0usize; // offset into body
    let base = header.body_offset;
    let mut out = Vec::with_capacity(header.elements.len());
    for decl in &header.elements {
        let mut columns = empty_columns(decl, body.len().saturating_sub(at));
        if let Some(row) = decl.fixed_row_size() {
            let need = row.checked_mul(decl.count).ok_or_else(|| Error::input(file, "element size overflows"))?;
            let have = body.len().saturating_sub(at);
            if have < need {
                return Err(Error::input(
                    file,
                    format!(
                        "truncated data in element '{}': expected {} bytes ({} rows x {} bytes) at byte offset {}, \
                         but only {} bytes remain (file is {} bytes; {} complete rows)",
                        decl.name,
                        need,
                        decl.count,
                        row,
                        base + at,
                        have,
                        base + body.len(),
                        have / row.max(1)
                    ),
                ));
            }
            let data = &body[at..at + need];
            let mut off = 0;
            for (pi, p) in decl.properties.iter().enumerate() {
                let PropertyKind::Scalar(t) = p.kind else { unreachable!() };
                let Column::Scalar(col) = &mut columns[pi] else { unreachable!() };
                let sz = t.size();
                col.extend((0..decl.count).map(|r| t.decode(&data[r * row + off..r * row + off + sz], be)));
                off += sz;
            }
            at += need;
        } else {
            for r in 0..decl.count {
                for (pi, p) in decl.properties.iter().enumerate() {
                    let trunc = |at: usize, need: usize| {
                        Error::input(
                            file,
                            format!(
                                "truncated data in element '{}' row {r} property '{}': need {need} bytes at byte offset {}, file ends at {}",
                                decl.name,
                                p.name,
                                base + at,
                                base + body.len()
                            ),
                        )
                    };
                    match (p.kind, &mut columns[pi]) {
                        (PropertyKind::Scalar(t), Column::Scalar(col)) => {
                            let b = body.get(at..at + t.size()).ok_or_else(|| trunc(at, t.size()))?;
                            col.push(t.decode(b, be));
                            at += t.size();
                        }
                        (PropertyKind::List { count, item }, Column::List { offsets, items }) => {
                            let b = body.get(at..at + count.size()).ok_or_else(|| trunc(at, count.size()))?;
                            let n = count.decode(b, be);
                            if !(0.0..=1e6).contains(&n) || n.fract() != 0.0 {
                                return Err(Error::input(
                                    file,
                                    format!("element '{}' row {r} property '{}': invalid list length {n} at byte offset {}", decl.name, p.name, base + at),
                                ));
                            }
                            at += count.size();
                            let n = n as usize;
                            let need = n * item.size();
                            let b = body.get(at..at + need).ok_or_else(|| trunc(at, need))?;
                            for k in 0..n {
                                let v = item.decode(&b[k * item.size()..], be);
                                items.push(list_index(file, decl, p, r, v)?);
                            }
                            offsets.push(items.len());
                            at += need;
                        }
                        _ => unreachable!(),
                    }
                }
            }
        }
        out.push(ElementData { decl: decl.clone(), columns });
    }
    Ok(out)
}

fn list_index(file: &Path, decl: &ElementDecl, p: &PropertyDecl, row: usize, v: f64) -> Result<u32> {
    if v < 0.0 || v > u32::MAX as f64 || v.fract() != 0.0 {
        return Err(Error::input(file, format!("element '{}' row {row} property '{}': list item {v} is not a valid index", decl.name, p.name)));
    }
    Ok(v as u32)
}

fn decode_ascii(file: &Path, header: &PlyHeader, body: &[u8]) -> Result<Vec<ElementData>> {
    let text = std::str::from_utf8(body)
        .map_err(|e| Error::input(file, format!("ASCII PLY body is not UTF-8 at byte offset {}", header.body_offset + e.valid_up_to())))?;
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let mut out = Vec::new();
    for decl in &header.elements {
        let mut columns = empty_columns(decl, body.len() / 2 + 1);
        for r in 0..decl.count {
            let (ln, line) = lines
                .next()
                .ok_or_else(|| Error::input(file, format!("truncated ASCII data: element '{}' declares {} rows, only {r} present", decl.name, decl.count)))?;
            let mut tok = line.split_whitespace();
            let bad = |what: &str| Error::input(file, format!("ASCII body line {} (element '{}' row {r}): {what}", ln + 1, decl.name));
            for (pi, p) in decl.properties.iter().enumerate() {
                let mut next = |name: &str| -> Result<f64> {
                    let t = tok.next().ok_or_else(|| bad(&format!("missing value for property '{name}'")))?;
                    t.parse::<f64>().map_err(|_| bad(&format!("property '{name}': '{t}' is not a number")))
                };
                match &mut columns[pi] {
                    Column::Scalar(col) => col.push(next(&p.name)?),
                    Column::List { offsets, items } => {
                        let n = next(&p.name)?;
                        if !(0.0..=1e6).contains(&n) || n.fract() != 0.0 {
                            return Err(bad(&format!("property '{}': invalid list length {n}", p.name)));
                        }
                        for _ in 0..n as usize {
                            let v = next(&p.name)?;
                            items.push(list_index(file, decl, p, r, v)?);
                        }
                        offsets.push(items.len());
                    }
                }
            }
        }
        out.push(ElementData { decl: decl.clone(), columns });
    }
    Ok(out)
}

/// Writes a binary little-endian PLY header for `elements` (declarations only).
pub fn write_header(out: &mut Vec<u8>, comments: &[&str], elements: &[ElementDecl]) {
    use std::fmt::Write as _;
    let mut s = String::from("ply\nformat binary_little_endian 1.0\n");
    for c in comments {
        let _ = writeln!(s, "comment {c}");
    }
    for e in elements {
        let _ = writeln!(s, "element {} {}", e.name, e.count);
        for p in &e.properties {
            match p.kind {
                PropertyKind::Scalar(t) => {
                    let _ = writeln!(s, "property {} {}", t.name(), p.name);
                }
                PropertyKind::List { count, item } => {
                    let _ = writeln!(s, "property list {} {} {}", count.name(), item.name(), p.name);
                }
            }
        }
    }
    s.push_str("end_header\n");
    out.extend_from_slice(s.as_bytes());
}

/// Shorthand for a scalar property declaration.
pub fn scalar(name: &str, t: ScalarType) -> PropertyDecl {
    PropertyDecl { name: name.to_string(), kind: PropertyKind::Scalar(t) }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("test.ply")
    }

    #[test]
    fn ascii_with_lists() {
        let src = b"ply\nformat ascii 1.0\ncomment hi\nelement vertex 3\nproperty float y\nproperty float x\n\
element face 1\nproperty list uchar int vertex_indices\nend_header\n1 2\n3 4\n5 6\n3 0 1 2\n";
        let d = decode_ply(p(), src).unwrap();
        let v = d.element("vertex").unwrap();
        assert_eq!(v.scalar("x").unwrap(), &[2.0, 4.0, 6.0]);
        let (off, items) = d.element("face").unwrap().list("vertex_indices").unwrap();
        assert_eq!(off, &[0, 3]);
        assert_eq!(items, &[0, 1, 2]);
    }

    #[test]
    fn big_endian_matches_little_endian() {
        let mut le = b"ply\nformat binary_little_endian 1.0\nelement v 2\nproperty float a\nproperty short b\nend_header\n".to_vec();
        let mut be = b"ply\nformat binary_big_endian 1.0\nelement v 2\nproperty float a\nproperty short b\nend_header\n".to_vec();
        for (a, b) in [(1.5f32, -3i16), (-2.25, 7)] {
            le.extend(a.to_le_bytes());
            le.extend(b.to_le_bytes());
            be.extend(a.to_be_bytes());
            be.extend(b.to_be_bytes());
        }
        let l = decode_ply(p(), &le).unwrap();
        let b = decode_ply(p(), &be).unwrap();
        assert_eq!(l.elements[0].scalar("a"), b.elements[0].scalar("a"));
        assert_eq!(b.elements[0].scalar("b").unwrap(), &[-3.0, 7.0]);
    }

    #[test]
    fn truncation_reports_expected_and_actual_bytes() {
        let mut f = b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nend_header\n".to_vec();
        f.extend([0u8; 10]);
        let e = decode_ply(p(), &f).unwrap_err().to_string();
        assert!(e.contains("expected 16 bytes"), "{e}");
        assert!(e.contains("only 10 bytes remain"), "{e}");
        assert!(e.contains("'vertex'"), "{e}");
    }

    #[test]
    fn bad_headers_are_errors() {
        for src in [
            &b"plx\n"[..],
            b"ply\nformat ascii 1.0\nelement v 1\nproperty quux a\nend_header\n",
            b"ply\nformat ascii 2.0\nend_header\n",
            b"ply\nformat ascii 1.0\nelement v 1\nproperty float a\n",
            b"ply\nproperty float a\nend_header\n",
        ] {
            assert!(decode_ply(p(), src).is_err());
        }
    }

    #[test]
    fn duplicates_and_absurd_counts_fail_before_allocating() {
        let e = decode_ply(p(), b"ply\nformat ascii 1.0\nelement v 1\nproperty float a\nproperty float a\nend_header\n1 2\n").unwrap_err().to_string();
        assert!(e.contains("'a' is declared twice") && e.contains("header line 5"), "{e}");
        let e = decode_ply(p(), b"ply\nformat ascii 1.0\nelement v 1\nproperty float a\nelement v 1\nproperty float b\nend_header\n1\n2\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("element 'v' is declared twice"), "{e}");
        // A 2^31 - 1 row header on a tiny file: a truncation error, not a 17 GiB reservation.
        let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 2147483647\n".to_vec();
        for n in ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"] {
            b.extend(format!("property float {n}\n").bytes());
        }
        b.extend(b"end_header\n");
        b.extend([0u8; 64]);
        let e = decode_ply(p(), &b).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
        let mut a = b"ply\nformat ascii 1.0\nelement vertex 2147483647\nproperty float x\nend_header\n".to_vec();
        a.extend(b"1\n2\n");
        assert!(decode_ply(p(), &a).unwrap_err().to_string().contains("truncated"));
    }
}
