//! The network's convolutions written as matrix products, for training.
//!
//! burn 0.22 takes a convolution's weight gradient as another convolution, with the
//! output gradient (the whole `H x W` map) as its kernel. On the Flex CPU backend that
//! lands in a direct kernel at about 0.36 GMAC/s, against about 9 GMAC/s for a GEMM of
//! the same shape on one core, and it was 71 % of the trainer's CPU. Written as
//! im2col (shifted slices of the padded input, concatenated) and a matrix product, every
//! gradient of the layer is a GEMM (burn-flex runs `gemm`), and the slices' gradients
//! are copies. The values are the convolutions' own (up to float rounding), and the
//! parameters stay the burn modules', so export, checkpoints and inference are
//! unchanged: [`crate::ForecastNet::forward`] takes these paths only when the weights
//! carry gradients (training).

use std::sync::atomic::{AtomicU8, Ordering};

use burn::tensor::Tensor;

/// How training forwards compute the network's convolutions (`occ bench train --conv`,
/// the forecaster's `--train-conv`), so that one can be timed against another.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvPath {
    /// The 3x3 convolutions, batch norm with its ReLU and the 2x2 transposed
    /// convolutions as one op each with a handwritten backward ([`crate::conv3x3`],
    /// [`crate::bn_relu`], [`crate::up2x2`]); the 1x1 read-outs as matrix products of burn
    /// ops. The default.
    Fused,
    /// Every convolution as matrix products of burn ops (this module), burn's backward.
    Gemm,
    /// burn's own conv modules (their weight gradient is a slow direct convolution).
    Burn,
}

impl ConvPath {
    /// The path named `fused`, `gemm` or `burn`.
    #[must_use]
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "fused" => Some(Self::Fused),
            "gemm" => Some(Self::Gemm),
            "burn" => Some(Self::Burn),
            _ => None,
        }
    }
}

static PATH: AtomicU8 = AtomicU8::new(0);

/// Sets the convolutions' path of training forwards in this process (default
/// [`ConvPath::Fused`]).
pub fn set_path(path: ConvPath) {
    PATH.store(path as u8, Ordering::Relaxed);
}

fn path() -> ConvPath {
    match PATH.load(Ordering::Relaxed) {
        0 => ConvPath::Fused,
        1 => ConvPath::Gemm,
        _ => ConvPath::Burn,
    }
}

/// Whether a layer whose weight is `weight` takes a matrix-product path: it carries
/// gradients (training) and the path is not [`ConvPath::Burn`].
pub(crate) fn applies(weight: &Tensor<4>) -> bool {
    weight.is_require_grad() && path() != ConvPath::Burn
}

/// `relu(bn(x))` of a training layer on the current path: [`crate::bn_relu::bn_relu_train`]
/// on [`ConvPath::Fused`], burn's module and ReLU otherwise.
pub(crate) fn bn_relu_training(bn: &burn::nn::BatchNorm, x: Tensor<4>) -> Tensor<4> {
    if path() == ConvPath::Fused && bn.training.is_enabled() && x.device().is_autodiff() {
        crate::bn_relu::bn_relu_train(bn, x)
    } else {
        burn::tensor::activation::relu(bn.forward(x))
    }
}

/// A training 2x2 transposed convolution on the current path ([`crate::up2x2::up2x2`] or
/// [`up2x2`]).
pub(crate) fn up2x2_training(x: Tensor<4>, weight: Tensor<4>) -> Tensor<4> {
    if path() == ConvPath::Fused {
        crate::up2x2::up2x2(x, weight)
    } else {
        up2x2(x, weight)
    }
}

/// A training 3x3 convolution on the current path ([`crate::conv3x3::conv3x3`] or
/// [`conv3x3`]).
pub(crate) fn conv3x3_training(x: Tensor<4>, weight: Tensor<4>) -> Tensor<4> {
    if path() == ConvPath::Fused {
        crate::conv3x3::conv3x3(x, weight)
    } else {
        conv3x3(x, weight)
    }
}

/// Conv 3x3, stride 1, padding 1, no bias: `x [B, C, H, W]`, `weight [O, C, 3, 3]`.
///
/// Two equal forms; the one with the smaller intermediate is taken. With at least as many
/// outputs as inputs, im2col on the input: the nine shifted copies of the padded input
/// `[B, 9C, HW]` times the weight `[O, 9C]`. With fewer outputs than inputs (the first
/// layer, 45 to 8 channels), the shifts move to the output: one product of the nine taps
/// `[9O, C]` with the padded input gives `[B, 9O, (H+2)(W+2)]`, and the output is the sum of
/// the nine tap planes, each shifted by its offset (the copies are then O, not C, planes).
pub fn conv3x3(x: Tensor<4>, weight: Tensor<4>) -> Tensor<4> {
    let [_, c, _, _] = x.dims();
    let [o, ..] = weight.dims();
    if o < c {
        conv3x3_shift_outputs(x, weight)
    } else {
        conv3x3_im2col(x, weight)
    }
}

