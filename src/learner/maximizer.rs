//! Batched action maximisation over the box [-1, 1]^4: CEM (the QT-Opt baseline) and
//! PSO (the paper's section 5.3, equations 7-9).
//!
//! Both score the candidates of ALL states of a batch in ONE call of the scorer per
//! iteration (shape [B, K, 4] -> [B, K]; for the Q-network that is one forward of the
//! head on B * K rows). Everything stays on the device; the only transfer is one upload
//! of the search's random numbers before it starts. Those come from the counter-based
//! streams of `crate::rng`, keyed by (search seed, state id), so a state gets the same
//! search whether it is searched alone or in any batch.

use super::transfer::{upload, upload_as};
use crate::error::{Error, Result};
use crate::rng::{draw_normal, draw_unit, lowbias32};
use burn::tensor::{Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

/// Cross-entropy method (`[cem]` table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CemConfig {
    /// Samples per iteration, 2..=4096. Default 64 (QT-Opt).
    pub population: usize,
    /// Elites refitted per iteration, 1..population. Default 6 (QT-Opt).
    pub elites: usize,
    /// Iterations, 1..=64. Default 2 (QT-Opt).
    pub iterations: usize,
    /// Initial standard deviation, (0, 2]. Default 0.5 (dql_grasping).
    pub init_std: f32,
    /// Start the dz mean at -1 (dql_grasping's "mostly down" prior) instead of 0. Default false.
    pub dz_down_mean: bool,
    /// Floor on the refitted standard deviation, [0, 1]. Default 0.01.
    pub min_std: f32,
}

impl Default for CemConfig {
    fn default() -> Self {
        CemConfig {
            population: 64,
            elites: 6,
            iterations: 2,
            init_std: 0.5,
            dz_down_mean: false,
            min_std: 0.01,
        }
    }
}

/// How PSO keeps particles in the box.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Boundary {
    /// Clamp the position and zero that velocity component.
    Clamp,
    /// Reflect the position at the wall and flip that velocity component.
    Reflect,
}

/// Particle swarm optimisation (`[pso]` table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PsoConfig {
    /// Particles, 2..=4096. Default 16.
    pub particles: usize,
    /// Iterations (evaluations of the swarm), 1..=64. Default 8, so the budget
    /// particles x iterations = 128 equals CEM's default 64 x 2.
    pub iterations: usize,
    /// Initial inertia w0 in w = w0 exp(-rho k / K) (paper eq. 9), [0, 2]. Default 0.5.
    pub w0: f32,
    /// Inertia decay rho, [0, 10]. Default 0.81 (w falls to 0.44 w0 over the search).
    pub rho: f32,
    /// Individual learning factor c1, [0, 4]. Default 1.0.
    pub c1: f32,
    /// Social learning factor c2, [0, 4]. Default 1.0.
    pub c2: f32,
    /// Velocity clamp as a fraction of the range 2, (0, 1]. Default 0.25.
    pub vmax: f32,
    /// "clamp" or "reflect". Default "clamp".
    pub boundary: Boundary,
    /// The dz prior (dql_grasping's "mostly down"): this fraction of the particles starts
    /// with dz = -1 (the first round(fraction x particles)), the rest uniform, [0, 1].
    /// Default 0 (all uniform).
    pub dz_down_fraction: f32,
}

impl Default for PsoConfig {
    fn default() -> Self {
        // Chosen by a grid search at the budget of CEM's default (128 evaluations) on the
        // shifted 4-D Rastrigin (docs/learner.md); the paper does not publish its values.
        PsoConfig {
            particles: 16,
            iterations: 8,
            w0: 0.5,
            rho: 0.81,
            c1: 1.0,
            c2: 1.0,
            vmax: 0.25,
            boundary: Boundary::Clamp,
            dz_down_fraction: 0.0,
        }
    }
}

/// Which maximiser (`train.maximizer`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum MaximizerKind {
    Cem,
    Pso,
}

