//! The CPU reference of the simulator: reset, step, grasp outcome, camera and the
//! behaviour policies, one env at a time. `shaders/common.wgsl`, `sim_step.wgsl`,
//! `render.wgsl` and `policy.wgsl` are line-for-line transliterations of these
//! functions (same f32 operations in the same order), so outcomes match across
//! devices. The model is documented in `docs/sim-model.md`.

use super::types::*;
use crate::rng::{DRAW_GRASP, DRAW_POLICY, draw_normal, draw_range, draw_unit, stream_key};
use std::f32::consts::PI;

/// Sub-steps in which a horizontal move / turn is checked for contact.
pub const MOVE_SUBSTEPS: u32 = 4;
/// Sample discs along the palm for the palm contact.
pub const PALM_SAMPLES: i32 = 7;
/// Random positions an object tries before the grid fallback (docs/sim-model.md, Placement).
pub const PLACE_TRIES: u32 = 32;
/// Cells per side of the fallback grid of positions over the spawn area.
pub const PLACE_GRID: u32 = 8;
/// Clearance kept between two objects' footprints at spawn (m).
pub const PLACE_GAP: f32 = 0.005;
/// Where an object that found no free position is parked: far outside the bin, with no
/// size, so it is never seen, touched or held; the scene holds the objects before it.
pub const PARK_XY: f32 = 100.0;
/// The simulator's semantics: bumped whenever the same seed gives other episodes or
/// outcomes. A dataset records the version it was collected under.
/// 1: overlapping fallback placement, close only at grasp height or t_max;
/// 2: overlap-free placement (exact footprints, grid fallback), close on palm contact.
pub const SIM_SEMANTICS: u32 = 2;

/// Draw index of coordinate `c` (0: x, 1: y) of placement try `k` of object `j`: the first
/// 8 tries keep the draw indices of semantics 1, the rest use the placement domain
/// 256 + 64 j (inside the scene domain 0..1024 of src/rng.rs).
#[inline]
pub fn place_draw(j: u32, k: u32, c: u32) -> u32 {
    if k < 8 {
        j * 32 + 8 + 2 * k + c
    } else {
        256 + 64 * j + 2 * (k - 8) + c
    }
}

/// Draw index of the grid fallback's first cell for object `j`.
#[inline]
pub fn place_grid_draw(j: u32) -> u32 {
    256 + 64 * j + 62
}

pub const POLICY_UNIFORM: u32 = 0;
pub const POLICY_HEURISTIC: u32 = 1;
pub const POLICY_EXPERT: u32 = 2;
pub const POLICY_MIXED: u32 = 3;

#[inline]
pub(crate) fn clampf(v: f32, lo: f32, hi: f32) -> f32 {
    v.max(lo).min(hi)
}

pub fn key_of(p: &SimParams, env: u32, episode: u32) -> u32 {
    stream_key(
        (p.seed_lo as u64) | ((p.seed_hi as u64) << 32),
        p.env_base.wrapping_add(env),
        episode,
    )
}

