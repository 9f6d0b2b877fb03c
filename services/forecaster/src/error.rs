//! Why a forecaster refused to start or to forecast.

use std::path::PathBuf;

/// Errors of the forecaster backends. Shapes are written as `[d0, d1, ...]`, `?` for a
/// dimension the model leaves open.
#[derive(Debug, thiserror::Error)]
pub enum ForecastError {
    /// The input slice does not have the grid's input length.
    #[error("forecaster input has {got} bytes, the grid needs {expected} ([T_in*H, L, W])")]
    InputLength {
        /// `T_in * H * L * W`.
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// An output slice does not have the grid's forecast length.
    #[error(
        "forecaster {which} buffer has {got} values, the grid needs {expected} ([T_out, L, W])"
    )]
    OutputLength {
        /// Which output.
        which: &'static str,
        /// `T_out * L * W`.
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// The model file could not be read.
    #[error("cannot read model file {path}: {reason}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        reason: String,
    },
    /// The file is not an ONNX model.
    #[error("{path} is not an ONNX model: {reason}")]
    NotOnnx {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        reason: String,
    },
    /// The model has the wrong number of inputs or outputs.
    #[error("model {path} has {got} {what}, the forecast contract needs {expected}")]
    Arity {
        /// The file.
        path: PathBuf,
        /// "inputs" or "outputs".
        what: &'static str,
        /// Count in the model.
        got: usize,
        /// Count required.
        expected: usize,
    },
    /// The model's input does not match the grid's input shape.
    #[error("model {path} input {name:?} has shape {model}, the grid's input is {expected}")]
    InputShape {
        /// The file.
        path: PathBuf,
        /// Input name in the model.
        name: String,
        /// Shape the model declares.
        model: String,
        /// Shape the grid requires, `[1, T_in*H, L, W]`.
        expected: String,
    },
    /// A model output does not match the grid's forecast shape.
    #[error(
        "model {path} output {index} ({which}, {name:?}) has shape {model}, the grid's forecast is {expected}"
    )]
    OutputShape {
        /// The file.
        path: PathBuf,
        /// Output index (0 logits, 1 residual).
        index: usize,
        /// Which output.
        which: &'static str,
        /// Output name in the model.
        name: String,
        /// Shape the model computes.
        model: String,
        /// Shape the grid requires, `[1, T_out, L, W]`.
        expected: String,
    },
    /// A model input or output has an unsupported element type.
    #[error("model {path} {what} has element type {got}, supported: {supported}")]
    DatumType {
        /// The file.
        path: PathBuf,
        /// Which tensor.
        what: String,
        /// Its type.
        got: String,
        /// What is accepted.
        supported: &'static str,
    },
    /// tract could not parse, type or optimise the model.
    #[error("model {path}: tract failed to {stage}: {reason}")]
    Model {
        /// The file.
        path: PathBuf,
        /// The step that failed.
        stage: &'static str,
        /// tract's error chain.
        reason: String,
    },
    /// The thread pool could not be built.
    #[error("cannot start a {threads}-thread pool for tract: {reason}")]
    ThreadPool {
        /// Threads asked for.
        threads: usize,
        /// The reason.
        reason: String,
    },
    /// tract failed while running the model.
    #[error("model run failed: {reason}")]
    Run {
        /// tract's error chain.
        reason: String,
    },
}
