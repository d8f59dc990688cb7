//! Which parts of a ground-truth surface the cameras saw (DTU-style observation masks).
//!
//! Completeness measured over the whole ground truth charges every method for surface no
//! camera ever saw (the underside of an object photographed from above), which no depth
//! source can reconstruct and which then rules the Chamfer distance. Masking the
//! ground-truth samples to those visible from at least one camera scores what the views
//! determine. Visibility is a z-buffer of the ground-truth mesh itself per camera at the
//! camera's resolution (pixel centres, OpenCV convention): a sample is seen when it
//! projects inside the image, in front of the camera, and no nearer ground-truth surface
//! covers it (within a depth tolerance of the z-buffer's neighbourhood).

use crate::camera::Camera;
use crate::fusion::Mesh;
use glam::{Vec2, Vec3};
use rayon::prelude::*;

/// Relative depth tolerance of the visibility test (of the sample's depth).
pub const VISIBILITY_DEPTH_TOLERANCE: f32 = 0.005;

/// Depths nearer than this (scene units) are behind the camera for the z-buffer.
const NEAR: f32 = 1e-4;

/// The z-buffer (camera z of the nearest surface, `f32::INFINITY` where none) of `mesh`
/// seen by `cam`, `height x width` row-major.
pub fn depth_buffer(mesh: &Mesh, cam: &Camera) -> Vec<f32> {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut zbuf = vec![f32::INFINITY; w * h];
    for t in &mesh.triangles {
        let pc = t.map(|i| cam.to_camera(mesh.positions[i as usize]));
        if pc.iter().any(|p| p.z <= NEAR) {
            continue; // a triangle crossing the camera plane: the views of an object never need it
        }
        let px = pc.map(|p| Vec2::new(cam.fx * p.x / p.z + cam.cx, cam.fy * p.y / p.z + cam.cy));
        let area = (px[1] - px[0]).perp_dot(px[2] - px[0]);
        if area.abs() < 1e-12 {
            continue;
        }
        let lo = px[0].min(px[1]).min(px[2]);
        let hi = px[0].max(px[1]).max(px[2]);
        // Pixel centres i + 0.5 inside [lo, hi].
        let (x0, x1) = ((lo.x - 0.5).ceil().max(0.0), (hi.x - 0.5).floor().min(w as f32 - 1.0));
        let (y0, y1) = ((lo.y - 0.5).ceil().max(0.0), (hi.y - 0.5).floor().min(h as f32 - 1.0));
        if x0 > x1 || y0 > y1 {
            continue;
        }
        let inv_z = pc.map(|p| 1.0 / p.z);
        for y in y0 as usize..=y1 as usize {
            for x in x0 as usize..=x1 as usize {
                let q = Vec2::new(x as f32 + 0.5, y as f32 + 0.5);
                let b0 = (px[2] - px[1]).perp_dot(q - px[1]) / area;
                let b1 = (px[0] - px[2]).perp_dot(q - px[2]) / area;
                let b2 = 1.0 - b0 - b1;
                if b0 < 0.0 || b1 < 0.0 || b2 < 0.0 {
                    continue;
                }
                // Perspective-correct: 1/z is affine in screen space.
                let z = 1.0 / (b0 * inv_z[0] + b1 * inv_z[1] + b2 * inv_z[2]);
                let cell = &mut zbuf[y * w + x];
                if z < *cell {
                    *cell = z;
                }
            }
        }
    }
    zbuf
}

/// Whether `p` is seen by `cam` with z-buffer `zbuf` (from [`depth_buffer`] of the mesh
/// `p` lies on): inside the image, in front, and not farther than the farthest surface of
/// its 3x3 pixel neighbourhood plus the tolerance (a sample lies between pixel centres, so
/// its own depth differs from its pixel's on a slanted surface).
fn seen(p: Vec3, cam: &Camera, zbuf: &[f32]) -> bool {
    let c = cam.to_camera(p);
    if c.z <= NEAR {
        return false;
    }
    let (u, v) = (cam.fx * c.x / c.z + cam.cx, cam.fy * c.y / c.z + cam.cy);
    let (w, h) = (cam.width as i64, cam.height as i64);
    let (x, y) = (u.floor() as i64, v.floor() as i64);
    if !(0..w).contains(&x) || !(0..h).contains(&y) {
        return false;
    }
    let mut far = 0f32;
    for yy in (y - 1).max(0)..=(y + 1).min(h - 1) {
        for xx in (x - 1).max(0)..=(x + 1).min(w - 1) {
            let z = zbuf[(yy * w + xx) as usize];
            if z.is_finite() {
                far = far.max(z);
            }
        }
    }
    c.z <= far * (1.0 + VISIBILITY_DEPTH_TOLERANCE)
}

