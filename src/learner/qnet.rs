//! The paper's Q-network (section 5.2, Figure 6), dql_grasping's `cnn_ia_v1` layout:
//!
//! image [B, C, H, W] -> 3 x (conv 3x3 stride 2, BatchNorm, act) -> f [B, F, h, w]
//! t/T_max tiled as one more channel                             -> f [B, F+1, h, w]
//! action [B, 4] -> Linear -> LayerNorm -> act                  -> z [B, F+1]
//! f + z broadcast over h x w (the dql_grasping choice), flatten  -> [B, (F+1) h w]
//! -> 2 x (Linear, LayerNorm, act) -> Linear -> logit; Q = sigmoid(logit).
//!
//! Because the action enters by a broadcast add, the first head layer splits exactly:
//! W flatten(f + tile(z)) = W flatten(f) + W_sum z, with W_sum [F+1, H1] the sum of W's rows
//! over the spatial positions of each channel. [`QNet::encode`] computes W flatten(f) + b
//! ONCE per state; [`QNet::head`] costs only the action branch, one [F+1] x [H1] product and
//! the rest of the head per candidate action. [`QNet::forward_full`] is the plain
//! (unsplit) form, kept to test the identity.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{
    BatchNorm, BatchNormConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig2d,
};
use burn::tensor::activation::{relu, silu};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// Which image channels the network sees.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Channels {
    /// RGB, as the paper.
    Rgb,
    /// RGB + depth.
    Rgbd,
}

/// Which conv2d the encoder runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ConvImpl {
    /// `learner::conv`: im2col + gemm forward and backward on flex (one custom autodiff op),
    /// eval-mode BatchNorm folded into the conv, and the head fused (`learner::head`);
    /// burn's ops on other backends.
    #[default]
    Fast,
    /// burn's `Conv2d` and `BatchNorm` modules as they are (flex's forward, burn-backend's
    /// generic backward), and the head as burn's ops: the baseline of `bench train --baseline`.
    Burn,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Relu,
    Silu,
}

/// How the action enters the head (`qnet.head`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Head {
    /// The paper's: the action latent is broadcast-added to the feature map, which is
    /// flattened into the first linear layer, so that layer is linear in the latent.
    #[default]
    Additive,
    /// A per-location nonlinearity after the add (dql_grasping's conv layers after the
    /// merge, as a 1x1 conv): relu(W_f f(x, y) + W_a z(a)) at every feature-map position,
    /// then flatten and the same linear blocks. The action can then switch features on or
    /// off where the object is. W_f f is computed once per state; each candidate costs
    /// `spatial_channels` x h x w additions and the first layer's product.
    Spatial,
}

/// Q-network shape (`[qnet]` table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QNetConfig {
    /// Image channels: "rgb" (paper) or "rgbd". Default "rgb".
    pub channels: Channels,
    /// Output channels of the three conv blocks, each 1..=256. Default [32, 32, 32] (cnn_ia_v1).
    pub conv_widths: [usize; 3],
    /// Widths of the two linear blocks of the head, each 1..=4096. Default [64, 64].
    pub hidden: [usize; 2],
    /// Activation: "relu" or "silu". Default "relu".
    pub activation: Activation,
    /// conv2d implementation: "fast" or "burn" (same function; see [`ConvImpl`]). Default "fast".
    pub conv: ConvImpl,
    /// How the action enters: "additive" (the paper) or "spatial" (see [`Head`]).
    /// Default "additive".
    pub head: Head,
    /// Channels of the spatial head's per-location layer, 1..=256. Default 16.
    pub spatial_channels: usize,
}

impl Default for QNetConfig {
    fn default() -> Self {
        QNetConfig {
            channels: Channels::Rgb,
            conv_widths: [32, 32, 32],
            hidden: [64, 64],
            activation: Activation::Relu,
            conv: ConvImpl::Fast,
            head: Head::Additive,
            spatial_channels: 16,
        }
    }
}

