//! COLMAP sparse models (`cameras.{txt,bin}` + `images.{txt,bin}`). Poses are
//! world-to-camera quaternions (w, x, y, z) and translations; COLMAP's pixel convention
//! (centre of the first pixel at 0.5) equals ours. Only undistorted models load:
//! `PINHOLE`, `SIMPLE_PINHOLE`, and distorted models whose distortion is exactly zero.

use super::Camera;
use crate::error::{Error, Result};
use glam::{Quat, Vec3};
use std::collections::HashMap;
use std::path::Path;

struct Intrinsics {
    width: u32,
    height: u32,
    /// fx, fy, cx, cy
    k: [f32; 4],
}

/// (model id, name, parameter count) of COLMAP's camera models.
const MODELS: [(i32, &str, usize); 11] = [
    (0, "SIMPLE_PINHOLE", 3),
    (1, "PINHOLE", 4),
    (2, "SIMPLE_RADIAL", 4),
    (3, "RADIAL", 5),
    (4, "OPENCV", 8),
    (5, "OPENCV_FISHEYE", 8),
    (6, "FULL_OPENCV", 12),
    (7, "FOV", 5),
    (8, "SIMPLE_RADIAL_FISHEYE", 4),
    (9, "RADIAL_FISHEYE", 5),
    (10, "THIN_PRISM_FISHEYE", 12),
];

/// Converts a model's parameters to pinhole intrinsics, or explains why it can't.
fn to_pinhole(model: &str, p: &[f64]) -> Result<[f32; 4], String> {
    let (k, distortion): ([f64; 4], &[f64]) = match model {
        "SIMPLE_PINHOLE" => ([p[0], p[0], p[1], p[2]], &[]),
        "PINHOLE" => ([p[0], p[1], p[2], p[3]], &[]),
        "SIMPLE_RADIAL" | "RADIAL" => ([p[0], p[0], p[1], p[2]], &p[3..]),
        "OPENCV" | "FULL_OPENCV" => ([p[0], p[1], p[2], p[3]], &p[4..]),
        _ => return Err(format!("camera model {model} is not a pinhole model; undistort the images (colmap image_undistorter)")),
    };
    if distortion.iter().any(|&d| d != 0.0) {
        return Err(format!(
            "camera model {model} has non-zero distortion {distortion:?}; undistort the images first \
             (colmap image_undistorter) or export PINHOLE cameras"
        ));
    }
    Ok(k.map(|v| v as f32))
}

pub(super) fn load(dir: &Path) -> Result<Vec<Camera>> {
    let (cams_path, imgs_path, binary) = if dir.join("cameras.bin").exists() && dir.join("images.bin").exists() {
        (dir.join("cameras.bin"), dir.join("images.bin"), true)
    } else if dir.join("cameras.txt").exists() && dir.join("images.txt").exists() {
        (dir.join("cameras.txt"), dir.join("images.txt"), false)
    } else {
        return Err(Error::input(dir, "not a COLMAP sparse model: need cameras.{bin,txt} and images.{bin,txt}"));
    };
    let cb = crate::error::read_file(&cams_path)?;
    let ib = crate::error::read_file(&imgs_path)?;
    let intr = if binary { cameras_bin(&cams_path, &cb)? } else { cameras_txt(&cams_path, &cb)? };
    let mut images = if binary { images_bin(&imgs_path, &ib)? } else { images_txt(&imgs_path, &ib)? };
    images.sort_by(|a, b| a.name.cmp(&b.name));
    images
        .into_iter()
        .map(|im| {
            let k = intr.get(&im.camera_id).ok_or_else(|| {
                Error::input(&imgs_path, format!("image '{}' refers to camera {} which is not in {}", im.name, im.camera_id, cams_path.display()))
            })?;
            let q = Quat::from_xyzw(im.q[1], im.q[2], im.q[3], im.q[0]).normalize();
            Ok(Camera {
                name: im.name,
                width: k.width,
                height: k.height,
                fx: k.k[0],
                fy: k.k[1],
                cx: k.k[2],
                cy: k.k[3],
                rotation: glam::Mat3::from_quat(q),
                translation: Vec3::from(im.t),
            })
        })
        .collect()
}

