//! The crate's one error type.

use std::path::PathBuf;

/// What can go wrong checking, exporting or running a [`crate::NetSpec`].
#[derive(Debug, thiserror::Error)]
pub enum OnnxError {
    /// The spec as a whole is wrong (its input, its outputs).
    #[error("net spec: {reason}")]
    Spec {
        /// What is wrong.
        reason: String,
    },
    /// One node is wrong.
    #[error("net spec node {index} {node:?}: {reason}")]
    Node {
        /// Position of the node in `NetSpec::nodes`.
        index: usize,
        /// Its name.
        node: String,
        /// What is wrong.
        reason: String,
    },
    /// The reference forward got an input of the wrong length.
    #[error("input has {got} values, the spec's input {shape:?} needs {expected}")]
    InputLength {
        /// Values the spec's input shape needs.
        expected: usize,
        /// Values given.
        got: usize,
        /// The spec's input shape.
        shape: [usize; 4],
    },
    /// The spec's input is `u8` and an input value is not one.
    #[error("input value {value} at index {index} is not a u8, and the spec's input is u8")]
    InputNotU8 {
        /// Index of the value.
        index: usize,
        /// The value.
        value: f32,
    },
    /// Reading an ONNX file failed.
    #[error("reading {path}: {reason}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// Writing the ONNX file failed.
    #[error("writing {path}: {reason}")]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}
