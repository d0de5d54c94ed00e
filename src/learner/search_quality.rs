//! `search-quality`: how close each maximiser comes to the maximum of a trained Q-network.
//!
//! The paper credits QT-Opt(PSO)'s lead over QT-Opt(CEM) to "the superior optimization
//! capabilities of the PSO algorithm". This measures that optimisation by itself, on one
//! checkpoint and apart from what it does to learning. CEM and PSO search the same network,
//! at the same states, with the same budget. Each pick's Q is compared with the best Q that
//! any search found at that state. That best comes from both maximisers at a large budget
//! (`--reference-population` x `--reference-iterations`), and from every pick below.
//!
//! Two searches, as the learner runs them:
//! - **training**: the Bellman target's search. The checkpoint's `[cem]` / `[pso]` (128
//!   evaluations in the shipped configs) on the target network's logits at the s' of sampled
//!   transitions (its running BatchNorm statistics, or the batch's with
//!   `train.target_bn = "batch"`).
//! - **acting**: the greedy policy's search. The `[act]` budget and scoring (mirror average
//!   included) on the policy network at the sampled states s, for each maximiser. The CEM
//!   search has no dz prior; PSO keeps the checkpoint's `act.dz_down_fraction`. With
//!   `--episodes`, each maximiser also acts in the simulator on train objects (the seed of
//!   the run's own evaluations, so its first `train.eval_episodes` episodes are the scenes of
//!   every evaluation point of its training). Its success
//!   rate then comes from the same network, so the table separates what the maximiser does
//!   when acting from what it did to training.
//!
//! Q is compared as probabilities, sigmoid(logit); with the mirror average, as the
//! sigmoid of the mean logit, which is what the policy maximises. Every search is keyed by
//! the state's index (`ids`), so the states' grouping into batches (`CHUNK`) changes no pick.

use super::maximizer::{Maximizer, MaximizerKind};
use super::qtopt::{QtOpt, TargetBn, TrainFile};
use super::transfer::read;
use crate::error::{Error, Result};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::ops::Range;

/// States per search call: bounds the candidate tensors of the reference search
/// ([CHUNK, K, 4], and with the mirror average 4 CHUNK K head rows).
pub const CHUNK: usize = 32;

/// A pick's probability within this of the best found counts as at the best.
pub const NEAR: f64 = 0.01;

/// One maximiser in one of the two searches.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SearchRow {
    /// "training" or "acting".
    pub search: String,
    pub maximizer: MaximizerKind,
    /// CEM population or PSO particles.
    pub population: usize,
    pub iterations: usize,
    /// Q evaluations per state (population x iterations).
    pub evaluations: usize,
    /// PSO: the fraction of particles started at dz = -1; CEM: whether its mean starts there.
    pub dz_prior: String,
    /// Mean over the states of sigmoid(the pick's score).
    pub mean_q: f64,
    /// Mean over the states of the best found's Q minus the pick's (>= 0).
    pub mean_gap: f64,
    /// The fraction of states where the pick is within [`NEAR`] of the best found.
    pub near_best: f64,
    /// Wall time of the search per state, ms (one thread of this machine: a cost, not a speed
    /// figure).
    pub ms_per_state: f64,
    /// Acting only, with `--episodes`: the greedy policy acting with this maximiser.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gsr: Option<Success>,
}

/// A success rate in the simulator.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Success {
    pub episodes: u64,
    pub successes: u64,
    pub gsr: f64,
    /// Wilson 95% interval.
    pub ci95: (f64, f64),
    /// Mean steps an episode.
    pub mean_length: f64,
}

/// PSO's pick against CEM's at equal budget, per state, in one search.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Versus {
    pub search: String,
    /// The fraction of states where PSO's pick scores above CEM's, and below it.
    pub pso_above_cem: f64,
    pub cem_above_pso: f64,
    /// Mean over the states of PSO's minus CEM's Q.
    pub mean_q_difference: f64,
    /// Mean Euclidean distance between the two picks in the action box [-1, 1]^4.
    pub mean_action_distance: f64,
    /// Mean Q of the best found (the reference the gaps are taken from).
    pub best_mean_q: f64,
    /// The reference searches' evaluations per state (each maximiser).
    pub reference_evaluations: usize,
}

