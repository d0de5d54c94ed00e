//! DrQ-v2 (Yarats et al. 2021), the paper's online baseline and the source of its "replay"
//! datasets. The algorithm is this file; `online.rs` is its
//! interaction with the simulator.
//!
//! - [`DrqV2Config`]: the hyperparameters (`[drqv2]` table), documented with their defaults.
//! - Networks: DrQ-v2's encoder (4 conv layers, 32 channels, the first with stride 2), a
//!   tanh-Gaussian actor with a scheduled std, a twin critic; the encoder learns only from the
//!   critic loss, the actor sees detached features.
//! - [`DrqV2::update`]: one SGD step (random shift on the device, n-step clipped double-Q
//!   target with the target policy's clipped noise, critic then actor, Polyak target).
//! - [`Replay`]: the replay buffer in host memory (whole trajectories, packed as the dataset
//!   format packs them), n-step minibatches keyed by (seed, iteration).
//! - [`OfflineRun`] and [`online::OnlineRun`]: the two ways the training harness drives it,
//!   on a fixed dataset (`drqv2 train --dataset`) or with N simulator envs stepping in
//!   parallel with the actor's actions (`drqv2 train`).
//!
//! **An iteration** is one SGD step (as in the paper), and in online training each iteration
//! also steps every one of the N envs once: N env steps per iteration (the paper: N = 1).
//!
//! Shapes: observations [B, 4, H, W] (the simulator's tensor; the encoder reads RGB or
//! RGB-D from it), actions [B, 4].

mod nets;
mod online;
pub use nets::{Actor, Critic, EncCritic, Encoder, encoder_side};
pub use online::{
    DrqState, LogRow, OnlineRun, export_replay, first_trajectories, replay_keys, train_online,
};

use super::augment::{random_shift, shifts};
use super::eval::{sim_obs, step_with};
use super::harness::{
    Cadence, Learner, Logged, Ran, Start, TrainOpts, TrainSummary, check_same_config, fit,
};
use super::nets::{init_params, polyak, read_scalars};
use super::qnet::{Channels, ConvImpl};
pub use super::replay::{
    DrqBatch, Replay, Trajectory, bytes_per_transition, nstep_return, replay_from_dataset,
};
use super::run::{
    EvalPoint, checkpoint_dir, load_net, load_optim, read_state, save_net, save_optim,
};
use super::transfer::upload;
use crate::config::{ObjectSet, SimConfig};
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::io::write_atomic;
use crate::sim::rollout::ActionSource;
use crate::sim::{AnySim, PolicyKind};
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The warm-up's actor (`drqv2.warmup_policy`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WarmupPolicy {
    #[default]
    Uniform,
    Random,
    Expert,
    Mixed,
}

impl WarmupPolicy {
    /// The simulator's behaviour policy, if this is one.
    pub fn behaviour(self) -> Option<PolicyKind> {
        match self {
            WarmupPolicy::Uniform => None,
            WarmupPolicy::Random => Some(PolicyKind::Random),
            WarmupPolicy::Expert => Some(PolicyKind::Expert),
            WarmupPolicy::Mixed => Some(PolicyKind::Mixed),
        }
    }
}