struct Image {
    name: String,
    camera_id: i64,
    /// (w, x, y, z)
    q: [f32; 4],
    t: [f32; 3],
}

fn cameras_txt(file: &Path, bytes: &[u8]) -> Result<HashMap<i64, Intrinsics>> {
    let text = std::str::from_utf8(bytes).map_err(|_| Error::input(file, "not UTF-8 text"))?;
    let mut out = HashMap::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let at = |m: String| Error::input(file, format!("line {}: {m}", ln + 1));
        let tok: Vec<&str> = line.split_whitespace().collect();
        if tok.len() < 4 {
            return Err(at("expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS...".into()));
        }
        let id: i64 = tok[0].parse().map_err(|_| at(format!("camera id '{}' is not an integer", tok[0])))?;
        let model = tok[1];
        let (_, _, np) = MODELS.iter().find(|m| m.1 == model).ok_or_else(|| at(format!("unknown camera model '{model}'")))?;
        let w: u32 = tok[2].parse().map_err(|_| at("width is not an integer".into()))?;
        let h: u32 = tok[3].parse().map_err(|_| at("height is not an integer".into()))?;
        let p: Vec<f64> = tok[4..].iter().map(|t| t.parse::<f64>()).collect::<Result<_, _>>().map_err(|_| at("parameter is not a number".into()))?;
        if p.len() != *np {
            return Err(at(format!("model {model} needs {np} parameters, found {}", p.len())));
        }
        let k = to_pinhole(model, &p).map_err(|m| at(format!("camera {id}: {m}")))?;
        out.insert(id, Intrinsics { width: w, height: h, k });
    }
    Ok(out)
}

/// `images.txt`: two lines per image, `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME` and
/// its POINTS2D line (`X Y POINT3D_ID` triples, possibly empty). A POINTS2D line that is
/// not triples of numbers (a file written without them, where every second image would be
/// taken for points) is an error naming the line.
fn images_txt(file: &Path, bytes: &[u8]) -> Result<Vec<Image>> {
    let text = std::str::from_utf8(bytes).map_err(|_| Error::input(file, "not UTF-8 text"))?;
    let mut out = Vec::new();
    let mut ids = std::collections::HashSet::new();
    let mut expect_points: Option<usize> = None; // the line number of the image line
    for (ln, line) in text.lines().enumerate() {
        if line.trim_start().starts_with('#') {
            continue;
        }
        let at = |m: &str| Error::input(file, format!("line {}: {m}", ln + 1));
        if let Some(image_line) = expect_points.take() {
            // The 2D-point line (possibly empty) that follows each image line.
            let tok: Vec<&str> = line.split_whitespace().collect();
            if !tok.len().is_multiple_of(3) || tok.iter().any(|t| t.parse::<f64>().is_err()) {
                return Err(at(&format!(
                    "expected the POINTS2D line of the image on line {} (X Y POINT3D_ID triples, or an empty line); images.txt holds two lines per image",
                    image_line + 1
                )));
            }
            continue;
        }
        if line.trim().is_empty() {
            continue;
        }
        let tok: Vec<&str> = line.split_whitespace().collect();
        if tok.len() < 10 {
            return Err(at("expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"));
        }
        let id: i64 = tok[0].parse().map_err(|_| at(&format!("image id '{}' is not an integer", tok[0])))?;
        if !ids.insert(id) {
            return Err(at(&format!("image id {id} appears twice")));
        }
        let f = |i: usize| tok[i].parse::<f32>().map_err(|_| at(&format!("field {} '{}' is not a number", i + 1, tok[i])));
        out.push(Image {
            q: [f(1)?, f(2)?, f(3)?, f(4)?],
            t: [f(5)?, f(6)?, f(7)?],
            camera_id: tok[8].parse().map_err(|_| at(&format!("camera id '{}' is not an integer", tok[8])))?,
            name: tok[9..].join(" "),
        });
        expect_points = Some(ln);
    }
    Ok(out)
}

