//! The `anygs2mesh` command line: parses arguments, builds a session, attaches a source
//! and sinks. No reconstruction logic lives here.

mod cli;

use anygs2mesh::camera::{Camera, OrbitSpec, load_cameras, orbit_cameras, write_cameras_json};
use anygs2mesh::eval::{EvalSettings, evaluate};
use anygs2mesh::fusion::{DepthSampling, write_mesh};
use anygs2mesh::gpu::ComputeDevice;
use anygs2mesh::render::{DepthChoice, GaussianDepth, render, write_render_outputs};
use anygs2mesh::scene::{GaussianScene, InvalidPolicy, LoadOptions, load_scene, write_inria_ply};
use anygs2mesh::stream::pipeline::{self, MeshNeed, PipelineConfig, Sink, Step, install_ctrlc};
use anygs2mesh::stream::{Input, SessionConfig, ViewFrame, describe_settings};
use anygs2mesh::synth;
use anygs2mesh::transport::ipc::{ServeOptions, TrainerPublisher, serve};
use anygs2mesh::transport::mcap_io::{Recorder, replay};
use anygs2mesh::viz::{RerunSink, RerunTarget};
use anyhow::{Context, Result, bail};
use clap::{Args, CommandFactory, FromArgMatches, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

#[derive(Parser)]
#[command(name = "anygs2mesh", version, about = "3D Gaussian Splatting scenes to coloured triangle meshes, view by view")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Mesh a scene: render priors per view, fuse into a sparse TSDF, extract the surface.
    Mesh(MeshArgs),
    /// Render one view's priors (rgb.png, depth/normal/alpha .npy).
    Render(RenderArgs),
    /// Compare a mesh with ground truth: accuracy, completeness, Chamfer, F-score.
    Eval(cli::eval::EvalArgs),
    /// Write the shipped sample scene (scene.ply, cameras.json, gt.obj) into a folder.
    Sample {
        #[arg(short, long, default_value = "out/sample")]
        out: PathBuf,
    },
    /// The main job: replay the shipped sample recording, write out/mesh.ply and out/demo.rrd.
    Demo {
        #[arg(short, long, default_value = "out")]
        out: PathBuf,
        /// The recording to replay (the shipped one: a fitted 3DGS of the sample object in a
        /// room, 40k Gaussians, 32 cameras; the views are rendered from its scene).
        #[arg(long, default_value = SAMPLE_RECORDING)]
        recording: PathBuf,
        /// Which depth to fuse (as `mesh --depth`).
        #[arg(long, value_enum, default_value = "model")]
        depth: DepthArg,
        /// Weights for `--depth model` (default: the shipped models/tiny.safetensors, built into the binary).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Where rendering, fusion and the network run (as `mesh --device`).
        #[arg(long, value_enum, default_value = "cpu")]
        device: ComputeDevice,
    },
    /// Reconstruct from a live iceoryx2 stream (a trainer publishing a scene and views).
    Serve(ServeArgs),
    /// Reconstruct from an MCAP recording.
    Replay(ReplayArgs),
    /// Render views of a scene and publish them over iceoryx2, as a trainer would.
    Publish(PublishArgs),
    /// Render views of a scene into an MCAP recording.
    Record(RecordArgs),
    /// Fit a 3DGS scene to images with known cameras (a CPU 3DGS trainer; resumes from its checkpoint).
    Fit(cli::fit::FitArgs),
    /// Make a photometric scene with known geometry: a textured mesh in a room, rendered
    /// into images, cameras, GT depth and gt.obj, then fitted with `fit`.
    PhotoScene(cli::fit::PhotoSceneArgs),
    /// Train the network on generated scenes with known geometry (resumes from --out).
    Train(TrainArgs),
    /// Write a generated scene (scene.ply, cameras.json, gt.obj) from the training
    /// generator; `--split eval` gives held-out scenes never used by `train`.
    GenScene {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 0)]
        index: u64,
        #[arg(long, value_enum, default_value = "eval")]
        split: SplitArg,
        /// Orbit cameras written to cameras.json.
        #[arg(long, default_value_t = 24)]
        views: usize,
        #[arg(long, default_value = "320x240")]
        resolution: String,
        #[arg(long, default_value_t = 40000)]
        gaussians: usize,
        #[arg(short, long)]
        out: PathBuf,
    },
    /// Network weights: create, import, inspect.
    #[command(subcommand)]
    Weights(WeightsCommand),
}

#[derive(Copy, Clone, ValueEnum)]
enum SplitArg {
    Train,
    Eval,
}

#[derive(Args)]
struct TrainArgs {
    /// Model preset (tiny, paper).
    #[arg(long, default_value = "tiny")]
    config: String,
    /// Output folder: train.json, metrics.csv, checkpoint/, weights.safetensors.
    #[arg(short, long)]
    out: PathBuf,
    #[arg(long, default_value_t = 3000)]
    steps: u64,
    #[arg(long, default_value_t = 100)]
    warmup: u64,
    #[arg(long, default_value_t = 2e-4)]
    lr: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 50)]
    checkpoint_every: u64,
    /// Start from pretrained weights (e.g. a VGGT import); their layers get 0.1x the LR.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Extra meshes (OBJ/PLY) the scene generator may use.
    #[arg(long)]
    mesh: Vec<PathBuf>,
    /// Log the losses to this Rerun recording.
    #[arg(long)]
    rrd: Option<PathBuf>,
    /// Fitted photometric scene folders (photo-scene output) to train on instead of the
    /// procedural generator; a folder holding such folders adds all of them.
    #[arg(long, value_name = "DIR")]
    scenes: Vec<PathBuf>,
    /// Views per sample, MIN..MAX (a causal run of consecutive views).
    #[arg(long, value_name = "MIN..MAX")]
    views: Option<String>,
    /// Which parameters train: all, or the heads on a frozen token trunk.
    #[arg(long, value_enum, default_value_t = anygs2mesh::train::TrainScope::All)]
    scope: anygs2mesh::train::TrainScope,
    /// Train SHDR and the losses on a random WxH window of each view (the trunk still
    /// sees the whole view): SHDR's cost is per pixel.
    #[arg(long, value_name = "WxH")]
    crop: Option<String>,
    /// Train without a part of the network (`without3d`: no 3-D Gaussian stream, no D3D);
    /// the weights record it and always run so.
    #[arg(long, value_enum, default_value_t = anygs2mesh::model::Ablation::Full)]
    ablation: anygs2mesh::model::Ablation,
    /// What the confidence learns to keep: pixels whose `prior` (median) depth is within
    /// tau of the truth (what `--depth model` fuses by default, `--model-fuse prior`),
    /// whose `refined` depth D* is (`--model-fuse refined`), or whose `swept` prior is
    /// (`--model-fuse swept`; needs `--cues agreement-and-sweep`).
    #[arg(long, value_enum, default_value_t = anygs2mesh::train::KeepTarget::Refined)]
    keep_target: anygs2mesh::train::KeepTarget,
    /// `cached-stream` (with `--scope shdr` and `--scenes`): stream every scene once
    /// through the frozen network up to SHDR, as `mesh` does (KV cache, cues), and train
    /// SHDR alone on the cached inputs; `per-step`: the whole network on every sample.
    #[arg(long, value_enum, default_value_t = anygs2mesh::train::TrunkPass::PerStep)]
    trunk: anygs2mesh::train::TrunkPass,
    /// The multi-view cues SHDR reads: `agreement` (geometric), or
    /// `agreement-and-sweep` (plus the photometric sweep's evidence against the previous
    /// views' renders; `--init` weights trained without it are widened, the new inputs
    /// starting at zero weight).
    #[arg(long, value_enum, default_value_t = anygs2mesh::model::config::ShdrCues::Agreement)]
    cues: anygs2mesh::model::config::ShdrCues,
    /// Where the confidence is judged: `view` (every pixel, a keep within 1 % of the
    /// view's mean depth), or `object` (with `--scenes`: only pixels whose true or judged
    /// depth lies in the object's box + 5 %, what the evaluation scores, a keep within
    /// `--keep-tolerance` of the object's size).
    #[arg(long, value_enum, default_value_t = anygs2mesh::train::ConfidenceTarget::View)]
    confidence_target: anygs2mesh::train::ConfidenceTarget,
    /// With `--confidence-target object`: how close to the truth a pixel's judged depth
    /// must be to count as "keep", as a fraction of the object's longest side (0.01: the
    /// evaluation's wider F-score threshold; 0.02: four voxels at the fitted scenes'
    /// voxel size 0.005, the TSDF's truncation band).
    #[arg(long, default_value_t = anygs2mesh::train::OBJECT_KEEP_TOLERANCE)]
    keep_tolerance: f32,
}

