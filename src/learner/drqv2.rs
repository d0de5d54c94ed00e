//! DrQ-v2 (Yarats et al. 2021), the paper's online baseline and the source of its "replay"
//! datasets. One algorithm, one file, like `qtopt.rs`.
//!
//! - [`DrqV2Config`]: the hyperparameters (`[drqv2]` table), documented with their defaults.
//! - Networks: DrQ-v2's encoder (4 conv layers, 32 channels, the first with stride 2), a
//!   tanh-Gaussian actor with a scheduled std, a twin critic; the encoder learns only from the
//!   critic loss, the actor sees detached features.
//! - [`DrqV2::update`]: one SGD step (random shift on the device, n-step clipped double-Q
//!   target with the target policy's clipped noise, critic then actor, Polyak target).
//! - [`Replay`]: the replay buffer in host memory (whole trajectories, packed as the dataset
//!   format packs them), n-step minibatches keyed by (seed, iteration).
//! - [`train_online`]: `grasplab drqv2 train`: N simulator envs step in parallel with the
//!   actor's actions, one SGD step per iteration; logs, curve, checkpoints, exact `--resume`.
//!
//! **An iteration** is one SGD step (as in the paper), and in online training each iteration
//! also steps every one of the N envs once: N env steps per iteration (the paper: N = 1).
//!
//! Shapes: observations [B, 4, H, W] (the simulator's tensor; the encoder reads RGB or
//! RGB-D from it), actions [B, 4].

use super::augment::{random_shift, shifts};
use super::eval::{sim_obs, step_with};
use super::nets::{init_params, polyak};
use super::qnet::{Channels, ConvImpl};
pub use super::replay::{
    DrqBatch, Replay, Trajectory, bytes_per_transition, nstep_return, replay_from_dataset,
};
use super::run::{
    CurveSummary, EvalPoint, RunDir, burn_device, curve_summary, device_name, open_logs, open_run,
    parse_eval_points, plot_curve, read_state,
};
use super::run::{checkpoint_dir, load_net, load_optim, save_net, save_optim};
use crate::collect::{CollectOpts, OwnedTrajectory, write_dataset};
use crate::config::{ObjectSet, SimConfig};
use crate::dataset::{DatasetReader, DatasetSpec, FORMAT_VERSION, Manifest};
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::io::write_atomic;
use crate::sim::pack::{Packer, pack_cpu};
use crate::sim::rollout::ActionSource;
use crate::sim::{AnySim, EnvState, OBJ_SLOTS, Object, PolicyKind, SimSetup};
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::Transaction;
use burn::tensor::activation::{relu, tanh};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use std::io::Write;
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

/// Side of the encoder's output for an image side `res`: a 3x3 stride-2 conv, then three 3x3
/// stride-1 convs, no padding (DrQ-v2: 84 -> 41 -> 35).
pub fn encoder_side(res: usize) -> usize {
    (res - 3) / 2 + 1 - 6
}

/// DrQ-v2's encoder: 4 conv layers of `conv_channels`, the first with stride 2, ReLU, on
/// the observation shifted to [-0.5, 0.5]. [B, C, H, W] -> [B, conv_channels * s * s].
#[derive(Module, Debug)]
pub struct Encoder {
    convs: Vec<Conv2d>,
    /// burn's `Conv2d` forward instead of [`super::conv::conv2d_relu`] (`drqv2.conv = "burn"`).
    burn_conv: bool,
}

/// The actor: trunk (Linear, LayerNorm, tanh) -> 2 x (Linear, ReLU) -> Linear -> tanh mean.
#[derive(Module, Debug)]
pub struct Actor {
    trunk: Linear,
    ln: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    out: Linear,
}

/// The twin critic: a shared trunk, then two heads on [features, action].
#[derive(Module, Debug)]
pub struct Critic {
    trunk: Linear,
    ln: LayerNorm,
    q1: [Linear; 3],
    q2: [Linear; 3],
}

impl DrqV2Config {
    /// The encoder for `in_channels` (3 RGB, 4 RGB-D) at image side `res` (at least 17).
    pub fn encoder(&self, in_channels: usize, dev: &Device) -> Encoder {
        let c = self.conv_channels;
        let conv = |i: usize, stride: usize| {
            Conv2dConfig::new([i, c], [3, 3])
                .with_stride([stride, stride])
                .init(dev)
        };
        Encoder {
            convs: vec![conv(in_channels, 2), conv(c, 1), conv(c, 1), conv(c, 1)],
            burn_conv: self.conv == ConvImpl::Burn,
        }
    }

