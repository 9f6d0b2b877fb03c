//! The network's shape: widths, depths, and what they cost (parameters, multiply-adds).

use serde::{Deserialize, Serialize};

use crate::ModelError;

/// What the network's outputs are trained as: the graph file's `[node.forecaster] variant`
/// (a label here: the network is the same). With [`Variant::Ff`] the occupancy head is read
/// directly as freespace logits; with [`Variant::Il`] only the cost head is trained.
pub use occ_graph::Variant;

/// The network's hyper-parameters (see ALGORITHMS.md §8 and [`crate::ForecastNet`]).
///
/// Blocks 1-4 run at 1, 1/2, 1/4 and 1/8 of the input resolution, block 5 at 1/4; each
/// decoder goes 1/4 -> 1/2 (`decoder_channels[0]`) -> 1 (`decoder_channels[1]`) and ends in
/// a 1x1 convolution to `horizons` channels.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Input channels (history sweeps x height bins).
    pub in_channels: usize,
    /// Output channels of each head (forecast horizons).
    pub horizons: usize,
    /// Conv3x3-BN-ReLU layers in each encoder block.
    pub block_layers: [usize; 5],
    /// Output channels of each encoder block.
    pub block_channels: [usize; 5],
    /// Channels of the decoder at 1/2 and at full resolution.
    pub decoder_channels: [usize; 2],
    /// What the heads are trained as (a label; does not change the network).
    #[serde(default)]
    pub variant: Variant,
    /// The present-occupancy prior, occ's option beyond the paper (empty: the paper's
    /// network). When not empty, both read-outs also see the input voxels at full
    /// resolution: each head's 1x1 conv runs over the decoder's features concatenated with
    /// the `in_channels` input channels, and starts with weight [`PRESENT_PRIOR_LOGIT`]
    /// (negated for the FF head, which holds freespace) on the input channels listed here
    /// (the present sweep's bins above the ground), 0 on the others. At step 0 the network
    /// is then persistence (a cell the present sweep saw occupied starts near
    /// `bias + PRESENT_PRIOR_LOGIT`) and learns what changes: motion, occlusion, the
    /// unseen. The decoder alone ends at 1/4 resolution plus two learned upsamplings.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub present_prior: Vec<usize>,
}

/// The starting weight of each present-sweep input channel in the read-outs with
/// [`ModelConfig::present_prior`]: a cell with one occupied bin above the ground starts at
/// the occupancy prior's logit (about -5.1) plus this, about +3.9, where persistence puts
/// +4.
pub const PRESENT_PRIOR_LOGIT: f32 = 9.0;

/// Kernel of each head's final convolution (1x1: the head is a per-cell linear read-out).
pub const HEAD_KERNEL: usize = 1;

/// The fraction of traversed cells that hold an obstacle in the synthetic logs (0.5-0.7 %
/// on the urban, highway and parking logs, from the independent recomputation of the
/// ground truth in issue 10): the occupancy head starts at its logit, about -5.1, so that
/// at step 0 the raymax of every ray is "free" until an obstacle is learned, instead of
/// one random bias deciding a horizon ([`crate::ForecastNet::new_seeded`]).
pub const OCCUPANCY_PRIOR: f32 = 0.006;

/// The fraction of traversed cells that are free, the cells and the target of the FF loss
/// (unseen cells behind obstacles count as not free): about 0.18 on the training logs
/// urban 101, highway 102 and parking 103 (the all-free forecast's mean F1 there is 0.308,
/// `2p / (1 + p)`; 0.17 to 0.20 per horizon, `occ eval` of the 12-20 all-free `ff.onnx`).
/// The start of the FF head, which holds freespace logits. (0.97, the free fraction of the
/// labelled cells, was the start while the FF loss took the labelled cells only.)
pub const FREESPACE_PRIOR: f32 = 0.18;

/// The read-out weights of both heads start at this fraction of the usual
/// `1/sqrt(fan_in)` bound, so the heads start at their bias everywhere.
pub const HEAD_WEIGHT_SCALE: f32 = 0.1;

/// Batch-norm epsilon of every layer (burn's default).
pub const BN_EPSILON: f64 = 1e-5;

