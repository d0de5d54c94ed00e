//! The `grasplab` command line: the clap structs and the dispatch of every subcommand to
//! its library function (`commands`, `collect`, `learner`, `experiment`), which returns the
//! figures it reports. A library module so that the whole CLI can be driven in process
//! ([`run`] on [`Cli::try_parse_from`]); the binary (`src/main.rs`) only parses, runs and
//! maps an error to one message and exit code 2.

use crate::collect::{CollectOpts, CollectSpec, merge, parse_shard};
use crate::commands::*;
use crate::config::{ActionFrame, ObjectSet, Scene, SimConfig, check_range_u};
use crate::dataset::{DatasetReader, stats};
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::learner::diagnose::{DiagnoseOpts, diagnose};
use crate::learner::eval::SearchFlags;
use crate::learner::harness::TrainOpts;
use crate::learner::qtopt::TrainFile;
use crate::learner::qtopt::{eval_checkpoint, train};
use crate::learner::run::{burn_device, device_name};
use crate::settings::Config;
use crate::sim::PolicyKind;
use clap::{Args, Parser, Subcommand, ValueEnum};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::sync::Arc;

mod args;
mod inspect;
pub use args::*;
use inspect::*;

/// The one config: `--config`, else the defaults.
fn base_config(g: &Global) -> Result<Config> {
    Config::load_with(g.config.as_deref(), &g.sets)
}

/// The one config with the simulator flags on top.
fn load_config(g: &Global, f: &SimFlags) -> Result<Config> {
    let mut cfg = base_config(g)?;
    if let Some(s) = f.scene {
        cfg.sim.scene = s;
    }
    if let Some(o) = f.objects {
        cfg.sim.objects = o;
    }
    if let Some(r) = f.resolution {
        cfg.sim.resolution = r;
    }
    if let Some(a) = f.action_frame {
        cfg.sim.action_frame = a;
    }
    cfg.sim.validate()?;
    Ok(cfg)
}

fn context(g: &Global) -> Result<Option<Arc<GpuContext>>> {
    match g.device {
        DeviceChoice::Cpu => Ok(None),
        DeviceChoice::Gpu => Ok(Some(Arc::new(GpuContext::new(g.adapter.as_deref())?))),
    }
}

/// Print a command's report: one JSON object with `--json`, else its human form.
/// A closed stdout (`grasplab ... | head`) is not an error worth a panic: the rest is dropped.
fn emit<R: serde::Serialize + std::fmt::Display>(g: &Global, r: &R) {
    use std::io::Write;
    let text = if g.json {
        serde_json::to_value(r)
            .expect("report serialises")
            .to_string()
    } else {
        r.to_string()
    };
    let _ = writeln!(std::io::stdout(), "{text}");
}

/// [`emit`] the report `work` makes, and with `--record F.json` (checked before the work)
/// also write it to that file as a record.
fn emit_recorded<R: serde::Serialize + std::fmt::Display>(
    g: &Global,
    record: Option<&std::path::Path>,
    work: impl FnOnce() -> Result<R>,
) -> Result<()> {
    if let Some(r) = record {
        crate::io::check_record_path(r)?;
    }
    let v = work()?;
    if let Some(f) = record {
        crate::io::write_json_file(f, &v)?;
    }
    emit(g, &v);
    Ok(())
}

/// A report whose human form is composed at the call site; its JSON is `value`'s.
#[derive(serde::Serialize)]
#[serde(transparent)]
struct Said<T: serde::Serialize> {
    value: T,
    #[serde(skip)]
    human: String,
}

impl<T: serde::Serialize> std::fmt::Display for Said<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.human)
    }
}

fn cmd_info(g: &Global) -> Result<()> {
    let ctx = GpuContext::new(g.adapter.as_deref())?;
    let r = ctx.report();
    let human = format!(
        "adapter  {}\nbackend  {}\ntype     {} (software: {})\ndriver   {} {}\nmax_buffer_size                  {}\nmax_storage_buffer_binding_size  {}\nmax_storage_buffers_per_stage    {}\nmax_workgroups_per_dimension     {}\nmax_invocations_per_workgroup    {}",
        r.name,
        r.backend,
        r.device_type,
        r.software,
        r.driver,
        r.driver_info,
        r.max_buffer_size,
        r.max_storage_buffer_binding_size,
        r.max_storage_buffers_per_shader_stage,
        r.max_compute_workgroups_per_dimension,
        r.max_compute_invocations_per_workgroup
    );
    emit(g, &Said { value: r, human });
    Ok(())
}