/// `[drqv2]` table: DrQ-v2's hyperparameters (defaults from the paper's reference code,
/// `drqv2/cfgs/config.yaml`, unless stated).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DrqV2Config {
    /// Encoder conv layers, 32 channels each, the first with stride 2. Fixed at 4 (DrQ-v2).
    pub conv_channels: usize,
    /// Random-shift padding in pixels, 0..=16 (0 disables the augmentation). Default 4.
    pub shift_pad: usize,
    /// n of the n-step return, 1..=10. Default 3.
    pub nstep: usize,
    /// Discount, [0, 1). Default 0.99.
    pub gamma: f32,
    /// Polyak rate of the critic target, (0, 1]. Default 0.01.
    pub tau: f32,
    /// Adam learning rate of actor and critic, (0, 1]. Default 1e-4.
    pub lr: f64,
    /// Minibatch size, 1..=65536. Default 256.
    pub batch_size: usize,
    /// Exploration std: linear from `std_init` to `std_final` over `std_steps` iterations.
    /// Defaults 1.0 -> 0.1 over 100,000: DrQ-v2's "medium" schedule is 500,000 frames, but the
    /// paper trains 150,000 iterations, and a 15-step grasp needs its noise reduced within that.
    pub std_init: f32,
    pub std_final: f32,
    pub std_steps: u64,
    /// Clip of the target policy's noise. Default 0.3.
    pub std_clip: f32,
    /// Iterations (one SGD step each) before learning starts. Default 200 (the paper).
    pub warmup_steps: u64,
    /// Who acts during the warm-up: "uniform" (every component uniform in [-1, 1], DrQ-v2 as
    /// published) or one of the simulator's behaviour policies, "random" (the paper's
    /// heuristic), "expert" or "mixed". On the default grasping scene the uniform policy almost
    /// never grasps (0 of 2,000 episodes), so online DrQ-v2 sees no reward; a behaviour
    /// policy's warm-up is an exploration aid, and a run that uses one says so. Default
    /// "uniform".
    pub warmup_policy: WarmupPolicy,
    /// Width of the trunk's output (LayerNorm + tanh). Default 50.
    pub feature_dim: usize,
    /// Width of the actor's and each critic's two hidden layers. Default 1024.
    pub hidden: usize,
    /// Image channels the encoder reads: "rgb" or "rgbd". Default "rgb" (as QT-Opt's default).
    pub channels: Channels,
    /// The encoder's conv2d: "fast" (`learner::conv`, the Q-network's: im2col + gemm forward
    /// and backward on flex) or "burn" (burn's `Conv2d` forward and its generic backward, the
    /// reference). The same function (tested); default "fast".
    pub conv: ConvImpl,
    /// Iterations (SGD steps) of a run, 1..=10^9. Default 150,000 (the paper's Figure 5).
    pub iterations: u64,
    /// SGD steps per iteration, 1..=64. Default 1 online; the paper's offline runs use 5.
    pub sgd_per_iteration: u32,
    /// Simulator envs stepped in parallel online, 1..=65536. Default 16: each iteration
    /// steps all of them once (16 env steps per SGD step; the paper's N = 1).
    pub envs: u32,
    /// Replay capacity in transitions, 1,000..=10^8. Default 100,000 (about 2.1 GB at
    /// 64 x 64: 20,500 bytes per transition, RGB u8 + depth u16, plus each trajectory's final
    /// frame). Oldest trajectories are dropped first. A capacity beyond the machine's
    /// available memory is refused before the run starts.
    pub replay_capacity: u64,
    /// Log the paper's Figure 5 quantities every this many iterations, 1..=10^6. Default 200.
    pub log_every: u64,
    /// Evaluate the greedy actor (its mean) every this many iterations on `eval_episodes`
    /// fixed scenes of train and test objects, 0 (off) or 1..=10^6. Default 1,000.
    pub eval_every: u64,
    /// Episodes per evaluation, 1..=100,000. Default 100.
    pub eval_episodes: u32,
    /// Checkpoint (networks, optimisers, replay buffer, simulator state) every this many
    /// iterations, 1..=10^9. Default 5,000.
    pub checkpoint_every: u64,
    /// Root seed of initialisation, minibatches, augmentation, exploration and scenes.
    pub seed: u64,
}

impl Default for DrqV2Config {
    fn default() -> Self {
        DrqV2Config {
            conv_channels: 32,
            shift_pad: 4,
            nstep: 3,
            gamma: 0.99,
            tau: 0.01,
            lr: 1e-4,
            batch_size: 256,
            std_init: 1.0,
            std_final: 0.1,
            std_steps: 100_000,
            std_clip: 0.3,
            warmup_steps: 200,
            warmup_policy: WarmupPolicy::Uniform,
            feature_dim: 50,
            hidden: 1024,
            channels: Channels::Rgb,
            conv: ConvImpl::Fast,
            iterations: 150_000,
            sgd_per_iteration: 1,
            envs: 16,
            replay_capacity: 100_000,
            log_every: 200,
            eval_every: 1000,
            eval_episodes: 100,
            checkpoint_every: 5000,
            seed: 0,
        }
    }
}

