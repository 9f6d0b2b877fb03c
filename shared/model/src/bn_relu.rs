//! Batch norm (training statistics) followed by ReLU as one training op with its own
//! backward, on the Flex CPU backend.
//!
//! burn's `batch_norm_train` is a composition of generic ops (a transposed copy and a mean
//! for each statistic, then the normalisation, then ReLU as a separate op), and its backward
//! is another dozen passes. Together they were about a fifth of the training network's CPU
//! once the convolutions were fused ([`crate::conv3x3`]). Here:
//! - `channel_stats` reads the input once per channel for its mean and (biased) variance,
//!   as burn's `batch_norm_train` defines them, and returns them untracked, `[2, C]`;
//! - the op writes `max(0, gamma (x - mean) / sqrt(var + eps) + beta)` in one pass;
//! - its backward recomputes the normalised input and the ReLU mask in two passes: per
//!   channel, the sums of the masked gradient `g` and of `g x_hat` (the gradients of beta and
//!   gamma), then `dx = gamma / sigma (g - mean(g) - x_hat mean(g x_hat))`, the batch-norm
//!   gradient with the statistics depending on `x`.
//!
//! The running statistics are updated by the caller exactly as burn's `BatchNorm` does
//! ([`bn_relu_train`]). The values are burn's up to float rounding (the tests compare the
//! output, the three gradients and the running statistics with burn's module).

use burn::backend::TensorMetadata;
use burn::backend::autodiff::Autodiff;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::ops::FloatTensorOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Dispatch, Flex, backend_extension};
use burn::module::Param;
use burn::nn::BatchNorm;
use burn::tensor::activation::relu;
use burn::tensor::{DType, Tensor, TensorData};

use crate::conv3x3::{flex, values};

/// `[b, c, h, w]` of a batch-norm input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BnDims {
    /// Batch.
    pub b: usize,
    /// Channels.
    pub c: usize,
    /// Height.
    pub h: usize,
    /// Width.
    pub w: usize,
    /// The batch norm's epsilon.
    pub epsilon: f64,
}

impl BnDims {
    /// Cells of a plane.
    fn hw(self) -> usize {
        self.h * self.w
    }

    fn shape(self) -> [usize; 4] {
        [self.b, self.c, self.h, self.w]
    }
}

/// `relu(bn(x))` in training: the batch's statistics, the running statistics updated with
/// the module's momentum (as burn's `BatchNorm::forward` in training does), one op with its
/// own backward. Falls back to burn's module and ReLU when the input is not f32 or empty.
pub fn bn_relu_train(bn: &BatchNorm, x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    if x.dtype() != DType::F32 || b * c * h * w == 0 {
        return relu(bn.forward(x));
    }
    let dims = BnDims {
        b,
        c,
        h,
        w,
        epsilon: bn.epsilon,
    };
    let stats: Tensor<2> = Tensor::from_dispatch(<Dispatch as BnReluBackend>::occ_channel_stats(
        x.clone().detach().into_dispatch(),
        dims,
    ));
    let device = x.device();
    let mean = stats.clone().slice([0..1, 0..c]).reshape([c]);
    let var = stats.clone().slice([1..2, 0..c]).reshape([c]);
    let update = |running: Tensor<1>, batch: Tensor<1>| {
        running
            .to_device(&device)
            .mul_scalar(1.0 - bn.momentum)
            .add(batch.mul_scalar(bn.momentum))
    };
    let running_mean = update(bn.running_mean.value_sync(), mean);
    let running_var = update(bn.running_var.value_sync(), var);
    bn.running_mean.update(running_mean.detach());
    bn.running_var.update(running_var.detach());
    Tensor::from_dispatch(<Dispatch as BnReluBackend>::occ_bn_relu(
        x.into_dispatch(),
        Param::val(&bn.gamma).into_dispatch(),
        Param::val(&bn.beta).into_dispatch(),
        stats.into_dispatch(),
        dims,
    ))
}

/// The two ops, routed by burn's dispatch to Flex or to Flex under autodiff.
#[backend_extension(Flex, Autodiff)]
pub trait BnReluBackend: Backend {
    /// Mean and biased variance of each channel of `x [b, c, ...]`: `[2, c]`, untracked.
    fn occ_channel_stats(x: FloatTensor<Self>, dims: BnDims) -> FloatTensor<Self>;
    /// `max(0, gamma (x - mean) / sqrt(var + eps) + beta)` with `stats = [mean; var]`
    /// ([`BnReluBackend::occ_channel_stats`] of `x`).
    fn occ_bn_relu(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        stats: FloatTensor<Self>,
        dims: BnDims,
    ) -> FloatTensor<Self>;
}

impl BnReluBackend for Flex {
    fn occ_channel_stats(x: FlexTensor, dims: BnDims) -> FlexTensor {
        flex(channel_stats(&values(&x), dims), &[2, dims.c])
    }

    fn occ_bn_relu(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        stats: FlexTensor,
        dims: BnDims,
    ) -> FlexTensor {
        let y = forward(
            &values(&x),
            &values(&gamma),
            &values(&beta),
            &values(&stats),
            dims,
        );
        flex(y, &dims.shape())
    }
}

