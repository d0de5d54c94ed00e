//! The work of the simulator, dataset and benchmark commands, as library functions that the
//! binary (`src/main.rs`) only dispatches to. Each returns the figures it reports as one JSON
//! object (the `--json` output); `*_human` functions render them for people.

use crate::bench::{SimBench, bench_cpu, bench_gpu, peak_rss_bytes};
use crate::collect::{CollectOpts, CollectSpec, collect_with};
use crate::config::{ObjectSet, Scene, SimConfig};
use crate::dataset::{DatasetReader, Stats, stats};
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::io::{ensure_dir, obs_grid, write_atomic, write_png};
use crate::learner::eval::{Greedy, Scorer, act};
use crate::learner::maximizer::{Maximizer, MaximizerKind};
use crate::learner::qtopt::TrainFile;
use crate::learner::run::{
    TrainOpts, burn_device, device_name, eval_checkpoint, eval_point, load_checkpoint, train,
};
use crate::settings::Config;
use crate::sim::rollout::{ActionSource, Behaviour};
use crate::sim::{AnySim, PolicyKind, SimSetup, run_episodes, wilson95};
use rand::SeedableRng;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub fn save_config(out: &Path, cfg: &Config, extra: &serde_json::Value) -> Result<()> {
    write_atomic(&out.join("config.toml"), cfg.to_toml().as_bytes())?;
    write_atomic(
        &out.join("run.json"),
        serde_json::to_string_pretty(extra)
            .expect("json")
            .as_bytes(),
    )
}

pub fn do_render(
    cfg: &Config,
    seed: u64,
    envs: u32,
    steps: u32,
    policy: PolicyKind,
    out: &Path,
    ctx: Option<Arc<GpuContext>>,
) -> Result<RenderReport> {
    crate::config::check_range_u("envs", envs, 1, 1024)?;
    crate::config::check_range_u("steps", steps, 0, 64)?;
    let mut setup = SimSetup::new(cfg.sim.clone(), policy, seed);
    setup.policy_cfg = cfg.policy.clone();
    let mut sim = AnySim::new(&setup, envs, ctx)?;
    ensure_dir(out)?;
    let res = cfg.sim.resolution as usize;
    let mut files = Vec::new();
    for k in 0..=steps {
        if k > 0 {
            sim.step_policy_n(1);
        }
        let obs = sim.obs()?;
        let (w, h, rgb, depth) = obs_grid(&obs, envs as usize, res, 8);
        let f_rgb = out.join(format!("rgb_step{k:02}.png"));
        let f_depth = out.join(format!("depth_step{k:02}.png"));
        write_png(&f_rgb, w, h, 3, &rgb)?;
        write_png(&f_depth, w, h, 1, &depth)?;
        files.push(f_rgb.display().to_string());
        files.push(f_depth.display().to_string());
    }
    let r = RenderReport {
        command: "render",
        scene: cfg.sim.scene,
        envs,
        steps,
        policy: policy.name(),
        seed,
        resolution: cfg.sim.resolution,
        device: if matches!(sim, AnySim::Gpu(_)) {
            "gpu"
        } else {
            "cpu"
        },
        files,
        out: out.to_path_buf(),
    };
    save_config(out, cfg, &serde_json::to_value(&r).expect("json"))?;
    Ok(r)
}

/// What `render` wrote.
#[derive(Clone, Debug, Serialize)]
pub struct RenderReport {
    pub command: &'static str,
    pub scene: Scene,
    pub envs: u32,
    pub steps: u32,
    pub policy: &'static str,
    pub seed: u64,
    pub resolution: u32,
    pub device: &'static str,
    pub files: Vec<String>,
    #[serde(skip)]
    pub out: std::path::PathBuf,
}

impl std::fmt::Display for RenderReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "wrote {} PNGs to {}",
            self.files.len(),
            self.out.display()
        )
    }
}

impl std::fmt::Display for SimBench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&bench_human(self))
    }
}

impl std::fmt::Display for Stats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&stats_human(self))
    }
}

