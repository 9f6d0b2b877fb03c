//! The one error type of this crate.

use std::path::PathBuf;

/// Why reading or writing a log failed. Every variant says what was wrong and where:
/// the file, the topic, the message index or log time.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LogError {
    /// The file could not be opened, created, mapped or flushed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Writing an MCAP record failed (I/O on the underlying stream or an MCAP limit).
    #[error("writing {what}: {source}")]
    Write {
        /// What was being written ("message on /tf at 1000 ns", "summary", ...).
        what: String,
        /// The MCAP writer's error.
        source: mcap::McapError,
    },
    /// A message time is negative; MCAP log times are unsigned nanoseconds.
    #[error("topic {topic}: time {time_ns} ns is negative; log times must be >= 0")]
    NegativeTime {
        /// The topic being written.
        topic: String,
        /// The offending time.
        time_ns: i64,
    },
    /// A time does not fit a Foxglove timestamp (u32 seconds).
    #[error("topic {topic}: time {time_ns} ns does not fit a foxglove timestamp (u32 seconds)")]
    TimeOutOfRange {
        /// The topic being written.
        topic: String,
        /// The offending time.
        time_ns: i64,
    },
    /// A topic was first registered with one schema and is now written with another.
    #[error("topic {topic} carries {registered}, cannot also write {attempted} on it")]
    TopicSchemaConflict {
        /// The topic.
        topic: String,
        /// The schema the topic was registered with.
        registered: String,
        /// The schema of the rejected message.
        attempted: String,
    },
    /// Serialising a message failed.
    #[error("topic {topic}: encoding {schema} failed: {reason}")]
    Encode {
        /// The topic.
        topic: String,
        /// The message schema.
        schema: String,
        /// The encoder's message.
        reason: String,
    },
    /// Input to a write call is inconsistent (lengths, non-finite values).
    #[error("topic {topic} at {time_ns} ns: {reason}")]
    InvalidInput {
        /// The topic.
        topic: String,
        /// The message time.
        time_ns: i64,
        /// What was wrong.
        reason: String,
    },
    /// The file does not start with the MCAP magic bytes.
    #[error("{} is not an MCAP file: {reason}", path.display())]
    NotMcap {
        /// The file.
        path: PathBuf,
        /// What was found instead.
        reason: String,
    },
    /// The file is an MCAP file but damaged: truncated, bad CRC, unreadable record.
    /// Reading stops at the damage; this is reported once.
    #[error("{} is corrupt or truncated ({where_}): {reason}", path.display())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// Where the damage was found ("summary", "after message 12 at 1.5e9 ns", ...).
        where_: String,
        /// The underlying reason.
        reason: String,
    },
    /// A topic carries a schema other than the one occ needs.
    #[error("{}: topic {topic} has schema {found:?} (encoding {encoding:?}), expected {expected} (protobuf)", path.display())]
    WrongSchema {
        /// The file.
        path: PathBuf,
        /// The topic.
        topic: String,
        /// The schema occ needs.
        expected: String,
        /// The schema the topic has.
        found: String,
        /// The schema encoding the topic has.
        encoding: String,
    },
    /// No point clouds on the points topic.
    #[error("log {} has no foxglove.PointCloud messages on {topic}; topics present: {}", path.display(), list_or_none(topics_present))]
    NoPointClouds {
        /// The file.
        path: PathBuf,
        /// The points topic.
        topic: String,
        /// Topics in the log, `name (schema, count)`.
        topics_present: Vec<String>,
    },
    /// No transform chain from the world frame to the sensor frame.
    #[error(
        "log {} has no pose: no foxglove.FrameTransform chain {world_frame} -> {sensor_frame} on {topic}; transforms present: {}",
        path.display(),
        list_or_none(edges_present)
    )]
    NoPoses {
        /// The file.
        path: PathBuf,
        /// The tf topic.
        topic: String,
        /// The world frame.
        world_frame: String,
        /// The sensor frame.
        sensor_frame: String,
        /// Edges seen, `parent -> child (n)`.
        edges_present: Vec<String>,
    },
    /// The log has clouds and poses, but no sweep is usable (all skipped).
    #[error("log {} has no usable sweep on {topic}: {reason}", path.display())]
    NoUsableSweeps {
        /// The file.
        path: PathBuf,
        /// The points topic.
        topic: String,
        /// A summary of why.
        reason: String,
    },
}

fn list_or_none(items: &[String]) -> String {
    if items.is_empty() {
        "none".to_string()
    } else {
        items.join(", ")
    }
}
