//! Training the network on scenes with known geometry (`anygs2mesh train`).
//!
//! The loop: a fresh generated sample per step ([`data`]), priors rendered from its
//! Gaussians with the product's own rasteriser (median depth as `D0`, exactly what the
//! session feeds the network), one batched block-causal pass, the paper's losses
//! ([`loss`]), AdamW (weight decay 1e-2, eps 1e-8) with linear warm-up then cosine decay,
//! and a 0.1 learning-rate multiplier for layers initialised from pretrained weights
//! (`--init`). Checkpoints (model + optimiser state + step) every `checkpoint_every` steps
//! resume bit for bit; fixed seeds give the same run. `metrics.csv` logs every step,
//! including the same-pixel L1 of the prior itself, so progress against the baseline is
//! visible while training.

pub mod data;
pub mod fitted;
pub mod loss;
pub mod raster;

use crate::error::{Error, Result};
use crate::model::config::ShdrCues;
use crate::model::network::ViewInput;
use crate::model::util::{float, to_vec};
use crate::model::{ModelConfig, Network, weights};
use crate::render::{DepthChoice, RenderSettings, render};

/// A training error with `message`.
fn fail(message: impl Into<String>) -> Error {
    Error::Training(message.into())
}

/// Settings that would train nothing or train wrongly, refused before the run folder is
/// touched.
fn check_settings(cfg: &TrainConfig) -> Result<()> {
    if cfg.steps == 0 {
        return Err(fail("--steps 0 trains nothing: at least one step"));
    }
    if !(cfg.lr.is_finite() && cfg.lr > 0.0) {
        return Err(fail(format!("--lr {}: the learning rate must be finite and > 0", cfg.lr)));
    }
    if cfg.ablation == crate::model::Ablation::WithoutShdr {
        return Err(fail("training without SHDR trains nothing the fitted-scene losses reach; use --ablation full or without3d"));
    }
    if cfg.confidence_target == ConfidenceTarget::Object && cfg.scenes.is_empty() {
        return Err(fail("--confidence-target object judges against the object's box of fitted scenes: give --scenes"));
    }
    let t = cfg.object_keep_tolerance;
    if !(t.is_finite() && t > 0.0 && t <= 0.5) {
        return Err(fail(format!("--keep-tolerance {t}: a fraction of the object's size in (0, 0.5]")));
    }
    if cfg.model.trained_without != cfg.ablation {
        return Err(fail(format!(
            "the model config's trained_without ({:?}) must equal the training ablation ({:?})",
            cfg.model.trained_without, cfg.ablation
        )));
    }
    Ok(())
}

/// Reads and parses the JSON file `path` (errors name it).
fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::input(path, e.to_string()))
}

/// `value` as JSON text (a config or state this crate defines: it always serialises).
fn to_json(value: &impl Serialize, pretty: bool) -> Result<String> {
    let r = if pretty { serde_json::to_string_pretty(value) } else { serde_json::to_string(value) };
    r.map_err(|e| fail(format!("serialising: {e}")))
}
use burn::module::{Module, ModuleVisitor, ParamId};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use burn::store::ModuleRecord;
use data::{DataConfig, Split};
use loss::{LossView, LossWeights, total_loss};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Everything that defines a run (saved as `train.json` in the output folder).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainConfig {
    pub model: ModelConfig,
    pub steps: u64,
    pub warmup: u64,
    pub lr: f64,
    pub min_lr: f64,
    pub weight_decay: f32,
    pub epsilon: f32,
    pub seed: u64,
    pub checkpoint_every: u64,
    pub losses: LossWeights,
    /// Views per sample (inclusive) and image side range (pixels).
    pub views: (usize, usize),
    pub side: (u32, u32),
    pub gaussians: (usize, usize),
    /// Extra meshes (OBJ/PLY) the generator may place in scenes.
    pub meshes: Vec<PathBuf>,
    /// Pretrained weights to start from (their layers train at 0.1x the learning rate).
    pub init: Option<PathBuf>,
    /// Fitted photometric scene folders ([`fitted`]); when given, every sample comes from
    /// them (their own cameras and resolution) instead of the procedural generator.
    #[serde(default)]
    pub scenes: Vec<PathBuf>,
    /// Which parameters train.
    #[serde(default)]
    pub scope: TrainScope,
    /// Run SHDR and the losses on a random `(width, height)` window of each view (the
    /// trunk still sees the whole view); `None`: whole views.
    #[serde(default)]
    pub crop: Option<(usize, usize)>,
    /// Parts trained without (`Full` or `Without3d`: no fusion with the 3-D tokens, no
    /// `D3D`); recorded in the weights' config (`trained_without`), so inference with these
    /// weights runs the same way.
    #[serde(default)]
    pub ablation: crate::model::Ablation,
    /// Which depth the confidence's keep target judges (the one fusion will use).
    #[serde(default)]
    pub keep_target: KeepTarget,
    /// How the (frozen) trunk runs under `scope: Shdr` on fitted scenes.
    #[serde(default)]
    pub trunk: TrunkPass,
    /// On which pixels, and how strictly, the confidence's keep target judges.
    #[serde(default)]
    pub confidence_target: ConfidenceTarget,
    /// The keep tolerance of [`ConfidenceTarget::Object`], as a fraction of the object's
    /// longest side (a pixel is "keep" when its judged depth is within this of the truth).
    #[serde(default = "default_object_keep_tolerance")]
    pub object_keep_tolerance: f32,
}

