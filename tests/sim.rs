//! Simulator tests: known answers, CPU/GPU parity on awkward env counts, determinism,
//! reset semantics, clamping, shader validation, device limits, burn interop.
//!
//! GPU tests need a wgpu adapter (CI installs Mesa's lavapipe). Without one they fail,
//! unless GRASPLAB_SKIP_GPU=1 is set, in which case they return early and say so.

use grasplab::config::{ActionFrame, Scene, SimConfig};
use grasplab::gpu::GpuContext;
use grasplab::sim::cpu::CpuSim;
use grasplab::sim::gpu::GpuSim;
use grasplab::sim::model::{self, render_env};
use grasplab::sim::*;
use std::sync::Arc;

mod common;
use common::gpu as ctx;

/// A world-frame setup (dql_grasping's frame); `gripper_setup` for the default frame.
fn setup(scene: Scene, policy: PolicyKind, seed: u64, res: u32) -> SimSetup {
    let sim = SimConfig {
        scene,
        resolution: res,
        action_frame: ActionFrame::World,
        ..Default::default()
    };
    SimSetup::new(sim, policy, seed)
}

fn far_object() -> Object {
    Object {
        x: 10.0,
        y: 10.0,
        kind: KIND_SPHERE,
        sa: 0.02,
        top: 0.04,
        bound: 0.02,
        r: 1.0,
        ..Default::default()
    }
}

/// A 3 x 10 x 4 cm bar at the origin along y: the jaw at phi 0 closes across its narrow side.
fn bar_at_origin() -> Object {
    Object {
        kind: KIND_BOX,
        sa: 0.015,
        sb: 0.05,
        sc: 0.02,
        top: 0.04,
        bound: 0.052,
        ..Default::default()
    }
}

fn start_state(p: &SimParams) -> EnvState {
    EnvState {
        z: p.start_z,
        ..Default::default()
    }
}

fn pix(obs: &[f32], res: usize, env: usize, c: usize, row: usize, col: usize) -> f32 {
    obs[env * 4 * res * res + c * res * res + row * res + col]
}

// ------------------------------------------------------------ known answers (CPU)

#[test]
fn empty_bin_depth_is_camera_height() {
    let s = setup(Scene::Single, PolicyKind::Random, 0, 32);
    let p = s.params(1);
    let st = start_state(&p);
    let mut out = vec![0.0; 4 * 32 * 32];
    render_env(&p, &st, &[far_object()], &mut out);
    // The bin floor is parallel to the image plane: its z-depth is the same everywhere.
    let want = (p.start_z + p.cam_h) / p.depth_max;
    let d = pix(&out, 32, 0, 3, 16, 16);
    assert!((d - want).abs() < 1e-5, "depth {d}, want {want}");
    // top-centre pixel also sees the floor (fingers sit left and right)
    assert!((pix(&out, 32, 0, 3, 8, 16) - want).abs() < 1e-5);
    // the outer rows see the walls, nearer than the floor
    assert!(pix(&out, 32, 0, 3, 0, 16) < want - 0.01);
    // the floor colour, shaded by the fixed light
    let shade = 0.35 + 0.65 * 0.9336009;
    assert!((pix(&out, 32, 0, 0, 16, 16) - model::FLOOR_RGB[0] * shade).abs() < 1e-4);
}

#[test]
fn object_below_appears_at_image_centre() {
    let s = setup(Scene::Single, PolicyKind::Random, 0, 33);
    let p = s.params(1);
    let st = start_state(&p);
    let ball = Object {
        x: 0.0,
        y: 0.0,
        kind: KIND_SPHERE,
        sa: 0.03,
        top: 0.06,
        bound: 0.03,
        r: 0.1,
        g: 0.9,
        b: 0.1,
        ..Default::default()
    };
    let mut out = vec![0.0; 4 * 33 * 33];
    render_env(&p, &st, &[ball], &mut out);
    let want = (p.start_z + p.cam_h - 0.06) / p.depth_max;
    let d = pix(&out, 33, 0, 3, 16, 16);
    assert!((d - want).abs() < 1e-3, "centre depth {d}, want {want}");
    assert!(pix(&out, 33, 0, 1, 16, 16) > 0.5 && pix(&out, 33, 0, 0, 16, 16) < 0.2);
    // the ball is symmetric about the centre: compare mirrored depth
    for k in 1..6 {
        let l = pix(&out, 33, 0, 3, 16, 16 - k);
        let r = pix(&out, 33, 0, 3, 16, 16 + k);
        let u = pix(&out, 33, 0, 3, 16 - k, 16);
        assert!(
            (l - r).abs() < 1e-4 && (l - u).abs() < 1e-4,
            "k {k}: {l} {r} {u}"
        );
    }
}

