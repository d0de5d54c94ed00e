//! `grasplab collect`: thousands of envs at once, whole trajectories, sharded output.
//!
//! Trajectory j is episode 0 of global env j (its random stream is keyed by
//! (seed, j, 0)), so its content does not depend on `--envs`, on the device batch it ran
//! in, or on which worker of a `--shard k/n` job array collected it. Shard s holds
//! trajectories [s * S, (s + 1) * S); worker k of n collects shards [k m / n, (k + 1) m / n).
//! Shards are written under a temporary name and renamed when complete; `--resume` keeps
//! complete shards and collects the rest, giving the same bytes as an uninterrupted run.

use crate::config::SimConfig;
use crate::dataset::{
    DatasetSpec, FORMAT_VERSION, MANIFEST, Manifest, ShardData, ShardEntry, check_shard_file,
    crc32_file,
};
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::io::{ensure_dir, write_atomic};
use crate::sim::pack::{Packer, pack_cpu};
use crate::sim::rollout::{ActionSource, Behaviour, Recorder, rollout};
use crate::sim::{AnySim, PolicyConfig, PolicyKind, SimSetup};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What a dataset is: equal for every part of one dataset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollectSpec {
    pub sim: SimConfig,
    pub policy: PolicyKind,
    pub policy_cfg: PolicyConfig,
    pub trajectories: u64,
    /// Trajectories per shard file. Default 500 (about 3,000 transitions).
    pub shard_trajectories: u32,
    pub seed: u64,
}

/// How to collect it (does not change the result).
#[derive(Clone, Debug)]
pub struct CollectOpts {
    pub out: PathBuf,
    pub envs: u32,
    /// (k, n): this worker's part of an n-way split.
    pub shard: (u32, u32),
    pub resume: bool,
    pub force: bool,
    pub progress: bool,
}

#[derive(Default)]
struct Traj {
    rgb: Vec<u8>,
    depth: Vec<u16>,
    action: Vec<f32>,
    reward: Vec<f32>,
    done: Vec<u8>,
    truncated: Vec<u8>,
    final_rgb: Vec<u8>,
    final_depth: Vec<u16>,
    success: u8,
}

pub fn shard_file(index: u32) -> String {
    format!("shard-{index:05}.safetensors")
}

const SPEC_FILE: &str = "collect.json";

impl CollectSpec {
    pub fn validate(&self) -> Result<()> {
        self.sim.validate()?;
        self.policy_cfg.validate()?;
        if !(1..=100_000_000).contains(&self.trajectories) {
            return Err(Error::invalid(
                "trajectories",
                self.trajectories,
                "1..=100000000",
            ));
        }
        if !(1..=1_000_000).contains(&self.shard_trajectories) {
            return Err(Error::invalid(
                "shard-trajectories",
                self.shard_trajectories,
                "1..=1000000",
            ));
        }
        Ok(())
    }

    pub fn total_shards(&self) -> u32 {
        self.trajectories.div_ceil(self.shard_trajectories as u64) as u32
    }

    fn shard_range(&self, s: u32) -> (u64, u64) {
        let a = s as u64 * self.shard_trajectories as u64;
        (
            a,
            (a + self.shard_trajectories as u64).min(self.trajectories),
        )
    }
}

/// Parse `k/n`.
pub fn parse_shard(s: &str) -> Result<(u32, u32)> {
    let bad = || Error::invalid("shard", s, "k/n with 0 <= k < n, e.g. 0/4");
    let (k, n) = s.split_once('/').ok_or_else(bad)?;
    let k: u32 = k.trim().parse().map_err(|_| bad())?;
    let n: u32 = n.trim().parse().map_err(|_| bad())?;
    if n == 0 || k >= n {
        return Err(bad());
    }
    Ok((k, n))
}

fn part_name(shard: (u32, u32)) -> String {
    if shard.1 == 1 {
        "all".into()
    } else {
        format!("{}/{}", shard.0, shard.1)
    }
}

