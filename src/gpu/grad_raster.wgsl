// The per-pixel half of the differentiable render (src/render/grad/raster.rs) on the GPU:
// `forward` composites RGB + alpha front to back and keeps what the backward needs (final
// transmittance and last contributor per pixel); `backward` walks each tile's list back
// to front and writes one gradient slot per intersection, as the CPU does. One workgroup
// per 16x16 tile, one thread per pixel. Projection, binning and the per-Gaussian sums
// stay on the CPU (render::grad::TileRaster).
//
// Exactness: the same pixel set (`for_each_pixel`: extent rectangle, conic row span,
// sigma cut with 1e-3 slack) and the same arithmetic per pixel; a slot is the sum of the
// tile's pixels in a fixed two-level order (deterministic), the CPU sums them in pixel
// order, so the two agree up to float rounding.

struct Settings {
    size: vec4<u32>,   // width, height, tiles_x, 1 when an alpha gradient is given
    cut: vec4<f32>,    // max_alpha, alpha_threshold, transmittance_stop, unused
    bg: vec4<f32>,     // background rgb, unused
}

@group(0) @binding(0) var<uniform> rs: Settings;
// Per splat 3 vec4: (mean.xy, reach.xy), (conic a b c, opacity), (colour rgb, sigma_cut).
@group(0) @binding(1) var<storage, read_write> splats: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> items: array<u32>;     // splat per intersection, tile lists front to back
@group(0) @binding(3) var<storage, read_write> offsets: array<u32>;   // CSR: tile t is items[offsets[t] .. offsets[t + 1]]
@group(0) @binding(4) var<storage, read_write> pix: array<f32>;       // rgb (3 N), then final transmittance (N)
@group(0) @binding(5) var<storage, read_write> last: array<u32>;      // one past the list position of the last contributor
@group(0) @binding(6) var<storage, read_write> upstream: array<f32>;  // dL/d rgb (3 N), then dL/d alpha (N)
@group(0) @binding(7) var<storage, read_write> slots: array<f32>;     // 10 per intersection: mean 2, conic 3, colour 3, opacity, weight

const SLOT: u32 = 10u;
var<workgroup> red: array<f32, 2560>;   // SLOT x 256
var<workgroup> runs: array<f32, 160>;  // SLOT x 16 partial sums
var<workgroup> wg_mask: atomic<u32>;
var<workgroup> wg_mask_plain: u32;
var<workgroup> wg_max_last: atomic<u32>;
var<workgroup> wg_max_plain: u32;

struct Hit {
    hit: bool,
    dx: f32,
    dy: f32,
    vis: f32,
}

// Whether pixel (x, y) of the tile [x0, x1) x [y0, y1) lies inside splat `g`'s cut-off
// ellipse: `for_each_pixel` of raster.rs for one pixel.
fn covers(g: u32, x: u32, y: u32, x0: u32, y0: u32, x1: u32, y1: u32) -> Hit {
    var out = Hit(false, 0.0, 0.0, 0.0);
    let v0 = splats[3u * g];
    let v1 = splats[3u * g + 1u];
    let sigma_cut = splats[3u * g + 2u].w;
    let mean = v0.xy;
    let reach = v0.zw;
    let px_lo = max(ceil(mean.x - reach.x - 0.5), f32(x0));
    let px_hi = min(floor(mean.x + reach.x - 0.5), f32(x1) - 1.0);
    let py_lo = max(ceil(mean.y - reach.y - 0.5), f32(y0));
    let py_hi = min(floor(mean.y + reach.y - 0.5), f32(y1) - 1.0);
    let xf = f32(x);
    let yf = f32(y);
    if (px_hi < px_lo || py_hi < py_lo || xf < px_lo || xf > px_hi || yf < py_lo || yf > py_hi) {
        return out;
    }
    let ca = v1.x;
    let cb = v1.y;
    let cc = v1.z;
    if (!(ca > 0.0)) {
        return out;
    }
    let py = yf + 0.5;
    let dy = mean.y - py;
    let half_b = cb * dy;
    let disc = half_b * half_b - ca * (cc * dy * dy - 2.0 * sigma_cut);
    if (!(disc >= 0.0)) {
        return out;
    }
    let root = sqrt(disc);
    let dx_lo = (-half_b - root) / ca;
    let dx_hi = (-half_b + root) / ca;
    let x_lo = max(ceil(mean.x - dx_hi - 1.0), px_lo);
    let x_hi = min(floor(mean.x - dx_lo), px_hi);
    if (xf < x_lo || xf > x_hi) {
        return out;
    }
    let dx = mean.x - (xf + 0.5);
    let sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy;
    if (sigma < 0.0 || sigma > sigma_cut + 1e-3) {
        return out;
    }
    out.hit = true;
    out.dx = dx;
    out.dy = dy;
    out.vis = exp(-sigma);
    return out;
}

