//! Learner tests on burn's pure-Rust flex backend (fast, deterministic): Q-net shapes and
//! gradients, the split-head identity, the CQL term, the soft update (BatchNorm statistics
//! included), checkpoint round-trip and exact resume, the maximisers on Rastrigin, and a
//! short training run whose Q-values move the right way.

use burn::module::Module;
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use grasplab::config::ActionFrame;
use grasplab::dataset::DatasetReader;
use grasplab::learner::maximizer::{CemConfig, MaximizerKind, PsoConfig, cem, neg_rastrigin, pso};
use grasplab::learner::qnet::QNetConfig;
use grasplab::learner::qtopt::{
    ActWith, Backup, CqlForm, QtOpt, TrainFile, cql_gap, cql_penalty, cql_penalty_per_state,
    float_tensors, soft_update,
};
use rand::SeedableRng;
use std::path::Path;

mod common;
use common::tiny_dataset_in;

fn dev() -> Device {
    Device::flex()
}

/// burn draws every random value from the device's one RNG. A learner draws its initial
/// weights under `INIT_LOCK`, so this test's own draws take that lock too: tests run side by
/// side in this binary, and a draw in between would change another test's initial weights
/// (the determinism checks below compare two learners built from the same seed).
fn random<const D: usize>(shape: [usize; D], dist: Distribution, d: &Device) -> Tensor<D> {
    let _g = grasplab::learner::INIT_LOCK
        .lock()
        .unwrap_or_else(|e| e.into_inner());
    Tensor::random(shape, dist, d)
}

/// A network made by `make` with every parameter drawn now, under `INIT_LOCK` (burn draws
/// them lazily, at first use, otherwise: see [`random`]).
fn locked<M: Module>(make: impl FnOnce() -> M) -> M {
    let _g = grasplab::learner::INIT_LOCK
        .lock()
        .unwrap_or_else(|e| e.into_inner());
    let m = make();
    grasplab::learner::qtopt::init_params(&m);
    m
}

fn vec1(t: Tensor<1>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

#[test]
fn spatial_head_scores_candidates_as_single_forwards_and_trains() {
    use grasplab::learner::qnet::Head;
    let d = dev();
    let ad = d.clone().autodiff();
    let cfg = QNetConfig {
        head: Head::Spatial,
        spatial_channels: 6,
        ..Default::default()
    };
    let net = locked(|| cfg.init(24, &ad));
    let (b, k) = (3, 5);
    let obs = random::<4>([b, 4, 24, 24], Distribution::Default, &ad);
    let t = Tensor::<1>::from_data(TensorData::new(vec![0.0, 0.3, 0.6], [b]), &ad);
    let cands = random::<3>([b, k, 4], Distribution::Uniform(-1.0, 1.0), &ad);
    let enc = net.encode(obs.clone(), t.clone());
    assert_eq!(enc.dims(), [b, 3 * 3 * 6], "h w S per state");
    let batched = vec1(
        net.head(enc, cands.clone())
            .reshape([b * k])
            .without_autodiff(),
    );
    // each candidate alone, through forward
    let cv = cands
        .clone()
        .without_autodiff()
        .into_data()
        .try_into_vec::<f32>()
        .unwrap();
    for j in 0..k {
        let a: Vec<f32> = (0..b)
            .flat_map(|i| cv[(i * k + j) * 4..(i * k + j + 1) * 4].to_vec())
            .collect();
        let a = Tensor::<2>::from_data(TensorData::new(a, [b, 4]), &ad);
        let one = vec1(net.forward(obs.clone(), t.clone(), a).without_autodiff());
        for i in 0..b {
            assert!(
                (one[i] - batched[i * k + j]).abs() < 1e-4,
                "state {i} candidate {j}"
            );
        }
    }
    // gradients reach the per-location layer and its action part
    let l = net.forward(obs, t, cands.narrow(1, 0, 1).reshape([b, 4]));
    let gp = burn::optim::GradientsParams::from_grads(sigmoid(l).sum().backward(), &net);
    assert!(gp.len() >= 12, "{} parameter gradients", gp.len());
    // a bad width is named
    let e = QNetConfig {
        spatial_channels: 0,
        ..Default::default()
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("qnet.spatial_channels") && e.contains("1..=256"),
        "{e}"
    );
}

#[test]
fn the_fused_head_matches_burns_ops_on_awkward_shapes() {
    use grasplab::learner::qnet::Activation;
    // odd widths (not multiples of the 8-lane or 32-column tiles), an odd row count per task,
    // ReLU and SiLU; the searches' and acting's untracked flex networks take the fused path
    for (widths, hidden, act, b, k) in [
        ([5, 7, 11], [37, 29], Activation::Relu, 3, 13),
        ([32, 32, 32], [64, 64], Activation::Relu, 7, 129),
        ([4, 6, 9], [70, 33], Activation::Silu, 5, 27),
    ] {
        let cfg = head_cfg(widths, hidden, act);
        let d = dev();
        let net = locked(|| cfg.init(20, &d));
        let obs = random::<4>([b, 4, 20, 20], Distribution::Default, &d);
        let t = random::<1>([b], Distribution::Default, &d);
        let enc = net.encode(obs, t);
        let acts = random::<3>([b, k, 4], Distribution::Uniform(-1.0, 1.0), &d);
        let fused = vec2(net.head(enc.clone(), acts.clone()));
        let ops = vec2(net.head_ops(enc.clone(), acts.clone()));
        assert_eq!(fused.len(), b * k);
        let worst = fused
            .iter()
            .zip(&ops)
            .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "{widths:?} {hidden:?} {act:?}: {worst}");
        // the last state's scores are the same bits alone as in the batch (its rows start
        // at an odd offset within the batch's row tiles when k is odd)
        let last = vec2(net.head(
            enc.clone().narrow(0, b - 1, 1),
            acts.clone().narrow(0, b - 1, 1),
        ));
        assert_eq!(
            &last[..],
            &fused[(b - 1) * k..],
            "{widths:?}: batch-independent"
        );
    }
}

#[test]
fn the_acting_search_picks_the_same_actions_with_the_fused_head() {
    // the shipped acting's PSO (1,024 x 4, dz prior 0.25) on 48 fixed states, scored by the
    // fused head and by burn's ops: the scores differ by rounding only, so a pick can change
    // only where two candidates tie to ~1e-7. Tolerance: every state's pick within 1e-4, or
    // (at most 2 of 48 states) a different pick whose Q under burn's ops is within 1e-4 of
    // the ops search's best.
    let d = dev();
    let net = locked(|| QNetConfig::default().init(32, &d));
    let n = 48;
    let obs = random::<4>([n, 4, 32, 32], Distribution::Default, &d);
    let t = random::<1>([n], Distribution::Uniform(0.0, 1.0), &d);
    let enc = net.encode(obs, t);
    let ids: Vec<u32> = (0..n as u32).collect();
    let cfg = PsoConfig {
        particles: 1024,
        iterations: 4,
        dz_down_fraction: 0.25,
        ..Default::default()
    };
    let fused = pso(&cfg, 7, &ids, &d, |x| net.head(enc.clone(), x));
    let ops = pso(&cfg, 7, &ids, &d, |x| net.head_ops(enc.clone(), x));
    let (af, ao) = (vec2(fused.action.clone()), vec2(ops.action));
    let q_of = |a: Tensor<2>| vec2(net.head_ops(enc.clone(), a.reshape([n, 1, 4])));
    let (qf, qo) = (q_of(fused.action), vec1(ops.value));
    let mut differ = 0;
    for i in 0..n {
        let da = (0..4)
            .map(|j| (af[4 * i + j] - ao[4 * i + j]).abs())
            .fold(0.0, f32::max);
        if da > 1e-4 {
            differ += 1;
            assert!(
                (qf[i] - qo[i]).abs() < 1e-4,
                "state {i}: Q {} vs {}",
                qf[i],
                qo[i]
            );
        }
    }
    assert!(differ <= 2, "{differ} of {n} picks differ");
}

