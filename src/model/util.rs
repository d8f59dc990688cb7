//! Small tensor helpers shared by the model modules.

use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::prelude::*;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};

/// `k x k` convolution, stride `s`, "same"-style padding `k / 2`.
pub fn conv(cin: usize, cout: usize, k: usize, s: usize, bias: bool, device: &Device) -> Conv2d {
    Conv2dConfig::new([cin, cout], [k, k]).with_stride([s, s]).with_padding(PaddingConfig2d::Explicit(k / 2, k / 2, k / 2, k / 2)).with_bias(bias).init(device)
}

/// Bilinear resize with `align_corners = true` (VGGT/DPT's choice).
pub fn resize(x: Tensor<4>, h: usize, w: usize) -> Tensor<4> {
    let [_, _, h0, w0] = x.dims();
    if h0 == h && w0 == w {
        return x;
    }
    interpolate(x, InterpolateOptions::new(InterpolateMode::Bilinear).with_output_size([h, w]))
}

/// A 1-D Int tensor from indices.
pub fn int1(v: &[u32], device: &Device) -> Tensor<1, Int> {
    let n = v.len();
    let v: Vec<i32> = v.iter().map(|&x| x as i32).collect();
    Tensor::from_data(TensorData::new(v, [n]), device)
}

/// A float tensor from a flat vector and a shape.
pub fn float<const D: usize>(v: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// A bool tensor from a flat vector and a shape.
pub fn boolean<const D: usize>(v: Vec<bool>, shape: [usize; D], device: &Device) -> Tensor<D, Bool> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// Reads a float tensor back to the host.
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 tensor data")
}

/// VGGT's `create_uv_grid` + `position_grid_to_embed` (omega_0 = 100): a `[1, c, h, w]`
/// sin/cos embedding of normalised pixel coordinates (x channels first, then y).
pub fn uv_embed(c: usize, h: usize, w: usize, aspect: f32, device: &Device) -> Tensor<4> {
    let diag = (aspect * aspect + 1.0).sqrt();
    let (sx, sy) = (aspect / diag, 1.0 / diag);
    let lin = |n: usize, s: f32, i: usize| {
        if n <= 1 { 0.0 } else { -s * (n - 1) as f32 / n as f32 + 2.0 * s * (n - 1) as f32 / n as f32 * i as f32 / (n - 1) as f32 }
    };
    let half = c / 2;
    let quarter = half / 2;
    let mut out = vec![0.0f32; c * h * w];
    for ch in 0..c {
        let (axis, k) = (ch / half, ch % half);
        if axis > 1 || quarter == 0 {
            continue;
        }
        let (is_cos, kk) = (k >= quarter, k % quarter);
        let omega = 100f32.powf(-(kk as f32) / quarter as f32);
        for y in 0..h {
            for x in 0..w {
                let pos = if axis == 0 { lin(w, sx, x) } else { lin(h, sy, y) };
                let a = pos * omega;
                out[(ch * h + y) * w + x] = if is_cos { a.cos() } else { a.sin() };
            }
        }
    }
    float(out, [1, c, h, w], device)
}

/// Re-makes an init-time computed tensor a trainable leaf (on autodiff devices): a tensor
/// computed from a parameter at init is not a leaf, so its gradient would not be tracked.
pub fn leaf<const D: usize>(t: Tensor<D>) -> Tensor<D> {
    if t.is_autodiff() { t.detach().require_grad() } else { t }
}
