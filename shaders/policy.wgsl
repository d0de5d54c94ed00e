// Behaviour policies from the privileged state (owner: src/sim/gpu.rs).
// One invocation per env; writes actions [N, 4]. Transliterates policy_action and
// expert_plan of src/sim/model.rs. Prepended with common.wgsl.

@group(0) @binding(3) var<storage, read_write> act: array<f32>;  // [N, 4]

fn wrap_half_pi(a: f32) -> f32 {
    return a - PI * floor((a + 0.5 * PI) / PI);
}

// Returns (target x, target y, target yaw).
fn expert_plan(env: u32, st: EnvState) -> vec3<f32> {
    let fo = finger_offset(P);
    var best_cost = 1e30;
    var best = vec3<f32>(0.0, 0.0, st.phi);
    for (var j = 0u; j < P.n_objects; j = j + 1u) {
        let o = objs[env * MAX_OBJECTS + j];
        var base = st.phi;
        if (o.kind == KIND_BOX) {
            base = select(o.yaw + 0.5 * PI, o.yaw, o.sa <= o.sb);
        } else if (o.kind == KIND_CAPSULE) {
            base = o.yaw + 0.5 * PI;
        }
        for (var m = 0u; m < 2u; m = m + 1u) {
            let cand = base + 0.5 * PI * f32(m);
            var goal_phi = st.phi + wrap_half_pi(cand - st.phi);
            if (goal_phi > PI) {
                goal_phi = goal_phi - PI;
            }
            if (goal_phi < -PI) {
                goal_phi = goal_phi + PI;
            }
            let e = half_extents(o, goal_phi);
            let ux = cos(goal_phi);
            let uy = sin(goal_phi);
            var clear = 2.0 * e.x >= P.min_width && e.x <= 0.5 * P.opening - 0.006;
            let r = P.finger_r + 0.004;
            for (var q = 0u; q < P.n_objects; q = q + 1u) {
                let other = objs[env * MAX_OBJECTS + q];
                let s = max(obj_support(other, o.x + fo * ux, o.y + fo * uy, r),
                            obj_support(other, o.x - fo * ux, o.y - fo * uy, r));
                if (s > 0.0) {
                    clear = false;
                }
            }
            let ddx = o.x - st.x;
            let ddy = o.y - st.y;
            let dist = sqrt(ddx * ddx + ddy * ddy);
            var cost = abs(goal_phi - st.phi) / P.rot_scale + dist / P.move_scale;
            if (!clear) {
                cost = cost + 1000.0;
            }
            if (cost < best_cost) {
                best_cost = cost;
                best = vec3<f32>(o.x, o.y, goal_phi);
            }
        }
    }
    return best;
}

fn policy_action(env: u32, st: EnvState) -> vec4<f32> {
    let key = key_of(P, env, st.episode);
    let idx = DRAW_POLICY + 16u * (st.t + 1u);
    let kind = st.policy;
    if (kind == POLICY_UNIFORM) {
        return vec4<f32>(draw_range(key, idx, -1.0, 1.0), draw_range(key, idx + 1u, -1.0, 1.0),
                         draw_range(key, idx + 2u, -1.0, 1.0), draw_range(key, idx + 3u, -1.0, 1.0));
    }
    if (kind == POLICY_HEURISTIC) {
        let n = max(st.objects, 1u);
        let j = min(u32(draw_unit(key, DRAW_POLICY) * f32(n)), n - 1u);
        let o = objs[env * MAX_OBJECTS + j];
        let nx = draw_normal(key, idx) * P.heur_noise;
        let ny = draw_normal(key, idx + 2u) * P.heur_noise;
        let f = from_world(st.phi, (o.x + nx - st.x) / P.move_scale,
                           (o.y + ny - st.y) / P.move_scale);
        let ax = clamp(f.x, -1.0, 1.0);
        let ay = clamp(f.y, -1.0, 1.0);
        var az = -1.0;
        if (draw_unit(key, idx + 4u) >= P.p_down) {
            az = draw_range(key, idx + 5u, -1.0, 1.0);
        }
        let ap = draw_range(key, idx + 6u, -1.0, 1.0);
        return vec4<f32>(ax, ay, az, ap);
    }
    let plan = expert_plan(env, st);
    let f = from_world(st.phi, (plan.x - st.x) / P.move_scale, (plan.y - st.y) / P.move_scale);
    var ax = f.x;
    var ay = f.y;
    var ap = (plan.z - st.phi) / P.rot_scale;
    if (P.expert_noise > 0.0) {
        ax = ax + draw_normal(key, idx) * P.expert_noise;
        ay = ay + draw_normal(key, idx + 2u) * P.expert_noise;
        ap = ap + draw_normal(key, idx + 4u) * P.expert_noise;
    }
    ax = clamp(ax, -1.0, 1.0);
    ay = clamp(ay, -1.0, 1.0);
    ap = clamp(ap, -1.0, 1.0);
    let w = to_world(st.phi, ax, ay);
    let nx = st.x + w.x * P.move_scale;
    let ny = st.y + w.y * P.move_scale;
    let nphi = st.phi + ap * P.rot_scale;
    let aligned = abs(nx - plan.x) < 0.004 && abs(ny - plan.y) < 0.004 && abs(nphi - plan.z) < 0.03;
    var top = 0.0;
    for (var j = 0u; j < P.n_objects; j = j + 1u) {
        top = max(top, objs[env * MAX_OBJECTS + j].top);
    }
    let safe = max(top + 0.015, P.grasp_z + 0.01);
    var goal = max(st.z - P.move_scale, safe);
    if (aligned) {
        goal = 0.0;
    }
    let az = clamp((goal - st.z) / P.move_scale, -1.0, 1.0);
    return vec4<f32>(ax, ay, az, ap);
}

@compute @workgroup_size(64)
fn act_main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let env = gid.x;
    if (env >= P.num_envs) {
        return;
    }
    let a = policy_action(env, states[env]);
    act[env * 4u + 0u] = a.x;
    act[env * 4u + 1u] = a.y;
    act[env * 4u + 2u] = a.z;
    act[env * 4u + 3u] = a.w;
}
