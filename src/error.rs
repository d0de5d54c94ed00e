//! Typed errors of the library; `main` maps them to a message and a non-zero exit.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("invalid value for `{key}`: {value} (allowed: {allowed})")]
    InvalidValue {
        key: String,
        value: String,
        allowed: String,
    },
    #[error("config file {path}: {message}")]
    Config { path: PathBuf, message: String },
    #[error(
        "no GPU adapter found{detail}. Install a Vulkan driver (on Debian/Ubuntu a software one: `apt-get install mesa-vulkan-drivers`) or run with `--device cpu`"
    )]
    NoAdapter { detail: String },
    #[error("adapter `{wanted}` not found; available adapters: {available}")]
    AdapterNotFound { wanted: String, available: String },
    #[error("could not create the wgpu device: {0}")]
    RequestDevice(String),
    #[error("{what} needs {needed} but the device limit `{limit}` is {allowed}")]
    DeviceLimit {
        what: String,
        limit: &'static str,
        needed: u64,
        allowed: u64,
    },
    #[error("GPU error: {0}")]
    Gpu(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: output already exists (use a new directory or --force)")]
    OutputExists { path: PathBuf },
    #[error("image encoding failed for {path}: {message}")]
    Image { path: PathBuf, message: String },
    /// A dataset whose manifest or shards cannot be read as one.
    #[error("dataset {path}: {message}")]
    Dataset { path: PathBuf, message: String },
    /// A shard whose bytes do not match its manifest entry.
    #[error("{path}: checksum mismatch: {message}")]
    Checksum { path: PathBuf, message: String },
    /// A checkpoint, dataset or config that does not fit what it is used with.
    #[error("{path}: {what} is {found} there but {expected} here; {hint}")]
    Mismatch {
        path: PathBuf,
        what: &'static str,
        found: String,
        expected: String,
        hint: &'static str,
    },
    /// Saving or loading a checkpoint's networks or optimizer state failed.
    #[error("{path}: could not {action} the {what}: {message}")]
    Checkpoint {
        path: PathBuf,
        action: &'static str,
        what: &'static str,
        message: String,
    },
    /// An output directory that already holds a run or dataset.
    #[error("{path}: already holds {holds}; {hint}")]
    Occupied {
        path: PathBuf,
        holds: String,
        hint: &'static str,
    },
    /// A run directory that another process is training into: its `.lock` file is held.
    #[error(
        "{path}: another process is writing this run (it holds {path}/.lock); wait for it to finish or stop it, then resume"
    )]
    Busy { path: PathBuf },
    /// Training produced a non-finite loss (the experiment runner records the cell as
    /// diverged).
    #[error("training diverged at iteration {iteration}: loss {loss} (see {log})")]
    Diverged {
        iteration: u64,
        loss: f32,
        log: PathBuf,
    },
    #[error("{path}: no such dataset directory")]
    NoDataset { path: PathBuf },
    /// An experiment plan that cannot run as written.
    #[error("experiment plan: {0}")]
    Plan(String),
    /// Dataset parts that do not join into one dataset.
    #[error("dataset merge: {0}")]
    Merge(String),
    #[error("{0}")]
    Other(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
    /// `Ok(())` if `ok`, else the error naming `key`, its value and the allowed range.
    pub fn check(key: &str, ok: bool, value: impl std::fmt::Display, allowed: &str) -> Result<()> {
        if ok {
            Ok(())
        } else {
            Err(Error::invalid(key, value, allowed))
        }
    }
    pub fn invalid(key: &str, value: impl std::fmt::Display, allowed: &str) -> Self {
        Error::InvalidValue {
            key: key.to_string(),
            value: value.to_string(),
            allowed: allowed.to_string(),
        }
    }
}
