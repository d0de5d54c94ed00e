//! The golden runs: fixed-seed, short runs of every learner on the CPU path (QT-Opt, DrQ-v2
//! offline, DrQ-v2 online, DT), whose training and evaluation logs are committed under
//! `tests/golden/`. A refactor or a kernel that changes any number shows here, bit for bit.
//!
//! Wall times (`step_ms`, `ms`, `seconds`) are left out. The fixture belongs to a CPU
//! kind (`experiment::cpu_kind()`, the name the records and dataset collections use): float
//! results can differ in their last bits between instruction sets (gemm picks its kernels
//! and blocking at run time), so the logs are compared bit for bit where the machine's kind
//! has a fixture (`tests/golden/<kind>/`), and within a relative 1e-3 on the training losses
//! against another kind's fixture otherwise (the test says which).
//!
//! To record a fixture for this machine's kind: `GRASPLAB_BLESS=1 cargo test --release
//! --test golden`, then commit `tests/golden/`. A fixture changes only in a commit that says
//! why the numbers changed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_grasplab");

fn grasplab(args: &[&str]) {
    let out = Command::new(BIN).args(args).output().expect("run grasplab");
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A log as text, wall-time columns and keys removed.
fn normalise(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    if path.extension().is_some_and(|e| e == "csv") {
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        let keep: Vec<usize> = (0..header.len())
            .filter(|&i| !matches!(header[i], "step_ms" | "ms"))
            .collect();
        let pick = |l: &str| {
            let f: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&i| f[i]).collect::<Vec<_>>().join(",")
        };
        std::iter::once(pick(&header.join(",")))
            .chain(lines.map(pick))
            .collect::<Vec<_>>()
            .join("\n")
            + "\n"
    } else {
        text.lines()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                v.as_object_mut().unwrap().remove("seconds");
                v.to_string()
            })
            .collect::<Vec<_>>()
            .join("\n")
            + "\n"
    }
}

/// Run the four golden runs under `root`; their normalised logs by fixture name.
fn golden_runs(root: &Path) -> BTreeMap<String, String> {
    let cfg = root.join("golden.toml");
    std::fs::write(
        &cfg,
        "[sim]\nresolution = 24\nt_max = 6\n\
         [train]\nbatch_size = 16\ncql_candidates = 4\n\
         [qnet]\nconv_widths = [4, 4, 4]\nhidden = [8, 8]\n\
         [pso]\nparticles = 8\niterations = 2\n\
         [drqv2]\nbatch_size = 8\nhidden = 16\nconv_channels = 4\nwarmup_steps = 4\nlog_every = 2\n\
         [dt]\nd_model = 16\nbatch_size = 4\nconv_widths = [4, 4, 4]\n",
    )
    .unwrap();
    let c = cfg.to_str().unwrap();
    let data = root.join("data");
    let d = data.to_str().unwrap();
    grasplab(&[
        "--config",
        c,
        "collect",
        "--device",
        "cpu",
        "--policy",
        "mixed",
        "--trajectories",
        "40",
        "--envs",
        "40",
        "--seed",
        "7",
        "--out",
        d,
    ]);
    let mut logs = BTreeMap::new();
    let mut add = |name: &str, run: &Path| {
        for f in ["train_log.csv", "eval_log.jsonl"] {
            logs.insert(format!("{name}-{f}"), normalise(&run.join(f)));
        }
    };
    let offline = |algo: &[&str], run: &Path| {
        let r = run.to_str().unwrap();
        let mut a = vec!["--device", "cpu", "--config", c];
        a.extend_from_slice(algo);
        a.extend_from_slice(&[
            "--dataset",
            d,
            "--iterations",
            "6",
            "--eval-every",
            "3",
            "--eval-episodes",
            "4",
            "--out",
            r,
        ]);
        grasplab(&a);
    };
    let q = root.join("qtopt");
    offline(&["train"], &q);
    add("qtopt", &q);
    let dq = root.join("drqv2-offline");
    offline(&["drqv2", "train"], &dq);
    add("drqv2-offline", &dq);
    let dt = root.join("dt");
    offline(&["dt", "train"], &dt);
    add("dt", &dt);
    let on = root.join("drqv2-online");
    grasplab(&[
        "--device",
        "cpu",
        "--config",
        c,
        "drqv2",
        "train",
        "--envs",
        "3",
        "--iterations",
        "8",
        "--eval-every",
        "4",
        "--eval-episodes",
        "4",
        "--out",
        on.to_str().unwrap(),
    ]);
    add("drqv2-online", &on);
    logs
}

