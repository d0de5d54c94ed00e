//! The one rollout driver. Policy tables, dataset collection and the learner's evaluation
//! all run episodes through [`rollout`]: an [`ActionSource`] (the simulator's behaviour
//! policy, a greedy Q-network, later the baselines' actors) steps every env once per
//! timestep, and an optional [`Recorder`] sees each observation and the actions taken.
//!
//! Episodes run without auto-reset: episode 0 of every env, `t_max` steps, finished envs'
//! steps are no-ops. On the GPU path an action source may keep its actions on the device
//! (nothing is read back unless a recorder asks for them).

use super::{AnySim, EpisodeStats};
use crate::error::{Error, Result};

/// Where a rollout's actions come from.
pub trait ActionSource {
    /// The `policy` a dataset collected with this source records in its spec.
    fn policy_name(&self) -> String;

    /// Where the source came from (a checkpoint path), recorded in a dataset spec.
    fn origin(&self) -> Option<String> {
        None
    }

    /// Step every env of `sim` once with this source's actions for timestep `t` of the
    /// episode. With `keep`, return the actions taken ([N], host memory); without, the
    /// source may leave them on the device and return `None`.
    fn step(&self, sim: &mut AnySim, t: u32, keep: bool) -> Result<Option<Vec<[f32; 4]>>>;
}

/// The simulator's own behaviour policy (`SimSetup::policy`), computed in the kernels on
/// the GPU path and by the CPU reference otherwise.
pub struct Behaviour {
    pub policy: super::PolicyKind,
}

impl ActionSource for Behaviour {
    fn policy_name(&self) -> String {
        self.policy.name().to_string()
    }

    fn step(&self, sim: &mut AnySim, _t: u32, keep: bool) -> Result<Option<Vec<[f32; 4]>>> {
        if sim.params().policy != self.policy.code() {
            return Err(Error::Other(format!(
                "the simulator was set up for policy code {}, not {} ({})",
                sim.params().policy,
                self.policy.name(),
                self.policy.code()
            )));
        }
        match sim {
            AnySim::Cpu(c) => {
                let a = c.policy_actions();
                c.step(&a);
                Ok(keep.then_some(a))
            }
            AnySim::Gpu(g) => {
                g.step_policy();
                if keep {
                    g.read_actions().map(Some)
                } else {
                    Ok(None)
                }
            }
        }
    }
}

/// What a rollout shows to whoever records it.
pub trait Recorder {
    /// Before step `t`: `sim`'s observations are what the source is about to act on.
    fn before(&mut self, sim: &AnySim, t: u32) -> Result<()>;
    /// After step `t`, with the actions taken ([N]).
    fn after(&mut self, sim: &AnySim, t: u32, actions: &[[f32; 4]]) -> Result<()>;
    /// True once every episode has ended (the rollout may stop early).
    fn all_done(&self) -> bool {
        false
    }
}

/// Run episode 0 of every env of `sim` (set up without auto-reset) to its end with
/// `source`'s actions, and count the outcomes.
pub fn rollout(
    sim: &mut AnySim,
    source: &dyn ActionSource,
    mut rec: Option<&mut dyn Recorder>,
) -> Result<EpisodeStats> {
    if sim.params().auto_reset != 0 {
        return Err(Error::Other(
            "rollout needs a simulator without auto-reset".into(),
        ));
    }
    let t_max = sim.params().t_max;
    for t in 0..t_max {
        if let Some(r) = rec.as_deref_mut() {
            if r.all_done() {
                break;
            }
            r.before(sim, t)?;
        }
        let a = source.step(sim, t, rec.is_some())?;
        if let Some(r) = rec.as_deref_mut() {
            let a = a.ok_or_else(|| Error::Other("action source returned no actions".into()))?;
            r.after(sim, t, &a)?;
        }
    }
    Ok(EpisodeStats::from_states(&sim.states()?, t_max))
}