/// `search-quality`'s report (also its record, with `--record`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SearchQuality {
    pub command: String,
    pub checkpoint: std::path::PathBuf,
    /// The checkpoint's training iteration.
    pub iteration: u64,
    /// The maximiser its training searches used (`train.maximizer`).
    pub trained_with: MaximizerKind,
    pub cql_alpha: f32,
    pub dataset: std::path::PathBuf,
    pub dataset_manifest_crc32: String,
    pub states: usize,
    pub seed: u64,
    pub rows: Vec<SearchRow>,
    pub versus: Vec<Versus>,
    pub machine: crate::experiment::Machine,
    pub commit: String,
}

impl std::fmt::Display for SearchQuality {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} (iteration {}, trained with {:?}), {} states of {}",
            self.checkpoint.display(),
            self.iteration,
            self.trained_with,
            self.states,
            self.dataset.display()
        )?;
        for r in &self.rows {
            write!(
                f,
                "\n{:<8} {:?} {}x{}: mean Q {:.4}, gap to the best found {:.4}, within {NEAR} of it on {:.0}% of states, {:.2} ms/state{}",
                r.search,
                r.maximizer,
                r.population,
                r.iterations,
                r.mean_q,
                r.mean_gap,
                100.0 * r.near_best,
                r.ms_per_state,
                r.gsr.as_ref().map_or(String::new(), |s| format!(
                    "; acting GSR {:.3} [{:.3}, {:.3}] over {} episodes",
                    s.gsr, s.ci95.0, s.ci95.1, s.episodes
                ))
            )?;
        }
        for v in &self.versus {
            write!(
                f,
                "\n{:<8} PSO above CEM on {:.0}% of states, below on {:.0}%; mean Q difference {:+.4}; picks {:.3} apart; best found {:.4}",
                v.search,
                100.0 * v.pso_above_cem,
                100.0 * v.cem_above_pso,
                v.mean_q_difference,
                v.mean_action_distance,
                v.best_mean_q
            )?;
        }
        Ok(())
    }
}

/// What one maximiser picked at each state: its score (logit) and action.
#[derive(Clone, Debug, PartialEq)]
pub struct Found {
    pub value: Vec<f32>,
    pub action: Vec<[f32; 4]>,
    pub seconds: f64,
}

