//! A minimal protobuf implementation for the project's MCAP messages: wire-format
//! encoding and decoding, and the `FileDescriptorSet`s that MCAP embeds as schemas so that
//! any MCAP tool (Foxglove, `mcap` CLI, Python `mcap-protobuf-support`) decodes the
//! recordings without our code. The message definitions live in [`schema`] and mirror the
//! `.proto` files in `schemas/` (a test keeps them in sync).

/// Protobuf wire types.
const VARINT: u8 = 0;
const FIXED64: u8 = 1;
const LEN: u8 = 2;
const FIXED32: u8 = 5;

/// Appends protobuf fields to a buffer.
#[derive(Default, Clone, Debug)]
pub struct Encoder {
    pub buf: Vec<u8>,
}

impl Encoder {
    pub fn new() -> Self {
        Self::default()
    }

    fn varint(&mut self, mut v: u64) {
        while v >= 0x80 {
            self.buf.push((v as u8) | 0x80);
            v >>= 7;
        }
        self.buf.push(v as u8);
    }

    fn key(&mut self, field: u32, wire: u8) {
        self.varint(((field as u64) << 3) | wire as u64);
    }

    /// `uint32`/`uint64`/`int64`/`bool`/enum (non-negative) field.
    pub fn uint(&mut self, field: u32, v: u64) -> &mut Self {
        self.key(field, VARINT);
        self.varint(v);
        self
    }

    /// `int32`/`int64` field (two's complement varint).
    pub fn int(&mut self, field: u32, v: i64) -> &mut Self {
        self.key(field, VARINT);
        self.varint(v as u64);
        self
    }

    pub fn fixed32(&mut self, field: u32, v: u32) -> &mut Self {
        self.key(field, FIXED32);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    pub fn double(&mut self, field: u32, v: f64) -> &mut Self {
        self.key(field, FIXED64);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    pub fn bytes(&mut self, field: u32, b: &[u8]) -> &mut Self {
        self.key(field, LEN);
        self.varint(b.len() as u64);
        self.buf.extend_from_slice(b);
        self
    }

    pub fn string(&mut self, field: u32, s: &str) -> &mut Self {
        self.bytes(field, s.as_bytes())
    }

    /// An embedded message field.
    pub fn message(&mut self, field: u32, m: &Encoder) -> &mut Self {
        self.bytes(field, &m.buf)
    }

    /// A packed `repeated double` field.
    pub fn packed_doubles(&mut self, field: u32, v: &[f64]) -> &mut Self {
        let b: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.bytes(field, &b)
    }

    /// A packed `repeated float` field.
    pub fn packed_floats(&mut self, field: u32, v: &[f32]) -> &mut Self {
        let b: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.bytes(field, &b)
    }

    /// A packed `repeated fixed32` field.
    pub fn packed_fixed32(&mut self, field: u32, v: &[u32]) -> &mut Self {
        let b: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.bytes(field, &b)
    }
}

/// A decoded field value (wire level).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value<'a> {
    Varint(u64),
    Fixed64(u64),
    Bytes(&'a [u8]),
    Fixed32(u32),
}

impl<'a> Value<'a> {
    pub fn as_u64(&self) -> Option<u64> {
        match *self {
            Value::Varint(v) | Value::Fixed64(v) => Some(v),
            Value::Fixed32(v) => Some(v as u64),
            Value::Bytes(_) => None,
        }
    }
    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::Fixed64(v) => Some(f64::from_bits(v)),
            Value::Fixed32(v) => Some(f32::from_bits(v) as f64),
            _ => None,
        }
    }
    pub fn as_bytes(&self) -> Option<&'a [u8]> {
        match *self {
            Value::Bytes(b) => Some(b),
            _ => None,
        }
    }
}

