// Per-tile front-to-back compositing: `render_tile` of src/render/rasterize.rs per pixel
// (the same extent, conic-span and cut-off tests in the same order), one workgroup per
// tile, one thread per pixel, splats staged through workgroup memory 64 at a time.

struct Settings {
    size: vec4<u32>,   // width, height, tiles_x, depth model (0 plane, 1 centre, 2 peak)
    cut: vec4<f32>,    // max_alpha, alpha_threshold, transmittance_stop, mask_alpha
    bg: vec4<f32>,     // background rgb; w: alt depth model (-1: none)
}

@group(0) @binding(0) var<uniform> rs: Settings;
@group(0) @binding(1) var<storage, read> splats: array<vec4<f32>>;   // 9 per Gaussian
@group(0) @binding(2) var<storage, read> vals: array<u32>;           // sorted Gaussian indices
@group(0) @binding(3) var<storage, read> tile_ranges: array<u32>;    // start, end per tile
@group(0) @binding(4) var<storage, read_write> out: array<f32>;      // planes, see below

const BATCH: u32 = 64u;
var<workgroup> stage: array<vec4<f32>, 576>;   // BATCH x 9
var<workgroup> wg_range: vec2<u32>;
var<workgroup> wg_done: atomic<u32>;
var<workgroup> wg_done_count: u32;

fn depth_at(s: u32, px: f32, py: f32, model: u32) -> f32 {
    let z = stage[s + 2u].y;
    let zl = stage[s + 2u].z;
    if (model == 1u) {
        return z;
    }
    if (model == 0u) {
        let pl = stage[s + 4u];
        let den = pl.y * px + pl.z * py + pl.w;
        if (den < -1e-6) {
            return clamp(pl.x / den, z - zl, z + zl);
        }
        return z;
    }
    let c0 = stage[s + 6u];
    let c1 = stage[s + 7u];
    let c2 = stage[s + 8u];
    // c = [c0.xyzw, c1.xyzw, c2.xyzw] = coefficients 0..11
    let w = vec3<f32>(c0.x * px + c0.w * py + c1.z, c0.y * px + c1.x * py + c1.w, c0.z * px + c1.y * py + c2.x);
    let ww = w.x * w.x + w.y * w.y + w.z * w.z;
    let wm = w.x * c2.y + w.y * c2.z + w.z * c2.w;
    if (ww > 1e-20) {
        return clamp(wm / ww, z - zl, z + zl);
    }
    return z;
}

