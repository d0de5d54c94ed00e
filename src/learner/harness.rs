//! The training harness: one loop for every learner.
//!
//! What differs between algorithms is the [`Learner`] trait: build from a config (and, on
//! resume, from a checkpoint), one training iteration (its SGD steps on minibatches, and for
//! an online learner its env step), act for evaluation, save its state. Everything a run
//! shares is [`fit`]: the run directory and its lock, the resume checks against the
//! checkpoint and the dataset, the resolved config next to the output, the train log (CSV),
//! the evaluation log (JSONL) and the same numbers as TensorBoard events
//! (`events.out.tfevents.*` in the run directory, so `tensorboard --logdir EXP` compares an
//! experiment's cells), the evaluation cadence over train and test objects,
//! atomic checkpoints, the success-rate curve, the summary and the progress bar.
//!
//! Adding an algorithm is one file that implements [`Learner`] plus one arm of
//! [`super::Algorithm`] (docs/architecture.md walks through it).

use super::Algorithm;
use super::run::{
    EvalPoint, RunDir, RunInfo, burn_device, curve_summary, device_name, open_logs, open_run,
    parse_eval_points, plot_curve,
};
use crate::config::ObjectSet;
use crate::dataset::DatasetReader;
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::io::write_atomic;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Where a run trains and how it starts: the options every `train` command shares.
#[derive(Clone, Debug)]
pub struct TrainOpts {
    /// The offline dataset (none for an online learner, which collects its own).
    pub dataset: Option<PathBuf>,
    /// The run directory.
    pub out: PathBuf,
    /// Continue from the run's last checkpoint (exactly: the same numbers as an unbroken
    /// run), or start if there is none.
    pub resume: bool,
    /// Start over in a directory that holds a run.
    pub force: bool,
    /// Show a progress bar on stderr.
    pub progress: bool,
}

impl TrainOpts {
    /// A fresh offline run of `dataset` into `out`, without a progress bar.
    pub fn offline(dataset: impl Into<PathBuf>, out: impl Into<PathBuf>) -> Self {
        TrainOpts {
            dataset: Some(dataset.into()),
            out: out.into(),
            resume: false,
            force: false,
            progress: false,
        }
    }

    /// A fresh online run into `out`, without a progress bar.
    pub fn online(out: impl Into<PathBuf>) -> Self {
        TrainOpts {
            dataset: None,
            ..TrainOpts::offline(PathBuf::new(), out)
        }
    }
}

/// How long a learner trains and how often the harness evaluates and checkpoints it (from
/// the learner's config).
#[derive(Clone, Copy, Debug)]
pub struct Cadence {
    /// Iterations of the whole run.
    pub iterations: u64,
    /// Evaluate at iteration 0, every `eval_every` iterations and at the end (0: never).
    pub eval_every: u64,
    pub eval_episodes: u32,
    /// Evaluate on the test objects too.
    pub test_objects: bool,
    /// Test objects only at multiples of this and at the end (0: at every evaluation).
    pub test_every: u64,
    /// Checkpoint every this many iterations (0: only at the end).
    pub checkpoint_every: u64,
    /// Keep a copy of every checkpoint (`checkpoints/it_N`), not only the latest.
    pub keep_checkpoints: bool,
}

/// What one training iteration reports to the harness.
#[derive(Clone, Debug, Default)]
pub struct Logged {
    /// The train-log row of this iteration (the learner's own columns, in the order of its
    /// [`Learner::log_header`]); none where the learner logs more sparsely.
    pub row: Option<String>,
    /// The loss the harness checks: a non-finite one stops the run as diverged.
    pub loss: f32,
    /// What the progress bar shows.
    pub message: Option<String>,
}

/// What the harness hands a learner to build itself from.
pub struct Start<'a> {
    /// The run directory (its config is written by the harness after the build).
    pub rd: &'a RunDir,
    /// True where the run goes on from `rd`'s checkpoint.
    pub resuming: bool,
    /// The checkpoint to resume from.
    pub checkpoint: PathBuf,
    /// The burn device: the simulator's wgpu device, or flex on the CPU.
    pub dev: Device,
    pub ctx: Option<Arc<GpuContext>>,
    /// The offline dataset, opened (shared with a learner's prefetch thread).
    pub data: Option<Arc<DatasetReader>>,
    pub dataset: Option<&'a Path>,
}