/// Prepare the output directory; returns the shard indices already complete.
fn prepare_out(spec_json: &DatasetSpec, opts: &CollectOpts) -> Result<()> {
    let out = &opts.out;
    if out.exists() && !out.is_dir() {
        return Err(Error::Other(format!(
            "{}: exists and is not a directory",
            out.display()
        )));
    }
    if out.is_dir() {
        let spec_path = out.join(SPEC_FILE);
        let entries: Vec<_> = std::fs::read_dir(out)
            .map_err(|e| Error::io(out, e))?
            .filter_map(|e| e.ok())
            .collect();
        if spec_path.exists() {
            let text = std::fs::read_to_string(&spec_path).map_err(|e| Error::io(&spec_path, e))?;
            // compared as text: a float parsed back from JSON may differ in its last bit
            let same = text == spec_json.to_json();
            if opts.force {
                for e in &entries {
                    let name = e.file_name().to_string_lossy().to_string();
                    if name.starts_with("shard-")
                        || name == MANIFEST
                        || name == SPEC_FILE
                        || name.ends_with(".tmp")
                    {
                        let _ = std::fs::remove_file(e.path());
                    }
                }
            } else if !same {
                return Err(Error::Occupied {
                    path: out.to_path_buf(),
                    holds: format!("a different dataset (its {SPEC_FILE} differs)"),
                    hint: "use another directory or --force",
                });
            } else if opts.resume {
                // temporary files of the interrupted run are incomplete by construction
                for e in &entries {
                    if e.file_name().to_string_lossy().ends_with(".tmp") {
                        let _ = std::fs::remove_file(e.path());
                    }
                }
            } else {
                return Err(Error::Occupied {
                    path: out.to_path_buf(),
                    holds: if out.join(MANIFEST).exists() {
                        "this dataset".into()
                    } else {
                        "this dataset (interrupted)".into()
                    },
                    hint: "use --resume to continue it or --force to start over",
                });
            }
        } else if !entries.is_empty() {
            return Err(Error::Occupied {
                path: out.to_path_buf(),
                holds: "files that are not a grasplab dataset".into(),
                hint: "refusing to write into it; use an empty or new directory",
            });
        }
    }
    ensure_dir(out)?;
    write_atomic(&out.join(SPEC_FILE), spec_json.to_json().as_bytes())
}

/// Records every active env's observation, action, reward and end into its trajectory.
struct TrajRecorder<'a> {
    packer: &'a Option<Packer>,
    hw: usize,
    trajs: Vec<Traj>,
    active: Vec<bool>,
    /// The packed observation of the step being recorded.
    obs: (Vec<u8>, Vec<u16>),
}

impl TrajRecorder<'_> {
    fn pack(&self, sim: &AnySim) -> Result<(Vec<u8>, Vec<u16>)> {
        let n = self.trajs.len();
        match (sim, self.packer) {
            (AnySim::Gpu(g), Some(p)) => p.pack(g, false),
            _ => Ok(pack_cpu(&sim.obs()?, n, self.hw)),
        }
    }
}

impl Recorder for TrajRecorder<'_> {
    fn before(&mut self, sim: &AnySim, _t: u32) -> Result<()> {
        self.obs = self.pack(sim)?;
        Ok(())
    }

    fn after(&mut self, sim: &AnySim, _t: u32, actions: &[[f32; 4]]) -> Result<()> {
        let info = sim.info()?;
        let hw = self.hw;
        let (rgb, depth) = &self.obs;
        for (e, tr) in self.trajs.iter_mut().enumerate() {
            if !self.active[e] {
                continue;
            }
            tr.rgb.extend_from_slice(&rgb[e * 3 * hw..(e + 1) * 3 * hw]);
            tr.depth.extend_from_slice(&depth[e * hw..(e + 1) * hw]);
            tr.action.extend_from_slice(&actions[e]);
            tr.reward.push(info[e].reward);
            tr.done.push(info[e].done as u8);
            tr.truncated.push(info[e].truncated as u8);
            if info[e].done != 0 {
                self.active[e] = false;
                tr.success = info[e].success as u8;
            }
        }
        Ok(())
    }

    fn all_done(&self) -> bool {
        !self.active.iter().any(|&a| a)
    }
}

