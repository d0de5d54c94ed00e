// Shared by every simulator kernel: the structs mirrored from src/sim/types.rs,
// the counter-based RNG of src/rng.rs and the contact geometry of src/sim/model.rs.
// Prepended to sim_step.wgsl, render.wgsl and policy.wgsl when their pipelines are built.
// All fields are 4-byte scalars: WGSL offsets equal the #[repr(C)] Rust offsets.

// The shared constants (MAX_OBJECTS, FLAG_*, KIND_*, DRAW_*, POLICY_*, MOVE_SUBSTEPS,
// PLACE_TRIES, PLACE_GRID, PLACE_GAP, PARK_XY, PALM_SAMPLES, PI and the render colours) are
// written from their Rust values by src/sim/gpu.rs shared_constants_wgsl and prepended to
// this file.

struct EnvState {      // 48 bytes
    x: f32, y: f32, z: f32, phi: f32,              // 0..16
    t: u32, episode: u32, flags: u32, policy: u32, // 16..32
    ep_count: u32, succ_count: u32, len_sum: u32,  // 32..44
    objects: u32,                                  // 44: objects placed (48 bytes in all)
}

struct StepInfo {      // 32 bytes
    reward: f32, done: u32, success: u32, length: u32, // 0..16
    flags: u32, episode: u32,                          // 16..24
    truncated: u32,                                    // 24: ended by t_max alone
    _pad1: u32,                                        // 28..32 padding
}

struct Object {        // 48 bytes
    x: f32, y: f32, yaw: f32, kind: u32,   // 0..16
    sa: f32, sb: f32, sc: f32, top: f32,   // 16..32
    r: f32, g: f32, b: f32, bound: f32,    // 32..48
}

struct Template {      // 48 bytes
    kind: u32, min_a: f32, min_b: f32, min_c: f32, // 0..16
    max_a: f32, max_b: f32, max_c: f32, r: f32,    // 16..32
    g: f32, b: f32,                                // 32..40
    _pad0: u32, _pad1: u32,                        // 40..48 padding
}

struct SimParams {     // 160 bytes
    seed_lo: u32, seed_hi: u32, num_envs: u32, n_objects: u32,
    t_max: u32, tmpl_offset: u32, tmpl_count: u32, resolution: u32,
    move_scale: f32, rot_scale: f32, start_z: f32, grasp_z: f32,
    bin_half: f32, wall_h: f32, spawn_half: f32, opening: f32,
    finger_r: f32, finger_len: f32, palm_hd: f32, slip_prob: f32,
    center_tol: f32, depth_frac: f32, min_width: f32, cam_h: f32,
    tan_half_fov: f32, depth_max: f32, env_offset: u32, mode: u32,
    policy: u32, p_down: f32, heur_noise: f32, expert_noise: f32,
    expert_frac: f32, auto_reset: u32, chunk_envs: u32,
    env_base: u32,     // 140: global id of env 0 (keys the random streams)
    action_frame: u32, // 144: 0 world, 1 gripper (frame of dx, dy)
    close_on_palm: u32, // 148: 1 closes the gripper on palm contact
    _pad1: u32, _pad2: u32, // 152..160 padding
}

// ---------------------------------------------------------------- action frame (src/sim/model.rs)

// An action's (dx, dy) in world axes (model::to_world).
fn to_world(phi: f32, dx: f32, dy: f32) -> vec2<f32> {
    if (P.action_frame == 0u) {
        return vec2<f32>(dx, dy);
    }
    let s = sin(phi);
    let c = cos(phi);
    return vec2<f32>(c * dx - s * dy, s * dx + c * dy);
}

// A world displacement as (dx, dy) of the configured frame (model::from_world).
fn from_world(phi: f32, wx: f32, wy: f32) -> vec2<f32> {
    if (P.action_frame == 0u) {
        return vec2<f32>(wx, wy);
    }
    let s = sin(phi);
    let c = cos(phi);
    return vec2<f32>(c * wx + s * wy, -s * wx + c * wy);
}

// ---------------------------------------------------------------- rng (src/rng.rs)

fn lowbias32(v: u32) -> u32 {
    var x = v;
    x = x ^ (x >> 16u);
    x = x * 0x7feb352du;
    x = x ^ (x >> 15u);
    x = x * 0x846ca68bu;
    x = x ^ (x >> 16u);
    return x;
}

fn stream_key(seed_lo: u32, seed_hi: u32, env: u32, episode: u32) -> u32 {
    var h = lowbias32(seed_lo ^ 0x9e3779b9u);
    h = lowbias32(h ^ seed_hi);
    h = lowbias32(h ^ (env * 0x85ebca6bu));
    return lowbias32(h ^ (episode * 0xc2b2ae35u));
}

fn draw_u32(key: u32, index: u32) -> u32 {
    return lowbias32(key ^ lowbias32(index + 0x632be5abu));
}

