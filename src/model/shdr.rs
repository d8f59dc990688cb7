//! SHDR, the scale-aligned hybrid depth refiner:
//! `(a, b) = psi_align(I, D3D, D2D)`, `D2D~ = a D2D + b`,
//! `(W, dD) = F_fusion(I, D3D, D2D~, |D3D - D2D~|)`,
//! `D* = W D2D~ + (1 - W) D3D + dD`, all in units of the view's depth scale `s`
//! (mean valid prior depth), so the module is scale invariant.
//!
//! Beyond the paper, `F_fusion` also sees the prior's validity and the multi-view
//! agreement of the prior depth with the previous views (the fraction that confirm each
//! pixel, and how many views were there to ask), optionally the photometric sweep's
//! evidence about it ([`ShdrCues`], [`super::cues`]), and predicts a per-pixel **confidence**
//! `C` in `(0, 1)`: fusion drops pixels with `C < 0.5` (floaters, haze, holes that stay
//! holes). `D*` is not multiplied by the prior's mask: where the prior is missing or wrong
//! the network may fill or move the surface and keep it with a high confidence.

use super::config::{ShdrConfig, ShdrCues};
use super::util::{conv, resize};
use burn::nn::conv::Conv2d;
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{relu, sigmoid, softplus};
use burn::tensor::module::max_pool2d;
use burn::tensor::ops::MaxPoolOptions;

/// Channels into `F_fusion` before the cues: RGB, D3D (filled), aligned D2D,
/// |difference|, D3D validity; the cue planes ([`ShdrCues::planes`]) follow.
pub const FUSION_IMAGE_INPUTS: usize = 7;

/// Channels into `F_fusion` with `cues`.
pub fn fusion_inputs(cues: ShdrCues) -> usize {
    FUSION_IMAGE_INPUTS + cues.planes()
}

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
    /// A 1x1 conv from the U-Net's inputs straight to the confidence logit (starts at
    /// zero): a per-pixel logistic regression on the cues (agreement, |D3D - D2D|,
    /// validity) that learns in few steps, beside the U-Net's context.
    pub confidence_skip: Conv2d,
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
    /// Keep-probability `C`; its logit starts at +1 where the prior is valid, -1 elsewhere (a change of 1 flips a pixel, so short fine-tuning can learn rejections).
    pub confidence: Tensor<4>,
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
        scale.weight = scale.weight.init_mapper(|w| super::util::leaf(w.mul_scalar(0.01)));
        scale.bias = scale.bias.map(|b| b.init_mapper(|t| super::util::leaf(t.zeros_like() + 0.5413)));
        shift.weight = shift.weight.init_mapper(|w| super::util::leaf(w.mul_scalar(0.01)));
        shift.bias = shift.bias.map(|b| b.init_mapper(|t| super::util::leaf(t.zeros_like())));
        let fc = &c.fusion_channels;
        let mut enc = vec![];
        let mut cin = fusion_inputs(c.cues);
        for &ch in fc {
            enc.push(DoubleConv::new(cin, ch, device));
            cin = ch;
        }
        let dec = (0..fc.len() - 1).rev().map(|l| DoubleConv::new(fc[l + 1] + fc[l], fc[l], device)).collect();
        let mut out = conv(fc[0], 3, 1, 1, true, device);
        // small residual dD, W starts at sigmoid(2) = 0.88 (trust the aligned 2-D depth,
        // which starts at the prior), the confidence logit at the prior's validity offset
        out.weight = out.weight.init_mapper(|w| super::util::leaf(w.mul_scalar(0.01)));
        out.bias = out.bias.map(|b| b.init_mapper(|t| super::util::leaf(Tensor::from_data(TensorData::new(vec![2.0f32, 0.0, 0.0], [3]), &t.device()))));
        let mut confidence_skip = conv(fusion_inputs(c.cues), 1, 1, 1, true, device);
        confidence_skip.weight = confidence_skip.weight.init_mapper(|w| super::util::leaf(w.zeros_like()));
        confidence_skip.bias = confidence_skip.bias.map(|b| b.init_mapper(|t| super::util::leaf(t.zeros_like())));
        Shdr { align: AlignHead { convs, scale, shift }, fusion: FusionNet { enc, dec, out, confidence_skip } }
    }

    /// `rgb` `[1,3,H,W]`, `d3d`, `d2d`, `valid3d` (1 where D3D exists) `[1,1,H,W]`,
    /// `cues` `[1, planes, H, W]` ([`ShdrCues`]): prior validity (0/1), the fraction of
    /// previous views agreeing with the prior depth, and the number of previous views
    /// asked / the window (a constant plane); then, with the sweep, its five planes (see
    /// `network::sweep_cues`).
    ///
    /// `crop` (`y0, x0, height, width`, pixels) runs the fusion U-Net on that window only
    /// (training: SHDR's cost is per pixel); the alignment still sees the whole view, and
    /// every output map is the window's.
    /// The same network reading the sweep's cue planes too ([`ShdrCues::AgreementAndSweep`]),
    /// computing exactly what it computed before: the new inputs' weights in the U-Net's
    /// first layer and the confidence skip start at zero. For fine-tuning weights trained
    /// on the agreement cues alone.
    pub fn with_sweep_cues(mut self) -> Self {
        let extra = ShdrCues::AgreementAndSweep.planes() - ShdrCues::Agreement.planes();
        let widen = |w: Tensor<4>| {
            let [o, _, kh, kw] = w.dims();
            let zeros = Tensor::zeros([o, extra, kh, kw], &w.device());
            super::util::leaf(Tensor::cat(vec![w, zeros], 1))
        };
        let first = &mut self.fusion.enc[0].conv1;
        first.weight = first.weight.clone().map(widen);
        self.fusion.confidence_skip.weight = self.fusion.confidence_skip.weight.clone().map(widen);
        self
    }

    pub fn forward(&self, rgb: Tensor<4>, d3d: Tensor<4>, d2d: Tensor<4>, valid3d: Tensor<4>, cues: Tensor<4>, crop: Option<[usize; 4]>) -> ShdrOutput {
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
        let window = |t: Tensor<4>| match crop {
            Some([y0, x0, ch, cw]) => t.narrow(2, y0, ch).narrow(3, x0, cw),
            None => t,
        };
        let (rgb, d3d, aligned, valid3d, cues) = (window(rgb), window(d3d), window(aligned), window(valid3d), window(cues));
        let [_, _, h, w] = aligned.dims();
        // where D3D is missing, it is replaced by the aligned 2-D depth
        let d3f = d3d.clone() * valid3d.clone() + aligned.clone() * (valid3d.clone().neg() + 1.0);
        let diff = (d3f.clone() - aligned.clone()).abs();
        let valid0 = cues.clone().narrow(1, 0, 1);
        let inp = Tensor::cat(vec![rgb, d3f.clone(), aligned.clone(), diff, valid3d, cues], 1);
        let skip = self.fusion.confidence_skip.forward(inp.clone());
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
        let delta = o.clone().narrow(1, 1, 1);
        let confidence = sigmoid(o.narrow(1, 2, 1) + skip + valid0.mul_scalar(2.0) - 1.0);
        let refined = weight.clone() * aligned.clone() + (weight.clone().neg() + 1.0) * d3f + delta.clone();
        ShdrOutput { refined, confidence, weight, delta, aligned, a, b }
    }
}
