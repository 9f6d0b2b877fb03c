//! The forecasting network (ALGORITHMS.md §8) as a burn module.

use burn::module::{Module, ModuleMapper, Param, ParamId};
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Initializer, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::module::{interpolate, max_pool2d};
use burn::tensor::ops::{InterpolateMode, InterpolateOptions, MaxPoolOptions};
use burn::tensor::{Device, Tensor, TensorData};

use crate::config::{
    BN_EPSILON, BN_MOMENTUM, FREESPACE_PRIOR, HEAD_KERNEL, HEAD_WEIGHT_SCALE, OCCUPANCY_PRIOR,
    PRESENT_PRIOR_LOGIT,
};
use crate::{ModelConfig, ModelError, gemm};

/// First [`ParamId`] given to a network's parameters (see [`ForecastNet::new`]).
const PARAM_ID_BASE: u64 = 0x6f63_635f_0000_0000; // "occ_" then a counter.

/// Conv 3x3, stride 1, padding 1, no bias -> batch norm -> ReLU.
#[derive(Module, Debug)]
pub struct ConvBnRelu {
    /// The convolution, weight `[out, in, 3, 3]`.
    pub conv: Conv2d,
    /// Its batch norm.
    pub bn: BatchNorm,
}

impl ConvBnRelu {
    fn new(cin: usize, cout: usize, init: &mut Init, device: &Device) -> Self {
        let mut conv = Conv2dConfig::new([cin, cout], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .with_bias(false)
            .with_initializer(Initializer::Zeros)
            .init(device);
        conv.weight = init.uniform([cout, cin, 3, 3], cin * 9, device);
        Self {
            conv,
            bn: batch_norm(cout, device),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let weight = self.conv.weight.val();
        if gemm::applies(&weight) {
            gemm::bn_relu_training(&self.bn, gemm::conv3x3_training(x, weight))
        } else {
            relu(self.bn.forward(self.conv.forward(x)))
        }
    }
}

/// Transposed conv, kernel 2, stride 2, no bias -> batch norm -> ReLU (doubles H and W).
#[derive(Module, Debug)]
pub struct UpBnRelu {
    /// The transposed convolution; burn's weight layout is `[in, out, 2, 2]`.
    pub conv: ConvTranspose2d,
    /// Its batch norm.
    pub bn: BatchNorm,
}

impl UpBnRelu {
    fn new(cin: usize, cout: usize, init: &mut Init, device: &Device) -> Self {
        let mut conv = ConvTranspose2dConfig::new([cin, cout], [2, 2])
            .with_stride([2, 2])
            .with_bias(false)
            .with_initializer(Initializer::Zeros)
            .init(device);
        // burn's and PyTorch's fan-in of a transposed conv: out channels x kernel. The four
        // kernel taps start equal (nearest upsampling followed by a 1x1 conv; "ICNR",
        // Aitken et al. 2017): with independent taps every 2 x 2 block of the output
        // starts with the same pattern, the checkerboard of the untrained decoder.
        let taps = init.values(cin * cout, cout * 4, 1.0);
        let weight: Vec<f32> = taps.iter().flat_map(|&v| [v; 4]).collect();
        conv.weight = Param::from_tensor(Tensor::from_data(
            TensorData::new(weight, [cin, cout, 2, 2]),
            device,
        ));
        Self {
            conv,
            bn: batch_norm(cout, device),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let weight = self.conv.weight.val();
        if gemm::applies(&weight) {
            gemm::bn_relu_training(&self.bn, gemm::up2x2_training(x, weight))
        } else {
            relu(self.bn.forward(self.conv.forward(x)))
        }
    }
}

fn batch_norm(channels: usize, device: &Device) -> BatchNorm {
    BatchNormConfig::new(channels)
        .with_epsilon(BN_EPSILON)
        .with_momentum(BN_MOMENTUM)
        .init(device)
}

/// An encoder block: a chain of [`ConvBnRelu`].
#[derive(Module, Debug)]
pub struct Block {
    /// The layers, in order.
    pub layers: Vec<ConvBnRelu>,
}

impl Block {
    fn new(cin: usize, cout: usize, depth: usize, init: &mut Init, device: &Device) -> Self {
        let layers = (0..depth)
            .map(|i| ConvBnRelu::new(if i == 0 { cin } else { cout }, cout, init, device))
            .collect();
        Self { layers }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.layers.iter().fold(x, |x, layer| layer.forward(x))
    }
}

/// A decoder from 1/4 resolution back to full resolution.
#[derive(Module, Debug)]
pub struct Decoder {
    /// 1/4 -> 1/2, to `decoder_channels[0]`.
    pub up1: UpBnRelu,
    /// Conv at 1/2.
    pub conv1: ConvBnRelu,
    /// 1/2 -> 1, to `decoder_channels[1]`.
    pub up2: UpBnRelu,
    /// Conv at full resolution.
    pub conv2: ConvBnRelu,
    /// 1x1 conv to `horizons` channels, with bias, no batch norm, no ReLU.
    pub head: Conv2d,
}

impl Decoder {
    /// `head_bias`: the starting bias of every horizon's read-out (its weights start at a
    /// tenth of the usual bound, so the head starts near the bias everywhere);
    /// `prior_weight`: the starting weight of the present-sweep input channels
    /// ([`ModelConfig::present_prior`]).
    fn new(
        config: &ModelConfig,
        head_bias: f32,
        prior_weight: f32,
        init: &mut Init,
        device: &Device,
    ) -> Self {
        let [d0, d1] = config.decoder_channels;
        let (k, pad, t) = (HEAD_KERNEL, HEAD_KERNEL / 2, config.horizons);
        let up1 = UpBnRelu::new(config.block_channels[4], d0, init, device);
        let conv1 = ConvBnRelu::new(d0, d0, init, device);
        let up2 = UpBnRelu::new(d0, d1, init, device);
        let conv2 = ConvBnRelu::new(d1, d1, init, device);
        let hin = config.head_in_channels();
        let mut head = Conv2dConfig::new([hin, t], [k, k])
            .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
            .with_bias(true)
            .with_initializer(Initializer::Zeros)
            .init(device);
        // Decoder features first, then (with the prior) the input channels: 0 but the
        // present sweep's, which start at `prior_weight`.
        let mut weight = init.values(t * d1 * k * k, d1 * k * k, HEAD_WEIGHT_SCALE);
        if hin > d1 {
            let prior = prior_weight;
            let per_out = d1 * k * k;
            let mut full = Vec::with_capacity(t * hin * k * k);
            for o in 0..t {
                full.extend_from_slice(&weight[o * per_out..(o + 1) * per_out]);
                for c in 0..config.in_channels {
                    let v = if config.present_prior.contains(&c) {
                        prior
                    } else {
                        0.0
                    };
                    full.extend(std::iter::repeat_n(v, k * k));
                }
            }
            weight = full;
        }
        head.weight = Param::from_tensor(Tensor::from_data(
            TensorData::new(weight, [t, hin, k, k]),
            device,
        ));
        head.bias = Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(vec![head_bias; t], [t]),
            device,
        )));
        Self {
            up1,
            conv1,
            up2,
            conv2,
            head,
        }
    }

