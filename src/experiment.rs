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
use crate::learner::qtopt::TrainFile;
use crate::learner::run::{RunDir, TrainOpts, train};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

fn default_eval_every() -> u64 {
    200
}
fn default_eval_episodes() -> u32 {
    100
}

/// One variant: a training config plus optional overrides.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VariantSpec {
    /// Directory name of the variant: letters, digits, '_', '-', '.'.
    pub name: String,
    /// The learner: "qtopt" (`train`, the default), "drqv2" (`drqv2 train --dataset`,
    /// its `[drqv2]` table) or "dt" (`dt train`, its `[dt]` table). The plan's iterations,
    /// evaluation settings and seed override the table's. Left out of `plan.json` when it
    /// is the default, so directories of plans written before the key resume.
    #[serde(default, skip_serializing_if = "Algorithm::is_default")]
    pub algorithm: Algorithm,
    /// A `train --config` file.
    pub config: PathBuf,
    /// Tables merged into the config (deep merge, these win).
    #[serde(default)]
    pub overrides: toml::Table,
}

/// Which learner a variant trains.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    #[default]
    Qtopt,
    Drqv2,
    Dt,
}

impl Algorithm {
    fn is_default(&self) -> bool {
        *self == Algorithm::Qtopt
    }
}

/// What the runner and the report read from any learner's `summary.json`.
#[derive(Clone, Debug, Deserialize)]
pub struct CellSummary {
    pub iterations: u64,
    pub train: crate::learner::run::CurveSummary,
    pub test: crate::learner::run::CurveSummary,
}

impl CellSummary {
    pub fn load(run: &Path) -> Result<Self> {
        crate::learner::run::read_json(&RunDir::new(run).summary())
    }
}

/// An experiment plan (see the module documentation).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    pub iterations: u64,
    #[serde(default = "default_eval_every")]
    pub eval_every: u64,
    #[serde(default = "default_eval_episodes")]
    pub eval_episodes: u32,
    pub seeds: Vec<u64>,
    pub datasets: BTreeMap<String, PathBuf>,
    pub variants: Vec<VariantSpec>,
}

/// One (variant, dataset, seed) run of a plan, with its resolved training config.
#[derive(Clone, Debug)]
pub struct Cell {
    pub variant: String,
    pub dataset: String,
    pub seed: u64,
    pub dataset_dir: PathBuf,
    pub algorithm: Algorithm,
    /// The QT-Opt learner tables (for "qtopt").
    pub file: TrainFile,
    /// The whole resolved config (the baselines read their tables from it).
    pub config: crate::settings::Config,
}

impl Cell {
    /// `OUT/<variant>/<dataset>/seed<k>`.
    pub fn dir(&self, out: &Path) -> PathBuf {
        out.join(&self.variant)
            .join(&self.dataset)
            .join(format!("seed{}", self.seed))
    }
    pub fn name(&self) -> String {
        format!("{}/{}/seed{}", self.variant, self.dataset, self.seed)
    }
}

fn merge(base: &mut toml::Table, over: &toml::Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

fn safe_name(s: &str) -> bool {
    !s.is_empty()
        && s != "."
        && s != ".."
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
}

impl Plan {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let plan: Plan = toml::from_str(&text).map_err(|e| Error::Config {
            path: path.to_path_buf(),
            message: crate::config::toml_message(&text, &e),
        })?;
        Ok(plan)
    }

    /// The training config of one variant for one seed, validated.
    pub fn train_file(&self, v: &VariantSpec, seed: u64) -> Result<TrainFile> {
        Ok(self.variant_config(v, seed)?.0)
    }

    /// The variant's learner tables and whole config for one seed, the plan's length,
    /// evaluation and seed written into the table of its algorithm, validated.
    pub fn variant_config(
        &self,
        v: &VariantSpec,
        seed: u64,
    ) -> Result<(TrainFile, crate::settings::Config)> {
        let text = std::fs::read_to_string(&v.config).map_err(|e| Error::io(&v.config, e))?;
        let bad = |m: String| Error::Config {
            path: v.config.clone(),
            message: format!("variant {}: {m}", v.name),
        };
        let mut t: toml::Table =
            toml::from_str(&text).map_err(|e| bad(crate::config::toml_message(&text, &e)))?;
        merge(&mut t, &v.overrides);
        // any config file: its learner tables are the variant
        let c: crate::settings::Config = toml::Value::Table(t)
            .try_into()
            .map_err(|e: toml::de::Error| bad(e.message().to_string()))?;
        let mut c = c;
        let mut f = c.learner();
        f.train.iterations = self.iterations;
        f.train.eval_every = self.eval_every;
        f.train.eval_episodes = self.eval_episodes;
        f.train.seed = seed;
        f.validate().map_err(|e| bad(e.to_string()))?;
        match v.algorithm {
            Algorithm::Qtopt => {}
            Algorithm::Drqv2 => {
                let d = &mut c.drqv2;
                (d.iterations, d.eval_every, d.eval_episodes, d.seed) =
                    (self.iterations, self.eval_every, self.eval_episodes, seed);
                d.checkpoint_every = d.checkpoint_every.min(self.iterations);
                d.validate().map_err(|e| bad(e.to_string()))?;
            }
            Algorithm::Dt => {
                let d = &mut c.dt;
                (d.iterations, d.eval_every, d.eval_episodes, d.seed) =
                    (self.iterations, self.eval_every, self.eval_episodes, seed);
                d.validate().map_err(|e| bad(e.to_string()))?;
            }
        }
        Ok((f, c))
    }

    /// Every cell in the plan's order (variants, then datasets by name, then seeds), after
    /// checking the whole plan: nothing runs if any part is wrong.
    pub fn cells(&self) -> Result<Vec<Cell>> {
        crate::config::check_range_u(
            "iterations",
            self.iterations.min(u32::MAX as u64) as u32,
            1,
            10_000_000,
        )?;
        crate::config::check_range_u("eval_episodes", self.eval_episodes, 1, 100_000)?;
        if self.seeds.is_empty() || self.datasets.is_empty() || self.variants.is_empty() {
            return Err(Error::Plan(
                "needs at least one seed, one dataset and one variant".into(),
            ));
        }
        let mut seen = std::collections::BTreeSet::new();
        for s in &self.seeds {
            if !seen.insert(*s) {
                return Err(Error::Plan(format!("seed {s} is listed twice")));
            }
        }
        let mut names = std::collections::BTreeSet::new();
        for v in &self.variants {
            if !safe_name(&v.name) || !names.insert(v.name.clone()) {
                return Err(Error::invalid(
                    "variants.name",
                    &v.name,
                    "unique names of letters, digits, '_', '-', '.'",
                ));
            }
        }
        for (name, dir) in &self.datasets {
            if !safe_name(name) {
                return Err(Error::invalid(
                    "datasets",
                    name,
                    "names of letters, digits, '_', '-', '.'",
                ));
            }
            DatasetReader::open(dir)
                .map_err(|e| Error::Plan(format!("dataset {name} ({}): {e}", dir.display())))?;
        }
        let mut cells = Vec::new();
        for v in &self.variants {
            for (d, dir) in &self.datasets {
                for &seed in &self.seeds {
                    cells.push(Cell {
                        variant: v.name.clone(),
                        dataset: d.clone(),
                        seed,
                        dataset_dir: dir.clone(),
                        algorithm: v.algorithm,
                        file: self.variant_config(v, seed)?.0,
                        config: self.variant_config(v, seed)?.1,
                    });
                }
            }
        }
        Ok(cells)
    }
}

