//! Object placement at spawn: no two objects' true footprints ever overlap (checked with
//! an independent f64 geometry, not the simulator's own distance), the count of placed
//! objects is recorded, and the GPU places exactly as the CPU reference.
//!
//! GPU tests need a wgpu adapter (CI installs Mesa's lavapipe). Without one they fail,
//! unless GRASPLAB_SKIP_GPU=1 is set, in which case they return early and say so.

use grasplab::config::{ObjectSet, Scene, SimConfig};
use grasplab::sim::cpu::CpuSim;
use grasplab::sim::gpu::GpuSim;
use grasplab::sim::model;
use grasplab::sim::*;

mod common;
use common::gpu as ctx;

// ------------------------------------------------------------ independent footprint geometry

type P2 = (f64, f64);

/// A footprint as a convex core (1, 2 or 4 vertices, counter-clockwise) grown by a radius.
struct Footprint {
    core: Vec<P2>,
    radius: f64,
}

fn footprint(o: &Object) -> Footprint {
    let (x, y, yaw) = (o.x as f64, o.y as f64, o.yaw as f64);
    let (s, c) = yaw.sin_cos();
    let at = |lx: f64, ly: f64| (x + c * lx - s * ly, y + s * lx + c * ly);
    let (a, b) = (o.sa as f64, o.sb as f64);
    match o.kind {
        KIND_BOX => Footprint {
            core: vec![at(a, b), at(-a, b), at(-a, -b), at(a, -b)],
            radius: 0.0,
        },
        KIND_CAPSULE => Footprint {
            core: vec![at(-b, 0.0), at(b, 0.0)],
            radius: a,
        },
        _ => Footprint {
            core: vec![(x, y)],
            radius: a,
        },
    }
}

