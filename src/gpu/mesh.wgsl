// Marching cubes over TSDF blocks: the same cubes, cases, false-surface test, triangle
// order and vertex interpolation as `mesh_block` in src/fusion/mesher.rs.
// One workgroup per block; thread t owns the cube row (y, z) = (t % 8, t / 8), x = 0..7
// ascending, so triangles come out in the CPU's order (z, then y, then x).
// Two entry points: `count` writes each block's triangle count, `emit` writes the
// triangles at the offsets the CPU computed from the counts (prefix sums).
// `TABLE_WORDS` (words per case in the packed triangle table) is prepended by the host.

struct Params {
    // min weight, max crossing jump, -, -
    settings: vec4<f32>,
    // end and first of the work items this dispatch covers, -, -
    items: vec4<u32>,
    // EDGES: base corner | axis << 8, 12 entries
    edges: array<vec4<u32>, 3>,
    // Per case TABLE_WORDS words of 4-bit fields: the triangle count, then 3 edges per
    // triangle.
    table: array<vec4<u32>, TABLE_VEC4S>,
}

@group(0) @binding(0) var<uniform> params: Params;
// Per item 3 vec4s: block key xyz (w unused), then the slots in `pool` of the block and
// its seven positive neighbours by offset bits x | 2y | 4z (-1: absent).
@group(0) @binding(1) var<storage, read_write> work: array<vec4<i32>>;
// Blocks of 3072 floats: sdf 512, weight 512, then r, g, b, colour weight per voxel (512 x 4).
@group(0) @binding(2) var<storage, read_write> pool: array<f32>;
@group(0) @binding(3) var<storage, read_write> counts: array<u32>;
@group(0) @binding(4) var<storage, read_write> offsets: array<u32>;
// Per triangle 15 words: per vertex the padded edge code ((x + 9 (y + 9 z)) * 3 + axis),
// the interpolation parameter t (f32 bits) and the colour (3 x f32 bits).
@group(0) @binding(5) var<storage, read_write> tris: array<u32>;

const P: u32 = 9u;
const FLOATS: u32 = 3072u;

var<workgroup> f_sdf: array<f32, 729>;
var<workgroup> f_obs: array<u32, 729>;
var<workgroup> prefix: array<u32, 64>;
// bit 0: some observed voxel is negative, bit 1: some is not (both: a surface may cross)
var<workgroup> signs: atomic<u32>;

fn item_index(wid: vec3<u32>) -> u32 {
    return params.items.y + wid.x + wid.y * 65535u;
}

fn slot_of(item: u32, d: u32) -> i32 {
    let v = work[item * 3u + 1u + d / 4u];
    return v[d % 4u];
}

fn table_field(case_: u32, i: u32) -> u32 {
    let word = case_ * TABLE_WORDS + i / 8u;
    let v = params.table[word / 4u];
    return (v[word % 4u] >> ((i % 8u) * 4u)) & 15u;
}

fn edge_base(e: u32) -> u32 {
    return params.edges[e / 4u][e % 4u] & 255u;
}

fn edge_axis(e: u32) -> u32 {
    return params.edges[e / 4u][e % 4u] >> 8u;
}

fn pidx(x: u32, y: u32, z: u32) -> u32 {
    return x + P * (y + P * z);
}

fn corner(c: u32) -> vec3<u32> {
    return vec3<u32>(c & 1u, (c >> 1u) & 1u, (c >> 2u) & 1u);
}

// Loads the padded 9^3 field of `item` into workgroup memory (sdf, observed flag).
fn load_field(item: u32, t: u32) {
    let min_weight = params.settings.x;
    for (var i = t; i < 729u; i += 64u) {
        let x = i % P;
        let y = (i / P) % P;
        let z = i / (P * P);
        let d = u32(x >= 8u) | (u32(y >= 8u) << 1u) | (u32(z >= 8u) << 2u);
        let slot = slot_of(item, d);
        var s = 0.0;
        var o = 0u;
        if (slot >= 0) {
            let v = (x % 8u) + 8u * ((y % 8u) + 8u * (z % 8u));
            let base = u32(slot) * FLOATS;
            let w = pool[base + 512u + v];
            if (w >= min_weight && w > 0.0) {
                s = pool[base + v];
                o = 1u;
            }
        }
        f_sdf[i] = s;
        f_obs[i] = o;
        if (o == 1u) {
            atomicOr(&signs, select(2u, 1u, s < 0.0));
        }
    }
}

// Loads `item`'s field (every thread of the workgroup calls it) and says, the same for
// every thread, whether an observed sign change exists in it (without one no cube has
// triangles; the CPU mesher skips such blocks the same way).
fn load_crossing_field(item: u32, t: u32) -> bool {
    if (t == 0u) {
        atomicStore(&signs, 0u);
    }
    workgroupBarrier();
    load_field(item, t);
    workgroupBarrier();
    return workgroupUniformLoad(&signs) == 3u;
}

