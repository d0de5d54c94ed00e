//! The offline dataset format (see `docs/dataset-format.md`): safetensors shards of
//! whole trajectories plus a `manifest.json`; a memory-mapped reader that samples uniform
//! minibatches of transitions (s, a, r, s', done, t); dataset statistics.

use crate::error::{Error, Result};
use crate::io::write_atomic;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::mem::MaybeUninit;
use std::path::{Path, PathBuf};

/// The shard format this build writes. 2: `terminated` and `truncated` beside `done`.
/// 1 (read): `done` only, read as terminated with nothing truncated.
pub const FORMAT_VERSION: u32 = 2;
/// The oldest shard format this build reads.
pub const FORMAT_VERSION_MIN: u32 = 1;
pub const MANIFEST: &str = "manifest.json";

/// Trajectories of one shard, in the order they are stored.
#[derive(Clone, Debug, Default)]
pub struct ShardData {
    pub resolution: u32,
    /// [T, 3, H, W] u8
    pub obs_rgb: Vec<u8>,
    /// [T, H, W] u16
    pub obs_depth: Vec<u16>,
    /// [T, 4]
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    /// 1 on the last step of a trajectory: `terminated | truncated`.
    pub done: Vec<u8>,
    /// 1 where the gripper closed on its own trigger (grasp height, palm contact).
    pub terminated: Vec<u8>,
    /// 1 where the step limit ended the episode (`StepInfo::truncated`).
    pub truncated: Vec<u8>,
    pub timestep: Vec<i32>,
    /// Global trajectory id of each transition.
    pub episode: Vec<i64>,
    /// [K, 3, H, W] u8 / [K, H, W] u16: the observation after each trajectory's last step.
    pub final_rgb: Vec<u8>,
    pub final_depth: Vec<u16>,
    pub traj_id: Vec<i64>,
    pub traj_start: Vec<i64>,
    pub traj_len: Vec<i32>,
    pub success: Vec<u8>,
}

impl ShardData {
    pub fn transitions(&self) -> usize {
        self.reward.len()
    }
    pub fn trajectories(&self) -> usize {
        self.traj_id.len()
    }

    /// Serialise to safetensors bytes (deterministic: tensors sorted by the format).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let r = self.resolution as usize;
        let t = self.transitions();
        let k = self.trajectories();
        let data: [Vec<u8>; 15] = [
            self.obs_rgb.clone(),
            bytemuck::cast_slice(&self.obs_depth).to_vec(),
            bytemuck::cast_slice(&self.action).to_vec(),
            bytemuck::cast_slice(&self.reward).to_vec(),
            self.done.clone(),
            self.terminated.clone(),
            self.truncated.clone(),
            bytemuck::cast_slice(&self.timestep).to_vec(),
            bytemuck::cast_slice(&self.episode).to_vec(),
            self.final_rgb.clone(),
            bytemuck::cast_slice(&self.final_depth).to_vec(),
            bytemuck::cast_slice(&self.traj_id).to_vec(),
            bytemuck::cast_slice(&self.traj_start).to_vec(),
            bytemuck::cast_slice(&self.traj_len).to_vec(),
            self.success.clone(),
        ];
        let tensors: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = schema(t, k, r, FORMAT_VERSION)
            .into_iter()
            .zip(data)
            .map(|((n, d, sh), bytes)| (n, d, sh, bytes))
            .collect();
        let views: Vec<(String, TensorView)> = tensors
            .iter()
            .map(|(n, d, s, bytes)| {
                TensorView::new(*d, s.clone(), bytes)
                    .map(|v| (n.to_string(), v))
                    .map_err(|e| Error::Other(format!("shard tensor {n}: {e}")))
            })
            .collect::<Result<_>>()?;
        // One key only: safetensors writes metadata from a HashMap, whose order is random.
        let mut meta = std::collections::HashMap::new();
        meta.insert("format".to_string(), format!("grasplab/{FORMAT_VERSION}"));
        safetensors::serialize(views, Some(meta))
            .map_err(|e| Error::Other(format!("safetensors: {e}")))
    }
}