/// Parses `MIN..MAX` (or a single number) as an inclusive range of at least `lo`.
fn parse_count_range(s: &str, what: &str, lo: usize) -> Result<(usize, usize)> {
    let (a, b) = s.split_once("..").unwrap_or((s, s));
    let p = |t: &str| t.trim().parse::<usize>().with_context(|| format!("{what} '{s}': expected MIN..MAX"));
    let (a, b) = (p(a)?, p(b)?);
    if a < lo || b < a || b > 64 {
        bail!("{what} '{s}': need {lo} <= MIN <= MAX <= 64");
    }
    Ok((a, b))
}

#[derive(Subcommand)]
enum WeightsCommand {
    /// Write freshly initialised weights of a preset (with its config) to a file.
    Init {
        /// Preset: tiny or paper.
        #[arg(long, default_value = "tiny")]
        config: String,
        /// Seed of the initialisation.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(short, long)]
        out: PathBuf,
    },
    /// Import a public checkpoint (safetensors, PyTorch layout) into a preset and save it.
    Import {
        /// The checkpoint (VGGT / StreamVGGT / STream3R model.safetensors, or DINOv2).
        checkpoint: PathBuf,
        #[arg(long, value_enum)]
        kind: anygs2mesh::model::weights::Checkpoint,
        /// Preset whose widths match the checkpoint (paper for VGGT-1B / DINOv2 ViT-L).
        #[arg(long, default_value = "paper")]
        config: String,
        /// Start from these weights instead of a fresh init (e.g. to add DINOv2 to a VGGT import).
        #[arg(long)]
        base: Option<PathBuf>,
        #[arg(short, long)]
        out: PathBuf,
    },
    /// Print a weight file's config, parameter count and KV-cache cost (default: the shipped
    /// weights built into this binary).
    Info { weights: Option<PathBuf> },
}

#[derive(Args, Clone)]
struct SinkArgs {
    /// Output mesh (.ply binary with colours and normals, or .obj).
    #[arg(short, long, default_value = "mesh.ply")]
    out: PathBuf,
    /// Log every view to this Rerun recording (.rrd).
    #[arg(long)]
    rrd: Option<PathBuf>,
    /// Log to a running Rerun viewer (optionally at this gRPC URL).
    #[arg(long, num_args = 0..=1, default_missing_value = "")]
    connect: Option<String>,
    /// Spawn a Rerun viewer and log to it.
    #[arg(long)]
    spawn: bool,
    /// Publish the mesh on iceoryx2 service NAME/mesh: the regions that changed after every
    /// view, keyframes, the final update (schemas/README.md); `serve` does so on its own
    /// service name by default.
    #[arg(long, value_name = "NAME")]
    publish_mesh: Option<String>,
    /// Session log: write every received scene and view to this MCAP file.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Output log: the camera pose and the mesh regions that changed after every view, as
    /// foxglove.SceneUpdate in this MCAP file (opens in Foxglove).
    #[arg(long, value_name = "FILE.mcap")]
    mesh_log: Option<PathBuf>,
    /// A mesh region goes out (Rerun, iceoryx2, --mesh-log) at most every N views while it
    /// keeps changing (1: after every view that changes it); the final update is exact.
    #[arg(long, value_name = "N", default_value_t = anygs2mesh::fusion::regions::DEFAULT_RESEND_AFTER, value_parser = clap::value_parser!(u64).range(1..=1000))]
    region_every: u64,
    /// A changed region is held back (until it changes more, or the final update) while
    /// the triangles and vertices it gained or lost stay below this fraction of its
    /// triangles; 0 sends every topology change (0..=1). Trades the live preview's lag
    /// for recording size (README, Benchmarks: `.rrd` size).
    #[arg(long, value_name = "FRACTION", default_value_t = anygs2mesh::fusion::regions::DEFAULT_TOPOLOGY, value_parser = parse_unit)]
    region_topology: f32,
    /// Print one JSON step report per view to stdout.
    #[arg(long)]
    report_json: bool,
}

#[derive(Args)]
struct ServeArgs {
    /// iceoryx2 base service name (NAME/scene, NAME/views, NAME/events).
    #[arg(long, default_value = "anygs2mesh")]
    service: String,
    /// End after this many seconds without a sample (default: run until the publisher ends the stream or Ctrl-C).
    #[arg(long, value_parser = parse_seconds)]
    idle_timeout: Option<f64>,
    /// Do not publish the mesh (by default it goes out on NAME/mesh, NAME = --service).
    #[arg(long)]
    no_publish_mesh: bool,
    #[command(flatten)]
    live: LiveRegionArgs,
    #[command(flatten)]
    fusion: FusionArgs,
    #[command(flatten)]
    sinks: SinkArgs,
}

/// How a stream without `--bounds` chooses its region of interest.
#[derive(Args, Clone, Copy)]
struct LiveRegionArgs {
    /// Views the stream waits for (at most 3 s each) before it chooses its region of
    /// interest: where their optical axes converge, as `mesh` chooses it from all cameras;
    /// when they do not converge, or with 1, the first view's centre decides (and the
    /// region grows with later views).
    #[arg(long, default_value_t = anygs2mesh::stream::pipeline::REGION_VIEWS as u64, value_parser = clap::value_parser!(u64).range(1..=64))]
    region_views: u64,
}

#[derive(Args)]
struct ReplayArgs {
    /// The MCAP recording.
    recording: PathBuf,
    #[command(flatten)]
    live: LiveRegionArgs,
    #[command(flatten)]
    fusion: FusionArgs,
    #[command(flatten)]
    sinks: SinkArgs,
}

#[derive(Args)]
struct PublishArgs {
    /// Scene file to render views of (omit with --from).
    scene: Option<PathBuf>,
    /// Publish the scene and views of this MCAP recording instead, as recorded.
    #[arg(long, conflicts_with = "scene")]
    from: Option<PathBuf>,
    #[arg(long)]
    drop_invalid: bool,
    #[command(flatten)]
    cameras: CameraArgs,
    #[arg(long, default_value = "anygs2mesh")]
    service: String,
    /// Views per second (default: as fast as the subscriber takes them).
    #[arg(long, value_parser = parse_rate)]
    rate: Option<f64>,
    /// Send rendered RGB and depth with every view (a trainer's own renders) instead of cameras only.
    #[arg(long)]
    with_priors: bool,
    /// Seconds to wait for a subscriber before publishing.
    #[arg(long, default_value_t = 30.0, value_parser = parse_seconds)]
    wait: f64,
}

#[derive(Args)]
struct RecordArgs {
    #[command(flatten)]
    scene: SceneArgs,
    #[command(flatten)]
    cameras: CameraArgs,
    /// Output recording.
    #[arg(short, long)]
    out: PathBuf,
    /// Store cameras only (replay renders the priors from the recorded scene).
    #[arg(long)]
    no_priors: bool,
}

#[derive(Args, Clone)]
struct SceneArgs {
    /// Scene file: INRIA 3DGS PLY, SuperSplat compressed PLY or .splat.
    scene: PathBuf,
    /// Drop Gaussians with non-finite values or zero quaternions instead of failing.
    #[arg(long)]
    drop_invalid: bool,
}

#[derive(Args, Clone)]
struct CameraArgs {
    /// Cameras: COLMAP sparse folder, INRIA cameras.json or transforms.json.
    #[arg(long, conflicts_with = "orbit")]
    cameras: Option<PathBuf>,
    /// Generate N orbit cameras around the scene's robust bounds.
    #[arg(long)]
    orbit: Option<usize>,
    /// Image size WxH (orbit cameras; loaded cameras are rescaled to it).
    #[arg(long)]
    resolution: Option<String>,
    /// Vertical field of view of orbit cameras, degrees (1..=170).
    #[arg(long, default_value_t = 45.0, allow_hyphen_values = true)]
    fov: f32,
}

/// The default of `--kv-views`: the most views per training sample the issue asks the
/// network to be trained with. On the validation scenes (64 views) it meshes as the cache
/// bounded by bytes alone does (teapot 0.00907, woody 0.00899) at 0.97 s a view instead of
/// 1.16 (teapot); the gap grows with the stream.
const KV_VIEWS: usize = 24;

/// The shipped recording `demo` replays (relative to the repository root).
const SAMPLE_RECORDING: &str = "recordings/sample.mcap";

