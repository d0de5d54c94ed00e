//! The greedy Q-network policy as an [`ActionSource`], and evaluation through the one
//! rollout driver. On the GPU path the loop stays on the device: the simulator renders
//! into its buffer, the buffer is copied into the Q-net's input tensor, the maximiser picks
//! the actions of all envs at once, and the action tensor is copied into the simulator's
//! action buffer; the host reads only the per-episode outcomes at the end.

use super::maximizer::Maximizer;
use super::qnet::QNet;
use super::transfer::{read, upload};
use crate::error::{Error, Result};
use crate::interop::{actions_into_sim, obs_tensor};
use crate::sim::rollout::ActionSource;
use crate::sim::{AnySim, FLAG_IDLE};
use burn::tensor::{Device, Tensor, TensorData};

/// `eval`'s, `diagnose`'s and `experiment reeval`'s overrides of a checkpoint's `[act]` table.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct SearchFlags {
    /// Act with this many PSO particles (CEM: population) instead of the checkpoint's
    /// `[act]` / `[pso]` budget.
    #[arg(long)]
    pub search_population: Option<usize>,
    /// Act with this many PSO (CEM) iterations instead of the checkpoint's.
    #[arg(long)]
    pub search_iterations: Option<usize>,
    /// Score actions by the mean over the four mirrors of (s, a) (`act.mirror_average`;
    /// gripper frame only). A checkpoint whose `[act]` has it on keeps it on.
    #[arg(long)]
    pub mirror_average: bool,
    /// PSO: start this fraction of the acting particles at dz = -1 (`act.dz_down_fraction`).
    #[arg(long)]
    pub search_dz_down: Option<f32>,
}

/// The greedy action of `net` (maximiser over its Q) for a batch: obs [N, 4, H, W],
/// t [N] (normalised timestep) -> [N, 4]. `ids` [N] key each search's random stream.
pub fn act(
    net: &QNet,
    maxi: &Maximizer,
    seed: u64,
    ids: &[u32],
    obs: Tensor<4>,
    t: Tensor<1>,
    dev: &Device,
) -> Tensor<2> {
    let s = Scorer::new(net, obs, t, false);
    maxi.search(seed, ids, dev, |x| s.score(x)).action
}

/// The greedy policy's score of candidate actions at a batch of states: the Q-net's logit,
/// or, with `mirror_average` (`act.mirror_average`), the mean logit over the four mirrors
/// of (s, a). The states are encoded once, when it is made.
pub struct Scorer<'a> {
    net: &'a QNet,
    /// [N, H1], or [4 N, H1] with the mirror average ([`mirror_encode`])
    enc: Tensor<2>,
    mirror_average: bool,
}

impl<'a> Scorer<'a> {
    /// obs [N, 4, H, W], t [N] (normalised timestep).
    pub fn new(net: &'a QNet, obs: Tensor<4>, t: Tensor<1>, mirror_average: bool) -> Self {
        let enc = if mirror_average {
            mirror_encode(net, obs, t)
        } else {
            net.encode(obs, t)
        };
        Scorer {
            net,
            enc,
            mirror_average,
        }
    }

    /// Candidates [N, K, 4] -> logits [N, K].
    pub fn score(&self, x: Tensor<3>) -> Tensor<2> {
        if self.mirror_average {
            mirror_mean_logits(self.net, &self.enc, x)
        } else {
            self.net.head(self.enc.clone(), x)
        }
    }
}

/// The encodings of the four mirrors of each state (codes 0..4 of
/// [`super::augment::mirror_pixel`], code-major): obs [N, 4, H, W], t [N] -> [4 N, H1].
pub fn mirror_encode(net: &QNet, obs: Tensor<4>, t: Tensor<1>) -> Tensor<2> {
    let views = vec![
        obs.clone(),
        obs.clone().flip([3]), // code 1: columns
        obs.clone().flip([2]), // code 2: rows
        obs.flip([2, 3]),      // code 3: both
    ];
    net.encode(Tensor::cat(views, 0), Tensor::cat(vec![t; 4], 0)) // [4 N, H1]
}

/// The mean logit over the four mirrors of (s, a): `enc` [4 N, H1] from [`mirror_encode`],
/// candidates `x` [N, P, 4] -> [N, P]. One head pass over all 4 N P pairs.
pub fn mirror_mean_logits(net: &QNet, enc: &Tensor<2>, x: Tensor<3>) -> Tensor<2> {
    let [n, p, _] = x.dims();
    let dev = x.device();
    let signs: Vec<f32> = (0..4u8)
        .flat_map(|c| super::augment::mirror_action([1.0; 4], c))
        .collect();
    let signs = upload::<4>(TensorData::new(signs, [4, 1, 1, 4]), &dev);
    let x4 = x.unsqueeze_dim::<4>(0).expand([4, n, p, 4]) * signs.expand([4, n, p, 4]); // [4, N, P, 4]
    net.head(enc.clone(), x4.reshape([4 * n, p, 4])) // [4 N, P]
        .reshape([4, n, p])
        .mean_dim(0)
        .reshape([n, p])
}

