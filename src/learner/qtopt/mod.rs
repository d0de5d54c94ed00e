//! Offline QT-Opt with CEM or PSO action maximisation and a CQL(H) regulariser
//! (Zhang et al. 2025, section 5; Kalashnikov et al. 2018; Kumar et al. 2020).
//! One algorithm, one file: its hyperparameters are the documented [`TrainConfig`] below.
//!
//! Per SGD step, for a minibatch (s, a, r, s', done, t) of B transitions:
//! 1. target: y = r + gamma (1 - done) Q_target(s', a*), a* = argmax_a' Q_target(s', a')
//!    found by the maximiser on the target network (eval mode; all B x K candidates of an
//!    iteration scored in one head forward);
//! 2. Bellman loss on Q = sigmoid(logit): cross-entropy (QT-Opt) or MSE;
//! 3. CQL(H): alpha * (T logsumexp_j(l(s, a_j) / T) - T log N - l(s, a_data)), over N =
//!    `cql_uniform` uniform actions plus the `cql_candidates` best candidates of a maximiser
//!    run at s on the online network (eval mode). It is computed on LOGITS: Q in [0, 1]
//!    through a sigmoid makes a logsumexp over sampled Q values almost their mean, so the
//!    penalty would barely push down out-of-distribution actions. Subtracting T log N makes
//!    the gap read as "soft maximum of sampled minus data logit" (it does not change the
//!    gradient). alpha = 0 is plain QT-Opt. `cql_form` picks bounded variants; "hinge"
//!    clips the gap plus a margin at 0 per state, so the term has a fixed point.
//! 4. Adam step on the online network; Polyak update of the target with tau, BatchNorm
//!    running statistics included.
//!
//! Randomness: minibatch indices and every search's numbers come from counter-based
//! streams keyed by (seed, iteration), so `--resume` continues exactly.

mod config;
mod train;

pub use super::augment::{mirror_action, mirror_batch, mirror_codes, mirror_pixel, shift_batch};
use super::maximizer::Maximizer;
pub use super::nets::init_params;
use super::nets::{polyak, read_scalars};
use super::qnet::QNet;
use super::transfer::upload;
use crate::config::ActionFrame;
use crate::dataset::{BatchTensors, DatasetReader};
use crate::error::{Error, Result};
use burn::module::Module;
use burn::optim::{AdamConfig, AdamWConfig, GradientsParams, ModuleOptimizer, OptimizerRecord};
use burn::tensor::activation::{sigmoid, softplus};
use burn::tensor::{Device, Tensor, TensorData};
pub use config::*;
use serde::{Deserialize, Serialize};
use std::path::Path;
pub use train::{
    Prefetcher, QtOptRun, eval_checkpoint, eval_point, load_acting, load_checkpoint, minibatch,
    train,
};
// ------------------------------------------------------------ soft target update

/// Polyak-average `online` into `target` (same architecture), running statistics included.
pub fn soft_update(target: QNet, online: &QNet, tau: f32) -> QNet {
    polyak(target, online, tau)
}

/// All float tensors of a module, flattened, in visit order (for tests and checks).
pub fn float_tensors(m: &QNet) -> Vec<Vec<f32>> {
    super::nets::float_tensors(m)
}

// ------------------------------------------------------------ the learner

/// What one SGD step reports (logged per iteration).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct StepStats {
    pub iteration: u64,
    pub loss: f32,
    pub bellman_loss: f32,
    pub cql_loss: f32,
    /// Mean |Q(s, a_data) - y|.
    pub td_error: f32,
    /// Mean Q(s, a_data).
    pub q_data: f32,
    /// Mean Q over the CQL sample actions.
    pub q_sampled: f32,
    /// The CQL term of `train.cql_form` before alpha, batch mean (for "logits": soft-max
    /// sampled logit - data logit, the CQL gap; for "hinge": that raw logits gap, whose
    /// clipped term is in `cql_loss`).
    pub cql_gap: f32,
    /// Mean Bellman target y.
    pub target: f32,
    pub lr: f64,
    pub step_ms: f64,
    /// The CQL weight alpha used in this step (fixed, or adapted with `cql_target_gap`).
    #[serde(default)]
    pub cql_alpha: f32,
}

