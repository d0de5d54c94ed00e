//! The `grasplab` command line. Library errors map to one message and exit code 2.

use burn::module::Module;
use clap::{Args, Parser, Subcommand, ValueEnum};
use grasplab::bench::{SimBench, bench_cpu, bench_gpu, peak_rss_bytes};
use grasplab::collect::{
    ActionSource, CollectOpts, CollectSpec, LearnedPolicy, collect_with, merge, parse_shard,
};
use grasplab::config::{ActionFrame, FileConfig, ObjectSet, Scene, SimConfig};
use grasplab::dataset::{DatasetReader, Stats, stats};
use grasplab::error::{Error, Result};
use grasplab::gpu::GpuContext;
use grasplab::io::{ensure_dir, obs_grid, write_atomic, write_png};
use grasplab::learner::diagnose::{Actor, DiagnoseOpts, diagnose};
use grasplab::learner::eval::act;
use grasplab::learner::maximizer::{Maximizer, MaximizerKind};
use grasplab::learner::qtopt::{QtOpt, TrainFile};
use grasplab::learner::run::{
    TrainOpts, burn_device, checkpoint_dir, dataset_sim, device_name, eval_checkpoint, eval_point,
    train,
};
use grasplab::sim::{AnySim, PolicyKind, SimSetup, run_episodes, wilson95};
use rand::SeedableRng;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum DeviceChoice {
    /// The wgpu device (hardware preferred, software adapter as fallback).
    Gpu,
    /// The CPU reference simulator (and burn's flex backend for learning).
    Cpu,
}

#[derive(Parser)]
#[command(
    name = "grasplab",
    version,
    about = "GPU-batched grasping simulator, datasets and offline QT-Opt"
)]
struct Cli {
    #[command(flatten)]
    global: Global,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Args, Clone)]
struct Global {
    /// Where to run: gpu (wgpu) or cpu (reference simulator).
    #[arg(long, global = true, value_enum, default_value_t = DeviceChoice::Gpu)]
    device: DeviceChoice,
    /// Force an adapter by name substring (also GRASPLAB_ADAPTER).
    #[arg(long, global = true)]
    adapter: Option<String>,
    /// TOML config file (see configs/default.toml); flags override it.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// Print the figures as one JSON object on stdout.
    #[arg(long, global = true)]
    json: bool,
}