/// What a search returns.
pub struct SearchResult {
    /// [B, 4] the best action found per state.
    pub action: Tensor<2>,
    /// [B] its score.
    pub value: Tensor<1>,
    /// [B, K, 4] the final candidates (CEM: last population; PSO: personal bests).
    pub candidates: Tensor<3>,
    /// [B, K] their scores.
    pub candidate_values: Tensor<2>,
}

impl CemConfig {
    pub fn validate(&self) -> Result<()> {
        Error::check(
            "cem.population",
            (2..=4096).contains(&self.population),
            self.population,
            "2..=4096",
        )?;
        Error::check(
            "cem.elites",
            self.elites >= 1 && self.elites < self.population,
            self.elites,
            "1..population",
        )?;
        Error::check(
            "cem.iterations",
            (1..=64).contains(&self.iterations),
            self.iterations,
            "1..=64",
        )?;
        Error::check(
            "cem.init_std",
            self.init_std > 0.0 && self.init_std <= 2.0,
            self.init_std,
            "(0, 2]",
        )?;
        Error::check(
            "cem.min_std",
            (0.0..=1.0).contains(&self.min_std),
            self.min_std,
            "[0, 1]",
        )
    }
    pub fn budget(&self) -> usize {
        self.population * self.iterations
    }
}

impl PsoConfig {
    pub fn validate(&self) -> Result<()> {
        Error::check(
            "pso.particles",
            (2..=4096).contains(&self.particles),
            self.particles,
            "2..=4096",
        )?;
        Error::check(
            "pso.iterations",
            (1..=64).contains(&self.iterations),
            self.iterations,
            "1..=64",
        )?;
        Error::check("pso.w0", (0.0..=2.0).contains(&self.w0), self.w0, "[0, 2]")?;
        Error::check(
            "pso.rho",
            (0.0..=10.0).contains(&self.rho),
            self.rho,
            "[0, 10]",
        )?;
        Error::check("pso.c1", (0.0..=4.0).contains(&self.c1), self.c1, "[0, 4]")?;
        Error::check("pso.c2", (0.0..=4.0).contains(&self.c2), self.c2, "[0, 4]")?;
        Error::check(
            "pso.vmax",
            self.vmax > 0.0 && self.vmax <= 1.0,
            self.vmax,
            "(0, 1]",
        )?;
        Error::check(
            "pso.dz_down_fraction",
            (0.0..=1.0).contains(&self.dz_down_fraction),
            self.dz_down_fraction,
            "[0, 1]",
        )
    }
    pub fn budget(&self) -> usize {
        self.particles * self.iterations
    }
}

/// Host-side random numbers for one search, keyed by (seed, state id).
fn noise(seed: u64, ids: &[u32], per_state: usize, normal: bool) -> Vec<f32> {
    let mut v = Vec::with_capacity(ids.len() * per_state);
    let s = lowbias32(seed as u32 ^ 0xa511_e9b3) ^ lowbias32((seed >> 32) as u32);
    for &id in ids {
        let key = crate::rng::stream_key(s as u64, id, 0x5ea7c4);
        for j in 0..per_state as u32 {
            v.push(if normal {
                draw_normal(key, 2 * j)
            } else {
                draw_unit(key, j)
            });
        }
    }
    v
}

/// Gather rows `idx` [B, M] of `x` [B, K, 4] -> [B, M, 4].
fn gather_rows(x: Tensor<3>, idx: Tensor<2, Int>) -> Tensor<3> {
    let [b, m] = idx.dims();
    x.gather(1, idx.reshape([b, m, 1]).expand([b, m, 4]))
}

/// Keep the better of (best, cand) per state.
fn keep_best(
    best_a: Tensor<2>,
    best_v: Tensor<1>,
    a: Tensor<2>,
    v: Tensor<1>,
) -> (Tensor<2>, Tensor<1>) {
    let [b, _] = a.dims();
    let better = v.clone().greater(best_v.clone()); // [B]
    let a = best_a.mask_where(better.clone().reshape([b, 1]).expand([b, 4]), a);
    let v = best_v.mask_where(better, v);
    (a, v)
}

