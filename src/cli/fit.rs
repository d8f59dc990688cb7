//! `fit` (a CPU 3DGS trainer on images + cameras) and `photo-scene` (a photometric scene
//! with known geometry: textured mesh in a room, rendered, then fitted).

use anygs2mesh::camera::{Camera, load_cameras, write_cameras_json};
use anygs2mesh::fit::dataset::{FitView, load_views};
use anygs2mesh::fit::{self, FitConfig, Fitter, StepReport, init};
use anygs2mesh::fusion::{read_mesh, write_mesh};
use anygs2mesh::gpu::ComputeDevice;
use anygs2mesh::render::grad::GaussianParams;
use anygs2mesh::render::write_npy_f32;
use anygs2mesh::scene::{LoadOptions, load_scene, write_inria_ply};
use anygs2mesh::stream::ViewFrame;
use anygs2mesh::synth::photo::{self, PhotoSpec, Surface};
use anygs2mesh::transport::ipc::TrainerPublisher;
use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Options shared by `fit` and `photo-scene`.
#[derive(Args, Clone)]
pub struct TrainOptions {
    /// Optimisation steps (one view each); the INRIA schedule is scaled to it.
    #[arg(long, default_value_t = fit::DEFAULT_ITERATIONS)]
    pub iterations: u32,
    /// Keep at most this many Gaussians (importance pruning at the end; the paper keeps ~80k).
    #[arg(long)]
    pub max_gaussians: Option<usize>,
    /// Background colour behind the splats and behind image alpha, "r,g,b" in [0, 1].
    #[arg(long, default_value = "0,0,0")]
    pub background: String,
    /// Hold out every K-th view (0, K, 2K, ...) and score it at the end; 0 = train on all.
    #[arg(long, default_value_t = 8)]
    pub test_every: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Highest spherical-harmonics degree (0..=3), raised one step at a time.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(0..=3))]
    pub sh_degree: u32,
    /// Random initial points when there is neither --init nor COLMAP points3D.
    #[arg(long, default_value_t = 20_000)]
    pub init_points: usize,
    /// Where the render's compositing and its backward run (the per-pixel work of a step):
    /// `wgpu` on the wgpu adapter (`WGPU_ADAPTER_NAME` picks one; Mesa's lavapipe on a
    /// machine without a GPU), gradients equal to the CPU's up to float rounding;
    /// projection, loss and optimiser stay on the CPU. A checkpoint resumes on either.
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: ComputeDevice,
    /// Save a checkpoint every N iterations (and on Ctrl-C); a rerun resumes from it.
    #[arg(long, default_value_t = 500)]
    pub checkpoint_every: u32,
    /// Keep the checkpoint after a successful run.
    #[arg(long)]
    pub keep_checkpoint: bool,
    /// Publish the current Gaussians and a training view on iceoryx2 service NAME (read by
    /// `anygs2mesh serve --service NAME`) every --publish-every iterations.
    #[arg(long, value_name = "NAME")]
    pub publish: Option<String>,
    #[arg(long, default_value_t = 100)]
    pub publish_every: u32,
    /// Views sent after each published scene (cycling through the training cameras). The
    /// final scene is followed by every camera, so a reconstructor run with
    /// `--scene-update reset` ends with exactly the mesh of the final scene.
    #[arg(long, default_value_t = 8)]
    pub publish_views: usize,
    /// Print one JSON line per 100 iterations instead of a progress bar.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct FitArgs {
    /// Folder with the images named by the cameras.
    pub images: PathBuf,
    /// Cameras: COLMAP sparse folder, INRIA cameras.json or transforms.json.
    #[arg(long)]
    pub cameras: PathBuf,
    /// Output scene (INRIA 3DGS PLY); a report goes beside it as NAME.fit.json.
    #[arg(short, long)]
    pub out: PathBuf,
    /// Start from this scene (any supported splat file) instead of points.
    #[arg(long)]
    pub init: Option<PathBuf>,
    #[command(flatten)]
    pub train: TrainOptions,
}

