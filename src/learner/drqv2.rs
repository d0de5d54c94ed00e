//! DrQ-v2 (Yarats et al. 2021), the paper's online baseline and the source of its "replay"
//! datasets (issue 11). One algorithm, one file, like `qtopt.rs`.
//!
//! **Status: building blocks.** This file holds the documented config, the networks
//! (encoder, actor, twin critic, DrQ-v2's shapes) and the parts of the update that have known
//! answers: random-shift augmentation on the device, n-step returns over a trajectory, and
//! the clipped double-Q target. The update step, the replay buffer, the online loop and
//! `grasplab drqv2 train` are not written yet (issue 11 stays open).
//!
//! Shapes: observations [B, C, H, W] (the simulator's tensor, RGB or RGB-D), actions [B, 4].

use crate::error::{Error, Result};
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{relu, tanh};
use burn::tensor::{Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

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
    /// Width of the trunk's output (LayerNorm + tanh). Default 50.
    pub feature_dim: usize,
    /// Width of the actor's and each critic's two hidden layers. Default 1024.
    pub hidden: usize,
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
            feature_dim: 50,
            hidden: 1024,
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

/// DrQ-v2's random shift: pad each image by `pad` pixels (edge replication), then crop the
/// original size at an integer offset (dy, dx) in 0..=2 pad per sample. `obs` [B, C, H, W],
/// `shifts` [B] of (dy, dx) -> [B, C, H, W]. One gather on the device.
pub fn random_shift(obs: Tensor<4>, shifts: &[(usize, usize)], pad: usize) -> Tensor<4> {
    let [b, c, h, w] = obs.dims();
    assert_eq!(shifts.len(), b, "one shift per sample");
    if pad == 0 {
        return obs;
    }
    let dev = obs.device();
    // edge-replicating pad: columns, then rows
    let left = obs.clone().narrow(3, 0, 1).repeat_dim(3, pad);
    let right = obs.clone().narrow(3, w - 1, 1).repeat_dim(3, pad);
    let x = Tensor::cat(vec![left, obs, right], 3); // [B, C, H, W + 2p]
    let wp = w + 2 * pad;
    let top = x.clone().narrow(2, 0, 1).repeat_dim(2, pad);
    let bottom = x.clone().narrow(2, h - 1, 1).repeat_dim(2, pad);
    let x = Tensor::cat(vec![top, x, bottom], 2); // [B, C, H + 2p, W + 2p]
    let hp = h + 2 * pad;
    // flat source index of every output pixel, per sample
    let mut idx = Vec::with_capacity(b * h * w);
    for &(dy, dx) in shifts {
        assert!(
            dy <= 2 * pad && dx <= 2 * pad,
            "shift ({dy}, {dx}) beyond 2 pad"
        );
        for i in 0..h {
            for j in 0..w {
                idx.push(((i + dy) * wp + (j + dx)) as i64);
            }
        }
    }
    let idx = Tensor::<3, Int>::from_data(TensorData::new(idx, [b, 1, h * w]), &dev).expand([
        b,
        c,
        h * w,
    ]); // [B, C, H W]
    x.reshape([b, c, hp * wp])
        .gather(2, idx) // [B, C, H W]
        .reshape([b, c, h, w])
}

/// The n-step return from step `t` of a trajectory with `rewards` and its last step at the
/// end of the slice: (sum_{k<m} gamma^k r_{t+k}, gamma^m, whether the bootstrap state
/// s_{t+m} is terminal), with m = min(n, steps left). The target is then
/// ret + (1 - terminal) disc Q(s_{t+m}, .).
pub fn nstep_return(
    rewards: &[f32],
    t: usize,
    n: usize,
    gamma: f32,
    ends_episode: bool,
) -> (f32, f32, bool) {
    let m = n.min(rewards.len() - t);
    let mut ret = 0.0;
    let mut g = 1.0;
    for k in 0..m {
        ret += g * rewards[t + k];
        g *= gamma;
    }
    (ret, g, ends_episode && t + m == rewards.len())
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
            x = relu(c.forward(x));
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
