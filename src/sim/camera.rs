//! The wrist camera's CPU reference: `shaders/render.wgsl` transliterates these functions
//! (same f32 operations in the same order). A pinhole camera above the fingertips looking
//! straight down, turning with the gripper; one ray per pixel centre against the floor, the
//! walls, the objects and the fingers (docs/sim-model.md, Camera).

use super::model::{clampf, finger_offset};
use super::types::*;

#[derive(Clone, Copy)]
struct Hit {
    t: f32,
    n: [f32; 3],
    c: [f32; 3],
}

#[inline]
fn dot3(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn hit_object(o: &Object, ro: [f32; 3], rd: [f32; 3], best: &mut Hit) {
    let col = [o.r, o.g, o.b];
    if o.kind == KIND_BOX {
        let c = o.yaw.cos();
        let s = o.yaw.sin();
        let ox = ro[0] - o.x;
        let oy = ro[1] - o.y;
        let lo = [c * ox + s * oy, -s * ox + c * oy, ro[2] - o.sc];
        let ld = [c * rd[0] + s * rd[1], -s * rd[0] + c * rd[1], rd[2]];
        let h = [o.sa, o.sb, o.sc];
        let mut tn = -1e30f32;
        let mut tf = 1e30f32;
        let mut axis = 0usize;
        for k in 0..3 {
            let inv = 1.0 / ld[k];
            let t1 = (-h[k] - lo[k]) * inv;
            let t2 = (h[k] - lo[k]) * inv;
            let tmin = t1.min(t2);
            let tmax = t1.max(t2);
            if tmin > tn {
                tn = tmin;
                axis = k;
            }
            tf = tf.min(tmax);
        }
        if tn <= tf && tn > 0.0 && tn < best.t {
            let sg = if ld[axis] > 0.0 { -1.0 } else { 1.0 };
            let mut ln = [0.0f32; 3];
            ln[axis] = sg;
            best.t = tn;
            best.n = [c * ln[0] - s * ln[1], s * ln[0] + c * ln[1], ln[2]];
            best.c = col;
        }
    } else if o.kind == KIND_CYLINDER {
        hit_vcylinder(o.x, o.y, o.sa, 0.0, o.top, col, ro, rd, best);
    } else if o.kind == KIND_SPHERE {
        let oc = [ro[0] - o.x, ro[1] - o.y, ro[2] - o.sa];
        let b = dot3(oc, rd);
        let cc = dot3(oc, oc) - o.sa * o.sa;
        let h = b * b - cc;
        if h >= 0.0 {
            let t = -b - h.sqrt();
            if t > 0.0 && t < best.t {
                best.t = t;
                best.n = [
                    (oc[0] + t * rd[0]) / o.sa,
                    (oc[1] + t * rd[1]) / o.sa,
                    (oc[2] + t * rd[2]) / o.sa,
                ];
                best.c = col;
            }
        }
    } else {
        // Capsule lying along its yaw (Inigo Quilez's ray-capsule intersection).
        let cx = o.yaw.cos() * o.sb;
        let cy = o.yaw.sin() * o.sb;
        let pa = [o.x - cx, o.y - cy, o.sa];
        let pb = [o.x + cx, o.y + cy, o.sa];
        let ba = [pb[0] - pa[0], pb[1] - pa[1], 0.0];
        let oa = [ro[0] - pa[0], ro[1] - pa[1], ro[2] - pa[2]];
        let baba = dot3(ba, ba);
        let bard = dot3(ba, rd);
        let baoa = dot3(ba, oa);
        let rdoa = dot3(rd, oa);
        let oaoa = dot3(oa, oa);
        let a = baba - bard * bard;
        let b = baba * rdoa - baoa * bard;
        let c = baba * oaoa - baoa * baoa - o.sa * o.sa * baba;
        let h = b * b - a * c;
        let mut t = -1.0f32;
        if h >= 0.0 {
            t = (-b - h.sqrt()) / a;
            let y = baoa + t * bard;
            if !(y > 0.0 && y < baba) {
                let oc = if y <= 0.0 {
                    oa
                } else {
                    [ro[0] - pb[0], ro[1] - pb[1], ro[2] - pb[2]]
                };
                let b2 = dot3(rd, oc);
                let c2 = dot3(oc, oc) - o.sa * o.sa;
                let h2 = b2 * b2 - c2;
                t = if h2 > 0.0 { -b2 - h2.sqrt() } else { -1.0 };
            }
        }
        if t > 0.0 && t < best.t {
            let px = ro[0] + t * rd[0];
            let py = ro[1] + t * rd[1];
            let pz = ro[2] + t * rd[2];
            let s = clampf(
                ((px - pa[0]) * ba[0] + (py - pa[1]) * ba[1]) / baba,
                0.0,
                1.0,
            );
            best.t = t;
            best.n = [
                (px - pa[0] - s * ba[0]) / o.sa,
                (py - pa[1] - s * ba[1]) / o.sa,
                (pz - pa[2]) / o.sa,
            ];
            best.c = col;
        }
    }
}

/// Vertical cylinder (axis z) from z0 to z1 with a top cap.
#[allow(clippy::too_many_arguments)]
fn hit_vcylinder(
    cx: f32,
    cy: f32,
    r: f32,
    z0: f32,
    z1: f32,
    col: [f32; 3],
    ro: [f32; 3],
    rd: [f32; 3],
    best: &mut Hit,
) {
    // top cap
    if rd[2] < 0.0 {
        let t = (z1 - ro[2]) / rd[2];
        let px = ro[0] + t * rd[0] - cx;
        let py = ro[1] + t * rd[1] - cy;
        if t > 0.0 && t < best.t && px * px + py * py <= r * r {
            best.t = t;
            best.n = [0.0, 0.0, 1.0];
            best.c = col;
        }
    }
    let ox = ro[0] - cx;
    let oy = ro[1] - cy;
    let a = rd[0] * rd[0] + rd[1] * rd[1];
    let b = ox * rd[0] + oy * rd[1];
    let c = ox * ox + oy * oy - r * r;
    let h = b * b - a * c;
    if h >= 0.0 && a > 1e-12 {
        let t = (-b - h.sqrt()) / a;
        let z = ro[2] + t * rd[2];
        if t > 0.0 && t < best.t && z >= z0 && z <= z1 {
            best.t = t;
            best.n = [(ox + t * rd[0]) / r, (oy + t * rd[1]) / r, 0.0];
            best.c = col;
        }
    }
}

/// Unit vector towards the light, normalize(0.3, -0.2, 0.94).
pub const LIGHT_DIR: [f32; 3] = [0.298_142_4, -0.198_761_6, 0.933_600_9];
pub const FLOOR_RGB: [f32; 3] = [0.55, 0.50, 0.42];
pub const TABLE_RGB: [f32; 3] = [0.22, 0.24, 0.28];
pub const WALL_RGB: [f32; 3] = [0.72, 0.70, 0.64];
pub const FINGER_RGB: [f32; 3] = [0.30, 0.30, 0.34];
pub const TIP_RGB: [f32; 3] = [0.95, 0.55, 0.10];
/// Height of the brightly coloured fingertip band.
pub const TIP_BAND: f32 = 0.012;
/// Least shading of the fingertip band.
pub const TIP_GLOW: f32 = 0.85;

/// Ray direction of pixel (col, row) for a camera with yaw phi (looking down).
pub fn pixel_ray(p: &SimParams, phi: f32, col: u32, row: u32) -> [f32; 3] {
    let res = p.resolution as f32;
    let px = ((col as f32 + 0.5) / res) * 2.0 - 1.0;
    let py = ((row as f32 + 0.5) / res) * 2.0 - 1.0;
    let ux = phi.cos();
    let uy = phi.sin();
    // image right = closing axis u; image down = -v, v = (-uy, ux)
    let dx = p.tan_half_fov * (px * ux + py * uy);
    let dy = p.tan_half_fov * (px * uy - py * ux);
    let inv = 1.0 / (dx * dx + dy * dy + 1.0).sqrt();
    [dx * inv, dy * inv, -inv]
}

/// Shade one pixel: (r, g, b, depth) with depth = z-depth / depth_max in [0, 1].
pub fn render_pixel(p: &SimParams, st: &EnvState, objs: &[Object], col: u32, row: u32) -> [f32; 4] {
    let rd = pixel_ray(p, st.phi, col, row);
    let ro = [st.x, st.y, st.z + p.cam_h];
    let mut best = Hit {
        t: 1e30,
        n: [0.0, 0.0, 1.0],
        c: TABLE_RGB,
    };
    // floor (z = 0): bin floor inside the walls, table outside
    if rd[2] < 0.0 {
        let t = -ro[2] / rd[2];
        let fx = ro[0] + t * rd[0];
        let fy = ro[1] + t * rd[1];
        best.t = t;
        best.c = if fx.abs() <= p.bin_half && fy.abs() <= p.bin_half {
            FLOOR_RGB
        } else {
            TABLE_RGB
        };
    }
    // walls: planes x = +-B and y = +-B, 0 <= z <= wall_h
    for k in 0..4u32 {
        let axis = (k / 2) as usize; // 0: x wall, 1: y wall
        let sgn = if k % 2 == 0 { 1.0f32 } else { -1.0f32 };
        let d = rd[axis];
        if d.abs() > 1e-9 {
            let t = (sgn * p.bin_half - ro[axis]) / d;
            let other = ro[1 - axis] + t * rd[1 - axis];
            let z = ro[2] + t * rd[2];
            if t > 0.0 && t < best.t && other.abs() <= p.bin_half && z >= 0.0 && z <= p.wall_h {
                let mut n = [0.0f32; 3];
                n[axis] = if d > 0.0 { -1.0 } else { 1.0 };
                best.t = t;
                best.n = n;
                best.c = WALL_RGB;
            }
        }
    }
    for o in objs {
        hit_object(o, ro, rd, &mut best);
    }
    // fingers: vertical cylinders, a bright band at the tips
    let fo = finger_offset(p);
    let ux = st.phi.cos();
    let uy = st.phi.sin();
    let mut tip = false;
    for k in 0..2 {
        let sg = if k == 0 { 1.0f32 } else { -1.0f32 };
        let before = best.t;
        hit_vcylinder(
            st.x + sg * fo * ux,
            st.y + sg * fo * uy,
            p.finger_r,
            st.z,
            st.z + p.finger_len,
            FINGER_RGB,
            ro,
            rd,
            &mut best,
        );
        if best.t < before && ro[2] + best.t * rd[2] < st.z + TIP_BAND {
            best.c = TIP_RGB;
            tip = true;
        } else if best.t < before {
            tip = false;
        }
    }
    let l = LIGHT_DIR;
    let mut shade = 0.35 + 0.65 * dot3(best.n, l).max(0.0);
    if tip {
        shade = shade.max(TIP_GLOW); // a bright marker, visible from above whatever the light
    }
    let depth = clampf(best.t * (-rd[2]) / p.depth_max, 0.0, 1.0);
    [
        best.c[0] * shade,
        best.c[1] * shade,
        best.c[2] * shade,
        depth,
    ]
}

/// Render one env into `out` laid out [4, H, W] (RGB then depth).
pub fn render_env(p: &SimParams, st: &EnvState, objs: &[Object], out: &mut [f32]) {
    let res = p.resolution;
    let hw = (res * res) as usize;
    for row in 0..res {
        for col in 0..res {
            let px = render_pixel(p, st, objs, col, row);
            let i = (row * res + col) as usize;
            for (c, v) in px.iter().enumerate() {
                out[c * hw + i] = *v;
            }
        }
    }
}