#[derive(Args)]
pub struct PhotoSceneArgs {
    /// The object: an OBJ/PLY mesh (any units and pose; it is normalised), "sample"
    /// for the shipped sphere/box/torus, or "sheet:SEED" for a procedural open sheet
    /// (zero thickness, bent and rippled; `synth::sheet`).
    #[arg(long)]
    pub mesh: String,
    /// Output folder: images/, depth/, cameras.json, gt.obj, mesh2splat.ply (the object as
    /// 100k surface disks, for comparison), scene.ply, scene.fit.json.
    #[arg(short, long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 64)]
    pub views: usize,
    /// Image size WxH.
    #[arg(long, default_value = "256x256")]
    pub resolution: String,
    /// No room around the object (black background).
    #[arg(long)]
    pub no_backdrop: bool,
    /// Only render the views (no fit).
    #[arg(long)]
    pub render_only: bool,
    #[command(flatten)]
    pub train: TrainOptions,
}

fn parse_rgb(s: &str) -> Result<[f32; 3]> {
    let v: Vec<f32> =
        s.split(',').map(|x| x.trim().parse::<f32>()).collect::<std::result::Result<_, _>>().with_context(|| format!("--background '{s}': expected r,g,b"))?;
    if v.len() != 3 || v.iter().any(|x| !(0.0..=1.0).contains(x)) {
        bail!("--background '{s}': expected three values in [0, 1]");
    }
    Ok([v[0], v[1], v[2]])
}

fn fit_config(t: &TrainOptions) -> Result<FitConfig> {
    if t.iterations == 0 {
        bail!("--iterations must be at least 1");
    }
    if t.max_gaussians == Some(0) {
        bail!("--max-gaussians must be at least 1");
    }
    if t.test_every == 1 {
        bail!("--test-every 1 holds out every view, leaving none to train on: use 0 (train on all) or at least 2");
    }
    Ok(FitConfig {
        iterations: t.iterations,
        max_gaussians: t.max_gaussians,
        background: parse_rgb(&t.background)?,
        test_every: t.test_every,
        seed: t.seed,
        max_sh_degree: t.sh_degree,
        ..Default::default()
    })
}

/// The COLMAP model folder of a cameras path, if it is one.
fn colmap_dir(cameras: &Path) -> Option<PathBuf> {
    if cameras.is_dir() {
        return Some(cameras.to_path_buf());
    }
    let name = cameras.file_name()?.to_str()?;
    matches!(name, "cameras.txt" | "images.txt" | "cameras.bin" | "images.bin").then(|| cameras.parent().unwrap_or(Path::new(".")).to_path_buf())
}

fn initial_gaussians(views: &[FitView], init_scene: Option<&Path>, colmap: Option<&Path>, t: &TrainOptions) -> Result<(GaussianParams<f32>, String)> {
    if let Some(p) = init_scene {
        let (scene, _) = load_scene(p, LoadOptions::default())?;
        return Ok((GaussianParams::from_scene(&scene), format!("{} Gaussians from {}", scene.len(), p.display())));
    }
    if let Some(dir) = colmap
        && let Some(points) = init::colmap_points(dir)?
        && !points.is_empty()
    {
        return Ok((init::gaussians_from_points(&points), format!("{} COLMAP points from {}", points.len(), dir.display())));
    }
    if t.init_points == 0 {
        bail!("--init-points must be at least 1 when there is neither --init nor COLMAP points3D");
    }
    let points = init::random_frustum_points(views, t.init_points, t.seed);
    let mut g = init::gaussians_from_points(&points);
    // Scales capped at the clone/split boundary: 1 % of the extent (1.1 x the cameras'
    // radius around the point they look at; `Fitter` measures it on the training views).
    let (_, radius) = init::camera_focus(views);
    let cap = 0.01 * 1.1 * radius;
    init::cap_scales(&mut g, cap);
    Ok((g, format!("{} random points in the cameras' frusta (scales capped at {cap:.4})", points.len())))
}

/// Where the checkpoint of output `out` lives.
fn checkpoint_path(out: &Path) -> PathBuf {
    let mut s = out.as_os_str().to_owned();
    s.push(".fit-checkpoint");
    PathBuf::from(s)
}

