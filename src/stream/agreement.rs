//! What the multi-view check says about a splat: the share of the prior's pixels it keeps.
//!
//! On surface-like splats (mesh-to-splat disks, a converged scene without haze) the
//! previous views confirm most pixels: 85-98 % of those of views 9-16 on the mesh-to-splat
//! versions of the fitted scenes, 60-87 % on the sample under sparse low-resolution
//! orbits. On rendering-oriented fits (haze, floaters, a textured backdrop) they confirm
//! 25-39 %. Such a splat gives
//! its true surface fewer fused observations and leaves floaters that later views see
//! through, so the fusion settings called `auto` adapt to it ([`FreeSpaceRule::Auto`],
//! [`super::MinWeight::Auto`]). The verdict is reached once, from the views
//! `WARM_UP_VIEWS..DECIDE_AFTER`, 0-based: the 9th to the 16th (the first views have too few previous ones to be
//! confirmed), and then kept for the session.

use serde::Serialize;

/// Views whose check is not counted: it has fewer than 8 previous views to agree with.
pub const WARM_UP_VIEWS: u64 = 8;
/// The verdict is reached after this many checked views.
pub const DECIDE_AFTER: u64 = 16;
/// Under this share of kept pixels (views `WARM_UP_VIEWS..DECIDE_AFTER`) the splat is
/// rendering-oriented. It lies between the highest share measured on the fourteen fitted
/// training and validation scenes (0.39; they range from 0.25) and the lowest on
/// surface-like splats (0.60: the sample seen by 20 orbit views at 96x96; 0.85-0.98 on
/// the mesh-to-splat versions of the fitted scenes, with their cameras).
pub const LOW_SHARE: f64 = 0.5;

/// The session's verdict on its splat.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub enum Agreement {
    /// Fewer than [`DECIDE_AFTER`] checked views so far, or no multi-view check runs
    /// (`--depth median|expected`, the network without its check).
    #[default]
    Undecided,
    /// The previous views confirm most pixels: a surface-like splat.
    High,
    /// They confirm under [`LOW_SHARE`] of them: a rendering-oriented fit.
    Low,
}

/// Counts what the multi-view check keeps, view by view, until the verdict.
#[derive(Debug, Clone, Default)]
pub struct AgreementMeter {
    views: u64,
    valid: u64,
    kept: u64,
    verdict: Agreement,
}

impl AgreementMeter {
    /// Records one checked view: `valid` prior pixels went into the check, `kept` came
    /// out. Returns the verdict after it (unchanged once reached).
    pub fn record(&mut self, valid: usize, kept: usize) -> Agreement {
        if self.verdict != Agreement::Undecided {
            return self.verdict;
        }
        self.views += 1;
        if self.views > WARM_UP_VIEWS {
            self.valid += valid as u64;
            self.kept += kept.min(valid) as u64;
        }
        if self.views >= DECIDE_AFTER {
            // A session whose counted views saw nothing keeps the surface-like settings.
            self.verdict = match self.share() {
                Some(s) if s < LOW_SHARE => Agreement::Low,
                _ => Agreement::High,
            };
        }
        self.verdict
    }

    /// The verdict so far.
    pub fn verdict(&self) -> Agreement {
        self.verdict
    }

    /// The share of pixels kept over the counted views (`None` before any was counted).
    pub fn share(&self) -> Option<f64> {
        (self.valid > 0).then(|| self.kept as f64 / self.valid as f64)
    }
}

/// Where a session's verdict on its splat comes from (`--splat`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, clap::ValueEnum)]
pub enum SplatKind {
    /// Measured by the multi-view check ([`AgreementMeter`]).
    #[default]
    Detect,
    /// Surface-like (mesh-to-splat disks): the automatic settings never adapt, as before
    /// they could.
    Surface,
    /// Rendering-oriented from the first view: carving and the lower threshold throughout.
    Rendering,
}

