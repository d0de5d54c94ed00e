//! The offline learner: the Q-network, the batched maximisers, QT-Opt with CQL, and
//! evaluation in the simulator.

pub mod batchnorm;
pub mod bench;
pub mod conv;
pub mod diagnose;
pub mod drqv2;
pub mod dt;
pub mod eval;
pub mod heatmap;
pub mod maximizer;
pub mod qnet;
pub mod qtopt;
pub mod run;

/// Held while a learner seeds burn's device RNG and initialises its networks: the RNG is
/// one per device, so two learners built at once on different threads (tests, an in-process
/// experiment runner) would otherwise interleave its draws and get other initial weights.
pub static INIT_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
