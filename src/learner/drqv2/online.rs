//! Online DrQ-v2 (`grasplab drqv2 train` without a dataset), as the harness drives it: N
//! simulator envs step in parallel with the actor's noisy actions (uniform during the
//! warm-up), every finished trajectory enters the replay buffer, and each iteration takes
//! `sgd_per_iteration` SGD steps once the warm-up is over. A checkpoint holds the whole
//! state (networks, replay buffer, unfinished trajectories, the simulator's scene), so
//! `--resume` continues exactly. Also the export of the buffer as the paper's "replay"
//! datasets.

use super::{
    DrqFile, DrqV2, DrqV2Config, UpdateStats, WarmupPolicy, bytes_per_transition, eval_actor,
};
use crate::collect::{CollectOpts, OwnedTrajectory, write_dataset};
use crate::config::{ObjectSet, SimConfig};
use crate::dataset::{DatasetSpec, FORMAT_VERSION, Manifest};
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::learner::eval::{sim_obs, step_with};
use crate::learner::harness::{
    Cadence, Learner, Logged, Ran, Start, TrainOpts, TrainSummary, check_same_config, fit,
};
use crate::learner::replay::{Replay, Trajectory};
use crate::learner::run::{EvalPoint, RunDir, checkpoint_dir, read_state};
use crate::sim::pack::{Packer, pack_cpu};
use crate::sim::rollout::ActionSource;
use crate::sim::{AnySim, EnvState, OBJ_SLOTS, Object, PolicyKind, SimSetup};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

// ------------------------------------------------------------ binary snapshots

/// Little-endian writer/reader of the replay snapshot (`replay.bin`) of a checkpoint.
mod snap {
    use super::Trajectory;
    pub const MAGIC: &[u8; 8] = b"GLRPLY01";

    pub fn put_traj(out: &mut Vec<u8>, t: &Trajectory) {
        for v in [
            t.env,
            t.episode,
            t.actions.len() as u32,
            t.depth.len() as u32,
            t.success as u32,
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for a in &t.actions {
            out.extend_from_slice(bytemuck::cast_slice(a));
        }
        out.extend_from_slice(bytemuck::cast_slice(&t.rewards));
        out.extend_from_slice(&t.rgb);
        out.extend_from_slice(bytemuck::cast_slice(&t.depth));
    }

    pub struct Rd<'a>(pub &'a [u8]);
    impl Rd<'_> {
        pub fn take(&mut self, n: usize) -> Option<&[u8]> {
            if self.0.len() < n {
                return None;
            }
            let (a, b) = self.0.split_at(n);
            self.0 = b;
            Some(a)
        }
        pub fn u32(&mut self) -> Option<u32> {
            Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
        }
        pub fn u64(&mut self) -> Option<u64> {
            Some(u64::from_le_bytes(self.take(8)?.try_into().ok()?))
        }
        pub fn traj(&mut self, hw: usize) -> Option<Trajectory> {
            let env = self.u32()?;
            let episode = self.u32()?;
            let len = self.u32()? as usize;
            let dlen = self.u32()? as usize;
            let success = self.u32()? != 0;
            let actions: Vec<[f32; 4]> = bytemuck::pod_collect_to_vec(self.take(16 * len)?);
            let rewards: Vec<f32> = bytemuck::pod_collect_to_vec(self.take(4 * len)?);
            let rgb = self.take(3 * dlen)?.to_vec();
            let depth: Vec<u16> = bytemuck::pod_collect_to_vec(self.take(2 * dlen)?);
            if hw > 0 && !dlen.is_multiple_of(hw) {
                return None;
            }
            Some(Trajectory {
                env,
                episode,
                rgb,
                depth,
                actions,
                rewards,
                success,
            })
        }
    }
}

/// One line of `train_log.csv`: the paper's Figure 5 quantities at a log point.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct LogRow {
    pub iteration: u64,
    pub env_steps: u64,
    pub episodes: u64,
    /// Mean episode reward over the last 100 finished episodes (the reward is the sparse
    /// grasp outcome, so this equals their success rate; both are logged as the paper does).
    pub episode_reward: f64,
    pub gsr_last100: f64,
    pub mean_length_last100: f64,
    pub critic_loss: f32,
    pub actor_loss: f32,
    pub q: f32,
    pub std: f32,
    pub replay_transitions: u64,
}