/// Milliseconds per phase of one SGD step ([`QtOpt::step_profiled`]).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct StepPhases {
    /// Target encoder at s' and the maximiser on the target network; on flex, where the two
    /// searches run side by side, both searches.
    pub target_search_ms: f64,
    /// Online eval-mode encoder at s and the maximiser for the CQL candidates, when it runs
    /// after the target search (GPU devices, or `cql_search_features = "train"`).
    pub cql_search_ms: f64,
    /// Training-mode forward of the online network (data + CQL actions) and the losses.
    pub forward_ms: f64,
    /// Backward pass.
    pub backward_ms: f64,
    /// Adam step (with gradient clipping).
    pub optimizer_ms: f64,
    /// Polyak update of the target network.
    pub target_update_ms: f64,
    /// The one host read of the logged scalars.
    pub read_stats_ms: f64,
}

impl StepPhases {
    pub fn total_ms(&self) -> f64 {
        self.target_search_ms
            + self.cql_search_ms
            + self.forward_ms
            + self.backward_ms
            + self.optimizer_ms
            + self.target_update_ms
            + self.read_stats_ms
    }

    /// Element-wise sum (for averaging over steps).
    pub fn add(&mut self, o: &StepPhases) {
        self.target_search_ms += o.target_search_ms;
        self.cql_search_ms += o.cql_search_ms;
        self.forward_ms += o.forward_ms;
        self.backward_ms += o.backward_ms;
        self.optimizer_ms += o.optimizer_ms;
        self.target_update_ms += o.target_update_ms;
        self.read_stats_ms += o.read_stats_ms;
    }

    pub fn scaled(&self, k: f64) -> StepPhases {
        StepPhases {
            target_search_ms: self.target_search_ms * k,
            cql_search_ms: self.cql_search_ms * k,
            forward_ms: self.forward_ms * k,
            backward_ms: self.backward_ms * k,
            optimizer_ms: self.optimizer_ms * k,
            target_update_ms: self.target_update_ms * k,
            read_stats_ms: self.read_stats_ms * k,
        }
    }
}

/// Syncs the device and charges the time since the last mark to one phase.
struct PhaseClock {
    dev: Device,
    last: std::time::Instant,
    phases: StepPhases,
}

impl PhaseClock {
    fn new(dev: &Device) -> Self {
        let _ = dev.sync();
        PhaseClock {
            dev: dev.clone(),
            last: std::time::Instant::now(),
            phases: StepPhases::default(),
        }
    }

    fn mark(&mut self, field: fn(&mut StepPhases) -> &mut f64) {
        let _ = self.dev.sync();
        let now = std::time::Instant::now();
        *field(&mut self.phases) += (now - self.last).as_secs_f64() * 1e3;
        self.last = now;
    }
}

pub struct QtOpt {
    pub file: TrainFile,
    /// The training searches' maximiser (Bellman target, CQL candidates).
    pub maxi: Maximizer,
    /// The greedy policy's maximiser (`[act]`).
    pub act_maxi: Maximizer,
    pub online: QNet,
    pub target: QNet,
    /// The lagged second target network of clipped double Q (`train.double_q_lag` > 0).
    pub target2: Option<QNet>,
    pub optim: ModuleOptimizer,
    /// Plain (no autodiff) device: inputs, target network, searches.
    pub dev: Device,
    pub iteration: u64,
    pub t_max: f32,
    pub resolution: usize,
    /// ln alpha of the CQL term: fixed at ln `cql_alpha`, or adapted (`cql_target_gap`).
    pub log_alpha: f32,
    /// Frame of the actions the network was trained on (`sim.action_frame` of the data);
    /// saved in the checkpoint and checked by every loader that acts in a simulator.
    pub action_frame: ActionFrame,
}

/// A checkpoint's `state.json`. Keys added later are optional, so older checkpoints load
/// (they are read as world-frame, with no resolution or t_max check).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointState {
    /// The learner that wrote this checkpoint (read as qtopt where a checkpoint written
    /// before the key lacks it).
    #[serde(default = "qtopt_algorithm")]
    pub algorithm: super::Algorithm,
    pub iteration: u64,
    /// ln alpha of the CQL term at this iteration.
    pub log_alpha: Option<f32>,
    pub action_frame: Option<ActionFrame>,
    /// Image side the networks were built for.
    pub resolution: Option<usize>,
    /// Episode length the timestep input is normalised by.
    pub t_max: Option<u32>,
    pub config: TrainFile,
}

