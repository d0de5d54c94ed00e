//! The git commit the package is built from, for the provenance it writes (Minari metadata):
//! `GRASPLAB_COMMIT` at build time, else `git rev-parse HEAD`, else "unknown".
fn main() {
    let commit = std::env::var("GRASPLAB_COMMIT").ok().or_else(|| {
        std::process::Command::new("git")
            .args(["rev-parse", "HEAD"])
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    });
    println!(
        "cargo:rustc-env=GRASPLAB_BUILD_COMMIT={}",
        commit.unwrap_or_else(|| "unknown".into())
    );
    println!("cargo:rerun-if-env-changed=GRASPLAB_COMMIT");
    // HEAD names a branch; its log changes with every commit and checkout
    println!("cargo:rerun-if-changed=../.git/HEAD");
    println!("cargo:rerun-if-changed=../.git/logs/HEAD");
}