/// The tensors of a shard of format `version`, in order: (name, dtype, shape) for T
/// transitions, K trajectories and resolution r. Written by [`ShardData::to_bytes`], checked
/// on read.
fn schema(t: usize, k: usize, r: usize, version: u32) -> Vec<(&'static str, Dtype, Vec<usize>)> {
    let mut v = vec![
        ("obs_rgb", Dtype::U8, vec![t, 3, r, r]),
        ("obs_depth", Dtype::U16, vec![t, r, r]),
        ("action", Dtype::F32, vec![t, 4]),
        ("reward", Dtype::F32, vec![t]),
        ("done", Dtype::U8, vec![t]),
        ("timestep", Dtype::I32, vec![t]),
        ("episode", Dtype::I64, vec![t]),
        ("final_rgb", Dtype::U8, vec![k, 3, r, r]),
        ("final_depth", Dtype::U16, vec![k, r, r]),
        ("traj_id", Dtype::I64, vec![k]),
        ("traj_start", Dtype::I64, vec![k]),
        ("traj_len", Dtype::I32, vec![k]),
        ("success", Dtype::U8, vec![k]),
    ];
    if version >= 2 {
        v.insert(5, ("terminated", Dtype::U8, vec![t]));
        v.insert(6, ("truncated", Dtype::U8, vec![t]));
    }
    v
}

/// One shard's entry in the manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardEntry {
    pub file: String,
    pub index: u32,
    pub first_trajectory: u64,
    pub trajectories: u64,
    pub transitions: u64,
    pub successes: u64,
    pub bytes: u64,
    /// CRC-32 (IEEE) of the whole file, lower-case hex.
    pub crc32: String,
}

/// What a dataset is (`manifest.json`'s `spec`, also `spec.json`): equal for every part of
/// one dataset except `part`. Written with its keys sorted, as the untyped JSON it replaces.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    pub format: String,
    pub format_version: u32,
    /// The simulator that collected it. Specs written before `sim.action_frame` existed
    /// read as world-frame.
    #[serde(deserialize_with = "sim_compat")]
    pub sim: crate::config::SimConfig,
    /// The behaviour policy ("uniform", "random", "expert", "mixed"), or "learned".
    pub policy: String,
    pub policy_cfg: crate::sim::PolicyConfig,
    pub trajectories: u64,
    pub shard_trajectories: u32,
    pub seed: u64,
    /// "all", or "k/n" for one worker's part.
    pub part: String,
    /// The checkpoint a learned policy was loaded from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learned_checkpoint: Option<String>,
    /// The simulator semantics it was collected under (`sim::SIM_SEMANTICS`); a spec
    /// written before the field existed is version 1. Data of two versions never mix:
    /// merge, train and eval refuse a dataset of another version.
    #[serde(default = "semantics_v1")]
    pub sim_semantics: u32,
}

fn semantics_v1() -> u32 {
    1
}

fn sim_compat<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<crate::config::SimConfig, D::Error> {
    let v = serde_json::Value::deserialize(d)?;
    crate::config::sim_from_spec(&v).map_err(serde::de::Error::custom)
}

/// Serialise through a JSON value, whose maps are sorted: the bytes the untyped spec had.
fn sorted<S: serde::Serializer>(spec: &DatasetSpec, s: S) -> std::result::Result<S::Ok, S::Error> {
    serde_json::to_value(spec)
        .map_err(serde::ser::Error::custom)?
        .serialize(s)
}

impl DatasetSpec {
    /// Refuse data collected under other simulator semantics than this build's.
    pub fn check_semantics(&self, dir: &Path) -> Result<()> {
        let now = crate::sim::model::SIM_SEMANTICS;
        if self.sim_semantics != now {
            return Err(Error::Mismatch {
                path: dir.to_path_buf(),
                what: "the simulator semantics version",
                found: format!("v{}", self.sim_semantics),
                expected: format!("v{now}"),
                hint: "its episodes follow other rules (docs/sim-model.md, Versions); collect it again with this build",
            });
        }
        Ok(())
    }

    /// The behaviour policy, where the data came from one.
    pub fn behaviour_policy(&self) -> Option<crate::sim::PolicyKind> {
        serde_json::from_value(serde_json::Value::from(self.policy.clone())).ok()
    }

    /// `spec.json`'s text.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(&serde_json::to_value(self).expect("json")).expect("json")
    }
}

/// `manifest.json` of a dataset (or of one `--shard k/n` part).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    /// What was collected: identical for all parts of one dataset (but `part`).
    #[serde(serialize_with = "sorted")]
    pub spec: DatasetSpec,
    /// Which parts this manifest covers ("all" or "k/n", or "merged").
    pub part: String,
    pub total_shards: u32,
    pub shards: Vec<ShardEntry>,
    pub trajectories: u64,
    pub transitions: u64,
    pub device: String,
}

