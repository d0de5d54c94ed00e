//! Records of finished cells, small enough to commit (`experiment run --records DIR`).
//!
//! A records folder has the layout of an experiment folder, holding only what a report
//! needs, so `experiment report DIR` (and `docs generate`) reads it like the original:
//! ```text
//! DIR/plan.json                                   the resolved plan (one plan per folder)
//! DIR/<variant>/<dataset>/seed<k>/summary.json    the cell's summary
//!                                 eval_log.jsonl  every evaluation point
//!                                 train_log.csv   the training log, at most ~200 rows
//!                                 record.json     where it came from (below)
//!                                 failed.json     a failed cell's error instead
//! ```
//! `record.json` holds the plan's and the cell config's CRC-32, the git commit, the dataset
//! manifest's CRC-32 and semantics version, the seed, and the machine. A cell of tens of
//! thousands of iterations records in tens of KB. Workers on other machines (Slurm,
//! Kubernetes) write the same records into their own checkout or a shared folder; a machine
//! reset costs at most the running cell.

#[allow(unused_imports)]
use super::*;

/// Rows of a training log kept in a record (about; the last row is always kept).
pub const TRAIN_LOG_ROWS: usize = 200;

/// Where a run writes its records, and whether it commits each one to git.
#[derive(Clone, Debug)]
pub struct RecordOpts {
    pub dir: PathBuf,
    /// `git add` + `git commit` each record as its cell finishes (in the records folder's
    /// repository). A failing git is reported and the run goes on.
    pub git_commit: bool,
    /// Called after a record is written and before it is committed, with the records
    /// folder; returns more files for the same commit. The command line regenerates the
    /// docs' generated blocks here, so that a committed record and the tables built from it
    /// never disagree (CI's drift test), whoever runs the grid.
    pub before_commit: Option<fn(&Path) -> Vec<PathBuf>>,
}

/// The provenance of one cell's record (`record.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellRecord {
    pub format: String,
    pub cell: String,
    pub variant: String,
    pub dataset: String,
    pub seed: u64,
    pub algorithm: Algorithm,
    /// CRC-32 of the resolved plan (`plan.json`).
    pub plan_crc32: String,
    /// CRC-32 of the cell's resolved config (`config.toml` of its run).
    pub config_crc32: String,
    /// `git rev-parse HEAD` where the cell ran (`GRASPLAB_COMMIT` overrides), with
    /// "+dirty" when tracked files had changes; "unknown" outside a checkout.
    pub commit: String,
    pub dataset_dir: PathBuf,
    /// CRC-32 of the dataset's `manifest.json` (which holds every shard's CRC).
    pub dataset_manifest_crc32: String,
    pub dataset_sim_semantics: u32,
    pub machine: Machine,
    /// Training-log rows in the run, and kept here.
    pub train_log_rows: usize,
    pub train_log_kept: usize,
    pub failed: bool,
}

/// The machine a cell ran on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Machine {
    pub hostname: String,
    pub cpu: String,
    /// The CPU threads the machine offers.
    pub threads: usize,
    /// The threads the worker computed with (its rayon pool: `RAYON_NUM_THREADS`, or all of
    /// `threads`); a cell's numbers do not depend on it. Absent in records written before
    /// the key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub worker_threads: Option<usize>,
    /// The kind of CPU as the float kernels see it ([`cpu_kind`]: `x86_64-avx512`,
    /// `x86_64-avx2`, ...): gemm and the flex backend pick their vector kernels at run time,
    /// so a cell's bits follow this, not the model name (one "AMD EPYC" can be either kind).
    /// Absent in records written before the key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpu_kind: Option<String>,
    pub device: String,
}

/// This CPU's kind as the float kernels dispatch on it, named as the dataset collections
/// are (`results/datasets32-x86_64-avx512`; `scripts/grid/paper-grid.sh`'s `cpu_kind`):
/// `x86_64-avx512` where AVX-512F is there, `x86_64-avx2` where AVX2 and FMA are, else the
/// architecture.
pub fn cpu_kind() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return "x86_64-avx512".into();
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return "x86_64-avx2".into();
        }
    }
    std::env::consts::ARCH.to_string()
}

