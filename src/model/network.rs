//! The whole AnyGS2Mesh network and its two execution modes:
//! * **streaming**: one view per call against a [`StreamState`] (live KV cache), and
//! * **batched**: all views at once with a block-causal mask (training, and the reference
//!   the streaming path must equal).
//!
//! Per view: SPGE tokens -> SPGE groups (local, cross, causal view) -> GSRT pairs (frame,
//! causal global) -> fusion with the scene's 3-D tokens -> DPT depth `D2D` (a log-residual on
//! the normalised prior depth) ; the Gaussian head's Gaussians rendered to `D3D` ; SHDR ->
//! `D*`. Depths inside the network are in units of the view's scale `s` (mean valid prior
//! depth); outputs are metric (scene units, z along the optical axis).

use super::association::{PatchAssociation, associate};
use super::config::ModelConfig;
use super::cues::CueHistory;
use super::dpt::DptHead;
use super::gauss_head::{GaussianHead, PredictedGaussians, render_depth};
use super::gsrt::Gsrt;
use super::kv_cache::KvCache;
use super::ptv3::{HierarchyIndex, Ptv3};
use super::rope::RopeTables;
use super::shdr::Shdr;
use super::spge::{Spge, WindowLayout, view_rope};
use super::util::float;
use super::voxel::{Hierarchy, Voxels, voxelize};
use super::{ModelError, attention::block_causal_mask};
use crate::camera::Camera;
use crate::scene::GaussianScene;
use burn::prelude::*;
use glam::{Mat3, Quat, Vec3};

/// The network's parameters.
#[derive(Module, Debug)]
pub struct AnyGs2MeshNet {
    pub spge: Spge,
    pub gsrt: Gsrt,
    pub ptv3: Ptv3,
    pub gauss_head: GaussianHead,
    pub depth_head: DptHead,
    pub shdr: Shdr,
}

impl AnyGs2MeshNet {
    pub fn new(c: &ModelConfig, device: &Device) -> Self {
        AnyGs2MeshNet {
            spge: Spge::new(c, device),
            gsrt: Gsrt::new(c, device),
            ptv3: Ptv3::new(&c.ptv3, device),
            gauss_head: GaussianHead::new(c.ptv3.out_dim, c.gauss_head.hidden, device),
            depth_head: DptHead::new(2 * c.dim, &c.dpt, device),
            shdr: Shdr::new(&c.shdr, device),
        }
    }
}

/// One view's priors as rendered from the Gaussians (all `H x W`, row-major). The normal
/// input plane is derived from the prior depth inside the network
/// ([`crate::depth::normals`]), so rendered views, published views and training see the
/// same normals whatever their source carries.
#[derive(Debug, Clone, Copy)]
pub struct ViewInput<'a> {
    pub camera: &'a Camera,
    /// RGB in `[0, 1]`, interleaved `H x W x 3`.
    pub rgb: &'a [f32],
    /// Prior depth (z, scene units); `<= 0` or non-finite = invalid.
    pub depth: &'a [f32],
    /// Valid prior geometry.
    pub mask: &'a [bool],
    /// The render's expected depth (z, scene units), or empty where the source has none
    /// (the sweep's spread cue is then 0; [`super::cues`]).
    pub expected: &'a [f32],
}

impl ViewInput<'_> {
    /// Checks sizes and values; the error names the field.
    pub fn validate(&self) -> Result<(), ModelError> {
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        let n = w * h;
        let bad = |field: &str, len: usize, want: usize| ModelError::Input(format!("{field}: {len} values, expected {want} for {w}x{h}"));
        if self.rgb.len() != 3 * n {
            return Err(bad("rgb", self.rgb.len(), 3 * n));
        }
        if self.depth.len() != n {
            return Err(bad("depth", self.depth.len(), n));
        }
        if self.mask.len() != n {
            return Err(bad("mask", self.mask.len(), n));
        }
        if !self.expected.is_empty() && self.expected.len() != n {
            return Err(bad("expected", self.expected.len(), n));
        }
        if w < 1 || h < 1 {
            return Err(ModelError::Input("empty image".into()));
        }
        Ok(())
    }
}

pub use super::cues::CUE_WINDOW;

