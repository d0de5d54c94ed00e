//! The Q-network's additive head over many candidate actions, fused into one pass per row
//! on burn's pure-Rust `flex` backend, for the untracked (eval-mode) networks: the target
//! search, the CQL search and acting.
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

use burn::backend::Flex;
use burn::tensor::Tensor;
use rayon::prelude::*;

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
    #[cfg(target_arch = "x86_64")]
    let fma =
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
    out.par_chunks_mut(ROWS_PER_TASK)
        .enumerate()
        .for_each(|(t, o)| {
            let r0 = t * ROWS_PER_TASK;
            let a = &actions[r0 * 4..(r0 + o.len()) * 4];
            #[cfg(target_arch = "x86_64")]
            if fma {
                // SAFETY: the CPU has AVX2 and FMA (checked above).
                unsafe { block_avx2(enc, a, r0, k, w, o) };
                return;
            }
            block(enc, a, r0, k, w, o);
        });
    out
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
) {
    block(enc, actions, r0, k, w, out);
}

/// Rows r0 .. r0 + out.len(); `actions` holds just those rows.
#[inline(always)]
fn block(enc: &[f32], actions: &[f32], r0: usize, k: usize, w: &HeadWeights, out: &mut [f32]) {
    let (f1, h1, h2) = w.dims();
    let n = out.len();
    // scratch for the whole block: z [n, F1], x [n, H1], x2 [n, H2]
    let mut z = vec![0.0f32; n * f1];
    let mut x = vec![0.0f32; n * h1];
    let mut x2 = vec![0.0f32; n * h2];
    // absent LayerNorm betas as zeros, so that the normalisation has no branch
    let zeros = vec![0.0f32; f1.max(h1).max(h2)];
    let act_b = w.act_beta.unwrap_or(&zeros[..f1]);
    let ln1_b = w.ln1_b.unwrap_or(&zeros[..h1]);
    let ln2_b = w.ln2_b.unwrap_or(&zeros[..h2]);
    for (i, zr) in z.chunks_exact_mut(f1).enumerate() {
        zr.copy_from_slice(w.act_b);
        let a = &actions[i * 4..i * 4 + 4];
        for (c, &ac) in a.iter().enumerate() {
            axpy(zr, ac, &w.act_w[c * f1..(c + 1) * f1]);
        }
        layer_norm_act(zr, w.act_g, act_b, w.silu);
    }
    for (i, xr) in x.chunks_exact_mut(h1).enumerate() {
        let b = (r0 + i) / k;
        xr.copy_from_slice(&enc[b * h1..(b + 1) * h1]);
    }
    matmul_acc(&z, f1, w.w_sum, h1, &mut x);
    for xr in x.chunks_exact_mut(h1) {
        layer_norm_act(xr, w.ln1_g, ln1_b, w.silu);
    }
    for xr in x2.chunks_exact_mut(h2) {
        xr.copy_from_slice(w.fc2_b);
    }
    matmul_acc(&x, h1, w.fc2_w, h2, &mut x2);
    for (o, xr) in out.iter_mut().zip(x2.chunks_exact_mut(h2)) {
        layer_norm_act(xr, w.ln2_g, ln2_b, w.silu);
        *o = dot(xr, w.out_w) + w.out_b;
    }
}

/// y += s * x, element-wise.
#[inline(always)]
fn axpy(y: &mut [f32], s: f32, x: &[f32]) {
    for (yv, &xv) in y.iter_mut().zip(x) {
        *yv = s.mul_add(xv, *yv);
    }
}

/// Columns per register tile of [`matmul_acc`]: four 8-lane vectors.
const TILE: usize = 32;

/// acc [n, m] += a [n, kk] @ w [kk, m], row-major. Every acc[i][j] is updated with
/// a[i][0] w[0][j], a[i][1] w[1][j], ... in that order (one fused multiply-add each), in the
/// two-row register tiles and in the remainders alike.
#[inline(always)]
fn matmul_acc(a: &[f32], kk: usize, w: &[f32], m: usize, acc: &mut [f32]) {
    let n = acc.len() / m;
    let full = m / TILE * TILE;
    let mut i = 0;
    while i + 2 <= n {
        let (a0, a1) = (&a[i * kk..(i + 1) * kk], &a[(i + 1) * kk..(i + 2) * kk]);
        let (r0, r1) = acc[i * m..(i + 2) * m].split_at_mut(m);
        let mut j = 0;
        while j < full {
            let mut t0 = [0.0f32; TILE];
            let mut t1 = [0.0f32; TILE];
            t0.copy_from_slice(&r0[j..j + TILE]);
            t1.copy_from_slice(&r1[j..j + TILE]);
            for c in 0..kk {
                let wr: &[f32; TILE] = w[c * m + j..c * m + j + TILE].try_into().unwrap();
                let (s0, s1) = (a0[c], a1[c]);
                for l in 0..TILE {
                    t0[l] = s0.mul_add(wr[l], t0[l]);
                    t1[l] = s1.mul_add(wr[l], t1[l]);
                }
            }
            r0[j..j + TILE].copy_from_slice(&t0);
            r1[j..j + TILE].copy_from_slice(&t1);
            j += TILE;
        }
        if full < m {
            for c in 0..kk {
                axpy(&mut r0[full..], a0[c], &w[c * m + full..(c + 1) * m]);
                axpy(&mut r1[full..], a1[c], &w[c * m + full..(c + 1) * m]);
            }
        }
        i += 2;
    }
    if i < n {
        let a0 = &a[i * kk..(i + 1) * kk];
        let r0 = &mut acc[i * m..(i + 1) * m];
        for (c, &s) in a0.iter().enumerate() {
            axpy(r0, s, &w[c * m..(c + 1) * m]);
        }
    }
}

