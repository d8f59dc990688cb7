//! The multi-view cues SHDR's fusion U-Net reads beside a view's images and depths
//! ([`ShdrCues`]), and the causal history of previous views they are computed from.
//!
//! Every plane is `H x W` (row-major, the view's pixels), 0 where the cue has no answer,
//! so the U-Net sees the same encoding from every source of views (rendered, replayed,
//! published) and in training.

use super::config::ShdrCues;
use crate::camera::Camera;
use crate::depth::consistency::ConsistencyFilter;
use crate::depth::photometric::{PhotometricRefiner, SweepSpec};

/// Previous views the multi-view agreement cue asks (the `consistent` baseline's window).
pub const CUE_WINDOW: usize = 8;

/// The expected depth's offset from the median (relative) that saturates the spread plane.
pub const SPREAD_SCALE: f32 = 0.05;

/// What the cues of the views to come need of the views seen so far: their prior depths
/// (agreement) and, with [`ShdrCues::AgreementAndSweep`], their renders (the photometric
/// sweep, [`SweepSpec::default`]).
#[derive(Debug, Clone)]
pub struct CueHistory {
    agreement: ConsistencyFilter,
    sweep: Option<PhotometricRefiner>,
}

/// One view's cues.
#[derive(Debug, Clone)]
pub struct ViewCues {
    /// `planes x H x W`, planar ([`ShdrCues::planes`]).
    pub planes: Vec<f32>,
    /// With the sweep: the prior depth after it, as `--depth photometric` moves it (`H x
    /// W`, camera z, 0 = none; gated by the render's depth spread).
    pub swept: Option<Vec<f32>>,
}

impl CueHistory {
    pub fn new(cues: ShdrCues) -> Self {
        let sweep = match cues {
            ShdrCues::Agreement => None,
            ShdrCues::AgreementAndSweep => Some(PhotometricRefiner::new(SweepSpec::default())),
        };
        CueHistory { agreement: ConsistencyFilter::new(CUE_WINDOW, 1), sweep }
    }

    /// Previous views the agreement cue holds (at most [`CUE_WINDOW`]).
    pub fn views(&self) -> usize {
        self.agreement.history().len()
    }

    /// The cues of `cam`'s view against the previous views (read only). `rgb`: its render
    /// (`H x W x 3`, `[0, 1]`); `prior`: its prior depth (camera z, 0 = invalid);
    /// `expected`: its expected depth (`H x W`, or empty where the source has none: the
    /// spread plane is then 0 and the sweep is not gated by it).
    ///
    /// Planes: 0 prior validity; 1 the fraction of the previous views agreeing with the
    /// prior (validity when there are none); 2 previous views / [`CUE_WINDOW`]; with the
    /// sweep: 3 whether it scored the pixel; 4 the prior depth's score (mean NCC, `-1..=1`);
    /// 5 how much the best hypothesis beats it; 6 the best hypothesis' offset from the
    /// prior over the sweep's range (`-1..=1`); 7 `(expected - median) / median /`
    /// [`SPREAD_SCALE`], clamped to `-1..=1`.
    pub fn compute(&self, cam: &Camera, rgb: &[f32], prior: &[f32], expected: &[f32]) -> ViewCues {
        let n = prior.len();
        let planes = if self.sweep.is_some() { ShdrCues::AgreementAndSweep.planes() } else { ShdrCues::Agreement.planes() };
        let mut out = vec![0f32; planes * n];
        let agree = self.agreement.agreement(cam, prior);
        let held = self.views();
        for i in 0..n {
            let valid = if prior[i] > 0.0 { 1.0 } else { 0.0 };
            out[i] = valid;
            out[n + i] = if held == 0 { valid } else { agree[i] as f32 / held as f32 };
            out[2 * n + i] = held as f32 / CUE_WINDOW as f32;
        }
        let swept = self.sweep.as_ref().map(|sweep| {
            let (depth, _, ev) = sweep.measure(cam, rgb, prior, expected);
            let range = sweep.spec.range.max(1e-6);
            for i in 0..n {
                if ev.scored[i] {
                    out[3 * n + i] = 1.0;
                    out[4 * n + i] = ev.at_prior[i];
                    out[5 * n + i] = ev.best[i] - ev.at_prior[i];
                    out[6 * n + i] = (ev.offset[i] / range).clamp(-1.5, 1.5);
                }
                if expected.len() == n && prior[i] > 0.0 && expected[i].is_finite() {
                    out[7 * n + i] = ((expected[i] - prior[i]) / prior[i] / SPREAD_SCALE).clamp(-1.0, 1.0);
                }
            }
            depth
        });
        ViewCues { planes: out, swept }
    }