#[derive(Args, Clone)]
struct SimFlags {
    /// Scene: single or multi (overrides sim.scene).
    #[arg(long, value_enum)]
    scene: Option<Scene>,
    /// Object set (overrides sim.objects).
    #[arg(long, value_enum)]
    objects: Option<ObjectSet>,
    /// Image side in pixels, 16..=256 (overrides sim.resolution).
    #[arg(long)]
    resolution: Option<u32>,
    /// Frame of an action's dx, dy: world or gripper (overrides sim.action_frame).
    #[arg(long, value_enum)]
    action_frame: Option<ActionFrame>,
    /// Root seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Subcommand)]
enum Cmd {
    /// Adapter, backend, driver and the limits that matter.
    Info,
    /// PNG grids of what the wrist cameras see over a few steps of a policy.
    Render {
        #[command(flatten)]
        sim: SimFlags,
        #[arg(long, default_value_t = 16)]
        envs: u32,
        #[arg(long, default_value_t = 4)]
        steps: u32,
        #[arg(long, value_enum, default_value_t = PolicyKind::Expert)]
        policy: PolicyKind,
        #[arg(long)]
        out: PathBuf,
    },
    /// Throughput benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
    },
    /// Success rates of the behaviour policies on both scenes (exact episode counts).
    PolicyTable {
        #[command(flatten)]
        sim: SimFlags,
        #[arg(long, default_value_t = 10_000)]
        episodes: u32,
        /// Envs simulated at once.
        #[arg(long, default_value_t = 10_000)]
        batch: u32,
    },
    /// Collect an offline dataset of whole trajectories with a behaviour policy.
    Collect {
        #[command(flatten)]
        sim: SimFlags,
        #[arg(long, value_enum, default_value_t = PolicyKind::Random)]
        policy: PolicyKind,
        #[arg(long, default_value_t = 20_000)]
        trajectories: u64,
        /// Envs simulated at once (does not change the result).
        #[arg(long, default_value_t = 4096)]
        envs: u32,
        /// Trajectories per shard file.
        #[arg(long, default_value_t = 500)]
        shard_trajectories: u32,
        /// Collect with a trained Q-network (a `train` run or checkpoint) instead of --policy.
        #[arg(long)]
        policy_checkpoint: Option<PathBuf>,
        /// Collect only part k of n (0-based), e.g. --shard 3/8; join with `dataset merge`.
        #[arg(long)]
        shard: Option<String>,
        /// Continue an interrupted collection in OUT.
        #[arg(long)]
        resume: bool,
        /// Replace a dataset already in OUT.
        #[arg(long)]
        force: bool,
        #[arg(long)]
        out: PathBuf,
    },
    /// Inspect and combine datasets.
    Dataset {
        #[command(subcommand)]
        what: DatasetCmd,
    },
    /// Grids of (variant, dataset, seed) training runs: run (resumable, shardable) and report.
    Experiment {
        #[command(subcommand)]
        what: ExperimentCmd,
    },
    /// Train offline QT-Opt (CEM or PSO, optional CQL) on a dataset, evaluating in the simulator.
    Train {
        /// Dataset directory (from `collect`).
        #[arg(long)]
        dataset: PathBuf,
        /// Run directory (logs, checkpoints, curve, summary).
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        seed: Option<u64>,
        /// Override train.iterations.
        #[arg(long)]
        iterations: Option<u64>,
        /// Override train.eval_every.
        #[arg(long)]
        eval_every: Option<u64>,
        /// Override train.eval_episodes.
        #[arg(long)]
        eval_episodes: Option<u32>,
        /// Override train.batch_size.
        #[arg(long)]
        batch_size: Option<usize>,
        #[arg(long)]
        resume: bool,
        #[arg(long)]
        force: bool,
    },
    /// Evaluate a trained checkpoint in the simulator.
    Eval {
        /// A run directory or a checkpoint directory.
        #[arg(long)]
        checkpoint: PathBuf,
        #[command(flatten)]
        sim: SimFlags,
        #[arg(long, default_value_t = 1000)]
        episodes: u32,
    },
    /// Why a checkpoint acts as it does: Q calibration against Monte-Carlo returns, terminal
    /// AUC, Q of the expert's / behaviour's / maximiser's actions on evaluation states,
    /// greedy behaviour statistics and an episode dump (OUT/episodes.jsonl).
    Diagnose {
        /// A run directory or a checkpoint directory.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Dataset for the calibration; best one the network did not train on.
        #[arg(long)]
        dataset: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Dataset trajectories for the calibration, 1..=100000.
        #[arg(long, default_value_t = 500)]
        trajectories: usize,
        /// Evaluation episodes (CPU reference simulator), 1..=65536.
        #[arg(long, default_value_t = 100)]
        episodes: u32,
        /// Object set of the evaluation episodes.
        #[arg(long, value_enum, default_value_t = ObjectSet::Train)]
        objects: ObjectSet,
        /// Policy that drives the episodes (all three are scored at every state).
        #[arg(long, value_enum, default_value_t = Actor::Greedy)]
        actor: Actor,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Q-value heatmaps over (dx, dy) for steps of a dataset trajectory (paper Figs. 10-11).
    Heatmap {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        dataset: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Steps of the trajectory (0-based); default the first, third and fifth.
        #[arg(long, value_delimiter = ',', default_value = "0,2,4")]
        steps: Vec<usize>,
        /// Grid points per axis, 3..=201.
        #[arg(long, default_value_t = 41)]
        grid: usize,
        /// The fixed dz and dphi.
        #[arg(long, default_value_t = -1.0, allow_hyphen_values = true)]
        dz: f32,
        #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
        dphi: f32,
    },
    /// Grid search of PSO settings on a trained network: mean Q reached on dataset states.
    PsoGrid {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        dataset: PathBuf,
        /// States scored per setting.
        #[arg(long, default_value_t = 256)]
        states: usize,
        /// Also evaluate each setting in the simulator with this many episodes (0: off).
        #[arg(long, default_value_t = 0)]
        episodes: u32,
    },
    /// The main job on a small default: render, policy rates, collect, train, evaluate, benchmark.
    Quickstart {
        #[arg(long, default_value = "out/quickstart")]
        out: PathBuf,
        /// Train on the adapter even when it is a software one.
        #[arg(long)]
        learner_gpu: bool,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

#[derive(Subcommand)]
enum DatasetCmd {
    /// Table 1 columns (trajectories, average steps) and more.
    Stats { dir: PathBuf },
    /// A PNG grid of frames from several trajectories.
    Show {
        dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 6)]
        trajectories: u32,
    },
    /// The paper's six datasets ({single, multi} x {random, expert, mixed}) into
    /// OUT/<scene>_<policy>, reusing finished ones; "mixed" stands in for "replay".
    MakeAll {
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        sim: SimFlags,
        #[arg(long, default_value_t = 20_000)]
        trajectories: u64,
        #[arg(long, default_value_t = 4096)]
        envs: u32,
        #[arg(long, default_value_t = 500)]
        shard_trajectories: u32,
    },
    /// Join the parts of a `--shard k/n` collection into one dataset.
    Merge {
        out: PathBuf,
        parts: Vec<PathBuf>,
        #[arg(long)]
        force: bool,
    },
}

#[derive(Subcommand)]
enum ExperimentCmd {
    /// Run every cell of a plan (configs/experiments/*.toml) under OUT/<variant>/<dataset>/seed<k>;
    /// finished cells are skipped, unfinished ones resume.
    Run {
        plan: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Run only cells i with i mod n = k (0-based), e.g. --shard 3/8.
        #[arg(long)]
        shard: Option<String>,
    },
    /// Tables (report.md/.csv/.json) and per-dataset curves from the cells under DIR.
    Report { dir: PathBuf },
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Per-action latency of CEM and PSO at equal budget, 1 env and amortised over N.
    Act {
        #[command(flatten)]
        sim: SimFlags,
        #[arg(long, default_value_t = 256)]
        envs: u32,
        #[arg(long, default_value_t = 10)]
        repeats: u32,
    },
    /// SGD steps/s at a batch size and the share of each phase.
    Train {
        #[arg(long)]
        dataset: PathBuf,
        #[arg(long, default_value_t = 256)]
        batch: usize,
        #[arg(long, default_value_t = 10)]
        steps: u32,
        /// Also measure burn's own conv2d (qnet.conv = "burn") in the same process.
        #[arg(long)]
        baseline: bool,
    },
    /// Minibatch sampling rate of the dataset reader (and upload to the device).
    Dataset {
        dir: PathBuf,
        #[arg(long, default_value_t = 256)]
        batch: usize,
        #[arg(long, default_value_t = 50)]
        iters: u32,
    },
    /// Env-steps/s and frames/s of the GPU path and the CPU reference in one run.
    Sim {
        #[command(flatten)]
        sim: SimFlags,
        #[arg(long, default_value_t = 4096)]
        envs: u32,
        #[arg(long, default_value_t = 50)]
        steps: u32,
        /// Envs for the CPU reference (default: min(envs, 256)).
        #[arg(long)]
        cpu_envs: Option<u32>,
        /// Steps for the CPU reference (default: min(steps, 10)).
        #[arg(long)]
        cpu_steps: Option<u32>,
        #[arg(long, value_enum, default_value_t = PolicyKind::Random)]
        policy: PolicyKind,
    },
}

fn load_config(g: &Global, f: &SimFlags) -> Result<FileConfig> {
    let mut cfg = match &g.config {
        Some(p) => FileConfig::load(p)?,
        None => FileConfig::default(),
    };
    if let Some(s) = f.scene {
        cfg.sim.scene = s;
    }
    if let Some(o) = f.objects {
        cfg.sim.objects = o;
    }
    if let Some(r) = f.resolution {
        cfg.sim.resolution = r;
    }
    if let Some(a) = f.action_frame {
        cfg.sim.action_frame = a;
    }
    cfg.sim.validate()?;
    Ok(cfg)
}

fn context(g: &Global) -> Result<Option<Arc<GpuContext>>> {
    match g.device {
        DeviceChoice::Cpu => Ok(None),
        DeviceChoice::Gpu => Ok(Some(Arc::new(GpuContext::new(g.adapter.as_deref())?))),
    }
}

fn check_range(key: &str, v: u32, lo: u32, hi: u32) -> Result<()> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(Error::invalid(key, v, &format!("{lo}..={hi}")))
    }
}