impl DrqV2Config {
    pub fn validate(&self) -> Result<()> {
        Error::check(
            "drqv2.conv_channels",
            (1..=256).contains(&self.conv_channels),
            self.conv_channels,
            "1..=256",
        )?;
        Error::check(
            "drqv2.shift_pad",
            self.shift_pad <= 16,
            self.shift_pad,
            "0..=16",
        )?;
        Error::check(
            "drqv2.nstep",
            (1..=10).contains(&self.nstep),
            self.nstep,
            "1..=10",
        )?;
        Error::check(
            "drqv2.gamma",
            (0.0..1.0).contains(&self.gamma),
            self.gamma,
            "[0, 1)",
        )?;
        Error::check(
            "drqv2.tau",
            self.tau > 0.0 && self.tau <= 1.0,
            self.tau,
            "(0, 1]",
        )?;
        Error::check(
            "drqv2.lr",
            self.lr > 0.0 && self.lr <= 1.0,
            self.lr,
            "(0, 1]",
        )?;
        Error::check(
            "drqv2.batch_size",
            (1..=65536).contains(&self.batch_size),
            self.batch_size,
            "1..=65536",
        )?;
        Error::check(
            "drqv2.feature_dim",
            (1..=4096).contains(&self.feature_dim),
            self.feature_dim,
            "1..=4096",
        )?;
        Error::check(
            "drqv2.hidden",
            (1..=8192).contains(&self.hidden),
            self.hidden,
            "1..=8192",
        )?;
        let r = |k: &str, v: u64, lo: u64, hi: u64| {
            Error::check(k, (lo..=hi).contains(&v), v, &format!("{lo}..={hi}"))
        };
        r("drqv2.iterations", self.iterations, 1, 1_000_000_000)?;
        r(
            "drqv2.sgd_per_iteration",
            self.sgd_per_iteration as u64,
            1,
            64,
        )?;
        r("drqv2.envs", self.envs as u64, 1, 65536)?;
        r(
            "drqv2.replay_capacity",
            self.replay_capacity,
            1000,
            100_000_000,
        )?;
        r("drqv2.log_every", self.log_every, 1, 1_000_000)?;
        if self.eval_every != 0 {
            r("drqv2.eval_every", self.eval_every, 1, 1_000_000)?;
        }
        r("drqv2.eval_episodes", self.eval_episodes as u64, 1, 100_000)?;
        r(
            "drqv2.checkpoint_every",
            self.checkpoint_every,
            1,
            1_000_000_000,
        )?;
        for (k, v) in [
            ("drqv2.std_init", self.std_init),
            ("drqv2.std_final", self.std_final),
            ("drqv2.std_clip", self.std_clip),
        ] {
            Error::check(k, v.is_finite() && (0.0..=10.0).contains(&v), v, "[0, 10]")?;
        }
        Ok(())
    }

    /// The exploration std at iteration `it` (the linear schedule).
    /// The harness's schedule of this config: evaluation on train and test objects,
    /// checkpoints every `checkpoint_every`.
    pub fn cadence(&self) -> Cadence {
        Cadence {
            iterations: self.iterations,
            eval_every: self.eval_every,
            eval_episodes: self.eval_episodes,
            test_objects: true,
            test_every: 0,
            checkpoint_every: self.checkpoint_every,
            keep_checkpoints: false,
        }
    }

    pub fn std_at(&self, it: u64) -> f32 {
        let f = (it as f64 / self.std_steps.max(1) as f64).min(1.0) as f32;
        self.std_init + f * (self.std_final - self.std_init)
    }
}