fn point_segment(p: P2, a: P2, b: P2) -> f64 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 {
        (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    ((p.0 - a.0 - t * dx).powi(2) + (p.1 - a.1 - t * dy).powi(2)).sqrt()
}

fn cross(o: P2, a: P2, b: P2) -> f64 {
    (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
}

fn segments_cross(a: P2, b: P2, c: P2, d: P2) -> bool {
    let d1 = cross(c, d, a);
    let d2 = cross(c, d, b);
    let d3 = cross(a, b, c);
    let d4 = cross(a, b, d);
    ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
}

fn inside_polygon(p: P2, poly: &[P2]) -> bool {
    poly.len() >= 3 && (0..poly.len()).all(|i| cross(poly[i], poly[(i + 1) % poly.len()], p) >= 0.0)
}

fn edges(poly: &[P2]) -> Vec<(P2, P2)> {
    match poly.len() {
        1 => vec![(poly[0], poly[0])],
        2 => vec![(poly[0], poly[1])],
        n => (0..n).map(|i| (poly[i], poly[(i + 1) % n])).collect(),
    }
}

/// Distance between two convex cores: 0 where they cross or one holds the other, else the
/// nearest vertex-to-edge distance either way.
fn core_distance(a: &[P2], b: &[P2]) -> f64 {
    if a.iter().any(|&p| inside_polygon(p, b)) || b.iter().any(|&p| inside_polygon(p, a)) {
        return 0.0;
    }
    let (ea, eb) = (edges(a), edges(b));
    for &(p, q) in &ea {
        for &(r, s) in &eb {
            if segments_cross(p, q, r, s) {
                return 0.0;
            }
        }
    }
    let mut d = f64::INFINITY;
    for &p in a {
        for &(r, s) in &eb {
            d = d.min(point_segment(p, r, s));
        }
    }
    for &p in b {
        for &(r, s) in &ea {
            d = d.min(point_segment(p, r, s));
        }
    }
    d
}

/// Gap between two footprints (negative where they interpenetrate).
fn gap(a: &Object, b: &Object) -> f64 {
    let (fa, fb) = (footprint(a), footprint(b));
    core_distance(&fa.core, &fb.core) - fa.radius - fb.radius
}

#[test]
fn the_independent_geometry_has_known_answers() {
    let bx = |x: f32, yaw: f32| Object {
        x,
        kind: KIND_BOX,
        sa: 0.02,
        sb: 0.01,
        yaw,
        ..Default::default()
    };
    let ball = |x: f32, y: f32| Object {
        x,
        y,
        kind: KIND_SPHERE,
        sa: 0.01,
        ..Default::default()
    };
    // two boxes side by side along x: 0.1 - 2 * 0.02
    assert!((gap(&bx(0.0, 0.0), &bx(0.1, 0.0)) - 0.06).abs() < 1e-7);
    // the second turned a quarter: its half extent along x is 0.01
    assert!((gap(&bx(0.0, 0.0), &bx(0.1, std::f32::consts::FRAC_PI_2)) - 0.07).abs() < 1e-6);
    // a ball at a box's corner diagonal: sqrt(2) * 0.03 - 0.01
    let g = gap(&bx(0.0, 0.0), &ball(0.05, 0.04));
    assert!((g - (0.03f64.hypot(0.03) - 0.01)).abs() < 1e-6, "{g}");
    // a ball inside a box, and a capsule through a box
    assert!(gap(&bx(0.0, 0.0), &ball(0.005, 0.0)) < 0.0);
    let cap = Object {
        y: 0.0,
        kind: KIND_CAPSULE,
        sa: 0.002,
        sb: 0.05,
        yaw: std::f32::consts::FRAC_PI_2,
        ..Default::default()
    };
    assert!(gap(&bx(0.0, 0.0), &cap) < 0.0);
    // and the simulator's own distance agrees with it here
    for (a, b) in [
        (bx(0.0, 0.0), bx(0.1, 0.7)),
        (bx(0.0, 0.3), ball(0.05, 0.04)),
        (cap, ball(0.03, 0.02)),
    ] {
        let own = (model::core_dist2(&a, &b) as f64).sqrt()
            - model::core_radius(&a) as f64
            - model::core_radius(&b) as f64;
        assert!((own - gap(&a, &b)).abs() < 1e-6, "{own} vs {}", gap(&a, &b));
    }
}

// ------------------------------------------------------------ the property

struct Census {
    scenes: usize,
    overlaps: usize,
    worst_gap: f64,
    short_scenes: usize,
    parked: usize,
}

fn census(objects: ObjectSet, n_objects: u32, spawn_half: f32, scenes: u32) -> Census {
    let sim = SimConfig {
        scene: Scene::Multi,
        multi_objects: n_objects,
        objects,
        spawn_half,
        ..Default::default()
    };
    let setup = SimSetup::new(sim, PolicyKind::Random, 2024);
    let mut c = Census {
        scenes: 0,
        overlaps: 0,
        worst_gap: f64::INFINITY,
        short_scenes: 0,
        parked: 0,
    };
    // batches of envs (the streams are keyed by global env id, so this is one population)
    let batch = 10_000u32;
    let mut s = setup.clone();
    s.render = false;
    let mut done = 0;
    while done < scenes {
        let n = batch.min(scenes - done);
        s.env_base = done;
        let sim = CpuSim::new(&s, n);
        for e in 0..n as usize {
            let st = &sim.states[e];
            let objs = &sim.objs[e * OBJ_SLOTS..e * OBJ_SLOTS + n_objects as usize];
            let live = st.objects as usize;
            assert!((1..=n_objects as usize).contains(&live));
            // placed objects come first, parked ones after and out of the bin
            for (j, o) in objs.iter().enumerate() {
                let parked = o.x == model::PARK_XY && o.top == 0.0;
                assert_eq!(parked, j >= live, "env {e} object {j}: {o:?}");
                if !parked {
                    assert!(o.x.abs() <= spawn_half && o.y.abs() <= spawn_half);
                }
            }
            c.parked += n_objects as usize - live;
            c.short_scenes += (live < n_objects as usize) as usize;
            let mut bad = false;
            for i in 0..live {
                for j in 0..i {
                    let g = gap(&objs[i], &objs[j]);
                    c.worst_gap = c.worst_gap.min(g);
                    bad |= g <= 0.0;
                }
            }
            c.overlaps += bad as usize;
            c.scenes += 1;
        }
        done += n;
    }
    c
}

#[test]
fn no_two_footprints_overlap_in_100000_scenes_per_object_set() {
    for objects in [ObjectSet::Train, ObjectSet::Test] {
        let c = census(objects, 5, 0.15, 100_000);
        println!(
            "{objects:?}: {} scenes of 5 objects, {} with an overlap, closest gap {:.4} m, \
             {} scenes with fewer objects ({} parked)",
            c.scenes, c.overlaps, c.worst_gap, c.short_scenes, c.parked
        );
        assert_eq!(c.scenes, 100_000);
        assert_eq!(c.overlaps, 0);
        // the placement keeps its clearance (to f32 rounding)
        assert!(
            c.worst_gap >= model::PLACE_GAP as f64 - 1e-5,
            "{}",
            c.worst_gap
        );
        // at the default scene every object finds a place
        assert_eq!(c.short_scenes, 0);
    }
}

#[test]
fn crowded_scenes_fall_back_to_the_grid_then_park_and_still_never_overlap() {
    // 6 objects in a spawn area of half side 7 cm: the random tries and the grid run out
    let c = census(ObjectSet::Test, 6, 0.07, 5_000);
    println!(
        "crowded: {} scenes, {} with fewer objects ({} parked), closest gap {:.4} m",
        c.scenes, c.short_scenes, c.parked, c.worst_gap
    );
    assert_eq!(c.overlaps, 0);
    assert!(c.short_scenes > 0, "the crowded case exercises parking");
    assert!(c.worst_gap >= model::PLACE_GAP as f64 - 1e-5);
}

#[test]
fn parked_objects_are_never_seen_or_touched() {
    // crowded scenes with parked objects: nothing stands on a parked object, and an image
    // is the image of the placed objects alone
    let sim = SimConfig {
        scene: Scene::Multi,
        multi_objects: 8,
        objects: ObjectSet::Test,
        spawn_half: 0.05,
        resolution: 16,
        ..Default::default()
    };
    let s = SimSetup::new(sim, PolicyKind::Random, 7);
    let mut cpu = CpuSim::new(&s, 400);
    let p = cpu.params;
    let mut with_parked = 0;
    for e in 0..400usize {
        let st = cpu.states[e];
        if st.objects as usize == 8 {
            continue;
        }
        with_parked += 1;
        let objs = &cpu.objs[e * OBJ_SLOTS..e * OBJ_SLOTS + 8];
        // no support, no grasp anywhere near a parked object
        for o in &objs[st.objects as usize..] {
            assert_eq!(model::obj_support(o, o.x, o.y, 0.05), 0.0);
        }
        // the same image with the parked objects removed
        let mut only = objs.to_vec();
        for o in only.iter_mut().skip(st.objects as usize) {
            *o = objs[0];
        }
        let hw = (p.resolution * p.resolution) as usize;
        let (mut a, mut b) = (vec![0.0; 4 * hw], vec![0.0; 4 * hw]);
        model::render_env(&p, &st, objs, &mut a);
        model::render_env(&p, &st, &only, &mut b);
        assert_eq!(a, b, "env {e}");
    }
    assert!(with_parked > 0);
    for _ in 0..p.t_max {
        cpu.step_policy();
    }
}

// ------------------------------------------------------------ CPU/GPU parity

#[test]
fn gpu_places_exactly_as_the_cpu_reference() {
    let Some(c) = ctx() else { return };
    // the default scene on both object sets, and a crowded one that reaches the grid
    // fallback and parking; awkward env counts
    for (objects, n_objects, spawn_half, envs) in [
        (ObjectSet::Train, 5u32, 0.15f32, 1999u32),
        (ObjectSet::Test, 5, 0.15, 1001),
        (ObjectSet::Test, 6, 0.07, 777),
    ] {
        let sim = SimConfig {
            scene: Scene::Multi,
            multi_objects: n_objects,
            objects,
            spawn_half,
            resolution: 16,
            ..Default::default()
        };
        let mut s = SimSetup::new(sim, PolicyKind::Random, 31);
        s.render = false;
        let cpu = CpuSim::new(&s, envs);
        let gpu = GpuSim::new(c.clone(), &s, envs).unwrap();
        let gs = gpu.read_states().unwrap();
        let go = gpu.read_objects().unwrap();
        let mut short = 0;
        for e in 0..envs as usize {
            assert_eq!(
                cpu.states[e].objects, gs[e].objects,
                "env {e}: placed count"
            );
            short += (gs[e].objects < n_objects) as usize;
            for j in 0..n_objects as usize {
                let (a, b) = (&cpu.objs[e * OBJ_SLOTS + j], &go[e * OBJ_SLOTS + j]);
                assert_eq!(
                    (a.kind, a.x, a.y, a.sa, a.sb, a.sc, a.top),
                    (b.kind, b.x, b.y, b.sa, b.sb, b.sc, b.top),
                    "env {e} object {j}"
                );
            }
        }
        println!("{objects:?} x{n_objects} in +-{spawn_half}: {envs} envs, {short} short");
        if spawn_half < 0.1 {
            assert!(short > 0, "the crowded case reaches parking on the GPU too");
        }
    }
}
