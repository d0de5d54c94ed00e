//! `grasplab docs generate [--check]`: the figures of the documentation come from the records
//! under `results/`, never from typing. A generated block in a markdown file is
//!
//! ```text
//! <!-- generated:NAME -->
//! ...written by docs generate...
//! <!-- /generated:NAME -->
//! ```
//!
//! and NAME says where its content comes from:
//! - `policy-table`: the behaviour policies' success table, from
//!   `results/policy-table/objects-{train,test}-{close-on-palm,no-palm-switch}.json`
//!   (`grasplab policy-table --json` records);
//! - `experiment:FOLDER`: the report tables of the records folder `results/FOLDER`
//!   (`experiment run --records results/FOLDER`), as `experiment report` computes them; the
//!   curves are written beside the records (`results/FOLDER/curves_<dataset>.png`);
//! - `paper:table2:FOLDER`, `paper:claim:CLAIM:FOLDER`,
//!   `paper:baselines:BASE:QTOPT:VARIANT` and `paper:headline:FOLDER`: the paper's figures
//!   (`assets/paper.toml`) beside the records' ([`crate::experiment::table2_block`],
//!   [`crate::experiment::claim_block`], [`crate::experiment::baselines_block`],
//!   [`crate::experiment::headline_block`]); a baselines block also draws, per dataset both
//!   trained on the same data, the paper's Figure 8 or 9 picture of the two learners'
//!   curves (`results/BASE/<variant>_versus_QTOPT_VARIANT_<dataset>.png`);
//!
//! `--check` writes nothing and fails, naming each block, where a block differs from what
//! the records give (CI runs it: a number typed into a block, or a record changed without
//! regenerating, fails the build).

use crate::error::{Error, Result};
use crate::io::write_atomic;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Markdown files that may hold generated blocks, relative to the repository root.
pub const DOC_FILES: [&str; 5] = [
    "README.md",
    "docs/results.md",
    "docs/sim-model.md",
    "docs/performance.md",
    "docs/learner.md",
];

#[derive(Clone, Debug, Serialize)]
pub struct BlockState {
    pub file: PathBuf,
    pub block: String,
    /// The block's text differs from what the records give (rewritten unless --check).
    pub changed: bool,
}

/// What `docs generate` did.
#[derive(Clone, Debug, Serialize)]
pub struct DocsReport {
    pub command: &'static str,
    pub check: bool,
    pub blocks: Vec<BlockState>,
}

impl std::fmt::Display for DocsReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for b in &self.blocks {
            let state = match (b.changed, self.check) {
                (false, _) => "up to date",
                (true, true) => "DIFFERS",
                (true, false) => "regenerated",
            };
            writeln!(f, "{}: {} {state}", b.file.display(), b.block)?;
        }
        write!(f, "{} generated blocks", self.blocks.len())
    }
}

const OPEN: &str = "<!-- generated:";
const CLOSE: &str = "<!-- /generated:";

/// Every generated block of `root`'s docs, regenerated (or, with `check`, compared).
pub fn generate(root: &Path, check: bool) -> Result<DocsReport> {
    // `.` (the CLI's default) as the empty path, so that the reports written beside the
    // records name `results/...` as `experiment run --commit-records` writes them, not
    // `./results/...`
    let root = if root == Path::new(".") {
        Path::new("")
    } else {
        root
    };
    let mut blocks = Vec::new();
    let mut differ = Vec::new();
    // written once every file's blocks are made: a block that fails (an unknown name, a
    // record that does not parse) leaves every doc as it was, not some of them regenerated
    let mut writes = Vec::new();
    for rel in DOC_FILES {
        let path = root.join(rel);
        let Ok(text) = std::fs::read_to_string(&path) else {
            continue;
        };
        let mut out = String::with_capacity(text.len());
        let mut rest = text.as_str();
        while let Some(i) = rest.find(OPEN) {
            let after = &rest[i + OPEN.len()..];
            let end_name = after
                .find(" -->")
                .ok_or_else(|| Error::Other(format!("{rel}: an unclosed `{OPEN}` marker")))?;
            let name = after[..end_name].to_string();
            let close = format!("{CLOSE}{name} -->");
            let body_start = i + OPEN.len() + end_name + " -->".len();
            let j = rest[body_start..]
                .find(&close)
                .ok_or_else(|| Error::Other(format!("{rel}: block `{name}` has no `{close}`")))?
                + body_start;
            let old = &rest[body_start..j];
            let new = format!("\n{}", content(root, &name, check)?);
            out.push_str(&rest[..body_start]);
            out.push_str(&new);
            out.push_str(&close);
            let changed = old != new;
            if changed {
                differ.push(format!("{rel}: {name}"));
            }
            blocks.push(BlockState {
                file: PathBuf::from(rel),
                block: name,
                changed,
            });
            rest = &rest[j + close.len()..];
        }
        out.push_str(rest);
        if !check && out != text {
            writes.push((path, out));
        }
    }
    for (path, out) in writes {
        write_atomic(&path, out.as_bytes())?;
    }
    if check && !differ.is_empty() {
        return Err(Error::Other(format!(
            "generated blocks differ from what results/ gives: {} (run `grasplab docs generate` and commit)",
            differ.join("; ")
        )));
    }
    Ok(DocsReport {
        command: "docs generate",
        check,
        blocks,
    })
}