/// The learner tables of the one config.
fn train_file(g: &Global) -> Result<TrainFile> {
    Ok(base_config(g)?.learner())
}

/// The simulator settings of a run (from its dataset), with flags on top.
fn run_sim(ckpt: &Path, f: &SimFlags) -> Result<SimConfig> {
    let mut sim = match crate::learner::run::RunInfo::find(ckpt)? {
        Some(r) => {
            // A policy learned on data of other simulator semantics is not evaluated here.
            r.dataset_spec.check_semantics(&r.dataset)?;
            r.dataset_spec.sim
        }
        None => {
            eprintln!(
                "note: {} has no run.json; using the default simulator settings with the flags",
                ckpt.display()
            );
            SimConfig::default()
        }
    };
    if let Some(s) = f.scene {
        sim.scene = s;
    }
    if let Some(o) = f.objects {
        sim.objects = o;
    }
    if let Some(r) = f.resolution {
        sim.resolution = r;
    }
    if let Some(a) = f.action_frame {
        sim.action_frame = a;
    }
    sim.validate()?;
    Ok(sim)
}

/// Run one parsed command line.
/// A handler given another command than its own (a dispatch bug, never user input).
/// After a record is written (`experiment run --commit-records`): regenerate the docs'
/// generated blocks of the repository that holds `records` (its parent folders up to the one
/// with `results/`), and return the doc files that changed. A failure is printed, and the
/// record is committed alone.
fn regenerate_docs(records: &Path) -> Vec<PathBuf> {
    let Some(root) = records
        .ancestors()
        .find(|a| a.file_name().is_some_and(|n| n == "results"))
        .and_then(Path::parent)
    else {
        return Vec::new();
    };
    match crate::docgen::generate(root, false) {
        Ok(rep) => {
            let mut files: Vec<PathBuf> = rep
                .blocks
                .iter()
                .filter(|b| b.changed)
                .map(|b| root.join(&b.file))
                .collect();
            files.dedup();
            // the report and curves that the records' block wrote beside them
            let made = std::fs::read_dir(records).into_iter().flatten().flatten();
            files.extend(made.map(|e| e.path()).filter(|p| {
                p.is_file()
                    && p.file_name().is_some_and(|n| {
                        let n = n.to_string_lossy();
                        n.starts_with("report") || n.starts_with("curves")
                    })
            }));
            // the baselines blocks' pictures, which a record of another folder redraws
            let folders = std::fs::read_dir(root.join("results"))
                .into_iter()
                .flatten();
            for f in folders.flatten() {
                let made = std::fs::read_dir(f.path()).into_iter().flatten().flatten();
                files.extend(made.map(|e| e.path()).filter(|p| {
                    p.is_file()
                        && p.extension().is_some_and(|x| x == "png")
                        && p.file_name()
                            .is_some_and(|n| n.to_string_lossy().contains("_versus_"))
                }));
            }
            files
        }
        Err(e) => {
            eprintln!("  note: docs not regenerated after the record: {e}");
            Vec::new()
        }
    }
}

fn misrouted() -> Error {
    Error::Other("internal: a command reached another command's handler".into())
}

