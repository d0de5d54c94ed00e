//! A run directory and what every learner's run writes into it: the lock, `run.json`, the
//! train and evaluation logs (cut back on resume), atomic checkpoints, the fixed evaluation
//! scenes, AUGSRC and CV, and the success-rate curve. The loop that uses them is
//! [`super::harness::fit`].

use crate::config::{ObjectSet, SimConfig};
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::io::{ensure_dir, write_atomic};
use crate::sim::{PolicyKind, SimSetup, wilson95};
use burn::tensor::Device;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use crate::sim::EVAL_ENV_BASE;

/// A run's `run.json`: what it trained on and where.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct RunInfo {
    pub dataset: PathBuf,
    pub dataset_spec: crate::dataset::DatasetSpec,
    pub device: String,
    /// The grasplab that trained it (absent in runs written before the key).
    #[serde(default)]
    pub grasplab_version: String,
    /// `git rev-parse HEAD` where it ran, `+dirty` with uncommitted changes (see
    /// [`crate::io::git_commit`]); "unknown" outside a checkout.
    #[serde(default)]
    pub commit: String,
    /// CRC-32 of the dataset's manifest.json (which lists its shards' CRC-32s).
    #[serde(default)]
    pub dataset_manifest_crc32: String,
}

impl RunInfo {
    /// The `run.json` of the run that holds `path` (a run directory, or a checkpoint inside
    /// one), if there is one.
    pub fn find(path: &Path) -> Result<Option<RunInfo>> {
        let Some(p) = path
            .ancestors()
            .take(3)
            .map(|a| RunDir::new(a).run_json())
            .find(|p| p.exists())
        else {
            return Ok(None);
        };
        let text = std::fs::read_to_string(&p).map_err(|e| Error::io(&p, e))?;
        serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| Error::Config {
                path: p,
                message: e.to_string(),
            })
    }
}

impl RunInfo {
    /// A resumed run must go on with data of the simulator settings it started on (its
    /// `run.json`): a dataset of another resolution, action frame, scene or semantics is
    /// refused before anything is written.
    pub fn check_resume(
        rd: &RunDir,
        resuming: bool,
        spec: &crate::dataset::DatasetSpec,
    ) -> Result<()> {
        let p = rd.run_json();
        if resuming && p.exists() {
            let before: RunInfo = read_json(&p)?;
            let (a, b) = (&before.dataset_spec, spec);
            if a.sim != b.sim || a.sim_semantics != b.sim_semantics {
                /// The settings compared: the simulator's, and its semantics version.
                #[derive(Serialize)]
                struct Settings<'a> {
                    #[serde(flatten)]
                    sim: &'a SimConfig,
                    sim_semantics: u32,
                }
                let (sa, sb) = (
                    Settings {
                        sim: &a.sim,
                        sim_semantics: a.sim_semantics,
                    },
                    Settings {
                        sim: &b.sim,
                        sim_semantics: b.sim_semantics,
                    },
                );
                return Err(Error::Mismatch {
                    path: p,
                    what: "the dataset's simulator settings",
                    found: format!("{{{}}}", config_diff(&sa, &sb, true)),
                    expected: format!("{{{}}}", config_diff(&sa, &sb, false)),
                    hint: "resume on data of the settings the run started on, or use --force to start over",
                });
            }
        }
        Ok(())
    }

    /// Record what a run trains on (`run.json`).
    pub fn write(
        rd: &RunDir,
        dataset: &Path,
        spec: &crate::dataset::DatasetSpec,
        ctx: &Option<Arc<GpuContext>>,
    ) -> Result<()> {
        write_atomic(
            &rd.run_json(),
            serde_json::to_string_pretty(&RunInfo {
                dataset: dataset.to_path_buf(),
                dataset_spec: spec.clone(),
                device: device_name(ctx),
                grasplab_version: env!("CARGO_PKG_VERSION").into(),
                commit: crate::io::git_commit(),
                dataset_manifest_crc32: crate::dataset::crc32_file(
                    &dataset.join(crate::dataset::MANIFEST),
                )?
                .0,
            })
            .expect("json")
            .as_bytes(),
        )
    }
}

