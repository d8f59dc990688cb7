// Tile binning: prefix sums of the per-Gaussian tile counts, (tile, depth) keys for every
// Gaussian-tile pair (in scene-index order), and each tile's range in the list once
// `radix.wgsl` has sorted it (stably: ties stay in index order, as the CPU's depth key
// breaks them).

struct Params {
    n: u32,      // elements (scan; emit: Gaussians; ranges: the key count)
    a: u32,      // emit: tiles_x
    b: u32,
    c: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> data: array<u32>;   // scan: values; emit/ranges: offsets
@group(0) @binding(2) var<storage, read_write> aux: array<u32>;    // scan: block sums; emit: rects as u32 x4
@group(0) @binding(3) var<storage, read_write> keys: array<vec2<u32>>;
@group(0) @binding(4) var<storage, read_write> vals: array<u32>;
@group(0) @binding(5) var<storage, read_write> extra: array<u32>;  // emit: the splats (36 words each, z bits at 9); ranges: tile starts and ends (2 per tile)

var<workgroup> tmp: array<u32, 256>;

fn flat(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

// Exclusive scan of each 256-element block of `data[..n]`; block totals into `aux`.
@compute @workgroup_size(256)
fn scan_blocks(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let blk = flat(wid, nwg);
    let g = blk * 256u + lid;
    var v = 0u;
    if (g < params.n) {
        v = data[g];
    }
    tmp[lid] = v;
    workgroupBarrier();
    for (var off = 1u; off < 256u; off = off * 2u) {
        var t = 0u;
        if (lid >= off) {
            t = tmp[lid - off];
        }
        workgroupBarrier();
        tmp[lid] = tmp[lid] + t;
        workgroupBarrier();
    }
    if (g < params.n) {
        data[g] = tmp[lid] - v;
    }
    if (lid == 255u) {
        aux[blk] = tmp[255];
    }
}

// Adds each block's scanned total to its elements.
@compute @workgroup_size(256)
fn add_sums(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let blk = flat(wid, nwg);
    let g = blk * 256u + lid;
    if (g < params.n) {
        data[g] = data[g] + aux[blk];
    }
}

// One thread per Gaussian: its tile keys at its offset.
@compute @workgroup_size(256)
fn emit(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg) * 256u + lid;
    if (i >= params.n) {
        return;
    }
    let r0 = aux[4u * i];
    let r1 = aux[4u * i + 1u];
    let r2 = aux[4u * i + 2u];
    let r3 = aux[4u * i + 3u];
    var off = data[i];
    let z = extra[36u * i + 9u];
    for (var ty = r2; ty < r3; ty++) {
        for (var tx = r0; tx < r1; tx++) {
            keys[off] = vec2<u32>(ty * params.a + tx, z);
            vals[off] = i;
            off++;
        }
    }
}

// Each tile's [start, end) in the sorted keys (untouched tiles keep the cleared 0, 0).
@compute @workgroup_size(256)
fn ranges(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let k = flat(wid, nwg) * 256u + lid;
    if (k >= params.n) {
        return;
    }
    let t = keys[k].x;
    if (k == 0u || keys[k - 1u].x != t) {
        extra[2u * t] = k;
    }
    if (k + 1u == params.n || keys[k + 1u].x != t) {
        extra[2u * t + 1u] = k + 1u;
    }
}