/// Dispatch one parsed command line to its handler: one function per command below.
pub fn run(cli: Cli) -> Result<()> {
    let g = &cli.global;
    match cli.cmd {
        Cmd::Info => cmd_info(g),
        c @ Cmd::Render { .. } => cmd_render(g, c),
        c @ Cmd::Bench {
            what: BenchCmd::Sim { .. },
        } => cmd_bench_sim(g, c),
        c @ Cmd::PolicyTable { .. } => cmd_policy_table(g, c),
        c @ Cmd::Collect { .. } => cmd_collect(g, c),
        c @ Cmd::Docs {
            what: DocsCmd::Generate { .. },
        } => cmd_docs_generate(g, c),
        c @ Cmd::Experiment { .. } => cmd_experiment(g, c),
        c @ Cmd::Dataset { .. } => cmd_dataset(g, c),
        c @ Cmd::Bench {
            what: BenchCmd::Dataset { .. },
        } => cmd_bench_dataset(g, c),
        c @ Cmd::Train { .. } => cmd_train(g, c),
        c @ Cmd::Drqv2 {
            what: DrqCmd::ExportReplay { .. },
        } => cmd_drqv2_export_replay(g, c),
        c @ Cmd::Drqv2 {
            what: DrqCmd::Train { .. },
        } => cmd_drqv2_train(g, c),
        c @ Cmd::Dt {
            what: DtCmd::Train { .. },
        } => cmd_dt_train(g, c),
        c @ Cmd::Eval { .. } => cmd_eval(g, c),
        c @ Cmd::Diagnose(..) => cmd_diagnose(g, c),
        c @ Cmd::Heatmap { .. } => cmd_heatmap(g, c),
        c @ Cmd::ExportWeights { .. } => cmd_export_weights(g, c),
        c @ Cmd::PsoGrid { .. } => cmd_pso_grid(g, c),
        c @ Cmd::SearchQuality { .. } => cmd_search_quality(g, c),
        c @ Cmd::Bench {
            what: BenchCmd::Act { .. },
        } => cmd_bench_act(g, c),
        c @ Cmd::Bench {
            what: BenchCmd::Train { .. },
        } => cmd_bench_train(g, c),
        c @ Cmd::Quickstart { .. } => cmd_quickstart(g, c),
    }
}

fn cmd_render(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Render {
        sim,
        envs,
        steps,
        policy,
        out,
    } = cmd
    else {
        return Err(misrouted());
    };
    let cfg = load_config(g, &sim)?;
    check_range_u("envs", envs, 1, 1024)?;
    check_range_u("steps", steps, 0, 64)?;
    let ctx = context(g)?;
    let v = do_render(&cfg, sim.seed, envs, steps, policy, &out, ctx)?;
    emit(g, &v);
    Ok(())
}

fn cmd_bench_sim(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Bench {
        what:
            BenchCmd::Sim {
                sim,
                envs,
                steps,
                cpu_envs,
                cpu_steps,
                policy,
            },
    } = cmd
    else {
        return Err(misrouted());
    };
    let cfg = load_config(g, &sim)?;
    let ctx = context(g)?;
    let args = SimBenchArgs {
        envs,
        steps,
        cpu_envs: cpu_envs.unwrap_or(envs.min(256)),
        cpu_steps: cpu_steps.unwrap_or(steps.min(10)),
        policy,
    };
    let b = do_bench_sim(&cfg, sim.seed, args, ctx)?;
    emit(g, &b);
    Ok(())
}

fn cmd_policy_table(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::PolicyTable {
        sim,
        episodes,
        batch,
    } = cmd
    else {
        return Err(misrouted());
    };
    let cfg = load_config(g, &sim)?;
    let ctx = context(g)?;
    let v = do_policy_table(&cfg, sim.seed, episodes, batch, ctx)?;
    emit(g, &v);
    Ok(())
}

fn cmd_collect(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Collect {
        sim,
        policy,
        trajectories,
        envs,
        shard_trajectories,
        shard,
        resume,
        force,
        out,
        policy_checkpoint,
    } = cmd
    else {
        return Err(misrouted());
    };
    let cfg = load_config(g, &sim)?;
    let shard = match shard {
        Some(s) => parse_shard(&s)?,
        None => (0, 1),
    };
    let opts = CollectOpts {
        out,
        envs,
        shard,
        resume,
        force,
        progress: !g.json,
    };
    let ctx = context(g)?;
    let v = do_collect_with(
        &cfg,
        sim.seed,
        (policy, trajectories, shard_trajectories),
        opts,
        ctx,
        policy_checkpoint.as_deref(),
    )?;
    emit(g, &v);
    Ok(())
}