/// Sizes of one `bench sim` run.
pub struct SimBenchArgs {
    pub envs: u32,
    pub steps: u32,
    pub cpu_envs: u32,
    pub cpu_steps: u32,
    pub policy: PolicyKind,
}

pub fn do_bench_sim(
    cfg: &Config,
    seed: u64,
    a: SimBenchArgs,
    ctx: Option<Arc<GpuContext>>,
) -> Result<SimBench> {
    let SimBenchArgs {
        envs,
        steps,
        cpu_envs,
        cpu_steps,
        policy,
    } = a;
    crate::config::check_range_u("envs", envs, 1, 1 << 22)?;
    crate::config::check_range_u("steps", steps, 1, 100_000)?;
    crate::config::check_range_u("cpu-envs", cpu_envs, 1, 1 << 20)?;
    crate::config::check_range_u("cpu-steps", cpu_steps, 1, 100_000)?;
    let mut setup = SimSetup::new(cfg.sim.clone(), policy, seed);
    setup.policy_cfg = cfg.policy.clone();
    setup.validate(envs)?;
    let (gpu, bytes, adapter, software) = match &ctx {
        Some(c) => {
            let (r, b) = bench_gpu(c.clone(), &setup, envs, steps)?;
            (Some(r), Some(b), c.info.name.clone(), c.is_software())
        }
        None => (None, None, "none (--device cpu)".to_string(), false),
    };
    let cpu = bench_cpu(&setup, cpu_envs, cpu_steps);
    let speedup = gpu
        .as_ref()
        .map(|g| g.env_steps_per_s / cpu.env_steps_per_s);
    Ok(SimBench {
        adapter,
        software_adapter: software,
        resolution: cfg.sim.resolution,
        scene: format!("{:?}", cfg.sim.scene).to_lowercase(),
        policy: policy.name().into(),
        gpu,
        cpu,
        speedup,
        gpu_buffer_bytes: bytes,
        peak_rss_bytes: peak_rss_bytes(),
        cpu_threads: std::thread::available_parallelism()
            .map(|v| v.get())
            .unwrap_or(1),
    })
}

pub fn bench_human(b: &SimBench) -> String {
    let mut s = format!(
        "adapter {} (software: {}), {}x{} RGB-D, scene {}, policy {}\n",
        b.adapter, b.software_adapter, b.resolution, b.resolution, b.scene, b.policy
    );
    if let Some(g) = &b.gpu {
        s += &format!(
            "GPU path: {} envs x {} steps in {:.3} s: {:.0} env-steps/s, {:.0} frames/s\n",
            g.envs, g.steps, g.seconds, g.env_steps_per_s, g.frames_per_s
        );
    }
    s += &format!(
        "CPU ref : {} envs x {} steps in {:.3} s: {:.0} env-steps/s ({} threads)\n",
        b.cpu.envs, b.cpu.steps, b.cpu.seconds, b.cpu.env_steps_per_s, b.cpu_threads
    );
    if let Some(r) = b.speedup {
        s += &format!("GPU / CPU: {r:.2}x\n");
    }
    s += &format!("peak RSS {:.1} MiB", b.peak_rss_bytes as f64 / 1048576.0);
    s
}

/// One row of the policy table.
#[derive(Clone, Debug, Serialize)]
pub struct PolicyRow {
    pub scene: Scene,
    pub policy: &'static str,
    pub episodes: u64,
    pub success_rate: f64,
    pub ci95: (f64, f64),
    pub mean_length: f64,
    /// Fraction of episodes that ran all `t_max` steps (closed by the step limit, or at it).
    pub full_length_rate: f64,
}

/// `policy-table`: success of the behaviour policies in both scenes.
#[derive(Clone, Debug, Serialize)]
pub struct PolicyTable {
    pub command: &'static str,
    pub seed: u64,
    pub objects: ObjectSet,
    pub rows: Vec<PolicyRow>,
}

