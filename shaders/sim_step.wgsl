// Reset and step of the batched grasp simulator (owner: src/sim/gpu.rs).
// One invocation per env. Transliterates reset_env, grasp_success and step_env of
// src/sim/model.rs. Prepended with common.wgsl.

@group(0) @binding(3) var<storage, read> templates: array<Template>;
@group(0) @binding(4) var<storage, read> actions: array<f32>;       // [N, 4]
@group(0) @binding(5) var<storage, read_write> info: array<StepInfo>;
// 0: keep, 1: next episode, 2: episode 0 with counters cleared. Cleared when consumed.
@group(0) @binding(6) var<storage, read_write> reset_mask: array<u32>;

// ---------------------------------------------------------------- placement (model.rs)

fn place_draw(j: u32, k: u32, c: u32) -> u32 {
    if (k < 8u) {
        return j * 32u + 8u + 2u * k + c;
    }
    return 256u + 64u * j + 2u * (k - 8u) + c;
}

fn place_grid_draw(j: u32) -> u32 {
    return 256u + 64u * j + 62u;
}

fn park(o_in: Object) -> Object {
    var o = o_in;
    o.kind = KIND_SPHERE;
    o.x = PARK_XY;
    o.y = PARK_XY;
    o.sa = 0.0;
    o.sb = 0.0;
    o.sc = 0.0;
    o.top = 0.0;
    o.bound = 0.0;
    return o;
}

fn core_edges(o: Object) -> u32 {
    if (o.kind == KIND_BOX) {
        return 4u;
    }
    return 1u;
}

fn core_edge(o: Object, i: u32) -> vec4<f32> {
    let c = cos(o.yaw);
    let s = sin(o.yaw);
    if (o.kind == KIND_BOX) {
        var sx = array<f32, 4>(1.0, -1.0, -1.0, 1.0);
        var sy = array<f32, 4>(1.0, 1.0, -1.0, -1.0);
        let i1 = (i + 1u) % 4u;
        let lx0 = sx[i] * o.sa;
        let ly0 = sy[i] * o.sb;
        let lx1 = sx[i1] * o.sa;
        let ly1 = sy[i1] * o.sb;
        return vec4<f32>(o.x + c * lx0 - s * ly0, o.y + s * lx0 + c * ly0,
                         o.x + c * lx1 - s * ly1, o.y + s * lx1 + c * ly1);
    }
    if (o.kind == KIND_CAPSULE) {
        return vec4<f32>(o.x - o.sb * c, o.y - o.sb * s, o.x + o.sb * c, o.y + o.sb * s);
    }
    return vec4<f32>(o.x, o.y, o.x, o.y);
}

fn core_radius(o: Object) -> f32 {
    if (o.kind == KIND_BOX) {
        return 0.0;
    }
    return o.sa;
}

fn point_box_dist2(o: Object, px: f32, py: f32) -> f32 {
    let c = cos(o.yaw);
    let s = sin(o.yaw);
    let dx = px - o.x;
    let dy = py - o.y;
    let lx = c * dx + s * dy;
    let ly = -s * dx + c * dy;
    let qx = max(abs(lx) - o.sa, 0.0);
    let qy = max(abs(ly) - o.sb, 0.0);
    return qx * qx + qy * qy;
}

fn seg_seg_dist2(e: vec4<f32>, f: vec4<f32>) -> f32 {
    let d1x = e.z - e.x;
    let d1y = e.w - e.y;
    let d2x = f.z - f.x;
    let d2y = f.w - f.y;
    let rx = e.x - f.x;
    let ry = e.y - f.y;
    let a = d1x * d1x + d1y * d1y;
    let ee = d2x * d2x + d2y * d2y;
    let ff = d2x * rx + d2y * ry;
    let eps = 1e-12;
    var s = 0.0;
    var t = 0.0;
    if (a <= eps && ee <= eps) {
        // both points
    } else if (a <= eps) {
        t = clamp(ff / ee, 0.0, 1.0);
    } else {
        let c = d1x * rx + d1y * ry;
        if (ee <= eps) {
            s = clamp(-c / a, 0.0, 1.0);
        } else {
            let b = d1x * d2x + d1y * d2y;
            let denom = a * ee - b * b;
            if (denom > eps) {
                s = clamp((b * ff - c * ee) / denom, 0.0, 1.0);
            }
            t = (b * s + ff) / ee;
            if (t < 0.0) {
                t = 0.0;
                s = clamp(-c / a, 0.0, 1.0);
            } else if (t > 1.0) {
                t = 1.0;
                s = clamp((b - c) / a, 0.0, 1.0);
            }
        }
    }
    let dx = e.x + d1x * s - (f.x + d2x * t);
    let dy = e.y + d1y * s - (f.y + d2y * t);
    return dx * dx + dy * dy;
}

