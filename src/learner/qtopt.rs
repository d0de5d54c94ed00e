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

use super::maximizer::{CemConfig, Maximizer, MaximizerKind, PsoConfig};
pub use super::nets::init_params;
use super::nets::polyak;
use super::qnet::{QNet, QNetConfig};
use crate::config::ActionFrame;
use crate::dataset::{Batch, BatchTensors, DatasetReader};
use crate::error::{Error, Result};
use burn::module::Module;
use burn::optim::{AdamConfig, AdamWConfig, GradientsParams, ModuleOptimizer, OptimizerRecord};
use burn::tensor::activation::{sigmoid, softplus};
use burn::tensor::{Device, Int, Tensor, TensorData, Transaction};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Bellman loss on Q in [0, 1].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Loss {
    /// Cross-entropy on the logit (QT-Opt's log loss).
    Bce,
    /// Squared error on Q.
    Mse,
}

/// The form of the CQL term (`train.cql_form`); see [`cql_penalty`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CqlForm {
    Logits,
    WithData,
    Probability,
    /// relu(logits gap + `cql_margin`) per state: zero once the data logit leads the
    /// sampled soft maximum by the margin (bounded: it has a fixed point at any alpha).
    Hinge,
}

/// The encoding the CQL candidate search at s uses (`train.cql_search_features`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SearchFeatures {
    /// The online network in eval mode (a separate encoder pass).
    Eval,
    /// The training forward's encoding, detached.
    Train,
}

/// The CQL candidate search's budget (`train.cql_search_budget`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CqlSearchBudget {
    /// `[pso]` / `[cem]`: the training searches' budget.
    #[default]
    Train,
    /// `[act]`: the greedy policy's budget.
    Act,
}

/// Which network a checkpoint acts with (`train.act_with`): in evaluation, collection,
/// diagnostics and heatmaps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActWith {
    /// The online network, the one SGD updates.
    #[default]
    Online,
    /// The target network: the Polyak average of the online network over about 1 / tau
    /// steps, which smooths the step-to-step swings of the greedy policy.
    Target,
}

/// The BatchNorm statistics the target network scores s' with (`train.target_bn`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TargetBn {
    /// Its running statistics: the Polyak average of the online network's. They are not
    /// the statistics of the averaged weights' activations.
    #[default]
    Running,
    /// The statistics of the minibatch's s' under the target's own weights, recomputed every
    /// step ([`QNet::recalibrated`]); one more encoder pass over s'.
    Batch,
}

/// The regression target of Q(s, a) (`train.backup`). With G = gamma^(steps left) *
/// outcome, the discounted Monte-Carlo return of the data's own episode (the simulator
/// rewards only the last step):
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Backup {
    /// y = r + gamma (1 - done) max_a' Q_target(s', a') (QT-Opt).
    #[default]
    Bellman,
    /// y = G: no bootstrap, no target search. Q then estimates the behaviour policy's value
    /// Q^beta, and acting greedily on it is one step of policy improvement; a diagnostic of
    /// the backup and a baseline.
    MonteCarlo,
    /// y = max(Bellman target, G). In a deterministic simulator a return the data achieved
    /// is a lower bound on Q*(s, a), so this only lifts targets that the bootstrap
    /// under-values (lower-bound Q-learning; Oh et al. 2018's self-imitation bound).
    MaxMc,
}

