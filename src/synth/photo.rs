//! Photometric scenes with known geometry that look like real captures: a mesh with a
//! procedural solid texture under fixed lighting (Lambert + a Blinn-Phong highlight, so
//! colour is view dependent), inside a textured room (real captures have a background
//! that a fitted 3DGS must model, with the floaters that come with it), rendered by a
//! z-buffer rasterizer with 3x3 supersampling.
//!
//! Frames: the object is normalised to its bounding-box centre at the origin and longest
//! side 1; world "down" is +y (the floor is at `y = +ROOM_FLOOR`). Cameras are OpenCV,
//! world-to-camera, looking at the origin from above the floor.

use crate::camera::Camera;
use crate::fusion::Mesh;
use glam::{Mat3, Vec2, Vec3};
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

/// Half extent of the room (walls and ceiling), object units.
pub const ROOM_HALF: f32 = 3.0;
/// Height of the floor below the object centre (+y is down).
pub const ROOM_FLOOR: f32 = 0.9;
/// Supersampling factor per axis.
const SS: u32 = 3;

/// How to render a photometric scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhotoSpec {
    pub views: usize,
    pub width: u32,
    pub height: u32,
    /// Vertical field of view, degrees.
    pub fov_y_deg: f32,
    /// Camera distance from the object centre, object units.
    pub distance: f32,
    /// Seeds the texture palette and the camera jitter.
    pub seed: u64,
    /// Whether the room is drawn (without it the background is black).
    pub backdrop: bool,
}

impl Default for PhotoSpec {
    fn default() -> Self {
        PhotoSpec { views: 64, width: 256, height: 256, fov_y_deg: 50.0, distance: 1.9, seed: 0, backdrop: true }
    }
}

/// Scales and centres `mesh` so its bounding box is centred at the origin with longest
/// side 1.
pub fn normalize_mesh(mesh: &mut Mesh) {
    let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    for p in &mesh.positions {
        lo = lo.min(*p);
        hi = hi.max(*p);
    }
    let c = (lo + hi) * 0.5;
    let s = 1.0 / (hi - lo).max_element().max(1e-12);
    for p in &mut mesh.positions {
        *p = (*p - c) * s;
    }
    mesh.compute_normals();
}

/// Smooth 3-D value noise in `[0, 1]` (trilinear with a quintic fade).
fn value_noise(p: Vec3, seed: u32) -> f32 {
    fn hash(x: i32, y: i32, z: i32, seed: u32) -> f32 {
        let mut h =
            (x as u32).wrapping_mul(0x8da6_b343) ^ (y as u32).wrapping_mul(0xd816_3841) ^ (z as u32).wrapping_mul(0xcb1a_b31f) ^ seed.wrapping_mul(0x1656_67b1);
        h ^= h >> 13;
        h = h.wrapping_mul(0x5bd1_e995);
        h ^= h >> 15;
        (h & 0xff_ffff) as f32 / 16_777_215.0
    }
    let f = p.floor();
    let t = p - f;
    let fade = |v: f32| v * v * v * (v * (v * 6.0 - 15.0) + 10.0);
    let (u, v, w) = (fade(t.x), fade(t.y), fade(t.z));
    let (x, y, z) = (f.x as i32, f.y as i32, f.z as i32);
    let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
    let c = |dx, dy, dz| hash(x + dx, y + dy, z + dz, seed);
    lerp(
        lerp(lerp(c(0, 0, 0), c(1, 0, 0), u), lerp(c(0, 1, 0), c(1, 1, 0), u), v),
        lerp(lerp(c(0, 0, 1), c(1, 0, 1), u), lerp(c(0, 1, 1), c(1, 1, 1), u), v),
        w,
    )
}

fn fbm(p: Vec3, seed: u32) -> f32 {
    let mut s = 0.0;
    let mut amp = 0.5;
    let mut q = p;
    for o in 0..4 {
        s += amp * value_noise(q, seed + o);
        q *= 2.03;
        amp *= 0.5;
    }
    s / 0.9375
}

