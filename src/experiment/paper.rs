//! The paper's reported figures (`assets/paper.toml`) beside the records', for the
//! generated blocks of docs/results.md (`grasplab docs generate`):
//! - `paper:table2:FOLDER`: Table 2 cell by cell;
//! - `paper:claim:CLAIM:FOLDER`: one of Table 2's three claims (PSO above CEM, the
//!   regulariser above plain PSO, the regulariser the most stable), dataset by dataset;
//! - `paper:baselines:BASELINE_FOLDER:QTOPT_FOLDER:VARIANT`: a baseline plan's variant
//!   against one QT-Opt variant, both over the baseline plan's length, per dataset;
//! - `paper:headline:FOLDER`: the README's summary of Table 2 (cells done, the claims on the
//!   datasets with every seed).
//!
//! Every figure is computed from the records when the docs are generated; the paper's come
//! from the assets file.

#[allow(unused_imports)]
use super::*;
use std::collections::BTreeSet;

/// `assets/paper.toml`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperFile {
    pub latency: PaperLatency,
    /// The plan's names of the paper's three QT-Opt variants.
    pub variants: PaperVariants,
    pub table2: Vec<PaperCell>,
    /// The claim of each baseline variant's figure, in the paper's words, by variant name.
    pub baselines: BTreeMap<String, String>,
    /// Which learner leads on each dataset of a baseline's figure where the paper's text says
    /// so, by baseline variant name, then dataset; datasets it does not settle are absent.
    #[serde(default)]
    pub leads: BTreeMap<String, BTreeMap<String, Lead>>,
    /// The kind of dataset (`random`, `replay`, `drqv2`) a baseline variant trains best on,
    /// by variant name, where the paper says so.
    #[serde(default)]
    pub best_kind: BTreeMap<String, String>,
}

/// Who leads on one dataset of Figure 8 or 9, as the paper's text says it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Lead {
    /// The improved QT-Opt ahead of the baseline.
    Qtopt,
    /// The baseline ahead of the improved QT-Opt.
    Baseline,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperLatency {
    pub cem_ms_per_action: f64,
    pub pso_ms_per_action: f64,
}

/// The plan variant that stands for each of the paper's QT-Opt variants.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperVariants {
    /// QT-Opt(CEM)
    pub cem: String,
    /// QT-Opt(PSO)
    pub pso: String,
    /// QT-Opt(PSO)+Regular
    pub regular: String,
}

/// One cell of the paper's Table 2.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperCell {
    pub dataset: String,
    pub variant: String,
    pub augsrc: Option<f64>,
    pub cv: Option<f64>,
    /// What the paper's text prints, where its two numbers cannot be told apart.
    pub text: Option<String>,
}

impl PaperFile {
    pub fn load(root: &Path) -> Result<Self> {
        let p = root.join("assets/paper.toml");
        let s = std::fs::read_to_string(&p).map_err(|e| Error::io(&p, e))?;
        toml::from_str(&s).map_err(|e| Error::Other(format!("{}: {e}", p.display())))
    }

    fn cell(&self, dataset: &str, variant: &str) -> Option<&PaperCell> {
        self.table2
            .iter()
            .find(|c| c.dataset == dataset && c.variant == variant)
    }
}

/// The report of records folder `results/FOLDER` (not written to disk); None before its first
/// cell has finished.
fn records_report(root: &Path, folder: &str) -> Result<Option<ExperimentReport>> {
    let dir = root.join("results").join(folder);
    if !dir.join("plan.json").exists() {
        return Ok(None);
    }
    report_with(&dir, None, None, false).map(Some)
}

fn num(v: Option<f64>, digits: usize) -> String {
    v.map_or("?".into(), |x| format!("{x:.digits$}"))
}

/// The `paper:table2:FOLDER` block.
pub fn table2_block(root: &Path, folder: &str) -> Result<String> {
    let paper = PaperFile::load(root)?;
    let mut s = String::from(
        "AUGSRC and CV (%, the paper's equations 17 and 18) on train objects; ours as mean +- \
         std over the seeds done. `?`: unreadable in the paper's text.\n\n\
         | dataset | variant | paper AUGSRC | our AUGSRC | paper CV | our CV | seeds done |\n\
         |---|---|---|---|---|---|---|\n",
    );
    let rep = records_report(root, folder)?;
    let row = |d: &str, v: &str| rep.as_ref().and_then(|r| r.row(d, v));
    for c in &paper.table2 {
        let ours = row(&c.dataset, &c.variant).filter(|r| r.seeds_done > 0);
        let planned = row(&c.dataset, &c.variant).map_or(0, |r| r.seeds_planned);
        s += &format!(
            "| {} | {} | {}{} | {} | {} | {} | {}/{} |\n",
            c.dataset,
            c.variant,
            num(c.augsrc, 2),
            c.text
                .as_ref()
                .map_or(String::new(), |t| format!(" (text: `{t}`)")),
            ours.map_or("-".into(), |r| pm(r.augsrc_mean, r.augsrc_std, 1)),
            num(c.cv, 2),
            ours.map_or("-".into(), |r| pm(r.cv_mean, r.cv_std, 1)),
            ours.map_or(0, |r| r.seeds_done),
            planned,
        );
    }
    Ok(s)
}

