// Tile binning: prefix sums of the per-Gaussian tile counts, (tile, depth) keys for every
// Gaussian-tile pair, a bitonic sort of the keys (ties broken by the scene index, as the
// CPU's depth key does), and each tile's range in the sorted list.

struct Params {
    n: u32,      // elements (scan, emit, ranges, pad: the key count M; sort: padded size)
    a: u32,      // sort: j; pad: padded size; emit: tiles_x
    b: u32,      // sort: k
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

// Keys past the last pair sort last.
@compute @workgroup_size(256)
fn pad(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg) * 256u + lid + params.n;
    if (i >= params.a) {
        return;
    }
    keys[i] = vec2<u32>(0xffffffffu, 0xffffffffu);
    vals[i] = 0xffffffffu;
}

fn greater(ka: vec2<u32>, va: u32, kb: vec2<u32>, vb: u32) -> bool {
    if (ka.x != kb.x) {
        return ka.x > kb.x;
    }
    if (ka.y != kb.y) {
        return ka.y > kb.y;
    }
    return va > vb;
}

// One compare-exchange step (j, k) of the bitonic network over `params.n` (a power of two).
@compute @workgroup_size(256)
fn sort_step(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = flat(wid, nwg) * 256u + lid;
    if (i >= params.n) {
        return;
    }
    let l = i ^ params.a;
    if (l <= i) {
        return;
    }
    let ka = keys[i];
    let kb = keys[l];
    let va = vals[i];
    let vb = vals[l];
    let up = (i & params.b) == 0u;
    if (greater(ka, va, kb, vb) == up) {
        keys[i] = kb;
        keys[l] = ka;
        vals[i] = vb;
        vals[l] = va;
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

var<workgroup> lk: array<vec2<u32>, 512>;
var<workgroup> lv: array<u32, 512>;

// The steps j < 512 of the bitonic network inside one 512-element chunk, in workgroup
// memory: for stage k (`params.b`) the steps j = `params.a`, ..., 1; with `params.c` = 1
// every stage k = 2, ..., min(512, n) (the network's start).
@compute @workgroup_size(256)
fn sort_local(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let base = flat(wid, nwg) * 512u;
    // n is a power of two >= 2; a chunk past it does nothing (uniform per workgroup).
    if (base >= params.n) {
        return;
    }
    let size = min(512u, params.n);
    for (var q = lid; q < size; q += 256u) {
        lk[q] = keys[base + q];
        lv[q] = vals[base + q];
    }
    workgroupBarrier();
    var k_lo = params.b;
    var k_hi = params.b;
    if (params.c == 1u) {
        k_lo = 2u;
        k_hi = size;
    }
    for (var k = k_lo; k <= k_hi; k = k * 2u) {
        var j = params.a;
        if (params.c == 1u) {
            j = k / 2u;
        }
        for (; j > 0u; j = j / 2u) {
            if (lid < size / 2u) {
                // The pair (i, i + j) with bit j of i clear.
                let i = (lid / j) * 2u * j + (lid % j);
                let l = i + j;
                let up = ((base + i) & k) == 0u;
                if (greater(lk[i], lv[i], lk[l], lv[l]) == up) {
                    let tk = lk[i];
                    let tv = lv[i];
                    lk[i] = lk[l];
                    lv[i] = lv[l];
                    lk[l] = tk;
                    lv[l] = tv;
                }
            }
            workgroupBarrier();
        }
    }
    for (var q = lid; q < size; q += 256u) {
        keys[base + q] = lk[q];
        vals[base + q] = lv[q];
    }
}
