//! `grasplab experiment run | report | reeval`: a grid of (variant, dataset, seed) cells, each an
//! ordinary `train` run (or, with a variant's `algorithm`, a `drqv2 train --dataset` or
//! `dt train` run) under `OUT/<variant>/<dataset>/seed<k>/`.
//!
//! - **run** validates the whole plan first (unknown keys, missing datasets, variant configs
//!   that fail validation), then runs its cells in a fixed order: finished cells are skipped,
//!   unfinished ones resume from their checkpoint, a cell that fails or diverges is recorded
//!   (`failed.json`) and the others go on. `--shard k/n` takes cells i with i mod n = k, so n
//!   independent workers (a job array) cover the grid exactly once with no coordinator.
//! - **report** reads whatever cells exist and writes `report.md`, `report.csv`,
//!   `report.json` (per variant x dataset: AUGSRC and CV as mean +- std over seeds, the IQM of
//!   the final GSR with a 95% percentile bootstrap CI, seeds done and failed; per variant the
//!   IQM over all datasets with a stratified bootstrap, rliable's method) and one curve PNG per
//!   dataset (mean GSR over seeds with a +-1 std band).
//! - **reeval** evaluates every finished QT-Opt cell's kept checkpoints
//!   (`train.keep_checkpoints`) again with another acting search, on the cells' own scenes,
//!   into `reeval-<tag>.jsonl` beside each cell's `eval_log.jsonl`; `report --reeval <tag>`
//!   then reports those curves (`report-<tag>.*`).
//!
//! A plan (`configs/experiments/*.toml`), every key required unless a default is given:
//! ```toml
//! iterations = 20000        # training length of every cell, 1..=10^7
//! eval_every = 200          # default 200
//! eval_episodes = 100       # default 100
//! seeds = [0, 1, 2]
//! [datasets]                # name = directory (relative paths from the working directory)
//! single_random = "data/single_random"
//! [[variants]]
//! name = "pso_cql"
//! config = "configs/qtopt_pso_cql.toml"
//! overrides = { train = { cql_target_gap = 0.0 } }   # optional, merged into the config
//! algorithm = "qtopt"       # optional: "qtopt" (default), "drqv2" or "dt"
//! ```

use crate::dataset::DatasetReader;
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::io::{ensure_dir, write_atomic};
use crate::learner::harness::TrainOpts;
use crate::learner::qtopt::TrainFile;
use crate::learner::qtopt::train;
use crate::learner::run::RunDir;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

mod paper;
mod plan;
mod records;
mod reeval;
mod regen;
mod report;
mod runner;
mod stats;

pub use paper::*;
pub use plan::*;
pub use records::*;
pub use reeval::*;
pub use regen::*;
pub use report::*;
pub use runner::*;
pub use stats::*;

#[cfg(test)]
mod permutation_tests {
    use super::*;