/// The claims of Table 2 the `paper:claim:` and `paper:headline:` blocks name.
const CLAIMS: [&str; 3] = ["pso-vs-cem", "regular", "stability"];

/// On how many datasets a claim holds: in the paper (of those it gives both figures for) and
/// here (of those whose cells have every planned seed).
struct Tally {
    what: &'static str,
    paper: (usize, usize),
    ours: (usize, usize),
    /// The test behind the claim over every finished cell (empty before one).
    test: String,
}

/// The `paper:claim:CLAIM:FOLDER` block: one claim of Table 2, dataset by dataset, the paper's
/// figures beside ours, and on how many datasets it holds in each (here: datasets whose cells
/// all have every planned seed). CLAIM: `pso-vs-cem`, `regular` (the regulariser above
/// plain PSO) or `stability` (the regulariser's CV the lowest of the three).
pub fn claim_block(root: &Path, spec: &str) -> Result<String> {
    let (claim, folder) = spec.split_once(':').ok_or_else(|| {
        Error::Other(format!(
            "generated block `paper:claim:{spec}`: expected CLAIM:FOLDER"
        ))
    })?;
    let paper = PaperFile::load(root)?;
    let rep = records_report(root, folder)?;
    claim_table(&paper, rep.as_ref(), claim, folder).map(|(s, _)| s)
}

/// [`claim_block`]'s text and its tally, from the paper's figures and the report of records
/// folder `folder` (None before its first cell).
fn claim_table(
    paper: &PaperFile,
    rep: Option<&ExperimentReport>,
    claim: &str,
    folder: &str,
) -> Result<(String, Tally)> {
    let pv = &paper.variants;
    let (cem, pso, reg) = (pv.cem.as_str(), pv.pso.as_str(), pv.regular.as_str());
    let (vs, cv, what): (Vec<&str>, bool, &str) = match claim {
        "pso-vs-cem" => (vec![pso, cem], false, "PSO's AUGSRC above CEM's"),
        "regular" => (
            vec![reg, pso],
            false,
            "The regulariser's AUGSRC above plain PSO's",
        ),
        "stability" => (
            vec![reg, pso, cem],
            true,
            "The regulariser's CV the lowest of the three",
        ),
        _ => {
            return Err(Error::Other(format!(
                "generated block `paper:claim:{claim}:{folder}`: unknown claim `{claim}` (known: {})",
                CLAIMS.join(", ")
            )));
        }
    };
    let holds = |x: &[f64]| x[1..].iter().all(|&y| if cv { x[0] < y } else { x[0] > y });
    let row = |d: &str, v: &str| rep.and_then(|r| r.row(d, v));
    let mut s = String::new();
    s += "| dataset |";
    for v in &vs {
        s += &format!(" paper {v} |");
    }
    for v in &vs {
        s += &format!(" our {v} |");
    }
    s += " holds: paper | holds: here |\n|---|";
    s += &"---|".repeat(2 * vs.len() + 2);
    s += "\n";
    let mut datasets: Vec<&str> = Vec::new();
    for c in &paper.table2 {
        if !datasets.contains(&c.dataset.as_str()) {
            datasets.push(&c.dataset);
        }
    }
    let (mut pa, mut pn, mut oa, mut on) = (0, 0, 0, 0);
    let yes = |b: bool| if b { "yes" } else { "no" };
    for d in &datasets {
        let p: Vec<Option<f64>> = vs
            .iter()
            .map(|v| {
                paper
                    .cell(d, v)
                    .and_then(|c| if cv { c.cv } else { c.augsrc })
            })
            .collect();
        let o: Vec<Option<&ReportRow>> = vs.iter().map(|v| row(d, v)).collect();
        s += &format!("| {d} |");
        for x in &p {
            s += &format!(" {} |", num(*x, 2));
        }
        for r in &o {
            s += &format!(
                " {} |",
                r.filter(|r| r.seeds_done > 0)
                    .map_or("-".into(), |r| format!(
                        "{} ({}/{})",
                        if cv {
                            pm(r.cv_mean, r.cv_std, 1)
                        } else {
                            pm(r.augsrc_mean, r.augsrc_std, 1)
                        },
                        r.seeds_done,
                        r.seeds_planned
                    ))
            );
        }
        let pv: Option<Vec<f64>> = p.iter().copied().collect();
        let paper_holds = pv.as_deref().map(holds);
        if let Some(h) = paper_holds {
            pn += 1;
            pa += h as usize;
        }
        let complete = o
            .iter()
            .all(|r| r.is_some_and(|r| r.seeds_done == r.seeds_planned && r.seeds_done > 0));
        let ours_holds = complete.then(|| {
            let ov: Vec<f64> = o
                .iter()
                .flatten()
                .map(|r| if cv { r.cv_mean } else { r.augsrc_mean })
                .collect();
            holds(&ov)
        });
        if let Some(h) = ours_holds {
            on += 1;
            oa += h as usize;
        }
        s += &format!(
            " {} | {} |\n",
            paper_holds.map_or("?", yes),
            ours_holds.map_or("-", yes)
        );
    }
    let ours = if on == 0 {
        "no dataset has all its seeds yet".to_string()
    } else {
        format!("on {oa} of {on} datasets with all seeds")
    };
    s += &format!("\n**{what}**: in the paper on {pa} of {pn} datasets; here {ours}");
    // the test behind the claim, on the claim's own metric (and final GSR beside AUGSRC)
    let mut tested = String::new();
    if let Some(r) = rep.filter(|r| r.variants.iter().all(|v| v.runs > 0)) {
        fn pair<'a>(l: &'a [Improvement], a: &str, b: &str) -> Option<&'a Improvement> {
            l.iter().find(|i| i.a == a && i.b == b)
        }
        let find = |l, b| pair(l, vs[0], b);
        let test = |i: &Improvement| {
            format!(
                "{}, one-sided permutation p = {}",
                with_ci(i.probability, i.ci95),
                format_p(i.permutation_p, i.permutation_exact)
            )
        };
        let mut parts = Vec::new();
        if cv {
            for b in &vs[1..] {
                if let Some(i) = find(&r.improvement_cv, b) {
                    parts.push(format!("P({}'s CV < {b}'s) = {}", vs[0], test(i)));
                }
            }
        } else {
            if let Some(i) = find(&r.improvement_augsrc, vs[1]) {
                parts.push(format!("P({} > {}) in AUGSRC = {}", vs[0], vs[1], test(i)));
            }
            if let Some(i) = find(&r.improvement, vs[1]) {
                parts.push(format!("in final GSR = {}", test(i)));
            }
        }
        tested = parts.join("; ");
        if !parts.is_empty() {
            s += &format!(". Over every finished cell, {tested}");
        }
    }
    s += ".\n";
    let tally = Tally {
        what,
        paper: (pa, pn),
        ours: (oa, on),
        test: tested,
    };
    Ok((s, tally))
}