/// Serde default of [`TrainConfig::object_keep_tolerance`] (configs written before it).
fn default_object_keep_tolerance() -> f32 {
    OBJECT_KEEP_TOLERANCE
}

/// Where the confidence is judged and with what tolerance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
pub enum ConfidenceTarget {
    /// Every pixel of the view, a keep within `tau` = 1 % of the view's mean prior depth
    /// ([`loss::TAU_REL`]): the room's pixels dominate the count.
    #[default]
    View,
    /// What the fitted-scene evaluation scores: only the pixels whose true or judged depth
    /// lies in the object's box grown by 5 % ([`fitted::ObjectBox::region`]: the object and
    /// the floaters hanging in the box), a keep within a fraction of the object's longest
    /// side ([`TrainConfig::object_keep_tolerance`], by default [`OBJECT_KEEP_TOLERANCE`],
    /// the F-score's wider threshold). Needs fitted scenes
    /// with their `gt.obj`.
    Object,
}

/// The default keep tolerance of [`ConfidenceTarget::Object`], as a fraction of the
/// object's longest side (`eval --thresholds 0.005,0.01` in object units: the wider one).
pub const OBJECT_KEEP_TOLERANCE: f32 = 0.01;

/// How samples get through the network before SHDR.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
pub enum TrunkPass {
    /// Every step renders its views' priors and runs the whole network on them (one
    /// block-causal pass over the sample's views).
    #[default]
    PerStep,
    /// Once, at the start: every fitted scene's views are streamed in capture order
    /// through the network up to SHDR (KV cache, agreement cues and anchor exactly as in
    /// a `mesh` run), and the inputs SHDR reads are kept in memory (about 3 MB per
    /// 320x240 view). Steps then run SHDR alone on runs of consecutive cached views: the
    /// same loss at a fraction of the cost, in inference conditions. Needs `scope: Shdr`
    /// (the cached part must not train) and fitted scenes.
    CachedStream,
}

/// One view's cached SHDR inputs ([`TrunkPass::CachedStream`]) and the depth its keep
/// target judges (masked median, or the swept prior for [`KeepTarget::Swept`]; metres, 0 =
/// none).
struct CachedView {
    inputs: crate::model::network::ShdrInputs,
    prior: Vec<f32>,
}

/// Streams every view of every scene through `net` up to SHDR (see
/// [`TrunkPass::CachedStream`]).
fn cache_streams(net: &Network, scenes: &[fitted::FittedScene], keep: KeepTarget) -> Result<Vec<Vec<CachedView>>> {
    let settings = RenderSettings::default();
    let mut out = Vec::with_capacity(scenes.len());
    for fs in scenes {
        let t0 = Instant::now();
        let ctx = net.encode_scene(&fs.scene, 0)?;
        let mut state = crate::model::network::StreamState::new(&net.config);
        let mut views = Vec::with_capacity(fs.cameras.len());
        for c in &fs.cameras {
            let priors = render(&fs.scene, c, &settings);
            let depth = priors.masked_depth(DepthChoice::Median);
            let view = ViewInput { camera: c, rgb: &priors.rgb, depth: &depth, mask: &priors.mask, expected: &priors.depth_expected };
            let inputs = net.forward_view_to_shdr(&view, &ctx, &mut state)?.detach();
            let prior = match keep {
                KeepTarget::Swept => inputs.swept.clone().ok_or_else(|| fail("--keep-target swept needs --cues agreement-and-sweep"))?,
                _ => depth,
            };
            views.push(CachedView { inputs, prior });
        }
        tracing::info!("cached the trunk's stream of {} ({} views, {:.0} s)", fs.dir.display(), views.len(), t0.elapsed().as_secs_f64());
        out.push(views);
    }
    Ok(out)
}

/// Which depth the confidence learns to vouch for: a pixel's keep target is 1 when that
/// depth lies within `tau` of the truth ([`loss::keep_target`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
pub enum KeepTarget {
    /// The refined depth `D*` (what `--model-fuse refined` fuses; the shipped weights).
    #[default]
    Refined,
    /// The median prior `D0` (what the default `--model-fuse prior` fuses); a pixel
    /// without a prior is a reject.
    Prior,
    /// The prior after the photometric sweep (what `--model-fuse swept` fuses); needs the
    /// sweep's cues ([`crate::model::config::ShdrCues::AgreementAndSweep`]).
    Swept,
}

