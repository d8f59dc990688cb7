//! GSRT's 2-D/3-D association: which voxel tokens a patch of a view sees. A token at world
//! position `p` is visible in view `i` iff it lies in front of the camera, projects inside
//! the image, and its depth agrees with the prior depth `D0` bilinearly sampled there:
//! `|z - D0(u)| / D0(u) <= threshold`. Samples touching a pixel without a valid `D0` are
//! excluded. Each patch keeps at most `k` tokens, smallest relative residual first (ties:
//! lower token index first).

use crate::camera::Camera;
use glam::Vec3;

/// Tokens per patch, padded: `idx[m * k + j]` is the `j`-th token of patch `m`, or `pad`
/// (= the number of tokens, the index of a zero row) past `count[m]`.
#[derive(Debug, Clone, PartialEq)]
pub struct PatchAssociation {
    pub rows: usize,
    pub cols: usize,
    pub k: usize,
    pub pad: u32,
    pub idx: Vec<u32>,
    pub count: Vec<u16>,
}

impl PatchAssociation {
    pub fn patches(&self) -> usize {
        self.rows * self.cols
    }
    /// Total associated (patch, token) pairs.
    pub fn pairs(&self) -> usize {
        self.count.iter().map(|&c| c as usize).sum()
    }
}

/// Bilinear sample of `depth` (`w x h`, 0 = invalid) at continuous pixel position `(u, v)`
/// (pixel centres at +0.5). `None` if any of the four taps is outside or invalid.
pub fn sample_depth(depth: &[f32], w: usize, h: usize, u: f32, v: f32) -> Option<f32> {
    let (x, y) = (u - 0.5, v - 0.5);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (x0, y0) = (x0 as i64, y0 as i64);
    let mut acc = 0.0;
    for (dy, wy) in [(0, 1.0 - fy), (1, fy)] {
        for (dx, wx) in [(0, 1.0 - fx), (1, fx)] {
            let (xi, yi) = (x0 + dx, y0 + dy);
            // taps with zero weight may fall outside
            if wx * wy == 0.0 {
                continue;
            }
            if xi < 0 || yi < 0 || xi >= w as i64 || yi >= h as i64 {
                return None;
            }
            let d = depth[yi as usize * w + xi as usize];
            if !(d > 0.0) {
                return None;
            }
            acc += wx * wy * d;
        }
    }
    Some(acc)
}

/// Associates `points` (voxel token positions, world) with the `patch x patch` patches of
/// `cam`'s image using prior depth `depth` (`H x W` row-major, camera z in scene units, 0 = invalid).
pub fn associate(points: &[Vec3], cam: &Camera, depth: &[f32], patch: usize, k: usize, threshold: f32) -> PatchAssociation {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let (rows, cols) = (h.div_ceil(patch), w.div_ceil(patch));
    let mut buckets: Vec<Vec<(f32, u32)>> = vec![vec![]; rows * cols];
    for (t, &p) in points.iter().enumerate() {
        let x = cam.to_camera(p);
        if !(x.z > 1e-6) {
            continue;
        }
        let u = cam.fx * x.x / x.z + cam.cx;
        let v = cam.fy * x.y / x.z + cam.cy;
        if !(u >= 0.0 && v >= 0.0 && u < w as f32 && v < h as f32) {
            continue;
        }
        let Some(d) = sample_depth(depth, w, h, u, v) else { continue };
        let r = (x.z - d).abs() / (d + 1e-6);
        if r > threshold {
            continue;
        }
        let m = (v as usize / patch) * cols + u as usize / patch;
        buckets[m].push((r, t as u32));
    }
    let pad = points.len() as u32;
    let mut idx = vec![pad; rows * cols * k];
    let mut count = vec![0u16; rows * cols];
    for (m, b) in buckets.iter_mut().enumerate() {
        if b.len() > k {
            b.select_nth_unstable_by(k - 1, |a, c| a.0.total_cmp(&c.0).then(a.1.cmp(&c.1)));
            b.truncate(k);
        }
        b.sort_by(|a, c| a.0.total_cmp(&c.0).then(a.1.cmp(&c.1)));
        for (j, &(_, t)) in b.iter().enumerate() {
            idx[m * k + j] = t;
        }
        count[m] = b.len() as u16;
    }
    PatchAssociation { rows, cols, k, pad, idx, count }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Mat3;
    use rand::{Rng, SeedableRng};

    /// Brute force: for every patch, scan all points, test visibility, full sort.
    fn brute(points: &[Vec3], cam: &Camera, depth: &[f32], patch: usize, k: usize, thr: f32) -> PatchAssociation {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let (rows, cols) = (h.div_ceil(patch), w.div_ceil(patch));
        let pad = points.len() as u32;
        let mut idx = vec![pad; rows * cols * k];
        let mut count = vec![0u16; rows * cols];
        for pr in 0..rows {
            for pc in 0..cols {
                let mut c: Vec<(f32, u32)> = vec![];
                for (t, p) in points.iter().enumerate() {
                    let x = cam.to_camera(*p);
                    if x.z <= 1e-6 {
                        continue;
                    }
                    let u = cam.fx * x.x / x.z + cam.cx;
                    let v = cam.fy * x.y / x.z + cam.cy;
                    if u < 0.0 || v < 0.0 || u >= w as f32 || v >= h as f32 {
                        continue;
                    }
                    if (v as usize) / patch != pr || (u as usize) / patch != pc {
                        continue;
                    }
                    if let Some(d) = sample_depth(depth, w, h, u, v) {
                        let r = (x.z - d).abs() / (d + 1e-6);
                        if r <= thr {
                            c.push((r, t as u32));
                        }
                    }
                }
                c.sort_by(|a, b| a.0.partial_cmp(&b.0).unwrap().then(a.1.cmp(&b.1)));
                c.truncate(k);
                let m = pr * cols + pc;
                count[m] = c.len() as u16;
                for (j, (_, t)) in c.into_iter().enumerate() {
                    idx[m * k + j] = t;
                }
            }
        }
        PatchAssociation { rows, cols, k, pad, idx, count }
    }

    #[test]
    fn equals_brute_force_reference() {
        let cam = Camera::from_cam_to_world("c".into(), 61, 45, [50.0, 50.0, 30.5, 22.5], Mat3::IDENTITY, Vec3::new(0.0, 0.0, -2.0));
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        // a wavy depth field with holes
        let mut depth = vec![0.0f32; 61 * 45];
        for y in 0..45 {
            for x in 0..61 {
                if (x * 3 + y * 5) % 17 != 0 {
                    depth[y * 61 + x] = 2.0 + 0.1 * ((x as f32) * 0.3).sin();
                }
            }
        }
        // points near the surface, some far off, some behind the camera
        let mut pts = vec![];
        for _ in 0..4000 {
            let u: f32 = rng.random_range(-5.0..66.0);
            let v: f32 = rng.random_range(-5.0..50.0);
            let z: f32 = rng.random_range(-0.5..2.6);
            let x = (u - 30.5) / 50.0 * z;
            let y = (v - 22.5) / 50.0 * z;
            pts.push(cam.to_world(Vec3::new(x, y, z)));
        }
        for &(k, thr) in &[(50usize, 0.1f32), (3, 0.05)] {
            let a = associate(&pts, &cam, &depth, 14, k, thr);
            let b = brute(&pts, &cam, &depth, 14, k, thr);
            assert_eq!(a, b);
            assert!(a.pairs() > 50, "{}", a.pairs());
        }
    }
}
