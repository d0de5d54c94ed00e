//! `experiment report`: the tables (markdown, CSV, JSON) and curves of whatever cells exist.

#[allow(unused_imports)]
use super::*;

/// One (variant, dataset) row of the report.
#[derive(Clone, Debug, Serialize)]
pub struct ReportRow {
    pub variant: String,
    pub dataset: String,
    pub seeds_done: usize,
    pub seeds_failed: usize,
    pub seeds_planned: usize,
    pub augsrc_mean: f64,
    /// The sample std over the seeds done: NaN (`null` in report.json, `NaN` in report.csv)
    /// below two seeds, as for `cv_std` and `test_augsrc_std`.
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

/// P(variant a's score > variant b's) over the datasets, with its CI: final GSR in
/// [`ExperimentReport::improvement`], AUGSRC in `improvement_augsrc`, and the CV's negative
/// (a's CV below b's) in `improvement_cv`.
#[derive(Clone, Debug, Serialize)]
pub struct Improvement {
    pub a: String,
    pub b: String,
    pub probability: f64,
    pub ci95: (f64, f64),
    /// One-sided stratified permutation test of a's score above b's ([`permutation_p`]).
    pub permutation_p: f64,
    /// Whether `permutation_p` enumerates every relabelling (else a Monte Carlo estimate).
    pub permutation_exact: bool,
}

/// How many of a report's finished cells ran on one CPU.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MachineCells {
    pub cpu: String,
    pub cells: usize,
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
    /// The same pairs on train-object AUGSRC, the metric of the paper's Table 2 claims.
    pub improvement_augsrc: Vec<Improvement>,
    /// The same pairs on the train-object CV, lower being better: P(a's CV < b's), and the
    /// permutation test of a's CV below b's. Cells whose CV is undefined (a curve of zeros)
    /// are left out.
    pub improvement_cv: Vec<Improvement>,
    /// `bench act` on this machine (`report --latency`): per-action latency of CEM and PSO.
    pub latency: Option<serde_json::Value>,
    /// How the CIs were computed.
    pub method: String,
    /// The CPUs the finished cells ran on, as their records name them (`record.json`'s
    /// `machine.cpu`), with how many cells each; empty where the folder holds no records.
    /// Float rounding follows the CPU's vector instructions, so a plan finished on two
    /// kinds of CPU says so.
    pub machines: Vec<MachineCells>,
    /// The re-evaluation whose curves these are (`report --reeval`); none: the training
    /// curves.
    pub reeval: Option<ReevalSpec>,
    pub figures: Vec<PathBuf>,
}