/// `[train]` table: the training protocol and the algorithm's hyperparameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// SGD steps (one per iteration), 1..=10^7. Default 20,000 (paper).
    pub iterations: u64,
    /// Minibatch size, 1..=65536. Default 256.
    pub batch_size: usize,
    /// Adam learning rate, (0, 1]. Default 3e-4.
    pub lr: f64,
    /// Discount, [0, 1). Default 0.9 (QT-Opt, dql_grasping).
    pub gamma: f32,
    /// n of n-step Bellman targets, 1..=15: y = sum_{k<n} gamma^k r_{t+k} + gamma^n
    /// (1 - done_n) max_a' Q_target(s_{t+n}, a'), where done_n says the episode ends within
    /// the n steps. Default 1 (QT-Opt).
    pub nstep: usize,
    /// Polyak rate of the target network per step, (0, 1]. Default 0.005.
    pub tau: f32,
    /// Gradient norm clip, > 0 (0 disables). Default 10.
    pub grad_clip: f32,
    /// "bce" (QT-Opt) or "mse". Default "bce".
    pub loss: Loss,
    /// Action maximiser, "cem" or "pso". Default "pso".
    pub maximizer: MaximizerKind,
    /// The regression target: "bellman" (QT-Opt), "monte_carlo" (the data's discounted
    /// return, no bootstrap) or "max_mc" (the larger of the two); see [`Backup`].
    /// Default "bellman".
    pub backup: Backup,
    /// CQL weight alpha, [0, 100]; 0 = plain QT-Opt. Default 0.1 (with the hinge form; the
    /// CQL-form sweep in docs/results.md). With the unbounded "logits" form, alpha 1 is
    /// CQL's usual weight.
    pub cql_alpha: f32,
    /// Uniform actions in the CQL logsumexp, 0..=1024. Default 10 (CQL).
    pub cql_uniform: usize,
    /// Best maximiser candidates at s in the CQL logsumexp, 0..=1024. Default 10.
    pub cql_candidates: usize,
    /// CQL temperature T, (0, 100]. Default 1.
    pub cql_temperature: f32,
    /// Which encoding of s the CQL candidate search scores: "eval" (the online network in
    /// eval mode, BatchNorm with running statistics: one more encoder pass per step) or
    /// "train" (the training forward's own encoding, detached: BatchNorm with the batch's
    /// statistics; saves that pass). Default "eval".
    pub cql_search_features: SearchFeatures,
    /// The budget of the CQL candidate search at s: "train" (`[pso]` / `[cem]`, as the
    /// Bellman target's search) or "act" (the greedy policy's `[act]` budget), so that the
    /// term pushes down the actions the policy's own, larger search would pick. Default
    /// "train".
    pub cql_search_budget: CqlSearchBudget,
    /// The CQL term's form: "logits" (the standard CQL(H) gap, unbounded), "with_data"
    /// (the data action inside the logsumexp), "probability" (on Q instead of logits) or
    /// "hinge" (the logits gap plus `cql_margin`, clipped at 0 per state); see
    /// [`cql_penalty`]. Default "hinge" (with alpha 0.1 and margin 1, the measured best of
    /// the CQL-form sweep: it held to 8,000 iterations where the "logits" form drifted
    /// without bound). Configs written for the unbounded form say "logits".
    pub cql_form: CqlForm,
    /// The hinge form's margin m in logit units, [-10, 10]: per state the term is
    /// relu(soft max of the sampled logits - data logit + m), so its gradient stops once the
    /// data action leads the sampled actions by m (m < 0 lets them lead the data action by
    /// up to |m|). Used only by `cql_form = "hinge"`. Default 1.
    pub cql_margin: f32,
    /// CQL's Lagrange form: when set, alpha is adapted so that the logged CQL term (before
    /// alpha) tends to this target, [-10, 10]: log alpha += `cql_alpha_lr` (term - target)
    /// after each step, alpha kept in [1e-4, 100], starting at `cql_alpha`. Unset (default):
    /// a fixed alpha.
    pub cql_target_gap: Option<f32>,
    /// Step size of that update of log alpha, (0, 1]. Default 0.01.
    pub cql_alpha_lr: f32,
    /// Floor of the adapted alpha, [1e-4, 100]. Default 1e-4. With a floor the Lagrange form
    /// cannot switch CQL off once its term is below target (the collapse in docs/results.md).
    pub cql_alpha_min: f32,
    /// Clipped double Q (QT-Opt): when > 0, a second target network is a copy of the target
    /// network taken every this many iterations, and the Bellman target uses
    /// min(Q_target, Q_lagged) at the action the search picked on the target network,
    /// 0..=100000. 0 (default): one target network.
    pub double_q_lag: u64,
    /// The network the greedy policy uses: "online" or "target" (see [`ActWith`]).
    /// Default "online".
    pub act_with: ActWith,
    /// Whether the CQL term also covers final steps (`done`), whose Bellman target is the
    /// reward itself: the term raises the data action's logit at every state it covers,
    /// including failed final actions with target 0. false: the mean over the batch's
    /// non-final transitions only. Default true (CQL as published).
    pub cql_on_terminal: bool,
    /// Hard target updates: when > 0, the target network is an exact copy of the online
    /// network taken every this many iterations (dql_grasping copies every 50-100 steps) and
    /// `tau` is unused; 0 (default): the Polyak update with `tau` every step. 0..=100000.
    pub target_update_every: u64,
    /// The target network's BatchNorm statistics in the Bellman target: "running" or
    /// "batch" (see [`TargetBn`]). Default "running".
    pub target_bn: TargetBn,
    /// Evaluate every this many iterations (0: never). Default 200 (paper).
    pub eval_every: u64,
    /// Episodes per evaluation, 1..=100000. Default 100 (paper).
    pub eval_episodes: u32,
    /// Also evaluate on the held-out test objects. Default true.
    pub eval_test_objects: bool,
    /// Evaluate the test objects only every this many iterations (and at the end): a
    /// multiple of `eval_every`, or 0 (default) for every evaluation. The paper has no
    /// held-out objects, so a grid may evaluate them sparsely (e.g. every 1,000) to halve its
    /// evaluation cost.
    pub eval_test_every: u64,
    /// Save a checkpoint every this many iterations (0: only at the end). Default 1000.
    pub checkpoint_every: u64,
    /// Also keep every checkpoint as `checkpoints/it<iteration, 7 digits>` beside `latest`
    /// (about 1 MB each at 32 x 32), so that a run's curve can be evaluated again later with
    /// another acting search (`eval --checkpoint RUN/checkpoints/it0012000`). Default false.
    pub keep_checkpoints: bool,
    /// Root seed. Default 0.
    pub seed: u64,
    /// Random-shift augmentation of s and s' in every SGD step (DrQ's: replicate the edge
    /// pixels `shift_pad` wide, then crop back at a uniform offset, independently per sample
    /// and for s and s'; streams keyed by (seed, iteration), so resume stays exact), in
    /// pixels, 0..=8 and below half the image side. The action is not shifted, so this
    /// teaches Q that a shift of up to `shift_pad` pixels does not change a grasp's outcome.
    /// Acting never shifts. Default 0 (off): not measured yet; the candidate against the
    /// protocol's late decline on test objects (docs/results.md).
    pub shift_pad: usize,
    /// Decoupled weight decay (AdamW: every parameter shrinks by lr * `weight_decay` per
    /// step, beside the Adam step), [0, 1]. 0 (default): Adam without decay, as the paper's
    /// QT-Opt. The second candidate against the protocol's late decline (docs/results.md:
    /// the training BCE keeps falling while held-out calibration does not).
    pub weight_decay: f32,
    /// Mirror augmentation in every SGD step: each sample's s and s' are mirrored together
    /// along the image's columns, its rows, both (a half turn) or neither, uniformly per
    /// sample, and its action with them (a column mirror negates dx, a row mirror dy, and
    /// either one alone negates dphi; [`mirror_action`]). Streams keyed by (seed, iteration),
    /// so resume stays exact. In the gripper action frame the wrist camera's axes are the
    /// gripper's and the two fingers sit symmetrically on the column axis, so a mirrored
    /// transition is one the simulator itself produces from the mirrored scene (tested
    /// against the simulator, up to the light's small horizontal part and the bin walls):
    /// unlike the shift it never moves the object relative to the fingers. Requires
    /// gripper-frame data (`sim.action_frame = "gripper"`). Default false.
    pub mirror: bool,
}

