//! `bench act`, `pso-grid` and `heatmap`: the commands that look into a trained learner.

#[allow(unused_imports)]
use super::*;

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
    /// Head evaluations per action (the budget, times 4 with the mirror average).
    pub head_evals_per_action: usize,
    /// Multiply-adds x 2 of one head evaluation (action branch, the split first layer, the
    /// second layer, the logit) and of one state's encoding (conv blocks, the first layer's
    /// per-state half), and their sum per action.
    pub head_flop_per_eval: f64,
    pub encode_flop_per_state: f64,
    pub flop_per_action: f64,
    /// This device's matmul rate in this process (a 1024^3 product), the bound's peak.
    pub matmul_gflop_per_s: f64,
    /// The action's flop at that rate, and the measured time over it.
    pub bound_ms_per_action: f64,
    pub ratio_to_bound: f64,
    /// A 100-episode evaluation point at `episode_length` steps per episode (the shipped
    /// learner's measured mean is 5 of 15; finished episodes are not searched): 100 x
    /// `episode_length` x the amortised time per action.
    pub episode_length: f64,
    pub ms_per_100_episode_point: f64,
    /// On the wgpu path: what one step of a device-resident evaluation rollout of `envs`
    /// envs with this acting sends to and reads from the device (grasplab's own traffic;
    /// burn's kernels are not counted). None on the CPU path.
    pub eval_traffic_per_step: Option<crate::gpu::TrafficRate>,
    /// On the wgpu path, the same rollout step's learner side: the tensors the acting
    /// search uploads and reads back, and the kernels burn launches
    /// ([`crate::learner::transfer`]). None on the CPU path.
    pub eval_learner_transfers_per_step: Option<crate::learner::transfer::TransferRate>,
}

/// `bench act`: per-action latency of CEM and PSO at equal budget (the training search),
/// and of the greedy policy's own search (`[act]`, mirror average included).
#[derive(Clone, Debug, Serialize)]
pub struct ActBench {
    pub command: &'static str,
    pub resolution: usize,
    pub device: String,
    /// Where it ran: the machine and the commit (a record under results/bench with
    /// `bench act --record`).
    pub machine: crate::experiment::Machine,
    pub commit: String,
    pub rows: Vec<ActRow>,
    pub acting: ActingRow,
    /// The PyTorch peer's acting search of the same shapes (`benches/peer_torch.py act`).
    pub peer: crate::learner::peer::Peer,
    /// grasplab's amortised ms per action of the acting search / the peer's.
    pub acting_ratio_to_peer: Option<f64>,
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
        write!(
            f,
            "\n  {} head evaluations ({:.1} kflop each) + {:.1} Mflop of encoding = {:.1} Mflop per action; at this device's matmul rate ({:.1} Gflop/s) {:.3} ms: {:.1}x the bound; a 100-episode point at {} steps an episode: {:.2} s",
            a.head_evals_per_action,
            a.head_flop_per_eval / 1e3,
            a.encode_flop_per_state * if a.mirror_average { 4.0 } else { 1.0 } / 1e6,
            a.flop_per_action / 1e6,
            a.matmul_gflop_per_s,
            a.bound_ms_per_action,
            a.ratio_to_bound,
            a.episode_length,
            a.ms_per_100_episode_point / 1e3
        )?;
        match (&self.peer.result, self.acting_ratio_to_peer) {
            (Some(p), Some(r)) => write!(
                f,
                "\n  PyTorch peer (torch {}, {} threads): {:.3} ms/action amortised over {} envs; grasplab / PyTorch = {r:.2}",
                p.torch,
                p.threads,
                p.ms_per_action.unwrap_or(f64::NAN),
                p.envs.unwrap_or(0)
            )?,
            _ => write!(
                f,
                "\n  PyTorch peer: not run ({})",
                self.peer.note.as_deref().unwrap_or("-")
            )?,
        }
        Ok(())
    }
}