fn cmd_docs_generate(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Docs {
        what: DocsCmd::Generate { check, root },
    } = cmd
    else {
        return Err(misrouted());
    };
    let r = crate::docgen::generate(&root, check)?;
    emit(g, &r);
    Ok(())
}

fn cmd_experiment(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Experiment { what } = cmd else {
        return Err(misrouted());
    };
    match what {
        ExperimentCmd::Run {
            plan,
            out,
            shard,
            order,
            datasets,
            records,
            commit_records,
        } => {
            let shard = match shard {
                Some(s) => parse_shard(&s)?,
                None => (0, 1),
            };
            let p = crate::experiment::Plan::load(&plan)?;
            let only = datasets.map(|d| p.dataset_subset(&d)).transpose()?;
            let rec = records.map(|dir| crate::experiment::RecordOpts {
                dir,
                git_commit: commit_records,
                before_commit: Some(regenerate_docs),
            });
            if let Some(r) = rec.as_ref().filter(|r| r.dir.is_dir()) {
                crate::experiment::check_records(&r.dir, only.as_ref())?;
            }
            let ctx = context(g)?;
            let sel = crate::experiment::Selection { order, only, shard };
            let r = crate::experiment::run(&p, &out, &sel, rec.as_ref(), ctx, !g.json)?;
            emit(g, &r);
            if r.failed.is_empty() {
                Ok(())
            } else {
                Err(Error::Other(format!("{} cell(s) failed", r.failed.len())))
            }
        }
        ExperimentCmd::Reeval {
            dir,
            tag,
            episodes,
            search,
        } => {
            let spec = crate::experiment::ReevalSpec {
                tag,
                episodes: match episodes {
                    Some(e) => e,
                    None => crate::experiment::resolved_plan(&dir)?.eval_episodes,
                },
                act: search.act(),
            };
            let ctx = context(g)?;
            let r = crate::experiment::reeval(&dir, &spec, ctx, !g.json)?;
            emit(g, &r);
            Ok(())
        }
        ExperimentCmd::CompareRecords {
            new,
            against,
            record,
        } => emit_recorded(g, record.as_deref(), || {
            crate::experiment::compare_records(&new, &against)
        }),
        ExperimentCmd::Report {
            dir,
            latency,
            latency_envs,
            reeval,
        } => {
            let lat = if latency {
                let ctx = context(g)?;
                let c = base_config(g)?;
                let b = do_bench_act(
                    &c.sim,
                    &c.learner(),
                    latency_envs,
                    10,
                    &ctx,
                    crate::learner::peer::PeerMode::Off,
                )?;
                Some(serde_json::to_value(&b).expect("json"))
            } else {
                None
            };
            let r = crate::experiment::report(&dir, lat, reeval.as_deref())?;
            emit(g, &r);
            Ok(())
        }
    }
}

fn cmd_dataset(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Dataset { what } = cmd else {
        return Err(misrouted());
    };
    match what {
        DatasetCmd::MakeAll {
            out,
            sim,
            trajectories,
            envs,
            shard_trajectories,
            drqv2_single,
            drqv2_multi,
        } => {
            let cfg = load_config(g, &sim)?;
            let base = CollectSpec {
                sim: cfg.sim.clone(),
                policy: PolicyKind::Random,
                policy_cfg: cfg.policy.clone(),
                trajectories,
                shard_trajectories,
                seed: sim.seed,
            };
            let ctx = context(g)?;
            let runs = [(Scene::Single, drqv2_single), (Scene::Multi, drqv2_multi)];
            let r = do_make_all(&cfg, &base, &out, envs, ctx, !g.json, &runs)?;
            emit(g, &r);
            Ok(())
        }
        DatasetCmd::Stats { dir, record } => {
            let r = DatasetReader::open(&dir)?;
            let s = stats(&r);
            if let Some(folder) = record {
                crate::commands::write_dataset_record(&r, &s, &folder)?;
            }
            emit(g, &s);
            Ok(())
        }
        DatasetCmd::Show {
            dir,
            out,
            trajectories,
        } => {
            let v = do_show(&dir, &out, trajectories)?;
            emit(g, &v);
            Ok(())
        }
        DatasetCmd::LogActions { dir, out, run } => {
            let v = crate::commands::do_log_actions(&dir, &out, run.as_deref())?;
            emit(g, &v);
            Ok(())
        }
        DatasetCmd::Rebuild {
            log,
            out,
            envs,
            force,
        } => {
            check_range_u("envs", envs, 1, 1 << 20)?;
            let l = crate::action_log::ActionLog::load(&log)?;
            let v = crate::action_log::rebuild(&l, &out, envs, force, !g.json)?;
            emit(g, &v);
            Ok(())
        }
        DatasetCmd::Merge { out, parts, force } => {
            let m = merge(&out, &parts, force)?;
            let human = format!(
                "merged {} shards ({} trajectories) into {}",
                m.shards.len(),
                m.trajectories,
                out.display()
            );
            let value = json!({"command": "dataset merge", "out": out, "shards": m.shards.len(), "trajectories": m.trajectories, "transitions": m.transitions});
            emit(g, &Said { value, human });
            Ok(())
        }
    }
}

