//! Encoding of scenes, views and meshes as protobuf messages (Foxglove well-known schemas
//! plus `anygs2mesh.GaussianScene`), and decoding with validation.
//!
//! A view is a `foxglove.FrameTransform` (camera-to-world pose of frame `camera` in
//! `world`), a `foxglove.CameraCalibration` (pinhole `K`, no distortion, OpenCV axes) and
//! optionally `foxglove.RawImage`s: `rgb8` colour and `32FC1` depth (camera z, 0 =
//! invalid). A mesh is a `foxglove.SceneUpdate` with one entity holding a
//! `TriangleListPrimitive` (indexed, per-vertex colours); a mesh log holds one entity per
//! mesh region and deletions for regions that became empty.

use super::proto::{Decoder, Encoder, Value, doubles, floats};
use crate::camera::Camera;
use crate::fusion::Mesh;
use crate::scene::{GaussianScene, InvalidPolicy, LoadReport, RawGaussians};
use glam::{Mat3, Quat, Vec3};
use std::path::Path;

/// Nanoseconds to a `google.protobuf.Timestamp`.
fn timestamp(ns: u64) -> Encoder {
    let mut e = Encoder::new();
    e.int(1, (ns / 1_000_000_000) as i64).int(2, (ns % 1_000_000_000) as i64);
    e
}

