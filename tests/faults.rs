//! A full disk during collection and during a checkpoint save: a clear error, no partial
//! shard or checkpoint left behind, and `--resume` finishing, with the same bytes and logs as
//! an uninterrupted run, once there is space again.
//!
//! The disk is a small tmpfs mounted for the test, which needs root and mount rights; where
//! the mount is refused the tests say so and pass (they are not part of CI's strict set,
//! because containers often forbid mounts).

use grasplab::collect::{CollectOpts, CollectSpec, collect};
use grasplab::learner::harness::TrainOpts;
use grasplab::learner::qtopt::TrainFile;
use grasplab::learner::qtopt::train;
use grasplab::learner::run::RunDir;
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;

/// A tmpfs of `kb` KiB at `dir`, unmounted on drop.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, kb: u64) -> Option<Tmpfs> {
        std::fs::create_dir_all(dir).unwrap();
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={kb}k"), "tmpfs"])
            .arg(dir)
            .output()
            .is_ok_and(|o| o.status.success());
        if !ok {
            eprintln!(
                "cannot mount a tmpfs here (needs root and mount rights); disk-full test not run"
            );
            return None;
        }
        Some(Tmpfs(dir.to_path_buf()))
    }

    fn resize(&self, kb: u64) {
        let st = Command::new("mount")
            .args(["-o", &format!("remount,size={kb}k")])
            .arg(&self.0)
            .status()
            .unwrap();
        assert!(st.success());
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

fn spec() -> CollectSpec {
    common::tiny_spec(40, 5, 4)
}

fn opts(out: &Path, resume: bool) -> CollectOpts {
    CollectOpts {
        out: out.to_path_buf(),
        envs: 10,
        shard: (0, 1),
        resume,
        force: false,
        progress: false,
    }
}

fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn collect_on_a_full_disk_fails_cleanly_and_resumes_to_the_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let reference = tmp.path().join("ref");
    collect(&spec(), &opts(&reference, false), None).unwrap();
    let shard_bytes = std::fs::metadata(reference.join("shard-00000.safetensors"))
        .unwrap()
        .len();
    // room for about 3 of the 8 shards
    let kb = (3 * shard_bytes + shard_bytes / 2) / 1024 + 8;
    let Some(fs) = Tmpfs::mount(&tmp.path().join("small"), kb) else {
        return;
    };
    let out = fs.0.join("d");
    let e = collect(&spec(), &opts(&out, false), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("No space left on device"), "{e}");
    let left = names(&out);
    assert!(
        !left.iter().any(|n| n.contains("tmp")),
        "no temporary file left: {left:?}"
    );
    assert!(
        !left.contains(&"manifest.json".to_string()),
        "no manifest: {left:?}"
    );
    let shards: Vec<&String> = left.iter().filter(|n| n.starts_with("shard-")).collect();
    assert!(!shards.is_empty() && shards.len() < 8, "{left:?}");
    for s in &shards {
        // every shard on disk is complete: the reference's bytes
        assert_eq!(
            std::fs::read(out.join(s)).unwrap(),
            std::fs::read(reference.join(s)).unwrap(),
            "{s}"
        );
    }
    fs.resize(4096);
    let m = collect(&spec(), &opts(&out, true), None).unwrap();
    assert_eq!(m.trajectories, 40);
    for e in std::fs::read_dir(&reference).unwrap() {
        let n = e.unwrap().file_name();
        if n.to_string_lossy().starts_with("shard-") {
            assert_eq!(
                std::fs::read(out.join(&n)).unwrap(),
                std::fs::read(reference.join(&n)).unwrap(),
                "{n:?}"
            );
        }
    }
}

fn tiny_file(iterations: u64) -> TrainFile {
    let mut f = TrainFile::default();
    f.train.iterations = iterations;
    f.train.batch_size = 8;
    f.train.eval_every = 0;
    f.train.checkpoint_every = 2;
    f.train.cql_candidates = 4;
    f.qnet.conv_widths = [4, 4, 4];
    f.qnet.hidden = [8, 8];
    f.pso.particles = 8;
    f.pso.iterations = 2;
    f
}

fn train_opts(dataset: &Path, out: &Path, resume: bool) -> TrainOpts {
    TrainOpts {
        resume,
        ..TrainOpts::offline(dataset, out)
    }
}

/// The train log without its timing column (step_ms).
fn losses(run: &Path) -> Vec<String> {
    std::fs::read_to_string(RunDir::new(run).train_log())
        .unwrap()
        .lines()
        .map(|l| {
            let mut f: Vec<&str> = l.split(',').collect();
            f.remove(10);
            f.join(",")
        })
        .collect()
}

#[test]
fn a_checkpoint_save_on_a_full_disk_leaves_the_last_checkpoint_and_resumes_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    collect(&spec(), &opts(&data, false), None).unwrap();
    let reference = tmp.path().join("ref");
    train(tiny_file(8), &train_opts(&data, &reference, false), None).unwrap();

    let Some(fs) = Tmpfs::mount(&tmp.path().join("small"), 4096) else {
        return;
    };
    let run = fs.0.join("run");
    train(tiny_file(4), &train_opts(&data, &run, false), None).unwrap();
    // fill the disk up to half a checkpoint: the config and log writes of the resumed run
    // still fit, the next checkpoint does not
    let rd = RunDir::new(&run);
    let ckpt_bytes: u64 = std::fs::read_dir(rd.checkpoint())
        .unwrap()
        .map(|e| e.unwrap().metadata().unwrap().len().div_ceil(4096) * 4096)
        .sum();
    let avail: u64 = {
        let o = Command::new("df")
            .args(["--output=avail", "-B1"])
            .arg(&fs.0)
            .output()
            .unwrap();
        String::from_utf8_lossy(&o.stdout)
            .lines()
            .nth(1)
            .unwrap()
            .trim()
            .parse()
            .unwrap()
    };
    assert!(
        avail > ckpt_bytes,
        "{avail} bytes free, checkpoint {ckpt_bytes}"
    );
    let filler = fs.0.join("filler");
    std::fs::write(&filler, vec![0u8; (avail - ckpt_bytes / 2) as usize]).unwrap();
    let e = train(tiny_file(8), &train_opts(&data, &run, true), None)
        .unwrap_err()
        .to_string();
    eprintln!("resume on a full disk: {e}");
    assert!(e.contains("No space left on device"), "{e}");
    assert!(
        e.contains("could not save"),
        "the checkpoint save is what failed: {e}"
    );
    assert!(!rd.checkpoint_tmp().exists(), "no partial checkpoint");
    let st = grasplab::learner::qtopt::QtOpt::read_state(&rd.checkpoint()).unwrap();
    assert_eq!(st.iteration, 4, "the last complete checkpoint");
    std::fs::remove_file(&filler).unwrap();
    let s = train(tiny_file(8), &train_opts(&data, &run, true), None).unwrap();
    assert_eq!(s.iterations, 8);
    assert_eq!(
        losses(&run),
        losses(&reference),
        "the same log as an uninterrupted run"
    );
}
