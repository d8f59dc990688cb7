//! Normals derived from a depth map, for views whose priors carry no normal plane (views
//! published over iceoryx2 or replayed from MCAP with their own depth) and for ground
//! truth in training: the same input the network sees from a rendered view.
//!
//! Convention: OpenCV camera (x right, y down, z forward), pixel centres at +0.5, depth is
//! z along the optical axis. A normal is the cross product of the central differences of
//! the back-projected neighbours, facing the camera; pixels whose 4-neighbourhood is
//! incomplete or crosses a depth discontinuity (a relative jump above
//! [`DISCONTINUITY`]) get the zero normal ("unknown"), as rendered priors do where alpha is 0.

use crate::camera::Camera;
use glam::Vec3;

/// Relative depth jump between a pixel and a neighbour treated as a discontinuity.
pub const DISCONTINUITY: f32 = 0.05;

/// Which frame the normals are expressed in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormalFrame {
    Camera,
    World,
}

/// Unit normals (`H x W x 3`, interleaved) of `depth` (`H x W`, 0 = invalid) seen by `cam`.
pub fn normals_from_depth(cam: &Camera, depth: &[f32], frame: NormalFrame) -> Vec<f32> {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut out = vec![0.0f32; 3 * w * h];
    if depth.len() != w * h || w < 3 || h < 3 {
        return out;
    }
    let point = |x: usize, y: usize| -> Option<Vec3> {
        let d = depth[y * w + x];
        (d.is_finite() && d > 0.0).then(|| cam.ray_cam(x as f32 + 0.5, y as f32 + 0.5) * d)
    };
    let rt = cam.rotation.transpose();
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let Some(c) = point(x, y) else { continue };
            let nb = [point(x + 1, y), point(x - 1, y), point(x, y + 1), point(x, y - 1)];
            let [Some(r), Some(l), Some(d), Some(u)] = nb else { continue };
            if [r, l, d, u].iter().any(|p| (p.z - c.z).abs() > DISCONTINUITY * c.z) {
                continue;
            }
            let mut n = (r - l).cross(d - u).normalize_or_zero();
            if n.dot(c) > 0.0 {
                n = -n;
            }
            let n = match frame {
                NormalFrame::Camera => n,
                NormalFrame::World => rt * n,
            };
            out[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&n.to_array());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Mat3;

    #[test]
    fn a_tilted_plane_gives_its_normal_in_both_frames_and_edges_stay_unknown() {
        let rot = Mat3::from_rotation_y(0.3);
        let cam = Camera::from_cam_to_world("c".into(), 40, 30, [35.0, 35.0, 20.0, 15.0], rot, Vec3::new(0.1, 0.0, -2.0));
        // world plane z = 0.2 x (normal (-0.2, 0, 1) up to sign)
        let mut depth = vec![0.0f32; 40 * 30];
        for y in 0..30 {
            for x in 0..40 {
                let o = cam.centre();
                let r = cam.to_world(cam.ray_cam(x as f32 + 0.5, y as f32 + 0.5)) - o;
                let t = (0.2 * o.x - o.z) / (r.z - 0.2 * r.x);
                depth[y * 40 + x] = cam.to_camera(o + r * t).z;
            }
        }
        depth[15 * 40 + 20] = 0.0; // a hole
        let n = normals_from_depth(&cam, &depth, NormalFrame::World);
        let want = Vec3::new(-0.2, 0.0, 1.0).normalize();
        let at = |x: usize, y: usize| Vec3::from_slice(&n[3 * (y * 40 + x)..]);
        for (x, y) in [(5, 5), (30, 20), (10, 25)] {
            let g = at(x, y);
            assert!((g.dot(want).abs() - 1.0).abs() < 1e-4, "{g}");
            // facing the camera
            let p = cam.to_world(cam.ray_cam(x as f32 + 0.5, y as f32 + 0.5) * depth[y * 40 + x]);
            assert!(g.dot(p - cam.centre()) < 0.0, "{g}");
        }
        assert_eq!(at(0, 0), Vec3::ZERO);
        assert_eq!(at(20, 15), Vec3::ZERO);
        assert_eq!(at(21, 15), Vec3::ZERO); // its neighbour is the hole
        let nc = normals_from_depth(&cam, &depth, NormalFrame::Camera);
        let g = Vec3::from_slice(&nc[3 * (5 * 40 + 5)..]);
        assert!((cam.rotation.transpose() * g - at(5, 5)).length() < 1e-5);
        assert!(g.z < 0.0, "camera-frame normal faces the camera: {g}");
    }
}
