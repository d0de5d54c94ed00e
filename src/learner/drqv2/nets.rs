//! DrQ-v2's networks: the conv encoder, the tanh-Gaussian actor and the twin critic, built
//! from the `[drqv2]` config.

use super::super::qnet::ConvImpl;
use super::DrqV2Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{relu, tanh};
use burn::tensor::{Device, Tensor};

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
    /// burn's `Conv2d` forward instead of [`crate::learner::conv::conv2d_relu`] (`drqv2.conv = "burn"`).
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
                    crate::learner::conv::conv2d_relu(x, c.weight.val(), b.val(), c.stride[0], 0)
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

/// The encoder and the twin critic: one optimiser, trained by the critic loss only (DrQ-v2).
#[derive(Module, Debug)]
pub struct EncCritic {
    pub encoder: Encoder,
    pub critic: Critic,
}
