//! Q-value heatmaps (paper Figures 10-11): for chosen states of a dataset trajectory, Q over
//! a grid of (dx, dy) with dz and dphi fixed per state (given, or the greedy action's), scored
//! in one batched head forward, drawn beside the wrist-camera image.

use super::qnet::QNet;
use crate::dataset::DatasetReader;
use crate::error::{Error, Result};
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor, TensorData};
use std::path::Path;

/// Q [S, G, G] (row = dy from +1 down to -1, column = dx from -1 to +1) for the frames
/// `frames` [S, 4, H, W] at normalised timesteps `t` [S], state s at `slices[s]` = (dz, dphi).
pub fn q_grid(
    net: &QNet,
    frames: Tensor<4>,
    t: Tensor<1>,
    grid: usize,
    slices: &[(f32, f32)],
    dev: &Device,
) -> Result<Vec<f32>> {
    let [s, _, _, _] = frames.dims();
    if slices.len() != s {
        return Err(Error::Other(format!(
            "{} (dz, dphi) slices for {s} states",
            slices.len()
        )));
    }
    let mut acts = Vec::with_capacity(s * grid * grid * 4);
    for &(dz, dphi) in slices {
        for r in 0..grid {
            for c in 0..grid {
                let dx = -1.0 + 2.0 * c as f32 / (grid - 1) as f32;
                let dy = 1.0 - 2.0 * r as f32 / (grid - 1) as f32;
                acts.extend_from_slice(&[dx, dy, dz, dphi]);
            }
        }
    }
    let a = Tensor::<3>::from_data(TensorData::new(acts, [s, grid * grid, 4]), dev);
    let enc = net.encode(frames, t); // [S, H1]
    sigmoid(net.head(enc, a)) // [S, G*G]
        .into_data()
        .try_into_vec::<f32>()
        .map_err(|e| Error::Other(format!("{e:?}")))
}

fn colour(v: f32) -> plotters::style::RGBColor {
    // dark blue -> yellow ("brightness = value" as the paper's figures)
    let v = v.clamp(0.0, 1.0);
    let r = (255.0 * v.powf(0.8)) as u8;
    let g = (255.0 * v) as u8;
    let b = (255.0 * (0.5 - 0.5 * v).max(0.0) + 40.0 * (1.0 - v)) as u8;
    plotters::style::RGBColor(r, g, b)
}

/// Where `heatmap --out OUT` writes: OUT itself when it ends in `.png`, else the file
/// `heatmap.png` in the directory OUT (created).
pub fn output_png(out: &Path) -> Result<std::path::PathBuf> {
    if out
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"))
    {
        if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
            crate::io::ensure_dir(parent)?;
        }
        Ok(out.to_path_buf())
    } else {
        crate::io::ensure_dir(out)?;
        Ok(out.join("heatmap.png"))
    }
}

