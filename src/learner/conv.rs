//! conv2d for the Q-network's encoder, with a forward and backward of its own on burn's
//! pure-Rust `flex` backend.
//!
//! flex 0.22.1 implements a conv2d forward but no backward: burn-backend's generic one runs,
//! which computes the weight gradient as a conv over the batch (a [C, B, H, W] input with a
//! [O, B, Ho, Wo] dilated kernel, one 65,536-long dot product per output pixel at batch 256)
//! and slices a 4x4 result to 3x3, and the input gradient as a transposed conv. Here all three
//! (forward, input gradient, weight gradient) are im2col + one gemm per chunk of images:
//!
//! forward   Y_chunk [O, n]   = W [O, CKK] @ cols [CKK, n]           (n = images x Ho Wo)
//! input     dcols   [CKK, n] = W^T [CKK, O] @ dY_chunk [O, n], then col2im (scatter-add)
//! weight    dW      [O, CKK] = sum over chunks of dY_chunk [O, n] @ cols^T [n, CKK]
//!
//! registered as ONE custom autodiff op (burn's `Backward` extension point) on
//! `Autodiff<Flex>`. Chunks run in parallel on rayon; the weight and bias gradients are sums of
//! per-chunk partials added in chunk order, and the chunk size depends only on the layer
//! shape, never on the thread count, so results are bit-identical for any number of threads.
//!
//! On any other backend (the wgpu/cubecl path) [`conv2d`] is burn's own `conv2d`.
//! [`reference`] holds direct-loop versions for the tests.

use super::Isa;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::tensor::ops::ConvOptions;
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Target size of one chunk's im2col matrix, in floats (1 MiB: it stays in a 2 MiB L2 cache
/// while the gemm streams it). A chunk is `max(1, CHUNK_FLOATS / (CKK Ho Wo))` whole images.
/// Fixed, so that the reduction order of the weight gradient does not depend on the machine.
const CHUNK_FLOATS: usize = 1 << 18;

/// Shape of one conv2d: square kernel, same stride and padding on both axes, no dilation or
/// groups (what the Q-network uses).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Geom {
    pub batch: usize,
    pub cin: usize,
    pub h: usize,
    pub w: usize,
    pub cout: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
}

impl Geom {
    pub fn ho(&self) -> usize {
        (self.h + 2 * self.pad - self.k) / self.stride + 1
    }
    pub fn wo(&self) -> usize {
        (self.w + 2 * self.pad - self.k) / self.stride + 1
    }
    /// Output pixels per image.
    pub fn hw_out(&self) -> usize {
        self.ho() * self.wo()
    }
    /// Rows of an im2col matrix: C K K.
    pub fn ckk(&self) -> usize {
        self.cin * self.k * self.k
    }
    fn img_in(&self) -> usize {
        self.cin * self.h * self.w
    }
    fn img_out(&self) -> usize {
        self.cout * self.hw_out()
    }
    /// Images per chunk.
    fn chunk(&self) -> usize {
        (CHUNK_FLOATS / (self.ckk() * self.hw_out()).max(1)).max(1)
    }
    fn valid(&self) -> bool {
        self.k >= 1
            && self.stride >= 1
            && self.h + 2 * self.pad >= self.k
            && self.w + 2 * self.pad >= self.k
            && self.batch * self.cin * self.cout > 0
    }
}

