//! Decision Transformer (Chen et al. 2021), the paper's Figure 9 baseline. One
//! algorithm, one file.
//!
//! - A causal transformer (burn's `TransformerEncoder` with an autoregressive mask) over the
//!   interleaved tokens (R_0, s_0, a_0, R_1, s_1, a_1, ...) of a whole episode (at most
//!   `t_max` steps), each token plus a learned timestep embedding.
//! - The state token is a small conv encoder of the observation tensor (RGB or RGB-D), the
//!   return token a linear map of the return-to-go, the action token a linear map of a_t.
//! - The action head reads the output at s_t: a_t = tanh(Linear(h)), trained with MSE on
//!   the data actions of every (unpadded) step.
//! - Rewards are sparse (1 at the last step of a successful grasp), so the return-to-go is
//!   the trajectory's outcome, 1 or 0, at every step. At evaluation the target return is
//!   `target_return` (default 1, "grasp"), and it stays 1 during the episode (no reward
//!   arrives before the end).
//! - Evaluation is batched: all envs step at once, each env's token history (its
//!   observations and actions so far) stays on the device, one forward pass per step.
//!
//! Shapes: observations [B, T, 4, H, W] (the simulator's tensor per step), actions [B, T, 4].

use super::eval::{sim_obs, step_with};
use super::harness::{
    Cadence, Learner, Logged, Ran, Start, TrainOpts, TrainSummary, check_same_config, fit,
};
use super::nets::init_params;
use super::replay::{Trajectory, replay_from_dataset};
use super::run::{EvalPoint, read_state};
use super::transfer::{read, upload};
use crate::config::{ObjectSet, SimConfig};
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::io::{ensure_dir, write_atomic};
use crate::learner::qnet::{Channels, ConvImpl};
use crate::sim::AnySim;
use crate::sim::rollout::ActionSource;
use burn::module::Module;
use burn::nn::attention::generate_autoregressive_mask;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::transformer::{
    TransformerEncoder, TransformerEncoderConfig, TransformerEncoderInput,
};
use burn::nn::{
    Embedding, EmbeddingConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig2d,
};
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::activation::{relu, tanh};
use burn::tensor::{Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// `[dt]` table: the Decision Transformer's hyperparameters (defaults from the reference
/// code's Atari/gym settings, scaled to this task where stated).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DtConfig {
    /// Token width, 8..=1024. Default 128 (DT).
    pub d_model: usize,
    /// Transformer layers, 1..=12. Default 3 (DT).
    pub n_layers: usize,
    /// Attention heads, 1..=16, dividing d_model. Default 1 (DT).
    pub n_heads: usize,
    /// Dropout, [0, 0.5]. Default 0: DT uses 0.1, but dropout draws from the device's RNG,
    /// which a checkpoint does not hold, and `--resume` is exact only without it.
    pub dropout: f64,
    /// Output channels of the state encoder's three 3x3 stride-2 convs, 1..=256.
    /// Default [32, 32, 32] (QT-Opt's encoder widths).
    pub conv_widths: [usize; 3],
    /// Image channels: "rgb" or "rgbd". Default "rgb".
    pub channels: Channels,
    /// The state encoder's conv2d: "fast" (`learner::conv`, the Q-network's: im2col + gemm
    /// forward and backward on flex) or "burn" (burn's `Conv2d` forward and its generic
    /// backward, the reference). The same function; default "fast".
    pub conv: ConvImpl,
    /// AdamW learning rate, (0, 1]. Default 1e-4 (DT).
    pub lr: f64,
    /// AdamW weight decay, [0, 1]. Default 1e-4 (DT).
    pub weight_decay: f32,
    /// Linear learning-rate warm-up over this many iterations, 0..=10^7. Default 1,000 (DT:
    /// 10,000 of 100,000 steps; the paper trains 20,000).
    pub warmup_steps: u64,
    /// Trajectories per minibatch, 1..=4096. Default 64 (DT).
    pub batch_size: usize,
    /// The return-to-go the policy is conditioned on at evaluation, [0, 1]. Default 1.
    pub target_return: f32,
    /// Iterations (one SGD step each), 1..=10^9. Default 20,000 (the paper).
    pub iterations: u64,
    /// Evaluate every this many iterations, 0 (off) or 1..=10^6. Default 200 (the paper).
    pub eval_every: u64,
    /// Episodes per evaluation, 1..=100,000. Default 100.
    pub eval_episodes: u32,
    /// Checkpoint every this many iterations, 1..=10^9. Default 1,000.
    pub checkpoint_every: u64,
    /// Root seed of initialisation and minibatches.
    pub seed: u64,
}

