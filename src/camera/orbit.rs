//! Orbit cameras for scenes that ship without cameras: `n` views on a sphere (a
//! Fibonacci lattice, so every direction is covered, top and bottom included) looking at
//! the centre of the scene's robust bounds, at a distance where the bounding sphere fills
//! the view.

use super::Camera;
use glam::{Mat3, Vec3};

/// What to generate.
#[derive(Debug, Clone, Copy)]
pub struct OrbitSpec {
    pub count: usize,
    pub width: u32,
    pub height: u32,
    /// Vertical field of view, degrees.
    pub fov_y_deg: f32,
    /// Distance factor: 1.0 puts the bounding sphere exactly at the edge of the narrower
    /// field of view; larger values leave a margin.
    pub margin: f32,
}

impl Default for OrbitSpec {
    fn default() -> Self {
        OrbitSpec { count: 48, width: 512, height: 512, fov_y_deg: 45.0, margin: 1.05 }
    }
}

/// Generates `spec.count` cameras around the box `[lo, hi]`. Camera "down" (+y) follows
/// world +y where possible (3DGS and COLMAP scenes are usually y-down).
pub fn orbit_cameras(lo: Vec3, hi: Vec3, spec: &OrbitSpec) -> Vec<Camera> {
    let centre = (lo + hi) * 0.5;
    let radius = ((hi - lo).length() * 0.5).max(1e-6);
    let fy = spec.height as f32 * 0.5 / (spec.fov_y_deg.to_radians() * 0.5).tan();
    let fx = fy;
    // Half-angle of the narrower axis.
    let half = ((spec.width.min(spec.height) as f32 * 0.5) / fx).atan();
    let dist = radius / half.sin() * spec.margin;
    let n = spec.count.max(1);
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    (0..n)
        .map(|i| {
            // Fibonacci lattice: z from +1 to -1 (offset half a step), azimuth golden angle.
            let z = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
            let r = (1.0 - z * z).max(0.0).sqrt();
            let phi = golden * i as f32;
            // Let the lattice's pole axis be world y so rings are horizontal for y-up/down scenes.
            let dir = Vec3::new(r * phi.cos(), z, r * phi.sin());
            let eye = centre + dir * dist;
            let forward = (centre - eye).normalize();
            let mut down = Vec3::Y - forward * forward.dot(Vec3::Y);
            if down.length_squared() < 1e-6 {
                down = Vec3::Z - forward * forward.dot(Vec3::Z);
            }
            let down = down.normalize();
            let right = down.cross(forward);
            let c2w = Mat3::from_cols(right, down, forward);
            Camera::from_cam_to_world(format!("orbit_{i:04}"), spec.width, spec.height, [fx, fy, spec.width as f32 * 0.5, spec.height as f32 * 0.5], c2w, eye)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_orbit_camera_sees_the_whole_box() {
        let (lo, hi) = (Vec3::new(-1.0, -0.5, -0.2), Vec3::new(1.0, 0.5, 0.3));
        let cams = orbit_cameras(lo, hi, &OrbitSpec { count: 20, width: 64, height: 48, ..Default::default() });
        assert_eq!(cams.len(), 20);
        for c in &cams {
            assert!(c.validate().is_ok(), "{}", c.name);
            for k in 0..8 {
                let p = Vec3::new(if k & 1 == 0 { lo.x } else { hi.x }, if k & 2 == 0 { lo.y } else { hi.y }, if k & 4 == 0 { lo.z } else { hi.z });
                let q = c.to_camera(p);
                assert!(q.z > 0.0);
                let (u, v) = (c.fx * q.x / q.z + c.cx, c.fy * q.y / q.z + c.cy);
                assert!((0.0..=64.0).contains(&u) && (0.0..=48.0).contains(&v), "{u} {v}");
            }
        }
    }
}
