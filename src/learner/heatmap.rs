//! Q-value heatmaps (paper Figures 10-11): for chosen states of a dataset trajectory, Q over
//! a grid of (dx, dy) with dz and dphi fixed, scored in one batched head forward, drawn
//! beside the wrist-camera image.

use super::qnet::QNet;
use crate::dataset::DatasetReader;
use crate::error::{Error, Result};
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor, TensorData};
use std::path::Path;

/// Q [S, G, G] (row = dy from +1 down to -1, column = dx from -1 to +1) for the frames
/// `frames` [S, 4, H, W] at normalised timesteps `t` [S].
pub fn q_grid(
    net: &QNet,
    frames: Tensor<4>,
    t: Tensor<1>,
    grid: usize,
    dz: f32,
    dphi: f32,
    dev: &Device,
) -> Result<Vec<f32>> {
    let [s, _, _, _] = frames.dims();
    let mut acts = Vec::with_capacity(grid * grid * 4);
    for r in 0..grid {
        for c in 0..grid {
            let dx = -1.0 + 2.0 * c as f32 / (grid - 1) as f32;
            let dy = 1.0 - 2.0 * r as f32 / (grid - 1) as f32;
            acts.extend_from_slice(&[dx, dy, dz, dphi]);
        }
    }
    let a = Tensor::<3>::from_data(TensorData::new(acts, [1, grid * grid, 4]), dev).expand([
        s,
        grid * grid,
        4,
    ]);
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

/// Draw one row per state: camera image | Q heatmap. `images` [S, 4, H, W] in [0, 1].
pub fn draw(
    path: &Path,
    images: &[f32],
    res: usize,
    q: &[f32],
    grid: usize,
    labels: &[String],
) -> Result<()> {
    use plotters::prelude::*;
    let s = labels.len();
    let cell = 4usize;
    let side = (res * cell).max(grid * 6);
    let (w, h) = (
        (2 * side + 60).max(720) as u32,
        (s * (side + 30) + 10) as u32,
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
        root.draw(&Text::new(
            format!("right: Q over world-frame dx (right), dy (up); the camera image turns with the gripper. Q {qmin:.3} (dark) .. {qmax:.3} (bright)"),
            (10, h as i32 - 14),
            ("sans-serif", 12),
        ))
        .map_err(|e| err(e.to_string()))?;
        root.present().map_err(|e| err(e.to_string()))?;
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// Frames and normalised timesteps of the first trajectory of shard 0 longer than the
/// largest requested step (or the longest one), at `steps`.
pub fn trajectory_states(
    data: &DatasetReader,
    steps: &[usize],
    t_max: f32,
) -> (Vec<f32>, Vec<f32>, Vec<usize>) {
    let res = data.resolution as usize;
    let per = 4 * res * res;
    let want = steps.iter().copied().max().unwrap_or(0) + 1;
    let n = data
        .manifest
        .shards
        .first()
        .map_or(0, |s| s.trajectories as usize);
    let mut pick = 0;
    for k in 0..n {
        if data.trajectory_frames(0, k).len() / per > want {
            pick = k;
            break;
        }
    }
    let f = data.trajectory_frames(0, pick);
    let len = f.len() / per;
    let mut frames = Vec::new();
    let mut ts = Vec::new();
    let mut used = Vec::new();
    for &s in steps {
        let s = s.min(len - 1);
        frames.extend_from_slice(&f[s * per..(s + 1) * per]);
        ts.push(s as f32 / t_max);
        used.push(s);
    }
    (frames, ts, used)
}
