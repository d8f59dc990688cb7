//! Weight files.
//!
//! * **Own weights**: safetensors with burn's parameter names and the [`ModelConfig`] as JSON
//!   in the header metadata (`anygs2mesh.config`), so a file rebuilds its network exactly.
//! * **Imports**: VGGT (`model.safetensors` of facebook/VGGT-1B, or StreamVGGT/STream3R,
//!   which share its names) and DINOv2 (`dinov2_vit*14*` converted to safetensors) with key
//!   remapping and PyTorch layout conversion (Linear weights transposed, LayerNorm
//!   `weight/bias` -> `gamma/beta`). A shape mismatch is an error listing every offending key
//!   with both shapes.

use super::ModelError;
use super::config::ModelConfig;
use super::network::Network;
use burn::prelude::*;
use burn::store::{ApplyResult, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};
use std::path::Path;

/// Metadata key holding the config JSON.
pub const CONFIG_KEY: &str = "anygs2mesh.config";
/// Metadata key holding the format version.
pub const FORMAT_KEY: &str = "anygs2mesh.format";
/// Current weight-file format version: "2" since SHDR predicts a confidence and sees the
/// agreement cues (its fusion U-Net's first and last layers changed shape).
pub const FORMAT_VERSION: &str = "2";

/// The shipped weights (`models/tiny.safetensors`), built into the binary: `--depth model`
/// needs no file at run time, from any folder and after `cargo install`.
pub static SHIPPED: &[u8] = include_bytes!("../../models/tiny.safetensors");
/// How errors name [`SHIPPED`].
pub const SHIPPED_NAME: &str = "built-in models/tiny.safetensors";

fn werr(path: &Path, msg: impl Into<String>) -> ModelError {
    named(&path.display().to_string(), msg)
}

/// An error about the weights named `origin` (a path, or [`SHIPPED_NAME`]).
fn named(origin: &str, msg: impl Into<String>) -> ModelError {
    ModelError::Weights { path: origin.to_string(), msg: msg.into() }
}

/// Saves `net`'s parameters and config.
pub fn save(net: &Network, path: &Path) -> Result<(), ModelError> {
    let json = serde_json::to_string(&net.config).map_err(|e| werr(path, e.to_string()))?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| werr(path, e.to_string()))?;
    }
    let mut store = SafetensorsStore::from_file(path).metadata(CONFIG_KEY, json).metadata(FORMAT_KEY, FORMAT_VERSION).overwrite(true);
    net.net.clone().valid().save_into(&mut store).map_err(|e| werr(path, format!("{e}")))
}

/// The header length a safetensors file of `size` bytes declares in its first 8 bytes,
/// checked to fit the file (and to be at most 100 MiB).
fn header_length(first8: Option<[u8; 8]>, size: u64) -> Result<u64, String> {
    let len = first8.ok_or_else(|| format!("truncated: {size} bytes, a safetensors file starts with an 8-byte header length"))?;
    let n = u64::from_le_bytes(len);
    if n > 100 << 20 || n + 8 > size {
        return Err(format!("header length {n} at offset 0 does not fit the file ({size} bytes): not a safetensors file or truncated"));
    }
    Ok(n)
}

/// The `__metadata__` map of a safetensors header (the JSON after the length).
fn header_metadata(header: &[u8]) -> Result<serde_json::Map<String, serde_json::Value>, String> {
    let v: serde_json::Value = serde_json::from_slice(header).map_err(|e| format!("header JSON at offset 8: {e}"))?;
    Ok(v.get("__metadata__").and_then(|m| m.as_object()).cloned().unwrap_or_default())
}

/// The `__metadata__` map of a safetensors file (the header is parsed here, so a bad file
/// fails with the offending offset before any tensor is touched).
pub fn read_metadata(path: &Path) -> Result<serde_json::Map<String, serde_json::Value>, ModelError> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).map_err(|e| werr(path, format!("cannot open: {e}")))?;
    let meta = f.metadata().map_err(|e| werr(path, e.to_string()))?;
    if meta.is_dir() {
        return Err(werr(path, "is a folder, not a weights file"));
    }
    let size = meta.len();
    let mut len = [0u8; 8];
    let first8 = f.read_exact(&mut len).ok().map(|_| len);
    let n = header_length(first8, size).map_err(|m| werr(path, m))?;
    let mut hdr = vec![0u8; n as usize];
    f.read_exact(&mut hdr).map_err(|e| werr(path, format!("header at offset 8: {e}")))?;
    header_metadata(&hdr).map_err(|m| werr(path, m))
}

