//! Shared by the integration tests: the vendor captures, and a small pcap writer to build bad
//! captures from them.
#![allow(dead_code)]
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use std::path::PathBuf;

use occ_lidar::{PcapReader, SensorMetadata};

/// The three-rotation low-bandwidth capture (RNG15_RFL8_NIR8, OS-1-128).
pub const LB: &str = "OS-1-128_v2.3.0_1024x10_lb_n3";
/// Its metadata.
pub const LB_META: &str = "OS-1-128_v2.3.0_1024x10";
/// The one-rotation single-return capture (RNG19_RFL8_SIG16_NIR16, OS-2-128).
pub const SINGLE: &str = "OS-2-128-U1_v2.3.0_1024x10";

pub fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

pub fn metadata(name: &str) -> SensorMetadata {
    let text = std::fs::read_to_string(data(&format!("{name}.json"))).expect("metadata file");
    SensorMetadata::from_json(&text).expect("metadata parses")
}

pub fn capture_bytes(name: &str) -> Vec<u8> {
    std::fs::read(data(&format!("{name}.pcap"))).expect("capture file")
}

/// (timestamp_ns, dst_port, payload) of every UDP datagram of a capture.
pub fn datagrams(name: &str) -> Vec<(u64, u16, Vec<u8>)> {
    PcapReader::new(capture_bytes(name).as_slice())
        .expect("pcap header")
        .map(|d| d.expect("record"))
        .map(|d| (d.timestamp_ns, d.dst_port, d.payload))
        .collect()
}

/// The lidar datagrams (port 7502) of a capture, with their times.
pub fn lidar_packets(name: &str) -> Vec<(u64, Vec<u8>)> {
    datagrams(name)
        .into_iter()
        .filter(|(_, port, _)| *port == 7502)
        .map(|(t, _, p)| (t, p))
        .collect()
}

/// Byte order and time resolution of a written capture.
#[derive(Clone, Copy, Debug)]
pub struct Format {
    pub big_endian: bool,
    pub nanos: bool,
}

pub const LE_MICROS: Format = Format {
    big_endian: false,
    nanos: false,
};

/// A classic pcap with Ethernet link type and the given frames.
pub fn write_pcap(format: Format, frames: &[(u64, Vec<u8>)]) -> Vec<u8> {
    let u32b = |v: u32| {
        if format.big_endian {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    let u16b = |v: u16| {
        if format.big_endian {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    let mut out = Vec::new();
    out.extend(u32b(if format.nanos {
        0xa1b2_3c4d
    } else {
        0xa1b2_c3d4
    }));
    out.extend(u16b(2));
    out.extend(u16b(4));
    out.extend(u32b(0));
    out.extend(u32b(0));
    out.extend(u32b(262_144));
    out.extend(u32b(1));
    for (t_ns, frame) in frames {
        let sec = u32::try_from(t_ns / 1_000_000_000).unwrap();
        let frac = if format.nanos {
            t_ns % 1_000_000_000
        } else {
            (t_ns % 1_000_000_000) / 1000
        };
        out.extend(u32b(sec));
        out.extend(u32b(u32::try_from(frac).unwrap()));
        out.extend(u32b(u32::try_from(frame.len()).unwrap()));
        out.extend(u32b(u32::try_from(frame.len()).unwrap()));
        out.extend(frame);
    }
    out
}

/// An IPv4 header (checksum left 0: the reader does not check it).
pub fn ipv4(protocol: u8, id: u16, flags_offset: u16, body: &[u8]) -> Vec<u8> {
    let total = u16::try_from(20 + body.len()).unwrap();
    let mut ip = vec![0x45, 0];
    ip.extend(total.to_be_bytes());
    ip.extend(id.to_be_bytes());
    ip.extend(flags_offset.to_be_bytes());
    ip.extend([64, protocol, 0, 0]);
    ip.extend([192, 168, 1, 100]);
    ip.extend([192, 168, 1, 1]);
    ip.extend(body);
    ip
}

/// A UDP segment (checksum 0 = none).
pub fn udp(dst_port: u16, payload: &[u8]) -> Vec<u8> {
    let mut u = Vec::new();
    u.extend(7502u16.to_be_bytes());
    u.extend(dst_port.to_be_bytes());
    u.extend(u16::try_from(8 + payload.len()).unwrap().to_be_bytes());
    u.extend([0, 0]);
    u.extend(payload);
    u
}

/// An Ethernet frame of `ethertype` around `body`, with optional 802.1Q tags.
pub fn ethernet(ethertype: u16, vlans: &[u16], body: &[u8]) -> Vec<u8> {
    let mut f = vec![0xff; 6];
    f.extend([0x00, 0x11, 0x22, 0x33, 0x44, 0x55]);
    for vlan in vlans {
        f.extend(0x8100u16.to_be_bytes());
        f.extend(vlan.to_be_bytes());
    }
    f.extend(ethertype.to_be_bytes());
    f.extend(body);
    f
}

/// Ethernet / IPv4 / UDP around a payload.
pub fn udp_frame(dst_port: u16, payload: &[u8]) -> Vec<u8> {
    ethernet(0x0800, &[], &ipv4(17, 1, 0, &udp(dst_port, payload)))
}
