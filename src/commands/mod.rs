//! The work of the commands, as library functions that `src/cli.rs` dispatches to, grouped
//! by subject: the simulator ([`sim`]), datasets ([`data`]), looking into a learner
//! ([`learning`]) and the [`quickstart`]. Each returns the figures it reports as one JSON
//! object (the `--json` output); `*_human` functions render them for people.

use crate::bench::{SimBench, bench_cpu, bench_gpu, peak_rss_bytes};
use crate::collect::{CollectOpts, CollectSpec, collect_with};
use crate::config::{ObjectSet, Scene, SimConfig};
use crate::dataset::{DatasetReader, Stats, stats};
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::io::{ensure_dir, obs_grid, write_atomic, write_png};
use crate::learner::eval::{Greedy, Scorer, act};
use crate::learner::harness::TrainOpts;
use crate::learner::maximizer::{Maximizer, MaximizerKind};
use crate::learner::qtopt::TrainFile;
use crate::learner::qtopt::{eval_checkpoint, eval_point, load_checkpoint, train};
use crate::learner::run::{burn_device, device_name};
use crate::settings::Config;
use crate::sim::rollout::{ActionSource, Behaviour};
use crate::sim::{AnySim, PolicyKind, SimSetup, run_episodes, wilson95};
use rand::SeedableRng;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

mod data;
mod learning;
mod quickstart;
mod sim;

pub use data::*;
pub use learning::*;
pub use quickstart::*;
pub use sim::*;

pub fn save_config(out: &Path, cfg: &Config, extra: &serde_json::Value) -> Result<()> {
    write_atomic(&out.join("config.toml"), cfg.to_toml().as_bytes())?;
    write_atomic(
        &out.join("run.json"),
        serde_json::to_string_pretty(extra)
            .expect("json")
            .as_bytes(),
    )
}