fn conv3x3_shift_outputs(x: Tensor<4>, weight: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let [o, _, kh, kw] = weight.dims();
    let (hp, wp) = (h + kh - 1, w + kw - 1);
    let padded = x
        .pad((kw / 2, kw / 2, kh / 2, kh / 2), 0.0f32)
        .reshape([b, c, hp * wp]);
    // Tap k = ky * kw + kx: `[O, C]`, one product each, so that each shifted slice (and
    // its gradient, a zero-padded copy) is one tap's O planes, not all nine taps'.
    let taps = weight.permute([2, 3, 0, 1]).reshape([kh * kw, o, c]);
    let mut y: Option<Tensor<4>> = None;
    for ky in 0..kh {
        for kx in 0..kw {
            let k = ky * kw + kx;
            let tap = taps.clone().slice([k..k + 1, 0..o, 0..c]);
            let part = tap.matmul(padded.clone()).reshape([b, o, hp, wp]).slice([
                0..b,
                0..o,
                ky..ky + h,
                kx..kx + w,
            ]);
            y = Some(match y {
                Some(acc) => acc + part,
                None => part,
            });
        }
    }
    y.unwrap_or_else(|| Tensor::zeros([b, o, h, w], &padded.device()))
}

fn conv3x3_im2col(x: Tensor<4>, weight: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let [o, _, kh, kw] = weight.dims();
    let padded = x.pad((kw / 2, kw / 2, kh / 2, kh / 2), 0.0f32);
    let mut shifted = Vec::with_capacity(kh * kw);
    for ky in 0..kh {
        for kx in 0..kw {
            shifted.push(padded.clone().slice([0..b, 0..c, ky..ky + h, kx..kx + w]));
        }
    }
    // Channel (ky * kw + kx) * C + c of the columns.
    let cols = Tensor::cat(shifted, 1).reshape([b, kh * kw * c, h * w]);
    let w2 = weight.permute([0, 2, 3, 1]).reshape([1, o, kh * kw * c]);
    w2.matmul(cols).reshape([b, o, h, w])
}

/// Conv 1x1 with an optional bias: `x [B, C, H, W]`, `weight [O, C, 1, 1]`, `bias [O]`.
pub fn conv1x1(x: Tensor<4>, weight: Tensor<4>, bias: Option<Tensor<1>>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let [o, ..] = weight.dims();
    let y = weight.reshape([1, o, c]).matmul(x.reshape([b, c, h * w]));
    let y = match bias {
        Some(bias) => y + bias.reshape([1, o, 1]),
        None => y,
    };
    y.reshape([b, o, h, w])
}

/// Transposed conv, kernel 2, stride 2, no bias: `x [B, C, H, W]`, burn's weight layout
/// `[C, O, 2, 2]`; output `[B, O, 2H, 2W]` (every output cell gets one input cell).
pub fn up2x2(x: Tensor<4>, weight: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let [_, o, kh, kw] = weight.dims();
    // Row (o * kh + dy) * kw + dx of the product.
    let w2 = weight
        .reshape([c, o * kh * kw])
        .swap_dims(0, 1)
        .reshape([1, o * kh * kw, c]);
    let y = w2.matmul(x.reshape([b, c, h * w]));
    y.reshape([b, o, kh, kw, h, w])
        .permute([0, 1, 4, 2, 5, 3])
        .reshape([b, o, h * kh, w * kw])
}

