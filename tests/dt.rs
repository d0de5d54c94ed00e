//! The Decision Transformer baseline: the causal mask, return conditioning on a
//! dataset where only one action decides the outcome, exact resume, and bad values.

use burn::tensor::{Distribution, Tensor, TensorData};
use grasplab::learner::drqv2::Trajectory;
use grasplab::learner::dt::{Dt, DtConfig, dt_batch, train_dt};
use grasplab::learner::harness::TrainOpts;

mod common;

fn dev() -> burn::tensor::Device {
    burn::tensor::Device::flex()
}

fn vals<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

fn small() -> DtConfig {
    DtConfig {
        d_model: 32,
        n_layers: 2,
        n_heads: 2,
        conv_widths: [8, 8, 8],
        batch_size: 32,
        warmup_steps: 10,
        lr: 1e-3,
        ..Default::default()
    }
}

#[test]
fn the_output_at_step_t_ignores_later_tokens_and_its_own_action() {
    let (b, t, r) = (2, 5, 16);
    let dt = Dt::new(small(), r, t, &dev()).unwrap();
    let net = burn::module::Module::valid(&dt.net);
    let rtg = Tensor::<2>::random([b, t], Distribution::Default, &dev());
    let obs = Tensor::<5>::random([b, t, 4, r, r], Distribution::Default, &dev());
    let act = Tensor::<3>::random([b, t, 4], Distribution::Uniform(-1.0, 1.0), &dev());
    let base = vals(net.forward(rtg.clone(), obs.clone(), act.clone()));
    // change a_2 and every token of steps 3 and 4
    let k = 2;
    let mut a2 = vals(act.clone());
    let mut r2 = vals(rtg.clone());
    let mut o2 = vals(obs.clone());
    for i in 0..b {
        for s in k..t {
            for c in 0..4 {
                a2[(i * t + s) * 4 + c] = -a2[(i * t + s) * 4 + c];
            }
            if s > k {
                r2[i * t + s] += 1.0;
                let hw = 4 * r * r;
                for v in &mut o2[(i * t + s) * hw..(i * t + s + 1) * hw] {
                    *v = 1.0 - *v;
                }
            }
        }
    }
    let t3 = |v: Vec<f32>| Tensor::<3>::from_data(TensorData::new(v, [b, t, 4]), &dev());
    let t2 = |v: Vec<f32>| Tensor::<2>::from_data(TensorData::new(v, [b, t]), &dev());
    let t5 = |v: Vec<f32>| Tensor::<5>::from_data(TensorData::new(v, [b, t, 4, r, r]), &dev());
    let out = vals(net.forward(t2(r2), t5(o2), t3(a2)));
    for i in 0..b {
        for s in 0..t {
            let same = (0..4).all(|c| {
                let j = (i * t + s) * 4 + c;
                (base[j] - out[j]).abs() < 1e-5
            });
            assert_eq!(same, s <= k, "env {i} step {s}: unchanged iff s <= {k}");
        }
    }
}

/// Two-step trajectories of noise images where the outcome is decided by the sign of the
/// second action's dx alone: successes have dx > 0.
fn one_action_dataset(n: usize, res: usize) -> Vec<Trajectory> {
    let hw = res * res;
    (0..n)
        .map(|k| {
            let u = |i: u32| {
                grasplab::rng::draw_range(grasplab::rng::stream_key(9, k as u32, 0), i, -1.0, 1.0)
            };
            let ok = k % 2 == 0;
            let dx = (0.3 + 0.6 * u(0).abs()) * if ok { 1.0 } else { -1.0 };
            Trajectory {
                env: k as u32,
                episode: 0,
                rgb: (0..3 * hw * 3)
                    .map(|i| ((i * 31 + k * 7) % 251) as u8)
                    .collect(),
                depth: vec![30000; hw * 3],
                actions: vec![[u(1), u(2), -1.0, u(3)], [dx, u(4), -1.0, u(5)]],
                rewards: vec![0.0, ok as u8 as f32],
                success: ok,
            }
        })
        .collect()
}

#[test]
fn conditioned_on_return_1_it_picks_the_deciding_action_and_on_0_the_other() {
    let res = 16;
    let trajs = one_action_dataset(256, res);
    let mut dt = Dt::new(small(), res, 2, &dev()).unwrap();
    for it in 0..250 {
        let b = dt_batch(&trajs, res, 2, 32, 0, it, &dev());
        dt.step(&b);
    }
    let net = burn::module::Module::valid(&dt.net);
    let b = dt_batch(&trajs, res, 2, 64, 1, 12345, &dev());
    let rate = |ret: f32| {
        let r = Tensor::<2>::full([64, 2], ret, &dev());
        let p = vals(net.forward(r, b.obs.clone(), b.actions.clone()));
        // a "success" of the policy: its second action has dx > 0
        (0..64).filter(|i| p[(i * 2 + 1) * 4] > 0.0).count() as f64 / 64.0
    };
    let (hi, lo) = (rate(1.0), rate(0.0));
    assert!(hi > 0.9 && lo < 0.1, "return 1: {hi}, return 0: {lo}");
}

