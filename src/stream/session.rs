//! The `Reconstructor` session: owns the scene, the TSDF and the per-block meshes, and
//! integrates one view at a time. Every source (internal renderer, replay, live stream)
//! goes through [`Reconstructor::push_view`].

use super::agreement::{Agreement, AgreementMeter, FreeSpaceRule, SplatKind};
use super::resolution::PendingVoxel;
use super::roi::{Background, BoundsFrom, BoundsPolicy, RegionOfInterest, RoiSource};
use crate::camera::Camera;
use crate::depth::DepthMode;
use crate::error::{Error, Result};
use crate::fusion::{GridSpace, IncrementalMesher, Mesh, MeshSettings, Tsdf, TsdfConfig};
use crate::render::{RenderOutput, RenderSettings};
use crate::scene::GaussianScene;
use glam::Vec3;
use serde::Serialize;
use std::time::Instant;

/// The minimum voxel weight for a cube to be meshed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MinWeight {
    /// A fixed threshold.
    Fixed(f32),
    /// Grows with the evidence: `clamp(floor(views / 8), 1, 3)`. Few views keep every
    /// observed surface; many views drop thinly observed voxels (the inside of open
    /// shells seen through holes, single-view noise) as Open3D's default weight 3 does.
    /// On a rendering-oriented splat ([`Agreement::Low`]: the multi-view check keeps under
    /// 50 % of the pixels) at most 1.5, two fused observations: the check has dropped
    /// the single-view noise already and much of the true surface with it, so 3 would
    /// leave holes. When the threshold changes, the whole volume is re-meshed once.
    Auto,
}

impl MinWeight {
    /// The threshold after `views` integrated views under the session's `agreement`, for
    /// voxel weights capped at `max_weight` (an automatic threshold never exceeds the cap).
    pub fn after(self, views: u64, max_weight: f32, agreement: Agreement) -> f32 {
        match self {
            MinWeight::Fixed(w) => w,
            MinWeight::Auto => {
                let cap = if agreement == Agreement::Low { LOW_AGREEMENT_MIN_WEIGHT } else { 3.0 };
                ((views / 8) as f32).clamp(1.0, cap).min(max_weight)
            }
        }
    }

    /// The highest threshold [`MinWeight::after`] can give, for voxel weights capped at
    /// `max_weight` ([`crate::fusion::TsdfConfig::mesh_weight_bound`]).
    pub fn bound(self, max_weight: f32) -> f32 {
        match self {
            MinWeight::Fixed(w) => w,
            MinWeight::Auto => 3f32.min(max_weight),
        }
    }

    /// Checks a fixed threshold against the voxel weight cap `max_weight`: finite, above
    /// 0 (a voxel never observed has weight 0) and reachable (at most the cap).
    pub fn validate(self, max_weight: f32) -> Result<()> {
        match self {
            MinWeight::Fixed(w) if !(w.is_finite() && w > 0.0) => Err(Error::Config(format!("--min-weight {w}: must be a finite weight > 0 (views)"))),
            MinWeight::Fixed(w) if w > max_weight => {
                Err(Error::Config(format!("--min-weight {w}: above the voxel weight cap --max-weight {max_weight}, no voxel could be meshed")))
            }
            _ => Ok(()),
        }
    }
}

/// [`MinWeight::Auto`]'s highest threshold on a rendering-oriented splat.
pub const LOW_AGREEMENT_MIN_WEIGHT: f32 = 1.5;

/// What a session does with the volume when a new scene version arrives mid-stream
/// (a live trainer publishing refined Gaussians).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SceneUpdate {
    /// Keep everything integrated; later views are rendered from the new scene and
    /// averaged in (the TSDF's running mean): old evidence fades only as new views add up.
    #[default]
    Keep,
    /// Start a fresh volume and mesh (same settings): the mesh shows only views of the
    /// newest scene, so a trainer that ends with a sweep of views gets exactly the mesh
    /// of its final scene.
    Reset,
}

/// Everything that configures a session.
#[derive(Debug, Clone)]
pub struct SessionConfig {
    pub tsdf: TsdfConfig,
    /// Marching-cubes settings; `mesh.min_weight` is managed by `min_weight`.
    pub mesh: MeshSettings,
    pub min_weight: MinWeight,
    pub render: RenderSettings,
    pub depth: DepthMode,
    pub scene_update: SceneUpdate,
    /// Where full resolution goes, and what the grid does outside it (`tsdf.space` is
    /// derived from these).
    pub roi: RegionOfInterest,
    pub background: Background,
    /// Whether the region may grow as views arrive (live sessions whose region came from
    /// their first view).
    pub region_growth: RegionGrowth,
    /// Where priors are rendered and views integrated (`--device`); the network's device
    /// is part of [`DepthMode::Model`].
    pub device: crate::gpu::ComputeDevice,
    /// Whether a view also carves the existing voxels in front of what it sees (`Auto`:
    /// once the splat is found rendering-oriented).
    pub free_space: FreeSpaceRule,
    /// Whether the splat's kind, which the automatic settings follow, is measured or given.
    pub splat: SplatKind,
    /// The coarser voxel (scene units) the volume moves to once the splat is found
    /// rendering-oriented ([`super::resolution`]); `None`: `tsdf.voxel_size` stays. Set for
    /// a region from the cameras whose views resolve less than `tsdf.voxel_size`
    /// ([`SessionConfig::plan_rendering_voxel`]); an explicit voxel
    /// ([`SessionConfig::set_voxel_size`]) clears it.
    pub rendering_voxel: Option<f32>,
}

/// Whether a session's region of interest follows the views.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub enum RegionGrowth {
    /// The region is fixed (given, or derived from every camera up front).
    #[default]
    Fixed,
    /// The region grows, about its centre and at the same voxel size, when the surfaces
    /// the views see near their image centres ([`RegionOfInterest::from_view`]) reach
    /// more than [`GROWTH_TRIGGER`] times its half side, up to [`MAX_GROWTH`] times the
    /// first half side and within the block budget. Growing resamples the coarse
    /// background that becomes full resolution ([`Tsdf::regrid`]); nothing integrated is
    /// dropped and resolution inside never drops.
    FromViews,
}

/// A region grows when the views need more than this times its half side.
pub const GROWTH_TRIGGER: f32 = 1.1;
/// Headroom of a grown region over what the views need.
const GROWTH_HEADROOM: f32 = 1.05;
/// A region grows to at most this times its first half side (memory grows with its cube).
pub const MAX_GROWTH: f32 = 8.0;