/// Which parameters an optimisation step updates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
pub enum TrainScope {
    /// Every parameter.
    #[default]
    All,
    /// The heads after the token trunk (DPT depth head, Gaussian head and SHDR without its
    /// alignment head); SPGE, GSRT, PTv3 and SHDR's alignment are frozen.
    Heads,
    /// SHDR's fusion U-Net only (blend weight, residual and confidence); everything
    /// before it and SHDR's alignment are frozen. The cheapest step: no backward pass through the full-resolution DPT
    /// head or the Gaussian head's rendering.
    Shdr,
}

impl TrainConfig {
    pub fn new(model: ModelConfig) -> Self {
        TrainConfig {
            model,
            steps: 3000,
            warmup: 100,
            lr: 2e-4,
            min_lr: 2e-6,
            weight_decay: 1e-2,
            epsilon: 1e-8,
            seed: 0,
            checkpoint_every: 50,
            losses: LossWeights::default(),
            views: (2, 4),
            side: (84, 168),
            gaussians: (6_000, 14_000),
            meshes: vec![],
            init: None,
            scenes: vec![],
            scope: TrainScope::All,
            crop: None,
            ablation: crate::model::Ablation::Full,
            keep_target: KeepTarget::Refined,
            trunk: TrunkPass::PerStep,
            confidence_target: ConfidenceTarget::View,
            object_keep_tolerance: OBJECT_KEEP_TOLERANCE,
        }
    }

    /// Learning rate at `step`: linear warm-up to `lr`, then cosine to `min_lr`.
    pub fn lr_at(&self, step: u64) -> f64 {
        if step < self.warmup {
            return self.lr * (step + 1) as f64 / self.warmup as f64;
        }
        let t = (step - self.warmup) as f64 / (self.steps.saturating_sub(self.warmup)).max(1) as f64;
        self.min_lr + 0.5 * (self.lr - self.min_lr) * (1.0 + (std::f64::consts::PI * t.min(1.0)).cos())
    }

    fn data(&self) -> Result<DataConfig> {
        let meshes = self.meshes.iter().map(|p| crate::fusion::read_mesh(p)).collect::<Result<Vec<_>>>()?;
        Ok(DataConfig { views: self.views, side: self.side, gaussians: self.gaussians, meshes })
    }
}

/// Module paths that train at [`FAST_LR`] x the learning rate: the confidence skip, a
/// handful of weights that start at zero and must travel a logit unit or more.
pub const FAST_PREFIXES: &[&str] = &["shdr.fusion.confidence_skip"];
pub const FAST_LR: f64 = 10.0;

/// Module paths initialised from VGGT/DINOv2 (the 0.1x learning-rate group).
pub const PRETRAINED_PREFIXES: &[&str] = &["spge.rgb", "spge.camera_token", "spge.register_token", "gsrt.frame_blocks", "gsrt.global_blocks", "depth_head"];

struct Ids {
    path: Vec<String>,
    pretrained: Vec<(ParamId, usize)>,
    fast: Vec<(ParamId, usize)>,
}

impl ModuleVisitor for Ids {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
        let path = self.path.join(".");
        if PRETRAINED_PREFIXES.iter().any(|pre| path.starts_with(pre)) {
            self.pretrained.push((p.id, D));
        }
        if FAST_PREFIXES.iter().any(|pre| path.starts_with(pre)) {
            self.fast.push((p.id, D));
        }
    }
}

/// Per-step metrics (one CSV row).
#[derive(Debug, Clone, Serialize)]
pub struct StepMetrics {
    pub step: u64,
    pub lr: f64,
    pub loss: f32,
    /// Robust depth term of `D*` (0 exact, 1 far off).
    pub depth: f32,
    pub confidence: f32,
    pub normal: f32,
    pub consistency: f32,
    /// The same robust term for the median prior (invalid prior pixels count 1): the baseline.
    pub prior_depth: f32,
    /// Share of ground-truth pixels the network keeps, and the share of kept pixels off by
    /// more than `tau` (what fusion would integrate as outliers).
    pub kept: f32,
    pub kept_outliers: f32,
    /// The same two for the median prior (its valid mask as "kept").
    pub prior_kept: f32,
    pub prior_outliers: f32,
    pub views: usize,
    pub pixels: usize,
    pub ms: f64,
}

const CSV_HEADER: &str = "step,lr,loss,depth,confidence,normal,consistency,prior_depth,kept,kept_outliers,prior_kept,prior_outliers,views,pixels,ms";

/// Checkpoint state beside the model and optimiser records.
#[derive(Debug, Serialize, Deserialize)]
struct State {
    /// Next step to run.
    step: u64,
}

/// What a run produced.
#[derive(Debug)]
pub struct TrainSummary {
    pub steps_run: u64,
    pub last: Option<StepMetrics>,
    pub weights: PathBuf,
}