/// [`read_metadata`] of a weight file held in memory.
fn metadata_in(bytes: &[u8], origin: &str) -> Result<serde_json::Map<String, serde_json::Value>, ModelError> {
    let n = header_length(bytes.get(..8).and_then(|b| b.try_into().ok()), bytes.len() as u64).map_err(|m| named(origin, m))?;
    header_metadata(&bytes[8..8 + n as usize]).map_err(|m| named(origin, m))
}

/// Checks a weight file's tensors before a network is built from its config: the data
/// section must hold at least the GSRT's attention weights the config implies (so an
/// absurd width in the config is an error here, not an allocation), and every F32 tensor
/// must be finite (the first non-finite value is named by tensor and element).
pub fn check_tensors(path: &Path, config: &ModelConfig) -> Result<(), ModelError> {
    let bytes = std::fs::read(path).map_err(|e| werr(path, format!("cannot read: {e}")))?;
    check_tensors_in(&bytes, config, &path.display().to_string())
}

/// [`check_tensors`] of a weight file held in memory.
fn check_tensors_in(bytes: &[u8], config: &ModelConfig, origin: &str) -> Result<(), ModelError> {
    let n = u64::from_le_bytes(bytes.get(..8).and_then(|b| b.try_into().ok()).ok_or_else(|| named(origin, "truncated header"))?) as usize;
    let data = bytes.get(8 + n..).ok_or_else(|| named(origin, "header length does not fit the file"))?;
    // Each of the 2 x gsrt_depth transformer blocks holds qkv (3 dim^2) and proj (dim^2).
    let floor = 4.0 * 4.0 * (config.dim as f64).powi(2) * 2.0 * config.gsrt_depth as f64;
    if (data.len() as f64) < floor {
        return Err(named(
            origin,
            format!("config says dim {} and gsrt_depth {}: at least {floor:.0} bytes of tensors, the file holds {}", config.dim, config.gsrt_depth, data.len()),
        ));
    }
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).map_err(|e| named(origin, format!("header JSON at offset 8: {e}")))?;
    for (name, t) in header.as_object().into_iter().flatten() {
        if name == "__metadata__" || t.get("dtype").and_then(|d| d.as_str()) != Some("F32") {
            continue;
        }
        let off: Vec<usize> =
            t.get("data_offsets").and_then(|o| o.as_array()).map(|a| a.iter().filter_map(|x| x.as_u64()).map(|x| x as usize).collect()).unwrap_or_default();
        let [a, b] = off[..] else { return Err(named(origin, format!("tensor '{name}': no data_offsets"))) };
        let slice =
            data.get(a..b).ok_or_else(|| named(origin, format!("tensor '{name}': data_offsets {a}..{b} outside the {}-byte data section", data.len())))?;
        if let Some(i) = slice.chunks_exact(4).position(|c| !f32::from_le_bytes(c.try_into().unwrap()).is_finite()) {
            return Err(named(origin, format!("tensor '{name}' holds a non-finite value at element {i}")));
        }
    }
    Ok(())
}

/// The config stored in an own weight file.
pub fn read_config(path: &Path) -> Result<ModelConfig, ModelError> {
    config_in(&read_metadata(path)?, &path.display().to_string())
}

