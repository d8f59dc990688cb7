//! The region of interest: where the cameras look, meshed at full resolution; and what
//! happens to everything outside it (the background).
//!
//! Real captures have Gaussians far beyond the object (walls, sky, floaters), so the
//! robust bounds of all Gaussians are a poor guide to where detail is wanted. By default
//! the region comes from the cameras: if their optical axes converge
//! ([`AxesFocus::converges`]), it is the cube around the point they converge on whose
//! radius covers the surfaces they see at their image centres (median depth of a
//! low-resolution render, the central half of each image side); if they face outward (a
//! room scanned from inside) or see nothing there, the Gaussians' 1 %-trimmed bounds. The
//! voxel is `extent / 512` of the region, half the cameras' pixel there on a
//! rendering-oriented splat ([`crate::stream::resolution`]), and [`Background`] says what
//! the grid does outside it.
//!
//! A live stream knows only the views that came: it holds its first few and chooses the
//! same way from their own priors ([`RegionOfInterest::from_views`]); when they cannot
//! place a meeting point, the first view's central surfaces decide
//! ([`RegionOfInterest::from_view`]) and the region grows with later views.

use crate::camera::{AxesFocus, Camera, optical_axes_focus};
use crate::fusion::GridSpace;
use crate::render::{RenderSettings, render};
use crate::scene::GaussianScene;
use glam::Vec3;
use rayon::prelude::*;

/// Which evidence the region of interest comes from (`--bounds-from`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BoundsFrom {
    /// The cameras when their axes converge and they see surfaces, else the Gaussians.
    #[default]
    Auto,
    /// The cameras; falls back to the Gaussians (saying why) only when the cameras see
    /// no surface near their image centres.
    Cameras,
    /// The Gaussians' 1 %-trimmed bounds.
    Gaussians,
}

/// What the volume does outside the region of interest (`--background`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Background {
    /// One resolution everywhere: the background at full resolution (memory grows with
    /// it; the block budget may stop the run).
    Keep,
    /// A contracted grid ([`GridSpace::Contracted`]): full resolution inside, the voxel
    /// growing with distance outside, everything meshed in one seamless grid.
    #[default]
    Coarse,
    /// Nothing outside the region is integrated or meshed.
    Drop,
}

/// How a session chooses its region: `given` (`--bounds`) wins over `from`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BoundsPolicy {
    pub from: BoundsFrom,
    pub given: Option<(Vec3, Vec3)>,
    pub background: Background,
}

/// Where a region of interest came from, for the user to check.
#[derive(Debug, Clone, PartialEq)]
pub enum RoiSource {
    /// `--bounds`.
    Given,
    /// The cameras: where their axes meet, and the surface points seen at the image
    /// centres that set the radius.
    Cameras { focus: Vec3, cameras: usize, points: usize },
    /// The first view of a live stream (when its first views cannot place where their
    /// axes meet, or it decides from one).
    FirstView { camera: String, points: usize },
    /// The Gaussians' trimmed bounds, and why the cameras were not used.
    Gaussians { reason: String },
    /// The first view's depth range (a stream without a scene whose view shows no
    /// surface near its centre).
    DepthRange,
    /// A live region grown (same centre, larger cube) after `view` views, to hold what
    /// the views so far see near their image centres; `from` is where it started.
    Grown { views: u64, from: Box<RoiSource> },
}

/// An axis-aligned box, scene units, with its origin.
#[derive(Debug, Clone, PartialEq)]
pub struct RegionOfInterest {
    pub lo: Vec3,
    pub hi: Vec3,
    pub source: RoiSource,
}

/// Fewer surface points than this and the cameras are not trusted.
const MIN_POINTS: usize = 64;
/// Renders for the region use at most this many cameras, at most this many pixels a side.
const MAX_CAMERAS: usize = 32;
const MAX_SIDE: u32 = 96;
/// The region's radius is read from the central `1 / CENTRAL_FRACTION` of each image
/// side (the half): the centres alone of an elongated object, or of one seen from a few
/// views, cover too little of it (measured on the training fitted scenes, README, Results,
/// the nineteenth session's "the voxel follows the splat").
const CENTRAL_FRACTION: usize = 2;
/// Live views place their axes' meeting point only when their centres spread over at
/// least this fraction of the viewing distance ([`RegionOfInterest::from_views`]).
pub const MIN_BASELINE: f32 = 0.1;