#[derive(Copy, Clone, ValueEnum)]
enum DepthArg {
    /// The Gaussians' median depth.
    Median,
    /// The Gaussians' expected (alpha-blended) depth.
    Expected,
    /// The AnyGS2Mesh network (the default; see --weights, --model-*). On a
    /// rendering-oriented splat (found after view 16, or `--splat rendering`) its refined
    /// depth D* within 0.25 % of the median, the median where an earlier view saw a thin
    /// surface from behind, kept where the previous views' output agrees; before that
    /// verdict the median (as `consistent` fuses it, while the network's KV cache fills); on
    /// a surface-like splat, from the verdict on, the same, and the network stops. Views that
    /// arrive before any Gaussian scene (the network needs its 3-D tokens) fuse as
    /// `consistent`.
    Model,
    /// The median depth kept where the previous 8 views agree (2 needed; 1 px, 1 %), or
    /// where none of them could see it (see --consistency-unseen).
    Consistent,
    /// `consistent` on the median depth refined first by a photometric plane sweep against
    /// the renders of the 4 of the last 24 views closest in viewing direction (patch NCC,
    /// +-3 %; where expected and median depth differ by 1 % or more; multi-view stereo on
    /// the splat's renders).
    Photometric,
}

#[derive(Copy, Clone, ValueEnum)]
enum GaussianDepthArg {
    /// Ray-plane intersection with each Gaussian's disk (accurate for flat splats).
    Plane,
    /// The Gaussian centre's depth (gsplat's D/ED).
    Center,
    /// Where each Gaussian's density peaks along the pixel ray (flat: the plane; round: the centre).
    Peak,
    /// Plane and centre both rendered; `--depth consistent` keeps, per pixel, the one more previous views confirm.
    Either,
}

#[derive(Copy, Clone, ValueEnum)]
enum BoundsFromArg {
    /// The cameras when their axes converge and they see surfaces, else the Gaussians.
    Auto,
    /// Where the cameras look (the surfaces near their image centres). `replay`: every
    /// camera of the recording, read before the replay starts (by default `replay`, like
    /// `serve`, decides from the first view, so a session log replays to its session's mesh).
    Cameras,
    /// The Gaussians' 1%-trimmed bounds.
    Gaussians,
}

#[derive(Copy, Clone, ValueEnum)]
enum BackgroundArg {
    /// One resolution everywhere (memory grows with the background).
    Keep,
    /// Full resolution inside the region, the voxel growing with distance outside.
    Coarse,
    /// Integrate and mesh only the region of interest.
    Drop,
}

#[derive(Args, Clone)]
struct FusionArgs {
    /// Region of interest, meshed at full resolution (extent / 512): `x,y,z..x,y,z` in
    /// scene units (e.g. `--bounds=-1,-1,-1..1,1,1`); default: where the cameras look.
    #[arg(long, value_parser = anygs2mesh::stream::roi::parse_bounds)]
    bounds: Option<(glam::Vec3, glam::Vec3)>,
    /// Where the default region of interest comes from.
    #[arg(long, value_enum, default_value = "auto")]
    bounds_from: BoundsFromArg,
    /// What happens outside the region of interest.
    #[arg(long, value_enum, default_value = "coarse")]
    background: BackgroundArg,
    /// Which depth to fuse: the network's (`model`, the default: it needs the Gaussian
    /// scene, which `serve` gets from the trainer's `N/scene`), or a rendered prior
    /// (`consistent`: the median depth where the previous views agree, 5-7x faster;
    /// `photometric`: the same after a plane sweep over the previous views' renders moved it
    /// to where their colours agree).
    #[arg(long, value_enum, default_value = "model")]
    depth: DepthArg,
    /// Weights for `--depth model` (default: the shipped models/tiny.safetensors, built into the binary).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Switch a part of the network off (`--depth model`; for measuring what it is worth).
    #[arg(long, value_enum, default_value = "full")]
    ablation: anygs2mesh::model::Ablation,
    /// `--depth model`: the depth fused where the network keeps a pixel: its refined D*
    /// within `--model-reach` of the prior except on surfaces earlier views saw from behind
    /// (`refined-one-sided`, chosen on the validation scenes), the prior (the network as a
    /// learned filter), or D* with other limits.
    #[arg(long, value_enum, default_value = "refined-one-sided")]
    model_fuse: anygs2mesh::model::FusedDepth,
    /// `--depth model`: pixels with a lower confidence are not fused (0..1; the default 0
    /// cuts nothing: chosen on the validation scenes, README).
    #[arg(long, default_value_t = 0.0, value_parser = parse_unit)]
    min_confidence: f32,
    /// `--depth model`: a multi-view check of the pixels the network keeps
    /// (`consistent-keep-unseen`: they must also agree with the previous views' network
    /// output, as `--depth consistent` checks the median, unless no previous view could see
    /// them; `consistent` drops those too).
    #[arg(long, value_enum, default_value = "consistent-keep-unseen")]
    model_check: anygs2mesh::model::ModelCheck,
    /// `--model-fuse prior-where-agreeing`: a pixel is kept when |D* - D0| <= this fraction of D0.
    #[arg(long, default_value_t = anygs2mesh::model::AGREEMENT, value_parser = parse_unit)]
    model_agreement: f32,
    /// `--model-fuse refined-near-prior|refined-where-doubted|refined-one-sided`: D* moves at
    /// most this fraction of D0 from the prior (a trust region; larger moves are clamped).
    #[arg(long, default_value_t = anygs2mesh::model::REACH, value_parser = parse_unit)]
    model_reach: f32,
    /// `--depth model`: how much a kept pixel counts in the TSDF's running average
    /// (`uniform`: 1; `confidence`: its confidence / 0.5, so 1 at the decision boundary, 2 when
    /// sure; `relative`: its confidence over the view's mean, so the view adds the weight a
    /// uniform one does and the confidence only redistributes it, capped at 2).
    #[arg(long, value_enum, default_value = "uniform")]
    model_weight: anygs2mesh::model::FuseWeight,
    /// `--depth model`: the pixels under `--min-confidence` are `dropped`, or
    /// `discounted` (gated fusion): they still count in the voxel weights the mesh's
    /// threshold reads, but the surface's distances come from the kept pixels, which also
    /// carve free space in front of them, and the rejected ones only at a tenth of their
    /// weight (a floater a kept view saw through is emptied, a surface only rejected
    /// pixels saw stays; CPU fusion only, three volumes' memory).
    #[arg(long, value_enum, default_value = "dropped")]
    model_rejected: anygs2mesh::model::RejectedPixels,
    /// `--depth model`: at most this many views in the network's KV cache (the first, its
    /// anchor, included; the oldest others evicted first). A view's attention grows with
    /// the views cached, so this bounds the time per view of a long stream (default 24,
    /// chosen on the validation scenes). 0: the weights' byte budget alone (2 GiB for the
    /// shipped weights: about 250 views at 640x480).
    #[arg(long, default_value_t = KV_VIEWS)]
    kv_views: usize,
    /// `--depth consistent`: pixels no previous view could see (outside their images, or
    /// more than 5 % behind the surface they saw) are kept (`keep`: surfaces seen for the
    /// first time need no confirmation; chosen on the fitted training and validation
    /// scenes, README) or dropped until later views confirm them (`drop`, the rule before).
    #[arg(long, value_enum, default_value = "keep")]
    consistency_unseen: anygs2mesh::depth::consistency::Unseen,
    /// Where the rasterizer, the TSDF integration, marching cubes and the network run. `wgpu`: WGSL
    /// compute shaders on the wgpu adapter (Vulkan/Metal/DX12; Mesa's lavapipe on a
    /// machine without a GPU; `WGPU_ADAPTER_NAME` picks one), the same results as the CPU
    /// up to float rounding; the network on wgpu needs the `gpu` feature (on by default).
    #[arg(long, value_enum, default_value = "cpu")]
    device: ComputeDevice,
    /// Per-Gaussian depth model of the rasterizer.
    #[arg(long, value_enum, default_value = "plane")]
    gaussian_depth: GaussianDepthArg,
    /// Voxel edge (scene units, inside the region of interest); default: the region's extent
    /// / 512, or, for a region from the cameras on a rendering-oriented splat, half the
    /// views' pixel at its centre where that is coarser (the volume is rebuilt at the verdict).
    #[arg(long)]
    voxel_size: Option<f32>,
    /// Truncation distance; default: 4 voxels.
    #[arg(long)]
    truncation: Option<f32>,
    /// Ignore depths beyond this; default: none with `--background coarse`, else the
    /// farthest camera-to-region distance.
    #[arg(long)]
    depth_max: Option<f32>,
    /// Weight cap per voxel.
    #[arg(long)]
    max_weight: Option<f32>,
    /// Minimum voxel weight for a cube to be meshed; default grows with the views
    /// integrated: clamp(views / 8, 1, 3), at most 1.5 on a rendering-oriented splat (see
    /// --free-space auto).
    #[arg(long)]
    min_weight: Option<f32>,
    /// Block budget (each 8^3-voxel block takes 12 KiB).
    #[arg(long)]
    max_blocks: Option<usize>,
    /// Read depth at the nearest pixel instead of bilinearly.
    #[arg(long)]
    nearest_depth: bool,
    /// Which voxels a view updates: those near what it sees (`band`), or also every
    /// existing voxel in front of it within its frustum (`carve`: a view that sees through
    /// a floater empties it; a pass over the frustum's blocks per view), or `auto`: `band`
    /// until the multi-view check finds a rendering-oriented splat (it keeps under 50 %
    /// of the pixels of views 9-16: haze, floaters), then `carve`.
    #[arg(long, value_enum, default_value = "auto")]
    free_space: anygs2mesh::stream::FreeSpaceRule,
    /// What kind of splat the automatic settings (`--free-space auto`, the default
    /// `--min-weight` and `--voxel-size`) adapt to: `detect` it from the multi-view check, or take it as given:
    /// `surface` (mesh-to-splat disks; never adapt, the behaviour before they could) or
    /// `rendering` (a photometric fit; adapt from the first view).
    #[arg(long, value_enum, default_value = "detect")]
    splat: anygs2mesh::stream::SplatKind,
    /// When a new scene version arrives mid-stream (a live trainer): keep what was
    /// integrated, or reset the volume and mesh.
    #[arg(long, value_enum, default_value = "keep")]
    scene_update: SceneUpdateArg,
}