impl TrainConfig {
    /// The variant as the paper writes it: "QT-Opt(CEM)", "QT-Opt(PSO)",
    /// "QT-Opt(PSO)+Regular" (a CQL term).
    pub fn paper_name(&self) -> String {
        let m = match self.maximizer {
            MaximizerKind::Cem => "CEM",
            MaximizerKind::Pso => "PSO",
        };
        let reg = if self.cql_alpha > 0.0 { "+Regular" } else { "" };
        format!("QT-Opt({m}){reg}")
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            iterations: 20_000,
            batch_size: 256,
            lr: 3e-4,
            gamma: 0.9,
            nstep: 1,
            tau: 0.005,
            grad_clip: 10.0,
            loss: Loss::Bce,
            maximizer: MaximizerKind::Pso,
            backup: Backup::Bellman,
            cql_alpha: 0.1,
            cql_uniform: 10,
            cql_candidates: 10,
            cql_temperature: 1.0,
            cql_search_features: SearchFeatures::Eval,
            cql_search_budget: CqlSearchBudget::Train,
            cql_form: CqlForm::Hinge,
            cql_margin: 1.0,
            shift_pad: 0,
            weight_decay: 0.0,
            mirror: false,
            cql_target_gap: None,
            cql_alpha_lr: 0.01,
            cql_alpha_min: 1e-4,
            double_q_lag: 0,
            act_with: ActWith::Online,
            cql_on_terminal: true,
            target_update_every: 0,
            target_bn: TargetBn::Running,
            eval_every: 200,
            eval_episodes: 100,
            eval_test_objects: true,
            eval_test_every: 0,
            checkpoint_every: 1000,
            keep_checkpoints: false,
            seed: 0,
        }
    }
}