fn f32_bytes(v: impl IntoIterator<Item = f32>) -> Vec<u8> {
    v.into_iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn read_f32s(b: &[u8], what: &str, expect: usize) -> Result<Vec<f32>, String> {
    if b.len() != expect * 4 {
        return Err(format!("field '{what}' has {} bytes, expected {} ({} floats)", b.len(), expect * 4, expect));
    }
    Ok(b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect())
}

/// `anygs2mesh.GaussianScene`.
pub fn encode_scene(scene: &GaussianScene, sequence: u64, t_ns: u64) -> Vec<u8> {
    let mut e = Encoder::new();
    e.message(1, &timestamp(t_ns)).uint(2, sequence).uint(3, scene.len() as u64).uint(4, scene.sh_degree as u64);
    e.bytes(5, &f32_bytes(scene.means.iter().flat_map(|m| m.to_array())));
    e.bytes(6, &f32_bytes(scene.scales.iter().flat_map(|m| m.to_array())));
    e.bytes(7, &f32_bytes(scene.rotations.iter().flat_map(|q| [q.w, q.x, q.y, q.z])));
    e.bytes(8, &f32_bytes(scene.opacities.iter().copied()));
    e.bytes(9, &f32_bytes(scene.sh.iter().flatten().copied()));
    e.buf
}

/// Decodes and validates an `anygs2mesh.GaussianScene` (`source` names it in errors).
pub fn decode_scene(b: &[u8], source: &str) -> Result<GaussianScene, String> {
    let mut d = Decoder::new(b);
    let (mut count, mut deg) = (None, 0u32);
    let mut fields: [&[u8]; 5] = [&[]; 5];
    while let Some((f, v)) = d.next_field()? {
        match (f, v) {
            (3, v) => count = v.as_u64().map(|c| c as usize),
            (4, v) => deg = v.as_u64().unwrap_or(0) as u32,
            (5..=9, Value::Bytes(x)) => fields[(f - 5) as usize] = x,
            _ => {}
        }
    }
    let n = count.ok_or("missing field 'count'")?;
    if deg > 3 {
        return Err(format!("field 'sh_degree' is {deg}, at most 3 is supported"));
    }
    let k = crate::scene::sh::coeffs_for_degree(deg);
    let means = read_f32s(fields[0], "means", 3 * n)?;
    let scales = read_f32s(fields[1], "scales", 3 * n)?;
    let rots = read_f32s(fields[2], "rotations", 4 * n)?;
    let ops = read_f32s(fields[3], "opacities", n)?;
    let sh = read_f32s(fields[4], "sh", 3 * k * n)?;
    let raw = RawGaussians::from_flat(&means, &scales, &rots, &ops, &sh, deg, ["means", "scales", "rotations", "opacities", "sh"]);
    raw.into_scene(Path::new(source), InvalidPolicy::Reject, &mut LoadReport::default()).map_err(|e| e.to_string())
}

/// `anygs2mesh.ViewInfo`: the camera exactly as anygs2mesh holds it (f32 intrinsics and
/// world-to-camera `[R | t]`), so replays reproduce a session bit for bit.
pub fn encode_view_info(cam: &Camera, sequence: u64, t_ns: u64) -> Vec<u8> {
    let w2c = cam.world_to_camera_3x4();
    let mut e = Encoder::new();
    e.message(1, &timestamp(t_ns)).uint(2, sequence).fixed32(3, cam.width).fixed32(4, cam.height);
    e.packed_floats(5, &[cam.fx, cam.fy, cam.cx, cam.cy]).packed_floats(6, &w2c);
    e.buf
}

/// Decodes an `anygs2mesh.ViewInfo` into a camera named `name`.
pub fn decode_view_info(b: &[u8], name: String) -> Result<Camera, String> {
    let mut d = Decoder::new(b);
    let (mut w, mut h, mut k, mut m) = (0, 0, vec![], vec![]);
    while let Some((f, v)) = d.next_field()? {
        match f {
            3 => w = v.as_u64().unwrap_or(0) as u32,
            4 => h = v.as_u64().unwrap_or(0) as u32,
            5 => k.extend(floats(&v)),
            6 => m.extend(floats(&v)),
            _ => {}
        }
    }
    if k.len() != 4 || m.len() != 12 {
        return Err(format!("ViewInfo has {} intrinsics and {} pose values, expected 4 and 12", k.len(), m.len()));
    }
    let m: [f32; 12] = m.try_into().expect("checked length");
    let cam = Camera::from_world_to_camera_3x4(name, w, h, [k[0], k[1], k[2], k[3]], &m);
    cam.validate()?;
    Ok(cam)
}

/// `foxglove.CameraCalibration` of a pinhole camera (frame `camera`).
pub fn encode_calibration(cam: &Camera, t_ns: u64) -> Vec<u8> {
    let (fx, fy, cx, cy) = (cam.fx as f64, cam.fy as f64, cam.cx as f64, cam.cy as f64);
    let mut e = Encoder::new();
    e.message(1, &timestamp(t_ns)).string(9, "camera").fixed32(2, cam.width).fixed32(3, cam.height);
    e.string(4, "plumb_bob").packed_doubles(5, &[0.0; 5]);
    e.packed_doubles(6, &[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]);
    e.packed_doubles(7, &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    e.packed_doubles(8, &[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]);
    e.buf
}

/// Intrinsics from a `foxglove.CameraCalibration`: `(width, height, [fx, fy, cx, cy])`.
pub fn decode_calibration(b: &[u8]) -> Result<(u32, u32, [f32; 4]), String> {
    let mut d = Decoder::new(b);
    let (mut w, mut h, mut k, mut dist) = (0, 0, vec![], vec![]);
    while let Some((f, v)) = d.next_field()? {
        match f {
            2 => w = v.as_u64().unwrap_or(0) as u32,
            3 => h = v.as_u64().unwrap_or(0) as u32,
            5 => dist.extend(doubles(&v)),
            6 => k.extend(doubles(&v)),
            _ => {}
        }
    }
    if k.len() != 9 {
        return Err(format!("field 'K' has {} values, expected 9", k.len()));
    }
    if dist.iter().any(|&x| x != 0.0) {
        return Err(format!("field 'D' has non-zero distortion {dist:?}; only undistorted pinhole views are supported"));
    }
    Ok((w, h, [k[0] as f32, k[4] as f32, k[2] as f32, k[5] as f32]))
}

fn vec3(v: Vec3) -> Encoder {
    let mut e = Encoder::new();
    e.double(1, v.x as f64).double(2, v.y as f64).double(3, v.z as f64);
    e
}

fn quat(q: Quat) -> Encoder {
    let mut e = Encoder::new();
    e.double(1, q.x as f64).double(2, q.y as f64).double(3, q.z as f64).double(4, q.w as f64);
    e
}

/// `foxglove.FrameTransform`: the camera-to-world pose (parent `world`, child `camera`).
pub fn encode_pose(cam: &Camera, t_ns: u64) -> Vec<u8> {
    let c2w = Quat::from_mat3(&cam.rotation.transpose());
    let mut e = Encoder::new();
    e.message(1, &timestamp(t_ns)).string(2, "world").string(3, "camera");
    e.message(4, &vec3(cam.centre())).message(5, &quat(c2w));
    e.buf
}

fn decode_xyzw(b: &[u8], n: usize) -> Result<[f64; 4], String> {
    // proto3 omits zero fields, so missing components are 0.
    let mut out = [0.0; 4];
    let mut d = Decoder::new(b);
    while let Some((f, v)) = d.next_field()? {
        if (1..=n as u32).contains(&f) {
            out[f as usize - 1] = v.as_f64().ok_or_else(|| format!("component {f} is not a double"))?;
        }
    }
    Ok(out)
}

/// Camera-to-world rotation and camera centre from a `foxglove.FrameTransform`.
pub fn decode_pose(b: &[u8]) -> Result<(Mat3, Vec3), String> {
    let mut d = Decoder::new(b);
    let (mut t, mut q) = (None, None);
    while let Some((f, v)) = d.next_field()? {
        match (f, v) {
            (4, Value::Bytes(x)) => t = Some(decode_xyzw(x, 3)?),
            (5, Value::Bytes(x)) => q = Some(decode_xyzw(x, 4)?),
            _ => {}
        }
    }
    let t = t.ok_or("missing field 'translation'")?;
    let q = q.ok_or("missing field 'rotation'")?;
    let n = (q.iter().map(|v| v * v).sum::<f64>()).sqrt();
    if !(n > 1e-6) || !t.iter().chain(q.iter()).all(|v| v.is_finite()) {
        return Err("field 'rotation' is not a valid quaternion (zero norm or non-finite)".into());
    }
    let q = Quat::from_xyzw((q[0] / n) as f32, (q[1] / n) as f32, (q[2] / n) as f32, (q[3] / n) as f32);
    Ok((Mat3::from_quat(q), Vec3::new(t[0] as f32, t[1] as f32, t[2] as f32)))
}

/// `foxglove.RawImage`.
pub fn encode_image(width: u32, height: u32, encoding: &str, step: u32, data: &[u8], t_ns: u64) -> Vec<u8> {
    let mut e = Encoder::new();
    e.message(1, &timestamp(t_ns)).string(7, "camera").fixed32(2, width).fixed32(3, height);
    e.string(4, encoding).fixed32(5, step).bytes(6, data);
    e.buf
}

/// A decoded raw image.
pub struct RawImage<'a> {
    pub width: u32,
    pub height: u32,
    pub encoding: String,
    pub data: &'a [u8],
}

pub fn decode_image(b: &[u8]) -> Result<RawImage<'_>, String> {
    let mut d = Decoder::new(b);
    let mut img = RawImage { width: 0, height: 0, encoding: String::new(), data: &[] };
    let mut step = 0;
    while let Some((f, v)) = d.next_field()? {
        match (f, v) {
            (2, v) => img.width = v.as_u64().unwrap_or(0) as u32,
            (3, v) => img.height = v.as_u64().unwrap_or(0) as u32,
            (4, Value::Bytes(s)) => img.encoding = String::from_utf8_lossy(s).into_owned(),
            (5, v) => step = v.as_u64().unwrap_or(0) as usize,
            (6, Value::Bytes(x)) => img.data = x,
            _ => {}
        }
    }
    let bpp = match img.encoding.as_str() {
        "rgb8" => 3,
        "32FC1" => 4,
        other => return Err(format!("unsupported image encoding '{other}' (expected rgb8 or 32FC1)")),
    };
    let row = img.width as usize * bpp;
    if step != row || img.data.len() != row * img.height as usize {
        return Err(format!(
            "{} image {}x{}: step {step} and {} data bytes, expected step {row} and {} bytes",
            img.encoding,
            img.width,
            img.height,
            img.data.len(),
            row * img.height as usize
        ));
    }
    Ok(img)
}

