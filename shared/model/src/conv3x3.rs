//! The 3x3 convolution (stride 1, padding 1, no bias) as one training op with its own
//! backward, on the Flex CPU backend.
//!
//! [`crate::gemm::conv3x3`] builds the convolution from burn ops (pad, nine slices,
//! concatenation, a matrix product). Its backward is then burn's backward of each of those
//! ops: every slice's gradient is a zero-filled copy of the padded input with the slice
//! written in, and autodiff sums the nine. That data movement was about half of the
//! backward's CPU. Here the whole layer is one op, and both passes work in one index space.
//!
//! **The row span.** The input is padded to `Hp x Wp = (H + 2) x (W + 2)` and each plane is
//! read as one row of `Hp * Wp` values. Output cell `(i, j)` gets index `t = i * Wp + j`, and
//! tap `(ky, kx)` reads the padded input at `t + ky * Wp + kx`. So tap `k` of all outputs is
//! one contiguous run of `L = (H - 1) * Wp + W` values per channel, starting at
//! `s_k = ky * Wp + kx`. The span holds `Wp - W` junk values at the end of each output row:
//! the forward drops them, and the backward sets the output gradient to 0 there, so they
//! add nothing. Every pass is then a matrix product over contiguous or strided views, plus
//! one copy in and one copy out:
//! - forward with at least as many outputs as inputs: im2col rows `(c, k)` are contiguous
//!   copies of the padded input (no border handling), times the weight as it is stored;
//! - forward with fewer outputs than inputs (the first layer, 45 to 8 channels): the nine
//!   taps' products over the whole padded plane, `[9 O, Hp Wp]`, then each tap's plane added
//!   at its offset (the copies are O planes, not 9 C);
//! - weight gradient: per tap, the output gradient `[O, L]` times the padded input's run
//!   `k` transposed (a strided view, nothing copied);
//! - input gradient (skipped when the input takes none, as the network's input does): per
//!   tap, the weight's tap transposed times the output gradient, added into the padded
//!   input gradient's run `k`; then the border is dropped.
//!
//! The values are the convolution's up to float rounding (the tests compare them and both
//! gradients with burn's own `Conv2d`).

use burn::backend::autodiff::Autodiff;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Dispatch, Flex, backend_extension};
use burn::tensor::{DType, Tensor, TensorData};

/// The shapes of one 3x3 convolution: `x [b, c, h, w]`, `weight [o, c, 3, 3]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvDims {
    /// Batch.
    pub b: usize,
    /// Input channels.
    pub c: usize,
    /// Output channels.
    pub o: usize,
    /// Height.
    pub h: usize,
    /// Width.
    pub w: usize,
}

const TAPS: usize = 9;

impl ConvDims {
    /// Padded row length `W + 2`.
    fn wp(self) -> usize {
        self.w + 2
    }

    /// Padded plane `(H + 2) (W + 2)`.
    fn plane(self) -> usize {
        (self.h + 2) * self.wp()
    }

    /// The span `L = (H - 1) (W + 2) + W` of output indices `t = i (W + 2) + j`.
    fn span(self) -> usize {
        (self.h - 1) * self.wp() + self.w
    }

    /// Start of tap `k = 3 ky + kx` in a padded plane.
    fn tap_start(self, k: usize) -> usize {
        (k / 3) * self.wp() + k % 3
    }
}

/// `x [b, c, h, w]` conv `weight [o, c, 3, 3]`, padding 1: one op with its own backward.
/// Falls back to [`crate::gemm::conv3x3`]'s burn ops when the tensors are not f32 or a
/// dimension is zero.
pub fn conv3x3(x: Tensor<4>, weight: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let [o, ..] = weight.dims();
    let dims = ConvDims { b, c, o, h, w };
    if x.dtype() != DType::F32 || weight.dtype() != DType::F32 || b * c * o * h * w == 0 {
        return crate::gemm::conv3x3(x, weight);
    }
    Tensor::from_dispatch(<Dispatch as Conv3x3Backend>::occ_conv3x3(
        x.into_dispatch(),
        weight.into_dispatch(),
        dims,
    ))
}

