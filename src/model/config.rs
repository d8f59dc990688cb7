//! One config type holding every dimension of the network; it is saved inside the weight
//! file (safetensors metadata `anygs2mesh.config`), so a weight file always rebuilds the
//! exact module tree it was trained with.

use serde::{Deserialize, Serialize};

/// What the streaming KV cache does when appending a view would exceed its byte budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KvPolicy {
    /// Evict whole views, oldest first, but never the first `anchor_views` (STream3R's
    /// window mode: the anchor view fixes the pose/scale frame). A view larger than the
    /// budget on its own is still encoded, against the anchors only.
    SlidingWindow { anchor_views: usize },
    /// Refuse the view with [`crate::model::ModelError::KvBudget`]; the cache (and everything
    /// already fused) stays as it was.
    Reject,
}

/// Byte budget and overflow policy of the per-layer causal KV cache.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KvCacheConfig {
    /// Upper bound on the bytes held by all causal layers together (K and V, f32).
    pub budget_bytes: u64,
    pub policy: KvPolicy,
}

/// DPT depth head widths (VGGT layout, configurable widths).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DptConfig {
    /// Which outputs of the GSRT 2-D stream feed the four DPT levels (indices into its
    /// frame/global pairs; the last one is the fused output).
    pub layers: [usize; 4],
    /// Channels of the four projections (VGGT: 256, 512, 1024, 1024).
    pub out_channels: [usize; 4],
    /// Width of the refinement path (VGGT: 256).
    pub features: usize,
    /// Hidden width of the last 3x3 conv (VGGT: 32).
    pub head_features: usize,
}

/// Point Transformer V3-style encoder of the voxelised Gaussians.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ptv3Config {
    /// Voxels along the longest side of the scene's (trimmed) bounding box.
    pub grid: usize,
    /// Encoder stage widths; stage `s > 0` starts with a stride-2 grid pooling.
    pub channels: Vec<usize>,
    /// Blocks per encoder stage.
    pub depths: Vec<usize>,
    /// Attention heads per encoder stage.
    pub heads: Vec<usize>,
    /// Blocks of each decoder stage (after unpooling), finest last.
    pub dec_depth: usize,
    /// Serialized-attention patch size (tokens per attention group).
    pub patch: usize,
    /// Width `C_g` of the 3-D tokens (paper: 96).
    pub out_dim: usize,
}

/// 2-D/3-D association of GSRT.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AssocConfig {
    /// At most this many voxel tokens per patch, smallest relative residual first (paper: 50).
    pub max_per_patch: usize,
    /// Visibility: `|z - D0(u)| / D0(u) <= rel_threshold` (paper: 0.1).
    pub rel_threshold: f32,
}

/// Gaussian head and its differentiable depth compositor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GaussHeadConfig {
    /// Hidden width of the per-token MLP.
    pub hidden: usize,
    /// At most this many Gaussians (nearest first) are composited per pixel.
    pub max_per_pixel: usize,
}

/// SHDR widths.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShdrConfig {
    /// Channels of the stride-2 conv encoder of the alignment head.
    pub align_channels: Vec<usize>,
    /// Channels of the fusion U-Net levels.
    pub fusion_channels: Vec<usize>,
    /// Which multi-view evidence about the prior depth the fusion U-Net reads beside the
    /// images and depths (weight files of older builds lack it: agreement only).
    #[serde(default)]
    pub cues: ShdrCues,
}

/// The multi-view cues SHDR's fusion U-Net reads ([`crate::model::network::StreamState`]
/// keeps what they need of the previous views).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
pub enum ShdrCues {
    /// Geometric: prior validity, the fraction of the previous views whose prior depth
    /// agrees with this view's (the `--depth consistent` test), and how many there were.
    #[default]
    Agreement,
    /// The agreement cues plus the photometric plane sweep's evidence about the prior
    /// depth against the previous views' renders ([`crate::depth::photometric`]):
    /// whether the sweep could score the pixel, the score of the prior depth, how much the
    /// best hypothesis beats it, where that hypothesis lies, and the render's depth
    /// spread (expected against median).
    AgreementAndSweep,
}

impl ShdrCues {
    /// Cue planes the U-Net reads.
    pub fn planes(self) -> usize {
        match self {
            ShdrCues::Agreement => 3,
            ShdrCues::AgreementAndSweep => 8,
        }
    }
}

