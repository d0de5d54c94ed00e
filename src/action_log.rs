//! The action log of a dataset: which episode each trajectory is (its (env, episode) key),
//! the actions it took, and the dataset's `manifest.json` text; nothing else. The simulator
//! and its renderer compute the same bits on every x86-64 CPU (the behaviour-policy datasets
//! are byte-identical across machine kinds), so a log re-simulates its whole dataset, frames
//! included, bit for bit (`dataset rebuild`). It exists for the learned-policy datasets: a
//! DrQ-v2 policy's actions follow the float rounding of the CPU that trained it, so that
//! CPU kind alone can collect them, but its log (16 bytes a transition, about 1.7 MB for
//! 20,000 trajectories against 620 MB of frames) remakes them anywhere.
//!
//! File: safetensors, one metadata key `manifest` (the dataset's `manifest.json`, byte for
//! byte), and the tensors
//! - `env`     u32 [K]: the global env of trajectory k;
//! - `episode` u32 [K]: its episode of that env (0 for a `collect`ed dataset);
//! - `len`     u32 [K]: its steps, each >= 1;
//! - `action`  f32 [T, 4]: every trajectory's actions in order, T = sum of `len`.

use crate::collect::{CollectOpts, CollectSpec, OwnedTrajectory, collect_with, write_dataset};
use crate::dataset::{DatasetReader, MANIFEST, Manifest};
use crate::error::{Error, Result};
use crate::io::write_atomic;
use crate::sim::AnySim;
use crate::sim::rollout::ActionSource;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use std::path::{Path, PathBuf};

/// The metadata key holding the dataset's manifest text.
const META_MANIFEST: &str = "manifest";

/// A dataset's action log (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct ActionLog {
    /// The dataset's `manifest.json`, byte for byte.
    pub manifest_text: String,
    pub manifest: Manifest,
    /// [K] global env of each trajectory.
    pub env: Vec<u32>,
    /// [K] episode of that env.
    pub episode: Vec<u32>,
    /// [K] steps of each trajectory.
    pub len: Vec<u32>,
    /// [T] actions, trajectory after trajectory.
    pub action: Vec<[f32; 4]>,
}

/// How a dataset's trajectories were made, which says how its log re-simulates it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Origin {
    /// `collect` (a behaviour policy or a learned one): trajectory k is episode 0 of env k,
    /// in batches of envs without auto-reset.
    Collected,
    /// An online run's replay buffer (`drqv2 export-replay`): any (env, episode) keys,
    /// each trajectory replayed on its own.
    Replay,
}

/// Whether the dataset of `m` was exported from an online run's replay buffer, whose
/// trajectories' keys only that run knows (`write_dataset` labels it device "replay").
pub fn is_replay_export(m: &Manifest) -> bool {
    m.device == "replay"
}

fn origin(m: &Manifest) -> Origin {
    if is_replay_export(m) {
        Origin::Replay
    } else {
        Origin::Collected
    }
}

/// Actions [T, 4] from their flat f32s.
pub fn quads(flat: &[f32]) -> Vec<[f32; 4]> {
    flat.chunks_exact(4)
        .map(|c| [c[0], c[1], c[2], c[3]])
        .collect()
}

/// A text's CRC-32 as the records write it.
fn crc_hex(text: &str) -> String {
    format!("{:08x}", crc32fast::hash(text.as_bytes()))
}