/// The `paper:headline:FOLDER` block (README): how far Table 2's plan has run, how each of
/// its claims fares on the datasets with every seed, and QT-Opt(PSO)+Regular's AUGSRC there
/// beside the paper's on the same datasets.
pub fn headline_block(root: &Path, folder: &str) -> Result<String> {
    let paper = PaperFile::load(root)?;
    let Some(rep) = records_report(root, folder)? else {
        return Ok(format!("No cell of `results/{folder}` has finished yet.\n"));
    };
    let done: usize = rep.rows.iter().map(|r| r.seeds_done).sum();
    let planned: usize = rep.rows.iter().map(|r| r.seeds_planned).sum();
    let mut s = format!(
        "Table 2 on this simulator (plan `{folder}`, every number from its records): \
         **{done} of {planned} cells done**."
    );
    let reg = paper.variants.regular.as_str();
    let complete: Vec<&ReportRow> = rep
        .rows
        .iter()
        .filter(|r| r.variant == reg && r.seeds_done > 0 && r.seeds_done == r.seeds_planned)
        .collect();
    if complete.is_empty() {
        s += &format!(" No dataset has all of {reg}'s seeds yet, so no claim is counted.\n");
        return Ok(s);
    }
    let ours: Vec<f64> = complete.iter().map(|r| r.augsrc_mean).collect();
    let theirs: Vec<Option<f64>> = complete
        .iter()
        .map(|r| paper.cell(&r.dataset, reg).and_then(|c| c.augsrc))
        .collect();
    let names: Vec<&str> = complete.iter().map(|r| r.dataset.as_str()).collect();
    s += &format!(
        " On the {} dataset(s) with every seed ({}), {reg}'s train-object AUGSRC averages \
         **{:.1}**",
        complete.len(),
        names.join(", "),
        mean_std(&ours).0
    );
    match theirs.iter().copied().collect::<Option<Vec<f64>>>() {
        Some(t) => s += &format!(" (the paper: {:.1} on the same datasets).", mean_std(&t).0),
        None => s += " (the paper's figure is unreadable for one of them).",
    }
    for c in CLAIMS {
        let (_, t) = claim_table(&paper, Some(&rep), c, folder)?;
        if t.ours.1 > 0 {
            s += &format!(
                " {}: here on {} of {} such datasets (the paper: {} of {}).",
                t.what, t.ours.0, t.ours.1, t.paper.0, t.paper.1
            );
        }
    }
    s += "\n";
    Ok(s)
}

