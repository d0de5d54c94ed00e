//! What the integration tests share: the wgpu context of the GPU tests, and the tiny
//! mixed-policy datasets the learner tests train on. Each test crate uses some of these.
#![allow(dead_code)]

use grasplab::collect::{CollectOpts, CollectSpec, collect};
use grasplab::config::{ActionFrame, Scene, SimConfig};
use grasplab::dataset::DatasetReader;
use grasplab::gpu::GpuContext;
use grasplab::sim::{PolicyConfig, PolicyKind};
use std::path::Path;
use std::sync::{Arc, OnceLock};

/// The wgpu context of the GPU tests, made once per test binary. Without an adapter the GPU
/// tests are skipped, saying so, where `GRASPLAB_SKIP_GPU=1` or outside CI; under CI (which
/// installs lavapipe) a missing adapter fails them.
pub fn gpu() -> Option<Arc<GpuContext>> {
    static CTX: OnceLock<Option<Arc<GpuContext>>> = OnceLock::new();
    CTX.get_or_init(|| match GpuContext::new(None) {
        Ok(c) => Some(Arc::new(c)),
        Err(e) => {
            let skip = std::env::var("GRASPLAB_SKIP_GPU").as_deref() == Ok("1");
            let ci = std::env::var("CI").as_deref() == Ok("true");
            assert!(
                skip || !ci,
                "CI must provide a wgpu adapter (lavapipe): {e}"
            );
            eprintln!("GPU tests skipped (no wgpu adapter): {e}");
            None
        }
    })
    .clone()
}

/// The spec of a tiny mixed-policy dataset of the single scene at 16 x 16.
pub fn tiny_spec(trajectories: u64, shard_trajectories: u32, seed: u64) -> CollectSpec {
    CollectSpec {
        sim: SimConfig {
            scene: Scene::Single,
            resolution: 16,
            ..Default::default()
        },
        policy: PolicyKind::Mixed,
        policy_cfg: PolicyConfig::default(),
        trajectories,
        shard_trajectories,
        seed,
    }
}

/// Collect `spec` into `dir` with `envs` envs on the CPU path, and open it.
pub fn collect_in(dir: &Path, spec: &CollectSpec, envs: u32) -> DatasetReader {
    let opts = CollectOpts {
        out: dir.to_path_buf(),
        envs,
        shard: (0, 1),
        resume: false,
        force: true,
        progress: false,
    };
    collect(spec, &opts, None).unwrap();
    DatasetReader::open(dir).unwrap()
}

/// A tiny dataset in `frame` (see [`tiny_spec`]), collected into `dir`.
pub fn tiny_dataset_in(dir: &Path, trajectories: u64, frame: ActionFrame) -> DatasetReader {
    let mut spec = tiny_spec(trajectories, 100, 1);
    spec.sim.action_frame = frame;
    collect_in(dir, &spec, 64)
}
