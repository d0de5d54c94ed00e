//! Image augmentations shared by the learners: DrQ's random shift (pad by edge replication,
//! crop at a per-sample offset), with its offsets drawn from a counter-based stream so a
//! resumed run shifts exactly as an uninterrupted one.

use burn::tensor::{Int, Tensor, TensorData};

/// DrQ-v2's random shift: pad each image by `pad` pixels (edge replication), then crop the
/// original size at an integer offset (dy, dx) in 0..=2 pad per sample. `obs` [B, C, H, W],
/// `shifts` [B] of (dy, dx) -> [B, C, H, W]. One gather on the device.
pub fn random_shift(obs: Tensor<4>, shifts: &[(usize, usize)], pad: usize) -> Tensor<4> {
    let [b, c, h, w] = obs.dims();
    assert_eq!(shifts.len(), b, "one shift per sample");
    if pad == 0 {
        return obs;
    }
    let dev = obs.device();
    // edge-replicating pad: columns, then rows
    let left = obs.clone().narrow(3, 0, 1).repeat_dim(3, pad);
    let right = obs.clone().narrow(3, w - 1, 1).repeat_dim(3, pad);
    let x = Tensor::cat(vec![left, obs, right], 3); // [B, C, H, W + 2p]
    let wp = w + 2 * pad;
    let top = x.clone().narrow(2, 0, 1).repeat_dim(2, pad);
    let bottom = x.clone().narrow(2, h - 1, 1).repeat_dim(2, pad);
    let x = Tensor::cat(vec![top, x, bottom], 2); // [B, C, H + 2p, W + 2p]
    let hp = h + 2 * pad;
    // flat source index of every output pixel, per sample
    let mut idx = Vec::with_capacity(b * h * w);
    for &(dy, dx) in shifts {
        assert!(
            dy <= 2 * pad && dx <= 2 * pad,
            "shift ({dy}, {dx}) beyond 2 pad"
        );
        for i in 0..h {
            for j in 0..w {
                idx.push(((i + dy) * wp + (j + dx)) as i64);
            }
        }
    }
    let idx = Tensor::<3, Int>::from_data(TensorData::new(idx, [b, 1, h * w]), &dev).expand([
        b,
        c,
        h * w,
    ]); // [B, C, H W]
    x.reshape([b, c, hp * wp])
        .gather(2, idx) // [B, C, H W]
        .reshape([b, c, h, w])
}

/// Per-sample random-shift offsets in 0..=2 pad from the stream of (seed, iteration, tag).
pub fn shifts(seed: u64, it: u64, tag: u32, b: usize, pad: usize) -> Vec<(usize, usize)> {
    let key = crate::rng::stream_key(seed ^ it.rotate_left(29), tag, 0x5a1f);
    let m = (2 * pad + 1) as u32;
    (0..b as u32)
        .map(|i| {
            (
                (crate::rng::draw_u32(key, 2 * i) % m) as usize,
                (crate::rng::draw_u32(key, 2 * i + 1) % m) as usize,
            )
        })
        .collect()
}