/// A bounds-checked little-endian cursor that reports byte offsets.
struct Cursor<'a> {
    file: &'a Path,
    b: &'a [u8],
    at: usize,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        let s = self
            .b
            .get(self.at..self.at + n)
            .ok_or_else(|| Error::input(self.file, format!("truncated: need {n} bytes for {what} at byte offset {}, file has {}", self.at, self.b.len())))?;
        self.at += n;
        Ok(s)
    }
    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().unwrap()))
    }
    fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_le_bytes(self.take(4, what)?.try_into().unwrap()))
    }
    fn f64(&mut self, what: &str) -> Result<f64> {
        Ok(f64::from_le_bytes(self.take(8, what)?.try_into().unwrap()))
    }
}

fn cameras_bin(file: &Path, bytes: &[u8]) -> Result<HashMap<i64, Intrinsics>> {
    let mut c = Cursor { file, b: bytes, at: 0 };
    let n = c.u64("the camera count")?;
    if n > 1_000_000 {
        return Err(Error::input(file, format!("implausible camera count {n} at byte offset 0")));
    }
    let mut out = HashMap::new();
    for _ in 0..n {
        let off = c.at;
        let id = c.i32("camera_id")? as i64;
        let model_id = c.i32("model_id")?;
        let (_, model, np) = *MODELS
            .iter()
            .find(|m| m.0 == model_id)
            .ok_or_else(|| Error::input(file, format!("camera {id} at byte offset {off}: unknown model id {model_id}")))?;
        let w = c.u64("width")?;
        let h = c.u64("height")?;
        let p: Vec<f64> = (0..np).map(|_| c.f64("params")).collect::<Result<_>>()?;
        let k = to_pinhole(model, &p).map_err(|m| Error::input(file, format!("camera {id} at byte offset {off}: {m}")))?;
        out.insert(id, Intrinsics { width: w as u32, height: h as u32, k });
    }
    Ok(out)
}

