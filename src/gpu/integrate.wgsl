// TSDF integration of one view into the touched blocks: the same arithmetic, in the same
// order, as `integrate_block` in src/fusion/tsdf.rs (see the comments there).
// One workgroup per touched block; thread t owns the voxel row (ly, lz) = (t % 8, t / 8).

struct View {
    col0: vec4<f32>,     // world-to-camera rotation, columns
    col1: vec4<f32>,
    col2: vec4<f32>,
    trans: vec4<f32>,    // world-to-camera translation
    intr: vec4<f32>,     // fx, fy, cx, cy (pixels)
    size: vec4<u32>,     // width, height, flags (1: colour, 2: bilinear, 4: pixel weights), space (0 identity, 1 contracted)
    band: vec4<f32>,     // voxel size, truncation, max weight, depth_min
    band2: vec4<f32>,    // depth_max, contracted radius, mesh weight bound, -
    centre: vec4<f32>,   // contracted centre
    work: vec4<u32>,     // number of work items, -, -, -
}

const VOXELS: u32 = 512u;
const FLOATS: u32 = 3072u;   // sdf 512, weight 512, then r, g, b, colour weight per voxel (512 x 4)
const N_MAX: f32 = 1.9999;

@group(0) @binding(0) var<uniform> view: View;
@group(0) @binding(1) var<storage, read> depth: array<f32>;
@group(0) @binding(2) var<storage, read> color: array<f32>;
@group(0) @binding(3) var<storage, read> work: array<vec4<i32>>;   // block key xyz, slot in this page
@group(0) @binding(4) var<storage, read_write> pool: array<f32>;
@group(0) @binding(5) var<storage, read_write> result: array<u32>;  // per item: voxels updated, neighbour mask
@group(0) @binding(6) var<storage, read> pixel_weight: array<f32>;   // H x W (flag 4), else unused

var<workgroup> wg_count: atomic<u32>;
var<workgroup> wg_mask: atomic<u32>;

fn to_camera(p: vec3<f32>) -> vec3<f32> {
    return view.col0.xyz * p.x + view.col1.xyz * p.y + view.col2.xyz * p.z + view.trans.xyz;
}

fn valid(d: f32) -> bool {
    return d > view.band.w && d <= view.band2.x;
}

// Max-norm of the normalised offset from the contracted region's centre.
fn offset_norm(q: vec3<f32>) -> f32 {
    let u = abs((q - view.centre.xyz) / view.band2.y);
    return max(u.x, max(u.y, u.z));
}

fn to_world(q: vec3<f32>) -> vec3<f32> {
    let u = (q - view.centre.xyz) / view.band2.y;
    let n = max(abs(u.x), max(abs(u.y), abs(u.z)));
    if (n <= 1.0) {
        return q;
    }
    let r = 1.0 / (2.0 - min(n, N_MAX));
    return view.centre.xyz + u * (view.band2.y * r / n);
}

fn scale_at(q: vec3<f32>) -> f32 {
    let n = offset_norm(q);
    if (n <= 1.0) {
        return 1.0;
    }
    let r = 1.0 / (2.0 - min(n, N_MAX));
    return r * r;
}

