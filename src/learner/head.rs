//! The Q-network's additive head over many candidate actions, fused into one pass per row
//! block on burn's pure-Rust `flex` backend: for the untracked (eval-mode) networks of the
//! target search, the CQL search and acting, and as one custom autodiff op (forward and
//! backward) for the training forward.
//!
//! Per row r = (state b, candidate k) of `actions` [B, K, 4] ([`super::qnet::QNet::head`]):
//!
//! z  = act(LN(a W_a + b_a))                 a [4] -> [F+1]
//! x  = act(LN1(enc[b] + z W_sum))           [F+1] -> [H1]   (enc = W flatten(f) + b)
//! x2 = act(LN2(x W_2 + b_2))                [H1] -> [H2]
//! logit = x2 . w_out + b_out
//!
//! burn's path runs this as about twelve tensor ops over [B K, H] tensors, each a pass over
//! memory with an allocation; here a block of rows stays in L1 from the action to the logit.
//! Every output element is accumulated in one fixed order (its inputs in index order, with
//! fused multiply-adds), whatever the block, the batch or the thread count, so a state's
//! scores do not depend on which batch it is scored in. The results differ from burn's ops
//! by rounding only (tested to 1e-4 on awkward shapes).

use super::Isa;
use super::conv::{flex_f32, flex_vec};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::{Autodiff, Flex};
use burn::tensor::Tensor;
use rayon::prelude::*;
use std::cell::RefCell;

/// LayerNorm's epsilon: burn's `LayerNormConfig` default, which the Q-network uses.
pub const LN_EPS: f32 = 1e-5;

/// Rows per rayon task: big enough to amortise the task, small enough to balance two cores
/// on a 256-state search (4,096 rows).
const ROWS_PER_TASK: usize = 128;

/// The head's weights as flat slices, burn's layout (a linear layer is y = x W + b with
/// W [in, out], row-major).
pub struct HeadWeights<'a> {
    /// [4, F1], [F1]: the action layer.
    pub act_w: &'a [f32],
    pub act_b: &'a [f32],
    /// [F1] each: its LayerNorm (beta may be absent).
    pub act_g: &'a [f32],
    pub act_beta: Option<&'a [f32]>,
    /// [F1, H1]: the first head layer's weights summed over the spatial positions.
    pub w_sum: &'a [f32],
    pub ln1_g: &'a [f32],
    pub ln1_b: Option<&'a [f32]>,
    /// [H1, H2], [H2].
    pub fc2_w: &'a [f32],
    pub fc2_b: &'a [f32],
    pub ln2_g: &'a [f32],
    pub ln2_b: Option<&'a [f32]>,
    /// [H2], [1].
    pub out_w: &'a [f32],
    pub out_b: f32,
    /// SiLU instead of ReLU.
    pub silu: bool,
}

impl HeadWeights<'_> {
    fn dims(&self) -> (usize, usize, usize) {
        (self.act_b.len(), self.ln1_g.len(), self.fc2_b.len())
    }

    /// Whether the slices have consistent shapes.
    pub fn consistent(&self) -> bool {
        let (f1, h1, h2) = self.dims();
        let opt = |o: Option<&[f32]>, n: usize| o.is_none_or(|s| s.len() == n);
        f1 > 0
            && h1 > 0
            && h2 > 0
            && self.act_w.len() == 4 * f1
            && self.act_g.len() == f1
            && opt(self.act_beta, f1)
            && self.w_sum.len() == f1 * h1
            && opt(self.ln1_b, h1)
            && self.fc2_w.len() == h1 * h2
            && self.ln2_g.len() == h2
            && opt(self.ln2_b, h2)
            && self.out_w.len() == h2
    }
}

/// Logits [B K] for `actions` [B, K, 4] given the per-state encodings `enc` [B, H1].
/// Panics if the shapes disagree (callers check with [`HeadWeights::consistent`]).
pub fn head_logits(enc: &[f32], actions: &[f32], k: usize, w: &HeadWeights) -> Vec<f32> {
    head_logits_on(Isa::detect(), enc, actions, k, w)
}

/// [`head_logits`] with the build `isa` (one the CPU runs).
fn head_logits_on(isa: Isa, enc: &[f32], actions: &[f32], k: usize, w: &HeadWeights) -> Vec<f32> {
    assert!(w.consistent(), "head_logits: inconsistent weights");
    let (_, h1, _) = w.dims();
    let rows = actions.len() / 4;
    assert_eq!(actions.len(), rows * 4, "head_logits: actions not [.., 4]");
    assert!(
        k > 0 && rows.is_multiple_of(k),
        "head_logits: rows not a multiple of K"
    );
    assert_eq!(enc.len(), rows / k * h1, "head_logits: enc not [B, H1]");
    let mut out = vec![0.0f32; rows];
    out.par_chunks_mut(ROWS_PER_TASK)
        .enumerate()
        .for_each(|(t, o)| {
            let r0 = t * ROWS_PER_TASK;
            let a = &actions[r0 * 4..(r0 + o.len()) * 4];
            run_block(isa, enc, a, r0, k, w, o, None);
        });
    out
}

/// [`block`] through the build `isa` names (which the CPU must run).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn run_block(
    isa: Isa,
    enc: &[f32],
    a: &[f32],
    r0: usize,
    k: usize,
    w: &HeadWeights,
    o: &mut [f32],
    trace: Option<&mut Trace>,
) {
    #[cfg(target_arch = "x86_64")]
    match isa {
        // SAFETY: `isa` comes from Isa::detect (or a test that checked it), so the CPU has
        // the features of the build.
        Isa::Avx512 => return unsafe { block_avx512(enc, a, r0, k, w, o, trace) },
        Isa::Avx2 => return unsafe { block_avx2(enc, a, r0, k, w, o, trace) },
        Isa::Plain => {}
    }
    let _ = isa;
    block::<TILE, TILE_ROWS, false>(enc, a, r0, k, w, o, trace);
}

/// What the training forward keeps of a block of rows for the backward: each LayerNorm's
/// input (the action layer's u [n, F1], the first layer's p [n, H1], the second's r [n, H2])
/// and its (mean, 1 / std) per row. Everything else is recomputed from these with the
/// forward's own expressions, so the backward sees the forward's exact values.
#[derive(Clone, Debug, Default)]
pub struct Trace {
    u: Vec<f32>,
    p: Vec<f32>,
    r: Vec<f32>,
    /// [n, 6]: mean and 1 / std of u, p, r.
    stats: Vec<f32>,
}

/// [`block`] compiled for AVX2 + FMA: `f32::mul_add` becomes one instruction (without the
/// feature it is a call of the C library's `fmaf`; same result, much slower).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn block_avx2(
    enc: &[f32],
    actions: &[f32],
    r0: usize,
    k: usize,
    w: &HeadWeights,
    out: &mut [f32],
    trace: Option<&mut Trace>,
) {
    block::<TILE, TILE_ROWS, true>(enc, actions, r0, k, w, out, trace);
}

