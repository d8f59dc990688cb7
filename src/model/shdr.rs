//! SHDR, the scale-aligned hybrid depth refiner:
//! `(a, b) = psi_align(I, D3D, D2D)`, `D2D~ = a D2D + b`,
//! `(W, dD) = F_fusion(I, D3D, D2D~, |D3D - D2D~|)`,
//! `D* = W D2D~ + (1 - W) D3D + dD`, all in units of the view's depth scale `s`
//! (mean valid prior depth), so the module is scale invariant.

use super::config::ShdrConfig;
use super::util::{conv, resize};
use burn::nn::conv::Conv2d;
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{relu, sigmoid, softplus};
use burn::tensor::module::max_pool2d;
use burn::tensor::ops::MaxPoolOptions;

/// Shallow stride-2 encoder, global average pooling, two linear predictors.
#[derive(Module, Debug)]
pub struct AlignHead {
    pub convs: Vec<Conv2d>,
    pub scale: Linear,
    pub shift: Linear,
}

/// Two 3x3 convs with ReLU.
#[derive(Module, Debug)]
pub struct DoubleConv {
    pub conv1: Conv2d,
    pub conv2: Conv2d,
}

impl DoubleConv {
    fn new(cin: usize, cout: usize, device: &Device) -> Self {
        DoubleConv { conv1: conv(cin, cout, 3, 1, true, device), conv2: conv(cout, cout, 3, 1, true, device) }
    }
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        relu(self.conv2.forward(relu(self.conv1.forward(x))))
    }
}

/// PatchFusion-style U-Net: max-pool encoder, bilinear-upsampling decoder with skips.
#[derive(Module, Debug)]
pub struct FusionNet {
    pub enc: Vec<DoubleConv>,
    pub dec: Vec<DoubleConv>,
    pub out: Conv2d,
}

#[derive(Module, Debug)]
pub struct Shdr {
    pub align: AlignHead,
    pub fusion: FusionNet,
}

/// SHDR outputs (normalised depth units, `[1, 1, H, W]` maps).
#[derive(Debug, Clone)]
pub struct ShdrOutput {
    pub refined: Tensor<4>,
    pub weight: Tensor<4>,
    pub delta: Tensor<4>,
    pub aligned: Tensor<4>,
    /// `[1]` scale `a > 0` and shift `b`.
    pub a: Tensor<1>,
    pub b: Tensor<1>,
}

impl Shdr {
    pub fn new(c: &ShdrConfig, device: &Device) -> Self {
        let mut convs = vec![];
        let mut cin = 6;
        for &ch in &c.align_channels {
            convs.push(conv(cin, ch, 3, 2, true, device));
            cin = ch;
        }
        let mut scale = LinearConfig::new(cin, 1).init(device);
        let mut shift = LinearConfig::new(cin, 1).init(device);
        // start at a = softplus(0.5413) = 1, b = 0
        scale.weight = scale.weight.map(|w| super::util::leaf(w.mul_scalar(0.01)));
        scale.bias = scale.bias.map(|b| b.map(|t| super::util::leaf(t.zeros_like() + 0.5413)));
        shift.weight = shift.weight.map(|w| super::util::leaf(w.mul_scalar(0.01)));
        shift.bias = shift.bias.map(|b| b.map(|t| super::util::leaf(t.zeros_like())));
        let fc = &c.fusion_channels;
        let mut enc = vec![];
        let mut cin = 7;
        for &ch in fc {
            enc.push(DoubleConv::new(cin, ch, device));
            cin = ch;
        }
        let dec = (0..fc.len() - 1).rev().map(|l| DoubleConv::new(fc[l + 1] + fc[l], fc[l], device)).collect();
        let mut out = conv(fc[0], 2, 1, 1, true, device);
        // small residual dD, W starts at sigmoid(2) = 0.88 (trust the aligned 2-D depth,
        // which starts at the prior)
        out.weight = out.weight.map(|w| super::util::leaf(w.mul_scalar(0.01)));
        out.bias = out.bias.map(|b| b.map(|t| super::util::leaf(Tensor::from_data(TensorData::new(vec![2.0f32, 0.0], [2]), &t.device()))));
        Shdr { align: AlignHead { convs, scale, shift }, fusion: FusionNet { enc, dec, out } }
    }

    /// `rgb` `[1,3,H,W]`, `d3d`, `d2d`, `valid3d` (1 where D3D exists) `[1,1,H,W]`.
    pub fn forward(&self, rgb: Tensor<4>, d3d: Tensor<4>, d2d: Tensor<4>, valid3d: Tensor<4>) -> ShdrOutput {
        let [_, _, h, w] = d2d.dims();
        let mut x = Tensor::cat(vec![rgb.clone(), d3d.clone(), d2d.clone(), valid3d.clone()], 1);
        for c in &self.align.convs {
            x = relu(c.forward(x));
        }
        let c = x.dims()[1];
        let pooled = x.mean_dim(3).mean_dim(2).reshape([1, c]);
        let a = softplus(self.align.scale.forward(pooled.clone()), 1.0) + 1e-4;
        let b = self.align.shift.forward(pooled);
        let a = a.reshape([1]);
        let b = b.reshape([1]);
        let aligned = d2d * a.clone().reshape([1, 1, 1, 1]) + b.clone().reshape([1, 1, 1, 1]);
        // where D3D is missing, it is replaced by the aligned 2-D depth
        let d3f = d3d.clone() * valid3d.clone() + aligned.clone() * (valid3d.clone().neg() + 1.0);
        let diff = (d3f.clone() - aligned.clone()).abs();
        let inp = Tensor::cat(vec![rgb, d3f.clone(), aligned.clone(), diff, valid3d], 1);
        let mut skips = vec![];
        let mut y = inp;
        for (l, e) in self.fusion.enc.iter().enumerate() {
            if l > 0 {
                y = max_pool2d(y, MaxPoolOptions::new([2, 2]).with_ceil_mode(true));
            }
            y = e.forward(y);
            skips.push(y.clone());
        }
        skips.pop();
        for d in &self.fusion.dec {
            let s = skips.pop().expect("skip per decoder level");
            let [_, _, sh, sw] = s.dims();
            y = d.forward(Tensor::cat(vec![resize(y, sh, sw), s], 1));
        }
        let o = self.fusion.out.forward(y);
        let o = resize(o, h, w);
        let weight = sigmoid(o.clone().narrow(1, 0, 1));
        let delta = o.narrow(1, 1, 1);
        let refined = weight.clone() * aligned.clone() + (weight.clone().neg() + 1.0) * d3f + delta.clone();
        ShdrOutput { refined, weight, delta, aligned, a, b }
    }
}
