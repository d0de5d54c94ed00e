//! `cargo bench --bench train`: the same measurement as `grasplab bench train --baseline`
//! (`learner::bench::bench_train`), on the CPU (flex): the fast conv2d against burn's own
//! conv2d in one process, so the printed ratio is meaningful on any machine.
//! Env vars: GRASPLAB_BENCH_DATASET (an existing dataset; default: collect 300 random
//! trajectories at 64x64 into a temporary folder), GRASPLAB_BENCH_BATCH (default 256),
//! GRASPLAB_BENCH_STEPS (default 5).

use burn::tensor::Device;
use grasplab::collect::{CollectOpts, CollectSpec, collect};
use grasplab::config::{Scene, SimConfig};
use grasplab::dataset::DatasetReader;
use grasplab::learner::bench::bench_train;
use grasplab::learner::qtopt::TrainFile;
use grasplab::sim::{PolicyConfig, PolicyKind};
use std::path::PathBuf;

fn env_u32(k: &str, d: u32) -> u32 {
    std::env::var(k)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(d)
}

fn main() {
    let batch = env_u32("GRASPLAB_BENCH_BATCH", 256) as usize;
    let steps = env_u32("GRASPLAB_BENCH_STEPS", 5);
    let tmp = std::env::temp_dir().join(format!("grasplab-bench-train-{}", std::process::id()));
    let dir = match std::env::var_os("GRASPLAB_BENCH_DATASET") {
        Some(d) => PathBuf::from(d),
        None => {
            let spec = CollectSpec {
                sim: SimConfig {
                    scene: Scene::Single,
                    ..Default::default()
                },
                policy: PolicyKind::Random,
                policy_cfg: PolicyConfig::default(),
                trajectories: 300,
                shard_trajectories: 300,
                seed: 0,
            };
            let opts = CollectOpts {
                out: tmp.clone(),
                envs: 300,
                shard: (0, 1),
                resume: false,
                force: true,
                progress: false,
            };
            collect(&spec, &opts, None).expect("collect the benchmark dataset");
            tmp.clone()
        }
    };
    let data = std::sync::Arc::new(DatasetReader::open(&dir).expect("open the dataset"));
    let mut file = TrainFile::default();
    file.train.batch_size = batch;
    let r = bench_train(
        &data,
        &file,
        &Device::flex(),
        "cpu (flex)".into(),
        steps,
        true,
        grasplab::learner::peer::PeerMode::Auto,
    )
    .expect("bench train");
    println!("{r}");
    let _ = std::fs::remove_dir_all(&tmp);
}
