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

pub(crate) fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (m, 0.0);
    }
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
    (m, var.sqrt())
}

/// Resamples of the bootstrap CIs.
pub const BOOTSTRAP_RESAMPLES: usize = 2000;

/// 95% percentile-bootstrap CI of the IQM over all runs of all tasks, resampling runs with
/// replacement within each task (rliable's stratified bootstrap). `tasks[j]` holds task j's
/// run scores. Seeded, so reports are reproducible.
pub fn iqm_ci(tasks: &[Vec<f64>], seed: u64) -> (f64, f64) {
    use rand::SeedableRng;
    let tasks: Vec<&Vec<f64>> = tasks.iter().filter(|t| !t.is_empty()).collect();
    if tasks.is_empty() {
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
/// of Y with replacement (stratified by task).
pub fn prob_improvement_ci(x: &[Vec<f64>], y: &[Vec<f64>], seed: u64) -> (f64, f64) {
    use rand::SeedableRng;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut stats = Vec::with_capacity(BOOTSTRAP_RESAMPLES);
    for _ in 0..BOOTSTRAP_RESAMPLES {
        let xs: Vec<Vec<f64>> = x.iter().map(|t| resample(t, &mut rng)).collect();
        let ys: Vec<Vec<f64>> = y.iter().map(|t| resample(t, &mut rng)).collect();
        stats.push(prob_improvement(&xs, &ys));
    }
    percentile_ci95(stats)
}