    /// `input`: the network's input, concatenated to the read-out's with the prior.
    fn forward(&self, x: Tensor<4>, input: Option<&Tensor<4>>) -> Tensor<4> {
        let x = self.up1.forward(x);
        let x = self.conv1.forward(x);
        let x = self.up2.forward(x);
        let x = self.conv2.forward(x);
        let x = match input {
            Some(input) => Tensor::cat(vec![x, input.clone()], 1),
            None => x,
        };
        let weight = self.head.weight.val();
        if gemm::applies(&weight) && HEAD_KERNEL == 1 {
            gemm::conv1x1(x, weight, self.head.bias.as_ref().map(Param::val))
        } else {
            self.head.forward(x)
        }
    }
}

/// The forecasting network.
///
/// Input `[B, in_channels, H, W]` f32, H and W divisible by 8. Encoder: blocks 1-4 at
/// 1, 1/2, 1/4, 1/8 resolution (2x2 max-pool after blocks 1, 2, 3); their outputs brought to
/// 1/4 resolution (block 1 max-pool 4, block 2 max-pool 2, block 3 as is, block 4 nearest
/// upsample x2), concatenated in that order, and fed to block 5 (at 1/4). Two decoders, each
/// `up(k2 s2)-BN-ReLU, conv3x3-BN-ReLU, up(k2 s2)-BN-ReLU, conv3x3-BN-ReLU, conv1x1+bias`,
/// give `(occupancy_logits, residual_cost)`, each `[B, horizons, H, W]`.
///
/// Burn 0.22 modules carry no backend type parameter: the backend is the [`Device`] the
/// network was built on ([`crate::cpu_device`] for inference, [`crate::train_device`] for
/// training); [`Module::valid`] gives the inference copy of a training network.
#[derive(Module, Debug)]
pub struct ForecastNet {
    /// Encoder blocks 1-5.
    pub blocks: Vec<Block>,
    /// Occupancy (or, for FF, freespace) logits decoder.
    pub occupancy: Decoder,
    /// Residual cost decoder.
    pub cost: Decoder,
    /// The config it was built from.
    #[module(skip)]
    pub config: ModelConfig,
}