/// dst [m, n] (row stride `dst_rs`) = a [m, k] @ b [k, n], where element (i, j) of a matrix
/// lies at `i * rs + j * cs`. Single-threaded: the callers parallelise over chunks.
#[allow(clippy::too_many_arguments)]
fn sgemm(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    dst_rs: usize,
    a: &[f32],
    (a_rs, a_cs): (usize, usize),
    b: &[f32],
    (b_rs, b_cs): (usize, usize),
) {
    if m == 0 || n == 0 {
        return;
    }
    let last = |rows: usize, cols: usize, rs: usize, cs: usize| (rows - 1) * rs + (cols - 1) * cs;
    assert!(last(m, n, dst_rs, 1) < dst.len(), "sgemm: dst too small");
    if k == 0 {
        for i in 0..m {
            dst[i * dst_rs..i * dst_rs + n].fill(0.0);
        }
        return;
    }
    assert!(last(m, k, a_rs, a_cs) < a.len(), "sgemm: lhs too small");
    assert!(last(k, n, b_rs, b_cs) < b.len(), "sgemm: rhs too small");
    // SAFETY: the asserts above keep every element the kernel touches inside the slices;
    // dst does not alias a or b (a &mut and two & borrows).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            false,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Offset of phase `r` inside a row of `w` elements split into `stride` phases (phase r
/// holds columns r, r + stride, r + 2 stride, ...).
fn phase_offset(w: usize, stride: usize, r: usize) -> usize {
    (0..r).map(|q| (w - q.min(w)).div_ceil(stride)).sum()
}

/// The padded image that im2col reads and col2im accumulates into: per channel, H + 2 pad
/// rows of W + 2 pad columns (the padding zeros included), each row's columns regrouped by
/// phase (column mod stride). Every read of a kernel tap is then one contiguous run of Wo
/// floats, with no bounds to test and no zeros to write per run.
struct Padded {
    /// Rows and columns of one padded channel.
    hp: usize,
    wp: usize,
    /// Per kernel column kj: where output column 0's read starts in a split row.
    start: Vec<usize>,
    /// Per image column iw: where it lies in a split padded row.
    interior: Vec<usize>,
}

impl Padded {
    fn new(g: &Geom) -> Padded {
        let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
        let at = |pc: usize| phase_offset(wp, g.stride, pc % g.stride) + pc / g.stride;
        Padded {
            hp,
            wp,
            start: (0..g.k).map(at).collect(),
            interior: (0..g.w).map(|iw| at(iw + g.pad)).collect(),
        }
    }
    /// Floats of one padded channel.
    fn plane(&self) -> usize {
        self.hp * self.wp
    }
    /// Floats of one padded image (C Hp Wp).
    fn len(&self, g: &Geom) -> usize {
        g.cin * self.plane()
    }
    /// Scratch floats of [`im2col`] and [`col2im`]: the padded image and one padded row.
    fn scratch(&self, g: &Geom) -> usize {
        self.len(g) + self.wp
    }
}

/// `dst` [C, Hp, Wp] (every element written): `img` [C, H, W] zero-padded, each row split by
/// phase. `row` is scratch of Wp floats.
fn pad_split(img: &[f32], g: &Geom, p: &Padded, dst: &mut [f32], row: &mut [f32]) {
    pad_split_on(Isa::detect(), img, g, p, dst, row)
}

/// [`pad_split`] with the build `isa`: the AVX-512 build permutes each row of the encoder's
/// shapes in registers (a row of 8 to 32 floats is one or two `vpermt2ps`), where the
/// portable loop spent half of im2col's time on per-row overhead. A copy either way.
fn pad_split_on(isa: Isa, img: &[f32], g: &Geom, p: &Padded, dst: &mut [f32], row: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx512 && g.stride == 2 && g.pad == 1 {
        let dst = &mut dst[..p.len(g)];
        // SAFETY: Avx512 comes from Isa::detect (or a test that checked it).
        match g.w {
            8 => return unsafe { pad_split_s2p1_avx512::<8>(img, g.h, dst) },
            16 => return unsafe { pad_split_s2p1_avx512::<16>(img, g.h, dst) },
            32 => return unsafe { pad_split_s2p1_avx512::<32>(img, g.h, dst) },
            _ => {}
        }
    }
    let _ = isa;
    let (w, wp, s) = (g.w, p.wp, g.stride);
    for (c, plane) in dst.chunks_exact_mut(p.plane()).enumerate() {
        let (top, rest) = plane.split_at_mut(g.pad * wp);
        top.fill(0.0);
        let (mid, bottom) = rest.split_at_mut(g.h * wp);
        bottom.fill(0.0);
        for (ih, out) in mid.chunks_exact_mut(wp).enumerate() {
            let src = &img[(c * g.h + ih) * w..(c * g.h + ih + 1) * w];
            if s == 2 && g.pad == 1 && w.is_multiple_of(2) {
                // the encoder's shape: padded column 2q (even phase, first) holds image
                // column 2q - 1, padded column 2q + 1 (odd phase) image column 2q; the two
                // padding columns are the even phase's first and the odd phase's last
                let (ev, od) = out.split_at_mut(wp / 2);
                ev[0] = 0.0;
                od[w / 2] = 0.0;
                for ((e, o), q) in ev[1..]
                    .iter_mut()
                    .zip(od.iter_mut())
                    .zip(src.chunks_exact(2))
                {
                    *o = q[0];
                    *e = q[1];
                }
                continue;
            }
            if s == 1 {
                out[..g.pad].fill(0.0);
                out[g.pad..g.pad + w].copy_from_slice(src);
                out[g.pad + w..].fill(0.0);
                continue;
            }
            row[..g.pad].fill(0.0);
            row[g.pad..g.pad + w].copy_from_slice(src);
            row[g.pad + w..wp].fill(0.0);
            split_row(&row[..wp], s, out);
        }
    }
}

/// [`pad_split`] for stride 2, pad 1 and width `W` (8, 16 or 32): `img` [C, h, W] into
/// `dst` [C, h + 2, W + 2], exactly its length. A split row is [0, s1, s3, .., s_{W-1}]
/// (the even phase: padded columns 0, 2, ..) then [s0, s2, .., s_{W-2}, 0] (the odd phase).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pad_split_s2p1_avx512<const W: usize>(img: &[f32], h: usize, dst: &mut [f32]) {
    use std::arch::x86_64::*;
    let wp = W + 2;
    let planes = img.len() / (h * W);
    assert!(
        matches!(W, 8 | 16 | 32) && h > 0,
        "pad_split: width {W}, height {h}"
    );
    assert!(img.len() == planes * h * W && dst.len() == planes * (h + 2) * wp);
    // vpermt2ps picks lane i from a (index < 16) or b (index - 16); Z: a zero lane of b
    const Z: i32 = 16;
    let z = _mm512_setzero_ps();
    // SAFETY: every load reads inside img's row r of plane c (W floats from (c h + r) W);
    // every store writes inside dst's plane c ((h + 2) wp floats from c (h + 2) wp): the
    // masks and offsets below stay within a row of wp floats.
    unsafe {
        for c in 0..planes {
            let plane = dst.as_mut_ptr().add(c * (h + 2) * wp);
            // the top and bottom padded rows
            let mut i = 0;
            while i + 16 <= wp {
                _mm512_storeu_ps(plane.add(i), z);
                _mm512_storeu_ps(plane.add((h + 1) * wp + i), z);
                i += 16;
            }
            let tail: __mmask16 = ((1u32 << (wp - i)) - 1) as u16;
            _mm512_mask_storeu_ps(plane.add(i), tail, z);
            _mm512_mask_storeu_ps(plane.add((h + 1) * wp + i), tail, z);
            for r in 0..h {
                let src = img.as_ptr().add((c * h + r) * W);
                let out = plane.add((r + 1) * wp);
                match W {
                    8 => {
                        // [0, s1, s3, s5, s7 | s0, s2, s4, s6, 0]
                        let a = _mm512_maskz_loadu_ps(0xff, src);
                        let idx = _mm512_setr_epi32(Z, 1, 3, 5, 7, 0, 2, 4, 6, Z, Z, Z, Z, Z, Z, Z);
                        _mm512_mask_storeu_ps(out, 0x3ff, _mm512_permutex2var_ps(a, idx, z));
                    }
                    16 => {
                        // [0, s1, .., s15 | s0, s2, .., s12] then [s14, 0]
                        let a = _mm512_loadu_ps(src);
                        let idx =
                            _mm512_setr_epi32(Z, 1, 3, 5, 7, 9, 11, 13, 15, 0, 2, 4, 6, 8, 10, 12);
                        _mm512_storeu_ps(out, _mm512_permutex2var_ps(a, idx, z));
                        let idx =
                            _mm512_setr_epi32(14, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z);
                        _mm512_mask_storeu_ps(out.add(16), 0x3, _mm512_permutex2var_ps(a, idx, z));
                    }
                    _ => {
                        // 0, [s1, s3, .., s31] | [s0, s2, .., s30], 0: a = s0..15, b = s16..31
                        let a = _mm512_loadu_ps(src);
                        let b = _mm512_loadu_ps(src.add(16));
                        let odd = _mm512_setr_epi32(
                            1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31,
                        );
                        let even = _mm512_setr_epi32(
                            0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30,
                        );
                        *out = 0.0;
                        _mm512_storeu_ps(out.add(1), _mm512_permutex2var_ps(a, odd, b));
                        _mm512_storeu_ps(out.add(17), _mm512_permutex2var_ps(a, even, b));
                        *out.add(33) = 0.0;
                    }
                }
            }
        }
    }
}