/// A Q-network's greedy policy (`net` in eval mode, on `dev`, which on the GPU path must
/// be the burn device of the simulator's own context).
///
/// The search at timestep t of env e is keyed by (seed ^ t << 40, id_base + e), with
/// `id_base` the env's global id base (`None`: the simulator's `env_base`), so an env's
/// trajectory does not depend on the batch it runs in (up to floating-point differences
/// between batch sizes).
pub struct Greedy<'a> {
    pub net: &'a QNet,
    pub maxi: &'a Maximizer,
    pub dev: &'a Device,
    pub seed: u64,
    /// First search id (see above). Evaluation uses 0, as it always has, so that evaluation
    /// figures stay comparable with earlier runs; collection uses the trajectory ids.
    pub id_base: Option<u32>,
    /// The checkpoint it was loaded from, if any (recorded by collection).
    pub checkpoint: Option<&'a std::path::Path>,
    /// Score by the mean over the four mirrors ([`Scorer`]; `act.mirror_average`).
    pub mirror_average: bool,
    /// On the CPU path, search only for the envs whose episode still runs (a finished env
    /// without auto-reset is idle and ignores its action): an evaluation's episodes end at
    /// about 5 of their 15 steps, so most of a full-batch search is wasted. The searches are
    /// keyed by env id, so each env gets the same action either way, up to floating-point
    /// differences between batch sizes (tests/learner.rs measures them: none). The GPU path
    /// always searches the whole batch, which needs no host read of the states.
    pub skip_idle: bool,
}

impl ActionSource for Greedy<'_> {
    fn policy_name(&self) -> String {
        "learned".into()
    }

    fn origin(&self) -> Option<String> {
        self.checkpoint.map(|p| p.display().to_string())
    }

    fn step(&self, sim: &mut AnySim, t: u32, keep: bool) -> Result<Option<Vec<[f32; 4]>>> {
        let p = sim.params();
        let (n, t_max) = (p.num_envs as usize, p.t_max);
        let base = self.id_base.unwrap_or(p.env_base);
        let ids: Vec<u32> = (0..n as u32).map(|i| base.wrapping_add(i)).collect();
        if self.skip_idle
            && let AnySim::Cpu(c) = sim
            && c.states.iter().any(|s| s.flags & FLAG_IDLE != 0)
        {
            return self.step_running(c, &ids, t, keep);
        }
        let obs = sim_obs(sim, self.dev)?;
        let tt = Tensor::<1>::full([n], t as f32 / t_max as f32, self.dev);
        let s = Scorer::new(self.net, obs, tt, self.mirror_average);
        let a = self
            .maxi
            .search(self.seed ^ ((t as u64) << 40), &ids, self.dev, |x| {
                s.score(x)
            })
            .action; // [N, 4]
        step_with(sim, a, self.dev, keep)
    }
}

impl Greedy<'_> {
    /// [`Greedy::step`] on the CPU path searching only the running envs (`skip_idle`): their
    /// observations gathered into one batch [M, 4, H, W], each searched under its own id;
    /// an idle env is given the zero action, which it ignores.
    fn step_running(
        &self,
        c: &mut crate::sim::cpu::CpuSim,
        ids: &[u32],
        t: u32,
        keep: bool,
    ) -> Result<Option<Vec<[f32; 4]>>> {
        let p = c.params;
        let (res, t_max) = (p.resolution as usize, p.t_max);
        let per = 4 * res * res;
        let running: Vec<usize> = (0..ids.len())
            .filter(|&i| c.states[i].flags & FLAG_IDLE == 0)
            .collect();
        let mut actions = vec![[0.0f32; 4]; ids.len()];
        if !running.is_empty() {
            let m = running.len();
            let obs: Vec<f32> = running
                .iter()
                .flat_map(|&i| c.obs[i * per..(i + 1) * per].iter().copied())
                .collect();
            let obs = upload::<4>(TensorData::new(obs, [m, 4, res, res]), self.dev);
            let tt = Tensor::<1>::full([m], t as f32 / t_max as f32, self.dev);
            let s = Scorer::new(self.net, obs, tt, self.mirror_average);
            let run_ids: Vec<u32> = running.iter().map(|&i| ids[i]).collect();
            let a: Vec<f32> = read(
                self.maxi
                    .search(self.seed ^ ((t as u64) << 40), &run_ids, self.dev, |x| {
                        s.score(x)
                    })
                    .action, // [M, 4]
            )
            .try_into_vec::<f32>()
            .map_err(|e| Error::Other(format!("{e:?}")))?;
            for (k, &i) in running.iter().enumerate() {
                actions[i].copy_from_slice(&a[4 * k..4 * k + 4]);
            }
        }
        c.step(&actions);
        Ok(keep.then_some(actions))
    }
}

/// The simulator's observation tensor [N, 4, H, W] on `dev` (device-resident on the GPU path).
pub fn sim_obs(sim: &AnySim, dev: &Device) -> Result<Tensor<4>> {
    let p = sim.params();
    let (n, res) = (p.num_envs as usize, p.resolution as usize);
    match sim {
        AnySim::Gpu(g) => obs_tensor(g, dev),
        AnySim::Cpu(c) => Ok(upload::<4>(
            TensorData::new(c.obs.clone(), [n, 4, res, res]),
            dev,
        )),
    }
}

/// Step `sim` with `a` [N, 4]: on the device on the GPU path. With `keep`, the actions in
/// host memory.
pub fn step_with(
    sim: &mut AnySim,
    a: Tensor<2>,
    dev: &Device,
    keep: bool,
) -> Result<Option<Vec<[f32; 4]>>> {
    let host = |a: Tensor<2>| -> Result<Vec<[f32; 4]>> {
        let v: Vec<f32> = read(a)
            .try_into_vec::<f32>()
            .map_err(|e| Error::Other(format!("{e:?}")))?;
        Ok(v.chunks(4).map(|c| [c[0], c[1], c[2], c[3]]).collect())
    };
    match sim {
        AnySim::Gpu(g) => {
            actions_into_sim(g, &a, dev)?;
            g.step_device();
            if keep {
                g.read_actions().map(Some)
            } else {
                Ok(None)
            }
        }
        AnySim::Cpu(c) => {
            let v = host(a)?;
            c.step(&v);
            Ok(keep.then_some(v))
        }
    }
}