#[test]
fn the_fast_and_burn_convs_train_the_same_network() {
    // dt.conv = "fast" (learner::conv's forward and backward) and "burn" (burn's Conv2d and
    // its generic backward) are one function: the same initial net takes the same SGD steps
    use grasplab::learner::qnet::ConvImpl;
    let res = 16;
    let trajs = one_action_dataset(64, res);
    let losses = |conv: ConvImpl| -> Vec<f32> {
        let mut dt = Dt::new(DtConfig { conv, ..small() }, res, 2, &dev()).unwrap();
        (0..5)
            .map(|it| dt.step(&dt_batch(&trajs, res, 2, 16, 0, it, &dev())))
            .collect()
    };
    let (fast, burn) = (losses(ConvImpl::Fast), losses(ConvImpl::Burn));
    for (i, (a, b)) in fast.iter().zip(&burn).enumerate() {
        assert!(
            (a - b).abs() <= 1e-4 * b.abs().max(1e-3),
            "step {i}: fast {a} burn {b} ({fast:?} vs {burn:?})"
        );
    }
    assert!(fast[4] < fast[0], "it learns: {fast:?}");
}

#[test]
fn padding_to_the_longest_trajectory_in_the_batch_is_padding_to_t_max() {
    // dt_batch pads to the batch's longest trajectory; the same batch padded to t_max with
    // more zero steps takes the same SGD step (causal mask, padded steps out of the loss)
    use burn::tensor::Tensor;
    let res = 16;
    let trajs = one_action_dataset(32, res); // every trajectory 2 steps long
    let b = dt_batch(&trajs, res, 6, 8, 0, 3, &dev());
    assert_eq!(
        b.obs.dims()[1],
        2,
        "padded to the longest (2), not to t_max (6)"
    );
    let pad = |x: Tensor<3>| {
        let [n, _, c] = x.dims();
        Tensor::cat(vec![x, Tensor::zeros([n, 4, c], &dev())], 1)
    };
    let [n, _, c, h, w] = b.obs.dims();
    let long = grasplab::learner::dt::DtBatch {
        rtg: pad(b.rtg.clone().unsqueeze_dim(2)).squeeze_dim(2),
        obs: Tensor::cat(
            vec![b.obs.clone(), Tensor::zeros([n, 4, c, h, w], &dev())],
            1,
        ),
        actions: pad(b.actions.clone()),
        mask: pad(b.mask.clone().unsqueeze_dim(2)).squeeze_dim(2),
    };
    assert_eq!(long.obs.dims()[1], 6);
    let run = |batch: &grasplab::learner::dt::DtBatch| {
        let mut dt = Dt::new(small(), res, 6, &dev()).unwrap();
        let loss = dt.step(batch);
        let after = vals(burn::module::Module::valid(&dt.net).forward(
            b.rtg.clone(),
            b.obs.clone(),
            b.actions.clone(),
        ));
        (loss, after)
    };
    let ((l1, p1), (l2, p2)) = (run(&b), run(&long));
    assert!((l1 - l2).abs() < 1e-5, "loss {l1} vs {l2}");
    let worst = p1
        .iter()
        .zip(&p2)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst < 1e-4, "after one step the nets differ by {worst}");
}

#[test]
fn dt_train_resumes_exactly_and_rejects_bad_values() {
    let tmp = std::env::temp_dir().join(format!("grasplab-dt-{}", std::process::id()));
    let data = tmp.join("d");
    common::collect_in(&data, &common::tiny_spec(30, 30, 2), 30);
    let cfg = DtConfig {
        batch_size: 4,
        iterations: 8,
        eval_every: 4,
        eval_episodes: 4,
        checkpoint_every: 4,
        ..small()
    };
    let opts = |out: &str, resume: bool| TrainOpts {
        resume,
        force: !resume,
        ..TrainOpts::offline(&data, tmp.join(out))
    };
    let full = train_dt(cfg.clone(), &opts("a", false), None).unwrap();
    assert_eq!(full.iterations, 8);
    assert_eq!(full.train.points, 3, "evaluations at 0, 4, 8");
    let half = DtConfig {
        iterations: 4,
        ..cfg.clone()
    };
    train_dt(half, &opts("b", false), None).unwrap();
    let resumed = train_dt(cfg.clone(), &opts("b", true), None).unwrap();
    // losses and learning rates identical (the ms column is wall time)
    let log = |d: &str| -> Vec<String> {
        std::fs::read_to_string(tmp.join(d).join("train_log.csv"))
            .unwrap()
            .lines()
            .map(|l| l.rsplit_once(',').unwrap().0.to_string())
            .collect()
    };
    assert_eq!(log("a"), log("b"));
    // a resume with nothing left to train keeps the step time of the summary it replaces
    let again = train_dt(cfg, &opts("b", true), None).unwrap();
    assert!(resumed.ms_per_iteration > 0.0);
    // read back from summary.json: serde_json's default float parsing may round the last
    // bit (no `float_roundtrip` feature), so equal up to one part in 1e12
    let rel = (again.ms_per_iteration - resumed.ms_per_iteration).abs() / resumed.ms_per_iteration;
    assert!(
        rel < 1e-12,
        "{} vs {}",
        again.ms_per_iteration,
        resumed.ms_per_iteration
    );
    let bad = DtConfig {
        d_model: 30,
        n_heads: 4,
        ..Default::default()
    };
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("dt.n_heads") && e.contains("divisor"), "{e}");
    let _ = std::fs::remove_dir_all(&tmp);
}