/// Gives every parameter a fixed id in visiting order, so that ids (which key the optimizer
/// state) are the same in every process that builds the same config.
struct SequentialIds {
    next: u64,
}

impl ModuleMapper for SequentialIds {
    fn map_float<const D: usize>(&mut self, mut param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.id = ParamId::from(PARAM_ID_BASE + self.next);
        self.next += 1;
        param
    }
}

impl ForecastNet {
    /// [`ForecastNet::new_seeded`] with seed 0.
    ///
    /// # Errors
    /// [`ModelError::Config`] if `config` has a zero width or depth.
    pub fn new(config: &ModelConfig, device: &Device) -> Result<Self, ModelError> {
        Self::new_seeded(config, device, 0)
    }

    /// Builds a freshly initialised network on `device`: every conv weight uniform in
    /// `±1/sqrt(fan_in)` (PyTorch's default, burn's too) drawn from occ's own generator
    /// seeded by `seed`, so the weights depend on `seed` alone (burn's generator is global
    /// and shared between threads); batch norm scale 1, shift 0, running mean 0,
    /// variance 1. The heads start from the data's prior, not from a random bias: the occupancy
    /// head's bias is the logit of [`OCCUPANCY_PRIOR`] (of [`FREESPACE_PRIOR`] for
    /// [`crate::Variant::Ff`], whose head holds freespace logits), the cost head's is 0,
    /// and both read-outs' weights start at [`HEAD_WEIGHT_SCALE`] of the usual bound.
    /// Parameter ids are assigned in a fixed order, so optimizer state saved by one
    /// process resumes in another.
    ///
    /// # Errors
    /// [`ModelError::Config`] if `config` has a zero width or depth.
    pub fn new_seeded(
        config: &ModelConfig,
        device: &Device,
        seed: u64,
    ) -> Result<Self, ModelError> {
        config.validate()?;
        let init = &mut Init::new(seed);
        let c = &config.block_channels;
        let l = &config.block_layers;
        let blocks = vec![
            Block::new(config.in_channels, c[0], l[0], init, device),
            Block::new(c[0], c[1], l[1], init, device),
            Block::new(c[1], c[2], l[2], init, device),
            Block::new(c[2], c[3], l[3], init, device),
            Block::new(config.concat_channels(), c[4], l[4], init, device),
        ];
        let sign = if config.variant.head_is_freespace() {
            -1.0
        } else {
            1.0
        };
        let occupancy = Decoder::new(
            config,
            occupancy_head_bias(config.variant),
            sign * PRESENT_PRIOR_LOGIT,
            init,
            device,
        );
        let cost = Decoder::new(config, 0.0, 0.0, init, device);
        let net = Self {
            blocks,
            occupancy,
            cost,
            config: config.clone(),
        };
        Ok(net.map(&mut SequentialIds { next: 0 }))
    }

    /// The config this network was built from.
    #[must_use]
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Checks an input shape `[B, C, H, W]` against the config.
    ///
    /// # Errors
    /// [`ModelError::InputShape`] on a zero batch, wrong channel count or H, W not positive
    /// multiples of 8.
    pub fn check_input_shape(&self, shape: [usize; 4]) -> Result<(), ModelError> {
        let [b, c, h, w] = shape;
        let bad = |why: String| Err(ModelError::InputShape { shape, why });
        if b == 0 {
            return bad("batch is 0".into());
        }
        if c != self.config.in_channels {
            return bad(format!("expected {} channels", self.config.in_channels));
        }
        if h == 0 || w == 0 || h % 8 != 0 || w % 8 != 0 {
            return bad("H and W must be positive multiples of 8".into());
        }
        Ok(())
    }

    /// Forward pass: `(occupancy_logits, residual_cost)`, each `[B, horizons, H, W]`.
    ///
    /// Batch norm uses batch statistics (and updates the running ones) when the network is
    /// on an autodiff device and in training state; the running statistics otherwise.
    /// The caller guarantees the shape ([`ForecastNet::check_input_shape`]); burn panics on
    /// a mismatch, so [`ForecastNet::infer`] is the checked entry point.
    pub fn forward(&self, input: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
        let [b1, b2, b3, b4, b5] = [0, 1, 2, 3, 4].map(|i| &self.blocks[i]);
        let skip = (!self.config.present_prior.is_empty()).then(|| input.clone());
        let x1 = b1.forward(input);
        let x2 = b2.forward(pool(x1.clone(), 2));
        let x3 = b3.forward(pool(x2.clone(), 2));
        let x4 = b4.forward(pool(x3.clone(), 2));
        let quarter = Tensor::cat(vec![pool(x1, 4), pool(x2, 2), x3, upsample2(x4)], 1);
        let x5 = b5.forward(quarter);
        (
            self.occupancy.forward(x5.clone(), skip.as_ref()),
            self.cost.forward(x5, skip.as_ref()),
        )
    }