impl RegionOfInterest {
    /// Longest side (scene units).
    pub fn extent(&self) -> f32 {
        (self.hi - self.lo).max_element()
    }

    pub fn centre(&self) -> Vec3 {
        (self.lo + self.hi) * 0.5
    }

    /// The grid space for `background`: a contracted grid is centred on the region with
    /// the half of its longest side as radius (a cube of full resolution that holds the
    /// box).
    pub fn grid_space(&self, background: Background) -> GridSpace {
        match background {
            Background::Keep => GridSpace::Uniform,
            Background::Coarse => GridSpace::Contracted { centre: self.centre(), radius: 0.5 * self.extent().max(1e-6) },
            Background::Drop => GridSpace::Cropped { lo: self.lo, hi: self.hi },
        }
    }

    /// A few words for where the region came from (labels, e.g. in the Rerun viewer).
    pub fn source_name(&self) -> &'static str {
        match self.source {
            RoiSource::Given => "--bounds",
            RoiSource::Cameras { .. } => "from the cameras",
            RoiSource::FirstView { .. } => "from the first view",
            RoiSource::Gaussians { .. } => "the Gaussians' bounds",
            RoiSource::DepthRange => "the first view's depth range",
            RoiSource::Grown { .. } => "grown with the views",
        }
    }

    /// One line: the box, its extent and where it came from.
    pub fn describe(&self) -> String {
        let f = |v: Vec3| format!("[{:.4}, {:.4}, {:.4}]", v.x, v.y, v.z);
        let why = match &self.source {
            RoiSource::Given => "given by --bounds".to_string(),
            RoiSource::Cameras { focus, cameras, points } => {
                format!("from the cameras: {cameras} optical axes converge at {}, radius covering {points} surface points seen at the image centres", f(*focus))
            }
            RoiSource::FirstView { camera, points } => format!("from the first view '{camera}': {points} surface points near its image centre"),
            RoiSource::Gaussians { reason } => format!("the Gaussians' 1%-trimmed bounds ({reason})"),
            RoiSource::DepthRange => "the first view's depth range (no surface near its image centre)".into(),
            RoiSource::Grown { views, from } => format!("grown after {views} views to hold the surfaces they see near their image centres (started {})", {
                let start = RegionOfInterest { lo: self.lo, hi: self.hi, source: (**from).clone() };
                start.source_name()
            }),
        };
        format!("region of interest {} .. {} (extent {:.4}), {why}", f(self.lo), f(self.hi), self.extent())
    }

    /// The Gaussians' 1 %-trimmed bounds.
    pub fn from_gaussians(scene: &GaussianScene, reason: impl Into<String>) -> Self {
        let (lo, hi) = scene.robust_bounds(0.01);
        RegionOfInterest { lo, hi, source: RoiSource::Gaussians { reason: reason.into() } }
    }

    /// The region for a batch of known cameras, following `policy`.
    pub fn choose(scene: &GaussianScene, cameras: &[Camera], policy: &BoundsPolicy, render: &RenderSettings) -> Self {
        if let Some((lo, hi)) = policy.given {
            return RegionOfInterest { lo, hi, source: RoiSource::Given };
        }
        match policy.from {
            BoundsFrom::Gaussians => Self::from_gaussians(scene, "--bounds-from gaussians"),
            BoundsFrom::Cameras => Self::from_cameras(scene, cameras, render, false).unwrap_or_else(|why| Self::from_gaussians(scene, why)),
            BoundsFrom::Auto => Self::from_cameras(scene, cameras, render, true).unwrap_or_else(|why| Self::from_gaussians(scene, why)),
        }
    }

    /// The cube centred where the optical axes converge whose radius (max-norm) covers
    /// the median-depth surfaces the cameras see at their image centres: the 95th
    /// percentile of those points' distances, + 10 % (at most 32 cameras, rendered at most
    /// 96 px a side, the central half of each side). Points farther from the camera than
    /// the focus (+10 %) are background seen past the object and are ignored, as are
    /// points beyond 4 median distances. With `need_convergence`, cameras
    /// whose axes do not meet in front of them are refused. `Err` says why the cameras
    /// were not used.
    pub fn from_cameras(scene: &GaussianScene, cameras: &[Camera], settings: &RenderSettings, need_convergence: bool) -> Result<Self, String> {
        let Some(focus) = optical_axes_focus(cameras) else {
            return Err("no cameras".into());
        };
        if need_convergence && !focus.converges() {
            return Err(outward_reason(&focus));
        }
        let step = cameras.len().div_ceil(MAX_CAMERAS).max(1);
        let points: Vec<Vec3> = cameras
            .par_iter()
            .step_by(step)
            .flat_map_iter(|cam| {
                let small = downsized(cam);
                let r = render(scene, &small, settings);
                points_before_focus(&small, &r.depth_median, &r.mask, focus.point, CENTRAL_FRACTION)
            })
            .collect();
        Self::around_focus(&focus, &points)
    }

    /// The region of a live stream's first views, from their own priors (no scene
    /// needed): as [`RegionOfInterest::from_cameras`] chooses it for a batch, the cube
    /// centred where the views' optical axes converge whose radius covers the median-depth
    /// surfaces they see around their image centres, the background past the focus
    /// ignored: the central half of each side, subsampled to about 50 samples a side (a
    /// batch renders its cameras at 96 px a side). Each view is
    /// `(camera, median depth, mask)`, `H x W` maps. `Err` says why not: fewer than two
    /// views, axes that do not meet in front of the cameras, or cameras too close
    /// together to place the point they meet at (their centres must spread over at least
    /// [`MIN_BASELINE`] of the viewing distance: about 6 degrees of parallax), or too few
    /// surface points.
    pub fn from_views(views: &[(&Camera, &[f32], &[bool])]) -> Result<Self, String> {
        if views.len() < 2 {
            return Err(format!("{} view: no convergence point", views.len()));
        }
        let focus = optical_axes_focus(views.iter().map(|v| v.0)).ok_or("no cameras")?;
        if !focus.converges() {
            return Err(outward_reason(&focus));
        }
        let spread = camera_spread(views.iter().map(|v| v.0.centre()));
        if !(spread >= MIN_BASELINE * focus.median_distance) {
            return Err(format!(
                "the first {} cameras stand within {:.4} of each other, too close for where their axes meet ({:.4} away) to be placed",
                views.len(),
                spread,
                focus.median_distance
            ));
        }
        let points: Vec<Vec3> = views
            .iter()
            .flat_map(|(cam, depth, mask)| {
                let stride = (cam.width.max(cam.height) / MAX_SIDE).max(1) as usize;
                points_before_focus(cam, depth, mask, focus.point, CENTRAL_FRACTION).into_iter().step_by(stride * stride)
            })
            .collect();
        Self::around_focus(&focus, &points)
    }

    /// The cube centred on `focus` whose max-norm radius covers `points`
    /// ([`robust_radius`]); `Err` when too few points remain.
    fn around_focus(focus: &AxesFocus, points: &[Vec3]) -> Result<Self, String> {
        let radius =
            robust_radius(points, focus.point).ok_or_else(|| format!("the cameras see only {} surface points at their image centres", points.len()))?;
        Ok(RegionOfInterest {
            lo: focus.point - Vec3::splat(radius),
            hi: focus.point + Vec3::splat(radius),
            source: RoiSource::Cameras { focus: focus.point, cameras: focus.cameras, points: points.len() },
        })
    }

    /// The region for a live stream's first view (its camera and median depth, `0` =
    /// none): the box of its central surface points, grown to a cube of its longest
    /// side that extends behind the surface (a single view sees only the front of an
    /// object, which is about as deep as it is wide). `None` when it sees too little.
    pub fn from_view(camera: &Camera, depth: &[f32], mask: &[bool]) -> Option<Self> {
        let points = central_surface_points(camera, depth, mask, 2);
        let (lo, hi) = robust_box(&points, camera.centre())?;
        let side = (hi - lo).max_element();
        let forward = (camera.rotation.transpose() * Vec3::Z).normalize();
        let centre = (lo + hi) * 0.5 + forward * (0.5 * side - 0.5 * (hi - lo).dot(forward.abs()));
        Some(RegionOfInterest {
            lo: centre - Vec3::splat(0.5 * side),
            hi: centre + Vec3::splat(0.5 * side),
            source: RoiSource::FirstView { camera: camera.name.clone(), points: points.len() },
        })
    }
}

