//! The GPU learner (burn's wgpu backend on the simulator's own device): two QT-Opt(PSO)+CQL
//! steps from the same initial networks and minibatches as on flex, losses compared.
//! On a machine without any wgpu adapter the test says so and passes, except under CI
//! (CI=true), where .ci/run installs lavapipe and a missing adapter is a failure.
//!
//! Tolerance: flex and cubecl sum in different orders, and PSO's argmax can flip between two
//! near-equal candidates, so the losses agree to 2e-3 absolute (observed: about 1e-5), not
//! bit for bit.

use grasplab::config::{Scene, SimConfig};
use grasplab::learner::maximizer::MaximizerKind;
use grasplab::learner::qtopt::{QtOpt, TrainFile};
use grasplab::learner::transfer::Transfers;
use grasplab::sim::PolicyKind;
use std::time::Instant;

mod common;

/// The learner's transfer counters are process-wide: the two tests take turns.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn two_training_steps_on_the_wgpu_device_match_flex() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let Some(ctx) = common::gpu() else {
        return;
    };
    let gpu = ctx.burn_device().expect("burn device on the wgpu adapter");
    let tmp = tempfile::tempdir().unwrap();
    let data = common::collect_in(&tmp.path().join("d"), &common::tiny_spec(40, 40, 3), 40);

    let mut f = TrainFile::default();
    f.train.batch_size = 16;
    f.train.maximizer = MaximizerKind::Pso;
    f.train.cql_alpha = 1.0;
    f.train.cql_uniform = 4;
    f.train.cql_candidates = 4;
    f.qnet.conv_widths = [8, 8, 8];
    f.qnet.hidden = [16, 16];
    f.pso.particles = 8;
    f.pso.iterations = 3;

    // the same initial networks on both devices: save from flex, load on the GPU
    let cpu = burn::tensor::Device::flex();
    let mut qc = QtOpt::new(f, 16, 15, &cpu).unwrap();
    qc.save(&tmp.path().join("init")).unwrap();
    let mut qg = QtOpt::load(&tmp.path().join("init"), 16, 15, &gpu).unwrap();

    for step in 0..2 {
        let t0 = Instant::now();
        let bc = qc.sample(&data);
        let bg = qg.sample(&data); // the same indices: the stream is keyed by (seed, iteration)
        let sc = qc.step(&bc);
        let moved = Transfers::now();
        let sg = qg.step(&bg);
        // a step on the device reads back one thing: its logged statistics, in one
        // transaction (the minibatch was uploaded by `sample`)
        let t = Transfers::now().since(moved);
        eprintln!("step {step} on the device: {t:?}");
        assert_eq!(t.reads, 1, "{t:?}");
        assert!(t.read_bytes <= 16 * 4, "{t:?}");
        assert!(t.kernel_launches > 0, "{t:?}");
        eprintln!(
            "step {step}: flex loss {:.6}, wgpu loss {:.6} ({} in {:.1} s)",
            sc.loss,
            sg.loss,
            ctx.info.name,
            t0.elapsed().as_secs_f64()
        );
        assert!(sg.loss.is_finite(), "wgpu loss is not finite");
        for (name, a, b) in [
            ("loss", sc.loss, sg.loss),
            ("bellman", sc.bellman_loss, sg.bellman_loss),
            ("cql_gap", sc.cql_gap, sg.cql_gap),
            ("q_data", sc.q_data, sg.q_data),
        ] {
            assert!(
                (a - b).abs() < 2e-3,
                "step {step} {name}: flex {a} vs wgpu {b}"
            );
        }
    }
}