/// `out` = `row` with its columns regrouped by phase.
fn split_row(row: &[f32], stride: usize, out: &mut [f32]) {
    let w = row.len();
    if stride == 2 {
        // even columns, then odd ones (a deinterleave the compiler vectorises)
        let (ev, od) = out.split_at_mut(w.div_ceil(2));
        for ((e, o), q) in ev.iter_mut().zip(od.iter_mut()).zip(row.chunks_exact(2)) {
            *e = q[0];
            *o = q[1];
        }
        if w % 2 == 1 {
            ev[w / 2] = row[w - 1];
        }
        return;
    }
    let mut off = 0;
    for r in 0..stride.min(w) {
        for (d, v) in out[off..].iter_mut().zip(row[r..].iter().step_by(stride)) {
            *d = *v;
        }
        off += (w - r).div_ceil(stride);
    }
}

/// Copies `rows` runs of `W` floats: run i from `src[i * src_step..]` to `dst[i * W..]`.
/// `W` known at compile time makes each run a few vector moves.
#[inline(always)]
fn copy_runs<const W: usize>(src: &[f32], src_step: usize, dst: &mut [f32]) {
    for (i, d) in dst.chunks_exact_mut(W).enumerate() {
        let d: &mut [f32; W] = d.try_into().unwrap();
        d.copy_from_slice(&src[i * src_step..i * src_step + W]);
    }
}

/// [`copy_runs`] for any run length.
fn copy_runs_dyn(src: &[f32], src_step: usize, w: usize, dst: &mut [f32]) {
    match w {
        4 => copy_runs::<4>(src, src_step, dst),
        8 => copy_runs::<8>(src, src_step, dst),
        16 => copy_runs::<16>(src, src_step, dst),
        32 => copy_runs::<32>(src, src_step, dst),
        _ => {
            for (i, d) in dst.chunks_exact_mut(w).enumerate() {
                d.copy_from_slice(&src[i * src_step..i * src_step + w]);
            }
        }
    }
}

/// Adds `src`'s runs of `W` floats to `plane`: run i to `plane[first + i * step..]`. `W`
/// known at compile time makes each run a few vector adds; each element still receives
/// one add per run, in run order.
#[inline(always)]
fn add_runs<const W: usize>(src: &[f32], plane: &mut [f32], first: usize, step: usize) {
    for (i, line) in src.chunks_exact(W).enumerate() {
        let at = first + i * step;
        let d: &mut [f32; W] = (&mut plane[at..at + W]).try_into().unwrap();
        let l: &[f32; W] = line.try_into().unwrap();
        for (d, l) in d.iter_mut().zip(l) {
            *d += l;
        }
    }
}

/// [`add_runs`] for any run length `w`.
fn add_runs_dyn(src: &[f32], w: usize, plane: &mut [f32], first: usize, step: usize) {
    match w {
        4 => add_runs::<4>(src, plane, first, step),
        8 => add_runs::<8>(src, plane, first, step),
        16 => add_runs::<16>(src, plane, first, step),
        32 => add_runs::<32>(src, plane, first, step),
        _ => {
            for (i, line) in src.chunks_exact(w).enumerate() {
                let at = first + i * step;
                for (d, v) in plane[at..at + w].iter_mut().zip(line) {
                    *d += v;
                }
            }
        }
    }
}