/// Run one batch of consecutive trajectories `first..first + n` to the end.
fn run_batch(
    spec: &CollectSpec,
    first: u64,
    n: u32,
    ctx: &Option<Arc<GpuContext>>,
    packer: &Option<Packer>,
    source: &dyn ActionSource,
) -> Result<Vec<Traj>> {
    let mut setup = SimSetup::new(spec.sim.clone(), spec.policy, spec.seed);
    setup.policy_cfg = spec.policy_cfg.clone();
    setup.auto_reset = false;
    setup.env_base = first as u32;
    let mut sim = AnySim::new(&setup, n, ctx.clone())?;
    let mut rec = TrajRecorder {
        packer,
        hw: (spec.sim.resolution * spec.sim.resolution) as usize,
        trajs: (0..n).map(|_| Traj::default()).collect(),
        active: vec![true; n as usize],
        obs: Default::default(),
    };
    rollout(&mut sim, source, Some(&mut rec))?;
    // Without auto-reset the observation now shows each env's terminal state.
    let (rgb, depth) = rec.pack(&sim)?;
    let hw = rec.hw;
    for (e, tr) in rec.trajs.iter_mut().enumerate() {
        tr.final_rgb = rgb[e * 3 * hw..(e + 1) * 3 * hw].to_vec();
        tr.final_depth = depth[e * hw..(e + 1) * hw].to_vec();
    }
    Ok(rec.trajs)
}

fn build_shard(resolution: u32, first: u64, trajs: Vec<Traj>) -> ShardData {
    let mut d = ShardData {
        resolution,
        ..Default::default()
    };
    for (k, tr) in trajs.into_iter().enumerate() {
        let id = first + k as u64;
        d.traj_id.push(id as i64);
        d.traj_start.push(d.reward.len() as i64);
        d.traj_len.push(tr.reward.len() as i32);
        d.success.push(tr.success);
        for t in 0..tr.reward.len() {
            d.timestep.push(t as i32);
            d.episode.push(id as i64);
        }
        d.obs_rgb.extend(tr.rgb);
        d.obs_depth.extend(tr.depth);
        d.action.extend(tr.action);
        d.reward.extend(tr.reward);
        d.terminated
            .extend(tr.done.iter().zip(&tr.truncated).map(|(&d, &t)| d & !t));
        d.truncated.extend(tr.truncated);
        d.done.extend(tr.done);
        d.final_rgb.extend(tr.final_rgb);
        d.final_depth.extend(tr.final_depth);
    }
    d
}

/// Collect this worker's shards and write its manifest.
pub fn collect(
    spec: &CollectSpec,
    opts: &CollectOpts,
    ctx: Option<Arc<GpuContext>>,
) -> Result<Manifest> {
    let source = Behaviour {
        policy: spec.policy,
    };
    collect_with(spec, opts, ctx, &source)
}