impl std::fmt::Display for PolicyTable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "scene   policy   episodes  success  95% CI          mean steps  t_max reached"
        )?;
        for r in &self.rows {
            writeln!(
                f,
                "{:<7} {:<8} {:>8}  {:>6.1}%  [{:>5.1}, {:>5.1}]%  {:>5.2}       {:>5.1}%",
                format!("{:?}", r.scene).to_lowercase(),
                r.policy,
                r.episodes,
                100.0 * r.success_rate,
                100.0 * r.ci95.0,
                100.0 * r.ci95.1,
                r.mean_length,
                100.0 * r.full_length_rate
            )?;
        }
        Ok(())
    }
}

pub fn do_policy_table(
    cfg: &Config,
    seed: u64,
    episodes: u32,
    batch: u32,
    ctx: Option<Arc<GpuContext>>,
) -> Result<PolicyTable> {
    crate::config::check_range_u("episodes", episodes, 1, 10_000_000)?;
    crate::config::check_range_u("batch", batch, 1, 1 << 20)?;
    let mut rows = Vec::new();
    let pb = crate::io::progress_bar(6, "runs", true);

    for scene in [Scene::Single, Scene::Multi] {
        for policy in [PolicyKind::Uniform, PolicyKind::Random, PolicyKind::Expert] {
            let mut sim = cfg.sim.clone();
            sim.scene = scene;
            pb.set_message(format!("{scene:?}/{}", policy.name()));
            let mut setup = SimSetup::new(sim, policy, seed);
            setup.policy_cfg = cfg.policy.clone();
            let st = run_episodes(&setup, episodes, batch, ctx.clone())?;
            let (lo, hi) = wilson95(st.successes, st.episodes);
            rows.push(PolicyRow {
                scene,
                policy: policy.name(),
                episodes: st.episodes,
                success_rate: st.success_rate(),
                ci95: (lo, hi),
                mean_length: st.mean_length(),
                full_length_rate: st.full_length as f64 / st.episodes.max(1) as f64,
            });
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    Ok(PolicyTable {
        command: "policy-table",
        seed,
        objects: cfg.sim.objects,
        rows,
    })
}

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
    if let Some(p) = learned.filter(|p| crate::learner::drqv2::is_drqv2(p)) {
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
        },
        None => &behaviour,
    };
    collect_report(&spec, opts, ctx, source)
}

/// Collect with `source` and report the figures.
fn collect_report(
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

pub fn sync(dev: &burn::tensor::Device) -> Result<()> {
    dev.sync().map_err(|e| Error::Gpu(format!("{e:?}")))
}

/// One maximiser's row of `bench act`.
#[derive(Clone, Debug, Serialize)]
pub struct ActRow {
    pub maximizer: MaximizerKind,
    pub budget: usize,
    pub latency_ms_1_env: f64,
    pub envs: u32,
    pub batched_ms: f64,
    pub amortised_ms_per_action: f64,
    pub loop_ms: f64,
    pub loop_ms_per_action: f64,
    pub batched_speedup_over_loop: f64,
}

/// `bench act`'s row for the greedy policy as the config sets it up (`[act]`).
#[derive(Clone, Debug, Serialize)]
pub struct ActingRow {
    pub maximizer: MaximizerKind,
    /// Q evaluations per state of the `[act]` search (before the mirror average's 4 views).
    pub budget: usize,
    pub mirror_average: bool,
    pub latency_ms_1_env: f64,
    pub envs: u32,
    pub amortised_ms_per_action: f64,
    /// Its batched time over the training-budget search's of the same kind (the row above,
    /// measured in the same process).
    pub cost_over_training_search: f64,
}

/// `bench act`: per-action latency of CEM and PSO at equal budget (the training search),
/// and of the greedy policy's own search (`[act]`, mirror average included).
#[derive(Clone, Debug, Serialize)]
pub struct ActBench {
    pub command: &'static str,
    pub resolution: usize,
    pub device: String,
    pub rows: Vec<ActRow>,
    pub acting: ActingRow,
}

impl std::fmt::Display for ActBench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "device {}", self.device)?;
        for r in &self.rows {
            write!(
                f,
                "\n{:?} (budget {}): {:.2} ms/action for 1 env; {:.3} ms/action amortised over {} envs; per-env loop {:.2} ms/action; batched speed-up {:.1}x",
                r.maximizer,
                r.budget,
                r.latency_ms_1_env,
                r.amortised_ms_per_action,
                r.envs,
                r.loop_ms_per_action,
                r.batched_speedup_over_loop
            )?;
        }
        let a = &self.acting;
        write!(
            f,
            "\nacting ([act]: {:?}, budget {}, mirror average {}): {:.2} ms/action for 1 env; {:.3} ms/action amortised over {} envs; {:.1}x the training search's cost",
            a.maximizer,
            a.budget,
            a.mirror_average,
            a.latency_ms_1_env,
            a.amortised_ms_per_action,
            a.envs,
            a.cost_over_training_search
        )?;
        Ok(())
    }
}