/// Every dimension of the AnyGS2Mesh network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Preset name this config came from (informational).
    pub preset: String,
    /// Patch size in pixels (DINOv2/VGGT: 14).
    pub patch_size: usize,
    /// Token width `C`.
    pub dim: usize,
    /// Attention heads (head dim = dim / heads, must be a multiple of 4 for 2-D RoPE).
    pub heads: usize,
    /// MLP hidden width = dim * mlp_ratio.
    pub mlp_ratio: usize,
    /// Register tokens per view.
    pub registers: usize,
    /// RoPE base frequency (VGGT: 100).
    pub rope_freq: f32,
    /// Side of a local attention window, in tokens (VGGT/URGT processing patch: 37).
    pub window: usize,
    /// DINOv2 transformer blocks after the RGB patch stem (0 = stem only; ViT-L: 24).
    pub stem_blocks: usize,
    /// Size of DINOv2's learned position grid (37 for 518 px training); used only when
    /// `stem_blocks > 0`.
    pub stem_pos_grid: usize,
    /// SPGE groups: local-window block, cross-patch block, causal view block.
    pub spge_groups: usize,
    /// GSRT 2-D stream: pairs of frame (intra-view) and global (causal inter-view) blocks.
    pub gsrt_depth: usize,
    pub dpt: DptConfig,
    pub ptv3: Ptv3Config,
    pub assoc: AssocConfig,
    pub gauss_head: GaussHeadConfig,
    pub shdr: ShdrConfig,
    pub kv: KvCacheConfig,
    /// Parts the weights were trained without, and so always run without (`Full` for
    /// weights trained whole; `Without3d` for `train --ablation without3d`). Older weight
    /// files have no such field: `Full`.
    #[serde(default)]
    pub trained_without: crate::model::Ablation,
}

impl ModelConfig {
    /// Trainable on a 2-core CPU: ~3 M parameters.
    pub fn tiny() -> Self {
        ModelConfig {
            preset: "tiny".into(),
            patch_size: 14,
            dim: 128,
            heads: 4,
            mlp_ratio: 4,
            registers: 4,
            rope_freq: 100.0,
            window: 16,
            stem_blocks: 0,
            stem_pos_grid: 37,
            spge_groups: 1,
            gsrt_depth: 4,
            dpt: DptConfig { layers: [0, 1, 2, 3], out_channels: [32, 48, 64, 96], features: 24, head_features: 16 },
            ptv3: Ptv3Config { grid: 96, channels: vec![32, 64], depths: vec![1, 1], heads: vec![2, 4], dec_depth: 1, patch: 128, out_dim: 48 },
            assoc: AssocConfig { max_per_patch: 50, rel_threshold: 0.1 },
            gauss_head: GaussHeadConfig { hidden: 64, max_per_pixel: 8 },
            shdr: ShdrConfig { align_channels: vec![16, 32, 32, 32], fusion_channels: vec![16, 32, 48], cues: ShdrCues::Agreement },
            kv: KvCacheConfig { budget_bytes: 2 << 30, policy: KvPolicy::SlidingWindow { anchor_views: 1 } },
            trained_without: crate::model::Ablation::Full,
        }
    }

    /// The paper's widths: ViT-L/14 (1024 channels, 16 heads), DINOv2 ViT-L stem with
    /// registers, VGGT's 24 frame + 24 global blocks and its DPT head, PTv3 defaults with
    /// 96-wide 3-D tokens.
    pub fn paper() -> Self {
        ModelConfig {
            preset: "paper".into(),
            patch_size: 14,
            dim: 1024,
            heads: 16,
            mlp_ratio: 4,
            registers: 4,
            rope_freq: 100.0,
            window: 37,
            stem_blocks: 24,
            stem_pos_grid: 37,
            spge_groups: 2,
            gsrt_depth: 24,
            dpt: DptConfig { layers: [4, 11, 17, 23], out_channels: [256, 512, 1024, 1024], features: 256, head_features: 32 },
            ptv3: Ptv3Config {
                grid: 256,
                channels: vec![32, 64, 128, 256, 512],
                depths: vec![2, 2, 2, 6, 2],
                heads: vec![2, 4, 8, 16, 32],
                dec_depth: 2,
                patch: 1024,
                out_dim: 96,
            },
            assoc: AssocConfig { max_per_patch: 50, rel_threshold: 0.1 },
            gauss_head: GaussHeadConfig { hidden: 256, max_per_pixel: 16 },
            shdr: ShdrConfig { align_channels: vec![32, 64, 128, 128], fusion_channels: vec![32, 64, 128, 256], cues: ShdrCues::Agreement },
            kv: KvCacheConfig { budget_bytes: 16 << 30, policy: KvPolicy::SlidingWindow { anchor_views: 1 } },
            trained_without: crate::model::Ablation::Full,
        }
    }

