//! Training-mode BatchNorm fused with the ReLU that follows it, with a forward and backward
//! of its own on burn's `flex` backend (one custom autodiff op, like [`super::conv`]).
//!
//! burn 0.22.1's generic `batch_norm_train` and its backward reduce over [C, B H W] views made
//! by `swap_dims` + `reshape`, which flex materialises as full transposed copies, and then runs
//! about a dozen element-wise passes; at [256, 32, 32, 32] that is 130 ms per forward and
//! backward on the 2-core CI machine. Here:
//!
//! forward   mean_c, var_c over (B, H, W) (biased, as burn), in f64, parallel over channels;
//!           y = relu((x - mean_c) / sqrt(var_c + eps) gamma_c + beta_c), parallel over images
//! backward  g = dy * [y > 0]; x^ = (x - mean) / sqrt(var + eps);
//!           dbeta_c = sum g, dgamma_c = sum g x^,
//!           dx = gamma_c / sqrt(var_c + eps) (g - dbeta_c / N - x^ dgamma_c / N)
//!
//! Every sum runs over one channel in a fixed order, so results do not depend on the thread
//! count. On other backends [`batch_norm_act_train`] is burn's `batch_norm_train` + relu.

use super::Isa;
use super::conv::{flex_f32, flex_vec, written};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex, TensorMetadata};
use burn::tensor::Tensor;
use rayon::prelude::*;

/// Layout of one BatchNorm input: [batch, channels, spatial] (spatial = H W).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BnShape {
    pub batch: usize,
    pub channels: usize,
    pub spatial: usize,
}

impl BnShape {
    fn n(&self) -> usize {
        self.batch * self.spatial
    }
    fn len(&self) -> usize {
        self.batch * self.channels * self.spatial
    }
    /// The run of channel `c` in image `b`.
    fn run(&self, b: usize, c: usize) -> std::ops::Range<usize> {
        let s = (b * self.channels + c) * self.spatial;
        s..s + self.spatial
    }
}

/// Channels whose sums run side by side in one task: each channel's sum is one dependent
/// chain of f64 adds (4 cycles each), so one channel at a time leaves the adders idle, and
/// eight independent chains fill them. Every channel's own order is unchanged, so the
/// results are the same bits as one channel at a time, for any thread count.
const LANES: usize = 8;

/// The channel groups `c0 .. c0 + len` of [`LANES`] channels (the last one shorter).
fn groups(channels: usize) -> Vec<(usize, usize)> {
    (0..channels)
        .step_by(LANES)
        .map(|c0| (c0, LANES.min(channels - c0)))
        .collect()
}

/// Runs `f::<LANES>` on a full group and `f::<1>` on each channel of a short one.
fn per_group<T: Send>(
    channels: usize,
    full: impl Fn(usize) -> Vec<T> + Sync,
    one: impl Fn(usize) -> Vec<T> + Sync,
) -> Vec<T> {
    groups(channels)
        .into_par_iter()
        .map(|(c0, len)| {
            if len == LANES {
                full(c0)
            } else {
                (c0..c0 + len).flat_map(&one).collect()
            }
        })
        .collect::<Vec<Vec<T>>>()
        .into_iter()
        .flatten()
        .collect()
}

/// Positions per transposed tile of [`tile`].
const TILE: usize = 16;

/// `t[j][l] = runs[l][j0 + j]` for j < n (n <= [`TILE`]): the L channels' runs turned into
/// rows of L lanes, so that the sums after it keep one channel per vector lane (each
/// channel's chain in its own order) instead of gathering eight strided scalars per
/// position.
#[allow(clippy::needless_range_loop)] // l and j index both sides
#[inline(always)]
fn tile<const L: usize>(runs: &[&[f32]; L], j0: usize, n: usize) -> [[f32; L]; TILE] {
    let mut t = [[0.0f32; L]; TILE];
    for l in 0..L {
        let r = &runs[l][j0..j0 + n];
        for j in 0..n {
            t[j][l] = r[j];
        }
    }
    t
}