#[derive(Copy, Clone, ValueEnum)]
enum SceneUpdateArg {
    /// Keep the volume; later views of the new scene average in.
    Keep,
    /// Start a fresh volume and mesh for every new scene version.
    Reset,
}

#[derive(Args)]
struct MeshArgs {
    #[command(flatten)]
    scene: SceneArgs,
    #[command(flatten)]
    cameras: CameraArgs,
    #[command(flatten)]
    fusion: FusionArgs,
    #[command(flatten)]
    sinks: SinkArgs,
}

#[derive(Args)]
struct RenderArgs {
    #[command(flatten)]
    scene: SceneArgs,
    #[command(flatten)]
    cameras: CameraArgs,
    #[arg(long, value_enum, default_value = "plane")]
    gaussian_depth: GaussianDepthArg,
    /// Which camera to render (0-based).
    #[arg(long, default_value_t = 0)]
    view: usize,
    /// Where to render (`wgpu`: the GPU rasterizer, see `mesh --device`).
    #[arg(long, value_enum, default_value = "cpu")]
    device: ComputeDevice,
    /// Output folder.
    #[arg(short, long, default_value = "render")]
    out: PathBuf,
}

/// The longest wait or timeout a flag takes, seconds (a week: more is a typo).
const MAX_SECONDS: f64 = 7.0 * 24.0 * 3600.0;

/// A duration flag in seconds: finite, 0..=a week (a negative or NaN value panicked in
/// `Duration::from_secs_f64`).
fn parse_seconds(s: &str) -> std::result::Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|e| format!("'{s}': {e}"))?;
    if !(0.0..=MAX_SECONDS).contains(&v) {
        return Err(format!("{v} s: expected 0..={MAX_SECONDS} seconds"));
    }
    Ok(v)
}

/// A rate flag in views per second: finite, above 0, at most a million.
fn parse_rate(s: &str) -> std::result::Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|e| format!("'{s}': {e}"))?;
    if !(v > 0.0 && v <= 1e6) {
        return Err(format!("{v} views/s: expected a rate above 0 and at most 1000000"));
    }
    Ok(v)
}

fn parse_resolution(s: &str) -> Result<(u32, u32)> {
    parse_size("--resolution", s)
}

/// An image size `WxH` given to `flag`, each side 1..=16384 pixels.
fn parse_size(flag: &str, s: &str) -> Result<(u32, u32)> {
    let (w, h) = s.split_once(['x', 'X']).with_context(|| format!("{flag} '{s}': expected WxH, e.g. 640x480"))?;
    let num = |t: &str| t.trim().parse::<u32>().with_context(|| format!("{flag} '{s}': '{}' is not a whole number of pixels", t.trim()));
    let (w, h) = (num(w)?, num(h)?);
    if w == 0 || h == 0 || w > 16384 || h > 16384 {
        bail!("{flag} '{s}': sizes must be 1..=16384");
    }
    Ok((w, h))
}

fn load(args: &SceneArgs) -> Result<GaussianScene> {
    let opts = LoadOptions { invalid: if args.drop_invalid { InvalidPolicy::Drop } else { InvalidPolicy::Reject } };
    let t = Instant::now();
    let (scene, rep) = load_scene(&args.scene, opts)?;
    eprintln!(
        "loaded {} Gaussians (SH degree {}) from {} [{}] in {:.0} ms",
        scene.len(),
        scene.sh_degree,
        args.scene.display(),
        rep.format,
        t.elapsed().as_secs_f64() * 1e3
    );
    if rep.dropped_non_finite + rep.dropped_zero_quaternion > 0 {
        eprintln!("dropped {} Gaussians with non-finite values and {} with zero quaternions", rep.dropped_non_finite, rep.dropped_zero_quaternion);
    }
    Ok(scene)
}

/// The most orbit cameras `--orbit` generates (each is rendered and fused: more is a typo).
const MAX_ORBIT: usize = 100_000;

fn cameras(args: &CameraArgs, scene: &GaussianScene) -> Result<Vec<Camera>> {
    let res = args.resolution.as_deref().map(parse_resolution).transpose()?;
    let cams = match (&args.cameras, args.orbit) {
        (Some(path), None) => {
            let c = load_cameras(path)?;
            match res {
                Some((w, h)) => c.iter().map(|c| c.resized(w, h)).collect(),
                None => c,
            }
        }
        (None, Some(n)) => {
            if n == 0 {
                bail!("--orbit needs at least one camera");
            }
            if n > MAX_ORBIT {
                bail!("--orbit {n}: at most {MAX_ORBIT} cameras");
            }
            if !(args.fov >= 1.0 && args.fov <= 170.0) {
                bail!("--fov {}: the vertical field of view must be 1..=170 degrees", args.fov);
            }
            let (w, h) = res.unwrap_or((512, 512));
            let (lo, hi) = scene.robust_bounds(0.005);
            orbit_cameras(lo, hi, &OrbitSpec { count: n, width: w, height: h, fov_y_deg: args.fov, ..Default::default() })
        }
        (None, None) => bail!("give cameras with --cameras PATH or generate them with --orbit N"),
        (Some(_), Some(_)) => unreachable!("clap rejects both"),
    };
    Ok(cams)
}

/// Flag combinations that would silently do nothing are errors.
fn check_fusion_args(f: &FusionArgs) -> Result<()> {
    if matches!(f.gaussian_depth, GaussianDepthArg::Either) && !matches!(f.depth, DepthArg::Consistent) {
        bail!("--gaussian-depth either chooses between two depths by multi-view agreement: it needs --depth consistent");
    }
    Ok(())
}

fn session_config(f: &FusionArgs, scene: &GaussianScene, cams: &[Camera]) -> Result<SessionConfig> {
    check_fusion_args(f)?;
    let policy = bounds_policy(f);
    let render = render_settings(f.gaussian_depth);
    let mut cfg = SessionConfig::for_cameras(scene, cams, &policy, &render);
    apply_overrides(f, &mut cfg);
    Ok(cfg)
}

/// The region-of-interest policy of the command line.
fn bounds_policy(f: &FusionArgs) -> anygs2mesh::stream::BoundsPolicy {
    use anygs2mesh::stream::{Background, BoundsFrom};
    anygs2mesh::stream::BoundsPolicy {
        from: match f.bounds_from {
            BoundsFromArg::Auto => BoundsFrom::Auto,
            BoundsFromArg::Cameras => BoundsFrom::Cameras,
            BoundsFromArg::Gaussians => BoundsFrom::Gaussians,
        },
        given: f.bounds,
        background: match f.background {
            BackgroundArg::Keep => Background::Keep,
            BackgroundArg::Coarse => Background::Coarse,
            BackgroundArg::Drop => Background::Drop,
        },
    }
}