/// A procedural solid texture: marbled bands between two palette colours with spots.
#[derive(Debug, Clone, Copy)]
pub struct SolidTexture {
    pub a: [f32; 3],
    pub b: [f32; 3],
    pub spot: [f32; 3],
    /// Feature frequency, cycles per unit.
    pub frequency: f32,
    pub seed: u32,
}

impl SolidTexture {
    pub fn random(rng: &mut impl Rng, frequency: f32) -> Self {
        let mut col = || -> [f32; 3] { std::array::from_fn(|_| rng.random_range(0.08..0.95)) };
        SolidTexture { a: col(), b: col(), spot: col(), frequency, seed: rng.random() }
    }

    /// Albedo at `p`, linear RGB in `[0, 1]`.
    pub fn at(&self, p: Vec3) -> [f32; 3] {
        let q = p * self.frequency;
        let n = fbm(q, self.seed);
        let bands = 0.5 + 0.5 * (q.x * 2.1 + q.y * 1.3 + 6.0 * n).sin();
        let spots = (fbm(q * 2.7 + Vec3::splat(17.0), self.seed ^ 0xabcd) > 0.62) as i32 as f32;
        std::array::from_fn(|c| {
            let base = self.a[c] + (self.b[c] - self.a[c]) * bands;
            base + (self.spot[c] - base) * spots
        })
    }
}

/// The inward-facing room: floor at `y = ROOM_FLOOR`, walls and ceiling at `ROOM_HALF`.
pub fn room_mesh() -> Mesh {
    let (h, f) = (ROOM_HALF, ROOM_FLOOR);
    let v = [
        Vec3::new(-h, -h, -h),
        Vec3::new(h, -h, -h),
        Vec3::new(h, f, -h),
        Vec3::new(-h, f, -h),
        Vec3::new(-h, -h, h),
        Vec3::new(h, -h, h),
        Vec3::new(h, f, h),
        Vec3::new(-h, f, h),
    ];
    let quads = [[0, 1, 2, 3], [5, 4, 7, 6], [4, 0, 3, 7], [1, 5, 6, 2], [4, 5, 1, 0], [3, 2, 6, 7]];
    let mut m = Mesh::default();
    // Subdivide each face so texturing and depth are well sampled.
    let n = 8;
    for q in quads {
        let base = m.positions.len() as u32;
        for j in 0..=n {
            for i in 0..=n {
                let (s, t) = (i as f32 / n as f32, j as f32 / n as f32);
                let a = v[q[0]].lerp(v[q[1]], s);
                let b = v[q[3]].lerp(v[q[2]], s);
                m.positions.push(a.lerp(b, t));
            }
        }
        for j in 0..n {
            for i in 0..n {
                let k = base + j * (n + 1) + i;
                m.triangles.push([k, k + 1, k + n + 2]);
                m.triangles.push([k, k + n + 2, k + n + 1]);
            }
        }
    }
    m.compute_normals();
    m
}

/// Cameras on a spiral around the origin, `elevation` 5..50 degrees above the horizon
/// (so the floor is always below them), with a small seeded jitter of distance.
pub fn photo_cameras(spec: &PhotoSpec) -> Vec<Camera> {
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(spec.seed ^ 0x5eed);
    let fy = spec.height as f32 * 0.5 / (spec.fov_y_deg.to_radians() * 0.5).tan();
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    (0..spec.views)
        .map(|i| {
            let t = (i as f32 + 0.5) / spec.views as f32;
            let elev = (5.0 + 45.0 * t).to_radians();
            let azim = i as f32 * golden;
            let dist = spec.distance * rng.random_range(0.92..1.08);
            // World up is -y.
            let centre = Vec3::new(dist * elev.cos() * azim.cos(), -dist * elev.sin(), dist * elev.cos() * azim.sin());
            let forward = (-centre).normalize();
            let down = Vec3::Y;
            let right = down.cross(forward).normalize();
            let down = forward.cross(right);
            let c2w = Mat3::from_cols(right, down, forward);
            Camera::from_cam_to_world(format!("view_{i:04}"), spec.width, spec.height, [fy, fy, spec.width as f32 * 0.5, spec.height as f32 * 0.5], c2w, centre)
        })
        .collect()
}

