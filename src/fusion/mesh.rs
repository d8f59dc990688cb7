//! Triangle meshes: the welded output of the mesher, and readers/writers for binary PLY
//! (positions, normals, 8-bit colours) and OBJ (with `v x y z r g b` vertex colours).

use crate::error::{Error, Result};
use crate::ply::{ElementDecl, PropertyDecl, PropertyKind, ScalarType, scalar};
use glam::Vec3;
use std::fmt::Write as _;
use std::path::Path;

/// An indexed triangle mesh. `normals` and `colors` are empty or one per vertex.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub positions: Vec<Vec3>,
    pub normals: Vec<Vec3>,
    /// Linear RGB in `[0, 1]`.
    pub colors: Vec<[f32; 3]>,
    /// Counter-clockwise seen from outside (normals point to positive signed distance).
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    /// Area-weighted vertex normals from the triangles.
    pub fn compute_normals(&mut self) {
        let mut n = vec![Vec3::ZERO; self.positions.len()];
        for t in &self.triangles {
            let [a, b, c] = t.map(|i| self.positions[i as usize]);
            let f = (b - a).cross(c - a); // length = 2 * area
            for &i in t {
                n[i as usize] += f;
            }
        }
        self.normals = n.into_iter().map(|v| v.normalize_or_zero()).collect();
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.positions[i as usize]);
                0.5 * (b - a).cross(c - a).length() as f64
            })
            .sum()
    }

    /// Axis-aligned bounds of the vertices.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        self.positions.iter().fold((Vec3::splat(f32::MAX), Vec3::splat(f32::MIN)), |(lo, hi), p| (lo.min(*p), hi.max(*p)))
    }

    /// Applies `f` to every vertex position (normals re-computed).
    pub fn transform(&mut self, f: impl Fn(Vec3) -> Vec3) {
        for p in &mut self.positions {
            *p = f(*p);
        }
        if !self.normals.is_empty() {
            self.compute_normals();
        }
    }

    fn check_indices(&self, file: &Path) -> Result<()> {
        let n = self.positions.len() as u32;
        if let Some((i, t)) = self.triangles.iter().enumerate().find(|(_, t)| t.iter().any(|&v| v >= n)) {
            return Err(Error::input(file, format!("face {i} refers to vertex {:?}, but there are {n} vertices", t)));
        }
        if let Some(i) = self.positions.iter().position(|p| !p.is_finite()) {
            return Err(Error::input(file, format!("vertex {i} has a non-finite coordinate")));
        }
        Ok(())
    }
}