/// Spawn the objects of `(env, episode)` and put the gripper at its start pose.
pub fn reset_env(
    p: &SimParams,
    templates: &[Template],
    env: u32,
    episode: u32,
    st: &mut EnvState,
    objs: &mut [Object],
) {
    let key = key_of(p, env, episode);
    st.x = 0.0;
    st.y = 0.0;
    st.z = p.start_z;
    st.phi = 0.0;
    st.t = 0;
    st.episode = episode;
    st.flags = 0;
    st.policy = p.policy;
    if p.policy == POLICY_MIXED {
        st.policy = if draw_unit(key, DRAW_POLICY + 14) < p.expert_frac {
            POLICY_EXPERT
        } else {
            POLICY_HEURISTIC
        };
    }
    st.objects = 0;
    let n = p.n_objects as usize;
    for j in 0..n {
        let base = (j as u32) * 32;
        let ti = ((draw_unit(key, base) * p.tmpl_count as f32) as u32).min(p.tmpl_count - 1);
        let tp = templates[(p.tmpl_offset + ti) as usize];
        let mut o = Object {
            kind: tp.kind,
            sa: draw_range(key, base + 1, tp.min_a, tp.max_a),
            sb: draw_range(key, base + 2, tp.min_b, tp.max_b),
            sc: draw_range(key, base + 3, tp.min_c, tp.max_c),
            yaw: draw_range(key, base + 4, -PI, PI),
            r: clampf(tp.r + draw_range(key, base + 5, -0.08, 0.08), 0.0, 1.0),
            g: clampf(tp.g + draw_range(key, base + 6, -0.08, 0.08), 0.0, 1.0),
            b: clampf(tp.b + draw_range(key, base + 7, -0.08, 0.08), 0.0, 1.0),
            ..Default::default()
        };
        if o.kind == KIND_BOX {
            o.top = 2.0 * o.sc;
            o.bound = (o.sa * o.sa + o.sb * o.sb).sqrt();
        } else if o.kind == KIND_CYLINDER {
            o.top = 2.0 * o.sb;
            o.bound = o.sa;
        } else if o.kind == KIND_SPHERE {
            o.top = 2.0 * o.sa;
            o.bound = o.sa;
        } else {
            o.top = 2.0 * o.sa;
            o.bound = o.sa + o.sb;
        }
        // Once one object finds no free position, it and every later one are parked.
        let mut placed = false;
        let alive = st.objects as usize == j;
        for k in 0..PLACE_TRIES * alive as u32 {
            o.x = draw_range(key, place_draw(j as u32, k, 0), -p.spawn_half, p.spawn_half);
            o.y = draw_range(key, place_draw(j as u32, k, 1), -p.spawn_half, p.spawn_half);
            if place_clear(&o, &objs[..j]) {
                placed = true;
                break;
            }
        }
        if !placed && alive {
            let cells = PLACE_GRID * PLACE_GRID;
            let first =
                ((draw_unit(key, place_grid_draw(j as u32)) * cells as f32) as u32).min(cells - 1);
            let step = 2.0 * p.spawn_half / PLACE_GRID as f32;
            for c in 0..cells {
                let cell = (first + c) % cells;
                o.x = -p.spawn_half + ((cell % PLACE_GRID) as f32 + 0.5) * step;
                o.y = -p.spawn_half + ((cell / PLACE_GRID) as f32 + 0.5) * step;
                if place_clear(&o, &objs[..j]) {
                    placed = true;
                    break;
                }
            }
        }
        if placed {
            st.objects += 1;
        } else {
            park(&mut o);
        }
        objs[j] = o;
    }
}

/// Take an object out of the scene (see [`PARK_XY`]).
pub fn park(o: &mut Object) {
    o.kind = KIND_SPHERE;
    o.x = PARK_XY;
    o.y = PARK_XY;
    o.sa = 0.0;
    o.sb = 0.0;
    o.sc = 0.0;
    o.top = 0.0;
    o.bound = 0.0;
}

/// Edges of an object's footprint core: a box is its rectangle (4 edges), a lying capsule
/// its axis segment, a cylinder or sphere its centre (a zero-length edge). The footprint is
/// the core grown by [`core_radius`].
pub fn core_edges(o: &Object) -> u32 {
    if o.kind == KIND_BOX { 4 } else { 1 }
}

/// Edge `i` of the footprint core as (x0, y0, x1, y1).
pub fn core_edge(o: &Object, i: u32) -> [f32; 4] {
    let c = o.yaw.cos();
    let s = o.yaw.sin();
    if o.kind == KIND_BOX {
        // Corners counter-clockwise in the box frame: (+a, +b), (-a, +b), (-a, -b), (+a, -b).
        let sx = [1.0f32, -1.0, -1.0, 1.0];
        let sy = [1.0f32, 1.0, -1.0, -1.0];
        let i1 = (i + 1) % 4;
        let lx0 = sx[i as usize] * o.sa;
        let ly0 = sy[i as usize] * o.sb;
        let lx1 = sx[i1 as usize] * o.sa;
        let ly1 = sy[i1 as usize] * o.sb;
        return [
            o.x + c * lx0 - s * ly0,
            o.y + s * lx0 + c * ly0,
            o.x + c * lx1 - s * ly1,
            o.y + s * lx1 + c * ly1,
        ];
    }
    if o.kind == KIND_CAPSULE {
        return [
            o.x - o.sb * c,
            o.y - o.sb * s,
            o.x + o.sb * c,
            o.y + o.sb * s,
        ];
    }
    [o.x, o.y, o.x, o.y]
}

/// Radius by which the core grows into the footprint: 0 for a box, else the radius.
pub fn core_radius(o: &Object) -> f32 {
    if o.kind == KIND_BOX { 0.0 } else { o.sa }
}