/// Applies the command-line fusion overrides to a configuration.
fn apply_overrides(f: &FusionArgs, cfg: &mut SessionConfig) {
    if let Some(v) = f.voxel_size {
        cfg.set_voxel_size(v);
    }
    if let Some(t) = f.truncation {
        cfg.set_truncation(t);
    }
    if let Some(d) = f.depth_max {
        cfg.tsdf.depth_max = d;
    }
    if let Some(w) = f.max_weight {
        cfg.tsdf.max_weight = w;
    }
    if let Some(w) = f.min_weight {
        cfg.min_weight = anygs2mesh::stream::MinWeight::Fixed(w);
    }
    if let Some(b) = f.max_blocks {
        cfg.tsdf.max_blocks = b;
    }
    if f.nearest_depth {
        cfg.tsdf.sampling = DepthSampling::Nearest;
    }
    cfg.free_space = f.free_space;
    cfg.splat = f.splat;
    cfg.scene_update = match f.scene_update {
        SceneUpdateArg::Keep => anygs2mesh::stream::SceneUpdate::Keep,
        SceneUpdateArg::Reset => anygs2mesh::stream::SceneUpdate::Reset,
    };
    let fuse = anygs2mesh::model::FuseRule {
        depth: f.model_fuse,
        min_confidence: f.min_confidence,
        check: f.model_check,
        agreement: f.model_agreement,
        reach: f.model_reach,
        weight: f.model_weight,
        rejected: f.model_rejected,
    };
    cfg.depth = depth_mode(f.depth, f.weights.as_deref(), model_device(f.device), f.ablation, fuse, f.kv_views);
    if let anygs2mesh::depth::DepthMode::Consistent(c) = &mut cfg.depth {
        c.unseen = f.consistency_unseen;
    }
    cfg.device = f.device;
    let r = render_settings(f.gaussian_depth);
    (cfg.render.depth, cfg.render.alt_depth) = (r.depth, r.alt_depth);
}

/// The render settings of `--gaussian-depth` (the rest default).
fn render_settings(g: GaussianDepthArg) -> anygs2mesh::render::RenderSettings {
    let (depth, alt_depth) = match g {
        GaussianDepthArg::Plane => (GaussianDepth::Plane, None),
        GaussianDepthArg::Center => (GaussianDepth::Center, None),
        GaussianDepthArg::Peak => (GaussianDepth::Peak, None),
        GaussianDepthArg::Either => (GaussianDepth::Plane, Some(GaussianDepth::Center)),
    };
    anygs2mesh::render::RenderSettings { depth, alt_depth, ..Default::default() }
}

/// Builds the sinks the flags ask for (`total`: views expected, when known).
fn make_sinks(a: &SinkArgs, total: Option<u64>) -> Result<Vec<Box<dyn Sink>>> {
    let mut sinks: Vec<Box<dyn Sink>> = vec![];
    if let Some(p) = &a.rrd {
        sinks.push(Box::new(RerunSink::new(&RerunTarget::File(p.clone()))?));
    }
    if let Some(url) = &a.connect {
        sinks.push(Box::new(RerunSink::new(&RerunTarget::Connect((!url.is_empty()).then(|| url.clone())))?));
    }
    if a.spawn {
        sinks.push(Box::new(RerunSink::new(&RerunTarget::Spawn)?));
    }
    if let Some(name) = &a.publish_mesh {
        sinks.push(Box::new(anygs2mesh::transport::ipc::MeshPublisher::new(name)?));
    }
    if let Some(p) = &a.mesh_log {
        sinks.push(Box::new(anygs2mesh::transport::mcap_io::MeshLog::create(p)?));
    }
    sinks.push(Box::new(Progress::new(a.report_json, total)));
    Ok(sinks)
}

/// Progress bar and optional JSON step reports.
struct Progress {
    bar: ProgressBar,
    json: bool,
    start: Instant,
    /// The session's verdict on the splat, announced once when it is reached.
    agreement: anygs2mesh::stream::Agreement,
    /// Whether the network ran on the previous view (its stop is announced once).
    network_ran: bool,
}

impl Progress {
    /// A bar when the number of views is known (`mesh`), else a spinner (live streams).
    fn new(json: bool, total: Option<u64>) -> Self {
        let bar = match total {
            Some(n) => {
                let b = ProgressBar::new(n);
                b.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} views {elapsed_precise} eta {eta} {msg}").unwrap());
                b
            }
            None => {
                let b = ProgressBar::new_spinner();
                b.set_style(ProgressStyle::with_template("{spinner} {pos} views {elapsed_precise} {msg}").unwrap());
                b
            }
        };
        Progress { bar, json, start: Instant::now(), agreement: Default::default(), network_ran: false }
    }
}

impl Sink for Progress {
    fn mesh_need(&self) -> MeshNeed {
        MeshNeed::Nothing
    }
    fn on_step(&mut self, s: &Step) -> anygs2mesh::Result<()> {
        self.bar.inc(1);
        self.bar.set_message(format!("{} blocks, {} triangles", s.report.blocks_total, s.report.mesh_triangles));
        if s.report.measured_agreement != self.agreement {
            use anygs2mesh::stream::Agreement;
            self.agreement = s.report.measured_agreement;
            let followed = s.report.agreement == s.report.measured_agreement;
            let what = match (s.report.measured_agreement, followed) {
                (Agreement::Low, true) => {
                    "kept under 50 % of the pixels: a rendering-oriented splat (the automatic settings now carve free space and mesh from weight 1.5)"
                }
                (Agreement::Low, false) => "kept under 50 % of the pixels: a rendering-oriented splat (--splat says otherwise and is followed)",
                (_, true) => "kept most pixels: a surface-like splat (the automatic settings stay as they are)",
                (_, false) => "kept most pixels: a surface-like splat (--splat says otherwise and is followed)",
            };
            // (`println` would print nothing where the bar is hidden: a log, a pipe.)
            let n = self.bar.position();
            self.bar.suspend(|| eprintln!("after {n} views: the multi-view check of views 9-16 {what}"));
        }
        if self.network_ran && !s.report.network_ran {
            let n = self.bar.position() - 1;
            self.bar.suspend(|| {
                eprintln!(
                    "after {n} views: the network stops (its rule fuses a surface-like splat's median depth): the rest cost what --depth consistent costs"
                )
            });
        }
        self.network_ran = s.report.network_ran;
        if self.json {
            println!("{}", serde_json::to_string(&s.report).unwrap_or_default());
        }
        Ok(())
    }
    fn finish(&mut self, _m: &anygs2mesh::fusion::Mesh, _u: Option<&anygs2mesh::stream::pipeline::MeshUpdate>) -> anygs2mesh::Result<()> {
        self.bar.finish_and_clear();
        let _ = self.start;
        Ok(())
    }
}

/// Runs a source through the pipeline into the sinks, writes the mesh and reports.
fn run_pipeline(
    source: impl FnOnce(crossbeam::channel::Sender<Input>, &AtomicBool) -> anygs2mesh::Result<()> + Send,
    config: PipelineConfig,
    sinks_args: &SinkArgs,
    total: Option<u64>,
) -> Result<anygs2mesh::fusion::Mesh> {
    // An unwritable output is found now, not after the whole run.
    for p in [Some(&sinks_args.out), sinks_args.rrd.as_ref(), sinks_args.record.as_ref(), sinks_args.mesh_log.as_ref()].into_iter().flatten() {
        check_writable(p)?;
    }
    let mut sinks = make_sinks(sinks_args, total)?;
    let mut config = config;
    config.delta_resend_after = Some(sinks_args.region_every);
    config.delta_topology = Some(sinks_args.region_topology);
    if let Some(p) = &sinks_args.record {
        config.record = Some(Recorder::create(p)?);
    }
    let stop = install_ctrlc();
    let t = Instant::now();
    let result = pipeline::run(source, config, &mut sinks, &stop);
    let (mesh, report) = match result {
        Ok(r) => r,
        Err(e) => bail!("{e}"),
    };
    drop(sinks);
    let n = report.views_integrated;
    print_rejections(&report.rejected);
    if n == 0 {
        // A run that integrated nothing fails and leaves an existing output untouched.
        bail!("{}", nothing_integrated(&report, &sinks_args.out));
    }
    write_mesh(&mesh, &sinks_args.out)?;
    let secs = t.elapsed().as_secs_f64();
    eprintln!(
        "{n} views in {secs:.2} s ({:.0} ms/view); mesh {} vertices, {} triangles -> {}",
        secs * 1e3 / n.max(1) as f64,
        mesh.positions.len(),
        mesh.triangles.len(),
        sinks_args.out.display()
    );
    if mesh.triangles.is_empty() {
        eprintln!("warning: the mesh is empty although {n} views were integrated; check that the cameras see the scene and --depth-max");
    }
    if let Some(p) = &sinks_args.rrd {
        eprintln!("Rerun recording: {} (open it with `rerun {}`, from PyPI rerun-sdk==0.36.3)", p.display(), p.display());
    }
    if let Some(e) = report.session_error {
        bail!("{e}\n(the {n} views before it were integrated and written to {})", sinks_args.out.display());
    }
    if let Some(e) = report.record_error {
        bail!("the session log failed: {e}\n(the session went on: all {n} views were integrated and written to {})", sinks_args.out.display());
    }
    if let Some(e) = report.source_error {
        bail!("the input stopped early: {e}\n(the {n} views before it were integrated and written to {})", sinks_args.out.display());
    }
    if stop.load(Ordering::SeqCst) {
        eprintln!("interrupted: the {n} views before the stop were integrated and written to {}", sinks_args.out.display());
        std::process::exit(130);
    }
    Ok(mesh)
}

