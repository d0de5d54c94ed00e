//! Throughput measurements. Each compares the GPU path with the CPU reference in the
//! same process, so the ratio is meaningful on any machine.

use crate::error::Result;
use crate::gpu::GpuContext;
use crate::sim::SimSetup;
use crate::sim::cpu::CpuSim;
use crate::sim::gpu::GpuSim;
use serde::Serialize;
use std::sync::Arc;
use std::time::Instant;

#[derive(Clone, Debug, Serialize)]
pub struct PathRate {
    pub envs: u32,
    pub steps: u32,
    pub seconds: f64,
    pub env_steps_per_s: f64,
    pub frames_per_s: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct SimBench {
    pub adapter: String,
    pub software_adapter: bool,
    pub resolution: u32,
    pub scene: String,
    pub policy: String,
    pub gpu: Option<PathRate>,
    pub cpu: PathRate,
    /// GPU env-steps/s over CPU env-steps/s.
    pub speedup: Option<f64>,
    /// Bytes of the simulator's device buffers.
    pub gpu_buffer_bytes: Option<u64>,
    /// What one batched step of the timed loop sends to and reads from the device (queue
    /// submissions, compute dispatches, host reads and their bytes; [`crate::gpu::Traffic`]).
    pub gpu_traffic_per_step: Option<crate::gpu::TrafficRate>,
    /// The same for a collection step: the policy step, then the packed observations and the
    /// step infos read back, as `collect` does on the wgpu path.
    pub gpu_collect_traffic_per_step: Option<crate::gpu::TrafficRate>,
    /// Peak resident memory of this process (VmHWM), bytes.
    pub peak_rss_bytes: u64,
    pub cpu_threads: usize,
}

/// Minor and major page faults of this process so far, from /proc/self/stat (0 where
/// unavailable).
pub fn page_faults() -> (u64, u64) {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // fields after the parenthesised command name: state is field 3, minflt 10, majflt 12
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<u64> = rest
        .split_whitespace()
        .map(|x| x.parse().unwrap_or(0))
        .collect();
    (
        f.get(7).copied().unwrap_or(0),
        f.get(9).copied().unwrap_or(0),
    )
}

/// Peak resident set size of this process, from /proc (0 where unavailable).
pub fn peak_rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|v| v.parse::<u64>().ok())
            })
        })
        .map(|kb| kb * 1024)
        .unwrap_or(0)
}

fn rate(envs: u32, steps: u32, seconds: f64) -> PathRate {
    let es = envs as f64 * steps as f64 / seconds.max(1e-12);
    PathRate {
        envs,
        steps,
        seconds,
        env_steps_per_s: es,
        frames_per_s: es, // one observation frame per env-step (plus final frames)
    }
}

/// Time `steps` policy steps (with rendering) on the GPU path.
pub fn bench_gpu(
    ctx: Arc<GpuContext>,
    setup: &SimSetup,
    envs: u32,
    steps: u32,
) -> Result<(PathRate, u64, [crate::gpu::TrafficRate; 2])> {
    let sim = GpuSim::new(ctx.clone(), setup, envs)?;
    sim.step_policy_n(2); // warm-up: pipelines, first dispatches
    ctx.wait()?;
    let before = ctx.traffic.read();
    let t0 = Instant::now();
    for _ in 0..steps {
        sim.step_policy();
    }
    ctx.wait()?;
    let secs = t0.elapsed().as_secs_f64();
    let traffic = ctx.traffic.read().since(before).per(steps as u64);
    // a collection step: the step, the packed frames and the infos read back
    let packer = crate::sim::pack::Packer::new(&ctx.device);
    let before = ctx.traffic.read();
    for _ in 0..steps.min(4) {
        sim.step_policy();
        packer.pack(&sim, false)?;
        sim.read_info()?;
    }
    let collect = ctx.traffic.read().since(before).per(steps.min(4) as u64);
    let per = GpuSim::obs_bytes_per_env(setup.sim.resolution);
    let bytes = envs as u64 * (2 * per + 48 + 8 * 48 + 16 + 32 + 4);
    Ok((rate(envs, steps, secs), bytes, [traffic, collect]))
}

/// Time `steps` policy steps (with rendering) on the CPU reference.
pub fn bench_cpu(setup: &SimSetup, envs: u32, steps: u32) -> PathRate {
    let mut sim = CpuSim::new(setup, envs);
    sim.step_policy();
    let t0 = Instant::now();
    for _ in 0..steps {
        sim.step_policy();
    }
    rate(envs, steps, t0.elapsed().as_secs_f64())
}