    /// The actor on encoder features of width `repr`.
    pub fn actor(&self, repr: usize, dev: &Device) -> Actor {
        let (f, h) = (self.feature_dim, self.hidden);
        Actor {
            trunk: LinearConfig::new(repr, f).init(dev),
            ln: LayerNormConfig::new(f).init(dev),
            fc1: LinearConfig::new(f, h).init(dev),
            fc2: LinearConfig::new(h, h).init(dev),
            out: LinearConfig::new(h, 4).init(dev),
        }
    }

    /// The twin critic on encoder features of width `repr`.
    pub fn critic(&self, repr: usize, dev: &Device) -> Critic {
        let (f, h) = (self.feature_dim, self.hidden);
        let head = || {
            [
                LinearConfig::new(f + 4, h).init(dev),
                LinearConfig::new(h, h).init(dev),
                LinearConfig::new(h, 1).init(dev),
            ]
        };
        Critic {
            trunk: LinearConfig::new(repr, f).init(dev),
            ln: LayerNormConfig::new(f).init(dev),
            q1: head(),
            q2: head(),
        }
    }
}

impl Encoder {
    /// obs [B, C, H, W] in [0, 1] -> features [B, repr].
    pub fn forward(&self, obs: Tensor<4>) -> Tensor<2> {
        let mut x = obs.sub_scalar(0.5);
        for c in &self.convs {
            // the layer's own stride; DrQ-v2's convs are unpadded
            x = match (&c.bias, self.burn_conv) {
                (Some(b), false) => {
                    super::conv::conv2d_relu(x, c.weight.val(), b.val(), c.stride[0], 0)
                }
                _ => relu(c.forward(x)),
            };
        }
        let [b, c, h, w] = x.dims();
        x.reshape([b, c * h * w])
    }
}

impl Actor {
    /// The policy's mean action [B, 4] in (-1, 1) for features [B, repr].
    pub fn mean(&self, h: Tensor<2>) -> Tensor<2> {
        let x = tanh(self.ln.forward(self.trunk.forward(h)));
        let x = relu(self.fc1.forward(x));
        let x = relu(self.fc2.forward(x));
        tanh(self.out.forward(x))
    }
}

impl Critic {
    /// (Q1, Q2) [B] for features [B, repr] and actions [B, 4].
    pub fn forward(&self, h: Tensor<2>, a: Tensor<2>) -> (Tensor<1>, Tensor<1>) {
        let x = tanh(self.ln.forward(self.trunk.forward(h)));
        let x = Tensor::cat(vec![x, a], 1); // [B, feature_dim + 4]
        let q = |l: &[Linear; 3]| {
            let y = relu(l[0].forward(x.clone()));
            let y = relu(l[1].forward(y));
            let y = l[2].forward(y); // [B, 1]
            let [b, _] = y.dims();
            y.reshape([b])
        };
        (q(&self.q1), q(&self.q2))
    }
}

impl Encoder {
    /// Image channels the first conv reads (3 RGB, 4 RGB-D).
    pub fn in_channels(&self) -> usize {
        self.convs[0].weight.val().dims()[1]
    }
}

// ------------------------------------------------------------ the agent