impl Start<'_> {
    /// The offline dataset, or an error naming the learner that needs one.
    pub fn data(&self, learner: &str) -> Result<Arc<DatasetReader>> {
        self.data
            .clone()
            .ok_or_else(|| Error::Other(format!("{learner} trains offline: it needs a dataset")))
    }
}

/// What the harness knows of the invocation when the learner adds its own summary figures.
#[derive(Clone, Copy, Debug)]
pub struct Ran {
    /// Iterations this invocation trained (0 for a resume of a finished run).
    pub iterations: u64,
    /// Wall time of this invocation's loop (training and evaluation), seconds.
    pub loop_seconds: f64,
}

/// One algorithm, as the harness drives it.
pub trait Learner {
    /// Which learner this is (written to the summary; checkpoints name it in state.json).
    fn algorithm(&self) -> Algorithm;
    /// The command that trains it, for the summary (`train`, `dt train`, ...).
    fn command(&self) -> &'static str;
    /// The learner's name in the curve's title and the summary, e.g. `QT-Opt(PSO)+Regular`.
    fn title(&self) -> String;
    /// The resolved config, as the run's `config.toml`.
    fn config_toml(&self) -> String;
    fn cadence(&self) -> Cadence;
    /// Iterations trained so far.
    fn iteration(&self) -> u64;
    /// The train log's CSV header.
    fn log_header(&self) -> &'static str;
    /// Train one iteration.
    fn train_iteration(&mut self) -> Result<Logged>;
    /// One evaluation point of the learner's evaluation policy on `objects` (the fixed
    /// evaluation scenes of [`super::run::eval_source`]).
    fn evaluate(&self, objects: ObjectSet) -> Result<EvalPoint>;
    /// Write the whole training state into the (empty) checkpoint directory `dir`.
    fn save(&self, dir: &Path) -> Result<()>;
    /// The learner's own summary figures (flattened into summary.json) and a clause of words
    /// for the printed summary.
    fn details(&self, _ran: Ran) -> (serde_json::Map<String, serde_json::Value>, String) {
        (serde_json::Map::new(), String::new())
    }
    /// Draw the run's curve from its evaluation points; returns the picture's path.
    fn plot(&self, rd: &RunDir, title: &str, points: &[EvalPoint]) -> Result<PathBuf> {
        let png = rd.curve_png();
        plot_curve(&png, title, points)?;
        Ok(png)
    }
}

/// What every training command reports, and writes to RUN/summary.json.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainSummary {
    pub command: String,
    #[serde(default)]
    pub algorithm: Algorithm,
    /// The learner, in the paper's words.
    #[serde(default)]
    pub title: String,
    pub out: PathBuf,
    #[serde(default)]
    pub dataset: Option<PathBuf>,
    /// Iterations trained so far (the checkpoint's).
    pub iterations: u64,
    pub train: super::run::CurveSummary,
    pub test: super::run::CurveSummary,
    #[serde(default)]
    pub wall_seconds: f64,
    #[serde(default)]
    pub train_seconds: f64,
    #[serde(default)]
    pub eval_seconds: f64,
    pub ms_per_iteration: f64,
    pub device: String,
    #[serde(default)]
    pub curve_png: Option<PathBuf>,
    #[serde(default)]
    pub checkpoint: PathBuf,
    /// The learner's clause of the printed summary.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub note: String,
    /// The learner's own figures ([`Learner::details`]), e.g. QT-Opt's `maximizer`, online
    /// DrQ-v2's `env_steps_per_s`.
    #[serde(flatten)]
    pub details: serde_json::Map<String, serde_json::Value>,
}

impl TrainSummary {
    /// Read RUN/summary.json.
    pub fn load(run: &Path) -> Result<Self> {
        super::nets::read_json(&RunDir::new(run).summary())
    }

    /// One of the learner's own figures, as a number.
    pub fn number(&self, key: &str) -> Option<f64> {
        self.details.get(key).and_then(|v| v.as_f64())
    }
}

impl std::fmt::Display for TrainSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let gsr = |g: Option<f64>| g.map_or("-".to_string(), |v| format!("{v:.2}"));
        write!(
            f,
            "{}: trained {} iterations ({:.1} ms/iteration on {}); train objects: AUGSRC {:.1}, CV {:.1}, final GSR {}; test objects: AUGSRC {:.1}",
            self.title,
            self.iterations,
            self.ms_per_iteration,
            self.device,
            self.train.augsrc,
            self.train.cv,
            gsr(self.train.final_gsr),
            self.test.augsrc,
        )?;
        if !self.note.is_empty() {
            write!(f, "; {}", self.note)?;
        }
        write!(f, "; results in {}", self.out.display())
    }
}