impl SessionConfig {
    /// Checks the fusion settings (the TSDF's and the mesh's weight threshold) as
    /// [`Reconstructor::new`] does, so a caller can reject a configuration before it
    /// describes or uses it; the error names the flag and the value.
    pub fn validate(&self) -> Result<()> {
        if let Some(v) = self.rendering_voxel
            && !(v.is_finite() && v > 0.0)
        {
            return Err(Error::Config(format!("the voxel for a rendering-oriented splat must be positive and finite, got {v}")));
        }
        self.tsdf.validate()?;
        self.min_weight.validate(self.tsdf.max_weight)
    }

    /// Defaults for a batch of known cameras: [`SessionConfig::for_cameras`] with the
    /// default policy (the region where they look, a contracted background) and the
    /// default render settings.
    pub fn for_scene(scene: &GaussianScene, cameras: &[Camera]) -> Self {
        Self::for_cameras(scene, cameras, &BoundsPolicy::default(), &RenderSettings::default())
    }

    /// Settings for a batch of known cameras under `policy`: the region of interest
    /// ([`RegionOfInterest::choose`]) and [`SessionConfig::for_region`]'s settings for it;
    /// a region that came from the cameras is meshed no finer than [`VOXEL_PER_PIXEL`] of
    /// their pixel footprint at its centre once the splat is found rendering-oriented
    /// ([`SessionConfig::plan_rendering_voxel`]), as a live stream's region from its first
    /// views is. `render` is what the region's low-resolution renders use.
    pub fn for_cameras(scene: &GaussianScene, cameras: &[Camera], policy: &BoundsPolicy, render: &RenderSettings) -> Self {
        let roi = RegionOfInterest::choose(scene, cameras, policy, render);
        let from_cameras = matches!(roi.source, RoiSource::Cameras { .. });
        let mut c = Self::for_region(roi, policy.background, Some(scene), cameras);
        if from_cameras {
            c.plan_rendering_voxel(cameras);
        }
        c
    }

    /// Settings for region `roi`: voxel = its extent / 512, truncation 4 voxels, the
    /// grid space of `background`; depths reach as far as the background is kept
    /// (unbounded when contracted; the farthest camera-to-box distance otherwise, the
    /// box being the region with `Drop`, the region and the Gaussians' bounds with `Keep`).
    pub fn for_region(roi: RegionOfInterest, background: Background, scene: Option<&GaussianScene>, cameras: &[Camera]) -> Self {
        let extent = roi.extent().max(1e-6);
        let (mut lo, mut hi) = (roi.lo, roi.hi);
        if let (Background::Keep, Some(s)) = (background, scene) {
            let (a, b) = s.robust_bounds(0.01);
            (lo, hi) = (lo.min(a), hi.max(b));
        }
        let (centre, radius) = ((lo + hi) * 0.5, (hi - lo).length() * 0.5);
        let far = cameras.iter().map(|c| (c.centre() - centre).length() + radius).fold(0f32, f32::max);
        let far = match background {
            Background::Coarse => f32::INFINITY,
            _ if far > 0.0 => far * 1.05,
            _ => 100.0 * extent,
        };
        let mut tsdf = TsdfConfig::for_extent(extent, far);
        tsdf.space = roi.grid_space(background);
        SessionConfig {
            mesh: MeshSettings::for_truncation(tsdf.truncation),
            min_weight: MinWeight::Auto,
            tsdf,
            render: RenderSettings::default(),
            depth: DepthMode::default(),
            scene_update: SceneUpdate::default(),
            device: Default::default(),
            roi,
            background,
            region_growth: RegionGrowth::Fixed,
            free_space: Default::default(),
            splat: Default::default(),
            rendering_voxel: None,
        }
    }

    /// Settings for a live stream from its first view alone (`region_views` 1, or first
    /// views whose axes do not converge: [`SessionConfig::for_live_views`]): the region given or from the Gaussians when `policy` says so, else
    /// from that view's priors ([`RegionOfInterest::from_view`]), else the Gaussians,
    /// else the view's depth range. A region from the first view or its depth range
    /// grows with later views ([`RegionGrowth::FromViews`]); nothing integrated is
    /// discarded.
    pub fn for_first_view(scene: Option<&GaussianScene>, camera: &Camera, priors: Option<&RenderOutput>, policy: &BoundsPolicy) -> Self {
        let from_view = || priors.and_then(|p| RegionOfInterest::from_view(camera, &p.depth_median, &p.mask));
        let roi = match (policy.given, policy.from, scene) {
            (Some((lo, hi)), _, _) => Some(RegionOfInterest { lo, hi, source: super::roi::RoiSource::Given }),
            (None, BoundsFrom::Gaussians, Some(s)) => Some(RegionOfInterest::from_gaussians(s, "--bounds-from gaussians")),
            _ => from_view(),
        };
        let roi = roi.or_else(|| scene.map(|s| RegionOfInterest::from_gaussians(s, "the first view sees no surface near its image centre")));
        let roi = roi.unwrap_or_else(|| {
            let far = priors.map_or(0.0, |p| p.depth_median.iter().copied().filter(|d| d.is_finite()).fold(0f32, f32::max)).max(1e-3);
            let c = camera.to_world(Vec3::new(0.0, 0.0, 0.5 * far));
            RegionOfInterest { lo: c - Vec3::splat(0.5 * far), hi: c + Vec3::splat(0.5 * far), source: super::roi::RoiSource::DepthRange }
        });
        let grows = matches!(roi.source, super::roi::RoiSource::FirstView { .. } | super::roi::RoiSource::DepthRange);
        let mut c = Self::for_region(roi, policy.background, scene, std::slice::from_ref(camera));
        if grows {
            c.region_growth = RegionGrowth::FromViews;
        }
        if policy.background == Background::Drop {
            // Later cameras may stand farther away than the first (and the region may
            // grow): the crop box bounds what is integrated, not a depth limit from the
            // first camera.
            c.tsdf.depth_max = f32::INFINITY;
        }
        c
    }
}

/// A region from the cameras, on a rendering-oriented splat, has a voxel of at least this
/// many of their pixel footprints at its centre ([`SessionConfig::plan_rendering_voxel`]):
/// a batch's region ([`SessionConfig::for_cameras`]) and a live stream's from its first
/// views ([`SessionConfig::for_live_views`]).
pub const VOXEL_PER_PIXEL: f32 = 0.5;

/// The median over `cameras` of the size one pixel covers at `point` (its depth over the
/// focal length, scene units); `None` when no camera has it in front.
pub fn pixel_footprint(cameras: &[Camera], point: Vec3) -> Option<f32> {
    let mut f: Vec<f32> = cameras
        .iter()
        .filter_map(|c| {
            let z = c.to_camera(point).z;
            (z > 0.0 && c.fx > 0.0 && c.fy > 0.0).then(|| z / c.fx.max(c.fy))
        })
        .filter(|f| f.is_finite())
        .collect();
    if f.is_empty() {
        return None;
    }
    let k = f.len() / 2;
    Some(*f.select_nth_unstable_by(k, f32::total_cmp).1)
}

