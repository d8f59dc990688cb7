//! The AnyGS2Mesh network in burn 0.22 (`../shared/paper/AnyGS2Mesh.tex`): SPGE with a live
//! causal KV cache, GSRT (2-D stream + PTv3 3-D stream + view-aligned fusion), DPT and
//! Gaussian heads, SHDR. [`DepthModel`] is what the session uses: it holds the network,
//! the scene's 3-D tokens and the streaming state, and turns a view's priors into `D*`.

pub mod association;
pub mod attention;
pub mod config;
pub mod cues;
pub mod dpt;
pub mod gauss_head;
pub mod gsrt;
pub mod kv_cache;
pub mod network;
pub mod ptv3;
pub mod rope;
pub mod shdr;
pub mod spge;
pub mod util;
pub mod voxel;
pub mod weights;

pub use config::{KvPolicy, ModelConfig};
pub use kv_cache::KvCacheStats;
pub use network::{Ablation, Network, SceneContext, StreamState, ViewInput, ViewPrediction};

use crate::camera::Camera;
use crate::render::RenderOutput;
use crate::scene::GaussianScene;
use burn::prelude::*;
use std::path::{Path, PathBuf};

/// Errors of the model layer; every message names the field, file or limit.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("model config: {0}")]
    Config(String),
    #[error("model input: {0}")]
    Input(String),
    #[error("KV cache budget: view {view} needs {needed} bytes, budget {budget} (policy reject)")]
    KvBudget { view: u64, needed: u64, budget: u64 },
    #[error("weights {path}: {msg}")]
    Weights { path: String, msg: String },
    #[error("the model has no scene: call set_scene first")]
    NoScene,
    #[error("device: {0}")]
    Device(String),
}

/// Which compute device runs the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
pub enum ModelDevice {
    /// burn's `flex` CPU backend (default).
    #[default]
    Cpu,
    /// burn's wgpu backend (Vulkan/Metal/DX12); in default builds (the `gpu` feature).
    Wgpu,
}

impl ModelDevice {
    /// Whether this build can run the network on the device (wgpu needs the `gpu` feature,
    /// on by default; `--no-default-features` builds lack it).
    pub const fn compiled_in(self) -> bool {
        match self {
            ModelDevice::Cpu => true,
            ModelDevice::Wgpu => cfg!(feature = "gpu"),
        }
    }

    pub fn device(self) -> Result<Device, ModelError> {
        match self {
            ModelDevice::Cpu => Ok(Device::flex()),
            #[cfg(feature = "gpu")]
            ModelDevice::Wgpu => {
                gpu::require_adapter()?;
                Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice))
            }
            #[cfg(not(feature = "gpu"))]
            ModelDevice::Wgpu => {
                Err(ModelError::Device("wgpu is not compiled in for the network (this build has --no-default-features; build with --features gpu)".into()))
            }
        }
    }
}

#[cfg(feature = "gpu")]
mod gpu {
    //! A clear error instead of a panic deep inside the backend when no adapter exists.
    use super::ModelError;

    /// Fails, saying how to get one, when wgpu sees no adapter (honours `WGPU_BACKEND`).
    pub fn require_adapter() -> Result<(), ModelError> {
        let found = crate::gpu::adapters();
        if found.is_empty() {
            return Err(ModelError::Device(
                "wgpu found no adapter (install a Vulkan/Metal/DX12 driver; on Linux without a GPU, mesa-vulkan-drivers gives the llvmpipe CPU adapter)".into(),
            ));
        }
        for a in &found {
            tracing::info!("wgpu adapter: {a}");
        }
        Ok(())
    }
}