/// Fails now when `path` cannot be written (its folder is created if missing, and a probe
/// file is created and removed there), so a long run does not end in an I/O error.
fn check_writable(path: &Path) -> Result<()> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create the folder {}", path.display(), dir.display()))?;
    if path.is_dir() {
        bail!("{}: is a folder, not a file", path.display());
    }
    let probe = dir.join(format!(".anygs2mesh-probe-{}", std::process::id()));
    std::fs::File::create(&probe).with_context(|| format!("{}: the folder {} is not writable", path.display(), dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// The first rejections, and how many more there were.
fn print_rejections(rejected: &[(u64, String)]) {
    const SHOWN: usize = 20;
    if rejected.is_empty() {
        return;
    }
    eprintln!("{} inputs rejected:", rejected.len());
    for (seq, r) in rejected.iter().take(SHOWN) {
        eprintln!("  {seq}: {r}");
    }
    if rejected.len() > SHOWN {
        eprintln!("  ... and {} more (every one is logged as a warning with RUST_LOG=warn)", rejected.len() - SHOWN);
    }
}

/// Why a run integrated no view, naming the real cause: the session's or the source's
/// error, or the most common rejection reason.
fn nothing_integrated(report: &pipeline::PipelineReport, out: &Path) -> String {
    let mut why = String::from("no view was integrated");
    if let Some(e) = &report.session_error {
        why += &format!(": {e}");
    } else if let Some(e) = &report.source_error {
        why += &format!(": the input stopped: {e}");
    } else if !report.rejected.is_empty() {
        let mut counts: std::collections::BTreeMap<&str, usize> = Default::default();
        for (_, r) in &report.rejected {
            *counts.entry(r.as_str()).or_default() += 1;
        }
        let (reason, k) = counts.iter().max_by_key(|(_, k)| **k).map(|(r, k)| (*r, *k)).unwrap_or(("", 0));
        why += &format!(": all {} inputs were rejected ({k} of them: {reason})", report.rejected.len());
    } else {
        why += ": the input held no views";
    }
    format!("{why}; {} was not written", out.display())
}

/// Opens the GPU for `--device wgpu` and says which adapter runs the work (the error
/// names the adapters found).
fn announce_device(d: ComputeDevice) -> Result<()> {
    if d == ComputeDevice::Wgpu {
        let ctx = anygs2mesh::gpu::GpuContext::shared()?;
        eprintln!("device: wgpu on {}", ctx.describe());
    }
    Ok(())
}

/// The network's device for `--device`.
fn model_device(d: ComputeDevice) -> anygs2mesh::model::ModelDevice {
    match d {
        ComputeDevice::Cpu => anygs2mesh::model::ModelDevice::Cpu,
        ComputeDevice::Wgpu => anygs2mesh::model::ModelDevice::Wgpu,
    }
}

/// The session's depth source for a `--depth` choice (`weights` defaults to the shipped ones).
fn depth_mode(
    depth: DepthArg,
    weights: Option<&Path>,
    device: anygs2mesh::model::ModelDevice,
    ablation: anygs2mesh::model::Ablation,
    fuse: anygs2mesh::model::FuseRule,
    kv_views: usize,
) -> anygs2mesh::depth::DepthMode {
    use anygs2mesh::depth::DepthMode;
    match depth {
        DepthArg::Median => DepthMode::Prior(DepthChoice::Median),
        DepthArg::Expected => DepthMode::Prior(DepthChoice::Expected),
        DepthArg::Consistent => DepthMode::Consistent(Default::default()),
        DepthArg::Photometric => DepthMode::Consistent(anygs2mesh::depth::ConsistencySpec { photometric: Some(Default::default()), ..Default::default() }),
        DepthArg::Model => DepthMode::Model(anygs2mesh::depth::ModelSpec {
            weights: weights.map(Path::to_path_buf),
            device: network_device(device),
            ablation,
            fuse,
            kv_views: (kv_views > 0).then_some(kv_views),
        }),
    }
}

/// The device the network runs on for `--device`: wgpu when this build has burn's wgpu
/// backend (the `gpu` feature, on by default), else the CPU, said once on stderr (rendering and fusion
/// still run on wgpu; the network gives the same depth on either).
fn network_device(asked: anygs2mesh::model::ModelDevice) -> anygs2mesh::model::ModelDevice {
    use anygs2mesh::model::ModelDevice;
    if asked == ModelDevice::Wgpu && !ModelDevice::Wgpu.compiled_in() {
        static NOTE: std::sync::Once = std::sync::Once::new();
        NOTE.call_once(|| {
            eprintln!("note: the network runs on the CPU: this build has no wgpu backend for it (a --no-default-features build: build with --features gpu)")
        });
        return ModelDevice::Cpu;
    }
    asked
}

/// A number in `[0, 1]`.
fn parse_unit(s: &str) -> std::result::Result<f32, String> {
    let v: f32 = s.parse().map_err(|_| format!("'{s}' is not a number"))?;
    if (0.0..=1.0).contains(&v) { Ok(v) } else { Err(format!("{v} is outside 0..=1")) }
}

fn streaming_config(f: &FusionArgs) -> Result<PipelineConfig> {
    check_fusion_args(f)?;
    let f = f.clone();
    let render = render_settings(f.gaussian_depth);
    let bounds = bounds_policy(&f);
    let device = f.device;
    announce_device(device)?;
    Ok(PipelineConfig { adjust: Box::new(move |c| apply_overrides(&f, c)), bounds, render, device, ..Default::default() })
}

fn print_eval(r: &anygs2mesh::eval::EvalReport, json_only: bool) -> Result<()> {
    if !json_only {
        eprintln!(
            "accuracy {:.5}  completeness {:.5}  chamfer {:.5}  precision {:.4}  recall {:.4}  F-score@{} {:.4}",
            r.accuracy, r.completeness, r.chamfer, r.precision, r.recall, r.threshold, r.fscore
        );
    }
    println!("{}", serde_json::to_string(r)?);
    Ok(())
}

fn write_sample(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let s = synth::sample_scene();
    let splats = s.splats(&synth::SplatParams::default());
    write_inria_ply(&splats, &dir.join("scene.ply"))?;
    write_mesh(&s.ground_truth(192), &dir.join("gt.obj"))?;
    let (lo, hi) = splats.robust_bounds(0.005);
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: 24, width: 320, height: 240, ..Default::default() });
    write_cameras_json(&cams, &dir.join("cameras.json"))?;
    eprintln!("wrote {} Gaussians, ground truth and 24 cameras to {}", splats.len(), dir.display());
    Ok(())
}

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("Error: {}", error_chain(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

/// The error and its causes, one per line (`Caused by: ...`), leaving out a cause whose
/// text the message before it already holds: the crate's errors print their source (an
/// I/O error after the path), and a repeated "No such file or directory" says nothing.
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = e.to_string();
    let mut last = out.clone();
    for cause in e.chain().skip(1) {
        let text = cause.to_string();
        if !last.contains(&text) {
            out.push_str("\nCaused by: ");
            out.push_str(&text);
        }
        last = text;
    }
    out
}

/// Parses the command line and runs the subcommand.
fn run() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .init();
    // Negative numbers are values, not flags (`--threshold -1` reaches its check and gets
    // a message about the value instead of "unexpected argument").
    let negative_ok = |c: clap::Command| c.mut_args(|a| if a.get_action().takes_values() { a.allow_negative_numbers(true) } else { a });
    let matches = Cli::command().mut_subcommands(negative_ok).get_matches();
    let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    match cli.command {
        Command::Mesh(a) => run_mesh(a)?,
        Command::Render(a) => run_render(a)?,
        Command::Eval(a) => cli::eval::run_eval(&a)?,
        Command::Sample { out } => write_sample(&out)?,
        Command::Demo { out, recording, depth, weights, device } => run_demo(out, recording, depth, weights, device)?,
        Command::Serve(a) => run_serve(a)?,
        Command::Replay(a) => run_replay(a)?,
        Command::Publish(a) => run_publish(a)?,
        Command::Weights(w) => weights_command(w)?,
        Command::Fit(a) => cli::fit::run_fit(&a)?,
        Command::PhotoScene(a) => cli::fit::run_photo_scene(&a)?,
        Command::Train(a) => run_train(a)?,
        Command::GenScene { seed, index, split, views, resolution, gaussians, out } => run_gen_scene(seed, index, split, views, resolution, gaussians, out)?,
        Command::Record(a) => run_record(a)?,
    }
    Ok(())
}

