//! `grasplab diagnose`: why a Q-learner acts as it does, measured on a checkpoint.
//!
//! 1. **Q calibration** on whole trajectories of a dataset (pass one the network did not train
//!    on, e.g. `collect --seed 1`): predicted Q(s_t, a_t) against the Monte-Carlo return
//!    gamma^(T-1-t) * success, by timestep t, and the terminal-step AUC (success vs failure).
//! 2. **Action values on evaluation states**: the greedy policy (or another actor) runs in
//!    the CPU reference simulator on the evaluation scenes; at every state the network scores
//!    the privileged expert's action, the dataset's behaviour policy's and the maximiser's.
//!    Q(expert) > Q(greedy) means the search fails; Q(greedy) > Q(expert) while the greedy
//!    policy fails means Q is wrong.
//! 3. **Greedy behaviour**: success, mean episode length, timeout rate, mean dz and |dphi|,
//!    and |phi| at closing (histogram).
//! 4. **Episode dump** (`episodes.jsonl`): per episode the scene (each object's kind, sizes,
//!    pose), the gripper pose and the three Q values at each step, the pose at closing and
//!    the outcome, so that a person or another simulator can replay and check the grasps.
//!
//! Outputs in `--out`: `diagnose.json` (the report), `calibration.png`, `episodes.jsonl`.

use super::qnet::QNet;
use super::qtopt::{QtOpt, TrainFile};
use super::run::{EVAL_ENV_BASE, burn_device};
use crate::config::ObjectSet;
use crate::dataset::DatasetReader;
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::io::{ensure_dir, write_atomic};
use crate::sim::cpu::CpuSim;
use crate::sim::model::{self, POLICY_EXPERT};
use crate::sim::{OBJ_SLOTS, Object, PolicyKind, SimSetup};
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor, TensorData};
use serde::Serialize;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Which policy drives the diagnostic episodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Actor {
    /// The checkpoint's greedy policy (maximiser over Q).
    Greedy,
    /// The dataset's behaviour policy.
    Behaviour,
    /// The privileged expert planner.
    Expert,
}

/// `grasplab diagnose`'s options (also its command-line flags).
#[derive(Clone, Debug, clap::Args)]
pub struct DiagnoseOpts {
    /// A run directory or a checkpoint directory.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Dataset for the calibration; best one the network did not train on.
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// Dataset trajectories for the calibration, 1..=100000.
    #[arg(long, default_value_t = 500)]
    pub trajectories: usize,
    /// Evaluation episodes (CPU reference simulator), 1..=65536.
    #[arg(long, default_value_t = 100)]
    pub episodes: u32,
    /// Object set of the evaluation episodes.
    #[arg(long, value_enum, default_value_t = ObjectSet::Train)]
    pub objects: ObjectSet,
    /// Policy that drives the episodes (all three are scored at every state).
    #[arg(long, value_enum, default_value_t = Actor::Greedy)]
    pub actor: Actor,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Overrides of the checkpoint's `[act]` (the greedy policy's search and scoring).
    #[command(flatten)]
    pub search: super::eval::SearchFlags,
}

