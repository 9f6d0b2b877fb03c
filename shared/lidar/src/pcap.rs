//! Classic pcap files (both byte orders, micro- and nanosecond timestamps) and the link,
//! network and transport headers inside them: Ethernet with VLAN tags, Linux cooked capture,
//! raw IP and BSD loopback; IPv4 (with fragment reassembly) and IPv6; UDP.

use std::collections::HashMap;
use std::io::{ErrorKind, Read};

use crate::error::PcapError;

/// One UDP datagram found in a capture.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UdpDatagram {
    /// The record's capture time, nanoseconds since the Unix epoch.
    pub timestamp_ns: u64,
    /// UDP source port.
    pub src_port: u16,
    /// UDP destination port.
    pub dst_port: u16,
    /// The UDP payload.
    pub payload: Vec<u8>,
}

/// What the reader skipped, by reason.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PcapStats {
    /// Records read.
    pub records: u64,
    /// UDP datagrams yielded.
    pub udp_datagrams: u64,
    /// Records that are not IPv4 or IPv6 (ARP, LLDP, ...).
    pub non_ip: u64,
    /// IP packets that are not UDP.
    pub non_udp: u64,
    /// Records whose headers are cut or inconsistent.
    pub malformed: u64,
    /// IPv4 fragments seen.
    pub fragments: u64,
    /// Datagrams rebuilt from fragments.
    pub reassembled: u64,
    /// Fragments dropped (incomplete datagrams evicted, overlapping pieces).
    pub fragments_dropped: u64,
}

/// The largest record this reader accepts (the largest snap length tools write).
const MAX_RECORD_BYTES: u32 = 262_144;
/// Incomplete fragmented datagrams kept at once; the oldest is dropped past this.
const MAX_PENDING_DATAGRAMS: usize = 64;

/// The largest IPv4 datagram payload.
const MAX_IP_DATAGRAM_BYTES: usize = 65_515;
/// Fragments kept per datagram (a 64 KiB datagram over a 1500-byte MTU has 45).
const MAX_FRAGMENTS: usize = 128;

/// Link types (LINKTYPE_* of the tcpdump registry).
const LINKTYPE_NULL: u32 = 0;
const LINKTYPE_ETHERNET: u32 = 1;
const LINKTYPE_RAW: u32 = 101;
const LINKTYPE_LINUX_SLL: u32 = 113;
const LINKTYPE_IPV4: u32 = 228;
const LINKTYPE_IPV6: u32 = 229;

/// Reads UDP datagrams from a classic pcap stream.
///
/// The iterator yields `Ok` for every UDP datagram, skips and counts everything else
/// ([`PcapReader::stats`]), and yields one `Err` and then `None` where the file is cut or
/// cannot be framed any further.
#[derive(Debug)]
pub struct PcapReader<R> {
    reader: R,
    big_endian: bool,
    nanos: bool,
    link_type: u32,
    offset: u64,
    done: bool,
    stats: PcapStats,
    fragments: Reassembler,
}

impl<R: Read> PcapReader<R> {
    /// Reads the global header.
    pub fn new(mut reader: R) -> Result<Self, PcapError> {
        let mut header = [0u8; 24];
        let got = read_full(&mut reader, &mut header)?;
        if got >= 4 {
            let magic = u32::from_le_bytes([header[0], header[1], header[2], header[3]]);
            if magic == 0x0a0d_0d0a {
                return Err(PcapError::Pcapng);
            }
        }
        if got < header.len() {
            return Err(PcapError::Truncated {
                offset: got as u64,
                what: "the global header",
            });
        }
        let magic = u32::from_le_bytes([header[0], header[1], header[2], header[3]]);
        let (big_endian, nanos) = match magic {
            0xa1b2_c3d4 => (false, false),
            0xd4c3_b2a1 => (true, false),
            0xa1b2_3c4d => (false, true),
            0x4d3c_b2a1 => (true, true),
            other => return Err(PcapError::NotPcap { magic: other }),
        };
        let raw_link = read_u32(&header[20..24], big_endian);
        // The upper bits may carry the FCS length (pcap spec, "LinkType and additional
        // information").
        let link_type = raw_link & 0x0fff_ffff;
        match link_type {
            LINKTYPE_NULL | LINKTYPE_ETHERNET | LINKTYPE_RAW | LINKTYPE_LINUX_SLL
            | LINKTYPE_IPV4 | LINKTYPE_IPV6 => {}
            other => return Err(PcapError::UnsupportedLinkType { link_type: other }),
        }
        Ok(Self {
            reader,
            big_endian,
            nanos,
            link_type,
            offset: 24,
            done: false,
            stats: PcapStats::default(),
            fragments: Reassembler::default(),
        })
    }