    /// Checked forward of one sample `[C, H, W]` (row-major f32): the two outputs
    /// `[horizons, H, W]` as plain vectors.
    ///
    /// # Errors
    /// [`ModelError::InputLen`] / [`ModelError::InputShape`] on a bad input,
    /// [`ModelError::Burn`] if reading the result back fails.
    pub fn infer(
        &self,
        input: &[f32],
        height: usize,
        width: usize,
    ) -> Result<(Vec<f32>, Vec<f32>), ModelError> {
        let x = self.input_tensor(input, height, width)?;
        let (occ, cost) = self.forward(x);
        Ok((tensor_to_vec(occ)?, tensor_to_vec(cost)?))
    }

    /// Builds the `[1, C, H, W]` input tensor on this network's device after checking the
    /// shape and length.
    pub(crate) fn input_tensor(
        &self,
        input: &[f32],
        height: usize,
        width: usize,
    ) -> Result<Tensor<4>, ModelError> {
        let channels = self.config.in_channels;
        self.check_input_shape([1, channels, height, width])?;
        let expected = channels * height * width;
        if input.len() != expected {
            return Err(ModelError::InputLen {
                got: input.len(),
                expected,
                channels,
                height,
                width,
            });
        }
        let data = TensorData::new(input.to_vec(), [1, channels, height, width]);
        Ok(Tensor::from_data(data, &self.device()))
    }

    /// The device of the network's parameters.
    #[must_use]
    pub fn device(&self) -> Device {
        self.blocks[0].layers[0].conv.weight.val().device()
    }
}

/// Weight initialisation from a seeded SplitMix64 generator.
struct Init {
    state: u64,
}

impl Init {
    fn new(seed: u64) -> Self {
        Self {
            state: seed ^ 0x6f63_635f_6d6f_6465,
        }
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// A parameter of `shape`, uniform in `[-1/sqrt(fan_in), 1/sqrt(fan_in))`.
    fn uniform<const D: usize>(
        &mut self,
        shape: [usize; D],
        fan_in: usize,
        device: &Device,
    ) -> Param<Tensor<D>> {
        self.uniform_scaled(shape, fan_in, 1.0, device)
    }

    /// [`Init::uniform`] with the bound multiplied by `scale`.
    fn uniform_scaled<const D: usize>(
        &mut self,
        shape: [usize; D],
        fan_in: usize,
        scale: f32,
        device: &Device,
    ) -> Param<Tensor<D>> {
        let values = self.values(shape.iter().product(), fan_in, scale);
        Param::from_tensor(Tensor::from_data(TensorData::new(values, shape), device))
    }

    /// `n` values uniform in `scale * [-1/sqrt(fan_in), 1/sqrt(fan_in))`.
    fn values(&mut self, n: usize, fan_in: usize, scale: f32) -> Vec<f32> {
        let bound = scale / (fan_in.max(1) as f32).sqrt();
        (0..n)
            .map(|_| {
                let unit = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
                (2.0 * unit - 1.0) * bound
            })
            .collect()
    }
}

/// The starting bias of the occupancy head: the logit of the prior its outputs mean.
#[must_use]
pub fn occupancy_head_bias(variant: crate::Variant) -> f32 {
    let p = if variant.head_is_freespace() {
        FREESPACE_PRIOR
    } else {
        OCCUPANCY_PRIOR
    };
    (p / (1.0 - p)).ln()
}

/// `size` x `size` max-pool, stride `size`.
fn pool(x: Tensor<4>, size: usize) -> Tensor<4> {
    max_pool2d(x, MaxPoolOptions::new([size, size]))
}

/// Nearest upsampling x2 (floor mapping: each value repeated 2 x 2).
fn upsample2(x: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    interpolate(
        x,
        InterpolateOptions::new(InterpolateMode::Nearest)
            .with_align_corners(false)
            .with_output_size([2 * h, 2 * w]),
    )
}

/// Reads a tensor back as f32.
pub(crate) fn tensor_to_vec<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, ModelError> {
    let data = t
        .try_into_data()
        .map_err(|e| ModelError::Burn(format!("{e:?}")))?;
    data.try_into_vec::<f32>()
        .map_err(|e| ModelError::Burn(format!("{e:?}")))
}