/// The config in an own weight file's metadata (format checked first).
fn config_in(meta: &serde_json::Map<String, serde_json::Value>, origin: &str) -> Result<ModelConfig, ModelError> {
    match meta.get(FORMAT_KEY).and_then(|v| v.as_str()) {
        Some(FORMAT_VERSION) => {}
        Some("1") => {
            return Err(named(
                origin,
                format!(
                    "{FORMAT_KEY} '1': weights from before the confidence output (SHDR changed shape); retrain them (`anygs2mesh train`) or use the shipped models/tiny.safetensors"
                ),
            ));
        }
        Some(other) => return Err(named(origin, format!("unknown {FORMAT_KEY} '{other}' (this build reads '{FORMAT_VERSION}')"))),
        None => {
            return Err(named(
                origin,
                format!("no '{FORMAT_KEY}' metadata: not an anygs2mesh weight file (import VGGT/DINOv2 checkpoints with `anygs2mesh weights import`)"),
            ));
        }
    }
    let json = meta.get(CONFIG_KEY).and_then(|v| v.as_str()).ok_or_else(|| named(origin, format!("missing '{CONFIG_KEY}' metadata")))?;
    let c: ModelConfig = serde_json::from_str(json).map_err(|e| named(origin, format!("field '{CONFIG_KEY}': {e}")))?;
    c.validate().map_err(|e| named(origin, format!("config: {e}")))?;
    Ok(c)
}

fn describe(r: &ApplyResult) -> String {
    let mut s = String::new();
    for e in &r.errors {
        s.push_str(&format!("\n  {e:?}"));
    }
    s
}

/// Loads an own weight file onto `device`.
pub fn load(path: &Path, device: Device) -> Result<Network, ModelError> {
    // The header first: a folder, a missing or a truncated file fails before it is read whole.
    read_metadata(path)?;
    let bytes = std::fs::read(path).map_err(|e| werr(path, format!("cannot read: {e}")))?;
    load_bytes(bytes, &path.display().to_string(), device)
}

/// Loads the shipped weights built into the binary ([`SHIPPED`]) onto `device`.
pub fn load_shipped(device: Device) -> Result<Network, ModelError> {
    load_bytes(SHIPPED.to_vec(), SHIPPED_NAME, device)
}

/// The config of the shipped weights.
pub fn shipped_config() -> Result<ModelConfig, ModelError> {
    config_in(&metadata_in(SHIPPED, SHIPPED_NAME)?, SHIPPED_NAME)
}

/// Loads an own weight file held in memory (`origin` names it in errors).
pub fn load_bytes(bytes: Vec<u8>, origin: &str, device: Device) -> Result<Network, ModelError> {
    let config = config_in(&metadata_in(&bytes, origin)?, origin)?;
    check_tensors_in(&bytes, &config, origin)?;
    let mut net = Network::new(config, device)?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).allow_partial(true).map_indices_contiguous(false);
    let r = net.net.load_from(&mut store).map_err(|e| named(origin, format!("{e}")))?;
    if !r.errors.is_empty() || !r.missing.is_empty() {
        let missing: Vec<&str> = r.missing.iter().map(|(k, _)| k.as_str()).collect();
        return Err(named(origin, format!("does not match its own config: missing {missing:?}{}", describe(&r))));
    }
    Ok(net)
}

/// Parameters that changed shape or are new in format 2 (SHDR's new inputs, outputs and the confidence skip).
pub const CHANGED_IN_FORMAT_2: &[&str] = &["shdr.fusion.enc.0.conv1.", "shdr.fusion.out.", "shdr.fusion.confidence_skip."];

/// Loads an own weight file of this format or of format 1 (before the confidence
/// output): format-1 files load every parameter except those in [`CHANGED_IN_FORMAT_2`],
/// which keep their fresh initialisation (their names are returned). For starting a
/// training run from older weights.
pub fn load_upgrading(path: &Path, device: Device) -> Result<(Network, Vec<String>), ModelError> {
    let meta = read_metadata(path)?;
    if meta.get(FORMAT_KEY).and_then(|v| v.as_str()) != Some("1") {
        return load(path, device).map(|n| (n, vec![]));
    }
    let json = meta.get(CONFIG_KEY).and_then(|v| v.as_str()).ok_or_else(|| werr(path, format!("missing '{CONFIG_KEY}' metadata")))?;
    let config: ModelConfig = serde_json::from_str(json).map_err(|e| werr(path, format!("field '{CONFIG_KEY}': {e}")))?;
    config.validate().map_err(|e| werr(path, format!("config: {e}")))?;
    let mut net = Network::new(config, device)?;
    let changed = |p: &str| CHANGED_IN_FORMAT_2.iter().any(|c| p.starts_with(c));
    let mut store = SafetensorsStore::from_file(path)
        .allow_partial(true)
        .map_indices_contiguous(false)
        .with_predicate(|p, _| !CHANGED_IN_FORMAT_2.iter().any(|c| p.starts_with(c)));
    let r = net.net.load_from(&mut store).map_err(|e| werr(path, format!("format 1 upgrade: {e}")))?;
    if !r.errors.is_empty() {
        return Err(werr(path, format!("format 1 upgrade:{}", describe(&r))));
    }
    // the changed layers are skipped by the filter (or absent from the file): fresh init
    let (mut reinit, missing): (Vec<String>, Vec<String>) = r.missing.iter().map(|(k, _)| k.clone()).partition(|k| changed(k));
    reinit.extend(r.skipped.iter().filter(|k| changed(k)).cloned());
    reinit.sort();
    reinit.dedup();
    if !missing.is_empty() {
        return Err(werr(path, format!("format 1 upgrade: missing {missing:?}")));
    }
    Ok((net, reinit))
}

