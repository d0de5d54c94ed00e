//! The batched grasp simulator: shared types, the CPU reference ([`cpu::CpuSim`]) and
//! the WGSL path ([`gpu::GpuSim`]). Both expose the same operations with the same
//! semantics (see `docs/sim-model.md`):
//!
//! - `new`: every env starts episode 0;
//! - `step`: apply one action per env; finished envs record their final observation
//!   into `final_obs` and, with auto-reset, start their next episode (`episode + 1`),
//!   whose first observation is what `obs` then holds;
//! - `reset(mask)`: start a new episode in the chosen envs.

pub mod camera;
pub mod catalog;
pub mod cpu;
pub mod gpu;
pub mod model;
pub mod pack;
pub mod rollout;
pub mod types;
pub mod video;

use crate::config::{MAX_OBJECTS, SimConfig};
use crate::error::{Error, Result};
use catalog::Catalog;
use serde::{Deserialize, Serialize};
pub use types::*;

/// Behaviour policies computed from the privileged state (not the image).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum PolicyKind {
    /// Every action component uniform in [-1, 1].
    Uniform,
    /// The paper's heuristic random policy: towards a random object with noise, mostly down.
    Random,
    /// Privileged scripted policy that reads the true object poses.
    Expert,
    /// Per-episode mixture: expert with probability `expert_fraction`, else random.
    Mixed,
}

impl PolicyKind {
    pub fn code(self) -> u32 {
        match self {
            PolicyKind::Uniform => model::POLICY_UNIFORM,
            PolicyKind::Random => model::POLICY_HEURISTIC,
            PolicyKind::Expert => model::POLICY_EXPERT,
            PolicyKind::Mixed => model::POLICY_MIXED,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Uniform => "uniform",
            PolicyKind::Random => "random",
            PolicyKind::Expert => "expert",
            PolicyKind::Mixed => "mixed",
        }
    }
}

/// Behaviour-policy constants (`[policy]` table).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// Heuristic random: probability that dz = -1, [0, 1]. Default 0.9 (dql_grasping).
    pub p_down: f32,
    /// Heuristic random: std of the noise on the aimed-at position (m), [0, 0.5]. Default 0.02.
    pub random_noise: f32,
    /// Expert: std of Gaussian noise on dx, dy, dphi, [0, 2]. Default 0.
    pub expert_noise: f32,
    /// Mixed: fraction of expert episodes, [0, 1]. Default 0.5.
    pub expert_fraction: f32,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            p_down: 0.9,
            random_noise: 0.02,
            expert_noise: 0.0,
            expert_fraction: 0.5,
        }
    }
}

impl PolicyConfig {
    pub fn validate(&self) -> Result<()> {
        let chk = |k: &str, v: f32, hi: f32| {
            if v.is_finite() && (0.0..=hi).contains(&v) {
                Ok(())
            } else {
                Err(Error::invalid(k, v, &format!("[0, {hi}]")))
            }
        };
        chk("policy.p_down", self.p_down, 1.0)?;
        chk("policy.random_noise", self.random_noise, 0.5)?;
        chk("policy.expert_noise", self.expert_noise, 2.0)?;
        chk("policy.expert_fraction", self.expert_fraction, 1.0)
    }
}

/// Everything a simulator instance needs besides its env count.
#[derive(Clone, Debug)]
pub struct SimSetup {
    pub sim: SimConfig,
    pub policy_cfg: PolicyConfig,
    pub policy: PolicyKind,
    pub seed: u64,
    pub catalog: Catalog,
    /// Finished envs start their next episode within the same step. Default true.
    pub auto_reset: bool,
    /// Render observations each step (off for outcome-only runs). Default true.
    pub render: bool,
    /// Global id of env 0 (random streams are keyed by global env id). Default 0.
    pub env_base: u32,
}

impl SimSetup {
    pub fn new(sim: SimConfig, policy: PolicyKind, seed: u64) -> Self {
        SimSetup {
            sim,
            policy_cfg: PolicyConfig::default(),
            policy,
            seed,
            catalog: Catalog::builtin(),
            auto_reset: true,
            render: true,
            env_base: 0,
        }
    }

