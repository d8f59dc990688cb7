//! The photometric loss of 3DGS fitting, `(1 - l) L1 + l (1 - SSIM)` with `l = 0.2`
//! (INRIA), its gradient with respect to the rendered image, and PSNR.
//!
//! Images are `H x W x 3` row-major in `[0, 1]`. SSIM uses the INRIA window (11 taps,
//! Gaussian sigma 1.5) with zero padding ("same" convolution), averaged over every pixel
//! and channel.

use rayon::prelude::*;

/// SSIM constants for a dynamic range of 1.
const C1: f32 = 0.01 * 0.01;
const C2: f32 = 0.03 * 0.03;
/// Window half width (11 taps).
const HALF: usize = 5;

fn window() -> [f32; 2 * HALF + 1] {
    let mut w = [0f32; 2 * HALF + 1];
    let sigma = 1.5f32;
    for (i, v) in w.iter_mut().enumerate() {
        let d = i as f32 - HALF as f32;
        *v = (-d * d / (2.0 * sigma * sigma)).exp();
    }
    let s: f32 = w.iter().sum();
    w.map(|v| v / s)
}

/// Separable "same" convolution with the SSIM window of `n` planes of `h x w` each
/// (planar layout), zero outside the image. The window is symmetric, so this is also
/// its own adjoint.
fn blur(planes: &[f32], w: usize, h: usize) -> Vec<f32> {
    let k = window();
    let mut tmp = vec![0f32; planes.len()];
    tmp.par_chunks_mut(w * 16).zip(planes.par_chunks(w * 16)).for_each(|(outs, rows)| {
        for (out, row) in outs.chunks_exact_mut(w).zip(rows.chunks_exact(w)) {
            for x in 0..w {
                let acc = if x >= HALF && x + HALF < w {
                    // Interior: a fixed 11-tap window (unrolled).
                    let win: &[f32; 2 * HALF + 1] = row[x - HALF..=x + HALF].try_into().unwrap();
                    let mut a = 0f32;
                    for t in 0..2 * HALF + 1 {
                        a += k[t] * win[t];
                    }
                    a
                } else {
                    let lo = x.saturating_sub(HALF);
                    let hi = (x + HALF).min(w - 1);
                    (lo..=hi).map(|xx| k[xx + HALF - x] * row[xx]).sum()
                };
                out[x] = acc;
            }
        }
    });
    let mut out = vec![0f32; planes.len()];
    let plane = w * h;
    out.par_chunks_mut(plane).zip(tmp.par_chunks(plane)).for_each(|(o, t)| {
        for y in 0..h {
            let lo = y.saturating_sub(HALF);
            let hi = (y + HALF).min(h - 1);
            let orow = &mut o[y * w..(y + 1) * w];
            for yy in lo..=hi {
                let kv = k[yy + HALF - y];
                let trow = &t[yy * w..(yy + 1) * w];
                for x in 0..w {
                    orow[x] += kv * trow[x];
                }
            }
        }
    });
    out
}

/// Interleaved `H x W x 3` to three planes.
fn planar(img: &[f32], npx: usize) -> Vec<f32> {
    let mut out = vec![0f32; 3 * npx];
    for p in 0..npx {
        for c in 0..3 {
            out[c * npx + p] = img[3 * p + c];
        }
    }
    out
}

/// The loss value, its parts and the gradient with respect to the rendered image.
#[derive(Debug, Clone)]
pub struct PhotometricLoss {
    pub total: f32,
    pub l1: f32,
    pub ssim: f32,
    /// dL/d(rendered), `H x W x 3`.
    pub grad: Vec<f32>,
}

/// `(1 - lambda) L1 + lambda (1 - SSIM)` of `rendered` against `target` and its gradient.
pub fn photometric_loss(rendered: &[f32], target: &[f32], w: usize, h: usize, lambda: f32) -> PhotometricLoss {
    let npx = w * h;
    assert_eq!(rendered.len(), 3 * npx);
    assert_eq!(target.len(), 3 * npx);
    let n = (3 * npx) as f32;
    let mut l1 = 0f64;
    let mut grad: Vec<f32> = rendered
        .iter()
        .zip(target)
        .map(|(&r, &t)| {
            let d = r - t;
            l1 += d.abs() as f64;
            (1.0 - lambda)
                * if d > 0.0 {
                    1.0
                } else if d < 0.0 {
                    -1.0
                } else {
                    0.0
                }
                / n
        })
        .collect();
    let l1 = (l1 / n as f64) as f32;
    let (ssim, v_ssim) = ssim_with_grad(rendered, target, w, h);
    for (g, v) in grad.iter_mut().zip(&v_ssim) {
        *g -= lambda * v;
    }
    PhotometricLoss { total: (1.0 - lambda) * l1 + lambda * (1.0 - ssim), l1, ssim, grad }
}

