//! Smoke tests of every subcommand with tiny budgets, and bad-input handling.

use std::path::Path;
use std::process::{Command, Output};

fn grasplab(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_grasplab"))
        .args(args)
        .output()
        .expect("run grasplab")
}

fn ok_json(args: &[&str]) -> serde_json::Value {
    let out = grasplab(args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{args:?} failed: {stderr}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("{args:?}: not one JSON object ({e}): {stdout}"))
}

fn fails_with(args: &[&str], needles: &[&str]) {
    let out = grasplab(args);
    assert_eq!(
        out.status.code(),
        Some(2),
        "{args:?} should fail with exit 2"
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    for n in needles {
        assert!(stderr.contains(n), "{args:?}: stderr lacks `{n}`: {stderr}");
    }
}

/// `diagnose` of checkpoint `r` on dataset `d` into `out`: 10 calibration trajectories and
/// `episodes` evaluation episodes, then `more`.
fn diagnose_args<'a>(
    r: &'a str,
    d: &'a str,
    out: &'a str,
    episodes: &'a str,
    more: &[&'a str],
) -> Vec<&'a str> {
    let mut a = vec![
        "diagnose",
        "--device",
        "cpu",
        "--checkpoint",
        r,
        "--dataset",
        d,
        "--out",
        out,
        "--trajectories",
        "10",
        "--episodes",
        episodes,
    ];
    a.extend_from_slice(more);
    a
}

/// A tiny mixed-policy dataset at 16x16 (CPU path), `trajectories` long, into `out`.
fn collect_tiny(out: &str, trajectories: u32) {
    let t = trajectories.to_string();
    ok_json(&[
        "collect",
        "--device",
        "cpu",
        "--policy",
        "mixed",
        "--resolution",
        "16",
        "--trajectories",
        &t,
        "--envs",
        &t,
        "--out",
        out,
        "--json",
    ]);
}

/// A temporary directory holding [`collect_tiny`]'s dataset in `ds`.
fn tiny_dataset(trajectories: u32) -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    collect_tiny(ds.to_str().unwrap(), trajectories);
    (dir, ds)
}

/// The shipped smoke plan pointed at dataset `ds`, written as `dir/plan.toml`.
fn smoke_plan(dir: &Path, ds: &Path) -> std::path::PathBuf {
    let text = std::fs::read_to_string("configs/experiments/smoke.toml")
        .unwrap()
        .replace("out/smoke-data/single", ds.to_str().unwrap());
    let plan = dir.join("plan.toml");
    std::fs::write(&plan, &text).unwrap();
    plan
}

fn gpu_skipped() -> bool {
    std::env::var("GRASPLAB_SKIP_GPU").as_deref() == Ok("1")
}

#[test]
fn info_reports_the_adapter() {
    if gpu_skipped() {
        return;
    }
    let v = ok_json(&["info", "--json"]);
    assert!(v["name"].as_str().is_some_and(|s| !s.is_empty()));
    // a headless machine's stderr stays clean (no libwayland "XDG_RUNTIME_DIR" lines)
    let out = Command::new(env!("CARGO_BIN_EXE_grasplab"))
        .args(["info", "--json"])
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("XDG_RUNTIME_DIR"), "{err}");
    assert!(v["max_storage_buffer_binding_size"].as_u64().unwrap() > 0);
    assert!(v["software"].is_boolean());
}

#[test]
fn render_writes_png_grids_and_the_config() {
    let dir = tempfile::tempdir().unwrap();
    let mut devices = vec!["cpu"];
    if !gpu_skipped() {
        devices.push("gpu");
    }
    for device in devices {
        let out = dir.path().join(device);
        let o = out.to_str().unwrap();
        let v = ok_json(&[
            "render",
            "--device",
            device,
            "--scene",
            "multi",
            "--envs",
            "3",
            "--steps",
            "1",
            "--resolution",
            "16",
            "--out",
            o,
            "--json",
        ]);
        assert_eq!(v["files"].as_array().unwrap().len(), 4);
        let png = std::fs::read(out.join("rgb_step01.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let cfg = std::fs::read_to_string(out.join("config.toml")).unwrap();
        assert!(
            cfg.contains("resolution = 16") && cfg.contains("scene = \"multi\""),
            "{cfg}"
        );
        // no temporary files left behind
        for e in std::fs::read_dir(&out).unwrap() {
            let name = e.unwrap().file_name().into_string().unwrap();
            assert!(!name.ends_with(".tmp"), "{name}");
        }
    }
}

#[test]
fn bench_sim_reports_both_paths_and_their_ratio() {
    let dev = if gpu_skipped() { "cpu" } else { "gpu" };
    let v = ok_json(&[
        "bench",
        "sim",
        "--device",
        dev,
        "--envs",
        "33",
        "--steps",
        "2",
        "--cpu-envs",
        "5",
        "--cpu-steps",
        "1",
        "--resolution",
        "16",
        "--json",
    ]);
    assert!(v["cpu"]["env_steps_per_s"].as_f64().unwrap() > 0.0);
    if dev == "gpu" {
        assert!(v["gpu"]["env_steps_per_s"].as_f64().unwrap() > 0.0);
        assert!(v["speedup"].as_f64().unwrap() > 0.0);
        // the device traffic: a policy step is one submission and reads nothing back; a
        // collection step reads the packed frames (RGB u8 and depth u16, padded to words)
        // and the step infos of its 33 envs
        let t = &v["gpu_traffic_per_step"];
        assert_eq!(t["submissions"], 1.0);
        assert_eq!(t["readback_bytes"], 0.0);
        let c = &v["gpu_collect_traffic_per_step"];
        let frames = 33.0 * 16.0 * 16.0 * (3.0 + 2.0);
        let info = 33.0 * 32.0;
        let got = c["readback_bytes"].as_f64().unwrap();
        assert!(got >= frames + info && got <= frames + info + 64.0, "{c}");
    }
}

#[test]
fn policy_table_has_six_rows_with_intervals() {
    let v = ok_json(&[
        "policy-table",
        "--device",
        "cpu",
        "--episodes",
        "40",
        "--batch",
        "17",
        "--json",
    ]);
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 6);
    for r in rows {
        assert_eq!(r["episodes"], 40);
        let p = r["success_rate"].as_f64().unwrap();
        let lo = r["ci95"][0].as_f64().unwrap();
        let hi = r["ci95"][1].as_f64().unwrap();
        assert!(lo <= p && p <= hi);
    }
}

#[test]
fn quickstart_runs_end_to_end() {
    // the command (CPU path) ...
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("qs");
    let args = [
        "quickstart",
        "--out",
        out.to_str().unwrap(),
        "--device",
        "cpu",
        "--json",
    ];
    let v = ok_json(&args);
    assert!(v["policy_table"]["rows"].as_array().unwrap().len() == 6);
    assert!(out.join("render_multi").join("rgb_step06.png").exists());
    assert!(out.join("run.json").exists());
    // the demo shows learning: the trained policy clearly above its data's success rate
    let (data, trained) = (
        v["data_success_rate"].as_f64().unwrap(),
        v["trained_gsr_train_objects"].as_f64().unwrap(),
    );
    assert!(
        trained > data + 0.15,
        "trained {trained} against the data's {data}"
    );
    assert!(out.join("learning_curve.png").exists());
    // the GIF of 16 train-object episodes, also an image in the run's TensorBoard events
    let gif = std::fs::read(out.join("eval_video.gif")).unwrap();
    assert_eq!(&gif[..6], b"GIF89a");
    assert_eq!(v["video"], out.join("eval_video.gif").to_str().unwrap());
    let run = out.join("run_pso_cql");
    let images = grasplab::tensorboard::event_files(&run)
        .iter()
        .flat_map(|f| grasplab::tensorboard::read_events(f).unwrap())
        .flat_map(|e| e.values)
        .filter(|(t, _)| t == "eval/train/video")
        .count();
    assert_eq!(images, 1);
    // ... and the library function in process, on the wgpu device where there is one
    let ctx = if gpu_skipped() {
        None
    } else {
        Some(std::sync::Arc::new(
            grasplab::gpu::GpuContext::new(None).unwrap(),
        ))
    };
    // (with its own, tiny learner tables, which the quickstart takes over the shipped ones)
    let out2 = dir.path().join("qs2");
    let cfg = grasplab::settings::Config::parse(
        "[train]\ncql_candidates = 4\n[qnet]\nconv_widths = [4, 4, 4]\nhidden = [8, 8]\n[pso]\nparticles = 8\niterations = 2\n",
        Path::new("tiny.toml"),
    )
    .unwrap();
    let v = grasplab::commands::quickstart(&cfg, &out2, 0, false, ctx, false).unwrap();
    assert_eq!(v.command, "quickstart");
    assert_eq!(v.train.iterations, 600);
    assert_eq!(v.eval.len(), 2);
    assert_eq!(v.renders.len(), 2, "both scenes rendered");
    assert!(out2.join("run_pso_cql").join("success_curve.png").exists());
    assert!(out2.join("config.toml").exists());
}

fn assert_absent(p: &Path) {
    assert!(
        !p.exists(),
        "{} must not be created on bad input",
        p.display()
    );
}

#[test]
fn bad_values_give_clear_errors_and_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r");
    let o = out.to_str().unwrap();
    fails_with(
        &["render", "--device", "cpu", "--resolution", "8", "--out", o],
        &["sim.resolution", "16..=256"],
    );
    assert_absent(&out);
    fails_with(
        &["render", "--device", "cpu", "--envs", "0", "--out", o],
        &["envs", "1..=1024"],
    );
    assert_absent(&out);
    let cfg = dir.path().join("bad.toml");
    std::fs::write(&cfg, "[sim]\nt_maxx = 3\n").unwrap();
    fails_with(
        &[
            "render",
            "--device",
            "cpu",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            o,
        ],
        &["t_maxx"],
    );
    assert_absent(&out);
    std::fs::write(&cfg, "[sim]\nmove_scale = -1.0\n").unwrap();
    fails_with(
        &[
            "render",
            "--device",
            "cpu",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            o,
        ],
        &["sim.move_scale", "(0, 0.2]"],
    );
    assert_absent(&out);
    fails_with(
        &[
            "render",
            "--device",
            "cpu",
            "--config",
            "/nonexistent/x.toml",
            "--out",
            o,
        ],
        &["/nonexistent/x.toml"],
    );
    fails_with(
        &["bench", "sim", "--device", "cpu", "--envs", "0"],
        &["envs"],
    );
    if !gpu_skipped() {
        fails_with(
            &["info", "--adapter", "no-such-adapter-xyz"],
            &["no-such-adapter-xyz", "available"],
        );
    }
}