#[test]
fn turning_the_gripper_rotates_the_image() {
    let res = 40usize;
    let s = setup(Scene::Single, PolicyKind::Random, 0, res as u32);
    let p = s.params(1);
    let bx = Object {
        x: 0.06,
        y: 0.03,
        yaw: 0.4,
        kind: KIND_BOX,
        sa: 0.03,
        sb: 0.015,
        sc: 0.02,
        top: 0.04,
        bound: 0.034,
        r: 0.9,
        g: 0.1,
        b: 0.1,
    };
    let mut st0 = start_state(&p);
    st0.z = 0.2;
    let mut st1 = st0;
    st1.phi = std::f32::consts::FRAC_PI_2;
    let mut a = vec![0.0; 4 * res * res];
    let mut b = vec![0.0; 4 * res * res];
    render_env(&p, &st0, &[bx], &mut a);
    render_env(&p, &st1, &[bx], &mut b);
    // the fingers are the only things nearer than the fingertips (cam_h below the camera)
    let finger_depth = (p.cam_h + 0.002) / p.depth_max;
    let (mut same, mut total) = (0, 0);
    for row in 0..res {
        for col in 0..res {
            // I_{pi/2}(row, col) = I_0(res - 1 - col, row)
            let (r0, c0) = (res - 1 - col, row);
            let da = pix(&a, res, 0, 3, r0, c0);
            let db = pix(&b, res, 0, 3, row, col);
            if da < finger_depth || db < finger_depth {
                continue; // fingers turn with the camera
            }
            total += 1;
            let close = (0..4)
                .all(|c| (pix(&a, res, 0, c, r0, c0) - pix(&b, res, 0, c, row, col)).abs() < 1e-3);
            same += close as usize;
        }
    }
    assert!(total > res * res * 3 / 4);
    assert!(
        same as f64 >= 0.99 * total as f64,
        "{same} of {total} pixels match"
    );
    // and the object is actually visible (red pixels exist)
    let red = (0..res * res)
        .filter(|&i| a[i] > 0.5 && a[res * res + i] < 0.2)
        .count();
    assert!(red > 10, "{red} red pixels");
}

#[test]
fn fingertips_are_visible() {
    let res = 64usize;
    let s = setup(Scene::Single, PolicyKind::Random, 0, res as u32);
    let p = s.params(1);
    let st = start_state(&p);
    let mut out = vec![0.0; 4 * res * res];
    render_env(&p, &st, &[far_object()], &mut out);
    let row = res / 2;
    let mut orange = 0;
    for col in 0..res {
        let (r, g, b) = (
            pix(&out, res, 0, 0, row, col),
            pix(&out, res, 0, 1, row, col),
            pix(&out, res, 0, 2, row, col),
        );
        if r > 0.6 && r > 1.4 * g && g > 2.5 * b {
            orange += 1;
            assert!(
                col < res / 2 - 4 || col > res / 2 + 4,
                "tip at column {col}"
            );
        }
    }
    assert!(
        orange >= 2,
        "fingertip band visible on the centre row: {orange} px"
    );
}

// ------------------------------------------------------------ dynamics (CPU)

#[test]
fn clamping_and_nonfinite_actions() {
    let s = setup(Scene::Single, PolicyKind::Random, 0, 16);
    let p = s.params(1);
    let mut st = start_state(&p);
    let objs = [far_object()];
    let info = model::step_env(&p, 0, &mut st, &objs, [5.0, -5.0, f32::NAN, 0.5]);
    assert_eq!(info.flags & FLAG_CLAMPED, FLAG_CLAMPED);
    assert_eq!(info.flags & FLAG_NONFINITE, FLAG_NONFINITE);
    assert!((st.x - p.move_scale).abs() < 1e-6 && (st.y + p.move_scale).abs() < 1e-6);
    assert!((st.z - p.start_z).abs() < 1e-6, "NaN dz treated as 0");
    assert!((st.phi - 0.5 * p.rot_scale).abs() < 1e-6);
    let mut st2 = start_state(&p);
    let info2 = model::step_env(&p, 0, &mut st2, &objs, [f32::INFINITY, 0.0, -1.0, 0.0]);
    assert_eq!(info2.flags, FLAG_NONFINITE);
    assert_eq!(st2.x, 0.0);
}

fn gripper_setup(scene: Scene, policy: PolicyKind, seed: u64, res: u32) -> SimSetup {
    let mut s = setup(scene, policy, seed, res);
    s.sim.action_frame = ActionFrame::Gripper;
    s
}

#[test]
fn gripper_frame_moves_along_the_finger_axis() {
    let s = gripper_setup(Scene::Single, PolicyKind::Random, 0, 16);
    let p = s.params(1);
    assert_eq!(p.action_frame, 1);
    let objs = [far_object()];
    // yawed a quarter turn: dx runs along world +y, dy along world -x
    let mut st = start_state(&p);
    st.phi = 0.5 * std::f32::consts::PI;
    model::step_env(&p, 0, &mut st, &objs, [1.0, 0.0, 0.0, 0.0]);
    assert!(
        st.x.abs() < 1e-6 && (st.y - p.move_scale).abs() < 1e-6,
        "{st:?}"
    );
    let mut st = start_state(&p);
    st.phi = 0.5 * std::f32::consts::PI;
    model::step_env(&p, 0, &mut st, &objs, [0.0, 0.5, 0.0, 0.0]);
    assert!(
        (st.x + 0.5 * p.move_scale).abs() < 1e-6 && st.y.abs() < 1e-6,
        "{st:?}"
    );
    // at phi = 0 both frames agree, and the world frame ignores phi
    let mut st = start_state(&p);
    model::step_env(&p, 0, &mut st, &objs, [0.3, -0.2, 0.0, 0.0]);
    assert!((st.x - 0.3 * p.move_scale).abs() < 1e-6 && (st.y + 0.2 * p.move_scale).abs() < 1e-6);
    let w = setup(Scene::Single, PolicyKind::Random, 0, 16).params(1);
    let mut st = start_state(&w);
    st.phi = 0.5 * std::f32::consts::PI;
    model::step_env(&w, 0, &mut st, &objs, [1.0, 0.0, 0.0, 0.0]);
    assert!((st.x - w.move_scale).abs() < 1e-6 && st.y.abs() < 1e-6);
    // from_world inverts to_world
    for phi in [-2.9f32, -0.7, 0.0, 0.4, 1.9, 3.1] {
        let (gx, gy) = model::from_world(&p, phi, 0.37, -0.81);
        let (wx, wy) = model::to_world(&p, phi, gx, gy);
        assert!((wx - 0.37).abs() < 1e-6 && (wy + 0.81).abs() < 1e-6);
    }
}