/// The encoder and the twin critic: one optimiser, trained by the critic loss only (DrQ-v2).
#[derive(Module, Debug)]
pub struct EncCritic {
    pub encoder: Encoder,
    pub critic: Critic,
}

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
        let eps = Tensor::<2>::from_data(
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
        let eps = Tensor::<2>::from_data(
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
        let eps = Tensor::<2>::from_data(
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
        let plain = |t: Tensor<1>| t.detach().without_autodiff();
        let vals: Vec<f32> = Transaction::default()
            .register(plain(critic_loss))
            .register(plain(actor_loss))
            .register(plain(q1.mean()))
            .register(plain(y.mean()))
            .execute()
            .into_iter()
            .map(|d| {
                d.try_into_vec::<f32>()
                    .ok()
                    .and_then(|v| v.first().copied())
                    .unwrap_or(f32::NAN)
            })
            .collect();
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

// ------------------------------------------------------------ online training

/// `grasplab drqv2 train` (online) options besides the config.
pub struct OnlineOpts {
    pub out: PathBuf,
    pub resume: bool,
    pub force: bool,
    pub progress: bool,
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
    #[serde(default = "drqv2_algorithm")]
    pub algorithm: super::Algorithm,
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

/// What `drqv2 train` reports.
#[derive(Clone, Debug, Serialize)]
pub struct OnlineSummary {
    pub out: PathBuf,
    pub device: String,
    pub iterations: u64,
    pub envs: u32,
    /// Env steps per iteration (= envs: every env steps once per iteration).
    pub env_steps_per_iteration: u32,
    pub env_steps: u64,
    pub episodes: u64,
    /// GSR of the last 100 training episodes at the end.
    pub final_gsr_last100: f64,
    /// The greedy actor's last evaluation (train objects), if any.
    pub final_eval_gsr: Option<f64>,
    /// Rates of this invocation (after a resume: of the resumed part); none when it ran no
    /// iteration (a resume of a finished run).
    pub env_steps_per_s: Option<f64>,
    pub sgd_steps_per_s: Option<f64>,
    pub replay_transitions: u64,
    pub replay_bytes_per_transition: u64,
}

impl std::fmt::Display for OnlineSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "DrQ-v2 online: {} iterations x {} envs ({} env steps, {} episodes) on {}; GSR of the last 100 episodes {:.2}",
            self.iterations,
            self.envs,
            self.env_steps,
            self.episodes,
            self.device,
            self.final_gsr_last100
        )?;
        if let Some(g) = self.final_eval_gsr {
            write!(f, ", greedy actor {g:.2}")?;
        }
        match (self.env_steps_per_s, self.sgd_steps_per_s) {
            (Some(e), Some(g)) => write!(f, "; {e:.0} env steps/s, {g:.1} SGD steps/s")?,
            _ => write!(f, "; no iteration ran in this invocation")?,
        }
        write!(
            f,
            "; replay {} transitions ({} bytes each); results in {}",
            self.replay_transitions,
            self.replay_bytes_per_transition,
            self.out.display()
        )
    }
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

/// Greedy evaluation of the actor on `episodes` fixed scenes (the same scenes as QT-Opt's
/// evaluation: global ids from [`EVAL_ENV_BASE`]).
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
    super::run::eval_source(&policy, sim, objects, episodes, seed, iteration, ctx)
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

/// `grasplab drqv2 train` online: `cfg.envs` envs of `sim` step in parallel with the
/// actor's noisy actions (uniform during the warm-up), every finished trajectory enters the
/// replay buffer, and each iteration takes `sgd_per_iteration` SGD steps once the warm-up
/// is over. Resumes exactly from the last checkpoint with `resume`.
pub fn train_online(
    cfg: DrqV2Config,
    sim_cfg: SimConfig,
    opts: &OnlineOpts,
    ctx: Option<Arc<GpuContext>>,
) -> Result<OnlineSummary> {
    cfg.validate()?;
    sim_cfg.validate()?;
    let res = sim_cfg.resolution as usize;
    let hw = res * res;
    let n = cfg.envs as usize;
    let (rd, resuming, _lock) = open_run(&opts.out, opts.resume, opts.force)?;
    let ckpt = rd.checkpoint();
    let mut replay = Replay::new(cfg.replay_capacity, res)?;
    let dev = burn_device(&ctx)?;
    let mut agent = DrqV2::new(cfg.clone(), res, &dev)?;
    let mut sim = AnySim::new(
        &online_setup(&sim_cfg, cfg.warmup_policy, cfg.seed),
        cfg.envs,
        ctx.clone(),
    )?;
    let mut state = DrqState {
        algorithm: super::Algorithm::Drqv2,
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
    if resuming {
        let st: DrqState = read_state(&ckpt)?;
        let mut same = st.config.clone();
        same.iterations = cfg.iterations;
        if same != cfg || st.sim != sim_cfg {
            return Err(Error::Mismatch {
                path: ckpt.clone(),
                what: "the DrQ-v2 or simulator config",
                found: format!("{:?} / {:?}", st.config, st.sim.scene),
                expected: format!("{:?} / {:?}", cfg, sim_cfg.scene),
                hint: "resume with the same config, or use --force to start over",
            });
        }
        agent.load_nets(&ckpt)?;
        agent.updates = st.updates;
        let (added, fin, pend) = load_replay(&ckpt, hw)?;
        for t in fin {
            replay.push(t);
        }
        replay.added = added;
        if pend.len() != n {
            return Err(corrupt(&ckpt.join("replay.bin")));
        }
        pending = pend;
        let (states, objects) = load_scene(&ckpt, n)?;
        sim.set_scene(&states, &objects)?;
        state = st;
        state.config.iterations = cfg.iterations;
    }
    write_atomic(
        &rd.config(),
        toml::to_string_pretty(&DrqFile {
            sim: sim_cfg.clone(),
            drqv2: cfg.clone(),
        })
        .expect("toml")
        .as_bytes(),
    )?;
    let (csv_path, eval_path) = (rd.train_log(), rd.eval_log());
    let (mut csv, mut evl) = open_logs(&rd, resuming, state.iteration, LOG_HEADER)?;
    let pb = crate::io::progress_bar(cfg.iterations, "it", opts.progress);
    pb.set_position(state.iteration);
    let packer = match &sim {
        AnySim::Gpu(g) => Some(Packer::new(&g.ctx.device)),
        AnySim::Cpu(_) => None,
    };
    let pack = |sim: &AnySim, final_frames: bool| -> Result<(Vec<u8>, Vec<u16>)> {
        match (sim, &packer) {
            (AnySim::Gpu(g), Some(p)) => p.pack(g, final_frames),
            (AnySim::Cpu(c), _) => Ok(pack_cpu(
                if final_frames { &c.final_obs } else { &c.obs },
                n,
                hw,
            )),
            _ => Err(Error::Other("no packer for the GPU simulator".into())),
        }
    };
    let do_eval = |agent: &DrqV2, it: u64, evl: &mut std::fs::File| -> Result<Option<f64>> {
        let mut first = None;
        for set in [ObjectSet::Train, ObjectSet::Test] {
            let p = eval_actor(agent, &sim_cfg, set, cfg.eval_episodes, cfg.seed, it, &ctx)?;
            writeln!(evl, "{}", serde_json::to_string(&p).expect("json"))
                .map_err(|e| Error::io(&eval_path, e))?;
            first.get_or_insert(p.gsr);
        }
        Ok(first)
    };
    let mut last_eval = None;
    if state.iteration == 0 && cfg.eval_every > 0 {
        last_eval = do_eval(&agent, 0, &mut evl)?;
    }
    let t_start = std::time::Instant::now();
    let (start_it, start_steps) = (state.iteration, state.env_steps);
    let mut last = UpdateStats::default();
    while state.iteration < cfg.iterations {
        let it = state.iteration;
        // act: the warm-up's policy, then the actor with the scheduled std
        let (rgb, depth) = pack(&sim, false)?;
        let actions = if it < cfg.warmup_steps {
            match cfg.warmup_policy.behaviour() {
                None => {
                    let a = uniform(cfg.seed, it, n);
                    sim.step(&a);
                    a
                }
                Some(policy) => crate::sim::rollout::Behaviour { policy }
                    .step(&mut sim, 0, true)?
                    .expect("kept"),
            }
        } else {
            let obs = sim_obs(&sim, &dev)?;
            let a = agent.act(obs, cfg.std_at(it), it);
            step_with(&mut sim, a, &dev, true)?.expect("kept")
        };
        let info = sim.info()?;
        let any_done = info.iter().any(|i| i.done != 0);
        let fin = if any_done {
            Some(pack(&sim, true)?)
        } else {
            None
        };
        for i in 0..n {
            let p = &mut pending[i];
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
                state.recent.push((done.success, done.len() as u32));
                if state.recent.len() > 100 {
                    state.recent.remove(0);
                }
                state.episodes += 1;
                replay.push(done);
            }
        }
        state.env_steps += n as u64;
        // learn
        if it >= cfg.warmup_steps && replay.transitions > 0 {
            for k in 0..cfg.sgd_per_iteration as u64 {
                let key = it * cfg.sgd_per_iteration as u64 + k;
                let b = replay.sample(cfg.batch_size, cfg.nstep, cfg.gamma, cfg.seed, key, &dev);
                last = agent.update(&b, it);
                if !last.critic_loss.is_finite() {
                    return Err(Error::Diverged {
                        iteration: it + 1,
                        loss: last.critic_loss,
                        log: csv_path.clone(),
                    });
                }
            }
        }
        state.iteration += 1;
        state.updates = agent.updates;
        let it = state.iteration;
        if it.is_multiple_of(cfg.log_every) || it == cfg.iterations {
            let m = state.recent.len().max(1) as f64;
            let gsr = state.recent.iter().filter(|r| r.0).count() as f64 / m;
            let len = state.recent.iter().map(|r| r.1 as f64).sum::<f64>() / m + 0.0;
            let row = LogRow {
                iteration: it,
                env_steps: state.env_steps,
                episodes: state.episodes,
                episode_reward: gsr,
                gsr_last100: gsr,
                mean_length_last100: len,
                critic_loss: last.critic_loss,
                actor_loss: last.actor_loss,
                q: last.q,
                std: cfg.std_at(it),
                replay_transitions: replay.transitions,
            };
            writeln!(csv, "{}", row.csv()).map_err(|e| Error::io(&csv_path, e))?;
            pb.set_message(format!(
                "GSR(last 100) {gsr:.2} q {:.3} std {:.2}",
                last.q, row.std
            ));
        }
        if cfg.eval_every > 0 && (it.is_multiple_of(cfg.eval_every) || it == cfg.iterations) {
            last_eval = do_eval(&agent, it, &mut evl)?;
        }
        if it.is_multiple_of(cfg.checkpoint_every) || it == cfg.iterations {
            csv.flush().map_err(|e| Error::io(&csv_path, e))?;
            evl.flush().map_err(|e| Error::io(&eval_path, e))?;
            rd.save_checkpoint_with(|d| save_online(d, &agent, &state, &replay, &pending, &sim))?;
        }
        pb.set_position(it);
    }
    pb.finish_and_clear();
    drop(csv);
    drop(evl);
    let secs = t_start.elapsed().as_secs_f64().max(1e-9);
    plot_online(&rd, &csv_path, &eval_path)?;
    let m = state.recent.len().max(1) as f64;
    // a resume of a finished run ran no iteration: it has no rates
    let ran = state.iteration > start_it;
    let summary = OnlineSummary {
        out: opts.out.clone(),
        device: device_name(&ctx),
        iterations: state.iteration,
        envs: cfg.envs,
        env_steps_per_iteration: cfg.envs,
        env_steps: state.env_steps,
        episodes: state.episodes,
        final_gsr_last100: state.recent.iter().filter(|r| r.0).count() as f64 / m,
        final_eval_gsr: last_eval,
        env_steps_per_s: ran.then(|| (state.env_steps - start_steps) as f64 / secs),
        sgd_steps_per_s: ran
            .then(|| (state.iteration - start_it) as f64 * cfg.sgd_per_iteration as f64 / secs),
        replay_transitions: replay.transitions,
        replay_bytes_per_transition: bytes_per_transition(res),
    };
    write_atomic(
        &rd.summary(),
        serde_json::to_string_pretty(&summary)
            .expect("json")
            .as_bytes(),
    )?;
    Ok(summary)
}

/// A DrQ-v2 run's resolved `config.toml`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DrqFile {
    pub sim: SimConfig,
    pub drqv2: DrqV2Config,
}

/// `online_curve.png`: the GSR of the last 100 training episodes (Figure 5) and the greedy
/// actor's evaluations.
fn plot_online(rd: &RunDir, csv: &Path, evl: &Path) -> Result<()> {
    use crate::plot::{Frame, band_line, line, unit_chart};
    use plotters::style::{BLACK, BLUE, Color, RED};
    let text = std::fs::read_to_string(csv).map_err(|e| Error::io(csv, e))?;
    let rows: Vec<LogRow> = text.lines().filter_map(LogRow::parse).collect();
    let etext = std::fs::read_to_string(evl).map_err(|e| Error::io(evl, e))?;
    let pts: Vec<EvalPoint> = etext
        .lines()
        .filter_map(|l| serde_json::from_str::<EvalPointRead>(l).ok())
        .map(|p| EvalPoint {
            iteration: p.iteration,
            objects: p.objects,
            episodes: p.episodes,
            successes: p.successes,
            gsr: p.gsr,
            ci95: p.ci95,
            mean_length: p.mean_length,
            seconds: p.seconds,
        })
        .collect();
    let xmax = rows.iter().map(|r| r.iteration).max().unwrap_or(1).max(1) as f64;
    let frame = Frame {
        size: (900, 540),
        caption: "DrQ-v2 online",
        caption_font: 22,
        x: 0.0..xmax,
        x_desc: "iteration (one SGD step; every env steps once)",
        y_desc: "grasp success rate",
    };
    unit_chart(&rd.path().join("online_curve.png"), &frame, |chart| {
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
    })
}

#[derive(Deserialize)]
struct EvalPointRead {
    iteration: u64,
    objects: ObjectSet,
    episodes: u64,
    successes: u64,
    gsr: f64,
    ci95: (f64, f64),
    mean_length: f64,
    seconds: f64,
}

// ------------------------------------------------------------ offline training

/// `grasplab drqv2 train --dataset` options besides the config.
pub struct OfflineOpts {
    pub dataset: PathBuf,
    pub out: PathBuf,
    pub resume: bool,
    pub force: bool,
    pub progress: bool,
}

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

/// What `drqv2 train --dataset` reports (RUN/summary.json): the same curve summaries as
/// QT-Opt's `train`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct OfflineSummary {
    pub command: String,
    pub out: PathBuf,
    pub dataset: PathBuf,
    pub iterations: u64,
    pub sgd_per_iteration: u32,
    pub train: CurveSummary,
    pub test: CurveSummary,
    pub ms_per_iteration: f64,
    pub device: String,
}