/// The checkout's file of the weights shipped with the repository (issue 5), for tests,
/// benchmarks and tools that read a path; the program's `--depth model` default is the
/// copy built into the binary ([`weights::SHIPPED`]), which needs no checkout.
///
/// Looked up in the checkout that runs the program: `CARGO_MANIFEST_DIR` as cargo sets it
/// at run time (`cargo run`, `cargo test`), else the checkout the binary was built from.
/// The run-time value comes first because cargo does not rebuild a crate whose checkout
/// moved with unchanged sources, so the compiled-in path can name a folder that is gone.
pub fn default_weights() -> PathBuf {
    let rel = Path::new("models").join("tiny.safetensors");
    if let Some(dir) = std::env::var_os("CARGO_MANIFEST_DIR") {
        let p = Path::new(&dir).join(&rel);
        if p.is_file() {
            return p;
        }
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// Pixels whose confidence is below this are not fused: the decision boundary the
/// confidence was trained for (class-balanced cross-entropy of "within tau").
pub const KEEP_CONFIDENCE: f32 = 0.5;

/// Which depth the fused pixels carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
pub enum FusedDepth {
    /// The prior `D0` (the Gaussians' median depth): the network acts as a learned filter.
    Prior,
    /// The network's refined `D*`, anywhere (it may fill the prior's holes).
    Refined,
    /// The network's refined `D*` only where the prior has a depth: the network moves the
    /// surface but fills no hole.
    RefinedOnPrior,
    /// The prior `D0` where `D*` agrees with it within [`FuseRule::agreement`] (relative):
    /// a pixel the network would move far is dropped as suspect.
    PriorWhereAgreeing,
    /// `D*` held within [`FuseRule::reach`] x `D0` of the prior (a trust region: the
    /// network moves a pixel by at most that fraction of its depth, further moves are
    /// clamped to it), only where the prior has a depth.
    RefinedNearPrior,
    /// The prior where the network vouches for it (confidence >= [`KEEP_CONFIDENCE`], the
    /// trained decision boundary of weights trained with `--keep-target prior`), else
    /// [`FusedDepth::RefinedNearPrior`]'s `D*`: the network moves only the pixels it doubts.
    RefinedWhereDoubted,
    /// [`FusedDepth::RefinedNearPrior`]'s `D*`, but the prior where a previous view saw the
    /// pixel's point from the other side of its surface (a thin sheet:
    /// [`crate::depth::two_sided`]), where the correction the network learnt on solids
    /// moves the sheet off itself. In a session the prior everywhere until its splat is
    /// found rendering-oriented (the automatic settings' verdict after view 16, or
    /// `--splat rendering`): on a surface splat it already lies on the surface. The
    /// default (chosen on the validation scenes).
    #[default]
    RefinedOneSided,
    /// The prior after the photometric sweep (what `--depth photometric` fuses before its
    /// check); needs weights that read the sweep's cues ([`config::ShdrCues`]).
    Swept,
}

/// Default relative tolerance of [`FusedDepth::PriorWhereAgreeing`].
pub const AGREEMENT: f32 = 0.02;

fn default_agreement() -> f32 {
    AGREEMENT
}

/// Default trust region of the rules that fuse `D*` near the prior ([`FuseRule::reach`]):
/// 0.25 % of the depth, about one voxel (extent / 512) for an object seen from about two
/// extents, as the fitted scenes are. Chosen on the validation scenes from 0.25 % and 0.5 %
/// (README, "The network on fitted 3DGS").
pub const REACH: f32 = 0.0025;

fn default_reach() -> f32 {
    REACH
}

/// A multi-view check applied to the network's output before fusion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
pub enum ModelCheck {
    /// The confidence alone decides.
    None,
    /// The kept pixels must also agree with the previous views' network output, by the
    /// test of `--depth consistent` (the previous 8 views, 2 agreeing; pixels no previous
    /// view could see are dropped, as when this rule was chosen).
    #[default]
    Consistent,
    /// The same test, but a pixel no previous view could see is kept (as `--depth
    /// consistent` does by default since that rule measured better; [`ModelCheck::Consistent`]
    /// keeps the rule the `--depth model` default was chosen with).
    ConsistentKeepUnseen,
}

/// How much each fused pixel counts in the TSDF's running average.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
pub enum FuseWeight {
    /// Every kept pixel counts 1 (the confidence only cuts).
    #[default]
    Uniform,
    /// A kept pixel counts `C / 0.5` (confidence over the trained decision boundary
    /// [`KEEP_CONFIDENCE`]): 1 at the boundary, up to 2 where the network is sure; with a
    /// `min_confidence` below 0.5 the pixels under the boundary count less than 1.
    Confidence,
    /// A kept pixel counts `C / mean(C)`, the mean over the view's fused pixels, capped at
    /// [`RELATIVE_WEIGHT_CAP`]: the confidence only moves weight between a view's pixels and
    /// adds none, so the view weighs in the TSDF as a uniformly weighted one does (the
    /// comparison with `--depth consistent` that [`FuseWeight::Confidence`]'s scale of up
    /// to 2 confounds).
    Relative,
}

/// What fusion does with the pixels under the confidence cut.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
pub enum RejectedPixels {
    /// They are not fused (depth 0).
    #[default]
    Dropped,
    /// Gated fusion ([`crate::fusion::gated`]): every pixel counts in the weights the
    /// mesh's threshold reads; the signed distances come from the kept pixels, which also
    /// carve free space in front of them, and from the rejected ones at a tenth of their
    /// weight (so they decide only where no kept pixel reached). CPU fusion only; three
    /// volumes' memory.
    Discounted,
}

/// The most a pixel counts under [`FuseWeight::Relative`] (twice the view's mean).
pub const RELATIVE_WEIGHT_CAP: f32 = 2.0;

/// How the network's output becomes the depth that is fused.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FuseRule {
    pub depth: FusedDepth,
    /// Pixels with a lower confidence are not fused (0..1).
    pub min_confidence: f32,
    /// A multi-view check of the kept pixels (weights files of older builds lack it).
    #[serde(default)]
    pub check: ModelCheck,
    /// [`FusedDepth::PriorWhereAgreeing`]: `|D* - D0| <= agreement * D0` keeps a pixel.
    #[serde(default = "default_agreement")]
    pub agreement: f32,
    /// [`FusedDepth::RefinedNearPrior`], [`FusedDepth::RefinedWhereDoubted`] and
    /// [`FusedDepth::RefinedOneSided`]: `D*` moves at most `reach * D0` from the prior.
    #[serde(default = "default_reach")]
    pub reach: f32,
    /// How much each kept pixel counts in fusion.
    #[serde(default)]
    pub weight: FuseWeight,
    /// What becomes of the pixels under `min_confidence`.
    #[serde(default)]
    pub rejected: RejectedPixels,
}

impl Default for FuseRule {
    /// `D*` within 0.25 % of the prior ([`REACH`]), except where a previous view saw the
    /// pixel's point from behind (a thin sheet: the prior there), every pixel with uniform
    /// weight and no confidence cut, where the previous views' output agrees or none could
    /// see the point ([`ModelCheck::ConsistentKeepUnseen`]). Chosen on the two validation
    /// scenes under the automatic fusion settings (fifteenth session, README "The network
    /// on fitted 3DGS"): mean Chamfer 0.00905 against 0.00925 for `--depth consistent`,
    /// 0.00939 for the rule before (the prior, confidence weights,
    /// [`ModelCheck::Consistent`]), 0.00969 for the same trust region without the two-sided
    /// test (best on the solid, 17 % worse on the sheet); the cut at 0.3 of that session
    /// gave way to none in the sixteenth (0.00903; at 0.3 it dropped pixels of the bunny's
    /// surface splat, 4.5 % worse there). Before the splat is found rendering-oriented the
    /// session fuses the prior ([`FusedDepth::RefinedOneSided`]), and after a surface-like
    /// verdict the network stops.
    fn default() -> Self {
        FuseRule {
            depth: FusedDepth::RefinedOneSided,
            min_confidence: 0.0,
            check: ModelCheck::ConsistentKeepUnseen,
            agreement: AGREEMENT,
            reach: REACH,
            weight: FuseWeight::Uniform,
            rejected: RejectedPixels::Dropped,
        }
    }
}

/// The depth fusion integrates from `D*` and its confidence (both `H x W`): `D*` where the
/// confidence reaches [`KEEP_CONFIDENCE`] and the depth is positive and finite, else 0.
pub fn fusion_depth(depth: &[f32], confidence: &[f32]) -> Vec<f32> {
    fusion_depth_at(depth, confidence, KEEP_CONFIDENCE)
}

/// [`fusion_depth`] with the threshold `min_confidence`.
pub fn fusion_depth_at(depth: &[f32], confidence: &[f32], min_confidence: f32) -> Vec<f32> {
    depth.iter().zip(confidence).map(|(&d, &c)| if c >= min_confidence && d.is_finite() && d > 0.0 { d } else { 0.0 }).collect()
}

/// What the fused depth is chosen from, all `H x W`.
pub struct DepthCandidates<'a> {
    /// The prior `D0` and the network's `D*` (metric z-depth, 0 = none).
    pub prior: Vec<f32>,
    pub refined: Vec<f32>,
    /// The network's confidence `C`.
    pub confidence: &'a [f32],
    /// The prior after the photometric sweep, where the weights read its cues.
    pub swept: Option<Vec<f32>>,
    /// Pixels a previous view saw from behind ([`crate::depth::two_sided`]); empty = none.
    pub two_sided: &'a [bool],
}