#[cfg(test)]
pub(crate) mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use burn::module::Param;
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::{Conv2dConfig, ConvTranspose2dConfig};
    use burn::tensor::{Tensor, TensorData};

    use super::*;
    use crate::net::tensor_to_vec;
    use crate::train_device;

    /// `n` uniform values in [-0.5, 0.5) from `seed` (xorshift; the test inputs of this
    /// module and of [`crate::conv3x3`]).
    pub(crate) fn random(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 40) as f32 / (1u64 << 24) as f32 - 0.5
            })
            .collect()
    }

    pub(crate) fn tensor<const D: usize>(shape: [usize; D], seed: u64) -> Tensor<D> {
        Tensor::from_data(
            TensorData::new(random(shape.iter().product(), seed), shape),
            &train_device(),
        )
    }

    pub(crate) fn close(a: &[f32], b: &[f32], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}");
        let scale = b.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= 1e-4 * scale, "{what}[{i}]: {x} vs {y}");
        }
    }

    /// Values and gradients (input and weight) of `ours` against burn's module, under
    /// the surrogate loss `sum(y * g)` with a random `g`.
    fn check(
        x_shape: [usize; 4],
        burn_forward: impl Fn(Tensor<4>) -> Tensor<4>,
        ours: impl Fn(Tensor<4>) -> Tensor<4>,
        weight: &Param<Tensor<4>>,
    ) {
        let mut results = Vec::new();
        for f in [&burn_forward as &dyn Fn(Tensor<4>) -> Tensor<4>, &ours] {
            let x = tensor(x_shape, 1).require_grad();
            let y = f(x.clone());
            let g = tensor(y.dims(), 2);
            let grads = (y.clone() * g).sum().backward();
            let gx = x.grad(&grads).unwrap();
            let gw = weight.val().grad(&grads).unwrap();
            results.push((
                tensor_to_vec(y).unwrap(),
                gx.into_data().try_to_vec::<f32>().unwrap(),
                gw.into_data().try_to_vec::<f32>().unwrap(),
            ));
        }
        close(&results[1].0, &results[0].0, "output");
        close(&results[1].1, &results[0].1, "input gradient");
        close(&results[1].2, &results[0].2, "weight gradient");
    }

    #[test]
    fn conv3x3_matches_burns_conv_and_its_gradients() {
        let mut conv = Conv2dConfig::new([5, 7], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .with_bias(false)
            .init(&train_device());
        conv.weight = Param::from_tensor(tensor([7, 5, 3, 3], 3));
        let w = conv.weight.clone();
        check(
            [2, 5, 6, 10],
            |x| conv.forward(x),
            |x| conv3x3(x, w.val()),
            &conv.weight,
        );
    }

    #[test]
    fn conv3x3_with_fewer_outputs_than_inputs_matches_burns_conv() {
        let mut conv = Conv2dConfig::new([9, 4], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .with_bias(false)
            .init(&train_device());
        conv.weight = Param::from_tensor(tensor([4, 9, 3, 3], 7));
        let w = conv.weight.clone();
        check(
            [2, 9, 8, 6],
            |x| conv.forward(x),
            |x| conv3x3(x, w.val()),
            &conv.weight,
        );
    }

    #[test]
    fn the_fused_conv3x3_matches_burns_conv_in_both_forms() {
        // 5 -> 7 takes im2col, 9 -> 4 the taps' product; a batch of 2 in the second.
        for (cin, cout, x_shape, seed) in [(5, 7, [1, 5, 6, 10], 3), (9, 4, [2, 9, 8, 6], 7)] {
            let mut conv = Conv2dConfig::new([cin, cout], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .with_bias(false)
                .init(&train_device());
            conv.weight = Param::from_tensor(tensor([cout, cin, 3, 3], seed));
            let w = conv.weight.clone();
            check(
                x_shape,
                |x| conv.forward(x),
                |x| crate::conv3x3::conv3x3(x, w.val()),
                &conv.weight,
            );
        }
    }

    #[test]
    fn the_fused_conv3x3_gives_the_weight_gradient_of_an_input_without_one() {
        // The network's input takes no gradient: the op skips the input's and must still
        // give burn's weight gradient.
        let mut conv = Conv2dConfig::new([6, 3], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .with_bias(false)
            .init(&train_device());
        conv.weight = Param::from_tensor(tensor([3, 6, 3, 3], 9));
        let mut grads_of = Vec::new();
        for fused in [false, true] {
            let x = tensor([1, 6, 5, 7], 10);
            let y = if fused {
                crate::conv3x3::conv3x3(x, conv.weight.val())
            } else {
                conv.forward(x)
            };
            let g = tensor(y.dims(), 11);
            let grads = (y * g).sum().backward();
            let gw = conv.weight.val().grad(&grads).unwrap();
            grads_of.push(gw.into_data().try_to_vec::<f32>().unwrap());
        }
        close(&grads_of[1], &grads_of[0], "weight gradient");
    }

    #[test]
    fn the_fused_up2x2_matches_burns_transposed_conv() {
        let mut conv = ConvTranspose2dConfig::new([6, 3], [2, 2])
            .with_stride([2, 2])
            .with_bias(false)
            .init(&train_device());
        conv.weight = Param::from_tensor(tensor([6, 3, 2, 2], 12));
        let w = conv.weight.clone();
        check(
            [2, 6, 3, 5],
            |x| conv.forward(x),
            |x| crate::up2x2::up2x2(x, w.val()),
            &conv.weight,
        );
    }

    #[test]
    fn conv1x1_with_bias_matches_burns_conv() {
        let mut conv = Conv2dConfig::new([6, 4], [1, 1])
            .with_bias(true)
            .init(&train_device());
        conv.weight = Param::from_tensor(tensor([4, 6, 1, 1], 4));
        conv.bias = Some(Param::from_tensor(tensor([4], 5)));
        let (w, b) = (conv.weight.clone(), conv.bias.clone().unwrap());
        check(
            [1, 6, 8, 4],
            |x| conv.forward(x),
            |x| conv1x1(x, w.val(), Some(b.val())),
            &conv.weight,
        );
    }

    #[test]
    fn up2x2_matches_burns_transposed_conv() {
        let mut conv = ConvTranspose2dConfig::new([6, 3], [2, 2])
            .with_stride([2, 2])
            .with_bias(false)
            .init(&train_device());
        conv.weight = Param::from_tensor(tensor([6, 3, 2, 2], 6));
        let w = conv.weight.clone();
        check(
            [2, 6, 3, 5],
            |x| conv.forward(x),
            |x| up2x2(x, w.val()),
            &conv.weight,
        );
    }
}
