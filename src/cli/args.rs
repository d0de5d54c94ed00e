//! The command line's clap structs: every subcommand, its flags and their documented
//! defaults (what `grasplab --help` prints).

#[allow(unused_imports)]
use super::*;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DeviceChoice {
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
pub struct Cli {
    #[command(flatten)]
    pub global: Global,
    #[command(subcommand)]
    pub cmd: Cmd,
}

#[derive(Args, Clone)]
pub struct Global {
    /// Where to run: gpu (wgpu) or cpu (reference simulator).
    #[arg(long, global = true, value_enum, default_value_t = DeviceChoice::Gpu)]
    pub device: DeviceChoice,
    /// Force an adapter by name substring (also GRASPLAB_ADAPTER).
    #[arg(long, global = true)]
    pub(crate) adapter: Option<String>,
    /// TOML config file (see configs/default.toml); flags override it.
    #[arg(long, global = true)]
    pub(crate) config: Option<PathBuf>,
    /// Print the figures as one JSON object on stdout.
    #[arg(long, global = true)]
    pub(crate) json: bool,
    /// Override one config key, `table.key=value` (repeatable; after --config, before the
    /// other flags), validated like the file: e.g. `--set sim.close_on_palm=false`.
    #[arg(long = "set", global = true, value_name = "TABLE.KEY=VALUE")]
    pub(crate) sets: Vec<String>,
}

#[derive(Args, Clone)]
pub struct SimFlags {
    /// Scene: single or multi (overrides sim.scene).
    #[arg(long, value_enum)]
    pub(crate) scene: Option<Scene>,
    /// Object set (overrides sim.objects).
    #[arg(long, value_enum)]
    pub(crate) objects: Option<ObjectSet>,
    /// Image side in pixels, 16..=256 (overrides sim.resolution).
    #[arg(long)]
    pub(crate) resolution: Option<u32>,
    /// Frame of an action's dx, dy: world or gripper (overrides sim.action_frame).
    #[arg(long, value_enum)]
    pub(crate) action_frame: Option<ActionFrame>,
    /// Root seed.
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
}

#[derive(Subcommand)]
pub enum Cmd {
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
    /// The documentation's generated blocks, from the records under results/.
    Docs {
        #[command(subcommand)]
        what: DocsCmd,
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
        #[command(flatten)]
        search: SearchFlags,
        #[command(flatten)]
        video: VideoFlags,
    },
    /// Why a checkpoint acts as it does: Q calibration against Monte-Carlo returns, terminal
    /// AUC, Q of the expert's / behaviour's / maximiser's actions on evaluation states,
    /// greedy behaviour statistics and an episode dump (OUT/episodes.jsonl).
    Diagnose(DiagnoseOpts),
    /// A QT-Opt checkpoint's acting Q-network as one safetensors file (docs/weights.md),
    /// with probe states and grasplab's Q values for them (a numpy reader:
    /// python/pysrc/grasplab/qnet.py).
    ExportWeights {
        /// A run directory or a checkpoint directory.
        checkpoint: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Probe states (evaluation scenes, timesteps and uniform actions), 1..=1024.
        #[arg(long, default_value_t = 16)]
        probe: u32,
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
        /// Draw each step at the dz and dphi of the greedy action there (the checkpoint's
        /// `[act]` search) instead of --dz / --dphi: Q around what the policy does.
        #[arg(long, conflicts_with_all = ["dz", "dphi"])]
        at_greedy: bool,
        /// Also write the report as a record to this JSON file (results/heatmaps/, beside
        /// the PNG).
        #[arg(long)]
        record: Option<PathBuf>,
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
    /// CEM's and PSO's picks on one trained network, at the training and the acting budget,
    /// against the best Q any search found (the optimisation the paper credits PSO with,
    /// apart from learning); optionally the success rate of acting with each.
    SearchQuality {
        /// A QT-Opt run directory or checkpoint directory.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Dataset whose transitions give the states (the training data is the natural one).
        #[arg(long)]
        dataset: PathBuf,
        /// Transitions sampled from the dataset, 1..=4096.
        #[arg(long, default_value_t = 256)]
        states: usize,
        /// Seed of the sample and of the searches' random streams.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The reference searches (both maximisers, no dz prior): population, 2..=4096.
        #[arg(long, default_value_t = 2048)]
        reference_population: usize,
        /// The reference searches' iterations, 1..=64.
        #[arg(long, default_value_t = 16)]
        reference_iterations: usize,
        /// Train-object episodes of acting with each maximiser (0: none), 0..=65536.
        #[arg(long, default_value_t = 0)]
        episodes: u32,
        /// Also write the report as a record to this JSON file (results/search-quality/).
        #[arg(long)]
        record: Option<PathBuf>,
    },
    /// The DrQ-v2 baseline (paper Figure 5): online training on the batched simulator.
    Drqv2 {
        #[command(subcommand)]
        what: DrqCmd,
    },
    /// The Decision Transformer baseline (paper Figure 9): offline on a dataset.
    Dt {
        #[command(subcommand)]
        what: DtCmd,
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
        /// Also write its headline figures as a record, `DIR/quickstart-<host>-<device>.json`
        /// (wall time, the data's and the trained policy's success rates, machine, commit),
        /// for the README's generated block (`results/quickstart`).
        #[arg(long)]
        record: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
pub enum DtCmd {
    /// Train the Decision Transformer offline on a dataset, evaluating every dt.eval_every
    /// iterations in the dataset's scene like `train`; checkpoints and exact --resume.
    Train {
        /// Dataset directory (from `collect`).
        #[arg(long)]
        dataset: PathBuf,
        /// Run directory (logs, checkpoints, curve, summary).
        #[arg(long)]
        out: PathBuf,
        /// Override dt.seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Override dt.iterations.
        #[arg(long)]
        iterations: Option<u64>,
        /// Override dt.eval_every (0: off).
        #[arg(long)]
        eval_every: Option<u64>,
        /// Override dt.eval_episodes.
        #[arg(long)]
        eval_episodes: Option<u32>,
        /// Override dt.checkpoint_every.
        #[arg(long)]
        checkpoint_every: Option<u64>,
        /// Override dt.target_return (the return evaluation conditions on).
        #[arg(long)]
        target_return: Option<f32>,
        #[arg(long)]
        resume: bool,
        #[arg(long)]
        force: bool,
    },
}

#[derive(Subcommand)]
pub enum DrqCmd {
    /// Write an online run's replay buffer (its latest checkpoint) as a dataset
    /// (policy "drqv2-replay": the paper's "replay" datasets).
    ExportReplay {
        /// The online run (or its checkpoint directory).
        #[arg(long)]
        run: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Trajectories per shard file.
        #[arg(long, default_value_t = 500)]
        shard_trajectories: u32,
        /// Only the first N trajectories the buffer ever received (the paper's replay
        /// datasets are its first 20,000); refused if the buffer has dropped any of them.
        /// Without it: every trajectory the buffer holds.
        #[arg(long)]
        first: Option<u64>,
        /// Replace a dataset already in OUT.
        #[arg(long)]
        force: bool,
    },
    /// Train DrQ-v2 online: --envs envs step in parallel with the actor, one SGD step per
    /// iteration; logs every drqv2.log_every iterations, checkpoints, exact --resume.
    Train {
        #[command(flatten)]
        sim: SimFlags,
        /// Envs stepped in parallel (overrides drqv2.envs): each iteration steps every env once.
        #[arg(long)]
        envs: Option<u32>,
        /// Override drqv2.iterations.
        #[arg(long)]
        iterations: Option<u64>,
        /// Override drqv2.sgd_per_iteration.
        #[arg(long)]
        sgd_per_iteration: Option<u32>,
        /// Override drqv2.eval_every (0: off).
        #[arg(long)]
        eval_every: Option<u64>,
        /// Override drqv2.eval_episodes.
        #[arg(long)]
        eval_episodes: Option<u32>,
        /// Override drqv2.checkpoint_every.
        #[arg(long)]
        checkpoint_every: Option<u64>,
        /// Override drqv2.replay_capacity (transitions).
        #[arg(long)]
        replay_capacity: Option<u64>,
        /// Train offline from this dataset (paper Figure 8) instead of online.
        #[arg(long)]
        dataset: Option<PathBuf>,
        /// Run directory (logs, checkpoints, curve, summary).
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        resume: bool,
        #[arg(long)]
        force: bool,
    },
}

#[derive(Subcommand)]
pub enum DatasetCmd {
    /// Table 1 columns (trajectories, average steps) and more.
    Stats {
        dir: PathBuf,
        /// Also write them as a small record, FOLDER/<dataset name>.json (with the
        /// manifest's CRC-32 and the collection spec), from which `docs generate` builds
        /// the datasets table of docs/results.md.
        #[arg(long, value_name = "FOLDER")]
        record: Option<PathBuf>,
    },
    /// A PNG grid of frames from several trajectories.
    Show {
        dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 6)]
        trajectories: u32,
    },
    /// The paper's six datasets ({single, multi} x {random, expert, mixed}) into
    /// OUT/<scene>_<policy>, reusing finished ones; with a DrQ-v2 run also the replay and
    /// DrQ-v2-expert datasets (without one, "mixed" stands in for "replay").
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
        /// An online DrQ-v2 run on the single scene: adds single_replay (its replay buffer)
        /// and single_drqv2 (its greedy actor), the paper's replay and expert datasets.
        #[arg(long)]
        drqv2_single: Option<PathBuf>,
        /// The same for the multi scene (multi_replay, multi_drqv2).
        #[arg(long)]
        drqv2_multi: Option<PathBuf>,
    },
    /// The dataset's action log: each trajectory's (env, episode) key and actions, with its
    /// manifest (16 bytes a transition), from which `dataset rebuild` re-simulates it bit for
    /// bit on any machine. A learned policy's actions depend on the CPU that trained it;
    /// its dataset's log does not.
    LogActions {
        dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// A replay-buffer dataset: the online DrQ-v2 run it was exported from, for its
        /// trajectories' keys (default: the checkpoint its spec names).
        #[arg(long)]
        run: Option<PathBuf>,
    },
    /// Re-simulate a dataset from its action log (`dataset log-actions`) on the CPU
    /// reference into OUT, and check that it is the logged dataset byte for byte (its
    /// manifest, every shard's CRC-32 with it); nothing is left in OUT when it is not.
    Rebuild {
        log: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Envs simulated side by side (the bytes do not depend on it).
        #[arg(long, default_value_t = 4096)]
        envs: u32,
        /// Replace OUT if it exists (only once the rebuilt dataset is checked).
        #[arg(long)]
        force: bool,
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
pub enum DocsCmd {
    /// Rewrite every `<!-- generated:NAME -->` block of README.md and docs/*.md from results/.
    Generate {
        /// Write nothing; fail where a block differs from what the records give.
        #[arg(long)]
        check: bool,
        /// The repository root.
        #[arg(long, default_value = ".")]
        root: PathBuf,
    },
}

#[derive(Subcommand)]
pub enum ExperimentCmd {
    /// Run every cell of a plan (configs/experiments/*.toml) under OUT/<variant>/<dataset>/seed<k>;
    /// finished cells are skipped, unfinished ones resume.
    Run {
        plan: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Run only cells i with i mod n = k (0-based), e.g. --shard 3/8.
        #[arg(long)]
        shard: Option<String>,
        /// The order the cells run in (sharding applies to it): `plan` (variants, datasets,
        /// seeds) or `seed` (seeds outermost, then datasets, then variants: the variants of
        /// a dataset side by side from the first cells).
        #[arg(long, value_enum, default_value_t = crate::experiment::CellOrder::Plan)]
        order: crate::experiment::CellOrder,
        /// Run only these datasets' cells (comma-separated names of the plan's datasets),
        /// e.g. to repeat on another machine only the datasets whose data differ there; the
        /// plan itself is unchanged, and its other cells show as not done.
        #[arg(long, value_name = "NAMES")]
        datasets: Option<String>,
        /// Write each finished cell's record (summary, every evaluation point, a decimated
        /// training log, provenance) under DIR, e.g. results/<plan>; `experiment report DIR`
        /// reads it like OUT.
        #[arg(long, value_name = "DIR")]
        records: Option<PathBuf>,
        /// With --records: git-commit each record as its cell finishes.
        #[arg(long, requires = "records")]
        commit_records: bool,
    },
    /// Tables (report.md/.csv/.json) and per-dataset curves from the cells under DIR.
    Report {
        dir: PathBuf,
        /// Also measure CEM's and PSO's per-action latency here (`bench act`: 1 env and
        /// batched over --latency-envs).
        #[arg(long)]
        latency: bool,
        #[arg(long, default_value_t = 256)]
        latency_envs: u32,
        /// Report the curves of `experiment reeval --tag TAG` instead of the training
        /// curves (report-TAG.md/.csv/.json, curves-TAG_<dataset>.png).
        #[arg(long)]
        reeval: Option<String>,
    },
    /// Evaluate every finished QT-Opt cell's kept checkpoints (train.keep_checkpoints) again
    /// with another acting search, on train and test objects and the cells' own scenes
    /// (DIR/<cell>/reeval-TAG.jsonl); resumable. `report --reeval TAG` reports them.
    Reeval {
        dir: PathBuf,
        /// Names this acting; a tag cannot be reused with other settings.
        #[arg(long)]
        tag: String,
        /// Episodes per point and object set (default: the plan's eval_episodes).
        #[arg(long)]
        episodes: Option<u32>,
        #[command(flatten)]
        search: SearchFlags,
    },
    /// Compare the cell records under NEW (cells run again: `experiment run PLAN --records
    /// NEW ...`) with the committed records of the same cells under --against: every
    /// evaluation point, the training log and the summary, wall times left out.
    CompareRecords {
        new: PathBuf,
        #[arg(long)]
        against: PathBuf,
        /// Also write the comparison as a record to this JSON file (results/regenerated/).
        #[arg(long)]
        record: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
pub enum BenchCmd {
    /// Per-action latency of CEM and PSO at equal budget, 1 env and amortised over N.
    Act {
        #[command(flatten)]
        sim: SimFlags,
        #[arg(long, default_value_t = 256)]
        envs: u32,
        #[arg(long, default_value_t = 10)]
        repeats: u32,
        /// Also time the PyTorch peer (benches/peer_torch.py) in this sitting and print the
        /// ratio: `auto` runs it where python3 imports torch.
        #[arg(long, value_enum, default_value_t = crate::learner::peer::PeerMode::Auto)]
        peer: crate::learner::peer::PeerMode,
        /// Also write the JSON as a record, `DIR/act-<host>-<device>-<resolution>.json`, for
        /// the latency table of docs/results.md (`results/bench`).
        #[arg(long)]
        record: Option<PathBuf>,
    },
    /// SGD steps/s at a batch size and the share of each phase (QT-Opt), or the update rate
    /// of DrQ-v2 or the Decision Transformer (`--algorithm`, its `[drqv2]` / `[dt]` table).
    Train {
        #[arg(long)]
        dataset: PathBuf,
        /// The learner whose update is measured.
        #[arg(long, value_enum, default_value_t = crate::learner::Algorithm::Qtopt)]
        algorithm: crate::learner::Algorithm,
        /// Minibatch size (default: the config's; QT-Opt's default config: 256).
        #[arg(long)]
        batch: Option<usize>,
        #[arg(long, default_value_t = 10)]
        steps: u32,
        /// Also measure burn's own conv2d (qnet.conv, drqv2.conv or dt.conv = "burn") in
        /// the same process.
        #[arg(long)]
        baseline: bool,
        /// Also time the PyTorch peer's step of the same shapes (benches/peer_torch.py; QT-Opt
        /// with PSO on the CPU) and print the ratio: `auto` runs it where python3 imports torch.
        #[arg(long, value_enum, default_value_t = crate::learner::peer::PeerMode::Auto)]
        peer: crate::learner::peer::PeerMode,
        /// Also write the JSON (QT-Opt) as a record, `DIR/train-<host>-<device>-<resolution>.json`,
        /// for the generated step table of docs/performance.md (`results/bench`).
        #[arg(long)]
        record: Option<PathBuf>,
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

/// `eval --video`: an animated GIF of the first episodes of the evaluation.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct VideoFlags {
    /// Record the first K episodes (1..=64) as one tiled GIF, each tile framed green
    /// (grasped) or red (failed) when its episode ends; also written to the run's
    /// TensorBoard events as an image.
    #[arg(long, value_name = "K")]
    pub video: Option<usize>,
    /// Add each episode's depth image under its RGB image.
    #[arg(long)]
    pub video_depth: bool,
    /// Where to write the GIF (default RUN/eval_video.gif).
    #[arg(long, value_name = "FILE")]
    pub video_out: Option<PathBuf>,
}