/// Which public checkpoint layout to import.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Checkpoint {
    /// VGGT / StreamVGGT / STream3R (`aggregator.*`, `depth_head.*`, ...).
    Vggt,
    /// DINOv2 ViT (`patch_embed.*`, `blocks.*`, `norm.*`, ...).
    Dinov2,
}

/// What an import applied and ignored.
#[derive(Debug, Clone)]
pub struct ImportReport {
    pub applied: usize,
    /// Our parameters the checkpoint does not provide (they keep their init).
    pub not_in_checkpoint: Vec<String>,
    /// Checkpoint tensors with no counterpart here (e.g. VGGT's camera/point/track heads).
    pub unused: Vec<String>,
}

/// The key remapping (PyTorch name regex -> burn path) of a checkpoint layout.
pub fn remapping(kind: Checkpoint) -> Vec<(&'static str, &'static str)> {
    match kind {
        Checkpoint::Vggt => vec![
            (r"^aggregator\.patch_embed\.", "spge.rgb."),
            (r"^aggregator\.camera_token$", "spge.camera_token"),
            (r"^aggregator\.register_token$", "spge.register_token"),
            (r"^aggregator\.frame_blocks\.", "gsrt.frame_blocks."),
            (r"^aggregator\.global_blocks\.", "gsrt.global_blocks."),
            (r"^depth_head\.resize_layers\.0\.", "depth_head.resize0."),
            (r"^depth_head\.resize_layers\.1\.", "depth_head.resize1."),
            (r"^depth_head\.resize_layers\.3\.", "depth_head.resize3."),
            (r"\.resConfUnit1\.", ".res_unit1."),
            (r"\.resConfUnit2\.", ".res_unit2."),
            (r"\.output_conv2\.0\.", ".output_conv2a."),
            (r"\.output_conv2\.2\.", ".output_conv2b."),
        ],
        Checkpoint::Dinov2 => vec![(r"^", "spge.rgb.")],
    }
}

/// Imports a PyTorch-layout safetensors checkpoint into `net`.
pub fn import(net: &mut Network, path: &Path, kind: Checkpoint) -> Result<ImportReport, ModelError> {
    read_metadata(path)?; // clear error for non-safetensors input
    let mut store = SafetensorsStore::from_file(path).with_from_adapter(PyTorchToBurnAdapter).allow_partial(true).map_indices_contiguous(false);
    for (from, to) in remapping(kind) {
        store = store.with_key_remapping(from, to);
    }
    let r = net.net.load_from(&mut store).map_err(|e| werr(path, format!("{e}")))?;
    if !r.errors.is_empty() {
        return Err(werr(path, format!("{} tensor(s) do not fit this config (check `--config`):{}", r.errors.len(), describe(&r))));
    }
    if r.applied.is_empty() {
        return Err(werr(
            path,
            format!("no tensor matched the {kind:?} layout ({} unused keys, e.g. {:?})", r.unused.len(), r.unused.iter().take(5).collect::<Vec<_>>()),
        ));
    }
    Ok(ImportReport { applied: r.applied.len(), not_in_checkpoint: r.missing.into_iter().map(|(k, _)| k).collect(), unused: r.unused })
}
