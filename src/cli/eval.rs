//! `eval`: a mesh against its ground truth, with the ground truth brought into the
//! prediction's frame by hand-written steps, a saved transform file or an estimated
//! alignment; F-scores at several thresholds; error meshes and a Rerun recording of them.

use anygs2mesh::error::write_atomic;
use anygs2mesh::eval::{
    AlignMode, AlignSettings, Alignment, Distances, ErrorColormap, FScore, MeshTransform, TransformFile, align, apply_matrix, crop_to_box, error_colored,
    padded_bounds, vertex_distances,
};
use anygs2mesh::fusion::{Mesh, read_mesh, write_mesh};
use anyhow::{Context, Result, bail};
use clap::Args;
use glam::DMat4;
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct EvalArgs {
    /// The mesh to evaluate (PLY or OBJ).
    pub pred: PathBuf,
    /// Ground-truth mesh (PLY or OBJ).
    #[arg(long)]
    pub gt: PathBuf,
    /// Transform applied to the ground truth, in order: unit-bbox, scale:S, diag:A,B,C,
    /// translate:X,Y,Z, matrix:(16 numbers, row-major), or a transform file written by
    /// --save-transform. Applied before --align.
    #[arg(long = "gt-transform", allow_hyphen_values = true)]
    pub gt_transform: Vec<MeshTransform>,
    /// Estimate the transform taking the ground truth into the prediction's frame: principal
    /// axes (24 proper rotations tried) refined by point-to-point ICP. Assumes both meshes
    /// show the same object; for a prediction with a backdrop give a rough --gt-transform
    /// and use --icp alone.
    #[arg(long, value_enum, default_value_t = AlignMode::None)]
    pub align: AlignMode,
    /// Refine the alignment by point-to-plane ICP to convergence (rigid unless --align
    /// similarity).
    #[arg(long)]
    pub icp: bool,
    /// Write the whole ground-truth transform (the --gt-transform steps and the alignment)
    /// as a JSON file that --gt-transform FILE reads back.
    #[arg(long, value_name = "FILE")]
    pub save_transform: Option<PathBuf>,
    /// F-score threshold, scene units of the prediction (the JSON's top-level precision,
    /// recall and fscore are at this threshold).
    #[arg(long, default_value_t = 0.01, allow_hyphen_values = true)]
    pub threshold: f32,
    /// More F-score thresholds, comma-separated (e.g. 0.002,0.005,0.01): a table and the
    /// JSON's `fscores` (ascending, --threshold included); one measurement serves them all.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub thresholds: Vec<f32>,
    /// Samples per mesh.
    #[arg(long, default_value_t = 200_000)]
    pub samples: usize,
    /// Score only the prediction inside the ground truth's bounding box grown by MARGIN x
    /// its longest side (DTU-style object mask; drops the backdrop of photometric scenes).
    /// Applied after the alignment.
    #[arg(long, value_name = "MARGIN", allow_hyphen_values = true)]
    pub crop_to_gt: Option<f32>,
    /// Measure completeness (and recall) only over the ground truth these cameras saw
    /// (any format --cameras reads; in the prediction's frame, after --gt-transform and
    /// the alignment): a z-buffer of the ground truth per camera at its resolution decides
    /// what is visible (DTU-style observation mask; the underside of an object filmed from
    /// above no longer counts against every method). Accuracy stays against the whole
    /// ground truth.
    #[arg(long, value_name = "CAMERAS")]
    pub seen_from: Option<PathBuf>,
    /// Write the prediction coloured by its distance to the ground truth (precision) to
    /// OUT.ply, and the ground truth coloured by its distance to the prediction (recall)
    /// to OUT.gt.ply beside it; viridis from 0 to the threshold, red beyond.
    #[arg(long, value_name = "OUT.ply")]
    pub error_mesh: Option<PathBuf>,
    /// Log both error meshes, the colour scale as a legend and the metrics to a Rerun
    /// recording.
    #[arg(long, value_name = "OUT.rrd")]
    pub rrd: Option<PathBuf>,
    /// Print only the JSON line on stdout (no metrics table on stderr; progress notes stay).
    #[arg(long)]
    pub json: bool,
}

/// The JSON line: the report at `--threshold`, every F-score, the alignment.
#[derive(Serialize)]
struct EvalOutput {
    #[serde(flatten)]
    report: anygs2mesh::eval::EvalReport,
    fscores: Vec<FScore>,
    #[serde(skip_serializing_if = "Option::is_none")]
    alignment: Option<AlignmentOutput>,
}

