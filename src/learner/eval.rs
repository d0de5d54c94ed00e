//! Evaluating a Q-network policy in the simulator. On the GPU path the loop stays on the
//! device: the simulator renders into its buffer, the buffer is copied into the Q-net's
//! input tensor, the maximiser picks the actions of all envs at once, and the action
//! tensor is copied into the simulator's action buffer; the host reads only the
//! per-episode outcomes at the end.

use super::maximizer::Maximizer;
use super::qnet::QNet;
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::interop::{actions_into_sim, obs_tensor};
use crate::sim::cpu::CpuSim;
use crate::sim::gpu::GpuSim;
use crate::sim::{EpisodeStats, SimSetup};
use burn::tensor::{Device, Tensor, TensorData};
use std::sync::Arc;

/// The greedy action of `net` (maximiser over its Q) for a batch: obs [N, 4, H, W],
/// t [N] (normalised timestep) -> [N, 4].
pub fn act(
    net: &QNet,
    maxi: &Maximizer,
    seed: u64,
    obs: Tensor<4>,
    t: Tensor<1>,
    dev: &Device,
) -> Tensor<2> {
    let [n, _, _, _] = obs.dims();
    let enc = net.encode(obs, t); // [N, H1], once per state
    let ids: Vec<u32> = (0..n as u32).collect();
    maxi.search(seed, &ids, dev, |x| net.head(enc.clone(), x))
        .action
}

/// Run episode 0 of `episodes` envs (global ids from `setup.env_base`) with the greedy
/// policy. `net` must be in eval mode (`valid()`), on `dev`.
pub fn evaluate(
    net: &QNet,
    maxi: &Maximizer,
    setup: &SimSetup,
    episodes: u32,
    seed: u64,
    ctx: Option<Arc<GpuContext>>,
    dev: &Device,
) -> Result<EpisodeStats> {
    let mut s = setup.clone();
    s.auto_reset = false;
    s.render = true;
    s.validate(episodes)?;
    let t_max = s.sim.t_max;
    let n = episodes as usize;
    match ctx {
        Some(ctx) => {
            let sim = GpuSim::new(ctx, &s, episodes)?;
            for t in 0..t_max {
                let obs = obs_tensor(&sim, dev)?;
                let tt = Tensor::<1>::full([n], t as f32 / t_max as f32, dev);
                let a = act(net, maxi, seed ^ ((t as u64) << 40), obs, tt, dev);
                actions_into_sim(&sim, &a, dev)?;
                let mut enc = sim.ctx.device.create_command_encoder(&Default::default());
                sim.encode_step(&mut enc, false);
                sim.ctx.queue.submit([enc.finish()]);
            }
            Ok(EpisodeStats::from_states(&sim.read_states()?))
        }
        None => {
            let mut sim = CpuSim::new(&s, episodes);
            let res = s.sim.resolution as usize;
            for t in 0..t_max {
                let obs =
                    Tensor::<4>::from_data(TensorData::new(sim.obs.clone(), [n, 4, res, res]), dev);
                let tt = Tensor::<1>::full([n], t as f32 / t_max as f32, dev);
                let a = act(net, maxi, seed ^ ((t as u64) << 40), obs, tt, dev);
                let v: Vec<f32> = a
                    .into_data()
                    .try_into_vec::<f32>()
                    .map_err(|e| Error::Other(format!("{e:?}")))?;
                let acts: Vec<[f32; 4]> = v.chunks(4).map(|c| [c[0], c[1], c[2], c[3]]).collect();
                sim.step(&acts);
            }
            Ok(EpisodeStats::from_states(&sim.states))
        }
    }
}