    #[test]
    fn the_permutation_test_has_known_answers() {
        let v = |a: &[f64]| vec![a.to_vec()];
        // separated, in favour: only the identity reaches the statistic among C(6, 3) = 20
        assert_eq!(
            permutation_p(&v(&[4.0, 5.0, 6.0]), &v(&[1.0, 2.0, 3.0]), 0),
            (0.05, true)
        );
        // against: every relabelling reaches it
        assert_eq!(
            permutation_p(&v(&[1.0, 2.0, 3.0]), &v(&[4.0, 5.0, 6.0]), 0),
            (1.0, true)
        );
        // all tied
        assert_eq!(permutation_p(&v(&[1.0; 3]), &v(&[1.0; 3]), 0), (1.0, true));
        // two separated datasets: 1 / 20^2
        let x = vec![vec![4.0, 5.0, 6.0], vec![0.9, 0.8, 0.7]];
        let y = vec![vec![1.0, 2.0, 3.0], vec![0.1, 0.2, 0.3]];
        let (p, exact) = permutation_p(&x, &y, 0);
        assert!(exact && (p - 1.0 / 400.0).abs() < 1e-12, "{p}");
        // five datasets exceed the exact budget (20^5 = 3.2e6): Monte Carlo, near 0
        let (p, exact) = permutation_p(&vec![x[0].clone(); 5], &vec![y[0].clone(); 5], 3);
        assert!(!exact && p < 0.001, "{p}");
        // printed: no p reads as 0.000
        assert_eq!(
            format_p(p, exact),
            format!("<= {p:.1e} (Monte Carlo: none of 20000 draws reached it)")
        );
        assert_eq!(format_p(1.0 / 46_656.0, true), "2.1e-5");
        assert_eq!(format_p(0.05, true), "0.050");
        assert_eq!(format_p(0.0123, false), "0.012 (Monte Carlo)");
        assert_eq!(format_p(f64::NAN, true), "-");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shipped_plan_and_its_variant_configs_parse() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let mut plans = 0;
        for e in std::fs::read_dir(root.join("configs/experiments")).unwrap() {
            let p = e.unwrap().path();
            let text = std::fs::read_to_string(&p).unwrap();
            if !text.contains("[[variants]]") {
                continue; // a variant config, checked through its plan
            }
            let plan = Plan::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            for v in &plan.variants {
                let mut v = v.clone();
                v.config = root.join(&v.config);
                plan.train_file(&v, 0)
                    .unwrap_or_else(|e| panic!("{} variant {}: {e}", p.display(), v.name));
            }
            plans += 1;
        }
        assert!(plans >= 4, "{plans} plans");
    }

    #[test]
    fn iqm_matches_scipy_trim_mean() {
        // scipy.stats.trim_mean(x, 0.25)
        assert_eq!(iqm(&[1.0, 2.0, 3.0]), 2.0); // n = 3 trims nothing
        assert_eq!(iqm(&[4.0, 1.0, 3.0, 2.0]), 2.5); // drops 1 and 4
        // n = 8 drops two at each end: mean(1, 1, 1, 10)
        assert_eq!(iqm(&[0.0, 0.0, 1.0, 1.0, 1.0, 10.0, 10.0, 10.0]), 3.25);
        let (lo, hi) = iqm_ci(&[vec![0.5; 5]], 1);
        assert_eq!((lo, hi), (0.5, 0.5));
        let (lo, hi) = iqm_ci(&[vec![0.1, 0.2, 0.3, 0.9]], 1);
        assert!(lo < 0.3 && hi > 0.3 && lo >= 0.1 && hi <= 0.9, "{lo} {hi}");
    }

    #[test]
    fn probability_of_improvement_known_answers() {
        let x = vec![vec![0.9, 0.8], vec![0.5]];
        let y = vec![vec![0.1, 0.2], vec![0.5]];
        // task 0: X always better (1); task 1: a tie (0.5)
        assert_eq!(prob_improvement(&x, &y), 0.75);
        assert_eq!(prob_improvement(&y, &x), 0.25);
        let (lo, hi) = prob_improvement_ci(&x, &y, 3);
        assert!(lo <= 0.75 && (0.75..=1.0).contains(&hi), "{lo} {hi}");
        assert!(prob_improvement(&[vec![]], &[vec![1.0]]).is_nan());
    }

    #[test]
    fn one_seed_has_a_mean_and_no_spread() {
        let (m, s) = mean_std(&[2.0, 4.0, 9.0]);
        assert_eq!(m, 5.0);
        assert!((s - 13f64.sqrt()).abs() < 1e-12, "{s}");
        let (m, s) = mean_std(&[48.123]);
        assert_eq!((m, s.is_nan()), (48.123, true));
        assert_eq!(pm(m, s, 1), "48.1");
        let (m, s) = mean_std(&[]);
        assert!(m.is_nan() && s.is_nan());
    }

