//! The choice of depth per view: which prior the session fuses.

use crate::render::{DepthChoice, RenderOutput};
use serde::{Deserialize, Serialize};

/// Where a view's depth for fusion comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DepthMode {
    /// A depth rendered from the Gaussians (median or expected), masked by the render's
    /// validity mask.
    Prior(DepthChoice),
}

impl Default for DepthMode {
    fn default() -> Self {
        DepthMode::Prior(DepthChoice::Median)
    }
}

impl DepthMode {
    /// The depth map to fuse for `priors` (`H x W`, 0 where invalid).
    pub fn select(&self, priors: &RenderOutput) -> Vec<f32> {
        match self {
            DepthMode::Prior(choice) => priors.masked_depth(*choice),
        }
    }
}