/// CRC-32 of a dataset's `manifest.json` (which holds every shard's CRC): the dataset's
/// identity in records.
pub fn manifest_crc32(dataset_dir: &Path) -> Result<String> {
    crc32_file(&dataset_dir.join("manifest.json")).map(|(crc, _)| crc)
}

pub fn crc32_file(path: &Path) -> Result<(String, u64)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    Ok((
        format!("{:08x}", crc32fast::hash(&bytes)),
        bytes.len() as u64,
    ))
}

impl Manifest {
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST);
        if !dir.is_dir() {
            return Err(Error::NoDataset {
                path: dir.to_path_buf(),
            });
        }
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let m: Manifest = serde_json::from_str(&text).map_err(|e| Error::Dataset {
            path: path.clone(),
            message: format!("not a grasplab manifest: {e}"),
        })?;
        if m.format != "grasplab"
            || !(FORMAT_VERSION_MIN..=FORMAT_VERSION).contains(&m.format_version)
        {
            return Err(Error::Dataset {
                path,
                message: format!(
                    "format {} v{} (this build reads grasplab v{FORMAT_VERSION_MIN}..=v{FORMAT_VERSION})",
                    m.format, m.format_version
                ),
            });
        }
        let t: u64 = m.shards.iter().map(|s| s.transitions).sum();
        if t != m.transitions {
            return Err(Error::Dataset {
                path,
                message: format!(
                    "shards hold {t} transitions but the manifest says {}",
                    m.transitions
                ),
            });
        }
        Ok(m)
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        write_atomic(
            &dir.join(MANIFEST),
            serde_json::to_string_pretty(self).expect("json").as_bytes(),
        )
    }

    /// Check every shard's size and checksum against the manifest.
    pub fn verify(&self, dir: &Path) -> Result<()> {
        for s in &self.shards {
            let p = dir.join(&s.file);
            let (crc, bytes) = crc32_file(&p)?;
            if bytes != s.bytes || crc != s.crc32 {
                return Err(Error::Checksum {
                    path: p,
                    message: format!(
                        "file has {bytes} bytes crc32 {crc}, manifest says {} bytes crc32 {} (truncated or corrupted shard)",
                        s.bytes, s.crc32
                    ),
                });
            }
        }
        Ok(())
    }
}

/// Parse and check one shard file; returns (transitions, trajectories, successes).
pub fn check_shard_file(path: &Path, resolution: u32, version: u32) -> Result<(u64, u64, u64)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| Error::Dataset {
        path: path.to_path_buf(),
        message: format!("not a readable safetensors shard: {e}"),
    })?;
    let shard = ShardView::from_tensors(&st, path, resolution, version)?;
    Ok((shard.t as u64, shard.k as u64, shard.successes))
}

struct ShardView {
    t: usize,
    k: usize,
    successes: u64,
}

impl ShardView {
    fn from_tensors(st: &SafeTensors, path: &Path, res: u32, version: u32) -> Result<Self> {
        let bad = |m: String| Error::Dataset {
            path: path.to_path_buf(),
            message: m,
        };
        let get = |n: &str| st.tensor(n).map_err(|e| bad(format!("tensor `{n}`: {e}")));
        let r = res as usize;
        let reward = get("reward")?;
        let t = reward.shape()[0];
        let traj = get("traj_id")?;
        let k = traj.shape()[0];
        for (n, d, s) in schema(t, k, r, version) {
            let v = get(n)?;
            if v.dtype() != d || v.shape() != s.as_slice() {
                return Err(bad(format!(
                    "tensor `{n}` is {:?} {:?}, expected {d:?} {s:?}",
                    v.dtype(),
                    v.shape()
                )));
            }
        }
        // values a learner would silently train on: non-finite actions, rewards and flags
        // other than 0 or 1
        let f32s = |n: &str| -> Result<Vec<f32>> {
            Ok(get(n)?
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect())
        };
        if let Some(i) = f32s("action")?.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!(
                "tensor `action` holds a non-finite value at transition {}, component {}",
                i / 4,
                i % 4
            )));
        }
        if let Some((i, v)) = f32s("reward")?
            .iter()
            .enumerate()
            .find(|(_, v)| **v != 0.0 && **v != 1.0)
        {
            return Err(bad(format!(
                "tensor `reward` is {v} at transition {i} (rewards are 0 or 1)"
            )));
        }
        let flags: &[&str] = if version >= 2 {
            &["done", "terminated", "truncated", "success"]
        } else {
            &["done", "success"]
        };
        for &n in flags {
            if let Some(i) = get(n)?.data().iter().position(|&b| b > 1) {
                return Err(bad(format!("tensor `{n}` is not 0 or 1 at index {i}")));
            }
        }
        if version >= 2 {
            let (d, te, tr) = (get("done")?, get("terminated")?, get("truncated")?);
            let bad_at = (0..t).find(|&i| {
                let (d, te, tr) = (d.data()[i], te.data()[i], tr.data()[i]);
                d != (te | tr) || te & tr == 1
            });
            if let Some(i) = bad_at {
                return Err(bad(format!(
                    "transition {i}: `done` must be `terminated` or `truncated`, never both"
                )));
            }
        }
        let successes = get("success")?.data().iter().map(|&b| b as u64).sum();
        Ok(ShardView { t, k, successes })
    }
}