/// Squared distance from point (px, py) to the solid rectangle of box `o` (0 inside).
pub fn point_box_dist2(o: &Object, px: f32, py: f32) -> f32 {
    let c = o.yaw.cos();
    let s = o.yaw.sin();
    let dx = px - o.x;
    let dy = py - o.y;
    let lx = c * dx + s * dy;
    let ly = -s * dx + c * dy;
    let qx = (lx.abs() - o.sa).max(0.0);
    let qy = (ly.abs() - o.sb).max(0.0);
    qx * qx + qy * qy
}

/// Squared distance between segments p0-p1 and q0-q1 (either may have zero length), by
/// the clamped closest-point parameters (Ericson, Real-Time Collision Detection, 5.1.9).
pub fn seg_seg_dist2(e: [f32; 4], f: [f32; 4]) -> f32 {
    let d1x = e[2] - e[0];
    let d1y = e[3] - e[1];
    let d2x = f[2] - f[0];
    let d2y = f[3] - f[1];
    let rx = e[0] - f[0];
    let ry = e[1] - f[1];
    let a = d1x * d1x + d1y * d1y;
    let ee = d2x * d2x + d2y * d2y;
    let ff = d2x * rx + d2y * ry;
    let eps = 1e-12f32;
    let mut s = 0.0f32;
    let mut t = 0.0f32;
    if a <= eps && ee <= eps {
        // both points
    } else if a <= eps {
        t = clampf(ff / ee, 0.0, 1.0);
    } else {
        let c = d1x * rx + d1y * ry;
        if ee <= eps {
            s = clampf(-c / a, 0.0, 1.0);
        } else {
            let b = d1x * d2x + d1y * d2y;
            let denom = a * ee - b * b;
            if denom > eps {
                s = clampf((b * ff - c * ee) / denom, 0.0, 1.0);
            }
            t = (b * s + ff) / ee;
            if t < 0.0 {
                t = 0.0;
                s = clampf(-c / a, 0.0, 1.0);
            } else if t > 1.0 {
                t = 1.0;
                s = clampf((b - c) / a, 0.0, 1.0);
            }
        }
    }
    let dx = e[0] + d1x * s - (f[0] + d2x * t);
    let dy = e[1] + d1y * s - (f[1] + d2y * t);
    dx * dx + dy * dy
}

/// Squared distance between the footprint cores of two objects (0 where they meet or one
/// holds the other): the nearest pair of core edges, and a vertex inside a box.
pub fn core_dist2(a: &Object, b: &Object) -> f32 {
    let mut d = 1e30f32;
    for i in 0..core_edges(a) {
        let e = core_edge(a, i);
        for k in 0..core_edges(b) {
            d = d.min(seg_seg_dist2(e, core_edge(b, k)));
        }
    }
    if a.kind == KIND_BOX {
        let v = core_edge(b, 0);
        d = d.min(point_box_dist2(a, v[0], v[1]));
    }
    if b.kind == KIND_BOX {
        let v = core_edge(a, 0);
        d = d.min(point_box_dist2(b, v[0], v[1]));
    }
    d
}

/// Whether object `o` keeps [`PLACE_GAP`] from every footprint in `earlier`.
pub fn place_clear(o: &Object, earlier: &[Object]) -> bool {
    for q in earlier {
        let rr = core_radius(o) + core_radius(q) + PLACE_GAP;
        if core_dist2(o, q) < rr * rr {
            return false;
        }
    }
    true
}

/// Height of an object's surface under a disc of radius `r` centred at (px, py);
/// 0 when the disc misses the object's footprint.
pub fn obj_support(o: &Object, px: f32, py: f32, r: f32) -> f32 {
    let dx = px - o.x;
    let dy = py - o.y;
    if o.kind == KIND_BOX {
        let c = o.yaw.cos();
        let s = o.yaw.sin();
        let lx = c * dx + s * dy;
        let ly = -s * dx + c * dy;
        let qx = (lx.abs() - o.sa).max(0.0);
        let qy = (ly.abs() - o.sb).max(0.0);
        if (qx * qx + qy * qy).sqrt() <= r {
            return o.top;
        }
        0.0
    } else if o.kind == KIND_CYLINDER {
        if (dx * dx + dy * dy).sqrt() - o.sa <= r {
            return o.top;
        }
        0.0
    } else {
        // Sphere, or a capsule lying along its yaw: round cross-section of radius sa.
        let mut ex = dx;
        let mut ey = dy;
        if o.kind == KIND_CAPSULE {
            let c = o.yaw.cos();
            let s = o.yaw.sin();
            let t = clampf(dx * c + dy * s, -o.sb, o.sb);
            ex = dx - t * c;
            ey = dy - t * s;
        }
        let dc = ((ex * ex + ey * ey).sqrt() - r).max(0.0);
        if dc < o.sa {
            return o.sa + (o.sa * o.sa - dc * dc).sqrt();
        }
        0.0
    }
}