/// The layout of a training run's directory, in one place.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunDir(pub PathBuf);

impl RunDir {
    pub fn new(p: impl Into<PathBuf>) -> Self {
        RunDir(p.into())
    }
    pub fn path(&self) -> &Path {
        &self.0
    }
    /// The resolved training config.
    pub fn config(&self) -> PathBuf {
        self.0.join("config.toml")
    }
    /// The dataset and its spec, and the device.
    pub fn run_json(&self) -> PathBuf {
        self.0.join("run.json")
    }
    /// One CSV line per iteration.
    pub fn train_log(&self) -> PathBuf {
        self.0.join("train_log.csv")
    }
    /// One JSON line per evaluation.
    pub fn eval_log(&self) -> PathBuf {
        self.0.join("eval_log.jsonl")
    }
    /// [`TrainSummary`], written at the end.
    pub fn summary(&self) -> PathBuf {
        self.0.join("summary.json")
    }
    pub fn curve_png(&self) -> PathBuf {
        self.0.join("success_curve.png")
    }
    /// The latest checkpoint (online, target, Adam state, state.json).
    pub fn checkpoint(&self) -> PathBuf {
        self.0.join("checkpoints").join("latest")
    }
    /// Where `train.keep_checkpoints` keeps the checkpoint of iteration `it`.
    pub fn kept_checkpoint(&self, it: u64) -> PathBuf {
        self.0.join("checkpoints").join(format!("it{it:07}"))
    }
    /// The checkpoints `train.keep_checkpoints` kept, as (iteration, directory), by
    /// iteration (none where the run kept none).
    pub fn kept_checkpoints(&self) -> Vec<(u64, PathBuf)> {
        let mut v: Vec<(u64, PathBuf)> = std::fs::read_dir(self.0.join("checkpoints"))
            .into_iter()
            .flatten()
            .filter_map(|e| {
                let e = e.ok()?;
                let name = e.file_name().into_string().ok()?;
                let digits = name.strip_prefix("it")?;
                if digits.len() != 7 || !digits.bytes().all(|b| b.is_ascii_digit()) {
                    return None; // `latest`, or a copy in progress (`it0001000.tmp`)
                }
                Some((digits.parse().ok()?, e.path()))
            })
            .collect();
        v.sort();
        v
    }
    /// Copy `latest` to [`RunDir::kept_checkpoint`] (through a temporary directory, so a
    /// kept checkpoint is complete or absent).
    pub fn keep_checkpoint(&self, it: u64) -> Result<()> {
        let (src, dst) = (self.checkpoint(), self.kept_checkpoint(it));
        let tmp = dst.with_extension("tmp");
        let _ = std::fs::remove_dir_all(&tmp);
        crate::io::ensure_dir(&tmp)?;
        for e in std::fs::read_dir(&src).map_err(|e| Error::io(&src, e))? {
            let e = e.map_err(|e| Error::io(&src, e))?;
            let to = tmp.join(e.file_name());
            std::fs::copy(e.path(), &to).map_err(|err| Error::io(&to, err))?;
        }
        let _ = std::fs::remove_dir_all(&dst);
        std::fs::rename(&tmp, &dst).map_err(|e| Error::io(&dst, e))
    }
    /// Where the next checkpoint is written before it is swapped in.
    pub fn checkpoint_tmp(&self) -> PathBuf {
        self.0.join("checkpoints").join("latest.tmp")
    }
    /// The previous checkpoint during the swap (see [`RunDir::save_checkpoint_with`]).
    pub fn checkpoint_old(&self) -> PathBuf {
        self.0.join("checkpoints").join("latest.old")
    }