/// One `foxglove.SceneEntity` (frame `world`) holding `mesh` as an indexed, vertex-coloured
/// triangle list.
fn mesh_entity(id: &str, mesh: &Mesh, t_ns: u64) -> Encoder {
    let mut tri = Encoder::new();
    let mut pose = Encoder::new();
    pose.message(1, &vec3(Vec3::ZERO)).message(2, &quat(Quat::IDENTITY));
    tri.message(1, &pose);
    for p in &mesh.positions {
        tri.message(2, &vec3(*p));
    }
    for c in &mesh.colors {
        let mut ce = Encoder::new();
        ce.double(1, c[0] as f64).double(2, c[1] as f64).double(3, c[2] as f64).double(4, 1.0);
        tri.message(4, &ce);
    }
    let idx: Vec<u32> = mesh.triangles.iter().flatten().copied().collect();
    tri.packed_fixed32(5, &idx);
    let mut ent = Encoder::new();
    ent.message(1, &timestamp(t_ns)).string(2, "world").string(3, id).message(12, &tri);
    ent
}

/// The entity id of a mesh region in a mesh log: `mesh/<x>_<y>_<z>`.
pub fn region_entity_id(key: crate::fusion::RegionKey) -> String {
    format!("mesh/{}", key.name())
}

/// `foxglove.SceneUpdate` of mesh regions: an entity per changed region (id
/// [`region_entity_id`]) and a deletion (`MATCHING_ID`) per region that became empty.
pub fn encode_mesh_regions(regions: &[(crate::fusion::RegionKey, std::sync::Arc<Mesh>)], t_ns: u64) -> Vec<u8> {
    let mut up = Encoder::new();
    for (k, _) in regions.iter().filter(|(_, m)| m.triangles.is_empty()) {
        let mut d = Encoder::new();
        d.message(1, &timestamp(t_ns)).int(2, 0).string(3, &region_entity_id(*k));
        up.message(1, &d);
    }
    for (k, m) in regions.iter().filter(|(_, m)| !m.triangles.is_empty()) {
        up.message(2, &mesh_entity(&region_entity_id(*k), m, t_ns));
    }
    up.buf
}

