//! 2-D rotary position embedding in VGGT's convention: the head dimension is split in two
//! halves, the first rotated by the token's row `y`, the second by its column `x`, each with
//! `inv_freq[j] = base^(-2j / half)` and the *rotate-half* pairing (`[x1, x2] -> [-x2, x1]`),
//! not burn's interleaved 1-D `RotaryEncoding`.
//!
//! Positions are in token units of the view's own patch grid: patch `(row, col)` sits at
//! `(row + 1, col + 1)` and the camera/register tokens at `(0, 0)` (VGGT's layout, so
//! pretrained VGGT blocks see the positions they were trained with). Positions are global
//! per view (never reset per local window), so local and cross-patch attention agree on
//! relative offsets.

use burn::prelude::*;

/// Precomputed `cos`/`sin` tables for a batch of token position lists.
#[derive(Debug, Clone)]
pub struct RopeTables {
    /// `[B, 1, N, head_dim]`
    pub cos: Tensor<4>,
    /// `[B, 1, N, head_dim]`
    pub sin: Tensor<4>,
}

/// Token positions `(y, x)` of one sequence.
pub type Positions = Vec<[f32; 2]>;

impl RopeTables {
    /// Tables for `batch` sequences of positions (all of the same length).
    pub fn new(batch: &[Positions], head_dim: usize, base: f32, device: &Device) -> Self {
        assert!(head_dim.is_multiple_of(4), "2-D RoPE needs head_dim % 4 == 0");
        let n = batch.first().map_or(0, |p| p.len());
        let half = head_dim / 2;
        let quarter = half / 2;
        let inv: Vec<f32> = (0..quarter).map(|j| base.powf(-(2.0 * j as f32) / half as f32)).collect();
        let mut cos = Vec::with_capacity(batch.len() * n * head_dim);
        let mut sin = Vec::with_capacity(cos.capacity());
        for seq in batch {
            assert_eq!(seq.len(), n, "RoPE batch sequences differ in length");
            for &[y, x] in seq {
                for (coord, _) in [(y, 0), (x, 1)] {
                    // cat(pos * inv_freq, pos * inv_freq)
                    for _rep in 0..2 {
                        for &f in &inv {
                            let a = coord * f;
                            cos.push(a.cos());
                            sin.push(a.sin());
                        }
                    }
                }
            }
        }
        let shape = [batch.len(), 1, n, head_dim];
        RopeTables { cos: Tensor::from_data(TensorData::new(cos, shape), device), sin: Tensor::from_data(TensorData::new(sin, shape), device) }
    }

    /// Concatenates tables along the token axis (both must have the same batch size).
    pub fn cat(parts: Vec<RopeTables>) -> RopeTables {
        let (cos, sin): (Vec<_>, Vec<_>) = parts.into_iter().map(|t| (t.cos, t.sin)).unzip();
        RopeTables { cos: Tensor::cat(cos, 2), sin: Tensor::cat(sin, 2) }
    }

    /// Rotates `x` `[B, heads, N, head_dim]` (B equal to the tables' batch or the tables' 1).
    pub fn apply(&self, x: Tensor<4>) -> Tensor<4> {
        let rot = rotate_half_2d(x.clone());
        x * self.cos.clone() + rot * self.sin.clone()
    }
}

/// Rotate-half within each of the two halves of the last axis.
fn rotate_half_2d(x: Tensor<4>) -> Tensor<4> {
    let d = x.dims()[3];
    let h = d / 2;
    let q = h / 2;
    let part = |s: usize, l: usize| x.clone().narrow(3, s, l);
    Tensor::cat(vec![part(q, q).neg(), part(0, q), part(h + q, q).neg(), part(h, q)], 3)
}

/// Positions of a view's tokens: `specials` tokens at (0,0), then the `rows x cols` patch
/// grid in row-major order at `(row + 1, col + 1)`.
pub fn view_positions(specials: usize, rows: usize, cols: usize) -> Positions {
    let mut p = vec![[0.0, 0.0]; specials];
    for r in 0..rows {
        for c in 0..cols {
            p.push([(r + 1) as f32, (c + 1) as f32]);
        }
    }
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_hand_computed_rotate_half() {
        let dev = Device::flex();
        // head_dim 8: halves of 4, quarter 2; inv_freq = [1, base^-0.5]
        let base = 100.0f32;
        let pos = vec![[2.0, 3.0]];
        let t = RopeTables::new(&[pos], 8, base, &dev);
        let x: Vec<f32> = (1..=8).map(|v| v as f32).collect();
        let xt = Tensor::<4>::from_data(TensorData::new(x.clone(), [1, 1, 1, 8]), &dev);
        let out: Vec<f32> = crate::model::util::to_vec(t.apply(xt));
        let f = [1.0f32, base.powf(-0.5)];
        let mut want = vec![0.0f32; 8];
        for (half, coord) in [(0usize, 2.0f32), (1, 3.0)] {
            let o = half * 4;
            let a = [coord * f[0], coord * f[1], coord * f[0], coord * f[1]];
            let xs = &x[o..o + 4];
            let rot = [-xs[2], -xs[3], xs[0], xs[1]];
            for i in 0..4 {
                want[o + i] = xs[i] * a[i].cos() + rot[i] * a[i].sin();
            }
        }
        for (a, b) in out.iter().zip(&want) {
            assert!((a - b).abs() < 1e-5, "{out:?} vs {want:?}");
        }
    }

    #[test]
    fn relative_offsets_only() {
        // <R(p) q, R(p') k> depends on p - p' only.
        let dev = Device::flex();
        let q = Tensor::<4>::random([1, 1, 1, 8], burn::tensor::Distribution::Normal(0.0, 1.0), &dev);
        let k = Tensor::<4>::random([1, 1, 1, 8], burn::tensor::Distribution::Normal(0.0, 1.0), &dev);
        let dot = |pq: [f32; 2], pk: [f32; 2]| -> f32 {
            let a = RopeTables::new(&[vec![pq]], 8, 100.0, &dev).apply(q.clone());
            let b = RopeTables::new(&[vec![pk]], 8, 100.0, &dev).apply(k.clone());
            (a * b).sum().into_scalar()
        };
        let d1 = dot([1.0, 2.0], [4.0, 7.0]);
        let d2 = dot([11.0, 5.0], [14.0, 10.0]);
        assert!((d1 - d2).abs() < 1e-4, "{d1} {d2}");
    }
}
