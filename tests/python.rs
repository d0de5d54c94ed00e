//! The Python package (python/): installed with pip exactly as a user installs it (maturin
//! builds the simulator part of the crate, without the learner), then its pytest suite runs
//! against the grasplab binary of this build (python/tests/test_grasplab.py: Gymnasium's
//! checks, the same episodes as `grasplab collect` on the CPU and on the GPU, a
//! random-policy loop's rate, the errors of bad arguments; python/tests/test_minari.py: the
//! Minari export read back by minari; the numpy forward pass of exported weights).
//!
//! It needs python3 with pip, maturin, gymnasium, pytest, numpy and safetensors: skipped
//! with a note without them on a developer's machine, a failure under CI (`.ci/run`
//! installs them).

use std::path::Path;
use std::process::Command;

#[test]
fn the_python_package_installs_and_passes_its_tests() {
    let ci = std::env::var("CI").as_deref() == Ok("true");
    let probe = Command::new("python3")
        .args([
            "-c",
            "import pip, maturin, gymnasium, pytest, numpy, safetensors, minari, pyarrow, PIL",
        ])
        .output();
    if !probe.as_ref().is_ok_and(|o| o.status.success()) {
        let why = probe.map_or_else(
            |e| e.to_string(),
            |o| String::from_utf8_lossy(&o.stderr).into_owned(),
        );
        assert!(
            !ci,
            "CI must provide python3 with the package's tools: {why}"
        );
        eprintln!("Python package test skipped (python3 lacks its tools): {why}");
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // a target folder of its own: the cargo running this test holds the lock on its own
    let target = std::env::var_os("CARGO_TARGET_DIR").map_or_else(
        || root.join("target").join("python"),
        |t| Path::new(&t).with_extension("python"),
    );
    let install = Command::new("python3")
        .args([
            "-m",
            "pip",
            "install",
            "-q",
            "--no-build-isolation",
            "--no-deps",
            "--force-reinstall",
            "./python",
        ])
        .current_dir(root)
        .env("CARGO_TARGET_DIR", &target)
        .output()
        .expect("run pip");
    assert!(
        install.status.success(),
        "pip install ./python failed:\n{}\n{}",
        String::from_utf8_lossy(&install.stdout),
        String::from_utf8_lossy(&install.stderr)
    );
    let tests = Command::new("python3")
        .args(["-m", "pytest", "-q", "-s", "python/tests"])
        .current_dir(root)
        .env("GRASPLAB_BIN", env!("CARGO_BIN_EXE_grasplab"))
        .output()
        .expect("run pytest");
    let out = String::from_utf8_lossy(&tests.stdout);
    println!("{out}");
    assert!(
        tests.status.success(),
        "the Python tests failed:\n{out}\n{}",
        String::from_utf8_lossy(&tests.stderr)
    );
}
