//! `bench train`: the cost of one QT-Opt SGD step, by phase, measured on
//! [`QtOpt::step_profiled`] (the training step itself, with a device sync after each phase).
//! `benches/train.rs` and the CLI both call [`bench_train`].

use super::qnet::ConvImpl;
use super::qtopt::{Prefetcher, QtOpt, StepPhases, TrainFile};
use super::transfer::{TransferRate, Transfers};
use crate::bench::{page_faults, peak_rss_bytes};
use crate::dataset::DatasetReader;
use crate::error::{Error, Result};
use burn::tensor::Device;
use serde::Serialize;
use std::sync::Arc;
use std::time::Instant;

/// One configuration's measurement of QT-Opt's step: the [`UpdateRate`] fields (sampling:
/// waiting for the minibatch, gathered ahead on a second thread, and its upload) and more.
#[derive(Clone, Debug, Serialize)]
pub struct TrainRate {
    #[serde(flatten)]
    pub rate: UpdateRate,
    /// The step's phases, ms per step (mean).
    pub phases: StepPhases,
    /// Minor page faults per measured step.
    pub minor_faults_per_step: f64,
    /// What one measured step (its minibatch upload included) moves between host memory and
    /// the device, and the kernels it launches on the wgpu path ([`Transfers`]).
    pub transfers_per_step: TransferRate,
}

/// What `bench train` reports.
#[derive(Clone, Debug, Serialize)]
pub struct TrainBench {
    pub command: &'static str,
    pub device: String,
    /// Where it ran: the machine and the commit (a record under results/bench with
    /// `bench train --record`).
    pub machine: crate::experiment::Machine,
    pub commit: String,
    /// rayon threads (the flex backend's and the conv kernels' pool).
    pub threads: usize,
    pub batch: usize,
    pub steps: u32,
    pub maximizer: String,
    pub cql_alpha: f32,
    pub resolution: usize,
    /// The configuration asked for (the default: the fast conv).
    pub main: TrainRate,
    /// burn's own conv2d in the same process, when `--baseline` was given.
    pub baseline: Option<TrainRate>,
    /// baseline ms per step / main ms per step.
    pub speedup_vs_baseline: Option<f64>,
    /// Peak resident memory of the process (VmHWM), bytes.
    pub peak_rss_bytes: u64,
    /// Device memory reserved by burn's allocator at the end (GPU path), bytes.
    pub device_bytes_reserved: Option<u64>,
    /// The PyTorch peer's step of the same shapes, run after the measurement.
    pub peer: super::peer::Peer,
    /// grasplab's mean ms per step / the peer's.
    pub ratio_to_peer: Option<f64>,
}

impl std::fmt::Display for TrainRate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let p = &self.phases;
        write!(
            f,
            "conv {:?}: {:.1} ms/step (median {:.1}, {:.2} steps/s; first step {:.0} ms)\n  \
             sampling {:.1} | target search {:.1} | CQL search {:.1} | forward {:.1} | \
             backward {:.1} | Adam {:.1} | soft update {:.1} | stats {:.1} ms; \
             {:.0} minor faults/step; last loss {:.5}\n  \
             per step: {}",
            self.rate.conv,
            self.rate.ms_per_step,
            self.rate.median_ms_per_step,
            self.rate.sgd_steps_per_s,
            self.rate.first_step_ms,
            self.rate.sampling_ms,
            p.target_search_ms,
            p.cql_search_ms,
            p.forward_ms,
            p.backward_ms,
            p.optimizer_ms,
            p.target_update_ms,
            p.read_stats_ms,
            self.minor_faults_per_step,
            self.rate.last_loss,
            self.transfers_per_step
        )
    }
}

impl std::fmt::Display for TrainBench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "bench train on {} ({} threads): batch {}, {} steps, {} maximiser, cql_alpha {}, {}x{}",
            self.device,
            self.threads,
            self.batch,
            self.steps,
            self.maximizer,
            self.cql_alpha,
            self.resolution,
            self.resolution
        )?;
        writeln!(f, "{}", self.main)?;
        if let Some(b) = &self.baseline {
            writeln!(f, "{b}")?;
        }
        if let Some(s) = self.speedup_vs_baseline {
            writeln!(f, "speed-up over burn's conv2d: {s:.2}x")?;
        }
        match (&self.peer.result, self.ratio_to_peer) {
            (Some(p), Some(r)) => writeln!(
                f,
                "PyTorch peer (torch {}, {} threads): {:.1} ms/step (median {:.1}); grasplab / PyTorch = {r:.2}",
                p.torch, p.threads, p.mean_ms, p.median_ms
            )?,
            _ => writeln!(
                f,
                "PyTorch peer: not run ({})",
                self.peer.note.as_deref().unwrap_or("-")
            )?,
        }
        write!(
            f,
            "peak RSS {:.0} MiB",
            self.peak_rss_bytes as f64 / 1048576.0
        )?;
        if let Some(d) = self.device_bytes_reserved {
            write!(
                f,
                ", device memory reserved {:.0} MiB",
                d as f64 / 1048576.0
            )?;
        }
        Ok(())
    }
}