/// The cells of shard k of n: indices i with i mod n = k.
pub fn shard_cells<T: Clone>(cells: &[T], shard: (u32, u32)) -> Vec<T> {
    cells
        .iter()
        .enumerate()
        .filter(|(i, _)| (*i as u32) % shard.1 == shard.0)
        .map(|(_, c)| c.clone())
        .collect()
}

/// What a cell's directory says about it.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CellState {
    Done,
    Failed,
    Partial,
    Missing,
}

fn cell_state(dir: &Path, iterations: u64) -> CellState {
    let done = CellSummary::load(dir).is_ok_and(|s| s.iterations >= iterations);
    if done {
        CellState::Done
    } else if RunDir::new(dir).failed().exists() {
        CellState::Failed
    } else if RunDir::new(dir).config().exists() {
        CellState::Partial
    } else {
        CellState::Missing
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct FailedCell {
    pub cell: String,
    pub error: String,
    /// The loss went non-finite (rather than an I/O or config failure).
    pub diverged: bool,
}

/// What `experiment run` did.
#[derive(Clone, Debug, Serialize)]
pub struct RunReport {
    pub command: &'static str,
    pub out: PathBuf,
    pub shard: String,
    pub cells_in_plan: usize,
    pub cells_in_shard: usize,
    /// Already finished before this run.
    pub skipped: usize,
    /// Run (or resumed) to the end by this run.
    pub completed: usize,
    pub failed: Vec<FailedCell>,
    /// Cells another process was training (their run directory's lock was held): left to
    /// it, neither run nor recorded as failed.
    pub busy: Vec<String>,
    pub wall_seconds: f64,
}

impl fmt::Display for RunReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "shard {}: {} of {} cells; {} already done, {} completed, {} failed ({:.0} s) -> {}",
            self.shard,
            self.cells_in_shard,
            self.cells_in_plan,
            self.skipped,
            self.completed,
            self.failed.len(),
            self.wall_seconds,
            self.out.display()
        )?;
        for c in &self.failed {
            write!(f, "\n  failed {}: {}", c.cell, c.error)?;
        }
        for c in &self.busy {
            write!(f, "\n  busy {c}: another process is training it")?;
        }
        Ok(())
    }
}

/// `experiment run`: every cell of this shard, in order.
/// Write `what` (pretty JSON) to `file` unless it is there already; a `file` holding
/// something else is refused (`Error::Occupied` on `owner`), so one directory or tag keeps
/// one set of settings.
fn claim<T: Serialize>(
    file: &Path,
    what: &T,
    owner: &Path,
    holds: String,
    hint: &'static str,
) -> Result<()> {
    let resolved = serde_json::to_string_pretty(what).expect("json");
    match std::fs::read_to_string(file) {
        Ok(old) if old != resolved => Err(Error::Occupied {
            path: owner.to_path_buf(),
            holds,
            hint,
        }),
        Ok(_) => Ok(()),
        Err(_) => write_atomic(file, resolved.as_bytes()),
    }
}