/// One rendered view: RGB (`H x W x 3`, linear `[0, 1]`), z-depth of the first surface
/// (`H x W`, 0 = nothing) and the fraction of each pixel covered by the object.
#[derive(Debug, Clone)]
pub struct PhotoView {
    pub rgb: Vec<f32>,
    pub depth: Vec<f32>,
    pub object_coverage: Vec<f32>,
}

/// A textured surface to draw.
pub struct Surface<'a> {
    pub mesh: &'a Mesh,
    pub texture: SolidTexture,
    /// Specular strength (0 = matte).
    pub specular: f32,
    pub is_object: bool,
}

/// Renders `surfaces` into `cam` (3x3 supersampled; depth from the centre sample).
pub fn render_view(surfaces: &[Surface], cam: &Camera) -> PhotoView {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let hi = cam.resized(cam.width * SS, cam.height * SS);
    let (hw, hh) = (hi.width as usize, hi.height as usize);
    // z-buffer of (z, surface, triangle, barycentrics).
    let mut zbuf = vec![f32::INFINITY; hw * hh];
    let mut hit = vec![(u32::MAX, 0u32, Vec2::ZERO); hw * hh];
    for (si, s) in surfaces.iter().enumerate() {
        let pc: Vec<Vec3> = s.mesh.positions.iter().map(|&p| hi.to_camera(p)).collect();
        for (ti, t) in s.mesh.triangles.iter().enumerate() {
            let [a, b, c] = t.map(|i| pc[i as usize]);
            if a.z < 1e-3 || b.z < 1e-3 || c.z < 1e-3 {
                continue;
            }
            crate::train::raster::for_each_covered_pixel(&hi, [a, b, c], |i, z, bc| {
                if z < zbuf[i] {
                    zbuf[i] = z;
                    hit[i] = (si as u32, ti as u32, bc);
                }
            });
        }
    }
    let light = Vec3::new(0.4, -1.0, 0.3).normalize();
    let eye = hi.centre();
    let shade = |i: usize| -> ([f32; 3], bool) {
        let (si, ti, bc) = hit[i];
        if si == u32::MAX {
            return ([0.0; 3], false);
        }
        let s = &surfaces[si as usize];
        let t = s.mesh.triangles[ti as usize].map(|k| k as usize);
        let w = [1.0 - bc.x - bc.y, bc.x, bc.y];
        let p = s.mesh.positions[t[0]] * w[0] + s.mesh.positions[t[1]] * w[1] + s.mesh.positions[t[2]] * w[2];
        let mut n = (s.mesh.positions[t[1]] - s.mesh.positions[t[0]]).cross(s.mesh.positions[t[2]] - s.mesh.positions[t[0]]).normalize_or_zero();
        let v = (eye - p).normalize_or_zero();
        if n.dot(v) < 0.0 {
            n = -n; // two-sided (open meshes, the room's inside)
        }
        let diffuse = n.dot(-light).max(0.0);
        let hv = (v - light).normalize_or_zero();
        let spec = s.specular * n.dot(hv).max(0.0).powf(24.0);
        let albedo = s.texture.at(p);
        (albedo.map(|a| (a * (0.3 + 0.7 * diffuse) + spec).min(1.0)), s.is_object)
    };
    let mut rgb = vec![0f32; w * h * 3];
    let mut cov = vec![0f32; w * h];
    rgb.par_chunks_mut(w * 3).zip(cov.par_chunks_mut(w)).enumerate().for_each(|(y, (row, crow))| {
        for x in 0..w {
            let mut acc = [0f32; 3];
            let mut obj = 0f32;
            for sy in 0..SS as usize {
                for sx in 0..SS as usize {
                    let i = (y * SS as usize + sy) * hw + x * SS as usize + sx;
                    let (c, o) = shade(i);
                    for k in 0..3 {
                        acc[k] += c[k];
                    }
                    obj += o as i32 as f32;
                }
            }
            let n = (SS * SS) as f32;
            for k in 0..3 {
                row[3 * x + k] = acc[k] / n;
            }
            crow[x] = obj / n;
        }
    });
    let mid = (SS / 2) as usize;
    let depth = (0..w * h)
        .map(|p| {
            let (x, y) = (p % w, p / w);
            let z = zbuf[(y * SS as usize + mid) * hw + x * SS as usize + mid];
            if z.is_finite() { z } else { 0.0 }
        })
        .collect();
    PhotoView { rgb, depth, object_coverage: cov }
}

