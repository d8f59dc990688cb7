//! Training samples from fitted photometric scenes (`photo-scene` folders, e.g. made by
//! `scripts/gen-fitted-scenes.sh`): rendering-oriented 3DGS with haze, floaters and a
//! background, whose geometry is known exactly. A folder holds `scene.ply` (the fit),
//! `cameras.json` (the views it was fitted on, in capture order) and `depth/NAME.npy`
//! (ground-truth z-depth of every view, object and room).
//!
//! A sample is a causal run of consecutive views of one scene (the order they were
//! captured in, so neighbours overlap as in a live stream); which scene and where the run
//! starts are pure functions of `(seed, index)`.

use super::raster::GroundTruth;
use crate::camera::{Camera, load_cameras};
use crate::depth::normals::{NormalFrame, normals_from_depth};
use crate::error::{Error, Result};
use crate::render::read_npy_f32;
use crate::scene::{GaussianScene, LoadOptions, load_scene};
use rand::Rng;
use std::path::{Path, PathBuf};

/// One fitted scene in memory.
#[derive(Debug, Clone)]
pub struct FittedScene {
    pub dir: PathBuf,
    pub scene: GaussianScene,
    pub cameras: Vec<Camera>,
    /// Ground-truth z-depth per camera (`H x W`, 0 = nothing).
    pub depth: Vec<Vec<f32>>,
}

impl FittedScene {
    /// Loads a `photo-scene` folder; errors name the file and what is missing.
    pub fn load(dir: &Path) -> Result<Self> {
        let ply = dir.join("scene.ply");
        if !ply.is_file() {
            return Err(Error::input(&ply, "not found: not a fitted scene folder (run photo-scene or scripts/gen-fitted-scenes.sh first)"));
        }
        let (scene, _) = load_scene(&ply, LoadOptions::default())?;
        let cameras = load_cameras(&dir.join("cameras.json"))?;
        if cameras.len() < 2 {
            return Err(Error::input(dir.join("cameras.json"), format!("{} camera(s), a training sample needs at least 2", cameras.len())));
        }
        let mut depth = Vec::with_capacity(cameras.len());
        for c in &cameras {
            let p = dir.join("depth").join(format!("{}.npy", c.name));
            let (shape, d) = read_npy_f32(&p)?;
            if shape != [c.height as usize, c.width as usize] {
                return Err(Error::input(&p, format!("ground-truth depth of shape {shape:?}, camera '{}' is {}x{} (W x H)", c.name, c.width, c.height)));
            }
            depth.push(d.into_iter().map(|v| if v.is_finite() && v > 0.0 { v } else { 0.0 }).collect());
        }
        Ok(FittedScene { dir: dir.to_path_buf(), scene, cameras, depth })
    }
}

/// A sample: views `first, first + stride, ...` of scene `scene` (wrapping around).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FittedPick {
    pub scene: usize,
    pub views: Vec<usize>,
}

/// Which scene and views sample `index` uses: `views` consecutive cameras (stride 1 or 2)
/// from a random start.
pub fn pick(scenes: &[FittedScene], views: (usize, usize), seed: u64, index: u64) -> FittedPick {
    let mut rng = super::data::sample_rng(super::data::Split::Train, seed ^ 0x66_69_74, index);
    let scene = rng.random_range(0..scenes.len());
    let n = scenes[scene].cameras.len();
    let count = rng.random_range(views.0..=views.1).clamp(2, n);
    let stride = if n >= 2 * count { rng.random_range(1..=2) } else { 1 };
    let first = rng.random_range(0..n);
    FittedPick { scene, views: (0..count).map(|k| (first + k * stride) % n).collect() }
}

/// Ground truth of one view: the depth and camera-frame normals derived from it.
pub fn ground_truth(s: &FittedScene, view: usize) -> GroundTruth {
    let cam = &s.cameras[view];
    let depth = s.depth[view].clone();
    let normal = normals_from_depth(cam, &depth, NormalFrame::Camera);
    GroundTruth { depth, normal }
}

/// Every folder under `root` (one level) that holds a finished fit (`scene.ply`), sorted.
pub fn find_scenes(root: &Path) -> Result<Vec<PathBuf>> {
    let mut out = vec![];
    for e in std::fs::read_dir(root).map_err(|e| Error::io(root, e))? {
        let p = e.map_err(|e| Error::io(root, e))?.path();
        if p.join("scene.ply").is_file() && p.join("cameras.json").is_file() {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{Mat3, Vec3};

    fn fake(n: usize) -> FittedScene {
        let cam = |i: usize| Camera::from_cam_to_world(format!("v{i}"), 8, 6, [8.0, 8.0, 4.0, 3.0], Mat3::IDENTITY, Vec3::new(i as f32, 0.0, 0.0));
        FittedScene { dir: PathBuf::new(), scene: GaussianScene::default(), cameras: (0..n).map(cam).collect(), depth: vec![vec![1.0; 48]; n] }
    }

    #[test]
    fn picks_are_reproducible_consecutive_runs() {
        let scenes = vec![fake(64), fake(10)];
        for i in 0..50 {
            let p = pick(&scenes, (8, 12), 3, i);
            assert_eq!(p, pick(&scenes, (8, 12), 3, i));
            let n = scenes[p.scene].cameras.len();
            assert!((2..=12).contains(&p.views.len()) && p.views.len() <= n);
            let step = (p.views[1] + n - p.views[0]) % n;
            assert!(step == 1 || step == 2);
            assert!(p.views.windows(2).all(|w| (w[1] + n - w[0]) % n == step));
        }
        assert_ne!((0..20).map(|i| pick(&scenes, (8, 12), 3, i)).collect::<Vec<_>>(), (0..20).map(|i| pick(&scenes, (8, 12), 4, i)).collect::<Vec<_>>());
    }
}