/// `[act]` table: the greedy policy's search budget, where it differs from the training
/// searches' (`[pso]` / `[cem]`). It is used wherever the policy acts: evaluation during
/// and after training, collection, `diagnose`. The Bellman target's search keeps the
/// `[pso]` / `[cem]` budget, and so do the CQL candidates' unless
/// `train.cql_search_budget = "act"`. Acting costs one search per env
/// step, training one per minibatch state per SGD step, so a larger acting search is cheap
/// (docs/results.md: it finds actions the training budget misses).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActConfig {
    /// PSO particles (CEM: population) when acting; unset: the `[pso]` / `[cem]` value.
    pub population: Option<usize>,
    /// PSO (CEM) iterations when acting; unset: the `[pso]` / `[cem]` value.
    pub iterations: Option<usize>,
    /// Score each candidate action by the mean logit over the four mirrors of (s, a)
    /// (`train.mirror`'s symmetry): the greedy policy is then exactly mirror-equivariant,
    /// and each score averages four views. The four mirrored states of every env go through
    /// one batched forward pass ([`super::eval::mirror_mean_logits`]). Gripper frame only.
    /// Default false.
    pub mirror_average: bool,
    /// PSO only: the fraction of the acting search's particles that start at dz = -1 (full
    /// descent), [0, 1]; unset: `pso.dz_down_fraction`. The acting-only counterpart of the
    /// dz prior, against grasps that close just below the trigger height.
    pub dz_down_fraction: Option<f32>,
}

impl ActConfig {
    /// This table with `flags` (`eval`'s search flags) over it: a set flag wins, an unset
    /// one keeps this table's value, and the mirror average can only be turned on.
    pub fn overridden_by(self, flags: ActConfig) -> ActConfig {
        ActConfig {
            population: flags.population.or(self.population),
            iterations: flags.iterations.or(self.iterations),
            mirror_average: flags.mirror_average || self.mirror_average,
            dz_down_fraction: flags.dz_down_fraction.or(self.dz_down_fraction),
        }
    }
}

/// A training config file: `[train]`, `[qnet]`, `[cem]`, `[pso]`, `[act]` (the simulator
/// settings come from the dataset's manifest).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainFile {
    pub train: TrainConfig,
    pub qnet: QNetConfig,
    pub cem: CemConfig,
    pub pso: PsoConfig,
    pub act: ActConfig,
}

