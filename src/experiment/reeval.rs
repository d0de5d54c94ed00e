//! `experiment reeval`: every kept checkpoint of a grid evaluated again with another acting,
//! on the cells' own scenes, resumable.

#[allow(unused_imports)]
use super::*;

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
    use crate::learner::qtopt::{eval_point, load_acting};
    use crate::learner::run::{RunInfo, burn_device, curve_summary, parse_eval_points};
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
                let p = eval_point(&q, &sim, set, spec.episodes, *seed, &ctx, None)?;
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