/// The best row of `x` [B, K, 4] by `score` [B, K].
fn argmax_rows(x: Tensor<3>, score: Tensor<2>) -> (Tensor<2>, Tensor<1>) {
    let [b, _, _] = x.dims();
    let (v, i) = score.max_dim_with_indices(1); // [B, 1]
    (gather_rows(x, i).reshape([b, 4]), v.reshape([b]))
}

/// CEM over [-1, 1]^4 for `ids.len()` states. `score`: [B, K, 4] -> [B, K].
pub fn cem<F>(cfg: &CemConfig, seed: u64, ids: &[u32], dev: &Device, score: F) -> SearchResult
where
    F: Fn(Tensor<3>) -> Tensor<2>,
{
    let b = ids.len();
    let p = cfg.population;
    let n = noise(seed, ids, cfg.iterations * p * 4, true);
    // [B, iters, P, 4] standard normals
    let eps = upload::<4>(TensorData::new(n, [b, cfg.iterations, p, 4]), dev);
    let mut mean_v = vec![0.0f32; 4];
    if cfg.dz_down_mean {
        mean_v[2] = -1.0;
    }
    let mut mean = upload::<1>(TensorData::new(mean_v, [4]), dev)
        .reshape([1, 1, 4])
        .expand([b, 1, 4]); // [B, 1, 4]
    let mut std = Tensor::<3>::full([b, 1, 4], cfg.init_std, dev);
    let mut best: Option<(Tensor<2>, Tensor<1>)> = None;
    let mut last = None;
    for k in 0..cfg.iterations {
        let e = eps.clone().narrow(1, k, 1).reshape([b, p, 4]);
        let x =
            (mean.clone().expand([b, p, 4]) + std.clone().expand([b, p, 4]) * e).clamp(-1.0, 1.0); // [B, P, 4]
        let q = score(x.clone()); // [B, P]
        let (a, v) = argmax_rows(x.clone(), q.clone());
        best = Some(match best {
            None => (a, v),
            Some((ba, bv)) => keep_best(ba, bv, a, v),
        });
        if k + 1 < cfg.iterations {
            let (_, idx) = q.clone().topk_with_indices(cfg.elites, 1); // [B, E]
            let el = gather_rows(x.clone(), idx); // [B, E, 4]
            mean = el.clone().mean_dim(1); // [B, 1, 4]
            let d = el - mean.clone().expand([b, cfg.elites, 4]);
            std = (d.clone() * d).mean_dim(1).sqrt().clamp_min(cfg.min_std);
        }
        last = Some((x, q));
    }
    let (action, value) = best.expect("iterations >= 1");
    let (candidates, candidate_values) = last.expect("iterations >= 1");
    SearchResult {
        action,
        value,
        candidates,
        candidate_values,
    }
}