/// The text of block `name` (ending in a newline).
fn content(root: &Path, name: &str, check: bool) -> Result<String> {
    if name == "policy-table" {
        return policy_table(&root.join("results/policy-table"));
    }
    if let Some(folder) = name.strip_prefix("experiment:") {
        let dir = root.join("results").join(folder);
        if !dir.join("plan.json").exists() {
            return Ok(format!(
                "No cell of `results/{folder}` has finished yet (its records appear as \
                 `experiment run --records results/{folder}` finishes cells).\n"
            ));
        }
        let rep = crate::experiment::report_with(&dir, None, None, !check)?;
        return Ok(rep.markdown() + &figure_links(root, &rep.figures));
    }
    if let Some(folder) = name.strip_prefix("paper:table2:") {
        return crate::experiment::table2_block(root, folder);
    }
    if let Some(spec) = name.strip_prefix("paper:claim:") {
        return crate::experiment::claim_block(root, spec);
    }
    if let Some(spec) = name.strip_prefix("paper:baselines:") {
        return crate::experiment::baselines_block(root, spec, !check);
    }
    if let Some(spec) = name.strip_prefix("findings:") {
        return findings_block(root, spec);
    }
    if let Some(folder) = name.strip_prefix("paper:headline:") {
        return crate::experiment::headline_block(root, folder);
    }
    if let Some(folder) = name.strip_prefix("steps:") {
        return steps_table(&root.join("results").join(folder));
    }
    if let Some(folder) = name.strip_prefix("quickstart:") {
        return quickstart_lines(&root.join("results").join(folder));
    }
    if let Some(folder) = name.strip_prefix("latency:") {
        return latency_table(root, &root.join("results").join(folder));
    }
    if let Some(folder) = name.strip_prefix("checks:") {
        return checks_table(&root.join("results").join(folder));
    }
    if let Some(folder) = name.strip_prefix("datasets:") {
        return datasets_table(&root.join("results").join(folder));
    }
    if let Some(folder) = name.strip_prefix("heatmaps:") {
        return heatmaps_block(root, &root.join("results").join(folder));
    }
    if let Some(folder) = name.strip_prefix("regenerated:") {
        return regenerated_table(&root.join("results").join(folder));
    }
    if let Some(folder) = name.strip_prefix("collections:") {
        return collections_block(&root.join("results").join(folder));
    }
    if let Some(folder) = name.strip_prefix("search-quality:") {
        return search_quality_table(&root.join("results").join(folder));
    }
    if let Some(folders) = name.strip_prefix("cell-costs:") {
        return cell_costs_table(root, folders);
    }
    Err(Error::Other(format!(
        "unknown generated block `{name}` (known: policy-table, experiment:FOLDER, datasets:FOLDER, collections:FOLDER, checks:FOLDER, regenerated:FOLDER, heatmaps:FOLDER, search-quality:FOLDER, cell-costs:FOLDER,FOLDER..., latency:FOLDER, quickstart:FOLDER, steps:FOLDER, paper:table2:FOLDER, paper:claim:CLAIM:FOLDER, paper:baselines:BASE:QTOPT:VARIANT, paper:headline:FOLDER, findings:TABLE2:BASE=QTOPT+QTOPT...:BENCH)"
    )))
}

/// The datasets of a folder of `dataset stats --record` records, one row each (the paper's
/// Table 1 columns and the success rate), by name.
fn datasets_table(dir: &Path) -> Result<String> {
    let files = json_files(dir, "", false)?;
    let mut s = String::from(
        "| dataset | scene | policy | trajectories | transitions | mean steps | success | 95% CI (%) | ended by t_max | manifest CRC-32 |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for f in files {
        let r = read(&f)?;
        let st = &r["stats"];
        let pct = |v: &serde_json::Value| 100.0 * v.as_f64().unwrap_or(f64::NAN);
        let n = st["trajectories"].as_f64().unwrap_or(f64::NAN);
        s += &format!(
            "| {} | {} | {} | {} | {} | {:.2} | {:.1}% | [{:.1}, {:.1}] | {:.1}% | `{}` |\n",
            r["dataset"].as_str().unwrap_or("?"),
            st["scene"].as_str().unwrap_or("?"),
            st["policy"].as_str().unwrap_or("?"),
            st["trajectories"],
            st["transitions"],
            st["average_trajectory_steps"].as_f64().unwrap_or(f64::NAN),
            pct(&st["success_rate"]),
            pct(&st["success_ci95"][0]),
            pct(&st["success_ci95"][1]),
            100.0 * st["truncated"].as_f64().unwrap_or(f64::NAN) / n,
            r["manifest_crc32"].as_str().unwrap_or("?"),
        );
    }
    Ok(s)
}

/// A record's `machine` as [`crate::experiment::Machine::cpu_label`] writes it (model name
/// and kind), for the records read as plain JSON.
fn cpu_of(m: &serde_json::Value) -> String {
    serde_json::from_value::<crate::experiment::Machine>(m.clone()).map_or_else(
        |_| m["cpu"].as_str().unwrap_or("?").to_string(),
        |m| m.cpu_label(),
    )
}

/// The `bench train --record` records of a folder (`train-*.json`), one row each: the QT-Opt
/// step by phase and the PyTorch peer's step of the same shapes in the same sitting.
fn steps_table(dir: &Path) -> Result<String> {
    let files = json_files(dir, "train-", true)?;
    let mut s = String::from(
        "| machine | device | image, batch | grasplab ms/step (median) | searches / forward / backward ms | PyTorch ms/step (median) | grasplab / PyTorch | commit |\n|---|---|---|---|---|---|---|---|\n",
    );
    for f in files {
        let r = read(&f)?;
        let m = &r["machine"];
        let main = &r["main"];
        let ph = &main["phases"];
        let x = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
        let peer = &r["peer"]["result"];
        s += &format!(
            "| {}, {} threads | {} | {} x {}, {} | {:.1} ({:.1}) | {:.1} / {:.1} / {:.1} | {} | {} | `{}` |\n",
            cpu_of(m),
            m["threads"],
            r["device"].as_str().unwrap_or("?"),
            r["resolution"],
            r["resolution"],
            r["batch"],
            x(&main["ms_per_step"]),
            x(&main["median_ms_per_step"]),
            x(&ph["target_search_ms"]) + x(&ph["cql_search_ms"]),
            x(&ph["forward_ms"]),
            x(&ph["backward_ms"]),
            if peer.is_object() {
                format!(
                    "{:.1} ({:.1}), torch {}",
                    x(&peer["mean_ms"]),
                    x(&peer["median_ms"]),
                    peer["torch"].as_str().unwrap_or("?")
                )
            } else {
                format!("not run ({})", r["peer"]["note"].as_str().unwrap_or("-"))
            },
            r["ratio_to_peer"]
                .as_f64()
                .map_or("-".into(), |v| format!("{v:.2}")),
            r["commit"]
                .as_str()
                .unwrap_or("?")
                .chars()
                .take(10)
                .collect::<String>(),
        );
    }
    Ok(s)
}

/// One line per `quickstart --record` record of a folder (`quickstart-*.json`): its wall
/// time and machine, and the trained policy's success against its data's.
fn quickstart_lines(dir: &Path) -> Result<String> {
    let files = json_files(dir, "quickstart-", false)?;
    let mut s = String::new();
    for f in files {
        let r = read(&f)?;
        let pct = |v: &serde_json::Value| {
            v.as_f64()
                .map_or("-".into(), |x| format!("{:.0}%", 100.0 * x))
        };
        let m = &r["machine"];
        s += &format!(
            "- {:.0} s on {}, {} threads, {}, commit `{}`: the trained policy reached {} on train \
             objects ({} on held-out test objects) from data that succeed {:.1}% of the time \
             ({} trajectories, {} iterations, seed {}).\n",
            r["seconds"].as_f64().unwrap_or(f64::NAN),
            cpu_of(m),
            m["threads"],
            m["device"].as_str().unwrap_or("?"),
            r["commit"]
                .as_str()
                .unwrap_or("?")
                .chars()
                .take(10)
                .collect::<String>(),
            pct(&r["trained_gsr_train_objects"]),
            pct(&r["trained_gsr_test_objects"]),
            100.0 * r["data_success_rate"].as_f64().unwrap_or(f64::NAN),
            r["trajectories"],
            r["iterations"],
            r["seed"],
        );
    }
    Ok(s)
}