fn images_bin(file: &Path, bytes: &[u8]) -> Result<Vec<Image>> {
    let mut c = Cursor { file, b: bytes, at: 0 };
    let n = c.u64("the image count")?;
    if n > 10_000_000 {
        return Err(Error::input(file, format!("implausible image count {n} at byte offset 0")));
    }
    let mut out = Vec::new();
    for _ in 0..n {
        let _id = c.i32("image_id")?;
        let q = [c.f64("qw")?, c.f64("qx")?, c.f64("qy")?, c.f64("qz")?].map(|v| v as f32);
        let t = [c.f64("tx")?, c.f64("ty")?, c.f64("tz")?].map(|v| v as f32);
        let camera_id = c.i32("camera_id")? as i64;
        let start = c.at;
        let len = bytes[start..]
            .iter()
            .position(|&b| b == 0)
            .ok_or_else(|| Error::input(file, format!("truncated: unterminated image name at byte offset {start}")))?;
        let name = String::from_utf8_lossy(&bytes[start..start + len]).into_owned();
        c.at += len + 1;
        let np = c.u64("num_points2D")?;
        let skip = np
            .checked_mul(24)
            .filter(|&s| s <= bytes.len() as u64)
            .ok_or_else(|| Error::input(file, format!("image '{name}': implausible point count {np} at byte offset {}", c.at - 8)))?;
        c.take(skip as usize, "points2D")?;
        out.push(Image { name, camera_id, q, t });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_and_binary_agree() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::write(d.join("cameras.txt"), "# c\n1 PINHOLE 640 480 500 510 320 240\n2 SIMPLE_PINHOLE 100 80 90 50 40\n").unwrap();
        std::fs::write(d.join("images.txt"), "# i\n1 0.9238795 0 0.3826834 0 0.1 0.2 0.3 1 b.png\n10 20 -1\n2 1 0 0 0 0 0 1 2 a.png\n\n").unwrap();
        let t = load(d).unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(t[0].name, "a.png");
        assert_eq!((t[0].fx, t[0].cx, t[0].width), (90.0, 50.0, 100));
        assert!((t[1].rotation.determinant() - 1.0).abs() < 1e-5);
        // Binary version of the same model.
        let mut cb = vec![];
        cb.extend(2u64.to_le_bytes());
        for (id, model, w, h, p) in [(1i32, 1i32, 640u64, 480u64, vec![500.0f64, 510.0, 320.0, 240.0]), (2, 0, 100, 80, vec![90.0, 50.0, 40.0])] {
            cb.extend(id.to_le_bytes());
            cb.extend(model.to_le_bytes());
            cb.extend(w.to_le_bytes());
            cb.extend(h.to_le_bytes());
            p.iter().for_each(|v| cb.extend(v.to_le_bytes()));
        }
        let mut ib = vec![];
        ib.extend(2u64.to_le_bytes());
        for (id, q, tr, cam, name, np) in
            [(1i32, [0.9238795f64, 0.0, 0.3826834, 0.0], [0.1f64, 0.2, 0.3], 1i32, "b.png", 1u64), (2, [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 2, "a.png", 0)]
        {
            ib.extend(id.to_le_bytes());
            q.iter().chain(tr.iter()).for_each(|v| ib.extend(v.to_le_bytes()));
            ib.extend(cam.to_le_bytes());
            ib.extend(name.as_bytes());
            ib.push(0);
            ib.extend(np.to_le_bytes());
            ib.extend(vec![0u8; 24 * np as usize]);
        }
        let bdir = tempfile::tempdir().unwrap();
        std::fs::write(bdir.path().join("cameras.bin"), &cb).unwrap();
        std::fs::write(bdir.path().join("images.bin"), &ib).unwrap();
        let b = load(bdir.path()).unwrap();
        assert_eq!(b.len(), 2);
        for (x, y) in t.iter().zip(&b) {
            assert_eq!(x.name, y.name);
            assert!(x.rotation.abs_diff_eq(y.rotation, 1e-6) && x.translation.abs_diff_eq(y.translation, 1e-6));
            assert_eq!((x.fx, x.fy, x.cx, x.cy), (y.fx, y.fy, y.cx, y.cy));
        }
        // Truncation names the offset.
        std::fs::write(bdir.path().join("images.bin"), &ib[..30]).unwrap();
        let e = load(bdir.path()).unwrap_err().to_string();
        assert!(e.contains("byte offset"), "{e}");
    }

    #[test]
    fn distorted_models_are_rejected_clearly() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("cameras.txt"), "1 OPENCV 640 480 500 500 320 240 0.1 0 0 0\n").unwrap();
        std::fs::write(dir.path().join("images.txt"), "1 1 0 0 0 0 0 0 1 a.png\n\n").unwrap();
        let e = load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("OPENCV") && e.contains("undistort"), "{e}");
    }

    #[test]
    fn images_txt_without_points2d_lines_or_with_bad_ids_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("cameras.txt"), "1 PINHOLE 640 480 500 500 320 240\n").unwrap();
        let write = |t: &str| std::fs::write(dir.path().join("images.txt"), t).unwrap();
        write("1 1 0 0 0 0 0 0 1 a.png\n2 1 0 0 0 0 0 1 1 b.png\n3 1 0 0 0 0 0 2 1 c.png\n");
        let e = load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("POINTS2D"), "{e}");
        write("x1 1 0 0 0 0 0 0 1 a.png\n\n");
        assert!(load(dir.path()).unwrap_err().to_string().contains("image id 'x1'"));
        write("1 1 0 0 0 0 0 0 1 a.png\n\n1 1 0 0 0 0 0 1 1 b.png\n\n");
        assert!(load(dir.path()).unwrap_err().to_string().contains("appears twice"));
        // Two lines per image, points present or empty: both cameras load.
        write("1 1 0 0 0 0 0 0 1 a.png\n10.5 20 -1 30 40 7\n2 1 0 0 0 0 0 1 1 b.png\n\n");
        assert_eq!(load(dir.path()).unwrap().len(), 2);
    }
}
