//! Voxelised Gaussian tokens for the GSRT 3-D stream, and the index structures of the
//! Point Transformer V3 encoder (serialisation orders, neighbour tables, pooling
//! clusters). Everything here is plain CPU code with no gradients: integer codes are
//! `u64` and never reach the device; only `i32` permutations do.

use crate::scene::GaussianScene;
use glam::{Quat, Vec3};
use rustc_hash::FxHashMap;

/// Features per voxel token: mean offset from the voxel centre (3, voxel units), mean log
/// scale relative to the voxel size (3), mean rotation (4, xyzw), mean opacity (1), mean DC
/// colour (3), log of the member count (1).
pub const VOXEL_FEATURES: usize = 15;

/// Occupied voxels of a scene with their aggregated Gaussians.
#[derive(Debug, Clone)]
pub struct Voxels {
    /// Edge length of a voxel, scene units.
    pub voxel_size: f32,
    /// World position of voxel (0,0,0)'s minimum corner.
    pub origin: Vec3,
    /// Integer voxel coordinates (non-negative).
    pub coords: Vec<[i32; 3]>,
    /// `[N * VOXEL_FEATURES]` input features.
    pub features: Vec<f32>,
    /// Opacity-weighted mean Gaussian centre per voxel.
    pub mean: Vec<Vec3>,
    /// Opacity-weighted mean log scale per voxel.
    pub log_scale: Vec<Vec3>,
    /// Sign-aligned mean rotation per voxel (unit).
    pub rotation: Vec<Quat>,
    /// Mean opacity per voxel, in (0, 1).
    pub opacity: Vec<f32>,
}

impl Voxels {
    pub fn len(&self) -> usize {
        self.coords.len()
    }
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }
}

/// Voxelises `scene` with `grid` voxels along the longest side of its 0.5%-trimmed bounds
/// (Gaussians outside the grid are clamped into the border voxels). Voxels are ordered by
/// Morton code, so the result is deterministic.
pub fn voxelize(scene: &GaussianScene, grid: usize) -> Voxels {
    let (lo, hi) = scene.robust_bounds(0.005);
    let extent = (hi - lo).max_element().max(1e-6);
    let voxel_size = extent / grid as f32;
    let origin = lo - Vec3::splat(0.5 * voxel_size);
    let max_c = (((hi - origin) / voxel_size).floor().as_ivec3()).max(glam::IVec3::ZERO);
    struct Acc {
        w: f32,
        mean: Vec3,
        log_scale: Vec3,
        rot: glam::Vec4,
        opacity: f32,
        color: Vec3,
        n: u32,
    }
    let mut map: FxHashMap<[i32; 3], Acc> = FxHashMap::default();
    let ncoef = scene.sh_coeffs();
    for i in 0..scene.len() {
        let m = scene.means[i];
        if !m.is_finite() {
            continue;
        }
        let c = ((m - origin) / voxel_size).floor().as_ivec3().clamp(glam::IVec3::ZERO, max_c);
        let o = scene.opacities[i].clamp(1e-4, 1.0);
        let q = scene.rotations[i];
        let acc = map.entry([c.x, c.y, c.z]).or_insert(Acc {
            w: 0.0,
            mean: Vec3::ZERO,
            log_scale: Vec3::ZERO,
            rot: glam::Vec4::ZERO,
            opacity: 0.0,
            color: Vec3::ZERO,
            n: 0,
        });
        let mut qv = glam::Vec4::from(q);
        if acc.rot.dot(qv) < 0.0 {
            qv = -qv;
        }
        let dc = scene.sh[i * ncoef];
        acc.w += o;
        acc.mean += m * o;
        acc.log_scale += scene.scales[i].max(Vec3::splat(1e-8)).ln() * o;
        acc.rot += qv * o;
        acc.opacity += o;
        acc.color += Vec3::from(dc) * 0.282_094_8 + 0.5;
        acc.n += 1;
    }
    let mut entries: Vec<([i32; 3], Acc)> = map.into_iter().collect();
    entries.sort_by_key(|(c, _)| morton([c[0] as u32, c[1] as u32, c[2] as u32]));
    let n = entries.len();
    let mut v = Voxels {
        voxel_size,
        origin,
        coords: Vec::with_capacity(n),
        features: Vec::with_capacity(n * VOXEL_FEATURES),
        mean: Vec::with_capacity(n),
        log_scale: Vec::with_capacity(n),
        rotation: Vec::with_capacity(n),
        opacity: Vec::with_capacity(n),
    };
    let lv = voxel_size.ln();
    for (c, a) in entries {
        let mean = a.mean / a.w;
        let ls = a.log_scale / a.w;
        let rot = if a.rot.length_squared() > 1e-12 { Quat::from_vec4(a.rot.normalize()) } else { Quat::IDENTITY };
        let op = (a.opacity / a.n as f32).clamp(1e-3, 0.999);
        let centre = origin + (glam::IVec3::from(c).as_vec3() + 0.5) * voxel_size;
        let off = (mean - centre) / voxel_size;
        let col = a.color / a.n as f32;
        v.features.extend_from_slice(&[off.x, off.y, off.z, ls.x - lv, ls.y - lv, ls.z - lv]);
        v.features.extend_from_slice(&[rot.x, rot.y, rot.z, rot.w, op, col.x, col.y, col.z, (a.n as f32).ln()]);
        v.coords.push(c);
        v.mean.push(mean);
        v.log_scale.push(ls);
        v.rotation.push(rot);
        v.opacity.push(op);
    }
    v
}