/// Writes image `img` [C, H, W] as columns `off .. off + Ho Wo` of `cols` [CKK, stride].
/// Every element of those columns is written (zeros for the padding). `p` is
/// `Padded::new(g)`, `split` scratch of [`Padded::scratch`] floats.
#[allow(clippy::too_many_arguments)]
fn im2col(
    img: &[f32],
    g: &Geom,
    p: &Padded,
    cols: &mut [f32],
    stride: usize,
    off: usize,
    split: &mut [f32],
) {
    let (ho, wo, k) = (g.ho(), g.wo(), g.k);
    let (padded, row) = split.split_at_mut(p.len(g));
    pad_split(img, g, p, padded, row);
    let plane_len = p.plane();
    for c in 0..g.cin {
        let plane = &padded[c * plane_len..(c + 1) * plane_len];
        for ki in 0..k {
            for (kj, &start) in p.start.iter().enumerate() {
                let r = (c * k + ki) * k + kj;
                let dst = &mut cols[r * stride + off..r * stride + off + ho * wo];
                // output row oh reads padded row oh * stride + ki
                let first = ki * p.wp + start;
                copy_runs_dyn(&plane[first..], g.stride * p.wp, wo, dst);
            }
        }
    }
}

/// Writes into `img` [C, H, W] (every element) the image that columns `off .. off + Ho Wo` of
/// `cols` [CKK, stride] scatter-add to. Each pixel receives its terms in (channel, kernel
/// row, kernel column, output row) order, into a zeroed padded copy whose border is then
/// dropped. `p` is `Padded::new(g)`, `split` scratch of [`Padded::scratch`] floats.
#[allow(clippy::too_many_arguments)]
fn col2im(
    cols: &[f32],
    stride: usize,
    off: usize,
    g: &Geom,
    p: &Padded,
    img: &mut [MaybeUninit<f32>],
    split: &mut [f32],
) {
    let (ho, wo, k) = (g.ho(), g.wo(), g.k);
    let (acc, _) = split.split_at_mut(p.len(g));
    acc.fill(0.0);
    let plane_len = p.plane();
    for c in 0..g.cin {
        let plane = &mut acc[c * plane_len..(c + 1) * plane_len];
        for ki in 0..k {
            for (kj, &start) in p.start.iter().enumerate() {
                let r = (c * k + ki) * k + kj;
                let src = &cols[r * stride + off..r * stride + off + ho * wo];
                // output row oh adds into padded row oh * stride + ki
                add_runs_dyn(src, wo, plane, ki * p.wp + start, g.stride * p.wp);
            }
        }
    }
    // the interior, phases merged back
    for (c, out) in img.chunks_exact_mut(g.h * g.w).enumerate() {
        let plane = &acc[c * plane_len..(c + 1) * plane_len];
        for (ih, o) in out.chunks_exact_mut(g.w).enumerate() {
            let src = &plane[(ih + g.pad) * p.wp..(ih + g.pad + 1) * p.wp];
            if g.stride == 2 && g.pad == 1 && g.w.is_multiple_of(2) {
                // the encoder's shape: image column 2q is padded column 2q + 1 (the odd
                // phase's q-th), column 2q + 1 is padded column 2q + 2 (the even phase's
                // (q + 1)-th)
                let (ev, od) = src.split_at(p.wp / 2);
                for ((pair, e), d) in o.chunks_exact_mut(2).zip(&ev[1..]).zip(od) {
                    pair[0].write(*d);
                    pair[1].write(*e);
                }
            } else if g.stride == 1 {
                for (d, v) in o.iter_mut().zip(&src[g.pad..g.pad + g.w]) {
                    d.write(*v);
                }
            } else {
                for (d, &at) in o.iter_mut().zip(&p.interior) {
                    d.write(src[at]);
                }
            }
        }
    }
}

/// A per-thread scratch buffer of at least `n` floats, reused across calls (no allocation,
/// no zeroing: callers write every element they read).
fn with_scratch<R>(slot: usize, n: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    thread_local! {
        static SCRATCH: [std::cell::RefCell<Vec<f32>>; 3] = Default::default();
    }
    SCRATCH.with(|s| {
        let mut v = s[slot].borrow_mut();
        if v.len() < n {
            v.resize(n, 0.0);
        }
        f(&mut v[..n])
    })
}