/// The object and room textures for a scene seed.
pub fn scene_textures(seed: u64) -> (SolidTexture, SolidTexture) {
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed ^ 0x7e47);
    (SolidTexture::random(&mut rng, 6.0), SolidTexture::random(&mut rng, 1.5))
}

/// The mesh-to-splat version of a textured object (the easy case every earlier number
/// was measured on): `count` thin surface-aligned disks, area-uniform, opacity 0.95,
/// coloured by the texture (albedo, no lighting), SH degree 0.
pub fn mesh_to_splat(mesh: &Mesh, texture: &SolidTexture, count: usize, seed: u64) -> crate::scene::GaussianScene {
    use glam::Quat;
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
    let sampler = super::surface::SurfaceSampler::new(mesh);
    let sigma = 0.7 * (sampler.total_area / count.max(1) as f32).sqrt();
    let mut s = crate::scene::GaussianScene { sh_degree: 0, ..Default::default() };
    for _ in 0..count {
        let smp = sampler.sample(&mut rng);
        let (p, n) = (smp.position, smp.normal);
        let q = (Quat::from_rotation_arc(Vec3::Z, if n == Vec3::ZERO { Vec3::Z } else { n })
            * Quat::from_rotation_z(rng.random_range(0.0..std::f32::consts::TAU)))
        .normalize();
        s.means.push(p);
        s.scales.push(Vec3::new(sigma, sigma, sigma * 0.05));
        s.rotations.push(q);
        s.opacities.push(0.95);
        s.sh.push(texture.at(p).map(crate::scene::sh::rgb_to_dc));
    }
    s
}

/// `object` inside the room of [`room_mesh`] scaled to side `side` (scene units) and
/// centred on `centre`, its walls splatted as `count` surface disks ([`mesh_to_splat`],
/// texture of seed `seed`): a capture whose background dwarfs the object (its SH degree
/// must be 0, as the disks are).
pub fn in_room(object: &crate::scene::GaussianScene, centre: Vec3, side: f32, count: usize, seed: u64) -> Result<crate::scene::GaussianScene, String> {
    let mut room = room_mesh();
    let k = side / (2.0 * ROOM_HALF);
    room.transform(|p| centre + p * k);
    let (_, texture) = scene_textures(seed);
    let mut out = object.clone();
    out.append(&mesh_to_splat(&room, &texture, count, seed ^ 0x700d))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rendered_object_has_its_depth_and_the_room_fills_the_rest() {
        let mut obj = crate::synth::Primitive::Sphere { centre: Vec3::ZERO, radius: 0.5 }.mesh(48);
        normalize_mesh(&mut obj);
        let room = room_mesh();
        let (to, tr) = scene_textures(1);
        let spec = PhotoSpec { views: 3, width: 48, height: 40, ..Default::default() };
        let cams = photo_cameras(&spec);
        let surfaces =
            [Surface { mesh: &obj, texture: to, specular: 0.3, is_object: true }, Surface { mesh: &room, texture: tr, specular: 0.0, is_object: false }];
        for cam in &cams {
            let v = render_view(&surfaces, cam);
            // The centre pixel sees the sphere's front at distance - 0.5 (z along the axis).
            let c = (20 * 48 + 24) as usize;
            let dist = cam.centre().length();
            assert!((v.depth[c] - (dist - 0.5)).abs() < 0.03, "{} vs {}", v.depth[c], dist - 0.5);
            assert!(v.object_coverage[c] == 1.0 && v.object_coverage[0] == 0.0);
            assert!(v.depth.iter().all(|&d| d > 0.0), "the room surrounds every camera");
            // Textured: the image is not flat.
            let mean = v.rgb.iter().sum::<f32>() / v.rgb.len() as f32;
            let var = v.rgb.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / v.rgb.len() as f32;
            assert!(var > 0.002, "{var}");
        }
    }
}
