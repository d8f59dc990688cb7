//! Pinhole cameras, their loaders and orbit generators.
//!
//! Convention: OpenCV/COLMAP camera frame (x right, y down, z forward); poses stored
//! world-to-camera, `x_cam = rotation * x_world + translation`; pixel `(u, v)` covers
//! `[u, u+1) x [v, v+1)` and its centre is at `(u + 0.5, v + 0.5)`.

mod colmap;
mod focus;
mod inria_json;
mod orbit;
mod transforms_json;

pub use focus::{AxesFocus, optical_axes_focus};
pub use orbit::{OrbitSpec, orbit_cameras};

use crate::error::{Error, Result};
use glam::{Mat3, Vec3};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Largest image accepted (64 MP): every per-view buffer scales with it.
pub const MAX_PIXELS: u64 = 64 << 20;

/// A pinhole camera with its image size and world-to-camera pose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// A name (image file name, or `orbit_0007`).
    pub name: String,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal lengths, pixels.
    pub fx: f32,
    pub fy: f32,
    /// Principal point, pixels (in the +0.5 pixel-centre convention).
    pub cx: f32,
    pub cy: f32,
    /// World-to-camera rotation.
    pub rotation: Mat3,
    /// World-to-camera translation, scene units.
    pub translation: Vec3,
}

impl Camera {
    /// Builds a camera from a camera-to-world rotation and the camera centre.
    pub fn from_cam_to_world(name: String, width: u32, height: u32, intr: [f32; 4], c2w_rot: Mat3, centre: Vec3) -> Self {
        let rotation = c2w_rot.transpose();
        Camera { name, width, height, fx: intr[0], fy: intr[1], cx: intr[2], cy: intr[3], rotation, translation: -(rotation * centre) }
    }

    /// The camera centre in world coordinates.
    pub fn centre(&self) -> Vec3 {
        -(self.rotation.transpose() * self.translation)
    }

    /// World point to camera frame.
    #[inline]
    pub fn to_camera(&self, p: Vec3) -> Vec3 {
        self.rotation * p + self.translation
    }

    /// The world-to-camera `[R | t]` as 12 floats, row-major 3x4 (the wire layout).
    pub fn world_to_camera_3x4(&self) -> [f32; 12] {
        let mut m = [0f32; 12];
        for i in 0..3 {
            let row = self.rotation.row(i);
            m[4 * i..4 * i + 4].copy_from_slice(&[row.x, row.y, row.z, self.translation[i]]);
        }
        m
    }

    /// A camera from intrinsics `[fx, fy, cx, cy]` and a row-major 3x4 world-to-camera
    /// `[R | t]` (not validated).
    pub fn from_world_to_camera_3x4(name: String, width: u32, height: u32, k: [f32; 4], m: &[f32; 12]) -> Self {
        let rotation = Mat3::from_cols(Vec3::new(m[0], m[4], m[8]), Vec3::new(m[1], m[5], m[9]), Vec3::new(m[2], m[6], m[10]));
        Camera { name, width, height, fx: k[0], fy: k[1], cx: k[2], cy: k[3], rotation, translation: Vec3::new(m[3], m[7], m[11]) }
    }

    /// Camera frame to world.
    #[inline]
    pub fn to_world(&self, p_cam: Vec3) -> Vec3 {
        self.rotation.transpose() * (p_cam - self.translation)
    }

