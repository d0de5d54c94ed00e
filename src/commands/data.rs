//! `collect`, `dataset stats | show | make-all` and `bench dataset`: the dataset commands.

#[allow(unused_imports)]
use super::*;

/// What `collect` did.
#[derive(Clone, Debug, Serialize)]
pub struct CollectReport {
    pub command: &'static str,
    pub out: std::path::PathBuf,
    pub part: String,
    pub shards: usize,
    pub trajectories: u64,
    pub transitions: u64,
    pub seconds: f64,
    pub transitions_per_s: f64,
    pub bytes: u64,
    pub bytes_per_transition: f64,
    pub successes: u64,
    pub device: String,
    pub disk_write_mb_per_s: f64,
    pub written_mb_per_s: f64,
}

impl std::fmt::Display for CollectReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "collected {} trajectories ({} transitions) in {:.1} s: {:.0} transitions/s, {:.0} bytes/transition -> {}",
            self.trajectories,
            self.transitions,
            self.seconds,
            self.transitions_per_s,
            self.bytes_per_transition,
            self.out.display()
        )
    }
}

pub fn do_collect(
    cfg: &Config,
    seed: u64,
    spec_args: (PolicyKind, u64, u32),
    opts: CollectOpts,
    ctx: Option<Arc<GpuContext>>,
) -> Result<CollectReport> {
    do_collect_with(cfg, seed, spec_args, opts, ctx, None)
}

pub fn do_collect_with(
    cfg: &Config,
    seed: u64,
    spec_args: (PolicyKind, u64, u32),
    opts: CollectOpts,
    ctx: Option<Arc<GpuContext>>,
    learned: Option<&Path>,
) -> Result<CollectReport> {
    let (policy, trajectories, shard_trajectories) = spec_args;
    let spec = CollectSpec {
        sim: cfg.sim.clone(),
        policy,
        policy_cfg: cfg.policy.clone(),
        trajectories,
        shard_trajectories,
        seed,
    };
    // A learned policy: the policy network of a `train` checkpoint, greedy through its
    // maximiser, on the simulator's own device (burn's device only when there is one).
    // a DrQ-v2 run: its actor's mean action (the paper's "expert" datasets)
    if let Some(p) = learned.filter(|p| {
        crate::learner::Algorithm::of_checkpoint(p)
            .is_ok_and(|a| a == crate::learner::Algorithm::Drqv2)
    }) {
        let dev = burn_device(&ctx)?;
        let (agent, dir) = crate::learner::drqv2::load_agent(p, &spec.sim, &dev)?;
        let source = crate::learner::drqv2::ActorPolicy {
            agent: &agent,
            std: 0.0,
            key: 0,
            checkpoint: Some(&dir),
        };
        return collect_report(&spec, opts, ctx, &source);
    }
    let loaded = match learned {
        Some(p) => {
            let dev = burn_device(&ctx)?;
            let (q, dir) = load_checkpoint(p, &spec.sim, &dev)?;
            let mirror = q.file.act.mirror_average;
            Some((q.policy_net(), q.act_maxi.clone(), dir, dev, mirror))
        }
        None => None,
    };
    let behaviour = Behaviour { policy };
    let source: &dyn ActionSource = match &loaded {
        Some((net, maxi, dir, dev, mirror)) => &Greedy {
            net,
            maxi,
            dev,
            seed: spec.seed,
            id_base: None,
            checkpoint: Some(dir),
            mirror_average: *mirror,
            skip_idle: true,
        },
        None => &behaviour,
    };
    collect_report(&spec, opts, ctx, source)
}

/// Collect with `source` and report the figures.
pub(crate) fn collect_report(
    spec: &CollectSpec,
    opts: CollectOpts,
    ctx: Option<Arc<GpuContext>>,
    source: &dyn ActionSource,
) -> Result<CollectReport> {
    let disk = disk_write_rate(&opts.out)?;
    let t0 = std::time::Instant::now();
    let m = collect_with(spec, &opts, ctx, source)?;
    let secs = t0.elapsed().as_secs_f64();
    let bytes: u64 = m.shards.iter().map(|s| s.bytes).sum();
    Ok(CollectReport {
        command: "collect",
        out: opts.out,
        part: m.part,
        shards: m.shards.len(),
        trajectories: m.trajectories,
        transitions: m.transitions,
        seconds: secs,
        transitions_per_s: m.transitions as f64 / secs,
        bytes,
        bytes_per_transition: bytes as f64 / m.transitions.max(1) as f64,
        successes: m.shards.iter().map(|s| s.successes).sum(),
        device: m.device,
        disk_write_mb_per_s: disk,
        written_mb_per_s: bytes as f64 / 1e6 / secs,
    })
}

