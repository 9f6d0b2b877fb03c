//! The transport's error type.

use thiserror::Error;

/// Everything that can go wrong in the transport. Every variant names the service it concerns
/// (where there is one), and mismatches carry both the expected and the found value, so that a
/// stage built for another graph or grid fails at start with a message that says why.
#[derive(Debug, Error)]
pub enum TransportError {
    /// The prefix cannot be used as an iceoryx2 file-name prefix.
    #[error("invalid transport prefix {prefix:?}: {reason}")]
    InvalidPrefix {
        /// The prefix as given.
        prefix: String,
        /// Why it was refused.
        reason: String,
    },
    /// The root path cannot be used as the iceoryx2 root path.
    #[error("invalid transport root path {path:?}: {reason}")]
    InvalidRootPath {
        /// The path as given.
        path: String,
        /// Why it was refused.
        reason: String,
    },
    /// A node name, service name or attribute value is not valid for iceoryx2.
    #[error("invalid name {name:?} for {what}: {reason}")]
    InvalidName {
        /// What the name was for ("node", "service", "attribute value of occ.shape", ...).
        what: String,
        /// The name as given.
        name: String,
        /// Why it was refused.
        reason: String,
    },
    /// The iceoryx2 node could not be created.
    #[error("cannot create transport node {node:?} with prefix {prefix:?}: {cause}")]
    Node {
        /// Node name.
        node: String,
        /// Transport prefix.
        prefix: String,
        /// iceoryx2's reason.
        cause: String,
    },
    /// The service exists with a different value of a required attribute (dtype, shape, graph
    /// hash, header type or maximum payload size).
    #[error(
        "service {service:?}: attribute {key} is {found:?} but this stage expects {expected:?} \
         (was it built for another graph or grid?)"
    )]
    AttributeMismatch {
        /// Service name.
        service: String,
        /// Attribute key, for example `occ.shape`.
        key: String,
        /// The value this endpoint requires.
        expected: String,
        /// The value the existing service carries (`<missing>` when it has no such key).
        found: String,
    },
    /// The service exists with another header or payload type.
    #[error(
        "service {service:?} exists with an incompatible message type; this endpoint expects \
         header {expected_header} and a [u8] payload aligned to {align} bytes"
    )]
    IncompatibleTypes {
        /// Service name.
        service: String,
        /// Header type name this endpoint uses.
        expected_header: &'static str,
        /// Payload alignment this endpoint requires.
        align: usize,
    },
    /// The service exists but was sized for fewer ports, a smaller buffer or history.
    #[error("service {service:?}: existing QoS is too small: {detail}; requested {requested}")]
    QosMismatch {
        /// Service name.
        service: String,
        /// What the existing service supports, as far as it could be read.
        detail: String,
        /// What this endpoint asked for.
        requested: String,
    },
    /// The QoS asked for cannot be built (for example a history longer than the buffer in a
    /// service that does not overwrite).
    #[error("service {service:?}: invalid QoS: {reason}")]
    InvalidQos {
        /// Service name.
        service: String,
        /// Why it is invalid.
        reason: String,
    },
    /// Any other iceoryx2 failure, with the operation that failed.
    #[error("service {service:?}: {op} failed: {cause}")]
    Iceoryx {
        /// Service name (or node name for node-level operations).
        service: String,
        /// The operation, for example `create publisher`.
        op: &'static str,
        /// iceoryx2's reason.
        cause: String,
    },
    /// A loan asked for more payload bytes than the service was sized for.
    #[error(
        "service {service:?}: payload of {requested} bytes exceeds the service maximum of {max} bytes"
    )]
    PayloadTooLarge {
        /// Service name.
        service: String,
        /// Bytes asked for.
        requested: usize,
        /// The service's maximum payload.
        max: usize,
    },
    /// A received sample claims more payload bytes than it carries (a peer built from other code).
    #[error("service {service:?}: sample claims {claimed} payload bytes but carries {available}")]
    CorruptSample {
        /// Service name.
        service: String,
        /// Bytes the envelope claims.
        claimed: u64,
        /// Bytes the sample carries.
        available: usize,
    },
    /// The payload does not start at the required alignment.
    #[error("service {service:?}: payload at {addr:#x} is not {required}-byte aligned")]
    Misaligned {
        /// Service name.
        service: String,
        /// Address of the payload.
        addr: usize,
        /// Required alignment in bytes.
        required: usize,
    },
    /// A typed view of the payload was asked for with the wrong element type or length.
    #[error(
        "service {service:?}: cannot view the payload as {expected}: dtype is {found}, \
         {len} bytes"
    )]
    DTypeMismatch {
        /// Service name.
        service: String,
        /// The element type asked for.
        expected: &'static str,
        /// The sample's (or service's) element type.
        found: String,
        /// Payload length in bytes.
        len: usize,
    },
    /// A blocking wait was interrupted by a signal.
    #[error("service {service:?}: wait interrupted by a signal")]
    Interrupted {
        /// Service name.
        service: String,
    },
    /// Listing or cleaning up the nodes of a prefix failed.
    #[error("cleanup of dead nodes under prefix {prefix:?} failed: {cause}")]
    Cleanup {
        /// Transport prefix.
        prefix: String,
        /// iceoryx2's reason.
        cause: String,
    },
    /// A prefix's iceoryx2 management file is another user's, or cannot be made private.
    #[error("{}: {reason}", path.display())]
    ManagementFile {
        /// The file (`/dev/shm/<prefix><hash>_node.<version>.global_mgmt`).
        path: std::path::PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// An I/O failure in the benchmark's Unix-socket comparison or its threads.
    #[error("benchmark failed: {cause}")]
    Bench {
        /// What went wrong.
        cause: String,
    },
}
