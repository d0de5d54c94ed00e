//! grasplab: thousands of top-down grasping environments simulated and rendered with
//! WGSL compute shaders (wgpu), offline datasets, and an offline QT-Opt learner (burn).
//!
//! Module map:
//! - [`gpu`]: the one wgpu device, shared with burn;
//! - [`sim`]: the simulator (model, CPU reference, WGSL path);
//! - [`rng`]: counter-based random streams keyed by (seed, env, episode, draw);
//! - [`config`]: the simulator's typed config;
//! - [`collect`], [`dataset`]: datasets, written and read; [`action_log`]: a dataset as its
//!   episodes' keys and actions, from which it re-simulates anywhere;
//! - [`settings`]: the one config file every command reads;
//! - [`bench`]: throughput measurements; [`io`]: atomic output files; [`tensorboard`]:
//!   event files;
//! - [`commands`], [`experiment`]: each command's work as a library function;
//! - [`cli`]: the command line (clap structs and dispatch), used by `src/main.rs`.
//!
//! Without the `learner` feature (on by default) the crate is the simulator, its datasets
//! and its I/O only: `learner`, `settings`, `commands`, `experiment`, `cli`, `interop`,
//! `plot` and `docgen` need burn.

pub mod action_log;
pub mod bench;
#[cfg(feature = "learner")]
pub mod cli;
pub mod collect;
#[cfg(feature = "learner")]
pub mod commands;
pub mod config;
pub mod dataset;
#[cfg(feature = "learner")]
pub mod docgen;
pub mod error;
#[cfg(feature = "learner")]
pub mod experiment;
pub mod gpu;
#[cfg(feature = "learner")]
pub mod interop;
pub mod io;
#[cfg(feature = "learner")]
pub mod learner;
#[cfg(feature = "learner")]
pub mod plot;
pub mod rng;
#[cfg(feature = "learner")]
pub mod settings;
pub mod sim;
pub mod tensorboard;

pub use error::{Error, Result};

/// mimalloc for every binary of the crate (CLI, tests, benches): the learner's large
/// per-step buffers stay mapped between steps instead of being unmapped and page-faulted
/// back (docs/performance.md has the before/after). `default-features = false` keeps the
/// system allocator for an embedding application.
#[cfg(feature = "mimalloc")]
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Keep freed memory mapped (mimalloc's purge delay set to "never"), so that buffers freed
/// at the end of one SGD step are reused by the next one without page faults. Called by each
/// learner; a no-op without the `mimalloc` feature. Idempotent.
pub fn retain_freed_memory() {
    #[cfg(feature = "mimalloc")]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        // mimalloc.h (v3): `mi_option_purge_delay` is entry 15 of `mi_option_e`;
        // libmimalloc-sys 0.1.49 does not name it.
        const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
        // SAFETY: mi_option_set only stores an option value; -1 is documented ("no purging").
        ONCE.call_once(|| unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) });
    }
}