impl TrainFile {
    pub fn validate(&self) -> Result<()> {
        let t = &self.train;
        Error::check(
            "train.iterations",
            (1..=10_000_000).contains(&t.iterations),
            t.iterations,
            "1..=10000000",
        )?;
        Error::check(
            "train.batch_size",
            (1..=65536).contains(&t.batch_size),
            t.batch_size,
            "1..=65536",
        )?;
        Error::check("train.lr", t.lr > 0.0 && t.lr <= 1.0, t.lr, "(0, 1]")?;
        Error::check(
            "train.gamma",
            (0.0..1.0).contains(&t.gamma),
            t.gamma,
            "[0, 1)",
        )?;
        Error::check(
            "train.nstep",
            (1..=15).contains(&t.nstep),
            t.nstep,
            "1..=15",
        )?;
        Error::check("train.tau", t.tau > 0.0 && t.tau <= 1.0, t.tau, "(0, 1]")?;
        Error::check(
            "train.grad_clip",
            t.grad_clip >= 0.0 && t.grad_clip.is_finite(),
            t.grad_clip,
            "[0, inf)",
        )?;
        Error::check(
            "train.cql_alpha",
            (0.0..=100.0).contains(&t.cql_alpha),
            t.cql_alpha,
            "[0, 100]",
        )?;
        Error::check(
            "train.cql_uniform",
            t.cql_uniform <= 1024,
            t.cql_uniform,
            "0..=1024",
        )?;
        Error::check(
            "train.cql_candidates",
            t.cql_candidates <= 1024,
            t.cql_candidates,
            "0..=1024",
        )?;
        Error::check(
            "train.cql_uniform + train.cql_candidates",
            t.cql_alpha == 0.0 || t.cql_uniform + t.cql_candidates > 0,
            t.cql_uniform + t.cql_candidates,
            ">= 1 when cql_alpha > 0",
        )?;
        Error::check(
            "train.cql_margin",
            (-10.0..=10.0).contains(&t.cql_margin),
            t.cql_margin,
            "[-10, 10]",
        )?;
        if let Some(g) = t.cql_target_gap {
            Error::check(
                "train.cql_target_gap",
                t.cql_form != CqlForm::Hinge,
                g,
                "unset with cql_form = \"hinge\" (the hinge's margin replaces the Lagrange target)",
            )?;
            Error::check(
                "train.cql_target_gap",
                (-10.0..=10.0).contains(&g),
                g,
                "[-10, 10]",
            )?;
            Error::check(
                "train.cql_alpha",
                t.cql_alpha > 0.0,
                t.cql_alpha,
                "(0, 100] with cql_target_gap (alpha is adapted from it)",
            )?;
        }
        Error::check(
            "train.double_q_lag",
            t.double_q_lag <= 100_000,
            t.double_q_lag,
            "0..=100000",
        )?;
        Error::check("train.shift_pad", t.shift_pad <= 8, t.shift_pad, "0..=8")?;
        Error::check(
            "train.weight_decay",
            (0.0..=1.0).contains(&t.weight_decay),
            t.weight_decay,
            "[0, 1]",
        )?;
        Error::check(
            "train.target_update_every",
            t.target_update_every <= 100_000,
            t.target_update_every,
            "0..=100000",
        )?;
        Error::check(
            "train.cql_alpha_min",
            (1e-4..=100.0).contains(&t.cql_alpha_min),
            t.cql_alpha_min,
            "[1e-4, 100]",
        )?;
        Error::check(
            "train.cql_alpha_lr",
            t.cql_alpha_lr > 0.0 && t.cql_alpha_lr <= 1.0,
            t.cql_alpha_lr,
            "(0, 1]",
        )?;
        Error::check(
            "train.cql_temperature",
            t.cql_temperature > 0.0 && t.cql_temperature <= 100.0,
            t.cql_temperature,
            "(0, 100]",
        )?;
        Error::check(
            "train.eval_episodes",
            (1..=100_000).contains(&t.eval_episodes),
            t.eval_episodes,
            "1..=100000",
        )?;
        Error::check(
            "train.eval_test_every",
            t.eval_test_every == 0
                || (t.eval_every > 0 && t.eval_test_every.is_multiple_of(t.eval_every)),
            t.eval_test_every,
            "0, or a multiple of train.eval_every",
        )?;
        self.qnet.validate()?;
        self.cem.validate()?;
        self.pso.validate()?;
        let act = self.acting_maximizer()?;
        let cql_maxi = match t.cql_search_budget {
            CqlSearchBudget::Train => self.maximizer(),
            CqlSearchBudget::Act => act,
        };
        let k = match t.maximizer {
            MaximizerKind::Cem => cql_maxi.cem.population,
            MaximizerKind::Pso => cql_maxi.pso.particles,
        };
        Error::check(
            "train.cql_candidates",
            t.cql_candidates <= k,
            t.cql_candidates,
            "at most the maximiser's population/particles",
        )?;
        Ok(())
    }

    pub fn maximizer(&self) -> Maximizer {
        Maximizer {
            kind: self.train.maximizer,
            cem: self.cem.clone(),
            pso: self.pso.clone(),
        }
    }

    /// The greedy policy's maximiser: [`TrainFile::maximizer`] with the `[act]` budget.
    pub fn acting_maximizer(&self) -> Result<Maximizer> {
        let mut m = self.maximizer();
        let cem = m.kind == MaximizerKind::Cem;
        if let Some(p) = self.act.population {
            Error::check("act.population", (2..=4096).contains(&p), p, "2..=4096")?;
            if cem {
                Error::check(
                    "act.population",
                    p > m.cem.elites,
                    p,
                    "more than cem.elites",
                )?;
                m.cem.population = p;
            } else {
                m.pso.particles = p;
            }
        }
        if let Some(i) = self.act.iterations {
            Error::check("act.iterations", (1..=64).contains(&i), i, "1..=64")?;
            if cem {
                m.cem.iterations = i;
            } else {
                m.pso.iterations = i;
            }
        }
        if let Some(f) = self.act.dz_down_fraction {
            Error::check(
                "act.dz_down_fraction",
                !cem,
                f,
                "unset with CEM (its dz prior is cem.dz_down_mean)",
            )?;
            Error::check(
                "act.dz_down_fraction",
                (0.0..=1.0).contains(&f),
                f,
                "[0, 1]",
            )?;
            m.pso.dz_down_fraction = f;
        }
        Ok(m)
    }
}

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
///   sampled logits down for ever: -61 nats by 15,000 iterations, docs/results.md).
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

