//! An experiment plan: its schema, its validation, and its cells in a fixed order.

#[allow(unused_imports)]
use super::*;
use std::collections::BTreeSet;

pub(crate) fn default_eval_every() -> u64 {
    200
}
pub(crate) fn default_eval_episodes() -> u32 {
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

/// Which learner a variant trains (the one enum of the learner layer).
pub use crate::learner::Algorithm;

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

pub(crate) fn merge(base: &mut toml::Table, over: &toml::Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

pub(crate) fn safe_name(s: &str) -> bool {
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

    /// The datasets named in `list` (comma-separated), each checked against the plan's:
    /// `experiment run --datasets` runs only their cells (a subset of the plan, which itself
    /// does not change).
    pub fn dataset_subset(&self, list: &str) -> Result<BTreeSet<String>> {
        let allowed = || {
            format!(
                "a comma-separated list of the plan's datasets: {}",
                self.datasets.keys().cloned().collect::<Vec<_>>().join(", ")
            )
        };
        let mut names = BTreeSet::new();
        for n in list.split(',').map(str::trim) {
            if !self.datasets.contains_key(n) {
                return Err(Error::invalid("datasets", format!("{n:?}"), &allowed()));
            }
            names.insert(n.to_string());
        }
        Ok(names)
    }

    /// Every cell in the plan's order (variants, then datasets by name, then seeds), after
    /// checking the whole plan: nothing runs if any part is wrong. Only the datasets in
    /// `only` (all with `None`) are opened: a run of a subset (`experiment run --datasets`)
    /// needs only its own datasets on the machine, so a machine without a plan's
    /// learned-policy data can run its other cells. Every cell is still returned, so the
    /// cell order and the shards do not depend on the subset.
    pub fn cells(&self, only: Option<&BTreeSet<String>>) -> Result<Vec<Cell>> {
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
            if only.is_none_or(|o| o.contains(name)) {
                DatasetReader::open(dir)
                    .map_err(|e| Error::Plan(format!("dataset {name} ({}): {e}", dir.display())))?;
            }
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

/// The order `experiment run` takes a plan's cells in (`--order`); sharding (`--shard k/n`)
/// applies to this order. The plan itself, its records and its report do not depend on it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum CellOrder {
    /// The plan's order: variants, then datasets by name, then seeds.
    #[default]
    Plan,
    /// Seeds outermost, then datasets, then variants: every variant of a dataset at the
    /// first seed before the next dataset, and the whole table at one seed before the next
    /// seed, so a long grid can be compared (variants on the same dataset and seed) from its
    /// first few cells.
    Seed,
}

/// The plan-order indices of a grid of `variants` x `datasets` x `seeds` cells, in `order`.
pub fn cell_order(order: CellOrder, variants: usize, datasets: usize, seeds: usize) -> Vec<usize> {
    let at = |v: usize, d: usize, s: usize| (v * datasets + d) * seeds + s;
    let mut out = Vec::with_capacity(variants * datasets * seeds);
    match order {
        CellOrder::Plan => out.extend(0..variants * datasets * seeds),
        CellOrder::Seed => {
            for s in 0..seeds {
                for d in 0..datasets {
                    for v in 0..variants {
                        out.push(at(v, d, s));
                    }
                }
            }
        }
    }
    out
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_order_puts_the_variants_of_a_dataset_side_by_side() {
        // plan order index = (variant x 2 + dataset) x 2 + seed, 2 x 2 x 2 cells
        assert_eq!(
            cell_order(CellOrder::Plan, 2, 2, 2),
            (0..8).collect::<Vec<_>>()
        );
        assert_eq!(
            cell_order(CellOrder::Seed, 2, 2, 2),
            vec![0, 4, 2, 6, 1, 5, 3, 7]
        );
        // 3 variants x 1 dataset x 2 seeds: v0s0 v1s0 v2s0, then the second seed
        assert_eq!(cell_order(CellOrder::Seed, 3, 1, 2), vec![0, 2, 4, 1, 3, 5]);
        // a permutation whatever the shape
        let mut o = cell_order(CellOrder::Seed, 3, 6, 3);
        o.sort();
        assert_eq!(o, (0..54).collect::<Vec<_>>());
    }
}
