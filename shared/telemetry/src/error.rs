//! Errors of the telemetry crate.

use std::path::PathBuf;

/// What can go wrong while declaring chains or writing a report or a plot.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    /// Two chains with one name.
    #[error("duplicate chain name {name:?}")]
    DuplicateChain {
        /// The repeated name.
        name: String,
    },
    /// A chain with an empty name, `from` or `to`.
    #[error("chain {name:?} has an empty {field}")]
    EmptyChainField {
        /// The chain's name (possibly empty).
        name: String,
        /// `name`, `from` or `to`.
        field: &'static str,
    },
    /// The chain timeout must be positive.
    #[error("chain timeout must be positive, got {timeout_ns} ns")]
    InvalidTimeout {
        /// The rejected timeout.
        timeout_ns: i64,
    },
    /// A plot size too small to draw into.
    #[error(
        "plot size {width_px}x{height_px} px is too small (at least {min_width_px}x{min_height_px})"
    )]
    PlotTooSmall {
        /// Requested width.
        width_px: u32,
        /// Requested height.
        height_px: u32,
        /// Smallest accepted width.
        min_width_px: u32,
        /// Smallest accepted height.
        min_height_px: u32,
    },
    /// Encoding the PNG failed.
    #[error("encoding PNG: {source}")]
    PngEncode {
        /// The encoder's error.
        #[source]
        source: png::EncodingError,
    },
    /// Serializing the report to JSON failed.
    #[error("serializing the latency report: {source}")]
    Json {
        /// serde_json's error.
        #[source]
        source: serde_json::Error,
    },
    /// Writing a file failed.
    #[error("writing {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
}