/// Batch-norm momentum of the running statistics. Training runs one frame at a time, so
/// burn's (and PyTorch's) default 0.1 made the exported statistics a mean over the last
/// ten or so frames: frames of the last log only. At 0.002 they average the last ~500
/// frames, about three logs, one of each scenario in the shipped recipe's order.
pub const BN_MOMENTUM: f64 = 0.002;

impl ModelConfig {
    /// The paper's network: blocks of [2, 2, 3, 6, 5] layers, [32, 64, 128, 256, 256]
    /// channels, decoders 128 then 64.
    #[must_use]
    pub fn reference(in_channels: usize, horizons: usize) -> Self {
        Self {
            in_channels,
            horizons,
            block_layers: [2, 2, 3, 6, 5],
            block_channels: [32, 64, 128, 256, 256],
            decoder_channels: [128, 64],
            variant: Variant::Ours,
            present_prior: Vec::new(),
        }
    }

    /// The `cpu` profile's network, sized to about 0.5 GMAC per 256 x 160 frame with 45
    /// inputs, so that the forecast fits the profile's 100 ms sweep-to-plan budget on two
    /// cores next to the other stages (ARCHITECTURE.md, "The cpu profile"): blocks of
    /// [1, 2, 2, 3, 2] layers, [8, 16, 32, 48, 32] channels, decoders 16 then 8.
    #[must_use]
    pub fn cpu(in_channels: usize, horizons: usize) -> Self {
        Self {
            in_channels,
            horizons,
            block_layers: [1, 2, 2, 3, 2],
            block_channels: [8, 16, 32, 48, 32],
            decoder_channels: [16, 8],
            variant: Variant::Ours,
            present_prior: Vec::new(),
        }
    }

    /// The same config with the present-occupancy prior on `channels`
    /// ([`ModelConfig::present_prior`]).
    #[must_use]
    pub fn with_present_prior(mut self, channels: Vec<usize>) -> Self {
        self.present_prior = channels;
        self
    }

    /// Input channels of each read-out: the decoder's, plus the input's with the prior.
    #[must_use]
    pub fn head_in_channels(&self) -> usize {
        self.decoder_channels[1]
            + if self.present_prior.is_empty() {
                0
            } else {
                self.in_channels
            }
    }

    /// The same config with another variant label.
    #[must_use]
    pub fn with_variant(mut self, variant: Variant) -> Self {
        self.variant = variant;
        self
    }

    /// Checks every width and depth is at least 1.
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the first zero.
    pub fn validate(&self) -> Result<(), ModelError> {
        let zero = |what: &str| Err(ModelError::Config(format!("{what} must be at least 1")));
        if self.in_channels == 0 {
            return zero("in_channels");
        }
        if self.horizons == 0 {
            return zero("horizons");
        }
        if let Some(i) = self.block_layers.iter().position(|&n| n == 0) {
            return zero(&format!("block_layers[{i}]"));
        }
        if let Some(i) = self.block_channels.iter().position(|&n| n == 0) {
            return zero(&format!("block_channels[{i}]"));
        }
        if let Some(i) = self.decoder_channels.iter().position(|&n| n == 0) {
            return zero(&format!("decoder_channels[{i}]"));
        }
        if let Some(&c) = self.present_prior.iter().find(|&&c| c >= self.in_channels) {
            return Err(ModelError::Config(format!(
                "present_prior channel {c} is not below in_channels {}",
                self.in_channels
            )));
        }
        Ok(())
    }

    /// Channels into block 5: blocks 1-4 concatenated.
    #[must_use]
    pub fn concat_channels(&self) -> usize {
        self.block_channels[..4].iter().sum()
    }

    /// Every layer with weights, in network order: `(kind, in, out, kernel, resolution
    /// divisor of its *output*)`. The two decoders appear once each.
    fn layers(&self) -> Vec<Layer> {
        let mut layers = Vec::new();
        let mut prev = self.in_channels;
        for b in 0..5 {
            let divisor = [1, 2, 4, 8, 4][b];
            let first_in = if b == 4 { self.concat_channels() } else { prev };
            for l in 0..self.block_layers[b] {
                let cin = if l == 0 {
                    first_in
                } else {
                    self.block_channels[b]
                };
                layers.push(Layer::conv(cin, self.block_channels[b], 3, divisor, true));
            }
            prev = self.block_channels[b];
        }
        let [d0, d1] = self.decoder_channels;
        for _ in 0..2 {
            layers.push(Layer::up(self.block_channels[4], d0, 2));
            layers.push(Layer::conv(d0, d0, 3, 2, true));
            layers.push(Layer::up(d0, d1, 1));
            layers.push(Layer::conv(d1, d1, 3, 1, true));
            layers.push(Layer::conv(
                self.head_in_channels(),
                self.horizons,
                HEAD_KERNEL,
                1,
                false,
            ));
        }
        layers
    }