pub fn do_bench_act(
    sim: &SimConfig,
    file: &TrainFile,
    envs: u32,
    repeats: u32,
    ctx: &Option<Arc<GpuContext>>,
    peer: crate::learner::peer::PeerMode,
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
    // the flop of one action: its head evaluations and its state's encoding(s)
    let q = &file.qnet;
    let f1 = (q.conv_widths[2] + 1) as f64;
    let (h1, h2) = (q.hidden[0] as f64, q.hidden[1] as f64);
    let head = 2.0 * (4.0 * f1 + f1 * h1 + h1 * h2 + h2);
    let mut side = res;
    let mut cin = q.in_channels();
    let mut encode = 0.0;
    for &c in &q.conv_widths {
        side = (side - 1) / 2 + 1;
        encode += 2.0 * (side * side * c * cin * 9) as f64;
        cin = c;
    }
    encode += 2.0 * f1 * (side * side) as f64 * h1;
    let views = if mirror { 4 } else { 1 };
    let evals = am.budget() * views;
    let flop = evals as f64 * head + views as f64 * encode;
    let peak = {
        let a = Tensor::<2>::random([1024, 1024], Distribution::Default, &dev);
        let _ = a.clone().matmul(a.clone()).into_data(); // warm-up
        let t0 = std::time::Instant::now();
        for _ in 0..3 {
            let _ = a.clone().matmul(a.clone()).into_data();
        }
        3.0 * 2.0 * 1024f64.powi(3) / t0.elapsed().as_secs_f64() / 1e9
    };
    let amortised = 1e3 * batched / envs as f64;
    let bound = flop / (peak * 1e9) * 1e3;
    let episode_length = 5.0;
    let (eval_traffic_per_step, eval_learner_transfers_per_step) = match ctx {
        Some(c) => {
            let mut setup = SimSetup::new(sim.clone(), PolicyKind::Random, 0);
            setup.auto_reset = false;
            setup.env_base = crate::sim::EVAL_ENV_BASE;
            let mut s = AnySim::new(&setup, envs, Some(c.clone()))?;
            let policy = Greedy {
                net: &net,
                maxi: &am,
                dev: &dev,
                seed: 0,
                id_base: Some(0),
                checkpoint: None,
                mirror_average: mirror,
                skip_idle: true,
            };
            let (before, moved) = (c.traffic.read(), crate::learner::transfer::Transfers::now());
            crate::sim::rollout::rollout(&mut s, &policy, None)?;
            let steps = sim.t_max as u64;
            (
                Some(c.traffic.read().since(before).per(steps)),
                Some(
                    crate::learner::transfer::Transfers::now()
                        .since(moved)
                        .per(steps),
                ),
            )
        }
        None => (None, None),
    };
    let acting = ActingRow {
        maximizer: am.kind,
        budget: am.budget(),
        mirror_average: mirror,
        latency_ms_1_env: 1e3 * one,
        envs,
        amortised_ms_per_action: amortised,
        cost_over_training_search: 1e3 * batched / base,
        head_evals_per_action: evals,
        head_flop_per_eval: head,
        encode_flop_per_state: encode,
        flop_per_action: flop,
        matmul_gflop_per_s: peak,
        bound_ms_per_action: bound,
        ratio_to_bound: amortised / bound,
        episode_length,
        ms_per_100_episode_point: 100.0 * episode_length * amortised,
        eval_traffic_per_step,
        eval_learner_transfers_per_step,
    };
    let peer = acting_peer(file, &am, res, envs, repeats, ctx, peer);
    let acting_ratio_to_peer = peer
        .result
        .as_ref()
        .and_then(|p| p.ms_per_action)
        .map(|p| acting.amortised_ms_per_action / p);
    Ok(ActBench {
        command: "bench act",
        resolution: res,
        device: device_name(ctx),
        machine: crate::experiment::Machine::here(device_name(ctx)),
        commit: crate::io::git_commit(),
        rows,
        acting,
        peer,
        acting_ratio_to_peer,
    })
}