fn fixture_dir(class: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(class)
}

/// Training losses of a normalised CSV as numbers (every column but the iteration).
fn numbers(csv: &str) -> Vec<f64> {
    csv.lines()
        .skip(1)
        .flat_map(|l| {
            l.split(',')
                .skip(1)
                .map(|v| v.parse::<f64>().unwrap_or(f64::NAN))
        })
        .collect()
}

#[test]
fn the_golden_runs_reproduce_their_logs() {
    let dir = tempfile::tempdir().unwrap();
    let logs = golden_runs(dir.path());
    let class = grasplab::experiment::cpu_kind();
    let class = class.as_str();
    let own = fixture_dir(class);
    if std::env::var("GRASPLAB_BLESS").as_deref() == Ok("1") {
        std::fs::create_dir_all(&own).unwrap();
        for (name, text) in &logs {
            std::fs::write(own.join(name), text).unwrap();
        }
        println!(
            "recorded the golden fixture for {class} in {}",
            own.display()
        );
        return;
    }
    if own.is_dir() {
        for (name, text) in &logs {
            let want = std::fs::read_to_string(own.join(name))
                .unwrap_or_else(|e| panic!("{class}/{name}: {e} (bless a fixture for it)"));
            assert_eq!(
                text, &want,
                "{name} differs from the golden fixture of {class}, bit for bit"
            );
        }
        println!("{} logs identical to the {class} fixture", logs.len());
        return;
    }
    // another CPU class: the losses within 1e-3 of some recorded class's
    let classes: Vec<PathBuf> = std::fs::read_dir(fixture_dir(""))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    assert!(!classes.is_empty(), "no golden fixture recorded");
    let other = &classes[0];
    println!(
        "no golden fixture for {class}: comparing the training losses with {} to 1e-3",
        other.display()
    );
    for (name, text) in logs.iter().filter(|(n, _)| n.ends_with(".csv")) {
        let want = std::fs::read_to_string(other.join(name)).unwrap();
        let (a, b) = (numbers(text), numbers(&want));
        assert_eq!(a.len(), b.len(), "{name}: another length");
        for (k, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!(
                (x - y).abs() <= 1e-3 * y.abs().max(1e-3),
                "{name} value {k}: {x} against {y}"
            );
        }
    }
}

/// Every learner's TensorBoard events carry the numbers of its CSV train log (each column as
/// `train/<column>` at the row's iteration) and of its evaluation log (`eval/<set>/gsr`),
/// read back with the event-file reader, CRCs checked.
#[test]
fn tensorboard_events_carry_every_learners_logs() {
    use grasplab::tensorboard::{Value, event_files, read_events};
    let dir = tempfile::tempdir().unwrap();
    golden_runs(dir.path());
    for name in ["qtopt", "drqv2-offline", "dt", "drqv2-online"] {
        let run = dir.path().join(name);
        let files = event_files(&run);
        assert_eq!(files.len(), 1, "{name}: one event file");
        let mut got: BTreeMap<(String, i64), f32> = BTreeMap::new();
        for e in read_events(&files[0]).unwrap() {
            for (tag, v) in e.values {
                if let Value::Scalar(x) = v {
                    got.insert((tag, e.step), x);
                }
            }
        }
        let csv = std::fs::read_to_string(run.join("train_log.csv")).unwrap();
        let mut lines = csv.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        let mut rows = 0;
        for l in lines {
            let f: Vec<&str> = l.split(',').collect();
            let it: i64 = f[0].parse().unwrap();
            for (c, v) in header.iter().zip(&f).skip(1) {
                let key = (format!("train/{c}"), it);
                assert_eq!(
                    got.get(&key),
                    Some(&v.parse::<f32>().unwrap()),
                    "{name} {key:?}"
                );
            }
            rows += 1;
        }
        assert!(rows > 0, "{name}: no train-log rows");
        let evl = std::fs::read_to_string(run.join("eval_log.jsonl")).unwrap();
        for l in evl.lines() {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let key = (
                format!("eval/{}/gsr", v["objects"].as_str().unwrap()),
                v["iteration"].as_i64().unwrap(),
            );
            assert_eq!(
                got.get(&key),
                Some(&(v["gsr"].as_f64().unwrap() as f32)),
                "{name} {key:?}"
            );
        }
    }
}