/// The paper's latency per action beside every `bench act --record` record of a folder
/// (`act-*.json`): CEM and PSO at the training budget, one env and amortised over a batch,
/// and the shipped acting search.
fn latency_table(root: &Path, dir: &Path) -> Result<String> {
    let paper = crate::experiment::PaperFile::load(root)?;
    let mut s = String::from(
        "| where | resolution | CEM, 1 env | PSO, 1 env | CEM, amortised | PSO, amortised | acting search, amortised |\n|---|---|---|---|---|---|---|\n",
    );
    s += &format!(
        "| the paper (its machine; budget not stated) | - | {:.2} ms | {:.2} ms | - | - | - |\n",
        paper.latency.cem_ms_per_action, paper.latency.pso_ms_per_action
    );
    let files = json_files(dir, "act-", true)?;
    // per machine: (CEM, PSO) for one env at the training budget, and the acting search's
    // (1 env, amortised, budget, envs), for the sentence under the table
    let mut one_env: Vec<(f64, f64)> = Vec::new();
    let mut acting: Vec<(f64, f64, u64, u64)> = Vec::new();
    for f in files {
        let r = read(&f)?;
        let ms = |v: &serde_json::Value| v.as_f64().map_or("-".into(), |x| format!("{x:.2} ms"));
        let row = |k: &str| maximizer_row(&r, k);
        let (c, p, a) = (row("cem"), row("pso"), &r["acting"]);
        one_env.extend(one_env_ms(&c, &p));
        if let (Some(x), Some(y), Some(b), Some(n)) = (
            a["latency_ms_1_env"].as_f64(),
            a["amortised_ms_per_action"].as_f64(),
            a["budget"].as_u64(),
            a["envs"].as_u64(),
        ) {
            acting.push((x, y, b, n));
        }
        let m = &r["machine"];
        s += &format!(
            "| {}, {} threads, {}, commit `{}` | {} | {} | {} | {} ({} envs, {} candidates) | {} | {} ({} candidates{}) |\n",
            cpu_of(m),
            m["threads"],
            r["device"].as_str().unwrap_or("?"),
            r["commit"]
                .as_str()
                .unwrap_or("?")
                .chars()
                .take(10)
                .collect::<String>(),
            r["resolution"],
            ms(&c["latency_ms_1_env"]),
            ms(&p["latency_ms_1_env"]),
            ms(&c["amortised_ms_per_action"]),
            c["envs"],
            c["budget"],
            ms(&p["amortised_ms_per_action"]),
            ms(&a["amortised_ms_per_action"]),
            a["budget"],
            if a["mirror_average"] == true {
                ", x4 mirrors"
            } else {
                ""
            },
        );
    }
    s += &latency_sentence(
        (
            paper.latency.cem_ms_per_action,
            paper.latency.pso_ms_per_action,
        ),
        &one_env,
        &acting,
    );
    Ok(s)
}

/// Markdown image links, one paragraph each, to pictures under `root`, from a doc in `docs/`
/// (each named by its file stem).
pub(crate) fn figure_links(root: &Path, figures: &[PathBuf]) -> String {
    let mut s = String::new();
    for f in figures {
        let rel = f.strip_prefix(root).unwrap_or(f);
        let name = f
            .file_stem()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        s += &format!("\n![{name}]({})\n", Path::new("..").join(rel).display());
    }
    s
}

/// The row of maximiser `k` (`cem`, `pso`) of a `bench act` record (null where absent).
fn maximizer_row(r: &serde_json::Value, k: &str) -> serde_json::Value {
    r["rows"]
        .as_array()
        .and_then(|a| a.iter().find(|x| x["maximizer"] == k))
        .cloned()
        .unwrap_or_default()
}

/// A `bench act` record's (CEM, PSO) latency for one env at the training budget, from its
/// two maximisers' rows.
fn one_env_ms(cem: &serde_json::Value, pso: &serde_json::Value) -> Option<(f64, f64)> {
    Some((
        cem["latency_ms_1_env"].as_f64()?,
        pso["latency_ms_1_env"].as_f64()?,
    ))
}

/// The `findings:TABLE2:BASE=QTOPT+QTOPT...:BENCH` block: one row per finding of the paper,
/// whether it holds here, and the test behind it ([`crate::experiment::findings_rows`]), then
/// the latency from the `bench act` records of `results/BENCH`.
fn findings_block(root: &Path, spec: &str) -> Result<String> {
    let parts: Vec<&str> = spec.split(':').collect();
    let [table2, ref middle @ .., bench] = parts[..] else {
        return Err(Error::Other(format!(
            "generated block `findings:{spec}`: expected TABLE2:BASE=QTOPT+QTOPT...:BENCH"
        )));
    };
    let mut baselines = Vec::new();
    for b in middle {
        let Some((base, q)) = b.split_once('=') else {
            return Err(Error::Other(format!(
                "generated block `findings:{spec}`: `{b}` is not BASE=QTOPT+QTOPT..."
            )));
        };
        baselines.push((base, q.split('+').collect::<Vec<_>>()));
    }
    let paper = crate::experiment::PaperFile::load(root)?;
    let mut s = String::from(
        "| the paper's finding (the records) | in the paper | here | the test behind it |\n|---|---|---|---|\n",
    );
    s += &crate::experiment::findings_rows(root, table2, &baselines)?;
    let mut one_env = Vec::new();
    for f in json_files(&root.join("results").join(bench), "act-", true)? {
        let r = read(&f)?;
        let row = |k: &str| maximizer_row(&r, k);
        one_env.extend(one_env_ms(&row("cem"), &row("pso")));
    }
    let (pc, pp) = (
        paper.latency.cem_ms_per_action,
        paper.latency.pso_ms_per_action,
    );
    let here = if one_env.is_empty() {
        "no `bench act` record yet".to_string()
    } else {
        let max = |f: fn(&(f64, f64)) -> f64| one_env.iter().map(f).fold(f64::MIN, f64::max);
        let (mc, mp) = (max(|v| v.0), max(|v| v.1));
        format!(
            "{}: at most {mc:.2} and {mp:.2} ms on {} machine(s)",
            if mc < pc && mp < pp { "yes" } else { "no" },
            one_env.len()
        )
    };
    s += &format!(
        "| Both searches real-time (the latency, `{bench}`) | CEM {pc:.2} ms, PSO {pp:.2} ms an action | {here} | measured: one env at the training budget (`bench act`) |\n"
    );
    Ok(s)
}