/// The clipped double-Q critic target: r + (1 - terminal) disc min(Q1', Q2'), all [B].
pub fn clipped_target(
    ret: Tensor<1>,
    disc: Tensor<1>,
    terminal: Tensor<1>,
    q1: Tensor<1>,
    q2: Tensor<1>,
) -> Tensor<1> {
    ret + terminal.neg().add_scalar(1.0) * disc * q1.min_pair(q2)
}

// ------------------------------------------------------------ the agent

/// What one update reports.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct UpdateStats {
    pub critic_loss: f32,
    pub actor_loss: f32,
    /// Mean Q1(s, a_data).
    pub q: f32,
    /// Mean critic target.
    pub target: f32,
    /// The exploration std of this iteration.
    pub std: f32,
}

pub struct DrqV2 {
    pub cfg: DrqV2Config,
    pub resolution: usize,
    /// Encoder + critic, on `dev.autodiff()`.
    pub enc_critic: EncCritic,
    /// Actor, on `dev.autodiff()`.
    pub actor: Actor,
    /// Polyak-averaged critic (plain device).
    pub critic_target: Critic,
    pub opt_critic: ModuleOptimizer,
    pub opt_actor: ModuleOptimizer,
    /// Plain device: inputs, acting, the target.
    pub dev: Device,
    /// SGD steps taken.
    pub updates: u64,
}

/// Standard normal draws from the counter-based stream of (seed, iteration, tag).
fn normals(seed: u64, it: u64, tag: u32, n: usize) -> Vec<f32> {
    let key = crate::rng::stream_key(seed ^ it.rotate_left(23), tag, 0xd7e2);
    (0..n as u32)
        .map(|i| crate::rng::draw_normal(key, 2 * i))
        .collect()
}

/// The actor's noisy action: clamp(mu + clip(std eps, -clip, clip), -1, 1) with a
/// straight-through clamp (DrQ-v2's TruncatedNormal.sample), `mu` [B, 4], `eps` [B, 4].
fn noisy(mu: Tensor<2>, eps: Tensor<2>, std: f32, clip: Option<f32>) -> Tensor<2> {
    let mut e = eps.mul_scalar(std);
    if let Some(c) = clip {
        e = e.clamp(-c, c);
    }
    let x = mu + e;
    let c = x.clone().clamp(-1.0, 1.0);
    x.clone() - x.detach() + c.detach()
}

impl DrqV2 {
    /// A fresh agent for images of side `resolution` on `dev` (networks train on its
    /// autodiff device).
    pub fn new(cfg: DrqV2Config, resolution: usize, dev: &Device) -> Result<Self> {
        cfg.validate()?;
        crate::retain_freed_memory();
        if resolution < 17 {
            return Err(Error::invalid(
                "sim.resolution",
                resolution,
                "17..=256 for DrQ-v2",
            ));
        }
        // initial weights are drawn on the host (flex) and moved to `dev`: the same seed
        // gives the same networks on every device
        let _init = super::INIT_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        let host = Device::flex();
        host.seed(cfg.seed);
        let ad = dev.clone().autodiff();
        let in_ch = match cfg.channels {
            Channels::Rgb => 3,
            Channels::Rgbd => 4,
        };
        let side = encoder_side(resolution);
        let repr = cfg.conv_channels * side * side;
        let init = EncCritic {
            encoder: cfg.encoder(in_ch, &host),
            critic: cfg.critic(repr, &host),
        };
        let init_actor = cfg.actor(repr, &host);
        init_params(&init);
        init_params(&init_actor);
        let enc_critic = EncCritic {
            encoder: cfg.encoder(in_ch, &ad),
            critic: cfg.critic(repr, &ad),
        }
        .load_record(init.into_record());
        let actor = cfg.actor(repr, &ad).load_record(init_actor.into_record());
        let critic_target = enc_critic.critic.valid();
        Ok(DrqV2 {
            opt_critic: AdamConfig::new().init(),
            opt_actor: AdamConfig::new().init(),
            cfg,
            resolution,
            enc_critic,
            actor,
            critic_target,
            dev: dev.clone(),
            updates: 0,
        })
    }