/// The CQL(H) gap on logits: mean over the batch of
/// T logsumexp_j(sampled[b, j] / T) - T ln N - data[b]. `sampled` [B, N], `data` [B] -> [1].
pub fn cql_gap(sampled: Tensor<2>, data: Tensor<1>, temperature: f32) -> Tensor<1> {
    cql_gap_per_state(sampled, data, temperature).mean()
}

/// [`cql_gap`] before the mean over the batch: [B, N], [B] -> [B].
pub fn cql_gap_per_state(sampled: Tensor<2>, data: Tensor<1>, temperature: f32) -> Tensor<1> {
    let [b, n] = sampled.dims();
    let ls = sampled.div_scalar(temperature); // [B, N]
    let m = ls.clone().max_dim(1).detach(); // [B, 1], for a stable logsumexp
    let lse = (ls - m.clone().expand([b, n])).exp().sum_dim(1).log() + m; // [B, 1]
    let soft = lse
        .reshape([b])
        .mul_scalar(temperature)
        .sub_scalar(temperature * (n as f32).ln()); // [B]
    soft - data
}

/// The CQL(H) term of `train.cql_form` (before the factor alpha), mean over the batch.
/// `sampled` [B, N] and `data` [B] are logits.
/// - `Logits`: [`cql_gap`] on the logits (unbounded: its gradient on the data logit is the
///   constant -1/B, so with the BCE loss it has no fixed point for alpha >= 1).
/// - `WithData`: the data action joins the logsumexp set, T lse({l_data} u {l_j} / T) -
///   T ln(N + 1) - l_data. Its gradient on the data logit, -(1 - softmax weight of the data
///   action) / B, vanishes once the data logit dominates: bounded.
/// - `Probability`: [`cql_gap`] on Q = sigmoid(logit) instead of the logits; each term's
///   gradient carries a factor Q (1 - Q): bounded.
/// - `Hinge`: relu([`cql_gap`] + `margin`) per state, on the logits. Where the data logit
///   leads the sampled soft maximum by more than the margin, the state adds nothing and no
///   gradient, so the term has a fixed point at any alpha (the "logits" form pushes the
///   sampled logits down for ever: -61 nats by 15,000 iterations, docs/explorations.md).
///
/// `margin` is used by `Hinge` only.
pub fn cql_penalty(
    form: CqlForm,
    sampled: Tensor<2>,
    data: Tensor<1>,
    t: f32,
    margin: f32,
) -> Tensor<1> {
    cql_penalty_per_state(form, sampled, data, t, margin).mean()
}

/// [`cql_penalty`] before the mean over the batch: [B].
pub fn cql_penalty_per_state(
    form: CqlForm,
    sampled: Tensor<2>,
    data: Tensor<1>,
    t: f32,
    margin: f32,
) -> Tensor<1> {
    match form {
        CqlForm::Hinge => {
            burn::tensor::activation::relu(cql_gap_per_state(sampled, data, t).add_scalar(margin))
        }
        CqlForm::Logits => cql_gap_per_state(sampled, data, t),
        CqlForm::WithData => {
            let [b, _] = sampled.dims();
            let all = Tensor::cat(vec![data.clone().reshape([b, 1]), sampled], 1); // [B, N + 1]
            cql_gap_per_state(all, data, t)
        }
        CqlForm::Probability => cql_gap_per_state(sigmoid(sampled), sigmoid(data), t),
    }
}

/// The online network's optimizer: Adam (epsilon 1e-5), or AdamW when
/// `train.weight_decay` > 0 (checkpoints keep the kind they were made with, since the config
/// that picks it is saved with them); gradient-norm clipping at `train.grad_clip` when > 0.
fn adam_optimizer(t: &TrainConfig) -> ModuleOptimizer {
    let clip = (t.grad_clip > 0.0).then_some(burn::grad_clipping::GradientClippingConfig::Norm(
        t.grad_clip,
    ));
    if t.weight_decay > 0.0 {
        AdamWConfig::new()
            .with_epsilon(1e-5)
            .with_weight_decay(t.weight_decay)
            .with_grad_clipping(clip)
            .init()
    } else {
        AdamConfig::new()
            .with_epsilon(1e-5)
            .with_grad_clipping(clip)
            .init()
    }
}