fn bad(path: &Path, message: impl Into<String>) -> Error {
    Error::Dataset {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

impl ActionLog {
    /// The log of the dataset in `dir`. `keys` are the (env, episode) of each trajectory in
    /// order; a dataset written by `collect` knows them (trajectory k is episode 0 of env
    /// k) and takes `None`, a replay-buffer dataset must be given them.
    pub fn from_dataset(dir: &Path, keys: Option<Vec<(u32, u32)>>) -> Result<Self> {
        let r = DatasetReader::open(dir)?;
        let mp = dir.join(MANIFEST);
        let manifest_text = std::fs::read_to_string(&mp).map_err(|e| Error::io(&mp, e))?;
        let trajs = r.trajectories();
        let keys = match (origin(&r.manifest), keys) {
            (_, Some(k)) => k,
            (Origin::Collected, None) => trajs
                .iter()
                .enumerate()
                .map(|(k, &(id, _, _))| {
                    if id != k as i64 {
                        return Err(bad(
                            dir,
                            format!("trajectory {k} has id {id}: not a collected dataset's order"),
                        ));
                    }
                    u32::try_from(id)
                        .map(|e| (e, 0))
                        .map_err(|_| bad(dir, format!("trajectory id {id} is not an env id")))
                })
                .collect::<Result<_>>()?,
            (Origin::Replay, None) => {
                return Err(Error::Other(format!(
                    "{}: a replay-buffer dataset's trajectories are not episode 0 of env k; \
                     give the run whose buffer it came from",
                    dir.display()
                )));
            }
        };
        if keys.len() != trajs.len() {
            return Err(bad(
                dir,
                format!("{} keys for {} trajectories", keys.len(), trajs.len()),
            ));
        }
        let (flat, _) = r.actions_rewards();
        let action = quads(&flat);
        let log = ActionLog {
            manifest_text,
            manifest: r.manifest.clone(),
            env: keys.iter().map(|k| k.0).collect(),
            episode: keys.iter().map(|k| k.1).collect(),
            len: trajs.iter().map(|t| t.1 as u32).collect(),
            action,
        };
        log.check(dir)?;
        Ok(log)
    }

    /// The invariants `load` checks: shapes agree, every length >= 1, the manifest's counts.
    fn check(&self, path: &Path) -> Result<()> {
        let k = self.env.len();
        if self.episode.len() != k || self.len.len() != k {
            return Err(bad(path, "env, episode and len differ in length"));
        }
        if let Some(i) = self.len.iter().position(|&l| l == 0) {
            return Err(bad(path, format!("trajectory {i} has no steps")));
        }
        let t: u64 = self.len.iter().map(|&l| l as u64).sum();
        if t != self.action.len() as u64 {
            return Err(bad(
                path,
                format!("lengths sum to {t} steps, {} actions", self.action.len()),
            ));
        }
        if k as u64 != self.manifest.trajectories || t != self.manifest.transitions {
            return Err(bad(
                path,
                format!(
                    "{k} trajectories and {t} transitions, its manifest says {} and {}",
                    self.manifest.trajectories, self.manifest.transitions
                ),
            ));
        }
        Ok(())
    }

    /// Serialise to safetensors bytes (deterministic: one metadata key, tensors sorted).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let k = self.env.len();
        let t = self.action.len();
        let data: [(&str, Dtype, Vec<usize>, Vec<u8>); 4] = [
            (
                "env",
                Dtype::U32,
                vec![k],
                bytemuck::cast_slice(&self.env).to_vec(),
            ),
            (
                "episode",
                Dtype::U32,
                vec![k],
                bytemuck::cast_slice(&self.episode).to_vec(),
            ),
            (
                "len",
                Dtype::U32,
                vec![k],
                bytemuck::cast_slice(&self.len).to_vec(),
            ),
            (
                "action",
                Dtype::F32,
                vec![t, 4],
                bytemuck::cast_slice(&self.action).to_vec(),
            ),
        ];
        let views: Vec<(String, TensorView)> = data
            .iter()
            .map(|(n, d, s, b)| {
                TensorView::new(*d, s.clone(), b)
                    .map(|v| (n.to_string(), v))
                    .map_err(|e| Error::Other(format!("action log tensor {n}: {e}")))
            })
            .collect::<Result<_>>()?;
        let meta = std::collections::HashMap::from([(
            META_MANIFEST.to_string(),
            self.manifest_text.clone(),
        )]);
        safetensors::serialize(views, Some(meta))
            .map_err(|e| Error::Other(format!("safetensors: {e}")))
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        write_atomic(path, &self.to_bytes()?)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let (_, meta) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| bad(path, format!("not a safetensors action log: {e}")))?;
        let manifest_text = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get(META_MANIFEST))
            .cloned()
            .ok_or_else(|| bad(path, "no `manifest` in its metadata: not an action log"))?;
        let manifest: Manifest = serde_json::from_str(&manifest_text)
            .map_err(|e| bad(path, format!("its manifest does not read: {e}")))?;
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| bad(path, format!("not a safetensors action log: {e}")))?;
        let tensor = |name: &str, dtype: Dtype, dims: usize| -> Result<Vec<u8>> {
            let t = st
                .tensor(name)
                .map_err(|_| bad(path, format!("no tensor `{name}`")))?;
            if t.dtype() != dtype || t.shape().len() != dims {
                return Err(bad(
                    path,
                    format!(
                        "tensor `{name}` is {:?} {:?}, not {dtype:?} of rank {dims}",
                        t.dtype(),
                        t.shape()
                    ),
                ));
            }
            Ok(t.data().to_vec())
        };
        let u32s = |name: &str| -> Result<Vec<u32>> {
            Ok(bytemuck::pod_collect_to_vec(&tensor(name, Dtype::U32, 1)?))
        };
        let flat: Vec<f32> = bytemuck::pod_collect_to_vec(&tensor("action", Dtype::F32, 2)?);
        let log = ActionLog {
            manifest_text,
            manifest,
            env: u32s("env")?,
            episode: u32s("episode")?,
            len: u32s("len")?,
            action: quads(&flat),
        };
        log.check(path)?;
        Ok(log)
    }

    /// Each trajectory's actions, in order.
    pub fn trajectories(&self) -> Vec<&[[f32; 4]]> {
        let mut rest = &self.action[..];
        self.len
            .iter()
            .map(|&l| {
                let (t, r) = rest.split_at(l as usize);
                rest = r;
                t
            })
            .collect()
    }

    /// CRC-32 of the dataset's `manifest.json`, the one a rebuild must give.
    pub fn manifest_crc32(&self) -> String {
        crc_hex(&self.manifest_text)
    }
}