/// What a resumed run must share with the run in its folder, besides the model and the
/// seed: the data and what the losses judge. The schedule (steps, learning rates,
/// checkpoint interval) and `--init` (read only at the start) may change on a resume.
fn objective(c: &TrainConfig) -> Result<String> {
    let data = (c.views, c.side, c.gaussians, &c.meshes, &c.scenes, c.crop);
    let judged = (c.scope, c.ablation, c.keep_target, c.trunk, c.confidence_target, c.object_keep_tolerance, &c.losses);
    to_json(&(data, judged), false)
}

/// Runs (or resumes) training into `out`; stops after `cfg.steps` or when `stop` is set.
pub fn train(cfg: &TrainConfig, out: &Path, rrd: Option<&Path>, progress: bool, stop: &std::sync::atomic::AtomicBool) -> Result<TrainSummary> {
    check_settings(cfg)?;
    std::fs::create_dir_all(out.join("checkpoint")).map_err(|e| Error::io(out.join("checkpoint"), e))?;
    let cfg_path = out.join("train.json");
    if cfg_path.exists() {
        let old: TrainConfig = read_json(&cfg_path)?;
        if to_json(&old.model, false)? != to_json(&cfg.model, false)? || old.seed != cfg.seed {
            return Err(fail(format!("{} holds a run with another model config or seed; use a new --out", out.display())));
        }
        if objective(&old)? != objective(cfg)? {
            return Err(fail(format!(
                "{} holds a run with another objective: other data, scope, targets, keep tolerance or loss weights than these settings; \
                 resume with the same settings (only the schedule: --steps, --lr, --warmup may change) or use a new --out",
                out.display()
            )));
        }
    }
    crate::error::write_atomic(&cfg_path, to_json(cfg, true)?.as_bytes())?;
    let data_cfg = cfg.data()?;
    let fitted: Vec<fitted::FittedScene> = cfg.scenes.iter().map(|d| fitted::FittedScene::load(d)).collect::<Result<_>>()?;
    if !fitted.is_empty() {
        tracing::info!("training on {} fitted scenes", fitted.len());
    }
    let device = Device::flex().autodiff();
    device.seed(cfg.seed);
    let mut net = Network::new(cfg.model.clone(), device.clone())?;
    if cfg.init.is_none() {
        net.materialise();
    }
    let mut pretrained = vec![];
    if let Some(init) = &cfg.init {
        let (mut src, reinit) = weights::load_upgrading(init, device.clone())?;
        if !reinit.is_empty() {
            tracing::warn!("--init {}: older weight format, {} changed parameter(s) start fresh: {reinit:?}", init.display(), reinit.len());
        }
        // Weights that read the agreement cues alone start a run that adds the sweep's.
        if src.config.shdr.cues == ShdrCues::Agreement && cfg.model.shdr.cues == ShdrCues::AgreementAndSweep {
            tracing::info!("--init {}: SHDR widened to the sweep's cues (their weights start at zero)", init.display());
            src.net.shdr = src.net.shdr.with_sweep_cues();
            src.config.shdr.cues = ShdrCues::AgreementAndSweep;
        }
        // Weights trained whole may start a run without a part (and the other way round).
        let mut theirs = src.config.clone();
        theirs.trained_without = cfg.model.trained_without;
        if theirs != cfg.model {
            return Err(fail(format!("--init {}: its config differs from the training config", init.display())));
        }
        net.net = src.net;
        // With a frozen trunk the heads train at the full rate (the trunk is what was
        // pretrained); otherwise the pretrained layers get 0.1x.
        if cfg.scope == TrainScope::All {
            let mut ids = Ids { path: vec![], pretrained: vec![], fast: vec![] };
            net.net.visit(&mut ids);
            pretrained = ids.pretrained;
        }
    }
    freeze(&mut net, cfg.scope);
    let fast = {
        let mut ids = Ids { path: vec![], pretrained: vec![], fast: vec![] };
        net.net.visit(&mut ids);
        ids.fast
    };
    let mut optim = AdamWConfig::new()
        .with_weight_decay(cfg.weight_decay)
        .with_epsilon(cfg.epsilon)
        .with_grad_clipping(Some(burn::optim::grad_clipping::GradientClippingConfig::Norm(1.0)))
        .init();
    let ck = out.join("checkpoint");
    recover_checkpoint(&ck)?;
    let mut start = 0;
    if ck.join("state.json").exists() {
        let st: State = read_json(&ck.join("state.json"))?;
        let rec = ModuleRecord::load(ck.join("model.bpk")).map_err(|e| fail(format!("checkpoint model {}: {e:?}", ck.join("model.bpk").display())))?;
        net.net = net.net.load_record(rec);
        freeze(&mut net, cfg.scope);
        optim = optim.load(ck.join("optim.bpk")).map_err(|e| fail(format!("checkpoint optimiser {}: {e:?}", ck.join("optim.bpk").display())))?;
        start = st.step;
        tracing::info!("resuming {} at step {start}", out.display());
    }
    let csv_path = out.join("metrics.csv");
    let io = |e| Error::io(&csv_path, e);
    let mut csv = std::fs::OpenOptions::new().create(true).append(true).open(&csv_path).map_err(io)?;
    if csv.metadata().map_err(io)?.len() == 0 {
        writeln!(csv, "{CSV_HEADER}").map_err(io)?;
    }
    let rec = match rrd {
        Some(p) => Some(rerun::RecordingStreamBuilder::new("anygs2mesh-train").save(p).map_err(|e| Error::Transport {
            transport: "rerun",
            what: format!("recording {}", p.display()),
            message: e.to_string(),
        })?),
        None => None,
    };
    let cache = match cfg.trunk {
        TrunkPass::PerStep => None,
        TrunkPass::CachedStream => {
            if cfg.scope != TrainScope::Shdr || fitted.is_empty() {
                return Err(fail("--trunk cached-stream needs --scope shdr (the cached part must not train) and --scenes (fitted scenes to stream)"));
            }
            Some(cache_streams(&net, &fitted, cfg.keep_target)?)
        }
    };
    let bar = if progress { indicatif::ProgressBar::new(cfg.steps) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {elapsed_precise} eta {eta} {msg}").unwrap());
    bar.set_position(start);
    let mut last = None;
    let mut ran = 0;
    let mut step = start;
    while step < cfg.steps && !stop.load(std::sync::atomic::Ordering::SeqCst) {
        let t0 = Instant::now();
        let m = match train_step(&mut net, &mut optim, cfg, &data_cfg, &fitted, cache.as_deref(), step, &pretrained, &fast) {
            Ok(m) => m,
            Err(e) => {
                tracing::warn!("step {step}: skipped ({e})");
                step += 1;
                continue;
            }
        };
        let m = StepMetrics { ms: t0.elapsed().as_secs_f64() * 1e3, ..m };
        writeln!(
            csv,
            "{},{:.3e},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.4},{:.4},{:.4},{:.4},{},{},{:.0}",
            m.step,
            m.lr,
            m.loss,
            m.depth,
            m.confidence,
            m.normal,
            m.consistency,
            m.prior_depth,
            m.kept,
            m.kept_outliers,
            m.prior_kept,
            m.prior_outliers,
            m.views,
            m.pixels,
            m.ms
        )
        .map_err(|e| Error::io(&csv_path, e))?;
        if let Some(r) = &rec {
            r.set_time_sequence("step", m.step as i64);
            for (k, v) in [
                ("loss", m.loss),
                ("depth", m.depth),
                ("confidence", m.confidence),
                ("normal", m.normal),
                ("consistency", m.consistency),
                ("prior_depth", m.prior_depth),
                ("kept_outliers", m.kept_outliers),
                ("prior_outliers", m.prior_outliers),
            ] {
                let _ = r.log(format!("train/{k}"), &rerun::Scalars::single(v as f64));
            }
        }
        bar.set_message(format!(
            "loss {:.4} depth {:.4} (prior {:.4}) outliers {:.3} of {:.2} kept (prior {:.3} of {:.2})",
            m.loss, m.depth, m.prior_depth, m.kept_outliers, m.kept, m.prior_outliers, m.prior_kept
        ));
        bar.inc(1);
        step += 1;
        ran += 1;
        last = Some(m);
        if step % cfg.checkpoint_every == 0 || step == cfg.steps {
            save_checkpoint(&net, &optim, &ck, step, out)?;
        }
    }
    if ran > 0 && step % cfg.checkpoint_every != 0 && step != cfg.steps {
        save_checkpoint(&net, &optim, &ck, step, out)?;
    }
    bar.finish();
    Ok(TrainSummary { steps_run: ran, last, weights: out.join("weights.safetensors") })
}

/// Puts back the previous checkpoint when a save was killed between its two renames
/// (`checkpoint` missing or incomplete, `checkpoint.old` complete).
fn recover_checkpoint(ck: &Path) -> Result<()> {
    let old = ck.with_extension("old");
    if !ck.join("state.json").exists() && old.join("state.json").exists() {
        let _ = std::fs::remove_dir_all(ck);
        std::fs::rename(&old, ck).map_err(|e| Error::io(&old, e))?;
        tracing::warn!("{}: the last checkpoint save was interrupted; resuming from the one before it", ck.display());
    }
    Ok(())
}

fn save_checkpoint(net: &Network, optim: &burn::optim::ModuleOptimizer, ck: &Path, step: u64, out: &Path) -> Result<()> {
    // Write-then-rename so an interrupted save never leaves a broken checkpoint: the new
    // one is complete in `checkpoint.tmp`, the old one moves to `checkpoint.old` before
    // the new one takes its name, and is removed last; a kill between the two renames
    // leaves `checkpoint.old`, which `recover_checkpoint` puts back.
    let tmp = ck.with_extension("tmp");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    net.net.clone().into_record().save(tmp.join("model.bpk")).map_err(|e| fail(format!("saving checkpoint {}: {e:?}", tmp.join("model.bpk").display())))?;
    optim.save(tmp.join("optim.bpk")).map_err(|e| fail(format!("saving optimiser {}: {e:?}", tmp.join("optim.bpk").display())))?;
    std::fs::write(tmp.join("state.json"), to_json(&State { step }, false)?).map_err(|e| Error::io(tmp.join("state.json"), e))?;
    let old = ck.with_extension("old");
    let _ = std::fs::remove_dir_all(&old);
    if ck.exists() {
        std::fs::rename(ck, &old).map_err(|e| Error::io(ck, e))?;
    }
    std::fs::rename(&tmp, ck).map_err(|e| Error::io(ck, e))?;
    let _ = std::fs::remove_dir_all(&old);
    let plain = Network { net: net.net.clone().valid(), config: net.config.clone(), device: Device::flex(), ablation: Default::default(), shdr_crop: None };
    weights::save(&plain, &out.join("weights.safetensors"))?;
    Ok(())
}

/// Stops gradients through the parts `scope` does not train.
fn freeze(net: &mut Network, scope: TrainScope) {
    if scope == TrainScope::All {
        return;
    }
    net.net.spge = net.net.spge.clone().no_grad();
    net.net.gsrt = net.net.gsrt.clone().no_grad();
    net.net.ptv3 = net.net.ptv3.clone().no_grad();
    // SHDR's alignment (one scale and shift per view from pooled features) stays as
    // pretrained when fine-tuning: with a loss that saturates, a drifting global scale
    // turns every pixel into an outlier at once, after which the depth term has no
    // gradient and the confidence learns to reject everything (seen at lr 5e-3).
    net.net.shdr.align = net.net.shdr.align.clone().no_grad();
    if scope == TrainScope::Shdr {
        net.net.depth_head = net.net.depth_head.clone().no_grad();
        net.net.gauss_head = net.net.gauss_head.clone().no_grad();
    }
}

/// One sample's Gaussians, cameras and ground truth.
struct StepData<'a> {
    scene: std::borrow::Cow<'a, crate::scene::GaussianScene>,
    cameras: Vec<crate::camera::Camera>,
    truth: Vec<raster::GroundTruth>,
    /// The fitted scene's object box (`None` for generated samples).
    object: Option<fitted::ObjectBox>,
}