pub fn do_bench_act(
    sim: &SimConfig,
    file: &TrainFile,
    envs: u32,
    repeats: u32,
    ctx: &Option<Arc<GpuContext>>,
) -> Result<ActBench> {
    use burn::tensor::{Distribution, Tensor};
    crate::config::check_range_u("envs", envs, 1, 65_536)?;
    crate::config::check_range_u("repeats", repeats, 1, 10_000)?;
    let dev = burn_device(ctx)?;
    let res = sim.resolution as usize;
    let net = file.qnet.init(res, &dev);
    // seconds per batched search of n states, the policy's scorer (plain or mirror-averaged)
    let time = |maxi: &Maximizer, mirror: bool, n: usize, reps: u32| -> Result<f64> {
        let obs = Tensor::<4>::random([n, 4, res, res], Distribution::Default, &dev);
        let t = Tensor::<1>::zeros([n], &dev);
        let ids: Vec<u32> = (0..n as u32).collect();
        let run = |seed: u64| {
            let s = Scorer::new(&net, obs.clone(), t.clone(), mirror);
            maxi.search(seed, &ids, &dev, |x| s.score(x))
                .action
                .into_data()
        };
        let _ = run(0); // warm-up (compile, autotune)
        sync(&dev)?;
        let t0 = std::time::Instant::now();
        for r in 0..reps {
            let _ = run(r as u64);
        }
        Ok(t0.elapsed().as_secs_f64() / reps as f64)
    };
    let mut rows = Vec::new();
    for kind in [MaximizerKind::Cem, MaximizerKind::Pso] {
        let mut maxi = file.maximizer();
        maxi.kind = kind;
        let one = time(&maxi, false, 1, repeats)?;
        let batched = time(&maxi, false, envs as usize, repeats.div_ceil(4))?;
        // the per-env loop: N single-state searches, one host read at the end
        let obs1 = Tensor::<4>::random([1, 4, res, res], Distribution::Default, &dev);
        let t1 = Tensor::<1>::zeros([1], &dev);
        let t0 = std::time::Instant::now();
        let mut last = None;
        for i in 0..envs {
            last = Some(act(
                &net,
                &maxi,
                i as u64,
                &[0],
                obs1.clone(),
                t1.clone(),
                &dev,
            ));
        }
        let _ = last.map(|a| a.into_data());
        let looped = t0.elapsed().as_secs_f64();
        rows.push(ActRow {
            maximizer: kind,
            budget: maxi.budget(),
            latency_ms_1_env: 1e3 * one,
            envs,
            batched_ms: 1e3 * batched,
            amortised_ms_per_action: 1e3 * batched / envs as f64,
            loop_ms: 1e3 * looped,
            loop_ms_per_action: 1e3 * looped / envs as f64,
            batched_speedup_over_loop: looped / batched,
        });
    }
    // the greedy policy as configured: the [act] search, mirror-averaged where set
    let am = file.acting_maximizer()?;
    let mirror = file.act.mirror_average;
    let one = time(&am, mirror, 1, repeats)?;
    let batched = time(&am, mirror, envs as usize, repeats.div_ceil(4))?;
    let base = rows
        .iter()
        .find(|r| r.maximizer == am.kind)
        .map_or(f64::NAN, |r| r.batched_ms);
    let acting = ActingRow {
        maximizer: am.kind,
        budget: am.budget(),
        mirror_average: mirror,
        latency_ms_1_env: 1e3 * one,
        envs,
        amortised_ms_per_action: 1e3 * batched / envs as f64,
        cost_over_training_search: 1e3 * batched / base,
    };
    Ok(ActBench {
        command: "bench act",
        resolution: res,
        device: device_name(ctx),
        rows,
        acting,
    })
}