/// The PyTorch peer of the acting search, with its shapes
/// ([`crate::learner::peer::run_mirrored`]).
fn acting_peer(
    file: &TrainFile,
    am: &Maximizer,
    res: usize,
    envs: u32,
    repeats: u32,
    ctx: &Option<Arc<GpuContext>>,
    mode: crate::learner::peer::PeerMode,
) -> crate::learner::peer::Peer {
    use crate::learner::peer::{list, run_mirrored};
    let args = [
        "act".to_string(),
        "--envs".into(),
        envs.to_string(),
        "--resolution".into(),
        res.to_string(),
        "--repeats".into(),
        repeats.div_ceil(4).to_string(),
        "--pso".into(),
        list(&[am.pso.particles, am.pso.iterations]),
        "--dz-down".into(),
        am.pso.dz_down_fraction.to_string(),
        "--mirror".into(),
        if file.act.mirror_average { "1" } else { "0" }.into(),
    ];
    run_mirrored(mode, ctx.is_none(), am.kind, &file.qnet, args.to_vec())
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
                    let p = eval_point(&q, &sim, ObjectSet::Train, episodes, 0, ctx, None)?;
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

/// `search-quality`: CEM's and PSO's picks on one trained network against the best found
/// ([`crate::learner::search_quality`]), at `states` transitions sampled from `dataset`
/// (seed `seed`), with the reference searches at `reference` (population, iterations); with
/// `episodes` > 0 each acting maximiser also runs that many train-object episodes.
pub fn do_search_quality(
    ckpt: &Path,
    dataset: &Path,
    states: usize,
    seed: u64,
    reference: (usize, usize),
    episodes: u32,
    ctx: &Option<Arc<GpuContext>>,
) -> Result<crate::learner::search_quality::SearchQuality> {
    use crate::learner::search_quality::{Success, measure};
    let u = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
    crate::config::check_range_u("--states", u(states), 1, 4096)?;
    crate::config::check_range_u("--reference-population", u(reference.0), 2, 4096)?;
    crate::config::check_range_u("--reference-iterations", u(reference.1), 1, 64)?;
    crate::config::check_range_u("--episodes", episodes, 0, 65_536)?;
    let data = DatasetReader::open(dataset)?;
    let sim = data.sim.clone();
    let dev = burn_device(ctx)?;
    let (mut q, dir) = load_checkpoint(ckpt, &sim, &dev)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let b = data.sample(states, &mut rng).into_tensors(&dev);
    let (mut rows, versus, acting) = measure(&q, &b, seed, reference)?;
    if episodes > 0 {
        // the in-training evaluations' seed: the first `train.eval_episodes` episodes are
        // the scenes of the run's own evaluation points
        let eval_seed = q.file.train.seed;
        for (row, m) in rows.iter_mut().filter(|r| r.search == "acting").zip(acting) {
            q.act_maxi = m;
            let p = eval_point(&q, &sim, ObjectSet::Train, episodes, eval_seed, ctx, None)?;
            row.gsr = Some(Success {
                episodes: p.episodes,
                successes: p.successes,
                gsr: p.gsr,
                ci95: p.ci95,
                mean_length: p.mean_length,
            });
        }
    }
    Ok(crate::learner::search_quality::SearchQuality {
        command: "search-quality".into(),
        checkpoint: dir,
        iteration: q.iteration,
        trained_with: q.file.train.maximizer,
        cql_alpha: q.file.train.cql_alpha,
        dataset: dataset.to_path_buf(),
        dataset_manifest_crc32: crate::dataset::manifest_crc32(dataset)?,
        states,
        seed,
        rows,
        versus,
        machine: crate::experiment::Machine::here(device_name(ctx)),
        commit: crate::io::git_commit(),
    })
}

/// What `heatmap` wrote (also its record, with `--record`).
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct HeatmapReport {
    pub command: String,
    pub out: std::path::PathBuf,
    pub checkpoint: std::path::PathBuf,
    /// The checkpoint's training iteration.
    pub iteration: u64,
    pub dataset: std::path::PathBuf,
    pub dataset_manifest_crc32: String,
    /// The trajectory drawn: its index in the dataset's first shard (the first with every
    /// asked-for step).
    pub trajectory: usize,
    /// The trajectory steps drawn (0-based), those of `steps` the trajectory has.
    pub steps: Vec<usize>,
    pub grid: usize,
    /// Each step's fixed dz and dphi of its grid over (dx, dy).
    pub dz: Vec<f32>,
    pub dphi: Vec<f32>,
    /// With `--at-greedy`: each step's greedy action (the checkpoint's `[act]` search), whose
    /// dz and dphi its grid is drawn at.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub greedy: Option<Vec<[f32; 4]>>,
    pub q_min: f32,
    pub q_max: f32,
    pub commit: String,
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

/// Where a heatmap cuts the action space: at fixed (dz, dphi), or at each state's greedy
/// action's (dz, dphi).
#[derive(Clone, Copy, Debug)]
pub enum HeatmapSlice {
    Fixed { dz: f32, dphi: f32 },
    Greedy,
}

/// Q-value heatmaps over (dx, dy) at fixed (dz, dphi) for `steps` of the first dataset
/// trajectory (paper Figs. 10-11), drawn into the PNG `out`.
pub fn do_heatmap(
    checkpoint: &Path,
    dataset: &Path,
    out: &Path,
    steps: &[usize],
    grid: usize,
    slice: HeatmapSlice,
    ctx: &Option<Arc<GpuContext>>,
) -> Result<HeatmapReport> {
    use crate::learner::heatmap::{draw, output_png, q_grid, trajectory_states};
    use burn::tensor::{Tensor, TensorData};
    crate::config::check_range_u("grid", grid as u32, 3, 201)?;
    if steps.is_empty() || steps.len() > 8 {
        return Err(Error::invalid("steps", steps.len(), "1..=8 steps"));
    }
    if let HeatmapSlice::Fixed { dz, dphi } = slice {
        for (k, v) in [("dz", dz), ("dphi", dphi)] {
            if !(-1.0..=1.0).contains(&v) {
                return Err(Error::invalid(k, v, "[-1, 1]"));
            }
        }
    }
    let data = DatasetReader::open(dataset)?;
    let sim = data.sim.clone();
    let dev = burn_device(ctx)?;
    let (q, dir) = load_checkpoint(checkpoint, &sim, &dev)?;
    let picked = trajectory_states(&data, steps, sim.t_max as f32)?;
    let (frames, ts, used, trajectory) = (picked.frames, picked.t, picked.steps, picked.trajectory);
    let res = sim.resolution as usize;
    let n = used.len();
    let ft = Tensor::<4>::from_data(TensorData::new(frames.clone(), [n, 4, res, res]), &dev);
    let tt = Tensor::<1>::from_data(TensorData::new(ts, [n]), &dev);
    let net = q.policy_net();
    // each step's (dz, dphi): the given ones, or the greedy action's at that state
    let (greedy, slices) = match slice {
        HeatmapSlice::Fixed { dz, dphi } => (None, vec![(dz, dphi); n]),
        HeatmapSlice::Greedy => {
            let s = Scorer::new(&net, ft.clone(), tt.clone(), q.file.act.mirror_average);
            let ids: Vec<u32> = (0..n as u32).collect();
            let a = q.act_maxi.search(0, &ids, &dev, |x| s.score(x)).action; // [n, 4]
            let g = crate::action_log::quads(
                &a.reshape([n * 4])
                    .into_data()
                    .try_into_vec::<f32>()
                    .map_err(|e| Error::Other(format!("{e:?}")))?,
            );
            let at: Vec<(f32, f32)> = g.iter().map(|a| (a[2], a[3])).collect();
            (Some(g), at)
        }
    };
    let qv = q_grid(&net, ft, tt, grid, &slices, &dev)?; // [n, grid, grid]
    let labels: Vec<String> = used
        .iter()
        .zip(&slices)
        .map(|(s, (z, p))| match &greedy {
            Some(_) => format!("step {} (greedy dz = {z:.2}, dphi = {p:.2})", s + 1),
            None => format!("step {} (dz = {z}, dphi = {p})", s + 1),
        })
        .collect();
    let png = output_png(out)?;
    draw(&png, &frames, res, &qv, grid, &labels, sim.action_frame)?;
    Ok(HeatmapReport {
        command: "heatmap".into(),
        out: png,
        checkpoint: dir,
        iteration: q.iteration,
        dataset: dataset.to_path_buf(),
        dataset_manifest_crc32: crate::dataset::manifest_crc32(dataset)?,
        trajectory,
        steps: used,
        grid,
        dz: slices.iter().map(|s| s.0).collect(),
        dphi: slices.iter().map(|s| s.1).collect(),
        greedy,
        q_min: qv.iter().cloned().fold(f32::MAX, f32::min),
        q_max: qv.iter().cloned().fold(f32::MIN, f32::max),
        commit: crate::io::git_commit(),
    })
}

/// The GIF of an evaluation's first episodes: written to `out`, or to the run's
/// `eval_video.gif` (the run holding `checkpoint`), and added to the run's TensorBoard
/// events as the image `eval/<objects>/video` at the checkpoint's iteration. Returns the
/// GIF's path.
pub fn write_eval_video(
    rec: &crate::sim::video::VideoRecorder,
    checkpoint: &Path,
    out: Option<&Path>,
    objects: crate::config::ObjectSet,
    iteration: u64,
) -> Result<PathBuf> {
    // the run directory: the first of the checkpoint's folder and two above with a config
    let run = checkpoint
        .ancestors()
        .take(3)
        .find(|a| a.join("config.toml").exists())
        .unwrap_or(checkpoint)
        .to_path_buf();
    let path = out.map_or_else(|| run.join("eval_video.gif"), Path::to_path_buf);
    // encoded once: the same bytes go to the file and to the TensorBoard image
    let ((w, h), gif) = rec.gif()?;
    write_atomic(&path, &gif)?;
    let mut tb = crate::tensorboard::EventWriter::create(&run)?;
    let tag = format!("eval/{}/video", format!("{objects:?}").to_lowercase());
    tb.image(&tag, iteration, (h, w), gif)?;
    Ok(path)
}

/// What `export-weights` reports.
#[derive(Clone, Debug, Serialize)]
pub struct WeightsReport {
    pub command: &'static str,
    pub checkpoint: PathBuf,
    pub out: PathBuf,
    pub tensors: usize,
    pub parameters: usize,
    /// Probe states written with grasplab's Q values (`probe.*`).
    pub probe: usize,
    pub resolution: usize,
    pub t_max: u32,
}

impl std::fmt::Display for WeightsReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} tensors ({} parameters) of the {}x{} Q-network, with {} probe states and their Q values: {}",
            self.tensors,
            self.parameters,
            self.resolution,
            self.resolution,
            self.probe,
            self.out.display()
        )
    }
}

