//! The one place that creates the wgpu device. The simulator's buffers and burn's
//! tensors live on this same device: [`GpuContext::burn_device`] registers the
//! instance/adapter/device/queue with burn's wgpu runtime (cubecl) once.

use crate::error::{Error, Result};
use serde::Serialize;
#[cfg(feature = "learner")]
use std::sync::OnceLock;

/// Environment variable that forces an adapter by (case-insensitive) name substring.
pub const ADAPTER_ENV: &str = "GRASPLAB_ADAPTER";

pub struct GpuContext {
    pub instance: wgpu::Instance,
    pub adapter: wgpu::Adapter,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    /// What grasplab's own code sends to and reads from the device ([`Traffic`]).
    pub traffic: Traffic,
    #[cfg(feature = "learner")]
    burn: OnceLock<std::result::Result<burn::tensor::Device, String>>,
}

/// Counters of the device traffic grasplab's own code makes: queue submissions, compute
/// dispatches, and reads back to the host (count and bytes). burn's kernels (the learner's
/// forward, backward and searches on the wgpu path) submit through cubecl and are not in
/// these counters: the learner's uploads, reads and kernel launches are counted in
/// `learner::transfer`.
#[derive(Debug, Default)]
pub struct Traffic {
    pub submissions: std::sync::atomic::AtomicU64,
    pub dispatches: std::sync::atomic::AtomicU64,
    pub readbacks: std::sync::atomic::AtomicU64,
    pub readback_bytes: std::sync::atomic::AtomicU64,
}

/// A [`Traffic`] reading, or the difference of two.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct TrafficCount {
    pub submissions: u64,
    pub dispatches: u64,
    pub readbacks: u64,
    pub readback_bytes: u64,
}

impl Traffic {
    pub fn add(&self, c: &std::sync::atomic::AtomicU64, n: u64) {
        c.fetch_add(n, std::sync::atomic::Ordering::Relaxed);
    }

    pub fn read(&self) -> TrafficCount {
        let r = |c: &std::sync::atomic::AtomicU64| c.load(std::sync::atomic::Ordering::Relaxed);
        TrafficCount {
            submissions: r(&self.submissions),
            dispatches: r(&self.dispatches),
            readbacks: r(&self.readbacks),
            readback_bytes: r(&self.readback_bytes),
        }
    }
}

impl TrafficCount {
    /// The traffic since `earlier`.
    pub fn since(self, earlier: TrafficCount) -> TrafficCount {
        TrafficCount {
            submissions: self.submissions - earlier.submissions,
            dispatches: self.dispatches - earlier.dispatches,
            readbacks: self.readbacks - earlier.readbacks,
            readback_bytes: self.readback_bytes - earlier.readback_bytes,
        }
    }

    /// Per unit of work (env steps, iterations): each counter over `n`.
    pub fn per(self, n: u64) -> TrafficRate {
        let d = n.max(1) as f64;
        TrafficRate {
            submissions: self.submissions as f64 / d,
            dispatches: self.dispatches as f64 / d,
            readbacks: self.readbacks as f64 / d,
            readback_bytes: self.readback_bytes as f64 / d,
        }
    }
}

/// [`TrafficCount`] per unit of work.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct TrafficRate {
    pub submissions: f64,
    pub dispatches: f64,
    pub readbacks: f64,
    pub readback_bytes: f64,
}

/// What `grasplab info` prints.
#[derive(Clone, Debug, Serialize)]
pub struct AdapterReport {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub driver_info: String,
    pub software: bool,
    pub max_buffer_size: u64,
    pub max_storage_buffer_binding_size: u64,
    pub max_storage_buffers_per_shader_stage: u32,
    pub max_compute_workgroups_per_dimension: u32,
    pub max_compute_invocations_per_workgroup: u32,
    pub max_compute_workgroup_size_x: u32,
    pub min_storage_buffer_offset_alignment: u32,
}

fn rank(info: &wgpu::AdapterInfo) -> u32 {
    let t = match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    };
    let b = match info.backend {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
        _ => 1,
    };
    t * 2 + b
}