/// Uniform actions in [-1, 1]^4 from the counter-based stream of (seed, iteration, tag).
fn uniform_actions(seed: u64, it: u64, tag: u32, b: usize, k: usize, dev: &Device) -> Tensor<3> {
    let key = crate::rng::stream_key(seed ^ it.rotate_left(17), tag, 0xc91);
    let v: Vec<f32> = (0..(b * k * 4) as u32)
        .map(|i| crate::rng::draw_range(key, i, -1.0, 1.0))
        .collect();
    upload::<3>(TensorData::new(v, [b, k, 4]), dev)
}

/// The logged scalars of one step's losses (each [1]; `loss` carries the graph).
struct Losses {
    loss: Tensor<1>,
    bellman: Tensor<1>,
    cql: Tensor<1>,
    td: Tensor<1>,
    q_data: Tensor<1>,
    q_sampled: Tensor<1>,
    gap: Tensor<1>,
    y: Tensor<1>,
}

impl Losses {
    /// One host read for all the logged scalars (plain tensors only in a transaction), in
    /// field order.
    fn read(self) -> Vec<f32> {
        read_scalars(vec![
            self.loss,
            self.bellman,
            self.cql,
            self.td,
            self.q_data,
            self.q_sampled,
            self.gap,
            self.y,
        ])
    }
}

impl QtOpt {
    /// A fresh learner on `dev` (plain device; the online net trains on `dev.autodiff()`).
    pub fn new(file: TrainFile, resolution: usize, t_max: u32, dev: &Device) -> Result<Self> {
        file.validate()?;
        Error::check(
            "train.shift_pad",
            2 * file.train.shift_pad < resolution,
            file.train.shift_pad,
            &format!(
                "0..={} for {resolution} x {resolution} images (below half the side)",
                (resolution.max(1) - 1) / 2
            ),
        )?;
        crate::retain_freed_memory();
        let _init = super::INIT_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        dev.seed(file.train.seed);
        let ad = dev.clone().autodiff();
        let online = file.qnet.init(resolution, &ad);
        init_params(&online);
        let target = online.valid(); // same ids, own storage (running stats not shared)
        let optim = adam_optimizer(&file.train);
        let log_alpha = file.train.cql_alpha.max(1e-30).ln();
        let double_q = file.train.double_q_lag > 0;
        Ok(QtOpt {
            maxi: file.maximizer(),
            act_maxi: file.acting_maximizer()?,
            file,
            online,
            target2: double_q.then(|| target.clone()),
            target,
            optim,
            dev: dev.clone(),
            iteration: 0,
            log_alpha,
            action_frame: ActionFrame::World,
            t_max: t_max as f32,
            resolution,
        })
    }

    /// The CQL weight of the next step: `cql_alpha`, or exp(log alpha) in the Lagrange form.
    pub fn alpha(&self) -> f32 {
        match self.file.train.cql_target_gap {
            None => self.file.train.cql_alpha,
            Some(_) => self.log_alpha.exp(),
        }
    }

    /// Set the acting search's budget (`[act]`), checked; e.g. `eval --search-population`.
    pub fn set_act(&mut self, act: ActConfig) -> Result<()> {
        let mut f = self.file.clone();
        f.act = act;
        check_mirror_frame(&f, self.action_frame)?;
        self.act_maxi = f.acting_maximizer()?;
        self.file = f;
        Ok(())
    }

    /// One SGD step on a minibatch already on the device.
    pub fn step(&mut self, b: &BatchTensors) -> StepStats {
        self.step_inner(b, None)
    }

    /// [`QtOpt::step`] with a device sync and a clock reading after each phase, for
    /// `bench train`. The same code path: the syncs only wait, they change no result.
    pub fn step_profiled(&mut self, b: &BatchTensors) -> (StepStats, StepPhases) {
        let mut p = PhaseClock::new(&self.dev);
        let s = self.step_inner(b, Some(&mut p));
        (s, p.phases)
    }

