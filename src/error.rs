//! The crate's error type. Every error caused by input names the file (or stream) and,
//! where it can, the field, element row or byte offset that is wrong.

use std::path::Path;

/// Errors of anygs2mesh. Input errors are values, never panics.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An I/O failure on a named file.
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// Malformed, truncated or semantically invalid input, with its location in `message`.
    #[error("{file}: {message}")]
    Input { file: String, message: String },
    /// An invalid configuration value (a CLI flag or an API argument).
    #[error("invalid configuration: {0}")]
    Config(String),
    /// The TSDF would need more blocks than its configured budget.
    #[error(
        "TSDF block budget exceeded: {needed} blocks needed, budget is {budget} blocks \
         ({budget_mib:.0} MiB); raise --max-blocks, use a larger --voxel-size or a tighter --depth-max"
    )]
    BlockBudget { needed: usize, budget: usize, budget_mib: f64 },
    /// The network failed (weights, input shapes, KV budget).
    #[error(transparent)]
    Model(#[from] crate::model::ModelError),
    /// The network failed on one view.
    #[error("view {sequence} ('{camera}'): {source}")]
    ModelView {
        sequence: u64,
        camera: String,
        #[source]
        source: crate::model::ModelError,
    },
    /// A view that cannot be integrated as it is (no priors and no scene, wrong sizes, a
    /// camera that is not valid).
    #[error("view {sequence}: {message}")]
    View { sequence: u64, message: String },
    /// A transport (iceoryx2, Rerun) failed; `what` names the operation.
    #[error("{transport} {what}: {message}")]
    Transport { transport: &'static str, what: String, message: String },
    /// A peer stopped responding (no heartbeat).
    #[error("{0}")]
    PeerGone(String),
    /// Training cannot start or go on (a run directory that holds another run, a
    /// checkpoint that does not load, a non-finite loss, settings that train nothing).
    #[error("training: {0}")]
    Training(String),
    /// The GPU path failed (no adapter, a device error, a readback that did not map).
    #[error("GPU: {0}")]
    Gpu(String),
    /// A pipeline stage panicked (a bug: the panic message was printed above).
    #[error("the {0} thread panicked")]
    StagePanicked(&'static str),
}

/// Result alias used across the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An input error about `file` (any displayable name: a path, a topic, a stream).
    pub fn input(file: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Input { file: file.as_ref().display().to_string(), message: message.into() }
    }

    /// An I/O error on `path`.
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io { path: path.as_ref().display().to_string(), source }
    }
}

/// Reads a whole file, mapping the error to [`Error::Io`] with the path.
pub fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// Writes `bytes` to `path` through a temporary file in the same folder, an fsync and a
/// rename, so a reader never sees a half-written file and a failed write (a full disk, a
/// kill) leaves the old one intact.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write as _;
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let Some(tmp) = staging_path(path) else {
        // A pipe or a device: written in place.
        return std::fs::write(path, bytes).map_err(|e| Error::io(path, e));
    };
    let res = std::fs::File::create(&tmp)
        .and_then(|mut f| {
            f.write_all(bytes)?;
            f.sync_all()
        })
        .and_then(|_| std::fs::rename(&tmp, path))
        .map(|_| {
            // Make the rename itself durable (best effort: not every filesystem syncs folders).
            if let Ok(d) = std::fs::File::open(dir) {
                let _ = d.sync_all();
            }
        });
    if let Err(e) = res {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    Ok(())
}

/// The temporary name beside `path` to write it under before a rename, or `None` when
/// `path` exists and is not a regular file (a pipe or a device is written in place).
pub fn staging_path(path: &Path) -> Option<std::path::PathBuf> {
    if std::fs::metadata(path).is_ok_and(|m| !m.is_file()) {
        return None;
    }
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "out".into());
    Some(dir.join(format!(".{name}.tmp-{}", std::process::id())))
}