    /// A preset by name (`tiny`, `paper`).
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "tiny" => Some(Self::tiny()),
            "paper" => Some(Self::paper()),
            _ => None,
        }
    }

    /// Head dimension.
    pub fn head_dim(&self) -> usize {
        self.dim / self.heads
    }

    /// Number of causal (KV-cached) layers: one per SPGE group plus every GSRT global block.
    pub fn causal_layers(&self) -> usize {
        self.spge_groups + self.gsrt_depth
    }

    /// KV-cache bytes one token costs over all causal layers (K and V in f32).
    pub fn kv_bytes_per_token(&self) -> u64 {
        (self.causal_layers() * 2 * self.dim * 4) as u64
    }

    /// Tokens a `width x height` view contributes to the cache (camera + registers + patches).
    pub fn tokens_per_view(&self, width: usize, height: usize) -> usize {
        let p = self.patch_size;
        1 + self.registers + width.div_ceil(p) * height.div_ceil(p)
    }

    /// Checks the invariants the modules rely on; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        let err = |s: String| Err(s);
        if self.patch_size == 0 || self.dim == 0 || self.heads == 0 {
            return err("patch_size, dim and heads must be positive".into());
        }
        if !self.dim.is_multiple_of(self.heads) {
            return err(format!("dim {} is not a multiple of heads {}", self.dim, self.heads));
        }
        if !self.head_dim().is_multiple_of(4) {
            return err(format!("head dim {} must be a multiple of 4 (2-D RoPE)", self.head_dim()));
        }
        if self.window == 0 {
            return err("window must be positive".into());
        }
        if self.gsrt_depth == 0 {
            return err("gsrt_depth must be at least 1".into());
        }
        if let Some(l) = self.dpt.layers.iter().find(|&&l| l >= self.gsrt_depth) {
            return err(format!("dpt.layers entry {l} >= gsrt_depth {}", self.gsrt_depth));
        }
        if self.dpt.layers[3] != self.gsrt_depth - 1 {
            return err(format!("dpt.layers[3] must be the last GSRT layer {}", self.gsrt_depth - 1));
        }
        let p = &self.ptv3;
        if p.channels.is_empty() || p.channels.len() != p.depths.len() || p.channels.len() != p.heads.len() {
            return err("ptv3.channels, ptv3.depths and ptv3.heads must have the same non-zero length".into());
        }
        for (c, h) in p.channels.iter().zip(&p.heads) {
            if c % h != 0 {
                return err(format!("ptv3 channel {c} is not a multiple of its heads {h}"));
            }
        }
        if p.grid < 2 || p.patch == 0 || p.out_dim == 0 {
            return err("ptv3.grid >= 2, ptv3.patch > 0 and ptv3.out_dim > 0 required".into());
        }
        if self.assoc.max_per_patch == 0 {
            return err("assoc.max_per_patch must be positive".into());
        }
        if self.shdr.align_channels.is_empty() || self.shdr.fusion_channels.is_empty() {
            return err("shdr.align_channels and shdr.fusion_channels must not be empty".into());
        }
        if self.gauss_head.max_per_pixel == 0 {
            return err("gauss_head.max_per_pixel must be positive".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip_json() {
        for c in [ModelConfig::tiny(), ModelConfig::paper()] {
            c.validate().unwrap();
            let s = serde_json::to_string(&c).unwrap();
            let back: ModelConfig = serde_json::from_str(&s).unwrap();
            assert_eq!(back, c);
        }
    }

    #[test]
    fn invalid_configs_name_the_field() {
        let mut c = ModelConfig::tiny();
        c.heads = 3;
        assert!(c.validate().unwrap_err().contains("heads"));
        let mut c = ModelConfig::tiny();
        c.dpt.layers = [0, 1, 2, 9];
        assert!(c.validate().unwrap_err().contains("dpt.layers"));
    }
}
