//! QT-Opt's documented config: `[train]` and `[act]` of a TrainFile, with their defaults
//! and the checks that name the key and its allowed range.

use super::super::maximizer::{CemConfig, Maximizer, MaximizerKind, PsoConfig};
use super::super::qnet::QNetConfig;
use crate::config::ActionFrame;
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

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
    /// CQL-form sweep in docs/explorations.md). With the unbounded "logits" form, alpha 1 is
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
    /// cannot switch CQL off once its term is below target (the collapse in docs/explorations.md).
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
    /// protocol's late decline on test objects (docs/explorations.md).
    pub shift_pad: usize,
    /// Decoupled weight decay (AdamW: every parameter shrinks by lr * `weight_decay` per
    /// step, beside the Adam step), [0, 1]. 0 (default): Adam without decay, as the paper's
    /// QT-Opt. The second candidate against the protocol's late decline (docs/explorations.md:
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
/// (docs/explorations.md: it finds actions the training budget misses).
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
        check_cql(t)?;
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

/// The `train.cql_*` keys: ranges, and the combinations that make no sense.
fn check_cql(t: &TrainConfig) -> Result<()> {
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
    Ok(())
}

/// eval's search flags as an `[act]` override.
impl crate::learner::eval::SearchFlags {
    pub fn act(&self) -> ActConfig {
        ActConfig {
            population: self.search_population,
            iterations: self.search_iterations,
            mirror_average: self.mirror_average,
            dz_down_fraction: self.search_dz_down,
        }
    }
}