    fn input(&self, obs: Tensor<4>) -> Tensor<4> {
        let c = self.enc_critic.encoder.in_channels();
        if c == 4 { obs } else { obs.narrow(1, 0, c) }
    }

    /// Actions for observations `obs` [N, 4, H, W] (plain device): the actor's mean plus
    /// `std` Gaussian noise (unclipped, as DrQ-v2 acts), clamped to [-1, 1]; `std` 0 gives
    /// the greedy mean. Noise from the stream of (seed, `key`). -> [N, 4].
    pub fn act(&self, obs: Tensor<4>, std: f32, key: u64) -> Tensor<2> {
        let [n, _, _, _] = obs.dims();
        let enc = self.enc_critic.encoder.valid();
        let h = enc.forward(self.input(obs)); // [N, repr]
        let mu = self.actor.valid().mean(h); // [N, 4]
        if std == 0.0 {
            return mu;
        }
        let eps = upload::<2>(
            TensorData::new(normals(self.cfg.seed, key, 7, n * 4), [n, 4]),
            &self.dev,
        );
        (mu + eps.mul_scalar(std)).clamp(-1.0, 1.0)
    }

    /// One SGD step of critic (with the encoder) and actor on `b`, then the Polyak update of
    /// the target critic. `it` keys the augmentation and the noise, `std` is the schedule's.
    pub fn update(&mut self, b: &DrqBatch, it: u64) -> UpdateStats {
        let cfg = self.cfg.clone();
        let seed = cfg.seed;
        let [bs, _, _, _] = b.obs.dims();
        // augmentation: independent shifts of s and s'
        let obs = random_shift(
            self.input(b.obs.clone()),
            &shifts(seed, it, 1, bs, cfg.shift_pad),
            cfg.shift_pad,
        ); // [B, C, H, W]
        let next_obs = random_shift(
            self.input(b.next_obs.clone()),
            &shifts(seed, it, 2, bs, cfg.shift_pad),
            cfg.shift_pad,
        );
        let std = cfg.std_at(it);
        // 1. target: y = ret + (1 - terminal) disc min(Q1', Q2')(s', a'), a' the noisy
        //    target action (clipped noise), features of s' without gradient
        let enc_plain = self.enc_critic.encoder.valid();
        let h_next = enc_plain.forward(next_obs); // [B, repr]
        let mu_next = self.actor.valid().mean(h_next.clone()); // [B, 4]
        let eps = upload::<2>(
            TensorData::new(normals(seed, it, 3, bs * 4), [bs, 4]),
            &self.dev,
        );
        let a_next = noisy(mu_next, eps, std, Some(cfg.std_clip)); // [B, 4]
        let (t1, t2) = self.critic_target.forward(h_next, a_next);
        let y = clipped_target(b.ret.clone(), b.disc.clone(), b.terminal.clone(), t1, t2).detach(); // [B]
        // 2. critic (and encoder): MSE of both heads
        let h = self.enc_critic.encoder.forward(obs); // [B, repr], autodiff
        let (q1, q2) = self.enc_critic.critic.forward(h.clone(), b.action.clone());
        let d1 = q1.clone() - y.clone();
        let d2 = q2 - y.clone();
        let critic_loss = (d1.clone() * d1).mean() + (d2.clone() * d2).mean(); // [1]
        let grads = GradientsParams::from_grads(critic_loss.backward(), &self.enc_critic);
        let ec = self.enc_critic.clone();
        self.enc_critic = self.opt_critic.step(cfg.lr, ec, grads);
        // 3. actor on detached features, through the updated critic
        let h = h.detach();
        let mu = self.actor.mean(h.clone()); // [B, 4]
        let eps = upload::<2>(
            TensorData::new(normals(seed, it, 4, bs * 4), [bs, 4]),
            &self.dev,
        );
        let a = noisy(mu, eps, std, Some(cfg.std_clip));
        let (p1, p2) = self.enc_critic.critic.forward(h, a);
        let actor_loss = p1.min_pair(p2).mean().neg(); // [1]
        let grads = GradientsParams::from_grads(actor_loss.backward(), &self.actor);
        let ac = self.actor.clone();
        self.actor = self.opt_actor.step(cfg.lr, ac, grads);
        // 4. Polyak target
        let tgt = self.critic_target.clone();
        self.critic_target = polyak(tgt, &self.enc_critic.critic.valid(), cfg.tau);
        self.updates += 1;
        let vals = read_scalars(vec![critic_loss, actor_loss, q1.mean(), y.mean()]);
        UpdateStats {
            critic_loss: vals[0],
            actor_loss: vals[1],
            q: vals[2],
            target: vals[3],
            std,
        }
    }

