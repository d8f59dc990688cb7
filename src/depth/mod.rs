//! The choice of depth per view: which depth the session fuses.

pub mod consistency;
pub mod normals;
pub mod photometric;
pub mod recent;
pub mod two_sided;

use crate::model::ModelDevice;
use crate::render::{DepthChoice, RenderOutput};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Where a view's depth for fusion comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum DepthMode {
    /// A depth rendered from the Gaussians (median or expected), masked by the render's
    /// validity mask.
    Prior(DepthChoice),
    /// The AnyGS2Mesh network (median depth as its prior `D0`): its confidence picks the
    /// pixels that are fused, [`ModelSpec::fuse`] which depth they carry.
    Model(ModelSpec),
    /// A rendered depth kept only where previous views agree with it, or (by default)
    /// where none of them could see it (multi-view geometric consistency,
    /// [`consistency`]): the non-learned baseline; optionally moved first to where the
    /// previous views' renders agree ([`ConsistencySpec::photometric`]).
    Consistent(ConsistencySpec),
}

/// Settings of [`DepthMode::Consistent`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ConsistencySpec {
    /// The rendered depth that is filtered.
    pub choice: DepthChoice,
    /// Previous views checked against.
    pub previous: u32,
    /// Agreeing views needed.
    pub min_agree: u32,
    /// Pixels no previous view could see: dropped (the default) or kept.
    #[serde(default)]
    pub unseen: consistency::Unseen,
    /// The rendered depth refined first by a photometric plane sweep against the previous
    /// views' renders ([`photometric`]; `--depth photometric`), or used as rendered.
    #[serde(default)]
    pub photometric: Option<photometric::SweepSpec>,
}

impl Default for ConsistencySpec {
    fn default() -> Self {
        ConsistencySpec { choice: DepthChoice::Median, previous: 8, min_agree: 2, unseen: consistency::Unseen::Keep, photometric: None }
    }
}

/// Which weights the network loads and where it runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelSpec {
    pub weights: PathBuf,
    pub device: ModelDevice,
    /// Parts switched off (evaluation only; `Full` in normal use).
    #[serde(default)]
    pub ablation: crate::model::Ablation,
    /// Which pixels are fused and with which depth.
    #[serde(default)]
    pub fuse: crate::model::FuseRule,
}

/// The default is the consistency-filtered median depth: on fitted (rendering-oriented)
/// 3DGS it meshes with 30-44 % lower Chamfer than the raw median, on mesh-to-splat scenes
/// about the same (README, Results).
impl Default for DepthMode {
    fn default() -> Self {
        DepthMode::Consistent(ConsistencySpec::default())
    }
}

impl DepthMode {
    /// The prior depth map to fuse (`H x W`, 0 where invalid); `None` for the model and
    /// the consistency filter, whose depth the session computes with their state.
    pub fn select_prior(&self, priors: &RenderOutput) -> Option<Vec<f32>> {
        match self {
            DepthMode::Prior(choice) => Some(priors.masked_depth(*choice)),
            DepthMode::Model(_) | DepthMode::Consistent(_) => None,
        }
    }
}