/// One timestep row of the calibration table.
#[derive(Clone, Debug, Serialize)]
pub struct CalibrationRow {
    pub t: u32,
    pub n: u64,
    /// Mean predicted Q(s_t, a_t).
    pub mean_q: f64,
    /// Mean Monte-Carlo return gamma^(T-1-t) * success.
    pub mean_return: f64,
    /// Mean squared error of Q against the return.
    pub mse: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Calibration {
    pub trajectories: u64,
    pub transitions: u64,
    /// True when the dataset is not the one the checkpoint trained on (run.json's).
    pub held_out: bool,
    /// Q scored as the policy scores it: the mean logit over the four mirrors of (s, a) when
    /// the acting's `act.mirror_average` is on, the plain network's otherwise.
    pub mirror_average: bool,
    pub gamma: f32,
    pub by_timestep: Vec<CalibrationRow>,
    pub mean_q: f64,
    pub mean_return: f64,
    pub mse: f64,
    /// Area under the ROC curve of Q at the final step, successes against failures;
    /// null when one class is empty.
    pub terminal_auc: Option<f64>,
    pub terminal_successes: u64,
    pub terminal_failures: u64,
}

/// Mean Q (probability) of three actions on the same evaluation states.
#[derive(Clone, Debug, Serialize)]
pub struct ActionValues {
    pub states: u64,
    pub q_expert: f64,
    pub q_behaviour: f64,
    pub q_greedy: f64,
    /// Fraction of states where the expert's action scores above the maximiser's pick: the
    /// search missed a better action that exists.
    pub expert_above_greedy: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Behaviour {
    pub actor: Actor,
    pub episodes: u64,
    pub successes: u64,
    pub gsr: f64,
    pub mean_length: f64,
    /// Episodes that reached t_max without descending to the closing height.
    pub timeout_rate: f64,
    /// Mean dz and |dphi| of the actions taken (in [-1, 1] units).
    pub mean_dz: f64,
    pub mean_abs_dphi: f64,
    pub mean_abs_phi_at_close: f64,
    /// |phi| at closing in 8 bins of pi/8 over [0, pi].
    pub abs_phi_at_close_hist: Vec<u64>,
    /// Episodes by outcome, one key each (the counts sum to the episodes): "success",
    /// "timeout_success" (the forced close at t_max held the object), "timeout" (a failed
    /// forced close), or the grasp condition that failed (`sim::model::GraspFailure`:
    /// finger_on_object, not_between_fingers, off_centre, too_shallow, too_narrow, slipped).
    pub outcomes: std::collections::BTreeMap<String, u64>,
    /// (successes, episodes) by the kind of the scene's first object.
    pub by_kind: std::collections::BTreeMap<String, (u64, u64)>,
    /// Boxes and capsules by how far the jaw had to turn from its start pose to grasp the
    /// object across its narrow side (`sim::model::required_rotation`, radians).
    pub by_required_rotation: Vec<RotationBin>,
}

#[derive(Clone, Debug, Serialize)]
pub struct RotationBin {
    pub from: f64,
    pub to: f64,
    pub successes: u64,
    pub episodes: u64,
}

#[derive(Clone, Debug, Serialize)]
pub struct DiagnoseReport {
    pub command: &'static str,
    pub checkpoint: String,
    pub dataset: String,
    pub iteration: u64,
    pub objects: ObjectSet,
    /// The greedy policy's `[act]` as it acted here (the checkpoint's, with the flags).
    pub act: super::qtopt::ActConfig,
    pub calibration: Calibration,
    pub action_values: ActionValues,
    pub behaviour: Behaviour,
    pub files: Vec<String>,
}

impl fmt::Display for DiagnoseReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let c = &self.calibration;
        writeln!(
            f,
            "checkpoint {} (iteration {}), dataset {}{}",
            self.checkpoint,
            self.iteration,
            self.dataset,
            if c.held_out {
                ""
            } else {
                " (the training data: not held out)"
            }
        )?;
        writeln!(
            f,
            "Q calibration on {} trajectories ({} transitions{}): mean Q {:.3} vs MC return {:.3}, MSE {:.4}",
            c.trajectories,
            c.transitions,
            if c.mirror_average {
                ", mirror-averaged Q"
            } else {
                ""
            },
            c.mean_q,
            c.mean_return,
            c.mse
        )?;
        writeln!(f, "   t      n   mean Q   return")?;
        for r in &c.by_timestep {
            writeln!(
                f,
                "  {:2} {:6}   {:.3}    {:.3}",
                r.t, r.n, r.mean_q, r.mean_return
            )?;
        }
        match c.terminal_auc {
            Some(a) => writeln!(
                f,
                "terminal AUC {a:.3} ({} successes, {} failures)",
                c.terminal_successes, c.terminal_failures
            )?,
            None => writeln!(f, "terminal AUC: n/a (one class is empty)")?,
        }
        let a = &self.action_values;
        writeln!(
            f,
            "on {} evaluation states ({:?} objects): Q(expert) {:.3}, Q(behaviour) {:.3}, Q(greedy) {:.3}; expert above greedy in {:.0}%",
            a.states,
            self.objects,
            a.q_expert,
            a.q_behaviour,
            a.q_greedy,
            100.0 * a.expert_above_greedy
        )?;
        let b = &self.behaviour;
        writeln!(
            f,
            "{:?} episodes: GSR {:.3} ({}/{}), mean length {:.2}, timeouts {:.0}%, mean dz {:.3}, mean |dphi| {:.3}, mean |phi| at closing {:.3}",
            b.actor,
            b.gsr,
            b.successes,
            b.episodes,
            b.mean_length,
            100.0 * b.timeout_rate,
            b.mean_dz,
            b.mean_abs_dphi,
            b.mean_abs_phi_at_close
        )?;
        let o: Vec<String> = b.outcomes.iter().map(|(k, v)| format!("{k} {v}")).collect();
        writeln!(f, "outcomes: {}", o.join(", "))?;
        let k: Vec<String> = b
            .by_kind
            .iter()
            .map(|(k, (s, n))| format!("{k} {s}/{n}"))
            .collect();
        writeln!(f, "success by object kind: {}", k.join(", "))?;
        let r: Vec<String> = b
            .by_required_rotation
            .iter()
            .map(|r| {
                format!(
                    "{:.1}-{:.1} rad {}/{}",
                    r.from, r.to, r.successes, r.episodes
                )
            })
            .collect();
        writeln!(
            f,
            "boxes and capsules by the rotation they needed: {}",
            r.join(", ")
        )?;
        write!(f, "files: {}", self.files.join(", "))
    }
}

