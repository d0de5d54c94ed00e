// Wrist-camera ray caster (owner: src/sim/gpu.rs). One invocation per pixel;
// gid.x = pixel (row-major), gid.y = env within the page at P.env_offset.
// Writes [page_envs, 4, H, W] f32: RGB in [0, 1] then depth = z-depth / depth_max.
// Transliterates render_pixel of src/sim/camera.rs. Prepended with common.wgsl.

@group(0) @binding(3) var<storage, read_write> out: array<f32>;

// FLOOR_RGB, TABLE_RGB, WALL_RGB, FINGER_RGB, TIP_RGB, TIP_BAND, TIP_GLOW: generated from
// src/sim/camera.rs (see shared_constants_wgsl).

struct Hit {
    t: f32,
    n: vec3<f32>,
    c: vec3<f32>,
}

fn dot3(a: vec3<f32>, b: vec3<f32>) -> f32 {
    return a.x * b.x + a.y * b.y + a.z * b.z;
}

fn hit_vcylinder(cx: f32, cy: f32, r: f32, z0: f32, z1: f32, col: vec3<f32>,
                 ro: vec3<f32>, rd: vec3<f32>, best: ptr<function, Hit>) {
    if (rd.z < 0.0) {
        let t = (z1 - ro.z) / rd.z;
        let px = ro.x + t * rd.x - cx;
        let py = ro.y + t * rd.y - cy;
        if (t > 0.0 && t < (*best).t && px * px + py * py <= r * r) {
            (*best).t = t;
            (*best).n = vec3<f32>(0.0, 0.0, 1.0);
            (*best).c = col;
        }
    }
    let ox = ro.x - cx;
    let oy = ro.y - cy;
    let a = rd.x * rd.x + rd.y * rd.y;
    let b = ox * rd.x + oy * rd.y;
    let c = ox * ox + oy * oy - r * r;
    let h = b * b - a * c;
    if (h >= 0.0 && a > 1e-12) {
        let t = (-b - sqrt(h)) / a;
        let z = ro.z + t * rd.z;
        if (t > 0.0 && t < (*best).t && z >= z0 && z <= z1) {
            (*best).t = t;
            (*best).n = vec3<f32>((ox + t * rd.x) / r, (oy + t * rd.y) / r, 0.0);
            (*best).c = col;
        }
    }
}

fn hit_object(o: Object, ro: vec3<f32>, rd: vec3<f32>, best: ptr<function, Hit>) {
    let col = vec3<f32>(o.r, o.g, o.b);
    if (o.kind == KIND_BOX) {
        let c = cos(o.yaw);
        let s = sin(o.yaw);
        let ox = ro.x - o.x;
        let oy = ro.y - o.y;
        let lo = array<f32, 3>(c * ox + s * oy, -s * ox + c * oy, ro.z - o.sc);
        let ld = array<f32, 3>(c * rd.x + s * rd.y, -s * rd.x + c * rd.y, rd.z);
        let h = array<f32, 3>(o.sa, o.sb, o.sc);
        var tn = -1e30;
        var tf = 1e30;
        var axis = 0u;
        for (var k = 0u; k < 3u; k = k + 1u) {
            let inv = 1.0 / ld[k];
            let t1 = (-h[k] - lo[k]) * inv;
            let t2 = (h[k] - lo[k]) * inv;
            let tmin = min(t1, t2);
            let tmax = max(t1, t2);
            if (tmin > tn) {
                tn = tmin;
                axis = k;
            }
            tf = min(tf, tmax);
        }
        if (tn <= tf && tn > 0.0 && tn < (*best).t) {
            let sg = select(1.0, -1.0, ld[axis] > 0.0);
            var ln = array<f32, 3>(0.0, 0.0, 0.0);
            ln[axis] = sg;
            (*best).t = tn;
            (*best).n = vec3<f32>(c * ln[0] - s * ln[1], s * ln[0] + c * ln[1], ln[2]);
            (*best).c = col;
        }
    } else if (o.kind == KIND_CYLINDER) {
        hit_vcylinder(o.x, o.y, o.sa, 0.0, o.top, col, ro, rd, best);
    } else if (o.kind == KIND_SPHERE) {
        let oc = vec3<f32>(ro.x - o.x, ro.y - o.y, ro.z - o.sa);
        let b = dot3(oc, rd);
        let cc = dot3(oc, oc) - o.sa * o.sa;
        let h = b * b - cc;
        if (h >= 0.0) {
            let t = -b - sqrt(h);
            if (t > 0.0 && t < (*best).t) {
                (*best).t = t;
                (*best).n = vec3<f32>((oc.x + t * rd.x) / o.sa, (oc.y + t * rd.y) / o.sa,
                                      (oc.z + t * rd.z) / o.sa);
                (*best).c = col;
            }
        }
    } else {
        let cx = cos(o.yaw) * o.sb;
        let cy = sin(o.yaw) * o.sb;
        let pa = vec3<f32>(o.x - cx, o.y - cy, o.sa);
        let pb = vec3<f32>(o.x + cx, o.y + cy, o.sa);
        let ba = vec3<f32>(pb.x - pa.x, pb.y - pa.y, 0.0);
        let oa = vec3<f32>(ro.x - pa.x, ro.y - pa.y, ro.z - pa.z);
        let baba = dot3(ba, ba);
        let bard = dot3(ba, rd);
        let baoa = dot3(ba, oa);
        let rdoa = dot3(rd, oa);
        let oaoa = dot3(oa, oa);
        let a = baba - bard * bard;
        let b = baba * rdoa - baoa * bard;
        let c = baba * oaoa - baoa * baoa - o.sa * o.sa * baba;
        let h = b * b - a * c;
        var t = -1.0;
        if (h >= 0.0) {
            t = (-b - sqrt(h)) / a;
            let y = baoa + t * bard;
            if (!(y > 0.0 && y < baba)) {
                var oc = oa;
                if (y > 0.0) {
                    oc = vec3<f32>(ro.x - pb.x, ro.y - pb.y, ro.z - pb.z);
                }
                let b2 = dot3(rd, oc);
                let c2 = dot3(oc, oc) - o.sa * o.sa;
                let h2 = b2 * b2 - c2;
                t = select(-1.0, -b2 - sqrt(h2), h2 > 0.0);
            }
        }
        if (t > 0.0 && t < (*best).t) {
            let px = ro.x + t * rd.x;
            let py = ro.y + t * rd.y;
            let pz = ro.z + t * rd.z;
            let s = clamp(((px - pa.x) * ba.x + (py - pa.y) * ba.y) / baba, 0.0, 1.0);
            (*best).t = t;
            (*best).n = vec3<f32>((px - pa.x - s * ba.x) / o.sa, (py - pa.y - s * ba.y) / o.sa,
                                  (pz - pa.z) / o.sa);
            (*best).c = col;
        }
    }
}