    /// The camera-frame ray through image point `(u, v)` (continuous pixel coordinates,
    /// so a pixel centre is `(i + 0.5, j + 0.5)`), scaled to z = 1.
    #[inline]
    pub fn ray_cam(&self, u: f32, v: f32) -> Vec3 {
        Vec3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// Checks intrinsics and pose are usable.
    pub fn validate(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 || self.width > 16384 || self.height > 16384 {
            return Err(format!("image size {}x{} is out of range (1..=16384)", self.width, self.height));
        }
        if self.width as u64 * self.height as u64 > MAX_PIXELS {
            return Err(format!("image size {}x{} exceeds the {MAX_PIXELS}-pixel limit", self.width, self.height));
        }
        for (n, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("focal length {n} = {v} must be finite and positive"));
            }
        }
        if !(self.cx.is_finite() && self.cy.is_finite()) {
            return Err("principal point is not finite".into());
        }
        if !self.rotation.is_finite() || !self.translation.is_finite() {
            return Err("pose is not finite".into());
        }
        let rrt = self.rotation * self.rotation.transpose();
        if !rrt.abs_diff_eq(Mat3::IDENTITY, 1e-3) || self.rotation.determinant() < 0.0 {
            return Err("rotation is not a proper orthonormal matrix".into());
        }
        Ok(())
    }

    /// A copy with the image (and intrinsics) scaled to `width x height`.
    pub fn resized(&self, width: u32, height: u32) -> Camera {
        let sx = width as f32 / self.width as f32;
        let sy = height as f32 / self.height as f32;
        Camera { width, height, fx: self.fx * sx, fy: self.fy * sy, cx: self.cx * sx, cy: self.cy * sy, ..self.clone() }
    }
}

/// Loads cameras from `path`: a COLMAP sparse model directory (or one of its
/// `cameras/images.{txt,bin}` files), an INRIA `cameras.json` (a JSON array), or a
/// NeRF/nerfstudio `transforms.json` (a JSON object with `frames`).
pub fn load_cameras(path: &Path) -> Result<Vec<Camera>> {
    let cams = if path.is_dir() {
        colmap::load(path)?
    } else {
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if matches!(name, "cameras.txt" | "images.txt" | "cameras.bin" | "images.bin") {
            colmap::load(path.parent().unwrap_or(Path::new(".")))?
        } else {
            let bytes = crate::error::read_file(path)?;
            let v: serde_json::Value =
                serde_json::from_slice(&bytes).map_err(|e| Error::input(path, format!("invalid JSON at line {} column {}: {e}", e.line(), e.column())))?;
            if v.is_array() {
                inria_json::parse(path, &v)?
            } else if v.get("frames").is_some() {
                transforms_json::parse(path, &v)?
            } else {
                return Err(Error::input(path, "unrecognised camera JSON: expected an INRIA cameras.json array or a transforms.json object with 'frames'"));
            }
        }
    };
    if cams.is_empty() {
        return Err(Error::input(path, "no cameras found"));
    }
    for c in &cams {
        c.validate().map_err(|m| Error::input(path, format!("camera '{}': {m}", c.name)))?;
    }
    Ok(cams)
}

/// Writes cameras as an INRIA-style `cameras.json` (camera-to-world rotation rows and
/// centre; `cx`, `cy` added, which INRIA readers ignore).
pub fn write_cameras_json(cams: &[Camera], path: &Path) -> Result<()> {
    let arr: Vec<serde_json::Value> = cams
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let r = c.rotation.transpose();
            let rows: Vec<[f32; 3]> = (0..3).map(|k| r.row(k).to_array()).collect();
            serde_json::json!({
                "id": i, "img_name": c.name, "width": c.width, "height": c.height,
                "position": c.centre().to_array(), "rotation": rows,
                "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
            })
        })
        .collect();
    let s = serde_json::to_string_pretty(&arr).expect("serialisable");
    crate::error::write_atomic(path, s.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_round_trip() {
        let rot = Mat3::from_rotation_y(0.3) * Mat3::from_rotation_x(-0.2);
        let cam = Camera::from_cam_to_world("c".into(), 64, 48, [50.0, 50.0, 32.0, 24.0], rot, Vec3::new(1.0, 2.0, 3.0));
        assert!(cam.validate().is_ok());
        let p = Vec3::new(0.5, -0.2, 0.7);
        assert!(cam.to_world(cam.to_camera(p)).abs_diff_eq(p, 1e-5));
        assert!(cam.centre().abs_diff_eq(Vec3::new(1.0, 2.0, 3.0), 1e-5));
        assert!(cam.to_camera(cam.centre()).length() < 1e-5);
        let back = Camera::from_world_to_camera_3x4("c".into(), 64, 48, [50.0, 50.0, 32.0, 24.0], &cam.world_to_camera_3x4());
        assert_eq!(back, cam);
    }
}
