//! Training samples from fitted photometric scenes (`photo-scene` folders, e.g. made by
//! `scripts/gen-fitted-scenes.sh`): rendering-oriented 3DGS with haze, floaters and a
//! background, whose geometry is known exactly. A folder holds `scene.ply` (the fit),
//! `cameras.json` (the views it was fitted on, in capture order) and `depth/NAME.npy`
//! (ground-truth z-depth of every view, object and room), and `gt.obj` (the object's
//! mesh, whose box is what the evaluation scores: [`ObjectBox`]).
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
use glam::Vec3;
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
    /// The object's box (from `gt.obj`; `None` in a folder without one).
    pub object: Option<ObjectBox>,
}

/// The margin around the object's box, as a fraction of its longest side: the crop the
/// fitted-scene evaluation scores (`eval --crop-to-gt 0.05`, `scripts/eval-fitted.sh`).
pub const OBJECT_MARGIN: f32 = 0.05;

/// The object of a fitted scene as the evaluation sees it: its axis-aligned box grown by
/// [`OBJECT_MARGIN`] (scene units), and its longest side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectBox {
    pub lo: Vec3,
    pub hi: Vec3,
    pub size: f32,
}

impl ObjectBox {
    /// The padded box of `mesh`; `None` for a mesh without vertices or with non-finite ones.
    pub fn of_mesh(mesh: &crate::fusion::Mesh) -> Option<Self> {
        if mesh.positions.is_empty() || mesh.positions.iter().any(|p| !p.is_finite()) {
            return None;
        }
        let (lo, hi) = crate::eval::padded_bounds(mesh, OBJECT_MARGIN);
        let size = (hi - lo).max_element() / (1.0 + 2.0 * OBJECT_MARGIN);
        Some(ObjectBox { lo, hi, size })
    }

    /// Whether world point `p` lies in the box (faces included).
    pub fn contains(&self, p: Vec3) -> bool {
        p.cmpge(self.lo).all() && p.cmple(self.hi).all()
    }

    /// `H x W` plane of `cam`: 1 where the point at the ground-truth depth `gt` or at the
    /// judged depth `judged` (z-depths, 0 = none) lies in the box, else 0. These are the
    /// pixels whose depth can land in the scored part of the mesh: the object's own, and
    /// floaters in front of the room that hang inside the box.
    pub fn region(&self, cam: &Camera, gt: &[f32], judged: &[f32]) -> Vec<f32> {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let mut out = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let k = y * w + x;
                let ray = cam.ray_cam(x as f32 + 0.5, y as f32 + 0.5);
                let inside = |d: f32| d > 0.0 && d.is_finite() && self.contains(cam.to_world(ray * d));
                if inside(gt[k]) || inside(judged[k]) {
                    out[k] = 1.0;
                }
            }
        }
        out
    }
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
        let gt = dir.join("gt.obj");
        let object = if gt.is_file() {
            let mesh = crate::fusion::read_mesh(&gt)?;
            Some(ObjectBox::of_mesh(&mesh).ok_or_else(|| Error::input(&gt, "no finite vertices: the object's box is undefined"))?)
        } else {
            None
        };
        Ok(FittedScene { dir: dir.to_path_buf(), scene, cameras, depth, object })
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
    use glam::Mat3;

    fn fake(n: usize) -> FittedScene {
        let cam = |i: usize| Camera::from_cam_to_world(format!("v{i}"), 8, 6, [8.0, 8.0, 4.0, 3.0], Mat3::IDENTITY, Vec3::new(i as f32, 0.0, 0.0));
        FittedScene { dir: PathBuf::new(), scene: GaussianScene::default(), cameras: (0..n).map(cam).collect(), depth: vec![vec![1.0; 48]; n], object: None }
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

    #[test]
    fn the_object_region_holds_the_pixels_whose_truth_or_judged_depth_is_in_the_box() {
        // A unit cube at z in [4, 5] in front of a camera at the origin looking down +z.
        let cube = crate::fusion::Mesh {
            positions: vec![Vec3::new(-0.5, -0.5, 4.0), Vec3::new(0.5, 0.5, 5.0), Vec3::new(0.5, -0.5, 4.5)],
            triangles: vec![[0, 1, 2]],
            ..Default::default()
        };
        let b = ObjectBox::of_mesh(&cube).unwrap();
        assert!((b.size - 1.0).abs() < 1e-6 && (b.lo - Vec3::new(-0.55, -0.55, 3.95)).length() < 1e-6);
        let cam = Camera::from_cam_to_world("c".into(), 8, 6, [8.0, 8.0, 4.0, 3.0], Mat3::IDENTITY, Vec3::ZERO);
        let n = 48;
        // Truth on the cube's face (z = 4) for every pixel: all in the box (the image spans
        // x, y in [-2, 2] at z = 4, the box [-0.55, 0.55]: only the central pixels).
        let on_face = ObjectBox { lo: Vec3::new(-10.0, -10.0, 3.95), hi: Vec3::new(10.0, 10.0, 5.05), size: 1.0 };
        assert!(on_face.region(&cam, &vec![4.0; n], &vec![0.0; n]).iter().all(|&r| r == 1.0));
        let r = b.region(&cam, &vec![4.0; n], &vec![0.0; n]);
        assert_eq!(r.iter().filter(|&&v| v == 1.0).count(), 4, "{r:?}");
        // Truth on a far wall, the judged depth a floater inside the box: judged.
        let r = b.region(&cam, &vec![9.0; n], &vec![4.5; n]);
        assert_eq!(r.iter().filter(|&&v| v == 1.0).count(), 4);
        // Both far: nothing judged; no depth at all: nothing judged.
        assert!(b.region(&cam, &vec![9.0; n], &vec![9.0; n]).iter().all(|&v| v == 0.0));
        assert!(b.region(&cam, &vec![0.0; n], &vec![f32::NAN; n]).iter().all(|&v| v == 0.0));
        assert!(ObjectBox::of_mesh(&crate::fusion::Mesh::default()).is_none());
    }
}