/// What the latency table shows, in one sentence: the largest one-env latencies of the
/// training-budget searches over the machines measured against the paper's, PSO / CEM here
/// and there, and the acting search's cost.
fn latency_sentence(
    (pc, pp): (f64, f64),
    one_env: &[(f64, f64)],
    acting: &[(f64, f64, u64, u64)],
) -> String {
    if one_env.is_empty() {
        return "\nNo `bench act` record yet, so nothing is compared.\n".into();
    }
    let max = |f: &dyn Fn(&(f64, f64)) -> f64| one_env.iter().map(f).fold(f64::MIN, f64::max);
    let (mc, mp) = (max(&|v| v.0), max(&|v| v.1));
    let ratios: Vec<f64> = one_env.iter().map(|(c, p)| p / c).collect();
    let (rlo, rhi) = (
        ratios.iter().copied().fold(f64::MAX, f64::min),
        ratios.iter().copied().fold(f64::MIN, f64::max),
    );
    let holds = if mc < pc && mp < pp { "yes" } else { "no" };
    let mut s = format!(
        "\n**Both searches within the paper's real-time figures** (holds here: {holds}): for one env at \
         the training budget, CEM takes at most {mc:.2} ms and PSO at most {mp:.2} ms an action \
         on the {} machine(s) measured, against the paper's {pc:.2} and {pp:.2} ms; PSO takes \
         {} CEM's time here (the paper: {:.2}x).",
        one_env.len(),
        if (rhi - rlo).abs() < 0.005 {
            format!("{rlo:.2}x")
        } else {
            format!("{rlo:.2}-{rhi:.2}x")
        },
        pp / pc
    );
    if let Some(&(one, amort, budget, envs)) = acting.iter().max_by(|a, b| a.0.total_cmp(&b.0)) {
        s += &format!(
            " The acting search the grid evaluates with ({budget} candidates) costs more: on \
             the slowest machine {one:.2} ms an action for one env, {amort:.2} ms amortised \
             over {envs} envs."
        );
    }
    s + "\n"
}

/// The check records of a folder (`{check, protocol, machine, runs: {NAME: {commit, summary}}}`),
/// one row per run: what was checked, and each run's AUGSRC and final GSR on train and test
/// objects.
fn checks_table(dir: &Path) -> Result<String> {
    let files = json_files(dir, "", false)?;
    let mut s = String::new();
    for f in files {
        let r = read(&f)?;
        let name = f.file_name().map(|n| n.to_string_lossy().to_string());
        s += &format!(
            "**{}** (`results/checks/{}`): {}. Protocol: {}. Machine: {}.\n\n\
             | run | commit | train AUGSRC | train final GSR | test AUGSRC | test final GSR |\n\
             |---|---|---|---|---|---|\n",
            name.as_deref().unwrap_or("?").trim_end_matches(".json"),
            name.as_deref().unwrap_or("?"),
            r["check"].as_str().unwrap_or("?"),
            r["protocol"].as_str().unwrap_or("?"),
            r["machine"].as_str().unwrap_or("?"),
        );
        let empty = serde_json::Map::new();
        for (run, v) in r["runs"].as_object().unwrap_or(&empty) {
            let sm = &v["summary"];
            let f1 = |x: &serde_json::Value| x.as_f64().map_or("-".into(), |x| format!("{x:.1}"));
            let f2 = |x: &serde_json::Value| x.as_f64().map_or("-".into(), |x| format!("{x:.2}"));
            s += &format!(
                "| {run} | `{}` | {} | {} | {} | {} |\n",
                v["commit"]
                    .as_str()
                    .unwrap_or("?")
                    .chars()
                    .take(10)
                    .collect::<String>(),
                f1(&sm["train"]["augsrc"]),
                f2(&sm["train"]["final_gsr"]),
                f1(&sm["test"]["augsrc"]),
                f2(&sm["test"]["final_gsr"]),
            );
        }
        s += "\n";
    }
    Ok(s)
}

/// The `heatmap --record` records of a folder, each with its picture.
fn heatmaps_block(root: &Path, dir: &Path) -> Result<String> {
    use crate::commands::HeatmapReport;
    let mut s = String::new();
    for f in json_files(dir, "", false)? {
        let r: HeatmapReport = crate::learner::run::read_json(&f)?;
        let name = f
            .file_stem()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let png = r.out.strip_prefix(root).unwrap_or(&r.out);
        if !root.join(png).exists() {
            return Err(Error::Other(format!(
                "{}: its picture {} is missing",
                f.display(),
                png.display()
            )));
        }
        let steps: Vec<String> = r.steps.iter().map(|k| (k + 1).to_string()).collect();
        let at: Vec<String> =
            r.dz.iter()
                .zip(&r.dphi)
                .map(|(z, p)| format!("({z:.2}, {p:.2})"))
                .collect();
        s += &format!(
            "**{name}**: `{}` (iteration {}) on trajectory {} of `{}` (manifest `{}`), steps {}; \
             Q over (dx, dy) at (dz, dphi) {} {}, from {:.3} to {:.3}; commit `{}`.\n\n\
             ![{name}]({})\n\n",
            r.checkpoint.display(),
            r.iteration,
            r.trajectory,
            r.dataset.display(),
            r.dataset_manifest_crc32,
            steps.join(", "),
            at.join(", "),
            if r.greedy.is_some() {
                "(each step's greedy action)"
            } else {
                "(fixed)"
            },
            r.q_min,
            r.q_max,
            r.commit.chars().take(10).collect::<String>(),
            Path::new("..").join(png).display(),
        );
    }
    if s.is_empty() {
        s = format!("No record in `{}` yet.\n", dir.display());
    }
    Ok(s)
}

/// A collection record (`scripts/grid/paper-grid.sh setup --learned`): the learned-policy
/// datasets one machine made, against the records of the collection of its CPU kind.
#[derive(Deserialize)]
struct CollectionRecord {
    collection: String,
    commit: String,
    machine: CollectionMachine,
    online_runs: BTreeMap<String, OnlineRun>,
    datasets: BTreeMap<String, CollectedDataset>,
}

#[derive(Deserialize)]
struct CollectionMachine {
    cpu: String,
    cpu_family: u32,
    cpu_model: u32,
    cpu_kind: String,
    threads: usize,
}

#[derive(Deserialize)]
struct OnlineRun {
    config_crc32: String,
    summary: crate::learner::harness::TrainSummary,
}

#[derive(Deserialize)]
struct CollectedDataset {
    /// None: not made (no manifest).
    manifest_crc32: Option<String>,
    /// The collection's record of it; None: the collection has none.
    recorded: Option<String>,
}

impl CollectedDataset {
    /// Made here, with the CRC-32 the collection's record names.
    fn same(&self) -> bool {
        self.manifest_crc32.is_some() && self.manifest_crc32 == self.recorded
    }
}