    #[test]
    fn one_run_per_task_has_no_bootstrap_ci() {
        let (lo, hi) = iqm_ci(&[vec![0.3], vec![0.8]], 1);
        assert!(lo.is_nan() && hi.is_nan(), "{lo} {hi}");
        let (lo, hi) = iqm_ci(&[vec![0.3], vec![0.8, 0.9]], 1);
        assert!(lo < hi, "{lo} {hi}");
        let one = [vec![0.9], vec![0.5], vec![]];
        let other = [vec![0.1], vec![0.6], vec![0.2, 0.3]];
        assert!(prob_improvement_ci(&one, &other, 3).0.is_nan());
        let two = [vec![0.9, 0.05], vec![0.5], vec![]];
        let (lo, hi) = prob_improvement_ci(&two, &other, 3);
        assert!(lo < hi, "{lo} {hi}");
    }

    #[test]
    fn improvements_put_the_later_variant_first_and_a_lower_cv_scores_higher() {
        let text = "iterations = 4\nseeds = [0, 1]\n[datasets]\nd = \"x\"\n[[variants]]\nname = \"a\"\nconfig = \"c.toml\"\n[[variants]]\nname = \"b\"\nconfig = \"c.toml\"\n";
        let plan: Plan = toml::from_str(text).unwrap();
        // the report's CV scores are negated: b's CVs (20, 25) below a's (40, 50) score higher
        let neg_cv = vec![vec![vec![-40.0, -50.0]], vec![vec![-20.0, -25.0]]];
        let l = improvements(&plan, &neg_cv);
        assert_eq!((l.len(), l[0].a.as_str(), l[0].b.as_str()), (1, "b", "a"));
        assert_eq!(l[0].probability, 1.0);
        // the observed split is the most extreme of the C(4, 2) = 6 relabellings
        assert!((l[0].permutation_p - 1.0 / 6.0).abs() < 1e-12 && l[0].permutation_exact);
    }

    #[test]
    fn report_cells_without_runs_print_a_dash_not_nan() {
        assert_eq!(pm(f64::NAN, f64::NAN, 1), "-");
        assert_eq!(pm(48.123, f64::NAN, 1), "48.1");
        assert_eq!(pm(48.123, 2.06, 1), "48.1 +- 2.1");
        assert_eq!(with_ci(f64::NAN, (f64::NAN, f64::NAN)), "-");
        assert_eq!(with_ci(0.456, (0.3, 0.61)), "0.46 [0.30, 0.61]");
        assert_eq!(with_ci(0.456, (f64::NAN, f64::NAN)), "0.46");
    }

    #[test]
    fn shards_cover_every_cell_exactly_once() {
        let cells: Vec<usize> = (0..23).collect();
        for n in 1..7u32 {
            let mut all: Vec<usize> = (0..n).flat_map(|k| shard_cells(&cells, (k, n))).collect();
            all.sort();
            assert_eq!(all, cells, "n = {n}");
        }
    }

    #[test]
    fn smoothing_is_a_centred_moving_average() {
        assert_eq!(smooth(&[0.0, 3.0, 6.0, 3.0], 3), vec![1.5, 3.0, 4.0, 4.5]);
    }
}

#[cfg(test)]
mod plan_json_tests {
    use super::*;

    #[test]
    fn a_default_algorithm_is_left_out_of_plan_json() {
        // a directory started before the `algorithm` key resumes: its plan.json is unchanged
        let text = "iterations = 4\nseeds = [0]\n[datasets]\nd = \"x\"\n[[variants]]\nname = \"a\"\nconfig = \"c.toml\"\n[[variants]]\nname = \"b\"\nconfig = \"c.toml\"\nalgorithm = \"dt\"\n";
        let plan: Plan = toml::from_str(text).unwrap();
        let json = serde_json::to_value(&plan).unwrap();
        let v = json["variants"].as_array().unwrap();
        assert!(v[0].get("algorithm").is_none(), "{json}");
        assert_eq!(v[1]["algorithm"], "dt");
    }
}