/// The depth [`FuseRule::depth`] picks from the candidates, before the confidence
/// threshold; an error for [`FusedDepth::Swept`] without a swept prior, or a confidence or
/// two-sided plane of the wrong size for the rules that read them.
pub fn chosen_depth(rule: &FuseRule, c: DepthCandidates) -> Result<Vec<f32>, ModelError> {
    let DepthCandidates { prior, refined, confidence, swept, two_sided } = c;
    let has = |p: f32| p > 0.0 && p.is_finite();
    // D* moved at most `reach` x D0 from a prior depth (the prior where D* is not finite).
    let near = |p: f32, r: f32| {
        let reach = rule.reach * p;
        if r.is_finite() { p + (r - p).clamp(-reach, reach) } else { p }
    };
    Ok(match rule.depth {
        FusedDepth::Swept => swept.ok_or_else(no_swept_depth)?,
        FusedDepth::Prior => prior,
        FusedDepth::Refined => refined,
        FusedDepth::RefinedOnPrior => refined.into_iter().zip(&prior).map(|(r, &p)| if has(p) { r } else { 0.0 }).collect(),
        FusedDepth::PriorWhereAgreeing => {
            prior.iter().zip(&refined).map(|(&p, &r)| if has(p) && (r - p).abs() <= rule.agreement * p { p } else { 0.0 }).collect()
        }
        FusedDepth::RefinedNearPrior => prior.iter().zip(&refined).map(|(&p, &r)| if has(p) { near(p, r) } else { 0.0 }).collect(),
        FusedDepth::RefinedWhereDoubted => {
            if confidence.len() != prior.len() {
                return Err(ModelError::Input(format!("{} confidences for {} pixels", confidence.len(), prior.len())));
            }
            prior
                .iter()
                .zip(&refined)
                .zip(confidence)
                .map(|((&p, &r), &c)| match (has(p), c >= KEEP_CONFIDENCE) {
                    (false, _) => 0.0,
                    (true, true) => p,
                    (true, false) => near(p, r),
                })
                .collect()
        }
        FusedDepth::RefinedOneSided => {
            if !two_sided.is_empty() && two_sided.len() != prior.len() {
                return Err(ModelError::Input(format!("{} two-sided flags for {} pixels", two_sided.len(), prior.len())));
            }
            prior
                .iter()
                .zip(&refined)
                .enumerate()
                .map(|(i, (&p, &r))| match (has(p), two_sided.get(i).copied().unwrap_or(false)) {
                    (false, _) => 0.0,
                    (true, true) => p,
                    (true, false) => near(p, r),
                })
                .collect()
        }
    })
}