/// The collection records of a folder: per machine, its online runs, and each dataset's
/// manifest CRC-32 against the collection's record, with a sentence of how many are equal.
fn collections_block(dir: &Path) -> Result<String> {
    let mut s = String::new();
    for f in json_files(dir, "", false)? {
        let r: CollectionRecord = crate::learner::run::read_json(&f)?;
        let m = &r.machine;
        let equal = r.datasets.values().filter(|d| d.same()).count();
        s += &format!(
            "**{}** (`results/{}/{}`): `setup --learned` on {} ({}; CPU family {}, model {}), {} threads, binary of `{}`. \
             {equal} of its {} learned-policy datasets have the manifest CRC-32s of `{}`'s records{}.\n\n\
             | online run | config CRC-32 | iterations | train final GSR | test final GSR | ms / iteration |\n\
             |---|---|---|---|---|---|\n",
            f.file_stem()
                .map_or(String::new(), |n| n.to_string_lossy().to_string()),
            dir.file_name()
                .map_or(String::new(), |n| n.to_string_lossy().to_string()),
            f.file_name()
                .map_or(String::new(), |n| n.to_string_lossy().to_string()),
            m.cpu,
            m.cpu_kind,
            m.cpu_family,
            m.cpu_model,
            m.threads,
            r.commit.chars().take(10).collect::<String>(),
            r.datasets.len(),
            r.collection,
            if equal == r.datasets.len() {
                ": the collection made again, bit for bit"
            } else {
                ""
            },
        );
        let g = |x: Option<f64>| x.map_or("-".into(), |x| format!("{x:.2}"));
        for (name, run) in &r.online_runs {
            s += &format!(
                "| {name} | `{}` | {} | {} | {} | {:.1} |\n",
                run.config_crc32,
                run.summary.iterations,
                g(run.summary.train.final_gsr),
                g(run.summary.test.final_gsr),
                run.summary.ms_per_iteration,
            );
        }
        s += "\n| dataset | manifest CRC-32 made here | the collection's record | same |\n|---|---|---|---|\n";
        let c = |x: &Option<String>| x.as_ref().map_or("-".into(), |x| format!("`{x}`"));
        for (name, d) in &r.datasets {
            s += &format!(
                "| {name} | {} | {} | {} |\n",
                c(&d.manifest_crc32),
                c(&d.recorded),
                if d.same() { "yes" } else { "no" }
            );
        }
        s += "\n";
    }
    if s.is_empty() {
        s = format!("No collection record in `{}` yet.\n", dir.display());
    }
    Ok(s)
}

/// The `experiment compare-records` records of a folder: each regenerated cell against
/// its committed record.
fn regenerated_table(dir: &Path) -> Result<String> {
    use crate::experiment::RecordsComparison;
    let mut s = String::new();
    for f in json_files(dir, "", false)? {
        let r: RecordsComparison = crate::learner::run::read_json(&f)?;
        let name = f.file_name().map(|n| n.to_string_lossy().to_string());
        s += &format!(
            "**{}** (`{}`): {} of {} cells identical to their records in `{}`.\n\n\
             | cell | evaluation points equal | training-log rows equal | summary | plan, config, data | run again (commit, CPU) | record (commit, CPU) |\n\
             |---|---|---|---|---|---|---|\n",
            name.as_deref().unwrap_or("?").trim_end_matches(".json"),
            f.strip_prefix(dir.parent().and_then(Path::parent).unwrap_or(dir))
                .unwrap_or(&f)
                .display(),
            r.identical,
            r.compared,
            r.old.display(),
        );
        let same = |b: bool| if b { "equal" } else { "**differs**" };
        for c in &r.cells {
            if c.missing {
                s += &format!("| {} | no record | - | - | - | - | - |\n", c.cell);
                continue;
            }
            s += &format!(
                "| {} | {} of {} | {} of {} | {} | {} | `{}`, {} | `{}`, {} |\n",
                c.cell,
                c.eval_points_equal,
                c.eval_points,
                c.train_rows_equal,
                c.train_rows,
                same(c.summary_equal),
                same(c.provenance_equal),
                c.new_commit.chars().take(10).collect::<String>(),
                c.new_cpu,
                c.old_commit.chars().take(10).collect::<String>(),
                c.old_cpu,
            );
        }
        for c in r
            .cells
            .iter()
            .filter_map(|c| c.first_difference.as_ref().map(|d| (c, d)))
        {
            s += &format!("\n{}: the first difference is {}.\n", c.0.cell, c.1);
        }
        s += "\n";
    }
    if s.is_empty() {
        s = format!("No record in `{}` yet.\n", dir.display());
    }
    Ok(s)
}

/// The `search-quality` records of a folder ([`crate::learner::search_quality`]): how
/// close each maximiser's pick comes to the best Q found, per network and search, then PSO's
/// picks against CEM's state by state.
fn search_quality_table(dir: &Path) -> Result<String> {
    use crate::learner::search_quality::{NEAR, SearchQuality};
    let mut recs = Vec::new();
    for f in json_files(dir, "", false)? {
        let r: SearchQuality = crate::learner::run::read_json(&f)?;
        let stem = f.file_stem().map(|s| s.to_string_lossy().to_string());
        recs.push((stem.unwrap_or_default(), r));
    }
    let Some((_, first)) = recs.first() else {
        return Ok(format!("No record in `{}` yet.\n", dir.display()));
    };
    let mut s = format!(
        "{} transitions sampled from each network's training data (seed {}); the reference: \
         CEM and PSO at {} evaluations per state each, no dz prior; acting success over {} \
         train-object episodes per maximiser. Q as probabilities, sigmoid(logit), the mirror \
         average's mean logit where the policy acts with it. Machines: {}; commits {}.\n\n\
         | network | search | maximiser | candidates | dz prior | mean Q of the pick | gap to the best found | within {NEAR} of it | acting GSR [95% CI] |\n\
         |---|---|---|---|---|---|---|---|---|\n",
        first.states,
        first.seed,
        first.versus.first().map_or(0, |v| v.reference_evaluations),
        first
            .rows
            .iter()
            .find_map(|r| r.gsr.as_ref().map(|g| g.episodes))
            .unwrap_or(0),
        distinct(recs.iter().map(|(_, r)| format!(
            "{}, {} thread(s)",
            r.machine.cpu_label(),
            r.machine.worker_threads.unwrap_or(r.machine.threads)
        ))),
        distinct(
            recs.iter()
                .map(|(_, r)| format!("`{}`", r.commit.chars().take(10).collect::<String>()))
        ),
    );
    for (name, r) in &recs {
        for row in &r.rows {
            s += &format!(
                "| {name} | {} | {:?} | {} x {} | {} | {:.3} | {:.4} | {:.0}% | {} |\n",
                row.search,
                row.maximizer,
                row.population,
                row.iterations,
                row.dz_prior,
                row.mean_q,
                row.mean_gap,
                100.0 * row.near_best,
                row.gsr.as_ref().map_or("-".into(), |g| format!(
                    "{:.3} [{:.3}, {:.3}]",
                    g.gsr, g.ci95.0, g.ci95.1
                )),
            );
        }
    }
    s += "\n| network | search | PSO's pick above CEM's | below | mean Q, PSO - CEM | picks apart (action box [-1, 1]^4) | best found, mean Q |\n|---|---|---|---|---|---|---|\n";
    for (name, r) in &recs {
        for v in &r.versus {
            s += &format!(
                "| {name} | {} | {:.0}% | {:.0}% | {:+.4} | {:.3} | {:.3} |\n",
                v.search,
                100.0 * v.pso_above_cem,
                100.0 * v.cem_above_pso,
                v.mean_q_difference,
                v.mean_action_distance,
                v.best_mean_q,
            );
        }
    }
    // the spread of PSO - CEM over the networks, per search, and of acting's GSR
    let range = |v: &[f64], fmt: &dyn Fn(f64) -> String| match (
        v.iter().copied().reduce(f64::min),
        v.iter().copied().reduce(f64::max),
    ) {
        (Some(a), Some(b)) => format!("{} to {}", fmt(a), fmt(b)),
        _ => "-".into(),
    };
    let q4 = |x: f64| format!("{x:+.4}");
    let mut said = Vec::new();
    for search in ["training", "acting"] {
        let d: Vec<f64> = recs
            .iter()
            .flat_map(|(_, r)| r.versus.iter().filter(|v| v.search == search))
            .map(|v| v.mean_q_difference)
            .collect();
        let g: Vec<f64> = recs
            .iter()
            .flat_map(|(_, r)| r.rows.iter().filter(|x| x.search == search))
            .map(|x| x.mean_gap)
            .collect();
        said.push(format!(
            "in the {search} search PSO's mean Q minus CEM's is {} (both maximisers' gaps to \
             the best found: {})",
            range(&d, &q4),
            range(&g, &|x| format!("{x:.4}"))
        ));
    }
    let (mut dg, mut overlap, mut nets) = (Vec::new(), 0, 0);
    for (_, r) in &recs {
        let acting = |k: crate::learner::maximizer::MaximizerKind| {
            r.rows
                .iter()
                .find(|x| x.search == "acting" && x.maximizer == k)
                .and_then(|x| x.gsr.clone())
        };
        use crate::learner::maximizer::MaximizerKind::{Cem, Pso};
        if let (Some(c), Some(p)) = (acting(Cem), acting(Pso)) {
            nets += 1;
            dg.push(p.gsr - c.gsr);
            overlap += usize::from(p.ci95.0 <= c.ci95.1 && c.ci95.0 <= p.ci95.1);
        }
    }
    if nets > 0 {
        said.push(format!(
            "acting with PSO instead of CEM changes the GSR by {}, the two 95% intervals \
             overlapping on {overlap} of {nets} networks",
            range(&dg, &|x| format!("{x:+.3}"))
        ));
    }
    s += &format!(
        "\nOver these {} networks: {}.\n",
        recs.len(),
        said.join("; ")
    );
    Ok(s)
}