struct Tile {
    index: u32,
    x0: u32,
    y0: u32,
    x1: u32,
    y1: u32,
}

fn tile_of(wid: vec3<u32>, nwg: vec3<u32>) -> Tile {
    let tile = wid.x + wid.y * nwg.x;
    let tiles_x = rs.size.z;
    let x0 = (tile % tiles_x) * 16u;
    let y0 = (tile / tiles_x) * 16u;
    return Tile(tile, x0, y0, min(x0 + 16u, rs.size.x), min(y0 + 16u, rs.size.y));
}

@compute @workgroup_size(16, 16)
fn forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let w = rs.size.x;
    let h = rs.size.y;
    let ntiles = rs.size.z * ((h + 15u) / 16u);
    let t = tile_of(wid, nwg);
    let x = t.x0 + lid3.x;
    let y = t.y0 + lid3.y;
    if (t.index >= ntiles || x >= w || y >= h) {
        return;
    }
    let o0 = offsets[t.index];
    let o1 = offsets[t.index + 1u];
    var trans = 1.0;
    var col = vec3<f32>(0.0);
    var lst = 0u;
    for (var k = o0; k < o1; k++) {
        let g = items[k];
        let hit = covers(g, x, y, t.x0, t.y0, t.x1, t.y1);
        if (!hit.hit) {
            continue;
        }
        let a = min(splats[3u * g + 1u].w * hit.vis, rs.cut.x);
        if (a < rs.cut.y) {
            continue;
        }
        let next = trans * (1.0 - a);
        if (next <= rs.cut.z) {
            break;
        }
        col += splats[3u * g + 2u].xyz * (a * trans);
        trans = next;
        lst = k - o0 + 1u;
    }
    let n = w * h;
    let p = y * w + x;
    pix[3u * p] = col.x + trans * rs.bg.x;
    pix[3u * p + 1u] = col.y + trans * rs.bg.y;
    pix[3u * p + 2u] = col.z + trans * rs.bg.z;
    pix[3u * n + p] = trans;
    last[p] = lst;
}