/// AUGSRC (%, equation 17) of a cell's train-object curve over the points at or before
/// `iterations`; None without any.
fn augsrc_upto(cell: &Path, iterations: u64) -> Option<f64> {
    let c: Vec<f64> = curve(&cell.join("eval_log.jsonl"), "train")
        .into_iter()
        .filter(|&(i, _)| i <= iterations)
        .map(|(_, g)| g)
        .collect();
    (!c.is_empty()).then(|| 100.0 * c.iter().sum::<f64>() / c.len() as f64)
}

/// Per dataset of `plan`: the AUGSRCs over `iterations` of `variant`'s finished cells in
/// records folder `dir`.
fn augsrcs(dir: &Path, plan: &Plan, variant: &str, iterations: u64) -> BTreeMap<String, Vec<f64>> {
    let mut out = BTreeMap::new();
    for d in plan.datasets.keys() {
        let v: Vec<f64> = plan
            .seeds
            .iter()
            .map(|s| dir.join(variant).join(d).join(format!("seed{s}")))
            .filter(|c| matches!(cell_state(c, plan.iterations), CellState::Done))
            .filter_map(|c| augsrc_upto(&c, iterations))
            .collect();
        out.insert(d.clone(), v);
    }
    out
}

/// The train-object curves, cut at `iterations`, of `variant`'s finished cells on dataset
/// `d` in records folder `dir`.
fn train_curves(dir: &Path, plan: &Plan, variant: &str, d: &str, iterations: u64) -> Vec<Curve> {
    plan.seeds
        .iter()
        .map(|s| dir.join(variant).join(d).join(format!("seed{s}")))
        .filter(|c| matches!(cell_state(c, plan.iterations), CellState::Done))
        .map(|c| {
            curve(&c.join("eval_log.jsonl"), "train")
                .into_iter()
                .filter(|&(i, _)| i <= iterations)
                .collect::<Curve>()
        })
        .filter(|c| !c.is_empty())
        .collect()
}

/// Per dataset of `plan`: the dataset manifest CRC-32s named by `variant`'s cell records in
/// records folder `dir` (one, where every cell trained on the same data).
fn data_crcs(dir: &Path, plan: &Plan, variant: &str) -> Result<BTreeMap<String, BTreeSet<String>>> {
    let mut out = BTreeMap::new();
    for d in plan.datasets.keys() {
        let crcs: BTreeSet<String> = plan
            .seeds
            .iter()
            .filter_map(|s| {
                let p = dir
                    .join(variant)
                    .join(d)
                    .join(format!("seed{s}/record.json"));
                p.exists()
                    .then(|| crate::learner::run::read_json::<super::records::CellRecord>(&p))
            })
            .map(|r| r.map(|r| r.dataset_manifest_crc32))
            .collect::<Result<_>>()?;
        out.insert(d.clone(), crcs);
    }
    Ok(out)
}

/// A baseline plan's records and a QT-Opt records folder, for the baselines and findings
/// blocks.
struct Sides {
    base: String,
    qtopt: String,
    bdir: PathBuf,
    qdir: PathBuf,
    bplan: Plan,
    qplan: Option<Plan>,
}

impl Sides {
    /// None before the baseline plan's first cell.
    fn load(root: &Path, base: &str, qtopt: &str) -> Result<Option<Self>> {
        let (bdir, qdir) = (
            root.join("results").join(base),
            root.join("results").join(qtopt),
        );
        if !bdir.join("plan.json").exists() {
            return Ok(None);
        }
        let bplan = resolved_plan(&bdir)?;
        let qplan = qdir
            .join("plan.json")
            .exists()
            .then(|| resolved_plan(&qdir))
            .transpose()?;
        Ok(Some(Sides {
            base: base.into(),
            qtopt: qtopt.into(),
            bdir,
            qdir,
            bplan,
            qplan,
        }))
    }

    /// Per dataset of the baseline plan: baseline variant `bv` against QT-Opt variant `qv`,
    /// both as AUGSRC over the baseline plan's length.
    fn compare(&self, bv: &str, qv: &str) -> Result<Vec<Compared>> {
        let n = self.bplan.iterations;
        let b = augsrcs(&self.bdir, &self.bplan, bv, n);
        let q = self
            .qplan
            .as_ref()
            .map(|p| augsrcs(&self.qdir, p, qv, n))
            .unwrap_or_default();
        let bc = data_crcs(&self.bdir, &self.bplan, bv)?;
        let qc = match &self.qplan {
            Some(p) => data_crcs(&self.qdir, p, qv)?,
            None => BTreeMap::new(),
        };
        let qn = self.qplan.as_ref().map_or(0, |p| p.seeds.len());
        Ok(b.into_iter()
            .map(|(d, base)| {
                let qtopt = q.get(&d).cloned().unwrap_or_default();
                Compared {
                    complete: base.len() == self.bplan.seeds.len() && qtopt.len() == qn,
                    base_crcs: bc.get(&d).cloned().unwrap_or_default(),
                    qtopt_crcs: qc.get(&d).cloned().unwrap_or_default(),
                    dataset: d,
                    base,
                    qtopt,
                }
            })
            .collect())
    }
}