pub fn support(objs: &[Object], px: f32, py: f32, r: f32) -> f32 {
    let mut h = 0.0f32;
    for o in objs {
        h = h.max(obj_support(o, px, py, r));
    }
    h
}

/// Distance of each finger's axis from the gripper centre along the closing axis.
#[inline]
pub fn finger_offset(p: &SimParams) -> f32 {
    0.5 * p.opening + p.finger_r
}

/// The lowest fingertip height the palm allows at pose (x, y, phi): the highest surface
/// under the palm less the finger length (negative where the palm is over nothing).
pub fn palm_floor(p: &SimParams, objs: &[Object], x: f32, y: f32, phi: f32) -> f32 {
    let ux = phi.cos();
    let uy = phi.sin();
    let fo = finger_offset(p);
    let mut h = -p.finger_len;
    let half = (PALM_SAMPLES / 2) as f32;
    for k in -(PALM_SAMPLES / 2)..=(PALM_SAMPLES / 2) {
        let f = fo * (k as f32) / half;
        h = h.max(support(objs, x + f * ux, y + f * uy, p.palm_hd) - p.finger_len);
    }
    h
}

/// The lowest fingertip height allowed at pose (x, y, phi): fingers and palm rest on
/// the floor or on the highest object surface under them.
pub fn min_tip_z(p: &SimParams, objs: &[Object], x: f32, y: f32, phi: f32) -> f32 {
    tip_floors(p, objs, x, y, phi).0
}

/// ([`min_tip_z`], [`palm_floor`]) at one pose, the palm's surfaces read once: the step
/// needs both (where the descent stops, and whether the palm rests on an object).
pub fn tip_floors(p: &SimParams, objs: &[Object], x: f32, y: f32, phi: f32) -> (f32, f32) {
    let ux = phi.cos();
    let uy = phi.sin();
    let fo = finger_offset(p);
    let palm = palm_floor(p, objs, x, y, phi);
    let mut h = support(objs, x + fo * ux, y + fo * uy, p.finger_r);
    h = h.max(support(objs, x - fo * ux, y - fo * uy, p.finger_r));
    h = h.max(palm);
    (h.max(0.0), palm)
}

/// Half extents of an object along the closing axis (angle phi) and across it.
pub fn half_extents(o: &Object, phi: f32) -> (f32, f32) {
    let th = phi - o.yaw;
    let c = th.cos().abs();
    let s = th.sin().abs();
    if o.kind == KIND_BOX {
        (o.sa * c + o.sb * s, o.sa * s + o.sb * c)
    } else if o.kind == KIND_CAPSULE {
        (o.sb * c + o.sa, o.sb * s + o.sa)
    } else {
        (o.sa, o.sa)
    }
}

/// A finger stands on an object (of any kind): it cannot close around anything.
pub fn finger_on_object(p: &SimParams, st: &EnvState, objs: &[Object]) -> bool {
    let (ux, uy) = (st.phi.cos(), st.phi.sin());
    let fo = finger_offset(p);
    let sf = support(objs, st.x + fo * ux, st.y + fo * uy, p.finger_r).max(support(
        objs,
        st.x - fo * ux,
        st.y - fo * uy,
        p.finger_r,
    ));
    sf > 1e-4 && sf >= st.z - 1e-4
}

/// The one function that decides a grasp, from geometry (see docs/sim-model.md).
pub fn grasp_success(p: &SimParams, st: &EnvState, objs: &[Object], slip_u: f32) -> bool {
    let ux = st.phi.cos();
    let uy = st.phi.sin();
    if finger_on_object(p, st, objs) {
        return false;
    }
    let mut held = false;
    for o in objs {
        let rx = o.x - st.x;
        let ry = o.y - st.y;
        let a = rx * ux + ry * uy;
        let b = -rx * uy + ry * ux;
        let (ea, eb) = half_extents(o, st.phi);
        let fits = a.abs() + ea <= 0.5 * p.opening;
        let wide = 2.0 * ea >= p.min_width;
        let centred = b.abs() <= p.center_tol * eb;
        let deep = st.z <= o.top * (1.0 - p.depth_frac);
        if fits && wide && centred && deep {
            held = true;
        }
    }
    held && slip_u >= p.slip_prob
}