@compute @workgroup_size(16, 16)
fn backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let w = rs.size.x;
    let h = rs.size.y;
    let ntiles = rs.size.z * ((h + 15u) / 16u);
    let t = tile_of(wid, nwg);
    if (t.index >= ntiles) {
        return;   // uniform: the whole workgroup leaves
    }
    let x = t.x0 + lid3.x;
    let y = t.y0 + lid3.y;
    let inside = x < w && y < h;
    let n = w * h;
    let p = select(0u, y * w + x, inside);
    let o0 = offsets[t.index];
    var trans = 1.0;
    var behind = vec3<f32>(0.0);
    var v_c = vec3<f32>(0.0);
    var v_tail = 0.0;
    var lst = 0u;
    if (inside) {
        trans = pix[3u * n + p];
        v_c = vec3<f32>(upstream[3u * p], upstream[3u * p + 1u], upstream[3u * p + 2u]);
        var va = 0.0;
        if (rs.size.w == 1u) {
            va = upstream[3u * n + p];
        }
        v_tail = trans * (va - dot(rs.bg.xyz, v_c));
        lst = last[p];
    }
    if (lid == 0u) {
        atomicStore(&wg_max_last, 0u);
    }
    workgroupBarrier();
    atomicMax(&wg_max_last, lst);
    workgroupBarrier();
    if (lid == 0u) {
        wg_max_plain = atomicLoad(&wg_max_last);
    }
    let max_last = workgroupUniformLoad(&wg_max_plain);
    let max_alpha = rs.cut.x;
    // Batches of up to 32 list positions, back to front. First every thread marks which of
    // the batch's splats it takes part in (that test does not depend on the running state),
    // then only those are walked, in order, each with one tree reduction.
    var end = max_last;
    while (end > 0u) {
        let len = min(32u, end);
        if (lid == 0u) {
            atomicStore(&wg_mask, 0u);
        }
        workgroupBarrier();
        var mine = 0u;
        if (inside) {
            for (var j = 0u; j < len; j++) {
                let k = end - 1u - j;
                if (k < lst) {
                    let g = items[o0 + k];
                    let hit = covers(g, x, y, t.x0, t.y0, t.x1, t.y1);
                    if (hit.hit && min(splats[3u * g + 1u].w * hit.vis, max_alpha) >= rs.cut.y) {
                        mine |= 1u << j;
                    }
                }
            }
        }
        atomicOr(&wg_mask, mine);
        workgroupBarrier();
        if (lid == 0u) {
            wg_mask_plain = atomicLoad(&wg_mask);
        }
        var rest = workgroupUniformLoad(&wg_mask_plain);
        while (rest != 0u) {
            let j = firstTrailingBit(rest);
            rest &= rest - 1u;
            let k = end - 1u - j;
            let g = items[o0 + k];
            var gm = vec2<f32>(0.0);
            var gconic = vec3<f32>(0.0);
            var gcol = vec3<f32>(0.0);
            var gop = 0.0;
            var gw = 0.0;
            if (((mine >> j) & 1u) == 1u) {
                let hit = covers(g, x, y, t.x0, t.y0, t.x1, t.y1);
                let v1 = splats[3u * g + 1u];
                let raw = v1.w * hit.vis;
                let a = min(raw, max_alpha);
                let color = splats[3u * g + 2u].xyz;
                let ra = 1.0 / (1.0 - a);
                let tr = trans * ra;
                trans = tr;
                let fac = a * tr;
                gcol = fac * v_c;
                // The CPU's order: the colour terms per channel, `behind` after its use.
                var v_a = v_tail * ra;
                v_a = v_a + (color.x * tr - behind.x * ra) * v_c.x;
                v_a = v_a + (color.y * tr - behind.y * ra) * v_c.y;
                v_a = v_a + (color.z * tr - behind.z * ra) * v_c.z;
                behind += color * fac;
                gw = fac;
                if (raw <= max_alpha) {
                    let v_sigma = -raw * v_a;
                    let dx = hit.dx;
                    let dy = hit.dy;
                    gconic = vec3<f32>(0.5 * dx * dx * v_sigma, dx * dy * v_sigma, 0.5 * dy * dy * v_sigma);
                    gm = vec2<f32>(v_sigma * (v1.x * dx + v1.y * dy), v_sigma * (v1.y * dx + v1.z * dy));
                    gop = hit.vis * v_a;
                }
            }
            // The sum over the tile's 256 pixels: 16 runs of 16 per component, then the
            // 16 run sums (fixed order: deterministic).
            red[lid] = gm.x;
            red[256u + lid] = gm.y;
            red[512u + lid] = gconic.x;
            red[768u + lid] = gconic.y;
            red[1024u + lid] = gconic.z;
            red[1280u + lid] = gcol.x;
            red[1536u + lid] = gcol.y;
            red[1792u + lid] = gcol.z;
            red[2048u + lid] = gop;
            red[2304u + lid] = gw;
            workgroupBarrier();
            if (lid < 16u * SLOT) {
                let base = (lid / 16u) * 256u + (lid % 16u) * 16u;
                var sum = 0.0;
                for (var i = 0u; i < 16u; i++) {
                    sum += red[base + i];
                }
                runs[lid] = sum;
            }
            workgroupBarrier();
            if (lid < SLOT) {
                var sum = 0.0;
                for (var i = 0u; i < 16u; i++) {
                    sum += runs[16u * lid + i];
                }
                slots[SLOT * (o0 + k) + lid] = sum;
            }
        }
        end -= len;
    }
}