/// Iterates over the fields of one message. Errors name the byte offset.
pub struct Decoder<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Decoder<'a> {
    pub fn new(buf: &'a [u8]) -> Self {
        Decoder { buf, pos: 0 }
    }

    fn varint(&mut self) -> Result<u64, String> {
        let start = self.pos;
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = *self.buf.get(self.pos).ok_or_else(|| format!("truncated varint at byte {start}"))?;
            self.pos += 1;
            v |= ((b & 0x7f) as u64) << shift;
            if b < 0x80 {
                return Ok(v);
            }
        }
        Err(format!("varint longer than 10 bytes at byte {start}"))
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let s = self
            .buf
            .get(self.pos..self.pos.saturating_add(n))
            .ok_or_else(|| format!("truncated field: need {n} bytes at byte {}, message has {}", self.pos, self.buf.len()))?;
        self.pos += n;
        Ok(s)
    }

    /// The next `(field number, value)`, or `None` at the end.
    pub fn next_field(&mut self) -> Result<Option<(u32, Value<'a>)>, String> {
        if self.pos >= self.buf.len() {
            return Ok(None);
        }
        let at = self.pos;
        let key = self.varint()?;
        let field = (key >> 3) as u32;
        let v = match (key & 7) as u8 {
            VARINT => Value::Varint(self.varint()?),
            FIXED64 => Value::Fixed64(u64::from_le_bytes(self.take(8)?.try_into().unwrap())),
            LEN => {
                let n = self.varint()? as usize;
                Value::Bytes(self.take(n)?)
            }
            FIXED32 => Value::Fixed32(u32::from_le_bytes(self.take(4)?.try_into().unwrap())),
            w => return Err(format!("unsupported wire type {w} for field {field} at byte {at}")),
        };
        Ok(Some((field, v)))
    }
}

/// Decodes a packed repeated double field (or a single unpacked element).
pub fn doubles(v: &Value) -> Vec<f64> {
    match v {
        Value::Bytes(b) => b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect(),
        other => other.as_f64().into_iter().collect(),
    }
}

/// Decodes a packed repeated float field (or a single unpacked element).
pub fn floats(v: &Value) -> Vec<f32> {
    match v {
        Value::Bytes(b) => b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect(),
        Value::Fixed32(x) => vec![f32::from_bits(*x)],
        _ => vec![],
    }
}

/// Protobuf field types used by the schemas.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldType {
    Double,
    Float,
    Int64,
    Uint64,
    Int32,
    Uint32,
    Fixed32,
    Bool,
    String,
    Bytes,
    /// A message type, fully qualified (`.foxglove.Vector3`).
    Message(&'static str),
}

impl FieldType {
    fn code(self) -> u64 {
        match self {
            FieldType::Double => 1,
            FieldType::Float => 2,
            FieldType::Int64 => 3,
            FieldType::Uint64 => 4,
            FieldType::Int32 => 5,
            FieldType::Fixed32 => 7,
            FieldType::Bool => 8,
            FieldType::String => 9,
            FieldType::Message(_) => 11,
            FieldType::Bytes => 12,
            FieldType::Uint32 => 13,
        }
    }
}

/// One field of a message definition.
#[derive(Debug, Clone, Copy)]
pub struct FieldDef {
    pub name: &'static str,
    pub number: u32,
    pub ty: FieldType,
    pub repeated: bool,
}

/// A message definition.
#[derive(Debug, Clone)]
pub struct MessageDef {
    pub name: &'static str,
    pub fields: Vec<FieldDef>,
}

/// A `.proto` file: path, package, imports, messages.
#[derive(Debug, Clone)]
pub struct FileDef {
    pub path: &'static str,
    pub package: &'static str,
    pub imports: Vec<&'static str>,
    pub messages: Vec<MessageDef>,
}

fn encode_file(f: &FileDef) -> Encoder {
    let mut e = Encoder::new();
    e.string(1, f.path).string(2, f.package);
    for d in &f.imports {
        e.string(3, d);
    }
    for m in &f.messages {
        let mut me = Encoder::new();
        me.string(1, m.name);
        for fd in &m.fields {
            let mut fe = Encoder::new();
            fe.string(1, fd.name).int(3, fd.number as i64).uint(4, if fd.repeated { 3 } else { 1 }).uint(5, fd.ty.code());
            if let FieldType::Message(t) = fd.ty {
                fe.string(6, t);
            }
            fe.string(10, fd.name);
            me.message(2, &fe);
        }
        e.message(4, &me);
    }
    e.string(12, "proto3");
    e
}

/// A serialized `google.protobuf.FileDescriptorSet` of `files` (dependencies first).
pub fn file_descriptor_set(files: &[&FileDef]) -> Vec<u8> {
    let mut set = Encoder::new();
    for f in files {
        set.message(1, &encode_file(f));
    }
    set.buf
}

/// The message and file definitions: parsed from the `.proto` files in `schemas/` (built
/// into the binary), the one source of truth for both the files users read and the
/// descriptors embedded in every recording.
pub mod schema {
    use super::{FieldDef, FieldType, FileDef, MessageDef};
    use std::sync::OnceLock;