/// Draw one row per state: camera image | Q heatmap, and a colour bar of Q on the right.
/// `images` [S, 4, H, W] in [0, 1]; `frame` names the action frame of dx, dy.
#[allow(clippy::too_many_arguments)]
pub fn draw(
    path: &Path,
    images: &[f32],
    res: usize,
    q: &[f32],
    grid: usize,
    labels: &[String],
    frame: crate::config::ActionFrame,
) -> Result<()> {
    use plotters::prelude::*;
    let s = labels.len();
    let cell = 4usize;
    let side = (res * cell).max(grid * 6);
    let bar_x = (2 * side + 60) as i32; // the colour bar, right of the heatmaps
    let (w, h) = (
        (2 * side + 160).max(720) as u32,
        (s * (side + 30) + 30) as u32,
    );
    let err = |e: String| Error::Image {
        path: path.to_path_buf(),
        message: e,
    };
    let tmp = path.with_extension("tmp.png");
    {
        let root = BitMapBackend::new(&tmp, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let hw = res * res;
        let (qmin, qmax) = q
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        for (k, label) in labels.iter().enumerate() {
            let y0 = (k * (side + 30) + 25) as i32;
            root.draw(&Text::new(label.clone(), (10, y0 - 20), ("sans-serif", 16)))
                .map_err(|e| err(e.to_string()))?;
            let px = side / res;
            for r in 0..res {
                for c in 0..res {
                    let i = k * 4 * hw + r * res + c;
                    let col = RGBColor(
                        (images[i] * 255.0) as u8,
                        (images[i + hw] * 255.0) as u8,
                        (images[i + 2 * hw] * 255.0) as u8,
                    );
                    let (x, y) = (10 + (c * px) as i32, y0 + (r * px) as i32);
                    root.draw(&Rectangle::new(
                        [(x, y), (x + px as i32, y + px as i32)],
                        col.filled(),
                    ))
                    .map_err(|e| err(e.to_string()))?;
                }
            }
            let gx = side / grid;
            for r in 0..grid {
                for c in 0..grid {
                    let v = q[k * grid * grid + r * grid + c];
                    let n = if qmax > qmin {
                        (v - qmin) / (qmax - qmin)
                    } else {
                        0.5
                    };
                    let (x, y) = ((side + 40 + c * gx) as i32, y0 + (r * gx) as i32);
                    root.draw(&Rectangle::new(
                        [(x, y), (x + gx as i32, y + gx as i32)],
                        colour(n).filled(),
                    ))
                    .map_err(|e| err(e.to_string()))?;
                }
            }
        }
        // colour bar: Q from qmin (bottom) to qmax (top), five labelled ticks
        let (bar_top, bar_h) = (25i32, (side as i32).max(60));
        for y in 0..bar_h {
            let n = 1.0 - y as f32 / (bar_h - 1) as f32;
            root.draw(&Rectangle::new(
                [(bar_x, bar_top + y), (bar_x + 16, bar_top + y + 1)],
                colour(n).filled(),
            ))
            .map_err(|e| err(e.to_string()))?;
        }
        for k in 0..5 {
            let n = k as f32 / 4.0;
            let y = bar_top + ((1.0 - n) * (bar_h - 1) as f32) as i32;
            root.draw(&Text::new(
                format!("{:.3}", qmin + n * (qmax - qmin)),
                (bar_x + 20, y - 6),
                ("sans-serif", 12),
            ))
            .map_err(|e| err(e.to_string()))?;
        }
        root.draw(&Text::new("Q", (bar_x, bar_top - 16), ("sans-serif", 14)))
            .map_err(|e| err(e.to_string()))?;
        let axes = match frame {
            crate::config::ActionFrame::World => {
                "world-frame dx (right), dy (up); the camera image turns with the gripper"
            }
            crate::config::ActionFrame::Gripper => "gripper-frame dx (image right), dy (image up)",
        };
        root.draw(&Text::new(
            format!("right: Q over {axes}"),
            (10, h as i32 - 14),
            ("sans-serif", 12),
        ))
        .map_err(|e| err(e.to_string()))?;
        root.present().map_err(|e| err(e.to_string()))?;
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// The states [`trajectory_states`] picked.
pub struct TrajectoryStates {
    /// [S, 4, H, W] flattened.
    pub frames: Vec<f32>,
    /// [S] normalised timesteps.
    pub t: Vec<f32>,
    /// The steps drawn (0-based).
    pub steps: Vec<usize>,
    /// The trajectory's index in the first shard.
    pub trajectory: usize,
}

/// Frames and normalised timesteps of the first trajectory of shard 0 longer than the
/// largest requested step (or the longest one), at `steps`.
pub fn trajectory_states(
    data: &DatasetReader,
    steps: &[usize],
    t_max: f32,
) -> Result<TrajectoryStates> {
    let res = data.resolution as usize;
    let per = 4 * res * res;
    let want = steps.iter().copied().max().unwrap_or(0) + 1;
    let n = data
        .manifest
        .shards
        .first()
        .map_or(0, |s| s.trajectories as usize);
    // the first trajectory of the first shard that has every asked-for step
    // (its frames: one per step plus the final observation)
    let mut pick = None;
    let mut longest = 0;
    for k in 0..n {
        let frames = data.trajectory_frames(0, k).len() / per;
        longest = longest.max(frames.saturating_sub(1));
        if frames > want {
            pick = Some(k);
            break;
        }
    }
    let Some(pick) = pick else {
        return Err(Error::invalid(
            "steps",
            format!("{steps:?}"),
            &format!(
                "0..{longest} (0-based steps; the longest trajectory of the first shard has {longest} steps)"
            ),
        ));
    };
    let f = data.trajectory_frames(0, pick);
    let mut frames = Vec::new();
    let mut ts = Vec::new();
    let mut used = Vec::new();
    for &s in steps {
        frames.extend_from_slice(&f[s * per..(s + 1) * per]);
        ts.push(s as f32 / t_max);
        used.push(s);
    }
    Ok(TrajectoryStates {
        frames,
        t: ts,
        steps: used,
        trajectory: pick,
    })
}