#[test]
fn the_fused_training_head_has_burns_gradients() {
    use burn::optim::{GradientsParams, SgdConfig};
    use grasplab::learner::qnet::Activation;
    // the training forward's head as one custom op (flex autodiff) against burn's ops, through
    // the encoder: every parameter's gradient (one SGD step of lr 1 = the gradient) on odd
    // shapes, with rows that do not fill the 128-row blocks, ReLU and SiLU
    for (widths, hidden, act, b, k) in [
        ([5, 7, 11], [37, 29], Activation::Relu, 6, 23),
        ([8, 8, 8], [64, 64], Activation::Silu, 11, 21),
    ] {
        let cfg = head_cfg(widths, hidden, act);
        let d = dev();
        let ad = d.clone().autodiff();
        let net = locked(|| cfg.init(20, &ad));
        let obs = random::<4>([b, 4, 20, 20], Distribution::Default, &d);
        let t = random::<1>([b], Distribution::Default, &d);
        let acts = random::<3>([b, k, 4], Distribution::Uniform(-1.0, 1.0), &d);
        let r = random::<2>([b, k], Distribution::Uniform(-1.0, 1.0), &d);
        let step = |fused: bool| {
            let enc = net.encode(obs.clone(), t.clone());
            let y = if fused {
                net.head(enc, acts.clone())
            } else {
                net.head_ops(enc, acts.clone())
            };
            let gp = GradientsParams::from_grads((y * r.clone()).sum().backward(), &net);
            let mut opt = SgdConfig::new().init();
            float_tensors(&opt.step(1.0, net.clone(), gp))
        };
        let before = float_tensors(&net);
        let (f, o) = (step(true), step(false));
        // BatchNorm's running statistics move with every training encode (a shared state,
        // not a gradient): they are the tensors that differ between two identical ops steps
        let o2 = step(false);
        assert_eq!(f.len(), o.len());
        let mut moved = 0;
        for (i, ((bf, nf), no)) in before.iter().zip(&f).zip(&o).enumerate() {
            if o2[i] != *no {
                continue;
            }
            let gf: Vec<f32> = bf.iter().zip(nf).map(|(a, b)| a - b).collect();
            let go: Vec<f32> = bf.iter().zip(no).map(|(a, b)| a - b).collect();
            let scale = go.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            let worst = gf
                .iter()
                .zip(&go)
                .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                worst <= 2e-3 * scale,
                "{widths:?} tensor {i}: {worst} (scale {scale})"
            );
            moved += usize::from(go.iter().any(|v| *v != 0.0));
        }
        assert!(moved >= 24, "{moved} of 26 tensors got a gradient");
    }
}

/// The Q-network of the fused-head tests: odd conv and head widths, an activation.
fn head_cfg(
    widths: [usize; 3],
    hidden: [usize; 2],
    activation: grasplab::learner::qnet::Activation,
) -> QNetConfig {
    QNetConfig {
        conv_widths: widths,
        hidden,
        activation,
        ..Default::default()
    }
}

fn vec2(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

#[test]
fn qnet_shapes_gradients_and_split_identity() {
    let d = dev();
    let ad = d.clone().autodiff();
    let net = locked(|| QNetConfig::default().init(24, &ad));
    let obs = random::<4>([5, 4, 24, 24], Distribution::Default, &ad);
    let t = Tensor::<1>::from_data(TensorData::new(vec![0.0, 0.2, 0.4, 0.6, 0.8], [5]), &ad);
    let a = random::<2>([5, 4], Distribution::Uniform(-1.0, 1.0), &ad);
    let l = net.forward(obs.clone(), t.clone(), a.clone());
    assert_eq!(l.dims(), [5]);
    // the split head equals the plain broadcast-add network
    let full = net.forward_full(obs.clone(), t.clone(), a.clone());
    let (x, y) = (
        vec1(l.clone().without_autodiff()),
        vec1(full.without_autodiff()),
    );
    for (p, q) in x.iter().zip(&y) {
        assert!((p - q).abs() < 1e-4, "split {p} vs full {q}");
    }
    // K candidates per state from one encoding
    let enc = net.encode(obs, t);
    let cands = random::<3>([5, 7, 4], Distribution::Uniform(-1.0, 1.0), &ad);
    assert_eq!(net.head(enc, cands).dims(), [5, 7]);
    // gradients reach the conv trunk and the action branch
    let grads = sigmoid(l).sum().backward();
    let gp = burn::optim::GradientsParams::from_grads(grads, &net);
    assert!(gp.len() >= 10, "{} parameter gradients", gp.len());
    // RGB-D variant and the feature-map side
    assert_eq!(QNetConfig::feature_side(64), 8);
    assert_eq!(QNetConfig::feature_side(17), 3);
    let rgbd = locked(|| {
        QNetConfig {
            channels: grasplab::learner::qnet::Channels::Rgbd,
            ..Default::default()
        }
        .init(16, &d)
    });
    let o = Tensor::<4>::zeros([2, 4, 16, 16], &d);
    assert_eq!(
        rgbd.forward(o, Tensor::zeros([2], &d), Tensor::zeros([2, 4], &d))
            .dims(),
        [2]
    );
}

#[test]
fn recalibrated_batchnorm_equals_the_training_forward_on_that_batch() {
    // eval mode with statistics recomputed from a batch == training-mode BatchNorm (batch
    // statistics) on the same batch; and it differs from the untouched running statistics
    let d = dev();
    let ad = d.clone().autodiff();
    let net = locked(|| QNetConfig::default().init(16, &ad));
    let obs = random::<4>([12, 4, 16, 16], Distribution::Default, &d);
    let t = Tensor::<1>::zeros([12], &d);
    let train = vec1(
        net.features(obs.clone().to_device(&ad), t.clone().to_device(&ad))
            .without_autodiff()
            .reshape([-1]),
    );
    let eval_net = net.valid();
    let plain = vec1(eval_net.features(obs.clone(), t.clone()).reshape([-1]));
    let recal = vec1(
        eval_net
            .recalibrated(obs.clone())
            .features(obs, t)
            .reshape([-1]),
    );
    let max_diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    };
    // the training forward normalises with the biased batch variance, as `recalibrated` does
    assert!(
        max_diff(&train, &recal) < 1e-3,
        "{}",
        max_diff(&train, &recal)
    );
    assert!(
        max_diff(&train, &plain) > 1e-2,
        "running statistics differ at init"
    );
}

#[test]
fn cql_gap_matches_a_hand_computation() {
    let d = dev();
    let sampled = Tensor::<2>::from_data(
        TensorData::new(vec![1.0f32, 2.0, 3.0, 0.0, 0.0, 0.0], [2, 3]),
        &d,
    );
    let data = Tensor::<1>::from_data(TensorData::new(vec![0.0f32, 1.0], [2]), &d);
    // row 0: ln(e + e^2 + e^3) - ln 3 - 0; row 1: ln 3 - ln 3 - 1 = -1
    let r = (1f64.exp() + 2f64.exp() + 3f64.exp()).ln() - 3f64.ln();
    let g: f32 = cql_gap(sampled.clone(), data.clone(), 1.0).into_scalar();
    assert!((g as f64 - (r - 1.0) / 2.0).abs() < 1e-5, "{g}");
    // temperature T: T ln(sum exp(x / T)) - T ln N; T = 0.5 row 0 -> 0.5 ln(e^2 + e^4 + e^6) - 0.5 ln 3
    let g2: f32 = cql_gap(sampled, data, 0.5).into_scalar();
    let r0 = 0.5 * ((2f64).exp() + (4f64).exp() + (6f64).exp()).ln() - 0.5 * 3f64.ln();
    assert!((g2 as f64 - (r0 - 1.0) / 2.0).abs() < 1e-5, "{g2}");
}

#[test]
fn bounded_cql_forms_have_known_values_and_bounded_data_gradients() {
    let d = dev();
    let t2 = |v: Vec<f32>, s: [usize; 2]| Tensor::<2>::from_data(TensorData::new(v, s), &d);
    let t1 = |v: Vec<f32>| {
        let n = v.len();
        Tensor::<1>::from_data(TensorData::new(v, [n]), &d)
    };
    // with_data: ln(e^3 + e^1 + e^2) - ln 3 - 3 (the data action joins the set)
    let g: f32 = cql_penalty(
        CqlForm::WithData,
        t2(vec![1.0, 2.0], [1, 2]),
        t1(vec![3.0]),
        1.0,
        0.0,
    )
    .into_scalar();
    let r = (3f64.exp() + 1f64.exp() + 2f64.exp()).ln() - 3f64.ln() - 3.0;
    assert!((g as f64 - r).abs() < 1e-5, "{g} vs {r}");
    // all equal -> 0 for every form
    for form in [CqlForm::Logits, CqlForm::WithData, CqlForm::Probability] {
        let g: f32 =
            cql_penalty(form, t2(vec![0.5; 3], [1, 3]), t1(vec![0.5]), 1.0, 0.0).into_scalar();
        assert!(g.abs() < 1e-6, "{form:?}: {g}");
    }
    // probability: the same gap on sigmoid values
    let g: f32 = cql_penalty(
        CqlForm::Probability,
        t2(vec![0.0, 0.0], [1, 2]),
        t1(vec![0.0]),
        1.0,
        0.0,
    )
    .into_scalar();
    assert!(g.abs() < 1e-6);
    // hinge: relu(ln(e^1 + e^2) - ln 2 - 0.5 + m); m = 1 -> the gap plus 1, m = -3 -> 0
    let raw = (1f64.exp() + 2f64.exp()).ln() - 2f64.ln() - 0.5;
    for (m, want) in [(1.0f32, raw + 1.0), (-3.0, 0.0), (0.0, raw)] {
        let g: f32 = cql_penalty(
            CqlForm::Hinge,
            t2(vec![1.0, 2.0], [1, 2]),
            t1(vec![0.5]),
            1.0,
            m,
        )
        .into_scalar();
        assert!((g as f64 - want).abs() < 1e-5, "m {m}: {g} vs {want}");
    }
    // d penalty / d data logit at a dominant data logit (8, four sampled logits at 0):
    // exactly -1 for "logits" (no restoring force), nearly 0 for the bounded forms
    let ad = d.clone().autodiff();
    // The hinge with margin 2: exactly 0 (8 leads by more than 2); with margin 9 it is
    // violated and acts as the logits form (-1 on the data logit).
    for (form, m, lo, hi) in [
        (CqlForm::Logits, 0.0, -1.0001f32, -0.9999f32),
        (CqlForm::WithData, 0.0, -0.01, 0.0),
        (CqlForm::Probability, 0.0, -0.01, 0.0),
        (CqlForm::Hinge, 2.0, 0.0, 0.0),
        (CqlForm::Hinge, 9.0, -1.0001, -0.9999),
    ] {
        let data = Tensor::<1>::from_data(TensorData::new(vec![8.0f32], [1]), &ad).require_grad();
        let sampled = Tensor::<2>::zeros([1, 4], &ad);
        let p = cql_penalty(form, sampled, data.clone(), 1.0, m);
        let grads = p.backward();
        let gd: f32 = data.grad(&grads).unwrap().into_scalar();
        assert!((lo..=hi).contains(&gd), "{form:?}: d/d l_data = {gd}");
    }
}

