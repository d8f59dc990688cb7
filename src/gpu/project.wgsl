// Projection of every Gaussian into one view: `project_one` of src/render/project.rs,
// same arithmetic in the same order. Output per Gaussian: 9 vec4 of splat data and its
// tile rectangle; culled Gaussians get an empty rectangle (0 tiles).

struct Cam {
    col0: vec4<f32>,   // world-to-camera rotation, columns
    col1: vec4<f32>,
    col2: vec4<f32>,
    trans: vec4<f32>,  // translation; w: sh coefficient count per Gaussian (as f32)
    intr: vec4<f32>,   // fx, fy, cx, cy
    size: vec4<u32>,   // width, height, tiles_x, tiles_y
    centre: vec4<f32>, // camera centre (world)
    cut: vec4<f32>,    // alpha_threshold, eps2d, near, depth model (0 plane, 1 centre, 2 peak)
    count: vec4<u32>,  // Gaussians, -, -, -
}

@group(0) @binding(0) var<uniform> cam: Cam;
@group(0) @binding(1) var<storage, read> means: array<vec4<f32>>;      // xyz, opacity
@group(0) @binding(2) var<storage, read> scales: array<vec4<f32>>;     // xyz
@group(0) @binding(3) var<storage, read> rotations: array<vec4<f32>>;  // x, y, z, w
@group(0) @binding(4) var<storage, read> sh: array<f32>;
@group(0) @binding(5) var<storage, read_write> splats: array<vec4<f32>>;  // 9 per Gaussian
@group(0) @binding(6) var<storage, read_write> rects: array<vec4<u32>>;   // x0, x1, y0, y1 (tiles)
// Tile count per Gaussian; element `count + 1` counts the Gaussians that survive culling.
@group(0) @binding(7) var<storage, read_write> tile_counts: array<atomic<u32>>;

const SH_C0: f32 = 0.2820948;
const SH_C1: f32 = 0.48860252;

fn rot_cam(p: vec3<f32>) -> vec3<f32> {
    return cam.col0.xyz * p.x + cam.col1.xyz * p.y + cam.col2.xyz * p.z;
}

// glam's Mat3 * Mat3 (column by column).
fn mat_mul(a: mat3x3<f32>, b: mat3x3<f32>) -> mat3x3<f32> {
    return mat3x3<f32>(a[0] * b[0].x + a[1] * b[0].y + a[2] * b[0].z, a[0] * b[1].x + a[1] * b[1].y + a[2] * b[1].z, a[0] * b[2].x + a[1] * b[2].y + a[2] * b[2].z);
}

fn mat_vec(a: mat3x3<f32>, v: vec3<f32>) -> vec3<f32> {
    return a[0] * v.x + a[1] * v.y + a[2] * v.z;
}

fn dot3(a: vec3<f32>, b: vec3<f32>) -> f32 {
    return a.x * b.x + a.y * b.y + a.z * b.z;
}

fn eval_sh(i: u32, d: vec3<f32>) -> vec3<f32> {
    let nc = u32(cam.trans.w);
    var basis: array<f32, 16>;
    basis[0] = SH_C0;
    let x = d.x;
    let y = d.y;
    let z = d.z;
    if (nc > 1u) {
        basis[1] = -SH_C1 * y;
        basis[2] = SH_C1 * z;
        basis[3] = -SH_C1 * x;
    }
    if (nc > 4u) {
        let xx = x * x;
        let yy = y * y;
        let zz = z * z;
        let xy = x * y;
        let yz = y * z;
        let xz = x * z;
        basis[4] = 1.0925484 * xy;
        basis[5] = -1.0925484 * yz;
        basis[6] = 0.31539157 * (2.0 * zz - xx - yy);
        basis[7] = -1.0925484 * xz;
        basis[8] = 0.5462742 * (xx - yy);
        if (nc > 9u) {
            basis[9] = -0.5900436 * y * (3.0 * xx - yy);
            basis[10] = 2.8906114 * xy * z;
            basis[11] = -0.4570458 * y * (4.0 * zz - xx - yy);
            basis[12] = 0.37317633 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy);
            basis[13] = -0.4570458 * x * (4.0 * zz - xx - yy);
            basis[14] = 1.4453057 * z * (xx - yy);
            basis[15] = -0.5900436 * x * (xx - 3.0 * yy);
        }
    }
    var out = vec3<f32>(0.0);
    for (var k = 0u; k < nc; k++) {
        let at = (i * nc + k) * 3u;
        out += basis[k] * vec3<f32>(sh[at], sh[at + 1u], sh[at + 2u]);
    }
    return max(out + 0.5, vec3<f32>(0.0));
}