/// [`FusedDepth::Swept`] with weights that do not read the sweep's cues.
fn no_swept_depth() -> ModelError {
    ModelError::Config("the fused depth 'swept' needs weights trained with the sweep's cues (config shdr.cues = agreement-and-sweep)".into())
}

/// The per-pixel fusion weights of [`FuseWeight`] for the fused depth `depth` (`H x W`, 0 =
/// not fused) and the confidence `C` it was kept by: `None` for uniform weights, else
/// `C / KEEP_CONFIDENCE` ([`FuseWeight::Confidence`]) or `C / mean(C)` ([`FuseWeight::Relative`])
/// where a depth is fused and 0 elsewhere.
pub fn fusion_weights(weight: FuseWeight, depth: &[f32], confidence: &[f32]) -> Option<Vec<f32>> {
    // (`cap` after the scale. Confidence weights keep a NaN confidence as NaN, which fusion's
    // weight check names; under Relative a NaN makes the mean NaN, so the view is uniform.)
    let scaled = |scale: f32, cap: Option<f32>| {
        depth
            .iter()
            .zip(confidence)
            .map(|(&d, &c)| if d > 0.0 { cap.map_or(c.clamp(0.0, 1.0) * scale, |m| (c.clamp(0.0, 1.0) * scale).min(m)) } else { 0.0 })
            .collect()
    };
    match weight {
        FuseWeight::Uniform => None,
        FuseWeight::Confidence => Some(scaled(1.0 / KEEP_CONFIDENCE, None)),
        FuseWeight::Relative => {
            let (sum, n) =
                depth.iter().zip(confidence).filter(|(d, _)| **d > 0.0).fold((0.0f64, 0usize), |(s, n), (_, &c)| (s + f64::from(c.clamp(0.0, 1.0)), n + 1));
            // A view whose fused pixels all have confidence 0 keeps uniform weights
            // (nothing to redistribute by).
            let mean = if n > 0 { (sum / n as f64) as f32 } else { 0.0 };
            if mean > 1e-6 { Some(scaled(1.0 / mean, Some(RELATIVE_WEIGHT_CAP))) } else { None }
        }
    }
}