pub fn run(
    plan: &Plan,
    out: &Path,
    shard: (u32, u32),
    ctx: Option<Arc<GpuContext>>,
    progress: bool,
) -> Result<RunReport> {
    let t0 = std::time::Instant::now();
    let cells = plan.cells()?;
    ensure_dir(out)?;
    // the resolved plan beside the outputs; a different plan may not reuse the directory
    let pp = out.join("plan.json");
    claim(
        &pp,
        plan,
        out,
        format!("the cells of a different plan ({})", pp.display()),
        "use another --out",
    )?;
    let mine = shard_cells(&cells, shard);
    let mut rep = RunReport {
        command: "experiment run",
        out: out.to_path_buf(),
        shard: format!("{}/{}", shard.0, shard.1),
        cells_in_plan: cells.len(),
        cells_in_shard: mine.len(),
        skipped: 0,
        completed: 0,
        failed: Vec::new(),
        busy: Vec::new(),
        wall_seconds: 0.0,
    };
    // ETA from the step times measured in this process
    let (mut secs, mut iters) = (0f64, 0u64);
    // which cells were finished before this run (read once)
    let done: Vec<bool> = mine
        .iter()
        .map(|c| cell_state(&c.dir(out), plan.iterations) == CellState::Done)
        .collect();
    for (i, c) in mine.iter().enumerate() {
        let dir = c.dir(out);
        if done[i] {
            rep.skipped += 1;
            continue;
        }
        let left = done[i..].iter().filter(|d| !**d).count() as u64 * plan.iterations;
        let eta = if iters > 0 {
            format!(", ETA {:.1} h", secs / iters as f64 * left as f64 / 3600.0)
        } else {
            String::new()
        };
        if progress {
            eprintln!(
                "[{}/{}] {} ({} done, {} failed{eta})",
                i + 1,
                mine.len(),
                c.name(),
                rep.skipped + rep.completed,
                rep.failed.len()
            );
        }
        let opts = TrainOpts {
            dataset: c.dataset_dir.clone(),
            out: dir.clone(),
            resume: true,
            force: false,
            progress,
        };
        let t = std::time::Instant::now();
        let result = match c.algorithm {
            Algorithm::Qtopt => train(c.file.clone(), &opts, ctx.clone()).map(|s| s.iterations),
            Algorithm::Drqv2 => {
                let o = crate::learner::drqv2::OfflineOpts {
                    dataset: opts.dataset.clone(),
                    out: opts.out.clone(),
                    resume: true,
                    force: false,
                    progress,
                };
                crate::learner::drqv2::train_offline(c.config.drqv2.clone(), &o, ctx.clone())
                    .map(|s| s.iterations)
            }
            Algorithm::Dt => {
                let o = crate::learner::dt::DtOpts {
                    dataset: opts.dataset.clone(),
                    out: opts.out.clone(),
                    resume: true,
                    force: false,
                    progress,
                };
                crate::learner::dt::train_dt(c.config.dt.clone(), &o, ctx.clone())
                    .map(|s| s.iterations)
            }
        };
        match result {
            Err(Error::Busy { .. }) => {
                if progress {
                    eprintln!("  busy: another process is training this cell; left to it");
                }
                rep.busy.push(c.name());
            }
            Ok(done) => {
                // a failure recorded by an earlier attempt no longer holds
                let _ = std::fs::remove_file(RunDir::new(&dir).failed());
                rep.completed += 1;
                secs += t.elapsed().as_secs_f64();
                iters += done.min(plan.iterations);
            }
            Err(e) => {
                ensure_dir(&dir)?;
                let msg = e.to_string();
                let diverged = matches!(e, Error::Diverged { .. });
                write_atomic(
                    &RunDir::new(&dir).failed(),
                    serde_json::to_string_pretty(
                        &serde_json::json!({"cell": c.name(), "error": msg, "diverged": diverged}),
                    )
                    .expect("json")
                    .as_bytes(),
                )?;
                if progress {
                    eprintln!("  failed: {msg}");
                }
                rep.failed.push(FailedCell {
                    cell: c.name(),
                    error: msg,
                    diverged,
                });
            }
        }
    }
    rep.wall_seconds = t0.elapsed().as_secs_f64();
    Ok(rep)
}

// ------------------------------------------------------------------ statistics

/// Interquartile mean: the mean after dropping floor(n/4) values at each end (scipy's
/// `trim_mean(x, 0.25)`, which rliable uses).
pub fn iqm(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let k = s.len() / 4;
    let mid = &s[k..s.len() - k];
    mid.iter().sum::<f64>() / mid.len() as f64
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (m, 0.0);
    }
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
    (m, var.sqrt())
}

/// Resamples of the bootstrap CIs.
pub const BOOTSTRAP_RESAMPLES: usize = 2000;

/// 95% percentile-bootstrap CI of the IQM over all runs of all tasks, resampling runs with
/// replacement within each task (rliable's stratified bootstrap). `tasks[j]` holds task j's
/// run scores. Seeded, so reports are reproducible.
pub fn iqm_ci(tasks: &[Vec<f64>], seed: u64) -> (f64, f64) {
    use rand::SeedableRng;
    let tasks: Vec<&Vec<f64>> = tasks.iter().filter(|t| !t.is_empty()).collect();
    if tasks.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut stats = Vec::with_capacity(BOOTSTRAP_RESAMPLES);
    let mut buf = Vec::new();
    for _ in 0..BOOTSTRAP_RESAMPLES {
        buf.clear();
        for t in &tasks {
            buf.extend(resample(t, &mut rng));
        }
        stats.push(iqm(&buf));
    }
    percentile_ci95(stats)
}

/// `t.len()` draws from `t` with replacement.
fn resample(t: &[f64], rng: &mut rand::rngs::StdRng) -> Vec<f64> {
    use rand::Rng;
    (0..t.len())
        .map(|_| t[rng.random_range(0..t.len())])
        .collect()
}

/// The 2.5% and 97.5% percentiles of the finite bootstrap statistics (NaN if none).
fn percentile_ci95(mut stats: Vec<f64>) -> (f64, f64) {
    stats.retain(|v| v.is_finite());
    if stats.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    stats.sort_by(f64::total_cmp);
    let q = |p: f64| stats[((p * (stats.len() - 1) as f64).round() as usize).min(stats.len() - 1)];
    (q(0.025), q(0.975))
}