/// One dataset of a baseline plan against one QT-Opt variant's records.
struct Compared {
    dataset: String,
    /// The baseline's AUGSRCs, one per finished cell.
    base: Vec<f64>,
    /// QT-Opt's AUGSRCs over the baseline plan's length.
    qtopt: Vec<f64>,
    base_crcs: BTreeSet<String>,
    qtopt_crcs: BTreeSet<String>,
    /// Both have every planned seed.
    complete: bool,
}

impl Compared {
    /// Every cell of both trained on one and the same dataset.
    fn same_data(&self) -> bool {
        self.base_crcs.len() == 1 && self.base_crcs == self.qtopt_crcs
    }

    /// Both have finished cells on the same data.
    fn comparable(&self) -> bool {
        self.same_data() && !self.base.is_empty() && !self.qtopt.is_empty()
    }
}

/// What the comparable datasets of a baseline show: where QT-Opt leads, where the paper's
/// stated leader leads here, and the test over all of them.
struct BaselineTally {
    /// (QT-Opt ahead, datasets compared)
    ahead: (usize, usize),
    /// (the paper's leader leads here, datasets it names that have every seed)
    held: (usize, usize),
    /// P(QT-Opt > baseline) in AUGSRC with its CI and the permutation p; None without a
    /// compared dataset.
    test: Option<String>,
}

fn baseline_tally(
    rows: &[&Compared],
    leads: Option<&BTreeMap<String, Lead>>,
    qv: &str,
    bv: &str,
) -> BaselineTally {
    let (mut ahead, mut held, mut named) = (0, 0, 0);
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for r in rows.iter().filter(|r| r.comparable()) {
        let h = lead_here(&r.qtopt, &r.base);
        ahead += (h.lead == Lead::Qtopt) as usize;
        if let Some(&l) = leads.and_then(|l| l.get(&r.dataset)).filter(|_| r.complete) {
            named += 1;
            held += (l == h.lead) as usize;
        }
        xs.push(r.qtopt.clone());
        ys.push(r.base.clone());
    }
    let test = (!xs.is_empty()).then(|| {
        let (p, exact) = permutation_p(&xs, &ys, 17);
        format!(
            "P({qv} > {bv}) in AUGSRC = {}, one-sided permutation p = {}",
            with_ci(
                prob_improvement(&xs, &ys),
                prob_improvement_ci(&xs, &ys, 17)
            ),
            format_p(p, exact)
        )
    });
    BaselineTally {
        ahead: (ahead, xs.len()),
        held: (held, named),
        test,
    }
}