impl Default for DtConfig {
    fn default() -> Self {
        DtConfig {
            d_model: 128,
            n_layers: 3,
            n_heads: 1,
            dropout: 0.0,
            conv_widths: [32, 32, 32],
            channels: Channels::Rgb,
            conv: ConvImpl::Fast,
            lr: 1e-4,
            weight_decay: 1e-4,
            warmup_steps: 1000,
            batch_size: 64,
            target_return: 1.0,
            iterations: 20_000,
            eval_every: 200,
            eval_episodes: 100,
            checkpoint_every: 1000,
            seed: 0,
        }
    }
}

impl DtConfig {
    pub fn validate(&self) -> Result<()> {
        let r = |k: &str, v: u64, lo: u64, hi: u64| {
            Error::check(k, (lo..=hi).contains(&v), v, &format!("{lo}..={hi}"))
        };
        r("dt.d_model", self.d_model as u64, 8, 1024)?;
        r("dt.n_layers", self.n_layers as u64, 1, 12)?;
        r("dt.n_heads", self.n_heads as u64, 1, 16)?;
        Error::check(
            "dt.n_heads",
            self.d_model.is_multiple_of(self.n_heads),
            self.n_heads,
            "a divisor of dt.d_model",
        )?;
        Error::check(
            "dt.dropout",
            (0.0..=0.5).contains(&self.dropout),
            self.dropout,
            "[0, 0.5]",
        )?;
        for (i, &w) in self.conv_widths.iter().enumerate() {
            r(&format!("dt.conv_widths[{i}]"), w as u64, 1, 256)?;
        }
        Error::check("dt.lr", self.lr > 0.0 && self.lr <= 1.0, self.lr, "(0, 1]")?;
        Error::check(
            "dt.weight_decay",
            (0.0..=1.0).contains(&self.weight_decay),
            self.weight_decay,
            "[0, 1]",
        )?;
        r("dt.warmup_steps", self.warmup_steps, 0, 10_000_000)?;
        r("dt.batch_size", self.batch_size as u64, 1, 4096)?;
        Error::check(
            "dt.target_return",
            (0.0..=1.0).contains(&self.target_return),
            self.target_return,
            "[0, 1]",
        )?;
        r("dt.iterations", self.iterations, 1, 1_000_000_000)?;
        if self.eval_every != 0 {
            r("dt.eval_every", self.eval_every, 1, 1_000_000)?;
        }
        r("dt.eval_episodes", self.eval_episodes as u64, 1, 100_000)?;
        r(
            "dt.checkpoint_every",
            self.checkpoint_every,
            1,
            1_000_000_000,
        )
    }

    /// The learning rate at iteration `it` (linear warm-up, then constant).
    pub fn lr_at(&self, it: u64) -> f64 {
        if self.warmup_steps == 0 {
            return self.lr;
        }
        self.lr * ((it + 1) as f64 / self.warmup_steps as f64).min(1.0)
    }
}

/// The network: state encoder, token embeddings, causal transformer, action head.
#[derive(Module, Debug)]
pub struct DtNet {
    convs: Vec<Conv2d>,
    state_fc: Linear,
    ret_fc: Linear,
    act_fc: Linear,
    time: Embedding,
    ln: LayerNorm,
    transformer: TransformerEncoder,
    head: Linear,
    /// burn's `Conv2d` forward instead of [`super::conv::conv2d_relu`] (`dt.conv = "burn"`).
    burn_conv: bool,
}