#[test]
fn lagrange_cql_moves_alpha_toward_its_target_and_resumes_it() {
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 40);
    // a target far below / above any reachable term: alpha must rise / fall
    for (target, up) in [(-9.0f32, true), (9.0, false)] {
        let mut f = small_file(MaximizerKind::Pso, 0.5, 16);
        f.train.cql_form = CqlForm::Logits; // the Lagrange form adapts alpha of a fixed-form term
        f.train.cql_target_gap = Some(target);
        f.train.cql_alpha_lr = 0.1;
        let mut q = QtOpt::new(f, 16, 15, &d).unwrap();
        let a0 = q.alpha();
        assert!((a0 - 0.5).abs() < 1e-6);
        let mut used = Vec::new();
        for _ in 0..3 {
            let b = q.sample(&data);
            used.push(q.step(&b).cql_alpha);
        }
        assert_eq!(used[0], a0, "the first step uses the starting alpha");
        assert!(
            if up { q.alpha() > a0 } else { q.alpha() < a0 },
            "target {target}: alpha {a0} -> {}",
            q.alpha()
        );
        let dir = tmp.path().join(format!("ck{up}"));
        q.save(&dir).unwrap();
        let q2 = QtOpt::load(&dir, 16, 15, &d).unwrap();
        assert_eq!(
            q2.log_alpha, q.log_alpha,
            "log alpha is part of the checkpoint"
        );
    }
    // a floor holds alpha up while the term sits below its target
    let mut f = small_file(MaximizerKind::Pso, 0.5, 16);
    f.train.cql_form = CqlForm::Logits; // the Lagrange form adapts alpha of a fixed-form term
    f.train.cql_target_gap = Some(9.0);
    f.train.cql_alpha_lr = 1.0;
    f.train.cql_alpha_min = 0.3;
    let mut q = QtOpt::new(f, 16, 15, &d).unwrap();
    for _ in 0..3 {
        let b = q.sample(&data);
        q.step(&b);
    }
    assert!(
        (q.alpha() - 0.3).abs() < 1e-5,
        "alpha {} held at the floor",
        q.alpha()
    );
    let mut f = small_file(MaximizerKind::Pso, 0.5, 16);
    f.train.cql_alpha_min = 0.0;
    let e = f.validate().unwrap_err().to_string();
    assert!(
        e.contains("train.cql_alpha_min") && e.contains("[1e-4, 100]"),
        "{e}"
    );
    // bad values name the key and the range
    let mut f = small_file(MaximizerKind::Pso, 0.5, 16);
    f.train.cql_form = CqlForm::Logits; // the Lagrange form adapts alpha of a fixed-form term
    f.train.cql_target_gap = Some(20.0);
    let e = f.validate().unwrap_err().to_string();
    assert!(
        e.contains("train.cql_target_gap") && e.contains("[-10, 10]"),
        "{e}"
    );
    let mut f = small_file(MaximizerKind::Pso, 0.5, 16);
    f.train.cql_alpha_lr = 0.0;
    let e = f.validate().unwrap_err().to_string();
    assert!(e.contains("train.cql_alpha_lr"), "{e}");
}

#[test]
fn hinge_cql_logs_the_raw_gap_switches_off_past_its_margin_and_checks_its_keys() {
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 40);
    // a margin far below any reachable gap: the term and its loss are exactly 0, the raw
    // gap is still logged; a margin far above: the term is the gap plus the margin
    for (m, active) in [(-10.0f32, false), (10.0, true)] {
        let mut f = small_file(MaximizerKind::Pso, 0.5, 16);
        f.train.cql_form = CqlForm::Hinge;
        f.train.cql_margin = m;
        let mut q = QtOpt::new(f, 16, 15, &d).unwrap();
        let b = q.sample(&data);
        let s = q.step(&b);
        assert!(
            s.cql_gap.is_finite() && s.cql_gap.abs() < 5.0,
            "{}",
            s.cql_gap
        );
        if active {
            let want = 0.5 * (s.cql_gap + m);
            assert!((s.cql_loss - want).abs() < 1e-3, "{} vs {want}", s.cql_loss);
        } else {
            assert_eq!(s.cql_loss, 0.0);
            assert!((s.loss - s.bellman_loss).abs() < 1e-6);
        }
    }
    let mut f = small_file(MaximizerKind::Pso, 0.5, 16);
    f.train.cql_margin = 11.0;
    let e = f.validate().unwrap_err().to_string();
    assert!(
        e.contains("train.cql_margin") && e.contains("[-10, 10]"),
        "{e}"
    );
    let mut f = small_file(MaximizerKind::Pso, 0.5, 16);
    f.train.cql_form = CqlForm::Hinge;
    f.train.cql_target_gap = Some(0.0);
    let e = f.validate().unwrap_err().to_string();
    assert!(
        e.contains("train.cql_target_gap") && e.contains("hinge"),
        "{e}"
    );
}

#[test]
fn checkpoint_records_the_action_frame_and_loaders_check_it() {
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let mut q = QtOpt::new(small_file(MaximizerKind::Pso, 0.5, 16), 16, 15, &d).unwrap();
    assert_eq!(q.action_frame, ActionFrame::World);
    q.action_frame = ActionFrame::Gripper;
    let dir = tmp.path().join("ck");
    q.save(&dir).unwrap();
    let q2 = QtOpt::load(&dir, 16, 15, &d).unwrap();
    assert_eq!(q2.action_frame, ActionFrame::Gripper);
    assert!(q2.check_frame(ActionFrame::Gripper, &dir).is_ok());
    let e = q2
        .check_frame(ActionFrame::World, &dir)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("action frame") && e.contains("gripper there but world here"),
        "{e}"
    );
}

fn tiny_dataset(dir: &Path, trajectories: u64) -> DatasetReader {
    tiny_dataset_in(dir, trajectories, ActionFrame::Gripper)
}

fn train_opts(dataset: &Path, out: &Path) -> grasplab::learner::harness::TrainOpts {
    grasplab::learner::harness::TrainOpts::offline(dataset, out)
}

fn small_file(kind: MaximizerKind, alpha: f32, batch: usize) -> TrainFile {
    let mut f = TrainFile::default();
    f.train.batch_size = batch;
    f.train.maximizer = kind;
    f.train.cql_alpha = alpha;
    f.train.lr = 1e-3;
    f.qnet.conv_widths = [8, 8, 8];
    f.qnet.hidden = [32, 32];
    f
}

#[test]
fn soft_update_blends_parameters_and_batchnorm_statistics() {
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 40);
    let mut q = QtOpt::new(small_file(MaximizerKind::Cem, 0.0, 16), 16, 15, &d).unwrap();
    let before_t = float_tensors(&q.target);
    let b = q.sample(&data);
    q.step(&b); // moves the online net (weights and BatchNorm running stats), then updates the target
    let online = float_tensors(&q.online);
    let after_t = float_tensors(&q.target);
    let tau = q.file.train.tau;
    let mut checked = 0;
    let mut stats_moved = 0;
    for (id, o) in online.iter().enumerate() {
        let t0 = &before_t[id];
        let t1 = &after_t[id];
        for k in 0..o.len() {
            let want = (1.0 - tau) * t0[k] + tau * o[k];
            assert!(
                (t1[k] - want).abs() < 1e-6,
                "param {id:?}[{k}]: {} vs {want}",
                t1[k]
            );
        }
        checked += 1;
        // running mean starts at 0 and running var at 1: they moved iff they are statistics
        if t0.iter().all(|&v| v == 0.0) && o.iter().any(|&v| v != 0.0) && t0.len() == 8 {
            stats_moved += 1;
        }
    }
    assert!(checked >= 20, "{checked} tensors");
    assert!(
        stats_moved >= 3,
        "BatchNorm running means took part in the update: {stats_moved}"
    );
    // tau = 1 copies
    let t = soft_update(q.target.clone(), &q.online, 1.0);
    let c = float_tensors(&t);
    assert_eq!(c, online);
}