impl ExperimentReport {
    /// The row of (`dataset`, `variant`), if the plan has it.
    pub fn row(&self, dataset: &str, variant: &str) -> Option<&ReportRow> {
        self.rows
            .iter()
            .find(|r| r.dataset == dataset && r.variant == variant)
    }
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
        if !self.machines.is_empty() {
            let each: Vec<String> = self
                .machines
                .iter()
                .map(|m| format!("{} on {}", m.cells, m.cpu))
                .collect();
            s += &format!(
                "Where the cells ran (their records): {}.\n\n",
                each.join(", ")
            );
        }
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
            s += "\n| X | Y | P(X > Y), final GSR [95% CI] | one-sided permutation p |\n|---|---|---|---|\n";
            for i in &self.improvement {
                s += &format!(
                    "| {} | {} | {} | {} |\n",
                    i.a,
                    i.b,
                    with_ci(i.probability, i.ci95),
                    format_p(i.permutation_p, i.permutation_exact)
                );
            }
            s += "\nP(X > Y)'s CI resamples each dataset's seeds; with 3 seeds it reads [1.00, 1.00] \
                  whenever every run of X beats every run of Y, which says the runs are separated, \
                  not that the probability is certain. The permutation p (seed labels exchanged \
                  within each dataset; exact where at most 200,000 relabellings) is the evidence \
                  that separation gives: at best 0.05 for 3 + 3 seeds on one dataset.\n";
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

/// Every pair of variants (the plan's later variant first) on the scores `per[variant]
/// [dataset][seed]`, higher better: P(a > b) with its CI and the permutation test.
pub(crate) fn improvements(plan: &Plan, per: &[Vec<Vec<f64>>]) -> Vec<Improvement> {
    let mut out = Vec::new();
    for j in (0..plan.variants.len()).rev() {
        for i in (0..j).rev() {
            let (p, exact) = permutation_p(&per[j], &per[i], 17);
            out.push(Improvement {
                a: plan.variants[j].name.clone(),
                b: plan.variants[i].name.clone(),
                probability: prob_improvement(&per[j], &per[i]),
                ci95: prob_improvement_ci(&per[j], &per[i], 17),
                permutation_p: p,
                permutation_exact: exact,
            });
        }
    }
    out
}

/// "m +- s" in the report's tables, "-" where no seed finished (m is not finite), "m" where
/// the spread is undefined.
pub(crate) fn pm(m: f64, s: f64, digits: usize) -> String {
    match (m.is_finite(), s.is_finite()) {
        (false, _) => "-".into(),
        (true, false) => format!("{m:.digits$}"),
        (true, true) => format!("{m:.digits$} +- {s:.digits$}"),
    }
}

/// "x [lo, hi]" to two decimals, "x" where the CI is undefined (one run per task), "-" where
/// x is not finite (no runs).
pub(crate) fn with_ci(x: f64, (lo, hi): (f64, f64)) -> String {
    match (x.is_finite(), lo.is_finite() && hi.is_finite()) {
        (false, _) => "-".into(),
        (true, false) => format!("{x:.2}"),
        (true, true) => format!("{x:.2} [{lo:.2}, {hi:.2}]"),
    }
}

/// (iteration, GSR) on one object set from a cell's evaluation log (`eval_log.jsonl`, or
/// a `reeval-<tag>.jsonl`).
pub(crate) fn curve(log: &Path, objects: &str) -> Vec<(u64, f64)> {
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
pub(crate) type Series = (String, Vec<(u64, f64, f64)>);

/// A curve: (iteration, GSR) points.
pub(crate) type Curve = Vec<(u64, f64)>;

/// The mean curve over seeds, with its std, at the iterations every seed's curve has, both
/// smoothed over [`SMOOTH_WINDOW`] points; one seed draws no band (its spread is undefined,
/// not zero wide).
pub(crate) fn mean_band(curves: &[Curve]) -> Vec<(u64, f64, f64)> {
    let n = curves.iter().map(Vec::len).min().unwrap_or(0);
    let at = |i: usize| curves.iter().map(|c| c[i].1).collect::<Vec<_>>();
    let means: Vec<f64> = (0..n).map(|i| mean_std(&at(i)).0).collect();
    let stds: Vec<f64> = (0..n)
        .map(|i| {
            let sd = mean_std(&at(i)).1;
            if sd.is_finite() { sd } else { 0.0 }
        })
        .collect();
    let (ms, ss) = (smooth(&means, SMOOTH_WINDOW), smooth(&stds, SMOOTH_WINDOW));
    (0..n).map(|i| (curves[0][i].0, ms[i], ss[i])).collect()
}

pub(crate) fn plot_dataset(path: &Path, dataset: &str, series: &[Series]) -> Result<()> {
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
    report_with(dir, latency, reeval, true)
}

/// The settings of the re-evaluation tagged `reeval`, if one is asked for.
fn reeval_spec(dir: &Path, reeval: Option<&str>) -> Result<Option<ReevalSpec>> {
    Ok(match reeval {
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
    })
}

/// A re-evaluation changes the QT-Opt cells' action search; a learner with no search (DT,
/// DrQ-v2's actor) acts as it did in training, so its cells enter with their own curves,
/// at the iterations the dataset's re-evaluated cells have (no checkpoint is kept at
/// iteration 0): AUGSRC over the same points. These are those iterations, by dataset.
fn reeval_iterations(
    dir: &Path,
    plan: &Plan,
    spec: Option<&ReevalSpec>,
) -> BTreeMap<String, std::collections::BTreeSet<u64>> {
    let mut reeval_iters: BTreeMap<String, std::collections::BTreeSet<u64>> = BTreeMap::new();
    if let Some(sp) = spec {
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
    reeval_iters
}

/// A finished cell's summary and train-object curve: its own, or its re-evaluation's
/// (`spec`); none where the cell has nothing to report under `spec`.
fn cell_curve(
    cd: &Path,
    algorithm: Algorithm,
    d: &str,
    plan: &Plan,
    spec: Option<&ReevalSpec>,
    reeval_iters: &BTreeMap<String, std::collections::BTreeSet<u64>>,
) -> Result<Option<(CellSummary, Curve)>> {
    use crate::config::ObjectSet;
    use crate::learner::run::curve_summary;
    Ok(Some(match spec {
        // Done: it parsed
        None => (
            CellSummary::load(cd)?,
            curve(&RunDir::new(cd).eval_log(), "train"),
        ),
        Some(_) if algorithm != Algorithm::Qtopt => {
            let Some(its) = reeval_iters.get(d) else {
                return Ok(None); // nothing re-evaluated on this dataset
            };
            let log = RunDir::new(cd).eval_log();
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
            let f = sp.summary_file(cd);
            if !f.exists() {
                return Ok(None); // not re-evaluated (yet)
            }
            let c: ReevalCell = crate::learner::run::read_json(&f)?;
            let s = CellSummary {
                iterations: plan.iterations,
                train: c.train,
                test: c.test,
            };
            (s, curve(&sp.points_file(cd), "train"))
        }
    }))
}

/// The report's files: report.md, report.csv and report.json (with the tag's suffix).
fn write_report_files(dir: &Path, suffix: &str, rep: &ExperimentReport) -> Result<()> {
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
    Ok(())
}

/// [`report`], writing its files (tables, curves) only with `write`: `docs generate --check`
/// computes the tables of a records folder without touching it.
pub fn report_with(
    dir: &Path,
    latency: Option<serde_json::Value>,
    reeval: Option<&str>,
    write: bool,
) -> Result<ExperimentReport> {
    let plan = resolved_plan(dir)?;
    let spec = reeval_spec(dir, reeval)?;
    let suffix = spec
        .as_ref()
        .map_or(String::new(), |s| format!("-{}", s.tag));
    let mut rows = Vec::new();
    let mut variants = Vec::new();
    let mut figures = Vec::new();
    let mut by_dataset: BTreeMap<String, Vec<Series>> = BTreeMap::new();
    let mut per_variant: Vec<Vec<Vec<f64>>> = Vec::new(); // [variant][dataset][seed]
    // AUGSRC and the negated CV, indexed as per_variant
    let (mut per_variant_aug, mut per_variant_neg_cv) = (Vec::new(), Vec::new());
    let reeval_iters = reeval_iterations(dir, &plan, spec.as_ref());
    let mut machines: BTreeMap<String, usize> = BTreeMap::new();
    for v in &plan.variants {
        let (mut tasks, mut aug_tasks, mut cv_tasks) = (Vec::new(), Vec::new(), Vec::new());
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
                let Some((s, train_curve)) =
                    cell_curve(&cd, v.algorithm, d, &plan, spec.as_ref(), &reeval_iters)?
                else {
                    continue;
                };
                if let Ok(r) =
                    crate::learner::run::read_json::<super::CellRecord>(&cd.join("record.json"))
                {
                    *machines.entry(r.machine.cpu_label()).or_default() += 1;
                }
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
            if !curves.is_empty() {
                by_dataset.entry(d.clone()).or_default().push((
                    format!("{} ({} seeds)", v.name, curves.len()),
                    mean_band(&curves),
                ));
            }
            tasks.push(fin);
            aug_tasks.push(aug);
            cv_tasks.push(
                cvs.iter()
                    .filter(|c| c.is_finite())
                    .map(|c| -c)
                    .collect::<Vec<_>>(),
            );
        }
        variants.push(VariantRow {
            variant: v.name.clone(),
            runs: tasks.iter().map(Vec::len).sum(),
            final_gsr_iqm: iqm(&tasks.concat()),
            final_gsr_ci95: iqm_ci(&tasks, 17),
        });
        per_variant.push(tasks);
        per_variant_aug.push(aug_tasks);
        per_variant_neg_cv.push(cv_tasks);
    }
    let improvement = improvements(&plan, &per_variant);
    let improvement_augsrc = improvements(&plan, &per_variant_aug);
    let improvement_cv = improvements(&plan, &per_variant_neg_cv);
    for (d, series) in &by_dataset {
        let p = dir.join(format!("curves{suffix}_{d}.png"));
        if write {
            plot_dataset(&p, d, series)?;
        }
        figures.push(p);
    }
    let rep = ExperimentReport {
        command: "experiment report",
        dir: dir.to_path_buf(),
        iterations: plan.iterations,
        rows,
        variants,
        improvement,
        improvement_augsrc,
        improvement_cv,
        latency,
        method: format!(
            "a 95% percentile bootstrap CI ({BOOTSTRAP_RESAMPLES} resamples of the seeds, stratified by dataset for the per-variant rows, seed 17; none where no dataset has two seeds done, since every resample of one seed is that seed)"
        ),
        machines: machines
            .into_iter()
            .map(|(cpu, cells)| MachineCells { cpu, cells })
            .collect(),
        reeval: spec,
        figures,
    };
    if !write {
        return Ok(rep);
    }
    write_report_files(dir, &suffix, &rep)?;
    Ok(rep)
}