fn step_data<'a>(cfg: &TrainConfig, data_cfg: &DataConfig, scenes: &'a [fitted::FittedScene], step: u64) -> StepData<'a> {
    if scenes.is_empty() {
        let s = data::sample(Split::Train, cfg.seed, step, data_cfg);
        return StepData { scene: std::borrow::Cow::Owned(s.scene), cameras: s.cameras, truth: s.truth, object: None };
    }
    let p = fitted::pick(scenes, cfg.views, cfg.seed, step);
    let fs = &scenes[p.scene];
    StepData {
        scene: std::borrow::Cow::Borrowed(&fs.scene),
        cameras: p.views.iter().map(|&v| fs.cameras[v].clone()).collect(),
        truth: p.views.iter().map(|&v| fitted::ground_truth(fs, v)).collect(),
        object: fs.object,
    }
}

/// One optimisation step on sample `step`.
fn train_step(
    net: &mut Network,
    optim: &mut burn::optim::ModuleOptimizer,
    cfg: &TrainConfig,
    data_cfg: &DataConfig,
    scenes: &[fitted::FittedScene],
    cache: Option<&[Vec<CachedView>]>,
    step: u64,
    pretrained: &[(ParamId, usize)],
    fast: &[(ParamId, usize)],
) -> Result<StepMetrics> {
    let t0 = Instant::now();
    net.shdr_crop = cfg.crop.map(|(w, h)| crate::model::network::ShdrCrop { height: h, width: w, seed: cfg.seed.wrapping_mul(0x1_0000_01b3) ^ step });
    let (cameras, truth, depths, preds, object, t1, t2) = match cache {
        Some(cache) => {
            // A run of consecutive views of one scene, SHDR alone on their cached inputs.
            let p = fitted::pick(scenes, cfg.views, cfg.seed, step);
            let fs = &scenes[p.scene];
            let cameras: Vec<crate::camera::Camera> = p.views.iter().map(|&v| fs.cameras[v].clone()).collect();
            let truth: Vec<raster::GroundTruth> = p.views.iter().map(|&v| fitted::ground_truth(fs, v)).collect();
            let depths: Vec<Vec<f32>> = p.views.iter().map(|&v| cache[p.scene][v].prior.clone()).collect();
            let t1 = Instant::now();
            let preds: Vec<_> = p.views.iter().enumerate().map(|(i, &v)| net.finish(&cache[p.scene][v].inputs, i)).collect();
            (cameras, truth, depths, preds, fs.object, t1, t1)
        }
        None => {
            let s = step_data(cfg, data_cfg, scenes, step);
            let settings = RenderSettings::default();
            let priors: Vec<_> = s.cameras.iter().map(|c| render(&s.scene, c, &settings)).collect();
            let depths: Vec<Vec<f32>> = priors.iter().map(|p| p.masked_depth(DepthChoice::Median)).collect();
            let views: Vec<ViewInput> = s
                .cameras
                .iter()
                .enumerate()
                .map(|(i, c)| ViewInput { camera: c, rgb: &priors[i].rgb, depth: &depths[i], mask: &priors[i].mask, expected: &priors[i].depth_expected })
                .collect();
            let t1 = Instant::now();
            let ctx = net.encode_scene(&s.scene, (step % 4) as usize)?;
            let t2 = Instant::now();
            let preds = net.forward_batch(&views, &ctx)?;
            let depths = match cfg.keep_target {
                KeepTarget::Swept => preds
                    .iter()
                    .map(|p| p.swept.clone().ok_or_else(|| fail("--keep-target swept needs --cues agreement-and-sweep")))
                    .collect::<Result<Vec<_>>>()?,
                _ => depths,
            };
            (s.cameras, s.truth, depths, preds, s.object, t1, t2)
        }
    };
    let t3 = Instant::now();
    let dev = net.device.clone();
    let mut lviews = vec![];
    let mut stats = PixelStats::default();
    // the cameras, ground truth and priors of the windows the predictions cover
    let windows: Vec<[usize; 4]> = preds.iter().zip(&cameras).map(|(p, c)| p.window.unwrap_or([0, 0, c.height as usize, c.width as usize])).collect();
    let cams: Vec<crate::camera::Camera> = cameras.iter().zip(&windows).map(|(c, &win)| crop_camera(c, win)).collect();
    for (i, p) in preds.iter().enumerate() {
        let c = &cams[i];
        let (w, h) = (c.width as usize, c.height as usize);
        let full_w = cameras[i].width as usize;
        let gt_depth = crop_plane(&truth[i].depth, full_w, 1, windows[i]);
        let gt_normal = crop_plane(&truth[i].normal, full_w, 3, windows[i]);
        let prior = crop_plane(&depths[i], full_w, 1, windows[i]);
        let mut normal = vec![0.0f32; 3 * w * h];
        for k in 0..w * h {
            for j in 0..3 {
                normal[j * w * h + k] = gt_normal[3 * k + j];
            }
        }
        let d_model = to_vec(p.depth.clone().detach());
        let conf = to_vec(p.confidence.clone().detach());
        // Where the confidence is judged: the whole view, or (object target) the pixels
        // whose true or judged depth lands in the object's box, on the full view, cropped.
        let (region, tolerance) = match cfg.confidence_target {
            ConfidenceTarget::View => (None, loss::TAU_REL * p.scale),
            ConfidenceTarget::Object => {
                let object = object.ok_or_else(|| fail("--confidence-target object: a scene without gt.obj"))?;
                let judged = if cfg.keep_target == KeepTarget::Refined { &d_model } else { &prior };
                (Some(object.region(c, &gt_depth, judged)), cfg.object_keep_tolerance * object.size)
            }
        };
        stats.add(&prior, &d_model, &conf, &gt_depth, tolerance, region.as_deref(), preds.len());
        let keep = p.confidence.clone().detach().greater_equal_elem(crate::model::KEEP_CONFIDENCE).float();
        lviews.push(LossView {
            camera: c,
            depth: p.depth.clone(),
            confidence: p.confidence.clone(),
            valid: keep,
            gt_depth: float(gt_depth, [h, w], &dev),
            gt_normal: float(normal, [3, h, w], &dev),
            scale: p.scale,
            prior: matches!(cfg.keep_target, KeepTarget::Prior | KeepTarget::Swept).then(|| float(prior.clone(), [h, w], &dev)),
            judging: loss::ConfidenceJudging { region: region.map(|r| float(r, [h, w], &dev)), tolerance },
        });
    }
    let l = total_loss(&lviews, cfg.losses);
    let vals = [l.total.clone(), l.depth.clone(), l.confidence.clone(), l.normal.clone(), l.consistency.clone()].map(|t| to_vec(t.detach())[0]);
    if !vals[0].is_finite() {
        return Err(fail(format!("non-finite loss at step {step} (total, depth, confidence, normal, consistency: {vals:?})")));
    }
    let t4 = Instant::now();
    let mut grads = GradientsParams::from_grads(l.total.backward(), &net.net);
    let t5 = Instant::now();
    let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
    tracing::debug!(
        "step {step}: data+priors {:.0} ms, scene tokens {:.0} ms, forward {:.0} ms, losses {:.0} ms, backward {:.0} ms",
        ms(t0, t1),
        ms(t1, t2),
        ms(t2, t3),
        ms(t3, t4),
        ms(t4, t5)
    );
    let lr = cfg.lr_at(step);
    let mut pre = GradientsParams::new();
    for &(id, rank) in pretrained {
        move_grad(&mut grads, &mut pre, id, rank);
    }
    let mut quick = GradientsParams::new();
    for &(id, rank) in fast {
        move_grad(&mut grads, &mut quick, id, rank);
    }
    net.net = optim.step(lr, net.net.clone(), grads);
    if !pre.is_empty() {
        net.net = optim.step(lr * 0.1, net.net.clone(), pre);
    }
    if !quick.is_empty() {
        net.net = optim.step(lr * FAST_LR, net.net.clone(), quick);
    }
    Ok(StepMetrics {
        step,
        lr,
        loss: vals[0],
        depth: vals[1],
        confidence: vals[2],
        normal: vals[3],
        consistency: vals[4],
        prior_depth: stats.prior_rho as f32,
        kept: stats.kept as f32,
        kept_outliers: stats.kept_outliers as f32,
        prior_kept: stats.prior_kept as f32,
        prior_outliers: stats.prior_outliers as f32,
        views: preds.len(),
        pixels: stats.pixels,
        ms: 0.0,
    })
}