/// Why a grasp at the current pose fails, for diagnostics: `Slipped` where some object meets
/// every condition of [`grasp_success`] (the grasp was decided on it, by the slip draw);
/// else the first condition that the best-placed object breaks (the one breaking the fewest).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GraspFailure {
    /// A finger stands on an object (it cannot close around anything).
    FingerOnObject,
    /// The object is not between the fingers along the closing axis (offset or too long
    /// along it: usually the jaw's orientation).
    NotBetweenFingers,
    /// The closing line misses the object's centre across the closing axis.
    OffCentre,
    /// The fingertips are not deep enough below the object's top.
    TooShallow,
    /// The object is narrower along the closing axis than the jaw can hold.
    TooNarrow,
    /// The geometry holds but the grasp slipped (the slip draw).
    Slipped,
}

/// [`grasp_success`]'s verdict explained: `None` where it succeeds.
pub fn grasp_failure(
    p: &SimParams,
    st: &EnvState,
    objs: &[Object],
    slip_u: f32,
) -> Option<GraspFailure> {
    if grasp_success(p, st, objs, slip_u) {
        return None;
    }
    if finger_on_object(p, st, objs) {
        return Some(GraspFailure::FingerOnObject);
    }
    let (ux, uy) = (st.phi.cos(), st.phi.sin());
    let mut best: Option<(usize, GraspFailure)> = None;
    for o in objs {
        let rx = o.x - st.x;
        let ry = o.y - st.y;
        let a = rx * ux + ry * uy;
        let b = -rx * uy + ry * ux;
        let (ea, eb) = half_extents(o, st.phi);
        let fails = [
            (
                a.abs() + ea > 0.5 * p.opening,
                GraspFailure::NotBetweenFingers,
            ),
            (b.abs() > p.center_tol * eb, GraspFailure::OffCentre),
            (
                st.z > o.top * (1.0 - p.depth_frac),
                GraspFailure::TooShallow,
            ),
            (2.0 * ea < p.min_width, GraspFailure::TooNarrow),
        ];
        let n = fails.iter().filter(|f| f.0).count();
        if n == 0 {
            // The geometry holds for this object: the grasp was decided on it, by the slip.
            return Some(GraspFailure::Slipped);
        }
        if let Some(first) = fails.iter().find(|f| f.0)
            && best.is_none_or(|(m, _)| n < m)
        {
            best = Some((n, first.1));
        }
    }
    Some(best.map_or(GraspFailure::Slipped, |b| b.1))
}

/// The smallest |rotation| of the jaw from angle `phi` that minimises an object's extent
/// along the closing axis (how far the gripper must turn to grasp it across its narrow
/// side), in [0, pi/2]; 0 for round objects. Scanned in 1-degree steps.
pub fn required_rotation(o: &Object, phi: f32) -> f32 {
    if o.kind != KIND_BOX && o.kind != KIND_CAPSULE {
        return 0.0;
    }
    let mut best = (f32::INFINITY, 0.0f32);
    for d in -90..=90 {
        let r = (d as f32).to_radians();
        let ea = half_extents(o, phi + r).0;
        if ea < best.0 - 1e-7 || ((ea - best.0).abs() <= 1e-7 && r.abs() < best.1.abs()) {
            best = (ea, r);
        }
    }
    best.1.abs()
}

/// An action's (dx, dy) in world axes: itself in the world frame; in the gripper frame dx
/// runs along the finger axis (cos phi, sin phi), the image's columns, and dy across it
/// (-sin phi, cos phi).
pub fn to_world(p: &SimParams, phi: f32, dx: f32, dy: f32) -> (f32, f32) {
    if p.action_frame == 0 {
        return (dx, dy);
    }
    let (s, c) = phi.sin_cos();
    (c * dx - s * dy, s * dx + c * dy)
}