impl GpuContext {
    /// Pick an adapter (the forced one, else the best hardware one, else a software one)
    /// and create the device with the adapter's own limits.
    pub fn new(forced: Option<&str>) -> Result<Self> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        desc.backends = wgpu::Backends::PRIMARY;
        let instance = wgpu::Instance::new(desc);
        let mut adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::PRIMARY));
        if adapters.is_empty() {
            return Err(Error::NoAdapter {
                detail: " (wgpu saw no Vulkan, Metal or DX12 adapter)".into(),
            });
        }
        let env_forced = std::env::var(ADAPTER_ENV).ok().filter(|s| !s.is_empty());
        let forced = forced.map(str::to_string).or(env_forced);
        adapters.sort_by_key(|a| rank(&a.get_info()));
        let adapter = match &forced {
            Some(name) => {
                let want = name.to_lowercase();
                let pos = adapters
                    .iter()
                    .position(|a| a.get_info().name.to_lowercase().contains(&want));
                match pos {
                    Some(i) => adapters.swap_remove(i),
                    None => {
                        return Err(Error::AdapterNotFound {
                            wanted: name.clone(),
                            available: adapters
                                .iter()
                                .map(|a| {
                                    let i = a.get_info();
                                    format!("{} ({:?})", i.name, i.backend)
                                })
                                .collect::<Vec<_>>()
                                .join(", "),
                        });
                    }
                }
            }
            None => adapters.swap_remove(0),
        };
        let info = adapter.get_info();
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(
            adapter.request_device(&wgpu::DeviceDescriptor {
                label: Some("grasplab"),
                required_features: adapter
                    .features()
                    .difference(wgpu::Features::MAPPABLE_PRIMARY_BUFFERS),
                required_limits: limits.clone(),
                memory_hints: wgpu::MemoryHints::MemoryUsage,
                trace: wgpu::Trace::Off,
                // cubecl requests the same; needed so burn accepts the device as its own.
                experimental_features: unsafe { wgpu::ExperimentalFeatures::enabled() },
            }),
        )
        .map_err(|e| Error::RequestDevice(e.to_string()))?;
        if info.device_type == wgpu::DeviceType::Cpu {
            eprintln!(
                "grasplab: using software adapter `{}` ({:?}); expect CPU speed",
                info.name, info.backend
            );
        }
        Ok(GpuContext {
            instance,
            adapter,
            device,
            queue,
            info,
            limits,
            traffic: Traffic::default(),
            #[cfg(feature = "learner")]
            burn: OnceLock::new(),
        })
    }

    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    pub fn report(&self) -> AdapterReport {
        let l = &self.limits;
        AdapterReport {
            name: self.info.name.clone(),
            backend: format!("{:?}", self.info.backend),
            device_type: format!("{:?}", self.info.device_type),
            driver: self.info.driver.clone(),
            driver_info: self.info.driver_info.clone(),
            software: self.is_software(),
            max_buffer_size: l.max_buffer_size,
            max_storage_buffer_binding_size: l.max_storage_buffer_binding_size,
            max_storage_buffers_per_shader_stage: l.max_storage_buffers_per_shader_stage,
            max_compute_workgroups_per_dimension: l.max_compute_workgroups_per_dimension,
            max_compute_invocations_per_workgroup: l.max_compute_invocations_per_workgroup,
            max_compute_workgroup_size_x: l.max_compute_workgroup_size_x,
            min_storage_buffer_offset_alignment: l.min_storage_buffer_offset_alignment,
        }
    }

    /// burn's device for this very wgpu device (registered on first use).
    #[cfg(feature = "learner")]
    pub fn burn_device(&self) -> Result<burn::tensor::Device> {
        self.burn
            .get_or_init(|| {
                configure_cubecl(self.is_software());
                let setup = burn::tensor::wgpu::WgpuSetup {
                    instance: self.instance.clone(),
                    adapter: self.adapter.clone(),
                    device: self.device.clone(),
                    queue: self.queue.clone(),
                    backend: self.info.backend,
                };
                crate::learner::transfer::watch_kernel_launches();
                burn::tensor::Device::wgpu_options()
                    .setup(setup)
                    .init()
                    .map_err(|e| format!("{e:?}"))
            })
            .clone()
            .map_err(Error::Gpu)
    }

    /// Submit one command buffer (counted in [`Traffic::submissions`]).
    pub fn submit(&self, enc: wgpu::CommandEncoder) {
        self.traffic.add(&self.traffic.submissions, 1);
        self.queue.submit([enc.finish()]);
    }

    /// Block until all submitted work is done.
    pub fn wait(&self) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| Error::Gpu(e.to_string()))
    }

    /// Copy `size` bytes of `src` (from `offset`) to the host.
    pub fn read_buffer(&self, src: &wgpu::Buffer, offset: u64, size: u64) -> Result<Vec<u8>> {
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(src, offset, &staging, 0, size);
        self.submit(enc);
        self.traffic.add(&self.traffic.readbacks, 1);
        self.traffic.add(&self.traffic.readback_bytes, size);
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        self.wait()?;
        rx.recv()
            .map_err(|e| Error::Gpu(e.to_string()))?
            .map_err(|e| Error::Gpu(e.to_string()))?;
        let data = staging
            .slice(..)
            .get_mapped_range()
            .map_err(|e| Error::Gpu(e.to_string()))?
            .to_vec();
        staging.unmap();
        Ok(data)
    }
}

/// Environment variable naming the folder of cubecl's persistent caches (compiled kernels,
/// autotune results). Default: `$CARGO_TARGET_DIR/cubecl` when CARGO_TARGET_DIR is set (CI
/// keeps that folder between runs), else cubecl's own default (`target/environment` of the
/// outermost Cargo project above the working directory, or the user cache folder).
pub const KERNEL_CACHE_ENV: &str = "GRASPLAB_KERNEL_CACHE";

/// Where cubecl's persistent caches go (see [`KERNEL_CACHE_ENV`]); `None`: cubecl's default.
pub fn kernel_cache_dir() -> Option<std::path::PathBuf> {
    let var = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty());
    var(KERNEL_CACHE_ENV)
        .map(std::path::PathBuf::from)
        .or_else(|| var("CARGO_TARGET_DIR").map(|t| std::path::PathBuf::from(t).join("cubecl")))
}

/// cubecl's configuration, set once before burn's wgpu runtime starts: the persistent cache
/// folder, and on a software adapter the `minimal` autotune level (autotune benchmarks every
/// candidate kernel, which costs minutes on lavapipe and picks nothing that matters there).
/// `CUBECL_AUTOTUNE_LEVEL` and a `cubecl.toml` still win over these defaults.
#[cfg(feature = "learner")]
fn configure_cubecl(software: bool) {
    use burn::cubecl::config::{CubeClRuntimeConfig, RuntimeConfig, cache::CacheConfig};
    let mut c = CubeClRuntimeConfig::from_current_dir();
    if let Some(dir) = kernel_cache_dir() {
        c.environment.path = CacheConfig::Directory(dir);
    }
    if software && std::env::var_os("CUBECL_AUTOTUNE_LEVEL").is_none() {
        c.autotune.level = burn::cubecl::config::autotune::AutotuneLevel::Minimal;
    }
    // false when already set or read (a second device in one process): keep that one
    let _ = CubeClRuntimeConfig::try_set(c.override_from_env());
}