/// The network's per-view outputs (tensors keep their autodiff graph in training).
#[derive(Debug, Clone)]
pub struct ViewPrediction {
    /// `[H, W]` refined metric depth `D*` (every pixel; not masked by the prior).
    pub depth: Tensor<2>,
    /// `[H, W]` keep-probability of `D*`; fusion keeps pixels with `confidence >= 0.5`.
    pub confidence: Tensor<2>,
    /// `[H, W]` 1 where the prior had a valid depth (an input, not a limit on `D*`).
    pub prior_valid: Tensor<2>,
    /// With the sweep's cues: the prior after the sweep (the whole view, `H x W` metric
    /// z-depth, 0 = none, whatever the training window), as `--depth photometric` moves it.
    pub swept: Option<Vec<f32>>,
    /// `[H, W]` metric `a D2D + b` and `D3D`, the SHDR weight `W`.
    pub d2d: Tensor<2>,
    pub d3d: Tensor<2>,
    pub weight: Tensor<2>,
    /// View scale `s` (mean valid prior depth).
    pub scale: f32,
    /// The training crop `[y0, x0, h, w]` every map above covers (`None`: the whole view).
    pub window: Option<[usize; 4]>,
}

/// The scene's 3-D stream, computed once per scene.
#[derive(Debug, Clone)]
pub struct SceneContext {
    pub voxels: Voxels,
    pub index: HierarchyIndex,
    /// `[N, C_g]` 3-D tokens.
    pub f3d: Tensor<2>,
    /// `[N + 1, C]` projected for the fusion (zero padding row last).
    pub g3: Tensor<2>,
    pub gaussians: PredictedGaussians,
}

/// The live streaming state: KV cache, the first view's frame (pose normalisation) and
/// what the multi-view cues need of the previous views, all causal.
#[derive(Debug, Clone)]
pub struct StreamState {
    pub cache: KvCache,
    pub anchor: Option<Anchor>,
    pub views: u64,
    pub cues: CueHistory,
}

/// The first view defines the pose frame: poses are expressed relative to its camera and
/// translations divided by its depth scale.
#[derive(Debug, Clone)]
pub struct Anchor {
    pub rotation: Mat3,
    pub translation: Vec3,
    pub scale: f32,
}

impl StreamState {
    pub fn new(c: &ModelConfig) -> Self {
        StreamState { cache: KvCache::new(c.causal_layers(), c.dim, c.kv), anchor: None, views: 0, cues: CueHistory::new(c.shdr.cues) }
    }
}

/// What SHDR reads for one view (units of the view's depth scale; `[1, C, H, W]`).
#[derive(Debug, Clone)]
pub struct ShdrInputs {
    pub rgb: Tensor<4>,
    /// The Gaussian head's depth (0 where it renders nothing) and where it is valid.
    pub d3d: Tensor<4>,
    pub valid3d: Tensor<4>,
    /// The DPT head's depth.
    pub d2d: Tensor<4>,
    /// The cue planes ([`super::cues::CueHistory::compute`]).
    pub cues: Tensor<4>,
    /// See [`ViewPrediction::swept`].
    pub swept: Option<Vec<f32>>,
    /// The prior's validity.
    pub valid0: Tensor<4>,
    /// The view's depth scale (metres per unit).
    pub scale: f32,
}

impl ShdrInputs {
    /// The same inputs cut from the autodiff graph (constants for a frozen trunk).
    pub fn detach(self) -> Self {
        ShdrInputs {
            rgb: self.rgb.detach(),
            d3d: self.d3d.detach(),
            valid3d: self.valid3d.detach(),
            d2d: self.d2d.detach(),
            cues: self.cues.detach(),
            swept: self.swept,
            valid0: self.valid0.detach(),
            scale: self.scale,
        }
    }
}

/// Host-side preparation of one view.
struct Prepared {
    camera: Camera,
    w: usize,
    h: usize,
    rows: usize,
    cols: usize,
    scale: f32,
    rgb_stem: Tensor<4>,
    rgb: Tensor<4>,
    depth_in: Tensor<4>,
    normal_in: Tensor<4>,
    log_d0: Tensor<4>,
    valid0: Tensor<4>,
    /// `[1, planes, H, W]` the cue planes.
    cues: Tensor<4>,
    swept: Option<Vec<f32>>,
    /// The prior depth as the agreement cue reads it (`H x W`, 0 = invalid), remembered
    /// for the views that follow.
    prior: Vec<f32>,
    win: WindowLayout,
    rope: RopeTables,
    assoc: PatchAssociation,
    tokens: usize,
}

