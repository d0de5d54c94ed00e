//! The replay buffer of whole trajectories that DrQ-v2 trains from (online: filled by the
//! batched simulator; offline: a dataset read whole) and that the Decision Transformer
//! samples trajectories from: n-step minibatches gathered on the host and uploaded once.

use super::transfer::upload;
use crate::dataset::DatasetReader;
use crate::error::{Error, Result};
use burn::tensor::{Device, Tensor, TensorData};

/// The n-step return from step `t` of a trajectory with `rewards` and its last step at the
/// end of the slice: (sum_{k<m} gamma^k r_{t+k}, gamma^m, whether the bootstrap state
/// s_{t+m} is terminal), with m = min(n, steps left). The target is then
/// ret + (1 - terminal) disc Q(s_{t+m}, .).
pub fn nstep_return(
    rewards: &[f32],
    t: usize,
    n: usize,
    gamma: f32,
    ends_episode: bool,
) -> (f32, f32, bool) {
    let m = n.min(rewards.len() - t);
    let mut ret = 0.0;
    let mut g = 1.0;
    for k in 0..m {
        ret += g * rewards[t + k];
        g *= gamma;
    }
    (ret, g, ends_episode && t + m == rewards.len())
}

/// One minibatch of n-step transitions, on the device.
pub struct DrqBatch {
    /// s_t [B, 4, H, W] in [0, 1].
    pub obs: Tensor<4>,
    /// a_t [B, 4].
    pub action: Tensor<2>,
    /// sum_{k<m} gamma^k r_{t+k} [B].
    pub ret: Tensor<1>,
    /// gamma^m [B].
    pub disc: Tensor<1>,
    /// 1 where the episode ends inside the window (no bootstrap) [B].
    pub terminal: Tensor<1>,
    /// s_{t+m} [B, 4, H, W].
    pub next_obs: Tensor<4>,
}

/// One trajectory in the replay buffer, packed as the dataset format packs it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trajectory {
    /// Global env id and episode of the simulator's stream.
    pub env: u32,
    pub episode: u32,
    /// RGB frames [F, 3, H, W] u8: s_0 .. s_{T-1}, then (once finished) the final s_T.
    pub rgb: Vec<u8>,
    /// Depth frames [F, H, W] u16.
    pub depth: Vec<u16>,
    /// a_t [T].
    pub actions: Vec<[f32; 4]>,
    /// r_t [T].
    pub rewards: Vec<f32>,
    pub success: bool,
}

impl Trajectory {
    pub fn len(&self) -> usize {
        self.actions.len()
    }
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
    fn frames(&self, hw: usize) -> usize {
        self.depth.len() / hw.max(1)
    }
}

/// Bytes the buffer holds per transition at image side `res` (RGB u8 + depth u16 + action
/// + reward), without the final frame each trajectory adds.
pub fn bytes_per_transition(res: usize) -> u64 {
    (res * res * (3 + 2) + 16 + 4) as u64
}

/// The replay buffer: whole finished trajectories in host memory, oldest dropped first
/// once more than `capacity` transitions are held.
#[derive(Clone, Debug, Default)]
pub struct Replay {
    pub capacity: u64,
    pub resolution: usize,
    pub trajs: std::collections::VecDeque<Trajectory>,
    /// Transitions held.
    pub transitions: u64,
    /// Trajectories ever added (including dropped ones).
    pub added: u64,
    prefix: Vec<u64>,
}

impl Replay {
    /// An empty buffer; refuses a capacity beyond the machine's available memory.
    pub fn new(capacity: u64, resolution: usize) -> Result<Self> {
        let need = capacity * bytes_per_transition(resolution);
        if let Some(avail) = available_memory()
            && need > avail
        {
            return Err(Error::invalid(
                "drqv2.replay_capacity",
                capacity,
                &format!(
                    "at most {} transitions here: {} bytes each at {resolution}x{resolution}, {} GB available",
                    avail / bytes_per_transition(resolution),
                    bytes_per_transition(resolution),
                    avail / 1_000_000_000
                ),
            ));
        }
        Ok(Replay {
            capacity,
            resolution,
            ..Default::default()
        })
    }

