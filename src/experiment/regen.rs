//! `experiment compare-records NEW --against OLD`: whether cells run again reproduce
//! their committed records.
//!
//! A record is the evidence behind a number. It can be regenerated: the cell is run again
//! with the record's plan, data and seed (`experiment run PLAN --records NEW --datasets ...
//! --shard ...`), and the new record is compared with the committed one, cell by cell. The
//! comparison covers:
//! - every evaluation point of `eval_log.jsonl`, all fields except the wall time `seconds`;
//! - the decimated training log, all columns except wall times (`step_ms`, `ms`);
//! - the summary's train- and test-object figures (AUGSRC, CV, final and best GSR);
//! - the provenance that must agree: plan and config CRC-32s, the dataset's manifest CRC-32.
//!
//! The bits of a training run depend on the kind of CPU (gemm's kernels), not on the thread
//! count, so a cell run again on the kind of CPU its record names should match bit for bit.
//! Each comparison names both commits and both CPUs.

use super::records::CellRecord;
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// One cell of NEW against its record in OLD.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CellComparison {
    pub cell: String,
    /// OLD has no record of this cell.
    pub missing: bool,
    /// Evaluation points in NEW, and how many equal OLD's point for point.
    pub eval_points: usize,
    pub eval_points_equal: usize,
    /// Training-log rows in NEW's record, and how many equal OLD's row for row.
    pub train_rows: usize,
    pub train_rows_equal: usize,
    /// The summaries' train- and test-object figures are equal.
    pub summary_equal: bool,
    /// Plan, config and dataset-manifest CRC-32s are equal.
    pub provenance_equal: bool,
    /// The first difference, in words.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_difference: Option<String>,
    pub identical: bool,
    pub new_commit: String,
    pub old_commit: String,
    pub new_cpu: String,
    pub old_cpu: String,
}

/// `compare-records`' report (also its record, with `--record`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RecordsComparison {
    pub command: String,
    pub new: PathBuf,
    pub old: PathBuf,
    pub cells: Vec<CellComparison>,
    /// Cells compared, and how many are identical in everything above.
    pub compared: usize,
    pub identical: usize,
}

impl std::fmt::Display for RecordsComparison {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} of {} cells of {} identical to their records in {}",
            self.identical,
            self.compared,
            self.new.display(),
            self.old.display()
        )?;
        for c in &self.cells {
            write!(
                f,
                "\n{}: {}",
                c.cell,
                if c.missing {
                    "no record in OLD".to_string()
                } else {
                    format!(
                        "{}; evaluation points {}/{} equal, training-log rows {}/{}, summary {}, provenance {}{} ({} on {} against {} on {})",
                        if c.identical { "identical" } else { "DIFFERS" },
                        c.eval_points_equal,
                        c.eval_points,
                        c.train_rows_equal,
                        c.train_rows,
                        if c.summary_equal { "equal" } else { "differs" },
                        if c.provenance_equal {
                            "equal"
                        } else {
                            "differs"
                        },
                        c.first_difference
                            .as_ref()
                            .map_or(String::new(), |d| format!("; first: {d}")),
                        short(&c.new_commit),
                        c.new_cpu,
                        short(&c.old_commit),
                        c.old_cpu
                    )
                }
            )?;
        }
        Ok(())
    }
}

fn short(c: &str) -> String {
    c.chars().take(10).collect()
}

fn read_text(p: &Path) -> Result<String> {
    std::fs::read_to_string(p).map_err(|e| Error::io(p, e))
}

/// An evaluation log's points without their wall time.
fn eval_points(text: &str, path: &Path) -> Result<Vec<serde_json::Value>> {
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l)
                .map_err(|e| Error::Other(format!("{}: {e}", path.display())))?;
            if let Some(o) = v.as_object_mut() {
                o.remove("seconds");
            }
            Ok(v)
        })
        .collect()
}

/// A training log's rows (its header first) without its wall-time columns.
fn train_rows(text: &str) -> Vec<Vec<String>> {
    let mut lines = text.lines();
    let header = lines.next().unwrap_or("");
    let names: Vec<&str> = header.split(',').collect();
    let keep: Vec<usize> = (0..names.len())
        .filter(|&i| !matches!(names[i], "step_ms" | "ms"))
        .collect();
    let pick = |l: &str| -> Vec<String> {
        let f: Vec<&str> = l.split(',').collect();
        keep.iter()
            .map(|&i| f.get(i).copied().unwrap_or("").to_string())
            .collect()
    };
    std::iter::once(pick(header))
        .chain(lines.map(pick))
        .collect()
}

/// The summary's figures that a rerun must reproduce.
fn summary_figures(v: &serde_json::Value) -> serde_json::Value {
    let pick = |o: &serde_json::Value| {
        serde_json::json!({
            "points": o["points"], "augsrc": o["augsrc"], "cv": o["cv"],
            "final_gsr": o["final_gsr"], "best_gsr": o["best_gsr"],
            "best_iteration": o["best_iteration"],
        })
    };
    serde_json::json!({ "train": pick(&v["train"]), "test": pick(&v["test"]) })
}

