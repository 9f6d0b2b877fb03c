//! occ's trainable forecasting network (ALGORITHMS.md §8), in burn 0.22.
//!
//! - [`ModelConfig`]: widths and depths ([`ModelConfig::reference`], the paper's;
//!   [`ModelConfig::cpu`], sized for the `cpu` profile), parameter and MAC counts.
//! - [`ForecastNet`]: the network (a burn `Module`): `forward`, checked [`ForecastNet::infer`],
//!   [`ForecastNet::to_spec`] (the export IR of `occ-onnx`), weight checkpoints.
//! - [`Trainer`]: per-sample forward, backward of *injected output gradients* (the critic
//!   and the scorer send them), gradient accumulation, Adam with the paper's step schedule,
//!   checkpoints that resume.
//!
//! # Backends
//! Burn 0.22 has no backend type parameter: tensors and modules carry their backend in
//! their `Device`. [`cpu_device`] is the pure-Rust Flex backend (SIMD, rayon threads);
//! [`train_device`] is the same with autodiff. With the cargo feature `wgpu` (not built by
//! default), [`gpu_device`] selects burn's wgpu backend.

pub mod alloc;
pub mod bn_relu;
mod checkpoint;
pub mod config;
pub mod conv3x3;
mod export;
pub mod gemm;
mod net;
mod train;
pub mod up2x2;

use std::path::PathBuf;

pub use burn;
pub use burn::tensor::Device;
pub use config::{FREESPACE_PRIOR, OCCUPANCY_PRIOR};
pub use config::{ModelConfig, Variant};
pub use export::{COST_OUTPUT, INPUT_NAME, METADATA_CONFIG, METADATA_VARIANT, OCCUPANCY_OUTPUT};
pub use net::{Block, ConvBnRelu, Decoder, ForecastNet, UpBnRelu, occupancy_head_bias};
pub use train::{Backward, GradReduce, TrainConfig, Trainer};

/// The inference device: burn's Flex backend (pure-Rust CPU).
#[must_use]
pub fn cpu_device() -> Device {
    Device::flex()
}

/// The training device: Flex with autodiff.
#[must_use]
pub fn train_device() -> Device {
    Device::flex().autodiff()
}

/// A GPU device through burn's wgpu backend (feature `wgpu`; not built by default).
#[cfg(feature = "wgpu")]
#[must_use]
pub fn gpu_device() -> Device {
    Device::wgpu(Default::default())
}

/// What can go wrong building, running, training or loading the network.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A width or depth is zero, or the config could not be (de)serialised.
    #[error("invalid model config: {0}")]
    Config(String),
    /// The input tensor's shape does not fit the network.
    #[error("input shape {shape:?} (B, C, H, W): {why}")]
    InputShape {
        /// The shape given.
        shape: [usize; 4],
        /// What is wrong with it.
        why: String,
    },
    /// The input slice has the wrong number of values.
    #[error("input has {got} values, expected {expected} = {channels} x {height} x {width}")]
    InputLen {
        /// Values given.
        got: usize,
        /// Values expected.
        expected: usize,
        /// Channels expected.
        channels: usize,
        /// Height given.
        height: usize,
        /// Width given.
        width: usize,
    },
    /// An injected gradient has the wrong number of values.
    #[error("gradient for `{output}` has {got} values, expected {expected} (the output's size)")]
    GradLen {
        /// Which output (`occupancy_logits` or `residual_cost`).
        output: &'static str,
        /// Values given.
        got: usize,
        /// Values expected.
        expected: usize,
    },
    /// `backward` was called with no forward whose outputs it could differentiate.
    #[error("backward without a queued forward (each forward allows one backward)")]
    NoForward,
    /// A training config value is out of range.
    #[error("invalid train config: {0}")]
    TrainConfig(String),
    /// A checkpoint could not be read, written, or does not fit the config.
    #[error("checkpoint {}: {what}", path.display())]
    Checkpoint {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// The backward worker thread could not start, or ended.
    #[error("backward worker: {0}")]
    BackwardWorker(String),
    /// The data-parallel all-reduce failed (a peer died, a time limit), or returned a buffer
    /// of the wrong length.
    #[error("data-parallel all-reduce: {0}")]
    Reduce(String),
    /// Burn failed (reading a tensor back, an unsupported layer setting).
    #[error("burn: {0}")]
    Burn(String),
}
