//! Episode videos: a rollout [`Recorder`] that keeps the wrist camera's frames of the first K
//! envs, and one animated GIF of them side by side. Each tile is framed grey while its
//! episode runs, then green (a grasp) or red (a failure) from its last frame on, which it
//! holds until the longest episode ends. With depth, each tile's depth image (grey, near is
//! dark) sits under its RGB image.

use super::AnySim;
use super::rollout::Recorder;
use crate::error::{Error, Result};

/// The frame border (pixels) and its colours.
const BORDER: usize = 2;
const RUNNING: [u8; 3] = [150, 150, 150];
const SUCCESS: [u8; 3] = [40, 190, 60];
const FAILURE: [u8; 3] = [220, 40, 40];
/// Frame time, in GIF units of 10 ms.
const DELAY: u16 = 40;
/// Tiles are drawn at this many pixels per camera pixel (the images are 32-64 pixels).
const SCALE: usize = 2;

/// The frames of the first `k` envs of a rollout ([N, 4, H, W] observations), for a GIF.
pub struct VideoRecorder {
    k: usize,
    res: usize,
    depth: bool,
    /// Per env, its observations (4 H W floats each) from the first step to its final frame.
    frames: Vec<Vec<Vec<f32>>>,
    /// Per env, its outcome once its episode ended.
    outcome: Vec<Option<bool>>,
}

impl VideoRecorder {
    /// Record envs 0..k of a simulator of image side `res`; `depth` adds their depth images.
    pub fn new(k: usize, res: usize, depth: bool) -> Result<Self> {
        Error::check("--video", (1..=64).contains(&k), k, "1..=64 episodes")?;
        Ok(VideoRecorder {
            k,
            res,
            depth,
            frames: vec![Vec::new(); k],
            outcome: vec![None; k],
        })
    }

    /// How many episodes ended in success and failure.
    pub fn outcomes(&self) -> (usize, usize) {
        let s = self.outcome.iter().filter(|o| **o == Some(true)).count();
        (
            s,
            self.outcome.iter().filter(|o| **o == Some(false)).count(),
        )
    }

    fn per_env(&self) -> usize {
        4 * self.res * self.res
    }

    /// The GIF's frames: (width, height, one RGB buffer per frame).
    pub fn tiles(&self) -> (usize, usize, Vec<Vec<u8>>) {
        let (res, hw) = (self.res, self.res * self.res);
        let side = res * SCALE;
        let tile_w = side + 2 * BORDER;
        let tile_h = side * if self.depth { 2 } else { 1 } + 2 * BORDER;
        let cols = (self.k as f64).sqrt().ceil() as usize;
        let rows = self.k.div_ceil(cols);
        let (w, h) = (cols * (tile_w + 1) + 1, rows * (tile_h + 1) + 1);
        let steps = self.frames.iter().map(Vec::len).max().unwrap_or(0);
        let mut out = Vec::with_capacity(steps);
        for t in 0..steps {
            let mut img = vec![255u8; w * h * 3];
            for (e, fr) in self.frames.iter().enumerate() {
                let Some(last) = fr.len().checked_sub(1) else {
                    continue;
                };
                let obs = &fr[t.min(last)];
                let border = match self.outcome[e] {
                    Some(true) if t >= last => SUCCESS,
                    Some(false) if t >= last => FAILURE,
                    _ => RUNNING,
                };
                let (ox, oy) = (1 + (e % cols) * (tile_w + 1), 1 + (e / cols) * (tile_h + 1));
                for y in 0..tile_h {
                    for x in 0..tile_w {
                        let (ix, iy) = (x as isize - BORDER as isize, y as isize - BORDER as isize);
                        let inside = ix >= 0
                            && iy >= 0
                            && (ix as usize) < side
                            && (iy as usize) < tile_h - 2 * BORDER;
                        let px = if inside {
                            let (ix, iy) = (ix as usize / SCALE, iy as usize / SCALE);
                            let v = |c: usize, row: usize| {
                                (obs[c * hw + row * res + ix].clamp(0.0, 1.0) * 255.0).round() as u8
                            };
                            if iy < res {
                                [v(0, iy), v(1, iy), v(2, iy)]
                            } else {
                                let d = v(3, iy - res);
                                [d, d, d]
                            }
                        } else {
                            border
                        };
                        let o = ((oy + y) * w + ox + x) * 3;
                        img[o..o + 3].copy_from_slice(&px);
                    }
                }
            }
            out.push(img);
        }
        (w, h, out)
    }

    /// The animated GIF of the recorded episodes (looping), with its (width, height).
    pub fn gif(&self) -> Result<((u32, u32), Vec<u8>)> {
        let (w, h, frames) = self.tiles();
        let bad = |e: gif::EncodingError| Error::Other(format!("GIF encoding: {e}"));
        let mut bytes = Vec::new();
        {
            let mut enc = gif::Encoder::new(&mut bytes, w as u16, h as u16, &[]).map_err(bad)?;
            enc.set_repeat(gif::Repeat::Infinite).map_err(bad)?;
            for rgb in &frames {
                let mut f = gif::Frame::from_rgb_speed(w as u16, h as u16, rgb, 10);
                f.delay = DELAY;
                enc.write_frame(&f).map_err(bad)?;
            }
        }
        Ok(((w as u32, h as u32), bytes))
    }
}

impl Recorder for VideoRecorder {
    fn before(&mut self, sim: &AnySim, _t: u32) -> Result<()> {
        let obs = sim.obs()?;
        let n = self.per_env();
        for e in 0..self.k {
            if self.outcome[e].is_none() {
                self.frames[e].push(obs[e * n..(e + 1) * n].to_vec());
            }
        }
        Ok(())
    }

    fn after(&mut self, sim: &AnySim, _t: u32, _actions: &[[f32; 4]]) -> Result<()> {
        let info = sim.info()?;
        if !(0..self.k).any(|e| self.outcome[e].is_none() && info[e].done != 0) {
            return Ok(());
        }
        let fin = sim.final_obs()?;
        let n = self.per_env();
        for e in 0..self.k {
            if self.outcome[e].is_none() && info[e].done != 0 {
                self.outcome[e] = Some(info[e].success != 0);
                self.frames[e].push(fin[e * n..(e + 1) * n].to_vec());
            }
        }
        Ok(())
    }

    fn all_done(&self) -> bool {
        false // the rest of the envs are evaluated to their end
    }
}
