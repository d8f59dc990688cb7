// Stable least-significant-digit radix sort of `(tile, depth bits)` keys with a `u32`
// value, 4 bits per pass (16 digits). The pairs come out of `emit` in scene-index order,
// so a stable sort of the 64-bit key leaves equal keys in index order: the same order as
// the CPU's `(tile, depth, index)` key.
//
// One pass is three steps over blocks of BLOCK = 256 threads x ITEMS keys:
// `radix_count` writes each block's digit counts digit-major (`hist[d * blocks + b]`), an
// exclusive scan of `hist` (bin.wgsl's `scan_blocks` / `add_sums`) turns them into each
// (digit, block)'s first output slot, and `radix_scatter` moves every key to its slot plus
// its rank among the block's earlier keys of the same digit. Ranks come from packed 16-bit
// counters (16 digits in 8 words per thread), scanned across the workgroup: a block holds
// 8192 keys, so a counter never overflows. ITEMS = 32 keys per thread: workgroup barriers
// are the scan's cost (and very dear on lavapipe, where 4 keys per thread sorted 4.5x
// slower), and a 10M-pair frame still makes 1200 workgroups.

struct Params {
    n: u32,      // keys
    shift: u32,  // bit offset of the digit in the 64-bit key (0..28: depth word, 32..60: tile word)
    blocks: u32, // ceil(n / (256 * ITEMS))
    c: u32,
}

const ITEMS: u32 = 32u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> hist: array<u32>;
@group(0) @binding(2) var<storage, read_write> keys_in: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read_write> vals_in: array<u32>;
@group(0) @binding(4) var<storage, read_write> keys_out: array<vec2<u32>>;
@group(0) @binding(5) var<storage, read_write> vals_out: array<u32>;

// Per thread, then (scanned in place) the packed counts of all earlier threads.
var<workgroup> counts: array<array<u32, 8>, 256>;
var<workgroup> totals: array<u32, 8>;

fn flat(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

fn digit_of(k: vec2<u32>) -> u32 {
    if (params.shift >= 32u) {
        return (k.x >> (params.shift - 32u)) & 15u;
    }
    return (k.y >> params.shift) & 15u;
}

// Counter `d` (0..16) of packed counts.
fn get16(c: array<u32, 8>, d: u32) -> u32 {
    var cc = c;
    return (cc[d >> 1u] >> ((d & 1u) * 16u)) & 0xffffu;
}

// The thread's own packed digit counts.
var<private> mine: array<u32, 8>;

// Counts the digits of the thread's ITEMS keys (thread `lid` owns keys
// `base + lid * ITEMS ..`, so thread order is key order) into `mine`, then scans the
// threads' counts (Hillis-Steele, in place): afterwards `counts[lid]` holds the counts
// of all earlier threads' keys and `totals` the block's.
fn rank_block(lid: u32, base: u32) {
    for (var w = 0u; w < 8u; w++) {
        mine[w] = 0u;
    }
    for (var t = 0u; t < ITEMS; t++) {
        let i = base + lid * ITEMS + t;
        if (i < params.n) {
            let d = digit_of(keys_in[i]);
            mine[d >> 1u] += 1u << ((d & 1u) * 16u);
        }
    }
    counts[lid] = mine;
    workgroupBarrier();
    for (var off = 1u; off < 256u; off = off * 2u) {
        var v = counts[lid];
        if (lid >= off) {
            var o = counts[lid - off];
            for (var w = 0u; w < 8u; w++) {
                v[w] += o[w];
            }
        }
        workgroupBarrier();
        counts[lid] = v;
        workgroupBarrier();
    }
    // Inclusive -> exclusive.
    var ex = counts[lid];
    for (var w = 0u; w < 8u; w++) {
        ex[w] -= mine[w];
    }
    workgroupBarrier();
    if (lid == 255u) {
        totals = counts[255];
    }
    counts[lid] = ex;
    workgroupBarrier();
}

// Each block's digit counts, digit-major.
@compute @workgroup_size(256)
fn radix_count(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let blk = flat(wid, nwg);
    // Uniform per workgroup: a padding workgroup of the 2-D grid does nothing.
    if (blk >= params.blocks) {
        return;
    }
    rank_block(lid, blk * 256u * ITEMS);
    if (lid < 16u) {
        hist[lid * params.blocks + blk] = get16(totals, lid);
    }
}

// Every key to its slot: the scanned (digit, block) offset plus its rank in the block.
@compute @workgroup_size(256)
fn radix_scatter(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let blk = flat(wid, nwg);
    if (blk >= params.blocks) {
        return;
    }
    let base = blk * 256u * ITEMS;
    rank_block(lid, base);
    var seen = counts[lid];
    for (var t = 0u; t < ITEMS; t++) {
        let i = base + lid * ITEMS + t;
        if (i < params.n) {
            let k = keys_in[i];
            let d = digit_of(k);
            let slot = hist[d * params.blocks + blk] + get16(seen, d);
            seen[d >> 1u] += 1u << ((d & 1u) * 16u);
            keys_out[slot] = k;
            vals_out[slot] = vals_in[i];
        }
    }
}
