//! The in-repository PyTorch peer (`benches/peer_torch.py`): `bench train` and `bench act`
//! run it in the same sitting, with the same shapes and thread count, and print grasplab's
//! time over its time. It is optional: without python3 or torch the benchmarks say why and
//! report no ratio.

use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Whether the benchmarks run the peer.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum PeerMode {
    /// Run it where `python3` imports torch (`GRASPLAB_PYTHON` names another interpreter).
    #[default]
    Auto,
    /// Do not run it.
    Off,
}

/// What the peer printed (`--json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PeerResult {
    pub peer: String,
    pub torch: String,
    pub threads: usize,
    pub what: String,
    pub resolution: usize,
    pub mean_ms: f64,
    pub median_ms: f64,
    pub samples: usize,
    #[serde(default)]
    pub batch: Option<usize>,
    #[serde(default)]
    pub envs: Option<usize>,
    #[serde(default)]
    pub ms_per_action: Option<f64>,
}

/// The peer's run, or why there is none.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Peer {
    pub result: Option<PeerResult>,
    /// Why no peer ran (off, no script, no torch, an error), else `None`.
    pub note: Option<String>,
}

impl Peer {
    fn none(note: impl Into<String>) -> Peer {
        Peer {
            result: None,
            note: Some(note.into()),
        }
    }
}

/// The script: `GRASPLAB_PEER_SCRIPT`, else `benches/peer_torch.py` of this source tree or of
/// the working directory.
fn script() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("GRASPLAB_PEER_SCRIPT") {
        return Some(PathBuf::from(p));
    }
    [
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("benches/peer_torch.py"),
        PathBuf::from("benches/peer_torch.py"),
    ]
    .into_iter()
    .find(|p| p.is_file())
}

/// Run the peer with `args` (after the script: `train ...` or `act ...`) and `--json`.
pub fn run(mode: PeerMode, args: &[String]) -> Peer {
    if mode == PeerMode::Off {
        return Peer::none("--peer off");
    }
    let Some(script) = script() else {
        return Peer::none("benches/peer_torch.py not found (set GRASPLAB_PEER_SCRIPT)");
    };
    let python = std::env::var("GRASPLAB_PYTHON").unwrap_or_else(|_| "python3".into());
    run_script(&python, &script, args)
}

/// Run `python script args --json` and read its last JSON line; exit status 3 means that
/// torch is not installed.
pub fn run_script(python: &str, script: &std::path::Path, args: &[String]) -> Peer {
    let out = match std::process::Command::new(python)
        .arg(script)
        .args(args)
        .arg("--json")
        .output()
    {
        Ok(o) => o,
        Err(e) => return Peer::none(format!("{python}: {e}")),
    };
    if out.status.code() == Some(3) {
        return Peer::none("torch is not installed for ".to_string() + python);
    }
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let last = err.lines().last().unwrap_or("").trim().to_string();
        return Peer::none(format!("the peer failed ({}): {last}", out.status));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    match text
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .map(serde_json::from_str::<PeerResult>)
    {
        Some(Ok(r)) => Peer {
            result: Some(r),
            note: None,
        },
        Some(Err(e)) => Peer::none(format!("the peer's JSON: {e}")),
        None => Peer::none("the peer printed no JSON"),
    }
}

/// Run the peer for a configuration it mirrors (the CPU path, PSO, the RGB additive-head
/// network), else a [`Peer`] that says why not. `args` are the script's command and shapes;
/// the thread count and the network's widths are added here.
pub fn run_mirrored(
    mode: PeerMode,
    on_cpu: bool,
    maximizer: super::maximizer::MaximizerKind,
    q: &super::qnet::QNetConfig,
    mut args: Vec<String>,
) -> Peer {
    use super::qnet::{Channels, Head};
    if !on_cpu {
        return Peer::none("the peer runs on the CPU; this is the wgpu device");
    }
    if maximizer != super::maximizer::MaximizerKind::Pso {
        return Peer::none("the peer searches with PSO only");
    }
    if q.channels != Channels::Rgb || q.head != Head::Additive {
        return Peer::none("the peer has the RGB, additive-head network only");
    }
    args.extend([
        "--threads".to_string(),
        rayon::current_num_threads().to_string(),
        "--widths".to_string(),
        list(&q.conv_widths),
        "--hidden".to_string(),
        list(&q.hidden),
    ]);
    run(mode, &args)
}

/// "a,b,c" of a list of numbers (the script's list arguments).
pub fn list(v: &[usize]) -> String {
    v.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(",")
}