/// [`tile`] of the masked gradient g = [`masked`](relu, y, dy).
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn tile_masked<const L: usize>(
    y: &[&[f32]; L],
    dy: &[&[f32]; L],
    relu: bool,
    j0: usize,
    n: usize,
) -> [[f32; L]; TILE] {
    let mut t = [[0.0f32; L]; TILE];
    for l in 0..L {
        let (yr, dr) = (&y[l][j0..j0 + n], &dy[l][j0..j0 + n]);
        for j in 0..n {
            t[j][l] = masked(relu, yr[j], dr[j]);
        }
    }
    t
}

/// The tiles `j0 .. j0 + n` of a run of `spatial` positions.
fn tiles(spatial: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..spatial)
        .step_by(TILE)
        .map(move |j0| (j0, TILE.min(spatial - j0)))
}

/// Per channel of `c0 .. c0 + L`: the sum over images of each image's sum of `term(l, v)`
/// over its run (f64, each channel in its own order).
#[allow(clippy::needless_range_loop)] // l steps the L lanes in lockstep
#[inline(always)]
fn run_sums<const L: usize>(
    x: &[f32],
    s: &BnShape,
    c0: usize,
    term: impl Fn(usize, f32) -> f64,
) -> [f64; L] {
    let mut sum = [0.0f64; L];
    for b in 0..s.batch {
        let runs: [&[f32]; L] = std::array::from_fn(|l| &x[s.run(b, c0 + l)]);
        let mut part = [0.0f64; L];
        for (j0, n) in tiles(s.spatial) {
            for row in &tile(&runs, j0, n)[..n] {
                for l in 0..L {
                    part[l] += term(l, row[l]);
                }
            }
        }
        for l in 0..L {
            sum[l] += part[l];
        }
    }
    sum
}

/// Mean and biased variance of channels `c0 .. c0 + L`.
#[inline(always)]
fn stats_group<const L: usize>(x: &[f32], s: &BnShape, c0: usize) -> Vec<(f32, f32)> {
    let n = s.n() as f64;
    let sum = run_sums::<L>(x, s, c0, |_, v| v as f64);
    let mean: [f64; L] = std::array::from_fn(|l| sum[l] / n);
    let sq = run_sums::<L>(x, s, c0, |l, v| {
        let d = v as f64 - mean[l];
        d * d
    });
    (0..L)
        .map(|l| (mean[l] as f32, (sq[l] / n) as f32))
        .collect()
}

/// [`stats_group`] of a full group, in the build `isa` names (which the CPU must run).
fn stats_full(isa: Isa, x: &[f32], s: &BnShape, c0: usize) -> Vec<(f32, f32)> {
    #[cfg(target_arch = "x86_64")]
    match isa {
        // SAFETY: `isa` comes from Isa::detect (or a test that checked it).
        Isa::Avx512 => return unsafe { stats_avx512(x, s, c0) },
        Isa::Avx2 => return unsafe { stats_avx2(x, s, c0) },
        Isa::Plain => {}
    }
    let _ = isa;
    stats_group::<LANES>(x, s, c0)
}

/// [`stats_group`] compiled for AVX2 (the eight f64 lanes in two vectors).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn stats_avx2(x: &[f32], s: &BnShape, c0: usize) -> Vec<(f32, f32)> {
    stats_group::<LANES>(x, s, c0)
}

/// [`stats_group`] compiled for AVX-512F (the eight f64 lanes in one vector).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn stats_avx512(x: &[f32], s: &BnShape, c0: usize) -> Vec<(f32, f32)> {
    stats_group::<LANES>(x, s, c0)
}

/// Per-channel mean and biased variance, accumulated in f64.
fn stats(x: &[f32], s: &BnShape) -> (Vec<f32>, Vec<f32>) {
    stats_on(Isa::detect(), x, s)
}

/// [`stats`] in the build `isa`.
fn stats_on(isa: Isa, x: &[f32], s: &BnShape) -> (Vec<f32>, Vec<f32>) {
    per_group(
        s.channels,
        |c0| stats_full(isa, x, s, c0),
        |c| stats_group::<1>(x, s, c),
    )
    .into_iter()
    .unzip()
}