/// The op, routed by burn's dispatch to Flex or to Flex under autodiff.
#[backend_extension(Flex, Autodiff)]
pub trait Conv3x3Backend: Backend {
    /// `x [b, c, h, w]` conv `weight [o, c, 3, 3]`, stride 1, padding 1, no bias.
    fn occ_conv3x3(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        dims: ConvDims,
    ) -> FloatTensor<Self>;
}

/// The f32 values of a Flex tensor, contiguous (a copy only when it is a strided view).
pub(crate) fn values(t: &FlexTensor) -> std::borrow::Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(
            t.to_contiguous()
                .as_slice::<f32>()
                .map(<[f32]>::to_vec)
                .unwrap_or_default(),
        ),
    }
}

/// A contiguous Flex tensor of `values` in `shape`.
pub(crate) fn flex(values: Vec<f32>, shape: &[usize]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape.to_vec()))
}

/// A layer op of an input and a weight, computed on f32 slices: what [`OpBackward`],
/// [`flex_forward`] and [`autodiff_forward`] need to make it a Flex op with a backward.
pub(crate) trait WeightOp: std::fmt::Debug + Send + Sync + 'static {
    /// The layer's shapes.
    type Dims: Copy + std::fmt::Debug + Send + Sync + 'static;
    /// `(x, weight, y)` shapes.
    fn shapes(d: Self::Dims) -> [[usize; 4]; 3];
    /// `y` from `x` and `weight`.
    fn forward(x: &[f32], weight: &[f32], d: Self::Dims) -> Vec<f32>;
    /// The input gradient (only when `need_dx`) and the weight gradient of `grad`.
    fn backward(
        x: &[f32],
        weight: &[f32],
        grad: &[f32],
        d: Self::Dims,
        need_dx: bool,
    ) -> (Option<Vec<f32>>, Vec<f32>);
}

/// [`WeightOp::forward`] on Flex tensors.
pub(crate) fn flex_forward<K: WeightOp>(
    x: &FlexTensor,
    weight: &FlexTensor,
    d: K::Dims,
) -> FlexTensor {
    flex(K::forward(&values(x), &values(weight), d), &K::shapes(d)[2])
}

/// The backward step of a [`WeightOp`].
#[derive(Debug)]
pub(crate) struct OpBackward<K>(std::marker::PhantomData<K>);

impl<K: WeightOp> Backward<Flex, 2> for OpBackward<K> {
    type State = (FlexTensor, FlexTensor, K::Dims);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_w] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (x, weight, dims) = ops.state;
        let [x_shape, w_shape, _] = K::shapes(dims);
        let (dx, dw) = K::backward(
            &values(&x),
            &values(&weight),
            &values(&grad),
            dims,
            node_x.is_some(),
        );
        if let (Some(node), Some(dx)) = (node_x, dx) {
            grads.register::<Flex>(node.id, flex(dx, &x_shape));
        }
        if let Some(node) = node_w {
            grads.register::<Flex>(node.id, flex(dw, &w_shape));
        }
    }
}

/// A [`WeightOp`] under autodiff: tracked when the input or the weight is.
pub(crate) fn autodiff_forward<K: WeightOp, C: CheckpointStrategy>(
    x: FloatTensor<Autodiff<Flex, C>>,
    weight: FloatTensor<Autodiff<Flex, C>>,
    dims: K::Dims,
) -> FloatTensor<Autodiff<Flex, C>> {
    match OpBackward::<K>(std::marker::PhantomData)
        .prepare::<C>([x.node(), weight.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let (x, weight) = (x.primitive().clone(), weight.primitive().clone());
            let y = flex_forward::<K>(&x, &weight, dims);
            prep.finish((x, weight, dims), y)
        }
        OpsKind::UnTracked(prep) => {
            prep.finish(flex_forward::<K>(x.primitive(), weight.primitive(), dims))
        }
    }
}

/// The 3x3 convolution as a [`WeightOp`].
#[derive(Debug)]
struct Conv3x3;