/// [`block`] compiled for AVX-512F (and AVX2 + FMA): the same operations on 16 lanes, with
/// 64-column tiles (eight independent accumulators, as the AVX2 build's 32 columns give).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn block_avx512(
    enc: &[f32],
    actions: &[f32],
    r0: usize,
    k: usize,
    w: &HeadWeights,
    out: &mut [f32],
    trace: Option<&mut Trace>,
) {
    block::<TILE_AVX512, TILE_ROWS_AVX512, true>(enc, actions, r0, k, w, out, trace);
}

thread_local! {
    /// Per thread: a block's scratch z [n, F1], x [n, H1], x2 [n, H2], kept between blocks
    /// (every element is written before it is read, so a block needs no zeroed memory).
    static SCRATCH: RefCell<[Vec<f32>; 3]> = const { RefCell::new([Vec::new(), Vec::new(), Vec::new()]) };
}

/// `v[..len]`, growing `v` if it is shorter.
fn scratch(v: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if v.len() < len {
        v.resize(len, 0.0);
    }
    &mut v[..len]
}

/// Rows r0 .. r0 + out.len(); `actions` holds just those rows. With `trace`, also keeps
/// what the backward needs. `T`: the columns of [`matmul_acc`]'s register tiles; `R`: the
/// rows that run side by side in the matmuls, the LayerNorm statistics and the output dots;
/// `S`: the LayerNorm statistics and the output dots in AVX2 vectors (`simd`; only the
/// builds compiled with AVX2 + FMA set it). The results depend on none of them.
#[inline(always)]
fn block<const T: usize, const R: usize, const S: bool>(
    enc: &[f32],
    actions: &[f32],
    r0: usize,
    k: usize,
    w: &HeadWeights,
    out: &mut [f32],
    mut trace: Option<&mut Trace>,
) {
    let (f1, h1, h2) = w.dims();
    let n = out.len();
    if let Some(t) = trace.as_deref_mut() {
        t.u = vec![0.0; n * f1];
        t.p = vec![0.0; n * h1];
        t.r = vec![0.0; n * h2];
        t.stats = vec![0.0; n * 6];
    }
    // taken out of the thread-local and put back, not borrowed in a closure: a closure's body
    // would be compiled without this function's target features
    let mut bufs = SCRATCH.take();
    {
        let [zs, xs, x2s] = &mut bufs;
        let z = scratch(zs, n * f1);
        let x = scratch(xs, n * h1);
        let x2 = scratch(x2s, n * h2);
        // absent LayerNorm betas as zeros, so that the normalisation has no branch
        let zeros = vec![0.0f32; f1.max(h1).max(h2)];
        let act_b = w.act_beta.unwrap_or(&zeros[..f1]);
        let ln1_b = w.ln1_b.unwrap_or(&zeros[..h1]);
        let ln2_b = w.ln2_b.unwrap_or(&zeros[..h2]);
        // the action layer: every u[j] = b_a[j], then + a[c] W_a[c][j] for c = 0..4
        let wa: [&[f32]; 4] = std::array::from_fn(|c| &w.act_w[c * f1..(c + 1) * f1]);
        for (zr, a) in z.chunks_exact_mut(f1).zip(actions.chunks_exact(4)) {
            for (j, u) in zr.iter_mut().enumerate() {
                let mut v = w.act_b[j];
                for c in 0..4 {
                    v = a[c].mul_add(wa[c][j], v);
                }
                *u = v;
            }
        }
        if let Some(t) = trace.as_deref_mut() {
            t.u.copy_from_slice(z);
        }
        layer_norm_act_rows::<R, S>(z, f1, w.act_g, act_b, w.silu, |i, st| {
            if let Some(t) = trace.as_deref_mut() {
                (t.stats[6 * i], t.stats[6 * i + 1]) = st;
            }
        });
        matmul_acc::<T, R>(z, f1, w.w_sum, h1, |i| &enc[(r0 + i) / k * h1..][..h1], x);
        if let Some(t) = trace.as_deref_mut() {
            t.p.copy_from_slice(x);
        }
        layer_norm_act_rows::<R, S>(x, h1, w.ln1_g, ln1_b, w.silu, |i, st| {
            if let Some(t) = trace.as_deref_mut() {
                (t.stats[6 * i + 2], t.stats[6 * i + 3]) = st;
            }
        });
        matmul_acc::<T, R>(x, h1, w.fc2_w, h2, |_| w.fc2_b, x2);
        if let Some(t) = trace.as_deref_mut() {
            t.r.copy_from_slice(x2);
        }
        layer_norm_act_rows::<R, S>(x2, h2, w.ln2_g, ln2_b, w.silu, |i, st| {
            if let Some(t) = trace.as_deref_mut() {
                (t.stats[6 * i + 4], t.stats[6 * i + 5]) = st;
            }
        });
        let full = n / R * R;
        for (os, rows) in out[..full].chunks_exact_mut(R).zip(x2.chunks_exact(R * h2)) {
            for (o, d) in os.iter_mut().zip(dots_on::<R, S>(rows, h2, w.out_w)) {
                *o = d + w.out_b;
            }
        }
        for (o, row) in out[full..].iter_mut().zip(x2[full * h2..].chunks_exact(h2)) {
            *o = dot(row, w.out_w) + w.out_b;
        }
    }
    SCRATCH.set(bufs);
}

/// y += s * x, element-wise.
#[inline(always)]
fn axpy(y: &mut [f32], s: f32, x: &[f32]) {
    for (yv, &xv) in y.iter_mut().zip(x) {
        *yv = s.mul_add(xv, *yv);
    }
}

/// Columns per register tile of [`matmul_acc`]: four 8-lane vectors (two rows: eight
/// accumulators, which hide the fused multiply-add's latency).
const TILE: usize = 32;
/// Rows per register tile of the AVX2 and plain builds (2 x 4 vectors of 16 registers).
const TILE_ROWS: usize = 2;
/// The same for the AVX-512 build: four 16-lane vectors, four rows (16 accumulators of 32
/// registers: each column tile of the weights is loaded once for four rows).
const TILE_AVX512: usize = 64;
const TILE_ROWS_AVX512: usize = 4;

