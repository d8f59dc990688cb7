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

impl DepthMode {
    /// One line for users: which depth the session fuses (and, for the network, from
    /// which weights, on which device, under which rule).
    pub fn describe(&self) -> String {
        use clap::ValueEnum;
        let name = |v: Option<clap::builder::PossibleValue>| v.map_or_else(|| "?".to_string(), |p| p.get_name().to_string());
        match self {
            DepthMode::Prior(DepthChoice::Median) => "depth: the Gaussians' median depth".into(),
            DepthMode::Prior(DepthChoice::Expected) => "depth: the Gaussians' expected (alpha-blended) depth".into(),
            DepthMode::Consistent(c) => format!(
                "depth: the {} depth{} where {} of the previous {} views agree",
                match c.choice {
                    DepthChoice::Median => "median",
                    DepthChoice::Expected => "expected",
                },
                if c.photometric.is_some() { " after a photometric plane sweep" } else { "" },
                c.min_agree,
                c.previous
            ),
            DepthMode::Model(m) => format!(
                "depth: the AnyGS2Mesh network ({} weights, {} device), fuse rule {} at confidence >= {}, check {}",
                m.weights.as_ref().map_or_else(|| crate::model::weights::SHIPPED_NAME.to_string(), |p| p.display().to_string()),
                name(m.device.to_possible_value()),
                name(m.fuse.depth.to_possible_value()),
                m.fuse.min_confidence,
                name(m.fuse.check.to_possible_value()),
            ),
        }
    }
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
    /// An own weight file, or `None`: the shipped weights built into the binary
    /// ([`crate::model::weights::SHIPPED`]).
    #[serde(default)]
    pub weights: Option<PathBuf>,
    pub device: ModelDevice,
    /// Parts switched off (evaluation only; `Full` in normal use).
    #[serde(default)]
    pub ablation: crate::model::Ablation,
    /// Which pixels are fused and with which depth.
    #[serde(default)]
    pub fuse: crate::model::FuseRule,
    /// At most this many views in the network's KV cache (anchor included), or `None`:
    /// the weights' byte budget alone ([`crate::model::DepthModel::set_kv_views`]).
    #[serde(default)]
    pub kv_views: Option<usize>,
}

/// The library's default is the consistency-filtered median depth, which needs no weights:
/// on fitted (rendering-oriented) 3DGS it meshes with 30-44 % lower Chamfer than the raw
/// median, on mesh-to-splat scenes about the same (README, Results). The command line's
/// default is the network ([`DepthMode::Model`] with the shipped weights and the default
/// [`crate::model::FuseRule`]), 3 % lower still on the evaluation scenes at 5-7x the time.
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