const LOG_HEADER: &str = "iteration,env_steps,episodes,episode_reward,gsr_last100,mean_length_last100,critic_loss,actor_loss,q,std,replay_transitions";

impl LogRow {
    fn csv(&self) -> String {
        format!(
            "{},{},{},{},{},{},{},{},{},{},{}",
            self.iteration,
            self.env_steps,
            self.episodes,
            self.episode_reward,
            self.gsr_last100,
            self.mean_length_last100,
            self.critic_loss,
            self.actor_loss,
            self.q,
            self.std,
            self.replay_transitions
        )
    }
    fn parse(line: &str) -> Option<LogRow> {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != LOG_HEADER.split(',').count() {
            return None;
        }
        Some(LogRow {
            iteration: f[0].parse().ok()?,
            env_steps: f[1].parse().ok()?,
            episodes: f[2].parse().ok()?,
            episode_reward: f[3].parse().ok()?,
            gsr_last100: f[4].parse().ok()?,
            mean_length_last100: f[5].parse().ok()?,
            critic_loss: f[6].parse().ok()?,
            actor_loss: f[7].parse().ok()?,
            q: f[8].parse().ok()?,
            std: f[9].parse().ok()?,
            replay_transitions: f[10].parse().ok()?,
        })
    }
}

/// A DrQ-v2 checkpoint's `state.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DrqState {
    /// The learner that wrote this checkpoint (read as drqv2 where a checkpoint written
    /// before the key lacks it).
    #[serde(default = "super::drqv2_algorithm")]
    pub algorithm: crate::learner::Algorithm,
    pub iteration: u64,
    pub updates: u64,
    pub env_steps: u64,
    pub episodes: u64,
    /// Outcomes (success, length) of the last 100 finished episodes, oldest first.
    pub recent: Vec<(bool, u32)>,
    pub resolution: usize,
    pub sim: SimConfig,
    pub config: DrqV2Config,
}

/// Save the whole online state into `dir`: networks and optimisers, `state.json`, the
/// replay buffer and the envs' unfinished trajectories (`replay.bin`), and the simulator's
/// states and objects (`scene.bin`).
fn save_online(
    dir: &Path,
    agent: &DrqV2,
    state: &DrqState,
    replay: &Replay,
    pending: &[Trajectory],
    sim: &AnySim,
) -> Result<()> {
    agent.save_nets(dir)?;
    let mut buf =
        Vec::with_capacity((replay.transitions * bytes_per_transition(replay.resolution)) as usize);
    buf.extend_from_slice(snap::MAGIC);
    buf.extend_from_slice(&replay.added.to_le_bytes());
    buf.extend_from_slice(&(replay.trajs.len() as u64).to_le_bytes());
    buf.extend_from_slice(&(pending.len() as u64).to_le_bytes());
    for t in replay.trajs.iter().chain(pending) {
        snap::put_traj(&mut buf, t);
    }
    crate::io::write_atomic(&dir.join("replay.bin"), &buf)?;
    let (states, objects) = sim.scene()?;
    let mut sc = Vec::new();
    sc.extend_from_slice(&(states.len() as u64).to_le_bytes());
    sc.extend_from_slice(bytemuck::cast_slice(&states));
    sc.extend_from_slice(bytemuck::cast_slice(&objects));
    crate::io::write_atomic(&dir.join("scene.bin"), &sc)?;
    crate::io::write_atomic(
        &dir.join("state.json"),
        serde_json::to_string_pretty(state)
            .expect("json")
            .as_bytes(),
    )
}

fn corrupt(path: &Path) -> Error {
    Error::Checkpoint {
        path: path.to_path_buf(),
        action: "load",
        what: "replay snapshot",
        message: "truncated or not a grasplab replay snapshot".into(),
    }
}