@compute @workgroup_size(16, 16)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let tile = wid.x + wid.y * nwg.x;
    let w = rs.size.x;
    let h = rs.size.y;
    let tiles_x = rs.size.z;
    let tiles_y = (h + 15u) / 16u;
    let ntiles = tiles_x * tiles_y;
    if (lid == 0u) {
        if (tile < ntiles) {
            wg_range = vec2<u32>(tile_ranges[2u * tile], tile_ranges[2u * tile + 1u]);
        } else {
            wg_range = vec2<u32>(0u, 0u);
        }
    }
    let range = workgroupUniformLoad(&wg_range);
    let tx = tile % tiles_x;
    let ty = tile / tiles_x;
    let x0 = tx * 16u;
    let y0 = ty * 16u;
    let x = x0 + lid3.x;
    let y = y0 + lid3.y;
    let x1 = min(x0 + 16u, w);
    let y1 = min(y0 + 16u, h);
    var done = tile >= ntiles || x >= w || y >= h;
    let px = f32(x) + 0.5;
    let py = f32(y) + 0.5;
    let model = rs.size.w;
    let alt = rs.bg.w;
    var trans = 1.0;
    var rgb = vec3<f32>(0.0);
    var dsum = 0.0;
    var dmed = 0.0;
    var dalt = 0.0;
    var nsum = vec3<f32>(0.0);
    for (var start = range.x; start < range.y; start += BATCH) {
        // Stop the tile once every pixel is done (gsplat does the same).
        if (lid == 0u) {
            atomicStore(&wg_done, 0u);
        }
        workgroupBarrier();
        if (done) {
            atomicAdd(&wg_done, 1u);
        }
        workgroupBarrier();
        if (lid == 0u) {
            wg_done_count = atomicLoad(&wg_done);
        }
        if (workgroupUniformLoad(&wg_done_count) == 256u) {
            break;
        }
        if (lid < BATCH && start + lid < range.y) {
            let g = vals[start + lid];
            for (var k = 0u; k < 9u; k++) {
                stage[9u * lid + k] = splats[9u * g + k];
            }
        }
        workgroupBarrier();
        let count = min(BATCH, range.y - start);
        for (var j = 0u; j < count; j++) {
            if (done) {
                break;
            }
            let s = 9u * j;
            let v0 = stage[s];
            let mean = v0.xy;
            let rad = v0.zw;
            let px_lo = max(ceil(mean.x - rad.x - 0.5), f32(x0));
            let px_hi = min(floor(mean.x + rad.x - 0.5), f32(x1) - 1.0);
            let py_lo = max(ceil(mean.y - rad.y - 0.5), f32(y0));
            let py_hi = min(floor(mean.y + rad.y - 0.5), f32(y1) - 1.0);
            let xf = f32(x);
            let yf = f32(y);
            if (px_hi < px_lo || py_hi < py_lo || xf < px_lo || xf > px_hi || yf < py_lo || yf > py_hi) {
                continue;
            }
            let v1 = stage[s + 1u];
            let ca = v1.x;
            let cb = v1.y;
            let cc = v1.z;
            let opacity = v1.w;
            let sigma_cut = stage[s + 2u].x;
            let dy = mean.y - py;
            let half_b = cb * dy;
            let disc = half_b * half_b - ca * (cc * dy * dy - 2.0 * sigma_cut);
            if (!(disc >= 0.0) || !(ca > 0.0)) {
                continue;
            }
            let root = sqrt(disc);
            let dx_lo = (-half_b - root) / ca;
            let dx_hi = (-half_b + root) / ca;
            let x_lo = max(ceil(mean.x - dx_hi - 1.0), px_lo);
            let x_hi = min(floor(mean.x - dx_lo), px_hi);
            if (xf < x_lo || xf > x_hi) {
                continue;
            }
            let dx = mean.x - px;
            let sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy;
            if (sigma < 0.0 || sigma > sigma_cut + 1e-3) {
                continue;
            }
            let alpha = min(opacity * exp(-sigma), rs.cut.x);
            if (alpha < rs.cut.y) {
                continue;
            }
            let next_t = trans * (1.0 - alpha);
            if (next_t <= rs.cut.z) {
                done = true;
                continue;
            }
            let wgt = alpha * trans;
            rgb += stage[s + 3u].xyz * wgt;
            let z = depth_at(s, px, py, model);
            dsum += z * wgt;
            nsum += stage[s + 5u].xyz * wgt;
            if (trans > 0.5 && next_t <= 0.5) {
                dmed = z;
                if (alt >= 0.0) {
                    dalt = depth_at(s, px, py, u32(alt));
                }
            }
            trans = next_t;
        }
    }
    if (tile >= ntiles || x >= w || y >= h) {
        return;
    }
    // Planes: rgb (3N), alpha, expected depth, median depth, alt median depth, normal (3N), mask.
    let n = w * h;
    let p = y * w + x;
    let a = 1.0 - trans;
    out[3u * p] = rgb.x + trans * rs.bg.x;
    out[3u * p + 1u] = rgb.y + trans * rs.bg.y;
    out[3u * p + 2u] = rgb.z + trans * rs.bg.z;
    out[3u * n + p] = a;
    var d_exp = 0.0;
    var nrm = vec3<f32>(0.0);
    if (a > 0.0) {
        d_exp = dsum / a;
        let len = sqrt(nsum.x * nsum.x + nsum.y * nsum.y + nsum.z * nsum.z);
        let rcp = 1.0 / len;
        if (len > 0.0 && rcp < 3.4e38) {
            nrm = nsum * rcp;
        }
    }
    out[4u * n + p] = d_exp;
    out[5u * n + p] = dmed;
    out[6u * n + p] = dalt;
    out[7u * n + 3u * p] = nrm.x;
    out[7u * n + 3u * p + 1u] = nrm.y;
    out[7u * n + 3u * p + 2u] = nrm.z;
    out[10u * n + p] = select(0.0, 1.0, a >= rs.cut.w && dmed > 0.0);
}