    /// Save the latest checkpoint without ever leaving a partial one: `save` writes its files
    /// into `latest.tmp` (removed again if the save fails, e.g. on a full disk), then the old
    /// checkpoint is moved to `latest.old`, the new one renamed into place, the old removed.
    pub fn save_checkpoint_with(&self, save: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
        let (ckpt, tmp, old) = (
            self.checkpoint(),
            self.checkpoint_tmp(),
            self.checkpoint_old(),
        );
        let _ = std::fs::remove_dir_all(&tmp);
        if let Err(e) = save(&tmp) {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
        let _ = std::fs::remove_dir_all(&old);
        if ckpt.exists() {
            std::fs::rename(&ckpt, &old).map_err(|e| Error::io(&ckpt, e))?;
        }
        std::fs::rename(&tmp, &ckpt).map_err(|e| Error::io(&ckpt, e))?;
        let _ = std::fs::remove_dir_all(&old);
        Ok(())
    }

    /// Finish a swap that a kill interrupted: with no `latest` but a `latest.old`, the old
    /// checkpoint is the latest complete one. Leftover `latest.tmp` is removed.
    pub fn recover_checkpoint(&self) -> Result<()> {
        let (ckpt, tmp, old) = (
            self.checkpoint(),
            self.checkpoint_tmp(),
            self.checkpoint_old(),
        );
        if !ckpt.exists() && old.join("state.json").exists() {
            std::fs::rename(&old, &ckpt).map_err(|e| Error::io(&old, e))?;
        }
        let _ = std::fs::remove_dir_all(&tmp);
        Ok(())
    }
    /// An experiment cell's failure record.
    pub fn failed(&self) -> PathBuf {
        self.0.join("failed.json")
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalPoint {
    pub iteration: u64,
    pub objects: ObjectSet,
    pub episodes: u64,
    pub successes: u64,
    pub gsr: f64,
    pub ci95: (f64, f64),
    pub mean_length: f64,
    pub seconds: f64,
}

/// The burn device for a run: the simulator's own wgpu device, or flex on the CPU.
pub fn burn_device(ctx: &Option<Arc<GpuContext>>) -> Result<Device> {
    match ctx {
        Some(c) => c.burn_device(),
        None => Ok(Device::flex()),
    }
}

/// Where the learner runs, in words (for logs and summaries).
pub fn device_name(ctx: &Option<Arc<GpuContext>>) -> String {
    ctx.as_ref()
        .map_or("cpu (flex)".to_string(), |c| c.info.name.clone())
}

/// One evaluation point of any policy: episode 0 of `episodes` fixed scenes of `sim`'s
/// scene with `objects` (global ids from [`EVAL_ENV_BASE`], the same scenes for every
/// learner and every evaluation), driven by `source`; `rec` records the rollout if given
/// (e.g. a [`crate::sim::video::VideoRecorder`] of its first episodes).
#[allow(clippy::too_many_arguments)]
pub fn eval_source(
    source: &dyn crate::sim::rollout::ActionSource,
    sim: &SimConfig,
    objects: ObjectSet,
    episodes: u32,
    seed: u64,
    iteration: u64,
    ctx: &Option<Arc<GpuContext>>,
    rec: Option<&mut dyn crate::sim::rollout::Recorder>,
) -> Result<EvalPoint> {
    let t0 = std::time::Instant::now();
    let mut s = sim.clone();
    s.objects = objects;
    let mut setup = SimSetup::new(s, PolicyKind::Random, seed);
    setup.env_base = EVAL_ENV_BASE;
    setup.auto_reset = false;
    setup.render = true;
    let mut env = crate::sim::AnySim::new(&setup, episodes, ctx.clone())?;
    let st = crate::sim::rollout::rollout(&mut env, source, rec)?;
    Ok(EvalPoint {
        iteration,
        objects,
        episodes: st.episodes,
        successes: st.successes,
        gsr: st.success_rate(),
        ci95: wilson95(st.successes, st.episodes),
        mean_length: st.mean_length(),
        seconds: t0.elapsed().as_secs_f64(),
    })
}

pub(crate) fn config_diff<T: Serialize>(a: &T, b: &T, left: bool) -> String {
    fn flat(v: &toml::Value, prefix: &str, out: &mut std::collections::BTreeMap<String, String>) {
        match v {
            toml::Value::Table(t) => {
                for (k, x) in t {
                    let key = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    flat(x, &key, out);
                }
            }
            other => {
                out.insert(prefix.to_string(), other.to_string());
            }
        }
    }
    let (mut fa, mut fb) = (Default::default(), Default::default());
    flat(&toml::Value::try_from(a).expect("toml"), "", &mut fa);
    flat(&toml::Value::try_from(b).expect("toml"), "", &mut fb);
    let keys: std::collections::BTreeSet<&String> = fa.keys().chain(fb.keys()).collect();
    let none = "(unset)".to_string();
    keys.into_iter()
        .filter(|k| fa.get(*k) != fb.get(*k))
        .map(|k| {
            let v = if left { fa.get(k) } else { fb.get(k) };
            format!("{k} = {}", v.unwrap_or(&none))
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// Keep the lines of a log that `keep` accepts for iteration `upto` (a resumed run's logs
/// end at its checkpoint; a line cut short by a kill or a full disk is dropped).
pub(crate) fn truncate_log(path: &Path, upto: u64, keep: impl Fn(&str, u64) -> bool) -> Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let kept: Vec<&str> = text.lines().filter(|l| keep(l, upto)).collect();
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    write_atomic(path, out.as_bytes())
}

/// An exclusive advisory lock on a run directory's `.lock` file, held for as long as a
/// process trains into the directory. The OS releases it when the process ends, however it
/// ends, so a killed run leaves no stale lock. A second process that opens the same run
/// (a `--resume` started while the first is still finishing, or two `experiment run`
/// workers without `--shard`) gets [`Error::Busy`] instead of interleaving checkpoints.
#[derive(Debug)]
pub struct RunLock {
    file: Option<std::fs::File>,
    path: PathBuf,
    /// The directory did not exist before the lock: dropped empty, it is removed again.
    created_dir: bool,
}

impl RunLock {
    /// Take the lock of run directory `out`, creating the directory if needed.
    pub fn acquire(out: &Path) -> Result<RunLock> {
        let created_dir = !out.exists();
        ensure_dir(out)?;
        let path = out.join(".lock");
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|e| Error::io(&path, e))?;
        match file.try_lock() {
            Ok(()) => Ok(RunLock {
                file: Some(file),
                path,
                created_dir,
            }),
            Err(std::fs::TryLockError::WouldBlock) => Err(Error::Busy {
                path: out.to_path_buf(),
            }),
            Err(std::fs::TryLockError::Error(e)) => Err(Error::io(&path, e)),
        }
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        drop(self.file.take());
        // A run that failed before writing anything leaves no directory behind.
        if self.created_dir
            && let Some(dir) = self.path.parent()
            && std::fs::read_dir(dir).is_ok_and(|d| {
                d.filter_map(|e| e.ok())
                    .all(|e| e.file_name() == std::ffi::OsStr::new(".lock"))
            })
        {
            let _ = std::fs::remove_file(&self.path);
            let _ = std::fs::remove_dir(dir);
        }
    }
}

/// Open a run directory for training: take its [`RunLock`] (held until the returned lock is
/// dropped), finish a checkpoint swap a kill interrupted, refuse a directory that holds a
/// run unless `resume` or `force`, and say whether a checkpoint is there to resume from.
pub fn open_run(out: &Path, resume: bool, force: bool) -> Result<(RunDir, bool, RunLock)> {
    let rd = RunDir::new(out);
    if rd.config().exists() && !resume && !force {
        return Err(Error::Occupied {
            path: out.to_path_buf(),
            holds: "a run".into(),
            hint: "use --resume to continue it or --force to start over",
        });
    }
    let lock = RunLock::acquire(out)?;
    if resume {
        rd.recover_checkpoint()?;
    }
    let resuming = resume && rd.checkpoint().join("state.json").exists();
    Ok((rd, resuming, lock))
}

/// A CSV log line to keep for `header`: the header, or a complete numeric row of an
/// iteration (first field) <= `upto`.
pub fn keep_row(header: &str, line: &str, upto: u64) -> bool {
    if line == header {
        return true;
    }
    let fields: Vec<&str> = line.split(',').collect();
    fields.len() == header.split(',').count()
        && fields.iter().all(|f| f.parse::<f64>().is_ok())
        && fields[0].parse::<u64>().is_ok_and(|i| i <= upto)
}

/// The run's train log (CSV with `header`) and evaluation log, opened for appending: cut
/// back to iteration `upto` when resuming, started afresh otherwise.
pub fn open_logs(
    rd: &RunDir,
    resuming: bool,
    upto: u64,
    header: &str,
) -> Result<(std::fs::File, std::fs::File)> {
    let (csv, evl) = (rd.train_log(), rd.eval_log());
    if resuming {
        truncate_log(&csv, upto, |l, u| keep_row(header, l, u))?;
        truncate_log(&evl, upto, keep_eval)?;
    } else {
        write_atomic(&csv, format!("{header}\n").as_bytes())?;
        write_atomic(&evl, b"")?;
    }
    let open = |p: &Path| {
        std::fs::OpenOptions::new()
            .append(true)
            .open(p)
            .map_err(|e| Error::io(p, e))
    };
    Ok((open(&csv)?, open(&evl)?))
}

// The checkpoint and JSON I/O every learner shares lives in `super::nets` (so an algorithm
// needs no import from this harness to save itself); re-exported here, where callers look.
pub use super::nets::{
    load_net, load_optim, read_json, read_state, record_error, save_net, save_optim,
};

/// An eval-log line to keep: a complete JSON record of an iteration <= `upto`.
pub(crate) fn keep_eval(line: &str, upto: u64) -> bool {
    eval_iter(line).is_some_and(|i| i <= upto)
}

fn eval_iter(line: &str) -> Option<u64> {
    serde_json::from_str::<serde_json::Value>(line).ok()?["iteration"].as_u64()
}

/// Draw the success-rate curve(s) with their 95% intervals.
pub fn plot_curve(path: &Path, title: &str, points: &[EvalPoint]) -> Result<()> {
    use crate::plot::{Frame, band_line, unit_chart};
    use plotters::style::{BLUE, Color, RED};
    let xmax = points.iter().map(|p| p.iteration).max().unwrap_or(1).max(1) as f64;
    let frame = Frame {
        size: (900, 540),
        caption: title,
        caption_font: 22,
        x: 0.0..xmax,
        x_desc: "training iteration",
        y_desc: "grasp success rate",
    };
    unit_chart(path, &frame, |chart| {
        for (set, colour) in [(ObjectSet::Train, BLUE), (ObjectSet::Test, RED)] {
            let pts: Vec<(f64, f64, f64, f64)> = points
                .iter()
                .filter(|p| p.objects == set)
                .map(|p| (p.iteration as f64, p.gsr, p.ci95.0, p.ci95.1))
                .collect();
            if pts.is_empty() {
                continue;
            }
            band_line(
                chart,
                &pts,
                colour.to_rgba(),
                format!("{set:?} objects (95% Wilson band)"),
            )?;
        }
        Ok(())
    })
}

/// AUGSRC, CV and the final and best GSR of one object set's evaluation curve.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct CurveSummary {
    pub points: usize,
    pub augsrc: f64,
    pub cv: f64,
    pub final_gsr: Option<f64>,
    pub best_gsr: Option<f64>,
    pub best_iteration: Option<u64>,
}

/// The evaluation points of an `eval_log.jsonl` text (incomplete lines are skipped).
pub fn parse_eval_points(text: &str) -> Vec<EvalPoint> {
    text.lines()
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).ok()?;
            Some(EvalPoint {
                iteration: v["iteration"].as_u64()?,
                objects: serde_json::from_value(v["objects"].clone()).ok()?,
                episodes: v["episodes"].as_u64()?,
                successes: v["successes"].as_u64()?,
                gsr: v["gsr"].as_f64()?,
                ci95: (v["ci95"][0].as_f64()?, v["ci95"][1].as_f64()?),
                mean_length: v["mean_length"].as_f64()?,
                seconds: v["seconds"].as_f64()?,
            })
        })
        .collect()
}