    /// Every schema file, each after its dependencies.
    const FILES: &[(&str, &str)] = &[
        ("google/protobuf/timestamp.proto", include_str!("../../schemas/google/protobuf/timestamp.proto")),
        ("foxglove/Vector3.proto", include_str!("../../schemas/foxglove/Vector3.proto")),
        ("foxglove/Quaternion.proto", include_str!("../../schemas/foxglove/Quaternion.proto")),
        ("foxglove/Point3.proto", include_str!("../../schemas/foxglove/Point3.proto")),
        ("foxglove/Color.proto", include_str!("../../schemas/foxglove/Color.proto")),
        ("foxglove/Pose.proto", include_str!("../../schemas/foxglove/Pose.proto")),
        ("foxglove/RawImage.proto", include_str!("../../schemas/foxglove/RawImage.proto")),
        ("foxglove/CameraCalibration.proto", include_str!("../../schemas/foxglove/CameraCalibration.proto")),
        ("foxglove/FrameTransform.proto", include_str!("../../schemas/foxglove/FrameTransform.proto")),
        ("foxglove/TriangleListPrimitive.proto", include_str!("../../schemas/foxglove/TriangleListPrimitive.proto")),
        ("foxglove/SceneEntity.proto", include_str!("../../schemas/foxglove/SceneEntity.proto")),
        ("foxglove/SceneEntityDeletion.proto", include_str!("../../schemas/foxglove/SceneEntityDeletion.proto")),
        ("foxglove/SceneUpdate.proto", include_str!("../../schemas/foxglove/SceneUpdate.proto")),
        ("anygs2mesh/GaussianScene.proto", include_str!("../../schemas/anygs2mesh/GaussianScene.proto")),
        ("anygs2mesh/ViewInfo.proto", include_str!("../../schemas/anygs2mesh/ViewInfo.proto")),
    ];

    fn scalar(t: &str) -> Option<FieldType> {
        Some(match t {
            "double" => FieldType::Double,
            "float" => FieldType::Float,
            "int64" => FieldType::Int64,
            "uint64" => FieldType::Uint64,
            "int32" => FieldType::Int32,
            "uint32" => FieldType::Uint32,
            "fixed32" => FieldType::Fixed32,
            "bool" => FieldType::Bool,
            "string" => FieldType::String,
            "bytes" => FieldType::Bytes,
            _ => return None,
        })
    }

    /// Parses the proto3 subset the schemas use: `syntax`, `package`, `import`, top-level
    /// messages of (optionally `repeated`) scalar or message-typed fields, `//` comments.
    /// Message types without a package are the file's own package.
    pub fn parse(path: &'static str, text: &'static str) -> Result<FileDef, String> {
        let mut package = "";
        let mut imports = vec![];
        let mut messages: Vec<MessageDef> = vec![];
        let mut open: Option<MessageDef> = None;
        for (n, raw) in text.lines().enumerate() {
            let line = raw.split("//").next().unwrap_or("").trim();
            let at = || format!("{path}:{}: '{}'", n + 1, raw.trim());
            if line.is_empty() || line.starts_with("syntax ") {
                continue;
            }
            if let Some(p) = line.strip_prefix("package ") {
                package = p.trim_end_matches(';').trim();
            } else if let Some(i) = line.strip_prefix("import ") {
                imports.push(i.trim_end_matches(';').trim().trim_matches('"'));
            } else if let Some(m) = line.strip_prefix("message ") {
                if open.is_some() {
                    return Err(format!("{}: nested messages are not supported", at()));
                }
                let name = m.trim_end_matches('{').trim();
                open = Some(MessageDef { name, fields: vec![] });
            } else if line == "}" {
                messages.push(open.take().ok_or_else(|| format!("{}: '}}' outside a message", at()))?);
            } else {
                let m = open.as_mut().ok_or_else(|| format!("{}: a field outside a message", at()))?;
                let (decl, number) = line.trim_end_matches(';').split_once('=').ok_or_else(|| format!("{}: expected 'type name = number;'", at()))?;
                let number: u32 = number.trim().parse().map_err(|_| format!("{}: field number", at()))?;
                let words: Vec<&'static str> = decl.split_whitespace().collect();
                let (repeated, ty, name) = match words.as_slice() {
                    ["repeated", t, n] => (true, *t, *n),
                    [t, n] => (false, *t, *n),
                    _ => return Err(format!("{}: expected '[repeated] type name = number;'", at())),
                };
                let ty = match scalar(ty) {
                    Some(t) => t,
                    None => {
                        let full = if ty.contains('.') { format!(".{ty}") } else { format!(".{package}.{ty}") };
                        FieldType::Message(Box::leak(full.into_boxed_str()))
                    }
                };
                m.fields.push(FieldDef { name, number, ty, repeated });
            }
        }
        if open.is_some() {
            return Err(format!("{path}: a message is not closed"));
        }
        Ok(FileDef { path, package, imports, messages })
    }