/// One PSO setting of `pso-grid`.
#[derive(Clone, Debug, Serialize)]
pub struct PsoGridRow {
    pub w0: f32,
    pub c1: f32,
    pub c2: f32,
    pub vmax: f32,
    pub particles: usize,
    pub iterations: usize,
    /// Mean Q of the search's pick over the dataset states.
    pub mean_q: f32,
    /// Greedy success in the simulator (with `--episodes`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gsr: Option<f64>,
}

/// `pso-grid`: PSO settings ranked by the mean Q they reach.
#[derive(Clone, Debug, Serialize)]
pub struct PsoGrid {
    pub command: &'static str,
    pub checkpoint: std::path::PathBuf,
    pub states: usize,
    pub rows: Vec<PsoGridRow>,
}

impl std::fmt::Display for PsoGrid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "w0   c1=c2 vmax  mean Q   GSR")?;
        for r in &self.rows {
            write!(
                f,
                "\n{:<4} {:<5} {:<5} {:.4}   {}",
                r.w0,
                r.c1,
                r.vmax,
                r.mean_q,
                r.gsr.map_or("-".to_string(), |g| format!("{g:.2}"))
            )?;
        }
        Ok(())
    }
}

pub fn do_pso_grid(
    ckpt: &Path,
    dataset: &Path,
    states: usize,
    episodes: u32,
    ctx: &Option<Arc<GpuContext>>,
) -> Result<PsoGrid> {
    use rand::SeedableRng;
    crate::config::check_range_u("states", states as u32, 1, 65_536)?;
    let data = DatasetReader::open(dataset)?;
    let sim = data.sim.clone();
    let dev = burn_device(ctx)?;
    let (mut q, dir) = load_checkpoint(ckpt, &sim, &dev)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(99);
    let b = data.sample(states, &mut rng).to_tensors(&dev);
    let net = q.policy_net();
    let enc = net.encode(
        b.obs.clone(),
        b.timestep.clone().div_scalar(sim.t_max as f32),
    );
    let ids: Vec<u32> = (0..states as u32).collect();
    let base = q.file.pso.clone();
    let mut rows = Vec::new();
    for w0 in [0.6f32, 0.9] {
        for c in [1.0f32, 1.5, 2.0] {
            for vmax in [0.1f32, 0.25, 0.5] {
                let mut pso = base.clone();
                pso.w0 = w0;
                pso.c1 = c;
                pso.c2 = c;
                pso.vmax = vmax;
                let maxi = Maximizer {
                    kind: MaximizerKind::Pso,
                    cem: q.file.cem.clone(),
                    pso: pso.clone(),
                };
                let v: f32 = burn::tensor::activation::sigmoid(
                    maxi.search(7, &ids, &dev, |x| net.head(enc.clone(), x))
                        .value,
                )
                .mean()
                .into_scalar();
                let mut row = PsoGridRow {
                    w0,
                    c1: c,
                    c2: c,
                    vmax,
                    particles: pso.particles,
                    iterations: pso.iterations,
                    mean_q: v,
                    gsr: None,
                };
                if episodes > 0 {
                    q.act_maxi = maxi;
                    let p = eval_point(&q, &sim, ObjectSet::Train, episodes, 0, ctx)?;
                    row.gsr = Some(p.gsr);
                }
                rows.push(row);
            }
        }
    }
    rows.sort_by(|a, b| b.mean_q.total_cmp(&a.mean_q));
    Ok(PsoGrid {
        command: "pso-grid",
        checkpoint: dir,
        states,
        rows,
    })
}