/// The camera of the window `[y0, x0, h, w]` of `c` (principal point shifted).
fn crop_camera(c: &crate::camera::Camera, [y0, x0, h, w]: [usize; 4]) -> crate::camera::Camera {
    let mut k = c.clone();
    k.cx -= x0 as f32;
    k.cy -= y0 as f32;
    k.width = w as u32;
    k.height = h as u32;
    k
}

/// The window `[y0, x0, h, w]` of an interleaved `channels`-plane image `width` wide.
fn crop_plane(v: &[f32], width: usize, channels: usize, [y0, x0, h, w]: [usize; 4]) -> Vec<f32> {
    let mut out = Vec::with_capacity(h * w * channels);
    for y in y0..y0 + h {
        out.extend_from_slice(&v[(y * width + x0) * channels..(y * width + x0 + w) * channels]);
    }
    out
}

/// Per-step pixel statistics of the prior and the prediction against the ground truth
/// (means over views).
#[derive(Debug, Default)]
struct PixelStats {
    prior_rho: f64,
    kept: f64,
    kept_outliers: f64,
    prior_kept: f64,
    prior_outliers: f64,
    pixels: usize,
}

impl PixelStats {
    /// Adds one view: pixels with ground truth inside `region` (all when `None`), an
    /// outlier off by more than `tau` (scene units).
    fn add(&mut self, prior: &[f32], model: &[f32], conf: &[f32], gt: &[f32], tau: f32, region: Option<&[f32]>, views: usize) {
        let (mut rho, mut n, mut kept, mut kout, mut pkept, mut pout) = (0f64, 0usize, 0usize, 0usize, 0usize, 0usize);
        for k in 0..gt.len() {
            if gt[k] <= 0.0 || region.is_some_and(|r| r[k] == 0.0) {
                continue;
            }
            n += 1;
            rho += if prior[k] > 0.0 { 1.0 - (-((prior[k] - gt[k]).abs() / tau) as f64).exp() } else { 1.0 };
            if prior[k] > 0.0 {
                pkept += 1;
                pout += ((prior[k] - gt[k]).abs() > tau) as usize;
            }
            if conf[k] >= crate::model::KEEP_CONFIDENCE && model[k] > 0.0 {
                kept += 1;
                kout += ((model[k] - gt[k]).abs() > tau) as usize;
            }
        }
        let v = views as f64;
        let nn = n.max(1) as f64;
        self.prior_rho += rho / nn / v;
        self.kept += kept as f64 / nn / v;
        self.kept_outliers += kout as f64 / kept.max(1) as f64 / v;
        self.prior_kept += pkept as f64 / nn / v;
        self.prior_outliers += pout as f64 / pkept.max(1) as f64 / v;
        self.pixels += n;
    }
}