    /// Holds the view for those that follow.
    pub fn remember(&mut self, cam: &Camera, rgb: &[f32], prior: &[f32]) {
        self.agreement.remember(cam, prior);
        if let Some(s) = self.sweep.as_mut() {
            s.remember(cam, rgb, prior);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{Mat3, Vec3};

    fn cam(x: f32) -> Camera {
        let eye = Vec3::new(x, 0.0, 0.0);
        let forward = (Vec3::new(0.0, 0.0, 2.0) - eye).normalize();
        let down = (Vec3::Y - forward * forward.y).normalize();
        Camera::from_cam_to_world(format!("c{x}"), 64, 48, [60.0, 60.0, 32.0, 24.0], Mat3::from_cols(down.cross(forward), down, forward), eye)
    }

    /// A textured wall at world z = 2: depth and render.
    fn wall(c: &Camera) -> (Vec<f32>, Vec<f32>) {
        let n = (c.width * c.height) as usize;
        let (mut d, mut rgb) = (vec![0f32; n], vec![0f32; 3 * n]);
        for y in 0..c.height {
            for x in 0..c.width {
                let ray = c.to_world(c.ray_cam(x as f32 + 0.5, y as f32 + 0.5)) - c.centre();
                let p = c.centre() + ray * ((2.0 - c.centre().z) / ray.z);
                let i = (y * c.width + x) as usize;
                d[i] = c.to_camera(p).z;
                let g = 0.5 + 0.3 * (41.0 * p.x).sin() * (37.0 * p.y).cos();
                rgb[3 * i..3 * i + 3].copy_from_slice(&[g, g, g]);
            }
        }
        (d, rgb)
    }

    #[test]
    fn the_planes_say_what_the_previous_views_say() {
        for cues in [ShdrCues::Agreement, ShdrCues::AgreementAndSweep] {
            let mut h = CueHistory::new(cues);
            let c0 = cam(0.0);
            let (d0, rgb0) = wall(&c0);
            let n = d0.len();
            // The first view: nothing to agree with; validity stands in for agreement.
            let first = h.compute(&c0, &rgb0, &d0, &[]);
            assert_eq!(first.planes.len(), cues.planes() * n);
            assert!(first.planes[n..2 * n].iter().all(|&a| a == 1.0) && first.planes[2 * n..3 * n].iter().all(|&a| a == 0.0));
            h.remember(&c0, &rgb0, &d0);
            for x in [-0.3, 0.3] {
                let c = cam(x);
                let (d, rgb) = wall(&c);
                h.remember(&c, &rgb, &d);
            }
            assert_eq!(h.views(), 3);
            let c = cam(0.15);
            let (d, rgb) = wall(&c);
            let mut wrong = d.clone();
            wrong[24 * 64 + 32] *= 0.9;
            let v = h.compute(&c, &rgb, &wrong, &d);
            let centre = 24 * 64 + 32;
            assert!(v.planes[n + centre] == 0.0 && v.planes[n + centre + 1] == 1.0, "agreement: the moved pixel none, its neighbour all");
            assert_eq!(v.planes[2 * n], 3.0 / CUE_WINDOW as f32);
            match cues {
                ShdrCues::Agreement => assert!(v.swept.is_none()),
                ShdrCues::AgreementAndSweep => {
                    let scored = v.planes[3 * n..4 * n].iter().filter(|&&s| s == 1.0).count();
                    assert!(scored > n / 2, "the sweep scores most of the wall: {scored} of {n}");
                    // A correct pixel's prior scores high, and the best hypothesis lies within
                    // two coarse steps of it (0.6 % of the depth; the NCC peak is flat there).
                    let i = 20 * 64 + 20;
                    let (score, offset) = (v.planes[4 * n + i], v.planes[6 * n + i]);
                    assert!(v.planes[3 * n + i] == 1.0 && score > 0.9 && offset.abs() <= 0.2, "score {score}, offset {offset}");
                    // The expected depth equals the median: no spread, and nothing moves
                    // (but the moved pixel, 11 % off its expected depth, may).
                    assert_eq!(v.planes[7 * n + i], 0.0);
                    assert!(v.planes[7 * n + centre] > 0.99);
                    let swept = v.swept.expect("the swept depth");
                    assert!((0..n).all(|k| k == centre || swept[k] == wrong[k]));
                }
            }
        }
    }
}