/// Writes `mesh` as binary PLY, or OBJ when the extension is `.obj`.
pub fn write_mesh(mesh: &Mesh, path: &Path) -> Result<()> {
    let bytes = match ext(path).as_str() {
        "obj" => encode_obj(mesh).into_bytes(),
        "ply" | "" => encode_ply(mesh),
        other => return Err(Error::Config(format!("cannot write meshes as .{other}; use .ply or .obj"))),
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    crate::error::write_atomic(path, &bytes)
}

fn ext(path: &Path) -> String {
    path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase()
}

fn to_u8(c: f32) -> u8 {
    (c.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Binary little-endian PLY bytes.
pub fn encode_ply(mesh: &Mesh) -> Vec<u8> {
    let has_n = mesh.normals.len() == mesh.positions.len() && !mesh.normals.is_empty();
    let has_c = mesh.colors.len() == mesh.positions.len() && !mesh.colors.is_empty();
    let mut vp = vec![scalar("x", ScalarType::F32), scalar("y", ScalarType::F32), scalar("z", ScalarType::F32)];
    if has_n {
        vp.extend(["nx", "ny", "nz"].map(|n| scalar(n, ScalarType::F32)));
    }
    if has_c {
        vp.extend(["red", "green", "blue"].map(|n| scalar(n, ScalarType::U8)));
    }
    let els = [
        ElementDecl { name: "vertex".into(), count: mesh.positions.len(), properties: vp },
        ElementDecl {
            name: "face".into(),
            count: mesh.triangles.len(),
            properties: vec![PropertyDecl { name: "vertex_indices".into(), kind: PropertyKind::List { count: ScalarType::U8, item: ScalarType::I32 } }],
        },
    ];
    let mut out = Vec::with_capacity(256 + mesh.positions.len() * 27 + mesh.triangles.len() * 13);
    crate::ply::write_header(&mut out, &["written by anygs2mesh"], &els);
    for i in 0..mesh.positions.len() {
        for v in mesh.positions[i].to_array() {
            out.extend_from_slice(&v.to_le_bytes());
        }
        if has_n {
            for v in mesh.normals[i].to_array() {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        if has_c {
            out.extend(mesh.colors[i].map(to_u8));
        }
    }
    for t in &mesh.triangles {
        out.push(3);
        for &i in t {
            out.extend_from_slice(&(i as i32).to_le_bytes());
        }
    }
    out
}

/// OBJ text (vertex colours as the common `v x y z r g b` extension).
pub fn encode_obj(mesh: &Mesh) -> String {
    let mut s = String::with_capacity(mesh.positions.len() * 60 + mesh.triangles.len() * 30);
    s.push_str("# written by anygs2mesh\n");
    let has_c = mesh.colors.len() == mesh.positions.len();
    let has_n = mesh.normals.len() == mesh.positions.len() && !mesh.normals.is_empty();
    for (i, p) in mesh.positions.iter().enumerate() {
        if has_c {
            let c = mesh.colors[i];
            let _ = writeln!(s, "v {} {} {} {:.4} {:.4} {:.4}", p.x, p.y, p.z, c[0], c[1], c[2]);
        } else {
            let _ = writeln!(s, "v {} {} {}", p.x, p.y, p.z);
        }
    }
    if has_n {
        for n in &mesh.normals {
            let _ = writeln!(s, "vn {} {} {}", n.x, n.y, n.z);
        }
        for t in &mesh.triangles {
            let [a, b, c] = t.map(|i| i + 1);
            let _ = writeln!(s, "f {a}//{a} {b}//{b} {c}//{c}");
        }
    } else {
        for t in &mesh.triangles {
            let _ = writeln!(s, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1);
        }
    }
    s
}

/// Reads a PLY or OBJ mesh (polygons are fan-triangulated).
pub fn read_mesh(path: &Path) -> Result<Mesh> {
    let bytes = crate::error::read_file(path)?;
    let mesh = if bytes.starts_with(b"ply") { decode_ply_mesh(path, &bytes)? } else { decode_obj(path, &bytes)? };
    mesh.check_indices(path)?;
    if mesh.triangles.is_empty() {
        return Err(Error::input(path, "the mesh has no faces"));
    }
    Ok(mesh)
}

fn decode_ply_mesh(path: &Path, bytes: &[u8]) -> Result<Mesh> {
    let ply = crate::ply::decode_ply(path, bytes)?;
    let v = ply.element("vertex").ok_or_else(|| Error::input(path, "PLY has no 'vertex' element"))?;
    let col = |n: &str| v.scalar(n).ok_or_else(|| Error::input(path, format!("missing property '{n}' in element 'vertex'")));
    let (x, y, z) = (col("x")?, col("y")?, col("z")?);
    let mut m = Mesh { positions: (0..v.decl.count).map(|i| Vec3::new(x[i] as f32, y[i] as f32, z[i] as f32)).collect(), ..Default::default() };
    if let (Some(r), Some(g), Some(b)) = (v.scalar("red"), v.scalar("green"), v.scalar("blue")) {
        m.colors = (0..v.decl.count).map(|i| [r[i], g[i], b[i]].map(|c| (c / 255.0) as f32)).collect();
    }
    let f = ply.element("face").ok_or_else(|| Error::input(path, "PLY has no 'face' element"))?;
    let (off, items) = f
        .list("vertex_indices")
        .or_else(|| f.list("vertex_index"))
        .ok_or_else(|| Error::input(path, "missing list property 'vertex_indices' in element 'face'"))?;
    for r in 0..f.decl.count {
        let poly = &items[off[r]..off[r + 1]];
        for k in 1..poly.len().saturating_sub(1) {
            m.triangles.push([poly[0], poly[k], poly[k + 1]]);
        }
    }
    Ok(m)
}

fn decode_obj(path: &Path, bytes: &[u8]) -> Result<Mesh> {
    let text = std::str::from_utf8(bytes).map_err(|e| Error::input(path, format!("OBJ is not UTF-8 at byte {}", e.valid_up_to())))?;
    let mut m = Mesh::default();
    let mut colors = vec![];
    for (ln, line) in text.lines().enumerate() {
        let mut tok = line.split_whitespace();
        let at = |msg: &str| Error::input(path, format!("line {}: {msg}", ln + 1));
        match tok.next() {
            Some("v") => {
                let vals: Vec<f32> = tok.map(|t| t.parse::<f32>()).collect::<Result<_, _>>().map_err(|_| at("vertex coordinate is not a number"))?;
                if vals.len() < 3 {
                    return Err(at("vertex needs 3 coordinates"));
                }
                m.positions.push(Vec3::new(vals[0], vals[1], vals[2]));
                if vals.len() >= 6 {
                    colors.push([vals[3], vals[4], vals[5]]);
                }
            }
            Some("f") => {
                let n = m.positions.len() as i64;
                let idx: Vec<u32> = tok
                    .map(|t| {
                        let first = t.split('/').next().unwrap_or("");
                        let i: i64 = first.parse().map_err(|_| at(&format!("face index '{t}' is not an integer")))?;
                        let i = if i < 0 { n + i } else { i - 1 };
                        if i < 0 || i >= n {
                            return Err(at(&format!("face index {t} is out of range (1..={n})")));
                        }
                        Ok(i as u32)
                    })
                    .collect::<Result<_>>()?;
                if idx.len() < 3 {
                    return Err(at("face needs at least 3 vertices"));
                }
                for k in 1..idx.len() - 1 {
                    m.triangles.push([idx[0], idx[k], idx[k + 1]]);
                }
            }
            _ => {}
        }
    }
    if colors.len() == m.positions.len() {
        m.colors = colors;
    }
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tet() -> Mesh {
        let mut m = Mesh {
            positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::Z],
            colors: vec![[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.5, 0.5]],
            triangles: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
            normals: vec![],
        };
        m.compute_normals();
        m
    }

    #[test]
    fn ply_and_obj_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["m.ply", "m.obj"] {
            let p = dir.path().join(name);
            write_mesh(&tet(), &p).unwrap();
            let r = read_mesh(&p).unwrap();
            assert_eq!(r.positions, tet().positions);
            assert_eq!(r.triangles, tet().triangles);
            assert_eq!(r.colors.len(), 4);
        }
        assert!((tet().area() - (1.5 + 0.75f64.sqrt())).abs() < 1e-5);
    }

    #[test]
    fn bad_meshes_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.obj");
        std::fs::write(&p, "v 0 0 0\nv 1 0 0\nf 1 2 3\n").unwrap();
        let e = read_mesh(&p).unwrap_err().to_string();
        assert!(e.contains("line 3") && e.contains("out of range"), "{e}");
        std::fs::write(&p, "v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n").unwrap();
        assert!(read_mesh(&p).is_err());
    }
}