/// One view's depth for fusion as the network chose it.
#[derive(Debug, Clone)]
pub struct FusedView {
    /// `H x W` metric z-depth, 0 where nothing is fused.
    pub depth: Vec<f32>,
    /// `H x W` integration weights (`None`: 1 per fused pixel), see [`fusion_weights`].
    pub weight: Option<Vec<f32>>,
    /// Under [`RejectedPixels::Discounted`]: the depth before the confidence cut (every
    /// positive finite pixel of the chosen depth) and its weights.
    pub uncut: Option<(Vec<f32>, Option<Vec<f32>>)>,
}

/// The network inside a reconstruction session.
pub struct DepthModel {
    pub network: Network,
    /// Which pixels are fused and with which depth.
    pub fuse: FuseRule,
    scene: Option<SceneContext>,
    state: StreamState,
    /// The KV cache's view cap ([`DepthModel::set_kv_views`]), kept across stream resets.
    kv_views: Option<usize>,
}

impl DepthModel {
    pub fn new(network: Network) -> Self {
        let state = StreamState::new(&network.config);
        DepthModel { network, fuse: FuseRule::default(), scene: None, state, kv_views: None }
    }

    /// Holds at most `views` views in the KV cache (the anchor included; the oldest others
    /// evicted first), on top of the weights' byte budget; `None`: the budget alone. A
    /// view's attention cost grows with the views cached, so the cap bounds the time per
    /// view of a long stream.
    pub fn set_kv_views(&mut self, views: Option<usize>) {
        self.kv_views = views;
        self.state.cache.set_max_views(views);
    }

    /// Loads an own weight file, or with `None` the shipped weights built into the binary.
    pub fn load(path: Option<&Path>, device: ModelDevice) -> Result<Self, ModelError> {
        let device = device.device()?;
        Ok(Self::new(match path {
            Some(p) => weights::load(p, device)?,
            None => weights::load_shipped(device)?,
        }))
    }

    /// Encodes the scene's 3-D tokens. The stream (KV cache, anchor view) is kept: a trainer
    /// may publish refined Gaussians mid-stream, and the cached 2-D tokens do not depend on
    /// the 3-D tokens (the fusion with them follows the last causal layer).
    pub fn set_scene(&mut self, scene: &GaussianScene) -> Result<(), ModelError> {
        let ctx = self.network.encode_scene(scene, 0)?;
        self.scene = Some(ctx);
        Ok(())
    }

    /// Starts a new stream: empty KV cache, the next view becomes the anchor.
    pub fn reset_stream(&mut self) {
        self.state = StreamState::new(&self.network.config);
        self.state.cache.set_max_views(self.kv_views);
    }

    pub fn has_scene(&self) -> bool {
        self.scene.is_some()
    }