/// P(X > Y) (rliable's probability of improvement): the mean over tasks of the probability
/// that a run of X beats a run of Y on that task (ties count one half). `x[m]`, `y[m]`: the
/// run scores of task m; tasks where either is empty are left out.
pub fn prob_improvement(x: &[Vec<f64>], y: &[Vec<f64>]) -> f64 {
    let per: Vec<f64> = x
        .iter()
        .zip(y)
        .filter(|(a, b)| !a.is_empty() && !b.is_empty())
        .map(|(a, b)| {
            let mut s = 0.0;
            for &u in a {
                for &v in b {
                    s += if u > v {
                        1.0
                    } else if u == v {
                        0.5
                    } else {
                        0.0
                    };
                }
            }
            s / (a.len() * b.len()) as f64
        })
        .collect();
    if per.is_empty() {
        return f64::NAN;
    }
    per.iter().sum::<f64>() / per.len() as f64
}

/// 95% percentile-bootstrap CI of [`prob_improvement`], resampling each task's runs of X and
/// of Y with replacement (stratified by task).
pub fn prob_improvement_ci(x: &[Vec<f64>], y: &[Vec<f64>], seed: u64) -> (f64, f64) {
    use rand::SeedableRng;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut stats = Vec::with_capacity(BOOTSTRAP_RESAMPLES);
    for _ in 0..BOOTSTRAP_RESAMPLES {
        let xs: Vec<Vec<f64>> = x.iter().map(|t| resample(t, &mut rng)).collect();
        let ys: Vec<Vec<f64>> = y.iter().map(|t| resample(t, &mut rng)).collect();
        stats.push(prob_improvement(&xs, &ys));
    }
    percentile_ci95(stats)
}

// ------------------------------------------------------------------ report

/// One (variant, dataset) row of the report.
#[derive(Clone, Debug, Serialize)]
pub struct ReportRow {
    pub variant: String,
    pub dataset: String,
    pub seeds_done: usize,
    pub seeds_failed: usize,
    pub seeds_planned: usize,
    pub augsrc_mean: f64,
    pub augsrc_std: f64,
    pub cv_mean: f64,
    pub cv_std: f64,
    pub final_gsr_iqm: f64,
    pub final_gsr_ci95: (f64, f64),
    pub test_augsrc_mean: f64,
    pub test_augsrc_std: f64,
}

/// One variant over all datasets.
#[derive(Clone, Debug, Serialize)]
pub struct VariantRow {
    pub variant: String,
    pub runs: usize,
    pub final_gsr_iqm: f64,
    pub final_gsr_ci95: (f64, f64),
}

/// P(variant a's final GSR > variant b's) over the datasets, with its CI.
#[derive(Clone, Debug, Serialize)]
pub struct Improvement {
    pub a: String,
    pub b: String,
    pub probability: f64,
    pub ci95: (f64, f64),
}

#[derive(Clone, Debug, Serialize)]
pub struct ExperimentReport {
    pub command: &'static str,
    pub dir: PathBuf,
    pub iterations: u64,
    pub rows: Vec<ReportRow>,
    pub variants: Vec<VariantRow>,
    /// Every pair of variants, the plan's later variant first (the paper's ordering puts its
    /// method last: P(PSO+Regular > the others)).
    pub improvement: Vec<Improvement>,
    /// `bench act` on this machine (`report --latency`): per-action latency of CEM and PSO.
    pub latency: Option<serde_json::Value>,
    /// How the CIs were computed.
    pub method: String,
    /// The re-evaluation whose curves these are (`report --reeval`); none: the training
    /// curves.
    pub reeval: Option<ReevalSpec>,
    pub figures: Vec<PathBuf>,
}

impl fmt::Display for ExperimentReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.markdown())?;
        write!(f, "figures: {:?}", self.figures)
    }
}

impl ExperimentReport {
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "Cells at {} iterations; AUGSRC and CV on train objects, mean +- std over seeds; \
             final GSR as IQM with {}.\n\n",
            self.iterations, self.method
        );
        if let Some(r) = &self.reeval {
            s += &format!(
                "Curves of `experiment reeval --tag {}`: the kept checkpoints evaluated again on \
                 {} episodes per point on the cells' own scenes, acting with {} over each \
                 checkpoint's `[act]`. Variants with no action search (DT, DrQ-v2) act as \
                 in training: their rows are their own evaluations at the same iterations.\n\n",
                r.tag,
                r.episodes,
                serde_json::to_string(&r.act).expect("json")
            );
        }
        s += "| variant | dataset | seeds (done/failed/planned) | AUGSRC | CV | final GSR IQM [95% CI] | test AUGSRC |\n|---|---|---|---|---|---|---|\n";
        for r in &self.rows {
            s += &format!(
                "| {} | {} | {}/{}/{} | {} | {} | {} | {} |\n",
                r.variant,
                r.dataset,
                r.seeds_done,
                r.seeds_failed,
                r.seeds_planned,
                pm(r.augsrc_mean, r.augsrc_std, 1),
                pm(r.cv_mean, r.cv_std, 1),
                with_ci(r.final_gsr_iqm, r.final_gsr_ci95),
                pm(r.test_augsrc_mean, r.test_augsrc_std, 1),
            );
        }
        s += "\n| variant | runs | final GSR IQM over datasets [95% stratified bootstrap CI] |\n|---|---|---|\n";
        for v in &self.variants {
            s += &format!(
                "| {} | {} | {} |\n",
                v.variant,
                v.runs,
                with_ci(v.final_gsr_iqm, v.final_gsr_ci95)
            );
        }
        if !self.improvement.is_empty() {
            s += "\n| X | Y | P(X > Y), final GSR [95% CI] |\n|---|---|---|\n";
            for i in &self.improvement {
                s += &format!(
                    "| {} | {} | {} |\n",
                    i.a,
                    i.b,
                    with_ci(i.probability, i.ci95)
                );
            }
        }
        if let Some(l) = &self.latency {
            s += &format!(
                "\nPer-action latency (`bench act`, {}, {r} x {r} images):\n\n| maximizer | budget | 1 env (ms) | amortised over {} envs (ms) |\n|---|---|---|---|\n",
                l["device"].as_str().unwrap_or("?"),
                l["rows"][0]["envs"],
                r = l["resolution"]
            );
            for r in l["rows"].as_array().into_iter().flatten() {
                s += &format!(
                    "| {} | {} | {:.2} | {:.3} |\n",
                    r["maximizer"].as_str().unwrap_or("?"),
                    r["budget"],
                    r["latency_ms_1_env"].as_f64().unwrap_or(f64::NAN),
                    r["amortised_ms_per_action"].as_f64().unwrap_or(f64::NAN)
                );
            }
            let a = &l["acting"];
            if a.is_object() {
                s += &format!(
                    "| {} as the policy acts (`[act]`, mirror average {}) | {} | {:.2} | {:.3} |\n",
                    a["maximizer"].as_str().unwrap_or("?"),
                    a["mirror_average"],
                    a["budget"],
                    a["latency_ms_1_env"].as_f64().unwrap_or(f64::NAN),
                    a["amortised_ms_per_action"].as_f64().unwrap_or(f64::NAN)
                );
            }
        }
        s
    }
}