impl Machine {
    /// The CPU as people read it: its model name, with its kind where the record has one
    /// ("AMD EPYC (x86_64-avx512)"; "AMD EPYC (kind not recorded)" in older records).
    pub fn cpu_label(&self) -> String {
        match &self.cpu_kind {
            Some(k) => format!("{} ({k})", self.cpu),
            None => format!("{} (kind not recorded)", self.cpu),
        }
    }

    /// Host, CPU, its kind and device as lower-case words joined by dashes, for a record's
    /// file name (machines of different kinds can share a hostname and a model name, so the
    /// CPU and its kind are part of it).
    pub fn slug(&self) -> String {
        let kind = self.cpu_kind.as_deref().unwrap_or("");
        format!("{}-{}-{kind}-{}", self.hostname, self.cpu, self.device)
            .to_ascii_lowercase()
            .split(|c: char| !c.is_ascii_alphanumeric())
            .filter(|w| !w.is_empty())
            .collect::<Vec<_>>()
            .join("-")
    }

    pub fn here(device: String) -> Self {
        let cpu = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|t| {
                t.lines().find_map(|l| {
                    l.strip_prefix("model name")
                        .map(|r| r.trim_start_matches([' ', '\t', ':']).to_string())
                })
            })
            .unwrap_or_else(|| std::env::consts::ARCH.to_string());
        let hostname = std::fs::read_to_string("/etc/hostname")
            .map(|s| s.trim().to_string())
            .unwrap_or_else(|_| "unknown".into());
        Machine {
            hostname,
            cpu,
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            worker_threads: Some(rayon::current_num_threads()),
            cpu_kind: Some(cpu_kind()),
            device,
        }
    }
}

fn crc_of(path: &Path) -> Result<String> {
    crate::dataset::crc32_file(path).map(|(crc, _)| crc)
}

/// The training log with at most about [`TRAIN_LOG_ROWS`] rows: every k-th and the last.
fn decimate(csv: &str) -> (String, usize, usize) {
    let mut lines = csv.lines();
    let header = lines.next().unwrap_or("");
    let rows: Vec<&str> = lines.collect();
    let every = rows.len().div_ceil(TRAIN_LOG_ROWS).max(1);
    let kept: Vec<&str> = rows
        .iter()
        .enumerate()
        .filter(|(i, _)| (i + 1) % every == 0 || i + 1 == rows.len())
        .map(|(_, r)| *r)
        .collect();
    let mut s = String::from(header);
    s.push('\n');
    for r in &kept {
        s.push_str(r);
        s.push('\n');
    }
    (s, rows.len(), kept.len())
}

/// Write (or refresh) the record of finished or failed cell `c` of `plan`, whose run lives in
/// `run_dir`; returns the files written, relative to nothing (absolute paths).
pub fn write_record(
    plan: &Plan,
    c: &Cell,
    run_dir: &Path,
    device: &str,
    opts: &RecordOpts,
) -> Result<Vec<PathBuf>> {
    let root = &opts.dir;
    ensure_dir(root)?;
    let pp = root.join("plan.json");
    claim(
        &pp,
        plan,
        root,
        format!("the records of a different plan ({})", pp.display()),
        "write the records of another plan to another folder",
    )?;
    let dir = c.dir(root);
    ensure_dir(&dir)?;
    let rd = RunDir::new(run_dir);
    let failed = rd.failed().exists() && !rd.summary().exists();
    let mut files = vec![pp.clone()];
    let mut copy = |from: &Path, name: &str| -> Result<()> {
        let text = std::fs::read(from).map_err(|e| Error::io(from, e))?;
        let to = dir.join(name);
        write_atomic(&to, &text)?;
        files.push(to);
        Ok(())
    };
    if failed {
        copy(&rd.failed(), "failed.json")?;
    } else {
        copy(&rd.summary(), "summary.json")?;
        copy(&rd.eval_log(), "eval_log.jsonl")?;
        let _ = std::fs::remove_file(dir.join("failed.json"));
    }
    let log = std::fs::read_to_string(rd.train_log()).unwrap_or_default();
    let (kept, rows, n_kept) = decimate(&log);
    if rows > 0 {
        write_atomic(&dir.join("train_log.csv"), kept.as_bytes())?;
        files.push(dir.join("train_log.csv"));
    }
    let semantics = crate::dataset::Manifest::load(&c.dataset_dir)
        .map(|m| m.spec.sim_semantics)
        .unwrap_or(0);
    let rec = CellRecord {
        format: "grasplab/cell-record/1".into(),
        cell: c.name(),
        variant: c.variant.clone(),
        dataset: c.dataset.clone(),
        seed: c.seed,
        algorithm: c.algorithm,
        plan_crc32: crc_of(&pp)?,
        config_crc32: crc_of(&rd.config()).unwrap_or_else(|_| "none".into()),
        commit: crate::io::git_commit(),
        dataset_dir: c.dataset_dir.clone(),
        dataset_manifest_crc32: crate::dataset::manifest_crc32(&c.dataset_dir)?,
        dataset_sim_semantics: semantics,
        machine: Machine::here(device.to_string()),
        train_log_rows: rows,
        train_log_kept: n_kept,
        failed,
    };
    let rp = dir.join("record.json");
    write_atomic(
        &rp,
        serde_json::to_string_pretty(&rec).expect("json").as_bytes(),
    )?;
    files.push(rp);
    if opts.git_commit {
        if let Some(hook) = opts.before_commit {
            files.extend(hook(&opts.dir));
        }
        commit_files(
            &files,
            &format!("results: {} ({})", c.name(), plan_name(root)),
        );
    }
    Ok(files)
}