// The case of cube (x, y, z) (0 when a corner is unobserved or no edge crosses) after
// the false-surface test, and its corner values.
struct Cube {
    case_: u32,
    f: array<f32, 8>,
}

fn cube_at(x: u32, y: u32, z: u32) -> Cube {
    var c: Cube;
    c.case_ = 0u;
    var all_obs = 1u;
    for (var k = 0u; k < 8u; k++) {
        let o = corner(k);
        let p = pidx(x + o.x, y + o.y, z + o.z);
        all_obs &= f_obs[p];
        c.f[k] = f_sdf[p];
        c.case_ |= u32(c.f[k] < 0.0) << k;
    }
    if (all_obs == 0u || c.case_ == 0u || c.case_ == 255u) {
        c.case_ = 0u;
        return c;
    }
    let n = table_field(c.case_, 0u);
    for (var i = 0u; i < 3u * n; i++) {
        let e = table_field(c.case_, 1u + i);
        let c0 = edge_base(e);
        let c1 = c0 | (1u << edge_axis(e));
        if (abs(c.f[c0] - c.f[c1]) > params.settings.y) {
            c.case_ = 0u;
            return c;
        }
    }
    return c;
}

fn row_triangles(y: u32, z: u32) -> u32 {
    var n = 0u;
    for (var x = 0u; x < 8u; x++) {
        var c = cube_at(x, y, z);
        if (c.case_ != 0u) {
            n += table_field(c.case_, 0u);
        }
    }
    return n;
}

@compute @workgroup_size(64)
fn count(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let item = item_index(wid);
    if (item >= params.items.x) {
        return;
    }
    if (!load_crossing_field(item, t)) {
        if (t == 0u) {
            counts[item] = 0u;
        }
        return;
    }
    prefix[t] = row_triangles(t % 8u, t / 8u);
    workgroupBarrier();
    if (t == 0u) {
        var total = 0u;
        for (var i = 0u; i < 64u; i++) {
            total += prefix[i];
        }
        counts[item] = total;
    }
}

// Colour of the voxel at padded coordinates (x, y, z) (zero when its block is absent).
fn color_at(item: u32, x: u32, y: u32, z: u32) -> vec3<f32> {
    let d = u32(x >= 8u) | (u32(y >= 8u) << 1u) | (u32(z >= 8u) << 2u);
    let slot = slot_of(item, d);
    if (slot < 0) {
        return vec3<f32>(0.0);
    }
    let v = (x % 8u) + 8u * ((y % 8u) + 8u * (z % 8u));
    let b = u32(slot) * FLOATS + 1024u + 4u * v;
    return vec3<f32>(pool[b], pool[b + 1u], pool[b + 2u]);
}

@compute @workgroup_size(64)
fn emit(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let item = item_index(wid);
    if (item >= params.items.x) {
        return;
    }
    if (!load_crossing_field(item, t)) {
        return;
    }
    let y = t % 8u;
    let z = t / 8u;
    prefix[t] = row_triangles(y, z);
    workgroupBarrier();
    var at = offsets[item];
    for (var i = 0u; i < t; i++) {
        at += prefix[i];
    }
    for (var x = 0u; x < 8u; x++) {
        var c = cube_at(x, y, z);
        if (c.case_ == 0u) {
            continue;
        }
        let n = table_field(c.case_, 0u);
        for (var k = 0u; k < 3u * n; k++) {
            let e = table_field(c.case_, 1u + k);
            let c0 = edge_base(e);
            let axis = edge_axis(e);
            let c1 = c0 | (1u << axis);
            let o0 = corner(c0);
            let o1 = corner(c1);
            let f0 = c.f[c0];
            let f1 = c.f[c1];
            let s = clamp(f0 / (f0 - f1), 0.0, 1.0);
            let e0 = vec3<u32>(x, y, z) + o0;
            let e1 = vec3<u32>(x, y, z) + o1;
            let ca = color_at(item, e0.x, e0.y, e0.z);
            let cb = color_at(item, e1.x, e1.y, e1.z);
            let col = ca + (cb - ca) * s;
            let w = (at + k / 3u) * 15u + (k % 3u) * 5u;
            tris[w] = pidx(e0.x, e0.y, e0.z) * 3u + axis;
            tris[w + 1u] = bitcast<u32>(s);
            tris[w + 2u] = bitcast<u32>(col.x);
            tris[w + 3u] = bitcast<u32>(col.y);
            tris[w + 4u] = bitcast<u32>(col.z);
        }
        at += n;
    }
}