#[test]
fn hard_target_updates_copy_every_n_steps_and_hold_in_between() {
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 40);
    let mut f = small_file(MaximizerKind::Cem, 0.0, 16);
    f.train.target_update_every = 3;
    let mut q = QtOpt::new(f, 16, 15, &d).unwrap();
    let init = float_tensors(&q.target);
    for it in 1..=6u64 {
        let before = float_tensors(&q.target);
        let b = q.sample(&data);
        q.step(&b);
        let after = float_tensors(&q.target);
        if it % 3 == 0 {
            // the copy: the online network's weights and BatchNorm statistics
            assert_eq!(after, float_tensors(&q.online), "iteration {it}");
        } else {
            assert_eq!(after, before, "iteration {it}: no update in between");
        }
    }
    assert_ne!(float_tensors(&q.target), init);
    let mut bad = small_file(MaximizerKind::Cem, 0.0, 16);
    bad.train.target_update_every = 200_000;
    let e = bad.validate().unwrap_err().to_string();
    assert!(
        e.contains("train.target_update_every") && e.contains("0..=100000"),
        "{e}"
    );
}

#[test]
fn batches_carry_the_episode_return_and_the_monte_carlo_backups_regress_on_it() {
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 40);
    // every transition in storage order: steps_left counts down to 0 at the episode's end,
    // and outcome is the final step's reward throughout the episode
    let n = data.len();
    let all = data.gather(&(0..n).collect::<Vec<_>>());
    let mut successes = 0.0;
    for i in 0..n as usize {
        assert_eq!(
            all.done[i] > 0.5,
            all.steps_left[i] == 0.0,
            "transition {i}"
        );
        if all.done[i] > 0.5 {
            assert_eq!(all.outcome[i], all.reward[i], "transition {i}");
            successes += all.outcome[i];
        } else {
            assert_eq!(
                all.steps_left[i],
                all.steps_left[i + 1] + 1.0,
                "transition {i}"
            );
            assert_eq!(all.outcome[i], all.outcome[i + 1], "transition {i}");
            assert_eq!(all.reward[i], 0.0);
        }
    }
    let expected: u64 = data.trajectories().iter().map(|t| t.2 as u64).sum();
    assert_eq!(successes as u64, expected);
    assert!(expected > 0 && expected < 40, "{expected} successes of 40");

    // the logged target mean is the batch's discounted return under "monte_carlo", and
    // "max_mc" lies above both that and the Bellman target of the same nets and batch
    let mut f = small_file(MaximizerKind::Cem, 0.0, 64);
    f.train.cql_candidates = 2;
    f.cem.population = 8;
    f.cem.elites = 2;
    QtOpt::new(f.clone(), 16, 15, &d)
        .unwrap()
        .save(&tmp.path().join("init"))
        .unwrap();
    let mut stats = Vec::new();
    for backup in [Backup::Bellman, Backup::MonteCarlo, Backup::MaxMc] {
        let mut q = QtOpt::load(&tmp.path().join("init"), 16, 15, &d).unwrap();
        q.file.train.backup = backup;
        let batch = q.sample(&data);
        let (sl, oc) = (vec1(batch.steps_left.clone()), vec1(batch.outcome.clone()));
        let g = f.train.gamma;
        let mc: f32 = sl
            .iter()
            .zip(&oc)
            .map(|(&k, &o)| g.powf(k) * o)
            .sum::<f32>()
            / 64.0;
        stats.push((q.step(&batch).target, mc));
    }
    let [(bellman, mc), (mc_target, _), (max_target, _)] = stats[..] else {
        unreachable!()
    };
    assert!((mc_target - mc).abs() < 1e-5, "{mc_target} vs {mc}");
    assert!(mc > 0.0);
    assert!(max_target >= bellman - 1e-6 && max_target >= mc - 1e-6);
    assert!(
        max_target > bellman.min(mc) + 1e-4,
        "{max_target} {bellman} {mc}"
    );
    // a backup that is not one of the three is refused, naming the allowed values
    let bad = toml::from_str::<TrainFile>("[train]\nbackup = \"td_lambda\"\n").unwrap_err();
    let msg = bad.to_string();
    assert!(
        msg.contains("monte_carlo") && msg.contains("max_mc"),
        "{msg}"
    );
}

#[test]
fn nstep_batches_bootstrap_from_n_steps_ahead_or_end_with_the_discounted_outcome() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 40);
    let n = data.len();
    let idx: Vec<u64> = (0..n).collect();
    let one = data.gather(&idx);
    let (g, k) = (0.9f32, 3usize);
    let three = data.gather_nstep(&idx, k, g);
    let hw4 = 4 * 16 * 16;
    let frame = |v: &[f32], i: usize| v[i * hw4..(i + 1) * hw4].to_vec();
    let (mut ended, mut boot) = (0, 0);
    for i in 0..n as usize {
        assert_eq!(frame(&three.obs, i), frame(&one.obs, i));
        assert_eq!(three.timestep[i], one.timestep[i]);
        let left = one.steps_left[i] as usize;
        if left < k {
            // ends within 3 steps: the discounted final reward, the episode's final frame
            ended += 1;
            assert_eq!(three.done[i], 1.0, "transition {i}");
            let want = g.powi(left as i32) * one.outcome[i];
            assert!((three.reward[i] - want).abs() < 1e-6, "transition {i}");
            assert_eq!(frame(&three.next_obs, i), frame(&one.next_obs, i + left));
        } else {
            boot += 1;
            assert_eq!(three.done[i], 0.0, "transition {i}");
            assert_eq!(three.reward[i], 0.0);
            assert_eq!(frame(&three.next_obs, i), frame(&one.obs, i + k));
        }
    }
    assert!(
        ended > 0 && boot > 0,
        "{ended} ending, {boot} bootstrapping"
    );
    // n = 1 is the one-step batch, bit for bit
    let same = data.gather_nstep(&idx, 1, g);
    assert_eq!(same.reward, one.reward);
    assert_eq!(same.done, one.done);
    assert_eq!(same.next_obs, one.next_obs);
    // the learner trains on them, and the key's range is named
    let mut f = small_file(MaximizerKind::Cem, 0.0, 16);
    f.train.cql_candidates = 2;
    f.cem.population = 8;
    f.cem.elites = 2;
    f.train.nstep = 3;
    let mut q = QtOpt::new(f.clone(), 16, 15, &dev()).unwrap();
    let b = q.sample(&data);
    assert!(q.step(&b).loss.is_finite());
    f.train.nstep = 16;
    let e = f.validate().unwrap_err().to_string();
    assert!(e.contains("train.nstep") && e.contains("1..=15"), "{e}");
}

#[test]
fn cql_on_terminal_false_averages_the_term_over_non_final_transitions_only() {
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 40);
    let mut f = small_file(MaximizerKind::Cem, 0.5, 32);
    f.train.cql_uniform = 4;
    f.train.cql_candidates = 2;
    f.cem.population = 8;
    f.cem.elites = 2;
    let q0 = QtOpt::new(f.clone(), 16, 15, &d).unwrap();
    q0.save(&tmp.path().join("init")).unwrap();
    let mut a = QtOpt::load(&tmp.path().join("init"), 16, 15, &d).unwrap();
    let mut g = f.clone();
    g.train.cql_on_terminal = false;
    let mut b = QtOpt::new(g, 16, 15, &d).unwrap();
    b.online = a.online.clone();
    b.target = a.target.clone();
    let batch = a.sample(&data);
    let done = vec1(batch.done.clone());
    let finals = done.iter().filter(|&&x| x > 0.5).count();
    assert!(
        finals > 0 && finals < done.len(),
        "{finals} final steps of {}",
        done.len()
    );
    let sa = a.step(&batch);
    let sb = b.step(&batch);
    // the same forward: equal Bellman losses; the CQL term over a different set of states
    assert!((sa.bellman_loss - sb.bellman_loss).abs() < 1e-6);
    assert!(
        (sa.cql_gap - sb.cql_gap).abs() > 1e-4,
        "{} vs {}",
        sa.cql_gap,
        sb.cql_gap
    );
    // the refactor: the batch mean of the per-state term is the term
    let s = random::<2>([5, 3], Distribution::Default, &d);
    let l = random::<1>([5], Distribution::Default, &d);
    for form in [
        CqlForm::Logits,
        CqlForm::WithData,
        CqlForm::Probability,
        CqlForm::Hinge,
    ] {
        let whole = vec1(cql_penalty(form, s.clone(), l.clone(), 1.0, 0.3))[0];
        let mean = vec1(cql_penalty_per_state(form, s.clone(), l.clone(), 1.0, 0.3).mean())[0];
        assert!((whole - mean).abs() < 1e-6, "{form:?}");
    }
}