/// The distinct values of `it`, in first-seen order, joined by commas.
fn distinct(it: impl Iterator<Item = String>) -> String {
    let mut seen: Vec<String> = Vec::new();
    for v in it {
        if !seen.contains(&v) {
            seen.push(v);
        }
    }
    seen.join(", ")
}

/// What the grid's cells cost where they ran: per plan, machine (model and kind), worker
/// threads and variant, the training ms per iteration of every cell, and the wall minutes
/// (training and evaluation) of the cells that ran in one go, from each record's summary,
/// as median [min, max]. A resumed cell's summary times only its last stretch (its
/// training seconds over its ms per iteration fall short of its iterations), so its wall
/// time is left out. `folders` is a comma-separated list of records folders under
/// `results/`.
fn cell_costs_table(root: &Path, folders: &str) -> Result<String> {
    use crate::learner::harness::TrainSummary;
    // (plan, machine, worker threads, variant) -> (training ms/it, wall s if in one go)
    type Key = (String, String, String, String);
    let mut groups: BTreeMap<Key, Vec<(f64, Option<f64>)>> = BTreeMap::new();
    for folder in folders.split(',').filter(|f| !f.is_empty()) {
        let dir = root.join("results").join(folder);
        if !dir.is_dir() {
            continue;
        }
        for f in crate::experiment::record_files(&dir)? {
            let r: crate::experiment::CellRecord = crate::learner::run::read_json(&f)?;
            if r.failed {
                continue;
            }
            let cell = f.parent().unwrap_or(&dir);
            let sum = TrainSummary::load(cell)?;
            let stretch = sum.train_seconds * 1000.0 / sum.ms_per_iteration;
            let one_go = stretch >= 0.99 * sum.iterations as f64;
            let threads = r
                .machine
                .worker_threads
                .map_or("not recorded".into(), |t| t.to_string());
            groups
                .entry((folder.into(), r.machine.cpu_label(), threads, r.variant))
                .or_default()
                .push((sum.ms_per_iteration, one_go.then_some(sum.wall_seconds)));
        }
    }
    if groups.is_empty() {
        return Ok(format!("No cell record in `results/{{{folders}}}` yet.\n"));
    }
    fn spread(mut v: Vec<f64>, scale: f64) -> String {
        if v.is_empty() {
            return "-".into();
        }
        v.sort_by(f64::total_cmp);
        let n = v.len();
        let m = if n % 2 == 1 {
            v[n / 2]
        } else {
            (v[n / 2 - 1] + v[n / 2]) / 2.0
        };
        let f = |x: f64| format!("{:.0}", x / scale);
        if n == 1 {
            f(m)
        } else {
            format!("{} [{}, {}]", f(m), f(v[0]), f(v[n - 1]))
        }
    }
    let mut s = String::from(
        "| plan | machine | worker threads | variant | cells | training ms / iteration | cells run in one go | their wall minutes |\n|---|---|---|---|---|---|---|---|\n",
    );
    for ((plan, machine, threads, variant), v) in groups {
        let walls: Vec<f64> = v.iter().filter_map(|x| x.1).collect();
        s += &format!(
            "| {plan} | {machine} | {threads} | {variant} | {} | {} | {} | {} |\n",
            v.len(),
            spread(v.iter().map(|x| x.0).collect(), 1.0),
            walls.len(),
            spread(walls, 60.0),
        );
    }
    Ok(s)
}

/// The `.json` files of `dir` whose names start with `prefix`, sorted by name. A missing
/// folder is an error, or with `missing_ok` no files.
fn json_files(dir: &Path, prefix: &str, missing_ok: bool) -> Result<Vec<PathBuf>> {
    let entries = match std::fs::read_dir(dir) {
        Ok(d) => d,
        Err(_) if missing_ok => return Ok(Vec::new()),
        Err(e) => return Err(Error::io(dir, e)),
    };
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|x| x == "json")
                && p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with(prefix))
        })
        .collect();
    files.sort();
    Ok(files)
}

fn read(p: &Path) -> Result<serde_json::Value> {
    crate::learner::run::read_json(p)
}