    fn step_inner(&mut self, b: &BatchTensors, mut prof: Option<&mut PhaseClock>) -> StepStats {
        let mut mark = |f: fn(&mut StepPhases) -> &mut f64| {
            if let Some(p) = prof.as_deref_mut() {
                p.mark(f);
            }
        };
        let t0 = std::time::Instant::now();
        let cfg = self.file.train.clone();
        let b = &self.augment(b);
        let [bs, _] = b.action.dims();
        let ids: Vec<u32> = (0..bs as u32).collect();
        let t_now = b.timestep.clone().div_scalar(self.t_max); // [B]
        let eval_net = self.online.valid();
        let wants_cql_search = cfg.cql_alpha > 0.0 && cfg.cql_candidates > 0;
        // On flex the two searches are independent host work with serial stretches (burn's
        // small ops run on one thread): run them side by side. Same results either way.
        let side_by_side = wants_cql_search
            && cfg.cql_search_features == SearchFeatures::Eval
            && matches!(
                self.dev.as_dispatch(),
                burn::backend::DispatchDevice::Flex(_)
            );
        let (y, cql_cands) = if side_by_side {
            let (y, c) = rayon::join(
                || self.target(b, &ids),
                || {
                    self.cql_search(
                        &eval_net,
                        eval_net.encode(b.obs.clone(), t_now.clone()),
                        &ids,
                    )
                },
            );
            (y, Some(c))
        } else {
            (self.target(b, &ids), None)
        };
        mark(|p| &mut p.target_search_ms);
        let (actions, enc_train) = self.sample_actions(b, &t_now, &eval_net, cql_cands, &ids);
        mark(|p| &mut p.cql_search_ms);
        let l = self.losses(b, t_now, actions, enc_train, y);
        mark(|p| &mut p.forward_ms);

        // 4. Adam step, then the soft target update.
        let grads = GradientsParams::from_grads(l.loss.clone().backward(), &self.online);
        mark(|p| &mut p.backward_ms);
        let online = self.online.clone();
        self.online = self.optim.step(cfg.lr, online, grads);
        mark(|p| &mut p.optimizer_ms);
        self.update_targets();
        mark(|p| &mut p.target_update_ms);
        self.iteration += 1;
        let vals = l.read();
        mark(|p| &mut p.read_stats_ms);
        let alpha = self.alpha();
        if let Some(target) = cfg.cql_target_gap
            && vals[6].is_finite()
        {
            // dual ascent on ln alpha: alpha grows while the term exceeds its target
            self.log_alpha = (self.log_alpha + cfg.cql_alpha_lr * (vals[6] - target)).clamp(
                cfg.cql_alpha_min.ln(),
                100f32.ln().max(cfg.cql_alpha_min.ln()),
            );
        }
        StepStats {
            iteration: self.iteration,
            cql_alpha: alpha,
            loss: vals[0],
            bellman_loss: vals[1],
            cql_loss: vals[2],
            td_error: vals[3],
            q_data: vals[4],
            q_sampled: vals[5],
            cql_gap: vals[6],
            target: vals[7],
            lr: cfg.lr,
            step_ms: t0.elapsed().as_secs_f64() * 1e3,
        }
    }

    /// The minibatch after `train`'s augmentations: the mirror, then the random shift.
    fn augment(&self, b: &BatchTensors) -> BatchTensors {
        let cfg = &self.file.train;
        let it = self.iteration;
        let b = if cfg.mirror {
            mirror_batch(b, cfg.seed, it)
        } else {
            b.clone()
        };
        if cfg.shift_pad > 0 {
            shift_batch(&b, cfg.seed, it, cfg.shift_pad)
        } else {
            b
        }
    }