impl SplatKind {
    /// The verdict the automatic settings follow, given the `measured` one.
    pub fn verdict(self, measured: Agreement) -> Agreement {
        match self {
            SplatKind::Detect => measured,
            SplatKind::Surface => Agreement::High,
            SplatKind::Rendering => Agreement::Low,
        }
    }
}

/// Which voxels a view updates (`--free-space`): the session-level rule, resolved per view
/// into the fusion's [`crate::fusion::FreeSpace`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, clap::ValueEnum)]
pub enum FreeSpaceRule {
    /// [`crate::fusion::FreeSpace::Band`] until the multi-view check finds a
    /// rendering-oriented splat ([`Agreement::Low`]), then
    /// [`crate::fusion::FreeSpace::Carve`]: its floaters are emptied by the views that
    /// see through them, while a surface-like splat, which has none, does not pay the
    /// frustum pass.
    #[default]
    Auto,
    /// Only the blocks near what each view sees ([`crate::fusion::FreeSpace::Band`]).
    Band,
    /// Every allocated block in the frustum as well ([`crate::fusion::FreeSpace::Carve`]).
    Carve,
}

impl FreeSpaceRule {
    /// The fusion's free-space setting under `agreement`.
    pub fn resolve(self, agreement: Agreement) -> crate::fusion::FreeSpace {
        use crate::fusion::FreeSpace;
        match (self, agreement) {
            (FreeSpaceRule::Band, _) => FreeSpace::Band,
            (FreeSpaceRule::Carve, _) => FreeSpace::Carve,
            (FreeSpaceRule::Auto, Agreement::Low) => FreeSpace::Carve,
            (FreeSpaceRule::Auto, _) => FreeSpace::Band,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::FreeSpace;

    #[test]
    fn the_verdict_comes_from_the_views_after_the_warm_up_and_stays() {
        // The warm-up views keep little (nothing to agree with yet) and do not count.
        let mut m = AgreementMeter::default();
        for _ in 0..WARM_UP_VIEWS {
            assert_eq!(m.record(1000, 100), Agreement::Undecided);
        }
        assert_eq!(m.share(), None);
        for _ in WARM_UP_VIEWS..DECIDE_AFTER - 1 {
            assert_eq!(m.record(1000, 900), Agreement::Undecided);
        }
        assert_eq!(m.record(1000, 900), Agreement::High);
        assert!((m.share().unwrap() - 0.9).abs() < 1e-12);
        // Later views change nothing.
        assert_eq!(m.record(1000, 0), Agreement::High);
        assert!((m.share().unwrap() - 0.9).abs() < 1e-12);

        let mut low = AgreementMeter::default();
        for _ in 0..DECIDE_AFTER {
            low.record(1000, 300);
        }
        assert_eq!(low.verdict(), Agreement::Low);
        // Views that saw nothing decide for the surface-like settings.
        let mut empty = AgreementMeter::default();
        for _ in 0..DECIDE_AFTER {
            empty.record(0, 0);
        }
        assert_eq!(empty.verdict(), Agreement::High);
    }

    #[test]
    fn a_given_splat_kind_overrides_the_measured_verdict() {
        for m in [Agreement::Undecided, Agreement::High, Agreement::Low] {
            assert_eq!(SplatKind::Detect.verdict(m), m);
            assert_eq!(SplatKind::Surface.verdict(m), Agreement::High);
            assert_eq!(SplatKind::Rendering.verdict(m), Agreement::Low);
        }
    }

    #[test]
    fn auto_carves_only_a_rendering_oriented_splat() {
        assert_eq!(FreeSpaceRule::Auto.resolve(Agreement::Undecided), FreeSpace::Band);
        assert_eq!(FreeSpaceRule::Auto.resolve(Agreement::High), FreeSpace::Band);
        assert_eq!(FreeSpaceRule::Auto.resolve(Agreement::Low), FreeSpace::Carve);
        assert_eq!(FreeSpaceRule::Band.resolve(Agreement::Low), FreeSpace::Band);
        assert_eq!(FreeSpaceRule::Carve.resolve(Agreement::High), FreeSpace::Carve);
    }
}