/// "m +- s" in the report's tables, "-" where no seed finished (m is not finite), "m" where
/// the spread is undefined.
fn pm(m: f64, s: f64, digits: usize) -> String {
    match (m.is_finite(), s.is_finite()) {
        (false, _) => "-".into(),
        (true, false) => format!("{m:.digits$}"),
        (true, true) => format!("{m:.digits$} +- {s:.digits$}"),
    }
}

/// "x [lo, hi]" to two decimals, "-" where x is not finite (no runs).
fn with_ci(x: f64, (lo, hi): (f64, f64)) -> String {
    if x.is_finite() {
        format!("{x:.2} [{lo:.2}, {hi:.2}]")
    } else {
        "-".into()
    }
}

/// (iteration, GSR) on one object set from a cell's evaluation log (`eval_log.jsonl`, or
/// a `reeval-<tag>.jsonl`).
fn curve(log: &Path, objects: &str) -> Vec<(u64, f64)> {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["objects"] == objects)
        .filter_map(|v| Some((v["iteration"].as_u64()?, v["gsr"].as_f64()?)))
        .collect()
}

/// Centred moving average over `w` points (shorter at the ends).
pub fn smooth(v: &[f64], w: usize) -> Vec<f64> {
    let h = w / 2;
    (0..v.len())
        .map(|i| {
            let (a, b) = (i.saturating_sub(h), (i + h + 1).min(v.len()));
            v[a..b].iter().sum::<f64>() / (b - a) as f64
        })
        .collect()
}

/// Points of the smoothing window of the report's curves.
pub const SMOOTH_WINDOW: usize = 3;

/// A named curve: (iteration, mean GSR, std) per evaluation.
type Series = (String, Vec<(u64, f64, f64)>);

fn plot_dataset(path: &Path, dataset: &str, series: &[Series]) -> Result<()> {
    use crate::plot::{Frame, band_line, unit_chart};
    use plotters::style::{Color, Palette, Palette99};
    let xmax = series
        .iter()
        .flat_map(|s| s.1.iter().map(|p| p.0))
        .max()
        .unwrap_or(1)
        .max(1) as f64;
    let caption = format!(
        "{dataset}: GSR on train objects, mean over seeds +- 1 std (moving average of {SMOOTH_WINDOW})"
    );
    let frame = Frame {
        size: (900, 540),
        caption: &caption,
        caption_font: 18,
        x: 0.0..xmax,
        x_desc: "training iteration",
        y_desc: "grasp success rate",
    };
    unit_chart(path, &frame, |chart| {
        for (k, (name, pts)) in series.iter().enumerate() {
            let p4: Vec<(f64, f64, f64, f64)> = pts
                .iter()
                .map(|p| (p.0 as f64, p.1, (p.1 - p.2).max(0.0), (p.1 + p.2).min(1.0)))
                .collect();
            band_line(chart, &p4, Palette99::pick(k).to_rgba(), name.clone())?;
        }
        Ok(())
    })
}