/// Compare the cell at `new_dir` (holding record.json and its files) with `old_dir`'s.
fn compare_cell(cell: &str, new_dir: &Path, old_dir: &Path) -> Result<CellComparison> {
    let rec =
        |d: &Path| -> Result<CellRecord> { crate::learner::run::read_json(&d.join("record.json")) };
    let n = rec(new_dir)?;
    let mut c = CellComparison {
        cell: cell.into(),
        missing: !old_dir.join("record.json").exists(),
        eval_points: 0,
        eval_points_equal: 0,
        train_rows: 0,
        train_rows_equal: 0,
        summary_equal: false,
        provenance_equal: false,
        first_difference: None,
        identical: false,
        new_commit: n.commit.clone(),
        old_commit: String::new(),
        new_cpu: n.machine.cpu_label(),
        old_cpu: String::new(),
    };
    if c.missing {
        return Ok(c);
    }
    let o = rec(old_dir)?;
    c.old_commit = o.commit.clone();
    c.old_cpu = o.machine.cpu_label();
    let mut first = |what: String| {
        if c.first_difference.is_none() {
            c.first_difference = Some(what);
        }
    };
    let checks = [
        ("plan CRC-32", &n.plan_crc32, &o.plan_crc32),
        ("config CRC-32", &n.config_crc32, &o.config_crc32),
        (
            "dataset manifest CRC-32",
            &n.dataset_manifest_crc32,
            &o.dataset_manifest_crc32,
        ),
    ];
    c.provenance_equal = true;
    for (what, a, b) in checks {
        if a != b {
            c.provenance_equal = false;
            first(format!("{what}: {a} here, {b} in the record"));
        }
    }
    // the evaluation points, point for point
    let (pe, po) = (
        new_dir.join("eval_log.jsonl"),
        old_dir.join("eval_log.jsonl"),
    );
    let (en, eo) = (
        eval_points(&read_text(&pe)?, &pe)?,
        eval_points(&read_text(&po)?, &po)?,
    );
    c.eval_points = en.len();
    for (i, a) in en.iter().enumerate() {
        match eo.get(i) {
            Some(b) if a == b => c.eval_points_equal += 1,
            Some(b) => first(format!(
                "evaluation point {i} (iteration {}, {} objects): {} here, {} in the record",
                a["iteration"], a["objects"], a, b
            )),
            None => first(format!("evaluation point {i}: not in the record")),
        }
    }
    if eo.len() != en.len() {
        first(format!(
            "{} evaluation points here, {} in the record",
            en.len(),
            eo.len()
        ));
    }
    // the decimated training log, row for row (header included)
    let (tn, to) = (new_dir.join("train_log.csv"), old_dir.join("train_log.csv"));
    let (rn, ro) = (
        train_rows(&std::fs::read_to_string(&tn).unwrap_or_default()),
        train_rows(&std::fs::read_to_string(&to).unwrap_or_default()),
    );
    c.train_rows = rn.len().saturating_sub(1);
    for (i, a) in rn.iter().enumerate().skip(1) {
        match ro.get(i) {
            Some(b) if a == b => c.train_rows_equal += 1,
            Some(b) => first(format!(
                "training-log row {i} (iteration {}): {} here, {} in the record",
                a.first().map_or("?", |s| s.as_str()),
                a.join(","),
                b.join(",")
            )),
            None => first(format!("training-log row {i}: not in the record")),
        }
    }
    if rn.first() != ro.first() || rn.len() != ro.len() {
        first("the training logs have other columns or lengths".into());
    }
    let (sn, so) = (new_dir.join("summary.json"), old_dir.join("summary.json"));
    let sum = |p: &Path| -> Result<serde_json::Value> {
        Ok(summary_figures(&crate::learner::run::read_json::<
            serde_json::Value,
        >(p)?))
    };
    c.summary_equal = sum(&sn)? == sum(&so)?;
    if !c.summary_equal {
        first("the summaries' figures".into());
    }
    c.identical = c.provenance_equal
        && c.summary_equal
        && c.eval_points == eo.len()
        && c.eval_points_equal == c.eval_points
        && rn.len() == ro.len()
        && rn.first() == ro.first()
        && c.train_rows_equal == c.train_rows;
    Ok(c)
}

/// Every record under `new` against the record of the same cell under `old`.
pub fn compare_records(new: &Path, old: &Path) -> Result<RecordsComparison> {
    if !old.is_dir() {
        return Err(Error::Other(format!(
            "--against {}: no such records folder",
            old.display()
        )));
    }
    let files = super::records::record_files(new)?;
    if files.is_empty() {
        return Err(Error::Other(format!(
            "{}: no cell record (record.json) under it; write them with `experiment run --records`",
            new.display()
        )));
    }
    let mut cells = Vec::new();
    for f in files {
        let dir = f.parent().unwrap_or(new);
        let rel = dir.strip_prefix(new).unwrap_or(dir);
        let cell = rel.display().to_string();
        cells.push(compare_cell(&cell, dir, &old.join(rel))?);
    }
    let compared = cells.iter().filter(|c| !c.missing).count();
    let identical = cells.iter().filter(|c| c.identical).count();
    Ok(RecordsComparison {
        command: "experiment compare-records".into(),
        new: new.to_path_buf(),
        old: old.to_path_buf(),
        cells,
        compared,
        identical,
    })
}