fn cull(i: u32) {
    rects[i] = vec4<u32>(0u);
    atomicStore(&tile_counts[i], 0u);
}

@compute @workgroup_size(128)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 128u;
    if (i >= cam.count.x) {
        return;
    }
    let alpha_threshold = cam.cut.x;
    let m4 = means[i];
    let mean_w = m4.xyz;
    let opacity = m4.w;
    if (!(opacity >= alpha_threshold)) {
        cull(i);
        return;
    }
    let p = rot_cam(mean_w) + cam.trans.xyz;
    if (!(p.z >= cam.cut.z)) {
        cull(i);
        return;
    }
    let q = rotations[i];
    let x2 = q.x + q.x;
    let y2 = q.y + q.y;
    let z2 = q.z + q.z;
    let xx = q.x * x2;
    let xy = q.x * y2;
    let xz = q.x * z2;
    let yy = q.y * y2;
    let yz = q.y * z2;
    let zz = q.z * z2;
    let wx = q.w * x2;
    let wy = q.w * y2;
    let wz = q.w * z2;
    let rot = mat3x3<f32>(vec3<f32>(1.0 - (yy + zz), xy + wz, xz - wy), vec3<f32>(xy - wz, 1.0 - (xx + zz), yz + wx), vec3<f32>(xz + wy, yz - wx, 1.0 - (xx + yy)));
    let sc = scales[i].xyz;
    let camr = mat3x3<f32>(cam.col0.xyz, cam.col1.xyz, cam.col2.xyz);
    let cr = mat_mul(camr, rot);
    let m = mat3x3<f32>(cr[0] * sc.x, cr[1] * sc.y, cr[2] * sc.z);
    let cov_c = mat_mul(m, transpose(m));

    let w = f32(cam.size.x);
    let h = f32(cam.size.y);
    let fx = cam.intr.x;
    let fy = cam.intr.y;
    let cx = cam.intr.z;
    let cy = cam.intr.w;
    let tan_fovx = 0.5 * w / fx;
    let tan_fovy = 0.5 * h / fy;
    let lim_x_pos = (w - cx) / fx + 0.3 * tan_fovx;
    let lim_x_neg = cx / fx + 0.3 * tan_fovx;
    let lim_y_pos = (h - cy) / fy + 0.3 * tan_fovy;
    let lim_y_neg = cy / fy + 0.3 * tan_fovy;
    let rz = 1.0 / p.z;
    let rz2 = rz * rz;
    let tx = p.z * clamp(p.x * rz, -lim_x_neg, lim_x_pos);
    let ty = p.z * clamp(p.y * rz, -lim_y_neg, lim_y_pos);
    let j0 = vec3<f32>(fx * rz, 0.0, -fx * tx * rz2);
    let j1 = vec3<f32>(0.0, fy * rz, -fy * ty * rz2);
    let cj0 = mat_vec(cov_c, j0);
    let cj1 = mat_vec(cov_c, j1);
    var c00 = dot3(j0, cj0);
    let c01 = dot3(j0, cj1);
    var c11 = dot3(j1, cj1);
    c00 += cam.cut.y;
    c11 += cam.cut.y;
    let det = c00 * c11 - c01 * c01;
    if (!(det > 0.0)) {
        cull(i);
        return;
    }
    let inv = 1.0 / det;
    let conic = vec3<f32>(c11 * inv, -c01 * inv, c00 * inv);
    let extend = min(sqrt(2.0 * log(opacity / alpha_threshold)), 3.33);
    let rx = ceil(extend * sqrt(c00));
    let ry = ceil(extend * sqrt(c11));
    if (rx <= 0.0 && ry <= 0.0) {
        cull(i);
        return;
    }
    let mean = vec2<f32>(fx * p.x * rz + cx, fy * p.y * rz + cy);
    if (mean.x + rx <= 0.0 || mean.x - rx >= w || mean.y + ry <= 0.0 || mean.y - ry >= h) {
        cull(i);
        return;
    }
    let t = 16.0;
    let ntx = cam.size.z;
    let nty = cam.size.w;
    let r0 = min(u32(max(floor((mean.x - rx) / t), 0.0)), ntx);
    let r1 = min(u32(max(ceil((mean.x + rx) / t), 0.0)), ntx);
    let r2 = min(u32(max(floor((mean.y - ry) / t), 0.0)), nty);
    let r3 = min(u32(max(ceil((mean.y + ry) / t), 0.0)), nty);
    if (r0 >= r1 || r2 >= r3) {
        cull(i);
        return;
    }
    let to_g = mean_w - cam.centre.xyz;
    let len = sqrt(dot3(to_g, to_g));
    var dir = vec3<f32>(0.0);
    if (len > 0.0 && 1.0 / len < 3.4e38) {
        dir = to_g * (1.0 / len);
    }
    let color = eval_sh(i, dir);
    var k = 2u;
    if (sc.x <= sc.y && sc.x <= sc.z) {
        k = 0u;
    } else if (sc.y <= sc.z) {
        k = 1u;
    }
    var n = rot[k];
    if (dot3(n, to_g) > 0.0) {
        n = -n;
    }
    let n_c = rot_cam(n);
    let plane = vec4<f32>(dot3(n_c, p), n_c.x / fx, n_c.y / fy, n_c.z - n_c.x * cx / fx - n_c.y * cy / fy);
    var peak0 = vec4<f32>(0.0);
    var peak1 = vec4<f32>(0.0);
    var peak2 = vec4<f32>(0.0);
    if (cam.cut.w == 2.0) {
        let s_min = max(min(sc.x, min(sc.y, sc.z)), 1e-12);
        let axes = cr;
        let row0 = axes[0] * (s_min / max(sc.x, 1e-12));
        let row1 = axes[1] * (s_min / max(sc.y, 1e-12));
        let row2 = axes[2] * (s_min / max(sc.z, 1e-12));
        let c0 = vec3<f32>(row0.x, row1.x, row2.x) / fx;
        let c1 = vec3<f32>(row0.y, row1.y, row2.y) / fy;
        let c2 = vec3<f32>(row0.z, row1.z, row2.z) - c0 * cx - c1 * cy;
        let mm = vec3<f32>(dot3(row0, p), dot3(row1, p), dot3(row2, p));
        peak0 = vec4<f32>(c0, c1.x);
        peak1 = vec4<f32>(c1.y, c1.z, c2.x, c2.y);
        peak2 = vec4<f32>(c2.z, mm);
    }
    let base = 9u * i;
    splats[base] = vec4<f32>(mean, rx, ry);
    splats[base + 1u] = vec4<f32>(conic, opacity);
    splats[base + 2u] = vec4<f32>(log(opacity / alpha_threshold), p.z, 3.0 * max(sc.x, max(sc.y, sc.z)), bitcast<f32>(i));
    splats[base + 3u] = vec4<f32>(color, 0.0);
    splats[base + 4u] = plane;
    splats[base + 5u] = vec4<f32>(n, 0.0);
    splats[base + 6u] = peak0;
    splats[base + 7u] = peak1;
    splats[base + 8u] = peak2;
    rects[i] = vec4<u32>(r0, r1, r2, r3);
    atomicStore(&tile_counts[i], (r1 - r0) * (r3 - r2));
    atomicAdd(&tile_counts[cam.count.x + 1u], 1u);
}