#[test]
fn act_with_picks_the_network_the_policy_uses_and_is_saved() {
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 40);
    let mut f = small_file(MaximizerKind::Cem, 0.0, 16);
    f.train.tau = 0.1;
    let mut q = QtOpt::new(f, 16, 15, &d).unwrap();
    for _ in 0..3 {
        let b = q.sample(&data);
        q.step(&b);
    }
    let (online, target) = (float_tensors(&q.online), float_tensors(&q.target));
    assert_ne!(
        online, target,
        "3 steps at tau 0.1 separate the two networks"
    );
    assert_eq!(q.file.train.act_with, ActWith::Online, "the default");
    assert_eq!(float_tensors(&q.policy_net()), online);
    q.file.train.act_with = ActWith::Target;
    assert_eq!(float_tensors(&q.policy_net()), target);
    // the choice travels with the checkpoint
    q.save(&tmp.path().join("c")).unwrap();
    let back = QtOpt::load(&tmp.path().join("c"), 16, 15, &d).unwrap();
    assert_eq!(back.file.train.act_with, ActWith::Target);
    assert_eq!(float_tensors(&back.policy_net()), target);
}

#[test]
fn the_act_table_sets_the_greedy_search_budget_only_and_travels_with_the_checkpoint() {
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let mut f = small_file(MaximizerKind::Pso, 0.0, 16);
    f.act.population = Some(40);
    f.act.iterations = Some(3);
    let q = QtOpt::new(f, 16, 15, &d).unwrap();
    // the training searches keep [pso]; the policy's search takes [act]
    assert_eq!((q.maxi.pso.particles, q.maxi.pso.iterations), (16, 8));
    assert_eq!(
        (q.act_maxi.pso.particles, q.act_maxi.pso.iterations),
        (40, 3)
    );
    assert_eq!(q.act_maxi.pso.w0, q.maxi.pso.w0);
    q.save(&tmp.path().join("c")).unwrap();
    let mut back = QtOpt::load(&tmp.path().join("c"), 16, 15, &d).unwrap();
    assert_eq!(back.act_maxi.pso.particles, 40);
    // an override (eval --search-iterations) is checked by name
    let e = back
        .set_act(grasplab::learner::qtopt::ActConfig {
            population: Some(40),
            iterations: Some(65),
            ..Default::default()
        })
        .unwrap_err()
        .to_string();
    assert!(e.contains("act.iterations") && e.contains("1..=64"), "{e}");
    assert_eq!(
        back.act_maxi.pso.iterations, 3,
        "a refused override changes nothing"
    );
    // the acting dz prior: PSO only, in [0, 1], the training searches keep theirs
    let base = back.file.act;
    let a = |f: f32| grasplab::learner::qtopt::ActConfig {
        dz_down_fraction: Some(f),
        ..base
    };
    back.set_act(a(0.25)).unwrap();
    assert_eq!(back.act_maxi.pso.dz_down_fraction, 0.25);
    assert_eq!(back.maxi.pso.dz_down_fraction, 0.0);
    let e = back.set_act(a(1.5)).unwrap_err().to_string();
    assert!(
        e.contains("act.dz_down_fraction") && e.contains("[0, 1]"),
        "{e}"
    );
    // the mirror average is refused for a network trained on world-frame data
    assert_eq!(back.action_frame, ActionFrame::World);
    let m = grasplab::learner::qtopt::ActConfig {
        mirror_average: true,
        ..base
    };
    let e = back.set_act(m).unwrap_err().to_string();
    assert!(
        e.contains("act.mirror_average") && e.contains("world-frame"),
        "{e}"
    );
    assert!(
        !back.file.act.mirror_average,
        "a refused override changes nothing"
    );
    let mut c = small_file(MaximizerKind::Cem, 0.0, 16);
    c.act.dz_down_fraction = Some(0.5);
    let e = QtOpt::new(c, 16, 15, &d).err().unwrap().to_string();
    assert!(
        e.contains("act.dz_down_fraction") && e.contains("CEM"),
        "{e}"
    );
}

#[test]
fn the_cql_candidate_search_can_take_the_acting_budget() {
    use grasplab::learner::qtopt::CqlSearchBudget;
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 40);
    let mut f = small_file(MaximizerKind::Pso, 0.5, 16);
    f.train.cql_uniform = 0;
    f.train.cql_candidates = 4;
    f.pso.particles = 4;
    f.pso.iterations = 1;
    f.act.population = Some(48);
    f.act.iterations = Some(4);
    QtOpt::new(f.clone(), 16, 15, &d)
        .unwrap()
        .save(&tmp.path().join("init"))
        .unwrap();
    // the same nets and batch: only the CQL candidates differ, so the Bellman loss is equal
    // and the larger search finds candidates with higher logits (a larger CQL term)
    let mut out = Vec::new();
    for budget in [CqlSearchBudget::Train, CqlSearchBudget::Act] {
        let mut q = QtOpt::load(&tmp.path().join("init"), 16, 15, &d).unwrap();
        q.file.train.cql_search_budget = budget;
        let b = q.sample(&data);
        out.push(q.step(&b));
    }
    assert!((out[0].bellman_loss - out[1].bellman_loss).abs() < 1e-6);
    assert!(
        out[1].cql_gap > out[0].cql_gap,
        "act-budget gap {} vs train-budget gap {}",
        out[1].cql_gap,
        out[0].cql_gap
    );
    // more candidates than the acting search has particles is refused by name
    f.train.cql_search_budget = CqlSearchBudget::Act;
    f.act.population = Some(3);
    let e = f.validate().unwrap_err().to_string();
    assert!(e.contains("train.cql_candidates"), "{e}");
}

#[test]
fn checkpoint_round_trip_and_exact_resume() {
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 40);
    let file = small_file(MaximizerKind::Pso, 1.0, 16);
    let mut a = QtOpt::new(file.clone(), 16, 15, &d).unwrap();
    for _ in 0..3 {
        let b = a.sample(&data);
        a.step(&b);
    }
    let ck = tmp.path().join("ck");
    a.save(&ck).unwrap();
    let mut b = QtOpt::load(&ck, 16, 15, &d).unwrap();
    assert_eq!(b.iteration, 3);
    assert_eq!(float_tensors(&a.online), float_tensors(&b.online));
    assert_eq!(float_tensors(&a.target), float_tensors(&b.target));
    let mut la = Vec::new();
    let mut lb = Vec::new();
    for _ in 0..2 {
        let x = a.sample(&data);
        la.push(a.step(&x).loss);
        let y = b.sample(&data);
        lb.push(b.step(&y).loss);
    }
    assert_eq!(la, lb, "resumed losses equal the uninterrupted run's");
    assert_eq!(float_tensors(&a.online), float_tensors(&b.online));
}

#[test]
fn pso_beats_cem_on_rastrigin_at_equal_budget_and_batching_is_exact() {
    let d = dev();
    let n = 256usize;
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let c: Vec<f32> = (0..n * 4)
        .map(|_| rand::Rng::random_range(&mut rng, -0.5f32..0.5))
        .collect();
    let centre = Tensor::<2>::from_data(TensorData::new(c.clone(), [n, 4]), &d);
    let ids: Vec<u32> = (0..n as u32).collect();
    let cc = CemConfig::default(); // 64 x 2 = 128
    let pc = PsoConfig::default(); // 32 x 4 = 128
    assert_eq!(cc.budget(), pc.budget());
    let mut wins = 0;
    let seeds = 8;
    for seed in 0..seeds {
        let rc = cem(&cc, seed, &ids, &d, |x| neg_rastrigin(x, centre.clone()));
        let rp = pso(&pc, seed, &ids, &d, |x| neg_rastrigin(x, centre.clone()));
        let vc: f32 = rc.value.mean().into_scalar();
        let vp: f32 = rp.value.mean().into_scalar();
        eprintln!("seed {seed}: CEM {vc:.3}  PSO {vp:.3}");
        wins += (vp > vc) as u32;
    }
    assert!(wins >= 7, "PSO better than CEM in {wins} of {seeds} seeds");
    // one state searched alone gets the same answer as inside the batch
    for (kind, i) in [(MaximizerKind::Cem, 3usize), (MaximizerKind::Pso, 200)] {
        let c1 = Tensor::<2>::from_data(TensorData::new(c[i * 4..i * 4 + 4].to_vec(), [1, 4]), &d);
        let (batch, alone) = match kind {
            MaximizerKind::Cem => (
                cem(&cc, 11, &ids, &d, |x| neg_rastrigin(x, centre.clone())),
                cem(&cc, 11, &[i as u32], &d, |x| neg_rastrigin(x, c1.clone())),
            ),
            MaximizerKind::Pso => (
                pso(&pc, 11, &ids, &d, |x| neg_rastrigin(x, centre.clone())),
                pso(&pc, 11, &[i as u32], &d, |x| neg_rastrigin(x, c1.clone())),
            ),
        };
        let ba = batch.action.into_data().try_into_vec::<f32>().unwrap();
        let aa = alone.action.into_data().try_into_vec::<f32>().unwrap();
        for k in 0..4 {
            assert!(
                (ba[i * 4 + k] - aa[k]).abs() < 1e-6,
                "{kind:?} state {i} dim {k}: {} vs {}",
                ba[i * 4 + k],
                aa[k]
            );
        }
        // candidates stay in the box
        let cands = batch.candidates.into_data().try_into_vec::<f32>().unwrap();
        assert!(cands.iter().all(|v| (-1.0..=1.0).contains(v)));
    }
}