/// The greedy policy of one checkpoint, evaluated through the rollout driver on the device
/// (GpuSim + wgpu: rendered pages copied into burn's tensor, actions copied back, nothing
/// on the host) and on the CPU (CpuSim + flex), episode by episode.
///
/// Tolerance: the renderers agree to the parity suite's tolerance, not bit for bit, and a
/// search can pick a different one of two near-equal candidates, after which that env's
/// trajectory diverges. So most envs (at least 85%) must end with the same outcome, length
/// and pose (1e-3), and the success counts must agree within 2 of 37.
#[test]
fn device_resident_evaluation_matches_cpu_evaluation() {
    use burn::module::Module;
    use grasplab::learner::eval::Greedy;
    use grasplab::sim::rollout::rollout;
    use grasplab::sim::{AnySim, SimSetup};
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let Some(ctx) = common::gpu() else {
        return;
    };
    let gpu = ctx.burn_device().expect("burn device on the wgpu adapter");
    let cpu = burn::tensor::Device::flex();
    let tmp = tempfile::tempdir().unwrap();
    let mut f = TrainFile::default();
    f.qnet.conv_widths = [8, 8, 8];
    f.qnet.hidden = [16, 16];
    f.pso.particles = 8;
    f.pso.iterations = 3;
    f.train.cql_candidates = 4;
    let qc = QtOpt::new(f, 16, 15, &cpu).unwrap();
    qc.save(&tmp.path().join("ckpt")).unwrap();
    let qg = QtOpt::load(&tmp.path().join("ckpt"), 16, 15, &gpu).unwrap();

    let mut setup = SimSetup::new(
        SimConfig {
            scene: Scene::Single,
            resolution: 16,
            // just above the closing height, so that the untrained net's episodes end at
            // different steps (any dz below -0.5 closes) instead of all timing out
            start_height: 0.1,
            grasp_height: 0.07,
            ..Default::default()
        },
        PolicyKind::Random,
        5,
    );
    setup.auto_reset = false;
    setup.env_base = 1000;
    let n = 37;
    let run = |q: &QtOpt, dev: &burn::tensor::Device, gpu_sim: bool| {
        let mut sim = AnySim::new(&setup, n, gpu_sim.then(|| ctx.clone())).unwrap();
        let net = q.online.valid();
        let policy = Greedy {
            net: &net,
            maxi: &q.maxi,
            dev,
            seed: 9,
            id_base: None,
            checkpoint: None,
            mirror_average: false,
            skip_idle: true,
        };
        let (before, moved) = (ctx.traffic.read(), Transfers::now());
        let stats = rollout(&mut sim, &policy, None).unwrap();
        let traffic = ctx.traffic.read().since(before);
        (
            stats,
            sim.states().unwrap(),
            traffic,
            Transfers::now().since(moved),
        )
    };
    let (sc, stc, _, lc) = run(&qc, &cpu, false);
    let (sg, stg, tg, lg) = run(&qg, &gpu, true);
    // the learner's side of the same loop: on the device the search reads nothing back and
    // launches its kernels through cubecl; on the CPU path every step uploads the
    // observations and reads the actions
    eprintln!("learner transfers, device-resident: {lg:?}; CPU path: {lc:?}");
    assert_eq!((lg.reads, lg.read_bytes), (0, 0), "{lg:?}");
    assert!(lg.kernel_launches > 0, "{lg:?}");
    assert_eq!(lc.kernel_launches, 0, "{lc:?}");
    assert!(lc.reads >= 1 && lc.read_bytes > 0, "{lc:?}");
    // the device-resident loop reads back one thing, the final states for the statistics:
    // never an image, a particle or an action (burn's kernels stay on the device too: the
    // search makes no host read)
    let t_max = 15u64;
    eprintln!(
        "device-resident evaluation of {n} envs x {t_max} steps: {tg:?} ({:.2} bytes per env per step)",
        tg.readback_bytes as f64 / (n as f64 * t_max as f64)
    );
    assert_eq!(tg.readbacks, 1, "{tg:?}");
    assert_eq!(
        tg.readback_bytes,
        n as u64 * std::mem::size_of::<grasplab::sim::EnvState>() as u64,
        "{tg:?}"
    );
    assert!(
        tg.readback_bytes
            <= n as u64 * t_max * std::mem::size_of::<grasplab::sim::StepInfo>() as u64
    );
    // per step: the observation copy into burn, the action copy out, the step itself
    assert!(tg.submissions <= 3 * t_max + 1, "{tg:?}");
    assert_eq!(sc.episodes, n as u64);
    assert_eq!(sg.episodes, n as u64);
    let same = stc
        .iter()
        .zip(&stg)
        .filter(|(a, b)| {
            a.succ_count == b.succ_count
                && a.len_sum == b.len_sum
                && (a.x - b.x).abs() < 1e-3
                && (a.y - b.y).abs() < 1e-3
                && (a.z - b.z).abs() < 1e-3
                && (a.phi - b.phi).abs() < 1e-3
        })
        .count();
    eprintln!(
        "CPU: {} successes, {} steps; device: {} successes, {} steps; {same}/{n} envs identical",
        sc.successes, sc.steps, sg.successes, sg.steps
    );
    assert!(same * 100 >= 85 * n as usize, "{same}/{n} envs agree");
    // the episodes really differ from one another (not all timed out in the same pose)
    let lengths: std::collections::BTreeSet<u32> = stc.iter().map(|s| s.len_sum).collect();
    assert!(lengths.len() >= 3, "episode lengths {lengths:?}");
    assert!(sc.successes.abs_diff(sg.successes) <= 2);
}