/// Read `replay.bin`: (trajectories added, finished trajectories, unfinished ones).
fn load_replay(dir: &Path, hw: usize) -> Result<(u64, Vec<Trajectory>, Vec<Trajectory>)> {
    let p = dir.join("replay.bin");
    let bytes = std::fs::read(&p).map_err(|e| Error::io(&p, e))?;
    let mut r = snap::Rd(&bytes);
    if r.take(8) != Some(&snap::MAGIC[..]) {
        return Err(corrupt(&p));
    }
    let added = r.u64().ok_or_else(|| corrupt(&p))?;
    let nf = r.u64().ok_or_else(|| corrupt(&p))? as usize;
    let np = r.u64().ok_or_else(|| corrupt(&p))? as usize;
    let mut fin = Vec::with_capacity(nf);
    for _ in 0..nf {
        fin.push(r.traj(hw).ok_or_else(|| corrupt(&p))?);
    }
    let mut pend = Vec::with_capacity(np);
    for _ in 0..np {
        pend.push(r.traj(hw).ok_or_else(|| corrupt(&p))?);
    }
    Ok((added, fin, pend))
}

fn load_scene(dir: &Path, n: usize) -> Result<(Vec<EnvState>, Vec<Object>)> {
    let p = dir.join("scene.bin");
    let bytes = std::fs::read(&p).map_err(|e| Error::io(&p, e))?;
    let bad = || Error::Checkpoint {
        path: p.clone(),
        action: "load",
        what: "simulator scene",
        message: format!("not a scene of {n} envs"),
    };
    let mut r = snap::Rd(&bytes);
    if r.u64().ok_or_else(bad)? as usize != n {
        return Err(bad());
    }
    let s = std::mem::size_of::<EnvState>() * n;
    let o = std::mem::size_of::<Object>() * n * OBJ_SLOTS;
    let states = bytemuck::pod_collect_to_vec(r.take(s).ok_or_else(bad)?);
    let objects = bytemuck::pod_collect_to_vec(r.take(o).ok_or_else(bad)?);
    Ok((states, objects))
}

/// The simulator setup of online training: scene `sim`, auto-reset, the run's seed.
fn online_setup(sim: &SimConfig, warmup: WarmupPolicy, seed: u64) -> SimSetup {
    let policy = warmup.behaviour().unwrap_or(PolicyKind::Random);
    let mut s = SimSetup::new(sim.clone(), policy, seed);
    s.auto_reset = true;
    s.render = true;
    s
}

/// Uniform actions in [-1, 1]^4 for the warm-up, from the stream of (seed, iteration).
fn uniform(seed: u64, it: u64, n: usize) -> Vec<[f32; 4]> {
    let key = crate::rng::stream_key(seed ^ it.rotate_left(37), 11, 0x3c5);
    (0..n as u32)
        .map(|i| {
            let d = |k: u32| crate::rng::draw_range(key, 4 * i + k, -1.0, 1.0);
            [d(0), d(1), d(2), d(3)]
        })
        .collect()
}

/// Online DrQ-v2's whole training state, as the harness drives it.
pub struct OnlineRun {
    cfg: DrqV2Config,
    sim_cfg: SimConfig,
    pub agent: DrqV2,
    sim: AnySim,
    replay: Replay,
    /// Every env's unfinished trajectory.
    pending: Vec<Trajectory>,
    state: DrqState,
    packer: Option<Packer>,
    last: UpdateStats,
    ctx: Option<Arc<GpuContext>>,
    /// Where this invocation started (for its rates).
    start: (u64, u64),
}