fn core_dist2(a: Object, b: Object) -> f32 {
    var d = 1e30;
    for (var i = 0u; i < core_edges(a); i = i + 1u) {
        let e = core_edge(a, i);
        for (var k = 0u; k < core_edges(b); k = k + 1u) {
            d = min(d, seg_seg_dist2(e, core_edge(b, k)));
        }
    }
    if (a.kind == KIND_BOX) {
        let v = core_edge(b, 0u);
        d = min(d, point_box_dist2(a, v.x, v.y));
    }
    if (b.kind == KIND_BOX) {
        let v = core_edge(a, 0u);
        d = min(d, point_box_dist2(b, v.x, v.y));
    }
    return d;
}

// Whether o keeps PLACE_GAP from the footprints of the env's objects 0..j.
fn place_clear(env: u32, o: Object, j: u32) -> bool {
    for (var q = 0u; q < j; q = q + 1u) {
        let other = objs[env * MAX_OBJECTS + q];
        let rr = core_radius(o) + core_radius(other) + PLACE_GAP;
        if (core_dist2(o, other) < rr * rr) {
            return false;
        }
    }
    return true;
}

fn reset_env(env: u32, episode: u32) {
    let key = key_of(P, env, episode);
    var st = states[env];
    st.x = 0.0;
    st.y = 0.0;
    st.z = P.start_z;
    st.phi = 0.0;
    st.t = 0u;
    st.episode = episode;
    st.flags = 0u;
    st.policy = P.policy;
    if (P.policy == POLICY_MIXED) {
        if (draw_unit(key, DRAW_POLICY + 14u) < P.expert_frac) {
            st.policy = POLICY_EXPERT;
        } else {
            st.policy = POLICY_HEURISTIC;
        }
    }
    var n_placed = 0u;
    for (var j = 0u; j < P.n_objects; j = j + 1u) {
        let base = j * 32u;
        let ti = min(u32(draw_unit(key, base) * f32(P.tmpl_count)), P.tmpl_count - 1u);
        let tp = templates[P.tmpl_offset + ti];
        var o: Object;
        o.kind = tp.kind;
        o.sa = draw_range(key, base + 1u, tp.min_a, tp.max_a);
        o.sb = draw_range(key, base + 2u, tp.min_b, tp.max_b);
        o.sc = draw_range(key, base + 3u, tp.min_c, tp.max_c);
        o.yaw = draw_range(key, base + 4u, -PI, PI);
        o.r = clamp(tp.r + draw_range(key, base + 5u, -0.08, 0.08), 0.0, 1.0);
        o.g = clamp(tp.g + draw_range(key, base + 6u, -0.08, 0.08), 0.0, 1.0);
        o.b = clamp(tp.b + draw_range(key, base + 7u, -0.08, 0.08), 0.0, 1.0);
        if (o.kind == KIND_BOX) {
            o.top = 2.0 * o.sc;
            o.bound = sqrt(o.sa * o.sa + o.sb * o.sb);
        } else if (o.kind == KIND_CYLINDER) {
            o.top = 2.0 * o.sb;
            o.bound = o.sa;
        } else if (o.kind == KIND_SPHERE) {
            o.top = 2.0 * o.sa;
            o.bound = o.sa;
        } else {
            o.top = 2.0 * o.sa;
            o.bound = o.sa + o.sb;
        }
        // Once one object finds no free position, it and every later one are parked.
        var placed = false;
        let alive = n_placed == j;
        for (var k = 0u; k < select(0u, PLACE_TRIES, alive); k = k + 1u) {
            o.x = draw_range(key, place_draw(j, k, 0u), -P.spawn_half, P.spawn_half);
            o.y = draw_range(key, place_draw(j, k, 1u), -P.spawn_half, P.spawn_half);
            if (place_clear(env, o, j)) {
                placed = true;
                break;
            }
        }
        if (!placed && alive) {
            let cells = PLACE_GRID * PLACE_GRID;
            let first = min(u32(draw_unit(key, place_grid_draw(j)) * f32(cells)), cells - 1u);
            let step = 2.0 * P.spawn_half / f32(PLACE_GRID);
            for (var c = 0u; c < cells; c = c + 1u) {
                let cell = (first + c) % cells;
                o.x = -P.spawn_half + (f32(cell % PLACE_GRID) + 0.5) * step;
                o.y = -P.spawn_half + (f32(cell / PLACE_GRID) + 0.5) * step;
                if (place_clear(env, o, j)) {
                    placed = true;
                    break;
                }
            }
        }
        if (placed) {
            n_placed = n_placed + 1u;
        } else {
            o = park(o);
        }
        objs[env * MAX_OBJECTS + j] = o;
    }
    st.objects = n_placed;
    states[env] = st;
}