/// `b` with s and s' randomly shifted by up to `pad` pixels ([`TrainConfig::shift_pad`]),
/// independent shifts per sample and for s and s', keyed by (seed, iteration).
pub fn shift_batch(b: &BatchTensors, seed: u64, it: u64, pad: usize) -> BatchTensors {
    use super::augment::{random_shift, shifts};
    let [bs, _, _, _] = b.obs.dims();
    // tags 11 / 12: streams of their own (DrQ-v2's use 1 / 2 of a different key)
    let s = |x: &Tensor<4>, tag| random_shift(x.clone(), &shifts(seed, it, tag, bs, pad), pad);
    BatchTensors {
        obs: s(&b.obs, 11),           // [B, 4, H, W]
        next_obs: s(&b.next_obs, 12), // [B, 4, H, W]
        ..b.clone()
    }
}

/// Refuse the mirror (`train.mirror`, `act.mirror_average`) outside the gripper frame, where
/// it is not a symmetry of the simulator.
pub fn check_mirror_frame(f: &TrainFile, frame: ActionFrame) -> Result<()> {
    let why = "false for world-frame data (the mirror is a symmetry of the gripper frame only)";
    let world = frame != ActionFrame::Gripper;
    Error::check(
        "train.mirror",
        !(f.train.mirror && world),
        f.train.mirror,
        why,
    )?;
    Error::check(
        "act.mirror_average",
        !(f.act.mirror_average && world),
        f.act.mirror_average,
        why,
    )
}

/// The mirror of each sample of a batch ([`TrainConfig::mirror`]): bit 0 mirrors the
/// columns (the finger axis, dx), bit 1 the rows (dy); 0..4, uniform, from the stream of
/// (seed, iteration).
pub fn mirror_codes(seed: u64, it: u64, b: usize) -> Vec<u8> {
    let key = crate::rng::stream_key(seed ^ it.rotate_left(31), 13, 0x31f7);
    (0..b as u32)
        .map(|i| (crate::rng::draw_u32(key, i) % 4) as u8)
        .collect()
}

/// The action of a mirrored transition (CPU reference of [`mirror_batch`]'s): a column
/// mirror negates dx, a row mirror dy; a single mirror turns rotations the other way
/// (dphi negated), two mirrors are a half turn (dphi kept). dz never changes.
pub fn mirror_action(a: [f32; 4], code: u8) -> [f32; 4] {
    let sc = if code & 1 != 0 { -1.0 } else { 1.0 };
    let sr = if code & 2 != 0 { -1.0 } else { 1.0 };
    [a[0] * sc, a[1] * sr, a[2], a[3] * sc * sr]
}

/// The source pixel (row, col) of output pixel (i, j) of an `h` x `w` image under `code`
/// (CPU reference of [`mirror_batch`]'s gather; a mirror is its own inverse).
pub fn mirror_pixel(i: usize, j: usize, h: usize, w: usize, code: u8) -> (usize, usize) {
    let r = if code & 2 != 0 { h - 1 - i } else { i };
    let c = if code & 1 != 0 { w - 1 - j } else { j };
    (r, c)
}

/// `b` with each sample mirrored by its code ([`mirror_codes`]): s and s' by the same mirror
/// (one gather each on the device), the action by [`mirror_action`]'s signs.
pub fn mirror_batch(b: &BatchTensors, seed: u64, it: u64) -> BatchTensors {
    let [bs, c, h, w] = b.obs.dims();
    let dev = b.obs.device();
    let codes = mirror_codes(seed, it, bs);
    let mut idx = Vec::with_capacity(bs * h * w);
    let mut signs = Vec::with_capacity(bs * 4);
    for &code in &codes {
        for i in 0..h {
            for j in 0..w {
                let (r, c) = mirror_pixel(i, j, h, w, code);
                idx.push((r * w + c) as i64);
            }
        }
        signs.extend(mirror_action([1.0; 4], code));
    }
    let idx = Tensor::<3, Int>::from_data(TensorData::new(idx, [bs, 1, h * w]), &dev).expand([
        bs,
        c,
        h * w,
    ]); // [B, C, H W]
    let m = |x: &Tensor<4>| {
        x.clone()
            .reshape([bs, c, h * w])
            .gather(2, idx.clone()) // [B, C, H W]
            .reshape([bs, c, h, w])
    };
    let signs = Tensor::<2>::from_data(TensorData::new(signs, [bs, 4]), &dev); // [B, 4]
    BatchTensors {
        obs: m(&b.obs),                   // [B, 4, H, W]
        next_obs: m(&b.next_obs),         // [B, 4, H, W]
        action: b.action.clone() * signs, // [B, 4]
        ..b.clone()
    }
}

