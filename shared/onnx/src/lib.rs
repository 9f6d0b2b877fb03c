//! occ's network as a framework-free graph of layers with their weights ([`NetSpec`]), its
//! ONNX export written by occ itself ([`export`]), and a plain Rust forward pass over the
//! same graph ([`reference`](mod@crate::reference)) that the export is tested against.
//!
//! - [`NetSpec::validate`], [`NetSpec::output_shapes`]: checks and shape inference.
//! - [`NetSpec::folded`], [`fold`]: batch norm folded into the convolution before it.
//! - [`write_onnx`], [`to_model_proto`]: ONNX opset 13, weights as initializers.
//! - [`reference::forward`]: the oracle; [`reference::max_relative_error`]: the tolerance.
//! - [`synthetic`]: the network topology of ALGORITHMS.md §8 with random weights.

pub mod calibrate;
mod check;
pub mod error;
pub mod export;
pub mod fold;
pub mod reference;
pub mod spec;
pub mod synthetic;

pub use error::OnnxError;
pub use export::{OPSET, read_metadata, to_model_proto, to_onnx_bytes, write_onnx};
pub use spec::{BatchNorm, Conv2d, ConvTranspose2d, NetSpec, Node, Op};