fn report_path(out: &Path) -> PathBuf {
    out.with_extension("fit.json")
}

/// Sends the current scene and a training view to a live reconstructor.
struct LivePublisher {
    publisher: TrainerPublisher,
    every: u32,
    views_per_scene: usize,
    next_view: usize,
    sent: u64,
}

impl LivePublisher {
    /// The current scene (its sequence number is the iteration), then `count` cameras:
    /// the next training cameras in turn, or every camera (`None`).
    fn publish(&mut self, fitter: &Fitter, views: &[FitView], count: Option<usize>) -> Result<()> {
        let scene = fitter.scene();
        self.publisher.publish_scene(&scene, fitter.iteration as u64)?;
        let cams: Vec<usize> = match count {
            Some(k) => (0..k)
                .map(|_| {
                    self.next_view += 1;
                    fitter.train[(self.next_view - 1) % fitter.train.len()]
                })
                .collect(),
            None => (0..views.len()).collect(),
        };
        for i in cams {
            self.publisher.publish_view(&ViewFrame { sequence: self.sent, camera: views[i].camera.clone(), priors: None })?;
            self.sent += 1;
        }
        Ok(())
    }
}

/// Runs (or resumes) a fit and writes the scene and its report.
fn train(views: &[FitView], init: GaussianParams<f32>, init_desc: &str, t: &TrainOptions, out: &Path) -> Result<()> {
    let config = fit_config(t)?;
    let mut fitter = Fitter::new(config, views, init)?;
    fitter.set_device(t.device)?;
    if t.device == ComputeDevice::Wgpu {
        eprintln!("device: wgpu on {}", anygs2mesh::gpu::GpuContext::shared()?.describe());
    }
    let ck = checkpoint_path(out);
    if ck.is_file() {
        fitter.load_checkpoint(&ck, views.len()).with_context(|| format!("resuming from {}", ck.display()))?;
        eprintln!("resuming from {} at iteration {} ({} Gaussians)", ck.display(), fitter.iteration, fitter.params.len());
    } else {
        eprintln!("initialised with {init_desc}");
    }
    eprintln!(
        "fitting {} training views ({} held out), {} iterations, scene extent {:.3}",
        fitter.train.len(),
        fitter.test.len(),
        fitter.config.iterations,
        fitter.extent
    );
    let stop = Arc::new(AtomicBool::new(false));
    {
        let s = stop.clone();
        let _ = ctrlc::set_handler(move || s.store(true, Ordering::SeqCst));
    }
    let mut live = match &t.publish {
        Some(name) => {
            let p = TrainerPublisher::new(name)?;
            if !p.waiting_for_subscriber(std::time::Duration::from_secs(30)) {
                bail!("no subscriber on '{name}/views' after 30 s: start `anygs2mesh serve --service {name}` first");
            }
            Some(LivePublisher { publisher: p, every: t.publish_every.max(1), views_per_scene: t.publish_views.max(1), next_view: 0, sent: 0 })
        }
        None => None,
    };
    let bar = if t.json { ProgressBar::hidden() } else { ProgressBar::new(fitter.config.iterations as u64) };
    bar.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} it {elapsed_precise} eta {eta} {msg}").unwrap());
    bar.set_position(fitter.iteration as u64);
    let start = Instant::now();
    let start_it = fitter.iteration;
    let (mut loss_ema, mut psnr_ema) = (f32::NAN, f32::NAN);
    let mut times = [0f64; 4];
    let mut last_ck = fitter.iteration;
    while !fitter.done() {
        if stop.load(Ordering::SeqCst) {
            fitter.save_checkpoint(&ck, views.len())?;
            bar.abandon();
            bail!("interrupted at iteration {}: checkpoint saved to {} (rerun the same command to resume)", fitter.iteration, ck.display());
        }
        let r: StepReport = match fitter.step(views) {
            Ok(r) => r,
            Err(e) => {
                bar.abandon();
                let kept = if ck.is_file() {
                    format!("the last checkpoint (iteration {last_ck}) is kept at {}", ck.display())
                } else {
                    "no checkpoint was written yet".into()
                };
                bail!("{e}; {kept}");
            }
        };
        for k in 0..4 {
            times[k] += r.times[k];
        }
        let a = 0.05;
        loss_ema = if loss_ema.is_nan() { r.loss } else { loss_ema + a * (r.loss - loss_ema) };
        psnr_ema = if psnr_ema.is_nan() { r.psnr } else { psnr_ema + a * (r.psnr - psnr_ema) };
        bar.set_position(r.iteration as u64);
        if r.iteration.is_multiple_of(10) {
            bar.set_message(format!("loss {loss_ema:.4} PSNR {psnr_ema:.2} dB, {} Gaussians, SH {}", r.gaussians, r.sh_degree));
        }
        if t.json && r.iteration.is_multiple_of(100) {
            println!(
                "{}",
                serde_json::json!({"iteration": r.iteration, "loss": loss_ema, "psnr": psnr_ema, "gaussians": r.gaussians, "sh_degree": r.sh_degree,
                    "elapsed_s": start.elapsed().as_secs_f64()})
            );
        }
        if let Some(l) = live.as_mut()
            && r.iteration.is_multiple_of(l.every)
            && !fitter.done()
        {
            let k = l.views_per_scene;
            l.publish(&fitter, views, Some(k))?;
        }
        if t.checkpoint_every > 0 && r.iteration.is_multiple_of(t.checkpoint_every) && !fitter.done() {
            fitter.save_checkpoint(&ck, views.len())?;
            last_ck = r.iteration;
        }
    }
    bar.finish_and_clear();
    let done_its = (fitter.iteration - start_it).max(1) as f64;
    let train_s = start.elapsed().as_secs_f64();
    let pruned = fitter.prune_to_max(views)?;
    if pruned > 0 {
        eprintln!("importance pruning removed {pruned} Gaussians (kept {})", fitter.params.len());
    }
    let scores = fitter.evaluate(views)?;
    let scene = fitter.scene();
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    write_inria_ply(&scene, out)?;
    let report = serde_json::json!({
        "gaussians": scene.len(),
        "sh_degree": scene.sh_degree,
        "iterations": fitter.iteration,
        "train_views": fitter.train.len(),
        "test_views": scores,
        "seconds": train_s,
        "iterations_per_second": done_its / train_s.max(1e-9),
        "seconds_per_iteration": {"forward": times[0] / done_its, "loss": times[1] / done_its, "backward": times[2] / done_its, "optimiser_density": times[3] / done_its},
        "config": fitter.config,
        "init": init_desc,
        "device": match t.device { ComputeDevice::Cpu => "cpu", ComputeDevice::Wgpu => "wgpu" },
    });
    anygs2mesh::error::write_atomic(&report_path(out), serde_json::to_string_pretty(&report)?.as_bytes())?;
    if let Some(l) = live.as_mut() {
        // The final scene (after pruning) and a sweep over every camera.
        l.publish(&fitter, views, None)?;
        let acked = l.publisher.end(std::time::Duration::from_secs(120))?;
        eprintln!("published {} live views{}", l.sent, if acked { "" } else { " (the reconstructor did not acknowledge the end)" });
    }
    if !t.keep_checkpoint && ck.is_file() {
        let _ = std::fs::remove_file(&ck);
    }
    eprintln!(
        "wrote {} ({} Gaussians, SH {}); {:.1} it/s; held-out PSNR {:.2} dB, SSIM {:.4} over {} views",
        out.display(),
        scene.len(),
        scene.sh_degree,
        done_its / train_s.max(1e-9),
        scores.mean_psnr,
        scores.mean_ssim,
        scores.psnr.len()
    );
    Ok(())
}