fn measure(
    data: &Arc<DatasetReader>,
    file: &TrainFile,
    resolution: usize,
    t_max: u32,
    dev: &Device,
    steps: u32,
) -> Result<TrainRate> {
    let sync = |d: &Device| d.sync().map_err(|e| Error::Gpu(format!("{e:?}")));
    let mut q = QtOpt::new(file.clone(), resolution, t_max, dev)?;
    let t0 = Instant::now();
    let b = q.sample(data);
    q.step(&b);
    sync(dev)?;
    let first_step_ms = t0.elapsed().as_secs_f64() * 1e3;
    let b = q.sample(data);
    q.step(&b); // second warm-up: allocator pools, remaining autotune keys
    sync(dev)?;
    let faults0 = page_faults().0;
    let mut phases = StepPhases::default();
    let mut sampling = 0.0;
    let mut totals = Vec::new();
    let mut last_loss = f32::NAN;
    // as `train` does: the next minibatch is gathered on a second thread during the step
    let cfg = q.file.train.clone();
    let mut pre = Prefetcher::start(data.clone(), &cfg, q.iteration);
    let moved = Transfers::now();
    (|| -> Result<()> {
        for _ in 0..steps {
            let t = Instant::now();
            let b = pre.get(q.iteration).into_tensors(dev);
            sync(dev)?;
            let ts = t.elapsed().as_secs_f64() * 1e3;
            let (s, p) = q.step_profiled(&b);
            sampling += ts;
            totals.push(t.elapsed().as_secs_f64() * 1e3);
            phases.add(&p);
            last_loss = s.loss;
        }
        Ok(())
    })()?;
    let transfers_per_step = Transfers::now().since(moved).per(steps as u64);
    let n = steps as f64;
    let mean = totals.iter().sum::<f64>() / n;
    totals.sort_by(f64::total_cmp);
    Ok(TrainRate {
        rate: UpdateRate {
            conv: file.qnet.conv,
            first_step_ms,
            ms_per_step: mean,
            median_ms_per_step: totals[totals.len() / 2],
            sgd_steps_per_s: 1e3 / mean,
            sampling_ms: sampling / n,
            last_loss,
        },
        phases: phases.scaled(1.0 / n),
        minor_faults_per_step: (page_faults().0 - faults0) as f64 / n,
        transfers_per_step,
    })
}

/// Measure `steps` SGD steps (after two warm-up steps) of the learner `file` on `dev`;
/// with `baseline`, also the same learner with burn's own conv2d, in this process.
pub fn bench_train(
    data: &Arc<DatasetReader>,
    file: &TrainFile,
    dev: &Device,
    device_name: String,
    steps: u32,
    baseline: bool,
    peer: super::peer::PeerMode,
) -> Result<TrainBench> {
    Error::check("steps", (1..=100_000).contains(&steps), steps, "1..=100000")?;
    file.validate()?;
    let sim = data.sim.clone();
    let (res, t_max) = (sim.resolution as usize, sim.t_max);
    let main = measure(data, file, res, t_max, dev, steps)?;
    let baseline = if baseline {
        let mut f = file.clone();
        f.qnet.conv = ConvImpl::Burn;
        Some(measure(data, &f, res, t_max, dev, steps)?)
    } else {
        None
    };
    let peer = train_peer(file, res, steps, dev, peer);
    let ratio_to_peer = peer
        .result
        .as_ref()
        .map(|p| main.rate.ms_per_step / p.mean_ms);
    Ok(TrainBench {
        command: "bench train",
        machine: crate::experiment::Machine::here(device_name.clone()),
        commit: crate::io::git_commit(),
        device: device_name,
        threads: rayon::current_num_threads(),
        batch: file.train.batch_size,
        steps,
        maximizer: format!("{:?}", file.train.maximizer).to_lowercase(),
        cql_alpha: file.train.cql_alpha,
        resolution: res,
        speedup_vs_baseline: baseline
            .as_ref()
            .map(|b| b.rate.ms_per_step / main.rate.ms_per_step),
        main,
        baseline,
        peak_rss_bytes: peak_rss_bytes(),
        device_bytes_reserved: dev.memory_pool_usage().map(|u| u.bytes_reserved),
        peer,
        ratio_to_peer,
    })
}