/// The expert plans in world coordinates and converts its move into the frame; it must grasp
/// as well in either frame (its moves differ only where a clamp to [-1, 1] cuts them).
#[test]
fn expert_grasps_in_both_frames() {
    let n = 400;
    let rate = |s: &SimSetup| {
        let st = run_outcomes_cpu(s, n);
        st.iter().map(|e| e.succ_count).sum::<u32>() as f64 / n as f64
    };
    let w = rate(&setup(Scene::Single, PolicyKind::Expert, 5, 16));
    let g = rate(&gripper_setup(Scene::Single, PolicyKind::Expert, 5, 16));
    assert!(w > 0.8 && g > 0.8, "expert success: world {w}, gripper {g}");
    assert!(
        (w - g).abs() < 0.08,
        "expert success: world {w}, gripper {g}"
    );
}

#[test]
fn descent_stops_on_objects_and_floor() {
    let s = setup(Scene::Single, PolicyKind::Random, 0, 16);
    let p = s.params(1);
    let fo = model::finger_offset(&p);
    // a wide box right under one finger: the finger lands on its top
    let bx = Object {
        x: fo,
        y: 0.0,
        kind: KIND_BOX,
        sa: 0.02,
        sb: 0.02,
        sc: 0.03,
        top: 0.06,
        bound: 0.03,
        ..Default::default()
    };
    let mut st = start_state(&p);
    let mut last = StepInfo::default();
    for _ in 0..p.t_max {
        last = model::step_env(&p, 0, &mut st, &[bx], [0.0, 0.0, -1.0, 0.0]);
    }
    assert!(
        (st.z - 0.06).abs() < 1e-6,
        "finger rests on the box top: z {}",
        st.z
    );
    // the tip never reached the grasp height: the episode ended at T_max, and failed
    assert_eq!(st.t, p.t_max);
    assert_eq!((last.done, last.success), (1, 0));
    // empty floor: descent stops at 0
    let mut st = start_state(&p);
    for _ in 0..8 {
        model::step_env(&p, 0, &mut st, &[far_object()], [0.0, 0.0, -1.0, 0.0]);
    }
    assert!(st.z >= 0.0 && st.z <= p.grasp_z);
    // a move sideways into a tall object is blocked
    let wall = Object {
        x: 0.0,
        y: 0.1,
        kind: KIND_BOX,
        sa: 0.1,
        sb: 0.01,
        sc: 0.04,
        top: 0.08,
        bound: 0.1,
        ..Default::default()
    };
    let mut st = start_state(&p);
    st.z = 0.01;
    st.y = 0.04;
    let info = model::step_env(&p, 0, &mut st, &[wall], [0.0, 1.0, 1.0, 0.0]);
    assert!(info.flags & FLAG_BLOCKED != 0);
    assert!(
        st.y < 0.1 - 0.01 - p.finger_r,
        "stopped before the object, y {}",
        st.y
    );
}

#[test]
fn centred_aligned_grasp_succeeds_and_misaligned_fails() {
    let mut s = setup(Scene::Single, PolicyKind::Random, 0, 16);
    s.sim.slip_prob = 0.0;
    let p = s.params(1);
    let bar = Object {
        x: 0.0,
        y: 0.0,
        kind: KIND_BOX,
        sa: 0.015,
        sb: 0.05,
        sc: 0.02,
        top: 0.04,
        bound: 0.052,
        ..Default::default()
    };
    let mut st = start_state(&p);
    st.z = 0.0;
    assert!(model::grasp_success(&p, &st, &[bar], 0.5));
    st.phi = std::f32::consts::FRAC_PI_2; // closing along the long side: too wide
    assert!(!model::grasp_success(&p, &st, &[bar], 0.5));
    st.phi = 0.0;
    st.z = 0.035; // not deep enough
    assert!(!model::grasp_success(&p, &st, &[bar], 0.5));
    st.z = 0.0;
    st.y = 0.04; // closing line far from the centre
    assert!(!model::grasp_success(&p, &st, &[bar], 0.5));
}