fn outward_reason(f: &AxesFocus) -> String {
    if f.cameras < 2 {
        return "one camera: no convergence point".into();
    }
    format!(
        "the cameras face outward: their axes' meeting point is in front of {:.0}% of them and missed by {:.3} (median distance {:.3})",
        100.0 * f.in_front,
        f.rms_miss,
        f.median_distance
    )
}

/// `camera` at most [`MAX_SIDE`] pixels a side (same field of view).
fn downsized(camera: &Camera) -> Camera {
    let s = (MAX_SIDE as f32 / camera.width.max(camera.height) as f32).min(1.0);
    let (w, h) = (((camera.width as f32 * s).round() as u32).max(1), ((camera.height as f32 * s).round() as u32).max(1));
    camera.resized(w, h)
}

/// The surface points of the central `1 / fraction` of each side ([`central_surface_points`])
/// no farther from the camera than 1.1 times `focus`: a centre ray that hits nothing before the focus has
/// passed the object (a gap, the silhouette), and what it hits behind is background.
fn points_before_focus(camera: &Camera, depth: &[f32], mask: &[bool], focus: Vec3, fraction: usize) -> Vec<Vec3> {
    let focus_depth = camera.to_camera(focus).z;
    let mut points = central_surface_points(camera, depth, mask, fraction);
    points.retain(|p| camera.to_camera(*p).z <= 1.1 * focus_depth);
    points
}