const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// 9-d pose encoding (VGGT `absT_quaR_FoV`): translation, quaternion (xyzw), fov_h, fov_w
/// of the camera relative to the anchor (`E_i E_0^-1`, translation / anchor scale).
pub fn pose_encoding(cam: &Camera, anchor: &Anchor) -> [f32; 9] {
    let r = cam.rotation * anchor.rotation.transpose();
    let t = (cam.translation - r * anchor.translation) / anchor.scale.max(1e-6);
    let q = Quat::from_mat3(&r).normalize();
    let fov_h = 2.0 * ((cam.height as f32 / 2.0) / cam.fy).atan();
    let fov_w = 2.0 * ((cam.width as f32 / 2.0) / cam.fx).atan();
    [t.x, t.y, t.z, q.x, q.y, q.z, q.w, fov_h, fov_w]
}

/// Mean of the valid prior depths (the view's scale `s`), `None` without any.
pub fn depth_scale(depth: &[f32], mask: &[bool]) -> Option<f32> {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (d, &m) in depth.iter().zip(mask) {
        if m && d.is_finite() && *d > 0.0 {
            sum += *d as f64;
            n += 1;
        }
    }
    (n > 0).then(|| (sum / n as f64) as f32)
}

/// A view's prior depth as the agreement cue reads it: the depth where the mask and the
/// value are valid, 0 elsewhere.
fn prior_depth(v: &ViewInput) -> Vec<f32> {
    v.depth.iter().zip(v.mask).map(|(&d, &m)| if m && d.is_finite() && d > 0.0 { d } else { 0.0 }).collect()
}

/// Parts of the network switched off: at inference, to measure what each part of trained
/// weights is worth (README, the network table); in training (`train --ablation`), for
/// weights that then always run so ([`crate::model::ModelConfig::trained_without`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
pub enum Ablation {
    /// The whole network.
    #[default]
    Full,
    /// No 3-D Gaussian stream: the 2-D tokens skip the fusion with the scene's 3-D
    /// tokens, and SHDR gets no `D3D` (as where the Gaussian head renders nothing).
    Without3d,
    /// No SHDR: `D*` is the DPT head's `D2D`, kept wherever the prior was valid.
    WithoutShdr,
}

/// The network plus its config, on a device.
#[derive(Debug, Clone)]
pub struct Network {
    pub net: AnyGs2MeshNet,
    pub config: ModelConfig,
    pub device: Device,
    pub ablation: Ablation,
    /// Training only: run SHDR on a `height x width` window of each view (origin from
    /// `seed` and the view's index), so a step costs a fraction of a full view. `None` at
    /// inference.
    pub shdr_crop: Option<ShdrCrop>,
}

/// See [`Network::shdr_crop`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShdrCrop {
    pub height: usize,
    pub width: usize,
    pub seed: u64,
}

impl ShdrCrop {
    /// The window `[y0, x0, h, w]` for view `index` of an `h x w` image.
    pub fn window(&self, index: usize, h: usize, w: usize) -> [usize; 4] {
        let (ch, cw) = (self.height.min(h), self.width.min(w));
        let mut z = self.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (index as u64).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 31)).wrapping_mul(0x94d0_49bb_1331_11eb);
        let y0 = (z % (h - ch + 1) as u64) as usize;
        let x0 = ((z >> 32) % (w - cw + 1) as u64) as usize;
        [y0, x0, ch, cw]
    }
}

/// Where causal layers get their past from.
#[allow(clippy::large_enum_variant)] // one per pass, never stored in bulk
enum Causal<'a> {
    Stream(&'a mut KvCache),
    /// All views at once: token counts, their concatenated RoPE tables and the
    /// block-causal mask, built once per pass and shared by every causal layer.
    Batch {
        lens: Vec<usize>,
        rope: RopeTables,
        mask: Tensor<4, Bool>,
    },
}

