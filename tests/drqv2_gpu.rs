//! DrQ-v2 online on the GPU path (the wgpu simulator, burn's wgpu backend on the same
//! device, the actor's actions written on the device) against the CPU path (the reference
//! simulator, flex), for the first iterations of a tiny run. On a machine without any wgpu
//! adapter the test says so and passes, except under CI (CI=true), where .ci/run installs
//! lavapipe and a missing adapter is a failure.
//!
//! Tolerance: the two backends sum in different orders, so the logged losses and Q agree to
//! 1e-3 absolute (not bit for bit); the episodes and env steps, which only a flipped grasp
//! outcome could change, must be identical.

use grasplab::config::SimConfig;
use grasplab::gpu::GpuContext;
use grasplab::learner::drqv2::{DrqV2Config, train_online};
use grasplab::learner::harness::TrainOpts;
use std::sync::Arc;

mod common;

#[test]
fn online_loop_on_the_gpu_path_matches_the_cpu_path() {
    let Some(ctx) = common::gpu() else {
        return;
    };
    let sim = SimConfig {
        resolution: 24,
        t_max: 4,
        start_height: 0.1,
        ..Default::default()
    };
    let cfg = DrqV2Config {
        batch_size: 8,
        hidden: 16,
        warmup_steps: 3,
        envs: 5,
        iterations: 8,
        log_every: 1,
        eval_every: 0,
        ..Default::default()
    };
    let tmp = tempfile::tempdir().unwrap();
    let run = |name: &str, ctx: Option<Arc<GpuContext>>| {
        let out = tmp.path().join(name);
        let o = TrainOpts {
            force: true,
            ..TrainOpts::online(&out)
        };
        train_online(cfg.clone(), sim.clone(), &o, ctx).unwrap();
        std::fs::read_to_string(out.join("train_log.csv")).unwrap()
    };
    let cpu = run("cpu", None);
    let t0 = std::time::Instant::now();
    let gpu = run("gpu", Some(ctx));
    eprintln!(
        "GPU path: {:.1} s for 8 iterations (first use compiles kernels)",
        t0.elapsed().as_secs_f64()
    );
    let rows = |s: &str| -> Vec<Vec<f64>> {
        s.lines()
            .skip(1)
            .map(|l| l.split(',').map(|f| f.parse().unwrap()).collect())
            .collect()
    };
    let (c, g) = (rows(&cpu), rows(&gpu));
    assert_eq!(c.len(), 8);
    assert_eq!(c.len(), g.len());
    for (rc, rg) in c.iter().zip(&g) {
        // iteration, env_steps, episodes, reward, gsr, mean length: identical
        assert_eq!(rc[..6], rg[..6], "cpu {rc:?} vs gpu {rg:?}");
        // critic loss, actor loss, q: within 1e-3
        for k in 6..9 {
            assert!(
                (rc[k] - rg[k]).abs() < 1e-3,
                "column {k}: cpu {rc:?} vs gpu {rg:?}"
            );
        }
    }
}