/// The PyTorch peer of this step, with its shapes ([`super::peer::run_mirrored`]).
fn train_peer(
    file: &TrainFile,
    res: usize,
    steps: u32,
    dev: &Device,
    mode: super::peer::PeerMode,
) -> super::peer::Peer {
    let t = &file.train;
    let on_cpu = matches!(dev.as_dispatch(), burn::backend::DispatchDevice::Flex(_));
    let args = [
        "train".to_string(),
        "--batch".into(),
        t.batch_size.to_string(),
        "--resolution".into(),
        res.to_string(),
        "--steps".into(),
        steps.to_string(),
        "--shift-pad".into(),
        t.shift_pad.to_string(),
        "--pso".into(),
        super::peer::list(&[file.pso.particles, file.pso.iterations]),
        "--cql-alpha".into(),
        t.cql_alpha.to_string(),
        "--cql-uniform".into(),
        t.cql_uniform.to_string(),
        "--cql-candidates".into(),
        t.cql_candidates.to_string(),
    ];
    super::peer::run_mirrored(mode, on_cpu, t.maximizer, &file.qnet, args.to_vec())
}

/// One configuration's update rate ([`bench_updates`]; QT-Opt's [`TrainRate`] holds one).
#[derive(Clone, Debug, Serialize)]
pub struct UpdateRate {
    /// "fast" or "burn" (`drqv2.conv` / `dt.conv`).
    pub conv: ConvImpl,
    /// Wall time of the first update, ms.
    pub first_step_ms: f64,
    /// Mean over the measured updates, minibatch assembly included, ms.
    pub ms_per_step: f64,
    /// Median, ms.
    pub median_ms_per_step: f64,
    pub sgd_steps_per_s: f64,
    /// Assembling and uploading the minibatch, ms per update (mean).
    pub sampling_ms: f64,
    /// The last update's loss (critic loss for DrQ-v2): both convs agree to rounding.
    pub last_loss: f32,
}

/// What `bench train --algorithm drqv2 | dt` reports.
#[derive(Clone, Debug, Serialize)]
pub struct UpdateBench {
    pub command: &'static str,
    pub algorithm: super::Algorithm,
    pub device: String,
    /// rayon threads (the flex backend's and the conv kernels' pool).
    pub threads: usize,
    /// Minibatch: transitions (DrQ-v2) or whole trajectories (DT).
    pub batch: usize,
    pub steps: u32,
    pub resolution: usize,
    /// The configuration asked for.
    pub main: UpdateRate,
    /// burn's own conv2d in the same process, when `--baseline` was given.
    pub baseline: Option<UpdateRate>,
    /// baseline ms per step / main ms per step.
    pub speedup_vs_baseline: Option<f64>,
    /// Peak resident memory of the process (VmHWM), bytes.
    pub peak_rss_bytes: u64,
}

impl std::fmt::Display for UpdateBench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "bench train --algorithm {} on {} ({} threads): batch {}, {} steps, {}x{}",
            self.algorithm.name(),
            self.device,
            self.threads,
            self.batch,
            self.steps,
            self.resolution,
            self.resolution
        )?;
        for r in std::iter::once(&self.main).chain(&self.baseline) {
            writeln!(
                f,
                "conv {:?}: {:.1} ms/step (median {:.1}, {:.2} steps/s; first step {:.0} ms), \
                 sampling {:.1} ms; last loss {:.5}",
                r.conv,
                r.ms_per_step,
                r.median_ms_per_step,
                r.sgd_steps_per_s,
                r.first_step_ms,
                r.sampling_ms,
                r.last_loss
            )?;
        }
        if let Some(s) = self.speedup_vs_baseline {
            writeln!(f, "speed-up over burn's conv2d: {s:.2}x")?;
        }
        write!(
            f,
            "peak RSS {:.0} MiB",
            self.peak_rss_bytes as f64 / 1048576.0
        )
    }
}