    /// Save networks and optimiser states into `dir` (files `enc_critic`, `actor`,
    /// `critic_target`, `adam_critic`, `adam_actor`).
    pub fn save_nets(&self, dir: &Path) -> Result<()> {
        crate::io::ensure_dir(dir)?;
        save_net(
            dir,
            "enc_critic",
            "encoder and critic",
            self.enc_critic.valid(),
        )?;
        save_net(dir, "actor", "actor", self.actor.valid())?;
        save_net(
            dir,
            "critic_target",
            "target critic",
            self.critic_target.clone(),
        )?;
        let what = "critic Adam state";
        save_optim(dir, "adam_critic", what, self.opt_critic.to_record())?;
        save_optim(
            dir,
            "adam_actor",
            "actor Adam state",
            self.opt_actor.to_record(),
        )
    }

    /// Load what [`DrqV2::save_nets`] wrote into an agent built from the same config.
    pub fn load_nets(&mut self, dir: &Path) -> Result<()> {
        let what = "encoder and critic";
        self.enc_critic = load_net(dir, "enc_critic", what, self.enc_critic.clone())?;
        self.actor = load_net(dir, "actor", "actor", self.actor.clone())?;
        let what = "target critic";
        self.critic_target = load_net(dir, "critic_target", what, self.critic_target.clone())?;
        let r = load_optim(dir, "adam_critic", "critic Adam state")?;
        self.opt_critic =
            std::mem::replace(&mut self.opt_critic, AdamConfig::new().init()).load_record(r);
        let r = load_optim(dir, "adam_actor", "actor Adam state")?;
        self.opt_actor =
            std::mem::replace(&mut self.opt_actor, AdamConfig::new().init()).load_record(r);
        Ok(())
    }
}

// ------------------------------------------------------------ the greedy actor as a policy

/// The actor's mean action as a rollout [`ActionSource`] (evaluation, and collection of the
/// paper's "expert" datasets). On the GPU path the observation, the actor and the action
/// write stay on the device.
pub struct ActorPolicy<'a> {
    pub agent: &'a DrqV2,
    /// Exploration std (0: the greedy mean).
    pub std: f32,
    /// Keys the noise (with the timestep).
    pub key: u64,
    pub checkpoint: Option<&'a Path>,
}

impl ActionSource for ActorPolicy<'_> {
    fn policy_name(&self) -> String {
        "drqv2".into()
    }
    fn origin(&self) -> Option<String> {
        self.checkpoint.map(|p| p.display().to_string())
    }
    fn step(&self, sim: &mut AnySim, t: u32, keep: bool) -> Result<Option<Vec<[f32; 4]>>> {
        let dev = &self.agent.dev;
        let obs = sim_obs(sim, dev)?;
        let a = self.agent.act(obs, self.std, self.key ^ ((t as u64) << 48));
        step_with(sim, a, dev, keep)
    }
}

/// A DrQ-v2 run's resolved `config.toml`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DrqFile {
    pub sim: SimConfig,
    pub drqv2: DrqV2Config,
}

// ------------------------------------------------------------ offline training

