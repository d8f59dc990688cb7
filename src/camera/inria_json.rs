//! INRIA 3DGS `cameras.json`: an array of `{id, img_name, width, height, position,
//! rotation, fx, fy}` where `rotation` (rows) and `position` are camera-to-world (the
//! trainer's `W2C = inv(Rt)` naming notwithstanding). The principal point is the image
//! centre unless `cx`/`cy` are present.

use super::Camera;
use crate::error::{Error, Result};
use glam::{Mat3, Vec3};
use serde::Deserialize;
use std::path::Path;

#[derive(Deserialize)]
struct Entry {
    #[serde(default)]
    img_name: Option<String>,
    #[serde(default)]
    id: Option<i64>,
    width: u32,
    height: u32,
    position: [f32; 3],
    rotation: [[f32; 3]; 3],
    fx: f32,
    fy: f32,
    #[serde(default)]
    cx: Option<f32>,
    #[serde(default)]
    cy: Option<f32>,
}

pub(super) fn parse(file: &Path, v: &serde_json::Value) -> Result<Vec<Camera>> {
    let arr = v.as_array().expect("caller checked");
    arr.iter()
        .enumerate()
        .map(|(i, e)| {
            let e: Entry = serde_json::from_value(e.clone()).map_err(|err| Error::input(file, format!("camera entry {i}: {err}")))?;
            let r = e.rotation;
            let c2w = Mat3::from_cols(Vec3::new(r[0][0], r[1][0], r[2][0]), Vec3::new(r[0][1], r[1][1], r[2][1]), Vec3::new(r[0][2], r[1][2], r[2][2]));
            let name = e.img_name.unwrap_or_else(|| format!("camera_{}", e.id.unwrap_or(i as i64)));
            let cx = e.cx.unwrap_or(e.width as f32 / 2.0);
            let cy = e.cy.unwrap_or(e.height as f32 / 2.0);
            Ok(Camera::from_cam_to_world(name, e.width, e.height, [e.fx, e.fy, cx, cy], c2w, Vec3::from(e.position)))
        })
        .collect()
}