#[derive(Serialize)]
struct AlignmentOutput {
    mode: AlignMode,
    icp: bool,
    /// The whole ground-truth transform, row-major 4x4 (ground truth -> prediction).
    matrix: [[f64; 4]; 4],
    /// The estimated part's uniform scale.
    scale: f64,
    rotation_deg: f64,
    rms: f64,
    median: f64,
    inlier_fraction: f64,
    candidates: usize,
    iterations: usize,
    converged: bool,
}

/// The error-mesh path for the ground truth beside `out`: `err.ply` -> `err.gt.ply`.
pub fn gt_error_path(out: &Path) -> PathBuf {
    let stem = out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "error".into());
    let ext = out.extension().map(|e| e.to_string_lossy().into_owned()).unwrap_or_else(|| "ply".into());
    out.with_file_name(format!("{stem}.gt.{ext}"))
}

/// The most surface samples `eval` draws per mesh (about 1.6 GB of points and distances).
const MAX_SAMPLES: usize = 50_000_000;

fn check_args(a: &EvalArgs) -> Result<Vec<f32>> {
    if a.samples == 0 {
        bail!("--samples 0: at least one sample per mesh is needed");
    }
    if a.samples > MAX_SAMPLES {
        bail!("--samples {}: at most {MAX_SAMPLES} per mesh (each sample holds a point and its distance; 1M already measures Chamfer to 4 digits)", a.samples);
    }
    let mut thresholds = a.thresholds.clone();
    thresholds.push(a.threshold);
    thresholds.sort_by(f32::total_cmp);
    thresholds.dedup();
    if let Some(t) = thresholds.iter().find(|t| !(t.is_finite() && **t > 0.0)) {
        bail!("F-score threshold {t}: thresholds must be finite and > 0 (scene units)");
    }
    if let Some(m) = a.crop_to_gt
        && !(m >= 0.0 && m.is_finite())
    {
        bail!("--crop-to-gt {m}: the margin must be a finite fraction >= 0");
    }
    for p in [&a.error_mesh, &a.rrd, &a.save_transform].into_iter().flatten() {
        if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty())
            && !dir.is_dir()
        {
            bail!("{}: the folder {} does not exist", p.display(), dir.display());
        }
    }
    Ok(thresholds)
}

/// Runs `eval`.
pub fn run_eval(a: &EvalArgs) -> Result<()> {
    let thresholds = check_args(a)?;
    let cameras = a.seen_from.as_deref().map(anygs2mesh::camera::load_cameras).transpose()?;
    let mut pred = read_mesh(&a.pred)?;
    let mut gt = read_mesh(&a.gt)?;
    let mut total = DMat4::IDENTITY;
    for t in &a.gt_transform {
        total = t.apply(&mut gt) * total;
    }
    let alignment = if a.align != AlignMode::None || a.icp {
        let s = AlignSettings { mode: a.align, icp: a.icp, ..Default::default() };
        let al = align(&gt, &pred, &s).context("aligning the ground truth to the prediction")?;
        let m = al.transform.to_mat4();
        apply_matrix(&mut gt, &m);
        total = m * total;
        describe_alignment(&al);
        Some(al)
    } else {
        None
    };
    if let Some(path) = &a.save_transform {
        let mut f = TransformFile::new(&total);
        if let Some(al) = &alignment {
            f.scale = Some(al.transform.scale);
            f.align = Some(format!("{:?}", a.align).to_lowercase());
            f.icp = Some(a.icp);
            f.rms = Some(al.rms);
        }
        f.write(path)?;
        eprintln!("wrote the ground-truth transform to {} (read it back with --gt-transform {})", path.display(), path.display());
    }
    if let Some(m) = a.crop_to_gt {
        let (lo, hi) = padded_bounds(&gt, m);
        let before = pred.triangles.len();
        pred = crop_to_box(&pred, lo, hi);
        eprintln!("cropped the prediction to the ground truth's box + {m}: {} of {before} triangles kept", pred.triangles.len());
    }
    let d = match &cameras {
        Some(cams) => {
            let d = Distances::measure_seen(&pred, &gt, a.samples, 7, cams);
            eprintln!("completeness over the ground truth {} cameras saw: {:.1} % of its surface", cams.len(), 100.0 * d.gt_seen_fraction.unwrap_or(0.0));
            d
        }
        None => Distances::measure(&pred, &gt, a.samples, 7),
    };
    let report = d.report(a.threshold);
    let fscores: Vec<FScore> = thresholds.iter().map(|&t| d.fscore(t)).collect();
    if !a.json {
        eprintln!(
            "accuracy {:.5}  completeness {:.5}  chamfer {:.5}  precision {:.4}  recall {:.4}  F-score@{} {:.4}",
            report.accuracy, report.completeness, report.chamfer, report.precision, report.recall, report.threshold, report.fscore
        );
        if fscores.len() > 1 {
            eprintln!("{:>10}  {:>9}  {:>9}  {:>9}", "threshold", "precision", "recall", "F-score");
            for f in &fscores {
                eprintln!("{:>10}  {:>9.4}  {:>9.4}  {:>9.4}", f.threshold, f.precision, f.recall, f.fscore);
            }
        }
    }
    if a.error_mesh.is_some() || a.rrd.is_some() {
        write_error_pictures(a, &pred, &gt, &report)?;
    }
    let out = EvalOutput { report, fscores, alignment: alignment.map(|al| alignment_output(a, &al, &total)) };
    println!("{}", serde_json::to_string(&out)?);
    Ok(())
}

