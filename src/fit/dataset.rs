//! Training views for fitting: cameras paired with their images, found by the cameras'
//! image names (INRIA `img_name`, COLMAP `images.txt` names, `transforms.json`
//! `file_path`), with or without an extension.

use crate::camera::Camera;
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

/// Extensions tried when a camera's name has none (or names a file that is missing).
const EXTENSIONS: [&str; 6] = ["png", "jpg", "jpeg", "PNG", "JPG", "JPEG"];

/// One training view: its camera and its image (linear `[0, 1]` RGB, `H x W x 3`).
#[derive(Debug, Clone)]
pub struct FitView {
    pub camera: Camera,
    pub image: Vec<f32>,
    /// Where the image came from.
    pub path: PathBuf,
}

/// Finds the image file of camera `name` in `dir`.
pub fn find_image(dir: &Path, name: &str) -> Option<PathBuf> {
    let rel = name.trim_start_matches("./");
    let stem_of = |p: &Path| p.with_extension("");
    let mut candidates: Vec<PathBuf> = vec![dir.join(rel)];
    let base = Path::new(rel).file_name().map(PathBuf::from);
    if let Some(b) = &base {
        candidates.push(dir.join(b));
    }
    for c in candidates.clone() {
        for ext in EXTENSIONS {
            candidates.push(c.with_extension(ext));
            candidates.push(stem_of(&c).with_extension(ext));
            // A name with dots that are not an extension (r_0.5): append instead.
            let mut s = c.clone().into_os_string();
            s.push(".");
            s.push(ext);
            candidates.push(PathBuf::from(s));
        }
    }
    candidates.into_iter().find(|p| p.is_file())
}

/// Decodes an image to linear RGB in `[0, 1]`; an alpha channel is composited over
/// `background` (RGBA captures such as NeRF-synthetic renders).
pub fn load_image(path: &Path, background: [f32; 3]) -> Result<(u32, u32, Vec<f32>)> {
    let img = image::open(path).map_err(|e| Error::input(path, format!("cannot read image: {e}")))?;
    let (w, h) = (img.width(), img.height());
    let has_alpha = img.color().has_alpha();
    let rgba = img.into_rgba32f();
    let mut out = Vec::with_capacity((w * h * 3) as usize);
    for p in rgba.pixels() {
        let a = if has_alpha { p[3].clamp(0.0, 1.0) } else { 1.0 };
        for c in 0..3 {
            out.push(p[c].clamp(0.0, 1.0) * a + background[c] * (1.0 - a));
        }
    }
    Ok((w, h, out))
}

/// Pairs every camera with its image in `dir`. Errors name the camera and the file:
/// a missing image, an unreadable one, or one whose size differs from the camera's.
pub fn load_views(dir: &Path, cameras: &[Camera], background: [f32; 3]) -> Result<Vec<FitView>> {
    if !dir.is_dir() {
        return Err(Error::input(dir, "not a folder of images"));
    }
    if cameras.len() < 2 {
        return Err(Error::input(dir, format!("fitting needs at least two views, the cameras give {}", cameras.len())));
    }
    // Two cameras with one name would train two poses on one image.
    let mut seen = std::collections::HashMap::new();
    for (i, cam) in cameras.iter().enumerate() {
        if let Some(j) = seen.insert(cam.name.as_str(), i) {
            return Err(Error::input(dir, format!("cameras {j} and {i} are both named '{}': each view needs its own image", cam.name)));
        }
    }
    let mut views = Vec::with_capacity(cameras.len());
    for cam in cameras {
        let path = find_image(dir, &cam.name)
            .ok_or_else(|| Error::input(dir, format!("no image for camera '{}' (tried the name with and without .png/.jpg/.jpeg)", cam.name)))?;
        let (w, h, image) = load_image(&path, background)?;
        if (w, h) != (cam.width, cam.height) {
            return Err(Error::input(&path, format!("image is {w}x{h} but camera '{}' is {}x{}", cam.name, cam.width, cam.height)));
        }
        views.push(FitView { camera: cam.clone(), image, path });
    }
    Ok(views)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn images_are_found_with_or_without_extension() {
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(d.path().join("train")).unwrap();
        for f in ["a.png", "train/r_0.png", "c.JPG"] {
            std::fs::write(d.path().join(f), b"x").unwrap();
        }
        assert_eq!(find_image(d.path(), "a"), Some(d.path().join("a.png")));
        assert_eq!(find_image(d.path(), "a.png"), Some(d.path().join("a.png")));
        assert_eq!(find_image(d.path(), "a.jpg"), Some(d.path().join("a.png")));
        assert_eq!(find_image(d.path(), "./train/r_0"), Some(d.path().join("train/r_0.png")));
        assert_eq!(find_image(d.path(), "c"), Some(d.path().join("c.JPG")));
        assert_eq!(find_image(d.path(), "missing"), None);
    }
}
