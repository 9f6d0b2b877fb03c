//! The stage runtime's error type and its two classes (configuration versus runtime).

use occ_transport::TransportError;
use thiserror::Error;

/// Whether an error can be cured by restarting the stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorClass {
    /// The stage is configured wrongly (bad arguments, a graph that does not match the services
    /// it opens). Restarting cannot help: the supervisor must never restart it. Exit code
    /// [`crate::EXIT_CONFIG`] (78, `EX_CONFIG`).
    Config,
    /// Anything else: the stage may work after a restart. Exit code [`crate::EXIT_FAILURE`] (1).
    Runtime,
}

/// Everything a stage or its runtime can fail with.
#[derive(Debug, Error)]
pub enum StageError {
    /// A configuration error: a bad argument or setting; never restarted.
    #[error("configuration error: {field}: {reason}")]
    Config {
        /// The argument or setting at fault, for example `--heartbeat-ms` or `model`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A transport failure. Its class depends on the variant: a service opened with other
    /// attributes, types or QoS, or an invalid name, is a configuration error.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// A runtime failure of the stage itself.
    #[error("{what} failed: {reason}")]
    Runtime {
        /// The operation that failed.
        what: String,
        /// Why.
        reason: String,
    },
    /// An operating-system call failed.
    #[error("{op} failed: {source}")]
    Io {
        /// The call, for example `sigaction(SIGTERM)`.
        op: &'static str,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
}

impl StageError {
    /// A configuration error about `field`.
    pub fn config(field: impl Into<String>, reason: impl std::fmt::Display) -> Self {
        Self::Config {
            field: field.into(),
            reason: reason.to_string(),
        }
    }

    /// A runtime failure of `what`.
    pub fn runtime(what: impl Into<String>, reason: impl std::fmt::Display) -> Self {
        Self::Runtime {
            what: what.into(),
            reason: reason.to_string(),
        }
    }

    /// Whether restarting can help.
    pub fn class(&self) -> ErrorClass {
        match self {
            Self::Config { .. } => ErrorClass::Config,
            Self::Transport(e) => match e {
                TransportError::InvalidPrefix { .. }
                | TransportError::InvalidRootPath { .. }
                | TransportError::InvalidName { .. }
                | TransportError::AttributeMismatch { .. }
                | TransportError::IncompatibleTypes { .. }
                | TransportError::QosMismatch { .. }
                | TransportError::InvalidQos { .. } => ErrorClass::Config,
                _ => ErrorClass::Runtime,
            },
            Self::Runtime { .. } | Self::Io { .. } => ErrorClass::Runtime,
        }
    }

    /// Whether this is a blocking wait that a signal interrupted (not a failure: the runtime
    /// treats it as an idle step and checks for a stop request).
    pub fn is_interrupted(&self) -> bool {
        matches!(self, Self::Transport(TransportError::Interrupted { .. }))
    }
}