fn pixel_ray(phi: f32, col: u32, row: u32) -> vec3<f32> {
    let res = f32(P.resolution);
    let px = ((f32(col) + 0.5) / res) * 2.0 - 1.0;
    let py = ((f32(row) + 0.5) / res) * 2.0 - 1.0;
    let ux = cos(phi);
    let uy = sin(phi);
    let dx = P.tan_half_fov * (px * ux + py * uy);
    let dy = P.tan_half_fov * (px * uy - py * ux);
    let inv = 1.0 / sqrt(dx * dx + dy * dy + 1.0);
    return vec3<f32>(dx * inv, dy * inv, -inv);
}

fn render_pixel(env: u32, st: EnvState, col: u32, row: u32) -> vec4<f32> {
    let rd = pixel_ray(st.phi, col, row);
    let ro = vec3<f32>(st.x, st.y, st.z + P.cam_h);
    var best = Hit(1e30, vec3<f32>(0.0, 0.0, 1.0), TABLE_RGB);
    if (rd.z < 0.0) {
        let t = -ro.z / rd.z;
        let fx = ro.x + t * rd.x;
        let fy = ro.y + t * rd.y;
        best.t = t;
        best.c = select(TABLE_RGB, FLOOR_RGB, abs(fx) <= P.bin_half && abs(fy) <= P.bin_half);
    }
    let rda = array<f32, 3>(rd.x, rd.y, rd.z);
    let roa = array<f32, 3>(ro.x, ro.y, ro.z);
    for (var k = 0u; k < 4u; k = k + 1u) {
        let axis = k / 2u;
        let sgn = select(-1.0, 1.0, k % 2u == 0u);
        let d = rda[axis];
        if (abs(d) > 1e-9) {
            let t = (sgn * P.bin_half - roa[axis]) / d;
            let other = roa[1u - axis] + t * rda[1u - axis];
            let z = ro.z + t * rd.z;
            if (t > 0.0 && t < best.t && abs(other) <= P.bin_half && z >= 0.0 && z <= P.wall_h) {
                var n = array<f32, 3>(0.0, 0.0, 0.0);
                n[axis] = select(1.0, -1.0, d > 0.0);
                best.t = t;
                best.n = vec3<f32>(n[0], n[1], n[2]);
                best.c = WALL_RGB;
            }
        }
    }
    for (var j = 0u; j < P.n_objects; j = j + 1u) {
        hit_object(objs[env * MAX_OBJECTS + j], ro, rd, &best);
    }
    let fo = finger_offset(P);
    let ux = cos(st.phi);
    let uy = sin(st.phi);
    var tip = false;
    for (var k = 0u; k < 2u; k = k + 1u) {
        let sg = select(-1.0, 1.0, k == 0u);
        let before = best.t;
        hit_vcylinder(st.x + sg * fo * ux, st.y + sg * fo * uy, P.finger_r, st.z,
                      st.z + P.finger_len, FINGER_RGB, ro, rd, &best);
        if (best.t < before && ro.z + best.t * rd.z < st.z + TIP_BAND) {
            best.c = TIP_RGB;
            tip = true;
        } else if (best.t < before) {
            tip = false;
        }
    }
    let l = LIGHT_DIR;
    var shade = 0.35 + 0.65 * max(dot3(best.n, l), 0.0);
    if (tip) {
        shade = max(shade, TIP_GLOW);
    }
    let depth = clamp(best.t * (-rd.z) / P.depth_max, 0.0, 1.0);
    return vec4<f32>(best.c.x * shade, best.c.y * shade, best.c.z * shade, depth);
}

@compute @workgroup_size(64)
fn render(@builtin(global_invocation_id) gid: vec3<u32>) {
    let res = P.resolution;
    let hw = res * res;
    let pix = gid.x;
    let local = gid.y;
    if (pix >= hw || local >= P.chunk_envs) {
        return;
    }
    let env = P.env_offset + local;
    let st = states[env];
    // mode 1: only envs that finished in this step; mode 0: all but idle ones (whose
    // buffer already holds their terminal frame)
    if ((st.flags & FLAG_IDLE) != 0u || (P.mode == 1u && (st.flags & FLAG_DONE) == 0u)) {
        return;
    }
    let row = pix / res;
    let col = pix % res;
    let v = render_pixel(env, st, col, row);
    let base = local * 4u * hw + pix;
    out[base] = v.x;
    out[base + hw] = v.y;
    out[base + 2u * hw] = v.z;
    out[base + 3u * hw] = v.w;
}