/// Everything the quickstart measured.
#[derive(Debug, Serialize)]
pub struct QuickstartReport {
    pub command: &'static str,
    pub out: std::path::PathBuf,
    /// The dataset's success rate (its behaviour policy's) and the trained policy's on
    /// train objects: the quickstart shows learning when the second is above the first.
    pub data_success_rate: f64,
    pub trained_gsr_train_objects: f64,
    pub renders: Vec<RenderReport>,
    pub policy_table: PolicyTable,
    pub collect: CollectReport,
    pub dataset_stats: Stats,
    pub train: crate::learner::run::TrainSummary,
    pub eval: Vec<crate::learner::run::EvalPoint>,
    pub bench_sim: SimBench,
}

impl std::fmt::Display for QuickstartReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "results in {}", self.out.display())
    }
}

/// The main job end to end on a small default (README's first command): renders of both
/// scenes, the behaviour-policy table, a 300-trajectory dataset, 120 iterations of
/// QT-Opt(PSO)+CQL evaluated on train and test objects, and the simulator benchmark, all
/// under `out`. On a software adapter the learner runs on flex unless `learner_gpu`.
/// The shipped QT-Opt(PSO)+Regular config, the quickstart's learner by default.
const SHIPPED_LEARNER: &str = include_str!("../configs/qtopt_pso_cql.toml");
/// The quickstart's budget: about 2 minutes on a 2-core CPU.
const QS_RESOLUTION: u32 = 32;
const QS_TRAJECTORIES: u32 = 2000;
const QS_ITERATIONS: u64 = 600;

/// The quickstart's learning curve: GSR on train and test objects over the iterations, with
/// the dataset's own success rate as a line.
fn quickstart_curve(run: &Path, data_rate: f64, path: &Path) -> Result<()> {
    let log = crate::learner::run::RunDir::new(run).eval_log();
    let text = std::fs::read_to_string(&log).map_err(|e| Error::io(&log, e))?;
    let pts = crate::learner::run::parse_eval_points(&text);
    let last = pts.iter().map(|p| p.iteration).max().unwrap_or(1).max(1) as f64;
    let frame = crate::plot::Frame {
        size: (800, 480),
        caption: "quickstart: QT-Opt(PSO)+Regular against its data",
        caption_font: 22,
        x: 0.0..last,
        x_desc: "iteration",
        y_desc: "grasp success rate",
    };
    crate::plot::unit_chart(path, &frame, |chart| {
        for (set, colour) in [
            (
                ObjectSet::Train,
                plotters::style::RGBAColor(31, 119, 180, 1.0),
            ),
            (
                ObjectSet::Test,
                plotters::style::RGBAColor(255, 127, 14, 1.0),
            ),
        ] {
            crate::plot::line(
                chart,
                pts.iter()
                    .filter(|p| p.objects == set)
                    .map(|p| (p.iteration as f64, p.gsr)),
                colour,
                format!(
                    "trained policy, {} objects",
                    format!("{set:?}").to_lowercase()
                ),
            )?;
        }
        crate::plot::line(
            chart,
            [(0.0, data_rate), (last, data_rate)],
            plotters::style::RGBAColor(90, 90, 90, 1.0),
            format!("the data's success rate ({:.0}%)", 100.0 * data_rate),
        )
    })
}