/// A minibatch of transitions on the host. Images as f32 [B, 4, H, W] in [0, 1].
#[derive(Clone, Debug, Default)]
pub struct Batch {
    pub size: usize,
    pub resolution: u32,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub done: Vec<f32>,
    pub timestep: Vec<f32>,
    /// Steps of the episode after this one (0 on its final step).
    pub steps_left: Vec<f32>,
    /// The episode's final reward (1 for a grasp, else 0); with `steps_left` it gives the
    /// Monte-Carlo return gamma^steps_left * outcome (the simulator rewards only the last step).
    pub outcome: Vec<f32>,
}

#[cfg(feature = "learner")]
/// A minibatch as burn tensors on `dev` (the learner's input).
#[derive(Clone)]
pub struct BatchTensors {
    /// [B, 4, H, W]
    pub obs: burn::tensor::Tensor<4>,
    /// [B, 4]
    pub action: burn::tensor::Tensor<2>,
    /// [B]
    pub reward: burn::tensor::Tensor<1>,
    /// [B, 4, H, W]
    pub next_obs: burn::tensor::Tensor<4>,
    /// [B]
    pub done: burn::tensor::Tensor<1>,
    /// [B]
    pub timestep: burn::tensor::Tensor<1>,
    /// [B]
    pub steps_left: burn::tensor::Tensor<1>,
    /// [B]
    pub outcome: burn::tensor::Tensor<1>,
}

impl Batch {
    #[cfg(feature = "learner")]
    /// Upload to the device without copying the host vectors first.
    pub fn into_tensors(self, dev: &burn::tensor::Device) -> BatchTensors {
        use crate::learner::transfer::upload;
        use burn::tensor::TensorData;
        let b = self.size;
        let r = self.resolution as usize;
        let t4 = |v: Vec<f32>| upload::<4>(TensorData::new(v, [b, 4, r, r]), dev);
        let t1 = |v: Vec<f32>| upload::<1>(TensorData::new(v, [b]), dev);
        BatchTensors {
            obs: t4(self.obs),
            action: upload::<2>(TensorData::new(self.action, [b, 4]), dev),
            reward: t1(self.reward),
            next_obs: t4(self.next_obs),
            done: t1(self.done),
            timestep: t1(self.timestep),
            steps_left: t1(self.steps_left),
            outcome: t1(self.outcome),
        }
    }

    #[cfg(feature = "learner")]
    /// Upload to the device (asynchronous uploads; no host read).
    pub fn to_tensors(&self, dev: &burn::tensor::Device) -> BatchTensors {
        use crate::learner::transfer::upload;
        use burn::tensor::TensorData;
        let b = self.size;
        let r = self.resolution as usize;
        let t4 = |v: &Vec<f32>| upload::<4>(TensorData::new(v.clone(), [b, 4, r, r]), dev);
        let t1 = |v: &Vec<f32>| upload::<1>(TensorData::new(v.clone(), [b]), dev);
        BatchTensors {
            obs: t4(&self.obs),
            action: upload::<2>(TensorData::new(self.action.clone(), [b, 4]), dev),
            reward: t1(&self.reward),
            next_obs: t4(&self.next_obs),
            done: t1(&self.done),
            timestep: t1(&self.timestep),
            steps_left: t1(&self.steps_left),
            outcome: t1(&self.outcome),
        }
    }
}