/// The largest distance between two of `centres` (scene units).
fn camera_spread(centres: impl Iterator<Item = Vec3> + Clone) -> f32 {
    centres.clone().flat_map(|a| centres.clone().map(move |b| (a - b).length())).fold(0.0, f32::max)
}

/// World points of the valid depths in the central `1 / fraction` of each image side
/// (`H x W` maps).
fn central_surface_points(camera: &Camera, depth: &[f32], mask: &[bool], fraction: usize) -> Vec<Vec3> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    if depth.len() != w * h || mask.len() != w * h {
        return vec![];
    }
    let window = |n: usize| {
        let half = (n / (2 * fraction)).max(1);
        (n / 2).saturating_sub(half)..(n / 2 + half).min(n)
    };
    let mut out = Vec::new();
    for y in window(h) {
        for x in window(w) {
            let d = depth[y * w + x];
            if mask[y * w + x] && d.is_finite() && d > 0.0 {
                out.push(camera.to_world(camera.ray_cam(x as f32 + 0.5, y as f32 + 0.5) * d));
            }
        }
    }
    out
}

/// `points` within 4 median distances of `anchor` (the far background and strays
/// dropped); `None` when fewer than [`MIN_POINTS`] remain.
fn near_points(points: &[Vec3], anchor: Vec3) -> Option<Vec<Vec3>> {
    if points.len() < MIN_POINTS {
        return None;
    }
    let mut dist: Vec<f32> = points.iter().map(|p| (*p - anchor).length()).collect();
    let k = dist.len() / 2;
    let median = *dist.select_nth_unstable_by(k, f32::total_cmp).1;
    let near: Vec<Vec3> = points.iter().copied().filter(|p| (*p - anchor).length() <= 4.0 * median).collect();
    (near.len() >= MIN_POINTS).then_some(near)
}

/// The max-norm radius around `centre` that covers the near points ([`near_points`]):
/// their 95th percentile distance + 10 %.
fn robust_radius(points: &[Vec3], centre: Vec3) -> Option<f32> {
    let near = near_points(points, centre)?;
    let mut d: Vec<f32> = near.iter().map(|p| (*p - centre).abs().max_element()).collect();
    let k = (d.len() * 95 / 100).min(d.len() - 1);
    let r = *d.select_nth_unstable_by(k, f32::total_cmp).1;
    Some(1.1 * r.max(1e-6))
}