impl DtConfig {
    /// The network for images of side `res` and episodes of at most `t_max` steps.
    pub fn init(&self, res: usize, t_max: usize, dev: &Device) -> DtNet {
        let c_in = match self.channels {
            Channels::Rgb => 3,
            Channels::Rgbd => 4,
        };
        let w = self.conv_widths;
        let conv = |i: usize, o: usize| {
            Conv2dConfig::new([i, o], [3, 3])
                .with_stride([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(dev)
        };
        let side = super::qnet::QNetConfig::feature_side(res);
        let d = self.d_model;
        DtNet {
            convs: vec![conv(c_in, w[0]), conv(w[0], w[1]), conv(w[1], w[2])],
            state_fc: LinearConfig::new(w[2] * side * side, d).init(dev),
            ret_fc: LinearConfig::new(1, d).init(dev),
            act_fc: LinearConfig::new(4, d).init(dev),
            time: EmbeddingConfig::new(t_max, d).init(dev),
            ln: LayerNormConfig::new(d).init(dev),
            transformer: TransformerEncoderConfig::new(d, 4 * d, self.n_heads, self.n_layers)
                .with_dropout(self.dropout)
                .with_norm_first(true)
                .init(dev),
            head: LinearConfig::new(d, 4).init(dev),
            burn_conv: self.conv == ConvImpl::Burn,
        }
    }
}

impl DtNet {
    /// Image channels the first conv reads.
    fn in_channels(&self) -> usize {
        self.convs[0].weight.val().dims()[1]
    }

    /// State tokens: obs [B, T, 4, H, W] -> [B, T, d].
    fn states(&self, obs: Tensor<5>) -> Tensor<3> {
        let [b, t, c, h, w] = obs.dims();
        let mut x = obs.reshape([b * t, c, h, w]);
        let ci = self.in_channels();
        if ci < c {
            x = x.narrow(1, 0, ci);
        }
        for conv in &self.convs {
            x = match (&conv.bias, self.burn_conv) {
                (Some(b), false) => super::conv::conv2d_relu(x, conv.weight.val(), b.val(), 2, 1),
                _ => relu(conv.forward(x)),
            };
        }
        let [n, f, s1, s2] = x.dims();
        let x = self.state_fc.forward(x.reshape([n, f * s1 * s2])); // [B T, d]
        let d = x.dims()[1];
        x.reshape([b, t, d])
    }

    /// Predicted actions [B, T, 4] in (-1, 1) at every step, from the returns-to-go rtg
    /// [B, T], observations [B, T, 4, H, W] and actions [B, T, 4] (a_t is seen only by the
    /// outputs of later steps: the mask is causal over the interleaved tokens).
    pub fn forward(&self, rtg: Tensor<2>, obs: Tensor<5>, actions: Tensor<3>) -> Tensor<3> {
        let [b, t] = rtg.dims();
        let dev = rtg.device();
        let steps = Tensor::<1, Int>::arange(0..t as i64, &dev)
            .reshape([1, t])
            .expand([b, t]);
        let te = self.time.forward(steps); // [B, T, d]
        let d = te.dims()[2];
        let r = self.ret_fc.forward(rtg.reshape([b, t, 1])) + te.clone(); // [B, T, d]
        let s = self.states(obs) + te.clone();
        let a = self.act_fc.forward(actions) + te;
        // interleave (R_t, s_t, a_t): [B, T, 3, d] -> [B, 3 T, d]
        let x = Tensor::stack::<4>(vec![r, s, a], 2).reshape([b, 3 * t, d]);
        let x = self.ln.forward(x);
        let mask = generate_autoregressive_mask(b, 3 * t, &dev);
        let h = self
            .transformer
            .forward(TransformerEncoderInput::new(x).mask_attn(mask)); // [B, 3 T, d]
        let hs = h.reshape([b, t, 3, d]).narrow(2, 1, 1).reshape([b, t, d]); // at s_t
        tanh(self.head.forward(hs))
    }
}

// ------------------------------------------------------------ minibatches

/// One minibatch of whole trajectories, padded to the longest one's steps, on the device.
pub struct DtBatch {
    pub rtg: Tensor<2>,
    pub obs: Tensor<5>,
    pub actions: Tensor<3>,
    /// 1 on real steps, 0 on padding [B, T].
    pub mask: Tensor<2>,
}

/// `b` trajectories of `trajs` drawn uniformly from the stream of (seed, iteration),
/// cut to `t_max` steps and padded with zeros to the longest of them. (Padding to the
/// batch's longest rather than to `t_max` gives the same loss and gradients, since the mask
/// is causal and padded steps are masked out of the loss, at a fraction of the cost: random
/// data's episodes average 5.5 of 15 steps.)
pub fn dt_batch(
    trajs: &[Trajectory],
    res: usize,
    t_max: usize,
    b: usize,
    seed: u64,
    it: u64,
    dev: &Device,
) -> DtBatch {
    let hw = res * res;
    let key = crate::rng::stream_key(seed ^ it.rotate_left(19), 13, 0x4d7);
    let picks: Vec<usize> = (0..b as u32)
        .map(|i| crate::rng::draw_u32(key, i) as usize % trajs.len())
        .collect();
    batch_of(trajs, &picks, res, t_max, dev, hw)
}

fn batch_of(
    trajs: &[Trajectory],
    picks: &[usize],
    res: usize,
    t_max: usize,
    dev: &Device,
    hw: usize,
) -> DtBatch {
    let b = picks.len();
    let t_max = picks
        .iter()
        .map(|&k| trajs[k].len().min(t_max))
        .max()
        .unwrap_or(1)
        .max(1);
    let mut obs = vec![0f32; b * t_max * 4 * hw];
    let mut act = vec![0f32; b * t_max * 4];
    let mut rtg = vec![0f32; b * t_max];
    let mut mask = vec![0f32; b * t_max];
    for (i, &k) in picks.iter().enumerate() {
        let tr = &trajs[k];
        let g = tr.rewards.iter().sum::<f32>(); // the sparse outcome
        for t in 0..tr.len().min(t_max) {
            let o = &mut obs[(i * t_max + t) * 4 * hw..(i * t_max + t + 1) * 4 * hw];
            for (d, &v) in o[..3 * hw]
                .iter_mut()
                .zip(&tr.rgb[t * 3 * hw..(t + 1) * 3 * hw])
            {
                *d = v as f32 / 255.0;
            }
            for (d, &v) in o[3 * hw..].iter_mut().zip(&tr.depth[t * hw..(t + 1) * hw]) {
                *d = v as f32 / 65535.0;
            }
            act[(i * t_max + t) * 4..(i * t_max + t + 1) * 4].copy_from_slice(&tr.actions[t]);
            rtg[i * t_max + t] = g;
            mask[i * t_max + t] = 1.0;
        }
    }
    DtBatch {
        rtg: upload::<2>(TensorData::new(rtg, [b, t_max]), dev),
        obs: upload::<5>(TensorData::new(obs, [b, t_max, 4, res, res]), dev),
        actions: upload::<3>(TensorData::new(act, [b, t_max, 4]), dev),
        mask: upload::<2>(TensorData::new(mask, [b, t_max]), dev),
    }
}

// ------------------------------------------------------------ the learner

pub struct Dt {
    pub cfg: DtConfig,
    pub resolution: usize,
    pub t_max: usize,
    /// On `dev.autodiff()`.
    pub net: DtNet,
    pub optim: ModuleOptimizer,
    pub dev: Device,
    pub iteration: u64,
}

impl Dt {
    pub fn new(cfg: DtConfig, resolution: usize, t_max: usize, dev: &Device) -> Result<Self> {
        cfg.validate()?;
        crate::retain_freed_memory();
        // drawn on the host and loaded onto the device: the same seed, the same network
        let _init = super::INIT_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        let host = Device::flex();
        host.seed(cfg.seed);
        let init = cfg.init(resolution, t_max, &host);
        init_params(&init);
        let ad = dev.clone().autodiff();
        let net = cfg
            .init(resolution, t_max, &ad)
            .load_record(init.into_record());
        let optim = AdamWConfig::new()
            .with_weight_decay(cfg.weight_decay)
            .init();
        Ok(Dt {
            cfg,
            resolution,
            t_max,
            net,
            optim,
            dev: dev.clone(),
            iteration: 0,
        })
    }

    /// One SGD step: MSE between predicted and data actions on the real steps. Returns the loss.
    pub fn step(&mut self, b: &DtBatch) -> f32 {
        let pred = self
            .net
            .forward(b.rtg.clone(), b.obs.clone(), b.actions.clone()); // [B, T, 4]
        let [bs, t, _] = pred.dims();
        let d = pred - b.actions.clone();
        let m = b.mask.clone().reshape([bs, t, 1]).expand([bs, t, 4]);
        let loss = (d.clone() * d * m.clone()).sum() / m.sum().clamp_min(1.0); // [1]
        let grads = GradientsParams::from_grads(loss.backward(), &self.net);
        let net = self.net.clone();
        self.net = self.optim.step(self.cfg.lr_at(self.iteration), net, grads);
        self.iteration += 1;
        read(loss.detach().without_autodiff())
            .try_into_vec::<f32>()
            .ok()
            .and_then(|v| v.first().copied())
            .unwrap_or(f32::NAN)
    }

    pub fn save(&self, dir: &Path, state: &DtState) -> Result<()> {
        use super::run::{save_net, save_optim};
        ensure_dir(dir)?;
        save_net(dir, "dt", "decision transformer", self.net.valid())?;
        save_optim(dir, "adamw", "AdamW state", self.optim.to_record())?;
        write_atomic(
            &dir.join("state.json"),
            serde_json::to_string_pretty(state)
                .expect("json")
                .as_bytes(),
        )
    }

    pub fn load_nets(&mut self, dir: &Path) -> Result<()> {
        use super::run::{load_net, load_optim};
        self.net = load_net(dir, "dt", "decision transformer", self.net.clone())?;
        let r = load_optim(dir, "adamw", "AdamW state")?;
        self.optim = std::mem::replace(&mut self.optim, AdamWConfig::new().init()).load_record(r);
        Ok(())
    }
}

/// A DT checkpoint's `state.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DtState {
    /// The learner that wrote this checkpoint (read as dt where a checkpoint written
    /// before the key lacks it).
    #[serde(default = "dt_algorithm")]
    pub algorithm: super::Algorithm,
    pub iteration: u64,
    pub resolution: usize,
    pub t_max: usize,
    pub sim: SimConfig,
    pub dataset: PathBuf,
    pub config: DtConfig,
}

// ------------------------------------------------------------ batched evaluation

/// The DT policy for a rollout: every env's history (observations, actions) is kept as
/// device tensors, and one forward pass per step serves all envs.
pub struct DtPolicy<'a> {
    pub net: &'a DtNet,
    pub dev: &'a Device,
    pub target_return: f32,
    /// Per step so far: (observations [N, 4, H, W], actions [N, 4]).
    history: RefCell<Vec<(Tensor<4>, Tensor<2>)>>,
}