impl WeightOp for Conv3x3 {
    type Dims = ConvDims;

    fn shapes(d: ConvDims) -> [[usize; 4]; 3] {
        [[d.b, d.c, d.h, d.w], [d.o, d.c, 3, 3], [d.b, d.o, d.h, d.w]]
    }

    /// The forward: `y [b, o, h, w]`.
    fn forward(x: &[f32], weight: &[f32], d: ConvDims) -> Vec<f32> {
        let (c, o, span, plane) = (d.c, d.o, d.span(), d.plane());
        let in_len = c * d.h * d.w;
        let mut y = Vec::with_capacity(d.b * o * d.h * d.w);
        let mut xp = scratch(c * plane);
        let mut ys = scratch(o * span);
        for bi in 0..d.b {
            pad(&x[bi * in_len..(bi + 1) * in_len], c, d, &mut xp);
            if o >= c {
                // im2col row c * 9 + k is the padded channel c's run from tap k's start, so the
                // weight `[o, c, 3, 3]` is the left factor as stored.
                let mut cols = scratch(c * TAPS * span);
                for ch in 0..c {
                    for k in 0..TAPS {
                        let src = ch * plane + d.tap_start(k);
                        let dst = (ch * TAPS + k) * span;
                        cols[dst..dst + span].copy_from_slice(&xp[src..src + span]);
                    }
                }
                gemm(
                    o,
                    span,
                    c * TAPS,
                    &mut ys,
                    (0, span, 1),
                    false,
                    View::new(weight, 0, c * TAPS, 1),
                    View::new(&cols, 0, span, 1),
                );
                release(cols);
            } else {
                // Row k * o + oc of the taps' product is output channel oc's tap k over the
                // whole padded plane; the output adds the nine at their offsets.
                let mut taps = vec![0.0f32; TAPS * o * c];
                for oc in 0..o {
                    for ch in 0..c {
                        for k in 0..TAPS {
                            taps[(k * o + oc) * c + ch] = weight[(oc * c + ch) * TAPS + k];
                        }
                    }
                }
                let mut z = scratch(TAPS * o * plane);
                gemm(
                    TAPS * o,
                    plane,
                    c,
                    &mut z,
                    (0, plane, 1),
                    false,
                    View::new(&taps, 0, c, 1),
                    View::new(&xp, 0, plane, 1),
                );
                for oc in 0..o {
                    let acc = &mut ys[oc * span..(oc + 1) * span];
                    acc.copy_from_slice(&z[oc * plane..][..span]);
                    for k in 1..TAPS {
                        let src = &z[(k * o + oc) * plane + d.tap_start(k)..][..span];
                        for (a, v) in acc.iter_mut().zip(src) {
                            *a += v;
                        }
                    }
                }
                release(z);
            }
            gather(&ys, o, span, 0, d, &mut y);
        }
        release(ys);
        release(xp);
        y
    }