/// `dy`, or +0 where the ReLU was off (`relu` and `y <= 0`), without a branch: the mask
/// follows the sign of the activations, which a branch predictor cannot learn.
#[inline(always)]
fn masked(relu: bool, y: f32, dy: f32) -> f32 {
    let off = relu && y <= 0.0;
    f32::from_bits(dy.to_bits() & 0u32.wrapping_sub(!off as u32))
}

/// What the backward's sums read: x, y (the ReLU mask), dy, the forward's mean and
/// 1 / sqrt(var + eps) per channel.
#[derive(Clone, Copy)]
struct GradIn<'a> {
    x: &'a [f32],
    y: &'a [f32],
    dy: &'a [f32],
    mean: &'a [f32],
    inv: &'a [f64],
    relu: bool,
    s: &'a BnShape,
}

/// (dbeta, dgamma) of channels `c0 .. c0 + L`: sum g and sum g x^ in f64, element by
/// element in (image, position) order.
#[allow(clippy::needless_range_loop)] // l steps the L lanes in lockstep
#[inline(always)]
fn grad_sums_group<const L: usize>(g: GradIn, c0: usize) -> Vec<(f64, f64)> {
    let s = g.s;
    let m: [f64; L] = std::array::from_fn(|l| g.mean[c0 + l] as f64);
    let iv: [f64; L] = std::array::from_fn(|l| g.inv[c0 + l]);
    let (mut sg, mut sgx) = ([0.0f64; L], [0.0f64; L]);
    for b in 0..s.batch {
        let xr: [&[f32]; L] = std::array::from_fn(|l| &g.x[s.run(b, c0 + l)]);
        let yr: [&[f32]; L] = std::array::from_fn(|l| &g.y[s.run(b, c0 + l)]);
        let dr: [&[f32]; L] = std::array::from_fn(|l| &g.dy[s.run(b, c0 + l)]);
        for (j0, n) in tiles(s.spatial) {
            let gt = tile_masked(&yr, &dr, g.relu, j0, n);
            let xt = tile(&xr, j0, n);
            for (gr, xrow) in gt[..n].iter().zip(&xt[..n]) {
                for l in 0..L {
                    let gi = gr[l] as f64;
                    sg[l] += gi;
                    sgx[l] += gi * (xrow[l] as f64 - m[l]) * iv[l];
                }
            }
        }
    }
    (0..L).map(|l| (sg[l], sgx[l])).collect()
}

/// [`grad_sums_group`] of a full group, in the build `isa` names.
fn grad_sums_full(isa: Isa, g: GradIn, c0: usize) -> Vec<(f64, f64)> {
    #[cfg(target_arch = "x86_64")]
    match isa {
        // SAFETY: `isa` comes from Isa::detect (or a test that checked it).
        Isa::Avx512 => return unsafe { grad_sums_avx512(g, c0) },
        Isa::Avx2 => return unsafe { grad_sums_avx2(g, c0) },
        Isa::Plain => {}
    }
    let _ = isa;
    grad_sums_group::<LANES>(g, c0)
}

/// [`grad_sums_group`] compiled for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn grad_sums_avx2(g: GradIn, c0: usize) -> Vec<(f64, f64)> {
    grad_sums_group::<LANES>(g, c0)
}

/// [`grad_sums_group`] compiled for AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn grad_sums_avx512(g: GradIn, c0: usize) -> Vec<(f64, f64)> {
    grad_sums_group::<LANES>(g, c0)
}

/// (dbeta, dgamma) per channel, in the build `isa`.
fn grad_sums(isa: Isa, g: GradIn) -> Vec<(f64, f64)> {
    per_group(
        g.s.channels,
        |c0| grad_sums_full(isa, g, c0),
        |c| grad_sums_group::<1>(g, c),
    )
}