impl SessionConfig {
    /// Settings for a live stream, made from its first views (held until
    /// [`crate::stream::pipeline::PipelineConfig::region_views`] have arrived): with no
    /// region given and none asked of the Gaussians, the region is where these views'
    /// optical axes converge, sized by what they see there ([`RegionOfInterest::from_views`],
    /// as a batch of known cameras chooses it: the object, not the room behind it), and it
    /// stays fixed as in a batch run, meshed on a rendering-oriented splat no finer than
    /// the views resolve ([`SessionConfig::plan_rendering_voxel`]). When they do not converge (one view, a room scanned
    /// from inside, cameras too close together) it is [`SessionConfig::for_first_view`] of
    /// the first. Each view is its camera and its priors, if it has them.
    pub fn for_live_views(scene: Option<&GaussianScene>, views: &[(&Camera, Option<&RenderOutput>)], policy: &BoundsPolicy) -> Option<Self> {
        let (first, first_priors) = *views.first()?;
        let asks_views = policy.given.is_none() && !(policy.from == BoundsFrom::Gaussians && scene.is_some());
        let with_priors: Vec<(&Camera, &[f32], &[bool])> =
            views.iter().filter_map(|(c, p)| p.map(|p| (*c, p.depth_median.as_slice(), p.mask.as_slice()))).collect();
        if asks_views && with_priors.len() >= 2 {
            match RegionOfInterest::from_views(&with_priors) {
                Ok(roi) => {
                    let cameras: Vec<Camera> = views.iter().map(|(c, _)| (*c).clone()).collect();
                    let mut c = Self::for_region(roi, policy.background, scene, &cameras);
                    c.plan_rendering_voxel(&cameras);
                    if policy.background == Background::Drop {
                        // Later cameras may stand farther away: the crop box bounds what is
                        // integrated, not a depth limit from the first cameras.
                        c.tsdf.depth_max = f32::INFINITY;
                    }
                    return Some(c);
                }
                Err(why) => tracing::info!("the region of interest comes from the first view: {why}"),
            }
        }
        Some(Self::for_first_view(scene, first, first_priors, policy))
    }

    /// Plans [`SessionConfig::rendering_voxel`]: [`VOXEL_PER_PIXEL`] of `cameras`' pixel
    /// footprint at the region's centre ([`pixel_footprint`]) when that is coarser than
    /// the voxel. On a rendering-oriented splat a voxel finer than the views resolve turns
    /// fitting noise and floaters into surface; on a surface splat it pays (measured on
    /// the training fitted scenes and the mesh-to-splat bunny: README, Results,
    /// the nineteenth session's "the voxel follows the splat"), so the session takes it only on that verdict ([`super::resolution`]).
    /// A voxel already coarser, or no camera facing the centre, plans nothing.
    pub fn plan_rendering_voxel(&mut self, cameras: &[Camera]) {
        self.rendering_voxel = pixel_footprint(cameras, self.roi.centre()).map(|f| VOXEL_PER_PIXEL * f).filter(|&v| v > self.tsdf.voxel_size);
    }

    /// Sets the voxel size (scene units) and with it the default truncation (4 voxels) and
    /// the false-surface jump rule (1.5 truncations), as [`TsdfConfig::for_extent`] and
    /// [`MeshSettings::for_truncation`] derive them. The voxel is final: no
    /// [`SessionConfig::rendering_voxel`] is left.
    pub fn set_voxel_size(&mut self, voxel: f32) {
        self.rendering_voxel = None;
        self.tsdf.voxel_size = voxel;
        self.set_truncation(4.0 * voxel);
    }

    /// Sets the truncation distance (scene units) and the jump rule that follows it.
    pub fn set_truncation(&mut self, truncation: f32) {
        self.tsdf.truncation = truncation;
        self.mesh.max_crossing_jump = MeshSettings::for_truncation(truncation).max_crossing_jump;
    }

    /// Scales voxel size, truncation and jump rule together (a coarser or finer volume
    /// with the same shape of signed-distance band).
    pub fn scale_voxel(&mut self, factor: f32) {
        self.rendering_voxel = self.rendering_voxel.map(|v| v * factor);
        self.tsdf.voxel_size *= factor;
        self.set_truncation(self.tsdf.truncation * factor);
    }
}

/// A view as it arrives: a camera, and optionally priors that the source already has
/// (a trainer's renders); missing priors are rendered from the scene.
#[derive(Debug, Clone)]
pub struct ViewFrame {
    /// Sequence number assigned by the source.
    pub sequence: u64,
    pub camera: Camera,
    pub priors: Option<RenderOutput>,
}

/// Milliseconds per stage.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct StageTimings {
    pub priors_ms: f64,
    pub depth_ms: f64,
    pub fusion_ms: f64,
    pub meshing_ms: f64,
}

/// What one `push_view` did.
#[derive(Debug, Clone, Serialize)]
pub struct StepReport {
    pub sequence: u64,
    pub camera: String,
    pub timings: StageTimings,
    pub blocks_touched: usize,
    pub blocks_allocated: usize,
    pub blocks_total: usize,
    pub dirty_blocks: usize,
    pub voxels_updated: usize,
    /// Triangles in the whole partial mesh after this view.
    pub mesh_triangles: usize,
    /// Valid depth pixels fused.
    pub depth_pixels: usize,
    /// The verdict on the splat the automatic settings follow after this view
    /// ([`Reconstructor::verdict`]: measured, or given by `--splat`).
    pub agreement: Agreement,
    /// The multi-view check's own verdict ([`Agreement::Undecided`] until view 16, and
    /// where no check runs).
    pub measured_agreement: Agreement,
    /// Whether the network ran on this view (`--depth model` until a surface-like verdict
    /// retires it, and once a scene is there; false for the other depth sources).
    pub network_ran: bool,
}

