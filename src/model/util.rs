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

/// Reads a float tensor back to the host (panics where the device failed: for tests and
/// training; a session reads its predictions through [`try_to_vec`]).
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 tensor data")
}

/// Reads a float tensor back to the host; a failure of the device that computed it (an
/// allocation past the adapter's limits, a lost device) is a [`super::ModelError::Device`]
/// naming its root cause, not a panic.
pub fn try_to_vec<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, super::ModelError> {
    let data = t.try_into_data().map_err(|e| super::ModelError::Device(format!("the network's run on its device failed: {}", root_cause(e.reason()))))?;
    data.convert::<f32>().try_into_vec::<f32>().map_err(|e| super::ModelError::Device(format!("the network's output is not f32 data: {e:?}")))
}

/// The innermost cause of a burn execution error's reason: the line after its last
/// `Caused by:` (the whole reason when there is none).
fn root_cause(reason: &str) -> &str {
    let lines: Vec<&str> = reason.lines().map(str::trim).collect();
    lines.iter().rposition(|l| *l == "Caused by:").and_then(|i| lines.get(i + 1).copied()).filter(|l| !l.is_empty()).unwrap_or(reason.trim())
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

#[cfg(test)]
mod tests {
    use super::root_cause;

    #[test]
    fn a_device_failure_is_reported_by_its_root_cause() {
        // As burn's wgpu backend reported a 640x480 view on lavapipe (abridged).
        let reason = "Several failures at once\nCaused by:\n  The bytes were never written (failure #6530)\n  skipped `KernelBinop`\nCaused by:\n  An IO error happened\nCaused by:\n  can't allocate buffer of size: 166926400\nNo backtrace available\nAsked at:\nNo backtrace available";
        assert_eq!(root_cause(reason), "can't allocate buffer of size: 166926400");
        assert_eq!(root_cause("out of memory"), "out of memory");
    }
}
