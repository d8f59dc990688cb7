//! The `anygs2mesh` command line: parses arguments, builds a session, attaches a source
//! and sinks. No reconstruction logic lives here.

use anyhow::{Context, Result, bail};
use anygs2mesh::camera::{Camera, OrbitSpec, load_cameras, orbit_cameras, write_cameras_json};
use anygs2mesh::eval::{EvalSettings, MeshTransform, evaluate};
use anygs2mesh::fusion::{DepthSampling, read_mesh, write_mesh};
use anygs2mesh::render::{DepthChoice, GaussianDepth, render, write_render_outputs};
use anygs2mesh::scene::{GaussianScene, InvalidPolicy, LoadOptions, load_scene, write_inria_ply};
use anygs2mesh::stream::{Reconstructor, SessionConfig, ViewFrame, describe_settings};
use anygs2mesh::synth;
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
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
    Eval(EvalArgs),
    /// Write the shipped sample scene (scene.ply, cameras.json, gt.obj) into a folder.
    Sample {
        #[arg(short, long, default_value = "out/sample")]
        out: PathBuf,
    },
    /// The main job on the shipped sample: generate it, mesh it, evaluate it.
    Demo {
        #[arg(short, long, default_value = "out")]
        out: PathBuf,
    },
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
    /// Vertical field of view of orbit cameras, degrees.
    #[arg(long, default_value_t = 45.0)]
    fov: f32,
}

#[derive(Copy, Clone, ValueEnum)]
enum DepthArg {
    Median,
    Expected,
}

#[derive(Copy, Clone, ValueEnum)]
enum GaussianDepthArg {
    /// Ray-plane intersection with each Gaussian's disk (accurate for flat splats).
    Plane,
    /// The Gaussian centre's depth (gsplat's D/ED).
    Center,
}

#[derive(Args, Clone)]
struct FusionArgs {
    /// Which rendered depth to fuse.
    #[arg(long, value_enum, default_value = "median")]
    depth: DepthArg,
    /// Per-Gaussian depth model of the rasterizer.
    #[arg(long, value_enum, default_value = "plane")]
    gaussian_depth: GaussianDepthArg,
    /// Voxel edge (scene units); default: scene extent / 512.
    #[arg(long)]
    voxel_size: Option<f32>,
    /// Truncation distance; default: 4 voxels.
    #[arg(long)]
    truncation: Option<f32>,
    /// Ignore depths beyond this; default: farthest camera-to-bounds distance.
    #[arg(long)]
    depth_max: Option<f32>,
    /// Weight cap per voxel.
    #[arg(long)]
    max_weight: Option<f32>,
    /// Minimum voxel weight for a cube to be meshed; default grows with the views
    /// integrated: clamp(views / 8, 1, 3).
    #[arg(long)]
    min_weight: Option<f32>,
    /// Block budget (each 8^3-voxel block takes 20 KiB).
    #[arg(long)]
    max_blocks: Option<usize>,
    /// Read depth at the nearest pixel instead of bilinearly.
    #[arg(long)]
    nearest_depth: bool,
}

#[derive(Args)]
struct MeshArgs {
    #[command(flatten)]
    scene: SceneArgs,
    #[command(flatten)]
    cameras: CameraArgs,
    #[command(flatten)]
    fusion: FusionArgs,
    /// Output mesh (.ply binary with colours and normals, or .obj).
    #[arg(short, long, default_value = "mesh.ply")]
    out: PathBuf,
    /// Print one JSON step report per view to stdout.
    #[arg(long)]
    report_json: bool,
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
    /// Output folder.
    #[arg(short, long, default_value = "render")]
    out: PathBuf,
}

#[derive(Args)]
struct EvalArgs {
    /// The mesh to evaluate (PLY or OBJ).
    pred: PathBuf,
    /// Ground-truth mesh (PLY or OBJ).
    #[arg(long)]
    gt: PathBuf,
    /// Transform applied to the ground truth, in order: unit-bbox, scale:S, diag:A,B,C,
    /// translate:X,Y,Z, matrix:(16 numbers, row-major).
    #[arg(long = "gt-transform")]
    gt_transform: Vec<MeshTransform>,
    /// F-score threshold, scene units.
    #[arg(long, default_value_t = 0.01)]
    threshold: f32,
    /// Samples per mesh.
    #[arg(long, default_value_t = 200_000)]
    samples: usize,
    /// Print only the JSON line.
    #[arg(long)]
    json: bool,
}

fn parse_resolution(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s.split_once(['x', 'X']).with_context(|| format!("--resolution '{s}': expected WxH, e.g. 640x480"))?;
    let (w, h): (u32, u32) = (w.trim().parse()?, h.trim().parse()?);
    if w == 0 || h == 0 || w > 16384 || h > 16384 {
        bail!("--resolution '{s}': sizes must be 1..=16384");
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
        eprintln!(
            "dropped {} Gaussians with non-finite values and {} with zero quaternions",
            rep.dropped_non_finite, rep.dropped_zero_quaternion
        );
    }
    Ok(scene)
}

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
            let (w, h) = res.unwrap_or((512, 512));
            let (lo, hi) = scene.robust_bounds(0.005);
            orbit_cameras(lo, hi, &OrbitSpec { count: n, width: w, height: h, fov_y_deg: args.fov, ..Default::default() })
        }
        (None, None) => bail!("give cameras with --cameras PATH or generate them with --orbit N"),
        (Some(_), Some(_)) => unreachable!("clap rejects both"),
    };
    Ok(cams)
}