/// `experiment report DIR`: reads whatever cells exist under DIR (its `plan.json`).
/// `latency`: a `bench act` report to include (the caller runs it on its device).
/// `reeval`: the tag of an `experiment reeval` whose curves to report instead of the
/// training curves (outputs `report-<tag>.*`, `curves-<tag>_<dataset>.png`); cells of
/// variants with no action search (DT, DrQ-v2) enter with their training curves at the
/// iterations the dataset's re-evaluated cells have.
pub fn report(
    dir: &Path,
    latency: Option<serde_json::Value>,
    reeval: Option<&str>,
) -> Result<ExperimentReport> {
    use crate::config::ObjectSet;
    use crate::learner::run::curve_summary;
    let plan = resolved_plan(dir)?;
    let spec: Option<ReevalSpec> = match reeval {
        Some(tag) => {
            let sp = ReevalSpec::settings_file(dir, tag);
            if !sp.exists() {
                return Err(Error::Other(format!(
                    "{}: no re-evaluation tagged `{tag}` (run `experiment reeval {} --tag {tag}` first)",
                    dir.display(),
                    dir.display()
                )));
            }
            Some(crate::learner::run::read_json(&sp)?)
        }
        None => None,
    };
    let suffix = spec
        .as_ref()
        .map_or(String::new(), |s| format!("-{}", s.tag));
    let mut rows = Vec::new();
    let mut variants = Vec::new();
    let mut figures = Vec::new();
    let mut by_dataset: BTreeMap<String, Vec<Series>> = BTreeMap::new();
    let mut per_variant: Vec<Vec<Vec<f64>>> = Vec::new(); // [variant][dataset][seed]
    // A re-evaluation changes the QT-Opt cells' action search; a learner with no search (DT,
    // DrQ-v2's actor) acts as it did in training, so its cells enter with their own curves,
    // at the iterations the dataset's re-evaluated cells have (no checkpoint is kept at
    // iteration 0): AUGSRC over the same points.
    let mut reeval_iters: BTreeMap<String, std::collections::BTreeSet<u64>> = BTreeMap::new();
    if let Some(sp) = &spec {
        for v in plan
            .variants
            .iter()
            .filter(|v| v.algorithm == Algorithm::Qtopt)
        {
            for d in plan.datasets.keys() {
                for &seed in &plan.seeds {
                    let cd = dir.join(&v.name).join(d).join(format!("seed{seed}"));
                    if sp.summary_file(&cd).exists() {
                        let its = curve(&sp.points_file(&cd), "train")
                            .into_iter()
                            .map(|p| p.0);
                        reeval_iters.entry(d.clone()).or_default().extend(its);
                    }
                }
            }
        }
    }
    for v in &plan.variants {
        let mut tasks = Vec::new();
        for d in plan.datasets.keys() {
            let (mut aug, mut cvs, mut fin, mut taug) = (vec![], vec![], vec![], vec![]);
            let (mut failed, mut curves) = (0, Vec::new());
            for &seed in &plan.seeds {
                let cd = dir.join(&v.name).join(d).join(format!("seed{seed}"));
                match cell_state(&cd, plan.iterations) {
                    CellState::Done => {}
                    CellState::Failed => {
                        failed += 1;
                        continue;
                    }
                    _ => continue,
                }
                let (s, train_curve) = match &spec {
                    // Done: it parsed
                    None => (
                        CellSummary::load(&cd)?,
                        curve(&RunDir::new(&cd).eval_log(), "train"),
                    ),
                    Some(_) if v.algorithm != Algorithm::Qtopt => {
                        let Some(its) = reeval_iters.get(d) else {
                            continue; // nothing re-evaluated on this dataset
                        };
                        let log = RunDir::new(&cd).eval_log();
                        let text = std::fs::read_to_string(&log).map_err(|e| Error::io(&log, e))?;
                        let pts: Vec<_> = crate::learner::run::parse_eval_points(&text)
                            .into_iter()
                            .filter(|p| its.contains(&p.iteration))
                            .collect();
                        let s = CellSummary {
                            iterations: plan.iterations,
                            train: curve_summary(&pts, ObjectSet::Train),
                            test: curve_summary(&pts, ObjectSet::Test),
                        };
                        let c = pts.iter().filter(|p| p.objects == ObjectSet::Train);
                        (s, c.map(|p| (p.iteration, p.gsr)).collect())
                    }
                    Some(sp) => {
                        let f = sp.summary_file(&cd);
                        if !f.exists() {
                            continue; // not re-evaluated (yet)
                        }
                        let c: ReevalCell = crate::learner::run::read_json(&f)?;
                        let s = CellSummary {
                            iterations: plan.iterations,
                            train: c.train,
                            test: c.test,
                        };
                        (s, curve(&sp.points_file(&cd), "train"))
                    }
                };
                if let Some(g) = s.train.final_gsr {
                    aug.push(s.train.augsrc);
                    cvs.push(s.train.cv);
                    fin.push(g);
                }
                if s.test.points > 0 {
                    taug.push(s.test.augsrc);
                }
                curves.push(train_curve);
            }
            let (am, asd) = mean_std(&aug);
            let (cm, csd) = mean_std(&cvs);
            let (tm, tsd) = mean_std(&taug);
            rows.push(ReportRow {
                variant: v.name.clone(),
                dataset: d.clone(),
                seeds_done: fin.len(),
                seeds_failed: failed,
                seeds_planned: plan.seeds.len(),
                augsrc_mean: am,
                augsrc_std: asd,
                cv_mean: cm,
                cv_std: csd,
                final_gsr_iqm: iqm(&fin),
                final_gsr_ci95: iqm_ci(std::slice::from_ref(&fin), 17),
                test_augsrc_mean: tm,
                test_augsrc_std: tsd,
            });
            // the mean curve over seeds at the iterations every finished seed has
            if !curves.is_empty() {
                let n = curves.iter().map(Vec::len).min().unwrap_or(0);
                let means: Vec<f64> = (0..n)
                    .map(|i| mean_std(&curves.iter().map(|c| c[i].1).collect::<Vec<_>>()).0)
                    .collect();
                let stds: Vec<f64> = (0..n)
                    .map(|i| mean_std(&curves.iter().map(|c| c[i].1).collect::<Vec<_>>()).1)
                    .collect();
                let (ms, ss) = (smooth(&means, SMOOTH_WINDOW), smooth(&stds, SMOOTH_WINDOW));
                let pts = (0..n).map(|i| (curves[0][i].0, ms[i], ss[i])).collect();
                by_dataset
                    .entry(d.clone())
                    .or_default()
                    .push((format!("{} ({} seeds)", v.name, curves.len()), pts));
            }
            tasks.push(fin);
        }
        variants.push(VariantRow {
            variant: v.name.clone(),
            runs: tasks.iter().map(Vec::len).sum(),
            final_gsr_iqm: iqm(&tasks.concat()),
            final_gsr_ci95: iqm_ci(&tasks, 17),
        });
        per_variant.push(tasks);
    }
    let mut improvement = Vec::new();
    for j in (0..plan.variants.len()).rev() {
        for i in (0..j).rev() {
            improvement.push(Improvement {
                a: plan.variants[j].name.clone(),
                b: plan.variants[i].name.clone(),
                probability: prob_improvement(&per_variant[j], &per_variant[i]),
                ci95: prob_improvement_ci(&per_variant[j], &per_variant[i], 17),
            });
        }
    }
    for (d, series) in &by_dataset {
        let p = dir.join(format!("curves{suffix}_{d}.png"));
        plot_dataset(&p, d, series)?;
        figures.push(p);
    }
    let rep = ExperimentReport {
        command: "experiment report",
        dir: dir.to_path_buf(),
        iterations: plan.iterations,
        rows,
        variants,
        improvement,
        latency,
        method: format!(
            "a 95% percentile bootstrap CI ({BOOTSTRAP_RESAMPLES} resamples of the seeds, stratified by dataset for the per-variant rows, seed 17)"
        ),
        reeval: spec,
        figures,
    };
    write_atomic(
        &dir.join(format!("report{suffix}.md")),
        rep.markdown().as_bytes(),
    )?;
    let mut csv = String::from(
        "variant,dataset,seeds_done,seeds_failed,seeds_planned,augsrc_mean,augsrc_std,cv_mean,cv_std,final_gsr_iqm,ci_lo,ci_hi,test_augsrc_mean,test_augsrc_std\n",
    );
    for r in &rep.rows {
        csv += &format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            r.variant,
            r.dataset,
            r.seeds_done,
            r.seeds_failed,
            r.seeds_planned,
            r.augsrc_mean,
            r.augsrc_std,
            r.cv_mean,
            r.cv_std,
            r.final_gsr_iqm,
            r.final_gsr_ci95.0,
            r.final_gsr_ci95.1,
            r.test_augsrc_mean,
            r.test_augsrc_std
        );
    }
    write_atomic(&dir.join(format!("report{suffix}.csv")), csv.as_bytes())?;
    write_atomic(
        &dir.join(format!("report{suffix}.json")),
        serde_json::to_string_pretty(&rep).expect("json").as_bytes(),
    )?;
    Ok(rep)
}