/// `maxi` at states `0..n`, [`CHUNK`]-sized groups at a time (`chunk`), each search keyed
/// by its state's index. `score(states, x)` scores candidates x [m, K, 4] at those states.
pub fn search_states(
    maxi: &Maximizer,
    seed: u64,
    n: usize,
    chunk: usize,
    dev: &Device,
    score: &dyn Fn(Range<usize>, Tensor<3>) -> Tensor<2>,
) -> Result<Found> {
    let start = std::time::Instant::now();
    let (mut value, mut action) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for lo in (0..n).step_by(chunk.max(1)) {
        let r = lo..(lo + chunk.max(1)).min(n);
        let ids: Vec<u32> = r.clone().map(|i| i as u32).collect();
        let s = maxi.search(seed, &ids, dev, |x| score(r.clone(), x));
        let host = |t: Tensor<1>| {
            read(t)
                .try_into_vec::<f32>()
                .map_err(|e| Error::Other(format!("{e:?}")))
        };
        value.extend(host(s.value)?);
        action.extend(crate::action_log::quads(&host(
            s.action.reshape([r.len() * 4]),
        )?));
    }
    Ok(Found {
        value,
        action,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The best score found at each state over `all` (the reference of the gaps).
pub fn best_of(all: &[&Found]) -> Vec<f32> {
    let n = all.first().map_or(0, |f| f.value.len());
    (0..n)
        .map(|i| {
            all.iter()
                .map(|f| f.value[i])
                .fold(f32::NEG_INFINITY, f32::max)
        })
        .collect()
}

fn prob(logit: f32) -> f64 {
    1.0 / (1.0 + (-(logit as f64)).exp())
}

/// (mean Q, mean gap to `best`, fraction within [`NEAR`] of it) of `f`'s picks, in
/// probabilities.
pub fn gaps(f: &Found, best: &[f32]) -> (f64, f64, f64) {
    let n = f.value.len().max(1) as f64;
    let mut sums = (0.0, 0.0, 0.0);
    for (&v, &b) in f.value.iter().zip(best) {
        let gap = prob(b) - prob(v);
        sums.0 += prob(v);
        sums.1 += gap;
        sums.2 += f64::from(u8::from(gap <= NEAR));
    }
    (sums.0 / n, sums.1 / n, sums.2 / n)
}

/// PSO's picks against CEM's, state by state.
pub fn versus(search: &str, pso: &Found, cem: &Found, best: &[f32], reference: usize) -> Versus {
    let n = pso.value.len().max(1) as f64;
    let (mut above, mut below, mut diff, mut dist, mut top) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (i, &top_i) in best.iter().enumerate().take(pso.value.len()) {
        let (p, c) = (pso.value[i], cem.value[i]);
        above += f64::from(u8::from(p > c));
        below += f64::from(u8::from(p < c));
        diff += prob(p) - prob(c);
        let d2: f32 = (0..4)
            .map(|k| (pso.action[i][k] - cem.action[i][k]).powi(2))
            .sum();
        dist += f64::from(d2.sqrt());
        top += prob(top_i);
    }
    Versus {
        search: search.into(),
        pso_above_cem: above / n,
        cem_above_pso: below / n,
        mean_q_difference: diff / n,
        mean_action_distance: dist / n,
        best_mean_q: top / n,
        reference_evaluations: reference,
    }
}

/// The checkpoint's training search with maximiser `kind` (`[cem]` / `[pso]` as trained).
pub fn training_maximizer(file: &TrainFile, kind: MaximizerKind) -> Maximizer {
    Maximizer {
        kind,
        ..file.maximizer()
    }
}

/// The greedy policy's search with maximiser `kind` at the `[act]` budget. CEM takes no
/// `act.dz_down_fraction` (PSO's prior).
pub fn acting_maximizer(file: &TrainFile, kind: MaximizerKind) -> Result<Maximizer> {
    let mut f = file.clone();
    f.train.maximizer = kind;
    if kind == MaximizerKind::Cem {
        f.act.dz_down_fraction = None;
    }
    f.acting_maximizer()
}

/// Both maximisers at `population` x `iterations`, with no dz prior; CEM keeps the
/// checkpoint's ratio of elites to population.
pub fn reference_maximizers(
    file: &TrainFile,
    population: usize,
    iterations: usize,
) -> [Maximizer; 2] {
    let mut m = file.maximizer();
    let ratio = m.cem.elites as f64 / m.cem.population as f64;
    m.cem.population = population;
    m.cem.iterations = iterations;
    m.cem.elites = ((population as f64 * ratio).round() as usize).clamp(1, population - 1);
    m.cem.dz_down_mean = false;
    m.pso.particles = population;
    m.pso.iterations = iterations;
    m.pso.dz_down_fraction = 0.0;
    [
        Maximizer {
            kind: MaximizerKind::Cem,
            ..m.clone()
        },
        Maximizer {
            kind: MaximizerKind::Pso,
            ..m
        },
    ]
}

/// The rows of one search: CEM's and PSO's picks (`cem`, `pso`) and the references,
/// measured against the best of all four.
fn rows_of(
    search: &str,
    maxis: [&Maximizer; 2],
    picks: [&Found; 2],
    refs: [&Found; 2],
    reference_evaluations: usize,
) -> (Vec<SearchRow>, Versus) {
    let best = best_of(&[picks[0], picks[1], refs[0], refs[1]]);
    let rows = maxis
        .iter()
        .zip(picks)
        .map(|(m, f)| {
            let (mean_q, mean_gap, near_best) = gaps(f, &best);
            let (population, iterations, dz_prior) = match m.kind {
                MaximizerKind::Cem => (
                    m.cem.population,
                    m.cem.iterations,
                    if m.cem.dz_down_mean {
                        "mean at dz = -1"
                    } else {
                        "none"
                    }
                    .to_string(),
                ),
                MaximizerKind::Pso => (
                    m.pso.particles,
                    m.pso.iterations,
                    if m.pso.dz_down_fraction > 0.0 {
                        format!("{} of the particles at dz = -1", m.pso.dz_down_fraction)
                    } else {
                        "none".into()
                    },
                ),
            };
            SearchRow {
                search: search.into(),
                maximizer: m.kind,
                population,
                iterations,
                evaluations: m.budget(),
                dz_prior,
                mean_q,
                mean_gap,
                near_best,
                ms_per_state: 1e3 * f.seconds / f.value.len().max(1) as f64,
                gsr: None,
            }
        })
        .collect();
    let v = versus(search, picks[1], picks[0], &best, reference_evaluations);
    (rows, v)
}

/// The measurements of [`SearchQuality`] for a loaded checkpoint `q` at a batch of dataset
/// transitions: the training search at `next_obs`, the acting search at `obs` ([N, 4, H, W],
/// normalised timesteps `t` [N]). Returns the rows (training CEM, PSO; acting CEM, PSO), the
/// two comparisons and the acting maximisers (CEM, PSO) for the simulator runs.
pub fn measure(
    q: &QtOpt,
    b: &crate::dataset::BatchTensors,
    seed: u64,
    reference: (usize, usize),
) -> Result<(Vec<SearchRow>, Vec<Versus>, [Maximizer; 2])> {
    let file = &q.file;
    let dev = &q.dev;
    let [n, _, _, _] = b.obs.dims();
    let refs = reference_maximizers(file, reference.0, reference.1);
    let ref_evals = reference.0 * reference.1;
    let chunks = |obs: &Tensor<4>, t: &Tensor<1>| -> Vec<(Tensor<4>, Tensor<1>)> {
        (0..n)
            .step_by(CHUNK)
            .map(|lo| {
                let hi = (lo + CHUNK).min(n);
                (obs.clone().slice(lo..hi), t.clone().slice(lo..hi))
            })
            .collect()
    };
    let t_max = q.t_max;
    let kinds = [MaximizerKind::Cem, MaximizerKind::Pso];

    // the training search: plain logits of the target network at s'
    let tgt = match file.train.target_bn {
        TargetBn::Running => q.target.clone(),
        TargetBn::Batch => q.target.recalibrated(b.next_obs.clone()),
    };
    let t_next = b
        .timestep
        .clone()
        .add_scalar(file.train.nstep as f32)
        .div_scalar(t_max);
    let enc: Vec<Tensor<2>> = chunks(&b.next_obs, &t_next)
        .into_iter()
        .map(|(o, t)| tgt.encode(o, t))
        .collect();
    let score = |r: Range<usize>, x: Tensor<3>| tgt.head(enc[r.start / CHUNK].clone(), x);
    let train_m = kinds.map(|k| training_maximizer(file, k));
    let run = |m: &Maximizer, seed: u64, score: &dyn Fn(Range<usize>, Tensor<3>) -> Tensor<2>| {
        search_states(m, seed, n, CHUNK, dev, score)
    };
    let train_f = [
        run(&train_m[0], seed, &score)?,
        run(&train_m[1], seed, &score)?,
    ];
    let rs = seed ^ 0x5eed;
    let train_r = [run(&refs[0], rs, &score)?, run(&refs[1], rs, &score)?];
    let (mut rows, v_train) = rows_of(
        "training",
        [&train_m[0], &train_m[1]],
        [&train_f[0], &train_f[1]],
        [&train_r[0], &train_r[1]],
        ref_evals,
    );

    // the acting search: the policy's own scoring at s
    let net = q.policy_net();
    let t_now = b.timestep.clone().div_scalar(t_max);
    let scorers: Vec<super::eval::Scorer> = chunks(&b.obs, &t_now)
        .into_iter()
        .map(|(o, t)| super::eval::Scorer::new(&net, o, t, file.act.mirror_average))
        .collect();
    let score = |r: Range<usize>, x: Tensor<3>| scorers[r.start / CHUNK].score(x);
    let act_m = [
        acting_maximizer(file, kinds[0])?,
        acting_maximizer(file, kinds[1])?,
    ];
    let act_f = [run(&act_m[0], seed, &score)?, run(&act_m[1], seed, &score)?];
    let act_r = [run(&refs[0], rs, &score)?, run(&refs[1], rs, &score)?];
    let (act_rows, v_act) = rows_of(
        "acting",
        [&act_m[0], &act_m[1]],
        [&act_f[0], &act_f[1]],
        [&act_r[0], &act_r[1]],
        ref_evals,
    );
    rows.extend(act_rows);
    Ok((rows, vec![v_train, v_act], act_m))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::maximizer::{CemConfig, PsoConfig, neg_rastrigin};
    use burn::tensor::TensorData;

    fn dev() -> Device {
        Device::flex()
    }

    /// States whose maxima sit at known points: the shifted Rastrigin's centres.
    fn centres(n: usize, dev: &Device) -> Tensor<2> {
        let v: Vec<f32> = (0..n * 4)
            .map(|i| ((i * 37 % 101) as f32 / 101.0) * 1.6 - 0.8)
            .collect();
        Tensor::from_data(TensorData::new(v, [n, 4]), dev)
    }

    fn maxi(kind: MaximizerKind, population: usize, iterations: usize) -> Maximizer {
        Maximizer {
            kind,
            cem: CemConfig {
                population,
                iterations,
                elites: (population / 10).max(2),
                ..CemConfig::default()
            },
            pso: PsoConfig {
                particles: population,
                iterations,
                ..PsoConfig::default()
            },
        }
    }

    #[test]
    fn the_grouping_of_states_changes_no_pick() {
        let d = dev();
        let n = 13; // not a multiple of either chunk
        let c = centres(n, &d);
        let score = |r: Range<usize>, x: Tensor<3>| neg_rastrigin(x, c.clone().slice(r));
        for kind in [MaximizerKind::Cem, MaximizerKind::Pso] {
            let m = maxi(kind, 24, 3);
            let a = search_states(&m, 5, n, 3, &d, &score).unwrap();
            let b = search_states(&m, 5, n, 7, &d, &score).unwrap();
            assert_eq!((a.value, a.action), (b.value, b.action), "{kind:?}");
        }
    }

    #[test]
    fn a_large_search_finds_the_known_maxima_and_the_gaps_are_measured_from_the_best() {
        let d = dev();
        let n = 11;
        let c = centres(n, &d);
        // a concave quadratic, its maximum 0 at each state's centre
        let score = |r: Range<usize>, x: Tensor<3>| {
            let [m, k, _] = x.dims();
            let d = x - c.clone().slice(r).reshape([m, 1, 4]).expand([m, k, 4]);
            (d.clone() * d).sum_dim(2).reshape([m, k]).neg()
        };
        let small = search_states(&maxi(MaximizerKind::Cem, 8, 1), 1, n, 4, &d, &score).unwrap();
        let big = search_states(&maxi(MaximizerKind::Pso, 512, 24), 2, n, 4, &d, &score).unwrap();
        let best = best_of(&[&small, &big]);
        // nothing is found above the maximum, and the large swarm gets close to it
        assert!(best.iter().all(|&b| b <= 0.0 && b > -1e-3), "{best:?}");
        let (q, gap, near) = gaps(&small, &best);
        assert!(gap > 0.0 && q < prob(0.0) && near < 1.0, "{q} {gap} {near}");
        let (_, gap_big, _) = gaps(&big, &best);
        assert!(gap_big >= 0.0 && gap_big < gap, "{gap_big} against {gap}");
        // a search against itself: at the best everywhere, no state either way
        let (_, g0, near0) = gaps(&big, &best_of(&[&big]));
        assert_eq!((g0, near0), (0.0, 1.0));
        let v = versus("t", &big, &big, &best, 1);
        assert_eq!((v.pso_above_cem, v.cem_above_pso), (0.0, 0.0));
        assert_eq!((v.mean_q_difference, v.mean_action_distance), (0.0, 0.0));
        // the large swarm above the one-round population of 8 on most states
        let v = versus("t", &big, &small, &best, 1);
        assert!(
            v.pso_above_cem > 0.5 && v.mean_action_distance > 0.0,
            "{v:?}"
        );
    }
}