fn session_config(f: &FusionArgs, scene: &GaussianScene, cams: &[Camera]) -> SessionConfig {
    let mut cfg = SessionConfig::for_scene(scene, cams);
    if let Some(v) = f.voxel_size {
        cfg.tsdf.voxel_size = v;
        cfg.tsdf.truncation = 4.0 * v;
    }
    if let Some(t) = f.truncation {
        cfg.tsdf.truncation = t;
    }
    cfg.mesh.max_crossing_jump = 1.5 * cfg.tsdf.truncation;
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
    cfg.depth = anygs2mesh::depth::DepthMode::Prior(match f.depth {
        DepthArg::Median => DepthChoice::Median,
        DepthArg::Expected => DepthChoice::Expected,
    });
    cfg.render.depth = gaussian_depth(f.gaussian_depth);
    cfg
}

fn gaussian_depth(g: GaussianDepthArg) -> GaussianDepth {
    match g {
        GaussianDepthArg::Plane => GaussianDepth::Plane,
        GaussianDepthArg::Center => GaussianDepth::Center,
    }
}

/// Runs the internal-renderer source through a session and writes the mesh.
fn run_mesh(scene: GaussianScene, cams: Vec<Camera>, cfg: SessionConfig, out: &Path, report_json: bool) -> Result<anygs2mesh::fusion::Mesh> {
    eprintln!("{}", describe_settings(&scene, &cfg));
    let mut session = Reconstructor::new(cfg)?;
    session.set_scene(scene);
    let pb = ProgressBar::new(cams.len() as u64);
    pb.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} views {elapsed_precise} eta {eta} {msg}").unwrap());
    let t = Instant::now();
    let mut last = None;
    for (i, cam) in cams.into_iter().enumerate() {
        let rep = session.push_view(ViewFrame { sequence: i as u64, camera: cam, priors: None })?;
        pb.set_message(format!("{} blocks, {} triangles", rep.blocks_total, rep.mesh_triangles));
        pb.inc(1);
        if report_json {
            println!("{}", serde_json::to_string(&rep)?);
        }
        last = Some(rep);
    }
    pb.finish_and_clear();
    let mesh = session.mesh();
    write_mesh(&mesh, out)?;
    let secs = t.elapsed().as_secs_f64();
    let views = session.views();
    eprintln!(
        "{} views in {:.2} s ({:.0} ms/view); {} blocks ({:.0} MiB); mesh {} vertices, {} triangles -> {}",
        views,
        secs,
        secs * 1e3 / views.max(1) as f64,
        session.tsdf().block_count(),
        session.tsdf().memory_bytes() as f64 / (1 << 20) as f64,
        mesh.positions.len(),
        mesh.triangles.len(),
        out.display()
    );
    if mesh.triangles.is_empty() {
        let r = last.map(|r| r.depth_pixels).unwrap_or(0);
        eprintln!(
            "warning: the mesh is empty (last view had {r} valid depth pixels); check the cameras see the scene and --depth-max"
        );
    }
    Ok(mesh)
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

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Mesh(a) => {
            let scene = load(&a.scene)?;
            let cams = cameras(&a.cameras, &scene)?;
            let cfg = session_config(&a.fusion, &scene, &cams);
            run_mesh(scene, cams, cfg, &a.out, a.report_json)?;
        }
        Command::Render(a) => {
            let scene = load(&a.scene)?;
            let cams = cameras(&a.cameras, &scene)?;
            let cam = cams.get(a.view).with_context(|| format!("--view {} but there are {} cameras", a.view, cams.len()))?;
            let settings = anygs2mesh::render::RenderSettings { depth: gaussian_depth(a.gaussian_depth), ..Default::default() };
            let t = Instant::now();
            let out = render(&scene, cam, &settings);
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
        }
        Command::Eval(a) => {
            let pred = read_mesh(&a.pred)?;
            let mut gt = read_mesh(&a.gt)?;
            for t in &a.gt_transform {
                t.apply(&mut gt);
            }
            let r = evaluate(&pred, &gt, &EvalSettings { samples: a.samples, threshold: a.threshold, seed: 7 });
            print_eval(&r, a.json)?;
        }
        Command::Sample { out } => write_sample(&out)?,
        Command::Demo { out } => {
            let dir = out.join("sample");
            write_sample(&dir)?;
            let scene = load(&SceneArgs { scene: dir.join("scene.ply"), drop_invalid: false })?;
            let cams = load_cameras(&dir.join("cameras.json"))?;
            let cfg = SessionConfig::for_scene(&scene, &cams);
            let mesh = run_mesh(scene, cams, cfg, &out.join("mesh.ply"), false)?;
            let gt = read_mesh(&dir.join("gt.obj"))?;
            let r = evaluate(&mesh, &gt, &EvalSettings { threshold: 0.01, ..Default::default() });
            print_eval(&r, false)?;
            eprintln!("mesh written to {}", out.join("mesh.ply").display());
        }
    }
    Ok(())
}