// ------------------------------------------------------------------ re-evaluation

/// `experiment reeval`'s settings, kept in `DIR/reeval-<tag>.json`: a tag names one acting,
/// so a rerun with the same tag resumes and a rerun with other settings is refused.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReevalSpec {
    /// Letters, digits, '_', '-', '.'.
    pub tag: String,
    /// Episodes per point, per object set.
    pub episodes: u32,
    /// Overrides of each checkpoint's `[act]` table (`eval`'s search flags): unset fields
    /// keep the checkpoint's, and `mirror_average` can only turn the average on.
    pub act: crate::learner::qtopt::ActConfig,
}

impl ReevalSpec {
    /// `DIR/reeval-<tag>.json`: the settings of the re-evaluation tagged `tag`.
    pub fn settings_file(dir: &Path, tag: &str) -> PathBuf {
        dir.join(format!("reeval-{tag}.json"))
    }
    /// `DIR/<cell>/reeval-<tag>.jsonl`: the cell's points, one JSON object per line.
    pub fn points_file(&self, cell: &Path) -> PathBuf {
        cell.join(format!("reeval-{}.jsonl", self.tag))
    }
    /// `DIR/<cell>/reeval-<tag>.json`: the cell's curve summaries, written when every kept
    /// checkpoint of the cell has its points.
    pub fn summary_file(&self, cell: &Path) -> PathBuf {
        cell.join(format!("reeval-{}.json", self.tag))
    }
}

/// One cell's re-evaluated curve (`reeval-<tag>.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ReevalCell {
    pub spec: ReevalSpec,
    /// The kept checkpoints' iterations.
    pub iterations: Vec<u64>,
    pub train: crate::learner::run::CurveSummary,
    pub test: crate::learner::run::CurveSummary,
}

/// What `experiment reeval` did.
#[derive(Clone, Debug, Serialize)]
pub struct ReevalReport {
    pub command: &'static str,
    pub dir: PathBuf,
    pub spec: ReevalSpec,
    /// Cells with a re-evaluated curve now.
    pub cells: usize,
    /// Points evaluated by this run (one per kept checkpoint and object set).
    pub evaluated: usize,
    /// Points that were there already (a resumed run).
    pub reused: usize,
    /// Finished QT-Opt cells that kept no checkpoints (`train.keep_checkpoints`).
    pub no_kept_checkpoints: Vec<String>,
    /// Cells not re-evaluated: unfinished, or not a QT-Opt learner.
    pub skipped: Vec<String>,
    pub wall_seconds: f64,
}

impl fmt::Display for ReevalReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "reeval {}: {} cells, {} points evaluated, {} reused, in {:.0} s",
            self.spec.tag, self.cells, self.evaluated, self.reused, self.wall_seconds
        )?;
        if !self.no_kept_checkpoints.is_empty() {
            write!(f, "\nno kept checkpoints: {:?}", self.no_kept_checkpoints)?;
        }
        if !self.skipped.is_empty() {
            write!(f, "\nskipped: {:?}", self.skipped)?;
        }
        Ok(())
    }
}

/// The resolved plan that `experiment run` wrote into DIR (`plan.json`).
pub fn resolved_plan(dir: &Path) -> Result<Plan> {
    crate::learner::run::read_json(&dir.join("plan.json"))
}