#[test]
fn collect_stats_show_merge_and_bench_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let dev = if gpu_skipped() { "cpu" } else { "gpu" };
    let full = dir.path().join("full");
    let f = full.to_str().unwrap();
    let common = [
        "--resolution",
        "16",
        "--trajectories",
        "24",
        "--shard-trajectories",
        "8",
        "--seed",
        "3",
    ];
    let mut args = vec![
        "collect", "--device", dev, "--policy", "mixed", "--envs", "10", "--out", f, "--json",
    ];
    args.extend(common);
    let v = ok_json(&args);
    assert_eq!(v["trajectories"], 24);
    assert_eq!(v["shards"], 3);
    assert!(v["bytes_per_transition"].as_f64().unwrap() > 16.0 * 16.0 * 5.0);
    let st = ok_json(&["dataset", "stats", f, "--json"]);
    assert_eq!(st["trajectories"], 24);
    assert!(st["average_trajectory_steps"].as_f64().unwrap() >= 1.0);
    // --record: the same figures with the manifest's CRC-32, as a small file to commit
    let recs = dir.path().join("records");
    ok_json(&[
        "dataset",
        "stats",
        f,
        "--record",
        recs.to_str().unwrap(),
        "--json",
    ]);
    let name = Path::new(f).file_name().unwrap().to_str().unwrap();
    let rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(recs.join(format!("{name}.json"))).unwrap())
            .unwrap();
    assert_eq!(rec["stats"], st);
    let manifest = std::fs::read(Path::new(f).join("manifest.json")).unwrap();
    assert_eq!(
        rec["manifest_crc32"],
        format!("{:08x}", crc32fast::hash(&manifest))
    );
    let png = dir.path().join("show.png");
    ok_json(&[
        "dataset",
        "show",
        f,
        "--out",
        png.to_str().unwrap(),
        "--json",
    ]);
    assert!(png.exists());
    // two parts, merged
    let mut parts = Vec::new();
    for k in 0..2 {
        let p = dir.path().join(format!("p{k}"));
        let shard = format!("{k}/2");
        let mut a = vec![
            "collect",
            "--device",
            dev,
            "--policy",
            "mixed",
            "--shard",
            &shard,
            "--out",
            p.to_str().unwrap(),
            "--json",
        ];
        a.extend(common);
        ok_json(&a);
        parts.push(p);
    }
    let merged = dir.path().join("merged");
    let m = ok_json(&[
        "dataset",
        "merge",
        merged.to_str().unwrap(),
        parts[0].to_str().unwrap(),
        parts[1].to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(m["trajectories"], 24);
    for i in 0..3 {
        let n = format!("shard-{i:05}.safetensors");
        assert_eq!(
            std::fs::read(full.join(&n)).unwrap(),
            std::fs::read(merged.join(&n)).unwrap(),
            "{n}"
        );
    }
    let b = ok_json(&[
        "bench", "dataset", f, "--batch", "8", "--iters", "3", "--device", dev, "--json",
    ]);
    assert!(b["host_samples_per_s"].as_f64().unwrap() > 0.0);
    // bad input: a re-run into the same directory is refused, a bad --shard is named
    let mut again = vec![
        "collect", "--device", "cpu", "--policy", "mixed", "--out", f,
    ];
    again.extend(common);
    fails_with(&again, &["--resume"]);
    let mut bad = vec!["collect", "--device", "cpu", "--shard", "2/2", "--out", f];
    bad.extend(common);
    fails_with(&bad, &["shard", "k/n"]);
    fails_with(
        &[
            "dataset",
            "stats",
            dir.path().join("none").to_str().unwrap(),
        ],
        &["none"],
    );
}

#[test]
fn train_eval_bench_and_pso_grid_smoke() {
    let (dir, ds) = tiny_dataset(40);
    let d = ds.to_str().unwrap();
    let cfg = dir.path().join("tiny.toml");
    std::fs::write(
        &cfg,
        "[train]\nbatch_size = 8\nmaximizer = \"pso\"\ncql_alpha = 1.0\ncql_candidates = 4\n[qnet]\nconv_widths = [4, 4, 4]\nhidden = [8, 8]\n[pso]\nparticles = 8\niterations = 2\n",
    )
    .unwrap();
    let c = cfg.to_str().unwrap();
    let run = dir.path().join("run");
    let r = run.to_str().unwrap();
    let v = ok_json(&[
        "train",
        "--device",
        "cpu",
        "--config",
        c,
        "--dataset",
        d,
        "--out",
        r,
        "--iterations",
        "4",
        "--eval-every",
        "2",
        "--eval-episodes",
        "3",
        "--json",
    ]);
    assert_eq!(v["iterations"], 4);
    assert_eq!(v["train"]["points"], 3); // iterations 0, 2, 4
    assert!(v["train"]["augsrc"].as_f64().is_some() && v["train"]["cv"].as_f64().is_some());
    for f in [
        "config.toml",
        "train_log.csv",
        "eval_log.jsonl",
        "summary.json",
        "success_curve.png",
        "checkpoints/latest/state.json",
    ] {
        assert!(run.join(f).exists(), "{f}");
    }
    let csv = std::fs::read_to_string(run.join("train_log.csv")).unwrap();
    assert_eq!(csv.lines().count(), 5, "header + 4 iterations");
    // resume continues to 6 and the log is continuous
    let v = ok_json(&[
        "train",
        "--device",
        "cpu",
        "--config",
        c,
        "--dataset",
        d,
        "--out",
        r,
        "--iterations",
        "6",
        "--eval-every",
        "2",
        "--eval-episodes",
        "3",
        "--resume",
        "--json",
    ]);
    assert_eq!(v["iterations"], 6);
    let csv = std::fs::read_to_string(run.join("train_log.csv")).unwrap();
    let its: Vec<&str> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap())
        .collect();
    assert_eq!(its, ["1", "2", "3", "4", "5", "6"]);
    // resuming with another config is refused, naming the keys that differ
    let changed = dir.path().join("changed.toml");
    std::fs::write(
        &changed,
        std::fs::read_to_string(&cfg)
            .unwrap()
            .replace("batch_size = 8", "batch_size = 8\nlr = 0.01"),
    )
    .unwrap();
    fails_with(
        &[
            "train",
            "--device",
            "cpu",
            "--config",
            changed.to_str().unwrap(),
            "--dataset",
            d,
            "--out",
            r,
            "--iterations",
            "6",
            "--resume",
        ],
        &[
            "training config",
            "train.lr = 0.0003",
            "train.lr = 0.01",
            "--force",
        ],
    );
    // a re-run without --resume/--force is refused
    fails_with(
        &[
            "train",
            "--device",
            "cpu",
            "--config",
            c,
            "--dataset",
            d,
            "--out",
            r,
        ],
        &["--resume"],
    );
    // bad training values are named
    std::fs::write(dir.path().join("bad.toml"), "[train]\ngamma = 1.5\n").unwrap();
    fails_with(
        &[
            "train",
            "--device",
            "cpu",
            "--config",
            dir.path().join("bad.toml").to_str().unwrap(),
            "--dataset",
            d,
            "--out",
            r,
        ],
        &["train.gamma", "[0, 1)"],
    );
    // `eval` of the run on 5 episodes, with more flags
    let eval = |more: &[&'static str]| -> Vec<&str> {
        let mut a = vec![
            "eval",
            "--device",
            "cpu",
            "--checkpoint",
            r,
            "--episodes",
            "5",
        ];
        a.extend_from_slice(more);
        a
    };
    let e = ok_json(&eval(&["--objects", "test", "--json"]));
    assert_eq!(e["episodes"], 5);
    assert_eq!(e["objects"], "test");
    // `--video 3 --video-depth`: one GIF of the first 3 episodes (RGB over depth, 16 x 16 at
    // twice the size, framed green or red once each ends), also a TensorBoard image
    ok_json(&eval(&["--video", "3", "--video-depth", "--json"]));
    let gif_path = Path::new(r).join("eval_video.gif");
    let bytes = std::fs::read(&gif_path).unwrap();
    let mut opts = gif::DecodeOptions::new();
    opts.set_color_output(gif::ColorOutput::RGBA);
    let mut dec = opts.read_info(bytes.as_slice()).unwrap();
    // 2 x 2 tiles of (32 + 4) x (64 + 4) pixels, a 1-pixel gap around each
    assert_eq!((dec.width(), dec.height()), (75, 139));
    let mut frames = Vec::new();
    while let Some(f) = dec.read_next_frame().unwrap() {
        frames.push(f.buffer.to_vec());
    }
    assert!(frames.len() >= 2, "{} frames", frames.len());
    let px = |f: &[u8], x: usize, y: usize| {
        let o = (y * 75 + x) * 4;
        (f[o], f[o + 1], f[o + 2])
    };
    let last = frames.last().unwrap();
    for (x, y) in [(1, 1), (38, 1), (1, 70)] {
        let (r, g, b) = px(last, x, y);
        assert!(
            (g > 150 && r < 100) || (r > 180 && g < 100),
            "tile border at ({x}, {y}) is {:?}, neither green nor red",
            (r, g, b)
        );
    }
    assert_eq!(
        px(last, 40, 72),
        (255, 255, 255),
        "the fourth tile is empty"
    );
    let images: Vec<Vec<u8>> = grasplab::tensorboard::event_files(Path::new(r))
        .iter()
        .flat_map(|f| grasplab::tensorboard::read_events(f).unwrap())
        .flat_map(|e| e.values)
        .filter(|(tag, _)| tag == "eval/train/video")
        .filter_map(|(_, v)| match v {
            grasplab::tensorboard::Value::Image { encoded, .. } => Some(encoded),
            _ => None,
        })
        .collect();
    assert_eq!(
        images,
        vec![bytes],
        "the GIF is in the run's TensorBoard events"
    );
    fails_with(&eval(&["--video", "9"]), &["--video", "1..=5"]);
    // `export-weights`: the acting network and its probe; a bad probe count is named
    let wf = dir.path().join("q.safetensors");
    let w = ok_json(&[
        "export-weights",
        r,
        "--out",
        wf.to_str().unwrap(),
        "--probe",
        "4",
        "--json",
    ]);
    assert_eq!(w["probe"], 4);
    assert!(w["tensors"].as_u64().unwrap() >= 20, "{w}");
    let st = safetensors::SafeTensors::deserialize(&std::fs::read(&wf).unwrap())
        .unwrap()
        .tensor("probe.q")
        .unwrap()
        .shape()
        .to_vec();
    assert_eq!(st, vec![4]);
    fails_with(
        &[
            "export-weights",
            r,
            "--out",
            wf.to_str().unwrap(),
            "--probe",
            "0",
        ],
        &["--probe", "1..=1024"],
    );
    // a larger acting search at evaluation; a budget out of the maximiser's range is named
    let wide = ok_json(&eval(&[
        "--search-population",
        "24",
        "--search-iterations",
        "3",
        "--json",
    ]));
    assert_eq!(wide["episodes"], 5);
    // scoring by the mean over the four mirrors of (s, a): the same scenes, another policy
    let m = ok_json(&eval(&["--mirror-average", "--json"]));
    assert_eq!(m["episodes"], 5);
    fails_with(
        &eval(&["--search-population", "1"]),
        &["act.population", "2..=4096"],
    );
    // another resolution than the checkpoint's is refused by name, before any weight loads
    fails_with(
        &[
            "eval",
            "--device",
            "cpu",
            "--checkpoint",
            r,
            "--resolution",
            "32",
            "--episodes",
            "2",
        ],
        &["image resolution", "is 16 there but 32 here"],
    );
    let g = ok_json(&[
        "pso-grid",
        "--device",
        "cpu",
        "--checkpoint",
        r,
        "--dataset",
        d,
        "--states",
        "6",
        "--json",
    ]);
    assert_eq!(g["rows"].as_array().unwrap().len(), 18);
    // CEM's and PSO's picks against the best found, in the training and the acting search;
    // acting with each in the simulator; the record is the report
    let sq_record = dir.path().join("sq").join("sq.json");
    let sq_args = |states: &str, population: &str, more: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = [
            "search-quality",
            "--device",
            "cpu",
            "--checkpoint",
            r,
            "--dataset",
            d,
            "--states",
            states,
            "--reference-population",
            population,
            "--reference-iterations",
            "2",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        v.extend(more.iter().map(|s| s.to_string()));
        v
    };
    fn strs(v: &[String]) -> Vec<&str> {
        v.iter().map(|s| s.as_str()).collect()
    }
    let a = sq_args(
        "5",
        "8",
        &[
            "--episodes",
            "3",
            "--record",
            sq_record.to_str().unwrap(),
            "--json",
        ],
    );
    let sq = ok_json(&strs(&a));
    let rows = sq["rows"].as_array().unwrap();
    let kinds: Vec<(&str, &str)> = rows
        .iter()
        .map(|r| {
            (
                r["search"].as_str().unwrap(),
                r["maximizer"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        kinds,
        [
            ("training", "cem"),
            ("training", "pso"),
            ("acting", "cem"),
            ("acting", "pso")
        ]
    );
    for row in rows {
        let (q, gap, near) = (
            row["mean_q"].as_f64().unwrap(),
            row["mean_gap"].as_f64().unwrap(),
            row["near_best"].as_f64().unwrap(),
        );
        assert!(
            (0.0..=1.0).contains(&q) && gap >= 0.0 && (0.0..=1.0).contains(&near),
            "{row}"
        );
        assert_eq!(
            row["evaluations"].as_u64().unwrap(),
            row["population"].as_u64().unwrap() * row["iterations"].as_u64().unwrap()
        );
        // only the acting searches act in the simulator
        let acting = row["search"] == "acting";
        assert_eq!(row.get("gsr").is_some(), acting, "{row}");
        if acting {
            assert_eq!(row["gsr"]["episodes"], 3);
        }
    }
    let vs = sq["versus"].as_array().unwrap();
    assert_eq!(vs.len(), 2);
    for v in vs {
        let (above, below) = (
            v["pso_above_cem"].as_f64().unwrap(),
            v["cem_above_pso"].as_f64().unwrap(),
        );
        assert!(above >= 0.0 && below >= 0.0 && above + below <= 1.0, "{v}");
        assert_eq!(v["reference_evaluations"], 16);
    }
    let rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&sq_record).unwrap()).unwrap();
    assert_eq!(rec, sq);
    // acting with the maximiser it trained with plays the run's own final evaluation point
    // again (its seed, its episodes, its [act] search)
    let log = std::fs::read_to_string(run.join("eval_log.jsonl")).unwrap();
    let last: serde_json::Value = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .rfind(|p| p["objects"] == "train")
        .unwrap();
    assert_eq!(
        (&last["iteration"], &last["episodes"]),
        (&6.into(), &3.into())
    );
    let own = rows
        .iter()
        .find(|r| r["search"] == "acting" && r["maximizer"] == sq["trained_with"])
        .unwrap();
    assert_eq!(own["gsr"]["successes"], last["successes"]);
    assert_eq!(own["gsr"]["mean_length"], last["mean_length"]);
    fails_with(&strs(&sq_args("0", "8", &[])), &["--states", "1..=4096"]);
    fails_with(
        &strs(&sq_args("5", "1", &[])),
        &["--reference-population", "2..=4096"],
    );
    let txt = dir.path().join("sq.txt");
    fails_with(
        &strs(&sq_args("5", "8", &["--record", txt.to_str().unwrap()])),
        &["--record", "a .json file"],
    );
    assert!(!txt.exists());
    // diagnostics: calibration on the training data (flagged), three actions scored per state
    let out = dir.path().join("diag");
    let o = out.to_str().unwrap();
    let x = ok_json(&diagnose_args(r, d, o, "7", &["--json"]));
    assert_eq!(x["calibration"]["trajectories"], 10);
    assert_eq!(x["calibration"]["held_out"], false, "the run's own dataset");
    let rows = x["calibration"]["by_timestep"].as_array().unwrap();
    assert_eq!(rows[0]["n"], 10, "every trajectory has a step 0");
    let b = &x["behaviour"];
    assert_eq!(b["episodes"], 7);
    let hist: u64 = b["abs_phi_at_close_hist"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(hist, 7, "every episode closes once");
    // the outcomes partition the episodes, and the two success keys are the successes
    let oc = b["outcomes"].as_object().unwrap();
    let count = |k: &str| oc.get(k).and_then(|v| v.as_u64()).unwrap_or(0);
    assert_eq!(
        oc.values().map(|v| v.as_u64().unwrap()).sum::<u64>(),
        7,
        "{oc:?}"
    );
    assert_eq!(
        count("success") + count("timeout_success"),
        b["successes"].as_u64().unwrap(),
        "{oc:?}"
    );
    let q = x["action_values"]["q_expert"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&q));
    let dump = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    assert_eq!(dump.lines().count(), 7);
    let ep: serde_json::Value = serde_json::from_str(dump.lines().next().unwrap()).unwrap();
    let steps = ep["steps"].as_array().unwrap();
    assert_eq!(steps.len() as u64, ep["close"]["length"].as_u64().unwrap());
    assert_eq!(ep["objects"].as_array().unwrap().len(), 1);
    assert!(out.join("calibration.png").exists());
    let om = dir.path().join("diag_m");
    let xm = ok_json(&diagnose_args(
        r,
        d,
        om.to_str().unwrap(),
        "7",
        &[
            "--mirror-average",
            "--search-population",
            "12",
            "--search-dz-down",
            "0.5",
            "--json",
        ],
    ));
    assert_eq!(xm["behaviour"]["episodes"], 7);
    // the acting it used, the checkpoint's [act] with the flags over it
    assert_eq!(x["act"]["mirror_average"], false, "{}", x["act"]);
    assert_eq!(
        (&xm["act"]["mirror_average"], &xm["act"]["population"]),
        (&serde_json::json!(true), &serde_json::json!(12)),
        "{}",
        xm["act"]
    );
    assert!((xm["act"]["dz_down_fraction"].as_f64().unwrap() - 0.5).abs() < 1e-6);
    // the calibration scores Q as the policy does: the mirror mean with --mirror-average, on
    // the same trajectories (same seed), so the values move and the counts do not
    let (cal, calm) = (&x["calibration"], &xm["calibration"]);
    assert_eq!(
        (&cal["mirror_average"], &calm["mirror_average"]),
        (&serde_json::json!(false), &serde_json::json!(true))
    );
    assert_eq!(cal["transitions"], calm["transitions"]);
    assert_ne!(
        cal["mean_q"], calm["mean_q"],
        "mirror-averaged Q is another function"
    );
    assert_eq!(cal["mean_return"], calm["mean_return"]);
    fails_with(
        &diagnose_args(r, d, o, "7", &["--search-dz-down", "2"]),
        &["act.dz_down_fraction", "[0, 1]"],
    );
    let qm = xm["action_values"]["q_expert"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&qm));
    fails_with(
        &diagnose_args(r, d, o, "0", &[]),
        &["episodes", "1..=65536"],
    );
    let a = ok_json(&[
        "bench",
        "act",
        "--device",
        "cpu",
        "--resolution",
        "16",
        "--envs",
        "4",
        "--repeats",
        "2",
        "--json",
    ]);
    assert_eq!(a["rows"].as_array().unwrap().len(), 2);
    assert!(a["rows"][1]["batched_speedup_over_loop"].as_f64().unwrap() > 0.0);
    // one config for every command: the learner file's [pso] sets bench act's budget
    // (8 particles x 2 iterations), and a simulator command accepts the same file
    let a = ok_json(&[
        "bench",
        "act",
        "--device",
        "cpu",
        "--config",
        c,
        "--resolution",
        "16",
        "--envs",
        "2",
        "--repeats",
        "1",
        "--json",
    ]);
    assert_eq!(a["rows"][1]["maximizer"], "pso");
    assert_eq!(a["rows"][1]["budget"], 16);
    // the acting row's flop count and its ratio to the bound: 16 head evaluations per
    // action (no mirror average) plus one encoding
    let ac = &a["acting"];
    assert_eq!(ac["head_evals_per_action"], 16);
    let f = |k: &str| ac[k].as_f64().unwrap();
    assert!(
        (f("flop_per_action") - (16.0 * f("head_flop_per_eval") + f("encode_flop_per_state")))
            .abs()
            < 1.0
    );
    assert!(f("matmul_gflop_per_s") > 0.0 && f("ratio_to_bound") > 0.0);
    // the evaluation rollout's device traffic is measured on the wgpu path only
    assert!(ac["eval_traffic_per_step"].is_null());
    assert!((f("ms_per_100_episode_point") - 500.0 * f("amortised_ms_per_action")).abs() < 1e-6);
    let p = ok_json(&[
        "policy-table",
        "--device",
        "cpu",
        "--config",
        c,
        "--episodes",
        "4",
        "--batch",
        "4",
        "--json",
    ]);
    assert_eq!(p["rows"].as_array().unwrap().len(), 6);
    let t = ok_json(&[
        "bench",
        "train",
        "--device",
        "cpu",
        "--dataset",
        d,
        "--batch",
        "8",
        "--steps",
        "2",
        "--baseline",
        "--peer",
        "off",
        "--record",
        dir.path().join("bench").to_str().unwrap(),
        "--json",
    ]);
    // the record is the JSON itself (f32s written at their own precision), with where it ran
    let recs: Vec<_> = std::fs::read_dir(dir.path().join("bench"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    assert_eq!(recs.len(), 1, "{recs:?}");
    let name = recs[0].file_name().unwrap().to_string_lossy().to_string();
    assert!(
        name.starts_with("train-") && name.ends_with("-16.json"),
        "{name}"
    );
    let rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&recs[0]).unwrap()).unwrap();
    assert_eq!(rec["main"]["ms_per_step"], t["main"]["ms_per_step"]);
    assert_eq!(
        rec["main"]["transfers_per_step"],
        t["main"]["transfers_per_step"]
    );
    assert_eq!(
        (&rec["commit"], &rec["machine"]),
        (&t["commit"], &t["machine"])
    );
    assert!(rec["machine"]["threads"].as_u64().unwrap() >= 1 && rec["commit"].is_string());
    fails_with(
        &[
            "bench",
            "train",
            "--device",
            "cpu",
            "--dataset",
            d,
            "--algorithm",
            "dt",
            "--record",
            "x",
        ],
        &["--record", "qtopt"],
    );
    assert!(t["main"]["sgd_steps_per_s"].as_f64().unwrap() > 0.0);
    assert!(t["main"]["phases"]["backward_ms"].as_f64().unwrap() > 0.0);
    assert_eq!(t["main"]["conv"], "fast");
    assert_eq!(t["baseline"]["conv"], "burn");
    assert!(t["speedup_vs_baseline"].as_f64().unwrap() > 0.0);
    assert!(t["threads"].as_u64().unwrap() >= 1);
    assert!(t["peak_rss_bytes"].as_u64().unwrap() > 0);
    // both conv paths compute the same step: equal losses up to rounding
    let (l1, l0) = (
        t["main"]["last_loss"].as_f64().unwrap(),
        t["baseline"]["last_loss"].as_f64().unwrap(),
    );
    assert!((l1 - l0).abs() < 1e-3, "fast {l1} vs burn {l0}");
    // what a step moves: one host read (the 8 logged statistics, f32, in one transaction),
    // the minibatch's two image stacks (8 x 4 x 16 x 16 f32 each) among its uploads, and no
    // kernel launch on flex
    let tr = &t["main"]["transfers_per_step"];
    assert_eq!(
        (tr["reads"].as_f64(), tr["read_bytes"].as_f64()),
        (Some(1.0), Some(32.0)),
        "{tr}"
    );
    assert_eq!(tr["kernel_launches"], 0.0, "{tr}");
    assert!(
        tr["upload_bytes"].as_f64().unwrap() >= 2.0 * 8.0 * 4.0 * 256.0 * 4.0,
        "{tr}"
    );
    // collection with the learned policy through the same rollout driver: the spec names it
    let lds = dir.path().join("learned");
    let l = ok_json(&[
        "collect",
        "--device",
        "cpu",
        "--policy-checkpoint",
        r,
        "--resolution",
        "16",
        "--trajectories",
        "5",
        "--envs",
        "3",
        "--out",
        lds.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(l["trajectories"], 5);
    let spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(lds.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(spec["spec"]["policy"], "learned");
    assert!(
        spec["spec"]["learned_checkpoint"]
            .as_str()
            .unwrap()
            .contains("checkpoints")
    );
    // Q-value heatmaps over (dx, dy) for two steps of a trajectory
    let hm = dir.path().join("hm.png");
    let h = ok_json(&[
        "heatmap",
        "--device",
        "cpu",
        "--checkpoint",
        r,
        "--dataset",
        d,
        "--out",
        hm.to_str().unwrap(),
        "--steps",
        "0,1",
        "--grid",
        "5",
        "--record",
        dir.path().join("hm_rec").join("hm.json").to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(h["steps"], serde_json::json!([0, 1]));
    // its record: the report, with the network and the trajectory it drew
    let rec: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("hm_rec").join("hm.json")).unwrap(),
    )
    .unwrap();
    // (the f32 Q bounds print in their shortest form in the record, widened on stdout)
    for (k, v) in h.as_object().unwrap() {
        match v.as_f64() {
            Some(x) if k.starts_with("q_") => {
                assert_eq!(rec[k].as_f64().map(|y| y as f32), Some(x as f32), "{k}")
            }
            _ => assert_eq!(&rec[k], v, "{k}"),
        }
    }
    assert_eq!(
        (&h["dz"], &h["dphi"]),
        (
            &serde_json::json!([-1.0, -1.0]),
            &serde_json::json!([0.0, 0.0])
        )
    );
    assert!(h.get("greedy").is_none(), "{h}");
    assert!(h["iteration"].as_u64().unwrap() > 0, "{h}");
    assert!(h["checkpoint"].as_str().unwrap().ends_with("latest"), "{h}");
    let crc = format!(
        "{:08x}",
        crc32fast::hash(&std::fs::read(ds.join("manifest.json")).unwrap())
    );
    assert_eq!(h["dataset_manifest_crc32"], crc.as_str());
    assert!(h["trajectory"].as_u64().is_some(), "{h}");
    let (lo, hi) = (h["q_min"].as_f64().unwrap(), h["q_max"].as_f64().unwrap());
    assert!(0.0 <= lo && lo <= hi && hi <= 1.0, "Q range [{lo}, {hi}]");
    assert!(std::fs::metadata(&hm).unwrap().len() > 1000, "a PNG");
    assert_eq!(h["out"], hm.to_str().unwrap());
    // each step drawn at the dz and dphi of its greedy action
    let hg = dir.path().join("hm_greedy.png");
    let greedy_args = |more: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = [
            "heatmap",
            "--device",
            "cpu",
            "--checkpoint",
            r,
            "--dataset",
            d,
            "--out",
            hg.to_str().unwrap(),
            "--steps",
            "0,1",
            "--grid",
            "5",
            "--at-greedy",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        v.extend(more.iter().map(|s| s.to_string()));
        v
    };
    let g = ok_json(&strs(&greedy_args(&["--json"])));
    let acts = g["greedy"].as_array().unwrap();
    assert_eq!(acts.len(), 2, "{g}");
    for (i, a) in acts.iter().enumerate() {
        assert_eq!(g["dz"][i], a[2], "{g}");
        assert_eq!(g["dphi"][i], a[3], "{g}");
        assert!((-1.0..=1.0).contains(&a[2].as_f64().unwrap()), "{g}");
    }
    assert!(hg.exists());
    let clash = greedy_args(&["--dz", "0.5"]);
    fails_with(&strs(&clash), &["--at-greedy", "--dz"]);
    // a directory: heatmap.png inside it
    let hd = dir.path().join("hm_dir");
    let h = ok_json(&[
        "heatmap",
        "--device",
        "cpu",
        "--checkpoint",
        r,
        "--dataset",
        d,
        "--out",
        hd.to_str().unwrap(),
        "--steps",
        "0",
        "--grid",
        "3",
        "--json",
    ]);
    assert_eq!(h["out"], hd.join("heatmap.png").to_str().unwrap());
    assert!(hd.join("heatmap.png").exists());
    // a step beyond every trajectory is an error naming the longest length, and writes nothing
    let hx = dir.path().join("hm_none");
    fails_with(
        &[
            "heatmap",
            "--device",
            "cpu",
            "--checkpoint",
            r,
            "--dataset",
            d,
            "--out",
            hx.to_str().unwrap(),
            "--steps",
            "99",
        ],
        &["steps", "[99]", "longest trajectory"],
    );
    assert_absent(&hx);
    fails_with(
        &[
            "heatmap",
            "--device",
            "cpu",
            "--checkpoint",
            r,
            "--dataset",
            d,
            "--out",
            hm.to_str().unwrap(),
            "--grid",
            "2",
        ],
        &["grid", "3..=201"],
    );
    // the on-device evaluation loop (sim buffer -> Q-net -> maximiser -> sim actions)
    if !gpu_skipped() {
        let e = ok_json(&["eval", "--checkpoint", r, "--episodes", "3", "--json"]);
        assert_eq!(e["episodes"], 3);
    }
}

/// `--order seed` runs every variant of a dataset at a seed before the next seed, and shards
/// that order: of cem/0, pso_cql/0, cem/1, pso_cql/1, shard 1/2 is both pso_cql cells (in the
/// plan's order it would be cem/1 and pso_cql/1).
#[test]
fn experiment_cells_run_seed_first_with_order_seed() {
    let (dir, ds) = tiny_dataset(30);
    let plan = smoke_plan(dir.path(), &ds);
    let out = dir.path().join("exp");
    let r = ok_json(&[
        "experiment",
        "run",
        plan.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--order",
        "seed",
        "--shard",
        "1/2",
        "--device",
        "cpu",
        "--json",
    ]);
    assert_eq!(r["completed"], 2, "{r}");
    assert!(out.join("pso_cql/single/seed0/summary.json").exists());
    assert!(out.join("pso_cql/single/seed1/summary.json").exists());
    assert!(!out.join("cem").exists(), "shard 0's cells");
    fails_with(
        &[
            "experiment",
            "run",
            plan.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--order",
            "random",
        ],
        &["--order", "plan", "seed"],
    );
}

/// A machine without some of a plan's datasets (a learned-policy dataset made on another kind
/// of CPU) runs the cells of the ones it has with `--datasets`; without it, it is refused,
/// naming the missing dataset, and nothing runs.
#[test]
fn experiment_subset_needs_only_its_own_datasets() {
    let (dir, ds) = tiny_dataset(30);
    let plan = smoke_plan(dir.path(), &ds);
    let text = std::fs::read_to_string(&plan).unwrap().replace(
        "[datasets]\n",
        "[datasets]\nlearned = \"nowhere/learned\"\n",
    );
    std::fs::write(&plan, text).unwrap();
    let out = dir.path().join("exp");
    let (p, o) = (plan.to_str().unwrap(), out.to_str().unwrap());
    let args = ["experiment", "run", p, "--out", o, "--device", "cpu"];
    fails_with(&args, &["learned", "nowhere/learned"]);
    assert!(!out.join("cem").exists(), "nothing ran");
    let r = ok_json(
        &[
            &args[..],
            &["--datasets", "single", "--shard", "1/2", "--json"],
        ]
        .concat(),
    );
    // 2 variants x 2 datasets x 2 seeds; the single dataset's 4, of which shard 1/2 has 2
    assert_eq!(
        (
            r["cells_in_plan"].as_u64(),
            r["cells_selected"].as_u64(),
            r["completed"].as_u64()
        ),
        (Some(8), Some(4), Some(2)),
        "{r}"
    );
    assert!(out.join("cem/single/seed1/summary.json").exists());
    assert!(!out.join("cem/learned").exists());
}

/// A run checks the records of its selected datasets only: another dataset's data may be
/// another collection here (a learned-policy dataset made on another kind of CPU) without
/// stopping the selected cells, while a run that reads those data is refused.
#[test]
fn a_subset_run_checks_only_its_own_datasets_records() {
    let (dir, ds) = tiny_dataset(30);
    let other = dir.path().join("other");
    let cp = Command::new("cp")
        .args(["-r", ds.to_str().unwrap(), other.to_str().unwrap()])
        .status()
        .unwrap();
    assert!(cp.success());
    let plan = smoke_plan(dir.path(), &ds);
    let text = std::fs::read_to_string(&plan).unwrap().replace(
        "[datasets]\n",
        &format!("[datasets]\nother = \"{}\"\n", other.display()),
    );
    std::fs::write(&plan, text).unwrap();
    let (out, recs) = (dir.path().join("exp"), dir.path().join("records"));
    let (p, o, rs) = (
        plan.to_str().unwrap(),
        out.to_str().unwrap(),
        recs.to_str().unwrap(),
    );
    let args = [
        "experiment",
        "run",
        p,
        "--out",
        o,
        "--device",
        "cpu",
        "--records",
        rs,
        "--shard",
        "0/2",
    ];
    let r = ok_json(&[&args[..], &["--datasets", "other", "--json"]].concat());
    assert_eq!(r["completed"], 2, "{r}");
    // the other dataset is made again differently: its records no longer match it
    let mpath = other.join("manifest.json");
    let m = std::fs::read_to_string(&mpath).unwrap();
    std::fs::write(&mpath, m.replacen("\"device\"", "\"device\" ", 1)).unwrap();
    for extra in [&["--datasets", "other"][..], &[]] {
        fails_with(
            &[&args[..], extra].concat(),
            &["other", "record.json", "manifest", "CRC-32"],
        );
    }
    assert!(!out.join("cem/single").exists(), "nothing ran");
    let r = ok_json(&[&args[..], &["--datasets", "single", "--json"]].concat());
    assert_eq!(r["completed"], 2, "{r}");
    assert!(recs.join("cem/single/seed0/record.json").exists());
}

#[test]
fn experiment_runs_shards_resumes_and_reports() {
    let (dir, ds) = tiny_dataset(30);
    let d = ds.to_str().unwrap();
    let plan = smoke_plan(dir.path(), &ds);
    let text = std::fs::read_to_string(&plan).unwrap();
    let p = plan.to_str().unwrap();
    let out = dir.path().join("exp");
    let o = out.to_str().unwrap();
    let run = |extra: &[&str]| {
        let mut a = vec![
            "experiment",
            "run",
            p,
            "--out",
            o,
            "--device",
            "cpu",
            "--json",
        ];
        a.extend_from_slice(extra);
        ok_json(&a)
    };
    // two workers split the 2 variants x 1 dataset x 2 seeds grid
    let r1 = run(&["--shard", "1/2"]);
    assert_eq!(
        (r1["cells_in_plan"].as_u64(), r1["cells_in_shard"].as_u64()),
        (Some(4), Some(2))
    );
    assert_eq!(r1["completed"], 2);
    assert!(out.join("cem/single/seed1/summary.json").exists());
    assert!(out.join("pso_cql/single/seed1/summary.json").exists());
    assert!(!out.join("cem/single/seed0").exists(), "shard 0's cell");
    let r0 = run(&["--shard", "0/2"]);
    assert_eq!(r0["completed"], 2);
    // everything done: a rerun skips all
    let r = run(&[]);
    assert_eq!(
        (r["skipped"].as_u64(), r["completed"].as_u64()),
        (Some(4), Some(0))
    );
    // --datasets selects the named datasets' cells; a name not in the plan is refused
    let r = run(&["--datasets", "single"]);
    assert_eq!(
        (r["cells_selected"].as_u64(), r["skipped"].as_u64()),
        (Some(4), Some(4))
    );
    fails_cleanly(
        dir.path(),
        &[
            "experiment",
            "run",
            p,
            "--out",
            o,
            "--device",
            "cpu",
            "--datasets",
            "single,multi_expret",
        ],
        &["`datasets`", "\"multi_expret\"", "datasets: single"],
    );
    // a cell stopped before its summary resumes from its checkpoint
    std::fs::remove_file(out.join("pso_cql/single/seed0/summary.json")).unwrap();
    // while another process trains it (its run lock held), the cell is left to that process:
    // neither run twice nor recorded as failed
    let held = grasplab::learner::run::RunLock::acquire(&out.join("pso_cql/single/seed0")).unwrap();
    let r = run(&[]);
    assert_eq!(
        (r["skipped"].as_u64(), r["completed"].as_u64()),
        (Some(3), Some(0))
    );
    assert_eq!(r["busy"][0], "pso_cql/single/seed0", "{r}");
    assert_eq!(r["failed"].as_array().map(Vec::len), Some(0), "{r}");
    assert!(!out.join("pso_cql/single/seed0/failed.json").exists());
    drop(held);
    let r = run(&[]);
    assert_eq!(
        (r["skipped"].as_u64(), r["completed"].as_u64()),
        (Some(3), Some(1))
    );
    let csv = std::fs::read_to_string(out.join("pso_cql/single/seed0/train_log.csv")).unwrap();
    assert_eq!(
        csv.lines().count(),
        5,
        "header + 4 iterations, none repeated"
    );
    // the cem variant's override reached its cells
    let cfg = std::fs::read_to_string(out.join("cem/single/seed1/config.toml")).unwrap();
    assert!(
        cfg.contains("maximizer = \"cem\"") && cfg.contains("seed = 1"),
        "{cfg}"
    );
    let rep = ok_json(&[
        "experiment",
        "report",
        o,
        "--device",
        "cpu",
        "--latency",
        "--json",
    ]);
    assert_eq!(rep["improvement"].as_array().unwrap().len(), 1);
    assert_eq!(rep["improvement"][0]["a"], "pso_cql");
    assert_eq!(rep["latency"]["rows"].as_array().unwrap().len(), 2);
    // and the policy's own search: the default config acts with its training budget, plain
    let acting = &rep["latency"]["acting"];
    assert_eq!(acting["mirror_average"], false, "{acting}");
    assert_eq!(
        acting["budget"], rep["latency"]["rows"][1]["budget"],
        "{acting}"
    );
    let rows = rep["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert!(
        rows.iter()
            .all(|r| r["seeds_done"] == 2 && r["seeds_failed"] == 0)
    );
    let (lo, hi) = (
        rows[0]["final_gsr_ci95"][0].as_f64().unwrap(),
        rows[0]["final_gsr_ci95"][1].as_f64().unwrap(),
    );
    assert!(lo <= hi);
    for f in [
        "report.md",
        "report.csv",
        "report.json",
        "curves_single.png",
        "plan.json",
    ] {
        assert!(out.join(f).exists(), "{f}");
    }
    // the latency table names the image size it was measured at
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    let side = rep["latency"]["resolution"].as_u64().unwrap();
    assert!(md.contains(&format!("{side} x {side} images")), "{md}");
    // bad plans are refused before any cell runs, naming the problem
    let bad = |name: &str, body: &str, needles: &[&str]| {
        let bp = dir.path().join(name);
        std::fs::write(&bp, body).unwrap();
        let bo = dir.path().join(format!("{name}.out"));
        fails_with(
            &[
                "experiment",
                "run",
                bp.to_str().unwrap(),
                "--out",
                bo.to_str().unwrap(),
                "--device",
                "cpu",
            ],
            needles,
        );
        assert!(!bo.join("plan.json").exists(), "{name}: nothing written");
    };
    bad(
        "unknown.toml",
        &format!("{text}\nlength = 3\n"),
        &["length"],
    );
    bad(
        "nodata.toml",
        &text.replace(d, &format!("{d}-missing")),
        &["dataset single"],
    );
    bad(
        "badvar.toml",
        &text.replace("cql_alpha = 0.0", "gamma = 2.0"),
        &["variant cem", "train.gamma"],
    );
    // another plan cannot reuse the directory
    let other = dir.path().join("other.toml");
    std::fs::write(&other, text.replace("seeds = [0, 1]", "seeds = [0]")).unwrap();
    fails_with(
        &[
            "experiment",
            "run",
            other.to_str().unwrap(),
            "--out",
            o,
            "--device",
            "cpu",
        ],
        &["different plan"],
    );
}

#[test]
fn experiment_reeval_evaluates_the_kept_checkpoints_again_and_reports_them() {
    let (dir, ds) = tiny_dataset(30);
    let d = ds.to_str().unwrap();
    // one PSO+CQL cell that keeps its checkpoints at 2 and 4, with a CEM cell and a DT cell
    // beside it (DT has no action search: reports of a reeval show its own curve)
    let plan = dir.path().join("plan.toml");
    std::fs::write(
        &plan,
        format!(
            "iterations = 4\neval_every = 2\neval_episodes = 3\nseeds = [0]\n\
             [datasets]\nsingle = \"{d}\"\n\
             [[variants]]\nname = \"pso\"\nconfig = \"configs/experiments/smoke-net.toml\"\n\
             overrides = {{ train = {{ keep_checkpoints = true, checkpoint_every = 2 }} }}\n\
             [[variants]]\nname = \"cem\"\nconfig = \"configs/experiments/smoke-net.toml\"\n\
             overrides = {{ train = {{ maximizer = \"cem\", cql_alpha = 0.0 }} }}\n\
             [[variants]]\nname = \"dt\"\nalgorithm = \"dt\"\n\
             config = \"configs/experiments/smoke-net.toml\"\n\
             overrides = {{ dt = {{ d_model = 8, batch_size = 2, conv_widths = [4, 4, 4] }} }}\n"
        ),
    )
    .unwrap();
    let out = dir.path().join("exp");
    let o = out.to_str().unwrap();
    let p = plan.to_str().unwrap();
    ok_json(&[
        "experiment",
        "run",
        p,
        "--out",
        o,
        "--device",
        "cpu",
        "--json",
    ]);
    let reeval = |extra: &[&str]| {
        let mut a = vec!["experiment", "reeval", o, "--device", "cpu", "--json"];
        a.extend_from_slice(extra);
        a.iter().map(|s| s.to_string()).collect::<Vec<_>>()
    };
    let call = |a: &[String]| ok_json(&a.iter().map(String::as_str).collect::<Vec<_>>());
    // with no override the points are the training curve's own (same scenes, same acting)
    let r = call(&reeval(&["--tag", "same"]));
    assert_eq!(
        (r["cells"].as_u64(), r["evaluated"].as_u64()),
        (Some(1), Some(4)),
        "{r}"
    );
    assert_eq!(r["no_kept_checkpoints"][0], "cem/single/seed0", "{r}");
    let cell = out.join("pso/single/seed0");
    let key = |v: &serde_json::Value| {
        (
            v["iteration"].as_u64().unwrap(),
            v["objects"].as_str().unwrap().to_string(),
            v["successes"].as_u64().unwrap(),
            v["mean_length"].as_f64().unwrap(),
        )
    };
    let lines = |f: &str| -> Vec<serde_json::Value> {
        std::fs::read_to_string(cell.join(f))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let mut again: Vec<_> = lines("reeval-same.jsonl").iter().map(key).collect();
    let mut trained: Vec<_> = lines("eval_log.jsonl")
        .iter()
        .filter(|v| v["iteration"] != 0)
        .map(key)
        .collect();
    again.sort_by(|a, b| a.partial_cmp(b).unwrap());
    trained.sort_by(|a, b| a.partial_cmp(b).unwrap());
    assert_eq!(again, trained);
    // a rerun resumes: nothing evaluated twice
    let r = call(&reeval(&["--tag", "same"]));
    assert_eq!(
        (r["evaluated"].as_u64(), r["reused"].as_u64()),
        (Some(0), Some(4)),
        "{r}"
    );
    // a tag is one acting
    let other = reeval(&["--tag", "same", "--search-population", "16"]);
    fails_with(
        &other.iter().map(String::as_str).collect::<Vec<_>>(),
        &["other settings", "--tag"],
    );
    // another acting under its own tag, and its report
    let r = call(&reeval(&[
        "--tag",
        "big",
        "--search-population",
        "16",
        "--mirror-average",
        "--episodes",
        "5",
    ]));
    assert_eq!(r["evaluated"], 4, "{r}");
    let big = lines("reeval-big.jsonl");
    assert!(big.iter().all(|v| v["episodes"] == 5), "{big:?}");
    let rep = ok_json(&[
        "experiment",
        "report",
        o,
        "--reeval",
        "big",
        "--device",
        "cpu",
        "--json",
    ]);
    assert_eq!(rep["reeval"]["act"]["population"], 16, "{rep}");
    let row = rep["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["variant"] == "pso")
        .unwrap();
    let train: Vec<f64> = big
        .iter()
        .filter(|v| v["objects"] == "train")
        .map(|v| v["gsr"].as_f64().unwrap())
        .collect();
    let want = 100.0 * train.iter().sum::<f64>() / train.len() as f64;
    assert!(
        (row["augsrc_mean"].as_f64().unwrap() - want).abs() < 1e-9,
        "{row} vs {want}"
    );
    for f in [
        "report-big.md",
        "report-big.csv",
        "report-big.json",
        "curves-big_single.png",
    ] {
        assert!(out.join(f).exists(), "{f}");
    }
    let md = std::fs::read_to_string(out.join("report-big.md")).unwrap();
    assert!(md.contains("reeval --tag big"), "{md}");
    // the DT cell enters with its own evaluations at the re-evaluated iterations (2 and 4,
    // not the untrained network's 0); the CEM cell, with no kept checkpoints, does not
    let rows = rep["rows"].as_array().unwrap();
    let dt = rows.iter().find(|r| r["variant"] == "dt").unwrap();
    let dt_train: Vec<f64> = std::fs::read_to_string(out.join("dt/single/seed0/eval_log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["objects"] == "train" && v["iteration"] != 0)
        .map(|v| v["gsr"].as_f64().unwrap())
        .collect();
    assert_eq!(dt_train.len(), 2);
    let want = 100.0 * dt_train.iter().sum::<f64>() / 2.0;
    assert_eq!(dt["seeds_done"], 1, "{dt}");
    assert!(
        (dt["augsrc_mean"].as_f64().unwrap() - want).abs() < 1e-9,
        "{dt} vs {want}"
    );
    let cem = rows.iter().find(|r| r["variant"] == "cem").unwrap();
    assert_eq!(cem["seeds_done"], 0, "{cem}");
    // bad input: a tag that is not a name, an acting the cell's learner refuses, an unknown tag
    fails_with(
        &reeval(&["--tag", "a/b"])
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
        &["--tag", "a/b"],
    );
    fails_with(
        &reeval(&["--tag", "neg", "--search-dz-down", "1.5"])
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
        &["act.dz_down_fraction", "[0, 1]"],
    );
    assert!(
        !out.join("reeval-neg.json").exists(),
        "nothing written on bad input"
    );
    fails_with(
        &[
            "experiment",
            "report",
            o,
            "--reeval",
            "nope",
            "--device",
            "cpu",
        ],
        &["nope", "experiment reeval"],
    );
}

#[test]
fn dataset_make_all_collects_the_six_datasets_and_reuses_them() {
    let dir = tempfile::tempdir().unwrap();
    let o = dir.path().to_str().unwrap();
    let args = [
        "dataset",
        "make-all",
        "--out",
        o,
        "--device",
        "cpu",
        "--resolution",
        "16",
        "--trajectories",
        "6",
        "--envs",
        "6",
        "--json",
    ];
    let v = ok_json(&args);
    let names: Vec<&str> = v["datasets"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "single_random",
            "single_expert",
            "single_mixed",
            "multi_random",
            "multi_expert",
            "multi_mixed"
        ]
    );
    for n in &names {
        assert!(dir.path().join(n).join("manifest.json").exists(), "{n}");
    }
    let stamp = |n: &str| {
        std::fs::metadata(dir.path().join(n).join("shard-00000.safetensors"))
            .unwrap()
            .modified()
            .unwrap()
    };
    let before = stamp("multi_mixed");
    let again = ok_json(&args);
    assert_eq!(again["datasets"][5]["trajectories"], 6);
    assert_eq!(
        stamp("multi_mixed"),
        before,
        "a finished dataset is reused, not rewritten"
    );
}

#[test]
fn drqv2_online_export_collect_and_offline_smoke() {
    let dir = std::env::temp_dir().join(format!("grasplab-cli-drq-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("tiny.toml");
    std::fs::write(
        &cfg,
        "[sim]\nresolution = 24\nt_max = 4\nstart_height = 0.1\n[drqv2]\nbatch_size = 8\nhidden = 16\nwarmup_steps = 4\nlog_every = 4\n",
    )
    .unwrap();
    let (cfg, run) = (cfg.to_str().unwrap(), dir.join("run"));
    let run_s = run.to_str().unwrap();
    let v = ok_json(&[
        "--device",
        "cpu",
        "--config",
        cfg,
        "drqv2",
        "train",
        "--envs",
        "3",
        "--iterations",
        "12",
        "--eval-every",
        "12",
        "--eval-episodes",
        "4",
        "--out",
        run_s,
        "--json",
    ]);
    assert_eq!(v["iterations"], 12);
    assert_eq!(v["env_steps"], 36);
    assert_eq!(v["env_steps_per_iteration"], 3);
    assert!(run.join("online_curve.png").exists());
    assert_eq!(
        std::fs::read_to_string(run.join("train_log.csv"))
            .unwrap()
            .lines()
            .count(),
        4,
        "header + iterations 4, 8, 12"
    );
    // the replay buffer as a dataset
    let replay = dir.join("replay");
    let r = ok_json(&[
        "drqv2",
        "export-replay",
        "--run",
        run_s,
        "--out",
        replay.to_str().unwrap(),
        "--json",
    ]);
    assert!(r["trajectories"].as_u64().unwrap() > 0);
    let m = std::fs::read_to_string(replay.join("manifest.json")).unwrap();
    assert!(m.contains("\"policy\": \"drqv2-replay\""), "{m}");
    let s = ok_json(&[
        "--device",
        "cpu",
        "dataset",
        "stats",
        replay.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(s["trajectories"], r["trajectories"]);
    // the actor's greedy policy collects a dataset (the "expert" datasets)
    let expert = dir.join("expert");
    ok_json(&[
        "--device",
        "cpu",
        "--config",
        cfg,
        "collect",
        "--policy-checkpoint",
        run_s,
        "--trajectories",
        "6",
        "--envs",
        "6",
        "--out",
        expert.to_str().unwrap(),
        "--json",
    ]);
    let m = std::fs::read_to_string(expert.join("manifest.json")).unwrap();
    assert!(
        m.contains("\"policy\": \"drqv2\"") && m.contains("learned_checkpoint"),
        "{m}"
    );
    // each learned dataset's action log re-simulates it byte for byte, whatever the envs
    for (name, data) in [("replay", &replay), ("expert", &expert)] {
        let log = dir.join(format!("{name}.actions.safetensors"));
        let l = ok_json(&[
            "dataset",
            "log-actions",
            data.to_str().unwrap(),
            "--out",
            log.to_str().unwrap(),
            "--json",
        ]);
        let manifest = std::fs::read(data.join("manifest.json")).unwrap();
        let crc = format!("{:08x}", crc32fast::hash(&manifest));
        assert_eq!(l["manifest_crc32"], crc.as_str(), "{l}");
        // 16 bytes a step, 12 a trajectory, the manifest and the safetensors header
        let (t, k) = (
            l["transitions"].as_u64().unwrap(),
            l["trajectories"].as_u64().unwrap(),
        );
        let bytes = l["bytes"].as_u64().unwrap();
        assert!(
            bytes > 16 * t + 12 * k + manifest.len() as u64
                && bytes < 16 * t + 12 * k + manifest.len() as u64 + 1024,
            "{l}"
        );
        let again = dir.join(format!("{name}_rebuilt"));
        let b = ok_json(&[
            "dataset",
            "rebuild",
            log.to_str().unwrap(),
            "--out",
            again.to_str().unwrap(),
            "--envs",
            "5",
            "--json",
        ]);
        assert_eq!(b["manifest_crc32"], crc.as_str(), "{b}");
        assert_eq!(
            std::fs::read(again.join("manifest.json")).unwrap(),
            manifest
        );
        let files: Vec<_> = std::fs::read_dir(data)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .filter(|f| f.starts_with("shard-") || f.ends_with(".json"))
            .collect();
        assert!(files.len() >= 3, "{files:?}");
        for f in files {
            assert_eq!(
                std::fs::read(data.join(&f)).unwrap(),
                std::fs::read(again.join(&f)).unwrap(),
                "{name}: {f}"
            );
        }
        // a folder in the way is refused without --force, replaced with it (written with a
        // trailing slash too: the rebuild is made beside it, not inside)
        fails_with(
            &[
                "dataset",
                "rebuild",
                log.to_str().unwrap(),
                "--out",
                again.to_str().unwrap(),
            ],
            &["--force"],
        );
        let slash = format!("{}/", again.display());
        ok_json(&[
            "dataset",
            "rebuild",
            log.to_str().unwrap(),
            "--out",
            &slash,
            "--force",
            "--json",
        ]);
        assert_eq!(
            std::fs::read(again.join("manifest.json")).unwrap(),
            manifest
        );
        assert!(!dir.join(format!("{name}_rebuilt.rebuild")).exists());
        // one action off by one ulp re-simulates to other data: refused, nothing left
        let mut bad = grasplab::action_log::ActionLog::load(&log).unwrap();
        bad.action[0][0] = f32::from_bits(bad.action[0][0].to_bits() ^ 1);
        let bad_log = dir.join(format!("{name}.bad.safetensors"));
        bad.save(&bad_log).unwrap();
        let bad_out = dir.join(format!("{name}_bad"));
        fails_with(
            &[
                "dataset",
                "rebuild",
                bad_log.to_str().unwrap(),
                "--out",
                bad_out.to_str().unwrap(),
            ],
            &["differs from the logged one", "manifest CRC-32"],
        );
        assert!(!bad_out.exists() && !dir.join(format!("{name}_bad.rebuild")).exists());
    }
    // a replay-buffer dataset's keys come from its run: a run that is not there is named
    fails_with(
        &[
            "dataset",
            "log-actions",
            replay.to_str().unwrap(),
            "--run",
            dir.join("no_run").to_str().unwrap(),
            "--out",
            dir.join("x.safetensors").to_str().unwrap(),
        ],
        &["no_run"],
    );
    // what is not an action log is refused by name: a dataset shard, a cut-off log
    let shard = replay.join("shard-00000.safetensors");
    fails_with(
        &[
            "dataset",
            "rebuild",
            shard.to_str().unwrap(),
            "--out",
            dir.join("r1").to_str().unwrap(),
        ],
        &["shard-00000.safetensors", "not an action log"],
    );
    let log = std::fs::read(dir.join("replay.actions.safetensors")).unwrap();
    let cut = dir.join("cut.safetensors");
    std::fs::write(&cut, &log[..log.len() / 2]).unwrap();
    fails_with(
        &[
            "dataset",
            "rebuild",
            cut.to_str().unwrap(),
            "--out",
            dir.join("r2").to_str().unwrap(),
        ],
        &["cut.safetensors", "not a safetensors action log"],
    );
    assert!(!dir.join("r1").exists() && !dir.join("r2").exists());
    // make-all adds the replay and the actor's datasets to the six
    let all = dir.join("all");
    let m = ok_json(&[
        "--device",
        "cpu",
        "--config",
        cfg,
        "dataset",
        "make-all",
        "--out",
        all.to_str().unwrap(),
        "--trajectories",
        "4",
        "--envs",
        "4",
        "--drqv2-single",
        run_s,
        "--json",
    ]);
    let names: Vec<&str> = m["datasets"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["name"].as_str().unwrap())
        .collect();
    assert_eq!(names.len(), 8, "{names:?}");
    assert!(
        names.contains(&"single_replay") && names.contains(&"single_drqv2"),
        "{names:?}"
    );
    // the replay dataset is the first --trajectories the buffer received, as the paper's
    let rep = &m["datasets"].as_array().unwrap()
        [names.iter().position(|n| *n == "single_replay").unwrap()];
    assert_eq!(rep["trajectories"], 4, "{rep}");
    // more than the buffer ever held is refused, and nothing is written
    let held = r["trajectories"].as_u64().unwrap();
    let too_many = (held + 1).to_string();
    let none = dir.join("none");
    fails_with(
        &[
            "drqv2",
            "export-replay",
            "--run",
            run_s,
            "--first",
            &too_many,
            "--out",
            none.to_str().unwrap(),
        ],
        &["holds only"],
    );
    assert!(!none.exists());
    // offline on the replay dataset, 2 SGD steps per iteration
    let off = dir.join("offline");
    let o = ok_json(&[
        "--device",
        "cpu",
        "--config",
        cfg,
        "drqv2",
        "train",
        "--dataset",
        replay.to_str().unwrap(),
        "--iterations",
        "4",
        "--sgd-per-iteration",
        "2",
        "--eval-every",
        "2",
        "--eval-episodes",
        "4",
        "--out",
        off.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(o["iterations"], 4);
    assert_eq!(o["train"]["points"], 3, "evaluations at 0, 2 and 4");
    // bad values name the key and its range; an occupied run needs --resume or --force
    fails_with(
        &[
            "--device", "cpu", "drqv2", "train", "--envs", "0", "--out", run_s,
        ],
        &["drqv2.envs", "1..=65536"],
    );
    fails_with(
        &[
            "--device",
            "cpu",
            "--config",
            cfg,
            "drqv2",
            "train",
            "--iterations",
            "12",
            "--out",
            run_s,
        ],
        &["--resume"],
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn dt_train_smoke_and_bad_input() {
    let dir = std::env::temp_dir().join(format!("grasplab-cli-dt-{}", std::process::id()));
    let data = dir.join("d");
    collect_tiny(data.to_str().unwrap(), 12);
    let cfg = dir.join("dt.toml");
    std::fs::write(
        &cfg,
        "[dt]\nd_model = 16\nbatch_size = 4\nconv_widths = [4, 4, 4]\n",
    )
    .unwrap();
    let run = dir.join("run");
    let v = ok_json(&[
        "--device",
        "cpu",
        "--config",
        cfg.to_str().unwrap(),
        "dt",
        "train",
        "--dataset",
        data.to_str().unwrap(),
        "--iterations",
        "4",
        "--eval-every",
        "2",
        "--eval-episodes",
        "3",
        "--out",
        run.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(v["iterations"], 4);
    assert_eq!(v["target_return"], 1.0);
    assert_eq!(v["train"]["points"], 3);
    assert!(run.join("success_curve.png").exists() && run.join("summary.json").exists());
    // the checkpoint names its learner, and a command that acts with QT-Opt's search says so
    let state = std::fs::read_to_string(run.join("checkpoints/latest/state.json")).unwrap();
    assert!(state.contains("\"algorithm\": \"dt\""), "{state}");
    assert_eq!(
        grasplab::learner::Algorithm::of_checkpoint(&run).unwrap(),
        grasplab::learner::Algorithm::Dt
    );
    // a checkpoint written before the key: known by its networks
    let sp = run.join("checkpoints/latest/state.json");
    let mut v: serde_json::Value = serde_json::from_str(&state).unwrap();
    v.as_object_mut().unwrap().remove("algorithm");
    std::fs::write(&sp, v.to_string()).unwrap();
    assert_eq!(
        grasplab::learner::Algorithm::of_checkpoint(&run).unwrap(),
        grasplab::learner::Algorithm::Dt
    );
    std::fs::write(&sp, &state).unwrap();
    fails_with(
        &[
            "eval",
            "--device",
            "cpu",
            "--checkpoint",
            run.to_str().unwrap(),
            "--episodes",
            "2",
        ],
        &["the checkpoint's algorithm is dt there but qtopt here"],
    );
    fails_with(
        &[
            "--device",
            "cpu",
            "dt",
            "train",
            "--dataset",
            data.to_str().unwrap(),
            "--target-return",
            "2",
            "--out",
            dir.join("x").to_str().unwrap(),
        ],
        &["dt.target_return", "[0, 1]"],
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn experiment_schedules_the_baselines_as_variants() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    ok_json(&[
        "collect",
        "--device",
        "cpu",
        "--policy",
        "mixed",
        "--resolution",
        "24",
        "--trajectories",
        "12",
        "--envs",
        "12",
        "--out",
        ds.to_str().unwrap(),
        "--json",
    ]);
    let plan = dir.path().join("plan.toml");
    std::fs::write(
        &plan,
        format!(
            r#"iterations = 2
eval_every = 2
eval_episodes = 2
seeds = [0]
[datasets]
single = "{}"
[[variants]]
name = "drqv2"
algorithm = "drqv2"
config = "configs/experiments/smoke-net.toml"
overrides = {{ drqv2 = {{ batch_size = 4, hidden = 8, feature_dim = 8, conv_channels = 4, sgd_per_iteration = 2 }} }}
[[variants]]
name = "dt"
algorithm = "dt"
config = "configs/experiments/smoke-net.toml"
overrides = {{ dt = {{ d_model = 8, batch_size = 2, conv_widths = [4, 4, 4] }} }}
"#,
            ds.display()
        ),
    )
    .unwrap();
    let out = dir.path().join("exp");
    let args = [
        "experiment",
        "run",
        plan.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--device",
        "cpu",
        "--json",
    ];
    let r = ok_json(&args);
    assert_eq!(r["completed"], 2, "{r}");
    let s = std::fs::read_to_string(out.join("drqv2/single/seed0/summary.json")).unwrap();
    assert!(s.contains("drqv2 train --dataset"), "{s}");
    let s = std::fs::read_to_string(out.join("dt/single/seed0/summary.json")).unwrap();
    assert!(s.contains("dt train"), "{s}");
    // finished cells are skipped on a rerun, and the report reads both
    assert_eq!(ok_json(&args)["skipped"], 2);
    let rep = ok_json(&[
        "experiment",
        "report",
        out.to_str().unwrap(),
        "--device",
        "cpu",
        "--json",
    ]);
    assert_eq!(rep["rows"].as_array().map(|a| a.len()), Some(2), "{rep}");
    // bench train measures the baselines' updates too: the fast conv against burn's on the
    // same minibatches, equal losses to rounding
    let cfg = dir.path().join("small.toml");
    std::fs::write(
        &cfg,
        "[drqv2]\nhidden = 8\nfeature_dim = 8\nconv_channels = 4\n[dt]\nd_model = 8\nconv_widths = [4, 4, 4]\n",
    )
    .unwrap();
    for alg in ["drqv2", "dt"] {
        let t = ok_json(&[
            "bench",
            "train",
            "--algorithm",
            alg,
            "--device",
            "cpu",
            "--config",
            cfg.to_str().unwrap(),
            "--dataset",
            ds.to_str().unwrap(),
            "--batch",
            "3",
            "--steps",
            "2",
            "--baseline",
            "--json",
        ]);
        assert_eq!(
            (&t["algorithm"], &t["batch"]),
            (&serde_json::json!(alg), &serde_json::json!(3)),
            "{t}"
        );
        assert_eq!(
            (&t["main"]["conv"], &t["baseline"]["conv"]),
            (&serde_json::json!("fast"), &serde_json::json!("burn")),
            "{t}"
        );
        let (l1, l0) = (
            t["main"]["last_loss"].as_f64().unwrap(),
            t["baseline"]["last_loss"].as_f64().unwrap(),
        );
        assert!(
            l1.is_finite() && (l1 - l0).abs() <= 1e-4 * l0.abs().max(1e-2),
            "{alg}: fast {l1} vs burn {l0}"
        );
        assert!(t["speedup_vs_baseline"].as_f64().unwrap() > 0.0);
    }
    // an unknown algorithm is named before anything runs
    let bad = std::fs::read_to_string(&plan)
        .unwrap()
        .replace("algorithm = \"dt\"", "algorithm = \"ppo\"");
    std::fs::write(&plan, bad).unwrap();
    fails_with(&args, &["ppo", "qtopt"]);
}

/// Every shipped config and plan parses and validates, so a typo or an out-of-range value in
/// a file under configs/ fails CI, not a user's run. Plans' datasets are not checked (they
/// are produced by commands), their variants' configs are, with the plan's length and seed.
#[test]
fn every_shipped_config_and_plan_loads_and_validates() {
    use grasplab::experiment::Plan;
    use grasplab::settings::Config;
    let mut files: Vec<std::path::PathBuf> = Vec::new();
    for dir in ["configs", "configs/experiments"] {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                files.push(p);
            }
        }
    }
    files.sort();
    let (mut plans, mut configs) = (0, 0);
    for p in &files {
        let text = std::fs::read_to_string(p).unwrap();
        if text.contains("[[variants]]") {
            let plan = Plan::load(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert!(!plan.variants.is_empty() && !plan.seeds.is_empty());
            for v in &plan.variants {
                plan.variant_config(v, plan.seeds[0])
                    .unwrap_or_else(|e| panic!("{} variant {}: {e}", p.display(), v.name));
            }
            plans += 1;
        } else {
            Config::load(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            configs += 1;
        }
    }
    assert!(
        plans >= 6 && configs >= 9,
        "{plans} plans, {configs} configs"
    );
}

/// The plans that stand beside Table 2 compare with its cells, so they must be its cells'
/// settings: paper-fig8-qtopt.toml's variant is Table 2's qtopt_pso_cql but for the length
/// (the seeds and evaluation too), and every dataset of the companion plans is Table 2's
/// dataset at Table 2's path.
#[test]
fn the_companion_plans_use_table_2s_settings_and_data() {
    use grasplab::experiment::Plan;
    let load = |name: &str| Plan::load(&Path::new("configs/experiments").join(name)).unwrap();
    let (t2, f8q) = (load("paper-table2.toml"), load("paper-fig8-qtopt.toml"));
    assert_eq!(
        (f8q.seeds.clone(), f8q.eval_every, f8q.eval_episodes),
        (t2.seeds.clone(), t2.eval_every, t2.eval_episodes)
    );
    let variant = |p: &Plan| {
        let v = p
            .variants
            .iter()
            .find(|v| v.name == "qtopt_pso_cql")
            .unwrap();
        let (mut f, _) = p.variant_config(v, 100).unwrap();
        f.train.iterations = 0;
        f
    };
    assert_eq!(variant(&f8q), variant(&t2));
    for p in [
        f8q,
        load("paper-fig8-drqv2.toml"),
        load("paper-fig9-dt.toml"),
    ] {
        for (name, dir) in &p.datasets {
            assert_eq!(t2.datasets.get(name), Some(dir), "{name}");
        }
    }
}

/// Every file under `dir` with its bytes: a bad command must leave this unchanged.
fn tree(dir: &Path) -> std::collections::BTreeMap<std::path::PathBuf, Vec<u8>> {
    let mut m = std::collections::BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p.clone());
                m.insert(p, Vec::new());
            } else {
                m.insert(p.clone(), std::fs::read(&p).unwrap_or_default());
            }
        }
    }
    m
}

/// `algo train` of 2 iterations on `data` into `run`, with config `cfg`.
fn train_args<'a>(
    cfg: &'a str,
    algo: &'a str,
    data: &'a str,
    run: &'a str,
    resume: bool,
) -> Vec<&'a str> {
    let mut a = vec![
        "--device",
        "cpu",
        "--config",
        cfg,
        algo,
        "train",
        "--dataset",
        data,
        "--iterations",
        "2",
        "--eval-every",
        "2",
        "--eval-episodes",
        "2",
        "--out",
        run,
    ];
    if resume {
        a.push("--resume");
    }
    a
}

/// `args` fails with exit 2, its message holds every needle, and nothing under `dir` is
/// created or changed.
fn fails_cleanly(dir: &Path, args: &[&str], needles: &[&str]) {
    let before = tree(dir);
    fails_with(args, needles);
    let after = tree(dir);
    let changed: Vec<_> = after
        .iter()
        .filter(|(p, b)| before.get(*p) != Some(*b))
        .map(|(p, _)| p.display().to_string())
        .chain(
            before
                .keys()
                .filter(|p| !after.contains_key(*p))
                .map(|p| format!("removed {}", p.display())),
        )
        .collect();
    assert!(changed.is_empty(), "{args:?} changed {changed:?}");
}

/// A shard's tensor `name` rewritten by `edit` (raw little-endian bytes), the manifest's
/// size and CRC kept consistent, so only the value check can catch it.
fn edit_shard(ds: &Path, name: &str, edit: impl Fn(&mut [u8])) {
    let shard = ds.join("shard-00000.safetensors");
    let bytes = std::fs::read(&shard).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor(name).unwrap();
    let start = t.data().as_ptr() as usize - bytes.as_ptr() as usize;
    let len = t.data().len();
    let mut out = bytes.clone();
    edit(&mut out[start..start + len]);
    std::fs::write(&shard, &out).unwrap();
    let mpath = ds.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&mpath).unwrap()).unwrap();
    m["shards"][0]["crc32"] = format!("{:08x}", crc32fast::hash(&out)).into();
    std::fs::write(&mpath, serde_json::to_string_pretty(&m).unwrap()).unwrap();
}

#[test]
fn bad_plans_configs_and_datasets_fail_cleanly_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let collect = |name: &str, res: &str, frame: &str| {
        let out = root.join(name);
        let cfg = root.join(format!("{name}.toml"));
        std::fs::write(&cfg, format!("[sim]\naction_frame = \"{frame}\"\n")).unwrap();
        ok_json(&[
            "--config",
            cfg.to_str().unwrap(),
            "collect",
            "--device",
            "cpu",
            "--policy",
            "mixed",
            "--resolution",
            res,
            "--trajectories",
            "8",
            "--envs",
            "8",
            "--out",
            out.to_str().unwrap(),
            "--json",
        ]);
        out
    };
    let a = collect("a", "24", "gripper");
    let b = collect("b", "32", "gripper");
    let c = collect("c", "24", "world");
    let (sa, sb, sc) = (
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        c.to_str().unwrap(),
    );

    // ---- experiment plans
    let plan = |name: &str, text: &str| {
        let p = root.join(name);
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_string()
    };
    let good_variant =
        "[[variants]]\nname = \"v\"\nconfig = \"configs/experiments/smoke-net.toml\"\n";
    let head = format!("iterations = 2\nseeds = [0]\n[datasets]\nsingle = \"{sa}\"\n");
    let exp = root.join("exp");
    let e = exp.to_str().unwrap();
    let run = |p: &str, extra: &[&str], needles: &[&str]| {
        let mut args = vec!["experiment", "run", p, "--out", e, "--device", "cpu"];
        args.extend_from_slice(extra);
        fails_cleanly(root, &args, needles);
        assert!(!exp.exists());
    };
    let p = plan(
        "unknown.toml",
        &format!("itterations = 2\n{head}{good_variant}"),
    );
    run(&p, &[], &["itterations"]);
    let p = plan(
        "missing.toml",
        &format!("{head}[[variants]]\nname = \"v\"\nconfig = \"/nonexistent/net.toml\"\n"),
    );
    run(&p, &[], &["/nonexistent/net.toml"]);
    let p = plan("twice.toml", &format!("{head}{good_variant}{good_variant}"));
    run(&p, &[], &["variants.name", "unique"]);
    let p = plan(
        "noseeds.toml",
        &format!("iterations = 2\nseeds = []\n[datasets]\nsingle = \"{sa}\"\n{good_variant}"),
    );
    run(&p, &[], &["seed"]);
    let p = plan("good.toml", &format!("{head}{good_variant}"));
    run(&p, &["--shard", "3/2"], &["shard", "3/2", "0 <= k < n"]);
    let file = root.join("a/manifest.json");
    let p = plan(
        "filedata.toml",
        &format!(
            "iterations = 2\nseeds = [0]\n[datasets]\nsingle = \"{}\"\n{good_variant}",
            file.display()
        ),
    );
    run(&p, &[], &["manifest.json", "no such dataset directory"]);

    // ---- dt train and drqv2 train: values out of range, and a resume on other data
    let bad_cfg = root.join("bad.toml");
    let cf = bad_cfg.to_str().unwrap();
    let out = root.join("run");
    let o = out.to_str().unwrap();
    for (algo, table, needles) in [
        ("dt", "[dt]\nd_model = 4\n", ["dt.d_model", "8..=1024"]),
        ("drqv2", "[drqv2]\ngamma = 1.5\n", ["drqv2.gamma", "[0, 1)"]),
    ] {
        std::fs::write(&bad_cfg, table).unwrap();
        fails_cleanly(
            root,
            &[
                "--device",
                "cpu",
                "--config",
                cf,
                algo,
                "train",
                "--dataset",
                sa,
                "--out",
                o,
            ],
            &needles,
        );
    }
    let tiny = root.join("tiny.toml");
    std::fs::write(
        &tiny,
        "[dt]\nd_model = 16\nbatch_size = 4\nconv_widths = [4, 4, 4]\n\
         [drqv2]\nbatch_size = 8\nhidden = 16\nconv_channels = 4\n",
    )
    .unwrap();
    let t = tiny.to_str().unwrap();
    for algo in ["dt", "drqv2"] {
        let run_dir = root.join(format!("{algo}-run"));
        let r = run_dir.to_str().unwrap();
        let mut first = train_args(t, algo, sa, r, false);
        first.push("--json");
        ok_json(&first);
        for other in [sb, sc] {
            fails_cleanly(root, &train_args(t, algo, other, r, true), &[r, "here"]);
        }
    }

    // ---- datasets: NaN actions, rewards that are not 0 or 1, another format version
    let bench = |d: &str, needles: &[&str]| {
        fails_cleanly(
            root,
            &[
                "--device",
                "cpu",
                "dt",
                "train",
                "--dataset",
                d,
                "--config",
                t,
                "--out",
                o,
            ],
            needles,
        );
    };
    let copy = |name: &str| {
        let d = root.join(name);
        std::fs::create_dir_all(&d).unwrap();
        for f in std::fs::read_dir(&a).unwrap().flatten() {
            std::fs::copy(f.path(), d.join(f.file_name())).unwrap();
        }
        d
    };
    let nan = copy("nan");
    edit_shard(&nan, "action", |b| {
        b[4..8].copy_from_slice(&f32::NAN.to_le_bytes())
    });
    bench(
        nan.to_str().unwrap(),
        &["action", "non-finite", "transition 0"],
    );
    let rew = copy("rew");
    edit_shard(&rew, "reward", |b| {
        b[0..4].copy_from_slice(&0.5f32.to_le_bytes())
    });
    bench(rew.to_str().unwrap(), &["reward", "0.5", "0 or 1"]);
    let ver = copy("ver");
    let mpath = ver.join("manifest.json");
    let text = std::fs::read_to_string(&mpath).unwrap().replacen(
        "\"format_version\": 2",
        "\"format_version\": 7",
        1,
    );
    assert!(text.contains("\"format_version\": 7"), "{text}");
    std::fs::write(&mpath, text).unwrap();
    bench(ver.to_str().unwrap(), &["v7", "dataset"]);
    // `dataset stats` on a bad manifest names the dataset, not a config file
    std::fs::write(&mpath, "{ not json").unwrap();
    let out = grasplab(&["dataset", "stats", ver.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        err.contains("dataset") && !err.contains("config file"),
        "{err}"
    );
}

#[test]
fn data_of_another_simulator_semantics_version_is_refused() {
    let (dir, ds) = tiny_dataset(6);
    // the same data, marked as made by the earlier semantics (a spec without the field)
    let old = dir.path().join("old");
    std::fs::create_dir_all(&old).unwrap();
    for f in std::fs::read_dir(&ds).unwrap().flatten() {
        std::fs::copy(f.path(), old.join(f.file_name())).unwrap();
    }
    for name in ["manifest.json", "spec.json"] {
        let p = old.join(name);
        if !p.exists() {
            continue;
        }
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        let spec = if name == "manifest.json" {
            &mut v["spec"]
        } else {
            &mut v
        };
        spec.as_object_mut().unwrap().remove("sim_semantics");
        std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    }
    let root = dir.path();
    let out = root.join("run");
    fails_cleanly(
        root,
        &[
            "train",
            "--device",
            "cpu",
            "--dataset",
            old.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        &["simulator semantics", "v1", "v2"],
    );
    let merged = root.join("merged");
    fails_cleanly(
        root,
        &[
            "dataset",
            "merge",
            merged.to_str().unwrap(),
            ds.to_str().unwrap(),
            old.to_str().unwrap(),
        ],
        &["semantics v1", "v2", "cannot be merged"],
    );
}

#[test]
fn set_overrides_any_config_key_and_is_validated_like_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r");
    let o = out.to_str().unwrap();
    let cfg = dir.path().join("c.toml");
    std::fs::write(&cfg, "[sim]\nt_max = 9\n").unwrap();
    let c = cfg.to_str().unwrap();
    ok_json(&[
        "--config",
        c,
        "--set",
        "sim.close_on_palm=false",
        "--set",
        "sim.scene=multi",
        "--set",
        "train.batch_size = 32",
        "render",
        "--device",
        "cpu",
        "--envs",
        "2",
        "--steps",
        "1",
        "--resolution",
        "16",
        "--out",
        o,
        "--json",
    ]);
    let saved = std::fs::read_to_string(out.join("config.toml")).unwrap();
    for want in [
        "t_max = 9",
        "close_on_palm = false",
        "scene = \"multi\"",
        "batch_size = 32",
    ] {
        assert!(saved.contains(want), "{want}: {saved}");
    }
    let o2 = dir.path().join("r2");
    let o2s = o2.to_str().unwrap();
    let bad = |set: &str, needles: &[&str]| {
        fails_with(
            &["--set", set, "render", "--device", "cpu", "--out", o2s],
            needles,
        );
        assert_absent(&o2);
    };
    bad("sim.t_maxx=3", &["sim.t_maxx=3", "t_maxx"]);
    bad("sim.t_max=0", &["sim.t_max", "1..=64"]);
    bad("sim.resolution=\"big\"", &["sim.resolution", "big"]);
    bad("nosuchtable.key=1", &["nosuchtable"]);
    bad("t_max", &["--set t_max", "table.key=value"]);
    bad("sim=3", &["--set sim=3", "a table and a key"]);
}

#[test]
fn the_docs_generated_blocks_match_the_committed_records() {
    // the drift test: every generated block of README.md and docs/ is what results/ gives
    let v = ok_json(&["docs", "generate", "--check", "--json"]);
    let blocks = v["blocks"].as_array().unwrap();
    assert!(blocks.iter().any(|b| b["block"] == "policy-table"), "{v}");
    // a number typed into a block fails the check, naming it; generate restores it
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    std::fs::create_dir_all(root.join("docs")).unwrap();
    std::fs::create_dir_all(root.join("results")).unwrap();
    let copy_dir = |from: &Path, to: &Path| {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap().flatten() {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    };
    copy_dir(
        Path::new("results/policy-table"),
        &root.join("results/policy-table"),
    );
    let good = std::fs::read_to_string("docs/sim-model.md").unwrap();
    let typed = good.replacen("| 98.0% |", "| 99.0% |", 1);
    assert_ne!(typed, good);
    std::fs::write(root.join("docs/sim-model.md"), &typed).unwrap();
    let r = root.to_str().unwrap();
    fails_with(
        &["docs", "generate", "--check", "--root", r],
        &["docs/sim-model.md: policy-table", "docs generate"],
    );
    assert_eq!(
        std::fs::read_to_string(root.join("docs/sim-model.md")).unwrap(),
        typed
    );
    ok_json(&["docs", "generate", "--root", r, "--json"]);
    assert_eq!(
        std::fs::read_to_string(root.join("docs/sim-model.md")).unwrap(),
        good
    );
}

/// The CPU a cell record names, with its kind (`Machine::cpu_label`), which a new record
/// always has.
fn r_cpu(record: &Path) -> String {
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(record).unwrap()).unwrap();
    let m = &r["machine"];
    format!(
        "{} ({})",
        m["cpu"].as_str().unwrap(),
        m["cpu_kind"].as_str().unwrap()
    )
}

#[test]
fn experiment_records_are_small_reportable_and_tied_to_their_dataset() {
    let (dir, ds) = tiny_dataset(30);
    let plan = smoke_plan(dir.path(), &ds);
    let root = dir.path().join("repo");
    let out = dir.path().join("exp");
    let recs = root.join("results/smoke");
    let (p, o, rs) = (
        plan.to_str().unwrap(),
        out.to_str().unwrap(),
        recs.to_str().unwrap(),
    );
    let args = [
        "experiment",
        "run",
        p,
        "--out",
        o,
        "--records",
        rs,
        "--device",
        "cpu",
    ];
    let run = ok_json(&[&args[..], &["--json"]].concat());
    assert_eq!(run["completed"], 4);
    let manifest_crc = format!(
        "{:08x}",
        crc32fast::hash(&std::fs::read(ds.join("manifest.json")).unwrap())
    );
    for cell in ["cem/single/seed0", "pso_cql/single/seed1"] {
        let c = recs.join(cell);
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(c.join("record.json")).unwrap()).unwrap();
        assert_eq!(r["cell"], cell);
        assert_eq!(r["dataset_manifest_crc32"], manifest_crc.as_str());
        assert_eq!(r["dataset_sim_semantics"], 2);
        assert!(r["commit"].as_str().is_some_and(|c| !c.is_empty()), "{r}");
        assert!(r["machine"]["threads"].as_u64().unwrap() >= 1);
        assert!(r["machine"]["worker_threads"].as_u64().unwrap() >= 1, "{r}");
        assert_eq!(r["train_log_rows"], 4);
        // every evaluation point, and a small folder
        assert_eq!(
            std::fs::read_to_string(c.join("eval_log.jsonl")).unwrap(),
            std::fs::read_to_string(out.join(cell).join("eval_log.jsonl")).unwrap()
        );
        let bytes: u64 = std::fs::read_dir(&c)
            .unwrap()
            .flatten()
            .map(|e| e.metadata().unwrap().len())
            .sum();
        assert!(bytes < 20_000, "{bytes} bytes");
    }
    // the records report as the experiment folder does
    let strip = |v: serde_json::Value, dir: &Path| {
        serde_json::from_str::<serde_json::Value>(
            &v.to_string().replace(dir.to_str().unwrap(), "DIR"),
        )
        .unwrap()
    };
    let mut a = strip(ok_json(&["experiment", "report", o, "--json"]), &out);
    let mut b = strip(ok_json(&["experiment", "report", rs, "--json"]), &recs);
    // but for the machines, which only the records name: all four cells ran here
    let cpu = r_cpu(&recs.join("cem/single/seed0/record.json"));
    assert_eq!(a["machines"], serde_json::json!([]));
    assert_eq!(b["machines"], serde_json::json!([{"cpu": cpu, "cells": 4}]));
    a["machines"] = serde_json::Value::Null;
    b["machines"] = serde_json::Value::Null;
    assert_eq!(a, b);
    // a docs block over the records folder
    std::fs::create_dir_all(root.join("docs")).unwrap();
    std::fs::write(
        root.join("docs/results.md"),
        "# Results\n<!-- generated:experiment:smoke -->\n<!-- /generated:experiment:smoke -->\n",
    )
    .unwrap();
    let r = root.to_str().unwrap();
    ok_json(&["docs", "generate", "--root", r, "--json"]);
    let doc = std::fs::read_to_string(root.join("docs/results.md")).unwrap();
    assert!(
        doc.contains("| cem | single | 2/0/2 |") && doc.contains("curves_single.png"),
        "{doc}"
    );
    assert!(
        doc.contains(&format!("Where the cells ran (their records): 4 on {cpu}.")),
        "{doc}"
    );
    ok_json(&["docs", "generate", "--check", "--root", r, "--json"]);
    // the paper's figures beside the records': a claim block counts where the ordering holds,
    // in the paper (1 of 1 here) and in the records (pso_cql's AUGSRC above cem's or not)
    std::fs::create_dir_all(root.join("assets")).unwrap();
    std::fs::write(
        root.join("assets/paper.toml"),
        "[variants]\ncem = \"cem\"\npso = \"pso_cql\"\nregular = \"pso_cql\"\n\
         [latency]\ncem_ms_per_action = 3.0\npso_ms_per_action = 4.0\n[baselines]\n\
         [leads.cem]\nsingle = \"qtopt\"\n\
         [[table2]]\ndataset = \"single\"\nvariant = \"cem\"\naugsrc = 1.0\ncv = 50.0\n\
         [[table2]]\ndataset = \"single\"\nvariant = \"pso_cql\"\naugsrc = 2.0\ncv = 40.0\n",
    )
    .unwrap();
    // docs/results.md as the one generated block `name`, regenerated
    let generated = |name: &str| {
        std::fs::write(
            root.join("docs/results.md"),
            format!("<!-- generated:{name} -->\n<!-- /generated:{name} -->\n"),
        )
        .unwrap();
        ok_json(&["docs", "generate", "--root", r, "--json"]);
        std::fs::read_to_string(root.join("docs/results.md")).unwrap()
    };
    let doc = generated("paper:claim:pso-vs-cem:smoke");
    let aug = |v: &str| {
        b["rows"]
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x["variant"] == v)
            .unwrap()["augsrc_mean"]
            .as_f64()
            .unwrap()
    };
    let holds = aug("pso_cql") > aug("cem");
    assert!(
        doc.contains("| 2.00 | 1.00 |")
            && doc.contains(&format!("| yes | {} |", if holds { "yes" } else { "no" }))
            && doc.contains(&format!(
                "in the paper on 1 of 1 datasets; here on {} of 1 datasets with all seeds",
                holds as u8
            )),
        "{doc}"
    );
    // the README's headline: cells done, the regulariser's AUGSRC beside the paper's on the
    // datasets with every seed, and each claim's count there
    let doc = generated("paper:headline:smoke");
    assert!(
        doc.contains("**4 of 4 cells done**")
            && doc.contains(&format!(
                "On the 1 dataset(s) with every seed (single), pso_cql's train-object AUGSRC \
                 averages **{:.1}** (the paper: 2.0 on the same datasets).",
                aug("pso_cql")
            ))
            && doc.contains(&format!(
                "PSO's AUGSRC above CEM's: here on {} of 1 such datasets (the paper: 1 of 1).",
                holds as u8
            )),
        "{doc}"
    );
    std::fs::write(
        root.join("docs/results.md"),
        "<!-- generated:paper:claim:speed:smoke -->\n<!-- /generated:paper:claim:speed:smoke -->\n",
    )
    .unwrap();
    fails_with(
        &["docs", "generate", "--root", r],
        &["speed", "pso-vs-cem, regular, stability"],
    );
    // a baselines block says whether the two folders' cells trained on the same data: the
    // same records against themselves, then against a copy whose cells name another manifest
    let copy = root.join("results/smoke-other");
    let cp = Command::new("cp")
        .args(["-r", recs.to_str().unwrap(), copy.to_str().unwrap()])
        .status()
        .unwrap();
    assert!(cp.success());
    for s in ["seed0", "seed1"] {
        let p = copy.join("pso_cql/single").join(s).join("record.json");
        let t = std::fs::read_to_string(&p).unwrap();
        let v: serde_json::Value = serde_json::from_str(&t).unwrap();
        let crc = v["dataset_manifest_crc32"].as_str().unwrap().to_string();
        std::fs::write(&p, t.replace(&crc, "0badc0de")).unwrap();
    }
    std::fs::write(
        root.join("docs/results.md"),
        "<!-- generated:paper:baselines:smoke:smoke:pso_cql -->\n<!-- /generated:paper:baselines:smoke:smoke:pso_cql -->\n\
         <!-- generated:paper:baselines:smoke:smoke-other:pso_cql -->\n<!-- /generated:paper:baselines:smoke:smoke-other:pso_cql -->\n",
    )
    .unwrap();
    ok_json(&["docs", "generate", "--root", r, "--json"]);
    let doc = std::fs::read_to_string(root.join("docs/results.md")).unwrap();
    let (same, other) = doc.split_at(doc.find("smoke-other").unwrap());
    assert!(
        same.contains("| yes, `")
            && same.contains(
                "on 0 of the 1 datasets where both have finished seeds on the same data."
            )
            && other.contains("| **no**: `")
            && other.contains("`0badc0de`")
            && other.contains("on 0 of the 0 datasets")
            && other.contains("1 more not compared"),
        "{doc}"
    );
    // the paper's stated leader (cem's file names pso_cql ahead on single), tested per
    // dataset and over the same-data datasets; the other variant's lead is not stated
    assert!(
        same.contains(&format!(
            "| pso_cql | {} (p = ",
            if holds { "pso_cql" } else { "cem" }
        )),
        "{same}"
    );
    assert!(
        same.contains(&format!(
            "The paper names the leader on 1 dataset (single); on the 1 of them where both have every seed on the same data, it leads here on {}. Over the 1 datasets compared on the same data, P(pso_cql > cem) in AUGSRC = ",
            holds as u8
        )) && same.contains("| not stated | pso_cql (p = ")
            && !other.contains("compared on the same data, P("),
        "{same}"
    );
    // the paper's picture, both learners' curves, only where both trained on the same data
    // (one per baseline variant: cem's and pso_cql's against pso_cql)
    let versus =
        |b: &str, q: &str| root.join(format!("results/smoke/{b}_versus_{q}_pso_cql_single.png"));
    assert!(versus("cem", "smoke").exists() && versus("pso_cql", "smoke").exists());
    assert!(!versus("cem", "smoke-other").exists());
    assert!(
        same.contains("](../results/smoke/cem_versus_smoke_pso_cql_single.png)")
            && !other.contains("versus_"),
        "{doc}"
    );
    // the findings at a glance: Table 2's claims as their blocks count them; each baseline
    // variant against the first QT-Opt folder that trained on its data (smoke-other's cells
    // name another manifest, so smoke's are compared); the latency without a bench record
    let doc = generated("findings:smoke:smoke=smoke-other+smoke:no-bench");
    let h = holds as u8;
    assert!(
        doc.contains(&format!(
            "| PSO's AUGSRC above CEM's (Table 2, `smoke`) | on 1 of 1 datasets | on {h} of 1 datasets with every seed | P(pso_cql > cem) in AUGSRC = "
        )) && doc.contains(&format!(
            "| pso_cql ahead of cem (`smoke`, `smoke-other`, `smoke`) | on 1 of the 1 datasets its text settles | on {h} of 1 datasets compared on the same data; the paper's leader on {h} of the 1 it names with every seed | P(pso_cql > cem) in AUGSRC = "
        )) && doc.contains("| pso_cql ahead of pso_cql (`smoke`, `smoke-other`, `smoke`) | on 0 of the 0 datasets its text settles | on 0 of 1 datasets")
            && doc.contains("| no `bench act` record yet |"),
        "{doc}"
    );
    std::fs::write(
        root.join("docs/results.md"),
        "<!-- generated:findings:smoke:smoke:x -->\n<!-- /generated:findings:smoke:smoke:x -->\n",
    )
    .unwrap();
    fails_with(
        &["docs", "generate", "--root", r],
        &[
            "findings:smoke:smoke:x",
            "`smoke` is not BASE=QTOPT+QTOPT...",
        ],
    );
    std::fs::remove_dir_all(&copy).unwrap();
    // a folder finished on two kinds of CPU names both, each with its cells
    for s in ["seed0", "seed1"] {
        let p = recs.join("cem/single").join(s).join("record.json");
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        v["machine"]["cpu"] = "Another CPU".into();
        v["machine"]["cpu_kind"] = "another-kind".into();
        std::fs::write(&p, v.to_string()).unwrap();
    }
    let mixed = ok_json(&["experiment", "report", rs, "--json"]);
    let mut want = vec![
        serde_json::json!({"cpu": "Another CPU (another-kind)", "cells": 2}),
        serde_json::json!({"cpu": cpu, "cells": 2}),
    ];
    want.sort_by_key(|m| m["cpu"].as_str().unwrap().to_string());
    assert_eq!(mixed["machines"], serde_json::Value::Array(want), "{mixed}");
    // a machine that lost the output folder: the recorded cells are not trained again
    std::fs::remove_dir_all(&out).unwrap();
    let again = ok_json(&[&args[..], &["--json"]].concat());
    assert_eq!(
        (again["completed"].clone(), again["skipped"].clone()),
        (0.into(), 4.into()),
        "{again}"
    );
    // a dataset made again differently no longer matches its records: refused
    let mpath = ds.join("manifest.json");
    let m = std::fs::read_to_string(&mpath).unwrap();
    std::fs::write(&mpath, m.replacen("\"device\"", "\"device\" ", 1)).unwrap();
    fails_with(&args, &["record.json", "manifest", "CRC-32"]);
    // ... and where the records were made on another CPU, the refusal names both CPUs
    for s in ["seed0", "seed1"] {
        for v in ["cem", "pso_cql"] {
            let p = recs.join(v).join("single").join(s).join("record.json");
            let mut r: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            r["machine"]["cpu"] = "Another CPU".into();
            r["machine"]["cpu_kind"] = "another-kind".into();
            std::fs::write(&p, r.to_string()).unwrap();
        }
    }
    fails_with(
        &args,
        &["trained on Another CPU", "CPU kinds", "manifest", "CRC-32"],
    );
}

/// `--commit-records` commits each record with the docs regenerated from it, so a committed
/// record and the tables built from it never disagree.
#[test]
fn committed_records_carry_their_regenerated_docs() {
    let (dir, ds) = tiny_dataset(30);
    let plan = smoke_plan(dir.path(), &ds);
    let root = dir.path().join("repo");
    std::fs::create_dir_all(root.join("docs")).unwrap();
    std::fs::write(
        root.join("docs/results.md"),
        "# Results\n<!-- generated:experiment:smoke -->\n<!-- /generated:experiment:smoke -->\n",
    )
    .unwrap();
    let git = |args: &[&str]| {
        let o = Command::new("git")
            .current_dir(&root)
            .args(args)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "git {args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    git(&["init", "-q"]);
    git(&["config", "user.email", "grid@example.invalid"]);
    git(&["config", "user.name", "grid"]);
    // the plan names its variant config relative to the repository root
    std::fs::create_dir_all(root.join("configs/experiments")).unwrap();
    std::fs::copy(
        "configs/experiments/smoke-net.toml",
        root.join("configs/experiments/smoke-net.toml"),
    )
    .unwrap();
    git(&["add", "docs/results.md", "configs"]);
    git(&["commit", "-q", "-m", "docs"]);
    // run from the repository with a relative records folder, as the plans' headers do
    let out = dir.path().join("exp");
    let o = Command::new(env!("CARGO_BIN_EXE_grasplab"))
        .current_dir(&root)
        .args([
            "experiment",
            "run",
            plan.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--records",
            "results/smoke",
            "--commit-records",
            "--device",
            "cpu",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() && !err.contains("not committed"),
        "{err}"
    );
    // one commit per cell, each with the docs as they stood after it
    let log = git(&["log", "--name-only", "--format=%s"]);
    assert_eq!(log.matches("results: ").count(), 4, "{log}");
    assert!(
        log.contains("docs/results.md") && log.contains("record.json"),
        "{log}"
    );
    assert_eq!(
        git(&["status", "--porcelain"]),
        "",
        "everything is committed"
    );
    ok_json(&[
        "docs",
        "generate",
        "--check",
        "--root",
        root.to_str().unwrap(),
        "--json",
    ]);
    let doc = std::fs::read_to_string(root.join("docs/results.md")).unwrap();
    assert!(doc.contains("| cem | single | 2/0/2 |"), "{doc}");
}

#[test]
fn test_objects_can_be_evaluated_on_a_sparser_cadence() {
    let (dir, ds) = tiny_dataset(12);
    let run = dir.path().join("run");
    let (d, r) = (ds.to_str().unwrap(), run.to_str().unwrap());
    let args = |every: &'static str| {
        vec![
            "--config",
            "configs/experiments/smoke-net.toml",
            "--set",
            "train.eval_every=2",
            "--set",
            every,
            "train",
            "--device",
            "cpu",
            "--dataset",
            d,
            "--out",
            r,
            "--iterations",
            "6",
            "--eval-episodes",
            "2",
        ]
    };
    fails_with(
        &args("train.eval_test_every=3"),
        &["train.eval_test_every", "a multiple of train.eval_every"],
    );
    assert_absent(&run);
    let mut a = args("train.eval_test_every=4");
    a.push("--json");
    ok_json(&a);
    let log = std::fs::read_to_string(run.join("eval_log.jsonl")).unwrap();
    let at = |set: &str| -> Vec<u64> {
        log.lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter(|v| v["objects"] == set)
            .map(|v| v["iteration"].as_u64().unwrap())
            .collect()
    };
    assert_eq!(at("train"), vec![0, 2, 4, 6]);
    assert_eq!(at("test"), vec![0, 4, 6], "every 4th iteration and the end");
}

#[test]
fn the_pre_registered_table2_variants_differ_only_in_the_maximiser_and_the_cql_keys() {
    use grasplab::experiment::Plan;
    let plan = Plan::load(Path::new("configs/experiments/paper-table2.toml")).unwrap();
    assert_eq!(plan.iterations, 20_000);
    assert_eq!((plan.eval_every, plan.eval_episodes), (200, 100));
    assert_eq!(plan.seeds, vec![100, 101, 102]);
    assert_eq!(plan.datasets.len(), 6);
    assert_eq!(
        plan.variants.len() * plan.datasets.len() * plan.seeds.len(),
        54,
        "3 x 6 x 3 cells"
    );
    let strip = |v: &grasplab::experiment::VariantSpec| {
        let f = plan.train_file(v, 100).unwrap();
        let mut t: toml::Table = toml::from_str(&toml::to_string(&f).unwrap()).unwrap();
        let train = t.get_mut("train").unwrap().as_table_mut().unwrap();
        for k in ["maximizer", "cql_alpha", "cql_form", "cql_margin"] {
            train.remove(k);
        }
        // PSO's acting dz prior, set to 0 (CEM may not set it; its own prior is off)
        if let Some(a) = t.get_mut("act").and_then(|a| a.as_table_mut()) {
            assert!(
                a.remove("dz_down_fraction")
                    .is_none_or(|v| v.as_float() == Some(0.0))
            );
        }
        t
    };
    let base = strip(&plan.variants[0]);
    for v in &plan.variants[1..] {
        assert_eq!(
            strip(v),
            base,
            "{} differs from {} beyond the maximiser and CQL",
            v.name,
            plan.variants[0].name
        );
    }
    // and the acting and the shift are the ones the plan states
    let f = plan.train_file(&plan.variants[2], 100).unwrap();
    assert_eq!(f.train.shift_pad, 2);
    assert_eq!(f.train.eval_test_every, 1000);
    assert!(f.act.mirror_average);
    assert!(
        !plan
            .train_file(&plan.variants[0], 100)
            .unwrap()
            .cem
            .dz_down_mean
    );
}

/// Cells run again with their records' plan, data and seeds reproduce the records bit for
/// bit here (the same CPU), also at another thread count; `experiment compare-records` names
/// the first difference of a record that does not match, and a cell its records lack.
#[test]
fn cells_run_again_reproduce_their_records() {
    let (dir, ds) = tiny_dataset(30);
    let plan = smoke_plan(dir.path(), &ds);
    let run = |name: &str, threads: &str| {
        let (out, recs) = (
            dir.path().join(format!("exp_{name}")),
            dir.path().join(format!("rec_{name}")),
        );
        let o = Command::new(env!("CARGO_BIN_EXE_grasplab"))
            .args(["experiment", "run", plan.to_str().unwrap(), "--out"])
            .arg(&out)
            .args(["--device", "cpu", "--shard", "0/2", "--records"])
            .arg(&recs)
            .env("RAYON_NUM_THREADS", threads)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        recs
    };
    let (a, b) = (run("a", "2"), run("b", "1"));
    let compare = |new: &Path, old: &Path, more: &[&str]| {
        let (n, o) = (new.to_str().unwrap(), old.to_str().unwrap());
        let mut args = vec!["experiment", "compare-records", n, "--against", o, "--json"];
        args.extend_from_slice(more);
        ok_json(&args)
    };
    let rec = dir.path().join("regen").join("smoke.json");
    let c = compare(&b, &a, &["--record", rec.to_str().unwrap()]);
    assert_eq!(
        (&c["compared"], &c["identical"]),
        (&2.into(), &2.into()),
        "{c}"
    );
    for cell in c["cells"].as_array().unwrap() {
        assert!(cell["eval_points"].as_u64().unwrap() >= 3, "{cell}");
        assert!(cell["train_rows"].as_u64().unwrap() >= 4, "{cell}");
        assert!(cell.get("first_difference").is_none(), "{cell}");
    }
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&rec).unwrap()).unwrap();
    assert_eq!(saved, c);
    // one success more at one evaluation point: that point is named
    let cell = c["cells"][0]["cell"].as_str().unwrap().to_string();
    let log = b.join(&cell).join("eval_log.jsonl");
    let text = std::fs::read_to_string(&log).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let mut p: serde_json::Value = serde_json::from_str(&lines[1]).unwrap();
    p["successes"] = (p["successes"].as_u64().unwrap() + 1).into();
    lines[1] = p.to_string();
    std::fs::write(&log, lines.join("\n") + "\n").unwrap();
    let c = compare(&b, &a, &[]);
    assert_eq!(
        (&c["compared"], &c["identical"]),
        (&2.into(), &1.into()),
        "{c}"
    );
    let d = c["cells"][0]["first_difference"].as_str().unwrap();
    assert!(d.starts_with("evaluation point 1 (iteration"), "{d}");
    assert_eq!(
        c["cells"][0]["eval_points_equal"].as_u64().unwrap() + 1,
        c["cells"][0]["eval_points"].as_u64().unwrap()
    );
    // a cell the old records lack
    std::fs::remove_dir_all(a.join(&cell)).unwrap();
    let c = compare(&b, &a, &[]);
    assert_eq!(c["cells"][0]["missing"], true, "{c}");
    assert_eq!(
        (&c["compared"], &c["identical"]),
        (&1.into(), &1.into()),
        "{c}"
    );
    // refusals, by name
    let (bs, nowhere) = (b.to_str().unwrap(), dir.path().join("nowhere"));
    fails_with(
        &[
            "experiment",
            "compare-records",
            bs,
            "--against",
            nowhere.to_str().unwrap(),
        ],
        &["--against", "no such records folder"],
    );
    fails_with(
        &[
            "experiment",
            "compare-records",
            nowhere.to_str().unwrap(),
            "--against",
            bs,
        ],
        &["nowhere"],
    );
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    fails_with(
        &[
            "experiment",
            "compare-records",
            empty.to_str().unwrap(),
            "--against",
            bs,
        ],
        &["no cell record (record.json)"],
    );
    let txt = dir.path().join("c.txt");
    fails_with(
        &[
            "experiment",
            "compare-records",
            bs,
            "--against",
            bs,
            "--record",
            txt.to_str().unwrap(),
        ],
        &["--record", "a .json file"],
    );
    assert!(!txt.exists());
}