/// The persistent reconstruction session.
pub struct Reconstructor {
    config: SessionConfig,
    /// Renders priors of the scene (set by `set_scene`) on the session's device.
    renderer: crate::gpu::SceneRenderer,
    tsdf: Tsdf,
    integrator: crate::gpu::VolumeIntegrator,
    mesher: IncrementalMesher,
    views: u64,
    /// What the multi-view check keeps: the verdict the `auto` fusion settings follow.
    agreement: AgreementMeter,
    /// The network, for `DepthMode::Model`; its 3-D tokens follow `scene`.
    model: Option<crate::model::DepthModel>,
    model_scene_stale: bool,
    /// Whether the warning that views arrive before any Gaussian scene was given.
    warned_no_scene: bool,
    last_depth: Vec<f32>,
    /// The previous views' depths, for `DepthMode::Consistent`.
    consistency: Option<crate::depth::consistency::ConsistencyFilter>,
    /// The previous views' renders, for `--depth photometric`.
    photometric: Option<crate::depth::photometric::PhotometricRefiner>,
    /// The previous views' prior depths, for `--model-fuse refined-one-sided`.
    two_sided: Option<crate::depth::two_sided::TwoSidedTest>,
    /// Under `--model-rejected discounted`: the volumes of every pixel and of the kept ones,
    /// whose gate `tsdf` holds ([`crate::fusion::gated`]).
    gated: Option<crate::fusion::gated::GatedFusion>,
    /// Which block meshes the last `push_view` (or reset) may have changed.
    remeshed: Remeshed,
    /// For [`RegionGrowth::FromViews`]: the box of what the views so far see near their
    /// image centres, the first half side, and whether growth stopped (cap or budget).
    seen: Option<(Vec3, Vec3)>,
    first_half_side: f32,
    growth_stopped: bool,
    /// The coarser voxel of a rendering-oriented verdict still to come, and the views
    /// fused until it comes ([`super::resolution`]).
    pending_voxel: Option<PendingVoxel>,
}

/// Which block meshes changed since the previous view (what a mesh delta must look at).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum Remeshed {
    /// These blocks were re-meshed (sorted); every other block mesh is unchanged.
    Blocks(Vec<crate::fusion::BlockKey>),
    /// The whole mesh was rebuilt or cleared (a new weight threshold, a volume reset).
    #[default]
    All,
    /// The volume moved into another grid (rebuilt at a coarser voxel, or its region grew):
    /// block keys now name other places, so a mesh delta must replace every region at once
    /// ([`crate::fusion::DeltaTracker::update_regridded`]).
    Regridded,
}

/// The centre and half side of the cube a grid space keeps at full resolution (the
/// crop box's longest half side), `None` for a uniform grid.
fn region_cube(space: &GridSpace) -> Option<(Vec3, f32)> {
    match *space {
        GridSpace::Uniform => None,
        GridSpace::Contracted { centre, radius } => Some((centre, radius)),
        GridSpace::Cropped { lo, hi } => Some(((lo + hi) * 0.5, 0.5 * (hi - lo).max_element())),
    }
}

impl Reconstructor {
    /// The verdict on the splat the automatic settings follow: measured, or given by
    /// [`SessionConfig::splat`].
    pub fn verdict(&self) -> Agreement {
        self.config.splat.verdict(self.agreement.verdict())
    }

    /// A session with no scene yet.
    pub fn new(mut config: SessionConfig) -> Result<Self> {
        config.validate()?;
        // A coarser voxel for a rendering-oriented splat: taken now when the splat is given
        // as one, dropped when given as a surface, else kept for the verdict.
        let pending_voxel = match (config.rendering_voxel.take(), config.splat) {
            (Some(v), SplatKind::Rendering) => {
                config.set_voxel_size(v);
                None
            }
            (Some(v), SplatKind::Detect) => Some(PendingVoxel::new(v)),
            _ => None,
        };
        // Updates that only raise weights above every threshold this session meshes with
        // leave the blocks clean (re-meshing them would give the same triangles).
        config.tsdf.mesh_weight_bound = config.min_weight.bound(config.tsdf.max_weight);
        let tsdf = Tsdf::new(config.tsdf)?;
        let first_half_side = region_cube(&config.tsdf.space).map_or(0.0, |(_, h)| h);
        config.mesh.min_weight = config.min_weight.after(0, config.tsdf.max_weight, config.splat.verdict(Agreement::Undecided));
        let model = match &config.depth {
            DepthMode::Model(spec) => Some({
                let mut m = crate::model::DepthModel::load(spec.weights.as_deref(), spec.device)?;
                m.fuse = spec.fuse;
                m.set_kv_views(spec.kv_views);
                // Weights trained without a part always run without it; `--ablation`
                // switches off more.
                if spec.ablation != crate::model::Ablation::Full {
                    m.network.ablation = spec.ablation;
                }
                m
            }),
            DepthMode::Prior(_) | DepthMode::Consistent(_) => None,
        };
        // The consistency filter checks the median (`--depth consistent`) or the network's
        // output (`--model-check consistent`, with the default test).
        let consistency = match &config.depth {
            DepthMode::Consistent(c) => Some(*c),
            // (The network's rule was chosen with unseen pixels dropped.)
            DepthMode::Model(m) => match m.fuse.check {
                crate::model::ModelCheck::Consistent => {
                    Some(crate::depth::ConsistencySpec { unseen: crate::depth::consistency::Unseen::Drop, ..Default::default() })
                }
                crate::model::ModelCheck::ConsistentKeepUnseen => {
                    Some(crate::depth::ConsistencySpec { unseen: crate::depth::consistency::Unseen::Keep, ..Default::default() })
                }
                crate::model::ModelCheck::None => None,
            },
            _ => None,
        }
        .map(|c| crate::depth::consistency::ConsistencyFilter::new(c.previous as usize, c.min_agree as usize).with_unseen(c.unseen));
        let photometric = match &config.depth {
            DepthMode::Consistent(c) => c.photometric.map(crate::depth::photometric::PhotometricRefiner::new),
            _ => None,
        };
        let gated = match &config.depth {
            DepthMode::Model(m) if m.fuse.rejected == crate::model::RejectedPixels::Discounted => {
                if config.device != crate::gpu::ComputeDevice::Cpu {
                    return Err(Error::Config(
                        "--model-rejected discounted: gated fusion runs on the CPU only (use --device cpu, or --model-rejected dropped)".into(),
                    ));
                }
                Some(crate::fusion::gated::GatedFusion::new(config.tsdf)?)
            }
            _ => None,
        };
        let two_sided = match &config.depth {
            DepthMode::Model(m) if m.fuse.depth == crate::model::FusedDepth::RefinedOneSided => Some(crate::depth::two_sided::TwoSidedTest::new()),
            _ => None,
        };
        // Gated fusion's two volumes are not rebuilt: its voxel stays.
        let pending_voxel = pending_voxel.filter(|_| gated.is_none());
        let renderer = crate::gpu::SceneRenderer::new(config.device)?;
        let integrator = crate::gpu::VolumeIntegrator::new(config.device)?;
        Ok(Reconstructor {
            config,
            renderer,
            tsdf,
            integrator,
            mesher: IncrementalMesher::new(),
            views: 0,
            agreement: AgreementMeter::default(),
            model,
            model_scene_stale: true,
            warned_no_scene: false,
            last_depth: vec![],
            consistency,
            photometric,
            two_sided,
            gated,
            remeshed: Remeshed::All,
            seen: None,
            first_half_side,
            growth_stopped: false,
            pending_voxel,
        })
    }

