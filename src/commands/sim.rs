//! `render`, `bench sim` and `policy-table`: the simulator's commands.

#[allow(unused_imports)]
use super::*;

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
    let (gpu, bytes, traffic, adapter, software) = match &ctx {
        Some(c) => {
            let (r, b, t) = bench_gpu(c.clone(), &setup, envs, steps)?;
            (
                Some(r),
                Some(b),
                Some(t),
                c.info.name.clone(),
                c.is_software(),
            )
        }
        None => (None, None, None, "none (--device cpu)".to_string(), false),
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
        gpu_traffic_per_step: traffic.map(|t| t[0]),
        gpu_collect_traffic_per_step: traffic.map(|t| t[1]),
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