/// Area under the ROC curve (Mann-Whitney U / (n+ n-)), ties counted one half.
pub fn auc(pos: &[f64], neg: &[f64]) -> Option<f64> {
    if pos.is_empty() || neg.is_empty() {
        return None;
    }
    let mut all: Vec<(f64, bool)> = pos
        .iter()
        .map(|&v| (v, true))
        .chain(neg.iter().map(|&v| (v, false)))
        .collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0));
    // average ranks over ties
    let mut rank_sum_pos = 0.0;
    let mut i = 0;
    while i < all.len() {
        let mut j = i;
        while j + 1 < all.len() && all[j + 1].0 == all[i].0 {
            j += 1;
        }
        let r = 0.5 * ((i + 1) + (j + 1)) as f64;
        rank_sum_pos += r * all[i..=j].iter().filter(|x| x.1).count() as f64;
        i = j + 1;
    }
    let (np, nn) = (pos.len() as f64, neg.len() as f64);
    Some((rank_sum_pos - np * (np + 1.0) / 2.0) / (np * nn))
}

fn to_vec(t: Tensor<1>) -> Result<Vec<f32>> {
    t.into_data()
        .try_into_vec::<f32>()
        .map_err(|e| Error::Other(format!("{e:?}")))
}

/// Q calibration on `k` whole trajectories drawn (seeded) from `data`, against returns
/// discounted by `file`'s gamma, Q scored as the policy scores it (`file`'s
/// `act.mirror_average`: [`super::eval::Scorer`]'s mirror mean).
fn calibration(
    net: &QNet,
    file: &TrainFile,
    data: &DatasetReader,
    k: usize,
    t_max: u32,
    seed: u64,
    dev: &Device,
) -> Result<Calibration> {
    use rand::SeedableRng;
    use rand::seq::SliceRandom;
    let (gamma, mirror_average) = (file.train.gamma, file.act.mirror_average);
    let trajs = data.trajectories(); // (id, len, success), in transition order
    let mut starts = Vec::with_capacity(trajs.len());
    let mut acc = 0u64;
    for &(_, len, _) in &trajs {
        starts.push(acc);
        acc += len as u64;
    }
    let mut order: Vec<usize> = (0..trajs.len()).collect();
    order.shuffle(&mut rand::rngs::StdRng::seed_from_u64(seed));
    order.truncate(k.min(trajs.len()));
    // (global transition index, t, T, success)
    let mut rows: Vec<(u64, u32, u32, bool)> = Vec::new();
    for &j in &order {
        let (_, len, succ) = trajs[j];
        for t in 0..len as u32 {
            rows.push((starts[j] + t as u64, t, len as u32, succ != 0));
        }
    }
    let mut q = Vec::with_capacity(rows.len());
    for chunk in rows.chunks(256) {
        let idx: Vec<u64> = chunk.iter().map(|r| r.0).collect();
        let b = data.gather(&idx);
        // the stored timestep must be the one we derived: trajectories are contiguous
        for (r, &ts) in chunk.iter().zip(&b.timestep) {
            if ts as u32 != r.1 {
                return Err(Error::Other(format!(
                    "{}: transition {} has timestep {ts}, expected {} (trajectories not contiguous)",
                    data.dir.display(),
                    r.0,
                    r.1
                )));
            }
        }
        let bt = b.into_tensors(dev);
        let tt = bt.timestep.clone().div_scalar(t_max as f32);
        let n = idx.len();
        let scorer = super::eval::Scorer::new(net, bt.obs, tt, mirror_average);
        let logits = scorer.score(bt.action.unsqueeze_dim(1)); // [n, 1]
        q.extend(to_vec(sigmoid(logits.reshape([n])))?);
    }
    let mut by = vec![(0u64, 0f64, 0f64, 0f64); t_max as usize];
    let (mut pos, mut neg) = (Vec::new(), Vec::new());
    let (mut sq, mut sg, mut se) = (0f64, 0f64, 0f64);
    for (r, &qv) in rows.iter().zip(&q) {
        let g = if r.3 {
            (gamma as f64).powi((r.2 - 1 - r.1) as i32)
        } else {
            0.0
        };
        let qv = qv as f64;
        let e = &mut by[(r.1 as usize).min(t_max as usize - 1)];
        e.0 += 1;
        e.1 += qv;
        e.2 += g;
        e.3 += (qv - g) * (qv - g);
        sq += qv;
        sg += g;
        se += (qv - g) * (qv - g);
        if r.1 + 1 == r.2 {
            if r.3 { pos.push(qv) } else { neg.push(qv) }
        }
    }
    let n = rows.len().max(1) as f64;
    Ok(Calibration {
        trajectories: order.len() as u64,
        transitions: rows.len() as u64,
        held_out: true,
        mirror_average,
        gamma,
        by_timestep: by
            .iter()
            .enumerate()
            .filter(|(_, e)| e.0 > 0)
            .map(|(t, e)| CalibrationRow {
                t: t as u32,
                n: e.0,
                mean_q: e.1 / e.0 as f64,
                mean_return: e.2 / e.0 as f64,
                mse: e.3 / e.0 as f64,
            })
            .collect(),
        mean_q: sq / n,
        mean_return: sg / n,
        mse: se / n,
        terminal_auc: auc(&pos, &neg),
        terminal_successes: pos.len() as u64,
        terminal_failures: neg.len() as u64,
    })
}