    pub fn config(&self) -> &SessionConfig {
        &self.config
    }

    /// Sets (or replaces) the Gaussian scene used to render priors. The TSDF is kept: a
    /// trainer may publish refined Gaussians mid-stream.
    pub fn set_scene(&mut self, scene: GaussianScene) {
        self.renderer.set_scene(std::sync::Arc::new(scene));
        self.model_scene_stale = true;
    }

    /// Drops everything integrated (volume, mesh, the network's view cache) and starts
    /// over with the same settings. Used for [`SceneUpdate::Reset`].
    pub fn reset_volume(&mut self) -> Result<()> {
        self.tsdf = Tsdf::new(self.config.tsdf)?;
        self.integrator.forget();
        self.mesher = IncrementalMesher::new();
        self.remeshed = Remeshed::All;
        self.views = 0;
        self.agreement = AgreementMeter::default();
        self.config.mesh.min_weight = self.config.min_weight.after(0, self.config.tsdf.max_weight, self.verdict());
        self.last_depth.clear();
        if let Some(m) = self.model.as_mut() {
            m.reset_stream();
        }
        if let Some(c) = self.consistency.as_mut() {
            c.clear();
        }
        if let Some(p) = self.photometric.as_mut() {
            p.clear();
        }
        if let Some(t) = self.two_sided.as_mut() {
            t.clear();
        }
        if let Some(g) = self.gated.as_mut() {
            g.clear();
        }
        // (A voxel already settled stays; one still pending waits for the new verdict.)
        if let Some(p) = self.pending_voxel.as_mut() {
            p.clear();
        }
        Ok(())
    }

    /// The depth map fused by the last successful `push_view` (`H x W` row-major, 0 = invalid).
    pub fn last_fused_depth(&self) -> &[f32] {
        &self.last_depth
    }

    /// KV-cache memory of the network (model depth only).
    pub fn kv_stats(&self) -> Option<crate::model::KvCacheStats> {
        self.model.as_ref().map(|m| m.kv_stats())
    }

    pub fn scene(&self) -> Option<&GaussianScene> {
        self.renderer.scene().map(|s| &**s)
    }

    /// Views integrated so far.
    pub fn views(&self) -> u64 {
        self.views
    }

    /// The volume, its voxels read back from the device first when the session runs on
    /// wgpu (an error if the device no longer answers).
    pub fn tsdf(&mut self) -> Result<&Tsdf> {
        self.integrator.download(&mut self.tsdf)?;
        Ok(&self.tsdf)
    }

    /// Blocks allocated in the volume (no read-back needed).
    pub fn block_count(&self) -> usize {
        self.tsdf.block_count()
    }

    pub fn mesher(&self) -> &IncrementalMesher {
        &self.mesher
    }

    /// Which block meshes the last `push_view` may have changed ([`Remeshed::All`] after a
    /// reset or a re-mesh of everything).
    pub fn remeshed(&self) -> &Remeshed {
        &self.remeshed
    }