    /// The Bellman target y [B] (step 1) on the target network (eval mode, no autodiff), or
    /// the Monte-Carlo return of `train.backup`.
    fn target(&self, b: &BatchTensors, ids: &[u32]) -> Tensor<1> {
        let cfg = &self.file.train;
        let it = self.iteration;
        let [bs, _] = b.action.dims();
        // the data's discounted return gamma^(steps left) * outcome
        let mc_return = || {
            b.steps_left
                .clone()
                .mul_scalar(cfg.gamma.max(1e-30).ln())
                .exp()
                * b.outcome.clone() // [B]
        };
        let bellman = || {
            let (tgt_batch, tgt2_batch);
            let (tgt, tgt2) = match cfg.target_bn {
                TargetBn::Running => (&self.target, self.target2.as_ref()),
                TargetBn::Batch => {
                    tgt_batch = self.target.recalibrated(b.next_obs.clone());
                    tgt2_batch = self
                        .target2
                        .as_ref()
                        .map(|t2| t2.recalibrated(b.next_obs.clone()));
                    (&tgt_batch, tgt2_batch.as_ref())
                }
            };
            // the bootstrap state is s_{t+n} ([`DatasetReader::gather_nstep`])
            let t_next = b
                .timestep
                .clone()
                .add_scalar(cfg.nstep as f32)
                .div_scalar(self.t_max); // [B]
            let enc_next = tgt.encode(b.next_obs.clone(), t_next.clone()); // [B, H1]
            let best = self.maxi.search(cfg.seed ^ (it << 1), ids, &self.dev, |x| {
                tgt.head(enc_next.clone(), x)
            });
            let l_next = match tgt2 {
                // clipped double Q: the lagged network's logit at the same action
                Some(t2) => {
                    let e2 = t2.encode(b.next_obs.clone(), t_next); // [B, H1]
                    let l2 = t2.head(e2, best.action.reshape([bs, 1, 4])).reshape([bs]); // [B]
                    best.value.min_pair(l2)
                }
                None => best.value,
            }; // [B]
            let q_next = sigmoid(l_next); // [B]
            let discount = cfg.gamma.powi(cfg.nstep as i32);
            b.reward.clone() + (b.done.clone().neg().add_scalar(1.0)) * q_next * discount // [B]
        };
        match cfg.backup {
            Backup::Bellman => bellman(),
            Backup::MonteCarlo => mc_return(),
            Backup::MaxMc => bellman().max_pair(mc_return()),
        }
    }

    /// The CQL candidates [B, Nc, 4] (step 3): the best of a search at s (encoding `enc_s`
    /// [B, H1]) on the online network in eval mode.
    fn cql_search(&self, eval_net: &QNet, enc_s: Tensor<2>, ids: &[u32]) -> Tensor<3> {
        let cfg = &self.file.train;
        let bs = ids.len();
        let cql_maxi = match cfg.cql_search_budget {
            CqlSearchBudget::Train => &self.maxi,
            CqlSearchBudget::Act => &self.act_maxi,
        };
        let r = cql_maxi.search(cfg.seed ^ (self.iteration << 1) ^ 1, ids, &self.dev, |x| {
            eval_net.head(enc_s.clone(), x)
        });
        let (_, idx) = r.candidate_values.topk_with_indices(cfg.cql_candidates, 1); // [B, Nc]
        let nc = cfg.cql_candidates;
        r.candidates
            .gather(1, idx.reshape([bs, nc, 1]).expand([bs, nc, 4])) // [B, Nc, 4]
    }

    /// The actions the online network scores (steps 2 and 3): the data action [B, 1, 4], then the CQL
    /// sample actions (uniform [B, Nu, 4], search candidates [B, Nc, 4]). Also the training
    /// forward's encoding where the CQL search used it (`cql_search_features = "train"`).
    fn sample_actions(
        &self,
        b: &BatchTensors,
        t_now: &Tensor<1>,
        eval_net: &QNet,
        mut cql_cands: Option<Tensor<3>>,
        ids: &[u32],
    ) -> (Vec<Tensor<3>>, Option<Tensor<2>>) {
        let cfg = &self.file.train;
        let bs = ids.len();
        let mut actions = vec![b.action.clone().reshape([bs, 1, 4])]; // [B, 1, 4]
        let mut enc_train: Option<Tensor<2>> = None;
        if cfg.cql_alpha <= 0.0 {
            return (actions, enc_train);
        }
        if cfg.cql_uniform > 0 {
            let u = uniform_actions(cfg.seed, self.iteration, 1, bs, cfg.cql_uniform, &self.dev);
            actions.push(u); // [B, Nu, 4]
        }
        if cfg.cql_candidates > 0 {
            let cands = match cql_cands.take() {
                Some(c) => c,
                None => {
                    let enc_s = match cfg.cql_search_features {
                        SearchFeatures::Eval => eval_net.encode(b.obs.clone(), t_now.clone()),
                        // the training forward's encoding, without its graph
                        SearchFeatures::Train => {
                            let e = self.online.encode(b.obs.clone(), t_now.clone());
                            let plain = e.clone().detach().without_autodiff();
                            enc_train = Some(e);
                            plain
                        }
                    }; // [B, H1]
                    self.cql_search(eval_net, enc_s, ids)
                }
            };
            actions.push(cands); // [B, Nc, 4]
        }
        (actions, enc_train)
    }