    /// The backward of the forward for the output gradient `grad [b, o, h, w]`: the input
    /// gradient `[b, c, h, w]` (only when `need_dx`) and the weight gradient `[o, c, 3, 3]`.
    fn backward(
        x: &[f32],
        weight: &[f32],
        grad: &[f32],
        d: ConvDims,
        need_dx: bool,
    ) -> (Option<Vec<f32>>, Vec<f32>) {
        let (c, o, span, plane) = (d.c, d.o, d.span(), d.plane());
        let (in_len, out_len) = (c * d.h * d.w, o * d.h * d.w);
        let mut dw = vec![0.0f32; o * c * TAPS];
        let mut dx = need_dx.then(|| Vec::with_capacity(d.b * in_len));
        let mut xp = scratch(c * plane);
        let mut gs = scratch(o * span);
        let mut dxp = scratch(if need_dx { c * plane } else { 0 });
        for bi in 0..d.b {
            pad(&x[bi * in_len..(bi + 1) * in_len], c, d, &mut xp);
            to_span(&grad[bi * out_len..(bi + 1) * out_len], o, d, &mut gs);
            if need_dx {
                // Tap 0's run is [0, L) of each plane and is overwritten below; the rest
                // starts at 0 for the other taps to add into.
                for ch in 0..c {
                    dxp[ch * plane + span..(ch + 1) * plane].fill(0.0);
                }
            }
            for k in 0..TAPS {
                let start = d.tap_start(k);
                // dW[oc, ch, k] = sum_t g[oc, t] * xp[ch, start + t]: `[o, L] x [L, c]`, into
                // the weight gradient's tap k (strides c * 9 and 9).
                gemm(
                    o,
                    c,
                    span,
                    &mut dw,
                    (k, c * TAPS, TAPS),
                    bi > 0,
                    View::new(&gs, 0, span, 1),
                    View::new(&xp, start, 1, plane),
                );
                if need_dx {
                    // dxp[ch, start + t] += sum_oc w[oc, ch, k] * g[oc, t]: `[c, o] x [o, L]`.
                    gemm(
                        c,
                        span,
                        o,
                        &mut dxp,
                        (start, plane, 1),
                        k > 0,
                        View::new(weight, k, TAPS, c * TAPS),
                        View::new(&gs, 0, span, 1),
                    );
                }
            }
            if let Some(dx) = dx.as_mut() {
                gather(&dxp, c, plane, d.wp() + 1, d, dx);
            }
        }
        release(dxp);
        release(gs);
        release(xp);
        (dx, dw)
    }
}

impl Conv3x3Backend for Flex {
    fn occ_conv3x3(x: FlexTensor, weight: FlexTensor, dims: ConvDims) -> FlexTensor {
        flex_forward::<Conv3x3>(&x, &weight, dims)
    }
}

impl<C: CheckpointStrategy> Conv3x3Backend for Autodiff<Flex, C> {
    fn occ_conv3x3(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        dims: ConvDims,
    ) -> FloatTensor<Self> {
        autodiff_forward::<Conv3x3, C>(x, weight, dims)
    }
}

/// A strided matrix view: element `(r, col)` is `data[offset + r * rs + col * cs]`.
#[derive(Clone, Copy)]
pub(crate) struct View<'a> {
    data: &'a [f32],
    offset: usize,
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    pub(crate) fn new(data: &'a [f32], offset: usize, rs: usize, cs: usize) -> Self {
        Self {
            data,
            offset,
            rs,
            cs,
        }
    }

    /// Whether a `rows x cols` matrix at this view lies inside `len` values.
    fn fits(offset: usize, rs: usize, cs: usize, rows: usize, cols: usize, len: usize) -> bool {
        rows == 0 || cols == 0 || offset + (rows - 1) * rs + (cols - 1) * cs < len
    }
}

/// `dst[m x n] (+)= a[m x k] * b[k x n]`, with `dst` at `dst_offset` and strides
/// `(dst_rs, dst_cs)`; accumulates when `accumulate`, overwrites otherwise. The products
/// are the `gemm` crate's (burn-flex's own), threaded like burn-flex's matmul.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    (dst_offset, dst_rs, dst_cs): (usize, usize, usize),
    accumulate: bool,
    a: View<'_>,
    b: View<'_>,
) {
    assert!(
        View::fits(dst_offset, dst_rs, dst_cs, m, n, dst.len())
            && View::fits(a.offset, a.rs, a.cs, m, k, a.data.len())
            && View::fits(b.offset, b.rs, b.cs, k, n, b.data.len()),
        "conv3x3: a matrix view runs past its buffer ({m} x {n} x {k})"
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                for col in 0..n {
                    dst[dst_offset + r * dst_rs + col * dst_cs] = 0.0;
                }
            }
        }
        return;
    }
    let parallelism = if m * n * k >= PARALLEL_MACS && rayon::current_num_threads() > 1 {
        gemm::Parallelism::Rayon(0)
    } else {
        gemm::Parallelism::None
    };
    let signed = |v: usize| isize::try_from(v).unwrap_or(isize::MAX);
    // SAFETY: the assert above keeps every element of the three `rows x cols` views inside
    // its slice (offsets and strides are non-negative); `dst` is borrowed mutably, so no
    // other reference reads it, and `a` and `b` are shared borrows that outlive the call.
    // `gemm` reads `dst` only with `read_dst` (accumulate).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr().add(dst_offset),
            signed(dst_cs),
            signed(dst_rs),
            accumulate,
            a.data.as_ptr().add(a.offset),
            signed(a.cs),
            signed(a.rs),
            b.data.as_ptr().add(b.offset),
            signed(b.cs),
            signed(b.rs),
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// burn-flex's threshold for a threaded product (192^3 multiply-adds).
const PARALLEL_MACS: usize = 192 * 192 * 192;