impl<'a> DtPolicy<'a> {
    pub fn new(net: &'a DtNet, dev: &'a Device, target_return: f32) -> Self {
        DtPolicy {
            net,
            dev,
            target_return,
            history: RefCell::new(Vec::new()),
        }
    }
}

impl ActionSource for DtPolicy<'_> {
    fn policy_name(&self) -> String {
        "dt".into()
    }

    fn step(&self, sim: &mut AnySim, t: u32, keep: bool) -> Result<Option<Vec<[f32; 4]>>> {
        let n = sim.num_envs() as usize;
        let obs = sim_obs(sim, self.dev)?; // [N, 4, H, W]
        let mut hist = self.history.borrow_mut();
        if t == 0 {
            hist.clear();
        }
        // the current step's action token is a placeholder: the output at s_t does not see it
        let zero = Tensor::<2>::zeros([n, 4], self.dev);
        let obs_seq: Vec<Tensor<4>> = hist
            .iter()
            .map(|h| h.0.clone())
            .chain(std::iter::once(obs.clone()))
            .collect();
        let act_seq: Vec<Tensor<2>> = hist
            .iter()
            .map(|h| h.1.clone())
            .chain(std::iter::once(zero))
            .collect();
        let len = obs_seq.len();
        let o = Tensor::stack::<5>(obs_seq, 1); // [N, t + 1, 4, H, W]
        let a = Tensor::stack::<3>(act_seq, 1); // [N, t + 1, 4]
        let r = Tensor::<2>::full([n, len], self.target_return, self.dev);
        let pred = self.net.forward(r, o, a); // [N, t + 1, 4]
        let a_t = pred.narrow(1, len - 1, 1).reshape([n, 4]);
        hist.push((obs, a_t.clone()));
        step_with(sim, a_t, self.dev, keep)
    }
}

