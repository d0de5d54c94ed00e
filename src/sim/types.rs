//! Plain-old-data structs shared with the WGSL kernels. Each is `#[repr(C)]` and
//! mirrored field for field in `shaders/common.wgsl`; all fields are 4-byte scalars,
//! so WGSL's layout rules give the same offsets (noted in the comments).

use bytemuck::{Pod, Zeroable};

/// `flags` bit: a non-finite action component was replaced by 0 this step.
pub const FLAG_NONFINITE: u32 = 1;
/// `flags` bit: an action component outside [-1, 1] was clamped this step.
pub const FLAG_CLAMPED: u32 = 2;
/// `flags` bit: a horizontal move or turn was stopped by a contact this step.
pub const FLAG_BLOCKED: u32 = 4;
/// `flags` bit (state only): the episode has ended and awaits a reset.
pub const FLAG_DONE: u32 = 8;
/// `flags` bit (state only): stepped again after its episode ended (no auto-reset); its
/// observation is already the terminal frame, so rendering skips it.
pub const FLAG_IDLE: u32 = 16;

pub const KIND_BOX: u32 = 0;
pub const KIND_CYLINDER: u32 = 1;
pub const KIND_SPHERE: u32 = 2;
pub const KIND_CAPSULE: u32 = 3;

/// Per-env gripper and bookkeeping state. 48 bytes.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct EnvState {
    /// Gripper centre x, y (m), fingertip height z (m), yaw phi (rad). Offsets 0..16.
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub phi: f32,
    /// Steps taken in this episode. Offset 16.
    pub t: u32,
    /// Episode index of this env (keys the random stream). Offset 20.
    pub episode: u32,
    /// FLAG_* bits. Offset 24.
    pub flags: u32,
    /// Index of the behaviour policy used this episode (mixed policies). Offset 28.
    pub policy: u32,
    /// Episodes finished, successes, summed lengths since creation. Offsets 32..44.
    pub ep_count: u32,
    pub succ_count: u32,
    pub len_sum: u32,
    /// Objects placed in this episode's scene (the first `objects` of the env's slots; the
    /// rest are parked, see `model::PARK_XY`). Offset 44.
    pub objects: u32,
}

/// What one step did in one env. 32 bytes.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct StepInfo {
    /// 1 at the final step of a successful episode, else 0. Offset 0.
    pub reward: f32,
    /// 1 if this step ended the episode. Offset 4.
    pub done: u32,
    /// 1 if the grasp succeeded (only meaningful when done). Offset 8.
    pub success: u32,
    /// Episode length so far (steps), the full length when done. Offset 12.
    pub length: u32,
    /// FLAG_* bits of this step. Offset 16.
    pub flags: u32,
    /// Episode index this step belonged to. Offset 20.
    pub episode: u32,
    /// 1 if this step ended the episode by the step limit alone (t_max, neither at grasp
    /// height nor on palm contact): Gymnasium's `truncated`; `done` without it is
    /// `terminated`. Offset 24.
    pub truncated: u32,
    /// Padding. Offset 28.
    pub _pad1: u32,
}

/// One object in one env. 48 bytes.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct Object {
    /// Centre x, y on the floor (m), yaw (rad). Offsets 0..12.
    pub x: f32,
    pub y: f32,
    pub yaw: f32,
    /// KIND_*. Offset 12.
    pub kind: u32,
    /// Shape sizes: box (hx, hy, hz); cylinder (radius, half height, -);
    /// sphere (radius, -, -); capsule lying down (radius, half segment length, -). Offsets 16..28.
    pub sa: f32,
    pub sb: f32,
    pub sc: f32,
    /// Height of the top above the floor (m). Offset 28.
    pub top: f32,
    /// Linear RGB colour in [0, 1]. Offsets 32..44.
    pub r: f32,
    pub g: f32,
    pub b: f32,
    /// Radius of the bounding circle on the floor. Offset 44.
    pub bound: f32,
}

/// One object template of the catalogue. 48 bytes.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct Template {
    /// KIND_*. Offset 0.
    pub kind: u32,
    /// Size ranges (see `Object::sa..sc`). Offsets 4..28.
    pub min_a: f32,
    pub min_b: f32,
    pub min_c: f32,
    pub max_a: f32,
    pub max_b: f32,
    pub max_c: f32,
    /// Base colour. Offsets 28..40.
    pub r: f32,
    pub g: f32,
    pub b: f32,
    /// Padding. Offsets 40, 44.
    pub _pad0: u32,
    pub _pad1: u32,
}

/// The uniform block of every simulator kernel. 160 bytes (10 rows of 16).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct SimParams {
    // row 0
    pub seed_lo: u32,
    pub seed_hi: u32,
    pub num_envs: u32,
    pub n_objects: u32,
    // row 1
    pub t_max: u32,
    pub tmpl_offset: u32,
    pub tmpl_count: u32,
    pub resolution: u32,
    // row 2
    pub move_scale: f32,
    pub rot_scale: f32,
    pub start_z: f32,
    pub grasp_z: f32,
    // row 3
    pub bin_half: f32,
    pub wall_h: f32,
    pub spawn_half: f32,
    pub opening: f32,
    // row 4
    pub finger_r: f32,
    pub finger_len: f32,
    pub palm_hd: f32,
    pub slip_prob: f32,
    // row 5
    pub center_tol: f32,
    pub depth_frac: f32,
    pub min_width: f32,
    pub cam_h: f32,
    // row 6
    pub tan_half_fov: f32,
    pub depth_max: f32,
    /// First env of this dispatch (render chunks). Offset 104.
    pub env_offset: u32,
    /// Render mode: 0 all envs into `obs`, 1 only envs flagged done into `final_obs`. Offset 108.
    pub mode: u32,
    // row 7
    /// Behaviour policy: 0 uniform, 1 heuristic random, 2 expert, 3 mixed. Offset 112.
    pub policy: u32,
    /// Heuristic: probability of dz = -1. Offset 116.
    pub p_down: f32,
    /// Heuristic: std (m) of the target noise. Offset 120.
    pub heur_noise: f32,
    /// Expert: std of the action noise. Offset 124.
    pub expert_noise: f32,
    // row 8
    /// Mixed: probability that an episode uses the expert. Offset 128.
    pub expert_frac: f32,
    /// 1: step resets finished envs automatically. Offset 132.
    pub auto_reset: u32,
    /// Envs in this render chunk. Offset 136.
    pub chunk_envs: u32,
    /// Global id of env 0 of this batch: random streams are keyed by env_base + env. Offset 140.
    pub env_base: u32,
    // row 9
    /// Frame of dx, dy: 0 world, 1 gripper (`ActionFrame::code`). Offset 144.
    pub action_frame: u32,
    /// 1: the gripper closes when the palm rests on an object (`sim.close_on_palm`). Offset 148.
    pub close_on_palm: u32,
    /// Padding to 160 bytes (16-byte multiple). Offsets 152..160.
    pub _pad1: u32,
    pub _pad2: u32,
}

const _: () = assert!(std::mem::size_of::<EnvState>() == 48);
const _: () = assert!(std::mem::size_of::<StepInfo>() == 32);
const _: () = assert!(std::mem::size_of::<Object>() == 48);
const _: () = assert!(std::mem::size_of::<Template>() == 48);
const _: () = assert!(std::mem::size_of::<SimParams>() == 160);