/// The inverse of [`to_world`]: a world displacement (in action units) as (dx, dy) of the
/// configured frame.
pub fn from_world(p: &SimParams, phi: f32, wx: f32, wy: f32) -> (f32, f32) {
    if p.action_frame == 0 {
        return (wx, wy);
    }
    let (s, c) = phi.sin_cos();
    (c * wx + s * wy, -s * wx + c * wy)
}

/// Apply one action to one env. Returns what happened; a finished env is left alone.
pub fn step_env(
    p: &SimParams,
    env: u32,
    st: &mut EnvState,
    objs: &[Object],
    action: [f32; 4],
) -> StepInfo {
    let mut info = StepInfo {
        episode: st.episode,
        length: st.t,
        ..Default::default()
    };
    if st.flags & FLAG_DONE != 0 {
        st.flags |= FLAG_IDLE;
        return info;
    }
    let mut flags = 0u32;
    let mut a = [0.0f32; 4];
    for k in 0..4 {
        let v = action[k];
        if !v.is_finite() {
            flags |= FLAG_NONFINITE;
        } else if v.abs() > 1.0 {
            flags |= FLAG_CLAMPED;
            a[k] = clampf(v, -1.0, 1.0);
        } else {
            a[k] = v;
        }
    }
    let lim = p.bin_half - finger_offset(p) - p.finger_r;
    let x0 = st.x;
    let y0 = st.y;
    let phi0 = st.phi;
    let (wx, wy) = to_world(p, phi0, a[0], a[1]);
    let tx = clampf(x0 + wx * p.move_scale, -lim, lim);
    let ty = clampf(y0 + wy * p.move_scale, -lim, lim);
    let tphi = clampf(phi0 + a[3] * p.rot_scale, -PI, PI);
    for k in 1..=MOVE_SUBSTEPS {
        let f = k as f32 / MOVE_SUBSTEPS as f32;
        let cx = x0 + f * (tx - x0);
        let cy = y0 + f * (ty - y0);
        let cphi = phi0 + f * (tphi - phi0);
        if min_tip_z(p, objs, cx, cy, cphi) > st.z + 1e-5 {
            flags |= FLAG_BLOCKED;
            break;
        }
        st.x = cx;
        st.y = cy;
        st.phi = cphi;
    }
    let (floor_z, palm_z) = tip_floors(p, objs, st.x, st.y, st.phi);
    st.z = (st.z + a[2] * p.move_scale).min(p.start_z).max(floor_z);
    st.t += 1;
    info.length = st.t;
    info.flags = flags;
    // A palm resting on an object trips the contact switch (sim.close_on_palm).
    let palm_contact = p.close_on_palm != 0 && st.z <= palm_z + 1e-6;
    let triggered = st.z <= p.grasp_z + 1e-6 || palm_contact;
    if triggered || st.t >= p.t_max {
        let key = key_of(p, env, st.episode);
        let ok = grasp_success(p, st, objs, draw_unit(key, DRAW_GRASP));
        info.done = 1;
        info.truncated = (!triggered) as u32;
        info.success = ok as u32;
        info.reward = if ok { 1.0 } else { 0.0 };
        st.flags |= FLAG_DONE;
        st.ep_count += 1;
        st.succ_count += ok as u32;
        st.len_sum += st.t;
    }
    st.flags = (st.flags & FLAG_DONE) | flags;
    info
}

// The camera (the CPU reference of shaders/render.wgsl) lives in `super::camera`;
// its items are re-exported here, beside the rest of the model.
pub use super::camera::*;

// ---------------------------------------------------------------- policies

#[inline]
fn wrap_half_pi(a: f32) -> f32 {
    // wrap into [-pi/2, pi/2): the parallel jaw is symmetric under a half turn
    a - PI * ((a + 0.5 * PI) / PI).floor()
}