impl OnlineRun {
    /// A fresh agent, envs and buffer, or the run's checkpoint when resuming (trained with
    /// `cfg` and `sim_cfg`, up to its iteration count).
    pub fn start(cfg: DrqV2Config, sim_cfg: SimConfig, s: Start) -> Result<Self> {
        let res = sim_cfg.resolution as usize;
        let n = cfg.envs as usize;
        let mut replay = Replay::new(cfg.replay_capacity, res)?;
        let mut agent = DrqV2::new(cfg.clone(), res, &s.dev)?;
        let setup = online_setup(&sim_cfg, cfg.warmup_policy, cfg.seed);
        let mut sim = AnySim::new(&setup, cfg.envs, s.ctx.clone())?;
        let mut state = DrqState {
            algorithm: crate::learner::Algorithm::Drqv2,
            iteration: 0,
            updates: 0,
            env_steps: 0,
            episodes: 0,
            recent: Vec::new(),
            resolution: res,
            sim: sim_cfg.clone(),
            config: cfg.clone(),
        };
        let mut pending: Vec<Trajectory> = (0..n as u32)
            .map(|i| Trajectory {
                env: i,
                episode: 0,
                ..Default::default()
            })
            .collect();
        if s.resuming {
            let ckpt = &s.checkpoint;
            let st: DrqState = read_state(ckpt)?;
            let mut same = st.config.clone();
            same.iterations = cfg.iterations;
            check_same_config(ckpt, "the DrQ-v2 config", &same, &cfg)?;
            check_same_config(ckpt, "the simulator config", &st.sim, &sim_cfg)?;
            agent.load_nets(ckpt)?;
            agent.updates = st.updates;
            let (added, fin, pend) = load_replay(ckpt, res * res)?;
            for t in fin {
                replay.push(t);
            }
            replay.added = added;
            if pend.len() != n {
                return Err(corrupt(&ckpt.join("replay.bin")));
            }
            pending = pend;
            let (states, objects) = load_scene(ckpt, n)?;
            sim.set_scene(&states, &objects)?;
            state = st;
            state.config.iterations = cfg.iterations;
        }
        let packer = match &sim {
            AnySim::Gpu(g) => Some(Packer::new(&g.ctx.device)),
            AnySim::Cpu(_) => None,
        };
        let start = (state.iteration, state.env_steps);
        Ok(OnlineRun {
            cfg,
            sim_cfg,
            agent,
            sim,
            replay,
            pending,
            state,
            packer,
            last: UpdateStats::default(),
            ctx: s.ctx,
            start,
        })
    }

    /// The envs' current (or, with `final_frames`, their episodes' final) frames, packed as
    /// the dataset packs them: RGB bytes [N, 3, H, W] and depth [N, H, W].
    fn pack(&self, final_frames: bool) -> Result<(Vec<u8>, Vec<u16>)> {
        let (n, hw) = (self.cfg.envs as usize, self.state.resolution.pow(2));
        match (&self.sim, &self.packer) {
            (AnySim::Gpu(g), Some(p)) => p.pack(g, final_frames),
            (AnySim::Cpu(c), _) => Ok(pack_cpu(
                if final_frames { &c.final_obs } else { &c.obs },
                n,
                hw,
            )),
            _ => Err(Error::Other("no packer for the GPU simulator".into())),
        }
    }

    /// Step every env once: the warm-up's policy, then the actor with the scheduled std.
    fn act(&mut self, it: u64) -> Result<Vec<[f32; 4]>> {
        let cfg = &self.cfg;
        if it >= cfg.warmup_steps {
            let dev = &self.agent.dev;
            let obs = sim_obs(&self.sim, dev)?;
            let a = self.agent.act(obs, cfg.std_at(it), it);
            return Ok(step_with(&mut self.sim, a, dev, true)?.expect("kept"));
        }
        Ok(match cfg.warmup_policy.behaviour() {
            None => {
                let a = uniform(cfg.seed, it, cfg.envs as usize);
                self.sim.step(&a);
                a
            }
            Some(policy) => crate::sim::rollout::Behaviour { policy }
                .step(&mut self.sim, 0, true)?
                .expect("kept"),
        })
    }

    /// Append this step to every env's trajectory; a finished one (with its final frame)
    /// enters the replay buffer and the last-100 outcomes.
    fn record(&mut self, rgb: &[u8], depth: &[u16], actions: &[[f32; 4]]) -> Result<()> {
        let (n, hw) = (self.cfg.envs as usize, self.state.resolution.pow(2));
        let info = self.sim.info()?;
        let fin = if info.iter().any(|i| i.done != 0) {
            Some(self.pack(true)?)
        } else {
            None
        };
        for i in 0..n {
            let p = &mut self.pending[i];
            p.rgb.extend_from_slice(&rgb[i * 3 * hw..(i + 1) * 3 * hw]);
            p.depth.extend_from_slice(&depth[i * hw..(i + 1) * hw]);
            p.actions.push(actions[i]);
            p.rewards.push(info[i].reward);
            if info[i].done != 0 {
                let (frgb, fdep) = fin.as_ref().expect("packed");
                p.rgb.extend_from_slice(&frgb[i * 3 * hw..(i + 1) * 3 * hw]);
                p.depth.extend_from_slice(&fdep[i * hw..(i + 1) * hw]);
                p.success = info[i].success != 0;
                let next = Trajectory {
                    env: p.env,
                    episode: p.episode + 1,
                    ..Default::default()
                };
                let done = std::mem::replace(p, next);
                self.state.recent.push((done.success, done.len() as u32));
                if self.state.recent.len() > 100 {
                    self.state.recent.remove(0);
                }
                self.state.episodes += 1;
                self.replay.push(done);
            }
        }
        self.state.env_steps += n as u64;
        Ok(())
    }

