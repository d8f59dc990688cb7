//! NeRF / nerfstudio `transforms.json`: intrinsics at the top level or per frame
//! (`fl_x`, `fl_y`, `cx`, `cy`, `w`, `h`, or `camera_angle_x`), frames with a 4x4
//! camera-to-world `transform_matrix` in the OpenGL convention (x right, y up, z back),
//! converted here to OpenCV by negating the y and z camera axes.

use super::Camera;
use crate::error::{Error, Result};
use glam::{Mat3, Vec3};
use serde_json::Value;
use std::path::Path;

fn num(v: &Value, key: &str) -> Option<f64> {
    v.get(key).and_then(Value::as_f64)
}

pub(super) fn parse(file: &Path, root: &Value) -> Result<Vec<Camera>> {
    let frames = root["frames"].as_array().ok_or_else(|| Error::input(file, "'frames' is not an array"))?;
    let model = root.get("camera_model").and_then(Value::as_str).unwrap_or("OPENCV");
    if model.contains("FISHEYE") || model == "EQUIRECTANGULAR" {
        return Err(Error::input(file, format!("camera_model '{model}' is not a pinhole model; undistort the images first")));
    }
    let mut cams = Vec::with_capacity(frames.len());
    for (i, f) in frames.iter().enumerate() {
        let at = |m: String| Error::input(file, format!("frames[{i}]: {m}"));
        let get = |k: &str| num(f, k).or_else(|| num(root, k));
        for k in ["k1", "k2", "k3", "k4", "p1", "p2"] {
            if let Some(d) = get(k)
                && d != 0.0
            {
                return Err(at(format!("distortion coefficient '{k}' = {d}: distorted cameras are not supported; undistort first")));
            }
        }
        let name = f.get("file_path").and_then(Value::as_str).unwrap_or("").to_string();
        let name = if name.is_empty() { format!("frame_{i}") } else { name };
        let (w, h) = match (get("w"), get("h")) {
            (Some(w), Some(h)) => (w, h),
            _ => image_size(file, &name).map_err(|m| at(format!("no 'w'/'h' and {m}")))?,
        };
        let fx = get("fl_x").or_else(|| get("camera_angle_x").map(|a| 0.5 * w / (0.5 * a).tan()));
        let fy = get("fl_y").or_else(|| get("camera_angle_y").map(|a| 0.5 * h / (0.5 * a).tan())).or(fx);
        let (Some(fx), Some(fy)) = (fx, fy) else {
            return Err(at("missing focal length: need 'fl_x' or 'camera_angle_x'".into()));
        };
        let cx = get("cx").unwrap_or(w / 2.0);
        let cy = get("cy").unwrap_or(h / 2.0);
        let m = f.get("transform_matrix").and_then(Value::as_array).ok_or_else(|| at("missing 'transform_matrix'".into()))?;
        let mut t = [[0f32; 4]; 4];
        if m.len() < 3 {
            return Err(at("'transform_matrix' must be 4x4 (or 3x4)".into()));
        }
        for (r, row) in m.iter().take(4).enumerate() {
            let row = row.as_array().filter(|r| r.len() == 4).ok_or_else(|| at(format!("transform_matrix row {r} is not 4 numbers")))?;
            for (c, v) in row.iter().enumerate() {
                t[r][c] = v.as_f64().ok_or_else(|| at(format!("transform_matrix[{r}][{c}] is not a number")))? as f32;
            }
        }
        // OpenGL -> OpenCV: negate the camera's y and z axes (columns 1 and 2).
        let col = |c: usize, s: f32| Vec3::new(t[0][c], t[1][c], t[2][c]) * s;
        let c2w = Mat3::from_cols(col(0, 1.0), col(1, -1.0), col(2, -1.0));
        let centre = col(3, 1.0);
        cams.push(Camera::from_cam_to_world(name, w.round() as u32, h.round() as u32, [fx as f32, fy as f32, cx as f32, cy as f32], c2w, centre));
    }
    Ok(cams)
}

/// Reads the image size of a frame's image (relative to the transforms file) when the
/// JSON omits `w`/`h`, as the original NeRF synthetic files do.
fn image_size(file: &Path, rel: &str) -> Result<(f64, f64), String> {
    let dir = file.parent().unwrap_or(Path::new("."));
    let mut candidates = vec![dir.join(rel)];
    if Path::new(rel).extension().is_none() {
        candidates.push(dir.join(format!("{rel}.png")));
    }
    for c in candidates {
        if let Ok((w, h)) = image::image_dimensions(&c) {
            return Ok((w as f64, h as f64));
        }
    }
    Err(format!("the image '{rel}' could not be read to find the size"))
}