/// Decodes a `foxglove.SceneUpdate` of triangle-list entities: the deleted ids and the
/// entities' meshes (their triangle lists concatenated) by id. For clients and tests.
pub fn decode_mesh_update(b: &[u8]) -> Result<(Vec<String>, Vec<(String, Mesh)>), String> {
    let mut deleted = vec![];
    let mut entities = vec![];
    let mut d = Decoder::new(b);
    while let Some((f, v)) = d.next_field()? {
        let body = v.as_bytes().ok_or_else(|| format!("SceneUpdate field {f} is not a message"))?;
        match f {
            1 => {
                let mut dd = Decoder::new(body);
                while let Some((g, w)) = dd.next_field()? {
                    if g == 3 {
                        deleted.push(String::from_utf8_lossy(w.as_bytes().unwrap_or_default()).into_owned());
                    }
                }
            }
            2 => {
                let mut id = String::new();
                let mut mesh = Mesh::default();
                let mut ed = Decoder::new(body);
                while let Some((g, w)) = ed.next_field()? {
                    match g {
                        3 => id = String::from_utf8_lossy(w.as_bytes().unwrap_or_default()).into_owned(),
                        12 => {
                            let base = mesh.positions.len() as u32;
                            let mut td = Decoder::new(w.as_bytes().ok_or("triangles is not a message")?);
                            while let Some((h, x)) = td.next_field()? {
                                let xb = x.as_bytes();
                                match (h, xb) {
                                    (2, Some(pb)) => {
                                        let mut p = [0f64; 3];
                                        let mut pd = Decoder::new(pb);
                                        while let Some((i, y)) = pd.next_field()? {
                                            if (1..=3).contains(&i) {
                                                p[i as usize - 1] = y.as_f64().ok_or("point coordinate is not a double")?;
                                            }
                                        }
                                        mesh.positions.push(Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32));
                                    }
                                    (4, Some(cb)) => {
                                        let mut c = [0f64; 4];
                                        let mut cd = Decoder::new(cb);
                                        while let Some((i, y)) = cd.next_field()? {
                                            if (1..=4).contains(&i) {
                                                c[i as usize - 1] = y.as_f64().ok_or("colour channel is not a double")?;
                                            }
                                        }
                                        mesh.colors.push([c[0] as f32, c[1] as f32, c[2] as f32]);
                                    }
                                    (5, Some(ib)) => {
                                        let idx: Vec<u32> = ib.chunks_exact(4).map(|q| base + u32::from_le_bytes(q.try_into().unwrap())).collect();
                                        mesh.triangles.extend(idx.chunks_exact(3).map(|t| [t[0], t[1], t[2]]));
                                    }
                                    _ => {}
                                }
                            }
                        }
                        _ => {}
                    }
                }
                if mesh.triangles.iter().flatten().any(|&i| i as usize >= mesh.positions.len()) {
                    return Err(format!("entity '{id}': a triangle index is out of range"));
                }
                entities.push((id, mesh));
            }
            _ => {}
        }
    }
    Ok((deleted, entities))
}

/// `foxglove.SceneUpdate` holding the mesh as one indexed, vertex-coloured triangle list
/// (entity `mesh`).
pub fn encode_mesh(mesh: &Mesh, t_ns: u64) -> Vec<u8> {
    let mut up = Encoder::new();
    up.message(2, &mesh_entity("mesh", mesh, t_ns));
    up.buf
}