/// Forward: x [B, C, S] -> (y, mean [C], var [C]).
pub fn forward(
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f64,
    relu: bool,
    s: &BnShape,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    assert_eq!(x.len(), s.len(), "batchnorm: input size");
    assert!(
        gamma.len() == s.channels && beta.len() == s.channels,
        "batchnorm: parameters"
    );
    let (mean, var) = stats(x, s);
    // y = x a_c + b_c, a_c = gamma / sqrt(var + eps), b_c = beta - mean a_c
    let a: Vec<f32> = (0..s.channels)
        .map(|c| (gamma[c] as f64 / (var[c] as f64 + eps).sqrt()) as f32)
        .collect();
    let bias: Vec<f32> = (0..s.channels).map(|c| beta[c] - mean[c] * a[c]).collect();
    let img = s.channels * s.spatial;
    // SAFETY: the images cover y, and each image's channels cover it.
    let y = unsafe {
        written(s.len(), |y| {
            y.par_chunks_mut(img)
                .zip(x.par_chunks(img))
                .for_each(|(yi, xi)| {
                    for c in 0..s.channels {
                        let r = c * s.spatial..(c + 1) * s.spatial;
                        let (ac, bc) = (a[c], bias[c]);
                        for (d, &v) in yi[r.clone()].iter_mut().zip(&xi[r]) {
                            let z = v * ac + bc;
                            d.write(if relu { z.max(0.0) } else { z });
                        }
                    }
                })
        })
    };
    (y, mean, var)
}

/// Gradients of one fused BatchNorm (+ ReLU).
pub struct BnGrads {
    pub x: Vec<f32>,
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
}

/// Backward. `y` is the forward's output (its sign is the ReLU mask when `relu`).
#[allow(clippy::too_many_arguments)]
pub fn backward(
    x: &[f32],
    y: &[f32],
    dy: &[f32],
    gamma: &[f32],
    mean: &[f32],
    var: &[f32],
    eps: f64,
    relu: bool,
    s: &BnShape,
) -> BnGrads {
    assert!(x.len() == s.len() && y.len() == s.len() && dy.len() == s.len());
    let inv: Vec<f64> = var.iter().map(|&v| 1.0 / (v as f64 + eps).sqrt()).collect();
    // dbeta_c = sum g, dgamma_c = sum g x^
    let g = GradIn {
        x,
        y,
        dy,
        mean,
        inv: &inv,
        relu,
        s,
    };
    let sums = grad_sums(Isa::detect(), g);
    let n = s.n() as f64;
    let img = s.channels * s.spatial;
    // SAFETY: the images cover dx, and each image's channels cover it.
    let dx = unsafe {
        written(s.len(), |dx| {
            dx.par_chunks_mut(img).enumerate().for_each(|(b, dxi)| {
                for c in 0..s.channels {
                    let (m, iv) = (mean[c], inv[c] as f32);
                    let k = (gamma[c] as f64 * inv[c]) as f32;
                    let mg = (sums[c].0 / n) as f32;
                    let mgx = (sums[c].1 / n) as f32;
                    let base = (b * s.channels + c) * s.spatial;
                    for (j, d) in dxi[c * s.spatial..(c + 1) * s.spatial]
                        .iter_mut()
                        .enumerate()
                    {
                        let i = base + j;
                        let xh = (x[i] - m) * iv;
                        d.write(k * (masked(relu, y[i], dy[i]) - mg - xh * mgx));
                    }
                }
            })
        })
    };
    BnGrads {
        x: dx,
        gamma: sums.iter().map(|p| p.1 as f32).collect(),
        beta: sums.iter().map(|p| p.0 as f32).collect(),
    }
}

// ------------------------------------------------------------ burn glue

fn dims_of(t: &FlexTensor) -> Vec<usize> {
    let s = t.shape();
    (0..s.num_dims()).map(|i| s[i]).collect()
}

#[derive(Debug)]
struct BnBackward;

/// x, y, gamma, mean, var (contiguous f32), eps, relu, shape.
type BnState = (
    FlexTensor,
    FlexTensor,
    FlexTensor,
    Vec<f32>,
    Vec<f32>,
    f64,
    bool,
    BnShape,
);

