//! Known answers for DrQ-v2's building blocks: the random shift, n-step returns,
//! the clipped double-Q target, and the config's checks.

use burn::tensor::{Tensor, TensorData};
use grasplab::learner::augment::{random_shift, random_shift_ops};
use grasplab::learner::drqv2::{DrqV2Config, clipped_target, nstep_return};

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
fn the_flex_shift_copies_exactly_what_the_gather_does() {
    use burn::tensor::Distribution;
    // odd sides, 3 channels, pads 1..=3 (one wider than the image), every offset 0..=2 pad
    // somewhere in the batch
    for (pad, h, w) in [(1, 5, 7), (2, 9, 6), (3, 11, 13), (3, 4, 2)] {
        let b = 2 * pad + 3;
        let obs = Tensor::<4>::random([b, 3, h, w], Distribution::Default, &dev());
        let shifts: Vec<(usize, usize)> = (0..b)
            .map(|i| (i % (2 * pad + 1), (b - 1 - i) % (2 * pad + 1)))
            .collect();
        let fast = vals(random_shift(obs.clone(), &shifts, pad));
        let ops = vals(random_shift_ops(obs, &shifts, pad));
        assert_eq!(fast, ops, "pad {pad}, {h} x {w}");
    }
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
    // burn's RNG is one per device: hold the learners' init lock so that the online tests
    // running beside this one build the same networks as when run alone
    let _init = grasplab::learner::INIT_LOCK.lock();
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

#[test]
fn the_fast_and_burn_convs_train_the_same_agent() {
    // drqv2.conv = "fast" (learner::conv's forward and backward: a stride-2 and three
    // stride-1 unpadded convs) and "burn" (burn's Conv2d and its generic backward) are one
    // function: the same initial agent takes the same SGD steps on the same minibatches
    use burn::tensor::Distribution;
    use grasplab::learner::drqv2::{DrqBatch, DrqV2};
    use grasplab::learner::qnet::ConvImpl;
    let res = 21; // odd side: (21 - 3) / 2 + 1 - 6 = 4
    let b = 6;
    let d = dev();
    let batch = |k: u64| {
        d.seed(100 + k);
        DrqBatch {
            obs: Tensor::<4>::random([b, 4, res, res], Distribution::Default, &d),
            action: Tensor::<2>::random([b, 4], Distribution::Uniform(-1.0, 1.0), &d),
            ret: Tensor::<1>::random([b], Distribution::Default, &d),
            disc: Tensor::<1>::full([b], 0.9, &d),
            terminal: Tensor::<1>::zeros([b], &d),
            next_obs: Tensor::<4>::random([b, 4, res, res], Distribution::Default, &d),
        }
    };
    let batches: Vec<DrqBatch> = (0..4).map(batch).collect();
    let run = |conv: ConvImpl| -> Vec<(f32, f32)> {
        let cfg = DrqV2Config {
            conv,
            hidden: 32,
            feature_dim: 16,
            conv_channels: 8,
            shift_pad: 2,
            lr: 1e-3,
            ..Default::default()
        };
        let mut agent = DrqV2::new(cfg, res, &d).unwrap();
        batches
            .iter()
            .enumerate()
            .map(|(i, bt)| {
                let s = agent.update(bt, i as u64);
                (s.critic_loss, s.actor_loss)
            })
            .collect()
    };
    let (fast, burn) = (run(ConvImpl::Fast), run(ConvImpl::Burn));
    for (i, (a, b)) in fast.iter().zip(&burn).enumerate() {
        for (x, y) in [(a.0, b.0), (a.1, b.1)] {
            assert!(
                (x - y).abs() <= 1e-4 * y.abs().max(1e-2),
                "step {i}: fast {a:?} burn {b:?} ({fast:?} vs {burn:?})"
            );
        }
    }
    // the steps move the networks: the later losses differ from the first
    assert_ne!(fast[0], fast[3]);
}

// ------------------------------------------------------------ replay and online training

use grasplab::config::SimConfig;
use grasplab::learner::drqv2::{Replay, Trajectory, WarmupPolicy, train_online};
use grasplab::learner::harness::TrainOpts;

/// A trajectory of `len` steps whose frame k has every RGB byte = k (and depth = 1000 k).
fn traj(len: usize, hw: usize, reward_at_end: f32) -> Trajectory {
    let mut t = Trajectory::default();
    for k in 0..=len {
        t.rgb.extend(std::iter::repeat_n(k as u8, 3 * hw));
        t.depth.extend(std::iter::repeat_n(1000 * k as u16, hw));
    }
    for k in 0..len {
        t.actions.push([k as f32 / 10.0, 0.0, -1.0, 0.0]);
        t.rewards
            .push(if k + 1 == len { reward_at_end } else { 0.0 });
    }
    t.success = reward_at_end > 0.0;
    t
}

#[test]
fn replay_samples_nstep_transitions_and_drops_the_oldest() {
    let res = 4;
    let hw = res * res;
    let mut r = Replay::new(1000, res).unwrap();
    r.push(traj(5, hw, 1.0));
    assert_eq!(r.transitions, 5);
    let b = r.sample(64, 3, 0.5, 7, 0, &dev());
    let obs = vals(b.obs);
    let next = vals(b.next_obs);
    let act = vals(b.action);
    let (ret, disc, term) = (vals(b.ret), vals(b.disc), vals(b.terminal));
    for i in 0..64 {
        // frame index t from the stored pixel value and the action
        let t = (obs[i * 4 * hw] * 255.0).round() as usize;
        assert_eq!(act[i * 4], t as f32 / 10.0, "action of step {t}");
        assert!((obs[i * 4 * hw + 3 * hw] - 1000.0 * t as f32 / 65535.0).abs() < 1e-6);
        let m = 3.min(5 - t);
        let tn = (next[i * 4 * hw] * 255.0).round() as usize;
        assert_eq!(tn, t + m, "s_(t+m)");
        // the reward (1 at step 4) enters the window from t = 2 on, discounted
        let want = if t + m == 5 {
            0.5f32.powi((4 - t) as i32)
        } else {
            0.0
        };
        assert_eq!(ret[i], want, "t = {t}");
        assert_eq!(disc[i], 0.5f32.powi(m as i32));
        assert_eq!(term[i], (t + m == 5) as u8 as f32);
    }
    // capacity: 1000 transitions; 300 trajectories of 5 drop the oldest 100
    for _ in 0..300 {
        r.push(traj(5, hw, 0.0));
    }
    assert_eq!(r.transitions, 1000);
    assert_eq!(r.trajs.len(), 200);
    assert_eq!(r.added, 301);
    // a capacity beyond this machine's memory is refused, naming the key
    let e = Replay::new(100_000_000, 256).unwrap_err().to_string();
    assert!(e.contains("drqv2.replay_capacity"), "{e}");
}

/// The easy scene of the learning test: the object under the camera, one or two steps
/// above the grasp height, any depth below the object's top and any offset across the jaw.
fn easy_sim() -> SimConfig {
    SimConfig {
        start_height: 0.1,
        depth_fraction: 0.0,
        spawn_half: 0.01,
        center_tolerance: 1.0,
        resolution: 32,
        t_max: 5,
        ..Default::default()
    }
}

fn tiny_cfg() -> DrqV2Config {
    DrqV2Config {
        batch_size: 16,
        hidden: 32,
        warmup_steps: 6,
        envs: 4,
        iterations: 24,
        log_every: 4,
        eval_every: 12,
        eval_episodes: 8,
        checkpoint_every: 12,
        ..Default::default()
    }
}

fn opts(out: &std::path::Path, resume: bool) -> TrainOpts {
    TrainOpts {
        resume,
        force: !resume,
        ..TrainOpts::online(out)
    }
}

#[test]
fn a_behaviour_policy_warm_up_fills_the_replay_with_its_grasps_on_the_default_scene() {
    let tmp = std::env::temp_dir().join(format!("grasplab-drq-warm-{}", std::process::id()));
    // the default scene (only smaller images): the uniform policy almost never grasps here
    let sim = SimConfig {
        resolution: 24,
        ..Default::default()
    };
    let run = |policy: WarmupPolicy, name: &str| {
        let cfg = DrqV2Config {
            warmup_policy: policy,
            warmup_steps: 40,
            iterations: 40,
            envs: 8,
            eval_every: 0,
            ..tiny_cfg()
        };
        train_online(cfg, sim.clone(), &opts(&tmp.join(name), false), None).unwrap()
    };
    let expert = run(WarmupPolicy::Expert, "expert");
    let uniform = run(WarmupPolicy::Uniform, "uniform");
    // the expert grasps in a few steps; its episodes are in the replay and count in the log
    assert!(
        expert.number("episodes").unwrap() >= 40.0,
        "{} episodes",
        expert.number("episodes").unwrap()
    );
    assert!(
        expert.number("final_gsr_last100").unwrap() > 0.6,
        "expert warm-up GSR {}",
        expert.number("final_gsr_last100").unwrap()
    );
    assert!(
        uniform.number("final_gsr_last100").unwrap() < 0.1,
        "{}",
        uniform.number("final_gsr_last100").unwrap()
    );
    assert!(uniform.number("episodes").unwrap() < expert.number("episodes").unwrap());
    // an unknown warm-up policy is refused, naming the allowed ones
    let bad = toml::from_str::<DrqV2Config>("warmup_policy = \"greedy\"\n").unwrap_err();
    assert!(bad.to_string().contains("uniform"), "{bad}");
    let _ = std::fs::remove_dir_all(&tmp);
}

#[test]
fn online_training_resumes_exactly() {
    let tmp = std::env::temp_dir().join(format!("grasplab-drq-resume-{}", std::process::id()));
    let (a, b) = (tmp.join("a"), tmp.join("b"));
    let cfg = tiny_cfg();
    let full = train_online(cfg.clone(), easy_sim(), &opts(&a, false), None).unwrap();
    assert_eq!(full.iterations, 24);
    assert_eq!(full.number("env_steps").unwrap(), 24.0 * 4.0);
    // the same run killed after its checkpoint at 12, then resumed
    let half = DrqV2Config {
        iterations: 12,
        ..cfg.clone()
    };
    train_online(half, easy_sim(), &opts(&b, false), None).unwrap();
    // a log line written after the checkpoint (as by a kill) is dropped on resume
    let log = b.join("train_log.csv");
    let mut text = std::fs::read_to_string(&log).unwrap();
    text.push_str("16,64,3,0,0,2");
    std::fs::write(&log, text).unwrap();
    let resumed = train_online(cfg, easy_sim(), &opts(&b, true), None).unwrap();
    assert_eq!(
        resumed.number("env_steps").unwrap(),
        full.number("env_steps").unwrap()
    );
    assert_eq!(
        resumed.number("episodes").unwrap(),
        full.number("episodes").unwrap()
    );
    let read = |d: &std::path::Path, f: &str| std::fs::read_to_string(d.join(f)).unwrap();
    assert_eq!(read(&a, "train_log.csv"), read(&b, "train_log.csv"));
    // evaluations agree except their wall-clock seconds
    let strip = |s: String| -> Vec<String> {
        s.lines()
            .map(|l| l.split(",\"seconds\"").next().unwrap().to_string())
            .collect()
    };
    assert_eq!(
        strip(read(&a, "eval_log.jsonl")),
        strip(read(&b, "eval_log.jsonl"))
    );
    let bin = |d: &std::path::Path| std::fs::read(d.join("checkpoints/latest/replay.bin")).unwrap();
    assert_eq!(
        bin(&a),
        bin(&b),
        "replay buffers and unfinished trajectories"
    );
    // occupied without --resume / --force
    let mut o = opts(&a, false);
    o.force = false;
    let e = train_online(tiny_cfg(), easy_sim(), &o, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--resume"), "{e}");
    let _ = std::fs::remove_dir_all(&tmp);
}

#[test]
fn online_training_beats_the_uniform_policy_on_an_easy_scene() {
    use grasplab::sim::{PolicyKind, SimSetup, run_episodes};
    let sim = easy_sim();
    // the uniform policy on 2,000 scenes of this configuration: about 2.5%
    let setup = SimSetup::new(sim.clone(), PolicyKind::Uniform, 0);
    let u = run_episodes(&setup, 2000, 2000, None)
        .unwrap()
        .success_rate();
    assert!(u < 0.05, "uniform {u}");
    let cfg = DrqV2Config {
        batch_size: 128,
        hidden: 256,
        warmup_steps: 50,
        std_steps: 500,
        lr: 3e-4,
        envs: 32,
        iterations: 200,
        log_every: 50,
        eval_every: 200,
        eval_episodes: 200,
        checkpoint_every: 200,
        ..Default::default()
    };
    let tmp = std::env::temp_dir().join(format!("grasplab-drq-learn-{}", std::process::id()));
    let s = train_online(cfg, sim, &opts(&tmp, false), None).unwrap();
    let g = s.train.final_gsr.unwrap();
    // measured 0.355 at 200 iterations (200 episodes, 95% CI 0.29-0.42), seed 0
    assert!(g > 0.15 && g > 4.0 * u, "greedy actor {g} vs uniform {u}");
    assert!(tmp.join("online_curve.png").exists());
    let _ = std::fs::remove_dir_all(&tmp);
}

#[test]
fn the_first_trajectories_of_a_replay_buffer_are_refused_once_dropped() {
    use grasplab::learner::drqv2::first_trajectories;
    let run = std::path::Path::new("runs/x");
    // nothing dropped: the first n in insertion order
    assert_eq!(
        first_trajectories(vec![1, 2, 3, 4], 4, 2, run).unwrap(),
        vec![1, 2]
    );
    assert_eq!(
        first_trajectories(vec![1, 2, 3], 3, 3, run).unwrap(),
        vec![1, 2, 3]
    );
    // the buffer dropped its oldest: its first n are gone, and the message says what to do
    let e = first_trajectories(vec![3, 4], 4, 2, run)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("dropped its first 2 of 4") && e.contains("drqv2.replay_capacity"),
        "{e}"
    );
    // fewer held than asked for
    let e = first_trajectories(vec![1, 2], 2, 5, run)
        .unwrap_err()
        .to_string();
    assert!(e.contains("holds only 2"), "{e}");
}