#[test]
fn grasp_failure_names_the_broken_condition_and_required_rotation_has_known_answers() {
    use model::GraspFailure::*;
    let mut s = setup(Scene::Single, PolicyKind::Random, 0, 16);
    s.sim.slip_prob = 0.5;
    let p = s.params(1);
    let bar = bar_at_origin();
    let mut st = start_state(&p);
    st.z = 0.0;
    let why = |st: &EnvState, u: f32| model::grasp_failure(&p, st, &[bar], u);
    assert_eq!(why(&st, 0.9), None, "centred and aligned");
    assert_eq!(
        why(&st, 0.1),
        Some(Slipped),
        "the slip draw below slip_prob"
    );
    let mut t = st;
    t.phi = std::f32::consts::FRAC_PI_2;
    assert_eq!(
        why(&t, 0.9),
        Some(FingerOnObject),
        "along the long side, at the floor"
    );
    t.z = bar.top + 0.01; // above it: the jaw does not span the bar (the first broken condition)
    assert_eq!(
        why(&t, 0.9),
        Some(NotBetweenFingers),
        "closing along the long side"
    );
    let mut t = st;
    t.z = 0.035;
    assert_eq!(why(&t, 0.9), Some(TooShallow));
    let mut t = st;
    t.y = 0.04;
    assert_eq!(why(&t, 0.9), Some(OffCentre));
    // a finger standing on the bar: the gripper offset along the closing axis by the finger
    // offset, fingertips at the bar's top
    let mut t = st;
    t.x = model::finger_offset(&p);
    t.z = bar.top;
    assert_eq!(why(&t, 0.9), Some(FingerOnObject));
    // None exactly where grasp_success holds, over a grid of poses
    for i in 0..21 {
        for j in 0..9 {
            let mut t = st;
            t.y = -0.05 + 0.005 * i as f32;
            t.phi = 0.2 * j as f32;
            for u in [0.1, 0.9] {
                assert_eq!(
                    why(&t, u).is_none(),
                    model::grasp_success(&p, &t, &[bar], u),
                    "{t:?}"
                );
            }
        }
    }
    // the rotation to the narrow side: a capsule along x needs a quarter turn from phi 0,
    // one along y none, one at 45 degrees an eighth; round objects none
    let cap = |yaw: f32| Object {
        kind: KIND_CAPSULE,
        sa: 0.01,
        sb: 0.03,
        yaw,
        ..Default::default()
    };
    let deg = |r: f32| r.to_degrees().round();
    assert_eq!(deg(model::required_rotation(&cap(0.0), 0.0)), 90.0);
    assert_eq!(
        deg(model::required_rotation(
            &cap(std::f32::consts::FRAC_PI_2),
            0.0
        )),
        0.0
    );
    assert_eq!(
        deg(model::required_rotation(
            &cap(std::f32::consts::FRAC_PI_4),
            0.0
        )),
        45.0
    );
    assert_eq!(
        deg(model::required_rotation(&bar, 0.0)),
        0.0,
        "the bar's narrow side faces x"
    );
    let ball = Object {
        kind: KIND_SPHERE,
        sa: 0.02,
        ..Default::default()
    };
    assert_eq!(model::required_rotation(&ball, 0.3), 0.0);
}

#[test]
fn multi_object_slips_are_labelled_slipped() {
    use model::GraspFailure::*;
    let mut s = setup(Scene::Multi, PolicyKind::Random, 0, 16);
    s.sim.slip_prob = 0.5;
    let p = s.params(1);
    // the held bar under the gripper, listed after two objects that fail more conditions
    let bar = bar_at_origin();
    let near = Object { x: 0.12, ..bar };
    let mut st = start_state(&p);
    st.z = 0.0;
    let scene = [far_object(), near, bar];
    assert!(model::grasp_success(&p, &st, &scene, 0.9));
    assert_eq!(model::grasp_failure(&p, &st, &scene, 0.1), Some(Slipped));
    // without the bar the reason is the nearest object's
    assert_eq!(
        model::grasp_failure(&p, &st, &scene[..2], 0.1),
        Some(NotBetweenFingers)
    );

    // every expert episode of a multi-object scene whose geometry held but failed is a slip
    let mut s = setup(Scene::Multi, PolicyKind::Expert, 5, 16);
    s.sim.slip_prob = 0.2;
    s.auto_reset = false;
    s.render = false;
    let n = 600u32;
    let mut sim = CpuSim::new(&s, n);
    let p = sim.params;
    let mut closed = vec![false; n as usize];
    let (mut slips, mut held) = (0, 0);
    for _ in 0..p.t_max {
        sim.step_policy();
        for (e, closed) in closed.iter_mut().enumerate() {
            if *closed || sim.info[e].done == 0 {
                continue;
            }
            *closed = true;
            let st = &sim.states[e];
            let objs = &sim.objs[e * OBJ_SLOTS..e * OBJ_SLOTS + p.n_objects as usize];
            let u = grasplab::rng::draw_unit(model::key_of(&p, e as u32, st.episode), 1024);
            let geometry = model::grasp_success(&p, st, objs, 1.0);
            held += geometry as usize;
            if geometry && sim.info[e].success == 0 {
                slips += 1;
                assert_eq!(
                    model::grasp_failure(&p, st, objs, u),
                    Some(Slipped),
                    "env {e}"
                );
            }
        }
    }
    assert!(held > 300 && slips > 30, "{held} held, {slips} slipped");
}