    /// The link type of every record.
    pub fn link_type(&self) -> u32 {
        self.link_type
    }

    /// Whether record timestamps have nanosecond (not microsecond) resolution.
    pub fn nanosecond_timestamps(&self) -> bool {
        self.nanos
    }

    /// What was read and skipped so far.
    pub fn stats(&self) -> &PcapStats {
        &self.stats
    }

    fn next_record(&mut self) -> Result<Option<(u64, Vec<u8>)>, PcapError> {
        let mut header = [0u8; 16];
        let got = read_full(&mut self.reader, &mut header)?;
        if got == 0 {
            return Ok(None);
        }
        if got < header.len() {
            return Err(PcapError::Truncated {
                offset: self.offset + got as u64,
                what: "a record header",
            });
        }
        let be = self.big_endian;
        let ts_sec = u64::from(read_u32(&header[0..4], be));
        let ts_frac = u64::from(read_u32(&header[4..8], be));
        let incl_len = read_u32(&header[8..12], be);
        if incl_len > MAX_RECORD_BYTES {
            return Err(PcapError::BadRecordLength {
                offset: self.offset,
                length: incl_len,
                limit: MAX_RECORD_BYTES,
            });
        }
        self.offset += 16;
        let mut data = vec![0u8; incl_len as usize];
        let got = read_full(&mut self.reader, &mut data)?;
        self.offset += got as u64;
        if got < data.len() {
            return Err(PcapError::Truncated {
                offset: self.offset,
                what: "a record's data",
            });
        }
        let frac_ns = if self.nanos {
            ts_frac
        } else {
            ts_frac.saturating_mul(1000)
        };
        let timestamp_ns = ts_sec.saturating_mul(1_000_000_000).saturating_add(frac_ns);
        Ok(Some((timestamp_ns, data)))
    }
}

impl<R: Read> Iterator for PcapReader<R> {
    type Item = Result<UdpDatagram, PcapError>;

    fn next(&mut self) -> Option<Self::Item> {
        while !self.done {
            let (timestamp_ns, data) = match self.next_record() {
                Ok(Some(record)) => record,
                Ok(None) => {
                    self.done = true;
                    return None;
                }
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            };
            self.stats.records += 1;
            let parsed = parse_link(self.link_type, self.big_endian, &data);
            let outcome = match parsed {
                Link::Ip(ip) => parse_ip(ip, &mut self.stats, &mut self.fragments),
                Link::NotIp => Outcome::NonIp,
                Link::Malformed => Outcome::Malformed,
            };
            match outcome {
                Outcome::Udp {
                    src_port,
                    dst_port,
                    payload,
                } => {
                    self.stats.udp_datagrams += 1;
                    return Some(Ok(UdpDatagram {
                        timestamp_ns,
                        src_port,
                        dst_port,
                        payload,
                    }));
                }
                Outcome::NonIp => self.stats.non_ip += 1,
                Outcome::NonUdp => self.stats.non_udp += 1,
                Outcome::Malformed => self.stats.malformed += 1,
                Outcome::Pending => {}
            }
        }
        None
    }
}

/// Reads until `buf` is full or the stream ends; returns the bytes read.
fn read_full<R: Read>(reader: &mut R, buf: &mut [u8]) -> Result<usize, PcapError> {
    let mut filled = 0;
    while filled < buf.len() {
        let Some(rest) = buf.get_mut(filled..) else {
            break;
        };
        match reader.read(rest) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => return Err(PcapError::Io(e)),
        }
    }
    Ok(filled)
}

fn read_u32(b: &[u8], big_endian: bool) -> u32 {
    let mut a = [0u8; 4];
    for (dst, src) in a.iter_mut().zip(b) {
        *dst = *src;
    }
    if big_endian {
        u32::from_be_bytes(a)
    } else {
        u32::from_le_bytes(a)
    }
}