#[test]
fn short_training_ranks_successful_actions_above_failed_ones() {
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 120);
    // alpha 0.1, not 1: with alpha 1 this CQL form has no fixed point, and after
    // 150 steps the margin below sits at the threshold, moved by any change of rounding
    // (0.100 with burn's conv, 0.076 with the fast one); with 0.1 it is about 0.5.
    let mut q = QtOpt::new(small_file(MaximizerKind::Pso, 0.1, 64), 16, 15, &d).unwrap();
    let mut first = None;
    let mut last = 0.0;
    for _ in 0..150 {
        let b = q.sample(&data);
        let s = q.step(&b);
        first.get_or_insert(s.bellman_loss);
        last = s.bellman_loss;
    }
    assert!(
        last < first.unwrap(),
        "Bellman loss fell: {} -> {last}",
        first.unwrap()
    );
    // Q of the final actions of successful vs failed trajectories
    let all: Vec<u64> = (0..data.len()).collect();
    let b = data.gather(&all);
    let idx: Vec<(usize, bool)> = (0..b.size)
        .filter(|&i| b.done[i] == 1.0)
        .map(|i| (i, b.reward[i] == 1.0))
        .collect();
    let pick: Vec<u64> = idx.iter().map(|&(i, _)| i as u64).collect();
    let fb = data.gather(&pick).to_tensors(&d);
    let net = q.online.valid();
    let qv = vec1(sigmoid(net.forward(
        fb.obs,
        fb.timestep.div_scalar(15.0),
        fb.action,
    )));
    let mean = |succ: bool| {
        let v: Vec<f32> = idx
            .iter()
            .zip(&qv)
            .filter(|((_, s), _)| *s == succ)
            .map(|(_, &v)| v)
            .collect();
        v.iter().sum::<f32>() / v.len().max(1) as f32
    };
    let (qs, qf) = (mean(true), mean(false));
    assert!(
        qs > qf + 0.1,
        "Q(successful final actions) {qs} vs Q(failed) {qf}"
    );
}

/// Overfit one batch: 256 fixed transitions, no CQL, gamma = 0, so the target is the reward
/// itself (y in {0, 1}, entropy 0): the Bellman BCE must fall from about ln 2 to near the
/// entropy of y. A learner that cannot do this has a bug in its loss, gradients or optimizer.
#[test]
fn overfits_one_batch_to_the_entropy_of_its_targets() {
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 60);
    let mut f = small_file(MaximizerKind::Pso, 0.0, 256);
    f.train.gamma = 0.0;
    let mut q = QtOpt::new(f, 16, 15, &d).unwrap();
    let b = q.sample(&data);
    let rewards: Vec<f32> = b.reward.clone().into_data().try_into_vec().unwrap();
    let positives = rewards.iter().filter(|&&r| r > 0.5).count();
    assert!(
        positives > 0 && positives < 256,
        "{positives} rewarded transitions"
    );
    let first = q.step(&b).bellman_loss;
    let mut last = first;
    for _ in 0..250 {
        last = q.step(&b).bellman_loss;
    }
    assert!(
        (first - std::f32::consts::LN_2).abs() < 0.15,
        "initial BCE {first}"
    );
    assert!(
        last < 0.05,
        "BCE after 251 steps on one batch: {first} -> {last}"
    );
}

#[test]
fn pso_dz_prior_starts_that_fraction_of_particles_at_full_descent() {
    let d = dev();
    let ids: Vec<u32> = (0..5).collect();
    let mut c = PsoConfig {
        particles: 16,
        iterations: 1,
        dz_down_fraction: 0.25,
        ..Default::default()
    };
    // one iteration: the candidates are the initial particles
    let r = pso(&c, 3, &ids, &d, |x| x.narrow(2, 0, 1).squeeze_dim(2));
    let cands: Vec<f32> = r.candidates.into_data().try_into_vec().unwrap(); // [5, 16, 4]
    for s in 0..5 {
        let down = (0..16)
            .filter(|&j| cands[(s * 16 + j) * 4 + 2] == -1.0)
            .count();
        assert_eq!(down, 4, "state {s}: particles at dz = -1");
        assert!((0..4).all(|j| cands[(s * 16 + j) * 4 + 2] == -1.0));
    }
    // before any move, a score that prefers descent already has dz = -1 with the prior, not
    // without (later, clamping at the wall reaches it too)
    let score = |x: Tensor<3>| x.narrow(2, 2, 1).squeeze_dim::<2>(2).neg();
    let with: Vec<f32> = pso(&c, 3, &ids, &d, score)
        .value
        .into_data()
        .try_into_vec()
        .unwrap();
    c.dz_down_fraction = 0.0;
    let without: Vec<f32> = pso(&c, 3, &ids, &d, score)
        .value
        .into_data()
        .try_into_vec()
        .unwrap();
    assert!(with.iter().all(|&v| v == 1.0), "{with:?}");
    assert!(without.iter().all(|&v| v < 1.0), "{without:?}");
    c.dz_down_fraction = 1.5;
    let e = c.validate().unwrap_err().to_string();
    assert!(
        e.contains("pso.dz_down_fraction") && e.contains("[0, 1]"),
        "{e}"
    );
}

#[test]
fn clipped_double_q_takes_the_minimum_and_its_lagged_net_is_copied_and_saved() {
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 40);
    let mut f = small_file(MaximizerKind::Pso, 0.5, 16);
    f.train.double_q_lag = 3;
    let mut a = QtOpt::new(f.clone(), 16, 15, &d).unwrap();
    f.train.double_q_lag = 0;
    let mut b = QtOpt::new(f, 16, 15, &d).unwrap();
    assert!(b.target2.is_none());
    let batch = a.sample(&data);
    // the lagged net starts as the target: the minimum changes nothing
    let (sa, sb) = (a.step(&batch), b.step(&batch));
    assert_eq!(sa.target, sb.target);
    assert_eq!(sa.loss, sb.loss);
    // a lagged net that differs can only lower the targets
    a.target2 = Some(locked(|| a.file.qnet.init(16, &d)));
    let (sa, sb) = (a.step(&batch), b.step(&batch));
    assert!(sa.target < sb.target, "{} vs {}", sa.target, sb.target);
    // after iteration 3 the lagged net is a copy of the target
    a.step(&batch);
    assert_eq!(a.iteration, 3);
    let (t, t2) = (
        float_tensors(&a.target),
        float_tensors(a.target2.as_ref().unwrap()),
    );
    assert_eq!(t, t2);
    // and it is part of the checkpoint: a resumed learner steps identically
    a.step(&batch);
    let ck = tmp.path().join("ck");
    a.save(&ck).unwrap();
    let mut a2 = QtOpt::load(&ck, 16, 15, &d).unwrap();
    assert_eq!(
        float_tensors(a.target2.as_ref().unwrap()),
        float_tensors(a2.target2.as_ref().unwrap())
    );
    let b2 = a.sample(&data);
    assert_eq!(a.step(&b2).loss, a2.step(&b2).loss);
    let mut f = small_file(MaximizerKind::Pso, 0.5, 16);
    f.train.double_q_lag = 200_000;
    let e = f.validate().unwrap_err().to_string();
    assert!(
        e.contains("train.double_q_lag") && e.contains("0..=100000"),
        "{e}"
    );
}

