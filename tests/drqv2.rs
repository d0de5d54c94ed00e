//! Known answers for DrQ-v2's building blocks (issue 11): the random shift, n-step returns,
//! the clipped double-Q target, and the config's checks.

use burn::tensor::{Tensor, TensorData};
use grasplab::learner::drqv2::{DrqV2Config, clipped_target, nstep_return, random_shift};

fn dev() -> burn::tensor::Device {
    burn::tensor::Device::flex()
}

fn vals<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

#[test]
fn random_shift_moves_pixels_and_replicates_edges() {
    // one 1-channel 3x4 image with pixel value 10 r + c, and a second channel = -value
    let (h, w) = (3usize, 4usize);
    let img: Vec<f32> = (0..h * w).map(|k| (10 * (k / w) + k % w) as f32).collect();
    let mut data = img.clone();
    data.extend(img.iter().map(|v| -v));
    let mut two = data.clone();
    two.extend(data.iter().copied()); // the same image twice (B = 2, C = 2)
    let obs = Tensor::<4>::from_data(TensorData::new(two, [2, 2, h, w]), &dev());
    let pad = 2;
    // sample 0: the centre crop (dy = dx = pad) is the identity; sample 1: dy = 0, dx = 4,
    // i.e. the view moves up by 2 rows and right by 2 columns
    let out = vals(random_shift(obs, &[(pad, pad), (0, 2 * pad)], pad));
    let n = 2 * h * w;
    assert_eq!(&out[..h * w], &img[..], "centre crop = identity");
    let s1 = &out[n..n + h * w];
    // out(i, j) = in(clamp(i - 2), clamp(j + 2)), edges replicated
    for i in 0..h {
        for j in 0..w {
            let si = (i as i64 - 2).clamp(0, h as i64 - 1) as usize;
            let sj = (j + 2).min(w - 1);
            assert_eq!(s1[i * w + j], (10 * si + sj) as f32, "({i}, {j})");
        }
    }
    // the second channel shifts the same way
    assert_eq!(out[n + h * w], -s1[0]);
    // pad 0 is the identity
    let obs = Tensor::<4>::from_data(TensorData::new(img.clone(), [1, 1, h, w]), &dev());
    assert_eq!(vals(random_shift(obs, &[(0, 0)], 0)), img);
}

#[test]
fn nstep_returns_have_known_answers() {
    // a 5-step episode with its reward at the end, gamma 0.5
    let r = [0.0, 0.0, 0.0, 0.0, 1.0];
    // from t = 0 with n = 3: no reward yet, bootstrap from s_3 with discount 0.125
    assert_eq!(nstep_return(&r, 0, 3, 0.5, true), (0.0, 0.125, false));
    // from t = 2: rewards r2..r4 -> 0.25, the episode ends inside the window: terminal
    assert_eq!(nstep_return(&r, 2, 3, 0.5, true), (0.25, 0.125, true));
    // from t = 3: only 2 steps left -> m = 2
    assert_eq!(nstep_return(&r, 3, 3, 0.5, true), (0.5, 0.25, true));
    // a trajectory cut by a timeout (not an episode end) bootstraps at its last state
    assert_eq!(
        nstep_return(&[0.0, 0.0], 0, 3, 0.5, false),
        (0.0, 0.25, false)
    );
    // n = 1 is the one-step target
    assert_eq!(nstep_return(&r, 4, 1, 0.99, true), (1.0, 0.99, true));
}

#[test]
fn clipped_double_q_target_matches_a_hand_computation() {
    let t = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [3]), &dev());
    let y = clipped_target(
        t(vec![0.0, 0.5, 1.0]),    // n-step returns
        t(vec![0.9, 0.81, 0.729]), // gamma^m
        t(vec![0.0, 0.0, 1.0]),    // terminal
        t(vec![0.4, 0.2, 5.0]),    // Q1'
        t(vec![0.3, 0.6, 5.0]),    // Q2'
    );
    let want = [0.9 * 0.3, 0.5 + 0.81 * 0.2, 1.0];
    for (a, b) in vals(y).iter().zip(want) {
        assert!((a - b).abs() < 1e-6, "{a} vs {b}");
    }
}

#[test]
fn config_defaults_schedule_and_bad_values() {
    let c = DrqV2Config::default();
    c.validate().unwrap();
    assert_eq!(
        (c.nstep, c.gamma, c.tau, c.lr, c.batch_size),
        (3, 0.99, 0.01, 1e-4, 256)
    );
    assert_eq!(c.std_at(0), 1.0);
    assert!((c.std_at(50_000) - 0.55).abs() < 1e-6);
    assert!((c.std_at(10_000_000) - 0.1).abs() < 1e-6);
    let bad = DrqV2Config {
        nstep: 0,
        ..Default::default()
    };
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("drqv2.nstep") && e.contains("1..=10"), "{e}");
}

#[test]
fn networks_have_drqv2_shapes_and_the_critic_loss_reaches_the_encoder() {
    use burn::tensor::Distribution;
    use grasplab::learner::drqv2::encoder_side;
    assert_eq!(encoder_side(84), 35, "DrQ-v2's 84 x 84 -> 35 x 35");
    let cfg = DrqV2Config {
        hidden: 32,
        ..Default::default()
    };
    let ad = dev().autodiff();
    let res = 24;
    let side = encoder_side(res);
    let repr = cfg.conv_channels * side * side;
    let enc = cfg.encoder(4, &ad);
    let actor = cfg.actor(repr, &ad);
    let critic = cfg.critic(repr, &ad);
    let obs = Tensor::<4>::random([3, 4, res, res], Distribution::Default, &ad);
    let h = enc.forward(obs);
    assert_eq!(h.dims(), [3, repr]);
    let mu = actor.mean(h.clone());
    assert_eq!(mu.dims(), [3, 4]);
    assert!(
        vals(mu.clone().without_autodiff())
            .iter()
            .all(|v| v.abs() < 1.0)
    );
    let (q1, q2) = critic.forward(h, mu.detach());
    assert_eq!((q1.dims(), q2.dims()), ([3], [3]));
    // twin heads are initialised independently
    assert_ne!(
        vals(q1.clone().without_autodiff()),
        vals(q2.clone().without_autodiff())
    );
    let loss = (q1.powi_scalar(2) + q2.powi_scalar(2)).mean();
    let grads = loss.backward();
    let g = burn::module::Module::num_params(&enc);
    assert!(g > 0);
    let mut nonzero = 0;
    // every encoder conv weight receives a gradient from the critic loss
    struct Count<'a>(&'a burn::tensor::Gradients, &'a mut usize);
    impl burn::module::ModuleVisitor for Count<'_> {
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
            if let Some(g) = p.val().grad(self.0)
                && vals(g).iter().any(|v| *v != 0.0)
            {
                *self.1 += 1;
            }
        }
    }
    burn::module::Module::visit(&enc, &mut Count(&grads, &mut nonzero));
    assert_eq!(nonzero, 8, "4 conv weights + 4 biases");
}