/// Raw write rate (MB/s) of the output's file system: 64 MB written and fsynced, then removed.
pub fn disk_write_rate(out: &Path) -> Result<f64> {
    use std::io::Write;
    let dir = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    ensure_dir(dir)?;
    let p = dir.join(format!(".grasplab-disk-probe.{}.tmp", std::process::id()));
    let buf = vec![0x5au8; 1 << 20];
    let t0 = std::time::Instant::now();
    let res = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&p)?;
        for _ in 0..64 {
            f.write_all(&buf)?;
        }
        f.sync_all()
    })();
    let secs = t0.elapsed().as_secs_f64();
    let _ = std::fs::remove_file(&p);
    res.map_err(|e| Error::io(&p, e))?;
    Ok(64.0 * 1.048576 / secs)
}

pub fn stats_human(s: &Stats) -> String {
    format!(
        "trajectories {}  transitions {}  average trajectory steps {:.2}\nends: {} terminated, {} truncated (format v{})\nsuccess rate {:.1}% [{:.1}, {:.1}]  reward sum {}\naction mean {:?}\naction std  {:?}\n{} shards, {} bytes, {:.0} bytes/transition",
        s.trajectories,
        s.transitions,
        s.average_trajectory_steps,
        s.terminated,
        s.truncated,
        s.format_version,
        100.0 * s.success_rate,
        100.0 * s.success_ci95.0,
        100.0 * s.success_ci95.1,
        s.reward_sum,
        s.action_mean.map(|v| (v * 1000.0).round() / 1000.0),
        s.action_std.map(|v| (v * 1000.0).round() / 1000.0),
        s.shards,
        s.bytes,
        s.bytes_per_transition
    )
}

/// What `dataset show` wrote.
#[derive(Clone, Debug, Serialize)]
pub struct ShowReport {
    pub command: &'static str,
    pub out: std::path::PathBuf,
    pub trajectories: usize,
}

impl std::fmt::Display for ShowReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "wrote {}", self.out.display())
    }
}

pub fn do_show(dir: &Path, out: &Path, trajectories: u32) -> Result<ShowReport> {
    crate::config::check_range_u("trajectories", trajectories, 1, 64)?;
    let r = DatasetReader::open(dir)?;
    let res = r.resolution as usize;
    let per = 4 * res * res;
    let mut cols = 1usize;
    'count: for s in 0..r.shard_count() {
        for k in 0..r.manifest.shards[s].trajectories as usize {
            if k >= trajectories as usize {
                break 'count;
            }
            cols = cols.max((r.trajectory_frames(s, k).len() / per).min(16));
        }
    }
    let mut frames = Vec::new();
    let mut rows = 0;
    'outer: for s in 0..r.shard_count() {
        for k in 0..r.manifest.shards[s].trajectories as usize {
            if rows == trajectories as usize {
                break 'outer;
            }
            let f = r.trajectory_frames(s, k);
            let n = (f.len() / per).min(cols);
            frames.extend_from_slice(&f[..n * per]);
            frames.resize(frames.len() + (cols - n) * per, 1.0);
            rows += 1;
        }
    }
    let (w, h, rgb, _) = obs_grid(&frames, rows * cols, res, cols);
    write_png(out, w, h, 3, &rgb)?;
    Ok(ShowReport {
        command: "dataset show",
        out: out.to_path_buf(),
        trajectories: rows,
    })
}

/// `bench dataset`: minibatch sampling rate, on the host and with the upload to the device.
#[derive(Clone, Debug, Serialize)]
pub struct DatasetBench {
    pub command: &'static str,
    pub transitions: u64,
    pub batch: usize,
    pub iters: u32,
    pub host_samples_per_s: f64,
    pub device_samples_per_s: f64,
    pub device: String,
}

impl std::fmt::Display for DatasetBench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} transitions; batch {}: {:.0} samples/s on the host, {:.0} samples/s including upload to {}",
            self.transitions,
            self.batch,
            self.host_samples_per_s,
            self.device_samples_per_s,
            self.device
        )
    }
}

