//! The statistics of a report: mean +- std, the interquartile mean with stratified
//! bootstrap CIs (rliable's method), the probability of improvement.

#[allow(unused_imports)]
use super::*;

/// Interquartile mean: the mean after dropping floor(n/4) values at each end (scipy's
/// `trim_mean(x, 0.25)`, which rliable uses).
pub fn iqm(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let k = s.len() / 4;
    let mid = &s[k..s.len() - k];
    mid.iter().sum::<f64>() / mid.len() as f64
}

/// (mean, sample std with n - 1). The std of fewer than two values is undefined (NaN), so
/// a table shows one seed's value as "m", never as "m +- 0.0"; the mean of none is NaN too.
pub(crate) fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (m, f64::NAN);
    }
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
    (m, var.sqrt())
}

/// Resamples of the bootstrap CIs.
pub const BOOTSTRAP_RESAMPLES: usize = 2000;

/// 95% percentile-bootstrap CI of the IQM over all runs of all tasks, resampling runs with
/// replacement within each task (rliable's stratified bootstrap). `tasks[j]` holds task j's
/// run scores. Seeded, so reports are reproducible. NaN where no task has two runs.
pub fn iqm_ci(tasks: &[Vec<f64>], seed: u64) -> (f64, f64) {
    use rand::SeedableRng;
    let tasks: Vec<&Vec<f64>> = tasks.iter().filter(|t| !t.is_empty()).collect();
    // with one run per task every resample is the data itself: no CI, not a zero-wide one
    if tasks.iter().all(|t| t.len() < 2) {
        return (f64::NAN, f64::NAN);
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut stats = Vec::with_capacity(BOOTSTRAP_RESAMPLES);
    let mut buf = Vec::new();
    for _ in 0..BOOTSTRAP_RESAMPLES {
        buf.clear();
        for t in &tasks {
            buf.extend(resample(t, &mut rng));
        }
        stats.push(iqm(&buf));
    }
    percentile_ci95(stats)
}

/// `t.len()` draws from `t` with replacement.
pub(crate) fn resample(t: &[f64], rng: &mut rand::rngs::StdRng) -> Vec<f64> {
    use rand::Rng;
    (0..t.len())
        .map(|_| t[rng.random_range(0..t.len())])
        .collect()
}

/// The 2.5% and 97.5% percentiles of the finite bootstrap statistics (NaN if none).
pub(crate) fn percentile_ci95(mut stats: Vec<f64>) -> (f64, f64) {
    stats.retain(|v| v.is_finite());
    if stats.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    stats.sort_by(f64::total_cmp);
    let q = |p: f64| stats[((p * (stats.len() - 1) as f64).round() as usize).min(stats.len() - 1)];
    (q(0.025), q(0.975))
}

/// P(X > Y) (rliable's probability of improvement): the mean over tasks of the probability
/// that a run of X beats a run of Y on that task (ties count one half). `x[m]`, `y[m]`: the
/// run scores of task m; tasks where either is empty are left out.
pub fn prob_improvement(x: &[Vec<f64>], y: &[Vec<f64>]) -> f64 {
    let per: Vec<f64> = x
        .iter()
        .zip(y)
        .filter(|(a, b)| !a.is_empty() && !b.is_empty())
        .map(|(a, b)| {
            let mut s = 0.0;
            for &u in a {
                for &v in b {
                    s += if u > v {
                        1.0
                    } else if u == v {
                        0.5
                    } else {
                        0.0
                    };
                }
            }
            s / (a.len() * b.len()) as f64
        })
        .collect();
    if per.is_empty() {
        return f64::NAN;
    }
    per.iter().sum::<f64>() / per.len() as f64
}

/// 95% percentile-bootstrap CI of [`prob_improvement`], resampling each task's runs of X and
/// of Y with replacement (stratified by task). NaN where no compared task has two runs of
/// either (every resample would be the data itself).
pub fn prob_improvement_ci(x: &[Vec<f64>], y: &[Vec<f64>], seed: u64) -> (f64, f64) {
    use rand::SeedableRng;
    let one_run_each = x
        .iter()
        .zip(y)
        .filter(|(a, b)| !a.is_empty() && !b.is_empty())
        .all(|(a, b)| a.len() < 2 && b.len() < 2);
    if one_run_each {
        return (f64::NAN, f64::NAN);
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut stats = Vec::with_capacity(BOOTSTRAP_RESAMPLES);
    for _ in 0..BOOTSTRAP_RESAMPLES {
        let xs: Vec<Vec<f64>> = x.iter().map(|t| resample(t, &mut rng)).collect();
        let ys: Vec<Vec<f64>> = y.iter().map(|t| resample(t, &mut rng)).collect();
        stats.push(prob_improvement(&xs, &ys));
    }
    percentile_ci95(stats)
}

/// A permutation p-value as the tables print it: three decimals down to 0.001, two
/// significant figures below (an exact p of 1/46,656 prints `2.1e-5`, not `0.000`); a Monte
/// Carlo estimate at its floor 1 / (1 + draws), where no draw reached the statistic, prints
/// as a bound. `-` where there is no test (NaN).
pub fn format_p(p: f64, exact: bool) -> String {
    let floor = 1.0 / (1 + PERMUTATION_DRAWS) as f64;
    if !p.is_finite() {
        "-".into()
    } else if !exact && p <= floor * (1.0 + 1e-9) {
        format!("<= {p:.1e} (Monte Carlo: none of {PERMUTATION_DRAWS} draws reached it)")
    } else if p >= 0.001 {
        format!("{p:.3}{}", if exact { "" } else { " (Monte Carlo)" })
    } else {
        format!("{p:.1e}{}", if exact { "" } else { " (Monte Carlo)" })
    }
}

/// Permutations drawn by [`permutation_p`] where the exact count would exceed
/// [`PERMUTATION_EXACT_MAX`].
pub const PERMUTATION_DRAWS: usize = 20_000;
/// Largest number of stratified relabellings enumerated exactly.
pub const PERMUTATION_EXACT_MAX: u64 = 200_000;

/// The k-subsets of 0..n as bitmasks (n <= 20).
fn subsets(n: usize, k: usize) -> Vec<u32> {
    (0u32..(1u32 << n))
        .filter(|m| m.count_ones() as usize == k)
        .collect()
}

/// One-sided stratified permutation test that X's runs score above Y's: the statistic is
/// the sum over tasks of mean(X) - mean(Y); under the null the labels of each task's pooled
/// runs are exchangeable. Returns (p, exact): exact enumeration of every relabelling where
/// there are at most [`PERMUTATION_EXACT_MAX`], else a Monte Carlo estimate (1 + hits) /
/// (1 + draws) from [`PERMUTATION_DRAWS`] draws seeded by `seed`. With 3 runs each on one
/// task the smallest exact p is 1/20 = 0.05, on six tasks 20^-6: what fully separated runs
/// can show, where a percentile bootstrap prints [1.00, 1.00].
pub fn permutation_p(x: &[Vec<f64>], y: &[Vec<f64>], seed: u64) -> (f64, bool) {
    let tasks: Vec<(Vec<f64>, usize)> = x
        .iter()
        .zip(y)
        .filter(|(a, b)| !a.is_empty() && !b.is_empty() && a.len() + b.len() <= 20)
        .map(|(a, b)| ([a.as_slice(), b.as_slice()].concat(), a.len()))
        .collect();
    if tasks.is_empty() {
        return (f64::NAN, true);
    }
    let stat_of = |pool: &[f64], k: usize, mask: u32| {
        let (mut sx, mut sy) = (0.0, 0.0);
        for (i, v) in pool.iter().enumerate() {
            if mask >> i & 1 == 1 {
                sx += v;
            } else {
                sy += v;
            }
        }
        sx / k as f64 - sy / (pool.len() - k) as f64
    };
    let observed: f64 = tasks
        .iter()
        .map(|(pool, k)| stat_of(pool, *k, (1u32 << k) - 1))
        .sum();
    let per_task: Vec<Vec<f64>> = tasks
        .iter()
        .map(|(pool, k)| {
            subsets(pool.len(), *k)
                .into_iter()
                .map(|m| stat_of(pool, *k, m))
                .collect()
        })
        .collect();
    let total = per_task
        .iter()
        .fold(1u64, |acc, t| acc.saturating_mul(t.len() as u64));
    let tol = 1e-12 * (1.0 + observed.abs());
    if total <= PERMUTATION_EXACT_MAX {
        // every combination of one relabelling per task
        let mut hits = 0u64;
        let mut idx = vec![0usize; per_task.len()];
        loop {
            let s: f64 = idx.iter().zip(&per_task).map(|(&i, t)| t[i]).sum();
            hits += (s >= observed - tol) as u64;
            let mut d = 0;
            loop {
                if d == idx.len() {
                    return (hits as f64 / total as f64, true);
                }
                idx[d] += 1;
                if idx[d] < per_task[d].len() {
                    break;
                }
                idx[d] = 0;
                d += 1;
            }
        }
    }
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut hits = 0usize;
    for _ in 0..PERMUTATION_DRAWS {
        let s: f64 = per_task
            .iter()
            .map(|t| t[rng.random_range(0..t.len())])
            .sum();
        hits += (s >= observed - tol) as usize;
    }
    ((1 + hits) as f64 / (1 + PERMUTATION_DRAWS) as f64, false)
}
