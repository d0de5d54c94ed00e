//! QT-Opt in the training harness ([`super::super::harness`]): the minibatch stream, the
//! [`Learner`] that `grasplab train` drives, and the loaders that act with a trained run
//! (`eval`, `diagnose`, `heatmap`).

use super::{QtOpt, StepStats, TrainConfig, TrainFile, check_mirror_frame};
use crate::config::{ObjectSet, SimConfig};
use crate::dataset::{Batch, DatasetReader};
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::learner::Algorithm;
use crate::learner::harness::{
    Cadence, Learner, Logged, Start, TrainOpts, TrainSummary, check_same_config, fit,
};
use crate::learner::run::{EvalPoint, burn_device, checkpoint_dir, eval_source};
use crate::sim::rollout::Recorder;
use burn::tensor::Device;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The host minibatch of iteration `it`: `batch` uniform transitions from a stream keyed by
/// (seed, it), so any iteration's batch can be drawn ahead of time, on any thread.
pub fn minibatch(data: &DatasetReader, cfg: &TrainConfig, it: u64) -> Batch {
    use rand::SeedableRng;
    let key = cfg.seed ^ it.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    let mut rng = rand::rngs::StdRng::seed_from_u64(key);
    data.sample_nstep(cfg.batch_size, cfg.nstep, cfg.gamma, &mut rng)
}

/// Minibatches of consecutive iterations, gathered one step ahead on a background thread
/// while the current step computes (the gather is memory-bound and single-threaded, and the
/// step leaves part of a core idle). Results are the same as [`minibatch`] in sequence. The
/// thread stops when the prefetcher is dropped.
pub struct Prefetcher {
    rx: std::sync::mpsc::Receiver<(u64, Batch)>,
    next: u64,
    data: Arc<DatasetReader>,
    cfg: TrainConfig,
}

impl Prefetcher {
    /// Start gathering `cfg`'s minibatches of `data` from iteration `start`.
    pub fn start(data: Arc<DatasetReader>, cfg: &TrainConfig, start: u64) -> Self {
        let (tx, rx) = std::sync::mpsc::sync_channel::<(u64, Batch)>(1);
        let (d, c) = (data.clone(), cfg.clone());
        std::thread::spawn(move || {
            let mut it = start;
            // stops when the receiver is dropped
            while tx.send((it, minibatch(&d, &c, it))).is_ok() {
                it += 1;
            }
        });
        Prefetcher {
            rx,
            next: start,
            data,
            cfg: cfg.clone(),
        }
    }

    /// The host batch of iteration `it` (normally the next one in sequence).
    pub fn get(&mut self, it: u64) -> Batch {
        if it == self.next
            && let Ok((got, b)) = self.rx.recv()
            && got == it
        {
            self.next += 1;
            return b;
        }
        // out of sequence (or the thread stopped): draw it here
        minibatch(&self.data, &self.cfg, it)
    }
}

/// The train log's columns: [`StepStats`] in order.
const LOG_HEADER: &str = "iteration,loss,bellman_loss,cql_loss,td_error,q_data,q_sampled,cql_gap,target,lr,step_ms,cql_alpha";

fn csv_line(s: &StepStats) -> String {
    format!(
        "{},{},{},{},{},{},{},{},{},{},{:.3},{}",
        s.iteration,
        s.loss,
        s.bellman_loss,
        s.cql_loss,
        s.td_error,
        s.q_data,
        s.q_sampled,
        s.cql_gap,
        s.target,
        s.lr,
        s.step_ms,
        s.cql_alpha
    )
}

/// QT-Opt on an offline dataset, as the harness drives it.
pub struct QtOptRun {
    pub q: QtOpt,
    prefetch: Prefetcher,
    sim: SimConfig,
    ctx: Option<Arc<GpuContext>>,
}

impl QtOptRun {
    /// A fresh learner, or the run's checkpoint when resuming (which must have been trained
    /// with `file`, up to its iteration count: a resumed run may be extended).
    pub fn start(file: TrainFile, s: Start) -> Result<Self> {
        let data = s.data("QT-Opt")?;
        let sim = data.sim.clone();
        check_mirror_frame(&file, sim.action_frame)?;
        let (res, t_max) = (sim.resolution as usize, sim.t_max);
        let mut q = if s.resuming {
            let q = QtOpt::load(&s.checkpoint, res, t_max, &s.dev)?;
            q.check_frame(sim.action_frame, &s.checkpoint)?;
            q
        } else {
            let mut q = QtOpt::new(file.clone(), res, t_max, &s.dev)?;
            q.action_frame = sim.action_frame;
            q
        };
        let mut same = q.file.clone();
        same.train.iterations = file.train.iterations;
        check_same_config(&s.checkpoint, "the training config", &same, &file)?;
        q.file.train.iterations = file.train.iterations;
        let prefetch = Prefetcher::start(data, &q.file.train, q.iteration);
        Ok(QtOptRun {
            q,
            prefetch,
            sim,
            ctx: s.ctx,
        })
    }
}

