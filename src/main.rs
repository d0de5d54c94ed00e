//! The `grasplab` binary: parse, run (`grasplab::cli`), and map a library error to one
//! message and exit code 2.

use clap::Parser;
use grasplab::cli::{Cli, DeviceChoice, run};
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = Cli::parse();
    if matches!(cli.global.device, DeviceChoice::Cpu) && std::env::var_os("BURN_DEVICE").is_none() {
        // burn's ModuleOptimizer::load_record builds the Adam state on `Device::default()`,
        // which with the wgpu feature is a wgpu device: on the CPU path that would start a
        // Vulkan instance (lavapipe, or a GPU) just to hold tensors moved to flex at the
        // next step. Make flex the default. SAFETY: no other thread exists yet.
        unsafe { std::env::set_var("BURN_DEVICE", "flex") };
    }
    // Mesa's Vulkan drivers probe the Wayland window system when the instance is made, and
    // libwayland prints "XDG_RUNTIME_DIR is invalid or not set" (twice) on a headless
    // machine. A private runtime directory, removed at exit, keeps stderr for our own
    // messages; nothing is written there.
    let mut private_runtime = None;
    if std::env::var_os("XDG_RUNTIME_DIR").is_none_or(|d| !std::path::Path::new(&d).is_dir()) {
        let dir = std::env::temp_dir().join(format!("grasplab-runtime-{}", std::process::id()));
        if std::fs::create_dir_all(&dir).is_ok() {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
            // SAFETY: no other thread exists yet.
            unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
            private_runtime = Some(dir);
        }
    }
    let code = run(cli);
    if let Some(d) = private_runtime {
        let _ = std::fs::remove_dir(d);
    }
    match code {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}
