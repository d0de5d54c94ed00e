//! The offline learner: the Q-network, the batched maximisers, QT-Opt with CQL, and
//! evaluation in the simulator.

pub mod batchnorm;
pub mod bench;
pub mod conv;
pub mod diagnose;
pub mod drqv2;
pub mod eval;
pub mod heatmap;
pub mod maximizer;
pub mod qnet;
pub mod qtopt;
pub mod run;