    /// The training-mode forward (steps 2 and 3) of the online network over `actions` and the losses
    /// against the target `y` [B].
    fn losses(
        &self,
        b: &BatchTensors,
        t_now: Tensor<1>,
        actions: Vec<Tensor<3>>,
        enc_train: Option<Tensor<2>>,
        y: Tensor<1>,
    ) -> Losses {
        let cfg = &self.file.train;
        let [bs, _] = b.action.dims();
        let all = Tensor::cat(actions, 1); // [B, 1 + N, 4]
        let n_all = all.dims()[1];
        // [B, H1], BatchNorm in training mode (already computed for a "train" CQL search)
        let enc = match enc_train {
            Some(e) => e,
            None => self.online.encode(b.obs.clone(), t_now),
        };
        let logits = self.online.head(enc, all); // [B, 1 + N]
        let l_data = logits.clone().narrow(1, 0, 1).reshape([bs]); // [B]
        let q_data = sigmoid(l_data.clone());
        let bellman = match cfg.loss {
            Loss::Bce => (softplus(l_data.clone(), 1.0) - l_data.clone() * y.clone()).mean(),
            Loss::Mse => {
                let d = q_data.clone() - y.clone();
                (d.clone() * d).mean()
            }
        };
        let (loss, cql, gap, q_sampled) = if n_all > 1 {
            let sampled = logits.narrow(1, 1, n_all - 1); // [B, N]
            let per_state = cql_penalty_per_state(
                cfg.cql_form,
                sampled.clone(),
                l_data.clone(),
                cfg.cql_temperature,
                cfg.cql_margin,
            ); // [B]
            // the batch mean, or only over states whose target bootstraps (a final step's
            // target is its reward)
            let over_states = |v: Tensor<1>| -> Tensor<1> {
                if cfg.cql_on_terminal {
                    v.mean()
                } else {
                    let w = b.done.clone().neg().add_scalar(1.0); // [B]
                    (v * w.clone()).sum() / w.sum().clamp_min(1.0)
                }
            };
            let term = over_states(per_state); // [1]
            // logged gap: the hinge logs the raw logits gap (its term is in cql_loss)
            let gap = match cfg.cql_form {
                CqlForm::Hinge => over_states(cql_gap_per_state(
                    sampled.clone().detach(),
                    l_data.clone().detach(),
                    cfg.cql_temperature,
                )),
                _ => term.clone(),
            };
            let q_s = sigmoid(sampled).mean();
            let cql = term.mul_scalar(self.alpha());
            (bellman.clone() + cql.clone(), cql, gap, q_s)
        } else {
            let z = Tensor::<1>::zeros([1], &self.dev);
            (bellman.clone(), z.clone(), z.clone(), z)
        };
        let td = (q_data.clone() - y.clone()).abs().mean();
        Losses {
            loss,
            bellman,
            cql,
            td,
            q_data: q_data.mean(),
            q_sampled,
            gap,
            y: y.mean(),
        }
    }

    /// The target networks after an optimizer step: Polyak averaging, or a hard copy every
    /// `target_update_every` steps; the lagged second target of clipped double Q.
    fn update_targets(&mut self) {
        let cfg = &self.file.train;
        let target = self.target.clone();
        self.target = match cfg.target_update_every {
            // Polyak averaging every step
            0 => soft_update(target, &self.online, cfg.tau),
            // a hard copy every N steps: weights and BatchNorm statistics stay consistent
            n if (self.iteration + 1).is_multiple_of(n) => soft_update(target, &self.online, 1.0),
            _ => target,
        };
        if cfg.double_q_lag > 0 && (self.iteration + 1).is_multiple_of(cfg.double_q_lag) {
            self.target2 = Some(self.target.clone());
        }
    }

    /// The minibatch of the current iteration, on the device ([`minibatch`]).
    pub fn sample(&self, data: &DatasetReader) -> BatchTensors {
        minibatch(data, &self.file.train, self.iteration).into_tensors(&self.dev)
    }