/// The logged actions as an [`ActionSource`]: env g takes trajectory g's action at step t
/// (and, once its trajectory has ended, a no-op the finished env ignores).
struct Logged<'a> {
    /// Trajectory g's actions.
    trajs: Vec<&'a [[f32; 4]]>,
    name: String,
    origin: Option<String>,
}

impl ActionSource for Logged<'_> {
    fn policy_name(&self) -> String {
        self.name.clone()
    }

    fn origin(&self) -> Option<String> {
        self.origin.clone()
    }

    fn step(&self, sim: &mut AnySim, t: u32, _keep: bool) -> Result<Option<Vec<[f32; 4]>>> {
        let base = sim.params().env_base as usize;
        let a: Vec<[f32; 4]> = (0..sim.num_envs() as usize)
            .map(|e| {
                self.trajs[base + e]
                    .get(t as usize)
                    .copied()
                    .unwrap_or([0.0; 4])
            })
            .collect();
        sim.step(&a);
        Ok(Some(a))
    }
}

/// What `dataset rebuild` made.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Rebuilt {
    pub command: &'static str,
    pub out: PathBuf,
    pub trajectories: u64,
    pub transitions: u64,
    /// CRC-32 of the rebuilt `manifest.json`: the one the log holds.
    pub manifest_crc32: String,
    pub seconds: f64,
}

impl std::fmt::Display for Rebuilt {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "rebuilt {} trajectories ({} transitions) in {:.1} s, manifest CRC-32 {} as logged -> {}",
            self.trajectories,
            self.transitions,
            self.seconds,
            self.manifest_crc32,
            self.out.display()
        )
    }
}

