//! Marching-cubes triangulation table, generated (not transcribed) from the cube's
//! geometry, with a face-consistent rule for ambiguous faces.
//!
//! Corner `i` of a cube sits at offset `(i & 1, (i >> 1) & 1, (i >> 2) & 1)`. Edge
//! `4 * axis + j` joins the `j`-th corner whose `axis` bit is 0 to its neighbour along
//! `axis`. A corner is *inside* when its signed distance is negative; case bit `i` is set
//! for an inside corner.
//!
//! Generation: on each of the six faces the iso-line is a set of segments between crossed
//! edges. A face with four crossed edges (diagonal corners alike) is resolved by cutting
//! off each inside corner separately; the rule depends only on the face's own corners, so
//! both cubes sharing a face choose the same segments, and surfaces are closed across
//! cells. Segments are oriented so that, seen from outside the cube, the inside region is
//! on their right; chaining them gives loops whose fan triangles face the outside
//! (increasing signed distance).

use std::sync::OnceLock;

/// Corner offsets.
pub const CORNERS: [[u8; 3]; 8] = {
    let mut c = [[0u8; 3]; 8];
    let mut i = 0;
    while i < 8 {
        c[i] = [(i & 1) as u8, ((i >> 1) & 1) as u8, ((i >> 2) & 1) as u8];
        i += 1;
    }
    c
};

/// Edges as `(base corner, axis)`: the edge runs from `base` to `base + e_axis`.
pub const EDGES: [(u8, u8); 12] = {
    let mut e = [(0u8, 0u8); 12];
    let mut axis = 0;
    while axis < 3 {
        let mut j = 0;
        let mut c = 0;
        while c < 8 {
            if (c >> axis) & 1 == 0 {
                e[axis * 4 + j] = (c as u8, axis as u8);
                j += 1;
            }
            c += 1;
        }
        axis += 1;
    }
    e
};

fn edge_between(a: usize, b: usize) -> usize {
    let diff = a ^ b;
    debug_assert!(diff.count_ones() == 1);
    let axis = diff.trailing_zeros() as usize;
    let base = a.min(b);
    EDGES.iter().position(|&(c, ax)| c as usize == base && ax as usize == axis).unwrap()
}

fn pos(c: usize) -> [f32; 3] {
    CORNERS[c].map(|v| v as f32)
}

fn edge_mid(e: usize) -> [f32; 3] {
    let (c, axis) = EDGES[e];
    let mut p = pos(c as usize);
    p[axis as usize] += 0.5;
    p
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Triangles (as edge indices) for every case.
fn generate() -> Vec<Vec<[u8; 3]>> {
    let mut table = Vec::with_capacity(256);
    for case in 0..256usize {
        let inside = |c: usize| (case >> c) & 1 == 1;
        // next[e] = the edge that follows e along the oriented iso-line.
        let mut next = [usize::MAX; 12];
        for axis in 0..3 {
            for side in 0..2 {
                let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
                let corner = |cu: usize, cv: usize| (side << axis) | (cu << u) | (cv << v);
                let ring = [corner(0, 0), corner(1, 0), corner(1, 1), corner(0, 1)];
                let mut normal = [0f32; 3];
                normal[axis] = if side == 1 { 1.0 } else { -1.0 };
                // Face edge k joins ring[k] and ring[k+1].
                let crossed: Vec<usize> = (0..4).filter(|&k| inside(ring[k]) != inside(ring[(k + 1) % 4])).collect();
                let mut segments: Vec<(usize, usize, usize)> = vec![]; // (edge a, edge b, an inside corner)
                match crossed.len() {
                    0 => {}
                    2 => {
                        let ea = edge_between(ring[crossed[0]], ring[(crossed[0] + 1) % 4]);
                        let eb = edge_between(ring[crossed[1]], ring[(crossed[1] + 1) % 4]);
                        let c_in = *ring.iter().find(|&&c| inside(c)).unwrap();
                        segments.push((ea, eb, c_in));
                    }
                    4 => {
                        for k in 0..4 {
                            if inside(ring[k]) {
                                let ea = edge_between(ring[(k + 3) % 4], ring[k]);
                                let eb = edge_between(ring[k], ring[(k + 1) % 4]);
                                segments.push((ea, eb, ring[k]));
                            }
                        }
                    }
                    _ => unreachable!("a face has an even number of crossings"),
                }
                for (ea, eb, c_in) in segments {
                    let (a, b) = (edge_mid(ea), edge_mid(eb));
                    let mid = [(a[0] + b[0]) * 0.5, (a[1] + b[1]) * 0.5, (a[2] + b[2]) * 0.5];
                    // (b - a) x n points to the inside side for the wanted direction.
                    let s = dot(cross(sub(b, a), normal), sub(pos(c_in), mid));
                    let (from, to) = if s > 0.0 { (ea, eb) } else { (eb, ea) };
                    assert_eq!(next[from], usize::MAX, "case {case}: edge {from} has two outgoing segments");
                    next[from] = to;
                }
            }
        }
        let mut tris = vec![];
        let mut seen = [false; 12];
        for start in 0..12 {
            if next[start] == usize::MAX || seen[start] {
                continue;
            }
            let mut lp = vec![];
            let mut e = start;
            while !seen[e] {
                seen[e] = true;
                lp.push(e);
                e = next[e];
                assert!(e != usize::MAX, "case {case}: open iso-line");
            }
            assert_eq!(e, start, "case {case}: loop does not close");
            for k in 1..lp.len() - 1 {
                tris.push([lp[0] as u8, lp[k] as u8, lp[k + 1] as u8]);
            }
        }
        table.push(tris);
    }
    table
}

static TABLE: OnceLock<Vec<Vec<[u8; 3]>>> = OnceLock::new();

/// The triangles (edge-index triples) of marching-cubes case `case`.
pub fn case_triangles(case: u8) -> &'static [[u8; 3]] {
    &TABLE.get_or_init(generate)[case as usize]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_basics() {
        assert!(case_triangles(0).is_empty());
        assert!(case_triangles(255).is_empty());
        assert_eq!(case_triangles(1).len(), 1);
        // Complementary single-corner cases have the same edges, opposite winding.
        let a = case_triangles(1)[0];
        let b = case_triangles(254)[0];
        let mut sa = a;
        sa.sort();
        let mut sb = b;
        sb.sort();
        assert_eq!(sa, sb);
        // Every crossed edge is used, and only crossed edges are.
        for case in 0..=255u8 {
            let mut used = [false; 12];
            for t in case_triangles(case) {
                for &e in t {
                    used[e as usize] = true;
                }
            }
            for (e, &(c, axis)) in EDGES.iter().enumerate() {
                let c1 = c as usize | (1 << axis);
                let crossed = ((case >> c) & 1) != ((case >> c1) & 1);
                assert_eq!(used[e], crossed, "case {case} edge {e}");
            }
        }
    }

    #[test]
    fn single_corner_triangle_faces_outside() {
        // Corner 0 inside: the normal must point away from the origin.
        let t = case_triangles(1)[0];
        let p = t.map(|e| edge_mid(e as usize));
        let n = cross(sub(p[1], p[0]), sub(p[2], p[0]));
        assert!(n[0] > 0.0 && n[1] > 0.0 && n[2] > 0.0);
    }
}