    /// The depth to fuse for one view from its rendered priors (median depth as `D0`),
    /// `H x W` row-major metric z-depth: `D0` or `D*` ([`Self::fuse`]), 0 where the network
    /// rejects the pixel (confidence below the rule's threshold) or the value is not a
    /// positive finite depth, with the rule's per-pixel fusion weights. The view joins the
    /// KV cache and the agreement history.
    /// `two_sided`: the pixels a previous view saw from behind (for
    /// [`FusedDepth::RefinedOneSided`]; empty = none).
    pub fn refine(&mut self, camera: &Camera, priors: &RenderOutput, two_sided: &[bool]) -> Result<FusedView, ModelError> {
        let scene = self.scene.as_ref().ok_or(ModelError::NoScene)?;
        if (priors.width, priors.height) != (camera.width, camera.height) {
            return Err(ModelError::Input(format!(
                "priors are {}x{}, camera '{}' is {}x{}",
                priors.width, priors.height, camera.name, camera.width, camera.height
            )));
        }
        let depth = priors.masked_depth(crate::render::DepthChoice::Median);
        if self.fuse.depth == FusedDepth::Swept && self.network.config.shdr.cues != config::ShdrCues::AgreementAndSweep {
            return Err(no_swept_depth());
        }
        let view = ViewInput { camera, rgb: &priors.rgb, depth: &depth, mask: &priors.mask, expected: priors.known_expected_depth() };
        let pred = self.network.forward_view(&view, scene, &mut self.state)?;
        let confidence = util::try_to_vec(pred.confidence)?;
        let fused = chosen_depth(
            &self.fuse,
            DepthCandidates { prior: depth, refined: util::try_to_vec(pred.depth)?, confidence: &confidence, swept: pred.swept, two_sided },
        )?;
        let depth = fusion_depth_at(&fused, &confidence, self.fuse.min_confidence);
        let weight = fusion_weights(self.fuse.weight, &depth, &confidence);
        let uncut = (self.fuse.rejected == RejectedPixels::Discounted).then(|| {
            let all = fusion_depth_at(&fused, &confidence, f32::NEG_INFINITY);
            let w = fusion_weights(self.fuse.weight, &all, &confidence);
            (all, w)
        });
        Ok(FusedView { depth, weight, uncut })
    }

    /// KV-cache memory, per layer.
    pub fn kv_stats(&self) -> KvCacheStats {
        self.state.cache.stats()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`chosen_depth`] without two-sided flags.
    fn pick(rule: &FuseRule, prior: Vec<f32>, refined: Vec<f32>, confidence: &[f32], swept: Option<Vec<f32>>) -> Result<Vec<f32>, ModelError> {
        chosen_depth(rule, DepthCandidates { prior, refined, confidence, swept, two_sided: &[] })
    }