/// Re-simulate the dataset of `log` on the CPU reference into `out`, and check that its
/// `manifest.json` (every shard's CRC-32 with it) is the logged one byte for byte. It is
/// made in `<out>.rebuild` beside it and renamed into place only when it is; an `out` that
/// exists is refused, or with `force` replaced.
pub fn rebuild(
    log: &ActionLog,
    out: &Path,
    envs: u32,
    force: bool,
    progress: bool,
) -> Result<Rebuilt> {
    let t0 = std::time::Instant::now();
    // the fields are public: a log built in code is held to what `load` checks
    log.check(out)?;
    if out.exists() && !force {
        return Err(Error::Occupied {
            path: out.to_path_buf(),
            holds: "a folder".into(),
            hint: "rebuild into a new path, or --force to replace it",
        });
    }
    let m = &log.manifest;
    let spec = &m.spec;
    spec.check_semantics(out)?;
    if m.part != "all" {
        return Err(Error::Other(format!(
            "the log's dataset is part {} of a collection; rebuild the whole one",
            m.part
        )));
    }
    // beside `out`, not inside it (`out` may be written with a trailing slash)
    let name = out.file_name().ok_or_else(|| {
        Error::Other(format!(
            "{}: rebuild into a named folder, e.g. data32/single_replay",
            out.display()
        ))
    })?;
    let tmp = out.with_file_name(format!("{}.rebuild", name.to_string_lossy()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    }
    let opts = CollectOpts {
        out: tmp.clone(),
        envs,
        shard: (0, 1),
        resume: false,
        force: false,
        progress,
    };
    let made = make(log, &opts, progress);
    let checked = made.and_then(|mut got| {
        // the device is the machine's label (an adapter name, "cpu" or "replay"), not data
        got.device = m.device.clone();
        got.save(&tmp)?;
        let mp = tmp.join(MANIFEST);
        let text = std::fs::read_to_string(&mp).map_err(|e| Error::io(&mp, e))?;
        if text != log.manifest_text {
            return Err(Error::Other(format!(
                "the re-simulated dataset differs from the logged one (manifest CRC-32 {} against {}): \
                 this build's simulator does not compute the logged episodes' bits",
                crc_hex(&text),
                log.manifest_crc32()
            )));
        }
        Ok(got)
    });
    let got = match checked {
        Ok(g) => g,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    if out.exists() {
        std::fs::remove_dir_all(out).map_err(|e| Error::io(out, e))?;
    }
    std::fs::rename(&tmp, out).map_err(|e| Error::io(out, e))?;
    Ok(Rebuilt {
        command: "dataset rebuild",
        out: out.to_path_buf(),
        trajectories: got.trajectories,
        transitions: got.transitions,
        manifest_crc32: log.manifest_crc32(),
        seconds: t0.elapsed().as_secs_f64(),
    })
}

fn make(log: &ActionLog, opts: &CollectOpts, progress: bool) -> Result<Manifest> {
    let spec = &log.manifest.spec;
    let trajs = log.trajectories();
    match origin(&log.manifest) {
        Origin::Collected => {
            if spec.trajectories != log.env.len() as u64 {
                return Err(Error::Other(format!(
                    "the log holds {} trajectories, its collection {}",
                    log.env.len(),
                    spec.trajectories
                )));
            }
            if let Some(k) =
                (0..log.env.len()).find(|&k| log.env[k] != k as u32 || log.episode[k] != 0)
            {
                return Err(Error::Other(format!(
                    "log trajectory {k} is (env {}, episode {}): a collected dataset's \
                     trajectory k is episode 0 of env k",
                    log.env[k], log.episode[k]
                )));
            }
            let cs = CollectSpec {
                sim: spec.sim.clone(),
                // a learned source records its own name; the simulator's policy code only
                // matters to its behaviour policies, which the log replaces
                policy: spec
                    .behaviour_policy()
                    .unwrap_or(crate::sim::PolicyKind::Random),
                policy_cfg: spec.policy_cfg.clone(),
                trajectories: spec.trajectories,
                shard_trajectories: spec.shard_trajectories,
                seed: spec.seed,
            };
            let source = Logged {
                trajs,
                name: spec.policy.clone(),
                origin: spec.learned_checkpoint.clone(),
            };
            collect_with(&cs, opts, None, &source)
        }
        Origin::Replay => {
            let pb = crate::io::progress_bar(log.env.len() as u64, "trajectories", progress);
            use rayon::prelude::*;
            let trajs: Vec<OwnedTrajectory> = trajs
                .into_par_iter()
                .enumerate()
                .map(|(k, a)| {
                    pb.inc(1);
                    crate::collect::resimulate(&spec.sim, spec.seed, log.env[k], log.episode[k], a)
                })
                .collect();
            pb.finish_and_clear();
            let mut s = spec.clone();
            s.trajectories = 0;
            write_dataset(s, trajs, opts)
        }
    }
}