    /// The uniform block for `num_envs` envs.
    pub fn params(&self, num_envs: u32) -> SimParams {
        let c = &self.sim;
        let (tmpl_offset, tmpl_count) = self.catalog.range(c.objects);
        SimParams {
            seed_lo: self.seed as u32,
            seed_hi: (self.seed >> 32) as u32,
            num_envs,
            n_objects: c.n_objects(),
            t_max: c.t_max,
            tmpl_offset,
            tmpl_count,
            resolution: c.resolution,
            move_scale: c.move_scale,
            rot_scale: c.rot_scale,
            start_z: c.start_height,
            grasp_z: c.grasp_height,
            bin_half: c.bin_half,
            wall_h: c.wall_height,
            spawn_half: c.spawn_half,
            opening: c.opening,
            finger_r: c.finger_radius,
            finger_len: c.finger_length,
            palm_hd: c.palm_half_depth,
            slip_prob: c.slip_prob,
            center_tol: c.center_tolerance,
            depth_frac: c.depth_fraction,
            min_width: c.min_width,
            cam_h: c.camera_height,
            tan_half_fov: (0.5 * c.fov_deg.to_radians()).tan(),
            depth_max: c.depth_max,
            env_offset: 0,
            mode: 0,
            policy: self.policy.code(),
            p_down: self.policy_cfg.p_down,
            heur_noise: self.policy_cfg.random_noise,
            expert_noise: self.policy_cfg.expert_noise,
            expert_frac: self.policy_cfg.expert_fraction,
            auto_reset: self.auto_reset as u32,
            chunk_envs: num_envs,
            env_base: self.env_base,
            action_frame: c.action_frame.code(),
            close_on_palm: c.close_on_palm as u32,
            ..Default::default()
        }
    }

    pub fn validate(&self, num_envs: u32) -> Result<()> {
        self.sim.validate()?;
        self.policy_cfg.validate()?;
        if num_envs == 0 || num_envs > 1 << 22 {
            return Err(Error::invalid("envs", num_envs, "1..=4194304"));
        }
        Ok(())
    }
}

/// Slots per env in the object buffer.
pub const OBJ_SLOTS: usize = MAX_OBJECTS as usize;

/// Global env id of the first evaluation scene: evaluation scenes never coincide with
/// dataset trajectories (ids 0..trajectories), and every evaluation (of every learner, and
/// of a Python policy through the Python package's evaluation scenes) uses the same scenes.
pub const EVAL_ENV_BASE: u32 = 0x8000_0000;

/// Summary of finished episodes, from the per-env counters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct EpisodeStats {
    pub episodes: u64,
    pub successes: u64,
    pub steps: u64,
    /// Episodes of one rollout (episode 0 of each env) that ran all `t_max` steps.
    pub full_length: u64,
}

impl EpisodeStats {
    /// The counters of envs that ran one rollout (no auto-reset) under `t_max`.
    pub fn from_states(states: &[EnvState], t_max: u32) -> Self {
        let mut s = EpisodeStats::default();
        for st in states {
            s.episodes += st.ep_count as u64;
            s.successes += st.succ_count as u64;
            s.steps += st.len_sum as u64;
            s.full_length += (st.ep_count > 0 && st.t >= t_max) as u64;
        }
        s
    }
    pub fn success_rate(&self) -> f64 {
        self.successes as f64 / self.episodes.max(1) as f64
    }
    pub fn mean_length(&self) -> f64 {
        self.steps as f64 / self.episodes.max(1) as f64
    }
}