#[derive(Debug)]
struct BnReluBackward;

impl Backward<Flex, 4> for BnReluBackward {
    type State = (FlexTensor, FlexTensor, FlexTensor, FlexTensor, BnDims);

    fn backward(self, ops: Ops<Self::State, 4>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_gamma, node_beta, _stats] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (x, gamma, beta, stats, dims) = ops.state;
        let g = backward(
            &values(&x),
            &values(&gamma),
            &values(&beta),
            &values(&stats),
            &values(&grad),
            dims,
        );
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, flex(g.dx, &dims.shape()));
        }
        if let Some(node) = node_gamma {
            grads.register::<Flex>(node.id, flex(g.dgamma, &[dims.c]));
        }
        if let Some(node) = node_beta {
            grads.register::<Flex>(node.id, flex(g.dbeta, &[dims.c]));
        }
    }
}

impl<C: CheckpointStrategy> BnReluBackend for Autodiff<Flex, C> {
    fn occ_channel_stats(x: FloatTensor<Self>, dims: BnDims) -> FloatTensor<Self> {
        let device = x.device();
        let stats = channel_stats(&values(x.primitive()), dims);
        Self::float_from_data(TensorData::new(stats, [2, dims.c]), &device)
    }

    fn occ_bn_relu(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        stats: FloatTensor<Self>,
        dims: BnDims,
    ) -> FloatTensor<Self> {
        match BnReluBackward
            .prepare::<C>([x.node(), gamma.node(), beta.node(), stats.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let state = (
                    x.primitive().clone(),
                    gamma.primitive().clone(),
                    beta.primitive().clone(),
                    stats.primitive().clone(),
                    dims,
                );
                let y = Flex::occ_bn_relu(
                    state.0.clone(),
                    state.1.clone(),
                    state.2.clone(),
                    state.3.clone(),
                    dims,
                );
                prep.finish(state, y)
            }
            OpsKind::UnTracked(prep) => prep.finish(Flex::occ_bn_relu(
                x.into_primitive(),
                gamma.into_primitive(),
                beta.into_primitive(),
                stats.into_primitive(),
                dims,
            )),
        }
    }
}

/// Plane `(bi, ch)` of a `[b, c, hw]` buffer.
fn plane(v: &[f32], bi: usize, ch: usize, d: BnDims) -> &[f32] {
    &v[(bi * d.c + ch) * d.hw()..][..d.hw()]
}

/// `(sum f(x, g), sum h(x, g))` over two equal slices: f32 sums in 8 lanes over chunks of
/// 512 values (so that the loop vectorises), f64 across chunks.
fn lane_sums(xs: &[f32], gs: &[f32], f: impl Fn(f32, f32) -> (f32, f32)) -> (f64, f64) {
    const LANES: usize = 8;
    let (mut total_a, mut total_b) = (0.0f64, 0.0f64);
    for (xc, gc) in xs.chunks(512).zip(gs.chunks(512)) {
        let (mut a, mut b) = ([0.0f32; LANES], [0.0f32; LANES]);
        let (x8, g8) = (xc.chunks_exact(LANES), gc.chunks_exact(LANES));
        let (xr, gr) = (x8.remainder(), g8.remainder());
        for (x, g) in x8.zip(g8) {
            for i in 0..LANES {
                let (p, q) = f(x[i], g[i]);
                a[i] += p;
                b[i] += q;
            }
        }
        for (&x, &g) in xr.iter().zip(gr) {
            let (p, q) = f(x, g);
            a[0] += p;
            b[0] += q;
        }
        total_a += f64::from(a.iter().sum::<f32>());
        total_b += f64::from(b.iter().sum::<f32>());
    }
    (total_a, total_b)
}

/// `[mean; var]`, `[2, c]`: each channel's mean over batch and cells, and the mean of the
/// squared deviation from it (biased, as burn's `batch_norm_train`).
fn channel_stats(x: &[f32], d: BnDims) -> Vec<f32> {
    let n = (d.b * d.hw()) as f64;
    let mut mean = vec![0.0f32; d.c];
    let mut var = vec![0.0f32; d.c];
    for ch in 0..d.c {
        let planes = || (0..d.b).map(|bi| plane(x, bi, ch, d));
        let sum: f64 = planes().map(|p| lane_sums(p, p, |v, _| (v, 0.0)).0).sum();
        let m = (sum / n) as f32;
        let sq: f64 = planes()
            .map(|p| lane_sums(p, p, |v, _| ((v - m) * (v - m), 0.0)).0)
            .sum();
        mean[ch] = m;
        var[ch] = (sq / n) as f32;
    }
    mean.extend_from_slice(&var);
    mean
}

/// Per channel `(scale, shift)` with `bn(x) = scale * x + shift`, and `1 / sigma`.
fn affine(gamma: &[f32], beta: &[f32], stats: &[f32], d: BnDims) -> Vec<(f32, f32, f32)> {
    (0..d.c)
        .map(|ch| {
            let (mean, var) = (stats[ch], stats[d.c + ch]);
            let inv = (1.0 / (f64::from(var) + d.epsilon).sqrt()) as f32;
            let scale = gamma[ch] * inv;
            (scale, beta[ch] - scale * mean, inv)
        })
        .collect()
}