fn kind_name(k: u32) -> &'static str {
    match k {
        crate::sim::KIND_BOX => "box",
        crate::sim::KIND_CYLINDER => "cylinder",
        crate::sim::KIND_SPHERE => "sphere",
        _ => "capsule",
    }
}

fn object_json(o: &Object) -> serde_json::Value {
    serde_json::json!({
        "kind": kind_name(o.kind), "x": o.x, "y": o.y, "yaw": o.yaw,
        "size": [o.sa, o.sb, o.sc], "top": o.top,
    })
}

/// What [`episodes`] counts over the steps and closes of its episodes.
#[derive(Default)]
struct Tally {
    outcomes: std::collections::BTreeMap<String, u64>,
    by_kind: std::collections::BTreeMap<String, (u64, u64)>,
    by_rot: [(u64, u64); 4],
    /// Sums of Q at the expert's, the behaviour's and the greedy action, over `states`.
    q: [f64; 3],
    above: u64,
    states: u64,
    dz: f64,
    dphi: f64,
    succ: u64,
    len_sum: u64,
    timeouts: u64,
    phi_sum: f64,
    hist: [u64; 8],
}

impl Tally {
    /// One state of a running episode: `qv` its Q at (expert, behaviour, greedy), `taken`
    /// the action the actor took.
    fn state(&mut self, qv: &[f32], taken: &[f32; 4]) {
        self.states += 1;
        for (sum, v) in self.q.iter_mut().zip(qv) {
            *sum += *v as f64;
        }
        self.above += (qv[0] > qv[2]) as u64;
        self.dz += taken[2] as f64;
        self.dphi += taken[3].abs() as f64;
    }