/// Morton (z-order) code: bit `i` of x at `3i+2`, of y at `3i+1`, of z at `3i` (PTv3's layout).
pub fn morton(c: [u32; 3]) -> u64 {
    let mut code = 0u64;
    for i in 0..21 {
        code |= (((c[0] >> i) & 1) as u64) << (3 * i + 2);
        code |= (((c[1] >> i) & 1) as u64) << (3 * i + 1);
        code |= (((c[2] >> i) & 1) as u64) << (3 * i);
    }
    code
}

/// 3-D Hilbert index with `bits` bits per axis (Skilling's transpose algorithm).
pub fn hilbert(c: [u32; 3], bits: u32) -> u64 {
    let mut x = c;
    let m = 1u32 << (bits.max(1) - 1);
    let mut q = m;
    while q > 1 {
        let p = q - 1;
        for i in 0..3 {
            if x[i] & q != 0 {
                x[0] ^= p;
            } else {
                let t = (x[0] ^ x[i]) & p;
                x[0] ^= t;
                x[i] ^= t;
            }
        }
        q >>= 1;
    }
    for i in 1..3 {
        x[i] ^= x[i - 1];
    }
    let mut t = 0;
    let mut q = m;
    while q > 1 {
        if x[2] & q != 0 {
            t ^= q - 1;
        }
        q >>= 1;
    }
    for xi in &mut x {
        *xi ^= t;
    }
    let mut h = 0u64;
    for b in (0..bits).rev() {
        for xi in &x {
            h = (h << 1) | ((xi >> b) & 1) as u64;
        }
    }
    h
}

/// The four serialisation orders of PTv3: z, z-trans (y,x,z), hilbert, hilbert-trans.
pub const ORDERS: usize = 4;

/// One level of the PTv3 hierarchy.
#[derive(Debug, Clone)]
pub struct Level {
    pub coords: Vec<[i32; 3]>,
    /// `orders[o][i]` = token at position `i` of order `o`.
    pub orders: Vec<Vec<u32>>,
    /// `inverse[o][t]` = position of token `t` in order `o`.
    pub inverse: Vec<Vec<u32>>,
    /// `[N * 27]` neighbour of each token at each 3x3x3 offset; `N` (the zero row) if empty.
    pub neighbours: Vec<u32>,
}

/// Stride-2 grid pooling from a fine level to the next coarser one.
#[derive(Debug, Clone)]
pub struct Pooling {
    /// `[N_coarse * 8]` children of each coarse token; `N_fine` (a padding row) if fewer.
    pub children: Vec<u32>,
    /// Coarse token of each fine token.
    pub parent: Vec<u32>,
}

/// All index structures of one scene.
#[derive(Debug, Clone)]
pub struct Hierarchy {
    pub levels: Vec<Level>,
    pub pools: Vec<Pooling>,
}

impl Level {
    pub fn new(coords: Vec<[i32; 3]>) -> Self {
        let n = coords.len();
        let maxc = coords.iter().flat_map(|c| c.iter()).copied().max().unwrap_or(0).max(1) as u32;
        let bits = 32 - maxc.leading_zeros();
        let codes: [Box<dyn Fn(&[i32; 3]) -> u64>; ORDERS] = [
            Box::new(|c| morton([c[0] as u32, c[1] as u32, c[2] as u32])),
            Box::new(|c| morton([c[1] as u32, c[0] as u32, c[2] as u32])),
            Box::new(move |c| hilbert([c[0] as u32, c[1] as u32, c[2] as u32], bits)),
            Box::new(move |c| hilbert([c[1] as u32, c[0] as u32, c[2] as u32], bits)),
        ];
        let mut orders = Vec::with_capacity(ORDERS);
        let mut inverse = Vec::with_capacity(ORDERS);
        for code in &codes {
            let keys: Vec<u64> = coords.iter().map(code).collect();
            let mut ord: Vec<u32> = (0..n as u32).collect();
            ord.sort_by_key(|&i| (keys[i as usize], i));
            let mut inv = vec![0u32; n];
            for (pos, &t) in ord.iter().enumerate() {
                inv[t as usize] = pos as u32;
            }
            orders.push(ord);
            inverse.push(inv);
        }
        let index: FxHashMap<[i32; 3], u32> = coords.iter().enumerate().map(|(i, c)| (*c, i as u32)).collect();
        let mut neighbours = Vec::with_capacity(n * 27);
        for c in &coords {
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        neighbours.push(*index.get(&[c[0] + dx, c[1] + dy, c[2] + dz]).unwrap_or(&(n as u32)));
                    }
                }
            }
        }
        Level { coords, orders, inverse, neighbours }
    }

    pub fn len(&self) -> usize {
        self.coords.len()
    }
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }
}

