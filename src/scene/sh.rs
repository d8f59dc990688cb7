//! Real spherical harmonics up to degree 3 in the basis used by the INRIA 3DGS code,
//! gsplat and brush (Sloan's form), and the DC <-> RGB conversion.

/// Degree-0 constant: `rgb = SH_C0 * dc + 0.5`.
pub const SH_C0: f32 = 0.282_094_8;
const SH_C1: f32 = 0.488_602_52;
const SH_C2: [f32; 5] = [1.092_548_4, -1.092_548_4, 0.315_391_57, -1.092_548_4, 0.546_274_2];
const SH_C3: [f32; 7] = [-0.590_043_6, 2.890_611_4, -0.457_045_8, 0.373_176_33, -0.457_045_8, 1.445_305_7, -0.590_043_6];

/// Coefficients per colour channel for `degree`: `(degree + 1)^2`.
pub const fn coeffs_for_degree(degree: u32) -> usize {
    ((degree + 1) * (degree + 1)) as usize
}

/// The SH degree whose rest-coefficient count (`f_rest_*` properties, all channels) is
/// `n_rest`, or `None` if `n_rest` is not 0, 9, 24 or 45.
pub fn degree_from_rest_count(n_rest: usize) -> Option<u32> {
    match n_rest {
        0 => Some(0),
        9 => Some(1),
        24 => Some(2),
        45 => Some(3),
        _ => None,
    }
}

/// RGB in `[0, 1]` to the DC coefficient.
pub fn rgb_to_dc(c: f32) -> f32 {
    (c - 0.5) / SH_C0
}

/// Evaluates the SH colour for unit view direction `d` (from the camera centre to the
/// Gaussian, world frame): `max(sum_k c_k Y_k(d) + 0.5, 0)`. `coeffs.len()` selects the
/// degree (1, 4, 9 or 16).
pub fn eval_sh(coeffs: &[[f32; 3]], d: glam::Vec3) -> [f32; 3] {
    let mut out = [0f32; 3];
    let (x, y, z) = (d.x, d.y, d.z);
    let mut basis = [0f32; 16];
    basis[0] = SH_C0;
    if coeffs.len() > 1 {
        basis[1] = -SH_C1 * y;
        basis[2] = SH_C1 * z;
        basis[3] = -SH_C1 * x;
    }
    if coeffs.len() > 4 {
        let (xx, yy, zz) = (x * x, y * y, z * z);
        let (xy, yz, xz) = (x * y, y * z, x * z);
        basis[4] = SH_C2[0] * xy;
        basis[5] = SH_C2[1] * yz;
        basis[6] = SH_C2[2] * (2.0 * zz - xx - yy);
        basis[7] = SH_C2[3] * xz;
        basis[8] = SH_C2[4] * (xx - yy);
        if coeffs.len() > 9 {
            basis[9] = SH_C3[0] * y * (3.0 * xx - yy);
            basis[10] = SH_C3[1] * xy * z;
            basis[11] = SH_C3[2] * y * (4.0 * zz - xx - yy);
            basis[12] = SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy);
            basis[13] = SH_C3[4] * x * (4.0 * zz - xx - yy);
            basis[14] = SH_C3[5] * z * (xx - yy);
            basis[15] = SH_C3[6] * x * (xx - 3.0 * yy);
        }
    }
    for (c, b) in coeffs.iter().zip(basis.iter()) {
        for ch in 0..3 {
            out[ch] += b * c[ch];
        }
    }
    out.map(|v| (v + 0.5).max(0.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dc_round_trip_and_degrees() {
        assert!((SH_C0 * rgb_to_dc(0.8) + 0.5 - 0.8).abs() < 1e-6);
        assert_eq!(degree_from_rest_count(45), Some(3));
        assert_eq!(degree_from_rest_count(10), None);
        let c = eval_sh(&[[rgb_to_dc(0.25), 0.0, 0.0]], glam::Vec3::Z);
        assert!((c[0] - 0.25).abs() < 1e-6 && (c[1] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn higher_bands_are_orthogonal_on_the_sphere() {
        // Monte-Carlo check: the basis functions integrate to ~0 against each other.
        let mut acc = 0f64;
        let n = 20_000;
        for i in 0..n {
            let z = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
            let phi = i as f32 * 2.399_963;
            let r = (1.0 - z * z).sqrt();
            let d = glam::Vec3::new(r * phi.cos(), r * phi.sin(), z);
            let mut c1 = [[0f32; 3]; 16];
            c1[6] = [0.5; 3];
            let mut c2 = [[0f32; 3]; 16];
            c2[12] = [0.5; 3];
            let a = eval_sh(&c1, d)[0] - 0.5;
            let b = eval_sh(&c2, d)[0] - 0.5;
            acc += (a * b) as f64;
        }
        assert!((acc / n as f64).abs() < 1e-3);
    }
}