/// Uniform actions in [-1, 1]^4 from the counter-based stream of (seed, iteration, tag).
fn uniform_actions(seed: u64, it: u64, tag: u32, b: usize, k: usize, dev: &Device) -> Tensor<3> {
    let key = crate::rng::stream_key(seed ^ it.rotate_left(17), tag, 0xc91);
    let v: Vec<f32> = (0..(b * k * 4) as u32)
        .map(|i| crate::rng::draw_range(key, i, -1.0, 1.0))
        .collect();
    Tensor::<3>::from_data(TensorData::new(v, [b, k, 4]), dev)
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
        let [bs, _] = b.action.dims();
        let it = self.iteration;
        let ids: Vec<u32> = (0..bs as u32).collect();
        let mirrored;
        let b = if cfg.mirror {
            mirrored = mirror_batch(b, cfg.seed, it);
            &mirrored
        } else {
            b
        };
        let augmented;
        let b = if cfg.shift_pad > 0 {
            augmented = shift_batch(b, cfg.seed, it, cfg.shift_pad);
            &augmented
        } else {
            b
        };
        let t_now = b.timestep.clone().div_scalar(self.t_max); // [B]
        // the bootstrap state is s_{t+n} ([`DatasetReader::gather_nstep`])
        let t_next = b
            .timestep
            .clone()
            .add_scalar(cfg.nstep as f32)
            .div_scalar(self.t_max); // [B]

        // 1. Bellman target on the target network (eval mode, no autodiff).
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
        let maxi = &self.maxi;
        let dev = &self.dev;
        let target_search = || {
            let enc_next = tgt.encode(b.next_obs.clone(), t_next.clone()); // [B, H1]
            let best = maxi.search(cfg.seed ^ (it << 1), &ids, dev, |x| {
                tgt.head(enc_next.clone(), x)
            });
            let l_next = match tgt2 {
                // clipped double Q: the lagged network's logit at the same action
                Some(t2) => {
                    let e2 = t2.encode(b.next_obs.clone(), t_next.clone()); // [B, H1]
                    let l2 = t2.head(e2, best.action.reshape([bs, 1, 4])).reshape([bs]); // [B]
                    best.value.min_pair(l2)
                }
                None => best.value,
            }; // [B]
            let q_next = sigmoid(l_next); // [B]
            let discount = cfg.gamma.powi(cfg.nstep as i32);
            b.reward.clone() + (b.done.clone().neg().add_scalar(1.0)) * q_next * discount // [B]
        };
        // the data's discounted return gamma^(steps left) * outcome
        let mc_return = || {
            b.steps_left
                .clone()
                .mul_scalar(cfg.gamma.max(1e-30).ln())
                .exp()
                * b.outcome.clone() // [B]
        };
        let target_search = || match cfg.backup {
            Backup::Bellman => target_search(),
            Backup::MonteCarlo => mc_return(),
            Backup::MaxMc => target_search().max_pair(mc_return()),
        };
        // 3. The CQL candidates: the best of a search at s on the online network in eval mode.
        let eval_net = self.online.valid();
        let cql_maxi = match cfg.cql_search_budget {
            CqlSearchBudget::Train => &self.maxi,
            CqlSearchBudget::Act => &self.act_maxi,
        };
        let cql_search = |enc_s: Tensor<2>| {
            let r = cql_maxi.search(cfg.seed ^ (it << 1) ^ 1, &ids, dev, |x| {
                eval_net.head(enc_s.clone(), x)
            });
            let (_, idx) = r.candidate_values.topk_with_indices(cfg.cql_candidates, 1); // [B, Nc]
            let nc = cfg.cql_candidates;
            r.candidates
                .gather(1, idx.reshape([bs, nc, 1]).expand([bs, nc, 4])) // [B, Nc, 4]
        };
        let wants_cql_search = cfg.cql_alpha > 0.0 && cfg.cql_candidates > 0;
        // On flex the two searches are independent host work with serial stretches (burn's
        // small ops run on one thread): run them side by side. Same results either way.
        let side_by_side = wants_cql_search
            && cfg.cql_search_features == SearchFeatures::Eval
            && matches!(dev.as_dispatch(), burn::backend::DispatchDevice::Flex(_));
        let (y, mut cql_cands) = if side_by_side {
            let (y, c) = rayon::join(target_search, || {
                cql_search(eval_net.encode(b.obs.clone(), t_now.clone()))
            });
            (y, Some(c))
        } else {
            (target_search(), None)
        };
        mark(|p| &mut p.target_search_ms);

        // 2./3. Online network: data action, then the CQL sample actions, one encoding.
        let mut actions = vec![b.action.clone().reshape([bs, 1, 4])]; // [B, 1, 4]
        let mut enc_train: Option<Tensor<2>> = None;
        if cfg.cql_alpha > 0.0 {
            if cfg.cql_uniform > 0 {
                actions.push(uniform_actions(
                    cfg.seed,
                    it,
                    1,
                    bs,
                    cfg.cql_uniform,
                    &self.dev,
                )); // [B, Nu, 4]
            }
            if wants_cql_search {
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
                        cql_search(enc_s)
                    }
                };
                actions.push(cands); // [B, Nc, 4]
            }
        }
        mark(|p| &mut p.cql_search_ms);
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
        mark(|p| &mut p.forward_ms);

        // 4. Adam step, then the soft target update.
        let grads = GradientsParams::from_grads(loss.clone().backward(), &self.online);
        mark(|p| &mut p.backward_ms);
        let online = self.online.clone();
        self.online = self.optim.step(cfg.lr, online, grads);
        mark(|p| &mut p.optimizer_ms);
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
        mark(|p| &mut p.target_update_ms);
        self.iteration += 1;

        // one host read for all the logged scalars (plain tensors only in a transaction)
        let plain = |t: Tensor<1>| t.detach().without_autodiff();
        let vals: Vec<f32> = Transaction::default()
            .register(plain(loss))
            .register(plain(bellman))
            .register(plain(cql))
            .register(plain(td))
            .register(plain(q_data.mean()))
            .register(plain(q_sampled))
            .register(plain(gap))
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