fn be_u16(b: &[u8], at: usize) -> Option<u16> {
    let s = b.get(at..at + 2)?;
    Some(u16::from_be_bytes([*s.first()?, *s.get(1)?]))
}

enum Link<'a> {
    Ip(&'a [u8]),
    NotIp,
    Malformed,
}

const ETHERTYPE_IPV4: u16 = 0x0800;
const ETHERTYPE_IPV6: u16 = 0x86dd;

fn by_ethertype(ethertype: u16, rest: &[u8]) -> Link<'_> {
    match ethertype {
        ETHERTYPE_IPV4 | ETHERTYPE_IPV6 => Link::Ip(rest),
        _ => Link::NotIp,
    }
}

fn parse_link(link_type: u32, big_endian: bool, frame: &[u8]) -> Link<'_> {
    match link_type {
        LINKTYPE_ETHERNET => {
            let Some(mut ethertype) = be_u16(frame, 12) else {
                return Link::Malformed;
            };
            let mut at = 14;
            // 802.1Q, 802.1ad and the old QinQ tag: up to two tags are read.
            for _ in 0..2 {
                if !matches!(ethertype, 0x8100 | 0x88a8 | 0x9100) {
                    break;
                }
                let Some(inner) = be_u16(frame, at + 2) else {
                    return Link::Malformed;
                };
                ethertype = inner;
                at += 4;
            }
            match frame.get(at..) {
                Some(rest) => by_ethertype(ethertype, rest),
                None => Link::Malformed,
            }
        }
        LINKTYPE_LINUX_SLL => match (be_u16(frame, 14), frame.get(16..)) {
            (Some(protocol), Some(rest)) => by_ethertype(protocol, rest),
            _ => Link::Malformed,
        },
        LINKTYPE_NULL => {
            // The address family, in the byte order of the capturing host.
            let Some(family) = frame.get(0..4).map(|b| read_u32(b, big_endian)) else {
                return Link::Malformed;
            };
            match (family, frame.get(4..)) {
                (2, Some(rest)) => Link::Ip(rest),
                (24 | 28 | 30, Some(rest)) => Link::Ip(rest),
                (_, Some(_)) => Link::NotIp,
                (_, None) => Link::Malformed,
            }
        }
        _ => Link::Ip(frame),
    }
}

enum Outcome {
    Udp {
        src_port: u16,
        dst_port: u16,
        payload: Vec<u8>,
    },
    NonIp,
    NonUdp,
    Malformed,
    /// A fragment was stored; its datagram is not complete yet.
    Pending,
}

const IPPROTO_UDP: u8 = 17;

fn parse_ip(ip: &[u8], stats: &mut PcapStats, fragments: &mut Reassembler) -> Outcome {
    match ip.first().map(|b| b >> 4) {
        Some(4) => parse_ipv4(ip, stats, fragments),
        Some(6) => parse_ipv6(ip),
        Some(_) => Outcome::NonIp,
        None => Outcome::Malformed,
    }
}

fn parse_ipv4(ip: &[u8], stats: &mut PcapStats, fragments: &mut Reassembler) -> Outcome {
    let Some(&version_ihl) = ip.first() else {
        return Outcome::Malformed;
    };
    let header_len = usize::from(version_ihl & 0x0f) * 4;
    let (Some(total_len), Some(id), Some(flags_offset), Some(&protocol)) =
        (be_u16(ip, 2), be_u16(ip, 4), be_u16(ip, 6), ip.get(9))
    else {
        return Outcome::Malformed;
    };
    let total_len = usize::from(total_len);
    if header_len < 20 || total_len < header_len {
        return Outcome::Malformed;
    }
    // A frame may carry padding past the IP packet, but never less than the IP packet.
    let Some(body) = ip.get(header_len..total_len) else {
        return Outcome::Malformed;
    };
    if protocol != IPPROTO_UDP {
        return Outcome::NonUdp;
    }
    let more_fragments = flags_offset & 0x2000 != 0;
    let fragment_offset = usize::from(flags_offset & 0x1fff) * 8;
    if !more_fragments && fragment_offset == 0 {
        return parse_udp(body);
    }
    stats.fragments += 1;
    let key = FragmentKey {
        src: ip.get(12..16).and_then(|s| <[u8; 4]>::try_from(s).ok()),
        dst: ip.get(16..20).and_then(|s| <[u8; 4]>::try_from(s).ok()),
        id,
    };
    match fragments.add(key, fragment_offset, more_fragments, body, stats) {
        Some(datagram) => {
            stats.reassembled += 1;
            parse_udp(&datagram)
        }
        None => Outcome::Pending,
    }
}