impl QNetConfig {
    pub fn validate(&self) -> crate::Result<()> {
        for (i, &w) in self.conv_widths.iter().enumerate() {
            if !(1..=256).contains(&w) {
                return Err(crate::Error::invalid(
                    &format!("qnet.conv_widths[{i}]"),
                    w,
                    "1..=256",
                ));
            }
        }
        if !(1..=256).contains(&self.spatial_channels) {
            return Err(crate::Error::invalid(
                "qnet.spatial_channels",
                self.spatial_channels,
                "1..=256",
            ));
        }
        for (i, &w) in self.hidden.iter().enumerate() {
            if !(1..=4096).contains(&w) {
                return Err(crate::Error::invalid(
                    &format!("qnet.hidden[{i}]"),
                    w,
                    "1..=4096",
                ));
            }
        }
        Ok(())
    }

    pub fn in_channels(&self) -> usize {
        match self.channels {
            Channels::Rgb => 3,
            Channels::Rgbd => 4,
        }
    }

    /// Side of the final feature map for an image side `res` (three stride-2, pad-1 convs).
    pub fn feature_side(res: usize) -> usize {
        let mut s = res;
        for _ in 0..3 {
            s = (s - 1) / 2 + 1;
        }
        s
    }

    pub fn init(&self, resolution: usize, dev: &Device) -> QNet {
        let c = self.conv_widths;
        let conv = |i: usize, o: usize| {
            Conv2dConfig::new([i, o], [3, 3])
                .with_stride([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(dev)
        };
        let side = Self::feature_side(resolution);
        let f1 = c[2] + 1;
        let spatial = self.head == Head::Spatial;
        let sc = self.spatial_channels;
        let first_in = if spatial {
            sc * side * side
        } else {
            f1 * side * side
        };
        QNet {
            mix: spatial.then(|| LinearConfig::new(f1, sc).init(dev)),
            act_mix: spatial.then(|| LinearConfig::new(f1, sc).with_bias(false).init(dev)),
            conv1: conv(self.in_channels(), c[0]),
            bn1: BatchNormConfig::new(c[0]).init(dev),
            conv2: conv(c[0], c[1]),
            bn2: BatchNormConfig::new(c[1]).init(dev),
            conv3: conv(c[1], c[2]),
            bn3: BatchNormConfig::new(c[2]).init(dev),
            act_fc: LinearConfig::new(4, f1).init(dev),
            act_ln: LayerNormConfig::new(f1).init(dev),
            fc1: LinearConfig::new(first_in, self.hidden[0]).init(dev),
            ln1: LayerNormConfig::new(self.hidden[0]).init(dev),
            fc2: LinearConfig::new(self.hidden[0], self.hidden[1]).init(dev),
            ln2: LayerNormConfig::new(self.hidden[1]).init(dev),
            out: LinearConfig::new(self.hidden[1], 1).init(dev),
            rgbd: self.channels == Channels::Rgbd,
            silu: self.activation == Activation::Silu,
            burn_conv: self.conv == ConvImpl::Burn,
            side,
        }
    }
}

/// A tensor as `export-weights` writes it: (name, shape, values).
pub type NamedTensor = (String, Vec<usize>, Vec<f32>);

#[derive(Module, Debug)]
pub struct QNet {
    /// The spatial head's per-location layer on the features, and its action part.
    mix: Option<Linear>,
    act_mix: Option<Linear>,
    conv1: Conv2d,
    bn1: BatchNorm,
    conv2: Conv2d,
    bn2: BatchNorm,
    conv3: Conv2d,
    bn3: BatchNorm,
    act_fc: Linear,
    act_ln: LayerNorm,
    fc1: Linear,
    ln1: LayerNorm,
    fc2: Linear,
    ln2: LayerNorm,
    out: Linear,
    rgbd: bool,
    silu: bool,
    burn_conv: bool,
    side: usize,
}

impl QNet {
    /// The same network (parameters shared) with another conv2d implementation.
    pub fn with_conv(mut self, conv: ConvImpl) -> Self {
        self.burn_conv = conv == ConvImpl::Burn;
        self
    }

    fn act<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        if self.silu { silu(x) } else { relu(x) }
    }

    /// conv 3x3 stride 2 pad 1, BatchNorm, activation. In training mode (autodiff weights
    /// and a training BatchNorm) BatchNorm normalises with the batch statistics and updates
    /// its running ones. In eval mode it is an affine map per channel with the running
    /// statistics, folded into the conv: w' = w s, b' = (b - mean) s + beta with
    /// s = gamma / sqrt(var + eps) (the same function, one pass fewer over the activations).
    fn block(&self, conv: &Conv2d, bn: &BatchNorm, x: Tensor<4>) -> Tensor<4> {
        if self.burn_conv {
            return self.act(bn.forward(conv.forward(x)));
        }
        let w = conv.weight.val(); // [O, C, 3, 3]
        let b = match &conv.bias {
            Some(b) => b.val(),
            None => Tensor::zeros([w.dims()[0]], &w.device()),
        }; // [O]
        if w.device().is_autodiff() && bn.training.is_enabled() {
            let z = super::conv::conv2d(x, w, b, 2, 1); // [B, O, h, w]
            let r = super::batchnorm::batch_norm_act_train(
                z,
                bn.gamma.val(),
                bn.beta.val(),
                bn.epsilon,
                !self.silu,
            );
            // running statistics exactly as burn's BatchNorm::forward_train updates them
            let dev = r.output.device();
            let m = bn.momentum;
            let rm = bn.running_mean.value_sync().to_device(&dev);
            let rv = bn.running_var.value_sync().to_device(&dev);
            let rm = rm
                .mul_scalar(1.0 - m)
                .add(r.mean.to_device(&dev).mul_scalar(m));
            let rv = rv
                .mul_scalar(1.0 - m)
                .add(r.variance.to_device(&dev).mul_scalar(m));
            bn.running_mean.update(rm.detach());
            bn.running_var.update(rv.detach());
            return if self.silu { silu(r.output) } else { r.output };
        }
        let [o, _, _, _] = w.dims();
        let dev = w.device();
        let mean = bn.running_mean.value().to_device(&dev);
        let var = bn.running_var.value().to_device(&dev);
        let s = bn.gamma.val() / var.add_scalar(bn.epsilon).sqrt(); // [O]
        let w2 = w * s.clone().reshape([o, 1, 1, 1]);
        let b2 = (b - mean) * s + bn.beta.val();
        if self.silu {
            silu(super::conv::conv2d(x, w2, b2, 2, 1))
        } else {
            super::conv::conv2d_relu(x, w2, b2, 2, 1)
        }
    }

    /// Image features with the timestep channel: [B, F+1, h, w].
    /// `obs` [B, 4, H, W] (the simulator/dataset layout), `t` [B] = timestep / T_max.
    pub fn features(&self, obs: Tensor<4>, t: Tensor<1>) -> Tensor<4> {
        let [b, _, _, _] = obs.dims();
        let x = if self.rgbd { obs } else { obs.narrow(1, 0, 3) }; // [B, C, H, W]
        let x = self.block(&self.conv1, &self.bn1, x); // [B, c0, H/2, W/2]
        let x = self.block(&self.conv2, &self.bn2, x); // [B, c1, H/4, W/4]
        let x = self.block(&self.conv3, &self.bn3, x); // [B, F, h, w]
        let s = self.side;
        let tt = t.reshape([b, 1, 1, 1]).expand([b, 1, s, s]); // [B, 1, h, w]
        Tensor::cat(vec![x, tt], 1) // [B, F+1, h, w]
    }

    /// [`QNet::features`] through burn's own `Conv2d` and `BatchNorm` modules (no folding, no
    /// custom conv): the reference the tests compare the fast path with.
    pub fn features_unfolded(&self, obs: Tensor<4>, t: Tensor<1>) -> Tensor<4> {
        let [b, _, _, _] = obs.dims();
        let x = if self.rgbd { obs } else { obs.narrow(1, 0, 3) };
        let x = self.act(self.bn1.forward(self.conv1.forward(x)));
        let x = self.act(self.bn2.forward(self.conv2.forward(x)));
        let x = self.act(self.bn3.forward(self.conv3.forward(x)));
        let s = self.side;
        let tt = t.reshape([b, 1, 1, 1]).expand([b, 1, s, s]);
        Tensor::cat(vec![x, tt], 1)
    }

    /// A copy of this (eval-mode) network whose BatchNorm running statistics are recomputed
    /// from the states `obs` [B, 4, H, W], layer by layer (SWA's "BN update"). A Polyak
    /// average of networks keeps the average of their running statistics, which is not the
    /// statistics of the averaged weights' activations; this makes them consistent again.
    /// Statistics over [B, h, w] per channel, biased variance.
    pub fn recalibrated(&self, obs: Tensor<4>) -> QNet {
        let x = if self.rgbd { obs } else { obs.narrow(1, 0, 3) }; // [B, C, H, W]
        let mut net = self.clone();
        let (x, bn1) = self.recalibrated_block(&self.conv1, &self.bn1, x);
        let (x, bn2) = self.recalibrated_block(&self.conv2, &self.bn2, x);
        let (_, bn3) = self.recalibrated_block(&self.conv3, &self.bn3, x);
        net.bn1 = bn1;
        net.bn2 = bn2;
        net.bn3 = bn3;
        net
    }

    fn recalibrated_block(
        &self,
        conv: &Conv2d,
        bn: &BatchNorm,
        x: Tensor<4>,
    ) -> (Tensor<4>, BatchNorm) {
        use burn::module::RunningState;
        let z = conv.forward(x); // [B, O, h, w]
        let [b, o, h, w] = z.dims();
        let zz = z.clone().swap_dims(0, 1).reshape([o, b * h * w]); // [O, B h w]
        let mean = zz.clone().mean_dim(1); // [O, 1]
        let var = (zz - mean.clone()).powi_scalar(2).mean_dim(1); // [O, 1]
        let (mean, var) = (mean.reshape([o]), var.reshape([o]));
        // the block's eval-mode output with these statistics, from z (no second conv)
        let s = bn.gamma.val() / var.clone().add_scalar(bn.epsilon).sqrt(); // [O]
        let shift = bn.beta.val() - mean.clone() * s.clone(); // [O]
        let y = self.act(
            z * s.reshape([1, o, 1, 1]).expand([b, o, h, w])
                + shift.reshape([1, o, 1, 1]).expand([b, o, h, w]),
        ); // [B, O, h, w]
        let mut nb = bn.clone();
        nb.running_mean = RunningState::new(mean);
        nb.running_var = RunningState::new(var);
        (y, nb)
    }

    /// The per-state part of the head, computed once per state: W flatten(f) + b, [B, H1]
    /// (additive head), or the spatial head's W_f f + b_f at every position, [B, h w S].
    pub fn encode(&self, obs: Tensor<4>, t: Tensor<1>) -> Tensor<2> {
        let f = self.features(obs, t);
        let [b, c, h, w] = f.dims();
        match &self.mix {
            None => self.fc1.forward(f.reshape([b, c * h * w])),
            Some(mix) => {
                let x = f.reshape([b, c, h * w]).swap_dims(1, 2); // [B, h w, F+1]
                let y = mix.forward(x); // [B, h w, S]
                let s = y.dims()[2];
                y.reshape([b, h * w * s])
            }
        }
    }

    /// W_sum [F+1, H1]: the first head layer's weights summed over spatial positions.
    fn w_sum(&self) -> Tensor<2> {
        let w = self.fc1.weight.val(); // [(F+1) h w, H1]
        let [_, h1] = w.dims();
        let hw = self.side * self.side;
        let c = w.dims()[0] / hw;
        w.reshape([c, hw, h1]).sum_dim(1).reshape([c, h1])
    }

    /// Logits for `k` candidate actions per state: `enc` [B, H1], `actions` [B, K, 4] -> [B, K].
    pub fn head(&self, enc: Tensor<2>, actions: Tensor<3>) -> Tensor<2> {
        // flex tensors: one fused pass per row block; untracked (the searches, acting), or
        // the training forward as one custom autodiff op (burn's conv path keeps its ops)
        if self.act_mix.is_none()
            && !self.burn_conv
            && let Some(p) = self.head_tensors()
        {
            let y = if enc.device().is_autodiff() {
                super::head::fused_head_train(&enc, &actions, &p)
            } else {
                super::head::fused_head(&enc, &actions, &p)
            };
            if let Some(y) = y {
                return y;
            }
        }
        self.head_ops(enc, actions)
    }

    /// The additive head's parameters for [`super::head::fused_head`] (`None` if a bias is
    /// absent).
    fn head_tensors(&self) -> Option<super::head::HeadTensors> {
        let v = |t: Tensor<1>| Some(t.unsqueeze_dim::<2>(0)); // [1, n]
        let beta = |ln: &LayerNorm| ln.beta.as_ref().and_then(|b| v(b.val()));
        Some(super::head::HeadTensors {
            params: [
                Some(self.act_fc.weight.val()),
                v(self.act_fc.bias.as_ref()?.val()),
                v(self.act_ln.gamma.val()),
                beta(&self.act_ln),
                Some(self.w_sum()),
                v(self.ln1.gamma.val()),
                beta(&self.ln1),
                Some(self.fc2.weight.val()),
                v(self.fc2.bias.as_ref()?.val()),
                v(self.ln2.gamma.val()),
                beta(&self.ln2),
                Some(self.out.weight.val()),
                v(self.out.bias.as_ref()?.val()),
            ],
            silu: self.silu,
        })
    }

    /// [`QNet::head`] as burn tensor ops (the training forward, other backends, the
    /// spatial head; the reference of the fused path).
    pub fn head_ops(&self, enc: Tensor<2>, actions: Tensor<3>) -> Tensor<2> {
        let [b, k, _] = actions.dims();
        let [_, h1] = enc.dims();
        let z = self.act(
            self.act_ln
                .forward(self.act_fc.forward(actions.reshape([b * k, 4]))),
        ); // [B*K, F+1]
        let e = enc
            .unsqueeze_dim::<3>(1)
            .expand([b, k, h1])
            .reshape([b * k, h1]); // [B*K, H1] (additive) or [B*K, h w S] (spatial)
        let x = match &self.act_mix {
            None => e + z.matmul(self.w_sum()), // [B*K, H1]
            Some(am) => {
                let za = am.forward(z); // [B*K, S]
                let sc = za.dims()[1];
                let hw = h1 / sc;
                let x =
                    e.reshape([b * k, hw, sc]) + za.reshape([b * k, 1, sc]).expand([b * k, hw, sc]);
                self.fc1.forward(self.act(x).reshape([b * k, hw * sc])) // [B*K, H1]
            }
        };
        let x = self.act(self.ln1.forward(x));
        let x = self.act(self.ln2.forward(self.fc2.forward(x)));
        self.out.forward(x).reshape([b, k]) // [B, K]
    }

    /// Logits of one action per state, [B]: obs [B, 4, H, W], t [B], action [B, 4].
    pub fn forward(&self, obs: Tensor<4>, t: Tensor<1>, action: Tensor<2>) -> Tensor<1> {
        let [b, _] = action.dims();
        let enc = self.encode(obs, t);
        self.head(enc, action.reshape([b, 1, 4])).reshape([b])
    }

    /// The unsplit network (broadcast-add, flatten, first layer), for tests. [B].
    /// (The spatial head has no split to check: it is [`QNet::forward`].)
    pub fn forward_full(&self, obs: Tensor<4>, t: Tensor<1>, action: Tensor<2>) -> Tensor<1> {
        if self.mix.is_some() {
            return self.forward(obs, t, action);
        }
        let f = self.features(obs, t);
        let [b, c, h, w] = f.dims();
        let z = self.act(self.act_ln.forward(self.act_fc.forward(action))); // [B, F+1]
        let x = f + z.reshape([b, c, 1, 1]).expand([b, c, h, w]);
        let x = self.act(
            self.ln1
                .forward(self.fc1.forward(x.reshape([b, c * h * w]))),
        );
        let x = self.act(self.ln2.forward(self.fc2.forward(x)));
        self.out.forward(x).reshape([b])
    }

    /// The network's tensors under the names of docs/weights.md, for `export-weights`:
    /// (name, shape, values), conv weights [O, C, 3, 3], linear weights [in, out] (burn's
    /// layout: y = x W + b), BatchNorm's running statistics. The additive head only.
    pub fn named_tensors(&self) -> crate::Result<Vec<NamedTensor>> {
        if self.mix.is_some() {
            return Err(crate::Error::Other(
                "export-weights: the spatial head (qnet.head = \"spatial\") is not exported; the additive head is".into(),
            ));
        }
        fn t<const D: usize>(name: &str, x: Tensor<D>) -> crate::Result<NamedTensor> {
            let shape = x.dims().to_vec();
            let v = x
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .map_err(|e| crate::Error::Other(format!("{name}: {e:?}")))?;
            Ok((name.to_string(), shape, v))
        }
        let mut out = Vec::new();
        for (i, (conv, bn)) in [
            (&self.conv1, &self.bn1),
            (&self.conv2, &self.bn2),
            (&self.conv3, &self.bn3),
        ]
        .into_iter()
        .enumerate()
        {
            let k = i + 1;
            out.push(t(&format!("conv{k}.weight"), conv.weight.val())?);
            let b = conv.bias.as_ref().map_or_else(
                || Tensor::zeros([conv.weight.val().dims()[0]], &conv.weight.val().device()),
                |b| b.val(),
            );
            out.push(t(&format!("conv{k}.bias"), b)?);
            out.push(t(&format!("bn{k}.gamma"), bn.gamma.val())?);
            out.push(t(&format!("bn{k}.beta"), bn.beta.val())?);
            out.push(t(&format!("bn{k}.running_mean"), bn.running_mean.value())?);
            out.push(t(&format!("bn{k}.running_var"), bn.running_var.value())?);
        }
        for (name, l) in [
            ("act_fc", &self.act_fc),
            ("fc1", &self.fc1),
            ("fc2", &self.fc2),
            ("out", &self.out),
        ] {
            out.push(t(&format!("{name}.weight"), l.weight.val())?);
            if let Some(b) = &l.bias {
                out.push(t(&format!("{name}.bias"), b.val())?);
            }
        }
        for (name, ln) in [
            ("act_ln", &self.act_ln),
            ("ln1", &self.ln1),
            ("ln2", &self.ln2),
        ] {
            out.push(t(&format!("{name}.gamma"), ln.gamma.val())?);
            if let Some(b) = &ln.beta {
                out.push(t(&format!("{name}.beta"), b.val())?);
            }
        }
        Ok(out)
    }

    /// What a reader needs besides the tensors: (key, value) for the file's metadata.
    pub fn export_metadata(&self) -> Vec<(String, String)> {
        vec![
            (
                "channels".into(),
                if self.rgbd { "rgbd" } else { "rgb" }.into(),
            ),
            (
                "activation".into(),
                if self.silu { "silu" } else { "relu" }.into(),
            ),
            ("feature_side".into(), self.side.to_string()),
            ("batchnorm_epsilon".into(), format!("{}", self.bn1.epsilon)),
            ("layernorm_epsilon".into(), "1e-5".into()),
        ]
    }
}