/// [`collect`] with the actions from `source`: the behaviour policy `spec.policy`, or any
/// other [`ActionSource`] (a learned policy), whose name and origin the spec records.
pub fn collect_with(
    spec: &CollectSpec,
    opts: &CollectOpts,
    ctx: Option<Arc<GpuContext>>,
    source: &dyn ActionSource,
) -> Result<Manifest> {
    spec.validate()?;
    if opts.envs == 0 || opts.envs > 1 << 20 {
        return Err(Error::invalid("envs", opts.envs, "1..=1048576"));
    }
    let (k, nparts) = opts.shard;
    let m = spec.total_shards();
    let mine: Vec<u32> = ((k as u64 * m as u64 / nparts as u64) as u32
        ..((k as u64 + 1) * m as u64 / nparts as u64) as u32)
        .collect();
    let learned = source.policy_name() != spec.policy.name();
    let spec_json = DatasetSpec {
        format: "grasplab".into(),
        format_version: FORMAT_VERSION,
        sim: spec.sim.clone(),
        policy: source.policy_name(),
        policy_cfg: spec.policy_cfg.clone(),
        trajectories: spec.trajectories,
        shard_trajectories: spec.shard_trajectories,
        seed: spec.seed,
        part: part_name(opts.shard),
        learned_checkpoint: if learned { source.origin() } else { None },
        sim_semantics: crate::sim::model::SIM_SEMANTICS,
    };
    prepare_out(&spec_json, opts)?;
    let out = &opts.out;
    // complete shards from an interrupted run
    let mut pending = Vec::new();
    for &s in &mine {
        let p = out.join(shard_file(s));
        let ok = p.exists()
            && opts.resume
            && check_shard_file(&p, spec.sim.resolution, FORMAT_VERSION).is_ok();
        if !ok {
            pending.push(s);
        }
    }
    let todo: u64 = pending
        .iter()
        .map(|&s| {
            let (a, b) = spec.shard_range(s);
            b - a
        })
        .sum();
    let pb = crate::io::progress_bar(todo, "trajectories", opts.progress);

    let packer = ctx.as_ref().map(|c| Packer::new(&c.device));
    let t0 = std::time::Instant::now();
    let mut transitions = 0u64;
    let mut done_trajs: BTreeMap<u64, Traj> = BTreeMap::new();
    let mut i = 0;
    while i < pending.len() {
        // the run of consecutive pending shards starting at pending[i]
        let mut j = i;
        while j + 1 < pending.len() && pending[j + 1] == pending[j] + 1 {
            j += 1;
        }
        let (start, _) = spec.shard_range(pending[i]);
        let (_, end) = spec.shard_range(pending[j]);
        let mut next = start;
        let mut next_shard = i;
        while next < end {
            let n = (opts.envs as u64).min(end - next) as u32;
            let trajs = run_batch(spec, next, n, &ctx, &packer, source)?;
            for (e, tr) in trajs.into_iter().enumerate() {
                transitions += tr.reward.len() as u64;
                done_trajs.insert(next + e as u64, tr);
            }
            next += n as u64;
            pb.set_position(pb.position() + n as u64);
            pb.set_message(format!(
                "{:.0} transitions/s",
                transitions as f64 / t0.elapsed().as_secs_f64()
            ));
            // write every shard whose trajectories are all present
            while next_shard <= j {
                let s = pending[next_shard];
                let (a, b) = spec.shard_range(s);
                if next < b {
                    break;
                }
                let trs: Vec<Traj> = (a..b)
                    .map(|id| done_trajs.remove(&id).expect("collected"))
                    .collect();
                let data = build_shard(spec.sim.resolution, a, trs);
                write_atomic(&out.join(shard_file(s)), &data.to_bytes()?)?;
                next_shard += 1;
            }
        }
        i = j + 1;
    }
    pb.finish_and_clear();
    let mut shards = Vec::new();
    for &s in &mine {
        let p = out.join(shard_file(s));
        let (t, kk, succ) = check_shard_file(&p, spec.sim.resolution, FORMAT_VERSION)?;
        let (crc, bytes) = crc32_file(&p)?;
        let (a, _) = spec.shard_range(s);
        shards.push(ShardEntry {
            file: shard_file(s),
            index: s,
            first_trajectory: a,
            trajectories: kk,
            transitions: t,
            successes: succ,
            bytes,
            crc32: crc,
        });
    }
    let manifest = Manifest {
        format: "grasplab".into(),
        format_version: FORMAT_VERSION,
        spec: spec_json,
        part: part_name(opts.shard),
        total_shards: m,
        trajectories: shards.iter().map(|s| s.trajectories).sum(),
        transitions: shards.iter().map(|s| s.transitions).sum(),
        shards,
        device: ctx
            .as_ref()
            .map_or("cpu".to_string(), |c| c.info.name.clone()),
    };
    manifest.save(out)?;
    Ok(manifest)
}

