//! Fitting checkpoints: everything a run needs to continue bit for bit (parameters, Adam
//! moments and step, density statistics, iteration), written atomically.
//!
//! Layout: magic `AGS2MFIT`, u32 version, u32 header length, a JSON header (the config,
//! the iteration, the Gaussian count, the view count), then little-endian f32 arrays in a
//! fixed order.

use super::{FitConfig, Fitter};
use crate::error::{Error, Result};
use crate::render::grad::{GaussianParams, SH_STORED};
use serde::{Deserialize, Serialize};
use std::path::Path;

const MAGIC: &[u8; 8] = b"AGS2MFIT";
const VERSION: u32 = 1;

#[derive(Serialize, Deserialize)]
struct Header {
    config: FitConfig,
    iteration: u32,
    adam_step: u64,
    gaussians: usize,
    views: usize,
    extent: f32,
}

fn push_params(out: &mut Vec<u8>, p: &GaussianParams<f32>) {
    out.extend_from_slice(bytemuck::cast_slice(&p.means));
    out.extend_from_slice(bytemuck::cast_slice(&p.log_scales));
    out.extend_from_slice(bytemuck::cast_slice(&p.quats));
    out.extend_from_slice(bytemuck::cast_slice(&p.opacity_logits));
    out.extend_from_slice(bytemuck::cast_slice(&p.sh));
}

struct Reader<'a> {
    b: &'a [u8],
    off: usize,
    path: &'a Path,
}

impl Reader<'_> {
    fn take(&mut self, n: usize, what: &str) -> Result<&[u8]> {
        if self.off + n > self.b.len() {
            return Err(Error::input(
                self.path,
                format!("checkpoint truncated at byte {} reading {what} ({n} bytes needed, {} left)", self.off, self.b.len() - self.off),
            ));
        }
        let s = &self.b[self.off..self.off + n];
        self.off += n;
        Ok(s)
    }

    fn floats(&mut self, n: usize, what: &str) -> Result<Vec<f32>> {
        Ok(self.take(n * 4, what)?.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect())
    }

    fn arr<const N: usize>(&mut self, n: usize, what: &str) -> Result<Vec<[f32; N]>> {
        Ok(self.floats(n * N, what)?.chunks_exact(N).map(|c| c.try_into().unwrap()).collect())
    }

    fn params(&mut self, n: usize, what: &str) -> Result<GaussianParams<f32>> {
        Ok(GaussianParams {
            means: self.arr(n, &format!("{what} means"))?,
            log_scales: self.arr(n, &format!("{what} log-scales"))?,
            quats: self.arr(n, &format!("{what} quaternions"))?,
            opacity_logits: self.floats(n, &format!("{what} opacities"))?,
            sh: self.arr(n * SH_STORED, &format!("{what} SH"))?,
        })
    }
}

impl Fitter {
    /// Writes the state to `path` (temporary file + rename).
    pub fn save_checkpoint(&self, path: &Path, views: usize) -> Result<()> {
        let header = Header {
            config: self.config.clone(),
            iteration: self.iteration,
            adam_step: self.adam.step,
            gaussians: self.params.len(),
            views,
            extent: self.extent,
        };
        let json = serde_json::to_vec(&header).expect("serialisable");
        let mut out = Vec::with_capacity(self.params.len() * 4 * 3 * 64 + json.len() + 16);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&VERSION.to_le_bytes());
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(&json);
        push_params(&mut out, &self.params);
        push_params(&mut out, &self.adam.m);
        push_params(&mut out, &self.adam.v);
        for v in [&self.stats.grad_accum, &self.stats.count, &self.stats.max_radius] {
            out.extend_from_slice(bytemuck::cast_slice(v));
        }
        crate::error::write_atomic(path, &out)
    }

    /// Restores the state saved by [`Fitter::save_checkpoint`] into this fitter, which must
    /// have been created with the same config and views (else an error says what differs).
    pub fn load_checkpoint(&mut self, path: &Path, views: usize) -> Result<()> {
        let b = crate::error::read_file(path)?;
        let mut r = Reader { b: &b, off: 0, path };
        if r.take(8, "magic")? != MAGIC {
            return Err(Error::input(path, "not an anygs2mesh fit checkpoint (bad magic)"));
        }
        let version = u32::from_le_bytes(r.take(4, "version")?.try_into().unwrap());
        if version != VERSION {
            return Err(Error::input(path, format!("checkpoint version {version} is not supported (expected {VERSION})")));
        }
        let len = u32::from_le_bytes(r.take(4, "header length")?.try_into().unwrap()) as usize;
        let header: Header = serde_json::from_slice(r.take(len, "header")?).map_err(|e| Error::input(path, format!("checkpoint header: {e}")))?;
        if header.config != self.config {
            return Err(Error::input(
                path,
                "checkpoint was written with other fit settings; delete it to start over, or rerun with the settings it was made with",
            ));
        }
        if header.views != views {
            return Err(Error::input(path, format!("checkpoint was written for {} views, this run has {views}", header.views)));
        }
        let n = header.gaussians;
        let params = r.params(n, "parameters")?;
        let m = r.params(n, "Adam first moments")?;
        let v = r.params(n, "Adam second moments")?;
        let grad_accum = r.floats(n, "gradient statistics")?;
        let count = r.floats(n, "visibility counts")?;
        let max_radius = r.floats(n, "screen radii")?;
        if r.off != b.len() {
            return Err(Error::input(path, format!("checkpoint has {} trailing bytes", b.len() - r.off)));
        }
        if !params.all_finite() {
            return Err(Error::input(path, "checkpoint parameters are not finite"));
        }
        self.params = params;
        self.adam.m = m;
        self.adam.v = v;
        self.adam.step = header.adam_step;
        self.stats = super::density::DensityStats { grad_accum, count, max_radius };
        self.iteration = header.iteration;
        self.extent = header.extent;
        Ok(())
    }
}
