//! The PyTorch peer's runner: what it reads from the script, and why it reports no peer.
//! With torch installed, the real script runs with tiny shapes.

use grasplab::learner::peer::{PeerMode, run, run_script};
use std::path::Path;

fn script(dir: &Path, name: &str, body: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, body).unwrap();
    p
}

fn args(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

#[test]
fn the_runner_reads_the_peers_json_and_says_why_there_is_none() {
    let dir = tempfile::tempdir().unwrap();
    // the last JSON line counts, after any other output; the arguments arrive, --json last
    let ok = script(
        dir.path(),
        "ok.py",
        "import sys, json\nprint('warming up')\nassert sys.argv[1:] == ['train', '--batch', '8', '--json'], sys.argv\nprint(json.dumps({'peer': 'pytorch', 'torch': '9.9', 'threads': 2, 'what': 'train', 'resolution': 16, 'mean_ms': 12.5, 'median_ms': 12.0, 'samples': 3, 'batch': 8}))\n",
    );
    let p = run_script("python3", &ok, &args(&["train", "--batch", "8"]));
    let r = p.result.expect("a result");
    assert_eq!(
        (r.mean_ms, r.median_ms, r.samples, r.batch),
        (12.5, 12.0, 3, Some(8))
    );
    assert!(p.note.is_none());
    // exit status 3: no torch
    let no_torch = script(dir.path(), "nt.py", "import sys\nsys.exit(3)\n");
    let p = run_script("python3", &no_torch, &[]);
    assert!(p.result.is_none());
    assert!(p.note.unwrap().contains("torch is not installed"));
    // another failure names the script's last error line
    let fails = script(
        dir.path(),
        "f.py",
        "raise RuntimeError('shapes disagree')\n",
    );
    let p = run_script("python3", &fails, &[]);
    assert!(p.note.unwrap().contains("shapes disagree"));
    // no JSON
    let quiet = script(dir.path(), "q.py", "print('hello')\n");
    assert!(
        run_script("python3", &quiet, &[])
            .note
            .unwrap()
            .contains("no JSON")
    );
    // off
    assert_eq!(run(PeerMode::Off, &[]).note.as_deref(), Some("--peer off"));
}

#[test]
fn the_real_peer_runs_the_step_and_the_acting_search_where_torch_is_installed() {
    let has_torch = std::process::Command::new("python3")
        .args(["-c", "import torch"])
        .output()
        .is_ok_and(|o| o.status.success());
    let p = run(
        PeerMode::Auto,
        &args(&[
            "train",
            "--batch",
            "8",
            "--resolution",
            "16",
            "--steps",
            "2",
        ]),
    );
    if !has_torch {
        assert!(p.note.unwrap().contains("torch is not installed"));
        return;
    }
    let r = p.result.unwrap_or_else(|| panic!("{:?}", p.note));
    assert_eq!((r.what.as_str(), r.batch, r.samples), ("train", Some(8), 2));
    assert!(r.mean_ms > 0.0);
    let p = run(
        PeerMode::Auto,
        &args(&[
            "act",
            "--envs",
            "3",
            "--resolution",
            "16",
            "--repeats",
            "1",
            "--pso",
            "32,2",
        ]),
    );
    let r = p.result.unwrap_or_else(|| panic!("{:?}", p.note));
    assert_eq!(r.envs, Some(3));
    assert!(r.ms_per_action.unwrap() > 0.0);
}