fn emit(g: &Global, value: &serde_json::Value, human: &str) {
    if g.json {
        println!("{value}");
    } else {
        println!("{human}");
    }
}

fn cmd_info(g: &Global) -> Result<()> {
    let ctx = GpuContext::new(g.adapter.as_deref())?;
    let r = ctx.report();
    let v = serde_json::to_value(&r).expect("report serialises");
    let human = format!(
        "adapter  {}\nbackend  {}\ntype     {} (software: {})\ndriver   {} {}\nmax_buffer_size                  {}\nmax_storage_buffer_binding_size  {}\nmax_storage_buffers_per_stage    {}\nmax_workgroups_per_dimension     {}\nmax_invocations_per_workgroup    {}",
        r.name,
        r.backend,
        r.device_type,
        r.software,
        r.driver,
        r.driver_info,
        r.max_buffer_size,
        r.max_storage_buffer_binding_size,
        r.max_storage_buffers_per_shader_stage,
        r.max_compute_workgroups_per_dimension,
        r.max_compute_invocations_per_workgroup
    );
    emit(g, &v, &human);
    Ok(())
}

fn save_config(out: &Path, cfg: &FileConfig, extra: &serde_json::Value) -> Result<()> {
    write_atomic(&out.join("config.toml"), cfg.to_toml().as_bytes())?;
    write_atomic(
        &out.join("run.json"),
        serde_json::to_string_pretty(extra)
            .expect("json")
            .as_bytes(),
    )
}

fn do_render(
    cfg: &FileConfig,
    seed: u64,
    envs: u32,
    steps: u32,
    policy: PolicyKind,
    out: &Path,
    ctx: Option<Arc<GpuContext>>,
) -> Result<serde_json::Value> {
    check_range("envs", envs, 1, 1024)?;
    check_range("steps", steps, 0, 64)?;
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
    let v = json!({
        "command": "render", "scene": cfg.sim.scene, "envs": envs, "steps": steps,
        "policy": policy.name(), "seed": seed, "resolution": cfg.sim.resolution,
        "device": if matches!(sim, AnySim::Gpu(_)) { "gpu" } else { "cpu" },
        "files": files,
    });
    save_config(out, cfg, &v)?;
    Ok(v)
}

/// Sizes of one `bench sim` run.
struct SimBenchArgs {
    envs: u32,
    steps: u32,
    cpu_envs: u32,
    cpu_steps: u32,
    policy: PolicyKind,
}