#[test]
fn shift_augmentation_moves_the_images_only_is_keyed_by_iteration_and_checks_its_key() {
    use grasplab::learner::qtopt::shift_batch;
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 40);
    let q = QtOpt::new(small_file(MaximizerKind::Pso, 0.1, 16), 16, 15, &d).unwrap();
    let b = q.sample(&data);
    let v4 = |t: &Tensor<4>| t.clone().into_data().try_to_vec::<f32>().unwrap();
    let v2 = |t: &Tensor<2>| t.clone().into_data().try_to_vec::<f32>().unwrap();
    let a = shift_batch(&b, 0, 5, 2);
    let again = shift_batch(&b, 0, 5, 2);
    let other = shift_batch(&b, 0, 6, 2);
    assert_eq!(
        v4(&a.obs),
        v4(&again.obs),
        "the same (seed, iteration): the same shifts"
    );
    assert_ne!(v4(&a.obs), v4(&b.obs), "s moved");
    assert_ne!(v4(&a.next_obs), v4(&b.next_obs), "s' moved");
    assert_ne!(
        v4(&a.obs),
        v4(&other.obs),
        "another iteration, other shifts"
    );
    assert_eq!(v2(&a.action), v2(&b.action), "the action is not shifted");
    // a crop of the padded image: every value of the shifted image is one of the original's
    let orig = v4(&b.obs);
    let (lo, hi) = orig
        .iter()
        .fold((f32::MAX, f32::MIN), |(l, h), &x| (l.min(x), h.max(x)));
    assert!(v4(&a.obs).iter().all(|&x| (lo..=hi).contains(&x)));
    // a step with the augmentation differs from one without, and is deterministic
    let step = |pad: usize| {
        let mut f = small_file(MaximizerKind::Pso, 0.1, 16);
        f.train.shift_pad = pad;
        let mut q = QtOpt::new(f, 16, 15, &d).unwrap();
        let b = q.sample(&data);
        q.step(&b).loss
    };
    assert_eq!(step(2), step(2));
    assert_ne!(step(2), step(0));
    // bad values name the key and the range
    let mut f = small_file(MaximizerKind::Pso, 0.1, 16);
    f.train.shift_pad = 9;
    let e = f.validate().unwrap_err().to_string();
    assert!(e.contains("train.shift_pad") && e.contains("0..=8"), "{e}");
    let mut f = small_file(MaximizerKind::Pso, 0.1, 16);
    f.train.shift_pad = 8;
    let e = QtOpt::new(f, 16, 15, &d).err().unwrap().to_string();
    assert!(e.contains("train.shift_pad") && e.contains("0..=7"), "{e}");
}

#[test]
fn weight_decay_shrinks_every_parameter_by_lr_times_decay_and_resumes_exactly() {
    // AdamW's decoupled decay: from the same init and batch, one step with decay w gives
    // p_adam - lr * w * p_init in every trained parameter (the Adam part is the same, since
    // the gradient is), and leaves the BatchNorm running statistics (not parameters) alone.
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 40);
    let (lr, w) = (0.01f32, 0.5f32);
    let learner = |wd: f32| {
        let mut f = small_file(MaximizerKind::Pso, 0.1, 16);
        f.train.lr = lr as f64;
        f.train.weight_decay = wd;
        QtOpt::new(f, 16, 15, &d).unwrap()
    };
    let mut plain = learner(0.0);
    let mut decayed = learner(w);
    let init = float_tensors(&plain.online);
    assert_eq!(init, float_tensors(&decayed.online), "the same init");
    let b = plain.sample(&data);
    plain.step(&b);
    decayed.step(&b);
    let (p, q) = (float_tensors(&plain.online), float_tensors(&decayed.online));
    let (mut shrunk, mut untouched) = (0usize, 0usize);
    for ((p, q), i) in p.iter().zip(&q).zip(&init) {
        for ((&p, &q), &i) in p.iter().zip(q).zip(i) {
            let expect = lr * w * i;
            if p == q {
                untouched += 1;
            } else {
                assert!(
                    ((p - q) - expect).abs() <= 1e-6 + 1e-3 * expect.abs(),
                    "p {p} q {q} init {i}: the difference should be lr * w * init = {expect}"
                );
                shrunk += 1;
            }
        }
    }
    assert!(
        shrunk > 10 * untouched.max(1),
        "{shrunk} shrunk, {untouched} not"
    );
    // AdamW's state survives a checkpoint: the resumed learner steps as the original
    let ck = tmp.path().join("ck");
    decayed.save(&ck).unwrap();
    let mut back = QtOpt::load(&ck, 16, 15, &d).unwrap();
    let x = decayed.sample(&data);
    let y = back.sample(&data);
    assert_eq!(decayed.step(&x).loss, back.step(&y).loss);
    assert_eq!(float_tensors(&decayed.online), float_tensors(&back.online));
    // bad values name the key and the range
    let mut f = small_file(MaximizerKind::Pso, 0.1, 16);
    f.train.weight_decay = 1.5;
    let e = f.validate().unwrap_err().to_string();
    assert!(
        e.contains("train.weight_decay") && e.contains("[0, 1]"),
        "{e}"
    );
    f.train.weight_decay = -0.1;
    assert!(f.validate().is_err());
}

#[test]
fn mirror_augmentation_matches_its_reference_is_keyed_by_iteration_and_needs_the_gripper_frame() {
    use grasplab::learner::qtopt::{mirror_action, mirror_batch, mirror_codes, mirror_pixel};
    let d = dev();
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(&tmp.path().join("d"), 40);
    // 13 samples of 16 x 16: not a multiple of anything
    let q = QtOpt::new(small_file(MaximizerKind::Pso, 0.1, 13), 16, 15, &d).unwrap();
    let b = q.sample(&data);
    let v4 = |t: &Tensor<4>| t.clone().into_data().try_to_vec::<f32>().unwrap();
    let v2 = |t: &Tensor<2>| t.clone().into_data().try_to_vec::<f32>().unwrap();
    let m = mirror_batch(&b, 3, 7);
    let codes = mirror_codes(3, 7, 13);
    assert_eq!(
        codes,
        mirror_codes(3, 7, 13),
        "the same (seed, iteration), the same codes"
    );
    assert_ne!(
        codes,
        mirror_codes(3, 8, 13),
        "another iteration, other codes"
    );
    assert!(
        (0..4u8).all(|c| codes.contains(&c)),
        "all four mirrors drawn: {codes:?}"
    );
    // the device gather against the host reference, for s and s', every channel
    let (o, mo, n, mn) = (v4(&b.obs), v4(&m.obs), v4(&b.next_obs), v4(&m.next_obs));
    let hw = 16 * 16;
    for (k, &code) in codes.iter().enumerate() {
        for ch in 0..4 {
            for i in 0..16 {
                for j in 0..16 {
                    let (r, c) = mirror_pixel(i, j, 16, 16, code);
                    let at = |v: &[f32], i: usize, j: usize| v[(k * 4 + ch) * hw + i * 16 + j];
                    assert_eq!(at(&mo, i, j), at(&o, r, c), "s, sample {k} code {code}");
                    assert_eq!(at(&mn, i, j), at(&n, r, c), "s', sample {k} code {code}");
                }
            }
        }
    }
    // the action: known signs per code
    assert_eq!(mirror_action([0.1, 0.2, 0.3, 0.4], 0), [0.1, 0.2, 0.3, 0.4]);
    assert_eq!(
        mirror_action([0.1, 0.2, 0.3, 0.4], 1),
        [-0.1, 0.2, 0.3, -0.4]
    );
    assert_eq!(
        mirror_action([0.1, 0.2, 0.3, 0.4], 2),
        [0.1, -0.2, 0.3, -0.4]
    );
    assert_eq!(
        mirror_action([0.1, 0.2, 0.3, 0.4], 3),
        [-0.1, -0.2, 0.3, 0.4]
    );
    let (a, ma) = (v2(&b.action), v2(&m.action));
    for (k, &code) in codes.iter().enumerate() {
        let want = mirror_action([a[4 * k], a[4 * k + 1], a[4 * k + 2], a[4 * k + 3]], code);
        assert_eq!(&ma[4 * k..4 * k + 4], &want[..], "sample {k} code {code}");
    }
    // a mirror is its own inverse: the same codes twice give the batch back
    let back = mirror_batch(&m, 3, 7);
    assert_eq!(v4(&back.obs), o);
    assert_eq!(v2(&back.action), a);
    assert_eq!(
        vec1(m.reward.clone()),
        vec1(b.reward.clone()),
        "rewards untouched"
    );
    // a step with the mirror differs from one without, and is deterministic
    let step = |mirror: bool| {
        let mut f = small_file(MaximizerKind::Pso, 0.1, 16);
        f.train.mirror = mirror;
        let mut q = QtOpt::new(f, 16, 15, &d).unwrap();
        let b = q.sample(&data);
        q.step(&b).loss
    };
    assert_eq!(step(true), step(true));
    assert_ne!(step(true), step(false));
    // world-frame data is refused, by name, before any output is written
    let world = tmp.path().join("world");
    tiny_dataset_in(&world, 10, ActionFrame::World);
    let mut f = small_file(MaximizerKind::Pso, 0.1, 8);
    f.train.mirror = true;
    f.train.iterations = 1;
    let out = tmp.path().join("run");
    let topts = train_opts(&world, &out);
    let e = grasplab::learner::qtopt::train(f, &topts, None)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("train.mirror") && e.contains("world-frame"),
        "{e}"
    );
    assert!(!out.exists(), "no run directory on bad input");
}