/// Time `steps` calls of `update(k)` (after one warm-up call, k = 0): each returns the
/// minibatch assembly time (ms) and the loss.
fn time_updates(
    conv: ConvImpl,
    steps: u32,
    dev: &Device,
    mut update: impl FnMut(u64) -> (f64, f32),
) -> Result<UpdateRate> {
    let sync = |d: &Device| d.sync().map_err(|e| Error::Gpu(format!("{e:?}")));
    let t0 = Instant::now();
    update(0);
    sync(dev)?;
    let first_step_ms = t0.elapsed().as_secs_f64() * 1e3;
    let (mut totals, mut sampling, mut last_loss) = (Vec::new(), 0.0, f32::NAN);
    for k in 1..=steps as u64 {
        let t = Instant::now();
        let (s, l) = update(k);
        sync(dev)?;
        totals.push(t.elapsed().as_secs_f64() * 1e3);
        sampling += s;
        last_loss = l;
    }
    let n = steps as f64;
    let mean = totals.iter().sum::<f64>() / n;
    totals.sort_by(f64::total_cmp);
    Ok(UpdateRate {
        conv,
        first_step_ms,
        ms_per_step: mean,
        median_ms_per_step: totals[totals.len() / 2],
        sgd_steps_per_s: 1e3 / mean,
        sampling_ms: sampling / n,
        last_loss,
    })
}

/// Measure `steps` updates of DrQ-v2 (the `drqv2` table: its `batch_size` and conv) or the
/// Decision Transformer (the `dt` table) on `data`; with `baseline`, also the same learner with burn's own
/// conv2d, in this process, on the same minibatches.
pub fn bench_updates(
    data: &DatasetReader,
    (drqv2, dt): (&super::drqv2::DrqV2Config, &super::dt::DtConfig),
    algorithm: super::Algorithm,
    dev: &Device,
    device_name: String,
    steps: u32,
    baseline: bool,
) -> Result<UpdateBench> {
    use super::drqv2::{DrqV2, replay_from_dataset};
    use super::dt::{Dt, dt_batch};
    Error::check("steps", (1..=100_000).contains(&steps), steps, "1..=100000")?;
    let sim = data.sim.clone();
    let (res, t_max) = (sim.resolution as usize, sim.t_max as usize);
    let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
    let mut convs = vec![match algorithm {
        super::Algorithm::Drqv2 => drqv2.conv,
        _ => dt.conv,
    }];
    if baseline {
        convs.push(ConvImpl::Burn);
    }
    let mut rates = Vec::new();
    let batch = match algorithm {
        super::Algorithm::Drqv2 => {
            let c0 = drqv2;
            c0.validate()?;
            let mut replay = replay_from_dataset(data)?;
            for &conv in &convs {
                let c = super::drqv2::DrqV2Config { conv, ..c0.clone() };
                let mut agent = DrqV2::new(c.clone(), res, dev)?;
                rates.push(time_updates(conv, steps, dev, |k| {
                    let t = Instant::now();
                    let b = replay.sample(c.batch_size, c.nstep, c.gamma, c.seed, k, dev);
                    let s = ms(t);
                    (s, agent.update(&b, k).critic_loss)
                })?);
            }
            c0.batch_size
        }
        super::Algorithm::Dt => {
            let c0 = dt;
            c0.validate()?;
            let trajs: Vec<_> = replay_from_dataset(data)?.trajs.into_iter().collect();
            for &conv in &convs {
                let c = super::dt::DtConfig { conv, ..c0.clone() };
                let mut dt = Dt::new(c.clone(), res, t_max, dev)?;
                rates.push(time_updates(conv, steps, dev, |k| {
                    let t = Instant::now();
                    let b = dt_batch(&trajs, res, t_max, c.batch_size, c.seed, k, dev);
                    let s = ms(t);
                    (s, dt.step(&b))
                })?);
            }
            c0.batch_size
        }
        super::Algorithm::Qtopt => {
            return Err(Error::Other(
                "bench_updates measures drqv2 or dt; QT-Opt's step is bench_train's".into(),
            ));
        }
    };
    let main = rates.remove(0);
    let baseline = rates.pop();
    Ok(UpdateBench {
        command: "bench train",
        algorithm,
        device: device_name,
        threads: rayon::current_num_threads(),
        batch,
        steps,
        resolution: res,
        speedup_vs_baseline: baseline.as_ref().map(|b| b.ms_per_step / main.ms_per_step),
        main,
        baseline,
        peak_rss_bytes: peak_rss_bytes(),
    })
}