/// The host minibatch of iteration `it`: `batch` uniform transitions from a stream keyed by
/// (seed, it), so any iteration's batch can be drawn ahead of time, on any thread.
pub fn minibatch(data: &DatasetReader, cfg: &TrainConfig, it: u64) -> Batch {
    use rand::SeedableRng;
    let key = cfg.seed ^ it.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    let mut rng = rand::rngs::StdRng::seed_from_u64(key);
    data.sample_nstep(cfg.batch_size, cfg.nstep, cfg.gamma, &mut rng)
}

/// Minibatches of consecutive iterations, gathered one step ahead on a background thread
/// while the current step computes (the gather is memory-bound and single-threaded, and the
/// step leaves part of a core idle). Results are the same as [`minibatch`] in sequence.
pub struct Prefetcher<'a> {
    rx: std::sync::mpsc::Receiver<(u64, Batch)>,
    next: u64,
    data: &'a DatasetReader,
    cfg: TrainConfig,
}

impl Prefetcher<'_> {
    /// The host batch of iteration `it` (normally the next one in sequence).
    pub fn get(&mut self, it: u64) -> Batch {
        if it == self.next
            && let Ok((got, b)) = self.rx.recv()
            && got == it
        {
            self.next += 1;
            return b;
        }
        // out of sequence (or the thread stopped): draw it here
        minibatch(self.data, &self.cfg, it)
    }
}

/// Run `f` with a [`Prefetcher`] of `cfg`'s minibatches that starts at iteration `start`.
pub fn with_prefetch<R>(
    data: &DatasetReader,
    cfg: &TrainConfig,
    start: u64,
    f: impl FnOnce(&mut Prefetcher) -> R,
) -> R {
    std::thread::scope(|s| {
        let (tx, rx) = std::sync::mpsc::sync_channel::<(u64, Batch)>(1);
        let c = cfg.clone();
        s.spawn(move || {
            let mut it = start;
            // stops when the receiver is dropped
            while tx.send((it, minibatch(data, &c, it))).is_ok() {
                it += 1;
            }
        });
        let mut p = Prefetcher {
            rx,
            next: start,
            data,
            cfg: cfg.clone(),
        };
        f(&mut p)
    })
}

/// AUGSRC (paper eq. 17): mean of the success-rate curve x 100.
pub fn augsrc(curve: &[f64]) -> f64 {
    if curve.is_empty() {
        return 0.0;
    }
    100.0 * curve.iter().sum::<f64>() / curve.len() as f64
}

/// CV (paper eq. 18): sample standard deviation / mean x 100.
pub fn cv(curve: &[f64]) -> f64 {
    let n = curve.len();
    if n < 2 {
        return 0.0;
    }
    let m = curve.iter().sum::<f64>() / n as f64;
    if m == 0.0 {
        return 0.0;
    }
    let var = curve.iter().map(|y| (y - m) * (y - m)).sum::<f64>() / (n as f64 - 1.0);
    100.0 * var.sqrt() / m
}

fn qtopt_algorithm() -> super::Algorithm {
    super::Algorithm::Qtopt
}