/// Memory-mapped reader over all shards of a dataset.
pub struct DatasetReader {
    pub dir: PathBuf,
    pub manifest: Manifest,
    /// The simulator settings of the collection (typed `spec.sim`; an old spec without
    /// `action_frame` reads as "world").
    pub sim: crate::config::SimConfig,
    pub resolution: u32,
    maps: Vec<memmap2::Mmap>,
    /// per shard: tensor name -> byte range inside its map (parsed once at open)
    ranges: Vec<std::collections::HashMap<String, (usize, usize)>>,
    /// cumulative transition counts, for global index -> (shard, local)
    starts: Vec<u64>,
}

impl DatasetReader {
    /// Open a dataset: manifest, checksums, shard headers, and the value checks of the small
    /// tensors (actions, rewards, flags). The images are not loaded into memory.
    pub fn open(dir: &Path) -> Result<Self> {
        let manifest = Manifest::load(dir)?;
        manifest.spec.check_semantics(dir)?;
        if manifest.format_version < 2 {
            eprintln!(
                "note: {}: dataset format v{}: no terminated / truncated flags; its one `done` flag is read as before (every end counts as terminated)",
                dir.display(),
                manifest.format_version
            );
        }
        manifest.verify(dir)?;
        let sim = manifest.spec.sim.clone();
        sim.validate()?;
        let resolution = sim.resolution;
        let mut maps = Vec::new();
        let mut ranges = Vec::new();
        let mut starts = vec![0u64];
        for s in &manifest.shards {
            let p = dir.join(&s.file);
            let f = std::fs::File::open(&p).map_err(|e| Error::io(&p, e))?;
            // SAFETY: shards are immutable once renamed into place; the map is read-only.
            let m = unsafe { memmap2::Mmap::map(&f) }.map_err(|e| Error::io(&p, e))?;
            let st = SafeTensors::deserialize(&m).map_err(|e| Error::Dataset {
                path: p.clone(),
                message: format!("not a readable safetensors shard: {e}"),
            })?;
            let v = ShardView::from_tensors(&st, &p, resolution, manifest.format_version)?;
            if v.t as u64 != s.transitions {
                return Err(Error::Dataset {
                    path: p,
                    message: format!(
                        "shard holds {} transitions, manifest says {}",
                        v.t, s.transitions
                    ),
                });
            }
            let base = m.as_ptr() as usize;
            let ranges_s = st
                .tensors()
                .into_iter()
                .map(|(n, t)| {
                    let start = t.data().as_ptr() as usize - base;
                    (n, (start, start + t.data().len()))
                })
                .collect();
            drop(st);
            ranges.push(ranges_s);
            maps.push(m);
            starts.push(starts.last().unwrap() + s.transitions);
        }
        Ok(DatasetReader {
            dir: dir.to_path_buf(),
            manifest,
            sim,
            resolution,
            maps,
            ranges,
            starts,
        })
    }