/// acc [n, m] = init(i) + a [n, kk] @ w [kk, m], row-major, for each row i. Every acc[i][j]
/// starts at init(i)[j] and is updated with a[i][0] w[0][j], a[i][1] w[1][j], ... in that
/// order (one fused multiply-add each), in the R-row register tiles and in the remainders
/// alike.
#[inline(always)]
fn matmul_acc<'a, const TW: usize, const R: usize>(
    a: &[f32],
    kk: usize,
    w: &[f32],
    m: usize,
    init: impl Fn(usize) -> &'a [f32],
    acc: &mut [f32],
) {
    let full = acc.len() / m / R * R;
    let (head, tail) = acc.split_at_mut(full * m);
    for (q, rows) in head.chunks_exact_mut(R * m).enumerate() {
        let i0 = q * R;
        let mut ir: [&[f32]; R] = [&[]; R];
        for (r, v) in ir.iter_mut().enumerate() {
            *v = &init(i0 + r)[..m];
        }
        matmul_tile::<TW, R>(&a[i0 * kk..(i0 + R) * kk], kk, w, m, ir, rows);
    }
    for (r, row) in tail.chunks_exact_mut(m).enumerate() {
        let i = full + r;
        matmul_tile::<TW, 1>(&a[i * kk..][..kk], kk, w, m, [&init(i)[..m]], row);
    }
}

/// [`matmul_acc`] of R rows (`a` [R, kk], `acc` [R, m]): each column tile's R x TW sums in
/// registers.
#[allow(clippy::needless_range_loop)] // r and l index several arrays in lockstep
#[inline(always)]
fn matmul_tile<const TW: usize, const R: usize>(
    a: &[f32],
    kk: usize,
    w: &[f32],
    m: usize,
    init: [&[f32]; R],
    acc: &mut [f32],
) {
    let full = m / TW * TW;
    // the bounds of the inner loop's reads, checked once: each bounds check is a branch, and
    // branches share an execution port with the fused multiply-adds
    assert!(a.len() >= R * kk && w.len() >= kk * m);
    let (ap, wp) = (a.as_ptr(), w.as_ptr());
    let mut j = 0;
    while j < full {
        // (plain loops, not array::from_fn: its closures are not always inlined, which
        // would leave the accumulators in memory)
        let mut t = [[0.0f32; TW]; R];
        for r in 0..R {
            t[r].copy_from_slice(&init[r][j..j + TW]);
        }
        for c in 0..kk {
            // SAFETY: c < kk and j + TW <= full <= m, so c * m + j + TW <= kk * m <= w.len()
            let wr: &[f32; TW] = unsafe { &*wp.add(c * m + j).cast::<[f32; TW]>() };
            let mut s = [0.0f32; R];
            for r in 0..R {
                // SAFETY: r < R and c < kk, so r * kk + c < R * kk <= a.len()
                s[r] = unsafe { *ap.add(r * kk + c) };
            }
            for r in 0..R {
                for l in 0..TW {
                    t[r][l] = s[r].mul_add(wr[l], t[r][l]);
                }
            }
        }
        for r in 0..R {
            acc[r * m + j..r * m + j + TW].copy_from_slice(&t[r]);
        }
        j += TW;
    }
    if full < m {
        for r in 0..R {
            acc[r * m + full..(r + 1) * m].copy_from_slice(&init[r][full..]);
        }
        for c in 0..kk {
            for r in 0..R {
                let s = a[r * kk + c];
                axpy(
                    &mut acc[r * m + full..(r + 1) * m],
                    s,
                    &w[c * m + full..(c + 1) * m],
                );
            }
        }
    }
}

/// Per row of `x` (R rows of `len`): the sum of `f(row, v)` in 8 interleaved lanes, then the
/// lanes in order, a fixed order that vectorises; the R rows' lanes run side by side. (Each
/// row's lanes are copied into a local array and back: indexing `l[r][i]` in place leaves
/// LLVM's vectoriser with scalar adds.)
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn lane_sums<const R: usize>(x: &[f32], len: usize, f: impl Fn(usize, f32) -> f32) -> [f32; R] {
    let mut l = [[0.0f32; 8]; R];
    let chunks = len / 8;
    for c in 0..chunks {
        for (r, lr) in l.iter_mut().enumerate() {
            let v: &[f32; 8] = x[r * len + c * 8..][..8].try_into().unwrap();
            let mut t = *lr;
            for i in 0..8 {
                t[i] += f(r, v[i]);
            }
            *lr = t;
        }
    }
    for r in 0..R {
        for (i, &v) in x[r * len + chunks * 8..(r + 1) * len].iter().enumerate() {
            l[r][i] += f(r, v);
        }
    }
    tree(&l)
}

/// Each row's 8 lanes summed in the fixed order ((0 + 1) + (2 + 3)) + ((4 + 5) + (6 + 7)).
#[inline(always)]
fn tree<const R: usize>(l: &[[f32; 8]; R]) -> [f32; R] {
    let mut s = [0.0f32; R];
    for (s, l) in s.iter_mut().zip(l) {
        *s = ((l[0] + l[1]) + (l[2] + l[3])) + ((l[4] + l[5]) + (l[6] + l[7]));
    }
    s
}

/// [`lane_sums`] of one row.
#[inline(always)]
fn lane_sum(v: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    lane_sums::<1>(v, v.len(), |_, x| f(x))[0]
}

/// In place, per row of `x` (rows of `len`): LayerNorm (biased variance, [`LN_EPS`]), the
/// affine map (`b`: beta, or zeros), then the activation; `stat(i, (mean, 1 / std))` for
/// row i. The statistics of R rows run side by side; with `S`, those of `simd::ROWS` rows
/// in AVX2 vectors (the same bits).
#[inline(always)]
fn layer_norm_act_rows<const R: usize, const S: bool>(
    x: &mut [f32],
    len: usize,
    g: &[f32],
    b: &[f32],
    silu: bool,
    mut stat: impl FnMut(usize, (f32, f32)),
) {
    #[cfg(target_arch = "x86_64")]
    if S {
        const G: usize = simd::ROWS;
        for (q, xs) in x.chunks_mut(G * len).enumerate() {
            // SAFETY: S is set only by the builds compiled with AVX2 + FMA, which run only on
            // CPUs that have them (Isa::detect)
            let st = unsafe { simd::ln_stats_rows(xs, len) };
            for (r, row) in xs.chunks_exact_mut(len).enumerate() {
                normalise_act(row, st[r], g, b, silu);
                stat(q * G + r, st[r]);
            }
        }
        return;
    }
    let full = x.len() / len / R * R;
    let (head, tail) = x.split_at_mut(full * len);
    for (q, xs) in head.chunks_exact_mut(R * len).enumerate() {
        let st = ln_stats::<R>(xs, len);
        for (r, row) in xs.chunks_exact_mut(len).enumerate() {
            normalise_act(row, st[r], g, b, silu);
            stat(q * R + r, st[r]);
        }
    }
    for (r, row) in tail.chunks_exact_mut(len).enumerate() {
        let [st] = ln_stats::<1>(row, len);
        normalise_act(row, st, g, b, silu);
        stat(full + r, st);
    }
}