/// The `mesh` subcommand.
fn run_mesh(a: MeshArgs) -> Result<()> {
    let scene = load(&a.scene)?;
    let cams = cameras(&a.cameras, &scene)?;
    let cfg = session_config(&a.fusion, &scene, &cams)?;
    // Invalid settings are rejected before they are described.
    cfg.validate()?;
    eprintln!("{}", describe_settings(&cfg));
    let (render, device) = (cfg.render, cfg.device);
    announce_device(device)?;
    let pc = PipelineConfig { session: Some(cfg), render, device, ..Default::default() };
    let total = Some(cams.len() as u64);
    run_pipeline(anygs2mesh::stream::sources::render_views(scene, cams), pc, &a.sinks, total)?;
    Ok(())
}

/// The `render` subcommand.
fn run_render(a: RenderArgs) -> Result<()> {
    let scene = load(&a.scene)?;
    let cams = cameras(&a.cameras, &scene)?;
    let cam = cams.get(a.view).with_context(|| format!("--view {} but there are {} cameras", a.view, cams.len()))?;
    let settings = render_settings(a.gaussian_depth);
    announce_device(a.device)?;
    let mut renderer = anygs2mesh::gpu::SceneRenderer::new(a.device)?;
    renderer.set_scene(std::sync::Arc::new(scene));
    let t = Instant::now();
    let out = renderer.render(cam, &settings)?.context("no scene to render")?;
    eprintln!(
        "rendered view {} '{}' {}x{} in {:.1} ms ({} visible Gaussians, {} tile intersections)",
        a.view,
        cam.name,
        cam.width,
        cam.height,
        t.elapsed().as_secs_f64() * 1e3,
        out.visible,
        out.intersections
    );
    write_render_outputs(&out, &a.out)?;
    eprintln!("wrote rgb.png, depth_median.npy, depth_expected.npy, normal.npy, alpha.npy, mask.npy to {}", a.out.display());
    Ok(())
}

/// The `demo` subcommand.
fn run_demo(out: PathBuf, recording: PathBuf, depth: DepthArg, weights: Option<PathBuf>, device: ComputeDevice) -> Result<()> {
    if !recording.is_file() {
        bail!("{} not found: run the demo from the repository root (or pass --recording)", recording.display());
    }
    std::fs::create_dir_all(&out)?;
    announce_device(device)?;
    let sinks = SinkArgs {
        out: out.join("mesh.ply"),
        rrd: Some(out.join("demo.rrd")),
        connect: None,
        spawn: false,
        publish_mesh: None,
        mesh_log: None,
        region_every: anygs2mesh::fusion::regions::DEFAULT_RESEND_AFTER,
        region_topology: anygs2mesh::fusion::regions::DEFAULT_TOPOLOGY,
        record: None,
        report_json: false,
    };
    // The region of interest from all the recording's cameras (as `mesh` chooses it: the
    // object they look at, not the room around it) with `mesh`'s voxel rule, and nothing
    // integrated outside the region (which keeps the per-view meshes in the .rrd small).
    let bounds = anygs2mesh::stream::BoundsPolicy { from: anygs2mesh::stream::BoundsFrom::Auto, given: None, background: anygs2mesh::stream::Background::Drop };
    let adjust = move |c: &mut SessionConfig| {
        c.depth = depth_mode(depth, weights.as_deref(), model_device(device), Default::default(), Default::default(), KV_VIEWS);
        c.device = device;
    };
    let session = anygs2mesh::stream::sources::recording_config(&recording, &bounds, &Default::default()).map(|mut c| {
        adjust(&mut c);
        c
    });
    let pc = PipelineConfig { session, bounds, adjust: Box::new(adjust), device, ..Default::default() };
    let mesh = run_pipeline(anygs2mesh::stream::sources::replay_file(recording.clone()), pc, &sinks, None)?;
    if recording == Path::new(SAMPLE_RECORDING) {
        // The shipped recording is a fitted 3DGS of the sample object in a textured room
        // (`photo-scene --mesh sample`): the object scored alone, as `eval --crop-to-gt 0.05`.
        let gt = synth::photo_sample_ground_truth();
        let (lo, hi) = anygs2mesh::eval::padded_bounds(&gt, 0.05);
        let object = anygs2mesh::eval::crop_to_box(&mesh, lo, hi);
        eprintln!("the sample object (the mesh cropped to its box + 5 %, object units: longest side 1) against its ground truth:");
        let r = evaluate(&object, &gt, &EvalSettings { threshold: 0.01, ..Default::default() });
        print_eval(&r, false)?;
    } else {
        eprintln!("{}: not the shipped recording, so no ground truth to score the mesh against", recording.display());
    }
    eprintln!("mesh: {}; view the reconstruction view by view with `rerun {}`", out.join("mesh.ply").display(), out.join("demo.rrd").display());
    Ok(())
}

/// The `serve` subcommand.
fn run_serve(a: ServeArgs) -> Result<()> {
    let name = a.service.clone();
    let opts = ServeOptions { idle_timeout: a.idle_timeout.map(std::time::Duration::from_secs_f64) };
    // The mesh goes out on the service's own base name unless another is given.
    let mut sinks = a.sinks.clone();
    if sinks.publish_mesh.is_none() && !a.no_publish_mesh {
        sinks.publish_mesh = Some(name.clone());
    }
    let processed = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let mut pc = streaming_config(&a.fusion)?;
    pc.processed = Some(processed.clone());
    pc.region_views = a.live.region_views as usize;
    run_pipeline(move |tx, stop| serve(&name, tx, stop, opts, Some(processed)), pc, &sinks, None)?;
    Ok(())
}

/// The `replay` subcommand.
fn run_replay(a: ReplayArgs) -> Result<()> {
    let mut pc = streaming_config(&a.fusion)?;
    pc.region_views = a.live.region_views as usize;
    if matches!(a.fusion.bounds_from, BoundsFromArg::Cameras) && a.fusion.bounds.is_none() {
        match anygs2mesh::stream::sources::recording_config(&a.recording, &pc.bounds, &pc.render) {
            Some(mut c) => {
                apply_overrides(&a.fusion, &mut c);
                pc.session = Some(c);
            }
            None => eprintln!("--bounds-from cameras: {} holds no scene and camera to choose from: the first view decides", a.recording.display()),
        }
    }
    run_pipeline(anygs2mesh::stream::sources::replay_file(a.recording.clone()), pc, &a.sinks, None)?;
    Ok(())
}

/// The `publish` subcommand.
fn run_publish(a: PublishArgs) -> Result<()> {
    // The input is read and checked before waiting for a subscriber: a wrong path is
    // reported at once, not after the wait.
    let rendered = match &a.from {
        Some(rec) => {
            let mut magic = [0u8; 8];
            std::io::Read::read_exact(&mut std::fs::File::open(rec).map_err(|e| anygs2mesh::Error::io(rec, e))?, &mut magic)
                .map_err(|e| anygs2mesh::Error::io(rec, e))?;
            if &magic != anygs2mesh::transport::mcap_read::MAGIC {
                bail!("{}: not an MCAP file (it does not start with the MCAP magic)", rec.display());
            }
            None
        }
        None => {
            let Some(path) = a.scene.clone() else { bail!("give a scene file or --from REC.mcap") };
            let scene = load(&SceneArgs { scene: path, drop_invalid: a.drop_invalid })?;
            let cams = cameras(&a.cameras, &scene)?;
            Some((scene, cams))
        }
    };
    let p = TrainerPublisher::new(&a.service)?;
    if !p.waiting_for_subscriber(std::time::Duration::from_secs_f64(a.wait)) {
        bail!("no subscriber on '{}/views' after {} s: start `anygs2mesh serve --service {}` first", a.service, a.wait, a.service);
    }
    let period = a.rate.map(|r| std::time::Duration::from_secs_f64(1.0 / r));
    let pace = |t: Instant| {
        if let Some(d) = period {
            std::thread::sleep(d.saturating_sub(t.elapsed()));
        }
    };
    let mut views = 0;
    if let Some(rec) = &a.from {
        let mut err = None;
        replay(rec, |i| {
            let t = Instant::now();
            let r = match &i {
                Input::Scene { scene, sequence } => p.publish_scene(scene, *sequence),
                Input::View(v) => {
                    views += 1;
                    p.publish_view(v)
                }
                Input::Rejected { sequence, reason } => {
                    eprintln!("skipping {sequence}: {reason}");
                    Ok(())
                }
            };
            pace(t);
            r.map_err(|e| err = Some(e)).is_ok()
        })?;
        if let Some(e) = err {
            return Err(e.into());
        }
    } else if let Some((scene, cams)) = rendered {
        p.publish_scene(&scene, 0)?;
        let settings = anygs2mesh::render::RenderSettings::default();
        for (i, camera) in cams.into_iter().enumerate() {
            let t = Instant::now();
            let priors = a.with_priors.then(|| render(&scene, &camera, &settings));
            p.publish_view(&ViewFrame { sequence: i as u64, camera, priors })?;
            views += 1;
            pace(t);
        }
    }
    let acked = p.end(std::time::Duration::from_secs(60))?;
    eprintln!("published {views} views on '{}'{}", a.service, if acked { "" } else { " (no subscriber acknowledged the end)" });
    Ok(())
}