thread_local! {
    /// Buffers freed by earlier calls on this thread, reused so that the large ones are
    /// neither zero-filled nor faulted in again on every layer.
    static SCRATCH: std::cell::RefCell<Vec<Vec<f32>>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A buffer of `len` values from this thread's scratch, **with stale contents**: every
/// caller writes each value before it reads it. Taken out of the pool, not borrowed, so a
/// nested call (rayon may run another job on this thread inside a product) takes another.
pub(crate) fn scratch(len: usize) -> Vec<f32> {
    let mut buf = SCRATCH
        .with(|pool| {
            let mut pool = pool.borrow_mut();
            let best = pool
                .iter()
                .enumerate()
                .filter(|(_, b)| b.capacity() >= len)
                .min_by_key(|(_, b)| b.capacity())
                .map(|(i, _)| i);
            best.map(|i| pool.swap_remove(i)).or_else(|| pool.pop())
        })
        .unwrap_or_default();
    buf.resize(len, 0.0);
    buf
}

/// Returns a buffer to this thread's scratch (at most a few are kept).
pub(crate) fn release(buf: Vec<f32>) {
    SCRATCH.with(|pool| {
        let mut pool = pool.borrow_mut();
        if pool.len() < SCRATCH_BUFFERS {
            pool.push(buf);
        }
    });
}

/// Buffers kept per thread: a layer's passes use at most four at once.
const SCRATCH_BUFFERS: usize = 6;

/// `x [c, h, w]` into `xp [c, Hp * Wp]` with a zero border (every value written).
fn pad(x: &[f32], c: usize, d: ConvDims, xp: &mut [f32]) {
    let (wp, plane) = (d.wp(), d.plane());
    for ch in 0..c {
        let p = &mut xp[ch * plane..(ch + 1) * plane];
        p[..wp + 1].fill(0.0);
        for i in 0..d.h {
            let src = (ch * d.h + i) * d.w;
            let dst = (i + 1) * wp + 1;
            p[dst..dst + d.w].copy_from_slice(&x[src..src + d.w]);
            // The right border of this row and the left of the next.
            p[dst + d.w..dst + wp].fill(0.0);
        }
        p[(d.h + 1) * wp + 1..].fill(0.0);
    }
}

/// `g [o, h, w]` into the span `s [o, L]`, 0 at the junk indices (every value written).
fn to_span(g: &[f32], o: usize, d: ConvDims, s: &mut [f32]) {
    let (wp, span) = (d.wp(), d.span());
    for ch in 0..o {
        let row = &mut s[ch * span..(ch + 1) * span];
        for i in 0..d.h {
            let src = (ch * d.h + i) * d.w;
            let dst = i * wp;
            row[dst..dst + d.w].copy_from_slice(&g[src..src + d.w]);
            if i + 1 < d.h {
                row[dst + d.w..dst + wp].fill(0.0);
            }
        }
    }
}

/// The valid values of `s`, a `[ch, stride]` buffer whose row `i` of channel `ch` starts at
/// `ch * stride + start + i * Wp`, appended to `out` as `[ch, h, w]`.
fn gather(s: &[f32], ch: usize, stride: usize, start: usize, d: ConvDims, out: &mut Vec<f32>) {
    let wp = d.wp();
    for c in 0..ch {
        for i in 0..d.h {
            let src = c * stride + start + i * wp;
            out.extend_from_slice(&s[src..src + d.w]);
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;
    use crate::gemm::tests::random;

    /// The direct convolution, in f64.
    fn direct(x: &[f32], weight: &[f32], d: ConvDims) -> Vec<f64> {
        let mut y = vec![0.0f64; d.b * d.o * d.h * d.w];
        for b in 0..d.b {
            for o in 0..d.o {
                for i in 0..d.h {
                    for j in 0..d.w {
                        let mut acc = 0.0f64;
                        for c in 0..d.c {
                            for ky in 0..3 {
                                for kx in 0..3 {
                                    let (ii, jj) = (i + ky, j + kx);
                                    if ii == 0 || jj == 0 || ii > d.h || jj > d.w {
                                        continue;
                                    }
                                    let xv = x[((b * d.c + c) * d.h + ii - 1) * d.w + jj - 1];
                                    let wv = weight[((o * d.c + c) * 3 + ky) * 3 + kx];
                                    acc += f64::from(xv) * f64::from(wv);
                                }
                            }
                        }
                        y[((b * d.o + o) * d.h + i) * d.w + j] = acc;
                    }
                }
            }
        }
        y
    }

    /// The forward against the direct sum, and both gradients against the direct sum's
    /// (under `sum(y * g)`, dW and dx are linear in g, so they are checked as adjoints:
    /// `<dW, v> = <g, conv(x, v)>` and `<dx, u> = <g, conv(u, w)>` for random u, v).
    fn check(d: ConvDims) {
        let x = random(d.b * d.c * d.h * d.w, 1);
        let w = random(d.o * d.c * 9, 2);
        let g = random(d.b * d.o * d.h * d.w, 3);
        let y = Conv3x3::forward(&x, &w, d);
        let want = direct(&x, &w, d);
        for (i, (a, b)) in y.iter().zip(&want).enumerate() {
            assert!(
                (f64::from(*a) - b).abs() < 1e-4,
                "y[{i}] {a} vs {b} ({d:?})"
            );
        }
        let (dx, dw) = Conv3x3::backward(&x, &w, &g, d, true);
        let dx = dx.unwrap();
        let dot = |a: &[f32], b: &[f64]| a.iter().zip(b).map(|(p, q)| f64::from(*p) * q).sum();
        let v = random(w.len(), 4);
        let u = random(x.len(), 5);
        let lhs_w: f64 = dot(&dw, &v.iter().map(|&q| f64::from(q)).collect::<Vec<_>>());
        let rhs_w: f64 = dot(&g, &direct(&x, &v, d));
        assert!(
            (lhs_w - rhs_w).abs() < 1e-3 * rhs_w.abs().max(1.0),
            "dW {lhs_w} vs {rhs_w}"
        );
        let lhs_x: f64 = dot(&dx, &u.iter().map(|&q| f64::from(q)).collect::<Vec<_>>());
        let rhs_x: f64 = dot(&g, &direct(&u, &w, d));
        assert!(
            (lhs_x - rhs_x).abs() < 1e-3 * rhs_x.abs().max(1.0),
            "dx {lhs_x} vs {rhs_x}"
        );
        let (none, dw2) = Conv3x3::backward(&x, &w, &g, d, false);
        assert!(none.is_none());
        assert_eq!(dw, dw2, "the weight gradient does not depend on need_dx");
    }

    #[test]
    fn both_forms_match_the_direct_convolution_and_its_adjoints() {
        // o >= c (im2col), o < c (the taps' product), a batch of 2, one row, one column.
        for d in [
            ConvDims {
                b: 1,
                c: 3,
                o: 5,
                h: 6,
                w: 7,
            },
            ConvDims {
                b: 2,
                c: 9,
                o: 4,
                h: 5,
                w: 8,
            },
            ConvDims {
                b: 1,
                c: 2,
                o: 2,
                h: 1,
                w: 4,
            },
            ConvDims {
                b: 1,
                c: 4,
                o: 3,
                h: 5,
                w: 1,
            },
        ] {
            check(d);
        }
    }
}