fn draw_unit(key: u32, index: u32) -> f32 {
    return f32(draw_u32(key, index) >> 8u) * (1.0 / 16777216.0);
}

fn draw_range(key: u32, index: u32, lo: f32, hi: f32) -> f32 {
    return lo + (hi - lo) * draw_unit(key, index);
}

fn draw_normal(key: u32, index: u32) -> f32 {
    let u1 = 1.0 - draw_unit(key, index);
    let u2 = draw_unit(key, index + 1u);
    return sqrt(-2.0 * log(u1)) * cos(6.28318530717959 * u2);
}

fn key_of(p: SimParams, env: u32, episode: u32) -> u32 {
    return stream_key(p.seed_lo, p.seed_hi, p.env_base + env, episode);
}

fn is_finite_f32(v: f32) -> bool {
    return (bitcast<u32>(v) & 0x7f800000u) != 0x7f800000u;
}

// ---------------------------------------------------------------- contact (src/sim/model.rs)

fn obj_support(o: Object, px: f32, py: f32, r: f32) -> f32 {
    let dx = px - o.x;
    let dy = py - o.y;
    if (o.kind == KIND_BOX) {
        let c = cos(o.yaw);
        let s = sin(o.yaw);
        let lx = c * dx + s * dy;
        let ly = -s * dx + c * dy;
        let qx = max(abs(lx) - o.sa, 0.0);
        let qy = max(abs(ly) - o.sb, 0.0);
        if (sqrt(qx * qx + qy * qy) <= r) {
            return o.top;
        }
        return 0.0;
    } else if (o.kind == KIND_CYLINDER) {
        if (sqrt(dx * dx + dy * dy) - o.sa <= r) {
            return o.top;
        }
        return 0.0;
    }
    var ex = dx;
    var ey = dy;
    if (o.kind == KIND_CAPSULE) {
        let c = cos(o.yaw);
        let s = sin(o.yaw);
        let t = clamp(dx * c + dy * s, -o.sb, o.sb);
        ex = dx - t * c;
        ey = dy - t * s;
    }
    let dc = max(sqrt(ex * ex + ey * ey) - r, 0.0);
    if (dc < o.sa) {
        return o.sa + sqrt(o.sa * o.sa - dc * dc);
    }
    return 0.0;
}

fn finger_offset(p: SimParams) -> f32 {
    return 0.5 * p.opening + p.finger_r;
}

fn half_extents(o: Object, phi: f32) -> vec2<f32> {
    let th = phi - o.yaw;
    let c = abs(cos(th));
    let s = abs(sin(th));
    if (o.kind == KIND_BOX) {
        return vec2<f32>(o.sa * c + o.sb * s, o.sa * s + o.sb * c);
    } else if (o.kind == KIND_CAPSULE) {
        return vec2<f32>(o.sb * c + o.sa, o.sb * s + o.sa);
    }
    return vec2<f32>(o.sa, o.sa);
}

// Bindings shared by every simulator kernel (each kernel adds its own from 3 on).
@group(0) @binding(0) var<uniform> P: SimParams;
@group(0) @binding(1) var<storage, read_write> states: array<EnvState>;
@group(0) @binding(2) var<storage, read_write> objs: array<Object>;

fn support(env: u32, px: f32, py: f32, r: f32) -> f32 {
    var h = 0.0;
    for (var j = 0u; j < P.n_objects; j = j + 1u) {
        h = max(h, obj_support(objs[env * MAX_OBJECTS + j], px, py, r));
    }
    return h;
}

fn palm_floor(env: u32, x: f32, y: f32, phi: f32) -> f32 {
    let ux = cos(phi);
    let uy = sin(phi);
    let fo = finger_offset(P);
    var h = -P.finger_len;
    let half = f32(PALM_SAMPLES / 2);
    for (var k = -(PALM_SAMPLES / 2); k <= PALM_SAMPLES / 2; k = k + 1) {
        let f = fo * f32(k) / half;
        h = max(h, support(env, x + f * ux, y + f * uy, P.palm_hd) - P.finger_len);
    }
    return h;
}

// (min_tip_z, palm_floor) at one pose (model::tip_floors).
fn tip_floors(env: u32, x: f32, y: f32, phi: f32) -> vec2<f32> {
    let ux = cos(phi);
    let uy = sin(phi);
    let fo = finger_offset(P);
    let palm = palm_floor(env, x, y, phi);
    var h = support(env, x + fo * ux, y + fo * uy, P.finger_r);
    h = max(h, support(env, x - fo * ux, y - fo * uy, P.finger_r));
    h = max(h, palm);
    return vec2<f32>(max(h, 0.0), palm);
}

fn min_tip_z(env: u32, x: f32, y: f32, phi: f32) -> f32 {
    return tip_floors(env, x, y, phi).x;
}
