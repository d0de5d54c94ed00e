//! `cargo bench --bench sim`: the same measurement as `grasplab bench sim`, GPU path vs
//! the CPU reference in one process. Env vars: GRASPLAB_BENCH_ENVS (default 4096),
//! GRASPLAB_BENCH_STEPS (default 20), GRASPLAB_BENCH_RES (default 64).

use grasplab::bench::{bench_cpu, bench_gpu};
use grasplab::config::SimConfig;
use grasplab::gpu::GpuContext;
use grasplab::sim::{PolicyKind, SimSetup};
use std::sync::Arc;

fn env_u32(k: &str, d: u32) -> u32 {
    std::env::var(k)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(d)
}

fn main() {
    let envs = env_u32("GRASPLAB_BENCH_ENVS", 4096);
    let steps = env_u32("GRASPLAB_BENCH_STEPS", 20);
    let res = env_u32("GRASPLAB_BENCH_RES", 64);
    let sim = SimConfig {
        resolution: res,
        ..Default::default()
    };
    let setup = SimSetup::new(sim, PolicyKind::Random, 0);
    let cpu = bench_cpu(&setup, envs.min(256), steps.min(5));
    println!(
        "cpu reference: {:.0} env-steps/s ({} envs)",
        cpu.env_steps_per_s, cpu.envs
    );
    match GpuContext::new(None) {
        Ok(ctx) => {
            let name = ctx.info.name.clone();
            let (g, _, _) = bench_gpu(Arc::new(ctx), &setup, envs, steps).expect("gpu bench");
            println!(
                "gpu path ({name}): {:.0} env-steps/s ({} envs); ratio gpu/cpu = {:.2}",
                g.env_steps_per_s,
                g.envs,
                g.env_steps_per_s / cpu.env_steps_per_s
            );
        }
        Err(e) => println!("no GPU adapter: {e}"),
    }
}