fn grasp_success(env: u32, st: EnvState, slip_u: f32) -> bool {
    let ux = cos(st.phi);
    let uy = sin(st.phi);
    let fo = finger_offset(P);
    let sf = max(support(env, st.x + fo * ux, st.y + fo * uy, P.finger_r),
                 support(env, st.x - fo * ux, st.y - fo * uy, P.finger_r));
    if (sf > 1e-4 && sf >= st.z - 1e-4) {
        return false;
    }
    var held = false;
    for (var j = 0u; j < P.n_objects; j = j + 1u) {
        let o = objs[env * MAX_OBJECTS + j];
        let rx = o.x - st.x;
        let ry = o.y - st.y;
        let a = rx * ux + ry * uy;
        let b = -rx * uy + ry * ux;
        let e = half_extents(o, st.phi);
        let fits = abs(a) + e.x <= 0.5 * P.opening;
        let wide = 2.0 * e.x >= P.min_width;
        let centred = abs(b) <= P.center_tol * e.y;
        let deep = st.z <= o.top * (1.0 - P.depth_frac);
        if (fits && wide && centred && deep) {
            held = true;
        }
    }
    return held && slip_u >= P.slip_prob;
}

@compute @workgroup_size(64)
fn reset(@builtin(global_invocation_id) gid: vec3<u32>) {
    let env = gid.x;
    if (env >= P.num_envs) {
        return;
    }
    let m = reset_mask[env];
    let st = states[env];
    if (m == 2u) {
        var fresh: EnvState;
        states[env] = fresh;
        reset_env(env, 0u);
    } else if (m == 1u || (P.auto_reset != 0u && (st.flags & FLAG_DONE) != 0u)) {
        reset_env(env, st.episode + 1u);
    }
    reset_mask[env] = 0u;
}

@compute @workgroup_size(64)
fn step(@builtin(global_invocation_id) gid: vec3<u32>) {
    let env = gid.x;
    if (env >= P.num_envs) {
        return;
    }
    var st = states[env];
    var inf: StepInfo;
    inf.episode = st.episode;
    inf.length = st.t;
    if ((st.flags & FLAG_DONE) != 0u) {
        states[env].flags = st.flags | FLAG_IDLE;
        info[env] = inf;
        return;
    }
    var flags = 0u;
    var a = array<f32, 4>(0.0, 0.0, 0.0, 0.0);
    for (var k = 0u; k < 4u; k = k + 1u) {
        let v = actions[env * 4u + k];
        if (!is_finite_f32(v)) {
            flags = flags | FLAG_NONFINITE;
        } else if (abs(v) > 1.0) {
            flags = flags | FLAG_CLAMPED;
            a[k] = clamp(v, -1.0, 1.0);
        } else {
            a[k] = v;
        }
    }
    let lim = P.bin_half - finger_offset(P) - P.finger_r;
    let x0 = st.x;
    let y0 = st.y;
    let phi0 = st.phi;
    let w = to_world(phi0, a[0], a[1]);
    let tx = clamp(x0 + w.x * P.move_scale, -lim, lim);
    let ty = clamp(y0 + w.y * P.move_scale, -lim, lim);
    let tphi = clamp(phi0 + a[3] * P.rot_scale, -PI, PI);
    for (var k = 1u; k <= MOVE_SUBSTEPS; k = k + 1u) {
        let f = f32(k) / f32(MOVE_SUBSTEPS);
        let cx = x0 + f * (tx - x0);
        let cy = y0 + f * (ty - y0);
        let cphi = phi0 + f * (tphi - phi0);
        if (min_tip_z(env, cx, cy, cphi) > st.z + 1e-5) {
            flags = flags | FLAG_BLOCKED;
            break;
        }
        st.x = cx;
        st.y = cy;
        st.phi = cphi;
    }
    let floors = tip_floors(env, st.x, st.y, st.phi);
    st.z = max(min(st.z + a[2] * P.move_scale, P.start_z), floors.x);
    st.t = st.t + 1u;
    inf.length = st.t;
    inf.flags = flags;
    // A palm resting on an object trips the contact switch (sim.close_on_palm).
    let palm_contact = P.close_on_palm != 0u && st.z <= floors.y + 1e-6;
    let triggered = st.z <= P.grasp_z + 1e-6 || palm_contact;
    if (triggered || st.t >= P.t_max) {
        let key = key_of(P, env, st.episode);
        let ok = grasp_success(env, st, draw_unit(key, DRAW_GRASP));
        inf.done = 1u;
        inf.truncated = select(1u, 0u, triggered);
        inf.success = select(0u, 1u, ok);
        inf.reward = select(0.0, 1.0, ok);
        st.flags = st.flags | FLAG_DONE;
        st.ep_count = st.ep_count + 1u;
        st.succ_count = st.succ_count + select(0u, 1u, ok);
        st.len_sum = st.len_sum + st.t;
    }
    st.flags = (st.flags & FLAG_DONE) | flags;
    states[env] = st;
    info[env] = inf;
}