/// A vector of `n` floats, every one written by `fill`, with no zeroing pass first: the
/// kernels' outputs are overwritten whole, and zeroing them cost a memset per output (about
/// 5% of a QT-Opt step at 32 x 32).
///
/// # Safety
/// `fill` must write every element of the slice it is given.
pub(crate) unsafe fn written(n: usize, fill: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<f32> {
    let mut v = Vec::with_capacity(n);
    fill(&mut v.spare_capacity_mut()[..n]);
    // SAFETY: the caller's `fill` initialised all n elements.
    unsafe { v.set_len(n) };
    v
}

/// Forward: x [B, C, H, W], w [O, C, K, K], bias [O] -> y [B, O, Ho, Wo].
pub fn forward(x: &[f32], w: &[f32], bias: Option<&[f32]>, g: &Geom) -> Vec<f32> {
    forward_act(x, w, bias, g, false)
}

/// [`forward`], then max(0, y) when `relu` (applied while the output is written).
pub fn forward_act(x: &[f32], w: &[f32], bias: Option<&[f32]>, g: &Geom, relu: bool) -> Vec<f32> {
    assert!(g.valid(), "conv: invalid geometry {g:?}");
    assert_eq!(x.len(), g.batch * g.img_in(), "conv: input size");
    assert_eq!(w.len(), g.cout * g.ckk(), "conv: weight size");
    let (hw, ckk, o) = (g.hw_out(), g.ckk(), g.cout);
    let nb = g.chunk();
    // SAFETY: the chunks cover y, and forward_chunk writes every element of its chunk
    // (every output channel of every image in it).
    unsafe {
        written(g.batch * g.img_out(), |y| {
            y.par_chunks_mut(nb * g.img_out())
                .zip(x.par_chunks(nb * g.img_in()))
                .for_each(|(yc, xc)| {
                    let imgs = xc.len() / g.img_in();
                    let n = imgs * hw;
                    with_scratch(0, ckk * n, |cols| {
                        with_scratch(1, o * n, |out| {
                            forward_chunk(xc, w, bias, g, imgs, cols, out, yc, relu);
                        })
                    });
                })
        })
    }
}

/// One chunk of [`forward`]: `cols` [CKK, n] and `out` [O, n] are scratch.
#[allow(clippy::too_many_arguments)]
fn forward_chunk(
    xc: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    g: &Geom,
    imgs: usize,
    cols: &mut [f32],
    out: &mut [f32],
    yc: &mut [MaybeUninit<f32>],
    relu: bool,
) {
    let (hw, ckk, o) = (g.hw_out(), g.ckk(), g.cout);
    let n = imgs * hw;
    let p = Padded::new(g);
    with_scratch(2, p.scratch(g), |split| {
        for j in 0..imgs {
            im2col(
                &xc[j * g.img_in()..(j + 1) * g.img_in()],
                g,
                &p,
                cols,
                n,
                j * hw,
                split,
            );
        }
    });
    sgemm((o, n, ckk), out, n, w, (ckk, 1), cols, (n, 1)); // [O, n]
    for j in 0..imgs {
        for oc in 0..o {
            let b = bias.map_or(0.0, |b| b[oc]);
            let src = &out[oc * n + j * hw..oc * n + (j + 1) * hw];
            let dst = &mut yc[j * g.img_out() + oc * hw..j * g.img_out() + (oc + 1) * hw];
            if relu {
                for (d, s) in dst.iter_mut().zip(src) {
                    d.write((s + b).max(0.0));
                }
            } else {
                for (d, s) in dst.iter_mut().zip(src) {
                    d.write(s + b);
                }
            }
        }
    }
}

/// Gradients of one conv2d.
pub struct Grads {
    /// dL/dx [B, C, H, W], when asked for.
    pub x: Option<Vec<f32>>,
    /// dL/dw [O, C, K, K].
    pub w: Vec<f32>,
    /// dL/dbias [O].
    pub bias: Vec<f32>,
}

/// Backward: x [B, C, H, W], w [O, C, K, K], dy [B, O, Ho, Wo] -> the three gradients.
pub fn backward(x: &[f32], w: &[f32], dy: &[f32], g: &Geom, need_x: bool) -> Grads {
    assert!(g.valid(), "conv: invalid geometry {g:?}");
    assert_eq!(x.len(), g.batch * g.img_in(), "conv: input size");
    assert_eq!(w.len(), g.cout * g.ckk(), "conv: weight size");
    assert_eq!(
        dy.len(),
        g.batch * g.img_out(),
        "conv: output-gradient size"
    );
    let (hw, ckk, o) = (g.hw_out(), g.ckk(), g.cout);
    let nb = g.chunk();
    let chunks = g.batch.div_ceil(nb);
    // One chunk: its partial dW and dbias, and (optionally) its images' dx.
    let work = |ci: usize, dxc: Option<&mut [MaybeUninit<f32>]>| -> (Vec<f32>, Vec<f32>) {
        let b0 = ci * nb;
        let imgs = nb.min(g.batch - b0);
        let n = imgs * hw;
        with_scratch(0, ckk * n, |cols| {
            with_scratch(1, o * n, |dyc| {
                backward_chunk(x, w, dy, g, b0, imgs, cols, dyc, dxc)
            })
        })
    };
    // per chunk: its partial (dW, dbias)
    let (dx, parts) = if need_x {
        let mut parts = Vec::new();
        // SAFETY: the chunks cover dx, and col2im writes every element of each image.
        let dx = unsafe {
            written(g.batch * g.img_in(), |dx| {
                parts = dx
                    .par_chunks_mut(nb * g.img_in())
                    .enumerate()
                    .map(|(ci, dxc)| work(ci, Some(dxc)))
                    .collect();
            })
        };
        (Some(dx), parts)
    } else {
        let parts = (0..chunks)
            .into_par_iter()
            .map(|ci| work(ci, None))
            .collect::<Vec<_>>();
        (None, parts)
    };
    // fixed-order reduction over chunks: the same sums for any thread count
    let mut dw = vec![0.0f32; o * ckk];
    let mut db = vec![0.0f32; o];
    for (pw, pb) in &parts {
        for (a, b) in dw.iter_mut().zip(pw) {
            *a += b;
        }
        for (a, b) in db.iter_mut().zip(pb) {
            *a += b;
        }
    }
    Grads {
        x: dx,
        w: dw,
        bias: db,
    }
}

/// One chunk of [`backward`] (images `b0 .. b0 + imgs`): its partial dW and dbias, and its
/// images' dx when `dxc` is given. `cols` [CKK, n] and `dyc` [O, n] are scratch.
#[allow(clippy::too_many_arguments)]
fn backward_chunk(
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    g: &Geom,
    b0: usize,
    imgs: usize,
    cols: &mut [f32],
    dyc: &mut [f32],
    dxc: Option<&mut [MaybeUninit<f32>]>,
) -> (Vec<f32>, Vec<f32>) {
    let (hw, ckk, o) = (g.hw_out(), g.ckk(), g.cout);
    let n = imgs * hw;
    let p = Padded::new(g);
    with_scratch(2, p.scratch(g), |split| {
        for j in 0..imgs {
            let img = b0 + j;
            im2col(
                &x[img * g.img_in()..(img + 1) * g.img_in()],
                g,
                &p,
                cols,
                n,
                j * hw,
                split,
            );
        }
    });
    for j in 0..imgs {
        let img = b0 + j;
        for oc in 0..o {
            let src = &dy[img * g.img_out() + oc * hw..img * g.img_out() + (oc + 1) * hw];
            dyc[oc * n + j * hw..oc * n + (j + 1) * hw].copy_from_slice(src);
        }
    }
    let mut dw = vec![0.0f32; o * ckk];
    // dW [O, CKK] = dY [O, n] @ cols^T [n, CKK]
    sgemm((o, ckk, n), &mut dw, ckk, dyc, (n, 1), cols, (1, n));
    let db: Vec<f32> = (0..o)
        .map(|oc| dyc[oc * n..(oc + 1) * n].iter().sum())
        .collect();
    if let Some(dxc) = dxc {
        // dcols [CKK, n] = W^T [CKK, O] @ dY [O, n], into the cols buffer
        sgemm((ckk, n, o), cols, n, w, (1, ckk), dyc, (n, 1));
        with_scratch(2, p.scratch(g), |split| {
            for j in 0..imgs {
                let dst = &mut dxc[j * g.img_in()..(j + 1) * g.img_in()];
                col2im(cols, n, j * hw, g, &p, dst, split);
            }
        });
    }
    (dw, db)
}

/// Direct-loop conv2d forward and backward: the known answer for the tests.
pub mod reference {
    use super::Geom;

    fn at(
        g: &Geom,
        b: usize,
        c: usize,
        oh: usize,
        ow: usize,
        ki: usize,
        kj: usize,
    ) -> Option<usize> {
        let ih = (oh * g.stride + ki) as isize - g.pad as isize;
        let iw = (ow * g.stride + kj) as isize - g.pad as isize;
        if ih < 0 || iw < 0 || ih >= g.h as isize || iw >= g.w as isize {
            return None;
        }
        Some(((b * g.cin + c) * g.h + ih as usize) * g.w + iw as usize)
    }

    pub fn forward(x: &[f32], w: &[f32], bias: &[f32], g: &Geom) -> Vec<f32> {
        let (ho, wo, k) = (g.ho(), g.wo(), g.k);
        let mut y = vec![0.0f32; g.batch * g.cout * ho * wo];
        for b in 0..g.batch {
            for o in 0..g.cout {
                for oh in 0..ho {
                    for ow in 0..wo {
                        let mut s = bias[o] as f64;
                        for c in 0..g.cin {
                            for ki in 0..k {
                                for kj in 0..k {
                                    if let Some(i) = at(g, b, c, oh, ow, ki, kj) {
                                        s += x[i] as f64
                                            * w[((o * g.cin + c) * k + ki) * k + kj] as f64;
                                    }
                                }
                            }
                        }
                        y[((b * g.cout + o) * ho + oh) * wo + ow] = s as f32;
                    }
                }
            }
        }
        y
    }

    /// (dx, dw, dbias).
    pub fn backward(x: &[f32], w: &[f32], dy: &[f32], g: &Geom) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (ho, wo, k) = (g.ho(), g.wo(), g.k);
        let mut dx = vec![0.0f64; x.len()];
        let mut dw = vec![0.0f64; w.len()];
        let mut db = vec![0.0f64; g.cout];
        for b in 0..g.batch {
            for o in 0..g.cout {
                for oh in 0..ho {
                    for ow in 0..wo {
                        let d = dy[((b * g.cout + o) * ho + oh) * wo + ow] as f64;
                        db[o] += d;
                        for c in 0..g.cin {
                            for ki in 0..k {
                                for kj in 0..k {
                                    if let Some(i) = at(g, b, c, oh, ow, ki, kj) {
                                        let wi = ((o * g.cin + c) * k + ki) * k + kj;
                                        dx[i] += d * w[wi] as f64;
                                        dw[wi] += d * x[i] as f64;
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        let f = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect();
        (f(dx), f(dw), f(db))
    }
}

// ------------------------------------------------------------ burn glue

/// A contiguous copy (or view) of `t` when it holds f32, else `None` (then burn's op runs).
/// Shared with [`super::batchnorm`].
pub(super) fn flex_f32(t: &FlexTensor) -> Option<FlexTensor> {
    (t.dtype() == DType::F32).then(|| t.to_contiguous())
}

/// A flex tensor of `shape` owning `v`.
pub(super) fn flex_vec(v: Vec<f32>, shape: &[usize]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(v, shape.to_vec()))
}

fn geom(x: &FlexTensor, w: &FlexTensor, stride: usize, pad: usize) -> Option<Geom> {
    use burn::backend::TensorMetadata;
    let xs = x.shape();
    let ws = w.shape();
    if xs.num_dims() != 4 || ws.num_dims() != 4 || ws[2] != ws[3] || ws[1] != xs[1] {
        return None;
    }
    let g = Geom {
        batch: xs[0],
        cin: xs[1],
        h: xs[2],
        w: xs[3],
        cout: ws[0],
        k: ws[2],
        stride,
        pad,
    };
    g.valid().then_some(g)
}

fn run_forward(x: &FlexTensor, w: &FlexTensor, b: &FlexTensor, g: &Geom, relu: bool) -> FlexTensor {
    let y = forward_act(
        x.storage::<f32>(),
        w.storage::<f32>(),
        Some(b.storage::<f32>()),
        g,
        relu,
    );
    flex_vec(y, &[g.batch, g.cout, g.ho(), g.wo()])
}

#[derive(Debug)]
struct ConvBackward;

impl Backward<Flex, 3> for ConvBackward {
    /// The contiguous f32 input and weight, and the shape.
    type State = (FlexTensor, FlexTensor, Geom);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_w, node_b] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node).to_contiguous();
        let (x, w, g) = ops.state;
        let r = backward(
            x.storage::<f32>(),
            w.storage::<f32>(),
            dy.storage::<f32>(),
            &g,
            node_x.is_some(),
        );
        if let (Some(node), Some(dx)) = (node_x, r.x) {
            grads.register::<Flex>(node.id, flex_vec(dx, &[g.batch, g.cin, g.h, g.w]));
        }
        if let Some(node) = node_w {
            grads.register::<Flex>(node.id, flex_vec(r.w, &[g.cout, g.cin, g.k, g.k]));
        }
        if let Some(node) = node_b {
            grads.register::<Flex>(node.id, flex_vec(r.bias, &[g.cout]));
        }
    }
}

type AdTensor = burn::backend::tensor::FloatTensor<Autodiff<Flex>>;

/// The flex paths; `None` where the tensors are not all f32 flex tensors (then burn's conv2d).
fn flex_conv(
    x: &Tensor<4>,
    w: &Tensor<4>,
    b: &Tensor<1>,
    stride: usize,
    pad: usize,
    relu: bool,
) -> Option<Tensor<4>> {
    // untracked flex: eval-mode encoders and the searches
    if let (Ok(xp), Ok(wp), Ok(bp)) = (
        x.clone().try_into_primitive::<Flex>(),
        w.clone().try_into_primitive::<Flex>(),
        b.clone().try_into_primitive::<Flex>(),
    ) {
        let (xp, wp, bp) = (flex_f32(&xp)?, flex_f32(&wp)?, flex_f32(&bp)?);
        let g = geom(&xp, &wp, stride, pad)?;
        return Some(Tensor::from_primitive::<Flex>(run_forward(
            &xp, &wp, &bp, &g, relu,
        )));
    }
    if relu {
        return None; // the training path fuses its ReLU into BatchNorm instead
    }
    // autodiff flex; a plain input (the observation) enters as an untracked leaf
    let lift = |t: Tensor<4>| -> Option<AdTensor> {
        match t.clone().try_into_primitive::<Autodiff<Flex>>() {
            Ok(a) => Some(a),
            Err(_) => t.try_into_primitive::<Flex>().ok().map(AdTensor::new),
        }
    };
    let xa = lift(x.clone())?;
    let wa = w.clone().try_into_primitive::<Autodiff<Flex>>().ok()?;
    let ba = b.clone().try_into_primitive::<Autodiff<Flex>>().ok()?;
    let (xp, wp, bp) = (
        flex_f32(xa.primitive())?,
        flex_f32(wa.primitive())?,
        flex_f32(ba.primitive())?,
    );
    let g = geom(&xp, &wp, stride, pad)?;
    let out = match ConvBackward
        .prepare::<NoCheckpointing>([xa.node(), wa.node(), ba.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let y = run_forward(&xp, &wp, &bp, &g, false);
            prep.finish((xp, wp, g), y)
        }
        OpsKind::UnTracked(prep) => prep.finish(run_forward(&xp, &wp, &bp, &g, false)),
    };
    Some(Tensor::from_primitive::<Autodiff<Flex>>(out))
}

/// y = conv2d(x, w) + bias with a square kernel, `stride` and `pad` on both axes.
/// x [B, C, H, W], w [O, C, K, K], bias [O] -> [B, O, Ho, Wo].
pub fn conv2d(x: Tensor<4>, w: Tensor<4>, bias: Tensor<1>, stride: usize, pad: usize) -> Tensor<4> {
    if let Some(y) = flex_conv(&x, &w, &bias, stride, pad, false) {
        return y;
    }
    burn::tensor::module::conv2d(
        x,
        w,
        Some(bias),
        ConvOptions::new([stride, stride], [pad, pad], [1, 1], 1),
    )
}

/// relu(conv2d(x, w) + bias), fused into one pass on untracked flex tensors (the eval-mode
/// encoders). Shapes as [`conv2d`].
pub fn conv2d_relu(
    x: Tensor<4>,
    w: Tensor<4>,
    bias: Tensor<1>,
    stride: usize,
    pad: usize,
) -> Tensor<4> {
    if let Some(y) = flex_conv(&x, &w, &bias, stride, pad, true) {
        return y;
    }
    burn::tensor::activation::relu(conv2d(x, w, bias, stride, pad))
}

/// Whether [`conv2d`] takes this crate's path for these tensors (for tests and benchmarks).
pub fn uses_fast_path(x: &Tensor<4>, w: &Tensor<4>, bias: &Tensor<1>) -> bool {
    let dims = w.dims();
    flex_conv(x, w, bias, 1, dims[2] / 2, false).is_some()
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::learner::test_values as seeded;

    /// Odd and even sides, strides 1-3, paddings 0-2, kernels 1-5.
    fn geoms() -> Vec<Geom> {
        let mut v = Vec::new();
        for &(h, w) in &[(7, 5), (8, 8), (5, 9), (3, 3), (5, 6), (4, 32)] {
            for k in [1, 3, 5] {
                for stride in 1..=3 {
                    for pad in 0..=2 {
                        let g = Geom {
                            batch: 1,
                            cin: 3,
                            h,
                            w,
                            cout: 2,
                            k,
                            stride,
                            pad,
                        };
                        if g.valid() {
                            v.push(g);
                        }
                    }
                }
            }
        }
        v
    }

    /// The input pixel that column (oh, ow) of kernel tap (ki, kj) reads, if inside.
    fn tap(g: &Geom, oh: usize, ow: usize, ki: usize, kj: usize) -> Option<(usize, usize)> {
        let ih = (oh * g.stride + ki) as isize - g.pad as isize;
        let iw = (ow * g.stride + kj) as isize - g.pad as isize;
        (ih >= 0 && iw >= 0 && ih < g.h as isize && iw < g.w as isize)
            .then_some((ih as usize, iw as usize))
    }

    #[test]
    fn im2col_writes_exactly_the_definition() {
        for g in geoms() {
            let img = seeded(g.img_in(), 3);
            let (ho, wo, hw) = (g.ho(), g.wo(), g.hw_out());
            // two images side by side, the second at column offset hw: stride 2 hw + 1
            let stride = 2 * hw + 1;
            let mut cols = vec![f32::NAN; g.ckk() * stride];
            let p = Padded::new(&g);
            let mut split = vec![f32::NAN; p.scratch(&g)];
            im2col(&img, &g, &p, &mut cols, stride, hw, &mut split);
            for c in 0..g.cin {
                for ki in 0..g.k {
                    for kj in 0..g.k {
                        let r = (c * g.k + ki) * g.k + kj;
                        for oh in 0..ho {
                            for ow in 0..wo {
                                let want = tap(&g, oh, ow, ki, kj)
                                    .map_or(0.0, |(ih, iw)| img[(c * g.h + ih) * g.w + iw]);
                                let got = cols[r * stride + hw + oh * wo + ow];
                                assert_eq!(got.to_bits(), want.to_bits(), "{g:?}");
                            }
                        }
                        // the columns of the other image are left alone
                        assert!(cols[r * stride..r * stride + hw].iter().all(|v| v.is_nan()));
                    }
                }
            }
        }
    }

    /// Every build's padded, phase-split copy against its definition, on the encoder's
    /// widths (the AVX-512 build's own path) and others, with odd and even heights.
    #[test]
    fn pad_split_writes_exactly_the_definition_in_every_build() {
        for isa in Isa::runnable() {
            for (h, w) in [(8, 8), (5, 16), (32, 32), (1, 8), (3, 10), (4, 7)] {
                for (stride, pad) in [(2, 1), (1, 1), (2, 0), (3, 2)] {
                    let g = Geom {
                        batch: 1,
                        cin: 3,
                        h,
                        w,
                        cout: 1,
                        k: 3,
                        stride,
                        pad,
                    };
                    let img = seeded(g.img_in(), 7);
                    let p = Padded::new(&g);
                    let mut dst = vec![f32::NAN; p.len(&g)];
                    let mut row = vec![f32::NAN; p.wp];
                    pad_split_on(isa, &img, &g, &p, &mut dst, &mut row);
                    for c in 0..g.cin {
                        for ph in 0..p.hp {
                            for pc in 0..p.wp {
                                let at = phase_offset(p.wp, stride, pc % stride) + pc / stride;
                                let inside =
                                    (pad..pad + h).contains(&ph) && (pad..pad + w).contains(&pc);
                                let want = if inside {
                                    img[(c * h + ph - pad) * w + pc - pad]
                                } else {
                                    0.0
                                };
                                let got = dst[c * p.plane() + ph * p.wp + at];
                                assert_eq!(got.to_bits(), want.to_bits(), "{isa:?} {g:?}");
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn col2im_adds_in_the_documented_order_bit_for_bit() {
        for g in geoms() {
            let hw = g.hw_out();
            let stride = hw + 2;
            let cols = seeded(g.ckk() * stride, 5);
            let mut img = vec![MaybeUninit::new(f32::NAN); g.img_in()];
            let p = Padded::new(&g);
            let mut split = vec![f32::NAN; p.scratch(&g)];
            col2im(&cols, stride, 1, &g, &p, &mut img, &mut split);
            // SAFETY: initialised (NaN) above, then overwritten
            let img: Vec<f32> = img.iter().map(|v| unsafe { v.assume_init() }).collect();
            let mut want = vec![0.0f32; g.img_in()];
            for c in 0..g.cin {
                for ki in 0..g.k {
                    for kj in 0..g.k {
                        let r = (c * g.k + ki) * g.k + kj;
                        for oh in 0..g.ho() {
                            for ow in 0..g.wo() {
                                if let Some((ih, iw)) = tap(&g, oh, ow, ki, kj) {
                                    want[(c * g.h + ih) * g.w + iw] +=
                                        cols[r * stride + 1 + oh * g.wo() + ow];
                                }
                            }
                        }
                    }
                }
            }
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&img), bits(&want), "{g:?}");
        }
    }
}