fn alignment_output(a: &EvalArgs, al: &Alignment, total: &DMat4) -> AlignmentOutput {
    AlignmentOutput {
        mode: a.align,
        icp: a.icp,
        matrix: TransformFile::new(total).matrix,
        scale: al.transform.scale,
        rotation_deg: al.transform.angle().to_degrees(),
        rms: al.rms,
        median: al.median,
        inlier_fraction: al.inlier_fraction,
        candidates: al.candidates,
        iterations: al.iterations,
        converged: al.converged,
    }
}

fn describe_alignment(al: &Alignment) {
    let t = &al.transform;
    eprintln!(
        "aligned the ground truth: scale {:.6}, rotation {:.3} deg, translation [{:.5}, {:.5}, {:.5}]; inlier RMS {:.6}, median {:.6}, {:.1} % inliers, {} iterations{}",
        t.scale,
        t.angle().to_degrees(),
        t.translation.x,
        t.translation.y,
        t.translation.z,
        al.rms,
        al.median,
        100.0 * al.inlier_fraction,
        al.iterations,
        if al.converged { "" } else { " (not converged: iteration cap)" }
    );
    if al.inlier_fraction < 0.5 {
        eprintln!("warning: under half the ground truth matches the prediction: the alignment is likely wrong (a backdrop or another object?)");
    }
}

/// The error meshes (precision: prediction coloured by distance to the ground truth;
/// recall: the other way) to PLY files and/or a Rerun recording. Every file is written
/// to a temporary name and renamed.
fn write_error_pictures(a: &EvalArgs, pred: &Mesh, gt: &Mesh, report: &anygs2mesh::eval::EvalReport) -> Result<()> {
    let map = ErrorColormap { threshold: a.threshold };
    let samples = a.samples.min(200_000);
    let precision = error_colored(pred, &vertex_distances(pred, gt, samples, 17), &map);
    let recall = error_colored(gt, &vertex_distances(gt, pred, samples, 19), &map);
    if let Some(out) = &a.error_mesh {
        let gt_out = gt_error_path(out);
        write_mesh(&precision, out)?;
        write_mesh(&recall, &gt_out)?;
        eprintln!("wrote {} (prediction by distance to the ground truth) and {} (ground truth by distance to the prediction)", out.display(), gt_out.display());
    }
    if let Some(rrd) = &a.rrd {
        let bytes = anygs2mesh::viz::error_recording(&precision, &recall, &map, &metrics_markdown(report))?;
        write_atomic(rrd, &bytes)?;
        eprintln!("wrote {} (open it with `rerun {}`)", rrd.display(), rrd.display());
    }
    Ok(())
}

fn metrics_markdown(r: &anygs2mesh::eval::EvalReport) -> String {
    format!(
        "| metric | value |\n|---|---|\n| accuracy (mean, pred -> GT) | {:.6} |\n| completeness (mean, GT -> pred) | {:.6} |\n| Chamfer | {:.6} |\n| precision @ {} | {:.4} |\n| recall @ {} | {:.4} |\n| F-score @ {} | {:.4} |\n",
        r.accuracy, r.completeness, r.chamfer, r.threshold, r.precision, r.threshold, r.recall, r.threshold, r.fscore
    )
}