/// `dataset merge`: join the manifests of the parts of one dataset into `out`
/// (shard files are hard-linked, or copied across file systems).
pub fn merge(out: &Path, parts: &[PathBuf], force: bool) -> Result<Manifest> {
    if parts.is_empty() {
        return Err(Error::Merge("needs at least one part directory".into()));
    }
    let ms: Vec<Manifest> = parts
        .iter()
        .map(|p| Manifest::load(p))
        .collect::<Result<_>>()?;
    let strip = |v: &DatasetSpec| DatasetSpec {
        part: String::new(),
        ..v.clone()
    };
    let spec = strip(&ms[0].spec);
    for (p, m) in parts.iter().zip(&ms) {
        if m.spec.sim_semantics != spec.sim_semantics {
            return Err(Error::Merge(format!(
                "{}: collected under simulator semantics v{}, {} under v{}; data of two versions cannot be merged",
                p.display(),
                m.spec.sim_semantics,
                parts[0].display(),
                spec.sim_semantics
            )));
        }
        if strip(&m.spec) != spec {
            return Err(Error::Merge(format!(
                "{}: a part of a different dataset",
                p.display()
            )));
        }
        m.verify(p)?;
    }
    let mut by_index = BTreeMap::new();
    for (p, m) in parts.iter().zip(&ms) {
        for s in &m.shards {
            if by_index.insert(s.index, (p.clone(), s.clone())).is_some() {
                return Err(Error::Merge(format!(
                    "shard {} appears in more than one part",
                    s.index
                )));
            }
        }
    }
    let total = ms[0].total_shards;
    if by_index.len() as u32 != total {
        let missing: Vec<u32> = (0..total).filter(|i| !by_index.contains_key(i)).collect();
        return Err(Error::Merge(format!(
            "parts cover {} of {total} shards; missing {:?}",
            by_index.len(),
            missing
        )));
    }
    if out.join(MANIFEST).exists() && !force {
        return Err(Error::OutputExists {
            path: out.to_path_buf(),
        });
    }
    ensure_dir(out)?;
    let mut shards = Vec::new();
    for (_, (p, s)) in by_index {
        let src = p.join(&s.file);
        let dst = out.join(&s.file);
        if !dst.exists() && std::fs::hard_link(&src, &dst).is_err() {
            let tmp = out.join(format!("{}.tmp", s.file));
            std::fs::copy(&src, &tmp).map_err(|e| Error::io(&tmp, e))?;
            std::fs::rename(&tmp, &dst).map_err(|e| Error::io(&dst, e))?;
        }
        shards.push(s);
    }
    let mut spec_out = spec;
    spec_out.part = "all".into();
    let m = Manifest {
        format: "grasplab".into(),
        format_version: FORMAT_VERSION,
        spec: spec_out.clone(),
        part: "all".into(),
        total_shards: total,
        trajectories: shards.iter().map(|s| s.trajectories).sum(),
        transitions: shards.iter().map(|s| s.transitions).sum(),
        shards,
        device: ms
            .iter()
            .map(|m| m.device.clone())
            .collect::<Vec<_>>()
            .join(", "),
    };
    write_atomic(&out.join(SPEC_FILE), spec_out.to_json().as_bytes())?;
    m.save(out)?;
    Ok(m)
}

/// One dataset of [`make_all`].
#[derive(Clone, Debug, serde::Serialize)]
pub struct MadeDataset {
    pub name: String,
    pub dir: PathBuf,
    pub trajectories: u64,
    pub transitions: u64,
    pub successes: u64,
    pub seconds: f64,
}

/// What `dataset make-all` did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct MakeAllReport {
    pub command: &'static str,
    pub datasets: Vec<MadeDataset>,
}

impl std::fmt::Display for MakeAllReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for (i, d) in self.datasets.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(
                f,
                "{:<14} {:>6} trajectories, {:>7} transitions, success {:.1}%, {:.1} s -> {}",
                d.name,
                d.trajectories,
                d.transitions,
                100.0 * d.successes as f64 / d.trajectories.max(1) as f64,
                d.seconds,
                d.dir.display()
            )?;
        }
        Ok(())
    }
}

