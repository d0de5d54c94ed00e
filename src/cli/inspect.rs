//! The handlers of the commands that look into a trained learner or measure it: `eval`,
//! `diagnose`, `heatmap`, `export-weights`, `pso-grid`, `bench act`, `bench train`.

use super::*;

pub(super) fn cmd_eval(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Eval {
        checkpoint,
        sim,
        episodes,
        search,
        video,
    } = cmd
    else {
        return Err(misrouted());
    };
    check_range_u("episodes", episodes, 1, 1_000_000)?;
    let sc = run_sim(&checkpoint, &sim)?;
    let ctx = context(g)?;
    // the checkpoint's [act] config, where these flags override it
    let flags = search.act();
    let search = (flags != Default::default()).then_some(flags);
    let mut rec = match video.video {
        Some(k) => {
            check_range_u(
                "--video",
                k.min(u32::MAX as usize) as u32,
                1,
                episodes.min(64),
            )?;
            Some(crate::sim::video::VideoRecorder::new(
                k,
                sc.resolution as usize,
                video.video_depth,
            )?)
        }
        None => None,
    };
    let p = eval_checkpoint(
        &checkpoint,
        &sc,
        sc.objects,
        episodes,
        sim.seed,
        search,
        ctx,
        rec.as_mut()
            .map(|r| r as &mut dyn crate::sim::rollout::Recorder),
    )?;
    let video_file = match &rec {
        Some(r) => Some(crate::commands::write_eval_video(
            r,
            &checkpoint,
            video.video_out.as_deref(),
            p.objects,
            p.iteration,
        )?),
        None => None,
    };
    let mut human = format!(
        "{:?} scene, {:?} objects: GSR {:.1}% [{:.1}, {:.1}] over {} episodes (mean {:.2} steps)",
        sc.scene,
        p.objects,
        100.0 * p.gsr,
        100.0 * p.ci95.0,
        100.0 * p.ci95.1,
        p.episodes,
        p.mean_length
    );
    if let Some(v) = &video_file {
        human += &format!("; video {}", v.display());
    }
    emit(g, &Said { value: p, human });
    Ok(())
}

pub(super) fn cmd_diagnose(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Diagnose(opts) = cmd else {
        return Err(misrouted());
    };
    let ctx = context(g)?;
    let r = diagnose(&opts, &ctx)?;
    emit(g, &r);
    Ok(())
}

pub(super) fn cmd_heatmap(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Heatmap {
        checkpoint,
        dataset,
        out,
        steps,
        grid,
        dz,
        dphi,
        at_greedy,
        record,
    } = cmd
    else {
        return Err(misrouted());
    };
    let slice = if at_greedy {
        HeatmapSlice::Greedy
    } else {
        HeatmapSlice::Fixed { dz, dphi }
    };
    emit_recorded(g, record.as_deref(), || {
        do_heatmap(
            &checkpoint,
            &dataset,
            &out,
            &steps,
            grid,
            slice,
            &context(g)?,
        )
    })
}

pub(super) fn cmd_export_weights(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::ExportWeights {
        checkpoint,
        out,
        probe,
    } = cmd
    else {
        return Err(misrouted());
    };
    let r = export_weights(&checkpoint, &out, probe)?;
    emit(g, &r);
    Ok(())
}

pub(super) fn cmd_pso_grid(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::PsoGrid {
        checkpoint,
        dataset,
        states,
        episodes,
    } = cmd
    else {
        return Err(misrouted());
    };
    let ctx = context(g)?;
    let v = do_pso_grid(&checkpoint, &dataset, states, episodes, &ctx)?;
    emit(g, &v);
    Ok(())
}

pub(super) fn cmd_search_quality(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::SearchQuality {
        checkpoint,
        dataset,
        states,
        seed,
        reference_population,
        reference_iterations,
        episodes,
        record,
    } = cmd
    else {
        return Err(misrouted());
    };
    emit_recorded(g, record.as_deref(), || {
        do_search_quality(
            &checkpoint,
            &dataset,
            states,
            seed,
            (reference_population, reference_iterations),
            episodes,
            &context(g)?,
        )
    })
}

pub(super) fn cmd_bench_act(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Bench {
        what:
            BenchCmd::Act {
                sim,
                envs,
                repeats,
                peer,
                record,
            },
    } = cmd
    else {
        return Err(misrouted());
    };
    let cfg = load_config(g, &sim)?;
    let ctx = context(g)?;
    let v = do_bench_act(&cfg.sim, &cfg.learner(), envs, repeats, &ctx, peer)?;
    if let Some(dir) = record {
        let name = format!("act-{}-{}.json", v.machine.slug(), v.resolution);
        crate::io::write_json_in(&dir, &name, &v)?;
    }
    emit(g, &v);
    Ok(())
}

pub(super) fn cmd_bench_train(g: &Global, cmd: Cmd) -> Result<()> {
    let Cmd::Bench {
        what:
            BenchCmd::Train {
                dataset,
                algorithm,
                batch,
                steps,
                baseline,
                peer,
                record,
            },
    } = cmd
    else {
        return Err(misrouted());
    };
    use crate::learner::Algorithm;
    if record.is_some() && algorithm != Algorithm::Qtopt {
        return Err(Error::invalid(
            "--record",
            format!("with --algorithm {}", algorithm.name()),
            "QT-Opt's step only (--algorithm qtopt)",
        ));
    }
    let ctx = context(g)?;
    let data = DatasetReader::open(&dataset)?;
    let dev = burn_device(&ctx)?;
    if algorithm != Algorithm::Qtopt {
        let mut cfg = base_config(g)?;
        if let Some(b) = batch {
            cfg.drqv2.batch_size = b;
            cfg.dt.batch_size = b;
        }
        let r = crate::learner::bench::bench_updates(
            &data,
            (&cfg.drqv2, &cfg.dt),
            algorithm,
            &dev,
            device_name(&ctx),
            steps,
            baseline,
        )?;
        emit(g, &r);
        return Ok(());
    }
    let mut file = train_file(g)?;
    if let Some(b) = batch {
        file.train.batch_size = b;
    }
    let data = std::sync::Arc::new(data);
    let r = crate::learner::bench::bench_train(
        &data,
        &file,
        &dev,
        device_name(&ctx),
        steps,
        baseline,
        peer,
    )?;
    if let Some(dir) = record {
        let name = format!("train-{}-{}.json", r.machine.slug(), r.resolution);
        crate::io::write_json_in(&dir, &name, &r)?;
    }
    emit(g, &r);
    Ok(())
}