/// The box of the near points ([`near_points`] of `anchor`): each axis spans its 1st to
/// 99th percentile, grown by 5 % of the longest side on every side.
fn robust_box(points: &[Vec3], anchor: Vec3) -> Option<(Vec3, Vec3)> {
    let near = near_points(points, anchor)?;
    let n = near.len();
    let (k_lo, k_hi) = (n / 100, n - 1 - n / 100);
    let mut lo = Vec3::ZERO;
    let mut hi = Vec3::ZERO;
    for axis in 0..3 {
        let mut v: Vec<f32> = near.iter().map(|p| p[axis]).collect();
        lo[axis] = *v.select_nth_unstable_by(k_lo, f32::total_cmp).1;
        hi[axis] = *v.select_nth_unstable_by(k_hi, f32::total_cmp).1;
    }
    let margin = 0.05 * (hi - lo).max_element().max(1e-6);
    Some((lo - Vec3::splat(margin), hi + Vec3::splat(margin)))
}

/// Parses `--bounds MIN..MAX`: `x,y,z..x,y,z` (scene units).
pub fn parse_bounds(s: &str) -> Result<(Vec3, Vec3), String> {
    let (a, b) = s.split_once("..").ok_or_else(|| format!("--bounds {s}: expected MIN..MAX, e.g. -1,-1,-1..1,1,1"))?;
    let v = |t: &str| -> Result<Vec3, String> {
        let c: Vec<&str> = t.split(',').map(str::trim).collect();
        if c.len() != 3 {
            return Err(format!("--bounds {s}: '{t}' needs three comma-separated numbers"));
        }
        let mut out = [0f32; 3];
        for (o, x) in out.iter_mut().zip(&c) {
            *o = x.parse::<f32>().map_err(|e| format!("--bounds {s}: '{x}': {e}"))?;
            if !o.is_finite() {
                return Err(format!("--bounds {s}: '{x}' is not finite"));
            }
        }
        Ok(Vec3::from(out))
    };
    let (lo, hi) = (v(a)?, v(b)?);
    if !hi.cmpgt(lo).all() {
        return Err(format!("--bounds {s}: MIN must be below MAX on every axis"));
    }
    Ok((lo, hi))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_parse_and_errors_name_the_token() {
        assert_eq!(parse_bounds("-1,-2,-3..1,2,3").unwrap(), (Vec3::new(-1.0, -2.0, -3.0), Vec3::new(1.0, 2.0, 3.0)));
        assert!(parse_bounds("1,2,3").unwrap_err().contains("MIN..MAX"));
        assert!(parse_bounds("0,0..1,1,1").unwrap_err().contains("'0,0'"));
        assert!(parse_bounds("0,0,x..1,1,1").unwrap_err().contains("'x'"));
        assert!(parse_bounds("0,0,0..1,-1,1").unwrap_err().contains("below"));
        assert!(parse_bounds("0,0,0..1,inf,1").unwrap_err().contains("finite"));
    }

    /// Median depth and mask of `camera` looking at a sphere of radius `r` at the origin
    /// inside a spherical room of radius `room` (its inside wall).
    fn sphere_in_room(camera: &Camera, r: f32, room: f32) -> (Vec<f32>, Vec<bool>) {
        let c = camera.centre();
        let mut depth = Vec::new();
        for y in 0..camera.height {
            for x in 0..camera.width {
                // Rays with z = 1 in the camera frame: the hit's parameter is its depth.
                let dir = camera.to_world(camera.ray_cam(x as f32 + 0.5, y as f32 + 0.5)) - c;
                let (a, b) = (dir.length_squared(), 2.0 * dir.dot(c));
                let hit = |radius: f32, near: bool| {
                    let disc = b * b - 4.0 * a * (c.length_squared() - radius * radius);
                    (disc >= 0.0).then(|| (-b + if near { -disc.sqrt() } else { disc.sqrt() }) / (2.0 * a)).filter(|t| *t > 0.0)
                };
                depth.push(hit(r, true).or_else(|| hit(room, false)).unwrap_or(0.0));
            }
        }
        let mask = depth.iter().map(|d| *d > 0.0).collect();
        (depth, mask)
    }

    #[test]
    fn live_views_take_the_region_where_their_axes_meet_not_the_room_behind() {
        use crate::camera::{OrbitSpec, orbit_cameras};
        // Cameras framing a 2-unit box look at a sphere of radius 0.3 in a room of radius
        // 3: their image centres see the sphere and the wall around it.
        let cams = orbit_cameras(Vec3::splat(-1.0), Vec3::splat(1.0), &OrbitSpec { count: 16, width: 64, height: 48, ..Default::default() });
        let maps: Vec<(Vec<f32>, Vec<bool>)> = cams.iter().map(|c| sphere_in_room(c, 0.3, 3.0)).collect();
        let views: Vec<(&Camera, &[f32], &[bool])> = cams.iter().zip(&maps).map(|(c, (d, m))| (c, d.as_slice(), m.as_slice())).collect();
        let roi = RegionOfInterest::from_views(&views[..4]).unwrap();
        assert!(matches!(roi.source, RoiSource::Cameras { cameras: 4, .. }), "{:?}", roi.source);
        assert!(roi.centre().length() < 0.02, "{roi:?}");
        // The sphere's radius + 10 %, as a batch of cameras sizes it.
        assert!((roi.extent() - 2.0 * 1.1 * 0.3).abs() < 0.05, "extent {}", roi.extent());
        // The first view alone spans the wall it sees behind the sphere.
        let first = RegionOfInterest::from_view(&cams[0], &maps[0].0, &maps[0].1).unwrap();
        assert!(first.extent() > 3.0 * roi.extent(), "the first view's region {} is no larger: the test shows nothing", first.extent());
        // What cannot place a meeting point is refused, saying why.
        assert!(RegionOfInterest::from_views(&views[..1]).unwrap_err().contains("1 view"));
        let near: Vec<Camera> = (0..4)
            .map(|i| {
                let mut c = cams[0].clone();
                c.translation += Vec3::new(0.001 * i as f32, 0.0, 0.0);
                c
            })
            .collect();
        let close: Vec<(&Camera, &[f32], &[bool])> = near.iter().map(|c| (c, maps[0].0.as_slice(), maps[0].1.as_slice())).collect();
        let e = RegionOfInterest::from_views(&close).unwrap_err();
        assert!(e.contains("too close") || e.contains("outward"), "{e}");
        // Cameras at the centre looking out (a room scanned from inside) do not converge.
        let out: Vec<Camera> = cams[..4]
            .iter()
            .map(|c| {
                let mut o = c.clone();
                // The same orientation, moved to where it faces away from the origin.
                let forward = (o.rotation.transpose() * Vec3::Z).normalize();
                let centre = 0.5 * forward;
                o.translation = -(o.rotation * centre);
                o
            })
            .collect();
        let outward: Vec<(&Camera, &[f32], &[bool])> = out.iter().map(|c| (c, maps[0].0.as_slice(), maps[0].1.as_slice())).collect();
        assert!(RegionOfInterest::from_views(&outward).unwrap_err().contains("outward"));
    }

    #[test]
    fn the_robust_box_ignores_a_far_background() {
        let mut pts: Vec<Vec3> = (0..1000).map(|i| Vec3::new((i % 10) as f32 * 0.1, ((i / 10) % 10) as f32 * 0.1, (i / 100) as f32 * 0.1)).collect();
        // 20 % of the points on a wall 100 units away.
        pts.extend((0..250).map(|i| Vec3::new(i as f32, 0.0, 100.0)));
        let (lo, hi) = robust_box(&pts, Vec3::splat(0.45)).unwrap();
        assert!(lo.cmpge(Vec3::splat(-0.1)).all() && hi.cmple(Vec3::splat(1.0)).all(), "{lo} {hi}");
        assert!(robust_box(&pts[..10], Vec3::ZERO).is_none());
    }
}