/// Wilson score interval (95%) for a binomial proportion.
pub fn wilson95(successes: u64, n: u64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959964f64;
    let n_f = n as f64;
    let p = successes as f64 / n_f;
    let den = 1.0 + z * z / n_f;
    let centre = (p + z * z / (2.0 * n_f)) / den;
    let half = z * ((p * (1.0 - p) / n_f + z * z / (4.0 * n_f * n_f)).sqrt()) / den;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// The simulator on either path, for commands that do not care which.
pub enum AnySim {
    Cpu(cpu::CpuSim),
    Gpu(gpu::GpuSim),
}

impl AnySim {
    pub fn new(
        setup: &SimSetup,
        n: u32,
        ctx: Option<std::sync::Arc<crate::gpu::GpuContext>>,
    ) -> Result<Self> {
        setup.validate(n)?;
        Ok(match ctx {
            Some(ctx) => AnySim::Gpu(gpu::GpuSim::new(ctx, setup, n)?),
            None => AnySim::Cpu(cpu::CpuSim::new(setup, n)),
        })
    }

    pub fn num_envs(&self) -> u32 {
        match self {
            AnySim::Cpu(s) => s.num_envs() as u32,
            AnySim::Gpu(s) => s.num_envs(),
        }
    }

    pub fn params(&self) -> &SimParams {
        match self {
            AnySim::Cpu(s) => &s.params,
            AnySim::Gpu(s) => &s.params,
        }
    }

    /// `k` steps of the behaviour policy (one submission on the GPU path).
    pub fn step_policy_n(&mut self, k: u32) {
        match self {
            AnySim::Cpu(s) => {
                for _ in 0..k {
                    s.step_policy();
                }
            }
            AnySim::Gpu(s) => s.step_policy_n(k),
        }
    }

    pub fn states(&self) -> Result<Vec<EnvState>> {
        match self {
            AnySim::Cpu(s) => Ok(s.states.clone()),
            AnySim::Gpu(s) => s.read_states(),
        }
    }

    pub fn obs(&self) -> Result<Vec<f32>> {
        match self {
            AnySim::Cpu(s) => Ok(s.obs.clone()),
            AnySim::Gpu(s) => s.read_obs(),
        }
    }

    pub fn final_obs(&self) -> Result<Vec<f32>> {
        match self {
            AnySim::Cpu(s) => Ok(s.final_obs.clone()),
            AnySim::Gpu(s) => s.read_final_obs(),
        }
    }

    pub fn info(&self) -> Result<Vec<StepInfo>> {
        match self {
            AnySim::Cpu(s) => Ok(s.info.clone()),
            AnySim::Gpu(s) => s.read_info(),
        }
    }

    /// One step of every env with host-provided actions ([N] x 4).
    pub fn step(&mut self, actions: &[[f32; 4]]) {
        match self {
            AnySim::Cpu(s) => s.step(actions),
            AnySim::Gpu(s) => s.step(actions),
        }
    }

    /// Every env's state and objects ([N] and [N, OBJ_SLOTS]): what a checkpoint of an
    /// online run saves to resume the simulator exactly.
    pub fn scene(&self) -> Result<(Vec<EnvState>, Vec<Object>)> {
        match self {
            AnySim::Cpu(s) => Ok((s.states.clone(), s.objs.clone())),
            AnySim::Gpu(s) => Ok((s.read_states()?, s.read_objects()?)),
        }
    }

    /// Overwrite every env's state and objects (from [`AnySim::scene`]) and re-render.
    pub fn set_scene(&mut self, states: &[EnvState], objects: &[Object]) -> Result<()> {
        let n = self.num_envs() as usize;
        if states.len() != n || objects.len() != n * OBJ_SLOTS {
            return Err(Error::Other(format!(
                "a scene of {} envs and {} object slots does not fit {n} envs",
                states.len(),
                objects.len()
            )));
        }
        match self {
            AnySim::Cpu(s) => {
                s.states.copy_from_slice(states);
                s.objs.copy_from_slice(objects);
                s.render_all();
            }
            AnySim::Gpu(s) => s.write_scene(states, objects),
        }
        Ok(())
    }

    /// Wait for the device (no-op on the CPU).
    pub fn wait(&self) -> Result<()> {
        match self {
            AnySim::Cpu(_) => Ok(()),
            AnySim::Gpu(s) => s.ctx.wait(),
        }
    }
}

/// Run exactly `episodes` episodes (episode 0 of envs 0..episodes, in batches of at most
/// `batch` envs, no auto-reset) and count their outcomes.
pub fn run_episodes(
    setup: &SimSetup,
    episodes: u32,
    batch: u32,
    ctx: Option<std::sync::Arc<crate::gpu::GpuContext>>,
) -> Result<EpisodeStats> {
    let mut setup = setup.clone();
    setup.auto_reset = false;
    setup.render = false;
    // Nothing is rendered: the smallest image keeps the unused observation pages small.
    setup.sim.resolution = 16;
    let mut total = EpisodeStats::default();
    let mut done = 0u32;
    let source = rollout::Behaviour {
        policy: setup.policy,
    };
    while done < episodes {
        let n = batch.min(episodes - done);
        // Episode 0 of global envs done..done + n: the result does not depend on `batch`.
        let mut s = setup.clone();
        s.env_base = setup.env_base + done;
        let mut sim = AnySim::new(&s, n, ctx.clone())?;
        let st = rollout::rollout(&mut sim, &source, None)?;
        total.episodes += st.episodes;
        total.successes += st.successes;
        total.steps += st.steps;
        total.full_length += st.full_length;
        done += n;
    }
    Ok(total)
}