    /// Integrates one view: priors (rendered if absent), depth selection, TSDF fusion and
    /// re-meshing of the dirty blocks. On error nothing already integrated is lost.
    pub fn push_view(&mut self, frame: ViewFrame) -> Result<StepReport> {
        frame.camera.validate().map_err(|m| Error::View { sequence: frame.sequence, message: format!("camera '{}': {m}", frame.camera.name) })?;
        let t0 = Instant::now();
        let priors = match frame.priors {
            Some(p) => {
                if p.width != frame.camera.width || p.height != frame.camera.height {
                    return Err(Error::View {
                        sequence: frame.sequence,
                        message: format!("priors are {}x{}, camera is {}x{}", p.width, p.height, frame.camera.width, frame.camera.height),
                    });
                }
                p
            }
            None => self
                .renderer
                .render(&frame.camera, &self.config.render)
                .map_err(|e| Error::View { sequence: frame.sequence, message: format!("rendering its priors: {e}") })?
                .ok_or_else(|| Error::View { sequence: frame.sequence, message: "carries no priors and no scene has been set to render them".into() })?,
        };
        if self.config.region_growth == RegionGrowth::FromViews && !self.growth_stopped {
            self.grow_region(&frame.camera, &priors);
        }
        let t1 = Instant::now();
        // The depth to fuse and, from the network, per-pixel weights (`None`: 1 each);
        // under gated fusion also every pixel's depth and weights.
        let mut all_pixels: Option<(Vec<f32>, Option<Vec<f32>>)> = None;
        // The valid pixels that went into the multi-view check, where it ran.
        let mut checked: Option<usize> = None;
        let valid = |d: &[f32]| d.iter().filter(|&&x| x > 0.0).count();
        let retired = match &self.config.depth {
            DepthMode::Model(spec) => self.network_retired(spec) || self.network_lacks_scene(frame.sequence),
            _ => false,
        };
        let (depth, weight) = match (&self.config.depth, self.consistency.as_mut()) {
            (DepthMode::Consistent(spec), Some(filter)) => match (spec.choice, priors.masked_alt_median(), self.photometric.as_mut()) {
                (_, _, Some(sweep)) => {
                    let prior = priors.masked_depth(spec.choice);
                    let (refined, _) = sweep.refine(&frame.camera, &priors.rgb, &prior, priors.known_expected_depth());
                    // The check runs on (and remembers) the refined depth.
                    checked = Some(valid(&refined));
                    (filter.filter(&frame.camera, &refined), None)
                }
                (crate::render::DepthChoice::Median, Some(alt), None) => {
                    let prior = priors.masked_depth(spec.choice);
                    checked = Some(valid(&prior));
                    (filter.filter_choosing(&frame.camera, &prior, &alt), None)
                }
                _ => {
                    let prior = priors.masked_depth(spec.choice);
                    checked = Some(valid(&prior));
                    (filter.filter(&frame.camera, &prior), None)
                }
            },
            (DepthMode::Model(_), filter) if retired => {
                // A surface-like splat under `refined-one-sided`, or no Gaussian scene yet:
                // the prior through the network's multi-view check, as `--depth
                // consistent` fuses it; the network does not run.
                let prior = priors.masked_depth(crate::render::DepthChoice::Median);
                match filter {
                    Some(filter) => {
                        checked = Some(valid(&prior));
                        (filter.filter(&frame.camera, &prior), None)
                    }
                    None => (prior, None),
                }
            }
            _ => match self.config.depth.select_prior(&priors) {
                Some(d) => (d, None),
                None => {
                    let v = self.model_depth(frame.sequence, &frame.camera, &priors)?;
                    match (v.uncut, self.gated.is_some()) {
                        (Some((all, all_weight)), true) => {
                            // The check runs on (and remembers) every pixel; the kept ones
                            // are those of them above the cut.
                            let all = match self.consistency.as_mut() {
                                Some(filter) => {
                                    checked = Some(valid(&all));
                                    filter.filter(&frame.camera, &all)
                                }
                                None => all,
                            };
                            let kept = all.iter().zip(&v.depth).map(|(&a, &k)| if k > 0.0 { a } else { 0.0 }).collect();
                            all_pixels = Some((all, all_weight));
                            (kept, v.weight)
                        }
                        _ => {
                            // (A pixel the check drops gets depth 0: its weight no longer matters.)
                            let d = match self.consistency.as_mut() {
                                Some(filter) => {
                                    checked = Some(valid(&v.depth));
                                    filter.filter(&frame.camera, &v.depth)
                                }
                                None => v.depth,
                            };
                            (d, v.weight)
                        }
                    }
                }
            },
        };
        let t2 = Instant::now();
        let free_space = self.config.free_space.resolve(self.verdict());
        let (ir, depth) = match (self.gated.as_mut(), all_pixels) {
            (Some(g), Some((all, all_weight))) => {
                let view = crate::fusion::gated::GatedView {
                    all: &all,
                    all_weight: all_weight.as_deref(),
                    kept: &depth,
                    kept_weight: weight.as_deref(),
                    color: Some(&priors.rgb),
                };
                (g.integrate(&mut self.tsdf, &frame.camera, &view)?, all)
            }
            _ => (self.integrator.integrate(&mut self.tsdf, &frame.camera, &depth, weight.as_deref(), Some(&priors.rgb), free_space)?, depth),
        };
        let depth_pixels = depth.iter().filter(|&&d| d > 0.0).count();
        if let Some(p) = self.pending_voxel.as_mut() {
            p.keep(&frame.camera, &depth, weight.as_deref(), &priors.rgb);
        }
        self.last_depth = depth;
        self.views += 1;
        // Only a view that was integrated counts towards the verdict (on error above
        // nothing changed).
        if let Some(n) = checked {
            let before = self.agreement.verdict();
            let now = self.agreement.record(n, depth_pixels);
            if now != before && self.config.splat == SplatKind::Detect {
                let retires = match &self.config.depth {
                    DepthMode::Model(spec) if self.network_retired(spec) => "; the network stops: the views after this one fuse the checked median depth",
                    _ => "",
                };
                tracing::info!(
                    "the multi-view check kept {:.0} % of the pixels of views {}-{}: {}{retires}",
                    100.0 * self.agreement.share().unwrap_or(1.0),
                    super::agreement::WARM_UP_VIEWS + 1,
                    super::agreement::DECIDE_AFTER,
                    match now {
                        Agreement::Low => "a rendering-oriented splat (the automatic settings carve free space and mesh from weight 1.5)",
                        _ => "a surface-like splat (the automatic settings stay)",
                    }
                );
            }
        }
        let rebuilt = self.settle_voxel();
        let t3 = Instant::now();
        let w = self.config.min_weight.after(self.views, self.config.tsdf.max_weight, self.verdict());
        if w != self.config.mesh.min_weight || rebuilt {
            // The threshold or the volume changed: every block's mesh may change.
            self.config.mesh.min_weight = w;
            self.mesher = self.integrator.mesh_all(&mut self.tsdf, &self.config.mesh);
            self.remeshed = if rebuilt { Remeshed::Regridded } else { Remeshed::All };
        } else {
            self.integrator.remesh(&mut self.tsdf, &mut self.mesher, &ir.dirty, &self.config.mesh);
            self.remeshed = Remeshed::Blocks(ir.dirty.clone());
        }
        let t4 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        Ok(StepReport {
            sequence: frame.sequence,
            camera: frame.camera.name,
            timings: StageTimings { priors_ms: ms(t0, t1), depth_ms: ms(t1, t2), fusion_ms: ms(t2, t3), meshing_ms: ms(t3, t4) },
            blocks_touched: ir.blocks_touched,
            blocks_allocated: ir.blocks_allocated,
            blocks_total: self.tsdf.block_count(),
            dirty_blocks: ir.dirty.len(),
            voxels_updated: ir.voxels_updated,
            mesh_triangles: self.mesher.triangle_count(),
            depth_pixels,
            agreement: self.verdict(),
            measured_agreement: self.agreement.verdict(),
            network_ran: matches!(self.config.depth, DepthMode::Model(_)) && !retired,
        })
    }

    /// Settles a pending coarser voxel ([`super::resolution`]) by the verdict after this
    /// view: on a rendering-oriented one the volume is rebuilt at that voxel from the
    /// views kept so far (true: it was replaced; on an error, a warning, and the volume
    /// stays as it was at its voxel); a surface-like one, or none after
    /// [`super::agreement::DECIDE_AFTER`] views, keeps the voxel.
    fn settle_voxel(&mut self) -> bool {
        let Some(pending) = self.pending_voxel.take() else { return false };
        match self.verdict() {
            Agreement::Low if !pending.complete() => {
                tracing::info!(
                    "a rendering-oriented splat: the voxel stays {:.5} ({:.5} would need its first views kept, over {} MiB)",
                    self.config.tsdf.voxel_size,
                    pending.voxel,
                    super::resolution::MAX_KEPT_BYTES >> 20
                );
                return false;
            }
            Agreement::Low => {}
            Agreement::High => return false,
            Agreement::Undecided if self.views >= super::agreement::DECIDE_AFTER => return false,
            Agreement::Undecided => {
                self.pending_voxel = Some(pending);
                return false;
            }
        }
        let old = self.config.tsdf.voxel_size;
        let mut coarser = self.config.clone();
        coarser.set_voxel_size(pending.voxel);
        // The old volume complete on the CPU first: if the rebuild fails it stays.
        let rebuilt = self
            .integrator
            .download(&mut self.tsdf)
            .and_then(|()| pending.rebuild(coarser.tsdf, &mut self.integrator, self.config.free_space.resolve(Agreement::Low)));
        match rebuilt {
            Ok(tsdf) => {
                self.tsdf = tsdf;
                self.config.tsdf = coarser.tsdf;
                self.config.mesh.max_crossing_jump = coarser.mesh.max_crossing_jump;
                tracing::info!(
                    "a rendering-oriented splat: the volume is rebuilt at voxel {:.5} (was {old:.5}, finer than the views resolve) from the {} views so far",
                    pending.voxel,
                    pending.kept()
                );
                true
            }
            Err(e) => {
                self.integrator.forget();
                tracing::warn!("the volume stays at voxel {old:.5} (a rendering-oriented splat would be meshed at {:.5}): {e}", pending.voxel);
                false
            }
        }
    }