#[test]
fn a_palm_resting_on_a_tall_object_closes_the_gripper() {
    // a tall can (top 0.11 m) under the gripper: the palm stops the descent with the
    // fingertips at 0.06 m, above grasp_height 0.05
    let can = Object {
        kind: KIND_CYLINDER,
        sa: 0.018,
        sb: 0.055,
        top: 0.11,
        bound: 0.018,
        ..Default::default()
    };
    for close in [true, false] {
        let mut s = gripper_setup(Scene::Single, PolicyKind::Random, 0, 16);
        s.sim.close_on_palm = close;
        s.sim.slip_prob = 0.0;
        let p = s.params(1);
        let mut st = start_state(&p);
        let mut last = StepInfo::default();
        let mut steps = 0;
        while last.done == 0 {
            last = model::step_env(&p, 0, &mut st, &[can], [0.0, 0.0, -1.0, 0.0]);
            steps += 1;
        }
        assert!(
            (st.z - 0.06).abs() < 1e-5,
            "palm on the can's top: z {}",
            st.z
        );
        if close {
            // 0.30 -> 0.06 at 0.06 per step: the palm lands at step 4 and the jaw closes
            assert_eq!(steps, 4);
            assert_eq!(last.success, 1, "deep enough: 0.06 <= 0.7 * 0.11");
        } else {
            assert_eq!(steps, p.t_max, "without the switch only t_max closes it");
        }
    }
    // a finger (not the palm) on an object's top does not trip the switch
    let s = gripper_setup(Scene::Single, PolicyKind::Random, 0, 16);
    let p = s.params(1);
    let bx = Object {
        x: model::finger_offset(&p),
        kind: KIND_BOX,
        sa: 0.006,
        sb: 0.02,
        sc: 0.03,
        top: 0.06,
        bound: 0.021,
        ..Default::default()
    };
    let mut st = start_state(&p);
    let mut last = StepInfo::default();
    for _ in 0..6 {
        last = model::step_env(&p, 0, &mut st, &[bx], [0.0, 0.0, -1.0, 0.0]);
    }
    assert!(
        (st.z - 0.06).abs() < 1e-6 && last.done == 0,
        "z {} done {}",
        st.z,
        last.done
    );
}

// ------------------------------------------------------------ GPU: shaders, parity, determinism

#[test]
fn every_shader_compiles_and_validates() {
    let Some(c) = ctx() else { return };
    GpuSim::validate_shaders(c).unwrap();
}

fn run_outcomes_cpu(s: &SimSetup, n: u32) -> Vec<EnvState> {
    let mut s = s.clone();
    s.auto_reset = false;
    s.render = false;
    let mut sim = CpuSim::new(&s, n);
    for _ in 0..s.sim.t_max {
        sim.step_policy();
    }
    sim.states
}

fn run_outcomes_gpu(c: &Arc<GpuContext>, s: &SimSetup, n: u32) -> Vec<EnvState> {
    let mut s = s.clone();
    s.auto_reset = false;
    s.render = false;
    let sim = GpuSim::new(c.clone(), &s, n).unwrap();
    sim.step_policy_n(s.sim.t_max);
    sim.read_states().unwrap()
}

/// (identical episodes, total) of CPU and GPU runs of the same setups: an episode is
/// identical when its success, length and episode counters agree.
fn identical_episodes(
    c: &Arc<GpuContext>,
    cases: [(Scene, PolicyKind, u32); 4],
    mk: fn(Scene, PolicyKind, u64, u32) -> SimSetup,
    seed: u64,
) -> (usize, usize) {
    let mut same = 0usize;
    let mut total = 0usize;
    for (scene, policy, n) in cases {
        let s = mk(scene, policy, seed, 16);
        let a = run_outcomes_cpu(&s, n);
        let b = run_outcomes_gpu(c, &s, n);
        for (x, y) in a.iter().zip(&b) {
            total += 1;
            if x.succ_count == y.succ_count && x.len_sum == y.len_sum && x.ep_count == y.ep_count {
                same += 1;
            }
        }
    }
    (same, total)
}

#[test]
fn cpu_gpu_episode_outcomes_match_on_2000_episodes() {
    let Some(c) = ctx() else { return };
    let cases = [
        (Scene::Single, PolicyKind::Random, 700u32),
        (Scene::Multi, PolicyKind::Random, 700),
        (Scene::Single, PolicyKind::Expert, 301),
        (Scene::Multi, PolicyKind::Expert, 299),
    ];
    let (same, total) = identical_episodes(&c, cases, setup, 11);
    assert_eq!(total, 2000);
    assert!(
        same as f64 >= 0.999 * total as f64,
        "{same} of {total} episodes identical"
    );
}

#[test]
fn cpu_gpu_episode_outcomes_match_in_the_gripper_frame() {
    let Some(c) = ctx() else { return };
    let cases = [
        (Scene::Single, PolicyKind::Random, 333u32),
        (Scene::Multi, PolicyKind::Random, 197),
        (Scene::Single, PolicyKind::Expert, 301),
        (Scene::Multi, PolicyKind::Expert, 169),
    ];
    let (same, total) = identical_episodes(&c, cases, gripper_setup, 23);
    assert_eq!(total, 1000);
    assert!(
        same as f64 >= 0.995 * total as f64,
        "{same} of {total} episodes identical"
    );
}