/// The `paper:baselines:BASE:QTOPT:VARIANT` block: every variant of records folder BASE
/// against QT-Opt variant VARIANT of records folder QTOPT, per dataset of BASE, both as
/// AUGSRC over BASE's length (the QT-Opt curve cut there), with the paper's claim. Each
/// dataset both trained on the same data gets the paper's picture, the two mean curves over
/// seeds with their std bands
/// (`results/BASE/<baseline variant>_versus_QTOPT_VARIANT_<dataset>.png`, drawn where
/// `write`).
pub fn baselines_block(root: &Path, spec: &str, write: bool) -> Result<String> {
    let parts: Vec<&str> = spec.split(':').collect();
    let [base, qtopt, qv] = parts[..] else {
        return Err(Error::Other(format!(
            "generated block `paper:baselines:{spec}`: expected BASE_FOLDER:QTOPT_FOLDER:VARIANT"
        )));
    };
    let paper = PaperFile::load(root)?;
    let Some(sides) = Sides::load(root, base, qtopt)? else {
        return Ok(format!("No cell of `results/{base}` has finished yet.\n"));
    };
    let n = sides.bplan.iterations;
    let mut s = String::new();
    for v in &sides.bplan.variants {
        if let Some(claim) = paper.baselines.get(&v.name) {
            s += &format!("The paper: \"{claim}\"\n\n");
        }
        s += &format!(
            "| dataset | {} AUGSRC | {qv} AUGSRC over its first {n} iterations | seeds ({}, {qv}) | same data (manifest CRC-32) | ahead: paper | ahead: here (one-sided permutation p) |\n|---|---|---|---|---|---|---|\n",
            v.name, v.name
        );
        let rows = sides.compare(&v.name, qv)?;
        let leads = paper.leads.get(&v.name);
        let mut figures = Vec::new();
        for r in &rows {
            let d = &r.dataset;
            let cell = |x: &[f64]| {
                if x.is_empty() {
                    "-".to_string()
                } else {
                    let (m, sd) = mean_std(x);
                    pm(m, sd, 1)
                }
            };
            let list = |x: &BTreeSet<String>| {
                x.iter()
                    .map(|c| format!("`{c}`"))
                    .collect::<Vec<_>>()
                    .join(" ")
            };
            let data = if r.base_crcs.is_empty() || r.qtopt_crcs.is_empty() {
                "-".to_string()
            } else if r.same_data() {
                format!("yes, {}", list(&r.base_crcs))
            } else {
                format!(
                    "**no**: {} against {}",
                    list(&r.base_crcs),
                    list(&r.qtopt_crcs)
                )
            };
            let mut here = "-".to_string();
            if r.comparable() {
                let h = lead_here(&r.qtopt, &r.base);
                here = format!(
                    "{} (p = {})",
                    lead_name(h.lead, qv, &v.name),
                    format_p(h.p, h.exact)
                );
                figures.push(versus_figure(&sides, &v.name, qv, d, write)?);
            }
            s += &format!(
                "| {d} | {} | {} | {}, {} | {data} | {} | {here} |\n",
                cell(&r.base),
                cell(&r.qtopt),
                r.base.len(),
                r.qtopt.len(),
                leads
                    .and_then(|l| l.get(d))
                    .map_or("not stated".to_string(), |&l| lead_name(l, qv, &v.name)),
            );
        }
        let all: Vec<&Compared> = rows.iter().collect();
        let t = baseline_tally(&all, leads, qv, &v.name);
        let other_data = rows
            .iter()
            .filter(|r| !r.same_data() && !r.base.is_empty() && !r.qtopt.is_empty())
            .count();
        s += &format!(
            "\n{qv} ahead of {} on {} of the {} datasets where both have finished seeds on the same data",
            v.name, t.ahead.0, t.ahead.1
        );
        if other_data > 0 {
            s += &format!(
                " ({other_data} more not compared: their cells trained on different data, last column)"
            );
        }
        s += ".";
        if let Some(l) = leads.filter(|l| !l.is_empty()) {
            let names = l.keys().map(String::as_str).collect::<Vec<_>>().join(", ");
            let plural = if l.len() == 1 { "" } else { "s" };
            s += &format!(
                " The paper names the leader on {} dataset{plural} ({names})",
                l.len()
            );
            s += &if t.held.1 == 0 {
                "; none of them has every seed of both on the same data here.".to_string()
            } else {
                format!(
                    "; on the {} of them where both have every seed on the same data, it leads here on {}.",
                    t.held.1, t.held.0
                )
            };
        }
        if let Some(test) = &t.test {
            s += &format!(
                " Over the {} datasets compared on the same data, {test}.",
                t.ahead.1
            );
        }
        s += "\n";
        if let Some(kind) = paper.best_kind.get(&v.name) {
            let b: BTreeMap<String, Vec<f64>> = rows
                .iter()
                .map(|r| (r.dataset.clone(), r.base.clone()))
                .collect();
            s += &format!(
                "\n{}\n",
                best_kind(&v.name, kind, &b, sides.bplan.seeds.len()).0
            );
        }
        s += &crate::docgen::figure_links(root, &figures);
    }
    Ok(s)
}

/// The `findings:TABLE2:BASE=QTOPT+QTOPT...:...:BENCH` block's rows but the last (the
/// latency, which docgen adds from the `bench act` records): every finding of the paper, in
/// the paper and here, with the test behind it, from the same computations as the claims'
/// and baselines' blocks. `specs`: Table 2's records folder, then per baseline records folder
/// the QT-Opt records folders to compare it with (the first one that trained on a dataset's
/// data is compared there).
pub fn findings_rows(root: &Path, table2: &str, baselines: &[(&str, Vec<&str>)]) -> Result<String> {
    let paper = PaperFile::load(root)?;
    let rep = records_report(root, table2)?;
    let mut s = String::new();
    for c in CLAIMS {
        let (_, t) = claim_table(&paper, rep.as_ref(), c, table2)?;
        s += &format!(
            "| {} (Table 2, `{table2}`) | on {} of {} datasets | on {} of {} datasets with every seed | {} |\n",
            t.what,
            t.paper.0,
            t.paper.1,
            t.ours.0,
            t.ours.1,
            if t.test.is_empty() { "-" } else { &t.test }
        );
    }
    let qv = paper.variants.regular.as_str();
    for (base, qtopts) in baselines {
        let mut sides = Vec::new();
        for q in qtopts {
            if let Some(x) = Sides::load(root, base, q)? {
                sides.push(x);
            }
        }
        let Some(first) = sides.first() else {
            s += &format!("| the baselines of `{base}` | - | no cell has finished yet | - |\n");
            continue;
        };
        for v in &first.bplan.variants {
            let per: Vec<Vec<Compared>> = sides
                .iter()
                .map(|x| x.compare(&v.name, qv))
                .collect::<Result<_>>()?;
            // per dataset, the first QT-Opt folder that trained on the baseline's data
            let rows: Vec<&Compared> = per[0]
                .iter()
                .enumerate()
                .map(|(k, r0)| {
                    per.iter()
                        .map(|p| &p[k])
                        .find(|r| r.comparable())
                        .unwrap_or(r0)
                })
                .collect();
            let leads = paper.leads.get(&v.name);
            let t = baseline_tally(&rows, leads, qv, &v.name);
            let stated = leads.map_or((0, 0), |l| {
                (l.values().filter(|&&x| x == Lead::Qtopt).count(), l.len())
            });
            let folders = std::iter::once(format!("`{base}`"))
                .chain(sides.iter().map(|x| format!("`{}`", x.qtopt)))
                .collect::<Vec<_>>()
                .join(", ");
            s += &format!(
                "| {qv} ahead of {} ({folders}) | on {} of the {} datasets its text settles{} | on {} of {} datasets compared on the same data; the paper's leader on {} of the {} it names with every seed | {} |\n",
                v.name,
                stated.0,
                stated.1,
                if paper
                    .baselines
                    .get(&v.name)
                    .is_some_and(|c| c.contains("most"))
                {
                    " (\"most datasets\")"
                } else {
                    ""
                },
                t.ahead.0,
                t.ahead.1,
                t.held.0,
                t.held.1,
                t.test.as_deref().unwrap_or("-")
            );
            if let Some(kind) = paper.best_kind.get(&v.name) {
                let b: BTreeMap<String, Vec<f64>> = per[0]
                    .iter()
                    .map(|r| (r.dataset.clone(), r.base.clone()))
                    .collect();
                let (_, held, counted) = best_kind(&v.name, kind, &b, first.bplan.seeds.len());
                s += &format!(
                    "| {}'s AUGSRC highest on the {kind} data of each scene (`{}`) | yes (its text) | on {held} of {counted} scenes with every seed | one-sided exact permutation p per scene, in its section |\n",
                    v.name, first.base
                );
            }
        }
    }
    Ok(s)
}