/// Mean SSIM of `x` against `y` (`H x W x 3`) and d(mean SSIM)/dx.
pub fn ssim_with_grad(x: &[f32], y: &[f32], w: usize, h: usize) -> (f32, Vec<f32>) {
    let npx = w * h;
    let xp = planar(x, npx);
    let yp = planar(y, npx);
    let mut stack = Vec::with_capacity(15 * npx);
    stack.extend_from_slice(&xp);
    stack.extend_from_slice(&yp);
    stack.extend(xp.iter().map(|v| v * v));
    stack.extend(yp.iter().map(|v| v * v));
    stack.extend(xp.iter().zip(&yp).map(|(a, b)| a * b));
    let b = blur(&stack, w, h);
    let m = 3 * npx;
    let (mx, my, exx, eyy, exy) = (&b[..m], &b[m..2 * m], &b[2 * m..3 * m], &b[3 * m..4 * m], &b[4 * m..5 * m]);
    // Per-element partial derivatives of S w.r.t. mu_x, E[x^2], E[xy].
    let mut partial = vec![0f32; 3 * m];
    let mut sum = 0f64;
    {
        let (d_mu, rest) = partial.split_at_mut(m);
        let (d_exx, d_exy) = rest.split_at_mut(m);
        for i in 0..m {
            let (ux, uy) = (mx[i], my[i]);
            let sxx = exx[i] - ux * ux;
            let syy = eyy[i] - uy * uy;
            let sxy = exy[i] - ux * uy;
            let a1 = 2.0 * ux * uy + C1;
            let a2 = 2.0 * sxy + C2;
            let b1 = ux * ux + uy * uy + C1;
            let b2 = sxx + syy + C2;
            let s = a1 * a2 / (b1 * b2);
            sum += s as f64;
            let inv = 1.0 / (b1 * b2);
            d_mu[i] = 2.0 * uy * a2 * inv - 2.0 * uy * a1 * inv - 2.0 * ux * s / b1 + 2.0 * ux * s / b2;
            d_exx[i] = -s / b2;
            d_exy[i] = 2.0 * a1 * inv;
        }
    }
    let back = blur(&partial, w, h);
    let scale = 1.0 / m as f32;
    let mut grad = vec![0f32; 3 * npx];
    for c in 0..3 {
        for p in 0..npx {
            let i = c * npx + p;
            grad[3 * p + c] = scale * (back[i] + 2.0 * xp[i] * back[m + i] + yp[i] * back[2 * m + i]);
        }
    }
    ((sum / m as f64) as f32, grad)
}

/// PSNR in dB of `x` against `y` (values in `[0, 1]`), clamped to 100 dB for equal images.
pub fn psnr(x: &[f32], y: &[f32]) -> f32 {
    let mse: f64 = x.iter().zip(y).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>() / x.len().max(1) as f64;
    if mse <= 1e-10 { 100.0 } else { (-10.0 * mse.log10()) as f32 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn images(w: usize, h: usize) -> (Vec<f32>, Vec<f32>) {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(5);
        let y: Vec<f32> = (0..w * h * 3).map(|i| ((i % 7) as f32 / 7.0 + rng.random_range(0.0..0.2)).min(1.0)).collect();
        let x: Vec<f32> = y.iter().map(|v| (v + rng.random_range(-0.15..0.15)).clamp(0.0, 1.0)).collect();
        (x, y)
    }

    #[test]
    fn ssim_of_an_image_with_itself_is_one_and_drops_with_noise() {
        let (x, y) = images(24, 19);
        assert!((ssim_with_grad(&y, &y, 24, 19).0 - 1.0).abs() < 1e-5);
        let s = ssim_with_grad(&x, &y, 24, 19).0;
        assert!(s < 0.99 && s > 0.0, "{s}");
        assert!(psnr(&x, &y) < 30.0 && psnr(&y, &y) == 100.0);
    }

    #[test]
    fn ssim_gradient_matches_finite_differences() {
        let (w, h) = (17, 13);
        let (x, y) = images(w, h);
        let (_, g) = ssim_with_grad(&x, &y, w, h);
        let eps = 1e-3;
        let mut checked = 0;
        for i in (0..x.len()).step_by(7) {
            let mut p = x.clone();
            p[i] += eps;
            let mut m = x.clone();
            m[i] -= eps;
            let num = (ssim_with_grad(&p, &y, w, h).0 as f64 - ssim_with_grad(&m, &y, w, h).0 as f64) / (2.0 * eps as f64);
            let err = (num - g[i] as f64).abs();
            assert!(err < 2e-5 + 0.03 * num.abs(), "pixel {i}: analytic {} vs numeric {num}", g[i]);
            checked += (num.abs() > 1e-5) as usize;
        }
        assert!(checked > 40);
    }

    #[test]
    fn loss_gradient_points_downhill() {
        let (w, h) = (20, 16);
        let (x, y) = images(w, h);
        let l0 = photometric_loss(&x, &y, w, h, 0.2);
        let step: Vec<f32> = x.iter().zip(&l0.grad).map(|(v, g)| v - 20.0 * g).collect();
        let l1 = photometric_loss(&step, &y, w, h, 0.2);
        assert!(l1.total < l0.total, "{} -> {}", l0.total, l1.total);
    }
}