    /// [`RegionGrowth::FromViews`]: adds what this view sees near its image centre to the
    /// views' box and grows the region about its centre when the box needs more than
    /// [`GROWTH_TRIGGER`] times its half side (to [`GROWTH_HEADROOM`] times what is
    /// needed, at most [`MAX_GROWTH`] times the first half side). A growth that would
    /// exceed the block budget is not made, and growth stops there (a warning says so).
    fn grow_region(&mut self, camera: &Camera, priors: &RenderOutput) {
        let Some(v) = RegionOfInterest::from_view(camera, &priors.depth_median, &priors.mask) else { return };
        let (lo, hi) = match self.seen {
            Some((a, b)) => (a.min(v.lo), b.max(v.hi)),
            None => (v.lo, v.hi),
        };
        self.seen = Some((lo, hi));
        let Some((centre, half)) = region_cube(&self.config.tsdf.space) else { return };
        let need = (lo - centre).abs().max((hi - centre).abs()).max_element();
        if need <= GROWTH_TRIGGER * half {
            return;
        }
        let cap = MAX_GROWTH * self.first_half_side;
        let new_half = (GROWTH_HEADROOM * need).min(cap);
        if new_half <= half * 1.0001 {
            self.growth_stopped = true;
            return;
        }
        let space = match self.config.tsdf.space {
            GridSpace::Contracted { .. } => GridSpace::Contracted { centre, radius: new_half },
            GridSpace::Cropped { .. } => GridSpace::Cropped { lo: centre - Vec3::splat(new_half), hi: centre + Vec3::splat(new_half) },
            GridSpace::Uniform => return,
        };
        // The regrid resamples the CPU's voxels: they must be the device's first.
        if let Err(e) = self.integrator.download(&mut self.tsdf) {
            tracing::warn!("the region of interest stays at half side {half:.4}: {e}");
            self.growth_stopped = true;
            return;
        }
        // Gated fusion: its two volumes first (together or not at all), then the gate.
        if let Some(g) = self.gated.as_mut()
            && let Err(e) = g.regrid(space)
        {
            tracing::warn!("the region of interest stays at half side {half:.4} (it would grow to {new_half:.4}): {e}");
            self.growth_stopped = true;
            return;
        }
        let regridded = match self.gated.as_ref() {
            // The gate is rebuilt in the new space from the two volumes (the same blocks as
            // the evidence volume, which fit the budget).
            Some(g) => {
                let cfg = TsdfConfig { space, ..*self.tsdf.config() };
                Tsdf::new(cfg).and_then(|mut merged| g.rebuild(&mut merged).map(|()| self.tsdf = merged))
            }
            None => self.tsdf.regrid(space),
        };
        match regridded {
            Ok(()) => {
                self.config.tsdf.space = space;
                let from = Box::new(match &self.config.roi.source {
                    super::roi::RoiSource::Grown { from, .. } => (**from).clone(),
                    s => s.clone(),
                });
                self.config.roi = RegionOfInterest {
                    lo: centre - Vec3::splat(new_half),
                    hi: centre + Vec3::splat(new_half),
                    source: super::roi::RoiSource::Grown { views: self.views, from },
                };
                self.mesher = self.integrator.mesh_all(&mut self.tsdf, &self.config.mesh);
                self.remeshed = Remeshed::Regridded;
                tracing::info!("{}", self.config.roi.describe());
                if new_half >= cap {
                    self.growth_stopped = true;
                }
            }
            Err(e) => {
                tracing::warn!("the region of interest stays at half side {half:.4} (it would grow to {new_half:.4}): {e}");
                self.growth_stopped = true;
            }
        }
    }

    /// Whether the network has no more work in this session: its fuse rule is
    /// [`crate::model::FusedDepth::RefinedOneSided`], which fuses the prior on a surface-like
    /// splat, and the verdict is surface-like (final after view 16, or `--splat surface`).
    /// Its remaining views then fuse the prior through the network's multi-view check with
    /// no confidence cut and cost what `--depth consistent` costs (gated fusion, which
    /// needs the network's per-pixel split, keeps it running).
    fn network_retired(&self, spec: &crate::depth::ModelSpec) -> bool {
        spec.fuse.depth == crate::model::FusedDepth::RefinedOneSided && self.verdict() == Agreement::High && self.gated.is_none()
    }

    /// Whether a view of a `--depth model` session arrives before any Gaussian scene (a
    /// trainer that sends rendered priors but no `N/scene`, a recording without one): the
    /// network needs the scene's 3-D tokens, so such views fuse their prior as `--depth
    /// consistent` does (warned once) until a scene arrives. Gated fusion has no such
    /// fallback: its views fail with an error naming the missing scene.
    fn network_lacks_scene(&mut self, sequence: u64) -> bool {
        if self.renderer.scene().is_some() || self.gated.is_some() {
            return false;
        }
        if !self.warned_no_scene {
            self.warned_no_scene = true;
            tracing::warn!(
                "view {sequence}: --depth model needs the Gaussian scene (its 3-D tokens) and none has arrived: views fuse the multi-view-checked median depth (as --depth consistent) until one does"
            );
        }
        true
    }

    /// `D*` of the network for one view; the 3-D tokens are (re)computed when the scene
    /// changed. Errors leave the TSDF untouched.
    fn model_depth(&mut self, sequence: u64, camera: &Camera, priors: &RenderOutput) -> Result<crate::model::FusedView> {
        // Until the splat is found rendering-oriented (the automatic settings' verdict after
        // view 16, or `--splat rendering`) the rules that move the prior by D* keep it
        // (every pixel counts as two-sided): on a surface splat the prior already lies on
        // the surface, and D* fused before the verdict stays in the average (README).
        let surface_like = self.verdict() != Agreement::Low;
        let model = self.model.as_mut().expect("model depth mode has a model");
        if self.model_scene_stale {
            let scene = self.renderer.scene().ok_or_else(|| Error::View {
                sequence,
                message:
                    "--depth model needs the Gaussian scene (its 3-D tokens) and none has been set: publish or record the scene, or use --depth consistent"
                        .into(),
            })?;
            model.set_scene(scene).map_err(|source| Error::ModelView { sequence, camera: camera.name.clone(), source })?;
            self.model_scene_stale = false;
        }
        // Under `refined-one-sided`: which pixels earlier views saw from behind; this view's
        // prior joins them once the network has run on it.
        let prior = self.two_sided.as_ref().map(|_| priors.masked_depth(crate::render::DepthChoice::Median));
        let two_sided = match (self.two_sided.as_ref(), prior.as_ref()) {
            (Some(_), Some(d)) if surface_like => vec![true; d.len()],
            (Some(t), Some(d)) => t.two_sided(camera, d, &priors.normal),
            _ => vec![],
        };
        let fused = model.refine(camera, priors, &two_sided).map_err(|source| Error::ModelView { sequence, camera: camera.name.clone(), source })?;
        if let (Some(t), Some(d)) = (self.two_sided.as_mut(), prior) {
            t.remember(camera, &d);
        }
        Ok(fused)
    }