    #[test]
    fn each_fuse_rule_picks_its_depth() {
        // Pixel 0: both agree; 1: D* moved 10 %; 2: a hole in the prior that D* fills.
        let prior = vec![2.0, 2.0, 0.0];
        let refined = vec![2.01, 2.2, 1.5];
        // (A trust region of 2 % for the rules that read it, the default is 0.25 %.)
        let rule = |depth| FuseRule { depth, reach: 0.02, ..Default::default() };
        assert_eq!(pick(&rule(FusedDepth::Prior), prior.clone(), refined.clone(), &[], None).unwrap(), prior);
        assert_eq!(pick(&rule(FusedDepth::Refined), prior.clone(), refined.clone(), &[], None).unwrap(), refined);
        assert_eq!(pick(&rule(FusedDepth::RefinedOnPrior), prior.clone(), refined.clone(), &[], None).unwrap(), vec![2.01, 2.2, 0.0]);
        // 2 % agreement keeps pixel 0 (0.5 % apart), drops pixel 1 (10 %) and the hole.
        assert_eq!(pick(&rule(FusedDepth::PriorWhereAgreeing), prior.clone(), refined.clone(), &[], None).unwrap(), vec![2.0, 0.0, 0.0]);
        let loose = FuseRule { depth: FusedDepth::PriorWhereAgreeing, agreement: 0.2, ..Default::default() };
        assert_eq!(pick(&loose, prior.clone(), refined.clone(), &[], None).unwrap(), vec![2.0, 2.0, 0.0]);
        // The trust region: pixel 0 moves freely (0.5 % < 2 %), pixel 1 stops at 2 % of its
        // depth, a non-finite D* keeps the prior, the hole stays a hole.
        let near = pick(&rule(FusedDepth::RefinedNearPrior), vec![2.0, 2.0, 2.0, 0.0], vec![2.01, 2.2, f32::NAN, 1.5], &[], None).unwrap();
        for (got, want) in near.iter().zip([2.01, 2.04, 2.0, 0.0]) {
            assert!((got - want).abs() < 1e-6, "{near:?}");
        }
        // Moved only where doubted: pixel 0 is vouched for (the prior), pixel 1 doubted
        // (D* within the trust region), the hole stays a hole; confidences must match.
        let doubted = |c: &[f32]| pick(&rule(FusedDepth::RefinedWhereDoubted), vec![2.0, 2.0, 0.0], vec![2.01, 2.2, 1.5], c, None);
        let d = doubted(&[0.9, 0.2, 0.1]).unwrap();
        for (got, want) in d.iter().zip([2.0, 2.04, 0.0]) {
            assert!((got - want).abs() < 1e-6, "{d:?}");
        }
        assert!(doubted(&[0.9]).unwrap_err().to_string().contains("1 confidences for 3 pixels"));
        // One-sided: D* (trust region) except where a previous view saw the point from behind.
        let one_sided = |two_sided: &[bool]| {
            chosen_depth(
                &rule(FusedDepth::RefinedOneSided),
                DepthCandidates { prior: vec![2.0, 2.0, 0.0], refined: vec![2.01, 2.2, 1.5], confidence: &[], swept: None, two_sided },
            )
        };
        let d = one_sided(&[true, false, true]).unwrap();
        for (got, want) in d.iter().zip([2.0, 2.04, 0.0]) {
            assert!((got - want).abs() < 1e-6, "{d:?}");
        }
        let d = one_sided(&[]).unwrap();
        assert!((d[0] - 2.01).abs() < 1e-6 && (d[1] - 2.04).abs() < 1e-6, "{d:?}");
        assert!(one_sided(&[true]).unwrap_err().to_string().contains("1 two-sided flags for 3 pixels"));
        // The swept prior, where there is one; an error naming the config where not.
        let swept = vec![2.04, 2.0, 0.0];
        assert_eq!(pick(&rule(FusedDepth::Swept), prior.clone(), refined.clone(), &[], Some(swept.clone())).unwrap(), swept);
        let e = pick(&rule(FusedDepth::Swept), prior, refined, &[], None).unwrap_err().to_string();
        assert!(e.contains("shdr.cues"), "{e}");
    }

    #[test]
    fn confidence_weights_count_the_kept_pixels_by_their_confidence() {
        let depth = [2.0, 0.0, 1.5, 3.0];
        let conf = [0.5, 0.9, 1.0, 0.25];
        assert_eq!(fusion_weights(FuseWeight::Uniform, &depth, &conf), None);
        assert_eq!(fusion_weights(FuseWeight::Confidence, &depth, &conf), Some(vec![1.0, 0.0, 2.0, 0.5]));
        // Relative: the fused pixels' mean confidence is (0.5 + 1.0 + 0.25) / 3 = 7/12, so
        // the weights are C * 12/7 and average 1 over the fused pixels.
        let w = fusion_weights(FuseWeight::Relative, &depth, &conf).unwrap();
        let expect = [0.5 * 12.0 / 7.0, 0.0, 12.0 / 7.0, 0.25 * 12.0 / 7.0];
        assert!(w.iter().zip(expect).all(|(a, b)| (a - b).abs() < 1e-6), "{w:?}");
        assert!(((w[0] + w[2] + w[3]) / 3.0 - 1.0).abs() < 1e-6);
        // One sure pixel among unsure ones is capped at twice the mean.
        let w = fusion_weights(FuseWeight::Relative, &[1.0, 1.0, 1.0, 1.0], &[1.0, 0.01, 0.01, 0.01]).unwrap();
        assert_eq!(w[0], RELATIVE_WEIGHT_CAP);
        // No confidence anywhere: nothing to redistribute by, uniform weights.
        assert_eq!(fusion_weights(FuseWeight::Relative, &[1.0, 2.0], &[0.0, 0.0]), None);
    }
}
