//! Output files: written under a temporary name and renamed when complete, so an
//! interrupted or failed command never leaves a partial file behind.

use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

fn tmp_name(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(format!(".{}.tmp", std::process::id()));
    PathBuf::from(s)
}

/// Write `bytes` to `path` atomically (temp file + rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = tmp_name(path);
    std::fs::write(&tmp, bytes).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(&tmp, e)
    })?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// `v` as pretty JSON in `dir/name`, creating `dir`; written whole or not at all (a
/// benchmark's or the quickstart's `--record`).
pub fn write_json_in<T: serde::Serialize>(dir: &Path, name: &str, v: &T) -> Result<()> {
    ensure_dir(dir)?;
    let json = serde_json::to_string_pretty(v).map_err(|e| Error::Other(e.to_string()))?;
    write_atomic(&dir.join(name), format!("{json}\n").as_bytes())
}

/// A `--record FILE` path: refused unless it names a .json file (checked before any work).
pub fn check_record_path(p: &Path) -> Result<()> {
    if p.extension().is_some_and(|e| e == "json") && p.file_name().is_some() {
        Ok(())
    } else {
        Err(Error::Other(format!(
            "--record {}: a record is a .json file",
            p.display()
        )))
    }
}

/// `v` as pretty JSON in the file `p` (its folder made), atomically.
pub fn write_json_file<T: serde::Serialize>(p: &Path, v: &T) -> Result<()> {
    let dir = p.parent().filter(|d| !d.as_os_str().is_empty());
    let name = p.file_name().map(|n| n.to_string_lossy().to_string());
    write_json_in(
        dir.unwrap_or(Path::new(".")),
        name.as_deref().unwrap_or("record.json"),
        v,
    )
}

/// Encode an 8-bit RGB (channels = 3) or grey (channels = 1) PNG, atomically.
pub fn write_png(path: &Path, width: u32, height: u32, channels: u32, data: &[u8]) -> Result<()> {
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, width, height);
        enc.set_color(if channels == 3 {
            png::ColorType::Rgb
        } else {
            png::ColorType::Grayscale
        });
        enc.set_depth(png::BitDepth::Eight);
        let img = |e: png::EncodingError| Error::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let mut w = enc.write_header().map_err(img)?;
        w.write_image_data(data).map_err(img)?;
    }
    write_atomic(path, &bytes)
}

/// Create an output directory (parents too).
pub fn ensure_dir(path: &Path) -> Result<()> {
    std::fs::create_dir_all(path).map_err(|e| Error::io(path, e))
}

/// Tile observations [N, 4, H, W] into an RGB grid and a depth grid (8-bit), `cols` wide,
/// with a 2-pixel separator. Returns (width, height, rgb, depth).
pub fn obs_grid(obs: &[f32], n: usize, res: usize, cols: usize) -> (u32, u32, Vec<u8>, Vec<u8>) {
    let cols = cols.min(n).max(1);
    let rows = n.div_ceil(cols);
    let pad = 2;
    let w = cols * (res + pad) + pad;
    let h = rows * (res + pad) + pad;
    let mut rgb = vec![255u8; w * h * 3];
    let mut depth = vec![255u8; w * h];
    let hw = res * res;
    for e in 0..n {
        let ox = pad + (e % cols) * (res + pad);
        let oy = pad + (e / cols) * (res + pad);
        let base = e * 4 * hw;
        for y in 0..res {
            for x in 0..res {
                let i = y * res + x;
                let o = (oy + y) * w + ox + x;
                for c in 0..3 {
                    rgb[o * 3 + c] = (obs[base + c * hw + i].clamp(0.0, 1.0) * 255.0).round() as u8;
                }
                depth[o] = (obs[base + 3 * hw + i].clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
    }
    (w as u32, h as u32, rgb, depth)
}

/// A progress bar counting `unit` with rate and ETA, or a hidden one when `show` is false.
pub fn progress_bar(total: u64, unit: &str, show: bool) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let pb = indicatif::ProgressBar::new(total);
    pb.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{bar:30}} {{pos}}/{{len}} {unit}, {{per_sec}}, ETA {{eta}} {{msg}}"
        ))
        .expect("template"),
    );
    pb
}

/// The commit this process runs in: `GRASPLAB_COMMIT` if set, else `git rev-parse HEAD` of
/// the working directory with `+dirty` where tracked files have uncommitted changes, else
/// "unknown". Recorded in run.json and in experiment records.
pub fn git_commit() -> String {
    if let Ok(c) = std::env::var("GRASPLAB_COMMIT") {
        return c;
    }
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match git(&["rev-parse", "HEAD"]) {
        Some(h) => {
            let dirty = git(&["status", "--porcelain", "--untracked-files=no"])
                .is_some_and(|s| !s.is_empty());
            if dirty { format!("{h}+dirty") } else { h }
        }
        None => "unknown".into(),
    }
}