#[test]
fn mirror_average_scores_are_mirror_invariant_and_average_the_four_views() {
    use grasplab::learner::eval::{mirror_encode, mirror_mean_logits};
    use grasplab::learner::qtopt::{check_mirror_frame, mirror_action, mirror_pixel};
    let d = dev();
    let (n, p, r) = (5usize, 7usize, 12usize);
    let net = locked(|| {
        d.seed(5);
        QNetConfig {
            conv_widths: [8, 8, 8],
            hidden: [16, 16],
            ..Default::default()
        }
        .init(r, &d)
    });
    let obs = random::<4>([n, 4, r, r], Distribution::Default, &d);
    let t = Tensor::<1>::from_data(TensorData::new(vec![0.0f32, 0.2, 0.4, 0.6, 0.8], [n]), &d);
    let x = random::<3>([n, p, 4], Distribution::Uniform(-1.0, 1.0), &d);
    let ov = obs.clone().into_data().try_to_vec::<f32>().unwrap();
    let xv = x.clone().into_data().try_to_vec::<f32>().unwrap();
    let mirrored = |code: u8| {
        let mut o = vec![0.0f32; ov.len()];
        for k in 0..n * 4 {
            for i in 0..r {
                for j in 0..r {
                    let (a, b) = mirror_pixel(i, j, r, r, code);
                    o[k * r * r + i * r + j] = ov[k * r * r + a * r + b];
                }
            }
        }
        let xs: Vec<f32> = xv
            .chunks(4)
            .flat_map(|a| mirror_action([a[0], a[1], a[2], a[3]], code))
            .collect();
        (
            Tensor::<4>::from_data(TensorData::new(o, [n, 4, r, r]), &d),
            Tensor::<3>::from_data(TensorData::new(xs, [n, p, 4]), &d),
        )
    };
    let score = |o: Tensor<4>, x: Tensor<3>| {
        let enc = mirror_encode(&net, o, t.clone());
        mirror_mean_logits(&net, &enc, x)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
    };
    let base = score(obs.clone(), x.clone());
    // known answer: the mean of the four plain scores of the host-mirrored pairs
    let plain = |o: Tensor<4>, x: Tensor<3>| {
        let enc = net.encode(o, t.clone());
        net.head(enc, x).into_data().try_to_vec::<f32>().unwrap()
    };
    let views: Vec<Vec<f32>> = (0..4u8)
        .map(|c| {
            let (o, x) = mirrored(c);
            plain(o, x)
        })
        .collect();
    for i in 0..n * p {
        let mean = views.iter().map(|v| v[i]).sum::<f32>() / 4.0;
        assert!((base[i] - mean).abs() < 1e-5, "{i}: {} vs {mean}", base[i]);
    }
    assert!(
        (0..n * p).any(|i| (views[0][i] - views[1][i]).abs() > 1e-3),
        "an untrained net is not itself mirror-invariant"
    );
    // invariance: a mirrored state with the mirrored candidates scores the same
    for code in 1..4u8 {
        let (o, x) = mirrored(code);
        let m = score(o, x);
        for i in 0..n * p {
            assert!((m[i] - base[i]).abs() < 1e-5, "code {code}, {i}");
        }
    }
    // the gripper frame only, by name
    let mut f = TrainFile::default();
    assert!(check_mirror_frame(&f, ActionFrame::World).is_ok());
    f.act.mirror_average = true;
    assert!(check_mirror_frame(&f, ActionFrame::Gripper).is_ok());
    let e = check_mirror_frame(&f, ActionFrame::World)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("act.mirror_average") && e.contains("world-frame"),
        "{e}"
    );
}

#[test]
fn kept_checkpoints_hold_every_saved_iteration_and_load() {
    use grasplab::learner::qtopt::{load_checkpoint, train};
    use grasplab::learner::run::RunDir;
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("d");
    let data = tiny_dataset(&data_dir, 20);
    let mut f = small_file(MaximizerKind::Pso, 0.1, 8);
    f.train.iterations = 5;
    f.train.checkpoint_every = 2;
    f.train.eval_every = 0;
    f.train.keep_checkpoints = true;
    f.pso.particles = 4;
    f.pso.iterations = 2;
    f.train.cql_candidates = 2;
    let out = tmp.path().join("run");
    train(f, &train_opts(&data_dir, &out), None).unwrap();
    let rd = RunDir::new(&out);
    let mut kept: Vec<String> = std::fs::read_dir(out.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    kept.sort();
    // every 2 iterations and the last one, beside latest; no temporary left
    assert_eq!(kept, ["it0000002", "it0000004", "it0000005", "latest"]);
    for it in [2u64, 4, 5] {
        let st = QtOpt::read_state(&rd.kept_checkpoint(it)).unwrap();
        assert_eq!(st.iteration, it);
    }
    let read = |p: std::path::PathBuf| std::fs::read(p.join("online.bpk")).unwrap();
    assert_eq!(read(rd.kept_checkpoint(5)), read(rd.checkpoint()));
    assert_ne!(read(rd.kept_checkpoint(2)), read(rd.checkpoint()));
    // a kept checkpoint loads to act like any other
    let (q, _) = load_checkpoint(&rd.kept_checkpoint(2), &data.sim, &dev()).unwrap();
    assert_eq!(q.iteration, 2);
}

/// Evaluation searches only the envs whose episode still runs (`Greedy::skip_idle`, the CPU
/// path): every running env gets the same action as in a full-batch search, at every step,
/// to 1e-6 (the searches are keyed by env id; only the batch size differs), so the
/// episodes are the same.
#[test]
fn searching_only_running_envs_chooses_the_same_actions() {
    use grasplab::config::{Scene, SimConfig};
    use grasplab::learner::eval::Greedy;
    use grasplab::sim::rollout::{Recorder, rollout};
    use grasplab::sim::{AnySim, FLAG_IDLE, PolicyKind, SimSetup};
    struct Actions {
        /// per step, per env: Some(action) while it runs
        steps: Vec<Vec<Option<[f32; 4]>>>,
        running: Vec<bool>,
    }
    impl Recorder for Actions {
        fn before(&mut self, sim: &AnySim, _t: u32) -> grasplab::Result<()> {
            self.running = sim
                .states()?
                .iter()
                .map(|s| s.flags & FLAG_IDLE == 0)
                .collect();
            Ok(())
        }
        fn after(&mut self, _: &AnySim, _t: u32, a: &[[f32; 4]]) -> grasplab::Result<()> {
            let row = a
                .iter()
                .zip(&self.running)
                .map(|(a, &r)| r.then_some(*a))
                .collect();
            self.steps.push(row);
            Ok(())
        }
    }
    let dev = Device::flex();
    let mut f = TrainFile::default();
    f.qnet.conv_widths = [8, 8, 8];
    f.qnet.hidden = [16, 16];
    f.pso.particles = 32;
    f.pso.iterations = 3;
    f.train.cql_candidates = 4;
    f.act.mirror_average = true;
    let q = QtOpt::new(f, 16, 15, &dev).unwrap();
    let net = q.policy_net();
    let mut setup = SimSetup::new(
        SimConfig {
            scene: Scene::Single,
            resolution: 16,
            action_frame: ActionFrame::Gripper,
            // just above the closing height, so that the untrained net's episodes end at
            // different steps (any dz below -0.5 closes) instead of all timing out
            start_height: 0.1,
            grasp_height: 0.07,
            ..Default::default()
        },
        PolicyKind::Random,
        4,
    );
    setup.auto_reset = false;
    let n = 37;
    let run = |skip_idle: bool| {
        let mut sim = AnySim::new(&setup, n, None).unwrap();
        let policy = Greedy {
            net: &net,
            maxi: &q.act_maxi,
            dev: &dev,
            seed: 9,
            id_base: Some(0),
            checkpoint: None,
            mirror_average: true,
            skip_idle,
        };
        let mut rec = Actions {
            steps: Vec::new(),
            running: Vec::new(),
        };
        let t0 = std::time::Instant::now();
        let stats = rollout(&mut sim, &policy, Some(&mut rec)).unwrap();
        (stats, rec.steps, t0.elapsed().as_secs_f64())
    };
    let (full, full_a, full_s) = run(false);
    let (skip, skip_a, skip_s) = run(true);
    assert_eq!(full.successes, skip.successes);
    assert_eq!(full.steps, skip.steps);
    let mut worst = 0f32;
    let mut compared = 0;
    for (a, b) in full_a.iter().zip(&skip_a) {
        for (x, y) in a.iter().zip(b) {
            assert_eq!(x.is_some(), y.is_some(), "the same envs run");
            if let (Some(x), Some(y)) = (x, y) {
                compared += 1;
                for k in 0..4 {
                    worst = worst.max((x[k] - y[k]).abs());
                }
            }
        }
    }
    eprintln!(
        "{compared} running-env actions of {} env steps, largest difference {worst:e}; full batch {full_s:.2} s, running envs only {skip_s:.2} s",
        n * 15
    );
    assert!(worst <= 1e-6, "{worst}");
    // the episodes end at different steps, early enough for the skipping to matter
    assert!(compared > n && compared < n * 15 * 3 / 4, "{compared}");
}