/// In place: the normalisation with `(mean, inv)`, the affine map, then the activation.
/// Branch-free inner loops, so each vectorises.
#[inline(always)]
fn normalise_act(x: &mut [f32], (mean, inv): (f32, f32), g: &[f32], b: &[f32], silu: bool) {
    // one pass: the activation of each normalised value as it is made
    if silu {
        for ((v, &gj), &bj) in x.iter_mut().zip(g).zip(b) {
            *v = silu_of((*v - mean) * inv * gj + bj);
        }
    } else {
        for ((v, &gj), &bj) in x.iter_mut().zip(g).zip(b) {
            *v = ((*v - mean) * inv * gj + bj).max(0.0);
        }
    }
}

/// LayerNorm's mean and 1 / sqrt(biased variance + eps) of each of R rows of `len`.
#[inline(always)]
fn ln_stats<const R: usize>(x: &[f32], len: usize) -> [(f32, f32); R] {
    let n = len as f32;
    let mut mean = lane_sums::<R>(x, len, |_, v| v);
    for m in mean.iter_mut() {
        *m /= n;
    }
    let sq = lane_sums::<R>(x, len, |r, v| (v - mean[r]) * (v - mean[r]));
    let mut st = [(0.0f32, 0.0f32); R];
    for r in 0..R {
        st[r] = (mean[r], 1.0 / (sq[r] / n + LN_EPS).sqrt());
    }
    st
}

#[inline(always)]
fn silu_of(v: f32) -> f32 {
    v / (1.0 + (-v).exp())
}

/// Per row of `a` (R rows of `len`): its dot product with `b` in 8 interleaved lanes (fused
/// multiply-adds), then the lanes in order; the R rows' lanes run side by side.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn dots<const R: usize>(a: &[f32], len: usize, b: &[f32]) -> [f32; R] {
    let mut l = [[0.0f32; 8]; R];
    let chunks = len / 8;
    for c in 0..chunks {
        let y: &[f32; 8] = b[c * 8..][..8].try_into().unwrap();
        for (r, lr) in l.iter_mut().enumerate() {
            let x: &[f32; 8] = a[r * len + c * 8..][..8].try_into().unwrap();
            let mut t = *lr;
            for i in 0..8 {
                t[i] = x[i].mul_add(y[i], t[i]);
            }
            *lr = t;
        }
    }
    for r in 0..R {
        let x = &a[r * len + chunks * 8..(r + 1) * len];
        for (i, (&x, &y)) in x.iter().zip(&b[chunks * 8..len]).enumerate() {
            l[r][i] = x.mul_add(y, l[r][i]);
        }
    }
    tree(&l)
}

/// The dot product of `a` and `b` ([`dots`] of one row).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    dots::<1>(a, a.len(), b)[0]
}

/// [`dots`], in AVX2 vectors with `S` (the same bits).
#[inline(always)]
fn dots_on<const R: usize, const S: bool>(a: &[f32], len: usize, b: &[f32]) -> [f32; R] {
    #[cfg(target_arch = "x86_64")]
    if S {
        // SAFETY: as in layer_norm_act_rows
        return unsafe { simd::dots::<R>(a, len, b) };
    }
    dots::<R>(a, len, b)
}

/// The AVX2 forms of [`lane_sums`]' and [`dots`]' reductions: the same adds (and fused
/// multiply-adds) on the same lanes in the same order, each row's 8 lanes one `__m256`, and
/// the R rows' fixed lane trees ((0 + 1) + (2 + 3)) + ((4 + 5) + (6 + 7)) side by side with
/// horizontal adds (IEEE addition is commutative, so `hadd`'s operand order gives the same
/// bits). Division and square root are correctly rounded in vectors as in scalars, so the
/// statistics are bit-identical to the portable code's; a test checks every build against it.
#[cfg(target_arch = "x86_64")]
mod simd {
    use super::LN_EPS;
    use std::arch::x86_64::*;

    /// Rows whose LayerNorm statistics run side by side: eight independent chains of adds
    /// per pass, so that the rows' latencies overlap, in half of AVX2's 16 registers.
    pub(super) const ROWS: usize = 8;