fn plan_name(root: &Path) -> String {
    root.file_name()
        .map_or("records".into(), |n| n.to_string_lossy().to_string())
}

/// `git add` and `git commit` just these files; a failure is printed, not fatal (the record
/// is on disk either way).
fn commit_files(files: &[PathBuf], message: &str) {
    // absolute: git runs in the records folder, the paths may be relative to this process's
    let files: Vec<PathBuf> = files
        .iter()
        .map(|f| std::path::absolute(f).unwrap_or_else(|_| f.clone()))
        .collect();
    let Some(dir) = files.first().and_then(|f| f.parent()) else {
        return;
    };
    let run = |args: &[&std::ffi::OsStr]| {
        std::process::Command::new("git")
            .current_dir(dir)
            .args(args)
            .output()
            .map_err(|e| e.to_string())
            .and_then(|o| {
                if o.status.success() {
                    Ok(())
                } else {
                    Err(String::from_utf8_lossy(&o.stderr).trim().to_string())
                }
            })
    };
    let paths: Vec<&std::ffi::OsStr> = files.iter().map(|f| f.as_os_str()).collect();
    let mut add: Vec<&std::ffi::OsStr> = vec!["add".as_ref(), "--".as_ref()];
    add.extend(&paths);
    let mut commit: Vec<&std::ffi::OsStr> = vec![
        "commit".as_ref(),
        "-q".as_ref(),
        "-m".as_ref(),
        message.as_ref(),
        "--".as_ref(),
    ];
    commit.extend(&paths);
    if let Err(e) = run(&add).and_then(|_| run(&commit)) {
        eprintln!("  note: the record is written but not committed: {e}");
    }
}

