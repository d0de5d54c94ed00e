//! Scale-out for real: an experiment plan split over workers gives the records of a serial
//! run, also when a worker is killed mid-cell and restarted.
//!
//! - Two `experiment run --shard k/2` processes on one output folder, one killed with
//!   SIGKILL once a cell has checkpointed and restarted (always run).
//! - A single-node Slurm (munged, slurmctld, slurmd on localhost, started by
//!   `scripts/scale-out/slurm-local.sh`) runs `scripts/scale-out/slurm-array.sh` as a job
//!   array of 2 tasks; then a task is requeued mid-cell and resumes. Where Slurm is not
//!   installed the test prints why and passes; under CI (`CI` set) it must run.
//!
//! "The same records": every cell's evaluation points and training log, less their wall
//! times, and the report's figures.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_grasplab");

fn grasplab(args: &[&str]) -> std::process::Output {
    let out = Command::new(BIN).args(args).output().expect("run grasplab");
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The smoke plan at 16x16 with 12 iterations, a checkpoint every 4 and an evaluation every
/// 4, on a tiny dataset it collects under `root`.
fn plan(root: &Path) -> PathBuf {
    let data = root.join("data");
    grasplab(&[
        "collect",
        "--device",
        "cpu",
        "--policy",
        "mixed",
        "--resolution",
        "16",
        "--trajectories",
        "24",
        "--envs",
        "24",
        "--out",
        data.to_str().unwrap(),
    ]);
    let text = std::fs::read_to_string("configs/experiments/smoke.toml")
        .unwrap()
        .replace("out/smoke-data/single", data.to_str().unwrap())
        .replace("iterations = 4\n", "iterations = 12\n")
        .replace("eval_every = 2\n", "eval_every = 4\n")
        .replace(
            "overrides = { train = { maximizer = \"cem\", cql_alpha = 0.0 } }",
            "overrides = { train = { maximizer = \"cem\", cql_alpha = 0.0, checkpoint_every = 4 } }",
        );
    let mut text = text;
    // the second variant has no overrides in the smoke plan: give it the same cadence
    text.push_str("overrides = { train = { checkpoint_every = 4 } }\n");
    let p = root.join("plan.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// Every cell's records under an experiment folder, wall times left out.
fn records(out: &Path) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    for v in std::fs::read_dir(out).unwrap().flatten() {
        if !v.path().is_dir() {
            continue;
        }
        for d in std::fs::read_dir(v.path()).unwrap().flatten() {
            for s in std::fs::read_dir(d.path()).unwrap().flatten() {
                let cell = s.path();
                let rel = cell.strip_prefix(out).unwrap().display().to_string();
                let evals: Vec<String> = std::fs::read_to_string(cell.join("eval_log.jsonl"))
                    .unwrap_or_default()
                    .lines()
                    .map(|l| {
                        let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                        v.as_object_mut().unwrap().remove("seconds");
                        v.to_string()
                    })
                    .collect();
                let csv = std::fs::read_to_string(cell.join("train_log.csv")).unwrap_or_default();
                let mut lines = csv.lines();
                let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
                let keep: Vec<usize> = (0..header.len())
                    .filter(|&i| header[i] != "step_ms")
                    .collect();
                let train: Vec<String> = lines
                    .map(|l| {
                        let f: Vec<&str> = l.split(',').collect();
                        keep.iter().map(|&i| f[i]).collect::<Vec<_>>().join(",")
                    })
                    .collect();
                m.insert(format!("{rel}/eval"), evals.join("\n"));
                m.insert(format!("{rel}/train"), train.join("\n"));
            }
        }
    }
    m
}

/// The report's figures, with the experiment folder written as `OUT`.
fn report(out: &Path) -> serde_json::Value {
    let o = grasplab(&["experiment", "report", out.to_str().unwrap(), "--json"]);
    let text = String::from_utf8_lossy(&o.stdout).replace(out.to_str().unwrap(), "OUT");
    serde_json::from_str(text.trim()).unwrap()
}

fn run_serial(plan: &Path, out: &Path) {
    grasplab(&[
        "experiment",
        "run",
        plan.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--device",
        "cpu",
    ]);
}

fn worker(plan: &Path, out: &Path, shard: &str) -> Child {
    Command::new(BIN)
        .args(["experiment", "run", plan.to_str().unwrap(), "--out"])
        .arg(out)
        .args(["--device", "cpu", "--shard", shard])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// A cell of shard 0/2 (the seed-0 cells: cells alternate seeds in the plan's order) with a
/// checkpoint but no summary yet (mid-cell), if there is one.
fn mid_cell(out: &Path) -> Option<PathBuf> {
    for v in std::fs::read_dir(out).ok()?.flatten() {
        for d in std::fs::read_dir(v.path()).into_iter().flatten().flatten() {
            for s in std::fs::read_dir(d.path()).into_iter().flatten().flatten() {
                let c = s.path();
                if c.ends_with("seed0")
                    && c.join("checkpoints/latest").exists()
                    && !c.join("summary.json").exists()
                {
                    return Some(c);
                }
            }
        }
    }
    None
}

fn wait_for<T>(what: &str, secs: u64, mut f: impl FnMut() -> Option<T>) -> T {
    let t0 = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn two_shard_workers_one_killed_mid_cell_give_the_serial_records() {
    let dir = tempfile::tempdir().unwrap();
    let plan = plan(dir.path());
    let serial = dir.path().join("serial");
    run_serial(&plan, &serial);
    let out = dir.path().join("sharded");
    let mut w0 = worker(&plan, &out, "0/2");
    let mut w1 = worker(&plan, &out, "1/2");
    // SIGKILL worker 0 once one of its cells has checkpointed and not finished
    let cell = wait_for("a checkpointed, unfinished cell of worker 0", 300, || {
        assert!(
            w0.try_wait().unwrap().is_none(),
            "worker 0 finished before it could be killed mid-cell"
        );
        mid_cell(&out)
    });
    w0.kill().unwrap();
    w0.wait().unwrap();
    println!("killed worker 0 mid-cell: {cell:?}");
    let mut w0 = worker(&plan, &out, "0/2");
    assert!(w0.wait().unwrap().success());
    assert!(w1.wait().unwrap().success());
    assert_eq!(records(&out), records(&serial));
    assert_eq!(report(&out), report(&serial));
}

// ------------------------------------------------------------ Slurm

struct Slurm {
    state: PathBuf,
    conf: String,
}

impl Slurm {
    fn script() -> &'static str {
        "scripts/scale-out/slurm-local.sh"
    }

    fn start(state: &Path) -> Slurm {
        let out = Command::new("bash")
            .args([Self::script(), "start"])
            .arg(state)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "slurm-local start: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let stdout = String::from_utf8_lossy(&out.stdout);
        let conf = stdout
            .lines()
            .find_map(|l| l.strip_prefix("export SLURM_CONF="))
            .expect("SLURM_CONF line")
            .trim()
            .to_string();
        Slurm {
            state: state.to_path_buf(),
            conf,
        }
    }

    fn cmd(&self, prog: &str) -> Command {
        let mut c = Command::new(prog);
        c.env("SLURM_CONF", &self.conf);
        c
    }

    /// Submit the project's job-array script over 2 tasks; returns the job id.
    fn submit(&self, plan: &Path, out: &Path) -> String {
        let o = self
            .cmd("sbatch")
            .env("GRASPLAB_BIN", BIN)
            .args([
                "--parsable",
                "--gpus=0",
                "--cpus-per-task=1",
                "--mem=500M",
                "--time=10",
                "--array=0-1",
                // a requeued task appends: its output shows both starts
                "--open-mode=append",
            ])
            .arg(format!("--output={}/%A_%a.out", self.state.display()))
            .args(["scripts/scale-out/slurm-array.sh"])
            .arg(plan)
            .arg(out)
            .args(["--device", "cpu"])
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "sbatch: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stdout)
            .trim()
            .split(';')
            .next()
            .unwrap()
            .to_string()
    }

    /// True while any task of `job` is pending, running or completing.
    fn active(&self, job: &str) -> bool {
        let o = self
            .cmd("squeue")
            .args(["-h", "-j", job, "-o", "%T"])
            .output()
            .unwrap();
        !String::from_utf8_lossy(&o.stdout).trim().is_empty()
    }

    fn wait(&self, job: &str) {
        wait_for("the job array to finish", 600, || {
            (!self.active(job)).then_some(())
        });
    }

    fn outputs(&self) -> String {
        let mut s = String::new();
        for e in std::fs::read_dir(&self.state).unwrap().flatten() {
            if e.path().extension().is_some_and(|x| x == "out") {
                s += &format!("--- {}\n", e.path().display());
                s += &std::fs::read_to_string(e.path()).unwrap_or_default();
            }
        }
        s
    }
}

impl Drop for Slurm {
    fn drop(&mut self) {
        let _ = Command::new("bash")
            .args([Self::script(), "stop"])
            .arg(&self.state)
            .status();
    }
}

#[test]
fn a_slurm_job_array_gives_the_serial_records_and_a_requeued_task_resumes_to_them() {
    let available = Command::new("bash")
        .args([Slurm::script(), "available"])
        .status()
        .is_ok_and(|s| s.success());
    if !available {
        assert!(
            std::env::var_os("CI").is_none(),
            "Slurm is not installed, and CI must run this test (.ci/run installs it)"
        );
        eprintln!(
            "Slurm not installed (apt-get install slurmctld slurmd slurm-client munge): test not run"
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let plan = plan(dir.path());
    let serial = dir.path().join("serial");
    run_serial(&plan, &serial);
    let slurm = Slurm::start(&dir.path().join("slurm"));

    // the array as submitted
    let out = dir.path().join("array");
    let job = slurm.submit(&plan, &out);
    slurm.wait(&job);
    assert_eq!(
        records(&out),
        records(&serial),
        "task output:\n{}",
        slurm.outputs()
    );
    assert_eq!(report(&out), report(&serial));

    // task 0 requeued (preempted) once one of its cells has checkpointed mid-cell
    let out = dir.path().join("requeued");
    let job = slurm.submit(&plan, &out);
    let cell = wait_for("a checkpointed, unfinished cell", 300, || mid_cell(&out));
    let st = Command::new("bash")
        .args([Slurm::script(), "requeue"])
        .arg(&slurm.state)
        .arg(format!("{job}_0"))
        .env("SLURM_CONF", &slurm.conf)
        .status()
        .unwrap();
    assert!(st.success(), "requeue");
    println!("requeued task 0 with {cell:?} mid-cell");
    slurm.wait(&job);
    let log = std::fs::read_to_string(slurm.state.join(format!("{job}_0.out"))).unwrap();
    assert_eq!(
        log.matches("[1/2] cem/single/seed0").count(),
        2,
        "task 0 started twice: {log}"
    );
    assert_eq!(
        records(&out),
        records(&serial),
        "task output:\n{}",
        slurm.outputs()
    );
    assert_eq!(report(&out), report(&serial));
}