/// For each point of `points` (lying on `mesh`), whether at least one of `cameras` sees it.
pub fn visible_from(mesh: &Mesh, points: &[Vec3], cameras: &[Camera]) -> Vec<bool> {
    let mut visible = vec![false; points.len()];
    for cam in cameras {
        let zbuf = depth_buffer(mesh, cam);
        visible.par_iter_mut().zip(points.par_iter()).for_each(|(v, p)| {
            if !*v && seen(*p, cam, &zbuf) {
                *v = true;
            }
        });
    }
    visible
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Mat3;

    /// An axis-aligned closed box (12 triangles, outward).
    fn cube(half: f32) -> Mesh {
        let mut m = Mesh::default();
        for i in 0..8u32 {
            m.positions.push(Vec3::new(if i & 1 != 0 { half } else { -half }, if i & 2 != 0 { half } else { -half }, if i & 4 != 0 { half } else { -half }));
        }
        m.triangles = vec![[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]];
        m
    }

    /// A camera at `centre` looking at the origin, y down.
    fn look_at(centre: Vec3, size: u32) -> Camera {
        let f = (-centre).normalize();
        let r = Vec3::Y.cross(f).normalize();
        let d = f.cross(r);
        Camera::from_cam_to_world("c".into(), size, size, [size as f32, size as f32, size as f32 * 0.5, size as f32 * 0.5], Mat3::from_cols(r, d, f), centre)
    }

    #[test]
    fn the_z_buffer_holds_the_nearest_face_with_perspective_correct_depth() {
        let cam = look_at(Vec3::new(0.0, 0.0, -3.0), 64);
        let z = depth_buffer(&cube(0.5), &cam);
        // The centre pixel sees the near face at z = 2.5.
        assert!((z[32 * 64 + 32] - 2.5).abs() < 1e-4, "{}", z[32 * 64 + 32]);
        // The face spans |x| <= 0.5 at depth 2.5: pixels with |u - 32| < 64 * 0.5 / 2.5 = 12.8 are covered.
        assert!(z[32 * 64 + 32 + 12].is_finite() && z[32 * 64 + 32 + 14].is_infinite());
        // A slanted view: depths vary inside a face and stay >= the nearest corner's.
        let cam = look_at(Vec3::new(2.0, -1.0, -2.5), 64);
        let z = depth_buffer(&cube(0.5), &cam);
        let nearest_corner = (Vec3::new(2.0, -1.0, -2.5) - Vec3::new(0.5, -0.5, -0.5)).length();
        assert!(z.iter().filter(|d| d.is_finite()).all(|&d| d >= nearest_corner * 0.99));
    }

    #[test]
    fn a_box_seen_from_one_side_has_exactly_that_side_visible() {
        let m = cube(0.5);
        let samples: Vec<Vec3> = crate::eval::sample_surface(&m, 6000, 3).into_iter().map(|(p, _)| p).collect();
        let cams = [look_at(Vec3::new(0.0, 0.0, -3.0), 128)];
        let vis = visible_from(&m, &samples, &cams);
        for (p, v) in samples.iter().zip(&vis) {
            let on_near_face = (p.z + 0.5).abs() < 1e-5;
            // Points on the side faces within the depth tolerance (and a pixel) of the near
            // edge are a tie; skip them.
            if !on_near_face && p.z < -0.45 {
                continue;
            }
            assert_eq!(*v, on_near_face, "{p}");
        }
        // Six cameras on the axes see every face.
        let six: Vec<Camera> =
            [Vec3::X, -Vec3::X, Vec3::Z, -Vec3::Z, Vec3::new(0.0, 1.0, 0.01), Vec3::new(0.0, -1.0, 0.01)].iter().map(|d| look_at(*d * 3.0, 128)).collect();
        let vis = visible_from(&m, &samples, &six);
        assert!(vis.iter().all(|&v| v), "{} of {} seen", vis.iter().filter(|&&v| v).count(), vis.len());
    }
}
