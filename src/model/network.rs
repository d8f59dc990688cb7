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

/// One view's priors as rendered from the Gaussians (all `W x H`, row-major).
#[derive(Debug, Clone, Copy)]
pub struct ViewInput<'a> {
    pub camera: &'a Camera,
    /// RGB in `[0, 1]`, interleaved `H x W x 3`.
    pub rgb: &'a [f32],
    /// Prior depth (z, scene units); `<= 0` or non-finite = invalid.
    pub depth: &'a [f32],
    /// World-frame unit normals, interleaved `H x W x 3` (zero where unknown).
    pub normal: &'a [f32],
    /// Valid prior geometry.
    pub mask: &'a [bool],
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
        if self.normal.len() != 3 * n {
            return Err(bad("normal", self.normal.len(), 3 * n));
        }
        if self.mask.len() != n {
            return Err(bad("mask", self.mask.len(), n));
        }
        if w < 1 || h < 1 {
            return Err(ModelError::Input("empty image".into()));
        }
        Ok(())
    }
}

/// The network's per-view outputs (tensors keep their autodiff graph in training).
#[derive(Debug, Clone)]
pub struct ViewPrediction {
    /// `[H, W]` refined metric depth `D*`.
    pub depth: Tensor<2>,
    /// `[H, W]` 1 where `D*` is meaningful (the prior's valid mask).
    pub valid: Tensor<2>,
    /// `[H, W]` metric `a D2D + b` and `D3D`, the SHDR weight `W`.
    pub d2d: Tensor<2>,
    pub d3d: Tensor<2>,
    pub weight: Tensor<2>,
    /// View scale `s` (mean valid prior depth).
    pub scale: f32,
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

/// The live streaming state: KV cache plus the first view's frame (pose normalisation).
#[derive(Debug, Clone)]
pub struct StreamState {
    pub cache: KvCache,
    pub anchor: Option<Anchor>,
    pub views: u64,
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
        StreamState { cache: KvCache::new(c.causal_layers(), c.dim, c.kv), anchor: None, views: 0 }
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

/// The network plus its config, on a device.
#[derive(Debug, Clone)]
pub struct Network {
    pub net: AnyGs2MeshNet,
    pub config: ModelConfig,
    pub device: Device,
}

/// Where causal layers get their past from.
enum Causal<'a> {
    Stream(&'a mut KvCache),
    /// All views at once: token counts, their concatenated RoPE tables and the
    /// block-causal mask, built once per pass and shared by every causal layer.
    Batch { lens: Vec<usize>, rope: RopeTables, mask: Tensor<4, Bool> },
}

impl Network {
    pub fn new(config: ModelConfig, device: Device) -> Result<Self, ModelError> {
        config.validate().map_err(ModelError::Config)?;
        let net = AnyGs2MeshNet::new(&config, &device);
        Ok(Network { net, config, device })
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

    fn prepare(&self, v: &ViewInput, scene: &SceneContext) -> Result<Prepared, ModelError> {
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
        let mut d0 = vec![0.0f32; h * w];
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
                    d0[i] = d;
                    let nw = Vec3::from_slice(&v.normal[3 * i..]);
                    let nc = if nw.is_finite() { (cam.rotation * nw).normalize_or_zero() } else { Vec3::ZERO };
                    normal_in[j] = nc.x;
                    normal_in[hp * wp + j] = nc.y;
                    normal_in[2 * hp * wp + j] = nc.z;
                    normal_in[3 * hp * wp + j] = 1.0;
                }
            }
        }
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
            if i + 1 == c.gsrt_depth {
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
                self.finish(p, d2d, scene)
            })
            .collect()
    }

    /// Renders `D3D`, runs SHDR and converts to metric depth.
    fn finish(&self, p: &Prepared, d2d: Tensor<4>, scene: &SceneContext) -> ViewPrediction {
        let r = render_depth(&scene.gaussians, &p.camera, self.config.gauss_head.max_per_pixel);
        let (h, w) = (p.h, p.w);
        let valid3d = r.alpha.clone().greater_equal_elem(0.5).float() * r.depth.clone().greater_elem(0.0).float();
        let d3d = (r.depth / p.scale).reshape([1, 1, h, w]) * valid3d.clone().reshape([1, 1, h, w]);
        let out = self.net.shdr.forward(p.rgb.clone(), d3d.clone(), d2d, valid3d.reshape([1, 1, h, w]));
        let s = p.scale;
        let valid = p.valid0.clone().reshape([h, w]);
        ViewPrediction {
            depth: out.refined.reshape([h, w]).clamp_min(0.0).mul_scalar(s) * valid.clone(),
            valid,
            d2d: out.aligned.reshape([h, w]).mul_scalar(s),
            d3d: d3d.reshape([h, w]).mul_scalar(s),
            weight: out.weight.reshape([h, w]),
            scale: s,
        }
    }

    /// Streaming: encodes `view` against `state`'s KV cache and appends it. On error the
    /// state is unchanged.
    pub fn forward_view(&self, view: &ViewInput, scene: &SceneContext, state: &mut StreamState) -> Result<ViewPrediction, ModelError> {
        let p = self.prepare(view, scene)?;
        let first = state.views == 0;
        let anchor = state.anchor.clone().unwrap_or(Anchor { rotation: view.camera.rotation, translation: view.camera.translation, scale: p.scale });
        let pose = pose_encoding(view.camera, &anchor);
        state.cache.reserve(state.views, p.tokens)?;
        let tokens = p.tokens;
        let views = [p];
        let mut out = {
            let mut mode = Causal::Stream(&mut state.cache);
            self.run(&views, &[pose], &[first], scene, &mut mode)
        };
        state.cache.commit(state.views, tokens);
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
        let prepared: Vec<Prepared> = views.iter().map(|v| self.prepare(v, scene)).collect::<Result<_, _>>()?;
        let anchor = Anchor { rotation: views[0].camera.rotation, translation: views[0].camera.translation, scale: prepared[0].scale };
        let poses: Vec<[f32; 9]> = views.iter().map(|v| pose_encoding(v.camera, &anchor)).collect();
        let first: Vec<bool> = (0..views.len()).map(|i| i == 0).collect();
        let lens: Vec<usize> = prepared.iter().map(|p| p.tokens).collect();
        let rope = RopeTables::cat(prepared.iter().map(|p| p.rope.clone()).collect());
        let mask = block_causal_mask(&lens, &self.device);
        Ok(self.run(&prepared, &poses, &first, scene, &mut Causal::Batch { lens, rope, mask }))
    }
}