// ------------------------------------------------------------ dt train

/// A DT run's resolved `config.toml`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DtFile {
    pub sim: SimConfig,
    pub dt: DtConfig,
}

const LOG_HEADER: &str = "iteration,loss,lr,ms";

/// The Decision Transformer on an offline dataset, as the harness drives it: one SGD step
/// per iteration on whole trajectories, evaluated with the target return.
pub struct DtRun {
    pub dt: Dt,
    trajs: Vec<Trajectory>,
    sim: SimConfig,
    dataset: PathBuf,
    ctx: Option<Arc<GpuContext>>,
}

impl DtRun {
    /// A fresh learner, or the run's checkpoint when resuming (trained with `cfg`, up to its
    /// iteration count).
    pub fn start(cfg: DtConfig, s: Start) -> Result<Self> {
        let data = s.data("DT")?;
        let sim = data.sim.clone();
        let (res, t_max) = (sim.resolution as usize, sim.t_max as usize);
        let mut dt = Dt::new(cfg.clone(), res, t_max, &s.dev)?;
        if s.resuming {
            let st: DtState = read_state(&s.checkpoint)?;
            let mut same = st.config.clone();
            same.iterations = cfg.iterations;
            check_same_config(&s.checkpoint, "the DT config", &same, &cfg)?;
            check_same_config(
                &s.checkpoint,
                "the image side and episode length",
                &(st.resolution, st.t_max),
                &(res, t_max),
            )?;
            dt.load_nets(&s.checkpoint)?;
            dt.iteration = st.iteration;
        }
        let trajs: Vec<Trajectory> = replay_from_dataset(&data)?.trajs.into_iter().collect();
        Ok(DtRun {
            dt,
            trajs,
            sim,
            dataset: s.dataset.map(Path::to_path_buf).unwrap_or_default(),
            ctx: s.ctx,
        })
    }
}

