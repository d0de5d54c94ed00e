//! Image augmentations shared by the learners: DrQ's random shift (pad by edge replication,
//! crop at a per-sample offset), with its offsets drawn from a counter-based stream so a
//! resumed run shifts exactly as an uninterrupted one; and QT-Opt's mirror of a transition
//! about the gripper's axes, a symmetry of the gripper-frame simulator.

use super::transfer::{upload, upload_as};
use crate::dataset::BatchTensors;
use burn::tensor::{Int, Tensor, TensorData};

/// DrQ-v2's random shift: pad each image by `pad` pixels (edge replication), then crop the
/// original size at an integer offset (dy, dx) in 0..=2 pad per sample. `obs` [B, C, H, W],
/// `shifts` [B] of (dy, dx) -> [B, C, H, W]. One gather on the device.
pub fn random_shift(obs: Tensor<4>, shifts: &[(usize, usize)], pad: usize) -> Tensor<4> {
    check_shifts(&obs, shifts, pad);
    if pad == 0 {
        return obs;
    }
    if let Some(y) = random_shift_flex(&obs, shifts, pad) {
        return y;
    }
    random_shift_ops(obs, shifts, pad)
}

/// [`random_shift`] as burn tensor ops (pad by concatenation, one gather): other backends,
/// and the reference of the flex path.
pub fn random_shift_ops(obs: Tensor<4>, shifts: &[(usize, usize)], pad: usize) -> Tensor<4> {
    check_shifts(&obs, shifts, pad);
    let [b, c, h, w] = obs.dims();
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
        for i in 0..h {
            for j in 0..w {
                idx.push(((i + dy) * wp + (j + dx)) as i64);
            }
        }
    }
    let idx = upload_as::<3, Int>(TensorData::new(idx, [b, 1, h * w]), &dev).expand([b, c, h * w]); // [B, C, H W]
    x.reshape([b, c, hp * wp])
        .gather(2, idx) // [B, C, H W]
        .reshape([b, c, h, w])
}

/// One shift per sample, each offset in 0..=2 pad (both paths index with them).
fn check_shifts(obs: &Tensor<4>, shifts: &[(usize, usize)], pad: usize) {
    assert_eq!(shifts.len(), obs.dims()[0], "one shift per sample");
    for &(dy, dx) in shifts {
        assert!(
            dy <= 2 * pad && dx <= 2 * pad,
            "shift ({dy}, {dx}) beyond 2 pad"
        );
    }
}