/// A DrQ-v2 offline checkpoint's `state.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct OfflineState {
    /// The learner that wrote this checkpoint (read as drqv2 where a checkpoint written
    /// before the key lacks it).
    #[serde(default = "drqv2_algorithm")]
    pub algorithm: super::Algorithm,
    pub iteration: u64,
    pub updates: u64,
    pub resolution: usize,
    /// The dataset's simulator settings (action frame and episode length are checked by
    /// whoever acts with the actor).
    pub sim: SimConfig,
    pub dataset: PathBuf,
    pub config: DrqV2Config,
}

const OFFLINE_HEADER: &str = "iteration,critic_loss,actor_loss,q,target,std,ms";

/// DrQ-v2 offline (paper Figure 8), as the harness drives it: `sgd_per_iteration` SGD
/// steps per iteration on n-step minibatches of a fixed dataset, evaluated on the dataset's
/// scene with QT-Opt's evaluation scenes. There is no exploration: the std schedule only
/// shapes the target and actor noise, as online.
pub struct OfflineRun {
    pub agent: DrqV2,
    replay: Replay,
    iteration: u64,
    sim: SimConfig,
    dataset: PathBuf,
    ctx: Option<Arc<GpuContext>>,
}

impl OfflineRun {
    /// A fresh agent, or the run's checkpoint when resuming (trained with `cfg`, up to its
    /// iteration count).
    pub fn start(cfg: DrqV2Config, s: Start) -> Result<Self> {
        let data = s.data("DrQ-v2 offline")?;
        let sim = data.sim.clone();
        let res = sim.resolution as usize;
        let mut agent = DrqV2::new(cfg.clone(), res, &s.dev)?;
        let mut iteration = 0;
        if s.resuming {
            let st: OfflineState = read_state(&s.checkpoint)?;
            let mut same = st.config.clone();
            same.iterations = cfg.iterations;
            check_same_config(&s.checkpoint, "the DrQ-v2 config", &same, &cfg)?;
            check_same_config(&s.checkpoint, "the image side", &st.resolution, &res)?;
            agent.load_nets(&s.checkpoint)?;
            agent.updates = st.updates;
            iteration = st.iteration;
        }
        Ok(OfflineRun {
            agent,
            replay: replay_from_dataset(&data)?,
            iteration,
            sim,
            dataset: s.dataset.map(Path::to_path_buf).unwrap_or_default(),
            ctx: s.ctx,
        })
    }
}

impl Learner for OfflineRun {
    fn algorithm(&self) -> super::Algorithm {
        super::Algorithm::Drqv2
    }
    fn command(&self) -> &'static str {
        "drqv2 train --dataset"
    }
    fn title(&self) -> String {
        "DrQ-v2 offline".into()
    }
    fn config_toml(&self) -> String {
        toml::to_string_pretty(&DrqFile {
            sim: self.sim.clone(),
            drqv2: self.agent.cfg.clone(),
        })
        .expect("toml")
    }
    fn cadence(&self) -> Cadence {
        self.agent.cfg.cadence()
    }
    fn iteration(&self) -> u64 {
        self.iteration
    }
    fn log_header(&self) -> &'static str {
        OFFLINE_HEADER
    }
    fn train_iteration(&mut self) -> Result<Logged> {
        let t0 = std::time::Instant::now();
        let (it, dev) = (self.iteration, self.agent.dev.clone());
        let c = self.agent.cfg.clone();
        let mut last = UpdateStats::default();
        for k in 0..c.sgd_per_iteration as u64 {
            let key = it * c.sgd_per_iteration as u64 + k;
            let b = self
                .replay
                .sample(c.batch_size, c.nstep, c.gamma, c.seed, key, &dev);
            last = self.agent.update(&b, it);
        }
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        self.iteration += 1;
        let UpdateStats {
            critic_loss,
            actor_loss,
            q,
            target,
            std,
        } = last;
        Ok(Logged {
            row: Some(format!(
                "{},{critic_loss},{actor_loss},{q},{target},{std},{ms:.3}",
                self.iteration
            )),
            loss: critic_loss,
            message: Some(format!("critic {critic_loss:.4} q {q:.3}")),
        })
    }
    fn evaluate(&self, objects: ObjectSet) -> Result<EvalPoint> {
        let c = &self.agent.cfg;
        let it = self.iteration;
        eval_actor(
            &self.agent,
            &self.sim,
            objects,
            c.eval_episodes,
            c.seed,
            it,
            &self.ctx,
        )
    }
    fn save(&self, dir: &Path) -> Result<()> {
        self.agent.save_nets(dir)?;
        let st = OfflineState {
            algorithm: super::Algorithm::Drqv2,
            iteration: self.iteration,
            updates: self.agent.updates,
            resolution: self.agent.resolution,
            sim: self.sim.clone(),
            dataset: self.dataset.clone(),
            config: self.agent.cfg.clone(),
        };
        write_atomic(
            &dir.join("state.json"),
            serde_json::to_string_pretty(&st).expect("json").as_bytes(),
        )
    }
    fn details(&self, _: Ran) -> (serde_json::Map<String, serde_json::Value>, String) {
        let n = self.agent.cfg.sgd_per_iteration;
        let mut m = serde_json::Map::new();
        m.insert("sgd_per_iteration".into(), n.into());
        (m, format!("{n} SGD steps per iteration"))
    }
}