fn do_bench_sim(
    cfg: &FileConfig,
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
    check_range("envs", envs, 1, 1 << 22)?;
    check_range("steps", steps, 1, 100_000)?;
    check_range("cpu-envs", cpu_envs, 1, 1 << 20)?;
    check_range("cpu-steps", cpu_steps, 1, 100_000)?;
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

fn bench_human(b: &SimBench) -> String {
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

fn do_policy_table(
    cfg: &FileConfig,
    seed: u64,
    episodes: u32,
    batch: u32,
    ctx: Option<Arc<GpuContext>>,
) -> Result<serde_json::Value> {
    check_range("episodes", episodes, 1, 10_000_000)?;
    check_range("batch", batch, 1, 1 << 20)?;
    let mut rows = Vec::new();
    let pb = grasplab::io::progress_bar(6, "runs", true);

    for scene in [Scene::Single, Scene::Multi] {
        for policy in [PolicyKind::Uniform, PolicyKind::Random, PolicyKind::Expert] {
            let mut sim = cfg.sim.clone();
            sim.scene = scene;
            pb.set_message(format!("{scene:?}/{}", policy.name()));
            let mut setup = SimSetup::new(sim, policy, seed);
            setup.policy_cfg = cfg.policy.clone();
            let st = run_episodes(&setup, episodes, batch, ctx.clone())?;
            let (lo, hi) = wilson95(st.successes, st.episodes);
            rows.push(json!({
                "scene": scene, "policy": policy.name(), "episodes": st.episodes,
                "success_rate": st.success_rate(), "ci95": [lo, hi],
                "mean_length": st.mean_length(),
            }));
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    Ok(json!({"command": "policy-table", "seed": seed, "objects": cfg.sim.objects, "rows": rows}))
}

fn table_human(v: &serde_json::Value) -> String {
    let mut s = String::from("scene   policy   episodes  success  95% CI          mean steps\n");
    for r in v["rows"].as_array().into_iter().flatten() {
        s += &format!(
            "{:<7} {:<8} {:>8}  {:>6.1}%  [{:>5.1}, {:>5.1}]%  {:>5.2}\n",
            r["scene"].as_str().unwrap_or(""),
            r["policy"].as_str().unwrap_or(""),
            r["episodes"],
            100.0 * r["success_rate"].as_f64().unwrap_or(0.0),
            100.0 * r["ci95"][0].as_f64().unwrap_or(0.0),
            100.0 * r["ci95"][1].as_f64().unwrap_or(0.0),
            r["mean_length"].as_f64().unwrap_or(0.0)
        );
    }
    s
}

fn do_collect(
    cfg: &FileConfig,
    seed: u64,
    spec_args: (PolicyKind, u64, u32),
    opts: CollectOpts,
    ctx: Option<Arc<GpuContext>>,
) -> Result<serde_json::Value> {
    do_collect_with(cfg, seed, spec_args, opts, ctx, None)
}

fn do_collect_with(
    cfg: &FileConfig,
    seed: u64,
    spec_args: (PolicyKind, u64, u32),
    opts: CollectOpts,
    ctx: Option<Arc<GpuContext>>,
    learned: Option<&Path>,
) -> Result<serde_json::Value> {
    let (policy, trajectories, shard_trajectories) = spec_args;
    let spec = CollectSpec {
        sim: cfg.sim.clone(),
        policy,
        policy_cfg: cfg.policy.clone(),
        trajectories,
        shard_trajectories,
        seed,
    };
    let source = match learned {
        Some(p) => ActionSource::Learned(Box::new(LearnedPolicy::load(p, &spec.sim, &ctx)?)),
        None => ActionSource::Behaviour,
    };
    let disk = disk_write_rate(&opts.out)?;
    let t0 = std::time::Instant::now();
    let m = collect_with(&spec, &opts, ctx, &source)?;
    let secs = t0.elapsed().as_secs_f64();
    let bytes: u64 = m.shards.iter().map(|s| s.bytes).sum();
    Ok(json!({
        "command": "collect", "out": opts.out, "part": m.part, "shards": m.shards.len(),
        "trajectories": m.trajectories, "transitions": m.transitions, "seconds": secs,
        "transitions_per_s": m.transitions as f64 / secs, "bytes": bytes,
        "bytes_per_transition": bytes as f64 / m.transitions.max(1) as f64,
        "successes": m.shards.iter().map(|s| s.successes).sum::<u64>(), "device": m.device,
        "disk_write_mb_per_s": disk, "written_mb_per_s": bytes as f64 / 1e6 / secs,
    }))
}

/// Raw write rate (MB/s) of the output's file system: 64 MB written and fsynced, then removed.
fn disk_write_rate(out: &Path) -> Result<f64> {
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

fn stats_human(s: &Stats) -> String {
    format!(
        "trajectories {}  transitions {}  average trajectory steps {:.2}\nsuccess rate {:.1}% [{:.1}, {:.1}]  reward sum {}\naction mean {:?}\naction std  {:?}\n{} shards, {} bytes, {:.0} bytes/transition",
        s.trajectories,
        s.transitions,
        s.average_trajectory_steps,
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

fn do_show(dir: &Path, out: &Path, trajectories: u32) -> Result<serde_json::Value> {
    check_range("trajectories", trajectories, 1, 64)?;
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
    Ok(json!({"command": "dataset show", "out": out, "trajectories": rows}))
}

fn do_bench_dataset(
    dir: &Path,
    batch: usize,
    iters: u32,
    ctx: Option<Arc<GpuContext>>,
) -> Result<serde_json::Value> {
    check_range("iters", iters, 1, 1_000_000)?;
    check_range("batch", batch as u32, 1, 65_536)?;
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
    Ok(json!({
        "command": "bench dataset", "transitions": r.len(), "batch": batch, "iters": iters,
        "host_samples_per_s": (batch as f64 * iters as f64) / host,
        "device_samples_per_s": (batch as f64 * iters as f64) / upload,
        "device": ctx.as_ref().map_or("flex (cpu)".to_string(), |c| c.info.name.clone()),
    }))
}

fn train_file(g: &Global) -> Result<TrainFile> {
    match &g.config {
        Some(p) => TrainFile::load(p),
        None => Ok(TrainFile::default()),
    }
}

/// The simulator settings of a run (from its dataset), with flags on top.
fn run_sim(ckpt: &Path, f: &SimFlags) -> Result<SimConfig> {
    let run_dir = if ckpt.join("run.json").exists() {
        ckpt.to_path_buf()
    } else {
        ckpt.parent()
            .and_then(|p| p.parent())
            .map(Path::to_path_buf)
            .unwrap_or_default()
    };
    let rj = run_dir.join("run.json");
    let mut sim: SimConfig = match std::fs::read_to_string(&rj) {
        Ok(t) => {
            let v: serde_json::Value = serde_json::from_str(&t).map_err(|e| Error::Config {
                path: rj.clone(),
                message: e.to_string(),
            })?;
            grasplab::config::sim_from_spec(&v["dataset_spec"]["sim"]).map_err(|e| {
                Error::Config {
                    path: rj.clone(),
                    message: e,
                }
            })?
        }
        Err(_) => SimConfig::default(),
    };
    if let Some(s) = f.scene {
        sim.scene = s;
    }
    if let Some(o) = f.objects {
        sim.objects = o;
    }
    if let Some(r) = f.resolution {
        sim.resolution = r;
    }
    if let Some(a) = f.action_frame {
        sim.action_frame = a;
    }
    sim.validate()?;
    Ok(sim)
}

fn sync(dev: &burn::tensor::Device) -> Result<()> {
    dev.sync().map_err(|e| Error::Gpu(format!("{e:?}")))
}

fn do_bench_act(
    sim: &SimConfig,
    envs: u32,
    repeats: u32,
    ctx: &Option<Arc<GpuContext>>,
) -> Result<serde_json::Value> {
    use burn::tensor::{Distribution, Tensor};
    check_range("envs", envs, 1, 65_536)?;
    check_range("repeats", repeats, 1, 10_000)?;
    let dev = burn_device(ctx)?;
    let res = sim.resolution as usize;
    let file = TrainFile::default();
    let net = file.qnet.init(res, &dev);
    let mut rows = Vec::new();
    for kind in [MaximizerKind::Cem, MaximizerKind::Pso] {
        let mut maxi = file.maximizer();
        maxi.kind = kind;
        let time = |n: usize, reps: u32| -> Result<f64> {
            let obs = Tensor::<4>::random([n, 4, res, res], Distribution::Default, &dev);
            let t = Tensor::<1>::zeros([n], &dev);
            let _ = act(&net, &maxi, 0, obs.clone(), t.clone(), &dev).into_data(); // warm-up (compile, autotune)
            sync(&dev)?;
            let t0 = std::time::Instant::now();
            for r in 0..reps {
                let _ = act(&net, &maxi, r as u64, obs.clone(), t.clone(), &dev).into_data();
            }
            Ok(t0.elapsed().as_secs_f64() / reps as f64)
        };
        let one = time(1, repeats)?;
        let batched = time(envs as usize, repeats.div_ceil(4))?;
        // the per-env loop: N single-state searches, one host read at the end
        let obs1 = Tensor::<4>::random([1, 4, res, res], Distribution::Default, &dev);
        let t1 = Tensor::<1>::zeros([1], &dev);
        let t0 = std::time::Instant::now();
        let mut last = None;
        for i in 0..envs {
            last = Some(act(&net, &maxi, i as u64, obs1.clone(), t1.clone(), &dev));
        }
        let _ = last.map(|a| a.into_data());
        let looped = t0.elapsed().as_secs_f64();
        rows.push(json!({
            "maximizer": kind, "budget": maxi.budget(),
            "latency_ms_1_env": 1e3 * one,
            "envs": envs, "batched_ms": 1e3 * batched, "amortised_ms_per_action": 1e3 * batched / envs as f64,
            "loop_ms": 1e3 * looped, "loop_ms_per_action": 1e3 * looped / envs as f64,
            "batched_speedup_over_loop": looped / batched,
        }));
    }
    Ok(json!({"command": "bench act", "resolution": res, "device": device_name(ctx), "rows": rows}))
}

fn do_pso_grid(
    ckpt: &Path,
    dataset: &Path,
    states: usize,
    episodes: u32,
    ctx: &Option<Arc<GpuContext>>,
) -> Result<serde_json::Value> {
    use rand::SeedableRng;
    check_range("states", states as u32, 1, 65_536)?;
    let data = DatasetReader::open(dataset)?;
    let sim = dataset_sim(&data)?;
    let dev = burn_device(ctx)?;
    let dir = checkpoint_dir(ckpt);
    let mut q = QtOpt::load(&dir, sim.resolution as usize, sim.t_max, &dev)?;
    q.check_frame(sim.action_frame, &dir)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(99);
    let b = data.sample(states, &mut rng).to_tensors(&dev);
    let net = q.online.valid();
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
                let mut row = json!({"w0": w0, "c1": c, "c2": c, "vmax": vmax, "particles": pso.particles, "iterations": pso.iterations, "mean_q": v});
                if episodes > 0 {
                    q.maxi = maxi;
                    let p = eval_point(&q, &sim, ObjectSet::Train, episodes, 0, ctx)?;
                    row["gsr"] = json!(p.gsr);
                }
                rows.push(row);
            }
        }
    }
    rows.sort_by(|a, b| {
        b["mean_q"]
            .as_f64()
            .partial_cmp(&a["mean_q"].as_f64())
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    Ok(json!({"command": "pso-grid", "checkpoint": dir, "states": states, "rows": rows}))
}

fn run(cli: Cli) -> Result<()> {
    let g = &cli.global;
    match cli.cmd {
        Cmd::Info => cmd_info(g),
        Cmd::Render {
            sim,
            envs,
            steps,
            policy,
            out,
        } => {
            let cfg = load_config(g, &sim)?;
            check_range("envs", envs, 1, 1024)?;
            check_range("steps", steps, 0, 64)?;
            let ctx = context(g)?;
            let v = do_render(&cfg, sim.seed, envs, steps, policy, &out, ctx)?;
            emit(
                g,
                &v,
                &format!(
                    "wrote {} PNGs to {}",
                    v["files"].as_array().map_or(0, |f| f.len()),
                    out.display()
                ),
            );
            Ok(())
        }
        Cmd::Bench {
            what:
                BenchCmd::Sim {
                    sim,
                    envs,
                    steps,
                    cpu_envs,
                    cpu_steps,
                    policy,
                },
        } => {
            let cfg = load_config(g, &sim)?;
            let ctx = context(g)?;
            let args = SimBenchArgs {
                envs,
                steps,
                cpu_envs: cpu_envs.unwrap_or(envs.min(256)),
                cpu_steps: cpu_steps.unwrap_or(steps.min(10)),
                policy,
            };
            let b = do_bench_sim(&cfg, sim.seed, args, ctx)?;
            emit(
                g,
                &serde_json::to_value(&b).expect("json"),
                &bench_human(&b),
            );
            Ok(())
        }
        Cmd::PolicyTable {
            sim,
            episodes,
            batch,
        } => {
            let cfg = load_config(g, &sim)?;
            let ctx = context(g)?;
            let v = do_policy_table(&cfg, sim.seed, episodes, batch, ctx)?;
            emit(g, &v, &table_human(&v));
            Ok(())
        }
        Cmd::Collect {
            sim,
            policy,
            trajectories,
            envs,
            shard_trajectories,
            shard,
            resume,
            force,
            out,
            policy_checkpoint,
        } => {
            let cfg = load_config(g, &sim)?;
            let shard = match shard {
                Some(s) => parse_shard(&s)?,
                None => (0, 1),
            };
            let opts = CollectOpts {
                out,
                envs,
                shard,
                resume,
                force,
                progress: !g.json,
            };
            let ctx = context(g)?;
            let v = do_collect_with(
                &cfg,
                sim.seed,
                (policy, trajectories, shard_trajectories),
                opts,
                ctx,
                policy_checkpoint.as_deref(),
            )?;
            emit(
                g,
                &v,
                &format!(
                    "collected {} trajectories ({} transitions) in {:.1} s: {:.0} transitions/s, {:.0} bytes/transition -> {}",
                    v["trajectories"],
                    v["transitions"],
                    v["seconds"].as_f64().unwrap_or(0.0),
                    v["transitions_per_s"].as_f64().unwrap_or(0.0),
                    v["bytes_per_transition"].as_f64().unwrap_or(0.0),
                    v["out"].as_str().unwrap_or("")
                ),
            );
            Ok(())
        }
        Cmd::Experiment { what } => match what {
            ExperimentCmd::Run { plan, out, shard } => {
                let shard = match shard {
                    Some(s) => parse_shard(&s)?,
                    None => (0, 1),
                };
                let p = grasplab::experiment::Plan::load(&plan)?;
                let ctx = context(g)?;
                let r = grasplab::experiment::run(&p, &out, shard, ctx, !g.json)?;
                emit(g, &serde_json::to_value(&r).expect("json"), &r.to_string());
                if r.failed.is_empty() {
                    Ok(())
                } else {
                    Err(Error::Other(format!("{} cell(s) failed", r.failed.len())))
                }
            }
            ExperimentCmd::Report { dir } => {
                let r = grasplab::experiment::report(&dir)?;
                emit(g, &serde_json::to_value(&r).expect("json"), &r.to_string());
                Ok(())
            }
        },
        Cmd::Dataset { what } => match what {
            DatasetCmd::MakeAll {
                out,
                sim,
                trajectories,
                envs,
                shard_trajectories,
            } => {
                let cfg = load_config(g, &sim)?;
                let base = CollectSpec {
                    sim: cfg.sim.clone(),
                    policy: PolicyKind::Random,
                    policy_cfg: cfg.policy.clone(),
                    trajectories,
                    shard_trajectories,
                    seed: sim.seed,
                };
                let ctx = context(g)?;
                let r = grasplab::collect::make_all(&base, &out, envs, ctx, !g.json)?;
                emit(g, &serde_json::to_value(&r).expect("json"), &r.to_string());
                Ok(())
            }
            DatasetCmd::Stats { dir } => {
                let r = DatasetReader::open(&dir)?;
                let s = stats(&r);
                emit(
                    g,
                    &serde_json::to_value(&s).expect("json"),
                    &stats_human(&s),
                );
                Ok(())
            }
            DatasetCmd::Show {
                dir,
                out,
                trajectories,
            } => {
                let v = do_show(&dir, &out, trajectories)?;
                emit(g, &v, &format!("wrote {}", out.display()));
                Ok(())
            }
            DatasetCmd::Merge { out, parts, force } => {
                let m = merge(&out, &parts, force)?;
                let v = json!({"command": "dataset merge", "out": out, "shards": m.shards.len(), "trajectories": m.trajectories, "transitions": m.transitions});
                emit(
                    g,
                    &v,
                    &format!(
                        "merged {} shards ({} trajectories) into {}",
                        m.shards.len(),
                        m.trajectories,
                        out.display()
                    ),
                );
                Ok(())
            }
        },
        Cmd::Bench {
            what: BenchCmd::Dataset { dir, batch, iters },
        } => {
            let ctx = context(g)?;
            let v = do_bench_dataset(&dir, batch, iters, ctx)?;
            emit(
                g,
                &v,
                &format!(
                    "{} transitions; batch {}: {:.0} samples/s on the host, {:.0} samples/s including upload to {}",
                    v["transitions"],
                    batch,
                    v["host_samples_per_s"].as_f64().unwrap_or(0.0),
                    v["device_samples_per_s"].as_f64().unwrap_or(0.0),
                    v["device"].as_str().unwrap_or("")
                ),
            );
            Ok(())
        }
        Cmd::Train {
            dataset,
            out,
            seed,
            iterations,
            eval_every,
            eval_episodes,
            batch_size,
            resume,
            force,
        } => {
            let mut file = train_file(g)?;
            if let Some(s) = seed {
                file.train.seed = s;
            }
            if let Some(i) = iterations {
                file.train.iterations = i;
            }
            if let Some(e) = eval_every {
                file.train.eval_every = e;
            }
            if let Some(e) = eval_episodes {
                file.train.eval_episodes = e;
            }
            if let Some(b) = batch_size {
                file.train.batch_size = b;
            }
            file.validate()?;
            let ctx = context(g)?;
            let opts = TrainOpts {
                dataset,
                out,
                resume,
                force,
                progress: !g.json,
            };
            let v = train(file, &opts, ctx)?;
            emit(
                g,
                &v,
                &format!(
                    "trained {} iterations ({:.1} ms/iteration on {}); train objects: AUGSRC {:.1}, CV {:.1}, final GSR {}; test objects: AUGSRC {:.1}; results in {}",
                    v["iterations"],
                    v["ms_per_iteration"].as_f64().unwrap_or(0.0),
                    v["device"].as_str().unwrap_or(""),
                    v["train"]["augsrc"].as_f64().unwrap_or(0.0),
                    v["train"]["cv"].as_f64().unwrap_or(0.0),
                    v["train"]["final_gsr"],
                    v["test"]["augsrc"].as_f64().unwrap_or(0.0),
                    v["out"].as_str().unwrap_or("")
                ),
            );
            Ok(())
        }
        Cmd::Eval {
            checkpoint,
            sim,
            episodes,
        } => {
            check_range("episodes", episodes, 1, 1_000_000)?;
            let sc = run_sim(&checkpoint, &sim)?;
            let ctx = context(g)?;
            let p = eval_checkpoint(&checkpoint, &sc, sc.objects, episodes, sim.seed, ctx)?;
            let v = serde_json::to_value(&p).expect("json");
            emit(
                g,
                &v,
                &format!(
                    "{:?} scene, {:?} objects: GSR {:.1}% [{:.1}, {:.1}] over {} episodes (mean {:.2} steps)",
                    sc.scene,
                    p.objects,
                    100.0 * p.gsr,
                    100.0 * p.ci95.0,
                    100.0 * p.ci95.1,
                    p.episodes,
                    p.mean_length
                ),
            );
            Ok(())
        }
        Cmd::Diagnose {
            checkpoint,
            dataset,
            out,
            trajectories,
            episodes,
            objects,
            actor,
            seed,
        } => {
            let ctx = context(g)?;
            let opts = DiagnoseOpts {
                checkpoint,
                dataset,
                out,
                trajectories,
                episodes,
                objects,
                actor,
                seed,
            };
            let r = diagnose(&opts, &ctx)?;
            emit(g, &serde_json::to_value(&r).expect("json"), &r.to_string());
            Ok(())
        }
        Cmd::Heatmap {
            checkpoint,
            dataset,
            out,
            steps,
            grid,
            dz,
            dphi,
        } => {
            use grasplab::learner::heatmap::{draw, q_grid, trajectory_states};
            check_range("grid", grid as u32, 3, 201)?;
            if steps.is_empty() || steps.len() > 8 {
                return Err(Error::invalid("steps", steps.len(), "1..=8 steps"));
            }
            for (k, v) in [("dz", dz), ("dphi", dphi)] {
                if !(-1.0..=1.0).contains(&v) {
                    return Err(Error::invalid(k, v, "[-1, 1]"));
                }
            }
            let data = DatasetReader::open(&dataset)?;
            let sim = dataset_sim(&data)?;
            let ctx = context(g)?;
            let dev = burn_device(&ctx)?;
            let dir = checkpoint_dir(&checkpoint);
            let q = QtOpt::load(&dir, sim.resolution as usize, sim.t_max, &dev)?;
            q.check_frame(sim.action_frame, &dir)?;
            let (frames, ts, used) = trajectory_states(&data, &steps, sim.t_max as f32);
            let res = sim.resolution as usize;
            let n = used.len();
            let ft = burn::tensor::Tensor::<4>::from_data(
                burn::tensor::TensorData::new(frames.clone(), [n, 4, res, res]),
                &dev,
            );
            let tt =
                burn::tensor::Tensor::<1>::from_data(burn::tensor::TensorData::new(ts, [n]), &dev);
            let qv = q_grid(&q.online.valid(), ft, tt, grid, dz, dphi, &dev)?;
            let labels: Vec<String> = used
                .iter()
                .map(|s| format!("step {} (dz = {dz}, dphi = {dphi})", s + 1))
                .collect();
            draw(&out, &frames, res, &qv, grid, &labels)?;
            let v = json!({"command": "heatmap", "out": out, "steps": used, "grid": grid,
                "q_min": qv.iter().cloned().fold(f32::MAX, f32::min), "q_max": qv.iter().cloned().fold(f32::MIN, f32::max)});
            emit(g, &v, &format!("wrote {}", out.display()));
            Ok(())
        }
        Cmd::PsoGrid {
            checkpoint,
            dataset,
            states,
            episodes,
        } => {
            let ctx = context(g)?;
            let v = do_pso_grid(&checkpoint, &dataset, states, episodes, &ctx)?;
            let mut h = String::from("w0   c1=c2 vmax  mean Q   GSR\n");
            for r in v["rows"].as_array().into_iter().flatten() {
                h += &format!(
                    "{:<4} {:<5} {:<5} {:.4}   {}\n",
                    r["w0"],
                    r["c1"],
                    r["vmax"],
                    r["mean_q"].as_f64().unwrap_or(0.0),
                    r.get("gsr").map_or("-".to_string(), |x| x.to_string())
                );
            }
            emit(g, &v, &h);
            Ok(())
        }
        Cmd::Bench {
            what: BenchCmd::Act { sim, envs, repeats },
        } => {
            let cfg = load_config(g, &sim)?;
            let ctx = context(g)?;
            let v = do_bench_act(&cfg.sim, envs, repeats, &ctx)?;
            let mut h = format!("device {}\n", v["device"].as_str().unwrap_or(""));
            for r in v["rows"].as_array().into_iter().flatten() {
                h += &format!(
                    "{:?} (budget {}): {:.2} ms/action for 1 env; {:.3} ms/action amortised over {} envs; per-env loop {:.2} ms/action; batched speed-up {:.1}x\n",
                    r["maximizer"].as_str().unwrap_or(""),
                    r["budget"],
                    r["latency_ms_1_env"].as_f64().unwrap_or(0.0),
                    r["amortised_ms_per_action"].as_f64().unwrap_or(0.0),
                    r["envs"],
                    r["loop_ms_per_action"].as_f64().unwrap_or(0.0),
                    r["batched_speedup_over_loop"].as_f64().unwrap_or(0.0)
                );
            }
            emit(g, &v, &h);
            Ok(())
        }
        Cmd::Bench {
            what:
                BenchCmd::Train {
                    dataset,
                    batch,
                    steps,
                    baseline,
                },
        } => {
            let ctx = context(g)?;
            let mut file = match &g.config {
                Some(p) => TrainFile::load(p)?,
                None => TrainFile::default(),
            };
            file.train.batch_size = batch;
            let data = DatasetReader::open(&dataset)?;
            let dev = burn_device(&ctx)?;
            let r = grasplab::learner::bench::bench_train(
                &data,
                &file,
                &dev,
                device_name(&ctx),
                steps,
                baseline,
            )?;
            emit(
                g,
                &serde_json::to_value(&r).expect("report serialises"),
                &r.to_string(),
            );
            Ok(())
        }
        Cmd::Quickstart {
            out,
            seed,
            learner_gpu,
        } => {
            let flags = SimFlags {
                scene: None,
                objects: None,
                resolution: None,
                action_frame: None,
                seed,
            };
            let cfg = load_config(g, &flags)?;
            let ctx = context(g)?;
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
            eprintln!("{}", table_human(&table));
            eprintln!("[3/5] collecting a 300-trajectory random-policy dataset (single object)");
            let ds = out.join("dataset_single_random");
            let opts = CollectOpts {
                out: ds.clone(),
                envs: 300,
                shard: (0, 1),
                resume: false,
                force: true,
                progress: !g.json,
            };
            let collected = do_collect(
                &cfg,
                seed,
                (PolicyKind::Random, 300, 100),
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
            eprintln!(
                "[4/5] training QT-Opt(PSO)+CQL for 120 iterations (batch 64), evaluating every 40 on 50 episodes"
            );
            let mut tf = TrainFile::default();
            tf.train.iterations = 120;
            tf.train.batch_size = 64;
            tf.train.eval_every = 40;
            tf.train.eval_episodes = 50;
            tf.train.checkpoint_every = 0;
            tf.train.seed = seed;
            let topts = TrainOpts {
                dataset: ds.clone(),
                out: out.join("run_pso_cql"),
                resume: false,
                force: true,
                progress: !g.json,
            };
            let trained = train(tf, &topts, learner_ctx.clone())?;
            eprintln!(
                "train objects: AUGSRC {:.1}, CV {:.1}; curve {}",
                trained["train"]["augsrc"].as_f64().unwrap_or(0.0),
                trained["train"]["cv"].as_f64().unwrap_or(0.0),
                out.join("run_pso_cql").join("success_curve.png").display()
            );
            let evals: Vec<serde_json::Value> = [ObjectSet::Train, ObjectSet::Test]
                .into_iter()
                .map(|set| {
                    let mut sc = cfg.sim.clone();
                    sc.objects = set;
                    eval_checkpoint(
                        &out.join("run_pso_cql"),
                        &sc,
                        set,
                        100,
                        seed,
                        learner_ctx.clone(),
                    )
                    .map(|p| serde_json::to_value(&p).expect("json"))
                })
                .collect::<Result<_>>()?;
            for e in &evals {
                eprintln!(
                    "eval {} objects: GSR {:.1}% over {} episodes",
                    e["objects"].as_str().unwrap_or(""),
                    100.0 * e["gsr"].as_f64().unwrap_or(0.0),
                    e["episodes"]
                );
            }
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
            let v = json!({"command": "quickstart", "out": out, "renders": renders, "policy_table": table, "collect": collected, "dataset_stats": ds_stats, "train": trained, "eval": evals, "bench_sim": b});
            save_config(&out, &cfg, &v)?;
            emit(g, &v, &format!("results in {}", out.display()));
            Ok(())
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if matches!(cli.global.device, DeviceChoice::Cpu) && std::env::var_os("BURN_DEVICE").is_none() {
        // burn's ModuleOptimizer::load_record builds the Adam state on `Device::default()`,
        // which with the wgpu feature is a wgpu device: on the CPU path that would start a
        // Vulkan instance (lavapipe, or a GPU) just to hold tensors moved to flex at the
        // next step. Make flex the default. SAFETY: no other thread exists yet.
        unsafe { std::env::set_var("BURN_DEVICE", "flex") };
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}