/// Sum in 8 interleaved lanes, then the lanes in order: a fixed order that vectorises.
#[inline(always)]
fn lane_sum(v: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut l = [0.0f32; 8];
    let mut ch = v.chunks_exact(8);
    for c in &mut ch {
        for i in 0..8 {
            l[i] += f(c[i]);
        }
    }
    for (i, &x) in ch.remainder().iter().enumerate() {
        l[i] += f(x);
    }
    ((l[0] + l[1]) + (l[2] + l[3])) + ((l[4] + l[5]) + (l[6] + l[7]))
}

/// In place: LayerNorm (biased variance, [`LN_EPS`]), the affine map (`b`: beta, or zeros),
/// then the activation. Branch-free inner loops, so each vectorises.
#[inline(always)]
fn layer_norm_act(x: &mut [f32], g: &[f32], b: &[f32], silu: bool) {
    let n = x.len() as f32;
    let mean = lane_sum(x, |v| v) / n;
    let var = lane_sum(x, |v| (v - mean) * (v - mean)) / n;
    let inv = 1.0 / (var + LN_EPS).sqrt();
    for ((v, &gj), &bj) in x.iter_mut().zip(g).zip(b) {
        *v = (*v - mean) * inv * gj + bj;
    }
    if silu {
        for v in x.iter_mut() {
            *v /= 1.0 + (-*v).exp();
        }
    } else {
        for v in x.iter_mut() {
            *v = v.max(0.0);
        }
    }
}

/// The dot product in 8 interleaved lanes (fused multiply-adds), then the lanes in order.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut l = [0.0f32; 8];
    let mut ca = a.chunks_exact(8);
    let mut cb = b.chunks_exact(8);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for i in 0..8 {
            l[i] = x[i].mul_add(y[i], l[i]);
        }
    }
    for (i, (&x, &y)) in ca.remainder().iter().zip(cb.remainder()).enumerate() {
        l[i] = x.mul_add(y, l[i]);
    }
    ((l[0] + l[1]) + (l[2] + l[3])) + ((l[4] + l[5]) + (l[6] + l[7]))
}

// ------------------------------------------------------------ burn glue

/// A contiguous f32 copy of an untracked flex tensor, else `None`.
fn flex_of<const D: usize>(t: &Tensor<D>) -> Option<burn::backend::flex::FlexTensor> {
    let p = t.clone().try_into_primitive::<Flex>().ok()?;
    super::conv::flex_f32(&p)
}

/// The head's parameters as untracked flex tensors (order of [`HeadWeights`]), else `None`.
pub struct HeadTensors {
    pub act_w: Tensor<2>,
    pub act_b: Tensor<1>,
    pub act_g: Tensor<1>,
    pub act_beta: Option<Tensor<1>>,
    pub w_sum: Tensor<2>,
    pub ln1_g: Tensor<1>,
    pub ln1_b: Option<Tensor<1>>,
    pub fc2_w: Tensor<2>,
    pub fc2_b: Tensor<1>,
    pub ln2_g: Tensor<1>,
    pub ln2_b: Option<Tensor<1>>,
    pub out_w: Tensor<2>,
    pub out_b: Tensor<1>,
    pub silu: bool,
}

fn s(t: &burn::backend::flex::FlexTensor) -> &[f32] {
    t.storage::<f32>()
}

/// [`head_logits`] on burn tensors: `enc` [B, H1], `actions` [B, K, 4] -> [B, K], when all
/// of them are untracked flex f32 tensors; `None` otherwise (then burn's ops run).
pub fn fused_head(enc: &Tensor<2>, actions: &Tensor<3>, p: &HeadTensors) -> Option<Tensor<2>> {
    let [b, k, _] = actions.dims();
    let e = flex_of(enc)?;
    let a = flex_of(actions)?;
    let opt = |t: &Option<Tensor<1>>| -> Option<Option<burn::backend::flex::FlexTensor>> {
        match t {
            None => Some(None),
            Some(t) => flex_of(t).map(Some),
        }
    };
    let (aw, ab, ag) = (flex_of(&p.act_w)?, flex_of(&p.act_b)?, flex_of(&p.act_g)?);
    let abeta = opt(&p.act_beta)?;
    let (ws, l1g, l1b) = (flex_of(&p.w_sum)?, flex_of(&p.ln1_g)?, opt(&p.ln1_b)?);
    let (f2w, f2b) = (flex_of(&p.fc2_w)?, flex_of(&p.fc2_b)?);
    let (l2g, l2b) = (flex_of(&p.ln2_g)?, opt(&p.ln2_b)?);
    let (ow, ob) = (flex_of(&p.out_w)?, flex_of(&p.out_b)?);
    let w = HeadWeights {
        act_w: s(&aw),
        act_b: s(&ab),
        act_g: s(&ag),
        act_beta: abeta.as_ref().map(s),
        w_sum: s(&ws),
        ln1_g: s(&l1g),
        ln1_b: l1b.as_ref().map(s),
        fc2_w: s(&f2w),
        fc2_b: s(&f2b),
        ln2_g: s(&l2g),
        ln2_b: l2b.as_ref().map(s),
        out_w: s(&ow),
        out_b: *s(&ob).first()?,
        silu: p.silu,
    };
    let enc_s = s(&e);
    if !w.consistent() || b * k == 0 || enc_s.len() != b * w.ln1_g.len() {
        return None;
    }
    let y = head_logits(enc_s, s(&a), k, &w);
    Some(Tensor::from_primitive::<Flex>(super::conv::flex_vec(
        y,
        &[b, k],
    )))
}