impl Learner for DtRun {
    fn algorithm(&self) -> super::Algorithm {
        super::Algorithm::Dt
    }
    fn command(&self) -> &'static str {
        "dt train"
    }
    fn title(&self) -> String {
        "Decision Transformer".into()
    }
    fn config_toml(&self) -> String {
        toml::to_string_pretty(&DtFile {
            sim: self.sim.clone(),
            dt: self.dt.cfg.clone(),
        })
        .expect("toml")
    }
    fn cadence(&self) -> Cadence {
        let c = &self.dt.cfg;
        Cadence {
            iterations: c.iterations,
            eval_every: c.eval_every,
            eval_episodes: c.eval_episodes,
            test_objects: true,
            test_every: 0,
            checkpoint_every: c.checkpoint_every,
            keep_checkpoints: false,
        }
    }
    fn iteration(&self) -> u64 {
        self.dt.iteration
    }
    fn log_header(&self) -> &'static str {
        LOG_HEADER
    }
    fn train_iteration(&mut self) -> Result<Logged> {
        let t0 = std::time::Instant::now();
        let (c, it) = (&self.dt.cfg, self.dt.iteration);
        let (res, t_max) = (self.dt.resolution, self.dt.t_max);
        let b = dt_batch(
            &self.trajs,
            res,
            t_max,
            c.batch_size,
            c.seed,
            it,
            &self.dt.dev,
        );
        let lr = c.lr_at(it);
        let loss = self.dt.step(&b);
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let it = self.dt.iteration;
        Ok(Logged {
            row: Some(format!("{it},{loss},{lr},{ms:.3}")),
            loss,
            message: Some(format!("loss {loss:.4}")),
        })
    }
    fn evaluate(&self, objects: ObjectSet) -> Result<EvalPoint> {
        let c = &self.dt.cfg;
        let net = self.dt.net.valid();
        let policy = DtPolicy::new(&net, &self.dt.dev, c.target_return);
        let it = self.dt.iteration;
        super::run::eval_source(
            &policy,
            &self.sim,
            objects,
            c.eval_episodes,
            c.seed,
            it,
            &self.ctx,
            None,
        )
    }
    fn save(&self, dir: &Path) -> Result<()> {
        let st = DtState {
            algorithm: super::Algorithm::Dt,
            iteration: self.dt.iteration,
            resolution: self.dt.resolution,
            t_max: self.dt.t_max,
            sim: self.sim.clone(),
            dataset: self.dataset.clone(),
            config: self.dt.cfg.clone(),
        };
        self.dt.save(dir, &st)
    }
    fn details(&self, _: Ran) -> (serde_json::Map<String, serde_json::Value>, String) {
        let t = self.dt.cfg.target_return;
        let mut m = serde_json::Map::new();
        m.insert("target_return".into(), t.into());
        (m, format!("target return {t}"))
    }
}

/// `grasplab dt train`: offline, one SGD step per iteration on whole trajectories of the
/// dataset, evaluated every `eval_every` iterations like `train`, with checkpoints and
/// exact `--resume`.
pub fn train_dt(
    cfg: DtConfig,
    opts: &TrainOpts,
    ctx: Option<Arc<GpuContext>>,
) -> Result<TrainSummary> {
    cfg.validate()?;
    fit(opts, ctx, |s| DtRun::start(cfg, s))
}

fn dt_algorithm() -> super::Algorithm {
    super::Algorithm::Dt
}