impl std::fmt::Display for OfflineSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let gsr = |g: Option<f64>| g.map_or("-".to_string(), |v| format!("{v:.2}"));
        write!(
            f,
            "DrQ-v2 offline: {} iterations x {} SGD steps ({:.1} ms/iteration on {}); train objects: AUGSRC {:.1}, CV {:.1}, final GSR {}; test objects: AUGSRC {:.1}; results in {}",
            self.iterations,
            self.sgd_per_iteration,
            self.ms_per_iteration,
            self.device,
            self.train.augsrc,
            self.train.cv,
            gsr(self.train.final_gsr),
            self.test.augsrc,
            self.out.display()
        )
    }
}

const OFFLINE_HEADER: &str = "iteration,critic_loss,actor_loss,q,target,std,ms";

/// DrQ-v2 offline (paper Figure 8): `sgd_per_iteration` SGD steps per iteration on
/// n-step minibatches of a fixed dataset, evaluated every `eval_every` iterations on the
/// dataset's scene (train and test objects), with QT-Opt's evaluation scenes. There is no
/// exploration: the std schedule only shapes the target and actor noise, as online.
pub fn train_offline(
    cfg: DrqV2Config,
    opts: &OfflineOpts,
    ctx: Option<Arc<GpuContext>>,
) -> Result<OfflineSummary> {
    cfg.validate()?;
    let data = DatasetReader::open(&opts.dataset)?;
    let sim = data.sim.clone();
    let res = sim.resolution as usize;
    let (rd, resuming, _lock) = open_run(&opts.out, opts.resume, opts.force)?;
    super::run::RunInfo::check_resume(&rd, resuming, &data.manifest.spec)?;
    let ckpt = rd.checkpoint();
    let dev = burn_device(&ctx)?;
    let mut agent = DrqV2::new(cfg.clone(), res, &dev)?;
    let mut it = 0u64;
    if resuming {
        let st: OfflineState = read_state(&ckpt)?;
        let mut same = st.config.clone();
        same.iterations = cfg.iterations;
        if same != cfg || st.resolution != res {
            return Err(Error::Mismatch {
                path: ckpt.clone(),
                what: "the DrQ-v2 config",
                found: format!("{:?}", st.config),
                expected: format!("{cfg:?}"),
                hint: "resume with the same config, or use --force to start over",
            });
        }
        agent.load_nets(&ckpt)?;
        agent.updates = st.updates;
        it = st.iteration;
    }
    let mut replay = replay_from_dataset(&data)?;
    write_atomic(
        &rd.config(),
        toml::to_string_pretty(&DrqFile {
            sim: sim.clone(),
            drqv2: cfg.clone(),
        })
        .expect("toml")
        .as_bytes(),
    )?;
    super::run::RunInfo::write(&rd, &opts.dataset, &data.manifest.spec, &ctx)?;
    let (csv_path, eval_path) = (rd.train_log(), rd.eval_log());
    let (mut csv, mut evl) = open_logs(&rd, resuming, it, OFFLINE_HEADER)?;
    let do_eval = |agent: &DrqV2, it: u64, evl: &mut std::fs::File| -> Result<()> {
        for set in [ObjectSet::Train, ObjectSet::Test] {
            let p = eval_actor(agent, &sim, set, cfg.eval_episodes, cfg.seed, it, &ctx)?;
            writeln!(evl, "{}", serde_json::to_string(&p).expect("json"))
                .map_err(|e| Error::io(&eval_path, e))?;
        }
        Ok(())
    };
    if it == 0 && cfg.eval_every > 0 {
        do_eval(&agent, 0, &mut evl)?;
    }
    let pb = crate::io::progress_bar(cfg.iterations, "it", opts.progress);
    pb.set_position(it);
    let (start_it, mut train_secs) = (it, 0.0);
    let save = |agent: &DrqV2, it: u64| {
        rd.save_checkpoint_with(|d| {
            agent.save_nets(d)?;
            let st = OfflineState {
                algorithm: super::Algorithm::Drqv2,
                iteration: it,
                updates: agent.updates,
                resolution: res,
                sim: sim.clone(),
                dataset: opts.dataset.clone(),
                config: cfg.clone(),
            };
            write_atomic(
                &d.join("state.json"),
                serde_json::to_string_pretty(&st).expect("json").as_bytes(),
            )
        })
    };
    while it < cfg.iterations {
        let t0 = std::time::Instant::now();
        let mut last = UpdateStats::default();
        for k in 0..cfg.sgd_per_iteration as u64 {
            let key = it * cfg.sgd_per_iteration as u64 + k;
            let b = replay.sample(cfg.batch_size, cfg.nstep, cfg.gamma, cfg.seed, key, &dev);
            last = agent.update(&b, it);
        }
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        train_secs += ms / 1e3;
        it += 1;
        writeln!(
            csv,
            "{it},{},{},{},{},{},{ms:.3}",
            last.critic_loss, last.actor_loss, last.q, last.target, last.std
        )
        .map_err(|e| Error::io(&csv_path, e))?;
        if !last.critic_loss.is_finite() {
            return Err(Error::Diverged {
                iteration: it,
                loss: last.critic_loss,
                log: csv_path.clone(),
            });
        }
        if cfg.eval_every > 0 && (it.is_multiple_of(cfg.eval_every) || it == cfg.iterations) {
            do_eval(&agent, it, &mut evl)?;
        }
        if it.is_multiple_of(cfg.checkpoint_every) || it == cfg.iterations {
            csv.flush().map_err(|e| Error::io(&csv_path, e))?;
            evl.flush().map_err(|e| Error::io(&eval_path, e))?;
            save(&agent, it)?;
        }
        pb.set_position(it);
        pb.set_message(format!("critic {:.4} q {:.3}", last.critic_loss, last.q));
    }
    pb.finish_and_clear();
    drop(csv);
    drop(evl);
    let text = std::fs::read_to_string(&eval_path).map_err(|e| Error::io(&eval_path, e))?;
    let points = parse_eval_points(&text);
    let name = opts.dataset.file_name().map_or_else(
        || opts.dataset.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    if let Err(e) = plot_curve(
        &rd.curve_png(),
        &format!("DrQ-v2 offline on {name}"),
        &points,
    ) {
        eprintln!("warning: curve not drawn: {e}");
    }
    let summary = OfflineSummary {
        command: "drqv2 train --dataset".into(),
        out: opts.out.clone(),
        dataset: opts.dataset.clone(),
        iterations: it,
        sgd_per_iteration: cfg.sgd_per_iteration,
        train: curve_summary(&points, ObjectSet::Train),
        test: curve_summary(&points, ObjectSet::Test),
        ms_per_iteration: super::run::ms_per_iteration(&rd, train_secs, it - start_it),
        device: device_name(&ctx),
    };
    write_atomic(
        &rd.summary(),
        serde_json::to_string_pretty(&summary)
            .expect("json")
            .as_bytes(),
    )?;
    Ok(summary)
}

// ------------------------------------------------------------ loading, export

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

fn drqv2_algorithm() -> super::Algorithm {
    super::Algorithm::Drqv2
}