/// `grasplab export-weights`: a QT-Opt checkpoint's acting Q-network as one safetensors file
/// with the tensor names and layout of docs/weights.md, and `probe` evaluation-scene states
/// (observations, timesteps, actions) with the Q values grasplab computes for them, so a
/// reader can check its own forward pass (python/pysrc/grasplab/qnet.py does, in numpy).
pub fn export_weights(checkpoint: &Path, out: &Path, probe: u32) -> Result<WeightsReport> {
    use crate::learner::qtopt::QtOpt;
    use burn::tensor::activation::sigmoid;
    use burn::tensor::{Device, Tensor, TensorData};
    use safetensors::tensor::{Dtype, TensorView};
    Error::check("--probe", (1..=1024).contains(&probe), probe, "1..=1024")?;
    let dir = crate::learner::run::checkpoint_dir(checkpoint);
    let algorithm = crate::learner::Algorithm::of_checkpoint(&dir)?;
    if algorithm != crate::learner::Algorithm::Qtopt {
        return Err(Error::Mismatch {
            path: dir,
            what: "the checkpoint's algorithm",
            found: algorithm.name().into(),
            expected: "qtopt".into(),
            hint: "export-weights writes a QT-Opt Q-network",
        });
    }
    let st = QtOpt::read_state(&dir)?;
    let (Some(res), Some(t_max)) = (st.resolution, st.t_max) else {
        return Err(Error::Other(format!(
            "{}: the checkpoint does not record its image side and episode length (an old checkpoint); train it again to export it",
            dir.display()
        )));
    };
    let dev = Device::flex();
    let q = QtOpt::load(&dir, res, t_max, &dev)?;
    let net = q.policy_net();
    let named = net.named_tensors()?;
    // probe states: evaluation scenes, each at its own timestep, with uniform actions
    let n = probe as usize;
    let mut sim_cfg = crate::learner::run::RunInfo::find(&dir)?
        .map(|r| r.dataset_spec.sim)
        .unwrap_or_default();
    sim_cfg.resolution = res as u32;
    sim_cfg.t_max = t_max;
    sim_cfg.action_frame = q.action_frame;
    let mut setup = SimSetup::new(sim_cfg, PolicyKind::Random, 0);
    setup.env_base = crate::sim::EVAL_ENV_BASE;
    setup.auto_reset = false;
    let sim = crate::sim::cpu::CpuSim::new(&setup, probe);
    let obs = sim.obs.clone();
    let t: Vec<f32> = (0..n)
        .map(|i| (i as u32 % t_max) as f32 / t_max as f32)
        .collect();
    let key = crate::rng::stream_key(0x5eed, 17, 0x9e1);
    let a: Vec<f32> = (0..4 * n as u32)
        .map(|i| crate::rng::draw_range(key, i, -1.0, 1.0))
        .collect();
    let qv = sigmoid(net.forward(
        Tensor::<4>::from_data(TensorData::new(obs.clone(), [n, 4, res, res]), &dev),
        Tensor::<1>::from_data(TensorData::new(t.clone(), [n]), &dev),
        Tensor::<2>::from_data(TensorData::new(a.clone(), [n, 4]), &dev),
    ))
    .into_data()
    .try_into_vec::<f32>()
    .map_err(|e| Error::Other(format!("probe Q: {e:?}")))?;
    let mut all = named.clone();
    all.push(("probe.obs".into(), vec![n, 4, res, res], obs));
    all.push(("probe.t".into(), vec![n], t));
    all.push(("probe.action".into(), vec![n, 4], a));
    all.push(("probe.q".into(), vec![n], qv));
    let bytes: Vec<Vec<u8>> = all
        .iter()
        .map(|(_, _, v)| bytemuck::cast_slice(v).to_vec())
        .collect();
    let views: Vec<(String, TensorView)> = all
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), b)| {
            TensorView::new(Dtype::F32, shape.clone(), b)
                .map(|v| (name.clone(), v))
                .map_err(|e| Error::Other(format!("{name}: {e}")))
        })
        .collect::<Result<_>>()?;
    let mut meta: std::collections::HashMap<String, String> =
        net.export_metadata().into_iter().collect();
    meta.insert("format".into(), "grasplab-qnet/1".into());
    meta.insert("resolution".into(), res.to_string());
    meta.insert("t_max".into(), t_max.to_string());
    meta.insert(
        "action_frame".into(),
        format!("{:?}", q.action_frame).to_lowercase(),
    );
    meta.insert("iteration".into(), q.iteration.to_string());
    meta.insert("grasplab_version".into(), env!("CARGO_PKG_VERSION").into());
    let file = safetensors::serialize(views, Some(meta))
        .map_err(|e| Error::Other(format!("safetensors: {e}")))?;
    write_atomic(out, &file)?;
    Ok(WeightsReport {
        command: "export-weights",
        checkpoint: dir,
        out: out.to_path_buf(),
        tensors: named.len(),
        parameters: named.iter().map(|(_, _, v)| v.len()).sum(),
        probe: n,
        resolution: res,
        t_max,
    })
}