    /// The current (partial) mesh, welded, with normals and colours.
    pub fn mesh(&self) -> Mesh {
        self.mesher.assemble()
    }
}

/// A description of the volume settings, for users to check bounds and sizes: the
/// region of interest and its origin, then the grid.
pub fn describe_settings(cfg: &SessionConfig) -> String {
    let t = &cfg.tsdf;
    let background = match t.space {
        crate::fusion::GridSpace::Uniform => "kept at full resolution (one uniform grid)",
        crate::fusion::GridSpace::Contracted { .. } => "coarse (contracted grid: the voxel grows with distance outside the region)",
        crate::fusion::GridSpace::Cropped { .. } => "dropped (nothing outside the region is integrated)",
    };
    format!(
        "{}\n{}\nbackground {background}; voxel {:.5}{}, truncation {:.5}, depth range {:.3}..{:.3}, max weight {}, min mesh weight {:?}, \
         block budget {} ({:.0} MiB){}",
        cfg.roi.describe(),
        cfg.depth.describe(),
        t.voxel_size,
        match (cfg.rendering_voxel, cfg.splat) {
            (Some(v), SplatKind::Detect) => format!(" ({v:.5}, half the views' pixel, if the splat is found rendering-oriented)"),
            (Some(v), SplatKind::Rendering) => format!(" (then {v:.5}, half the views' pixel: a rendering-oriented splat, as given)"),
            _ => String::new(),
        },
        t.truncation,
        t.depth_min,
        t.depth_max,
        t.max_weight,
        cfg.min_weight,
        t.max_blocks,
        (t.max_blocks * crate::fusion::VoxelBlock::BYTES) as f64 / (1 << 20) as f64,
        match (cfg.free_space, cfg.splat) {
            (FreeSpaceRule::Carve, _) => "; views carve free space in front of what they see",
            (FreeSpaceRule::Auto, SplatKind::Rendering) => "; views carve free space in front of what they see (a rendering-oriented splat, as given)",
            (FreeSpaceRule::Auto, SplatKind::Detect) => {
                "; a rendering-oriented splat (the multi-view check keeps under 50 % of views 9-16) is fused with carving and meshed from weight 1.5"
            }
            (FreeSpaceRule::Band, _) | (FreeSpaceRule::Auto, SplatKind::Surface) => "",
        }
    )
}

#[cfg(test)]
mod footprint_tests {
    use super::pixel_footprint;
    use crate::camera::Camera;
    use glam::{Mat3, Vec3};

    #[test]
    fn a_pixel_covers_depth_over_focal_length_and_points_behind_count_for_nothing() {
        // Looking down +z from z = -2 (identity rotation), fx = fy = 100.
        let cam = |z: f32, f: f32| Camera::from_cam_to_world("c".into(), 64, 64, [f, f, 32.0, 32.0], Mat3::IDENTITY, Vec3::new(0.0, 0.0, z));
        assert!((pixel_footprint(&[cam(-2.0, 100.0)], Vec3::ZERO).unwrap() - 0.02).abs() < 1e-6);
        // The median of three: 0.01, 0.02, 0.04.
        let f = pixel_footprint(&[cam(-1.0, 100.0), cam(-2.0, 100.0), cam(-2.0, 50.0)], Vec3::ZERO).unwrap();
        assert!((f - 0.02).abs() < 1e-6, "{f}");
        assert_eq!(pixel_footprint(&[cam(2.0, 100.0)], Vec3::ZERO), None);
        assert_eq!(pixel_footprint(&[], Vec3::ZERO), None);
    }
}

#[cfg(test)]
mod min_weight_tests {
    use super::{Agreement, MinWeight};

    #[test]
    fn the_automatic_threshold_grows_with_the_views_and_stays_under_the_cap() {
        assert_eq!(MinWeight::Auto.after(0, 64.0, Agreement::High), 1.0);
        assert_eq!(MinWeight::Auto.after(16, 64.0, Agreement::High), 2.0);
        assert_eq!(MinWeight::Auto.after(400, 64.0, Agreement::High), 3.0);
        // With a cap of 2 a threshold of 3 could never be met: the mesh would vanish.
        assert_eq!(MinWeight::Auto.after(400, 2.0, Agreement::High), 2.0);
        // The bound is what `after` reaches and never exceeds.
        for max_weight in [2.0, 64.0] {
            let top = (0..1000).map(|v| MinWeight::Auto.after(v, max_weight, Agreement::High)).fold(0f32, f32::max);
            assert_eq!(MinWeight::Auto.bound(max_weight), top);
        }
        assert_eq!(MinWeight::Fixed(1.5).bound(64.0), 1.5);
        assert_eq!(MinWeight::Fixed(1.5).after(400, 2.0, Agreement::Low), 1.5);
        // A rendering-oriented splat meshes from two observations on; before the verdict
        // the rule is the surface-like one.
        assert_eq!(MinWeight::Auto.after(400, 64.0, Agreement::Low), 1.5);
        assert_eq!(MinWeight::Auto.after(8, 64.0, Agreement::Low), 1.0);
        assert_eq!(MinWeight::Auto.after(400, 64.0, Agreement::Undecided), 3.0);
        assert!(MinWeight::Auto.after(400, 64.0, Agreement::Low) <= MinWeight::Auto.bound(64.0));
    }

    #[test]
    fn fixed_thresholds_must_be_reachable() {
        assert!(MinWeight::Fixed(1.0).validate(64.0).is_ok());
        assert!(MinWeight::Auto.validate(1.0).is_ok());
        for (w, needle) in [(0.0, "> 0"), (-1.0, "> 0"), (f32::NAN, "> 0"), (65.0, "--max-weight 64")] {
            let e = MinWeight::Fixed(w).validate(64.0).unwrap_err().to_string();
            assert!(e.contains("--min-weight") && e.contains(needle), "{w}: {e}");
        }
    }
}