/// The behaviour-policy table with and without the palm switch.
fn policy_table(dir: &Path) -> Result<String> {
    let mut s = String::from(
        "| scene | objects | policy | episodes | success | 95% CI (%) | mean steps | t_max | success, no switch | mean steps, no switch | t_max, no switch |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let pct = |v: &serde_json::Value| 100.0 * v.as_f64().unwrap_or(f64::NAN);
    for o in ["train", "test"] {
        let a = read(&dir.join(format!("objects-{o}-close-on-palm.json")))?;
        let b = read(&dir.join(format!("objects-{o}-no-palm-switch.json")))?;
        let (ra, rb) = (
            a["rows"].as_array().cloned().unwrap_or_default(),
            b["rows"].as_array().cloned().unwrap_or_default(),
        );
        if ra.len() != rb.len() {
            return Err(Error::Other(format!(
                "{}: the two policy tables of {o} objects have different rows",
                dir.display()
            )));
        }
        for (x, y) in ra.iter().zip(&rb) {
            s += &format!(
                "| {} | {o} | {} | {} | {:.1}% | [{:.1}, {:.1}] | {:.2} | {:.1}% | {:.1}% | {:.2} | {:.1}% |\n",
                x["scene"].as_str().unwrap_or("?"),
                x["policy"].as_str().unwrap_or("?"),
                x["episodes"],
                pct(&x["success_rate"]),
                pct(&x["ci95"][0]),
                pct(&x["ci95"][1]),
                x["mean_length"].as_f64().unwrap_or(f64::NAN),
                pct(&x["full_length_rate"]),
                pct(&y["success_rate"]),
                y["mean_length"].as_f64().unwrap_or(f64::NAN),
                pct(&y["full_length_rate"]),
            );
        }
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A summary's curve (`CurveSummary`) as a record writes it, ending at `final_gsr`.
    fn curve_json(final_gsr: f64) -> serde_json::Value {
        serde_json::json!({"points": 2, "augsrc": 40.0, "cv": 10.0, "final_gsr": final_gsr, "best_gsr": final_gsr, "best_iteration": 7000})
    }

    /// Per plan, machine, worker threads and variant: the median and range of the cells'
    /// training ms per iteration, and of the wall minutes of those that ran in one go (a
    /// resumed cell's summary times only its last stretch); failed cells left out.
    #[test]
    fn the_cell_costs_table_groups_cells_by_machine_and_variant() {
        let dir = tempfile::tempdir().unwrap();
        // train_seconds: 20,000 iterations at `ms`, or half of them (a resumed cell)
        let write = |seed: u64,
                     kind: Option<&str>,
                     wall: f64,
                     ms: f64,
                     whole: bool,
                     failed: bool| {
            let cell = dir
                .path()
                .join(format!("results/p/qtopt_pso/single_random/seed{seed}"));
            std::fs::create_dir_all(&cell).unwrap();
            let rec = serde_json::json!({
                "format": "grasplab/cell-record/1", "cell": format!("qtopt_pso/single_random/seed{seed}"),
                "variant": "qtopt_pso", "dataset": "single_random", "seed": seed, "algorithm": "qtopt",
                "plan_crc32": "0", "config_crc32": "0", "commit": "c", "dataset_dir": "d",
                "dataset_manifest_crc32": "0", "dataset_sim_semantics": 2,
                "machine": {"hostname": "vm", "cpu": "AMD EPYC", "threads": 2, "worker_threads": 1, "cpu_kind": kind, "device": "cpu (flex)"},
                "train_log_rows": 1, "train_log_kept": 1, "failed": failed,
            });
            std::fs::write(cell.join("record.json"), rec.to_string()).unwrap();
            let curve = curve_json(0.5);
            let sum = serde_json::json!({"command": "train", "out": "o", "iterations": 20000, "train": curve, "test": curve,
                "wall_seconds": wall, "train_seconds": if whole { 20.0 * ms } else { 10.0 * ms }, "eval_seconds": 300.0, "ms_per_iteration": ms, "device": "cpu (flex)"});
            if !failed {
                std::fs::write(cell.join("summary.json"), sum.to_string()).unwrap();
            }
        };
        write(100, Some("x86_64-avx512"), 1500.0, 57.0, true, false);
        write(101, Some("x86_64-avx512"), 1800.0, 70.0, true, false);
        write(102, Some("x86_64-avx512"), 240.0, 100.0, false, false);
        write(103, None, 3000.0, 130.0, true, false);
        write(104, Some("x86_64-avx512"), 9.0, 9.0, true, true);
        let s = content(dir.path(), "cell-costs:p,absent", true).unwrap();
        assert!(
            s.contains("| p | AMD EPYC (x86_64-avx512) | 1 | qtopt_pso | 3 | 70 [57, 100] | 2 | 28 [25, 30] |"),
            "{s}"
        );
        assert!(
            s.contains("| p | AMD EPYC (kind not recorded) | 1 | qtopt_pso | 1 | 130 | 1 | 50 |"),
            "{s}"
        );
        assert_eq!(s.lines().count(), 4, "{s}");
        let none = content(dir.path(), "cell-costs:absent", true).unwrap();
        assert!(none.starts_with("No cell record in"), "{none}");
    }

    /// A block that cannot be made (here an unknown name in the second doc) leaves every doc
    /// as it was, the first's regenerable block included; with it mended, both are written.
    #[test]
    fn a_failing_block_leaves_every_doc_unwritten() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        std::fs::create_dir_all(root.join("docs")).unwrap();
        std::fs::create_dir_all(root.join("results/none")).unwrap();
        let readme = "# R\n<!-- generated:collections:none -->\nstale\n<!-- /generated:collections:none -->\n";
        std::fs::write(root.join("README.md"), readme).unwrap();
        let bad = "<!-- generated:no-such-block -->\n<!-- /generated:no-such-block -->\n";
        std::fs::write(root.join("docs/results.md"), bad).unwrap();
        let e = generate(root, false).unwrap_err().to_string();
        assert!(e.contains("unknown generated block `no-such-block`"), "{e}");
        assert_eq!(
            std::fs::read_to_string(root.join("README.md")).unwrap(),
            readme
        );
        std::fs::write(root.join("docs/results.md"), "no blocks\n").unwrap();
        let r = generate(root, false).unwrap();
        assert_eq!(r.blocks.len(), 1);
        let text = std::fs::read_to_string(root.join("README.md")).unwrap();
        assert!(
            text.contains("No collection record in") && !text.contains("stale"),
            "{text}"
        );
    }

    #[test]
    fn the_latency_sentence_compares_with_the_papers_figures() {
        let s = latency_sentence(
            (3.17, 4.66),
            &[(0.19, 0.32), (0.21, 0.28)],
            &[(4.0, 3.48, 4096, 256), (5.98, 4.27, 4096, 256)],
        );
        assert!(s.contains("holds here: yes"), "{s}");
        assert!(s.contains("at most 0.21 ms and PSO at most 0.32 ms"), "{s}");
        assert!(s.contains("on the 2 machine(s)"), "{s}");
        assert!(
            s.contains("1.33-1.68x CEM's time here (the paper: 1.47x)"),
            "{s}"
        );
        assert!(
            s.contains("5.98 ms an action for one env, 4.27 ms amortised"),
            "{s}"
        );
        let slow = latency_sentence((3.17, 4.66), &[(3.5, 4.0)], &[]);
        assert!(
            slow.contains("holds here: no") && slow.contains("1.14x"),
            "{slow}"
        );
        assert!(latency_sentence((3.17, 4.66), &[], &[]).contains("No `bench act` record"));
    }

    #[test]
    fn the_collections_block_counts_the_datasets_equal_to_their_records() {
        let dir = tempfile::tempdir().unwrap();
        let folder = dir.path().join("results").join("collections");
        std::fs::create_dir_all(&folder).unwrap();
        let rec = |second: &str| {
            serde_json::json!({
                "format": "grasplab/collection-record/1",
                "collection": "results/datasets32-x86_64-avx512",
                "commit": "0123456789abcdef",
                "machine": {"hostname": "vm", "cpu": "AMD EPYC", "cpu_family": 26, "cpu_model": 2, "cpu_kind": "x86_64-avx512", "threads": 2},
                "online_runs": {"drq_single": {"config_crc32": "b6326382", "evaluations": [], "summary": {
                    "command": "drqv2 train", "out": "runs/drq_single", "iterations": 7000,
                    "train": curve_json(0.96), "test": curve_json(0.79), "ms_per_iteration": 59.55, "device": "cpu (flex)"}}},
                "datasets": {
                    "single_replay": {"manifest_crc32": "7359101e", "recorded": "7359101e"},
                    "multi_drqv2": {"manifest_crc32": second, "recorded": "b3aac858"}
                }
            })
        };
        std::fs::write(folder.join("a.json"), rec("b3aac858").to_string()).unwrap();
        let s = content(dir.path(), "collections:collections", true).unwrap();
        assert!(
            s.contains("on AMD EPYC (x86_64-avx512; CPU family 26, model 2), 2 threads, binary of `0123456789`. 2 of its 2 learned-policy datasets have the manifest CRC-32s of `results/datasets32-x86_64-avx512`'s records: the collection made again, bit for bit."),
            "{s}"
        );
        assert!(
            s.contains("| drq_single | `b6326382` | 7000 | 0.96 | 0.79 | 59.5 |"),
            "{s}"
        );
        assert!(
            s.contains("| multi_drqv2 | `b3aac858` | `b3aac858` | yes |"),
            "{s}"
        );
        std::fs::write(folder.join("a.json"), rec("00000000").to_string()).unwrap();
        let s = content(dir.path(), "collections:collections", true).unwrap();
        assert!(
            s.contains("1 of its 2 learned-policy datasets have") && !s.contains("bit for bit"),
            "{s}"
        );
        assert!(
            s.contains("| multi_drqv2 | `00000000` | `b3aac858` | no |"),
            "{s}"
        );
    }

    #[test]
    fn the_regenerated_table_shows_each_cell_against_its_record() {
        use crate::experiment::{CellComparison, RecordsComparison};
        let dir = tempfile::tempdir().unwrap();
        let regen = dir.path().join("results").join("regenerated");
        let cell = |name: &str, equal: usize, missing: bool| CellComparison {
            cell: name.into(),
            missing,
            eval_points: 122,
            eval_points_equal: equal,
            train_rows: 200,
            train_rows_equal: 200,
            summary_equal: equal == 122,
            provenance_equal: true,
            first_difference: (equal < 122).then(|| "evaluation point 7".to_string()),
            identical: equal == 122 && !missing,
            new_commit: "0123456789abcdef".into(),
            old_commit: "fedcba9876543210".into(),
            new_cpu: "AMD EPYC".into(),
            old_cpu: "AMD EPYC".into(),
        };
        let r = RecordsComparison {
            command: "experiment compare-records".into(),
            new: "results/regenerated/p".into(),
            old: "results/p".into(),
            cells: vec![
                cell("v/d/seed1", 122, false),
                cell("v/d/seed2", 7, false),
                cell("v/d/seed3", 0, true),
            ],
            compared: 2,
            identical: 1,
        };
        crate::io::write_json_file(&regen.join("p.json"), &r).unwrap();
        let s = regenerated_table(&regen).unwrap();
        assert!(s.starts_with("**p** (`results/regenerated/p.json`): 1 of 2 cells identical to their records in `results/p`."), "{s}");
        assert!(s.contains("| v/d/seed1 | 122 of 122 | 200 of 200 | equal | equal | `0123456789`, AMD EPYC | `fedcba9876`, AMD EPYC |"), "{s}");
        assert!(
            s.contains("| v/d/seed2 | 7 of 122 | 200 of 200 | **differs** |"),
            "{s}"
        );
        assert!(s.contains("| v/d/seed3 | no record |"), "{s}");
        assert!(
            s.contains("v/d/seed2: the first difference is evaluation point 7."),
            "{s}"
        );
    }

    #[test]
    fn the_search_quality_table_states_the_spread_over_its_networks() {
        use crate::learner::maximizer::MaximizerKind;
        use crate::learner::search_quality::SearchQuality;
        let dir = tempfile::tempdir().unwrap();
        assert!(
            search_quality_table(dir.path())
                .unwrap()
                .starts_with("No record")
        );
        let base: SearchQuality = serde_json::from_str(include_str!(
            "../results/search-quality/single_random-seed102-qtopt_cem.json"
        ))
        .unwrap();
        // two networks: acting with PSO 0.10 above CEM, then 0.20 below (intervals apart)
        for (name, d, (c, p)) in [("a", 0.01, (0.5, 0.6)), ("b", -0.02, (0.7, 0.5))] {
            let mut r = base.clone();
            for v in &mut r.versus {
                v.mean_q_difference = if v.search == "acting" { d } else { 2.0 * d };
            }
            for row in &mut r.rows {
                if let Some(g) = &mut row.gsr {
                    g.gsr = if row.search == "acting" && row.maximizer == MaximizerKind::Pso {
                        p
                    } else {
                        c
                    };
                    g.ci95 = (g.gsr - 0.04, g.gsr + 0.04);
                }
            }
            crate::io::write_json_in(dir.path(), &format!("{name}.json"), &r).unwrap();
        }
        let s = search_quality_table(dir.path()).unwrap();
        assert_eq!(
            s.lines().filter(|l| l.starts_with("| a |")).count(),
            6,
            "{s}"
        );
        assert!(s.contains("Over these 2 networks"), "{s}");
        assert!(
            s.contains("in the training search PSO's mean Q minus CEM's is -0.0400 to +0.0200"),
            "{s}"
        );
        assert!(
            s.contains("in the acting search PSO's mean Q minus CEM's is -0.0200 to +0.0100"),
            "{s}"
        );
        assert!(
            s.contains(
                "changes the GSR by -0.200 to +0.100, the two 95% intervals overlapping on 0 of 2"
            ),
            "{s}"
        );
    }
}