/// AUGSRC, CV, final and best GSR of one object set's points.
pub fn curve_summary(points: &[EvalPoint], set: ObjectSet) -> CurveSummary {
    let c: Vec<f64> = points
        .iter()
        .filter(|p| p.objects == set)
        .map(|p| p.gsr)
        .collect();
    let best = points
        .iter()
        .filter(|p| p.objects == set)
        .max_by(|a, b| a.gsr.total_cmp(&b.gsr));
    CurveSummary {
        points: c.len(),
        augsrc: augsrc(&c),
        cv: cv(&c),
        final_gsr: c.last().copied(),
        best_gsr: best.map(|p| p.gsr),
        best_iteration: best.map(|p| p.iteration),
    }
}

/// The checkpoint directory of `path`: a checkpoint itself, or a run's `checkpoints/latest`.
pub fn checkpoint_dir(path: &Path) -> PathBuf {
    if path.join("state.json").exists() {
        path.to_path_buf()
    } else {
        RunDir::new(path).checkpoint()
    }
}

/// AUGSRC (paper eq. 17): mean of the success-rate curve x 100.
pub fn augsrc(curve: &[f64]) -> f64 {
    if curve.is_empty() {
        return 0.0;
    }
    100.0 * curve.iter().sum::<f64>() / curve.len() as f64
}