    /// [`ln_stats`] of up to [`ROWS`] whole rows of `len`: one group of eight, else fours,
    /// then single rows.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(super) fn ln_stats_rows(x: &[f32], len: usize) -> [(f32, f32); ROWS] {
        let rows = x.len() / len;
        assert!(rows <= ROWS && x.len() == rows * len);
        if rows == ROWS {
            return ln_stats::<ROWS, 2>(x, len);
        }
        let mut st = [(0.0f32, 0.0f32); ROWS];
        let full = rows / 4 * 4;
        for (q, x4) in x[..full * len].chunks_exact(4 * len).enumerate() {
            st[q * 4..q * 4 + 4].copy_from_slice(&ln_stats::<4, 1>(x4, len));
        }
        for r in full..rows {
            st[r] = ln_stats::<1, 1>(&x[r * len..(r + 1) * len], len)[0];
        }
        st
    }

    /// The R rows' lane trees, four rows at a time: lane r % 4 of vector r / 4 is row r's sum.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn trees<const R: usize, const Q: usize>(l: &[__m256; R]) -> [__m128; Q] {
        let z = _mm256_setzero_ps();
        let at = |r: usize| if r < R { l[r] } else { z };
        std::array::from_fn(|q| {
            let h = _mm256_hadd_ps(
                _mm256_hadd_ps(at(4 * q), at(4 * q + 1)),
                _mm256_hadd_ps(at(4 * q + 2), at(4 * q + 3)),
            );
            _mm_add_ps(_mm256_castps256_ps128(h), _mm256_extractf128_ps::<1>(h))
        })
    }

    /// The R values of Q = ceil(R / 4) vectors.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn lanes<const R: usize, const Q: usize>(v: &[__m128; Q]) -> [f32; R] {
        let mut o = [[0.0f32; 4]; Q];
        for (o, v) in o.iter_mut().zip(v) {
            // SAFETY: `o` holds 4 floats
            unsafe { _mm_storeu_ps(o.as_mut_ptr(), *v) };
        }
        std::array::from_fn(|r| o[r / 4][r % 4])
    }

    /// `l` with lane i replaced by `f(i, lane i, x[i])` for each of a row's trailing
    /// elements `x` (fewer than 8): the scalar remainder of a lane sum, in the lanes it
    /// belongs to.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn add_tail(l: __m256, x: &[f32], f: impl Fn(usize, f32, f32) -> f32) -> __m256 {
        let mut a = [0.0f32; 8];
        // SAFETY: `a` holds 8 floats
        unsafe { _mm256_storeu_ps(a.as_mut_ptr(), l) };
        for (i, &v) in x.iter().enumerate() {
            a[i] = f(i, a[i], v);
        }
        // SAFETY: as above
        unsafe { _mm256_loadu_ps(a.as_ptr()) }
    }

    /// [`super::ln_stats`] of R rows of `len` (`x` holds exactly R rows; Q = ceil(R / 4)):
    /// R independent chains of adds per pass, so the rows' latencies overlap.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn ln_stats<const R: usize, const Q: usize>(x: &[f32], len: usize) -> [(f32, f32); R] {
        assert!(x.len() == R * len && Q * 4 >= R);
        let chunks = len / 8;
        let nv = _mm_set1_ps(len as f32);
        let mut l = [_mm256_setzero_ps(); R];
        for c in 0..chunks {
            for (r, lr) in l.iter_mut().enumerate() {
                // SAFETY: r * len + c * 8 + 8 <= (r + 1) * len <= x.len()
                let v = unsafe { _mm256_loadu_ps(x.as_ptr().add(r * len + c * 8)) };
                *lr = _mm256_add_ps(*lr, v);
            }
        }
        for (r, lr) in l.iter_mut().enumerate() {
            *lr = add_tail(*lr, &x[r * len + chunks * 8..(r + 1) * len], |_, a, v| {
                a + v
            });
        }
        let mean_v: [__m128; Q] = trees::<R, Q>(&l).map(|t| _mm_div_ps(t, nv));
        let mean: [f32; R] = lanes::<R, Q>(&mean_v);
        let mut l = [_mm256_setzero_ps(); R];
        let mv: [__m256; R] = std::array::from_fn(|r| _mm256_set1_ps(mean[r]));
        for c in 0..chunks {
            for (r, lr) in l.iter_mut().enumerate() {
                // SAFETY: as above
                let v = unsafe { _mm256_loadu_ps(x.as_ptr().add(r * len + c * 8)) };
                let d = _mm256_sub_ps(v, mv[r]);
                *lr = _mm256_add_ps(*lr, _mm256_mul_ps(d, d));
            }
        }
        for (r, lr) in l.iter_mut().enumerate() {
            let m = mean[r];
            *lr = add_tail(*lr, &x[r * len + chunks * 8..(r + 1) * len], |_, a, v| {
                a + (v - m) * (v - m)
            });
        }
        let (one, eps) = (_mm_set1_ps(1.0), _mm_set1_ps(LN_EPS));
        let inv_v: [__m128; Q] = trees::<R, Q>(&l)
            .map(|t| _mm_div_ps(one, _mm_sqrt_ps(_mm_add_ps(_mm_div_ps(t, nv), eps))));
        let inv: [f32; R] = lanes::<R, Q>(&inv_v);
        std::array::from_fn(|r| (mean[r], inv[r]))
    }

    /// [`super::dots`] of R rows of `a` (each of `len`) with `b`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(super) fn dots<const R: usize>(a: &[f32], len: usize, b: &[f32]) -> [f32; R] {
        assert!(a.len() >= R * len && b.len() >= len && R <= 4);
        let chunks = len / 8;
        let mut l = [_mm256_setzero_ps(); R];
        for c in 0..chunks {
            // SAFETY: c * 8 + 8 <= len <= b.len()
            let y = unsafe { _mm256_loadu_ps(b.as_ptr().add(c * 8)) };
            for (r, lr) in l.iter_mut().enumerate() {
                // SAFETY: r * len + c * 8 + 8 <= (r + 1) * len <= a.len()
                let x = unsafe { _mm256_loadu_ps(a.as_ptr().add(r * len + c * 8)) };
                *lr = _mm256_fmadd_ps(x, y, *lr);
            }
        }
        let tail = &b[chunks * 8..len];
        for (r, lr) in l.iter_mut().enumerate() {
            let xs = &a[r * len + chunks * 8..(r + 1) * len];
            *lr = add_tail(*lr, xs, |i, acc, x| x.mul_add(tail[i], acc));
        }
        lanes::<R, 1>(&trees::<R, 1>(&l))
    }
}

// ------------------------------------------------------------ training: forward and backward
//
// The training forward is [`head_logits`] keeping a [`Trace`] per block of rows. The backward
// of row r, from dl = dL/dlogit (relu' / silu' at the pre-activations; LN' the LayerNorm's
// input gradient 1/std (dh - mean(dh) - h^ mean(dh h^)) of its normalised h^):
//
// dy = dl w_out; ds = dy act'(s)   -> d ln2 (gamma += ds r^, beta += ds); dr = LN'(ds g2)
// d fc2 (W += x^T dr, b += dr);     dx = dr W2^T; dq = dx act'(q) -> d ln1; dp = LN'(dq g1)
// d enc[b] += dp;  d W_sum += z^T dp; dz = dp W_sum^T; dv = dz act'(v) -> d act_ln; du = LN'
// d act_fc (W += a^T du, b += du)
//
// The weight gradients are summed over the rows of each block in row order, then over the
// blocks in block order, and d enc over each state's rows in row order: the same bits for any
// thread count.

/// Rows per block of the training forward and backward (fixed: the gradient sums' order).
const TRAIN_ROWS: usize = 128;

/// [`head_logits`] with the trace of every block, for [`head_backward`].
pub fn head_logits_traced(
    enc: &[f32],
    actions: &[f32],
    k: usize,
    w: &HeadWeights,
) -> (Vec<f32>, Vec<Trace>) {
    head_logits_traced_on(Isa::detect(), enc, actions, k, w)
}

/// [`head_logits_traced`] with the build `isa`.
fn head_logits_traced_on(
    isa: Isa,
    enc: &[f32],
    actions: &[f32],
    k: usize,
    w: &HeadWeights,
) -> (Vec<f32>, Vec<Trace>) {
    assert!(w.consistent(), "head_logits: inconsistent weights");
    let rows = actions.len() / 4;
    assert!(k > 0 && rows.is_multiple_of(k) && enc.len() == rows / k * w.dims().1);
    let mut out = vec![0.0f32; rows];
    let traces: Vec<Trace> = out
        .par_chunks_mut(TRAIN_ROWS)
        .enumerate()
        .map(|(t, o)| {
            let r0 = t * TRAIN_ROWS;
            let mut tr = Trace::default();
            run_block(
                isa,
                enc,
                &actions[r0 * 4..(r0 + o.len()) * 4],
                r0,
                k,
                w,
                o,
                Some(&mut tr),
            );
            tr
        })
        .collect();
    (out, traces)
}

/// Gradients of the head's inputs (`enc`) and parameters, in [`HeadWeights`]' layouts.
#[derive(Clone, Debug, PartialEq)]
pub struct HeadGrads {
    pub enc: Vec<f32>,
    pub act_w: Vec<f32>,
    pub act_b: Vec<f32>,
    pub act_g: Vec<f32>,
    pub act_beta: Vec<f32>,
    pub w_sum: Vec<f32>,
    pub ln1_g: Vec<f32>,
    pub ln1_b: Vec<f32>,
    pub fc2_w: Vec<f32>,
    pub fc2_b: Vec<f32>,
    pub ln2_g: Vec<f32>,
    pub ln2_b: Vec<f32>,
    pub out_w: Vec<f32>,
    pub out_b: Vec<f32>,
}