    /// Success rate and mean length of the last 100 finished episodes.
    fn recent(&self) -> (f64, f64) {
        let r = &self.state.recent;
        let m = r.len().max(1) as f64;
        let gsr = r.iter().filter(|r| r.0).count() as f64 / m;
        (gsr, r.iter().map(|r| r.1 as f64).sum::<f64>() / m + 0.0)
    }
}

impl Learner for OnlineRun {
    fn algorithm(&self) -> crate::learner::Algorithm {
        crate::learner::Algorithm::Drqv2
    }
    fn command(&self) -> &'static str {
        "drqv2 train"
    }
    fn title(&self) -> String {
        "DrQ-v2 online".into()
    }
    fn config_toml(&self) -> String {
        toml::to_string_pretty(&DrqFile {
            sim: self.sim_cfg.clone(),
            drqv2: self.cfg.clone(),
        })
        .expect("toml")
    }
    fn cadence(&self) -> Cadence {
        self.cfg.cadence()
    }
    fn iteration(&self) -> u64 {
        self.state.iteration
    }
    fn log_header(&self) -> &'static str {
        LOG_HEADER
    }
    fn train_iteration(&mut self) -> Result<Logged> {
        let it = self.state.iteration;
        let (rgb, depth) = self.pack(false)?;
        let actions = self.act(it)?;
        self.record(&rgb, &depth, &actions)?;
        let c = self.cfg.clone();
        if it >= c.warmup_steps && self.replay.transitions > 0 {
            let dev = self.agent.dev.clone();
            for k in 0..c.sgd_per_iteration as u64 {
                let key = it * c.sgd_per_iteration as u64 + k;
                let b = self
                    .replay
                    .sample(c.batch_size, c.nstep, c.gamma, c.seed, key, &dev);
                self.last = self.agent.update(&b, it);
                if !self.last.critic_loss.is_finite() {
                    self.state.iteration += 1;
                    return Ok(Logged {
                        row: None,
                        loss: self.last.critic_loss,
                        message: None,
                    });
                }
            }
        }
        self.state.iteration += 1;
        self.state.updates = self.agent.updates;
        let it = self.state.iteration;
        let mut logged = Logged {
            loss: self.last.critic_loss,
            ..Logged::default()
        };
        if it.is_multiple_of(c.log_every) || it == c.iterations {
            let (gsr, len) = self.recent();
            let row = LogRow {
                iteration: it,
                env_steps: self.state.env_steps,
                episodes: self.state.episodes,
                episode_reward: gsr,
                gsr_last100: gsr,
                mean_length_last100: len,
                critic_loss: self.last.critic_loss,
                actor_loss: self.last.actor_loss,
                q: self.last.q,
                std: c.std_at(it),
                replay_transitions: self.replay.transitions,
            };
            logged.row = Some(row.csv());
            logged.message = Some(format!(
                "GSR(last 100) {gsr:.2} q {:.3} std {:.2}",
                self.last.q, row.std
            ));
        }
        Ok(logged)
    }
    fn evaluate(&self, objects: ObjectSet) -> Result<EvalPoint> {
        let (c, it) = (&self.cfg, self.state.iteration);
        eval_actor(
            &self.agent,
            &self.sim_cfg,
            objects,
            c.eval_episodes,
            c.seed,
            it,
            &self.ctx,
        )
    }
    fn save(&self, dir: &Path) -> Result<()> {
        save_online(
            dir,
            &self.agent,
            &self.state,
            &self.replay,
            &self.pending,
            &self.sim,
        )
    }
    fn details(&self, ran: Ran) -> (serde_json::Map<String, serde_json::Value>, String) {
        let (c, st) = (&self.cfg, &self.state);
        let secs = ran.loop_seconds.max(1e-9);
        // a resume of a finished run ran no iteration: it has no rates
        let ran_any = ran.iterations > 0;
        let env_rate = ran_any.then(|| (st.env_steps - self.start.1) as f64 / secs);
        let sgd_rate = ran_any.then(|| ran.iterations as f64 * c.sgd_per_iteration as f64 / secs);
        let (gsr, _) = self.recent();
        let bpt = bytes_per_transition(st.resolution);
        let m = serde_json::json!({
            "envs": c.envs,
            "env_steps_per_iteration": c.envs,
            "env_steps": st.env_steps,
            "episodes": st.episodes,
            "final_gsr_last100": gsr,
            "env_steps_per_s": env_rate,
            "sgd_steps_per_s": sgd_rate,
            "replay_transitions": self.replay.transitions,
            "replay_bytes_per_transition": bpt,
        });
        let rates = match (env_rate, sgd_rate) {
            (Some(e), Some(g)) => format!("{e:.0} env steps/s, {g:.1} SGD steps/s"),
            _ => "no iteration ran in this invocation".into(),
        };
        let note = format!(
            "{} envs, {} env steps, {} episodes, GSR of the last 100 episodes {gsr:.2}; {rates}; replay {} transitions ({bpt} bytes each)",
            c.envs, st.env_steps, st.episodes, self.replay.transitions
        );
        let serde_json::Value::Object(m) = m else {
            unreachable!("a JSON object")
        };
        (m, note)
    }
    fn plot(&self, rd: &RunDir, _title: &str, points: &[EvalPoint]) -> Result<PathBuf> {
        plot_online(rd, points)
    }
}