fn bilinear(u: f32, v: f32, nearest: f32) -> f32 {
    let w = i32(view.size.x);
    let h = i32(view.size.y);
    let fu = u - 0.5;
    let fv = v - 0.5;
    let x0 = i32(floor(fu));
    let y0 = i32(floor(fv));
    if (x0 < 0 || y0 < 0 || x0 + 1 >= w || y0 + 1 >= h) {
        return nearest;
    }
    let tx = fu - f32(x0);
    let ty = fv - f32(y0);
    let i = u32(y0 * w + x0);
    let wu = u32(w);
    let q0 = depth[i];
    let q1 = depth[i + 1u];
    let q2 = depth[i + wu];
    let q3 = depth[i + wu + 1u];
    let lo = min(min(q0, q1), min(q2, q3));
    let hi = max(max(q0, q1), max(q2, q3));
    if (!(valid(lo) && valid(hi)) || hi - lo > view.band.y) {
        return nearest;
    }
    let top = q0 + (q1 - q0) * tx;
    let bot = q2 + (q3 - q2) * tx;
    return top + (bot - top) * ty;
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let item = wid.x + wid.y * nwg.x;
    if (item >= view.work.x) {
        return;
    }
    if (t == 0u) {
        atomicStore(&wg_count, 0u);
        atomicStore(&wg_mask, 0u);
    }
    workgroupBarrier();
    let wk = work[item];
    let base = vec3<i32>(wk.x, wk.y, wk.z) * 8;
    let slot = u32(wk.w);
    let vs = view.band.x;
    let trunc = view.band.y;
    let max_weight = view.band.z;
    let fx = view.intr.x;
    let fy = view.intr.y;
    let cx = view.intr.z;
    let cy = view.intr.w;
    let w = view.size.x;
    let h = view.size.y;
    let has_color = (view.size.z & 1u) != 0u;
    let use_bilinear = (view.size.z & 2u) != 0u;
    let has_weight = (view.size.z & 4u) != 0u;
    let ly = i32(t % 8u);
    let lz = i32(t / 8u);
    let lo = vec3<f32>(base) * vs;
    let hi = vec3<f32>(base + vec3<i32>(7)) * vs;
    var warped = false;
    if (view.size.w == 1u) {
        let m = max(abs(lo - view.centre.xyz), abs(hi - view.centre.xyz));
        warped = !(max(m.x, max(m.y, m.z)) <= view.band2.y);
    }
    let origin = to_camera(lo);
    let ax = view.col0.xyz * vs;
    let ay = view.col1.xyz * vs;
    let az = view.col2.xyz * vs;
    let row = origin + ay * f32(ly) + az * f32(lz);
    let block_at = slot * FLOATS;
    var count = 0u;
    var mask = 0u;
    for (var lx = 0; lx < 8; lx++) {
        let i = u32(lx + 8 * (ly + 8 * lz));
        var p: vec3<f32>;
        var inv_scale = 1.0;
        if (warped) {
            let q = vec3<f32>(base + vec3<i32>(lx, ly, lz)) * vs;
            inv_scale = 1.0 / scale_at(q);
            p = to_camera(to_world(q));
        } else {
            p = row + ax * f32(lx);
        }
        var sdf = pool[block_at + i];
        var wt = pool[block_at + VOXELS + i];
        let rgbw = block_at + 2u * VOXELS + 4u * i;
        var col = vec3<f32>(pool[rgbw], pool[rgbw + 1u], pool[rgbw + 2u]);
        var cw = pool[rgbw + 3u];
        let front = p.z > 1e-6;
        let inv_z = 1.0 / max(p.z, 1e-6);
        let xn = p.x * inv_z;
        let yn = p.y * inv_z;
        let u = fx * xn + cx;
        let v = fy * yn + cy;
        let fu = floor(u);
        let fv = floor(v);
        let inside = front && fu >= 0.0 && fv >= 0.0 && fu < f32(w) && fv < f32(h);
        var changed = false;
        var seen = false;
        if (inside) {
            let pix = u32(fv) * w + u32(fu);
            let d_near = depth[pix];
            var wp = 1.0;
            if (has_weight) {
                wp = pixel_weight[pix];
            }
            let ray_len = sqrt(1.0 + xn * xn + yn * yn) * inv_scale;
            if (valid(d_near) && wp > 0.0) {
                let sdf_near = (d_near - p.z) * ray_len;
                var keep = sdf_near >= -trunc - trunc * ray_len;
                var s = trunc;
                if (keep && sdf_near - trunc * ray_len < trunc) {
                    var d = d_near;
                    if (use_bilinear) {
                        d = bilinear(u, v, d_near);
                    }
                    let sd = (d - p.z) * ray_len;
                    keep = sd >= -trunc;
                    s = min(sd, trunc);
                }
                if (keep) {
                    // As on the CPU: a free voxel observed free again, its weight at the
                    // mesh weight bound, changes nothing the mesh reads.
                    seen = s < trunc || sdf != trunc || wt < view.band2.z;
                    let w1 = min(wt + wp, max_weight);
                    let a = wp / w1;
                    sdf = sdf + (s - sdf) * a;
                    if (s < trunc && has_color) {
                        cw = min(cw + wp, max_weight);
                        let ca = wp / cw;
                        let c = vec3<f32>(color[3u * pix], color[3u * pix + 1u], color[3u * pix + 2u]);
                        col = col + (c - col) * ca;
                    }
                    wt = w1;
                    changed = true;
                }
            }
        }
        if (changed) {
            pool[block_at + i] = sdf;
            pool[block_at + VOXELS + i] = wt;
            pool[rgbw] = col.x;
            pool[rgbw + 1u] = col.y;
            pool[rgbw + 2u] = col.z;
            pool[rgbw + 3u] = cw;
            count += 1u;
        }
        if (seen) {
            // Bit 0: the block changed as the mesh sees it; bit d: neighbour d reads it.
            mask |= 1u;
            let m = select(0u, 1u, lx == 0) | select(0u, 2u, ly == 0) | select(0u, 4u, lz == 0);
            for (var d = 1u; d < 8u; d++) {
                if ((d & ~m) == 0u) {
                    mask |= (1u << d);
                }
            }
        }
    }
    atomicAdd(&wg_count, count);
    atomicOr(&wg_mask, mask);
    workgroupBarrier();
    if (t == 0u) {
        result[2u * item] = atomicLoad(&wg_count);
        result[2u * item + 1u] = atomicLoad(&wg_mask);
    }
}