/// `experiment reeval DIR`: every finished QT-Opt cell's kept checkpoints
/// (`train.keep_checkpoints`) evaluated again with `spec`'s acting, on train and test objects,
/// on the cell's own evaluation scenes (the cell's seed, as during training), so each point
/// is paired with the training curve's point at that iteration. Resumable: points already in
/// a cell's `reeval-<tag>.jsonl` are kept.
pub fn reeval(
    dir: &Path,
    spec: &ReevalSpec,
    ctx: Option<Arc<GpuContext>>,
    progress: bool,
) -> Result<ReevalReport> {
    use crate::config::ObjectSet;
    use crate::learner::run::{
        RunInfo, burn_device, curve_summary, eval_point, load_acting, parse_eval_points,
    };
    use std::io::Write;
    let t0 = std::time::Instant::now();
    Error::check(
        "--tag",
        safe_name(&spec.tag),
        &spec.tag,
        "letters, digits, '_', '-', '.'",
    )?;
    crate::config::check_range_u("episodes", spec.episodes, 1, 1_000_000)?;
    let plan = resolved_plan(dir)?;
    let mut rep = ReevalReport {
        command: "experiment reeval",
        dir: dir.to_path_buf(),
        spec: spec.clone(),
        cells: 0,
        evaluated: 0,
        reused: 0,
        no_kept_checkpoints: Vec::new(),
        skipped: Vec::new(),
        wall_seconds: 0.0,
    };
    // (cell name, cell dir, seed, kept checkpoints) of every cell to evaluate
    let mut todo = Vec::new();
    for v in &plan.variants {
        for d in plan.datasets.keys() {
            for &seed in &plan.seeds {
                let name = format!("{}/{d}/seed{seed}", v.name);
                let cd = dir.join(&v.name).join(d).join(format!("seed{seed}"));
                if v.algorithm != Algorithm::Qtopt
                    || cell_state(&cd, plan.iterations) != CellState::Done
                {
                    rep.skipped.push(name);
                    continue;
                }
                let kept = RunDir::new(&cd).kept_checkpoints();
                if kept.is_empty() {
                    rep.no_kept_checkpoints.push(name);
                    continue;
                }
                // the overrides must fit the learner the checkpoints hold (CEM takes no dz
                // fraction)
                let mut file = crate::learner::qtopt::QtOpt::read_state(&kept[0].1)?.config;
                file.act = file.act.overridden_by(spec.act);
                file.acting_maximizer()?;
                todo.push((name, cd, seed, kept));
            }
        }
    }
    // a tag is one acting: refuse other settings under a tag already used
    let sp = ReevalSpec::settings_file(dir, &spec.tag);
    claim(
        &sp,
        spec,
        &sp,
        "a re-evaluation with other settings under this tag".into(),
        "use another --tag",
    )?;
    let dev = burn_device(&ctx)?;
    let total: u64 = todo.iter().map(|t| 2 * t.3.len() as u64).sum();
    let pb = crate::io::progress_bar(total, "points", progress);
    for (name, cd, seed, kept) in &todo {
        pb.set_message(name.clone());
        let info = RunInfo::find(cd)?.ok_or_else(|| {
            Error::Other(format!(
                "{}: no run.json (the simulator settings of its data)",
                cd.display()
            ))
        })?;
        info.dataset_spec.check_semantics(&info.dataset)?;
        let sim = info.dataset_spec.sim;
        let pf = spec.points_file(cd);
        let text = std::fs::read_to_string(&pf).unwrap_or_default();
        let mut points = parse_eval_points(&text);
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&pf)
            .map_err(|e| Error::io(&pf, e))?;
        if !text.is_empty() && !text.ends_with('\n') {
            // a line cut off by a stop: end it, so it stays one unreadable line
            writeln!(file).map_err(|e| Error::io(&pf, e))?;
        }
        for (it, ck) in kept {
            let missing: Vec<ObjectSet> = [ObjectSet::Train, ObjectSet::Test]
                .into_iter()
                .filter(|&set| {
                    !points
                        .iter()
                        .any(|p| p.iteration == *it && p.objects == set)
                })
                .collect();
            rep.reused += 2 - missing.len();
            pb.inc(2 - missing.len() as u64);
            if missing.is_empty() {
                continue;
            }
            // loaded once for both object sets
            let q = load_acting(ck, &sim, Some(spec.act), &dev)?;
            for set in missing {
                let p = eval_point(&q, &sim, set, spec.episodes, *seed, &ctx)?;
                writeln!(file, "{}", serde_json::to_string(&p).expect("json"))
                    .map_err(|e| Error::io(&pf, e))?;
                file.flush().map_err(|e| Error::io(&pf, e))?;
                points.push(p);
                rep.evaluated += 1;
                pb.inc(1);
            }
        }
        points.sort_by_key(|p| p.iteration);
        let cell = ReevalCell {
            spec: spec.clone(),
            iterations: kept.iter().map(|k| k.0).collect(),
            train: curve_summary(&points, ObjectSet::Train),
            test: curve_summary(&points, ObjectSet::Test),
        };
        write_atomic(
            &spec.summary_file(cd),
            serde_json::to_string_pretty(&cell)
                .expect("json")
                .as_bytes(),
        )?;
        rep.cells += 1;
    }
    pb.finish_and_clear();
    rep.wall_seconds = t0.elapsed().as_secs_f64();
    Ok(rep)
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
    fn report_cells_without_runs_print_a_dash_not_nan() {
        assert_eq!(pm(f64::NAN, f64::NAN, 1), "-");
        assert_eq!(pm(48.123, f64::NAN, 1), "48.1");
        assert_eq!(pm(48.123, 2.06, 1), "48.1 +- 2.1");
        assert_eq!(with_ci(f64::NAN, (f64::NAN, f64::NAN)), "-");
        assert_eq!(with_ci(0.456, (0.3, 0.61)), "0.46 [0.30, 0.61]");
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