    /// Trainable parameters: convolution weights, head biases, batch-norm scale and shift
    /// (not the running statistics, which burn's `num_params` also counts).
    #[must_use]
    pub fn param_count(&self) -> usize {
        self.layers()
            .iter()
            .map(|l| {
                let weights = l.cin * l.cout * l.kernel * l.kernel;
                if l.bn {
                    weights + 2 * l.cout
                } else {
                    weights + l.cout
                }
            })
            .sum()
    }

    /// Batch-norm running statistics (mean and variance of each normalised channel).
    #[must_use]
    pub fn running_stat_count(&self) -> usize {
        self.layers()
            .iter()
            .filter(|l| l.bn)
            .map(|l| 2 * l.cout)
            .sum()
    }

    /// Multiply-accumulates of one forward pass on a `height` x `width` input (convolutions
    /// only; batch norm, ReLU, pooling and resizing are a few per element and not counted).
    /// `height` and `width` should be divisible by 8.
    #[must_use]
    pub fn macs(&self, height: usize, width: usize) -> u64 {
        let cells = (height * width) as u64;
        self.layers()
            .iter()
            .map(|l| {
                let out_cells = cells / (l.divisor * l.divisor) as u64;
                // A transposed conv with stride = kernel touches each output cell once per
                // input channel: the same count as a conv with a 1x1 kernel at the output.
                let taps = if l.transposed {
                    1
                } else {
                    (l.kernel * l.kernel) as u64
                };
                out_cells * taps * (l.cin * l.cout) as u64
            })
            .sum()
    }

    /// The config as JSON (stored in checkpoints).
    ///
    /// # Errors
    /// [`ModelError::Config`] if serialisation fails (it does not for this type).
    pub fn to_json(&self) -> Result<String, ModelError> {
        serde_json::to_string(self).map_err(|e| ModelError::Config(e.to_string()))
    }

    /// Parses [`ModelConfig::to_json`]'s output.
    ///
    /// # Errors
    /// [`ModelError::Config`] with serde's message.
    pub fn from_json(json: &str) -> Result<Self, ModelError> {
        serde_json::from_str(json).map_err(|e| ModelError::Config(e.to_string()))
    }
}

#[derive(Debug, Clone, Copy)]
struct Layer {
    cin: usize,
    cout: usize,
    kernel: usize,
    divisor: usize,
    bn: bool,
    transposed: bool,
}

impl Layer {
    fn conv(cin: usize, cout: usize, kernel: usize, divisor: usize, bn: bool) -> Self {
        Self {
            cin,
            cout,
            kernel,
            divisor,
            bn,
            transposed: false,
        }
    }

    fn up(cin: usize, cout: usize, divisor: usize) -> Self {
        Self {
            cin,
            cout,
            kernel: 2,
            divisor,
            bn: true,
            transposed: true,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_counts() {
        let c = ModelConfig::reference(540, 7);
        assert_eq!(c.param_count(), 8_003_470);
        assert_eq!(c.concat_channels(), 480);
        // 183 GMAC at 704 x 400.
        assert_eq!(c.macs(400, 704), 183_035_494_400);
    }

    #[test]
    fn cpu_budget() {
        let c = ModelConfig::cpu(45, 7);
        let macs = c.macs(160, 256);
        assert!((300_000_000..700_000_000).contains(&macs), "{macs}");
        assert_eq!(macs, 459_079_680);
        assert_eq!(c.param_count(), 126_806);
    }

    #[test]
    fn json_round_trip_and_validate() {
        let c = ModelConfig::cpu(45, 7).with_variant(Variant::Ff);
        assert_eq!(ModelConfig::from_json(&c.to_json().unwrap()).unwrap(), c);
        let mut bad = c.clone();
        bad.block_channels[2] = 0;
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("block_channels[2]"), "{err}");
    }
}
