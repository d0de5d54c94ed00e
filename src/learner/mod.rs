//! The offline learner: the Q-network, the batched maximisers, QT-Opt with CQL, and
//! evaluation in the simulator.

pub mod augment;
pub mod batchnorm;
pub mod bench;
pub mod conv;
pub mod diagnose;
pub mod drqv2;
pub mod dt;
pub mod eval;
pub mod harness;
pub mod head;
pub mod heatmap;
pub mod maximizer;
pub mod nets;
pub mod peer;
pub mod qnet;
pub mod qtopt;
pub mod replay;
pub mod run;
pub mod search_quality;
pub mod transfer;

/// Held while a learner seeds burn's device RNG and initialises its networks: the RNG is
/// one per device, so two learners built at once on different threads (tests, an in-process
/// experiment runner) would otherwise interleave its draws and get other initial weights.
pub static INIT_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The learners, one enum everywhere: an experiment variant's `algorithm`, `bench train
/// --algorithm`, and what a run directory holds.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    Hash,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// Offline QT-Opt (CEM or PSO, optional CQL): `train`; for `bench train`, its SGD step
    /// by phase.
    #[default]
    Qtopt,
    /// DrQ-v2: `drqv2 train` (online, or offline with `--dataset`); for `bench train`, one
    /// update (critic with the encoder, actor, Polyak target) on n-step minibatches.
    Drqv2,
    /// The Decision Transformer: `dt train`; for `bench train`, one SGD step on whole
    /// trajectories.
    Dt,
}

impl Algorithm {
    /// The name the CLI and the configs use.
    pub fn name(self) -> &'static str {
        match self {
            Algorithm::Qtopt => "qtopt",
            Algorithm::Drqv2 => "drqv2",
            Algorithm::Dt => "dt",
        }
    }

    /// QT-Opt, the default (left out of a plan's `plan.json`).
    pub fn is_default(&self) -> bool {
        *self == Algorithm::Qtopt
    }

    /// The learner of a run or checkpoint directory: the `algorithm` its `state.json` names,
    /// or, for a checkpoint written before the key, the one whose networks it holds. Every
    /// command that loads a run dispatches on this.
    pub fn of_checkpoint(path: &std::path::Path) -> crate::error::Result<Algorithm> {
        let dir = run::checkpoint_dir(path);
        let sp = dir.join("state.json");
        let v: serde_json::Value = nets::read_json(&sp)?;
        if let Some(a) = v.get("algorithm") {
            return serde_json::from_value(a.clone()).map_err(|e| crate::error::Error::Config {
                path: sp.clone(),
                message: format!("`algorithm`: {e}"),
            });
        }
        for (file, a) in [
            ("enc_critic.bpk", Algorithm::Drqv2),
            ("dt.bpk", Algorithm::Dt),
            ("online.bpk", Algorithm::Qtopt),
        ] {
            if dir.join(file).exists() {
                return Ok(a);
            }
        }
        Err(crate::error::Error::Other(format!(
            "{}: not a grasplab checkpoint (its state.json names no algorithm and no learner's networks are there)",
            dir.display()
        )))
    }
}

/// Which build of the CPU kernels (the fused head, BatchNorm's sums) runs. All three compute
/// the same bits: Rust never
/// reassociates or contracts float arithmetic, every sum is written out in a fixed order and
/// every `mul_add` is one correctly rounded fused multiply-add, so a wider instruction set
/// changes only the instructions, not the results (tested in this file).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// Baseline x86-64 / other targets (`mul_add` is the C library's `fmaf`).
    Plain,
    /// AVX2 + FMA (8-lane vectors).
    Avx2,
    /// AVX-512F (16-lane vectors), with AVX2 + FMA.
    Avx512,
}

impl Isa {
    /// The widest build this CPU runs.
    pub fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return if std::arch::is_x86_feature_detected!("avx512f") {
                    Isa::Avx512
                } else {
                    Isa::Avx2
                };
            }
        }
        Isa::Plain
    }

    /// Every build this CPU runs, narrowest first (the kernels' tests compare them).
    pub fn runnable() -> Vec<Isa> {
        match Isa::detect() {
            Isa::Plain => vec![Isa::Plain],
            Isa::Avx2 => vec![Isa::Plain, Isa::Avx2],
            Isa::Avx512 => vec![Isa::Plain, Isa::Avx2, Isa::Avx512],
        }
    }
}

/// `n` test values in [-1, 1) from the crate's counter-based streams (stream `seed`), for
/// the kernels' unit tests (the integration tests draw theirs the same way).
#[cfg(test)]
pub(crate) fn test_values(n: usize, seed: u32) -> Vec<f32> {
    (0..n as u32)
        .map(|i| crate::rng::draw_range(crate::rng::stream_key(7, seed, 3), i, -1.0, 1.0))
        .collect()
}
