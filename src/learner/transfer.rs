//! What the learner moves between host memory and its device, counted: every tensor it
//! uploads from host memory, every tensor it reads back, and, on the wgpu path, every
//! kernel burn launches through cubecl.
//!
//! The simulator's own device traffic is in [`crate::gpu::Traffic`]; burn's kernels do not
//! pass through it. Here the uploads and reads are counted where the learner makes them
//! ([`upload`], [`read`], [`super::nets::read_scalars`]), so the counts are the same on
//! every device: on flex an "upload" is a host copy, and the counts say what the same code
//! moves across the bus on a GPU. Kernel launches are counted by a cubecl launch observer,
//! installed when burn's wgpu device is created ([`watch_kernel_launches`]); flex launches
//! no kernels. cubecl batches its launches into queue submissions itself
//! (`CUBECL_WGPU_MAX_TASKS`, and before each read), which no public hook shows, so the
//! learner's submissions are not counted.
//!
//! The counters are process-wide: a measurement takes a [`Transfers::now`] before and after
//! the work, and means what it says only while nothing else in the process runs learner
//! work (the benchmarks; one CLI command).

use burn::tensor::kind::Basic;
use burn::tensor::{Device, Tensor, TensorData};
use serde::Serialize;
use std::sync::atomic::{AtomicU64, Ordering};

static UPLOADS: AtomicU64 = AtomicU64::new(0);
static UPLOAD_BYTES: AtomicU64 = AtomicU64::new(0);
static READS: AtomicU64 = AtomicU64::new(0);
static READ_BYTES: AtomicU64 = AtomicU64::new(0);
static KERNEL_LAUNCHES: AtomicU64 = AtomicU64::new(0);

fn add(c: &AtomicU64, n: u64) {
    c.fetch_add(n, Ordering::Relaxed);
}

/// `data` as a float tensor on `dev`, counted as one upload of its bytes.
pub fn upload<const D: usize>(data: TensorData, dev: &Device) -> Tensor<D> {
    upload_as(data, dev)
}

/// `data` as a tensor of kind `K` (Int, Bool) on `dev`, counted as one upload of its bytes.
pub fn upload_as<const D: usize, K: Basic>(data: TensorData, dev: &Device) -> Tensor<D, K> {
    add(&UPLOADS, 1);
    add(&UPLOAD_BYTES, data.as_bytes().len() as u64);
    Tensor::from_data(data, dev)
}

/// `t`'s values in host memory, counted as one read of its bytes.
pub fn read<const D: usize, K: Basic>(t: Tensor<D, K>) -> TensorData {
    let d = t.into_data();
    count_read(d.as_bytes().len());
    d
}

/// Count one read of `bytes` made elsewhere (a transaction of several tensors).
pub fn count_read(bytes: usize) {
    add(&READS, 1);
    add(&READ_BYTES, bytes as u64);
}

/// The counters' totals, or the difference of two readings.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Transfers {
    /// Tensors created from host memory, and their bytes.
    pub uploads: u64,
    pub upload_bytes: u64,
    /// Host reads of tensors (one per transaction), and their bytes.
    pub reads: u64,
    pub read_bytes: u64,
    /// Kernels burn launched through cubecl (the wgpu path; 0 on flex).
    pub kernel_launches: u64,
}

impl Transfers {
    /// The totals since the process started.
    pub fn now() -> Self {
        let r = |c: &AtomicU64| c.load(Ordering::Relaxed);
        Transfers {
            uploads: r(&UPLOADS),
            upload_bytes: r(&UPLOAD_BYTES),
            reads: r(&READS),
            read_bytes: r(&READ_BYTES),
            kernel_launches: r(&KERNEL_LAUNCHES),
        }
    }

    /// What was counted since `earlier`.
    pub fn since(self, earlier: Transfers) -> Transfers {
        Transfers {
            uploads: self.uploads - earlier.uploads,
            upload_bytes: self.upload_bytes - earlier.upload_bytes,
            reads: self.reads - earlier.reads,
            read_bytes: self.read_bytes - earlier.read_bytes,
            kernel_launches: self.kernel_launches - earlier.kernel_launches,
        }
    }

    /// Each counter over `n` units of work (iterations, env steps).
    pub fn per(self, n: u64) -> TransferRate {
        let d = n.max(1) as f64;
        TransferRate {
            uploads: self.uploads as f64 / d,
            upload_bytes: self.upload_bytes as f64 / d,
            reads: self.reads as f64 / d,
            read_bytes: self.read_bytes as f64 / d,
            kernel_launches: self.kernel_launches as f64 / d,
        }
    }
}

impl std::fmt::Display for TransferRate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:.1} uploads ({:.1} KiB), {:.1} host reads ({:.0} bytes), {:.1} kernel launches",
            self.uploads,
            self.upload_bytes / 1024.0,
            self.reads,
            self.read_bytes,
            self.kernel_launches
        )
    }
}

/// [`Transfers`] per unit of work.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct TransferRate {
    pub uploads: f64,
    pub upload_bytes: f64,
    pub reads: f64,
    pub read_bytes: f64,
    pub kernel_launches: f64,
}

struct CountLaunches;

impl burn::cubecl::logging::LaunchObserver for CountLaunches {
    fn launched(&self, _kernel: &'static str) {
        add(&KERNEL_LAUNCHES, 1);
    }
}

static WATCH: std::sync::OnceLock<burn::cubecl::logging::LaunchObservation> =
    std::sync::OnceLock::new();

/// Count every kernel launch cubecl issues, for the rest of the process (idempotent). The
/// observer costs one atomic add per launch.
pub fn watch_kernel_launches() {
    WATCH.get_or_init(|| {
        burn::cubecl::logging::LaunchObservation::new(std::sync::Arc::new(CountLaunches))
    });
}