/// The forward: `[b, c, hw]`.
fn forward(x: &[f32], gamma: &[f32], beta: &[f32], stats: &[f32], d: BnDims) -> Vec<f32> {
    let coef = affine(gamma, beta, stats, d);
    let mut y = Vec::with_capacity(x.len());
    for bi in 0..d.b {
        for (ch, &(scale, shift, _)) in coef.iter().enumerate() {
            y.extend(
                plane(x, bi, ch, d)
                    .iter()
                    .map(|&v| (scale * v + shift).max(0.0)),
            );
        }
    }
    y
}

struct BnGrads {
    dx: Vec<f32>,
    dgamma: Vec<f32>,
    dbeta: Vec<f32>,
}

/// The backward of [`forward`] (the statistics as functions of `x`) for `grad [b, c, hw]`.
fn backward(
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    stats: &[f32],
    grad: &[f32],
    d: BnDims,
) -> BnGrads {
    let coef = affine(gamma, beta, stats, d);
    let n = (d.b * d.hw()) as f64;
    let mut dgamma = vec![0.0f32; d.c];
    let mut dbeta = vec![0.0f32; d.c];
    for (ch, &(scale, shift, inv)) in coef.iter().enumerate() {
        let mean = stats[ch];
        let (mut sum_g, mut sum_gx) = (0.0f64, 0.0f64);
        for bi in 0..d.b {
            let (a, b) = lane_sums(plane(x, bi, ch, d), plane(grad, bi, ch, d), |v, g| {
                let g = if scale * v + shift > 0.0 { g } else { 0.0 };
                (g, g * (v - mean) * inv)
            });
            sum_g += a;
            sum_gx += b;
        }
        dbeta[ch] = sum_g as f32;
        dgamma[ch] = sum_gx as f32;
    }
    let mut dx = Vec::with_capacity(x.len());
    for bi in 0..d.b {
        for (ch, &(scale, shift, inv)) in coef.iter().enumerate() {
            let mean = stats[ch];
            let mean_g = (f64::from(dbeta[ch]) / n) as f32;
            let mean_gx = (f64::from(dgamma[ch]) / n) as f32;
            let k = gamma[ch] * inv;
            dx.extend(
                plane(x, bi, ch, d)
                    .iter()
                    .zip(plane(grad, bi, ch, d))
                    .map(|(&v, &g)| {
                        let g = if scale * v + shift > 0.0 { g } else { 0.0 };
                        k * (g - mean_g - (v - mean) * inv * mean_gx)
                    }),
            );
        }
    }
    BnGrads { dx, dgamma, dbeta }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use burn::nn::BatchNormConfig;

    use super::*;
    use crate::gemm::tests::{close, tensor};
    use crate::net::tensor_to_vec;
    use crate::train_device;

    fn vec1(t: Tensor<1>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    /// Output, the gradients of x, gamma and beta, and the running statistics against
    /// burn's `BatchNorm` and `relu`, under the surrogate loss `sum(y * g)`.
    #[test]
    fn matches_burns_batch_norm_and_relu() {
        for (shape, seed) in [([1, 3, 5, 7], 1), ([2, 4, 3, 6], 2)] {
            let mut results = Vec::new();
            for fused in [false, true] {
                let mut bn = BatchNormConfig::new(shape[1])
                    .with_momentum(0.1)
                    .init(&train_device());
                bn.gamma = Param::from_tensor(tensor([shape[1]], seed + 10).add_scalar(1.0));
                bn.beta = Param::from_tensor(tensor([shape[1]], seed + 20));
                // Shifted and scaled, so that the statistics are not 0 and 1.
                let x = (tensor(shape, seed) * 3.0 + 0.7).require_grad();
                let y = if fused {
                    bn_relu_train(&bn, x.clone())
                } else {
                    relu(bn.forward(x.clone()))
                };
                let g = tensor(shape, seed + 30);
                let grads = (y.clone() * g).sum().backward();
                results.push([
                    tensor_to_vec(y).unwrap(),
                    x.grad(&grads)
                        .unwrap()
                        .into_data()
                        .try_to_vec::<f32>()
                        .unwrap(),
                    vec1(bn.gamma.val().grad(&grads).unwrap()),
                    vec1(bn.beta.val().grad(&grads).unwrap()),
                    vec1(bn.running_mean.value()),
                    vec1(bn.running_var.value()),
                ]);
            }
            let names = [
                "output",
                "dx",
                "dgamma",
                "dbeta",
                "running mean",
                "running var",
            ];
            for (i, what) in names.iter().enumerate() {
                close(&results[1][i], &results[0][i], what);
            }
            // Some outputs are cut by the ReLU, some are not.
            let zeros = results[1][0].iter().filter(|&&v| v == 0.0).count();
            assert!(zeros > 0 && zeros < results[1][0].len(), "{zeros}");
        }
    }
}