/// The `train` subcommand.
fn run_train(a: TrainArgs) -> Result<()> {
    let mut cfg = anygs2mesh::train::TrainConfig::new(preset(&a.config)?);
    cfg.steps = a.steps;
    cfg.warmup = a.warmup;
    cfg.lr = a.lr;
    cfg.seed = a.seed;
    cfg.checkpoint_every = a.checkpoint_every.max(1);
    cfg.init = a.init;
    cfg.meshes = a.mesh;
    cfg.scope = a.scope;
    cfg.keep_target = a.keep_target;
    cfg.confidence_target = a.confidence_target;
    cfg.object_keep_tolerance = a.keep_tolerance;
    cfg.trunk = a.trunk;
    cfg.ablation = a.ablation;
    cfg.model.trained_without = a.ablation;
    cfg.model.shdr.cues = a.cues;
    if let Some(c) = &a.crop {
        let (w, h) = parse_size("--crop", c)?;
        cfg.crop = Some((w as usize, h as usize));
    }
    for d in &a.scenes {
        if d.join("scene.ply").is_file() {
            cfg.scenes.push(d.clone());
        } else {
            let found = anygs2mesh::train::fitted::find_scenes(d)?;
            if found.is_empty() {
                bail!("--scenes {}: neither a fitted scene folder (scene.ply, cameras.json, depth/) nor a folder of them", d.display());
            }
            cfg.scenes.extend(found);
        }
    }
    if let Some(v) = &a.views {
        cfg.views = parse_count_range(v, "--views", 2)?;
    } else if !cfg.scenes.is_empty() {
        cfg.views = (8, 8);
    }
    let stop = install_ctrlc();
    let s = anygs2mesh::train::train(&cfg, &a.out, a.rrd.as_deref(), true, &stop)?;
    println!("ran {} steps; last {:?}; weights {}", s.steps_run, s.last, s.weights.display());
    Ok(())
}

/// The `gen-scene` subcommand.
/// The most Gaussians `gen-scene` splats onto a shape (about 2.5 GB of scene).
const MAX_GEN_GAUSSIANS: usize = 10_000_000;

fn run_gen_scene(seed: u64, index: u64, split: SplitArg, views: usize, resolution: String, gaussians: usize, out: PathBuf) -> Result<()> {
    use anygs2mesh::train::data;
    let split = match split {
        SplitArg::Train => data::Split::Train,
        SplitArg::Eval => data::Split::Eval,
    };
    let (w, h) = parse_resolution(&resolution)?;
    if !(1..=MAX_GEN_GAUSSIANS).contains(&gaussians) {
        bail!("--gaussians {gaussians}: expected 1..={MAX_GEN_GAUSSIANS}");
    }
    if !(1..=MAX_ORBIT).contains(&views) {
        bail!("--views {views}: expected 1..={MAX_ORBIT} orbit cameras");
    }
    let cfg = data::DataConfig { gaussians: (gaussians, gaussians), ..Default::default() };
    let mut rng = data::sample_rng(split, seed, index);
    let mesh = data::random_mesh(&mut rng, &cfg.meshes);
    let scene = data::splat_mesh(&mesh, gaussians, &mut rng);
    let (lo, hi) = mesh.bounds();
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: views, width: w, height: h, fov_y_deg: 50.0, margin: 1.05 });
    std::fs::create_dir_all(&out)?;
    write_inria_ply(&scene, &out.join("scene.ply"))?;
    write_cameras_json(&cams, &out.join("cameras.json"))?;
    write_mesh(&mesh, &out.join("gt.obj"))?;
    println!("wrote {} Gaussians, ground truth and {} cameras to {}", scene.len(), cams.len(), out.display());
    Ok(())
}

/// The `record` subcommand.
fn run_record(a: RecordArgs) -> Result<()> {
    let scene = load(&a.scene)?;
    let cams = cameras(&a.cameras, &scene)?;
    // Written under a temporary name and renamed when complete (a special file such
    // as a pipe is written in place).
    let staging = anygs2mesh::error::staging_path(&a.out);
    let target = staging.clone().unwrap_or_else(|| a.out.clone());
    let write = || -> Result<()> {
        let mut r = Recorder::create(&target)?;
        r.write_scene(&scene, 0, 0)?;
        let settings = anygs2mesh::render::RenderSettings::default();
        for (i, camera) in cams.into_iter().enumerate() {
            let priors = (!a.no_priors).then(|| render(&scene, &camera, &settings));
            // 100 ms apart on the log timeline.
            r.write_view(&ViewFrame { sequence: i as u64, camera, priors }, (i as u64 + 1) * 100_000_000)?;
        }
        r.finish()?;
        Ok(())
    };
    let res = write().and_then(|_| match &staging {
        Some(tmp) => std::fs::rename(tmp, &a.out).with_context(|| format!("renaming {} to {}", tmp.display(), a.out.display())),
        None => Ok(()),
    });
    if let Err(e) = res {
        if let Some(tmp) = &staging {
            let _ = std::fs::remove_file(tmp);
        }
        return Err(e);
    }
    let size = std::fs::metadata(&a.out).map(|m| m.len()).unwrap_or(0);
    eprintln!("wrote {} ({:.2} MB)", a.out.display(), size as f64 / 1e6);
    Ok(())
}

fn preset(name: &str) -> Result<anygs2mesh::model::ModelConfig> {
    anygs2mesh::model::ModelConfig::preset(name).ok_or_else(|| anyhow::anyhow!("unknown --config '{name}' (presets: tiny, paper)"))
}

fn weights_command(w: WeightsCommand) -> Result<()> {
    use anygs2mesh::model::{Network, weights};
    use burn::module::Module;
    let dev = burn::prelude::Device::flex();
    match w {
        WeightsCommand::Init { config, seed, out } => {
            dev.seed(seed);
            let net = Network::new(preset(&config)?, dev)?;
            net.materialise();
            weights::save(&net, &out)?;
            println!("{}: {} parameters ({} preset)", out.display(), net.net.num_params(), config);
        }
        WeightsCommand::Import { checkpoint, kind, config, base, out } => {
            let mut net = match base {
                Some(b) => weights::load(&b, dev)?,
                None => Network::new(preset(&config)?, dev)?,
            };
            let r = weights::import(&mut net, &checkpoint, kind)?;
            println!(
                "{}: applied {} tensors; {} checkpoint tensors unused (e.g. {:?}); {} parameters keep their init (e.g. {:?})",
                checkpoint.display(),
                r.applied,
                r.unused.len(),
                r.unused.iter().take(3).collect::<Vec<_>>(),
                r.not_in_checkpoint.len(),
                r.not_in_checkpoint.iter().take(3).collect::<Vec<_>>()
            );
            weights::save(&net, &out)?;
            println!("wrote {}", out.display());
        }
        WeightsCommand::Info { weights: path } => {
            let (c, net) = match &path {
                Some(p) => (weights::read_config(p)?, weights::load(p, dev)?),
                None => (weights::shipped_config()?, weights::load_shipped(dev)?),
            };
            println!("{}", serde_json::to_string_pretty(&c)?);
            println!(
                "parameters: {}\ncausal layers: {}\nKV cache: {} bytes per token, {} bytes per 640x480 view, {} per 1600x1200 view",
                net.net.num_params(),
                c.causal_layers(),
                c.kv_bytes_per_token(),
                c.kv_bytes_per_token() * c.tokens_per_view(640, 480) as u64,
                c.kv_bytes_per_token() * c.tokens_per_view(1600, 1200) as u64
            );
        }
    }
    Ok(())
}