/// The expert's grasp plan: target object centre and jaw yaw, or none.
pub fn expert_plan(p: &SimParams, st: &EnvState, objs: &[Object]) -> (f32, f32, f32) {
    let fo = finger_offset(p);
    let mut best_cost = 1e30f32;
    let mut best = (0.0f32, 0.0f32, st.phi);
    for o in objs {
        // narrow orientation of the closing axis
        let mut base = st.phi;
        if o.kind == KIND_BOX {
            base = if o.sa <= o.sb {
                o.yaw
            } else {
                o.yaw + 0.5 * PI
            };
        } else if o.kind == KIND_CAPSULE {
            base = o.yaw + 0.5 * PI;
        }
        for m in 0..2 {
            let cand = base + 0.5 * PI * m as f32;
            let mut target = st.phi + wrap_half_pi(cand - st.phi);
            if target > PI {
                target -= PI;
            }
            if target < -PI {
                target += PI;
            }
            let (ea, _) = half_extents(o, target);
            let ux = target.cos();
            let uy = target.sin();
            let mut clear = 2.0 * ea >= p.min_width && ea <= 0.5 * p.opening - 0.006;
            let r = p.finger_r + 0.004;
            for other in objs {
                let s = obj_support(other, o.x + fo * ux, o.y + fo * uy, r).max(obj_support(
                    other,
                    o.x - fo * ux,
                    o.y - fo * uy,
                    r,
                ));
                if s > 0.0 {
                    clear = false;
                }
            }
            let ddx = o.x - st.x;
            let ddy = o.y - st.y;
            let dist = (ddx * ddx + ddy * ddy).sqrt();
            let mut cost = (target - st.phi).abs() / p.rot_scale + dist / p.move_scale;
            if !clear {
                cost += 1000.0;
            }
            if cost < best_cost {
                best_cost = cost;
                best = (o.x, o.y, target);
            }
        }
    }
    best
}

/// The behaviour policies (privileged state, not the image). `kind` is POLICY_*.
pub fn policy_action(p: &SimParams, env: u32, st: &EnvState, objs: &[Object]) -> [f32; 4] {
    let key = key_of(p, env, st.episode);
    let idx = DRAW_POLICY + 16 * (st.t + 1);
    let kind = st.policy;
    if kind == POLICY_UNIFORM {
        return [
            draw_range(key, idx, -1.0, 1.0),
            draw_range(key, idx + 1, -1.0, 1.0),
            draw_range(key, idx + 2, -1.0, 1.0),
            draw_range(key, idx + 3, -1.0, 1.0),
        ];
    }
    if kind == POLICY_HEURISTIC {
        // Aims at one of the placed objects (never a parked one).
        let n = st.objects.max(1);
        let j = ((draw_unit(key, DRAW_POLICY) * n as f32) as u32).min(n - 1) as usize;
        let o = &objs[j];
        let nx = draw_normal(key, idx) * p.heur_noise;
        let ny = draw_normal(key, idx + 2) * p.heur_noise;
        let (fx, fy) = from_world(
            p,
            st.phi,
            (o.x + nx - st.x) / p.move_scale,
            (o.y + ny - st.y) / p.move_scale,
        );
        let ax = clampf(fx, -1.0, 1.0);
        let ay = clampf(fy, -1.0, 1.0);
        let az = if draw_unit(key, idx + 4) < p.p_down {
            -1.0
        } else {
            draw_range(key, idx + 5, -1.0, 1.0)
        };
        let ap = draw_range(key, idx + 6, -1.0, 1.0);
        return [ax, ay, az, ap];
    }
    // expert
    let (tx, ty, tphi) = expert_plan(p, st, objs);
    let (mut ax, mut ay) = from_world(
        p,
        st.phi,
        (tx - st.x) / p.move_scale,
        (ty - st.y) / p.move_scale,
    );
    let mut ap = (tphi - st.phi) / p.rot_scale;
    if p.expert_noise > 0.0 {
        ax += draw_normal(key, idx) * p.expert_noise;
        ay += draw_normal(key, idx + 2) * p.expert_noise;
        ap += draw_normal(key, idx + 4) * p.expert_noise;
    }
    ax = clampf(ax, -1.0, 1.0);
    ay = clampf(ay, -1.0, 1.0);
    ap = clampf(ap, -1.0, 1.0);
    let (wx, wy) = to_world(p, st.phi, ax, ay);
    let nx = st.x + wx * p.move_scale;
    let ny = st.y + wy * p.move_scale;
    let nphi = st.phi + ap * p.rot_scale;
    let aligned = (nx - tx).abs() < 0.004 && (ny - ty).abs() < 0.004 && (nphi - tphi).abs() < 0.03;
    let mut top = 0.0f32;
    for o in objs {
        top = top.max(o.top);
    }
    let safe = (top + 0.015).max(p.grasp_z + 0.01);
    let goal = if aligned {
        0.0
    } else {
        (st.z - p.move_scale).max(safe)
    };
    let az = clampf((goal - st.z) / p.move_scale, -1.0, 1.0);
    [ax, ay, az, ap]
}