impl Learner for QtOptRun {
    fn algorithm(&self) -> Algorithm {
        Algorithm::Qtopt
    }
    fn command(&self) -> &'static str {
        "train"
    }
    fn title(&self) -> String {
        self.q.file.train.paper_name()
    }
    fn config_toml(&self) -> String {
        toml::to_string_pretty(&self.q.file).expect("toml")
    }
    fn cadence(&self) -> Cadence {
        let t = &self.q.file.train;
        Cadence {
            iterations: t.iterations,
            eval_every: t.eval_every,
            eval_episodes: t.eval_episodes,
            test_objects: t.eval_test_objects,
            test_every: t.eval_test_every,
            checkpoint_every: t.checkpoint_every,
            keep_checkpoints: t.keep_checkpoints,
        }
    }
    fn iteration(&self) -> u64 {
        self.q.iteration
    }
    fn log_header(&self) -> &'static str {
        LOG_HEADER
    }
    fn train_iteration(&mut self) -> Result<Logged> {
        let batch = self
            .prefetch
            .get(self.q.iteration)
            .into_tensors(&self.q.dev);
        let st = self.q.step(&batch);
        Ok(Logged {
            row: Some(csv_line(&st)),
            loss: st.loss,
            message: Some(format!(
                "loss {:.4} q_data {:.3} gap {:.3}",
                st.loss, st.q_data, st.cql_gap
            )),
        })
    }
    fn evaluate(&self, objects: ObjectSet) -> Result<EvalPoint> {
        let t = &self.q.file.train;
        eval_point(
            &self.q,
            &self.sim,
            objects,
            t.eval_episodes,
            t.seed,
            &self.ctx,
            None,
        )
    }
    fn save(&self, dir: &Path) -> Result<()> {
        self.q.save(dir)
    }
    fn details(
        &self,
        _: crate::learner::harness::Ran,
    ) -> (serde_json::Map<String, serde_json::Value>, String) {
        let t = &self.q.file.train;
        let mut m = serde_json::Map::new();
        m.insert(
            "maximizer".into(),
            serde_json::to_value(t.maximizer).expect("json"),
        );
        m.insert("cql_alpha".into(), t.cql_alpha.into());
        (m, String::new())
    }
}

/// `grasplab train`: QT-Opt with the paper's protocol; returns the summary (also written to
/// RUN/summary.json).
pub fn train(
    file: TrainFile,
    opts: &TrainOpts,
    ctx: Option<Arc<GpuContext>>,
) -> Result<TrainSummary> {
    file.validate()?;
    fit(opts, ctx, |s| QtOptRun::start(file, s))
}

/// One evaluation point of a QT-Opt learner's greedy policy ([`eval_source`]), its rollout
/// recorded by `rec` if given (`eval --video`).
pub fn eval_point(
    q: &QtOpt,
    sim: &SimConfig,
    objects: ObjectSet,
    episodes: u32,
    seed: u64,
    ctx: &Option<Arc<GpuContext>>,
    rec: Option<&mut dyn Recorder>,
) -> Result<EvalPoint> {
    let net = q.policy_net();
    let policy = crate::learner::eval::Greedy {
        net: &net,
        maxi: &q.act_maxi,
        dev: &q.dev,
        seed: seed ^ 0xe7a1,
        id_base: Some(0),
        checkpoint: None,
        mirror_average: q.file.act.mirror_average,
        skip_idle: true,
    };
    eval_source(&policy, sim, objects, episodes, seed, q.iteration, ctx, rec)
}

/// Load the learner of `ckpt` (a run or checkpoint directory) to act in a simulator set up
/// as `sim`: its resolution, episode length and action frame must be the checkpoint's.
/// Returns the learner and its checkpoint directory.
pub fn load_checkpoint(ckpt: &Path, sim: &SimConfig, dev: &Device) -> Result<(QtOpt, PathBuf)> {
    let dir = checkpoint_dir(ckpt);
    let algorithm = Algorithm::of_checkpoint(&dir)?;
    if algorithm != Algorithm::Qtopt {
        return Err(Error::Mismatch {
            path: dir,
            what: "the checkpoint's algorithm",
            found: algorithm.name().into(),
            expected: "qtopt".into(),
            hint: "this command acts with QT-Opt's search over a Q-network; a DrQ-v2 or DT run's evaluations are in its eval_log.jsonl, and `collect --policy-checkpoint` acts with a DrQ-v2 actor",
        });
    }
    let q = QtOpt::load(&dir, sim.resolution as usize, sim.t_max, dev)?;
    q.check_frame(sim.action_frame, &dir)?;
    Ok((q, dir))
}

/// [`load_checkpoint`] acting with `act` (eval's search flags) over the checkpoint's `[act]`.
pub fn load_acting(
    ckpt: &Path,
    sim: &SimConfig,
    act: Option<super::ActConfig>,
    dev: &Device,
) -> Result<QtOpt> {
    let (mut q, _) = load_checkpoint(ckpt, sim, dev)?;
    if let Some(a) = act {
        q.set_act(q.file.act.overridden_by(a))?;
    }
    Ok(q)
}

/// `grasplab eval`: a checkpoint in the simulator, its rollout recorded by `rec` if given.
#[allow(clippy::too_many_arguments)]
pub fn eval_checkpoint(
    ckpt: &Path,
    sim: &SimConfig,
    objects: ObjectSet,
    episodes: u32,
    seed: u64,
    act: Option<super::ActConfig>,
    ctx: Option<Arc<GpuContext>>,
    rec: Option<&mut dyn Recorder>,
) -> Result<EvalPoint> {
    let q = load_acting(ckpt, sim, act, &burn_device(&ctx)?)?;
    eval_point(&q, sim, objects, episodes, seed, &ctx, rec)
}