fn cmd_bench_dataset(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Bench {
        what: BenchCmd::Dataset { dir, batch, iters },
    } = cmd
    else {
        return Err(misrouted());
    };
    let ctx = context(g)?;
    let v = do_bench_dataset(&dir, batch, iters, ctx)?;
    emit(g, &v);
    Ok(())
}

fn cmd_train(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Train {
        dataset,
        out,
        seed,
        iterations,
        eval_every,
        eval_episodes,
        batch_size,
        resume,
        force,
    } = cmd
    else {
        return Err(misrouted());
    };
    let mut file = train_file(g)?;
    if let Some(s) = seed {
        file.train.seed = s;
    }
    if let Some(i) = iterations {
        file.train.iterations = i;
    }
    if let Some(e) = eval_every {
        file.train.eval_every = e;
    }
    if let Some(e) = eval_episodes {
        file.train.eval_episodes = e;
    }
    if let Some(b) = batch_size {
        file.train.batch_size = b;
    }
    file.validate()?;
    let ctx = context(g)?;
    let opts = TrainOpts {
        dataset: Some(dataset),
        out,
        resume,
        force,
        progress: !g.json,
    };
    let v = train(file, &opts, ctx)?;
    emit(g, &v);
    Ok(())
}

fn cmd_drqv2_export_replay(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Drqv2 {
        what:
            DrqCmd::ExportReplay {
                run,
                out,
                shard_trajectories,
                first,
                force,
            },
    } = cmd
    else {
        return Err(misrouted());
    };
    check_range_u("shard-trajectories", shard_trajectories, 1, 1_000_000)?;
    if let Some(n) = first {
        crate::error::Error::check("first", n >= 1, n, ">= 1")?;
    }
    let opts = CollectOpts {
        out: out.clone(),
        envs: 1,
        shard: (0, 1),
        resume: false,
        force,
        progress: false,
    };
    let m = crate::learner::drqv2::export_replay(&run, &opts, shard_trajectories, first)?;
    let successes: u64 = m.shards.iter().map(|s| s.successes).sum();
    let human = format!(
        "wrote {} trajectories ({} transitions, {} successes) of {} as a dataset in {}",
        m.trajectories,
        m.transitions,
        successes,
        run.display(),
        out.display()
    );
    let value = json!({
        "command": "drqv2 export-replay",
        "out": out,
        "trajectories": m.trajectories,
        "transitions": m.transitions,
        "successes": successes,
        "shards": m.shards.len(),
    });
    emit(g, &Said { value, human });
    Ok(())
}