/// `grasplab drqv2 train --dataset`: DrQ-v2 offline ([`OfflineRun`]).
pub fn train_offline(
    cfg: DrqV2Config,
    opts: &TrainOpts,
    ctx: Option<Arc<GpuContext>>,
) -> Result<TrainSummary> {
    cfg.validate()?;
    fit(opts, ctx, |s| OfflineRun::start(cfg, s))
}

/// Greedy evaluation of the actor on `episodes` fixed scenes (the same scenes as QT-Opt's
/// evaluation: global ids from [`super::run::EVAL_ENV_BASE`]).
pub fn eval_actor(
    agent: &DrqV2,
    sim: &SimConfig,
    objects: ObjectSet,
    episodes: u32,
    seed: u64,
    iteration: u64,
    ctx: &Option<Arc<GpuContext>>,
) -> Result<EvalPoint> {
    let policy = ActorPolicy {
        agent,
        std: 0.0,
        key: 0,
        checkpoint: None,
    };
    super::run::eval_source(&policy, sim, objects, episodes, seed, iteration, ctx, None)
}

// ------------------------------------------------------------ loading

/// True if `dir` (a run or checkpoint directory) holds a DrQ-v2 checkpoint.
pub fn is_drqv2(dir: &Path) -> bool {
    super::Algorithm::of_checkpoint(dir).is_ok_and(|a| a == super::Algorithm::Drqv2)
}

/// The agent of a DrQ-v2 run or checkpoint (online or offline), to act in a simulator set
/// up as `sim`: its resolution and action frame must be the checkpoint's.
pub fn load_agent(ckpt: &Path, sim: &SimConfig, dev: &Device) -> Result<(DrqV2, PathBuf)> {
    let dir = checkpoint_dir(ckpt);
    #[derive(Deserialize)]
    struct Common {
        resolution: usize,
        sim: SimConfig,
        config: DrqV2Config,
    }
    let st: Common = read_state(&dir)?;
    let checks = [
        (
            "the image resolution",
            st.resolution.to_string(),
            sim.resolution.to_string(),
        ),
        (
            "sim.action_frame",
            format!("{:?}", st.sim.action_frame),
            format!("{:?}", sim.action_frame),
        ),
    ];
    for (what, found, expected) in checks {
        if found != expected {
            return Err(Error::Mismatch {
                path: dir.clone(),
                what,
                found,
                expected,
                hint: "act in a simulator set up as the checkpoint was trained",
            });
        }
    }
    let mut agent = DrqV2::new(st.config, st.resolution, dev)?;
    agent.load_nets(&dir)?;
    Ok((agent, dir))
}

pub(crate) fn drqv2_algorithm() -> super::Algorithm {
    super::Algorithm::Drqv2
}