impl Backward<Flex, 3> for BnBackward {
    type State = BnState;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_g, node_b] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node).to_contiguous();
        let (x, y, gamma, mean, var, eps, relu, s) = ops.state;
        let dims = dims_of(&x);
        let r = backward(
            x.storage::<f32>(),
            y.storage::<f32>(),
            dy.storage::<f32>(),
            gamma.storage::<f32>(),
            &mean,
            &var,
            eps,
            relu,
            &s,
        );
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, flex_vec(r.x, &dims));
        }
        if let Some(node) = node_g {
            grads.register::<Flex>(node.id, flex_vec(r.gamma, &[s.channels]));
        }
        if let Some(node) = node_b {
            grads.register::<Flex>(node.id, flex_vec(r.beta, &[s.channels]));
        }
    }
}

/// Output of [`batch_norm_act_train`].
pub struct BnTrain<const D: usize> {
    /// act(BatchNorm(x)), on x's device.
    pub output: Tensor<D>,
    /// Batch mean [C] (detached, plain device).
    pub mean: Tensor<1>,
    /// Batch variance [C], biased (detached, plain device).
    pub variance: Tensor<1>,
}

fn flex_path<const D: usize>(
    x: &Tensor<D>,
    gamma: &Tensor<1>,
    beta: &Tensor<1>,
    eps: f64,
    relu: bool,
) -> Option<BnTrain<D>> {
    let xa = x.clone().try_into_primitive::<Autodiff<Flex>>().ok()?;
    let ga = gamma.clone().try_into_primitive::<Autodiff<Flex>>().ok()?;
    let ba = beta.clone().try_into_primitive::<Autodiff<Flex>>().ok()?;
    let (xp, gp, bp) = (
        flex_f32(xa.primitive())?,
        flex_f32(ga.primitive())?,
        flex_f32(ba.primitive())?,
    );
    let dims = dims_of(&xp);
    if dims.len() < 2 || gp.shape().num_elements() != dims[1] {
        return None;
    }
    let s = BnShape {
        batch: dims[0],
        channels: dims[1],
        spatial: dims[2..].iter().product(),
    };
    if s.len() == 0 {
        return None;
    }
    let (y, mean, var) = forward(
        xp.storage::<f32>(),
        gp.storage::<f32>(),
        bp.storage::<f32>(),
        eps,
        relu,
        &s,
    );
    let yt = flex_vec(y, &dims);
    let stats =
        |v: &Vec<f32>| Tensor::<1>::from_primitive::<Flex>(flex_vec(v.clone(), &[s.channels]));
    let (mean_t, var_t) = (stats(&mean), stats(&var));
    let out = match BnBackward
        .prepare::<NoCheckpointing>([xa.node(), ga.node(), ba.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish((xp, yt.clone(), gp, mean, var, eps, relu, s), yt),
        OpsKind::UnTracked(prep) => prep.finish(yt),
    };
    Some(BnTrain {
        output: Tensor::from_primitive::<Autodiff<Flex>>(out),
        mean: mean_t,
        variance: var_t,
    })
}

/// Training-mode BatchNorm over dim 1 of `x` [B, C, ...] with the batch statistics, then
/// ReLU when `relu`. Returns the output and the batch mean and (biased) variance, for the
/// running statistics.
pub fn batch_norm_act_train<const D: usize>(
    x: Tensor<D>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    eps: f64,
    relu: bool,
) -> BnTrain<D> {
    if let Some(r) = flex_path(&x, &gamma, &beta, eps, relu) {
        return r;
    }
    let r = burn::tensor::module::batch_norm_train(x, gamma, beta, eps);
    let output = if relu {
        burn::tensor::activation::relu(r.output)
    } else {
        r.output
    };
    BnTrain {
        output,
        mean: r.mean.detach(),
        variance: r.variance.detach(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One channel at a time, the order the grouped kernels must keep.
    fn one_at_a_time(
        x: &[f32],
        y: &[f32],
        dy: &[f32],
        relu: bool,
        s: &BnShape,
    ) -> (Vec<f32>, Vec<f32>, Vec<(f64, f64)>) {
        let n = s.n() as f64;
        let (mut mean, mut var, mut sums) = (vec![], vec![], vec![]);
        for c in 0..s.channels {
            let mut sum = 0.0f64;
            for b in 0..s.batch {
                sum += x[s.run(b, c)].iter().map(|&v| v as f64).sum::<f64>();
            }
            let m = sum / n;
            let mut sq = 0.0f64;
            for b in 0..s.batch {
                sq += x[s.run(b, c)]
                    .iter()
                    .map(|&v| (v as f64 - m) * (v as f64 - m))
                    .sum::<f64>();
            }
            mean.push(m as f32);
            var.push((sq / n) as f32);
            let iv = 1.0 / (var[c] as f64 + 1e-5).sqrt();
            let (mut sg, mut sgx) = (0.0f64, 0.0f64);
            for b in 0..s.batch {
                for i in s.run(b, c) {
                    let gi = if relu && y[i] <= 0.0 { 0.0 } else { dy[i] } as f64;
                    sg += gi;
                    sgx += gi * (x[i] as f64 - mean[c] as f64) * iv;
                }
            }
            sums.push((sg, sgx));
        }
        (mean, var, sums)
    }

    #[test]
    fn grouped_channel_sums_equal_one_channel_at_a_time_bit_for_bit() {
        // 19 channels: two full groups of eight and three alone; odd spatial and batch,
        // runs shorter than a tile, one tile, and several with a remainder; every build
        for (channels, spatial, batch) in [(19, 7, 5), (8, 16, 3), (3, 1, 2), (16, 37, 2)] {
            let s = BnShape {
                batch,
                channels,
                spatial,
            };
            let f = |i: usize, k: u32| {
                let h = (i as u32).wrapping_mul(0x9e37_79b9) ^ k;
                (h.rotate_left(11) % 4001) as f32 / 997.0 - 2.0
            };
            let x: Vec<f32> = (0..s.len()).map(|i| f(i, 1)).collect();
            let dy: Vec<f32> = (0..s.len()).map(|i| f(i, 2)).collect();
            // y with exact zeros and negative zeros among its signs
            let y: Vec<f32> = (0..s.len())
                .map(|i| match i % 7 {
                    0 => 0.0,
                    1 => -0.0,
                    _ => f(i, 3),
                })
                .collect();
            for relu in [false, true] {
                let (mean, var, sums) = one_at_a_time(&x, &y, &dy, relu, &s);
                let inv: Vec<f64> = var
                    .iter()
                    .map(|&v| 1.0 / (v as f64 + 1e-5).sqrt())
                    .collect();
                let bits = |v: &[(f64, f64)]| {
                    v.iter()
                        .map(|p| (p.0.to_bits(), p.1.to_bits()))
                        .collect::<Vec<_>>()
                };
                let f32_bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                for isa in Isa::runnable() {
                    let (m2, v2) = stats_on(isa, &x, &s);
                    assert_eq!(f32_bits(&m2), f32_bits(&mean), "{isa:?}, {s:?}");
                    assert_eq!(f32_bits(&v2), f32_bits(&var), "{isa:?}, {s:?}");
                    let g = GradIn {
                        x: &x,
                        y: &y,
                        dy: &dy,
                        mean: &mean,
                        inv: &inv,
                        relu,
                        s: &s,
                    };
                    let got = grad_sums(isa, g);
                    assert_eq!(bits(&got), bits(&sums), "relu {relu}, {isa:?}, {s:?}");
                }
            }
        }
    }

    #[test]
    fn the_mask_keeps_dy_where_the_relu_was_on() {
        assert_eq!(masked(true, 0.5, -3.0), -3.0);
        assert_eq!(masked(true, 0.0, -3.0).to_bits(), 0.0f32.to_bits());
        assert_eq!(masked(true, -0.0, 2.0).to_bits(), 0.0f32.to_bits());
        assert_eq!(masked(true, -1.0, 2.0).to_bits(), 0.0f32.to_bits());
        assert_eq!(masked(false, -1.0, 2.0), 2.0);
        // a NaN activation keeps its gradient, as `y <= 0` is false
        assert_eq!(masked(true, f32::NAN, 2.0), 2.0);
    }
}