pub fn do_bench_dataset(
    dir: &Path,
    batch: usize,
    iters: u32,
    ctx: Option<Arc<GpuContext>>,
) -> Result<DatasetBench> {
    crate::config::check_range_u("iters", iters, 1, 1_000_000)?;
    crate::config::check_range_u("batch", batch as u32, 1, 65_536)?;
    let r = DatasetReader::open(dir)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let t0 = std::time::Instant::now();
    for _ in 0..iters {
        std::hint::black_box(r.sample(batch, &mut rng));
    }
    let host = t0.elapsed().as_secs_f64();
    let dev = match &ctx {
        Some(c) => c.burn_device()?,
        None => burn::tensor::Device::flex(),
    };
    let warm = r.sample(batch, &mut rng).to_tensors(&dev);
    let _ = warm.obs.sum().into_scalar::<f32>();
    let t1 = std::time::Instant::now();
    let mut acc = 0.0f32;
    for _ in 0..iters {
        let t = r.sample(batch, &mut rng).to_tensors(&dev);
        acc += t.reward.sum().into_scalar::<f32>();
    }
    std::hint::black_box(acc);
    let upload = t1.elapsed().as_secs_f64();
    Ok(DatasetBench {
        command: "bench dataset",
        transitions: r.len(),
        batch,
        iters,
        host_samples_per_s: (batch as f64 * iters as f64) / host,
        device_samples_per_s: (batch as f64 * iters as f64) / upload,
        device: ctx
            .as_ref()
            .map_or("flex (cpu)".to_string(), |c| c.info.name.clone()),
    })
}

/// `dataset make-all`: the six behaviour-policy datasets ([`crate::collect::make_all`]),
/// plus, for each scene with an online DrQ-v2 run, `<scene>_replay` (the run's replay
/// buffer) and `<scene>_drqv2` (`base.trajectories` episodes of its greedy actor): the
/// paper's "replay" and "expert" datasets. Finished datasets are reused.
pub fn do_make_all(
    cfg: &Config,
    base: &CollectSpec,
    out: &Path,
    envs: u32,
    ctx: Option<Arc<GpuContext>>,
    progress: bool,
    drqv2_runs: &[(crate::config::Scene, Option<PathBuf>)],
) -> Result<crate::collect::MakeAllReport> {
    let mut r = crate::collect::make_all(base, out, envs, ctx.clone(), progress)?;
    for (scene, run) in drqv2_runs {
        let Some(run) = run else { continue };
        let name = |kind: &str| format!("{}_{kind}", format!("{scene:?}").to_lowercase());
        let made = |name: String, dir: PathBuf, m: &crate::dataset::Manifest, secs: f64| {
            crate::collect::MadeDataset {
                name,
                dir,
                trajectories: m.trajectories,
                transitions: m.transitions,
                successes: m.shards.iter().map(|s| s.successes).sum(),
                seconds: secs,
            }
        };
        // the first `trajectories` the run's replay buffer received, as the paper saves its
        // replay datasets (written once; a finished one is reused)
        let dir = out.join(name("replay"));
        let t0 = std::time::Instant::now();
        let m = match crate::dataset::Manifest::load(&dir) {
            Ok(m) => m,
            Err(_) => {
                let opts = CollectOpts {
                    out: dir.clone(),
                    envs: 1,
                    shard: (0, 1),
                    resume: false,
                    force: true,
                    progress: false,
                };
                crate::learner::drqv2::export_replay(
                    run,
                    &opts,
                    base.shard_trajectories,
                    Some(base.trajectories),
                )?
            }
        };
        r.datasets
            .push(made(name("replay"), dir, &m, t0.elapsed().as_secs_f64()));
        // the trained actor's episodes
        let dir = out.join(name("drqv2"));
        let mut c = cfg.clone();
        c.sim.scene = *scene;
        let opts = CollectOpts {
            out: dir.clone(),
            envs,
            shard: (0, 1),
            resume: true,
            force: false,
            progress,
        };
        let t0 = std::time::Instant::now();
        do_collect_with(
            &c,
            base.seed,
            (
                PolicyKind::Random,
                base.trajectories,
                base.shard_trajectories,
            ),
            opts,
            ctx.clone(),
            Some(run),
        )?;
        let m = crate::dataset::Manifest::load(&dir)?;
        r.datasets
            .push(made(name("drqv2"), dir, &m, t0.elapsed().as_secs_f64()));
    }
    Ok(r)
}