/// The paper's six datasets (Table 1): {single, multi} x {random, expert, mixed}, each
/// `trajectories` long, into `out/<scene>_<policy>`. Finished shards are reused (the
/// collection resumes), so a rerun after a stop finishes the rest. The paper's "replay"
/// datasets need the DrQ-v2 baseline; "mixed" (expert or random per episode) stands in.
pub fn make_all(
    base: &CollectSpec,
    out: &Path,
    envs: u32,
    ctx: Option<Arc<GpuContext>>,
    progress: bool,
) -> Result<MakeAllReport> {
    use crate::config::Scene;
    let mut datasets = Vec::new();
    for scene in [Scene::Single, Scene::Multi] {
        for policy in [PolicyKind::Random, PolicyKind::Expert, PolicyKind::Mixed] {
            let mut spec = base.clone();
            spec.sim.scene = scene;
            spec.policy = policy;
            let name = format!("{}_{}", format!("{scene:?}").to_lowercase(), policy.name());
            let dir = out.join(&name);
            let opts = CollectOpts {
                out: dir.clone(),
                envs,
                shard: (0, 1),
                resume: true,
                force: false,
                progress,
            };
            let t0 = std::time::Instant::now();
            let m = collect(&spec, &opts, ctx.clone())?;
            datasets.push(MadeDataset {
                name,
                dir,
                trajectories: m.trajectories,
                transitions: m.transitions,
                successes: m.shards.iter().map(|s| s.successes).sum(),
                seconds: t0.elapsed().as_secs_f64(),
            });
        }
    }
    Ok(MakeAllReport {
        command: "dataset make-all",
        datasets,
    })
}

/// One trajectory handed to [`write_dataset`]: RGB frames [T + 1, 3, H, W] and depth frames
/// [T + 1, H, W] with the final observation last, actions [T], rewards [T], success.
pub struct OwnedTrajectory {
    pub rgb: Vec<u8>,
    pub depth: Vec<u16>,
    pub actions: Vec<[f32; 4]>,
    pub rewards: Vec<f32>,
    pub success: bool,
    /// The step limit ended it (see `StepInfo::truncated`).
    pub truncated: bool,
}

/// What the simulator's last step reports for episode `episode` of global env `env` under
/// `sim` and `seed`, replayed from its actions on the CPU reference (the simulator is
/// deterministic): how a trajectory recorded without its step infos (a replay buffer) gets
/// its `truncated` flag, and a check that it replays to the outcome recorded.
pub fn replay_outcome(
    sim: &crate::config::SimConfig,
    seed: u64,
    env: u32,
    episode: u32,
    actions: &[[f32; 4]],
) -> crate::sim::StepInfo {
    replay(sim, seed, env, episode, actions, None)
}

/// Episode `episode` of global env `env` re-simulated from its actions on the CPU
/// reference, frames and rewards as an online run's replay buffer records them (each frame
/// rendered before its step, the final one after the last): a replay-buffer dataset's
/// trajectory remade from its action log.
pub fn resimulate(
    sim: &crate::config::SimConfig,
    seed: u64,
    env: u32,
    episode: u32,
    actions: &[[f32; 4]],
) -> OwnedTrajectory {
    let mut t = OwnedTrajectory {
        rgb: Vec::new(),
        depth: Vec::new(),
        actions: actions.to_vec(),
        rewards: Vec::with_capacity(actions.len()),
        success: false,
        truncated: false,
    };
    let info = replay(sim, seed, env, episode, actions, Some(&mut t));
    t.success = info.success != 0;
    t.truncated = info.truncated != 0;
    t
}

/// [`replay_outcome`], and with `record` each frame (packed as a dataset stores it) and
/// reward into it.
fn replay(
    sim: &crate::config::SimConfig,
    seed: u64,
    env: u32,
    episode: u32,
    actions: &[[f32; 4]],
    mut record: Option<&mut OwnedTrajectory>,
) -> crate::sim::StepInfo {
    use crate::sim::{EnvState, OBJ_SLOTS, Object, PolicyKind, SimSetup, camera, model};
    let setup = SimSetup::new(sim.clone(), PolicyKind::Random, seed);
    let p = setup.params(1);
    let hw = (sim.resolution * sim.resolution) as usize;
    let mut st = EnvState::default();
    let mut objs = vec![Object::default(); OBJ_SLOTS];
    model::reset_env(
        &p,
        &setup.catalog.templates,
        env,
        episode,
        &mut st,
        &mut objs,
    );
    let objs = &objs[..p.n_objects as usize];
    let mut frame = vec![0.0f32; 4 * hw];
    let mut shoot = |st: &EnvState, rec: &mut Option<&mut OwnedTrajectory>| {
        if let Some(r) = rec.as_deref_mut() {
            camera::render_env(&p, st, objs, &mut frame);
            let (rgb, depth) = pack_cpu(&frame, 1, hw);
            r.rgb.extend(rgb);
            r.depth.extend(depth);
        }
    };
    shoot(&st, &mut record);
    let mut info = crate::sim::StepInfo::default();
    for a in actions {
        info = model::step_env(&p, env, &mut st, objs, *a);
        if let Some(r) = record.as_deref_mut() {
            r.rewards.push(info.reward);
        }
        shoot(&st, &mut record);
    }
    info
}