    /// Env `i`'s episode just closed: its outcome (and why), counted; returns its record.
    fn close(&mut self, sim: &CpuSim, i: usize, start_rot: f64) -> serde_json::Value {
        let p = &sim.params;
        let no = p.n_objects as usize;
        let st = &sim.states[i];
        let ok = sim.info[i].success != 0;
        let objs = &sim.objs[i * OBJ_SLOTS..i * OBJ_SLOTS + no];
        // closed by the step limit: neither at grasp height nor on palm contact
        let palm =
            p.close_on_palm != 0 && st.z <= model::palm_floor(p, objs, st.x, st.y, st.phi) + 1e-6;
        let timeout = st.t >= p.t_max && st.z > p.grasp_z + 1e-6 && !palm;
        self.succ += ok as u64;
        self.len_sum += st.t as u64;
        self.timeouts += timeout as u64;
        let slip = crate::rng::draw_unit(
            model::key_of(p, i as u32, st.episode),
            crate::rng::DRAW_GRASP,
        );
        let why = if timeout {
            if ok { "timeout_success" } else { "timeout" }.to_string()
        } else {
            match model::grasp_failure(p, st, objs, slip) {
                None => "success".to_string(),
                Some(f) => serde_json::to_value(f)
                    .expect("json")
                    .as_str()
                    .unwrap_or("?")
                    .to_string(),
            }
        };
        *self.outcomes.entry(why.clone()).or_insert(0) += 1;
        // success by object kind, and by the rotation the start pose needed (elongated kinds)
        if let Some(o) = objs.first() {
            let e = self
                .by_kind
                .entry(kind_name(o.kind).to_string())
                .or_insert((0, 0));
            e.0 += ok as u64;
            e.1 += 1;
            if o.kind == crate::sim::KIND_BOX || o.kind == crate::sim::KIND_CAPSULE {
                let k = ((start_rot / 0.4) as usize).min(3);
                self.by_rot[k].0 += ok as u64;
                self.by_rot[k].1 += 1;
            }
        }
        let ap = st.phi.abs() as f64;
        self.phi_sum += ap;
        self.hist[((ap / (std::f64::consts::PI / 8.0)) as usize).min(7)] += 1;
        serde_json::json!({
            "pose": [st.x, st.y, st.z, st.phi], "success": ok, "length": st.t,
            "timeout": timeout, "outcome": why,
        })
    }

    fn finish(self, actor: Actor, n: u32) -> (ActionValues, Behaviour) {
        let sn = self.states.max(1) as f64;
        let ne = n as f64;
        let rot = |k: usize, (s, n): (u64, u64)| RotationBin {
            from: 0.4 * k as f64,
            to: if k == 3 {
                std::f64::consts::FRAC_PI_2
            } else {
                0.4 * (k + 1) as f64
            },
            successes: s,
            episodes: n,
        };
        (
            ActionValues {
                states: self.states,
                q_expert: self.q[0] / sn,
                q_behaviour: self.q[1] / sn,
                q_greedy: self.q[2] / sn,
                expert_above_greedy: self.above as f64 / sn,
            },
            Behaviour {
                actor,
                episodes: n as u64,
                successes: self.succ,
                gsr: self.succ as f64 / ne,
                mean_length: self.len_sum as f64 / ne,
                timeout_rate: self.timeouts as f64 / ne,
                mean_dz: self.dz / self.states.max(1) as f64,
                mean_abs_dphi: self.dphi / self.states.max(1) as f64,
                mean_abs_phi_at_close: self.phi_sum / ne,
                abs_phi_at_close_hist: self.hist.to_vec(),
                outcomes: self.outcomes,
                by_kind: self.by_kind,
                by_required_rotation: self
                    .by_rot
                    .iter()
                    .enumerate()
                    .map(|(k, &b)| rot(k, b))
                    .collect(),
            },
        )
    }
}

/// The actions at step `t` of every env: (expert, behaviour, greedy) each [N] x 4, and the
/// network's Q at the three, [N, 3] flattened.
#[allow(clippy::type_complexity)]
fn step_actions(
    q: &QtOpt,
    net: &QNet,
    sim: &CpuSim,
    t: u32,
    seed: u64,
    dev: &Device,
) -> Result<([Vec<[f32; 4]>; 3], Vec<f32>)> {
    let p = &sim.params;
    let (nn, res, no) = (
        sim.states.len(),
        p.resolution as usize,
        p.n_objects as usize,
    );
    let ids: Vec<u32> = (0..nn as u32).collect();
    let obs = Tensor::<4>::from_data(TensorData::new(sim.obs.clone(), [nn, 4, res, res]), dev);
    let tt = Tensor::<1>::full([nn], t as f32 / p.t_max as f32, dev);
    // the policy's own scoring (plain, or act.mirror_average)
    let s = super::eval::Scorer::new(net, obs, tt, q.file.act.mirror_average);
    let greedy = q
        .act_maxi
        .search(seed ^ ((t as u64) << 40), &ids, dev, |x| s.score(x))
        .action; // [N, 4]
    let g: Vec<f32> = greedy
        .clone()
        .into_data()
        .try_into_vec::<f32>()
        .map_err(|e| Error::Other(format!("{e:?}")))?;
    let behaviour = sim.policy_actions();
    let expert: Vec<[f32; 4]> = (0..nn)
        .map(|i| {
            let mut st = sim.states[i];
            st.policy = POLICY_EXPERT;
            model::policy_action(
                p,
                i as u32,
                &st,
                &sim.objs[i * OBJ_SLOTS..i * OBJ_SLOTS + no],
            )
        })
        .collect();
    let flat = |v: &[[f32; 4]]| v.iter().flatten().copied().collect::<Vec<f32>>();
    let three = Tensor::cat(
        vec![
            Tensor::<2>::from_data(TensorData::new(flat(&expert), [nn, 4]), dev)
                .reshape([nn, 1, 4]),
            Tensor::<2>::from_data(TensorData::new(flat(&behaviour), [nn, 4]), dev)
                .reshape([nn, 1, 4]),
            greedy.reshape([nn, 1, 4]),
        ],
        1,
    ); // [N, 3, 4]
    let qv: Vec<f32> = sigmoid(s.score(three))
        .into_data()
        .try_into_vec::<f32>()
        .map_err(|e| Error::Other(format!("{e:?}")))?; // [N, 3]
    let g = g.chunks(4).map(|c| [c[0], c[1], c[2], c[3]]).collect();
    Ok(([expert, behaviour, g], qv))
}