/// The paper's Figure 8 or 9 picture for one dataset: baseline variant `bv`'s and QT-Opt
/// variant `qv`'s mean train-object curves over seeds, with std bands, QT-Opt's cut at the
/// baseline plan's length; drawn where `write`. Returns its path.
fn versus_figure(sides: &Sides, bv: &str, qv: &str, d: &str, write: bool) -> Result<PathBuf> {
    let n = sides.bplan.iterations;
    let bcs = train_curves(&sides.bdir, &sides.bplan, bv, d, n);
    let qcs = sides
        .qplan
        .as_ref()
        .map(|p| train_curves(&sides.qdir, p, qv, d, n))
        .unwrap_or_default();
    let series = vec![
        (format!("{bv} ({} seeds)", bcs.len()), mean_band(&bcs)),
        (
            format!("{qv} of {} ({} seeds)", sides.qtopt, qcs.len()),
            mean_band(&qcs),
        ),
    ];
    let png = sides
        .bdir
        .join(format!("{bv}_versus_{}_{qv}_{d}.png", sides.qtopt));
    if write {
        plot_dataset(&png, d, &series)?;
    }
    Ok(png)
}

/// Whether baseline `variant` trains best on the `kind` data of each scene (datasets are
/// named SCENE_KIND), as one sentence and (scenes where it does, scenes counted): per scene whose datasets all have every one of the `planned` seeds,
/// `kind`'s mean AUGSRC against the best of the scene's other datasets, with the one-sided
/// exact permutation p that `kind`'s runs score above that runner-up's.
fn best_kind(
    variant: &str,
    kind: &str,
    aug: &BTreeMap<String, Vec<f64>>,
    planned: usize,
) -> (String, usize, usize) {
    let mut scenes: BTreeMap<&str, Vec<(&str, &Vec<f64>)>> = BTreeMap::new();
    for (d, v) in aug {
        if let Some((scene, k)) = d.rsplit_once('_') {
            scenes.entry(scene).or_default().push((k, v));
        }
    }
    let (mut held, mut counted, mut parts) = (0, 0, Vec::new());
    for (scene, ds) in &scenes {
        let complete = ds.iter().all(|(_, v)| v.len() == planned && planned > 0);
        let Some((_, best)) = ds.iter().find(|(k, _)| *k == kind) else {
            continue;
        };
        let Some((rk, ru)) = ds
            .iter()
            .filter(|(k, _)| *k != kind)
            .max_by(|a, b| mean_std(a.1).0.total_cmp(&mean_std(b.1).0))
        else {
            continue;
        };
        if !complete {
            continue;
        }
        counted += 1;
        let (m, r) = (mean_std(best).0, mean_std(ru).0);
        held += (m > r) as usize;
        let (p, exact) = permutation_p(&[best.to_vec()], &[ru.to_vec()], 17);
        parts.push(format!(
            "{scene}: {m:.1} against {scene}_{rk}'s {r:.1}, p = {}",
            format_p(p, exact)
        ));
    }
    let mut s = format!("**{variant}'s AUGSRC highest on the {kind} data of each scene**: ");
    if counted == 0 {
        s += "no scene has every seed of each of its datasets yet.";
    } else {
        s += &format!(
            "here on {held} of {counted} scenes ({}; one-sided permutation p of the {kind} data above the scene's next best).",
            parts.join("; ")
        );
    }
    (s, held, counted)
}