impl HeadGrads {
    fn zeros(f1: usize, h1: usize, h2: usize, enc: usize) -> HeadGrads {
        let z = |n: usize| vec![0.0f32; n];
        HeadGrads {
            enc: z(enc),
            act_w: z(4 * f1),
            act_b: z(f1),
            act_g: z(f1),
            act_beta: z(f1),
            w_sum: z(f1 * h1),
            ln1_g: z(h1),
            ln1_b: z(h1),
            fc2_w: z(h1 * h2),
            fc2_b: z(h2),
            ln2_g: z(h2),
            ln2_b: z(h2),
            out_w: z(h2),
            out_b: z(1),
        }
    }

    /// The 14 gradients in the order of the op's inputs: enc, then [`HeadTensors`]' order.
    fn into_array(self) -> [Vec<f32>; 14] {
        [
            self.enc,
            self.act_w,
            self.act_b,
            self.act_g,
            self.act_beta,
            self.w_sum,
            self.ln1_g,
            self.ln1_b,
            self.fc2_w,
            self.fc2_b,
            self.ln2_g,
            self.ln2_b,
            self.out_w,
            self.out_b,
        ]
    }

    /// The 13 parameter gradients, mutably, in [`HeadTensors`]' order.
    fn params_mut(&mut self) -> [&mut Vec<f32>; 13] {
        [
            &mut self.act_w,
            &mut self.act_b,
            &mut self.act_g,
            &mut self.act_beta,
            &mut self.w_sum,
            &mut self.ln1_g,
            &mut self.ln1_b,
            &mut self.fc2_w,
            &mut self.fc2_b,
            &mut self.ln2_g,
            &mut self.ln2_b,
            &mut self.out_w,
            &mut self.out_b,
        ]
    }

    /// The parameter gradients of `o` added to these (not `enc`).
    fn add_params(&mut self, mut o: HeadGrads) {
        for (a, b) in self.params_mut().into_iter().zip(o.params_mut()) {
            a.iter_mut().zip(b.iter()).for_each(|(x, y)| *x += y);
        }
    }
}

/// The backward of [`head_logits_traced`]: `dlogit` [rows] -> the gradients.
pub fn head_backward(
    enc_len: usize,
    actions: &[f32],
    k: usize,
    w: &HeadWeights,
    traces: &[Trace],
    dlogit: &[f32],
) -> HeadGrads {
    head_backward_on(Isa::detect(), enc_len, actions, k, w, traces, dlogit)
}

/// [`head_backward`] with the build `isa`.
fn head_backward_on(
    isa: Isa,
    enc_len: usize,
    actions: &[f32],
    k: usize,
    w: &HeadWeights,
    traces: &[Trace],
    dlogit: &[f32],
) -> HeadGrads {
    let (f1, h1, h2) = w.dims();
    let rows = actions.len() / 4;
    assert_eq!(dlogit.len(), rows, "head_backward: dlogit size");
    assert_eq!(
        traces.len(),
        rows.div_ceil(TRAIN_ROWS),
        "head_backward: traces"
    );
    // per block: its parameter gradients and d p [n, H1] (d enc before the sum per state)
    let parts: Vec<(HeadGrads, Vec<f32>)> = traces
        .par_iter()
        .enumerate()
        .map(|(t, tr)| {
            let r0 = t * TRAIN_ROWS;
            let n = tr.stats.len() / 6;
            let mut g = HeadGrads::zeros(f1, h1, h2, 0);
            let mut dp = vec![0.0f32; n * h1];
            let a = &actions[r0 * 4..(r0 + n) * 4];
            let d = &dlogit[r0..r0 + n];
            #[cfg(target_arch = "x86_64")]
            match isa {
                // SAFETY: `isa` names a build the CPU runs (see run_block).
                Isa::Avx512 => unsafe { backward_block_avx512(a, w, tr, d, &mut g, &mut dp) },
                Isa::Avx2 => unsafe { backward_block_avx2(a, w, tr, d, &mut g, &mut dp) },
                Isa::Plain => backward_block(a, w, tr, d, &mut g, &mut dp),
            }
            #[cfg(not(target_arch = "x86_64"))]
            backward_block(a, w, tr, d, &mut g, &mut dp);
            (g, dp)
        })
        .collect();
    let mut g = HeadGrads::zeros(f1, h1, h2, enc_len);
    for (t, (pg, dp)) in parts.into_iter().enumerate() {
        g.add_params(pg);
        for (i, row) in dp.chunks_exact(h1).enumerate() {
            let b = (t * TRAIN_ROWS + i) / k;
            g.enc[b * h1..(b + 1) * h1]
                .iter_mut()
                .zip(row)
                .for_each(|(x, y)| *x += y);
        }
    }
    g
}

/// The activation and its derivative at a pre-activation.
#[inline(always)]
fn act_and_grad(v: f32, silu: bool) -> (f32, f32) {
    if silu {
        let s = 1.0 / (1.0 + (-v).exp());
        (silu_of(v), s * (1.0 + v * (1.0 - s)))
    } else if v > 0.0 {
        (v, 1.0)
    } else {
        (0.0, 0.0)
    }
}

/// One LayerNorm + affine + activation stage recomputed from its input `x` and (mean, inv):
/// writes the normalised x^ into `hat`, the activation into `out` and act' into `grad`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn stage(
    x: &[f32],
    mean: f32,
    inv: f32,
    g: &[f32],
    b: &[f32],
    silu: bool,
    hat: &mut [f32],
    out: &mut [f32],
    grad: &mut [f32],
) {
    for j in 0..x.len() {
        let h = (x[j] - mean) * inv;
        hat[j] = h;
        let (a, d) = act_and_grad(h * g[j] + b[j], silu);
        out[j] = a;
        grad[j] = d;
    }
}

/// LN' in place: `dh` (the gradient of the normalised values x^) -> the input gradient.
#[inline(always)]
fn ln_backward(dh: &mut [f32], hat: &[f32], inv: f32) {
    let n = dh.len() as f32;
    let m1 = lane_sum(dh, |v| v) / n;
    let mut l = [0.0f32; 8];
    for (j, (&d, &h)) in dh.iter().zip(hat).enumerate() {
        l[j % 8] += d * h;
    }
    let m2 = tree(&[l])[0] / n;
    for (d, &h) in dh.iter_mut().zip(hat) {
        *d = inv * (*d - m1 - h * m2);
    }
}