fn cmd_drqv2_train(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Drqv2 {
        what:
            DrqCmd::Train {
                sim,
                envs,
                iterations,
                sgd_per_iteration,
                eval_every,
                eval_episodes,
                checkpoint_every,
                replay_capacity,
                dataset,
                out,
                resume,
                force,
            },
    } = cmd
    else {
        return Err(misrouted());
    };
    let cfg = load_config(g, &sim)?;
    let mut d = cfg.drqv2.clone();
    d.seed = sim.seed;
    if let Some(v) = envs {
        d.envs = v;
    }
    if let Some(v) = iterations {
        d.iterations = v;
    }
    if let Some(v) = sgd_per_iteration {
        d.sgd_per_iteration = v;
    }
    if let Some(v) = eval_every {
        d.eval_every = v;
    }
    if let Some(v) = eval_episodes {
        d.eval_episodes = v;
    }
    if let Some(v) = checkpoint_every {
        d.checkpoint_every = v;
    }
    if let Some(v) = replay_capacity {
        d.replay_capacity = v;
    }
    d.validate()?;
    let ctx = context(g)?;
    let offline = dataset.is_some();
    let opts = TrainOpts {
        dataset,
        out,
        resume,
        force,
        progress: !g.json,
    };
    let v = if offline {
        crate::learner::drqv2::train_offline(d, &opts, ctx)?
    } else {
        crate::learner::drqv2::train_online(d, cfg.sim, &opts, ctx)?
    };
    emit(g, &v);
    Ok(())
}

fn cmd_dt_train(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Dt {
        what:
            DtCmd::Train {
                dataset,
                out,
                seed,
                iterations,
                eval_every,
                eval_episodes,
                checkpoint_every,
                target_return,
                resume,
                force,
            },
    } = cmd
    else {
        return Err(misrouted());
    };
    let mut d = base_config(g)?.dt;
    if let Some(v) = seed {
        d.seed = v;
    }
    if let Some(v) = iterations {
        d.iterations = v;
    }
    if let Some(v) = eval_every {
        d.eval_every = v;
    }
    if let Some(v) = eval_episodes {
        d.eval_episodes = v;
    }
    if let Some(v) = checkpoint_every {
        d.checkpoint_every = v;
    }
    if let Some(v) = target_return {
        d.target_return = v;
    }
    d.validate()?;
    let ctx = context(g)?;
    let opts = TrainOpts {
        dataset: Some(dataset),
        out,
        resume,
        force,
        progress: !g.json,
    };
    let v = crate::learner::dt::train_dt(d, &opts, ctx)?;
    emit(g, &v);
    Ok(())
}

fn cmd_quickstart(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Quickstart {
        out,
        seed,
        learner_gpu,
        record,
    } = cmd
    else {
        return Err(misrouted());
    };
    let flags = SimFlags {
        scene: None,
        objects: None,
        resolution: None,
        action_frame: None,
        seed,
    };
    let cfg = load_config(g, &flags)?;
    let t0 = std::time::Instant::now();
    let ctx = context(g)?;
    let device = match &ctx {
        Some(c) if c.is_software() && !learner_gpu => {
            format!(
                "{} ({:?}), learner on cpu (flex)",
                c.info.name, c.info.backend
            )
        }
        Some(c) => format!("{} ({:?})", c.info.name, c.info.backend),
        None => "cpu (flex)".to_string(),
    };
    let v = quickstart(&cfg, &out, seed, learner_gpu, ctx, !g.json)?;
    if let Some(dir) = record {
        let r = crate::commands::QuickstartRecord::of(&v, t0.elapsed().as_secs_f64(), seed, device);
        let name = format!("quickstart-{}.json", r.machine.slug());
        crate::io::write_json_in(&dir, &name, &r)?;
    }
    emit(g, &v);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn the_command_line_definition_is_consistent() {
        // clap's own checks: no duplicate flags, valid defaults, well-formed value enums
        Cli::command().debug_assert();
    }

    #[test]
    fn flags_parse_into_the_dispatched_command() {
        let c = Cli::try_parse_from([
            "grasplab",
            "--device",
            "cpu",
            "--json",
            "eval",
            "--checkpoint",
            "r",
            "--episodes",
            "7",
        ])
        .unwrap();
        assert_eq!(c.global.device, DeviceChoice::Cpu);
        assert!(matches!(c.cmd, Cmd::Eval { episodes: 7, .. }));
        let e = Cli::try_parse_from(["grasplab", "--device", "tpu", "info"])
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("tpu") && e.contains("gpu") && e.contains("cpu"),
            "{e}"
        );
    }
}