/// `grasplab drqv2 train` online ([`OnlineRun`]); `opts.dataset` is ignored.
pub fn train_online(
    cfg: DrqV2Config,
    sim_cfg: SimConfig,
    opts: &TrainOpts,
    ctx: Option<Arc<GpuContext>>,
) -> Result<TrainSummary> {
    cfg.validate()?;
    sim_cfg.validate()?;
    let opts = TrainOpts {
        dataset: None,
        ..opts.clone()
    };
    fit(&opts, ctx, |s| OnlineRun::start(cfg, sim_cfg, s))
}

/// `online_curve.png`: the GSR of the last 100 training episodes (Figure 5) and the greedy
/// actor's evaluations.
fn plot_online(rd: &RunDir, pts: &[EvalPoint]) -> Result<PathBuf> {
    use crate::plot::{Frame, band_line, line, unit_chart};
    use plotters::style::{BLACK, BLUE, Color, RED};
    let csv = rd.train_log();
    let text = std::fs::read_to_string(&csv).map_err(|e| Error::io(&csv, e))?;
    let rows: Vec<LogRow> = text.lines().filter_map(LogRow::parse).collect();
    let xmax = rows.iter().map(|r| r.iteration).max().unwrap_or(1).max(1) as f64;
    let frame = Frame {
        size: (900, 540),
        caption: "DrQ-v2 online",
        caption_font: 22,
        x: 0.0..xmax,
        x_desc: "iteration (one SGD step; every env steps once)",
        y_desc: "grasp success rate",
    };
    let png = rd.path().join("online_curve.png");
    unit_chart(&png, &frame, |chart| {
        line(
            chart,
            rows.iter().map(|r| (r.iteration as f64, r.gsr_last100)),
            BLACK.to_rgba(),
            "training episodes (last 100)".into(),
        )?;
        for (set, colour) in [(ObjectSet::Train, BLUE), (ObjectSet::Test, RED)] {
            let p: Vec<(f64, f64, f64, f64)> = pts
                .iter()
                .filter(|p| p.objects == set)
                .map(|p| (p.iteration as f64, p.gsr, p.ci95.0, p.ci95.1))
                .collect();
            if !p.is_empty() {
                band_line(
                    chart,
                    &p,
                    colour.to_rgba(),
                    format!("greedy actor, {set:?} objects"),
                )?;
            }
        }
        Ok(())
    })?;
    Ok(png)
}