/// The cell records (`record.json`) anywhere under `root`, sorted by path.
pub fn record_files(root: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d)
            .map_err(|e| Error::io(&d, e))?
            .flatten()
        {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().is_some_and(|n| n == "record.json") {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Check a records folder's provenance before it is reported or resumed: every record's
/// dataset manifest must still have the CRC it was trained on (where the dataset is here).
/// With `only` (a run's `--datasets`), only those datasets' records: the others' data are
/// not read by the run, and may here be another collection (a learned-policy dataset made on
/// another kind of CPU) without touching the selected cells.
pub fn check_records(
    root: &Path,
    only: Option<&std::collections::BTreeSet<String>>,
) -> Result<usize> {
    let mut n = 0;
    for p in record_files(root)? {
        let r: CellRecord = crate::learner::run::read_json(&p)?;
        if only.is_some_and(|o| !o.contains(&r.dataset)) {
            continue;
        }
        if r.dataset_dir.join("manifest.json").exists() {
            let now = crate::dataset::manifest_crc32(&r.dataset_dir)?;
            if now != r.dataset_manifest_crc32 {
                let here = Machine::here(String::new());
                let other_kind = match &r.machine.cpu_kind {
                    Some(k) => here.cpu_kind.as_ref() != Some(k),
                    None => here.cpu != r.machine.cpu,
                };
                let here = here.cpu_label();
                let (found, expected, hint) = if other_kind {
                    (
                        format!(
                            "{} (recorded by a cell trained on {})",
                            r.dataset_manifest_crc32,
                            r.machine.cpu_label()
                        ),
                        format!("{now} (on {here})"),
                        "a dataset collected by a learned policy (replay, drqv2) differs between CPU kinds, whose float rounding differs (docs/results.md, the datasets); continue this plan on the kind of machine that made its data, or rerun the cell",
                    )
                } else {
                    (
                        r.dataset_manifest_crc32.clone(),
                        now,
                        "the dataset was collected again or changed since this cell ran; remake it with the recorded settings (dataset make-all) or rerun the cell",
                    )
                };
                return Err(Error::Mismatch {
                    path: p,
                    what: "the dataset manifest's CRC-32",
                    found,
                    expected,
                    hint,
                });
            }
        }
        n += 1;
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::Machine;

    #[test]
    fn a_machine_without_worker_threads_reads_as_unknown_and_round_trips() {
        // records written before `worker_threads` existed
        let old = r#"{"hostname":"vm","cpu":"AMD EPYC","threads":2,"device":"cpu (flex)"}"#;
        let m: Machine = serde_json::from_str(old).unwrap();
        assert_eq!(m.worker_threads, None);
        assert_eq!(serde_json::to_string(&m).unwrap(), old);
        let new = Machine {
            worker_threads: Some(1),
            ..m
        };
        let text = serde_json::to_string(&new).unwrap();
        assert!(text.contains(r#""worker_threads":1"#), "{text}");
        assert_eq!(serde_json::from_str::<Machine>(&text).unwrap(), new);
    }

    #[test]
    fn slug_names_host_cpu_and_device() {
        let m = |cpu: &str, kind: Option<&str>| Machine {
            hostname: "vm".into(),
            cpu: cpu.into(),
            threads: 2,
            worker_threads: Some(1),
            cpu_kind: kind.map(Into::into),
            device: "cpu (flex)".into(),
        };
        // a record without a kind keeps the name it always had
        let intel = m("Intel(R) Xeon(R) Processor", None);
        assert_eq!(intel.slug(), "vm-intel-r-xeon-r-processor-cpu-flex");
        assert_eq!(
            intel.cpu_label(),
            "Intel(R) Xeon(R) Processor (kind not recorded)"
        );
        // Two machine kinds with one hostname get two file names.
        assert_ne!(intel.slug(), m("AMD EPYC", None).slug());
        // so do two kinds with one hostname and one model name
        let (avx2, avx512) = (
            m("AMD EPYC", Some("x86_64-avx2")),
            m("AMD EPYC", Some("x86_64-avx512")),
        );
        assert_eq!(avx512.slug(), "vm-amd-epyc-x86-64-avx512-cpu-flex");
        assert_ne!(avx2.slug(), avx512.slug());
        assert_eq!(avx512.cpu_label(), "AMD EPYC (x86_64-avx512)");
    }

    #[test]
    fn this_machine_has_a_kind_and_records_it() {
        let k = super::cpu_kind();
        if cfg!(target_arch = "x86_64") {
            let want = if std::arch::is_x86_feature_detected!("avx512f") {
                "x86_64-avx512"
            } else if std::arch::is_x86_feature_detected!("avx2") {
                "x86_64-avx2"
            } else {
                "x86_64"
            };
            assert_eq!(k, want);
        } else {
            assert_eq!(k, std::env::consts::ARCH);
        }
        let here = Machine::here("cpu (flex)".into());
        assert_eq!(here.cpu_kind.as_deref(), Some(k.as_str()));
        let text = serde_json::to_string(&here).unwrap();
        assert!(text.contains(&format!(r#""cpu_kind":"{k}""#)), "{text}");
    }
}