impl Network {
    pub fn new(config: ModelConfig, device: Device) -> Result<Self, ModelError> {
        config.validate().map_err(ModelError::Config)?;
        let net = AnyGs2MeshNet::new(&config, &device);
        let ablation = config.trained_without;
        Ok(Network { net, config, device, ablation, shdr_crop: None })
    }

    /// Draws every parameter's initial value now, in module order. A new network is lazy
    /// (nothing is drawn until a parameter is read, so one built to receive a weight file
    /// skips the random init); a fresh one that will be trained or saved is materialised
    /// right after the backend is seeded, so its values depend on the seed alone and not on
    /// which layer a first pass happens to read first.
    pub fn materialise(&self) {
        struct Read;
        impl burn::module::ModuleVisitor for Read {
            fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
                let _ = param.val();
            }
        }
        self.net.visit(&mut Read);
    }

    pub fn specials(&self) -> usize {
        1 + self.config.registers
    }

    /// Voxelises the scene and runs the 3-D stream and the Gaussian head. `shift` rotates
    /// PTv3's order assignment (0 at inference; random in training).
    pub fn encode_scene(&self, scene: &GaussianScene, shift: usize) -> Result<SceneContext, ModelError> {
        let voxels = voxelize(scene, self.config.ptv3.grid);
        if voxels.is_empty() {
            return Err(ModelError::Input("scene has no finite Gaussians to voxelise".into()));
        }
        let h = Hierarchy::new(voxels.coords.clone(), self.net.ptv3.levels());
        let index = HierarchyIndex::new(&h, self.config.ptv3.patch, &self.device);
        let f3d = self.net.ptv3.forward(&voxels, &index, shift, &self.device);
        let g3 = self.net.gsrt.fusion.project_tokens(f3d.clone());
        let gaussians = self.net.gauss_head.forward(f3d.clone(), &voxels, &self.device);
        Ok(SceneContext { voxels, index, f3d, g3, gaussians })
    }

    /// Host-side inputs of one view; `history` holds what the cues need of the previous
    /// views, read only.
    fn prepare(&self, v: &ViewInput, scene: &SceneContext, history: &CueHistory) -> Result<Prepared, ModelError> {
        v.validate()?;
        let dev = &self.device;
        let cam = v.camera;
        let (w, h) = (cam.width as usize, cam.height as usize);
        let p = self.config.patch_size;
        let (rows, cols) = (h.div_ceil(p), w.div_ceil(p));
        let (hp, wp) = (rows * p, cols * p);
        let scale = depth_scale(v.depth, v.mask).ok_or_else(|| ModelError::Input(format!("view '{}' has no valid prior depth", cam.name)))?;
        let mut rgb_stem = vec![0.0f32; 3 * hp * wp];
        let mut rgb = vec![0.0f32; 3 * h * w];
        let mut depth_in = vec![0.0f32; 2 * hp * wp];
        let mut normal_in = vec![0.0f32; 4 * hp * wp];
        let mut log_d0 = vec![0.0f32; h * w];
        let mut valid0 = vec![0.0f32; h * w];
        let d0: Vec<f32> = prior_depth(v);
        let normal = crate::depth::normals::normals_from_depth(cam, &d0, crate::depth::normals::NormalFrame::Camera);
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let j = y * wp + x;
                for c in 0..3 {
                    let val = v.rgb[3 * i + c];
                    let val = if val.is_finite() { val.clamp(0.0, 1.0) } else { 0.0 };
                    rgb[c * h * w + i] = val;
                    rgb_stem[c * hp * wp + j] = (val - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
                }
                let d = v.depth[i];
                let ok = v.mask[i] && d.is_finite() && d > 0.0;
                if ok {
                    let dn = d / scale;
                    depth_in[j] = dn;
                    depth_in[hp * wp + j] = 1.0;
                    log_d0[i] = dn.ln();
                    valid0[i] = 1.0;
                    let nc = Vec3::from_slice(&normal[3 * i..]);
                    normal_in[j] = nc.x;
                    normal_in[hp * wp + j] = nc.y;
                    normal_in[2 * hp * wp + j] = nc.z;
                    normal_in[3 * hp * wp + j] = if nc == Vec3::ZERO { 0.0 } else { 1.0 };
                }
            }
        }
        let cues = history.compute(cam, v.rgb, &d0, v.expected);
        let planes = cues.planes.len() / (h * w);
        let specials = self.specials();
        let c = &self.config;
        let assoc = associate(&scene.voxels.mean, cam, &d0, p, c.assoc.max_per_patch, c.assoc.rel_threshold);
        Ok(Prepared {
            camera: cam.clone(),
            w,
            h,
            rows,
            cols,
            scale,
            rgb_stem: float(rgb_stem, [1, 3, hp, wp], dev),
            rgb: float(rgb, [1, 3, h, w], dev),
            depth_in: float(depth_in, [1, 2, hp, wp], dev),
            normal_in: float(normal_in, [1, 4, hp, wp], dev),
            log_d0: float(log_d0, [1, 1, h, w], dev),
            valid0: float(valid0, [1, 1, h, w], dev),
            cues: float(cues.planes, [1, planes, h, w], dev),
            swept: cues.swept,
            prior: d0,
            win: WindowLayout::new(rows, cols, c.window, specials, c.head_dim(), c.rope_freq, dev),
            rope: view_rope(specials, rows, cols, c.head_dim(), c.rope_freq, dev),
            assoc,
            tokens: specials + rows * cols,
        })
    }

    /// One causal layer over the views in `xs`.
    fn causal(&self, block: &super::attention::Block, layer: usize, xs: Vec<Tensor<3>>, views: &[Prepared], mode: &mut Causal) -> Vec<Tensor<3>> {
        match mode {
            Causal::Stream(cache) => {
                debug_assert_eq!(xs.len(), 1);
                let x = xs.into_iter().next().unwrap();
                let (o, k, v) = block.forward_cached(x, Some(&views[0].rope), cache.past(layer));
                cache.append(layer, k, v);
                vec![o]
            }
            Causal::Batch { lens, rope, mask } => {
                let out = block.forward(Tensor::cat(xs, 1), Some(rope), Some(mask.clone()));
                let mut off = 0;
                lens.iter()
                    .map(|&l| {
                        let t = out.clone().narrow(1, off, l);
                        off += l;
                        t
                    })
                    .collect()
            }
        }
    }

    /// Runs the trunk and heads for `views` (one in streaming mode, all in batch mode).
    fn run(&self, views: &[Prepared], poses: &[[f32; 9]], first: &[bool], scene: &SceneContext, mode: &mut Causal) -> Vec<ViewPrediction> {
        let inputs = self.run_to_shdr(views, poses, first, scene, mode);
        inputs.iter().enumerate().map(|(i, x)| self.finish(x, i)).collect()
    }

    /// Runs the trunk and the heads up to SHDR's inputs.
    fn run_to_shdr(&self, views: &[Prepared], poses: &[[f32; 9]], first: &[bool], scene: &SceneContext, mode: &mut Causal) -> Vec<ShdrInputs> {
        let net = &self.net;
        let c = &self.config;
        let sp = self.specials();
        let dev = &self.device;
        let mut xs: Vec<Tensor<3>> = views
            .iter()
            .zip(poses)
            .zip(first)
            .map(|((p, pose), &f)| {
                net.spge.embed(p.rgb_stem.clone(), p.depth_in.clone(), p.normal_in.clone(), float(pose.to_vec(), [1, 9], dev), f, p.rows, p.cols)
            })
            .collect();
        let mut layer = 0;
        for g in 0..c.spge_groups {
            xs = xs.into_iter().zip(views).map(|(x, p)| net.spge.local(g, x, &p.win, sp)).collect();
            xs = xs.into_iter().zip(views).map(|(x, p)| net.spge.cross(g, x, &p.rope)).collect();
            xs = self.causal(&net.spge.view_blocks[g], layer, xs, views, mode);
            layer += 1;
        }
        let mut inter: Vec<Vec<(usize, Tensor<3>)>> = vec![vec![]; views.len()];
        for i in 0..c.gsrt_depth {
            let fr: Vec<Tensor<3>> = xs.into_iter().zip(views).map(|(x, p)| net.gsrt.frame_blocks[i].forward(x, Some(&p.rope), None)).collect();
            let mut gl = self.causal(&net.gsrt.global_blocks[i], layer, fr.clone(), views, mode);
            layer += 1;
            if i + 1 == c.gsrt_depth && self.ablation != Ablation::Without3d {
                gl = gl.into_iter().zip(views).map(|(x, p)| net.gsrt.fusion.forward(x, &scene.g3, &p.assoc, &p.win, sp)).collect();
            }
            if c.dpt.layers.contains(&i) {
                for (v, (f, g)) in fr.into_iter().zip(gl.iter()).enumerate() {
                    inter[v].push((i, Tensor::cat(vec![f, g.clone()], 2)));
                }
            }
            xs = gl;
        }
        views
            .iter()
            .zip(inter)
            .map(|(p, layers)| {
                let m = p.rows * p.cols;
                let pick = |l: usize| layers.iter().find(|(i, _)| *i == l).expect("DPT layer kept").1.clone().narrow(1, sp, m);
                let layers: [Tensor<3>; 4] = c.dpt.layers.map(pick);
                let ps = c.patch_size;
                let raw = net.depth_head.forward(layers, p.rows, p.cols, p.rows * ps, p.cols * ps).raw;
                let raw = raw.narrow(2, 0, p.h).narrow(3, 0, p.w);
                let d2d = (raw.narrow(1, 0, 1) + p.log_d0.clone()).clamp(-10.0, 10.0).exp();
                self.shdr_inputs(p, d2d, scene)
            })
            .collect()
    }

    /// Renders `D3D` and gathers what SHDR reads.
    fn shdr_inputs(&self, p: &Prepared, d2d: Tensor<4>, scene: &SceneContext) -> ShdrInputs {
        let r = render_depth(&scene.gaussians, &p.camera, self.config.gauss_head.max_per_pixel);
        let (h, w) = (p.h, p.w);
        let mut valid3d = r.alpha.clone().greater_equal_elem(0.5).float() * r.depth.clone().greater_elem(0.0).float();
        if self.ablation == Ablation::Without3d {
            valid3d = valid3d.zeros_like();
        }
        let d3d = (r.depth / p.scale).reshape([1, 1, h, w]) * valid3d.clone().reshape([1, 1, h, w]);
        ShdrInputs {
            rgb: p.rgb.clone(),
            d3d,
            d2d,
            valid3d: valid3d.reshape([1, 1, h, w]),
            cues: p.cues.clone(),
            swept: p.swept.clone(),
            valid0: p.valid0.clone(),
            scale: p.scale,
        }
    }

    /// Runs SHDR on `x` and converts to metric depth. `index`: the view's place in the
    /// pass (it picks the training crop).
    pub fn finish(&self, x: &ShdrInputs, index: usize) -> ViewPrediction {
        let [_, _, h, w] = x.d2d.dims();
        let (d3d, d2d, s) = (x.d3d.clone(), x.d2d.clone(), x.scale);
        if self.ablation == Ablation::WithoutShdr {
            let prior_valid = x.valid0.clone().reshape([h, w]);
            return ViewPrediction {
                depth: d2d.clone().reshape([h, w]).mul_scalar(s),
                confidence: prior_valid.clone(),
                prior_valid,
                d2d: d2d.reshape([h, w]).mul_scalar(s),
                d3d: d3d.reshape([h, w]).mul_scalar(s),
                weight: Tensor::ones([h, w], &self.device),
                swept: x.swept.clone(),
                scale: s,
                window: None,
            };
        }
        let window = self.shdr_crop.map(|c| c.window(index, h, w));
        let out = self.net.shdr.forward(x.rgb.clone(), d3d.clone(), d2d, x.valid3d.clone(), x.cues.clone(), window);
        let [y0, x0, h, w] = window.unwrap_or([0, 0, h, w]);
        let cut = |t: Tensor<4>| t.narrow(2, y0, h).narrow(3, x0, w).reshape([h, w]);
        ViewPrediction {
            depth: out.refined.reshape([h, w]).clamp_min(0.0).mul_scalar(s),
            confidence: out.confidence.reshape([h, w]),
            prior_valid: cut(x.valid0.clone()),
            d2d: out.aligned.reshape([h, w]).mul_scalar(s),
            d3d: cut(d3d).mul_scalar(s),
            weight: out.weight.reshape([h, w]),
            swept: x.swept.clone(),
            scale: s,
            window,
        }
    }

    /// Streaming: encodes `view` against `state`'s KV cache and appends it. On error the
    /// state is unchanged.
    pub fn forward_view(&self, view: &ViewInput, scene: &SceneContext, state: &mut StreamState) -> Result<ViewPrediction, ModelError> {
        let x = self.forward_view_to_shdr(view, scene, state)?;
        Ok(self.finish(&x, 0))
    }

    /// [`Network::forward_view`] up to SHDR's inputs (training SHDR on a frozen trunk
    /// caches them: the trunk's outputs for a stream do not change while SHDR trains).
    pub fn forward_view_to_shdr(&self, view: &ViewInput, scene: &SceneContext, state: &mut StreamState) -> Result<ShdrInputs, ModelError> {
        let p = self.prepare(view, scene, &state.cues)?;
        let first = state.views == 0;
        let anchor = state.anchor.clone().unwrap_or(Anchor { rotation: view.camera.rotation, translation: view.camera.translation, scale: p.scale });
        let pose = pose_encoding(view.camera, &anchor);
        state.cache.reserve(state.views, p.tokens)?;
        let tokens = p.tokens;
        let views = [p];
        let mut out = {
            let mut mode = Causal::Stream(&mut state.cache);
            self.run_to_shdr(&views, &[pose], &[first], scene, &mut mode)
        };
        state.cache.commit(state.views, tokens);
        state.cues.remember(view.camera, view.rgb, &views[0].prior);
        state.anchor = Some(anchor);
        state.views += 1;
        Ok(out.pop().unwrap())
    }

    /// Batched: all `views` in one pass with a block-causal mask (view `i` sees views
    /// `0..=i`). Equals streaming the views in order with an unbounded cache.
    pub fn forward_batch(&self, views: &[ViewInput], scene: &SceneContext) -> Result<Vec<ViewPrediction>, ModelError> {
        if views.is_empty() {
            return Ok(vec![]);
        }
        let mut history = CueHistory::new(self.config.shdr.cues);
        let mut prepared = Vec::with_capacity(views.len());
        for v in views {
            let p = self.prepare(v, scene, &history)?;
            history.remember(v.camera, v.rgb, &p.prior);
            prepared.push(p);
        }
        let anchor = Anchor { rotation: views[0].camera.rotation, translation: views[0].camera.translation, scale: prepared[0].scale };
        let poses: Vec<[f32; 9]> = views.iter().map(|v| pose_encoding(v.camera, &anchor)).collect();
        let first: Vec<bool> = (0..views.len()).map(|i| i == 0).collect();
        let lens: Vec<usize> = prepared.iter().map(|p| p.tokens).collect();
        let rope = RopeTables::cat(prepared.iter().map(|p| p.rope.clone()).collect());
        let mask = block_causal_mask(&lens, &self.device);
        Ok(self.run(&prepared, &poses, &first, scene, &mut Causal::Batch { lens, rope, mask }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::{ModuleVisitor, Param};

    /// Counts a module's float parameters and those already holding a value.
    #[derive(Default)]
    struct Initialised {
        params: usize,
        initialised: usize,
    }

    impl ModuleVisitor for Initialised {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.params += 1;
            self.initialised += param.is_initialized() as usize;
        }
    }

    fn initialised(net: &Network) -> Initialised {
        let mut v = Initialised::default();
        net.net.visit(&mut v);
        v
    }

    #[test]
    fn a_new_network_draws_nothing_until_read_so_loading_weights_skips_the_random_init() {
        // Every parameter is lazy: a network built to receive a weight file neither spends
        // time on a random init nor consumes the backend's one random stream (which a seeded
        // init elsewhere in the process relies on).
        let config = super::super::weights::shipped_config().unwrap();
        let fresh = initialised(&Network::new(config, Device::flex()).unwrap());
        assert!(fresh.params > 50, "{} parameters", fresh.params);
        assert_eq!(fresh.initialised, 0, "of {} parameters", fresh.params);
        // Materialised or loaded, every one holds a value.
        let config = super::super::weights::shipped_config().unwrap();
        let drawn = Network::new(config, Device::flex()).unwrap();
        drawn.materialise();
        assert_eq!(initialised(&drawn).initialised, fresh.params);
        let loaded = initialised(&super::super::weights::load_shipped(Device::flex()).unwrap());
        assert_eq!((loaded.params, loaded.initialised), (fresh.params, fresh.params));
    }
}