/// Milliseconds per iteration of the `iterations` this process trained in `train_secs`. A
/// resume with nothing left to train keeps the `ms_per_iteration` of the summary it
/// replaces (0 if there is none), instead of reporting 0.
pub fn ms_per_iteration(run: &RunDir, train_secs: f64, iterations: u64) -> f64 {
    if iterations > 0 {
        return 1e3 * train_secs / iterations as f64;
    }
    std::fs::read_to_string(run.summary())
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["ms_per_iteration"].as_f64())
        .unwrap_or(0.0)
}

/// The file name of a dataset path, for titles.
fn dataset_name(p: &Path) -> String {
    p.file_name().map_or_else(
        || p.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// Train the learner that `build` makes, with the protocol every learner shares; returns
/// the summary (also written to RUN/summary.json). `build` is called once the run directory
/// is locked and, on resume, checked; it loads the checkpoint and refuses one of another
/// config. Bad configs are refused by the caller before this, so they leave no output.
pub fn fit<L: Learner>(
    opts: &TrainOpts,
    ctx: Option<Arc<GpuContext>>,
    build: impl FnOnce(Start) -> Result<L>,
) -> Result<TrainSummary> {
    let data = match &opts.dataset {
        Some(p) => Some(Arc::new(DatasetReader::open(p)?)),
        None => None,
    };
    let dev = burn_device(&ctx)?;
    let (rd, resuming, _lock) = open_run(&opts.out, opts.resume, opts.force)?;
    if let Some(d) = &data {
        RunInfo::check_resume(&rd, resuming, &d.manifest.spec)?;
    }
    let mut l = build(Start {
        rd: &rd,
        resuming,
        checkpoint: rd.checkpoint(),
        dev,
        ctx: ctx.clone(),
        data: data.clone(),
        dataset: opts.dataset.as_deref(),
    })?;
    write_atomic(&rd.config(), l.config_toml().as_bytes())?;
    if let (Some(d), Some(p)) = (&data, &opts.dataset) {
        RunInfo::write(&rd, p, &d.manifest.spec, &ctx)?;
    }
    let c = l.cadence();
    let (csv_path, eval_path) = (rd.train_log(), rd.eval_log());
    let (mut csv, mut evl) = open_logs(&rd, resuming, l.iteration(), l.log_header())?;
    // a fresh run starts its events afresh; a resumed one adds a file (TensorBoard drops the
    // orphaned steps after the checkpoint when it reads the lower step that follows)
    if !resuming {
        for f in crate::tensorboard::event_files(rd.path()) {
            std::fs::remove_file(&f).map_err(|e| Error::io(&f, e))?;
        }
    }
    let mut tb = crate::tensorboard::EventWriter::create(rd.path())?;
    let header = l.log_header();
    let pb = crate::io::progress_bar(c.iterations, "it", opts.progress);
    pb.set_position(l.iteration());
    let (mut train_secs, mut eval_secs) = (0.0, 0.0);
    let mut evaluate =
        |l: &L, evl: &mut std::fs::File, tb: &mut crate::tensorboard::EventWriter| -> Result<f64> {
            let t = std::time::Instant::now();
            let it = l.iteration();
            // test objects at every evaluation, or every test_every and at the end
            let test_now = c.test_objects
                && (c.test_every == 0 || it.is_multiple_of(c.test_every) || it == c.iterations);
            let mut train_gsr = f64::NAN;
            for set in [ObjectSet::Train, ObjectSet::Test] {
                if set == ObjectSet::Test && !test_now {
                    continue;
                }
                let p = l.evaluate(set)?;
                writeln!(evl, "{}", serde_json::to_string(&p).expect("json"))
                    .map_err(|e| Error::io(&eval_path, e))?;
                let name = format!("{set:?}").to_lowercase();
                tb.scalars(
                    it,
                    &[
                        (format!("eval/{name}/gsr"), p.gsr as f32),
                        (format!("eval/{name}/mean_length"), p.mean_length as f32),
                    ],
                )?;
                if set == ObjectSet::Train {
                    train_gsr = p.gsr;
                }
            }
            eval_secs += t.elapsed().as_secs_f64();
            Ok(train_gsr)
        };
    let t_start = std::time::Instant::now();
    let start_it = l.iteration();
    let mut last_gsr = f64::NAN;
    if l.iteration() == 0 && c.eval_every > 0 {
        last_gsr = evaluate(&l, &mut evl, &mut tb)?;
    }
    while l.iteration() < c.iterations {
        let t = std::time::Instant::now();
        let logged = l.train_iteration()?;
        train_secs += t.elapsed().as_secs_f64();
        let it = l.iteration();
        if let Some(row) = &logged.row {
            writeln!(csv, "{row}").map_err(|e| Error::io(&csv_path, e))?;
            tb.csv_row(header, row)?;
        }
        if !logged.loss.is_finite() {
            return Err(Error::Diverged {
                iteration: it,
                loss: logged.loss,
                log: csv_path.clone(),
            });
        }
        if c.eval_every > 0 && (it.is_multiple_of(c.eval_every) || it == c.iterations) {
            last_gsr = evaluate(&l, &mut evl, &mut tb)?;
        }
        if (c.checkpoint_every > 0 && it.is_multiple_of(c.checkpoint_every)) || it == c.iterations {
            csv.flush().map_err(|e| Error::io(&csv_path, e))?;
            evl.flush().map_err(|e| Error::io(&eval_path, e))?;
            rd.save_checkpoint_with(|d| l.save(d))?;
            if c.keep_checkpoints {
                rd.keep_checkpoint(it)?;
            }
        }
        pb.set_position(it);
        if let Some(m) = &logged.message {
            pb.set_message(format!("{m} GSR {last_gsr:.2}"));
        }
    }
    pb.finish_and_clear();
    drop(csv);
    drop(evl);
    let loop_seconds = t_start.elapsed().as_secs_f64();
    let ran = Ran {
        iterations: l.iteration() - start_it,
        loop_seconds,
    };
    summarize(&l, opts, &ctx, &rd, ran, (train_secs, eval_secs))
}

/// The summary of a finished `fit`: the curves of the whole evaluation log (points before a
/// resume included), the curve picture, the learner's own figures and the timings; written
/// to RUN/summary.json.
fn summarize<L: Learner>(
    l: &L,
    opts: &TrainOpts,
    ctx: &Option<Arc<GpuContext>>,
    rd: &RunDir,
    ran: Ran,
    (train_secs, eval_secs): (f64, f64),
) -> Result<TrainSummary> {
    let eval_path = rd.eval_log();
    let text = std::fs::read_to_string(&eval_path).map_err(|e| Error::io(&eval_path, e))?;
    let points = parse_eval_points(&text);
    let title = match &opts.dataset {
        Some(d) => format!("{} on {}", l.title(), dataset_name(d)),
        None => l.title(),
    };
    let curve_png = l
        .plot(rd, &title, &points)
        .inspect_err(|e| eprintln!("warning: curve not drawn: {e}"))
        .ok();
    let (details, note) = l.details(ran);
    let summary = TrainSummary {
        command: l.command().into(),
        algorithm: l.algorithm(),
        title: l.title(),
        out: opts.out.clone(),
        dataset: opts.dataset.clone(),
        iterations: l.iteration(),
        train: curve_summary(&points, ObjectSet::Train),
        test: curve_summary(&points, ObjectSet::Test),
        wall_seconds: ran.loop_seconds,
        train_seconds: train_secs,
        eval_seconds: eval_secs,
        ms_per_iteration: ms_per_iteration(rd, train_secs, ran.iterations),
        device: device_name(ctx),
        curve_png,
        checkpoint: rd.checkpoint(),
        note,
        details,
    };
    write_atomic(
        &rd.summary(),
        serde_json::to_string_pretty(&summary)
            .expect("json")
            .as_bytes(),
    )?;
    Ok(summary)
}

/// Refuse to resume a checkpoint trained with another config: `found` is the checkpoint's
/// config and `expected` the one asked for (both with the keys a resume may change, such as
/// the iteration count, already made equal). The message lists the keys that differ.
pub fn check_same_config<T: Serialize + PartialEq>(
    checkpoint: &Path,
    what: &'static str,
    found: &T,
    expected: &T,
) -> Result<()> {
    if found == expected {
        return Ok(());
    }
    Err(Error::Mismatch {
        path: checkpoint.to_path_buf(),
        what,
        found: format!("{{{}}}", super::run::config_diff(found, expected, true)),
        expected: format!("{{{}}}", super::run::config_diff(found, expected, false)),
        hint: "resume with the same config, or use --force to start over",
    })
}