/// Write trajectories that were not collected by `collect` (a replay buffer) as an ordinary
/// dataset in `opts.out`: shards of `spec.shard_trajectories`, then the manifest. `spec`
/// says where they came from (its `trajectories` is set to the count given).
pub fn write_dataset(
    mut spec: DatasetSpec,
    trajs: Vec<OwnedTrajectory>,
    opts: &CollectOpts,
) -> Result<Manifest> {
    if trajs.is_empty() {
        return Err(Error::Other("no finished trajectories to write".into()));
    }
    let res = spec.sim.resolution;
    let hw = (res * res) as usize;
    for (k, t) in trajs.iter().enumerate() {
        let f = t.actions.len() + 1;
        if t.rewards.len() != t.actions.len()
            || t.rgb.len() != 3 * hw * f
            || t.depth.len() != hw * f
        {
            return Err(Error::Other(format!(
                "trajectory {k}: {} actions, {} rewards and {} frames do not fit {res}x{res} images",
                t.actions.len(),
                t.rewards.len(),
                t.depth.len() / hw.max(1)
            )));
        }
    }
    spec.trajectories = trajs.len() as u64;
    spec.part = part_name((0, 1));
    prepare_out(&spec, opts)?;
    let st = spec.shard_trajectories.max(1) as usize;
    let mut shards = Vec::new();
    let mut iter = trajs.into_iter();
    let mut first = 0u64;
    let mut index = 0u32;
    loop {
        let chunk: Vec<Traj> = iter
            .by_ref()
            .take(st)
            .map(|t| {
                let n = t.actions.len();
                let mut done = vec![0u8; n];
                done[n - 1] = 1;
                let mut truncated = vec![0u8; n];
                truncated[n - 1] = t.truncated as u8;
                Traj {
                    rgb: t.rgb[..3 * hw * n].to_vec(),
                    depth: t.depth[..hw * n].to_vec(),
                    action: t.actions.iter().flatten().copied().collect(),
                    reward: t.rewards,
                    done,
                    truncated,
                    final_rgb: t.rgb[3 * hw * n..].to_vec(),
                    final_depth: t.depth[hw * n..].to_vec(),
                    success: t.success as u8,
                }
            })
            .collect();
        if chunk.is_empty() {
            break;
        }
        let k = chunk.len() as u64;
        let d = build_shard(res, first, chunk);
        let p = opts.out.join(shard_file(index));
        write_atomic(&p, &d.to_bytes()?)?;
        let (t, kk, succ) = check_shard_file(&p, res, FORMAT_VERSION)?;
        let (crc, bytes) = crc32_file(&p)?;
        shards.push(ShardEntry {
            file: shard_file(index),
            index,
            first_trajectory: first,
            trajectories: kk,
            transitions: t,
            successes: succ,
            bytes,
            crc32: crc,
        });
        first += k;
        index += 1;
    }
    let manifest = Manifest {
        format: "grasplab".into(),
        format_version: FORMAT_VERSION,
        spec,
        part: part_name((0, 1)),
        total_shards: index,
        trajectories: shards.iter().map(|s| s.trajectories).sum(),
        transitions: shards.iter().map(|s| s.transitions).sum(),
        shards,
        device: "replay".into(),
    };
    manifest.save(&opts.out)?;
    Ok(manifest)
}