/// [`backward_block`] compiled for AVX2 + FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn backward_block_avx2(
    actions: &[f32],
    w: &HeadWeights,
    tr: &Trace,
    dl: &[f32],
    g: &mut HeadGrads,
    dp_out: &mut [f32],
) {
    backward_block(actions, w, tr, dl, g, dp_out);
}

/// [`backward_block`] compiled for AVX-512F (and AVX2 + FMA).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn backward_block_avx512(
    actions: &[f32],
    w: &HeadWeights,
    tr: &Trace,
    dl: &[f32],
    g: &mut HeadGrads,
    dp_out: &mut [f32],
) {
    backward_block(actions, w, tr, dl, g, dp_out);
}

#[inline(always)]
fn backward_block(
    actions: &[f32],
    w: &HeadWeights,
    tr: &Trace,
    dl: &[f32],
    g: &mut HeadGrads,
    dp_out: &mut [f32],
) {
    let (f1, h1, h2) = w.dims();
    let zeros = vec![0.0f32; f1.max(h1).max(h2)];
    let act_b = w.act_beta.unwrap_or(&zeros[..f1]);
    let ln1_b = w.ln1_b.unwrap_or(&zeros[..h1]);
    let ln2_b = w.ln2_b.unwrap_or(&zeros[..h2]);
    let mx = f1.max(h1).max(h2);
    let (mut hat, mut out, mut grad) = (vec![0.0f32; mx], vec![0.0f32; mx], vec![0.0f32; mx]);
    let (mut z, mut zg, mut uhat) = (vec![0.0f32; f1], vec![0.0f32; f1], vec![0.0f32; f1]);
    let (mut x, mut xg, mut phat) = (vec![0.0f32; h1], vec![0.0f32; h1], vec![0.0f32; h1]);
    let (mut d2, mut d1, mut d0) = (vec![0.0f32; h2], vec![0.0f32; h1], vec![0.0f32; f1]);
    for (i, &dli) in dl.iter().enumerate() {
        let st = &tr.stats[6 * i..6 * i + 6];
        // recompute the three stages
        stage(
            &tr.u[i * f1..(i + 1) * f1],
            st[0],
            st[1],
            w.act_g,
            act_b,
            w.silu,
            &mut uhat,
            &mut z,
            &mut zg,
        );
        stage(
            &tr.p[i * h1..(i + 1) * h1],
            st[2],
            st[3],
            w.ln1_g,
            ln1_b,
            w.silu,
            &mut phat,
            &mut x,
            &mut xg,
        );
        let (rh, y, yg) = (&mut hat[..h2], &mut out[..h2], &mut grad[..h2]);
        stage(
            &tr.r[i * h2..(i + 1) * h2],
            st[4],
            st[5],
            w.ln2_g,
            ln2_b,
            w.silu,
            rh,
            y,
            yg,
        );
        // output layer and the second LayerNorm
        g.out_b[0] += dli;
        axpy(&mut g.out_w, dli, y);
        for j in 0..h2 {
            d2[j] = dli * w.out_w[j] * yg[j]; // ds
        }
        for j in 0..h2 {
            g.ln2_g[j] += d2[j] * rh[j];
            g.ln2_b[j] += d2[j];
            d2[j] *= w.ln2_g[j];
        }
        ln_backward(&mut d2, rh, st[5]); // dr
        // the second layer
        for (j, v) in g.fc2_b.iter_mut().enumerate() {
            *v += d2[j];
        }
        for c in 0..h1 {
            axpy(&mut g.fc2_w[c * h2..(c + 1) * h2], x[c], &d2);
            d1[c] = dot(&w.fc2_w[c * h2..(c + 1) * h2], &d2) * xg[c]; // dq
        }
        for c in 0..h1 {
            g.ln1_g[c] += d1[c] * phat[c];
            g.ln1_b[c] += d1[c];
            d1[c] *= w.ln1_g[c];
        }
        ln_backward(&mut d1, &phat, st[3]); // dp
        dp_out[i * h1..(i + 1) * h1].copy_from_slice(&d1);
        // the split first layer and the action branch
        for c in 0..f1 {
            axpy(&mut g.w_sum[c * h1..(c + 1) * h1], z[c], &d1);
            d0[c] = dot(&w.w_sum[c * h1..(c + 1) * h1], &d1) * zg[c]; // dv
        }
        for c in 0..f1 {
            g.act_g[c] += d0[c] * uhat[c];
            g.act_beta[c] += d0[c];
            d0[c] *= w.act_g[c];
        }
        ln_backward(&mut d0, &uhat, st[1]); // du
        for (c, &ac) in actions[i * 4..i * 4 + 4].iter().enumerate() {
            axpy(&mut g.act_w[c * f1..(c + 1) * f1], ac, &d0);
        }
        for (v, &d) in g.act_b.iter_mut().zip(&d0) {
            *v += d;
        }
    }
}

// ------------------------------------------------------------ burn glue

type Ft = burn::backend::flex::FlexTensor;
type AdTensor = burn::backend::tensor::FloatTensor<Autodiff<Flex>>;

/// A contiguous f32 copy of an untracked flex tensor, else `None`.
fn flex_of<const D: usize>(t: &Tensor<D>) -> Option<Ft> {
    let p = t.clone().try_into_primitive::<Flex>().ok()?;
    flex_f32(&p)
}

/// The head's parameters, each as a 2-D tensor (1-D ones as [1, n]), in [`HeadWeights`]'
/// order: act_w, act_b, act_g, act_beta, w_sum, ln1_g, ln1_b, fc2_w, fc2_b, ln2_g, ln2_b,
/// out_w, out_b. A LayerNorm beta may be absent.
pub struct HeadTensors {
    pub params: [Option<Tensor<2>>; 13],
    pub silu: bool,
}

fn s(t: &Ft) -> &[f32] {
    t.storage::<f32>()
}

/// [`HeadWeights`] over the flat parameters (order of [`HeadTensors`]), if the required
/// ones are present and the shapes agree.
fn weights(t: &[Option<Ft>], silu: bool) -> Option<HeadWeights<'_>> {
    let r = |i: usize| t[i].as_ref().map(s);
    let w = HeadWeights {
        act_w: r(0)?,
        act_b: r(1)?,
        act_g: r(2)?,
        act_beta: r(3),
        w_sum: r(4)?,
        ln1_g: r(5)?,
        ln1_b: r(6),
        fc2_w: r(7)?,
        fc2_b: r(8)?,
        ln2_g: r(9)?,
        ln2_b: r(10),
        out_w: r(11)?,
        out_b: *r(12)?.first()?,
        silu,
    };
    w.consistent().then_some(w)
}