/// `dataset stats --record FOLDER`: the dataset's statistics, its collection spec and its
/// manifest's CRC-32 as FOLDER/<dataset name>.json, a record small enough to commit.
pub fn write_dataset_record(r: &DatasetReader, s: &Stats, folder: &Path) -> Result<PathBuf> {
    let name = r
        .dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .ok_or_else(|| Error::Other(format!("{}: a dataset folder has a name", r.dir.display())))?;
    let (crc, _) = crate::dataset::crc32_file(&r.dir.join(crate::dataset::MANIFEST))?;
    let rec = serde_json::json!({
        "dataset": name,
        "manifest_crc32": crc,
        "spec": r.manifest.spec,
        "stats": s,
    });
    ensure_dir(folder)?;
    let p = folder.join(format!("{name}.json"));
    write_atomic(
        &p,
        serde_json::to_string_pretty(&rec).expect("json").as_bytes(),
    )?;
    Ok(p)
}

/// What `dataset log-actions` wrote.
#[derive(Clone, Debug, Serialize)]
pub struct LoggedActions {
    pub command: &'static str,
    pub dataset: PathBuf,
    pub out: PathBuf,
    pub trajectories: usize,
    pub transitions: usize,
    pub bytes: u64,
    /// CRC-32 of the dataset's `manifest.json`, which the log holds and a rebuild must give.
    pub manifest_crc32: String,
}

impl std::fmt::Display for LoggedActions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "logged {} trajectories ({} transitions, {} bytes) of {} (manifest CRC-32 {}) -> {}",
            self.trajectories,
            self.transitions,
            self.bytes,
            self.dataset.display(),
            self.manifest_crc32,
            self.out.display()
        )
    }
}

/// `dataset log-actions`: the action log ([`crate::action_log`]) of the dataset in `dir`
/// into `out`. A replay-buffer dataset takes its trajectories' (env, episode) keys from the
/// online run it was exported from (`run`, by default the checkpoint its spec names), whose
/// trajectories must carry the dataset's actions bit for bit.
pub fn do_log_actions(dir: &Path, out: &Path, run: Option<&Path>) -> Result<LoggedActions> {
    use crate::action_log::{ActionLog, is_replay_export};
    let m = crate::dataset::Manifest::load(dir)?;
    let log = if is_replay_export(&m) {
        let run = match run {
            Some(r) => r.to_path_buf(),
            None => m
                .spec
                .learned_checkpoint
                .as_ref()
                .map(PathBuf::from)
                .ok_or_else(|| {
                    Error::Other(format!(
                        "{}: a replay-buffer dataset without the run it came from; give --run",
                        dir.display()
                    ))
                })?,
        };
        // an export holds the buffer's first trajectories (all it held, or `--first` of
        // them when it never dropped one)
        let mut held = crate::learner::drqv2::replay_keys(&run)?;
        if (held.len() as u64) < m.trajectories {
            return Err(Error::Other(format!(
                "{}: {} trajectories, but {}'s buffer holds {}: the dataset was not exported from this run",
                dir.display(),
                m.trajectories,
                run.display(),
                held.len()
            )));
        }
        held.truncate(m.trajectories as usize);
        let log = ActionLog::from_dataset(dir, Some(held.iter().map(|h| h.0).collect()))?;
        for (k, ((key, actions), logged)) in held.iter().zip(log.trajectories()).enumerate() {
            let same = logged.len() == actions.len()
                && logged
                    .iter()
                    .zip(actions)
                    .all(|(a, b)| bytemuck::bytes_of(a) == bytemuck::bytes_of(b));
            if !same {
                return Err(Error::Other(format!(
                    "{}: its trajectory {k} is not trajectory (env {}, episode {}) of {}'s buffer: \
                     the dataset was not exported from this run",
                    dir.display(),
                    key.0,
                    key.1,
                    run.display()
                )));
            }
        }
        log
    } else {
        ActionLog::from_dataset(dir, None)?
    };
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        ensure_dir(parent)?;
    }
    log.save(out)?;
    Ok(LoggedActions {
        command: "dataset log-actions",
        dataset: dir.to_path_buf(),
        out: out.to_path_buf(),
        trajectories: log.env.len(),
        transitions: log.action.len(),
        bytes: std::fs::metadata(out).map_err(|e| Error::io(out, e))?.len(),
        manifest_crc32: log.manifest_crc32(),
    })
}