/// PSO over [-1, 1]^4 for `ids.len()` states. `score`: [B, K, 4] -> [B, K].
pub fn pso<F>(cfg: &PsoConfig, seed: u64, ids: &[u32], dev: &Device, score: F) -> SearchResult
where
    F: Fn(Tensor<3>) -> Tensor<2>,
{
    let b = ids.len();
    let p = cfg.particles;
    let it = cfg.iterations;
    // per state: initial X and V, then r1 and r2 for each update: [B, 2 + 2 (it - 1), P, 4]
    let slots = 2 + 2 * (it - 1);
    let u = upload::<4>(
        TensorData::new(noise(seed, ids, slots * p * 4, false), [b, slots, p, 4]),
        dev,
    );
    let slot = |j: usize| u.clone().narrow(1, j, 1).reshape([b, p, 4]);
    let vmax = 2.0 * cfg.vmax;
    let mut x = slot(0) * 2.0 - 1.0; // [B, P, 4] uniform in the box
    let down = (cfg.dz_down_fraction * p as f32).round() as usize;
    if down > 0 {
        // the dz prior: the first `down` particles start at dz = -1
        let m: Vec<bool> = (0..p * 4).map(|j| j / 4 < down && j % 4 == 2).collect();
        let mask = upload_as::<3, burn::tensor::Bool>(TensorData::new(m, [1, p, 4]), dev)
            .expand([b, p, 4]);
        x = x.mask_fill(mask, -1.0);
    }
    let mut v = (slot(1) * 2.0 - 1.0) * vmax; // [B, P, 4]
    let mut pbest = x.clone();
    let mut pbest_q = score(x.clone()); // [B, P]
    let (mut g, mut gq) = argmax_rows(pbest.clone(), pbest_q.clone()); // [B, 4], [B]
    for k in 1..it {
        let w = cfg.w0 * (-cfg.rho * k as f32 / it as f32).exp();
        let r1 = slot(2 * k);
        let r2 = slot(2 * k + 1);
        let gx = g.clone().reshape([b, 1, 4]).expand([b, p, 4]);
        v = v * w + r1 * (pbest.clone() - x.clone()) * cfg.c1 + r2 * (gx - x.clone()) * cfg.c2; // eq. 7
        v = v.clamp(-vmax, vmax);
        x = x + v.clone(); // eq. 8
        let hi = x.clone().greater_elem(1.0);
        let lo = x.clone().lower_elem(-1.0);
        let out = hi.clone().bool_or(lo.clone());
        match cfg.boundary {
            Boundary::Clamp => {
                x = x.clamp(-1.0, 1.0);
                v = v.mask_fill(out, 0.0);
            }
            Boundary::Reflect => {
                // 1 - (x - 1) above, -1 - (x + 1) below; then clamp in case of overshoot
                x = x.clone().mask_where(hi, x.clone().neg().add_scalar(2.0));
                x = x
                    .clone()
                    .mask_where(lo, x.clone().neg().sub_scalar(2.0))
                    .clamp(-1.0, 1.0);
                v = v.clone().mask_where(out, v.neg());
            }
        }
        let q = score(x.clone()); // [B, P]
        let better = q.clone().greater(pbest_q.clone()); // [B, P]
        pbest = pbest.mask_where(
            better.clone().reshape([b, p, 1]).expand([b, p, 4]),
            x.clone(),
        );
        pbest_q = pbest_q.mask_where(better, q);
        let (a, av) = argmax_rows(pbest.clone(), pbest_q.clone());
        let kept = keep_best(g, gq, a, av);
        g = kept.0;
        gq = kept.1;
    }
    SearchResult {
        action: g,
        value: gq,
        candidates: pbest,
        candidate_values: pbest_q,
    }
}

/// Either maximiser, by kind.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Maximizer {
    pub kind: MaximizerKind,
    pub cem: CemConfig,
    pub pso: PsoConfig,
}

impl Maximizer {
    pub fn search<F>(&self, seed: u64, ids: &[u32], dev: &Device, score: F) -> SearchResult
    where
        F: Fn(Tensor<3>) -> Tensor<2>,
    {
        match self.kind {
            MaximizerKind::Cem => cem(&self.cem, seed, ids, dev, score),
            MaximizerKind::Pso => pso(&self.pso, seed, ids, dev, score),
        }
    }

    pub fn budget(&self) -> usize {
        match self.kind {
            MaximizerKind::Cem => self.cem.budget(),
            MaximizerKind::Pso => self.pso.budget(),
        }
    }
}

/// The shifted 4-D Rastrigin test function, negated (to be maximised), for tests and
/// benchmarks: f(a) = -(40 + sum((s d)^2 - 10 cos(2 pi s d))), d = a - c, s = 3.
/// `a` [B, K, 4], `c` [B, 4] -> [B, K]; the maximum 0 is at a = c.
pub fn neg_rastrigin(a: Tensor<3>, c: Tensor<2>) -> Tensor<2> {
    let [b, k, _] = a.dims();
    let d = (a - c.reshape([b, 1, 4]).expand([b, k, 4])) * 3.0;
    let term = d.clone() * d.clone() - (d * (2.0 * std::f32::consts::PI)).cos() * 10.0;
    (term.sum_dim(2).reshape([b, k]) + 40.0).neg()
}