/// The first `n` trajectories a buffer ever received (the paper saves "the first 20,000
/// trajectories from the experience replay buffer"), from `held`, the trajectories it still
/// holds in insertion order, and `added`, how many it ever received. Refused when the buffer
/// has dropped some of them or holds fewer than `n`.
pub fn first_trajectories<T>(mut held: Vec<T>, added: u64, n: u64, run: &Path) -> Result<Vec<T>> {
    let dropped = added.saturating_sub(held.len() as u64);
    if dropped > 0 {
        return Err(Error::Other(format!(
            "{}: the replay buffer dropped its first {dropped} of {added} trajectories \
             (drqv2.replay_capacity), so its first {n} are gone; train with a larger \
             drqv2.replay_capacity (about {} transitions for {n} trajectories of up to 6 steps), \
             or export the {} it holds without --first",
            run.display(),
            n * 6,
            held.len()
        )));
    }
    if (held.len() as u64) < n {
        return Err(Error::Other(format!(
            "{}: the replay buffer holds only {} finished trajectories, fewer than the first \
             {n} asked for; train longer, or ask for fewer",
            run.display(),
            held.len()
        )));
    }
    held.truncate(n as usize);
    Ok(held)
}

/// The run's state, its checkpoint folder and the finished trajectories [`export_replay`]
/// writes: every one its latest checkpoint's buffer holds, or with `first` the first that
/// many it ever received.
fn exported(run: &Path, first: Option<u64>) -> Result<(DrqState, PathBuf, Vec<Trajectory>)> {
    let dir = checkpoint_dir(run);
    let sp = dir.join("state.json");
    let text = std::fs::read_to_string(&sp).map_err(|e| Error::io(&sp, e))?;
    let st: DrqState = serde_json::from_str(&text).map_err(|e| Error::Config {
        path: sp.clone(),
        message: format!("not an online DrQ-v2 checkpoint: {e}"),
    })?;
    let hw = st.resolution * st.resolution;
    let (added, fin, _) = load_replay(&dir, hw)?;
    let fin = match first {
        Some(n) => first_trajectories(fin, added, n, run)?,
        None => fin,
    };
    Ok((st, dir, fin))
}

/// A trajectory's (env, episode) key and its actions.
pub type KeyedActions = ((u32, u32), Vec<[f32; 4]>);

/// The key and the actions of each finished trajectory the latest checkpoint of `run`
/// holds, in the order [`export_replay`] writes them: what the action log
/// ([`crate::action_log`]) of a dataset it exported needs beyond the dataset itself.
pub fn replay_keys(run: &Path) -> Result<Vec<KeyedActions>> {
    let (_, _, fin) = exported(run, None)?;
    Ok(fin
        .into_iter()
        .map(|t| ((t.env, t.episode), t.actions))
        .collect())
}

/// `grasplab drqv2 export-replay`: the finished trajectories of an online run's replay
/// buffer (its latest checkpoint) as an ordinary dataset, `policy = "drqv2-replay"`, the
/// run named in `learned_checkpoint` (the paper's "replay" datasets): every trajectory it
/// holds, or with `first` the first that many it ever received (see [`first_trajectories`]).
pub fn export_replay(
    run: &Path,
    opts: &CollectOpts,
    shard_trajectories: u32,
    first: Option<u64>,
) -> Result<Manifest> {
    let (st, dir, fin) = exported(run, first)?;
    // the buffer keeps no step infos: each trajectory is replayed from its actions on the
    // CPU reference for its `truncated` flag, and must replay to the outcome it recorded
    let trajs = fin
        .into_iter()
        .map(|t| {
            let info = crate::collect::replay_outcome(
                &st.sim,
                st.config.seed,
                t.env,
                t.episode,
                &t.actions,
            );
            if info.done != 1 || (info.success != 0) != t.success {
                return Err(Error::Other(format!(
                    "{}: trajectory (env {}, episode {}) does not replay to its recorded outcome in this build's simulator (done {}, success {} against {}); its data follow other simulator rules",
                    run.display(),
                    t.env,
                    t.episode,
                    info.done,
                    info.success,
                    t.success
                )));
            }
            Ok(OwnedTrajectory {
                rgb: t.rgb,
                depth: t.depth,
                actions: t.actions,
                rewards: t.rewards,
                success: t.success,
                truncated: info.truncated != 0,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let spec = DatasetSpec {
        format: "grasplab".into(),
        format_version: FORMAT_VERSION,
        sim: st.sim,
        policy: "drqv2-replay".into(),
        policy_cfg: Default::default(),
        trajectories: 0,
        shard_trajectories,
        seed: st.config.seed,
        part: "all".into(),
        learned_checkpoint: Some(dir.display().to_string()),
        sim_semantics: crate::sim::model::SIM_SEMANTICS,
    };
    write_dataset(spec, trajs, opts)
}