/// CV (paper eq. 18): sample standard deviation / mean x 100.
pub fn cv(curve: &[f64]) -> f64 {
    let n = curve.len();
    if n < 2 {
        return 0.0;
    }
    let m = curve.iter().sum::<f64>() / n as f64;
    if m == 0.0 {
        return 0.0;
    }
    let var = curve.iter().map(|y| (y - m) * (y - m)).sum::<f64>() / (n as f64 - 1.0);
    100.0 * var.sqrt() / m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_lock_refuses_a_second_writer_and_leaves_no_empty_directory() {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("run");
        let first = RunLock::acquire(&out).unwrap();
        assert!(out.join(".lock").exists());
        // a second holder (another open file, as another process would have) is refused
        let err = RunLock::acquire(&out).unwrap_err();
        assert!(matches!(err, Error::Busy { .. }), "{err}");
        assert!(err.to_string().contains("another process"), "{err}");
        assert!(open_run(&out, true, false).is_err_and(|e| matches!(e, Error::Busy { .. })));
        drop(first);
        // nothing was written: the directory the lock created is gone again
        assert!(!out.exists());
        // a directory that holds output keeps it, and its lock can be taken again
        let l = RunLock::acquire(&out).unwrap();
        std::fs::write(out.join("config.toml"), "x").unwrap();
        drop(l);
        assert!(out.join("config.toml").exists());
        let (_, resuming, _l) = open_run(&out, true, false).unwrap();
        assert!(!resuming, "no checkpoint to resume from");
        // without --resume the occupied directory is still refused, lock or not
        let e = open_run(&out, false, false).unwrap_err();
        assert!(matches!(e, Error::Occupied { .. }), "{e}");
    }
}
