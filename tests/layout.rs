//! The WGSL structs, as naga lays them out, against the `#[repr(C)]` Rust structs they
//! mirror: every member at the same offset, every struct the same size, member names equal
//! field names. Parsed from the exact sources the pipelines are built from (shared constant
//! prelude + common.wgsl + kernel), so a field added on one side only fails here.

use grasplab::sim::gpu::{POLICY_WGSL, RENDER_WGSL, SIM_STEP_WGSL, kernel_source};
use grasplab::sim::pack::{PACK_WGSL, PackParams};
use grasplab::sim::types::{EnvState, Object, SimParams, StepInfo, Template};
use std::collections::BTreeMap;
use std::mem::{offset_of, size_of};

/// A struct's size and its members' (name, offset).
type Layout = (u32, Vec<(String, u32)>);

/// name -> layout of every struct in a WGSL module.
fn wgsl_structs(src: &str) -> BTreeMap<String, Layout> {
    let module = naga::front::wgsl::parse_str(src).unwrap_or_else(|e| panic!("{e}"));
    let mut out = BTreeMap::new();
    for (_, ty) in module.types.iter() {
        if let (Some(name), naga::TypeInner::Struct { members, span }) = (&ty.name, &ty.inner) {
            let m = members
                .iter()
                .map(|m| (m.name.clone().unwrap_or_default(), m.offset))
                .collect();
            out.insert(name.clone(), (*span, m));
        }
    }
    out
}

macro_rules! rust_layout {
    ($t:ty { $($f:ident),* $(,)? }) => {
        (size_of::<$t>() as u32, vec![$((stringify!($f).to_string(), offset_of!($t, $f) as u32)),*])
    };
}

fn check(structs: &BTreeMap<String, Layout>, name: &str, rust: Layout) {
    let (span, members) = structs
        .get(name)
        .unwrap_or_else(|| panic!("struct {name} not in the WGSL module"));
    assert_eq!(
        *span, rust.0,
        "{name}: WGSL size {span} vs Rust size {}",
        rust.0
    );
    assert_eq!(
        members, &rust.1,
        "{name}: members and offsets (WGSL left, Rust right)"
    );
}

#[test]
fn wgsl_struct_layouts_match_the_rust_structs() {
    for kernel in [SIM_STEP_WGSL, RENDER_WGSL, POLICY_WGSL] {
        let s = wgsl_structs(&kernel_source(kernel));
        check(
            &s,
            "EnvState",
            rust_layout!(EnvState {
                x,
                y,
                z,
                phi,
                t,
                episode,
                flags,
                policy,
                ep_count,
                succ_count,
                len_sum,
                objects
            }),
        );
        check(
            &s,
            "StepInfo",
            rust_layout!(StepInfo {
                reward,
                done,
                success,
                length,
                flags,
                episode,
                truncated,
                _pad1
            }),
        );
        check(
            &s,
            "Object",
            rust_layout!(Object {
                x,
                y,
                yaw,
                kind,
                sa,
                sb,
                sc,
                top,
                r,
                g,
                b,
                bound
            }),
        );
        check(
            &s,
            "Template",
            rust_layout!(Template {
                kind,
                min_a,
                min_b,
                min_c,
                max_a,
                max_b,
                max_c,
                r,
                g,
                b,
                _pad0,
                _pad1
            }),
        );
        check(
            &s,
            "SimParams",
            rust_layout!(SimParams {
                seed_lo,
                seed_hi,
                num_envs,
                n_objects,
                t_max,
                tmpl_offset,
                tmpl_count,
                resolution,
                move_scale,
                rot_scale,
                start_z,
                grasp_z,
                bin_half,
                wall_h,
                spawn_half,
                opening,
                finger_r,
                finger_len,
                palm_hd,
                slip_prob,
                center_tol,
                depth_frac,
                min_width,
                cam_h,
                tan_half_fov,
                depth_max,
                env_offset,
                mode,
                policy,
                p_down,
                heur_noise,
                expert_noise,
                expert_frac,
                auto_reset,
                chunk_envs,
                env_base,
                action_frame,
                close_on_palm,
                _pad1,
                _pad2
            }),
        );
    }
}

#[test]
fn pack_kernel_params_match() {
    let s = wgsl_structs(PACK_WGSL);
    check(
        &s,
        "PackParams",
        rust_layout!(PackParams {
            envs,
            hw,
            rgb_words,
            depth_words
        }),
    );
}

#[test]
fn a_layout_difference_is_caught() {
    // the check itself can fail: a WGSL struct with one member moved
    let s =
        wgsl_structs("struct PackParams { envs: u32, rgb_words: u32, hw: u32, depth_words: u32, }");
    let r = std::panic::catch_unwind(|| {
        check(
            &s,
            "PackParams",
            rust_layout!(PackParams {
                envs,
                hw,
                rgb_words,
                depth_words
            }),
        )
    });
    assert!(r.is_err());
}