fn parse_ipv6(ip: &[u8]) -> Outcome {
    let (Some(payload_len), Some(&next_header)) = (be_u16(ip, 4), ip.get(6)) else {
        return Outcome::Malformed;
    };
    let Some(body) = ip.get(40..40 + usize::from(payload_len)) else {
        return Outcome::Malformed;
    };
    // Extension headers are not followed: a datagram behind them counts as not UDP.
    if next_header != IPPROTO_UDP {
        return Outcome::NonUdp;
    }
    parse_udp(body)
}

fn parse_udp(segment: &[u8]) -> Outcome {
    let (Some(src_port), Some(dst_port), Some(len)) =
        (be_u16(segment, 0), be_u16(segment, 2), be_u16(segment, 4))
    else {
        return Outcome::Malformed;
    };
    let len = usize::from(len);
    if len < 8 {
        return Outcome::Malformed;
    }
    match segment.get(8..len) {
        Some(payload) => Outcome::Udp {
            src_port,
            dst_port,
            payload: payload.to_vec(),
        },
        None => Outcome::Malformed,
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct FragmentKey {
    src: Option<[u8; 4]>,
    dst: Option<[u8; 4]>,
    id: u16,
}

#[derive(Debug, Default)]
struct Pending {
    /// (offset, bytes) of each piece, in arrival order.
    pieces: Vec<(usize, Vec<u8>)>,
    /// The datagram's length, once its last fragment arrived.
    total: Option<usize>,
    /// Arrival order, for eviction.
    seq: u64,
}

/// IPv4 fragment reassembly, bounded in the number of datagrams it waits for.
#[derive(Debug, Default)]
struct Reassembler {
    pending: HashMap<FragmentKey, Pending>,
    seq: u64,
}

impl Reassembler {
    fn add(
        &mut self,
        key: FragmentKey,
        offset: usize,
        more: bool,
        bytes: &[u8],
        stats: &mut PcapStats,
    ) -> Option<Vec<u8>> {
        if !self.pending.contains_key(&key) && self.pending.len() >= MAX_PENDING_DATAGRAMS {
            let oldest = self
                .pending
                .iter()
                .min_by_key(|(_, p)| p.seq)
                .map(|(k, _)| *k);
            if let Some(oldest) = oldest
                && let Some(p) = self.pending.remove(&oldest)
            {
                stats.fragments_dropped += p.pieces.len() as u64;
            }
        }
        self.seq += 1;
        let seq = self.seq;
        let entry = self.pending.entry(key).or_insert_with(|| Pending {
            seq,
            ..Pending::default()
        });
        let end = offset + bytes.len();
        if end > MAX_IP_DATAGRAM_BYTES || entry.pieces.len() >= MAX_FRAGMENTS {
            // Past what IPv4 can carry, or a flood of pieces: give the datagram up.
            let dropped = entry.pieces.len() as u64 + 1;
            self.pending.remove(&key);
            stats.fragments_dropped += dropped;
            return None;
        }
        if !more {
            entry.total = Some(end);
        }
        entry.pieces.push((offset, bytes.to_vec()));
        let total = entry.total?;
        // Complete when the pieces, sorted, cover 0..total without holes.
        let mut pieces: Vec<&(usize, Vec<u8>)> = entry.pieces.iter().collect();
        pieces.sort_by_key(|(o, _)| *o);
        let mut covered = 0;
        for (o, b) in &pieces {
            if *o > covered {
                return None;
            }
            covered = covered.max(o + b.len());
        }
        if covered < total {
            return None;
        }
        let mut datagram = vec![0u8; total];
        for (o, b) in pieces {
            if *o >= total {
                continue;
            }
            let stop = (o + b.len()).min(total);
            if let (Some(dst), Some(src)) = (datagram.get_mut(*o..stop), b.get(..stop - o)) {
                dst.copy_from_slice(src);
            }
        }
        self.pending.remove(&key);
        Some(datagram)
    }
}
