//! The `grasplab` command line. Library errors map to one message and exit code 2.

use clap::{Args, Parser, Subcommand, ValueEnum};
use grasplab::bench::{SimBench, bench_cpu, bench_gpu, peak_rss_bytes};
use grasplab::config::{FileConfig, ObjectSet, Scene};
use grasplab::error::{Error, Result};
use grasplab::gpu::GpuContext;
use grasplab::io::{ensure_dir, obs_grid, write_atomic, write_png};
use grasplab::sim::{AnySim, PolicyKind, SimSetup, run_episodes, wilson95};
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
    /// The main job on a small default: render, policy success rates, benchmark.
    Quickstart {
        #[arg(long, default_value = "out/quickstart")]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

#[derive(Subcommand)]
enum BenchCmd {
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
    let pb = indicatif::ProgressBar::new(6);
    pb.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} runs, {per_sec}, ETA {eta} {msg}",
        )
        .expect("template"),
    );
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
        Cmd::Quickstart { out, seed } => {
            let flags = SimFlags {
                scene: None,
                objects: None,
                resolution: None,
                seed,
            };
            let cfg = load_config(g, &flags)?;
            let ctx = context(g)?;
            ensure_dir(&out)?;
            eprintln!("[1/3] rendering 16 envs x 6 expert steps, both scenes");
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
            eprintln!("[2/3] behaviour-policy success rates (1000 episodes each)");
            let table = do_policy_table(&cfg, seed, 1000, 1000, ctx.clone())?;
            eprintln!("{}", table_human(&table));
            eprintln!("[3/3] simulator benchmark (256 envs x 10 steps)");
            let args = SimBenchArgs {
                envs: 256,
                steps: 10,
                cpu_envs: 64,
                cpu_steps: 3,
                policy: PolicyKind::Random,
            };
            let b = do_bench_sim(&cfg, seed, args, ctx)?;
            eprintln!("{}", bench_human(&b));
            let v = json!({"command": "quickstart", "out": out, "renders": renders, "policy_table": table, "bench_sim": b});
            save_config(&out, &cfg, &v)?;
            emit(g, &v, &format!("results in {}", out.display()));
            Ok(())
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}