fn image_diff(a: &[f32], b: &[f32]) -> (f64, f64) {
    let mut sum = 0.0f64;
    let mut big = 0usize;
    for (x, y) in a.iter().zip(b) {
        let d = (x - y).abs() as f64;
        sum += d;
        if d > 1e-3 {
            big += 1;
        }
    }
    (sum / a.len() as f64, big as f64 / a.len() as f64)
}

#[test]
fn cpu_gpu_images_match_on_awkward_counts() {
    let Some(c) = ctx() else { return };
    for (n, res, scene) in [(7u32, 37u32, Scene::Multi), (300, 16, Scene::Single)] {
        let s = setup(scene, PolicyKind::Random, 5, res);
        let mut cpu = CpuSim::new(&s, n);
        let gpu = GpuSim::new(c.clone(), &s, n).unwrap();
        for _ in 0..3 {
            cpu.step_policy();
        }
        gpu.step_policy_n(3);
        let (mean, frac) = image_diff(&cpu.obs, &gpu.read_obs().unwrap());
        // differences come only from pixels on silhouette edges (ulp-level ray differences)
        assert!(
            mean < 1e-3 && frac < 0.01,
            "n {n}: mean abs diff {mean}, differing fraction {frac}"
        );
        let (fm, _) = image_diff(&cpu.final_obs, &gpu.read_final_obs().unwrap());
        assert!(fm < 1e-3, "final obs mean diff {fm}");
        assert_eq!(
            cpu.states.iter().map(|s| s.episode).collect::<Vec<_>>(),
            gpu.read_states()
                .unwrap()
                .iter()
                .map(|s| s.episode)
                .collect::<Vec<_>>()
        );
    }
}

#[test]
fn gpu_is_deterministic_and_env_independent_of_count() {
    let Some(c) = ctx() else { return };
    let s = setup(Scene::Multi, PolicyKind::Random, 99, 24);
    let run = |n: u32| {
        let sim = GpuSim::new(c.clone(), &s, n).unwrap();
        sim.step_policy_n(4);
        (
            sim.read_states().unwrap(),
            sim.read_objects().unwrap(),
            sim.read_obs().unwrap(),
        )
    };
    let (s7, o7, i7) = run(7);
    let (s7b, o7b, i7b) = run(7);
    assert_eq!(
        bytemuck::cast_slice::<_, u8>(&s7),
        bytemuck::cast_slice::<_, u8>(&s7b)
    );
    assert_eq!(
        bytemuck::cast_slice::<_, u8>(&i7),
        bytemuck::cast_slice::<_, u8>(&i7b)
    );
    assert_eq!(o7, o7b);
    let (s300, o300, i300) = run(300);
    let per = 4 * 24 * 24;
    assert_eq!(s7[3], s300[3]);
    assert_eq!(
        o7[3 * OBJ_SLOTS..4 * OBJ_SLOTS],
        o300[3 * OBJ_SLOTS..4 * OBJ_SLOTS]
    );
    assert_eq!(
        bytemuck::cast_slice::<_, u8>(&i7[3 * per..4 * per]),
        bytemuck::cast_slice::<_, u8>(&i300[3 * per..4 * per])
    );
    // the CPU reference puts env 3 in the same place whatever the count
    let mut c7 = CpuSim::new(&s, 7);
    let mut c300 = CpuSim::new(&s, 300);
    for _ in 0..4 {
        c7.step_policy();
        c300.step_policy();
    }
    assert_eq!(c7.states[3], c300.states[3]);
    assert_eq!(c7.obs[3 * per..4 * per], c300.obs[3 * per..4 * per]);
}

#[test]
fn reset_semantics_on_both_paths() {
    let s = setup(Scene::Single, PolicyKind::Expert, 3, 16);
    let n = 9u32;
    let mut cpu = CpuSim::new(&s, n);
    // run until some env finishes: its final obs is the terminal frame, obs the next start
    let mut finished = None;
    for _ in 0..s.sim.t_max {
        let before = cpu.states.clone();
        cpu.step_policy();
        if let Some(i) = cpu.info.iter().position(|x| x.done != 0) {
            finished = Some((i, before[i]));
            break;
        }
    }
    let (i, _) = finished.expect("an expert episode ends within t_max");
    assert_eq!(cpu.states[i].episode, 1);
    assert_eq!(cpu.states[i].t, 0);
    assert_eq!(cpu.info[i].episode, 0);
    let per = 4 * 16 * 16;
    assert_ne!(
        cpu.final_obs[i * per..(i + 1) * per],
        cpu.obs[i * per..(i + 1) * per]
    );
    // the final frame shows the gripper low: its depth at the centre is small
    let centre = i * per + 3 * 256 + 8 * 16 + 8;
    assert!(cpu.final_obs[centre] < cpu.obs[centre]);
    // masked reset touches only the chosen envs
    let before = cpu.states.clone();
    let mut mask = vec![false; n as usize];
    mask[2] = true;
    mask[8] = true;
    cpu.reset(&mask);
    for k in 0..n as usize {
        if mask[k] {
            assert_eq!(cpu.states[k].episode, before[k].episode + 1);
            assert_eq!(cpu.states[k].t, 0);
        } else {
            assert_eq!(cpu.states[k], before[k]);
        }
    }
    // the GPU path does the same
    let Some(c) = ctx() else { return };
    let gpu = GpuSim::new(c.clone(), &s, n).unwrap();
    let mut cpu2 = CpuSim::new(&s, n);
    for _ in 0..3 {
        gpu.step_policy();
        cpu2.step_policy();
    }
    gpu.reset(&mask);
    cpu2.reset(&mask);
    let g = gpu.read_states().unwrap();
    for (k, (a, b)) in g.iter().zip(&cpu2.states).enumerate() {
        assert_eq!(a.episode, b.episode, "env {k}");
        assert_eq!(a.t, b.t, "env {k}");
    }
    // without auto-reset a finished env stays finished
    let mut s2 = s.clone();
    s2.auto_reset = false;
    let g2 = GpuSim::new(c, &s2, n).unwrap();
    g2.step_policy_n(s.sim.t_max + 3);
    for st in g2.read_states().unwrap() {
        assert_eq!(st.ep_count, 1);
        assert_eq!(st.episode, 0);
        assert!(st.flags & FLAG_DONE != 0);
    }
}