/// Moves one parameter's gradient (of rank `rank`) between gradient sets.
fn move_grad(from: &mut GradientsParams, to: &mut GradientsParams, id: ParamId, rank: usize) {
    match rank {
        1 => {
            if let Some(g) = from.remove::<1>(id) {
                to.register::<1>(id, g)
            }
        }
        2 => {
            if let Some(g) = from.remove::<2>(id) {
                to.register::<2>(id, g)
            }
        }
        3 => {
            if let Some(g) = from.remove::<3>(id) {
                to.register::<3>(id, g)
            }
        }
        _ => {
            if let Some(g) = from.remove::<4>(id) {
                to.register::<4>(id, g)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_save_killed_between_its_renames_resumes_from_the_previous_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("checkpoint");
        let old = ck.with_extension("old");
        std::fs::create_dir_all(&old).unwrap();
        std::fs::write(old.join("state.json"), r#"{"step":40}"#).unwrap();
        // `train` creates an empty `checkpoint` folder before it looks.
        std::fs::create_dir_all(&ck).unwrap();
        recover_checkpoint(&ck).unwrap();
        let st: State = read_json(&ck.join("state.json")).unwrap();
        assert_eq!(st.step, 40);
        assert!(!old.exists());
        // A complete checkpoint is left alone, whatever else lies beside it.
        std::fs::create_dir_all(&old).unwrap();
        std::fs::write(old.join("state.json"), r#"{"step":20}"#).unwrap();
        recover_checkpoint(&ck).unwrap();
        assert_eq!(read_json::<State>(&ck.join("state.json")).unwrap().step, 40);
    }
}