    pub fn push(&mut self, t: Trajectory) {
        self.transitions += t.len() as u64;
        self.added += 1;
        self.trajs.push_back(t);
        while self.transitions > self.capacity && self.trajs.len() > 1 {
            let old = self.trajs.pop_front().expect("non-empty");
            self.transitions -= old.len() as u64;
        }
        self.prefix.clear();
    }

    /// `b` n-step transitions drawn uniformly from the stream of (seed, iteration), as f32
    /// host arrays, on `dev`.
    pub fn sample(
        &mut self,
        b: usize,
        n: usize,
        gamma: f32,
        seed: u64,
        it: u64,
        dev: &Device,
    ) -> DrqBatch {
        if self.prefix.len() != self.trajs.len() {
            self.prefix.clear();
            let mut acc = 0u64;
            for t in &self.trajs {
                acc += t.len() as u64;
                self.prefix.push(acc);
            }
        }
        let r = self.resolution;
        let hw = r * r;
        let key = crate::rng::stream_key(seed ^ it.rotate_left(31), 5, 0x7e91);
        let mut obs = Vec::with_capacity(b * 4 * hw);
        let mut next = Vec::with_capacity(b * 4 * hw);
        let (mut act, mut ret, mut disc, mut term) = (
            Vec::with_capacity(b * 4),
            Vec::with_capacity(b),
            Vec::with_capacity(b),
            Vec::with_capacity(b),
        );
        let total = self.transitions.max(1);
        for i in 0..b as u32 {
            let k = ((crate::rng::draw_u32(key, 2 * i) as u64) << 32
                | crate::rng::draw_u32(key, 2 * i + 1) as u64)
                % total;
            let j = self.prefix.partition_point(|&p| p <= k);
            let start = if j == 0 { 0 } else { self.prefix[j - 1] };
            let tr = &self.trajs[j];
            let t = (k - start) as usize;
            let (g, d, end) = nstep_return(&tr.rewards, t, n, gamma, true);
            let m = n.min(tr.len() - t);
            unpack_frame(tr, t, hw, &mut obs);
            unpack_frame(tr, (t + m).min(tr.frames(hw) - 1), hw, &mut next);
            act.extend_from_slice(&tr.actions[t]);
            ret.push(g);
            disc.push(d);
            term.push(end as u8 as f32);
        }
        let t4 = |v: Vec<f32>| upload::<4>(TensorData::new(v, [b, 4, r, r]), dev);
        let t1 = |v: Vec<f32>| upload::<1>(TensorData::new(v, [b]), dev);
        DrqBatch {
            obs: t4(obs),
            action: upload::<2>(TensorData::new(act, [b, 4]), dev),
            ret: t1(ret),
            disc: t1(disc),
            terminal: t1(term),
            next_obs: t4(next),
        }
    }
}

/// Append frame `f` of `tr` as f32 [4, H, W] (RGB / 255, depth / 65535) to `out`.
fn unpack_frame(tr: &Trajectory, f: usize, hw: usize, out: &mut Vec<f32>) {
    out.extend(
        tr.rgb[f * 3 * hw..(f + 1) * 3 * hw]
            .iter()
            .map(|&v| v as f32 / 255.0),
    );
    out.extend(
        tr.depth[f * hw..(f + 1) * hw]
            .iter()
            .map(|&v| v as f32 / 65535.0),
    );
}

/// MemAvailable of /proc/meminfo in bytes, where there is one.
fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// The whole dataset as a replay buffer (every trajectory, no eviction).
pub fn replay_from_dataset(data: &DatasetReader) -> Result<Replay> {
    let res = data.resolution as usize;
    let mut r = Replay::new(data.len().max(1000), res)?;
    for s in 0..data.shards() {
        for (id, rgb, depth, actions, rewards, success) in data.shard_trajectories(s) {
            r.push(Trajectory {
                env: id as u32,
                episode: 0,
                rgb,
                depth,
                actions,
                rewards,
                success,
            });
        }
    }
    Ok(r)
}