pub fn quickstart(
    cfg: &Config,
    out: &Path,
    seed: u64,
    learner_gpu: bool,
    ctx: Option<Arc<GpuContext>>,
    progress: bool,
) -> Result<QuickstartReport> {
    let cfg = cfg.clone();
    let out = out.to_path_buf();
    ensure_dir(&out)?;
    eprintln!("[1/5] rendering 16 envs x 6 expert steps, both scenes");
    let mut renders = Vec::new();
    for scene in [Scene::Single, Scene::Multi] {
        let mut c = cfg.clone();
        c.sim.scene = scene;
        let dir = out.join(format!("render_{}", format!("{scene:?}").to_lowercase()));
        renders.push(do_render(
            &c,
            seed,
            16,
            6,
            PolicyKind::Expert,
            &dir,
            ctx.clone(),
        )?);
    }
    eprintln!("[2/5] behaviour-policy success rates (1000 episodes each)");
    let table = do_policy_table(&cfg, seed, 1000, 1000, ctx.clone())?;
    eprintln!("{table}");
    eprintln!(
        "[3/5] collecting a {QS_TRAJECTORIES}-trajectory random-policy dataset (single object, {QS_RESOLUTION} x {QS_RESOLUTION})"
    );
    let ds = out.join("dataset_single_random");
    let opts = CollectOpts {
        out: ds.clone(),
        envs: 1000,
        shard: (0, 1),
        resume: false,
        force: true,
        progress,
    };
    let mut dcfg = cfg.clone();
    dcfg.sim.scene = Scene::Single;
    dcfg.sim.resolution = QS_RESOLUTION;
    let collected = do_collect(
        &dcfg,
        seed,
        (PolicyKind::Random, QS_TRAJECTORIES as u64, 500),
        opts,
        ctx.clone(),
    )?;
    let ds_stats = stats(&DatasetReader::open(&ds)?);
    eprintln!("{}", stats_human(&ds_stats));
    do_show(&ds, &out.join("dataset_frames.png"), 6)?;
    // The learner: on a software adapter (lavapipe) burn's first step spends minutes
    // compiling and autotuning kernels, so the quickstart trains on flex (CPU) there.
    let learner_ctx = match &ctx {
        Some(c) if c.is_software() && !learner_gpu => {
            eprintln!(
                "note: software adapter; the quickstart learner runs on burn's CPU backend (flex); --learner-gpu forces the adapter"
            );
            None
        }
        other => other.clone(),
    };
    // the shipped QT-Opt(PSO)+Regular learner unless a --config gave other learner tables,
    // with the quickstart's budget on top
    let mut tf = if cfg.learner() == Config::default().learner() {
        Config::parse(SHIPPED_LEARNER, Path::new("configs/qtopt_pso_cql.toml"))?.learner()
    } else {
        cfg.learner()
    };
    tf.train.iterations = QS_ITERATIONS;
    tf.train.batch_size = 128;
    tf.train.eval_every = 100;
    tf.train.eval_episodes = 50;
    tf.train.checkpoint_every = 0;
    tf.train.seed = seed;
    tf.act.population = Some(64);
    tf.act.iterations = Some(4);
    eprintln!(
        "[4/5] training QT-Opt(PSO)+Regular for {QS_ITERATIONS} iterations (batch 128), evaluating every 100 on 50 episodes"
    );
    let run_dir = out.join("run_pso_cql");
    let topts = TrainOpts {
        dataset: ds.clone(),
        out: run_dir.clone(),
        resume: false,
        force: true,
        progress,
    };
    let trained = train(tf, &topts, learner_ctx.clone())?;
    eprintln!(
        "train objects: AUGSRC {:.1}, CV {:.1}; curve {}",
        trained.train.augsrc,
        trained.train.cv,
        crate::learner::run::RunDir::new(&run_dir)
            .curve_png()
            .display()
    );
    let evals: Vec<crate::learner::run::EvalPoint> = [ObjectSet::Train, ObjectSet::Test]
        .into_iter()
        .map(|set| {
            let mut sc = dcfg.sim.clone();
            sc.objects = set;
            eval_checkpoint(&run_dir, &sc, set, 100, seed, None, learner_ctx.clone())
        })
        .collect::<Result<_>>()?;
    let data_rate = ds_stats.success_rate;
    eprintln!(
        "success rate: the data (random policy) {:.1}% [{:.1}, {:.1}]",
        100.0 * data_rate,
        100.0 * ds_stats.success_ci95.0,
        100.0 * ds_stats.success_ci95.1
    );
    for e in &evals {
        eprintln!(
            "              the trained policy, {} objects {:.1}% [{:.1}, {:.1}] over {} episodes",
            format!("{:?}", e.objects).to_lowercase(),
            100.0 * e.gsr,
            100.0 * e.ci95.0,
            100.0 * e.ci95.1,
            e.episodes
        );
    }
    let curve = out.join("learning_curve.png");
    quickstart_curve(&run_dir, data_rate, &curve)?;
    eprintln!("curve with the data's rate: {}", curve.display());
    eprintln!("[5/5] simulator benchmark (256 envs x 10 steps)");
    let args = SimBenchArgs {
        envs: 256,
        steps: 10,
        cpu_envs: 64,
        cpu_steps: 3,
        policy: PolicyKind::Random,
    };
    let b = do_bench_sim(&cfg, seed, args, ctx)?;
    eprintln!("{}", bench_human(&b));
    let r = QuickstartReport {
        command: "quickstart",
        out: out.clone(),
        data_success_rate: ds_stats.success_rate,
        trained_gsr_train_objects: evals[0].gsr,
        renders,
        policy_table: table,
        collect: collected,
        dataset_stats: ds_stats,
        train: trained,
        eval: evals,
        bench_sim: b,
    };
    save_config(&out, &cfg, &serde_json::to_value(&r).expect("json"))?;
    Ok(r)
}

