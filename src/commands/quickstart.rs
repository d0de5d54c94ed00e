//! `quickstart`: the main job end to end on a small default.

#[allow(unused_imports)]
use super::*;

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
    pub train: crate::learner::harness::TrainSummary,
    pub eval: Vec<crate::learner::run::EvalPoint>,
    /// The GIF of the first 16 train-object evaluation episodes.
    pub video: std::path::PathBuf,
    pub bench_sim: SimBench,
}

/// The quickstart's headline figures with where they were measured (`quickstart --record`):
/// what the README quotes, through a generated block.
#[derive(Debug, Serialize)]
pub struct QuickstartRecord {
    pub format: &'static str,
    pub commit: String,
    pub machine: crate::experiment::Machine,
    pub seed: u64,
    /// The command's wall time, seconds.
    pub seconds: f64,
    pub trajectories: u64,
    pub iterations: u64,
    pub data_success_rate: f64,
    /// The trained policy's last evaluation on each object set.
    pub trained_gsr_train_objects: f64,
    pub trained_gsr_test_objects: Option<f64>,
}

impl QuickstartRecord {
    /// `device`: the simulator's adapter and the learner's backend, in words.
    pub fn of(v: &QuickstartReport, seconds: f64, seed: u64, device: String) -> Self {
        let last = |o: crate::config::ObjectSet| {
            v.eval
                .iter()
                .filter(|p| p.objects == o)
                .max_by_key(|p| p.iteration)
                .map(|p| p.gsr)
        };
        QuickstartRecord {
            format: "grasplab/quickstart-record/1",
            commit: crate::io::git_commit(),
            machine: crate::experiment::Machine::here(device),
            seed,
            seconds,
            trajectories: v.dataset_stats.trajectories,
            iterations: v.train.iterations,
            data_success_rate: v.data_success_rate,
            trained_gsr_train_objects: v.trained_gsr_train_objects,
            trained_gsr_test_objects: last(crate::config::ObjectSet::Test),
        }
    }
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
pub(crate) const SHIPPED_LEARNER: &str = include_str!("../../configs/qtopt_pso_cql.toml");
/// The quickstart's budget: about 2 minutes on a 2-core CPU.
pub(crate) const QS_RESOLUTION: u32 = 32;
pub(crate) const QS_TRAJECTORIES: u32 = 2000;
pub(crate) const QS_ITERATIONS: u64 = 600;

/// The quickstart's learning curve: GSR on train and test objects over the iterations, with
/// the dataset's own success rate as a line.
pub(crate) fn quickstart_curve(run: &Path, data_rate: f64, path: &Path) -> Result<()> {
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

/// The quickstart's learner: the shipped QT-Opt(PSO)+Regular unless a --config gave other
/// learner tables, with the quickstart's budget on top.
fn quickstart_learner(cfg: &Config, seed: u64) -> Result<crate::learner::qtopt::TrainFile> {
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
    Ok(tf)
}

/// The quickstart's trained policy on 100 train-object and 100 test-object episodes, the
/// first 16 train-object ones recorded as a GIF (and in the run's TensorBoard events).
fn evaluate_trained(
    run_dir: &Path,
    sim: &SimConfig,
    out: &Path,
    seed: u64,
    iteration: u64,
    learner_ctx: &Option<Arc<GpuContext>>,
) -> Result<(Vec<crate::learner::run::EvalPoint>, std::path::PathBuf)> {
    // the first 16 train-object episodes as a GIF (and in the run's TensorBoard events)
    let mut video = crate::sim::video::VideoRecorder::new(16, QS_RESOLUTION as usize, false)?;
    let mut evals = Vec::new();
    for set in [ObjectSet::Train, ObjectSet::Test] {
        let mut sc = sim.clone();
        sc.objects = set;
        let rec = (set == ObjectSet::Train)
            .then_some(&mut video as &mut dyn crate::sim::rollout::Recorder);
        evals.push(eval_checkpoint(
            run_dir,
            &sc,
            set,
            100,
            seed,
            None,
            learner_ctx.clone(),
            rec,
        )?);
    }
    let video_gif = out.join("eval_video.gif");
    write_eval_video(
        &video,
        run_dir,
        Some(&video_gif),
        ObjectSet::Train,
        iteration,
    )?;
    eprintln!(
        "video of 16 train-object episodes ({} grasped): {}",
        video.outcomes().0,
        video_gif.display()
    );
    Ok((evals, video_gif))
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
    let tf = quickstart_learner(&cfg, seed)?;
    eprintln!(
        "[4/5] training QT-Opt(PSO)+Regular for {QS_ITERATIONS} iterations (batch 128), evaluating every 100 on 50 episodes"
    );
    let run_dir = out.join("run_pso_cql");
    let topts = TrainOpts {
        force: true,
        progress,
        ..TrainOpts::offline(&ds, &run_dir)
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
    let (evals, video_gif) = evaluate_trained(
        &run_dir,
        &dcfg.sim,
        &out,
        seed,
        trained.iterations,
        &learner_ctx,
    )?;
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
        video: video_gif,
        bench_sim: b,
    };
    save_config(&out, &cfg, &serde_json::to_value(&r).expect("json"))?;
    Ok(r)
}