/// [`head_logits`] on burn tensors: `enc` [B, H1], `actions` [B, K, 4] -> [B, K], when all
/// of them are untracked flex f32 tensors; `None` otherwise (then burn's ops run).
pub fn fused_head(enc: &Tensor<2>, actions: &Tensor<3>, p: &HeadTensors) -> Option<Tensor<2>> {
    let [b, k, _] = actions.dims();
    let (e, a) = (flex_of(enc)?, flex_of(actions)?);
    let mut pf: Vec<Option<Ft>> = Vec::with_capacity(13);
    for t in &p.params {
        pf.push(match t {
            Some(t) => Some(flex_of(t)?),
            None => None,
        });
    }
    let w = weights(&pf, p.silu)?;
    if b * k == 0 || s(&e).len() != b * w.ln1_g.len() {
        return None;
    }
    let y = head_logits(s(&e), s(&a), k, &w);
    Some(Tensor::from_primitive::<Flex>(flex_vec(y, &[b, k])))
}

#[derive(Debug)]
struct HeadBackward;

/// What the backward keeps: the actions, K, the parameters (flat), the traces, and the
/// shapes of the 14 inputs (enc, then the parameters).
#[derive(Clone, Debug)]
struct HeadState {
    actions: Ft,
    k: usize,
    params: Vec<Option<Ft>>,
    silu: bool,
    traces: Vec<Trace>,
    shapes: Vec<[usize; 2]>,
}

impl Backward<Flex, 14> for HeadBackward {
    type State = HeadState;

    fn backward(self, ops: Ops<Self::State, 14>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node).to_contiguous();
        let st = ops.state;
        let w = weights(&st.params, st.silu).expect("checked in the forward");
        let [eb, eh] = st.shapes[0];
        let g = head_backward(eb * eh, s(&st.actions), st.k, &w, &st.traces, s(&dy));
        for ((node, v), shape) in ops.parents.into_iter().zip(g.into_array()).zip(&st.shapes) {
            if let Some(node) = node {
                grads.register::<Flex>(node.id, flex_vec(v, shape));
            }
        }
    }
}

/// The training forward of the head on autodiff flex (one custom op whose backward is
/// [`head_backward`]): `enc` [B, H1] tracked, `actions` [B, K, 4] plain data (no gradient
/// flows to them), every parameter present (the betas too). `None` otherwise.
pub fn fused_head_train(
    enc: &Tensor<2>,
    actions: &Tensor<3>,
    p: &HeadTensors,
) -> Option<Tensor<2>> {
    let [b, k, _] = actions.dims();
    let ea = enc.clone().try_into_primitive::<Autodiff<Flex>>().ok()?;
    let a = flex_of(actions)?;
    let lift = |t: &Tensor<2>| -> Option<AdTensor> {
        match t.clone().try_into_primitive::<Autodiff<Flex>>() {
            Ok(x) => Some(x),
            Err(_) => t
                .clone()
                .try_into_primitive::<Flex>()
                .ok()
                .map(AdTensor::new),
        }
    };
    let mut pa: Vec<AdTensor> = Vec::with_capacity(13);
    for t in &p.params {
        pa.push(lift(t.as_ref()?)?);
    }
    let mut pf: Vec<Option<Ft>> = Vec::with_capacity(13);
    for t in &pa {
        pf.push(Some(flex_f32(t.primitive())?));
    }
    let e = flex_f32(ea.primitive())?;
    let (y, traces) = {
        let w = weights(&pf, p.silu)?;
        if b * k == 0 || s(&e).len() != b * w.ln1_g.len() {
            return None;
        }
        head_logits_traced(s(&e), s(&a), k, &w)
    };
    let mut shapes = vec![[b, s(&e).len() / b]];
    for t in &p.params {
        shapes.push(t.as_ref()?.dims());
    }
    let nodes: [_; 14] = std::array::from_fn(|i| if i == 0 { ea.node() } else { pa[i - 1].node() });
    let yt = flex_vec(y, &[b, k]);
    let out = match HeadBackward
        .prepare::<NoCheckpointing>(nodes)
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(
            HeadState {
                actions: a,
                k,
                params: pf,
                silu: p.silu,
                traces,
                shapes,
            },
            yt,
        ),
        OpsKind::UnTracked(prep) => prep.finish(yt),
    };
    Some(Tensor::from_primitive::<Autodiff<Flex>>(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::learner::test_values as seeded;

    #[test]
    fn every_build_of_the_head_computes_the_same_bits() {
        // awkward sizes: F1 and H1 / H2 not multiples of the 32-column tile or 16 lanes,
        // rows not a multiple of the row block; ReLU and SiLU
        for (f1, h1, h2, b, k, silu) in [(33, 64, 64, 3, 50, false), (7, 37, 21, 2, 67, true)] {
            let v = |n, s| seeded(n, s);
            let (act_w, act_b, act_g, act_beta) = (v(4 * f1, 1), v(f1, 2), v(f1, 3), v(f1, 4));
            let (w_sum, ln1_g, ln1_b) = (v(f1 * h1, 5), v(h1, 6), v(h1, 7));
            let (fc2_w, fc2_b, ln2_g, ln2_b) = (v(h1 * h2, 8), v(h2, 9), v(h2, 10), v(h2, 11));
            let out_w = v(h2, 12);
            let w = HeadWeights {
                act_w: &act_w,
                act_b: &act_b,
                act_g: &act_g,
                act_beta: Some(&act_beta),
                w_sum: &w_sum,
                ln1_g: &ln1_g,
                ln1_b: Some(&ln1_b),
                fc2_w: &fc2_w,
                fc2_b: &fc2_b,
                ln2_g: &ln2_g,
                ln2_b: Some(&ln2_b),
                out_w: &out_w,
                out_b: 0.25,
                silu,
            };
            let enc = v(b * h1, 13);
            let actions = v(b * k * 4, 14);
            let dl = v(b * k, 15);
            let bits = |x: &[f32]| x.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            // per build: the plain logits, the traced logits, each gradient's bits
            type Run = (Isa, Vec<u32>, Vec<u32>, Vec<Vec<u32>>);
            let runs: Vec<Run> = Isa::runnable()
                .into_iter()
                .map(|isa| {
                    let plain = head_logits_on(isa, &enc, &actions, k, &w);
                    let (traced, tr) = head_logits_traced_on(isa, &enc, &actions, k, &w);
                    let g = head_backward_on(isa, enc.len(), &actions, k, &w, &tr, &dl);
                    let grads = g.into_array().iter().map(|x| bits(x)).collect();
                    (isa, bits(&plain), bits(&traced), grads)
                })
                .collect();
            let (_, p0, t0, g0) = &runs[0];
            assert_eq!(
                p0, t0,
                "the traced forward gives the plain forward's logits"
            );
            for (isa, p, t, g) in &runs[1..] {
                assert_eq!(p, p0, "{isa:?} logits");
                assert_eq!(t, t0, "{isa:?} traced logits");
                assert_eq!(g, g0, "{isa:?} gradients");
            }
        }
    }
}
