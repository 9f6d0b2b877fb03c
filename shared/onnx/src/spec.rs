//! The export IR: a directed acyclic graph of named nodes over NCHW `f32` tensors, batch 1.
//!
//! The trainable network (`occ-model`, burn) describes itself as a [`NetSpec`] (in eval
//! mode: batch norm with its running statistics); the exporter writes it as ONNX, folding
//! each batch norm into the convolution before it. Every weight is plain row-major `f32`.

/// A 2-D convolution. `weight` is `[out_channels, in_channels, kernel[0], kernel[1]]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Conv2d {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Kernel size `[kh, kw]`.
    pub kernel: [usize; 2],
    /// Stride `[sh, sw]`.
    pub stride: [usize; 2],
    /// Zero padding on each side `[ph, pw]`.
    pub padding: [usize; 2],
    /// `[out, in, kh, kw]`, row-major.
    pub weight: Vec<f32>,
    /// `[out]`, or none.
    pub bias: Option<Vec<f32>>,
}

/// A 2-D transposed convolution. `weight` is `[in_channels, out_channels, kernel[0],
/// kernel[1]]` (the ONNX and PyTorch layout); no output padding, no dilation, one group.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvTranspose2d {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Kernel size `[kh, kw]`.
    pub kernel: [usize; 2],
    /// Stride `[sh, sw]`.
    pub stride: [usize; 2],
    /// Padding `[ph, pw]` (removed from each side of the full output).
    pub padding: [usize; 2],
    /// `[in, out, kh, kw]`, row-major.
    pub weight: Vec<f32>,
    /// `[out]`, or none.
    pub bias: Option<Vec<f32>>,
}

/// Batch norm in eval mode: `y = (x - mean) / sqrt(var + eps) * gamma + beta`, per channel.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchNorm {
    /// Scale, `[channels]`.
    pub gamma: Vec<f32>,
    /// Shift, `[channels]`.
    pub beta: Vec<f32>,
    /// Running mean, `[channels]`.
    pub mean: Vec<f32>,
    /// Running variance, `[channels]`.
    pub var: Vec<f32>,
    /// Added to the variance.
    pub eps: f32,
}

/// What a node computes.
#[derive(Debug, Clone, PartialEq)]
pub enum Op {
    /// Convolution, then batch norm (if any), then ReLU (if `relu`). One input.
    Conv {
        /// The convolution.
        conv: Conv2d,
        /// Batch norm after it (folded into it on export).
        bn: Option<BatchNorm>,
        /// ReLU after both.
        relu: bool,
    },
    /// Transposed convolution, then batch norm (if any), then ReLU (if `relu`). One input.
    ConvTranspose {
        /// The transposed convolution.
        conv: ConvTranspose2d,
        /// Batch norm after it (folded into it on export).
        bn: Option<BatchNorm>,
        /// ReLU after both.
        relu: bool,
    },
    /// Max pooling with a square window `size` and stride `size`, no padding. One input.
    MaxPool {
        /// Window and stride.
        size: usize,
    },
    /// Nearest-neighbour upsampling by an integer `factor` in H and W (each value repeated
    /// `factor x factor` times; ONNX `Resize`, mode `nearest`, `asymmetric`, `floor`). One
    /// input.
    UpsampleNearest {
        /// Integer scale factor.
        factor: usize,
    },
    /// Concatenation along channels, in input order. Two or more inputs.
    Concat,
    /// Cast the input to `f32` (a `u8` network input). One input.
    CastF32,
}

/// One node: its name (also the name of its output tensor), what it computes, and the
/// names of its inputs (the graph input or earlier nodes).
#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    /// Unique name; the node's output tensor has this name.
    pub name: String,
    /// The operation.
    pub op: Op,
    /// Input tensor names, in order.
    pub inputs: Vec<String>,
}

/// A network: one input `[1, channels, height, width]`, nodes in topological order, and
/// named outputs (each the name of a node).
#[derive(Debug, Clone, PartialEq)]
pub struct NetSpec {
    /// Name of the graph input tensor.
    pub input: String,
    /// Input shape `[1, C, H, W]`.
    pub input_shape: [usize; 4],
    /// Whether the input is `u8` (then the first node is usually [`Op::CastF32`]).
    pub input_u8: bool,
    /// Nodes in topological order.
    pub nodes: Vec<Node>,
    /// Output tensor names, in order (for the forecaster: occupancy logits, residual cost).
    pub outputs: Vec<String>,
    /// Key-value pairs written as the model's `metadata_props` (occ writes `occ.variant`
    /// and `occ.model_config`).
    pub metadata: Vec<(String, String)>,
}