    /// Save networks, optimizer state and iteration into `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        use super::nets::{save_net, save_optim};
        crate::io::ensure_dir(dir)?;
        // valid() commits the BatchNorm running statistics of the last training forward
        save_net(dir, "online", "online network", self.online.valid())?;
        save_net(dir, "target", "target network", self.target.clone())?;
        save_optim(dir, "adam", "Adam state", self.optim.to_record())?;
        if let Some(t2) = &self.target2 {
            save_net(dir, "target2", "lagged target network", t2.clone())?;
        }
        let state = CheckpointState {
            algorithm: super::Algorithm::Qtopt,
            iteration: self.iteration,
            log_alpha: Some(self.log_alpha),
            action_frame: Some(self.action_frame),
            resolution: Some(self.resolution),
            t_max: Some(self.t_max as u32),
            config: self.file.clone(),
        };
        crate::io::write_atomic(
            &dir.join("state.json"),
            serde_json::to_string_pretty(&state)
                .expect("json")
                .as_bytes(),
        )
    }

    /// Read a checkpoint's `state.json`.
    pub fn read_state(dir: &Path) -> Result<CheckpointState> {
        super::nets::read_state(dir)
    }

    /// Restore a learner saved by [`QtOpt::save`], for images of side `resolution` and
    /// episodes of `t_max` steps; a checkpoint trained for others is refused by name.
    pub fn load(dir: &Path, resolution: usize, t_max: u32, dev: &Device) -> Result<Self> {
        let st = Self::read_state(dir)?;
        if let Some(r) = st.resolution.filter(|&r| r != resolution) {
            return Err(Error::Mismatch {
                path: dir.to_path_buf(),
                what: "the image resolution",
                found: r.to_string(),
                expected: resolution.to_string(),
                hint: "use data, --resolution or a config with the checkpoint's resolution",
            });
        }
        if let Some(t) = st.t_max.filter(|&t| t != t_max) {
            return Err(Error::Mismatch {
                path: dir.to_path_buf(),
                what: "sim.t_max",
                found: t.to_string(),
                expected: t_max.to_string(),
                hint: "the timestep input is t / t_max; use the checkpoint's t_max",
            });
        }
        let mut q = QtOpt::new(st.config, resolution, t_max, dev)?;
        let rec = |e: burn::store::RecordError, what: &'static str| Error::Checkpoint {
            path: dir.to_path_buf(),
            action: "load",
            what,
            message: if st.resolution.is_none() {
                // checkpoints older than the `resolution` key: a shape error is the likely cause
                format!("{e} (was it trained at another resolution than {resolution}?)")
            } else {
                e.to_string()
            },
        };
        let ad = dev.clone().autodiff();
        q.online = q
            .file
            .qnet
            .init(resolution, &ad)
            .try_load_file(dir.join("online"))
            .map_err(|e| rec(e, "online network"))?;
        q.target = q
            .file
            .qnet
            .init(resolution, dev)
            .try_load_file(dir.join("target"))
            .map_err(|e| rec(e, "target network"))?;
        if q.target2.is_some() {
            q.target2 = Some(
                q.file
                    .qnet
                    .init(resolution, dev)
                    .try_load_file(dir.join("target2"))
                    .map_err(|e| rec(e, "lagged target network"))?,
            );
        }
        let r = OptimizerRecord::load(dir.join("adam")).map_err(|e| rec(e, "Adam state"))?;
        q.optim = q.optim.load_record(r);
        q.iteration = st.iteration;
        if let Some(la) = st.log_alpha {
            q.log_alpha = la;
        }
        // checkpoints written before the key existed were trained on world-frame data
        q.action_frame = st.action_frame.unwrap_or(ActionFrame::World);
        Ok(q)
    }

    /// The network the greedy policy acts with (`train.act_with`), in eval mode.
    pub fn policy_net(&self) -> QNet {
        match self.file.train.act_with {
            ActWith::Online => self.online.valid(),
            ActWith::Target => self.target.clone(),
        }
    }

    /// Refuse to act in a simulator whose action frame differs from the training data's.
    /// Its mirror settings must suit the frame too ([`check_mirror_frame`]).
    pub fn check_frame(&self, frame: ActionFrame, ckpt: &Path) -> Result<()> {
        if self.action_frame == frame {
            return check_mirror_frame(&self.file, frame);
        }
        Err(Error::Mismatch {
            path: ckpt.to_path_buf(),
            what: "the action frame of the training data (sim.action_frame)",
            found: format!("{:?}", self.action_frame).to_lowercase(),
            expected: format!("{frame:?}").to_lowercase(),
            hint: "collect and evaluate in the frame of the training data",
        })
    }
}

fn qtopt_algorithm() -> super::Algorithm {
    super::Algorithm::Qtopt
}
