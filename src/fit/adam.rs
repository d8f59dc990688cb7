//! Adam (PyTorch semantics, as the INRIA trainer uses it: `eps = 1e-15`, bias correction
//! from one global step count) over the parameter groups of [`GaussianParams`].

use crate::render::grad::{GaussianParams, SH_STORED};

/// Learning rates per parameter group for one step.
#[derive(Debug, Clone, Copy)]
pub struct LearningRates {
    pub means: f32,
    pub log_scales: f32,
    pub quats: f32,
    pub opacity_logits: f32,
    /// SH degree 0 (the DC term).
    pub sh_dc: f32,
    /// SH degrees 1..=3.
    pub sh_rest: f32,
}

/// First and second moments, laid out like the parameters.
#[derive(Debug, Clone)]
pub struct Adam {
    pub m: GaussianParams<f32>,
    pub v: GaussianParams<f32>,
    pub step: u64,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
}

/// Element-wise Adam over one group, in parallel chunks (each element is independent, so
/// the result does not depend on the thread count).
fn update<const N: usize>(p: &mut [[f32; N]], m: &mut [[f32; N]], v: &mut [[f32; N]], g: &[[f32; N]], lr: f32, c: &Coeffs) {
    use rayon::prelude::*;
    const CHUNK: usize = 8192;
    p.par_chunks_mut(CHUNK)
        .zip(m.par_chunks_mut(CHUNK))
        .zip(v.par_chunks_mut(CHUNK))
        .zip(g.par_chunks(CHUNK))
        .for_each(|(((p, m), v), g)| update_serial(p, m, v, g, lr, c));
}

#[inline]
fn update_serial<const N: usize>(p: &mut [[f32; N]], m: &mut [[f32; N]], v: &mut [[f32; N]], g: &[[f32; N]], lr: f32, c: &Coeffs) {
    for i in 0..p.len() {
        for k in 0..N {
            let gk = g[i][k];
            let mk = c.b1 * m[i][k] + (1.0 - c.b1) * gk;
            let vk = c.b2 * v[i][k] + (1.0 - c.b2) * gk * gk;
            m[i][k] = mk;
            v[i][k] = vk;
            p[i][k] -= lr * (mk / c.bc1) / ((vk / c.bc2).sqrt() + c.eps);
        }
    }
}

struct Coeffs {
    b1: f32,
    b2: f32,
    bc1: f32,
    bc2: f32,
    eps: f32,
}

impl Adam {
    pub fn new(n: usize) -> Self {
        Adam { m: GaussianParams::zeros(n), v: GaussianParams::zeros(n), step: 0, beta1: 0.9, beta2: 0.999, eps: 1e-15 }
    }

    /// One step: `params -= lr * m_hat / (sqrt(v_hat) + eps)` per group.
    pub fn step(&mut self, params: &mut GaussianParams<f32>, grads: &GaussianParams<f32>, lr: &LearningRates) {
        self.step += 1;
        let t = self.step as i32;
        let c = Coeffs { b1: self.beta1, b2: self.beta2, bc1: 1.0 - self.beta1.powi(t), bc2: 1.0 - self.beta2.powi(t), eps: self.eps };
        update(&mut params.means, &mut self.m.means, &mut self.v.means, &grads.means, lr.means, &c);
        update(&mut params.log_scales, &mut self.m.log_scales, &mut self.v.log_scales, &grads.log_scales, lr.log_scales, &c);
        update(&mut params.quats, &mut self.m.quats, &mut self.v.quats, &grads.quats, lr.quats, &c);
        {
            let g1: &[[f32; 1]] = bytemuck::cast_slice(grads.opacity_logits.as_slice());
            let p: &mut [[f32; 1]] = bytemuck::cast_slice_mut(params.opacity_logits.as_mut_slice());
            let m: &mut [[f32; 1]] = bytemuck::cast_slice_mut(self.m.opacity_logits.as_mut_slice());
            let v: &mut [[f32; 1]] = bytemuck::cast_slice_mut(self.v.opacity_logits.as_mut_slice());
            update(p, m, v, g1, lr.opacity_logits, &c);
        }
        // SH: DC rows at k == 0, the rest at the reduced rate; parallel over Gaussians.
        {
            use rayon::prelude::*;
            const G: usize = 512 * SH_STORED;
            params.sh.par_chunks_mut(G).zip(self.m.sh.par_chunks_mut(G)).zip(self.v.sh.par_chunks_mut(G)).zip(grads.sh.par_chunks(G)).for_each(
                |(((p, m), v), g)| {
                    for i in 0..p.len() / SH_STORED {
                        let r = i * SH_STORED..(i + 1) * SH_STORED;
                        let (p, m, v, g) = (&mut p[r.clone()], &mut m[r.clone()], &mut v[r.clone()], &g[r]);
                        update_serial(&mut p[..1], &mut m[..1], &mut v[..1], &g[..1], lr.sh_dc, &c);
                        update_serial(&mut p[1..], &mut m[1..], &mut v[1..], &g[1..], lr.sh_rest, &c);
                    }
                },
            );
        }
    }

    /// Keeps the moments of the Gaussians where `keep[i]`.
    pub fn retain(&mut self, keep: &[bool]) {
        self.m.retain(keep);
        self.v.retain(keep);
    }

    /// Appends zero moments for `k` new Gaussians (as INRIA does for densified ones).
    pub fn extend_zeros(&mut self, k: usize) {
        for s in [&mut self.m, &mut self.v] {
            let z = GaussianParams::<f32>::zeros(k);
            s.means.extend(z.means);
            s.log_scales.extend(z.log_scales);
            s.quats.extend(z.quats);
            s.opacity_logits.extend(z.opacity_logits);
            s.sh.extend(z.sh);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_minimises_a_quadratic_per_group() {
        let mut p = GaussianParams::<f32>::zeros(2);
        p.means[0] = [3.0, -2.0, 1.0];
        p.opacity_logits = vec![2.0, -1.0];
        let mut adam = Adam::new(2);
        let lr = LearningRates { means: 0.05, log_scales: 0.05, quats: 0.05, opacity_logits: 0.05, sh_dc: 0.05, sh_rest: 0.0 };
        for _ in 0..400 {
            let mut g = GaussianParams::<f32>::zeros(2);
            g.means[0] = p.means[0].map(|v| 2.0 * v);
            g.opacity_logits = p.opacity_logits.iter().map(|v| 2.0 * v).collect();
            g.sh[1] = [1.0; 3];
            adam.step(&mut p, &g, &lr);
        }
        assert!(p.means[0].iter().all(|v| v.abs() < 0.05), "{:?}", p.means[0]);
        assert!(p.opacity_logits.iter().all(|v| v.abs() < 0.05));
        // lr 0 for the rest of the SH: untouched.
        assert_eq!(p.sh[1], [0.0; 3]);
    }
}