    pub fn len(&self) -> u64 {
        *self.starts.last().unwrap()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn bytes(&self, s: usize, name: &str) -> &[u8] {
        match self.ranges[s].get(name) {
            Some(&(a, b)) => &self.maps[s][a..b],
            None => &[],
        }
    }

    fn locate(&self, i: u64) -> (usize, usize) {
        let s = self.starts.partition_point(|&x| x <= i) - 1;
        (s, (i - self.starts[s]) as usize)
    }

    /// Gather transitions by global index into a host batch.
    pub fn gather(&self, idx: &[u64]) -> Batch {
        self.gather_nstep(idx, 1, 1.0)
    }

    /// [`DatasetReader::gather`] with n-step transitions: `reward` is the discounted sum
    /// sum_{k < m} gamma^k r_{t+k} over the m = min(n, steps left + 1) steps that remain,
    /// `done` is set where the episode ends within those n steps (its `next_obs` is then the
    /// final frame), and otherwise `next_obs` is s_{t+n}. n = 1 is the one-step batch.
    pub fn gather_nstep(&self, idx: &[u64], nstep: usize, gamma: f32) -> Batch {
        let nstep = nstep.max(1);
        let r = self.resolution as usize;
        let hw = r * r;
        let b = idx.len();
        // obs and next_obs are written whole below (every image's 4 planes), so they start
        // uninitialised: zeroing 2 x 4 MiB a batch cost a memset pass per step.
        let mut obs: Vec<f32> = Vec::with_capacity(b * 4 * hw);
        let mut next_obs: Vec<f32> = Vec::with_capacity(b * 4 * hw);
        let mut out = Batch {
            size: b,
            resolution: self.resolution,
            obs: Vec::new(),
            next_obs: Vec::new(),
            action: vec![0.0; b * 4],
            reward: vec![0.0; b],
            done: vec![0.0; b],
            timestep: vec![0.0; b],
            steps_left: vec![0.0; b],
            outcome: vec![0.0; b],
        };
        // writes all 4 hw elements of `dst` (3 hw of `rgb` and hw pairs of `depth`)
        let put = |dst: &mut [MaybeUninit<f32>], rgb: &[u8], depth: &[u8]| {
            assert!(rgb.len() == 3 * hw && depth.len() == 2 * hw && dst.len() == 4 * hw);
            for (d, &v) in dst[..3 * hw].iter_mut().zip(rgb) {
                d.write(v as f32 / 255.0);
            }
            for (j, d) in dst[3 * hw..4 * hw].iter_mut().enumerate() {
                d.write(u16::from_le_bytes([depth[2 * j], depth[2 * j + 1]]) as f32 / 65535.0);
            }
        };
        let (obs_buf, next_buf) = (
            &mut obs.spare_capacity_mut()[..b * 4 * hw],
            &mut next_obs.spare_capacity_mut()[..b * 4 * hw],
        );
        for (n, &gi) in idx.iter().enumerate() {
            let (s, li) = self.locate(gi);
            let rgb = self.bytes(s, "obs_rgb");
            let depth = self.bytes(s, "obs_depth");
            let f32_at = |name: &str, k: usize| {
                let d = self.bytes(s, name);
                f32::from_le_bytes([d[4 * k], d[4 * k + 1], d[4 * k + 2], d[4 * k + 3]])
            };
            put(
                &mut obs_buf[n * 4 * hw..(n + 1) * 4 * hw],
                &rgb[li * 3 * hw..(li + 1) * 3 * hw],
                &depth[li * 2 * hw..(li + 1) * 2 * hw],
            );
            for c in 0..4 {
                out.action[n * 4 + c] = f32_at("action", li * 4 + c);
            }
            let ep = self.bytes(s, "episode");
            let id = i64::from_le_bytes(ep[8 * li..8 * li + 8].try_into().unwrap());
            let k = (id as u64 - self.manifest.shards[s].first_trajectory) as usize;
            let i64_at = |name: &str| {
                let d = self.bytes(s, name);
                i64::from_le_bytes(d[8 * k..8 * k + 8].try_into().unwrap())
            };
            let len = {
                let d = self.bytes(s, "traj_len");
                i32::from_le_bytes(d[4 * k..4 * k + 4].try_into().unwrap()) as i64
            };
            let end = i64_at("traj_start") + len; // one past the episode's last transition
            let steps_left = (end - 1 - li as i64).max(0) as usize;
            out.steps_left[n] = steps_left as f32;
            out.outcome[n] = f32_at("reward", (end - 1).max(0) as usize);
            let m = nstep.min(steps_left + 1);
            out.reward[n] = (0..m)
                .map(|j| gamma.powi(j as i32) * f32_at("reward", li + j))
                .sum();
            // the stored flag for one step; for n steps, whether the episode ends within them
            let done = if nstep == 1 {
                self.bytes(s, "done")[li]
            } else {
                (steps_left < nstep) as u8
            };
            out.done[n] = done as f32;
            let ts = self.bytes(s, "timestep");
            out.timestep[n] =
                i32::from_le_bytes([ts[4 * li], ts[4 * li + 1], ts[4 * li + 2], ts[4 * li + 3]])
                    as f32;
            let dst = &mut next_buf[n * 4 * hw..(n + 1) * 4 * hw];
            if done != 0 {
                let frgb = self.bytes(s, "final_rgb");
                let fdep = self.bytes(s, "final_depth");
                put(
                    dst,
                    &frgb[k * 3 * hw..(k + 1) * 3 * hw],
                    &fdep[k * 2 * hw..(k + 1) * 2 * hw],
                );
            } else {
                let j = li + nstep;
                put(
                    dst,
                    &rgb[j * 3 * hw..(j + 1) * 3 * hw],
                    &depth[j * 2 * hw..(j + 1) * 2 * hw],
                );
            }
        }
        // SAFETY: every image n in 0..b wrote its 4 hw elements of both buffers (`put`
        // writes all of `dst` or panics, and then these lengths are never set).
        unsafe {
            obs.set_len(b * 4 * hw);
            next_obs.set_len(b * 4 * hw);
        }
        out.obs = obs;
        out.next_obs = next_obs;
        out
    }

    /// A uniform minibatch of `b` transitions drawn with `rng`.
    pub fn sample(&self, b: usize, rng: &mut impl rand::Rng) -> Batch {
        self.sample_nstep(b, 1, 1.0, rng)
    }

    /// [`DatasetReader::sample`] of n-step transitions ([`DatasetReader::gather_nstep`]).
    pub fn sample_nstep(
        &self,
        b: usize,
        nstep: usize,
        gamma: f32,
        rng: &mut impl rand::Rng,
    ) -> Batch {
        let n = self.len();
        let idx: Vec<u64> = (0..b).map(|_| rng.random_range(0..n)).collect();
        self.gather_nstep(&idx, nstep, gamma)
    }

    /// Every trajectory of shard `s` whole, packed as stored: (id, RGB frames
    /// [T + 1, 3, H, W] with the final frame last, depth frames [T + 1, H, W], actions [T],
    /// rewards [T], success).
    #[allow(clippy::type_complexity)]
    pub fn shard_trajectories(
        &self,
        s: usize,
    ) -> Vec<(i64, Vec<u8>, Vec<u16>, Vec<[f32; 4]>, Vec<f32>, bool)> {
        let hw = (self.resolution * self.resolution) as usize;
        let ids: Vec<i64> = bytemuck::pod_collect_to_vec(self.bytes(s, "traj_id"));
        let starts: Vec<i64> = bytemuck::pod_collect_to_vec(self.bytes(s, "traj_start"));
        let lens: Vec<i32> = bytemuck::pod_collect_to_vec(self.bytes(s, "traj_len"));
        let succ = self.bytes(s, "success");
        let (rgb, depth) = (self.bytes(s, "obs_rgb"), self.bytes(s, "obs_depth"));
        let (frgb, fdep) = (self.bytes(s, "final_rgb"), self.bytes(s, "final_depth"));
        let act: Vec<f32> = bytemuck::pod_collect_to_vec(self.bytes(s, "action"));
        let rew: Vec<f32> = bytemuck::pod_collect_to_vec(self.bytes(s, "reward"));
        (0..ids.len())
            .map(|k| {
                let (a, n) = (starts[k] as usize, lens[k] as usize);
                let mut r = rgb[a * 3 * hw..(a + n) * 3 * hw].to_vec();
                r.extend_from_slice(&frgb[k * 3 * hw..(k + 1) * 3 * hw]);
                let mut d: Vec<u16> =
                    bytemuck::pod_collect_to_vec(&depth[a * 2 * hw..(a + n) * 2 * hw]);
                d.extend(bytemuck::pod_collect_to_vec::<u8, u16>(
                    &fdep[k * 2 * hw..(k + 1) * 2 * hw],
                ));
                let acts = act[a * 4..(a + n) * 4]
                    .chunks(4)
                    .map(|c| [c[0], c[1], c[2], c[3]])
                    .collect();
                (ids[k], r, d, acts, rew[a..a + n].to_vec(), succ[k] != 0)
            })
            .collect()
    }

    /// Number of shards.
    pub fn shards(&self) -> usize {
        self.maps.len()
    }

    /// Per-trajectory records (id, length, success) of every shard.
    pub fn trajectories(&self) -> Vec<(i64, i32, u8)> {
        let mut out = Vec::new();
        for s in 0..self.maps.len() {
            let ids: Vec<i64> = bytemuck::pod_collect_to_vec(self.bytes(s, "traj_id"));
            let lens: Vec<i32> = bytemuck::pod_collect_to_vec(self.bytes(s, "traj_len"));
            let succ = self.bytes(s, "success");
            for k in 0..ids.len() {
                out.push((ids[k], lens[k], succ[k]));
            }
        }
        out
    }

    /// All actions [T, 4] and rewards [T] (for statistics).
    pub fn actions_rewards(&self) -> (Vec<f32>, Vec<f32>) {
        let (mut a, mut r) = (Vec::new(), Vec::new());
        for s in 0..self.maps.len() {
            a.extend(bytemuck::pod_collect_to_vec::<u8, f32>(
                self.bytes(s, "action"),
            ));
            r.extend(bytemuck::pod_collect_to_vec::<u8, f32>(
                self.bytes(s, "reward"),
            ));
        }
        (a, r)
    }

    /// Frames [4, H, W] f32 of trajectory `k` of shard `s`: its observations then the final one.
    pub fn trajectory_frames(&self, s: usize, k: usize) -> Vec<f32> {
        let hw = (self.resolution * self.resolution) as usize;
        let starts: Vec<i64> = bytemuck::pod_collect_to_vec(self.bytes(s, "traj_start"));
        let lens: Vec<i32> = bytemuck::pod_collect_to_vec(self.bytes(s, "traj_len"));
        let rgb = self.bytes(s, "obs_rgb");
        let depth = self.bytes(s, "obs_depth");
        let mut out = Vec::new();
        let mut push = |rgb: &[u8], depth: &[u8]| {
            out.extend(rgb.iter().map(|&v| v as f32 / 255.0));
            out.extend(
                (0..hw)
                    .map(|j| u16::from_le_bytes([depth[2 * j], depth[2 * j + 1]]) as f32 / 65535.0),
            );
        };
        for i in starts[k] as usize..(starts[k] + lens[k] as i64) as usize {
            push(
                &rgb[i * 3 * hw..(i + 1) * 3 * hw],
                &depth[i * 2 * hw..(i + 1) * 2 * hw],
            );
        }
        let frgb = self.bytes(s, "final_rgb");
        let fdep = self.bytes(s, "final_depth");
        push(
            &frgb[k * 3 * hw..(k + 1) * 3 * hw],
            &fdep[k * 2 * hw..(k + 1) * 2 * hw],
        );
        out
    }

    pub fn shard_count(&self) -> usize {
        self.maps.len()
    }
}

/// `dataset stats`: the paper's Table 1 columns and more.
#[derive(Clone, Debug, Serialize)]
pub struct Stats {
    pub trajectories: u64,
    pub transitions: u64,
    pub average_trajectory_steps: f64,
    pub success_rate: f64,
    pub success_ci95: (f64, f64),
    pub reward_sum: f64,
    pub action_mean: [f64; 4],
    pub action_std: [f64; 4],
    pub bytes: u64,
    pub bytes_per_transition: f64,
    pub shards: usize,
    pub policy: String,
    pub scene: crate::config::Scene,
    pub action_frame: crate::config::ActionFrame,
    pub length_histogram: BTreeMap<i32, u64>,
    /// Trajectories that ended with the gripper's own trigger, and by the step limit
    /// (format v1: every end counts as terminated).
    pub terminated: u64,
    pub truncated: u64,
    pub format_version: u32,
}

pub fn stats(r: &DatasetReader) -> Stats {
    let trajs = r.trajectories();
    let (a, rew) = r.actions_rewards();
    let t = rew.len().max(1) as f64;
    let mut mean = [0f64; 4];
    let mut var = [0f64; 4];
    for row in a.chunks(4) {
        for c in 0..4 {
            mean[c] += row[c] as f64 / t;
        }
    }
    for row in a.chunks(4) {
        for c in 0..4 {
            var[c] += (row[c] as f64 - mean[c]).powi(2) / t;
        }
    }
    let succ: u64 = trajs.iter().map(|x| x.2 as u64).sum();
    let steps: u64 = trajs.iter().map(|x| x.1 as u64).sum();
    let mut hist = BTreeMap::new();
    for x in &trajs {
        *hist.entry(x.1).or_insert(0u64) += 1;
    }
    let bytes: u64 = r.manifest.shards.iter().map(|s| s.bytes).sum();
    let truncated: u64 = if r.manifest.format_version >= 2 {
        (0..r.shard_count())
            .map(|s| {
                r.bytes(s, "truncated")
                    .iter()
                    .map(|&b| b as u64)
                    .sum::<u64>()
            })
            .sum()
    } else {
        0
    };
    Stats {
        trajectories: trajs.len() as u64,
        transitions: rew.len() as u64,
        average_trajectory_steps: steps as f64 / trajs.len().max(1) as f64,
        success_rate: succ as f64 / trajs.len().max(1) as f64,
        success_ci95: crate::sim::wilson95(succ, trajs.len() as u64),
        reward_sum: rew.iter().map(|&v| v as f64).sum(),
        action_mean: mean,
        action_std: var.map(f64::sqrt),
        bytes,
        bytes_per_transition: bytes as f64 / t,
        shards: r.shard_count(),
        policy: r.manifest.spec.policy.clone(),
        scene: r.sim.scene,
        action_frame: r.sim.action_frame,
        length_histogram: hist,
        terminated: trajs.len() as u64 - truncated,
        truncated,
        format_version: r.manifest.format_version,
    }
}