/// Who leads on one dataset by mean AUGSRC, and the one-sided exact permutation p of that
/// lead (with 3 runs each the smallest is 1/20 = 0.05, fully separated runs).
#[derive(Debug, PartialEq)]
struct LeadHere {
    lead: Lead,
    p: f64,
    exact: bool,
}

/// [`LeadHere`] of QT-Opt's runs `q` against the baseline's `b` (a tie goes to the baseline:
/// QT-Opt leads only when its mean is higher).
fn lead_here(q: &[f64], b: &[f64]) -> LeadHere {
    let (q, b) = (vec![q.to_vec()], vec![b.to_vec()]);
    let lead = if mean_std(&q[0]).0 > mean_std(&b[0]).0 {
        Lead::Qtopt
    } else {
        Lead::Baseline
    };
    let (p, exact) = match lead {
        Lead::Qtopt => permutation_p(&q, &b, 17),
        Lead::Baseline => permutation_p(&b, &q, 17),
    };
    LeadHere { lead, p, exact }
}

fn lead_name(l: Lead, qtopt: &str, baseline: &str) -> String {
    match l {
        Lead::Qtopt => qtopt.to_string(),
        Lead::Baseline => baseline.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fully separated runs, 3 each: the leader's exact p is 1/20; overlapping runs give a
    /// larger p; a tie goes to the baseline.
    #[test]
    fn the_lead_on_a_dataset_comes_with_its_exact_permutation_p() {
        let h = lead_here(&[60.0, 61.0, 62.0], &[10.0, 11.0, 12.0]);
        assert_eq!(
            h,
            LeadHere {
                lead: Lead::Qtopt,
                p: 0.05,
                exact: true
            }
        );
        let h = lead_here(&[10.0, 30.0, 50.0], &[20.0, 40.0, 60.0]);
        assert_eq!(h.lead, Lead::Baseline);
        // baseline sums above QT-Opt's in 7 of the 20 relabellings (its own, 120, included)
        assert!(h.exact && (h.p - 0.35).abs() < 1e-12, "{h:?}");
        assert_eq!(lead_here(&[5.0], &[5.0]).lead, Lead::Baseline);
    }

    /// Per scene with every seed: the kind's mean against the next best dataset's, with its
    /// exact p (16 of the 20 relabellings of multi reach its sum, 90); a scene with a seed
    /// missing is not counted.
    #[test]
    fn the_best_kind_line_compares_each_scene_with_its_next_best_dataset() {
        let aug: BTreeMap<String, Vec<f64>> = [
            ("single_replay", vec![50.0, 51.0, 52.0]),
            ("single_random", vec![10.0, 20.0, 30.0]),
            ("single_drqv2", vec![0.0, 1.0, 2.0]),
            ("multi_replay", vec![10.0, 30.0, 50.0]),
            ("multi_random", vec![20.0, 40.0, 60.0]),
            ("multi_drqv2", vec![0.0, 0.0, 0.0]),
        ]
        .into_iter()
        .map(|(d, v)| (d.to_string(), v))
        .collect();
        let (s, held, counted) = best_kind("drq", "replay", &aug, 3);
        assert_eq!((held, counted), (1, 2));
        assert_eq!(
            s,
            "**drq's AUGSRC highest on the replay data of each scene**: here on 1 of 2 scenes \
             (multi: 30.0 against multi_random's 40.0, p = 0.800; single: 51.0 against \
             single_random's 20.0, p = 0.050; one-sided permutation p of the replay data above \
             the scene's next best)."
        );
        let mut short = aug.clone();
        short.get_mut("multi_drqv2").unwrap().pop();
        let s = best_kind("drq", "replay", &short, 3).0;
        assert!(s.contains("here on 1 of 1 scenes (single: "), "{s}");
        assert!(
            best_kind("drq", "replay", &short, 4)
                .0
                .contains("no scene has every seed")
        );
    }

    /// The shipped assets name a leader only where the paper's text settles one.
    #[test]
    fn the_shipped_paper_file_states_the_leads_of_figures_8_and_9() {
        let p = PaperFile::load(Path::new(env!("CARGO_MANIFEST_DIR"))).unwrap();
        let dt = &p.leads["dt"];
        assert_eq!(dt["multi_replay"], Lead::Baseline);
        assert_eq!(dt["single_replay"], Lead::Qtopt);
        assert_eq!(dt.len(), 4);
        let drq = &p.leads["drqv2_offline"];
        assert!(drq.values().all(|&l| l == Lead::Qtopt) && !drq.contains_key("single_replay"));
        for v in p.leads.keys().chain(p.best_kind.keys()) {
            assert!(p.baselines.contains_key(v), "{v}");
        }
        assert_eq!(p.best_kind["drqv2_offline"], "replay");
    }
}
