//! Ground truth for training: a z-buffer rasteriser of a triangle mesh giving exact
//! per-pixel z-depth and camera-frame normals (pixel centres at +0.5, OpenCV camera).

use crate::camera::Camera;
use crate::fusion::Mesh;
use glam::{Vec2, Vec3};

/// Ground-truth depth (`H x W` row-major, camera z, 0 = background) and camera-frame unit normals
/// (`H x W x 3`, facing the camera).
#[derive(Debug, Clone)]
pub struct GroundTruth {
    pub depth: Vec<f32>,
    pub normal: Vec<f32>,
}

/// Calls `f(pixel index, z, perspective-correct barycentrics of b and c)` for every pixel
/// centre of `cam` covered by the triangle `tri` (camera-frame vertices, all in front of
/// the camera); `z` is the camera depth there. The caller does the depth test.
pub(crate) fn for_each_covered_pixel(cam: &Camera, tri: [Vec3; 3], mut f: impl FnMut(usize, f32, Vec2)) {
    let [a, b, c] = tri;
    let (w, h) = (cam.width as usize, cam.height as usize);
    let proj = |p: Vec3| Vec2::new(cam.fx * p.x / p.z + cam.cx, cam.fy * p.y / p.z + cam.cy);
    let (pa, pb, pc) = (proj(a), proj(b), proj(c));
    let area = (pb - pa).perp_dot(pc - pa);
    if area.abs() < 1e-12 {
        return;
    }
    let x0 = pa.x.min(pb.x).min(pc.x).floor().max(0.0) as usize;
    let y0 = pa.y.min(pb.y).min(pc.y).floor().max(0.0) as usize;
    let x1 = (pa.x.max(pb.x).max(pc.x).ceil().max(0.0) as usize).min(w);
    let y1 = (pa.y.max(pb.y).max(pc.y).ceil().max(0.0) as usize).min(h);
    let (iza, izb, izc) = (1.0 / a.z, 1.0 / b.z, 1.0 / c.z);
    for y in y0..y1 {
        for x in x0..x1 {
            let p = Vec2::new(x as f32 + 0.5, y as f32 + 0.5);
            let wa = (pb - p).perp_dot(pc - p) / area;
            let wb = (pc - p).perp_dot(pa - p) / area;
            let wc = 1.0 - wa - wb;
            if wa < -1e-6 || wb < -1e-6 || wc < -1e-6 {
                continue;
            }
            // 1/z is affine in screen space
            let iz = wa * iza + wb * izb + wc * izc;
            f(y * w + x, 1.0 / iz, Vec2::new(wb * izb / iz, wc * izc / iz));
        }
    }
}

/// Rasterises `mesh` into `cam`. Triangles crossing the near plane (z < `near`) are skipped.
pub fn rasterize_mesh(mesh: &Mesh, cam: &Camera) -> GroundTruth {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let near = 1e-3;
    let mut depth = vec![f32::INFINITY; w * h];
    let mut normal = vec![0.0f32; w * h * 3];
    let pc: Vec<Vec3> = mesh.positions.iter().map(|&p| cam.to_camera(p)).collect();
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| pc[i as usize]);
        if a.z < near || b.z < near || c.z < near {
            continue;
        }
        let mut n = (b - a).cross(c - a).normalize_or_zero();
        if n.dot(a) > 0.0 {
            n = -n;
        }
        for_each_covered_pixel(cam, [a, b, c], |i, z, _| {
            if z < depth[i] {
                depth[i] = z;
                normal[3 * i..3 * i + 3].copy_from_slice(&n.to_array());
            }
        });
    }
    for d in &mut depth {
        if !d.is_finite() {
            *d = 0.0;
        }
    }
    GroundTruth { depth, normal }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Mat3;

    #[test]
    fn a_plane_facing_the_camera_has_its_exact_depth() {
        let cam = Camera::from_cam_to_world("c".into(), 40, 30, [30.0, 30.0, 20.0, 15.0], Mat3::IDENTITY, Vec3::ZERO);
        let m = Mesh {
            positions: vec![Vec3::new(-5.0, -5.0, 2.0), Vec3::new(5.0, -5.0, 3.0), Vec3::new(5.0, 5.0, 3.0), Vec3::new(-5.0, 5.0, 2.0)],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            ..Default::default()
        };
        let gt = rasterize_mesh(&m, &cam);
        for y in 0..30 {
            for x in 0..40 {
                let ray = cam.ray_cam(x as f32 + 0.5, y as f32 + 0.5);
                // plane z = 2.5 + 0.1 x
                let t = 2.5 / (ray.z - 0.1 * ray.x);
                let want = t * ray.z;
                let got = gt.depth[y * 40 + x];
                assert!((got - want).abs() < 1e-4 * want, "{x},{y}: {got} vs {want}");
            }
        }
        let n = Vec3::from_slice(&gt.normal[0..3]);
        assert!((n - Vec3::new(0.1, 0.0, -1.0).normalize()).length() < 1e-4, "{n}");
    }
}
