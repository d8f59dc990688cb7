//! Small fixed-size linear algebra over [`Real`], row-major `[[F; 3]; 3]`.

use super::Real;

pub type V3<F> = [F; 3];
pub type M3<F> = [[F; 3]; 3];

#[inline(always)]
pub fn dot<F: Real>(a: V3<F>, b: V3<F>) -> F {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
pub fn mat_vec<F: Real>(m: &M3<F>, v: V3<F>) -> V3<F> {
    [dot(m[0], v), dot(m[1], v), dot(m[2], v)]
}

/// `m^T v`.
#[inline(always)]
pub fn mat_t_vec<F: Real>(m: &M3<F>, v: V3<F>) -> V3<F> {
    std::array::from_fn(|j| m[0][j] * v[0] + m[1][j] * v[1] + m[2][j] * v[2])
}

#[inline(always)]
pub fn mat_mul<F: Real>(a: &M3<F>, b: &M3<F>) -> M3<F> {
    std::array::from_fn(|i| std::array::from_fn(|j| a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j]))
}

#[inline(always)]
pub fn transpose<F: Real>(a: &M3<F>) -> M3<F> {
    std::array::from_fn(|i| std::array::from_fn(|j| a[j][i]))
}

/// Rotation matrix of a unit quaternion `(w, x, y, z)`.
#[inline(always)]
pub fn quat_to_mat<F: Real>(q: [F; 4]) -> M3<F> {
    let [w, x, y, z] = q;
    let one = F::one();
    let two = F::of(2.0);
    [
        [one - two * (y * y + z * z), two * (x * y - w * z), two * (x * z + w * y)],
        [two * (x * y + w * z), one - two * (x * x + z * z), two * (y * z - w * x)],
        [two * (x * z - w * y), two * (y * z + w * x), one - two * (x * x + y * y)],
    ]
}

/// dL/dq for `R = quat_to_mat(q)` given `v_r = dL/dR` (q unit, treated as free).
#[inline(always)]
pub fn quat_to_mat_vjp<F: Real>(q: [F; 4], v: &M3<F>) -> [F; 4] {
    let [w, x, y, z] = q;
    let two = F::of(2.0);
    let vw = two * (z * (v[1][0] - v[0][1]) + y * (v[0][2] - v[2][0]) + x * (v[2][1] - v[1][2]));
    let vx = two * (y * (v[0][1] + v[1][0]) + z * (v[0][2] + v[2][0]) + w * (v[2][1] - v[1][2])) - two * two * x * (v[1][1] + v[2][2]);
    let vy = two * (x * (v[0][1] + v[1][0]) + w * (v[0][2] - v[2][0]) + z * (v[1][2] + v[2][1])) - two * two * y * (v[0][0] + v[2][2]);
    let vz = two * (w * (v[1][0] - v[0][1]) + x * (v[0][2] + v[2][0]) + y * (v[1][2] + v[2][1])) - two * two * z * (v[0][0] + v[1][1]);
    [vw, vx, vy, vz]
}

/// Gradient through `u = v / |v|`: `(g - u (u . g)) / |v|`.
#[inline(always)]
pub fn normalize_vjp<F: Real, const N: usize>(u: [F; N], norm: F, g: [F; N]) -> [F; N] {
    let ug: F = (0..N).map(|i| u[i] * g[i]).sum();
    std::array::from_fn(|i| (g[i] - u[i] * ug) / norm)
}