#[test]
fn gpu_known_answers_match_cpu() {
    let Some(c) = ctx() else { return };
    let s = setup(Scene::Single, PolicyKind::Random, 0, 33);
    let p = s.params(1);
    let gpu = GpuSim::new(c, &s, 1).unwrap();
    let mut objs = vec![Object::default(); OBJ_SLOTS];
    objs[0] = far_object();
    gpu.write_scene(&[start_state(&p)], &objs);
    let img = gpu.read_obs().unwrap();
    let want = (p.start_z + p.cam_h) / p.depth_max;
    assert!((pix(&img, 33, 0, 3, 16, 16) - want).abs() < 1e-5);
    let mut cpu_img = vec![0.0; 4 * 33 * 33];
    render_env(&p, &start_state(&p), &objs[..1], &mut cpu_img);
    let (mean, _) = image_diff(&img, &cpu_img);
    assert!(mean < 1e-4, "empty-bin image differs by {mean}");
}

#[test]
fn limits_are_checked_with_the_limit_named() {
    let mut l = wgpu::Limits::downlevel_defaults();
    l.max_compute_workgroups_per_dimension = 100;
    let e = GpuSim::check_limits(&l, 100 * 64 + 1, 64)
        .unwrap_err()
        .to_string();
    assert!(e.contains("max_compute_workgroups_per_dimension"), "{e}");
    let l = wgpu::Limits::default();
    let e = GpuSim::check_limits(&l, 1 << 22, 64)
        .unwrap_err()
        .to_string();
    assert!(e.contains("max_storage_buffer_binding_size"), "{e}");
    // pages split large counts to fit the binding limit
    let per = GpuSim::envs_per_page(&l, 64);
    assert!(per > 0 && per.is_multiple_of(16));
    assert!(per as u64 * GpuSim::obs_bytes_per_env(64) <= l.max_storage_buffer_binding_size);
}

#[test]
fn sixteen_thousand_envs_step_and_render() {
    let Some(c) = ctx() else { return };
    let s = setup(Scene::Single, PolicyKind::Random, 1, 64);
    let n = 16_384u32;
    if GpuSim::check_limits(&c.limits, n, 64).is_err() {
        eprintln!("device limits do not allow 16384 envs; skipped");
        return;
    }
    let sim = GpuSim::new(c.clone(), &s, n).unwrap();
    sim.step_policy();
    let st = sim.read_states().unwrap();
    assert_eq!(st.len(), n as usize);
    assert!(st.iter().all(|s| s.t == 1));
    // last env rendered (crosses page boundaries when pages are split)
    let obs = sim.read_obs().unwrap();
    let per = 4 * 64 * 64;
    let last = &obs[(n as usize - 1) * per..];
    assert!(last.iter().any(|&v| v > 0.0));
    let mut cpu = vec![0.0; per];
    let objs = sim.read_objects().unwrap();
    let k = n as usize - 1;
    render_env(
        &sim.params,
        &st[k],
        &objs[k * OBJ_SLOTS..k * OBJ_SLOTS + 1],
        &mut cpu,
    );
    let (mean, _) = image_diff(last, &cpu);
    assert!(mean < 1e-3, "last env differs by {mean}");
}

#[test]
fn rendered_buffer_becomes_a_burn_tensor_on_the_same_device() {
    let Some(c) = ctx() else { return };
    let dev = c.burn_device().unwrap();
    let s = setup(Scene::Multi, PolicyKind::Random, 4, 20);
    let sim = GpuSim::new(c.clone(), &s, 7).unwrap();
    sim.step_policy_n(2);
    let t = grasplab::interop::obs_tensor(&sim, &dev).unwrap();
    assert_eq!(t.dims(), [7, 4, 20, 20]);
    let from_burn: Vec<f32> = t.clone().into_data().try_into_vec::<f32>().unwrap();
    let host = sim.read_obs().unwrap();
    assert_eq!(from_burn, host);
    // and burn computes on it on the device
    let mean: f32 = t.mean().into_scalar();
    let m2 = host.iter().map(|&v| v as f64).sum::<f64>() / host.len() as f64;
    assert!((mean as f64 - m2).abs() < 1e-4);
}

