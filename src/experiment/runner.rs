//! `experiment run`: the cells of a plan (or of one shard of it), skipped when finished,
//! resumed when not, a failure recorded and the others run on.

#[allow(unused_imports)]
use super::*;

/// What a cell's directory says about it.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CellState {
    Done,
    Failed,
    Partial,
    Missing,
}

pub(crate) fn cell_state(dir: &Path, iterations: u64) -> CellState {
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
    /// The plan's cells that `--datasets` selects (all of them without it).
    pub cells_selected: usize,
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
            "shard {}: {} of {} cells{}; {} already done, {} completed, {} failed ({:.0} s) -> {}",
            self.shard,
            self.cells_in_shard,
            self.cells_in_plan,
            if self.cells_selected < self.cells_in_plan {
                format!(" ({} selected by --datasets)", self.cells_selected)
            } else {
                String::new()
            },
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

/// Write `what` (pretty JSON) to `file` unless it is there already; a `file` holding
/// something else is refused (`Error::Occupied` on `owner`), so one directory or tag keeps
/// one set of settings.
pub(crate) fn claim<T: Serialize>(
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

/// Which of a plan's cells one `experiment run` trains: the plan's cells in `order`, those
/// of the datasets in `only`, then every `shard.1`-th of those from the `shard.0`-th.
#[derive(Clone, Debug)]
pub struct Selection {
    pub order: CellOrder,
    /// Only these datasets' cells (`--datasets`); every dataset's with `None`.
    pub only: Option<std::collections::BTreeSet<String>>,
    /// (k, n), 0 <= k < n (`--shard k/n`).
    pub shard: (u32, u32),
}

/// `experiment run`: every cell of the selection, in order; finished ones are skipped,
/// unfinished ones resume.
pub fn run(
    plan: &Plan,
    out: &Path,
    sel: &Selection,
    records: Option<&RecordOpts>,
    ctx: Option<Arc<GpuContext>>,
    progress: bool,
) -> Result<RunReport> {
    let (shard, order, only) = (sel.shard, sel.order, sel.only.as_ref());
    let device = crate::learner::run::device_name(&ctx);
    // a cell's record, as it finishes (or was found finished without one)
    let record = |c: &Cell| -> Result<()> {
        if let Some(r) = records {
            write_record(plan, c, &c.dir(out), &device, r)?;
        }
        Ok(())
    };
    let t0 = std::time::Instant::now();
    let cells = {
        let plan_order = plan.cells(only)?;
        cell_order(
            order,
            plan.variants.len(),
            plan.datasets.len(),
            plan.seeds.len(),
        )
        .into_iter()
        .map(|i| plan_order[i].clone())
        .collect::<Vec<_>>()
    };
    let cells_in_plan = cells.len();
    // `--datasets`: only those datasets' cells, in the same order, then sharded
    let cells: Vec<Cell> = cells
        .into_iter()
        .filter(|c| only.is_none_or(|o| o.contains(&c.dataset)))
        .collect();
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
        cells_in_plan,
        cells_selected: cells.len(),
        cells_in_shard: mine.len(),
        skipped: 0,
        completed: 0,
        failed: Vec::new(),
        busy: Vec::new(),
        wall_seconds: 0.0,
    };
    // ETA from the step times measured in this process
    let (mut secs, mut iters) = (0f64, 0u64);
    // which cells were finished before this run (read once): in the output folder, or, on a
    // machine that lost it, by a committed record of a cell that did not fail
    let recorded = |c: &Cell| {
        records.is_some_and(|r| {
            crate::learner::run::read_json::<serde_json::Value>(&c.dir(&r.dir).join("record.json"))
                .is_ok_and(|v| v["failed"] == false)
        })
    };
    let done: Vec<bool> = mine
        .iter()
        .map(|c| cell_state(&c.dir(out), plan.iterations) == CellState::Done || recorded(c))
        .collect();
    for (i, c) in mine.iter().enumerate() {
        let dir = c.dir(out);
        if done[i] {
            rep.skipped += 1;
            if records.is_some_and(|r| !c.dir(&r.dir).join("record.json").exists())
                && cell_state(&dir, plan.iterations) == CellState::Done
            {
                record(c)?;
            }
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
            resume: true,
            progress,
            ..TrainOpts::offline(&c.dataset_dir, &dir)
        };
        let t = std::time::Instant::now();
        let result = match c.algorithm {
            Algorithm::Qtopt => train(c.file.clone(), &opts, ctx.clone()).map(|s| s.iterations),
            Algorithm::Drqv2 => {
                crate::learner::drqv2::train_offline(c.config.drqv2.clone(), &opts, ctx.clone())
                    .map(|s| s.iterations)
            }
            Algorithm::Dt => crate::learner::dt::train_dt(c.config.dt.clone(), &opts, ctx.clone())
                .map(|s| s.iterations),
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
                record(c)?;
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
                record(c)?;
            }
        }
    }
    rep.wall_seconds = t0.elapsed().as_secs_f64();
    Ok(rep)
}
