//! grasplab: thousands of top-down grasping environments simulated and rendered with
//! WGSL compute shaders (wgpu), offline datasets, and an offline QT-Opt learner (burn).
//!
//! Module map:
//! - [`gpu`]: the one wgpu device, shared with burn;
//! - [`sim`]: the simulator (model, CPU reference, WGSL path);
//! - [`rng`]: counter-based random streams keyed by (seed, env, episode, draw);
//! - [`config`], [`catalog`]: typed configs and the object catalogue;
//! - [`bench`]: throughput measurements; [`io`]: atomic output files.

pub mod bench;
pub mod catalog;
pub mod collect;
pub mod config;
pub mod dataset;
pub mod error;
pub mod gpu;
pub mod interop;
pub mod io;
pub mod learner;
pub mod rng;
pub mod sim;

pub use error::{Error, Result};