/// [`random_shift`] on an untracked flex f32 tensor: a copy per output row from the clamped
/// source row and columns, images in parallel. The same values as the gather (a copy either
/// way), without materialising the padded batch. `None` for other tensors.
fn random_shift_flex(obs: &Tensor<4>, shifts: &[(usize, usize)], pad: usize) -> Option<Tensor<4>> {
    use rayon::prelude::*;
    let p = obs
        .clone()
        .try_into_primitive::<burn::backend::Flex>()
        .ok()?;
    let x = super::conv::flex_f32(&p)?;
    let [b, c, h, w] = obs.dims();
    let src = x.storage::<f32>();
    // SAFETY: the images cover `out`, and each writes every element of its rows.
    let out = unsafe {
        super::conv::written(b * c * h * w, |out| {
            out.par_chunks_mut(c * h * w)
                .zip(src.par_chunks(c * h * w))
                .zip(shifts)
                .for_each(|((o, s), &(dy, dx))| {
                    // output column j reads source column clamp(j + dx - pad) into 0..w:
                    // columns ..a clamp to the first, a..e copy a run, e.. clamp to the last
                    let a = pad.saturating_sub(dx).min(w);
                    let e = (w + pad).saturating_sub(dx).clamp(a, w);
                    for ch in 0..c {
                        for i in 0..h {
                            let si = (i + dy).saturating_sub(pad).min(h - 1);
                            let srow = &s[(ch * h + si) * w..(ch * h + si + 1) * w];
                            let orow = &mut o[(ch * h + i) * w..(ch * h + i + 1) * w];
                            let (left, rest) = orow.split_at_mut(a);
                            let (mid, right) = rest.split_at_mut(e - a);
                            left.iter_mut().for_each(|v| _ = v.write(srow[0]));
                            let from = (a + dx).saturating_sub(pad).min(w);
                            for (v, x) in mid.iter_mut().zip(&srow[from..from + (e - a)]) {
                                v.write(*x);
                            }
                            right.iter_mut().for_each(|v| _ = v.write(srow[w - 1]));
                        }
                    }
                })
        })
    };
    Some(Tensor::from_primitive::<burn::backend::Flex>(
        super::conv::flex_vec(out, &[b, c, h, w]),
    ))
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
/// `b` with s and s' randomly shifted by up to `pad` pixels ([`TrainConfig::shift_pad`]),
/// independent shifts per sample and for s and s', keyed by (seed, iteration).
pub fn shift_batch(b: &BatchTensors, seed: u64, it: u64, pad: usize) -> BatchTensors {
    let [bs, _, _, _] = b.obs.dims();
    // tags 11 / 12: streams of their own (DrQ-v2's use 1 / 2 of a different key)
    let s = |x: &Tensor<4>, tag| random_shift(x.clone(), &shifts(seed, it, tag, bs, pad), pad);
    BatchTensors {
        obs: s(&b.obs, 11),           // [B, 4, H, W]
        next_obs: s(&b.next_obs, 12), // [B, 4, H, W]
        ..b.clone()
    }
}

/// The mirror of each sample of a batch ([`TrainConfig::mirror`]): bit 0 mirrors the
/// columns (the finger axis, dx), bit 1 the rows (dy); 0..4, uniform, from the stream of
/// (seed, iteration).
pub fn mirror_codes(seed: u64, it: u64, b: usize) -> Vec<u8> {
    let key = crate::rng::stream_key(seed ^ it.rotate_left(31), 13, 0x31f7);
    (0..b as u32)
        .map(|i| (crate::rng::draw_u32(key, i) % 4) as u8)
        .collect()
}

/// The action of a mirrored transition (CPU reference of [`mirror_batch`]'s): a column
/// mirror negates dx, a row mirror dy; a single mirror turns rotations the other way
/// (dphi negated), two mirrors are a half turn (dphi kept). dz never changes.
pub fn mirror_action(a: [f32; 4], code: u8) -> [f32; 4] {
    let sc = if code & 1 != 0 { -1.0 } else { 1.0 };
    let sr = if code & 2 != 0 { -1.0 } else { 1.0 };
    [a[0] * sc, a[1] * sr, a[2], a[3] * sc * sr]
}

/// The source pixel (row, col) of output pixel (i, j) of an `h` x `w` image under `code`
/// (CPU reference of [`mirror_batch`]'s gather; a mirror is its own inverse).
pub fn mirror_pixel(i: usize, j: usize, h: usize, w: usize, code: u8) -> (usize, usize) {
    let r = if code & 2 != 0 { h - 1 - i } else { i };
    let c = if code & 1 != 0 { w - 1 - j } else { j };
    (r, c)
}

/// `b` with each sample mirrored by its code ([`mirror_codes`]): s and s' by the same mirror
/// (one gather each on the device), the action by [`mirror_action`]'s signs.
pub fn mirror_batch(b: &BatchTensors, seed: u64, it: u64) -> BatchTensors {
    let [bs, c, h, w] = b.obs.dims();
    let dev = b.obs.device();
    let codes = mirror_codes(seed, it, bs);
    let mut idx = Vec::with_capacity(bs * h * w);
    let mut signs = Vec::with_capacity(bs * 4);
    for &code in &codes {
        for i in 0..h {
            for j in 0..w {
                let (r, c) = mirror_pixel(i, j, h, w, code);
                idx.push((r * w + c) as i64);
            }
        }
        signs.extend(mirror_action([1.0; 4], code));
    }
    let idx =
        upload_as::<3, Int>(TensorData::new(idx, [bs, 1, h * w]), &dev).expand([bs, c, h * w]); // [B, C, H W]
    let m = |x: &Tensor<4>| {
        x.clone()
            .reshape([bs, c, h * w])
            .gather(2, idx.clone()) // [B, C, H W]
            .reshape([bs, c, h, w])
    };
    let signs = upload::<2>(TensorData::new(signs, [bs, 4]), &dev); // [B, 4]
    BatchTensors {
        obs: m(&b.obs),                   // [B, 4, H, W]
        next_obs: m(&b.next_obs),         // [B, 4, H, W]
        action: b.action.clone() * signs, // [B, 4]
        ..b.clone()
    }
}