/// What `heatmap` wrote.
#[derive(Debug, Serialize)]
pub struct HeatmapReport {
    pub command: &'static str,
    pub out: std::path::PathBuf,
    /// The trajectory steps drawn (0-based), those of `steps` the trajectory has.
    pub steps: Vec<usize>,
    pub grid: usize,
    pub q_min: f32,
    pub q_max: f32,
}

impl std::fmt::Display for HeatmapReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "wrote {} (steps {:?}, Q in [{:.3}, {:.3}])",
            self.out.display(),
            self.steps,
            self.q_min,
            self.q_max
        )
    }
}

/// Q-value heatmaps over (dx, dy) at fixed (dz, dphi) for `steps` of the first dataset
/// trajectory (paper Figs. 10-11), drawn into the PNG `out`.
pub fn do_heatmap(
    checkpoint: &Path,
    dataset: &Path,
    out: &Path,
    steps: &[usize],
    grid: usize,
    (dz, dphi): (f32, f32),
    ctx: &Option<Arc<GpuContext>>,
) -> Result<HeatmapReport> {
    use crate::learner::heatmap::{draw, output_png, q_grid, trajectory_states};
    use burn::tensor::{Tensor, TensorData};
    crate::config::check_range_u("grid", grid as u32, 3, 201)?;
    if steps.is_empty() || steps.len() > 8 {
        return Err(Error::invalid("steps", steps.len(), "1..=8 steps"));
    }
    for (k, v) in [("dz", dz), ("dphi", dphi)] {
        if !(-1.0..=1.0).contains(&v) {
            return Err(Error::invalid(k, v, "[-1, 1]"));
        }
    }
    let data = DatasetReader::open(dataset)?;
    let sim = data.sim.clone();
    let dev = burn_device(ctx)?;
    let (q, _) = load_checkpoint(checkpoint, &sim, &dev)?;
    let (frames, ts, used) = trajectory_states(&data, steps, sim.t_max as f32)?;
    let res = sim.resolution as usize;
    let n = used.len();
    let ft = Tensor::<4>::from_data(TensorData::new(frames.clone(), [n, 4, res, res]), &dev);
    let tt = Tensor::<1>::from_data(TensorData::new(ts, [n]), &dev);
    let qv = q_grid(&q.policy_net(), ft, tt, grid, dz, dphi, &dev)?; // [n, grid, grid]
    let labels: Vec<String> = used
        .iter()
        .map(|s| format!("step {} (dz = {dz}, dphi = {dphi})", s + 1))
        .collect();
    let png = output_png(out)?;
    draw(&png, &frames, res, &qv, grid, &labels, sim.action_frame)?;
    Ok(HeatmapReport {
        command: "heatmap",
        out: png,
        steps: used,
        grid,
        q_min: qv.iter().cloned().fold(f32::MAX, f32::min),
        q_max: qv.iter().cloned().fold(f32::MIN, f32::max),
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
