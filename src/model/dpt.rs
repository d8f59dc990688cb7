//! DPT depth head in VGGT's layout (`depth_head.*` keys map 1:1 after renaming
//! `resize_layers.{0,1,3}` and `output_conv2.{0,2}`), with configurable widths. Spatial
//! chain for a `h x w` token grid: projections to `4h, 2h, h, ceil(h/2)`, refinement back up
//! to `8h`, bilinear to the padded image size, then `exp` activation.

use super::config::DptConfig;
use super::util::{conv, resize, uv_embed};
use burn::nn::conv::{Conv2d, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::{LayerNorm, LayerNormConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

/// Residual conv unit: `conv2(relu(conv1(relu(x)))) + x`.
#[derive(Module, Debug)]
pub struct ResidualConvUnit {
    pub conv1: Conv2d,
    pub conv2: Conv2d,
}

impl ResidualConvUnit {
    fn new(f: usize, device: &Device) -> Self {
        ResidualConvUnit { conv1: conv(f, f, 3, 1, true, device), conv2: conv(f, f, 3, 1, true, device) }
    }
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.conv2.forward(relu(self.conv1.forward(relu(x.clone())))) + x
    }
}

/// Feature fusion block (`refinenet{1..4}`).
#[derive(Module, Debug)]
pub struct FusionBlock {
    pub res_unit1: Option<ResidualConvUnit>,
    pub res_unit2: ResidualConvUnit,
    pub out_conv: Conv2d,
}

impl FusionBlock {
    fn new(f: usize, with_skip: bool, device: &Device) -> Self {
        FusionBlock {
            res_unit1: with_skip.then(|| ResidualConvUnit::new(f, device)),
            res_unit2: ResidualConvUnit::new(f, device),
            out_conv: conv(f, f, 1, 1, true, device),
        }
    }
    fn forward(&self, x: Tensor<4>, skip: Option<Tensor<4>>, size: [usize; 2]) -> Tensor<4> {
        let mut out = x;
        if let (Some(s), Some(ru)) = (skip, &self.res_unit1) {
            out = out + ru.forward(s);
        }
        let out = self.res_unit2.forward(out);
        self.out_conv.forward(resize(out, size[0], size[1]))
    }
}

#[derive(Module, Debug)]
pub struct DptScratch {
    pub layer1_rn: Conv2d,
    pub layer2_rn: Conv2d,
    pub layer3_rn: Conv2d,
    pub layer4_rn: Conv2d,
    pub refinenet1: FusionBlock,
    pub refinenet2: FusionBlock,
    pub refinenet3: FusionBlock,
    pub refinenet4: FusionBlock,
    pub output_conv1: Conv2d,
    pub output_conv2a: Conv2d,
    pub output_conv2b: Conv2d,
}

/// The head: tokens of four layers in, depth + confidence out.
#[derive(Module, Debug)]
pub struct DptHead {
    pub norm: LayerNorm,
    pub projects: Vec<Conv2d>,
    pub resize0: ConvTranspose2d,
    pub resize1: ConvTranspose2d,
    pub resize3: Conv2d,
    pub scratch: DptScratch,
}

/// Raw head output before activation, `[1, 2, Hp, Wp]` (channel 0 depth logit, 1 confidence).
pub struct DptOutput {
    pub raw: Tensor<4>,
}

impl DptHead {
    /// `dim_in` = 2C (frame and global tokens concatenated).
    pub fn new(dim_in: usize, c: &DptConfig, device: &Device) -> Self {
        let oc = c.out_channels;
        let f = c.features;
        let convt = |ch: usize, k: usize| ConvTranspose2dConfig::new([ch, ch], [k, k]).with_stride([k, k]).init(device);
        let half = (f / 2).max(1);
        // The depth logit is a log-residual on the prior: start near 0 so D2D starts at D0.
        let mut last = conv(c.head_features, 2, 1, 1, true, device);
        last.weight = last.weight.init_mapper(|w| super::util::leaf(w.mul_scalar(0.01)));
        last.bias = last.bias.map(|b| b.init_mapper(|t| super::util::leaf(t.zeros_like())));
        DptHead {
            norm: LayerNormConfig::new(dim_in).init(device),
            projects: oc.iter().map(|&o| conv(dim_in, o, 1, 1, true, device)).collect(),
            resize0: convt(oc[0], 4),
            resize1: convt(oc[1], 2),
            resize3: conv(oc[3], oc[3], 3, 2, true, device),
            scratch: DptScratch {
                layer1_rn: conv(oc[0], f, 3, 1, false, device),
                layer2_rn: conv(oc[1], f, 3, 1, false, device),
                layer3_rn: conv(oc[2], f, 3, 1, false, device),
                layer4_rn: conv(oc[3], f, 3, 1, false, device),
                refinenet1: FusionBlock::new(f, true, device),
                refinenet2: FusionBlock::new(f, true, device),
                refinenet3: FusionBlock::new(f, true, device),
                refinenet4: FusionBlock::new(f, false, device),
                output_conv1: conv(f, half, 3, 1, true, device),
                output_conv2a: conv(half, c.head_features, 3, 1, true, device),
                output_conv2b: last,
            },
        }
    }

    /// `layers`: four `[1, M, dim_in]` patch-token tensors of a `rows x cols` grid; output at
    /// `out_h x out_w` (the padded image size).
    pub fn forward(&self, layers: [Tensor<3>; 4], rows: usize, cols: usize, out_h: usize, out_w: usize) -> DptOutput {
        let device = layers[0].device();
        let aspect = cols as f32 / rows as f32;
        let mut feats = Vec::with_capacity(4);
        for (i, t) in layers.into_iter().enumerate() {
            let [_, m, c] = t.dims();
            debug_assert_eq!(m, rows * cols);
            let x = self.norm.forward(t).swap_dims(1, 2).reshape([1, c, rows, cols]);
            let x = self.projects[i].forward(x);
            let ch = x.dims()[1];
            let x = x + uv_embed(ch, rows, cols, aspect, &device).mul_scalar(0.1);
            let x = match i {
                0 => self.resize0.forward(x),
                1 => self.resize1.forward(x),
                2 => x,
                _ => self.resize3.forward(x),
            };
            feats.push(x);
        }
        let s = &self.scratch;
        let l4 = s.layer4_rn.forward(feats.pop().unwrap());
        let l3 = s.layer3_rn.forward(feats.pop().unwrap());
        let l2 = s.layer2_rn.forward(feats.pop().unwrap());
        let l1 = s.layer1_rn.forward(feats.pop().unwrap());
        let size = |t: &Tensor<4>| [t.dims()[2], t.dims()[3]];
        let out = s.refinenet4.forward(l4, None, size(&l3));
        let out = s.refinenet3.forward(out, Some(l3), size(&l2));
        let out = s.refinenet2.forward(out, Some(l2), size(&l1));
        let [h1, w1] = size(&l1);
        let out = s.refinenet1.forward(out, Some(l1), [2 * h1, 2 * w1]);
        let out = s.output_conv1.forward(out);
        let out = resize(out, out_h, out_w);
        let ch = out.dims()[1];
        let out = out + uv_embed(ch, out_h, out_w, aspect, &device).mul_scalar(0.1);
        let raw = s.output_conv2b.forward(relu(s.output_conv2a.forward(out)));
        DptOutput { raw }
    }
}
