//! The crate's errors. Bad packets are never errors: they are counted and skipped
//! ([`crate::Counters`], [`crate::PcapStats`]).

/// The metadata JSON cannot describe a packet layout this crate decodes.
#[derive(Debug, thiserror::Error, Clone, PartialEq, Eq)]
pub enum MetadataError {
    /// Not JSON, or not an object.
    #[error("metadata is not valid JSON: {message}")]
    Json {
        /// The parser's message.
        message: String,
    },
    /// A field the decoder needs is absent.
    #[error("metadata has no `{field}`")]
    Missing {
        /// The field's name.
        field: &'static str,
    },
    /// A field has a value the decoder cannot use.
    #[error("metadata field `{field}` is invalid: {reason}")]
    Invalid {
        /// The field's name.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// The packet profile is not one this crate decodes.
    #[error("udp_profile_lidar {profile} is not supported")]
    UnsupportedProfile {
        /// The profile as the metadata names it.
        profile: String,
    },
}

/// A capture file that cannot be read (further).
#[derive(Debug, thiserror::Error)]
pub enum PcapError {
    /// Reading the underlying file failed.
    #[error("reading the capture failed: {0}")]
    Io(#[from] std::io::Error),
    /// The first four bytes are not a classic pcap magic number.
    #[error("not a classic pcap file (magic {magic:#010x})")]
    NotPcap {
        /// The first four bytes, little-endian.
        magic: u32,
    },
    /// A pcapng file: this reader reads classic pcap only.
    #[error("pcapng is not supported, only classic pcap")]
    Pcapng,
    /// The link layer is not one whose frames this reader parses.
    #[error("pcap link type {link_type} is not supported")]
    UnsupportedLinkType {
        /// The header's link type.
        link_type: u32,
    },
    /// The file ends inside the global header or a record.
    #[error("the capture is truncated at byte {offset} (inside {what})")]
    Truncated {
        /// Bytes read before the end.
        offset: u64,
        /// Which part was cut.
        what: &'static str,
    },
    /// A record header whose length cannot be right; the rest of the file cannot be framed.
    #[error("record at byte {offset} claims {length} bytes (limit {limit})")]
    BadRecordLength {
        /// Offset of the record header.
        offset: u64,
        /// The claimed captured length.
        length: u32,
        /// The largest length accepted.
        limit: u32,
    },
}