pub fn run_fit(a: &FitArgs) -> Result<()> {
    let cams = load_cameras(&a.cameras)?;
    let background = parse_rgb(&a.train.background)?;
    let views = load_views(&a.images, &cams, background)?;
    let (init, desc) = initial_gaussians(&views, a.init.as_deref(), colmap_dir(&a.cameras).as_deref(), &a.train)?;
    train(&views, init, &desc, &a.train, &a.out)
}

pub fn run_photo_scene(a: &PhotoSceneArgs) -> Result<()> {
    let (width, height) = crate::parse_resolution(&a.resolution)?;
    if a.views < 2 {
        bail!("--views must be at least 2");
    }
    let object = match anygs2mesh::synth::sheet::parse_sheet(&a.mesh) {
        Some(seed) => {
            let mut m = anygs2mesh::synth::sheet::sheet_mesh(seed.map_err(anyhow::Error::msg)?, 128);
            photo::normalize_mesh(&mut m);
            m
        }
        None if a.mesh == "sample" => anygs2mesh::synth::photo_sample_ground_truth(),
        None => {
            let mut m = read_mesh(Path::new(&a.mesh))?;
            photo::normalize_mesh(&mut m);
            m
        }
    };
    let spec = PhotoSpec { views: a.views, width, height, seed: a.train.seed, backdrop: !a.no_backdrop, ..Default::default() };
    let cams = photo::photo_cameras(&spec);
    let out = &a.out;
    let images = out.join("images");
    let depth_dir = out.join("depth");
    std::fs::create_dir_all(&images).with_context(|| format!("creating {}", images.display()))?;
    std::fs::create_dir_all(&depth_dir)?;
    // A stamp of what was rendered: rerunning with the same settings skips rendering.
    let stamp =
        serde_json::json!({"mesh": a.mesh, "views": a.views, "width": width, "height": height, "seed": a.train.seed, "backdrop": spec.backdrop, "version": 1})
            .to_string();
    let stamp_path = out.join("render.json");
    let rendered = std::fs::read_to_string(&stamp_path).ok().as_deref() == Some(stamp.as_str());
    if !rendered {
        let room = photo::room_mesh();
        let (tex_obj, tex_room) = photo::scene_textures(a.train.seed);
        let mut surfaces = vec![Surface { mesh: &object, texture: tex_obj, specular: 0.35, is_object: true }];
        if spec.backdrop {
            surfaces.push(Surface { mesh: &room, texture: tex_room, specular: 0.0, is_object: false });
        }
        let t = Instant::now();
        let bar = ProgressBar::new(cams.len() as u64);
        bar.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} views rendered {elapsed_precise}").unwrap());
        for cam in &cams {
            let v = photo::render_view(&surfaces, cam);
            let bytes: Vec<u8> = v.rgb.iter().map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
            let png = images.join(format!("{}.png", cam.name));
            let mut buf = std::io::Cursor::new(Vec::new());
            image::write_buffer_with_format(&mut buf, &bytes, width, height, image::ColorType::Rgb8, image::ImageFormat::Png)?;
            anygs2mesh::error::write_atomic(&png, buf.get_ref())?;
            write_npy_f32(&depth_dir.join(format!("{}.npy", cam.name)), &[height as usize, width as usize], &v.depth)?;
            write_npy_f32(&depth_dir.join(format!("{}_object.npy", cam.name)), &[height as usize, width as usize], &v.object_coverage)?;
            bar.inc(1);
        }
        bar.finish_and_clear();
        write_cameras_json(&cams, &out.join("cameras.json"))?;
        write_mesh(&object, &out.join("gt.obj"))?;
        // The same object as mesh-to-splat disks, for comparison with the fitted scene.
        write_inria_ply(&photo::mesh_to_splat(&object, &tex_obj, 100_000, a.train.seed), &out.join("mesh2splat.ply"))?;
        anygs2mesh::error::write_atomic(&stamp_path, stamp.as_bytes())?;
        eprintln!("rendered {} views of {}x{} in {:.1} s into {}", cams.len(), width, height, t.elapsed().as_secs_f64(), out.display());
    } else {
        eprintln!("views already rendered in {} (same settings)", out.display());
    }
    if a.render_only {
        return Ok(());
    }
    let cams: Vec<Camera> = load_cameras(&out.join("cameras.json"))?;
    let background = parse_rgb(&a.train.background)?;
    let views = load_views(&images, &cams, background)?;
    let scene_path = out.join("scene.ply");
    let (init, desc) = initial_gaussians(&views, None, None, &a.train)?;
    train(&views, init, &desc, &a.train, &scene_path)
}
