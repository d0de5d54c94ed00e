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
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}