impl Hierarchy {
    /// Builds `levels` levels, each a stride-2 pooling of the previous one.
    pub fn new(coords: Vec<[i32; 3]>, levels: usize) -> Self {
        let mut out = Hierarchy { levels: vec![Level::new(coords)], pools: vec![] };
        for _ in 1..levels {
            let fine = out.levels.last().unwrap();
            let mut map: FxHashMap<[i32; 3], u32> = FxHashMap::default();
            let mut coarse: Vec<[i32; 3]> = vec![];
            let mut parent = Vec::with_capacity(fine.len());
            // visit in z-order so coarse tokens come out in z-order too
            let mut by_parent: Vec<Vec<u32>> = vec![];
            for &t in &fine.orders[0] {
                let c = fine.coords[t as usize];
                let p = [c[0] >> 1, c[1] >> 1, c[2] >> 1];
                let id = *map.entry(p).or_insert_with(|| {
                    coarse.push(p);
                    by_parent.push(vec![]);
                    (coarse.len() - 1) as u32
                });
                by_parent[id as usize].push(t);
            }
            parent.resize(fine.len(), 0);
            let mut children = Vec::with_capacity(coarse.len() * 8);
            for (id, kids) in by_parent.iter().enumerate() {
                for j in 0..8 {
                    children.push(kids.get(j).copied().unwrap_or(fine.len() as u32));
                }
                for &k in kids {
                    parent[k as usize] = id as u32;
                }
            }
            out.pools.push(Pooling { children, parent });
            out.levels.push(Level::new(coarse));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hilbert_is_a_bijection_with_unit_steps() {
        let bits = 3;
        let n = 1u32 << bits;
        let mut seen = vec![None; (n * n * n) as usize];
        for x in 0..n {
            for y in 0..n {
                for z in 0..n {
                    let h = hilbert([x, y, z], bits) as usize;
                    assert!(seen[h].is_none());
                    seen[h] = Some([x as i32, y as i32, z as i32]);
                }
            }
        }
        for w in seen.windows(2) {
            let (a, b) = (w[0].unwrap(), w[1].unwrap());
            let d: i32 = (0..3).map(|i| (a[i] - b[i]).abs()).sum();
            assert_eq!(d, 1, "{a:?} -> {b:?}");
        }
    }

    #[test]
    fn morton_bit_layout() {
        assert_eq!(morton([1, 0, 0]), 0b100);
        assert_eq!(morton([0, 1, 0]), 0b010);
        assert_eq!(morton([0, 0, 1]), 0b001);
        assert_eq!(morton([2, 0, 0]), 0b100_000);
    }

    #[test]
    fn neighbours_and_pooling_match_brute_force() {
        let mut coords = vec![];
        for x in 0..5 {
            for y in 0..4 {
                for z in 0..3 {
                    if (x * 7 + y * 3 + z) % 3 != 0 {
                        coords.push([x, y, z]);
                    }
                }
            }
        }
        let h = Hierarchy::new(coords.clone(), 2);
        let l = &h.levels[0];
        let n = coords.len();
        for (i, c) in coords.iter().enumerate() {
            let mut o = 0;
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        let want = coords.iter().position(|d| *d == [c[0] + dx, c[1] + dy, c[2] + dz]).map_or(n as u32, |p| p as u32);
                        assert_eq!(l.neighbours[i * 27 + o], want);
                        o += 1;
                    }
                }
            }
        }
        for o in 0..ORDERS {
            for (pos, &t) in l.orders[o].iter().enumerate() {
                assert_eq!(l.inverse[o][t as usize] as usize, pos);
            }
        }
        let p = &h.pools[0];
        let coarse = &h.levels[1].coords;
        for (i, c) in coords.iter().enumerate() {
            let par = coarse[p.parent[i] as usize];
            assert_eq!(par, [c[0] >> 1, c[1] >> 1, c[2] >> 1]);
            assert!(p.children[p.parent[i] as usize * 8..][..8].contains(&(i as u32)));
        }
    }
}