/// Episodes in the simulator: action values, behaviour statistics and the episode dump.
#[allow(clippy::too_many_arguments)]
fn episodes(
    q: &QtOpt,
    net: &QNet,
    setup: &SimSetup,
    n: u32,
    actor: Actor,
    seed: u64,
    dump: &Path,
    dev: &Device,
) -> Result<(ActionValues, Behaviour)> {
    let mut s = setup.clone();
    s.auto_reset = false;
    s.render = true;
    s.validate(n)?;
    let mut sim = CpuSim::new(&s, n);
    let nn = n as usize;
    let no = sim.params.n_objects as usize;
    let mut steps: Vec<Vec<serde_json::Value>> = vec![Vec::new(); nn];
    let scenes: Vec<Vec<serde_json::Value>> = (0..nn)
        .map(|i| {
            sim.objs[i * OBJ_SLOTS..i * OBJ_SLOTS + no]
                .iter()
                .map(object_json)
                .collect()
        })
        .collect();
    // the rotation each scene's first object needs from the start pose
    let start_rot: Vec<f64> = (0..nn)
        .map(|i| model::required_rotation(&sim.objs[i * OBJ_SLOTS], sim.states[i].phi) as f64)
        .collect();
    let mut tally = Tally::default();
    let mut ended: Vec<Option<serde_json::Value>> = vec![None; nn];
    for t in 0..sim.params.t_max {
        let ([expert, behaviour, greedy], qv) = step_actions(q, net, &sim, t, seed, dev)?;
        let taken: Vec<[f32; 4]> = match actor {
            Actor::Greedy => greedy,
            Actor::Behaviour => behaviour,
            Actor::Expert => expert,
        };
        for i in 0..nn {
            if ended[i].is_some() {
                continue;
            }
            let st = &sim.states[i];
            let qi = &qv[3 * i..3 * i + 3];
            tally.state(qi, &taken[i]);
            steps[i].push(serde_json::json!({
                "t": t, "pose": [st.x, st.y, st.z, st.phi], "action": taken[i],
                "q_expert": qi[0], "q_behaviour": qi[1], "q_greedy": qi[2],
            }));
        }
        sim.step(&taken);
        for (i, end) in ended.iter_mut().enumerate() {
            if end.is_none() && sim.info[i].done != 0 {
                *end = Some(tally.close(&sim, i, start_rot[i]));
            }
        }
    }
    // the episode dump, one JSON object per line, written whole or not at all
    let mut text = String::new();
    for i in 0..nn {
        let line = serde_json::json!({
            "env": setup.env_base as u64 + i as u64, "seed": setup.seed,
            "action_frame": setup.sim.action_frame, "objects": scenes[i], "steps": steps[i],
            "close": ended[i],
        });
        text.push_str(&line.to_string());
        text.push('\n');
    }
    write_atomic(dump, text.as_bytes())?;
    Ok(tally.finish(actor, n))
}