    /// Every file, each after its dependencies (parsed once).
    pub fn all() -> Vec<FileDef> {
        static ALL: OnceLock<Vec<FileDef>> = OnceLock::new();
        ALL.get_or_init(|| FILES.iter().map(|(p, t)| parse(p, t).unwrap_or_else(|e| panic!("built-in schema: {e}"))).collect()).clone()
    }

    /// The descriptor set for the message `full_name` (e.g. `foxglove.RawImage`): its file
    /// and all transitive dependencies.
    pub fn descriptor_set_for(full_name: &str) -> Vec<u8> {
        let all = all();
        let target = all
            .iter()
            .find(|f| f.messages.iter().any(|m| format!("{}.{}", f.package, m.name) == full_name))
            .unwrap_or_else(|| panic!("no schema for {full_name}"));
        let mut need: Vec<&'static str> = vec![target.path];
        let mut i = 0;
        while i < need.len() {
            let f = all.iter().find(|f| f.path == need[i]).expect("known import");
            for d in &f.imports {
                if !need.contains(d) {
                    need.push(d);
                }
            }
            i += 1;
        }
        // Dependencies before dependants: the order of `all()`.
        let files: Vec<&FileDef> = all.iter().filter(|f| need.contains(&f.path)).collect();
        super::file_descriptor_set(&files)
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn every_schema_parses_and_resolves_its_types() {
            let all = all();
            assert_eq!(all.len(), FILES.len());
            let known: Vec<String> = all.iter().flat_map(|f| f.messages.iter().map(move |m| format!(".{}.{}", f.package, m.name))).collect();
            for f in &all {
                for d in &f.imports {
                    assert!(all.iter().position(|g| g.path == *d) < all.iter().position(|g| g.path == f.path), "{}: import {d} after it", f.path);
                }
                for m in &f.messages {
                    for fd in &m.fields {
                        if let FieldType::Message(t) = fd.ty {
                            assert!(known.iter().any(|k| k == t), "{}: {}.{} has unknown type {t}", f.path, m.name, fd.name);
                        }
                    }
                }
            }
            let su = all.iter().find(|f| f.path == "foxglove/SceneUpdate.proto").unwrap();
            let fields: Vec<(&str, u32, bool)> = su.messages[0].fields.iter().map(|f| (f.name, f.number, f.repeated)).collect();
            assert_eq!(fields, vec![("deletions", 1, true), ("entities", 2, true)]);
        }

        #[test]
        fn malformed_schemas_are_errors_with_the_line() {
            let e = parse("x.proto", "message A {\n  double = 1;\n}\n").unwrap_err();
            assert!(e.contains("x.proto:2"), "{e}");
            assert!(parse("x.proto", "message A {\n  double x = one;\n}\n").unwrap_err().contains("field number"));
            assert!(parse("x.proto", "message A {\n").unwrap_err().contains("not closed"));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_fields() {
        let mut e = Encoder::new();
        e.uint(1, 300).fixed32(2, 7).double(3, -1.5).string(4, "hé").int(5, -2);
        let mut d = Decoder::new(&e.buf);
        assert_eq!(d.next_field().unwrap(), Some((1, Value::Varint(300))));
        assert_eq!(d.next_field().unwrap(), Some((2, Value::Fixed32(7))));
        assert_eq!(d.next_field().unwrap().unwrap().1.as_f64(), Some(-1.5));
        assert_eq!(d.next_field().unwrap(), Some((4, Value::Bytes("hé".as_bytes()))));
        assert_eq!(d.next_field().unwrap().unwrap().1.as_u64().map(|v| v as i64), Some(-2));
        assert_eq!(d.next_field().unwrap(), None);
        // Truncation is an error with an offset, never a panic.
        for cut in 1..e.buf.len() {
            let mut d = Decoder::new(&e.buf[..cut]);
            let mut r = Ok(None);
            for _ in 0..10 {
                r = d.next_field();
                if !matches!(r, Ok(Some(_))) {
                    break;
                }
            }
            assert!(r.is_ok() || r.unwrap_err().contains("byte"));
        }
    }

    #[test]
    fn descriptor_sets_include_dependencies() {
        let set = schema::descriptor_set_for("foxglove.SceneUpdate");
        let text = String::from_utf8_lossy(&set);
        for f in [
            "foxglove/SceneUpdate.proto",
            "foxglove/SceneEntity.proto",
            "foxglove/TriangleListPrimitive.proto",
            "foxglove/Pose.proto",
            "google/protobuf/timestamp.proto",
        ] {
            assert!(text.contains(f), "{f}");
        }
    }
}