#[test]
fn gpu_pack_matches_cpu_reference_on_odd_sizes() {
    use grasplab::sim::pack::{Packer, pack_cpu, q8, q16};
    assert_eq!(
        (q8(0.0), q8(1.0), q8(0.5), q8(2.0), q8(-1.0)),
        (0, 255, 128, 255, 0)
    );
    assert_eq!((q16(0.0), q16(1.0)), (0, 65535));
    let Some(c) = ctx() else { return };
    for (n, res) in [(7u32, 17u32), (3, 16)] {
        let s = setup(Scene::Multi, PolicyKind::Random, 8, res);
        let sim = GpuSim::new(c.clone(), &s, n).unwrap();
        sim.step_policy_n(2);
        let packer = Packer::new(&c.device);
        let (rgb, depth) = packer.pack(&sim, false).unwrap();
        let (rgb_ref, depth_ref) =
            pack_cpu(&sim.read_obs().unwrap(), n as usize, (res * res) as usize);
        assert_eq!(rgb.len(), (n * 3 * res * res) as usize);
        assert_eq!(rgb, rgb_ref);
        assert_eq!(depth, depth_ref);
    }
}

/// The scene mirrored about the start pose's column axis (bit 0: x -> -x, the finger axis at
/// phi = 0) and / or its row axis (bit 1: y -> -y); the bin is symmetric under both.
fn mirror_scene(objs: &[Object], code: u8) -> Vec<Object> {
    use std::f32::consts::PI;
    objs.iter()
        .map(|o| {
            let mut m = *o;
            if code & 1 != 0 {
                m.x = -m.x;
                m.yaw = PI - m.yaw;
            }
            if code & 2 != 0 {
                m.y = -m.y;
                m.yaw = -m.yaw;
            }
            m
        })
        .collect()
}

#[test]
fn the_learners_mirror_augmentation_is_a_symmetry_of_the_simulator() {
    use grasplab::learner::qtopt::{mirror_action, mirror_pixel};
    // Every episode starts at x = y = phi = 0, where the wrist camera's column and row axes
    // are the world's. Play a mixed-policy episode in a five-object scene and, beside it,
    // the mirrored actions in the mirrored scene: every step's depth image must be the
    // mirror of the original's, and the outcomes the same.
    let s = gripper_setup(Scene::Multi, PolicyKind::Mixed, 3, 24);
    let p = s.params(1);
    let no = p.n_objects as usize;
    let (res, hw) = (24usize, 24 * 24);
    let (mut depth_bad, mut depth_n, mut rgb_err, mut successes, mut episodes) =
        (0usize, 0usize, 0.0f64, 0u32, 0u32);
    for episode in 0..12u32 {
        let mut st = EnvState::default();
        let mut objs = vec![Object::default(); no];
        model::reset_env(&p, &s.catalog.templates, 0, episode, &mut st, &mut objs);
        for code in 1..4u8 {
            let mobjs = mirror_scene(&objs, code);
            let (mut a, mut b) = (st, st);
            let (mut ia, mut ib) = (vec![0.0; 4 * hw], vec![0.0; 4 * hw]);
            loop {
                render_env(&p, &a, &objs, &mut ia);
                render_env(&p, &b, &mobjs, &mut ib);
                for i in 0..res {
                    for j in 0..res {
                        let (r, c) = mirror_pixel(i, j, res, res, code);
                        let d = (ib[3 * hw + i * res + j] - ia[3 * hw + r * res + c]).abs();
                        depth_bad += (d > 1e-4) as usize;
                        depth_n += 1;
                        for ch in 0..3 {
                            rgb_err += (ib[ch * hw + i * res + j] - ia[ch * hw + r * res + c]).abs()
                                as f64;
                        }
                    }
                }
                let act = model::policy_action(&p, 0, &a, &objs);
                let ra = model::step_env(&p, 0, &mut a, &objs, act);
                let rb = model::step_env(&p, 0, &mut b, &mobjs, mirror_action(act, code));
                let sx = if code & 1 != 0 { -1.0 } else { 1.0 };
                let sy = if code & 2 != 0 { -1.0 } else { 1.0 };
                let sphi = sx * sy;
                assert!(
                    (b.x - sx * a.x).abs() < 1e-5
                        && (b.y - sy * a.y).abs() < 1e-5
                        && (b.z - a.z).abs() < 1e-6
                        && (b.phi - sphi * a.phi).abs() < 1e-5,
                    "episode {episode} code {code}: {a:?} vs {b:?}"
                );
                assert_eq!(
                    (ra.done, ra.success, ra.reward),
                    (rb.done, rb.success, rb.reward),
                    "episode {episode} code {code} step {}",
                    a.t
                );
                if ra.done != 0 {
                    successes += ra.success;
                    episodes += 1;
                    break;
                }
            }
        }
    }
    // both outcomes were exercised
    assert!(
        successes > 0 && successes < episodes,
        "{successes}/{episodes}"
    );
    // depth: equal up to rounding (a grazing ray may flip an edge pixel)
    assert!(
        (depth_bad as f64) < 0.002 * depth_n as f64,
        "{depth_bad} of {depth_n} depth pixels differ"
    );
    // colour: only the light's horizontal part (0.36 of it) shades side faces differently
    // (0.018 here; a wrong mirror moves whole objects)
    let mean_rgb = rgb_err / (3 * depth_n) as f64;
    assert!(mean_rgb < 0.03, "mean colour difference {mean_rgb}");
}