fn plot_calibration(path: &Path, c: &Calibration) -> Result<()> {
    use crate::plot::{Frame, line, unit_chart};
    use plotters::style::{BLUE, Color, RED};
    let tmax = c.by_timestep.iter().map(|r| r.t).max().unwrap_or(0) as f64 + 1.0;
    let caption = format!(
        "Q calibration ({} trajectories{}), terminal AUC {}",
        c.trajectories,
        if c.held_out {
            ", held out"
        } else {
            ", training data"
        },
        c.terminal_auc
            .map_or("n/a".to_string(), |a| format!("{a:.3}"))
    );
    let frame = Frame {
        size: (800, 500),
        caption: &caption,
        caption_font: 20,
        x: -0.5..tmax - 0.5,
        x_desc: "timestep t",
        y_desc: "mean over transitions",
    };
    unit_chart(path, &frame, |chart| {
        let rows = &c.by_timestep;
        line(
            chart,
            rows.iter().map(|r| (r.t as f64, r.mean_q)),
            BLUE.to_rgba(),
            "predicted Q(s_t, a_t)".into(),
        )?;
        line(
            chart,
            rows.iter().map(|r| (r.t as f64, r.mean_return)),
            RED.to_rgba(),
            "MC return gamma^(T-1-t) success".into(),
        )
    })
}

/// `grasplab diagnose`: the report, also written to OUT/diagnose.json.
pub fn diagnose(opts: &DiagnoseOpts, ctx: &Option<Arc<GpuContext>>) -> Result<DiagnoseReport> {
    crate::config::check_range_u("trajectories", opts.trajectories as u32, 1, 100_000)?;
    crate::config::check_range_u("episodes", opts.episodes, 1, 65_536)?;
    let data = DatasetReader::open(&opts.dataset)?;
    let mut sim = data.sim.clone();
    let dev = burn_device(ctx)?;
    let (mut q, dir) = super::qtopt::load_checkpoint(&opts.checkpoint, &sim, &dev)?;
    let flags = opts.search.act();
    if flags != Default::default() {
        q.set_act(q.file.act.overridden_by(flags))?;
    }
    let net = q.policy_net();
    let mut cal = calibration(
        &net,
        &q.file,
        &data,
        opts.trajectories,
        sim.t_max,
        opts.seed,
        &dev,
    )?;
    // held out unless the run's own dataset: run.json sits two levels above a checkpoint
    let trained_on = super::run::RunInfo::find(&dir)?.map(|r| r.dataset);
    if let Some(d) = trained_on {
        let canon = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
        cal.held_out = canon(&d) != canon(&opts.dataset);
    }
    sim.objects = opts.objects;
    // the data's behaviour policy (a learned policy's data: the heuristic random one)
    let policy = data
        .manifest
        .spec
        .behaviour_policy()
        .unwrap_or(PolicyKind::Random);
    let mut setup = SimSetup::new(sim, policy, opts.seed);
    setup.policy_cfg = data.manifest.spec.policy_cfg.clone();
    setup.env_base = EVAL_ENV_BASE;
    ensure_dir(&opts.out)?;
    let dump = opts.out.join("episodes.jsonl");
    let (av, beh) = episodes(
        &q,
        &net,
        &setup,
        opts.episodes,
        opts.actor,
        opts.seed,
        &dump,
        &dev,
    )?;
    let png = opts.out.join("calibration.png");
    plot_calibration(&png, &cal)?;
    let report = DiagnoseReport {
        command: "diagnose",
        checkpoint: dir.display().to_string(),
        dataset: opts.dataset.display().to_string(),
        iteration: q.iteration,
        objects: opts.objects,
        act: q.file.act,
        calibration: cal,
        action_values: av,
        behaviour: beh,
        files: vec![
            opts.out.join("diagnose.json").display().to_string(),
            png.display().to_string(),
            dump.display().to_string(),
        ],
    };
    write_atomic(
        &opts.out.join("diagnose.json"),
        serde_json::to_string_pretty(&report)
            .expect("json")
            .as_bytes(),
    )?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::auc;

    #[test]
    fn auc_known_answers() {
        assert_eq!(auc(&[0.9, 0.8], &[0.1, 0.2]), Some(1.0));
        assert_eq!(auc(&[0.1], &[0.9]), Some(0.0));
        assert_eq!(auc(&[0.5], &[0.5]), Some(0.5));
        // one of 2 x 2 pairs misordered
        assert_eq!(auc(&[0.9, 0.3], &[0.1, 0.5]), Some(0.75));
        assert_eq!(auc(&[], &[0.5]), None);
    }
}
