//! Every kind of bad input is counted and skipped, never a panic.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

mod common;

use common::{
    Format, LB, LB_META, LE_MICROS, capture_bytes, ethernet, ipv4, lidar_packets, metadata, udp,
    udp_frame, write_pcap,
};
use occ_lidar::{Counters, PcapError, PcapReader, Sweep, SweepAssembler, decode_capture};
use proptest::prelude::*;

/// Pushes every packet, flushes, and returns the sweeps and counters.
fn assemble(packets: &[(u64, Vec<u8>)]) -> (Vec<Sweep>, Counters) {
    let mut a = SweepAssembler::new(metadata(LB_META)).unwrap();
    let mut sweeps: Vec<Sweep> = packets.iter().filter_map(|(t, p)| a.push(p, *t)).collect();
    sweeps.extend(a.flush());
    (sweeps, *a.counters())
}

/// Each datagram pushed is counted exactly once.
fn assert_accounted(c: &Counters, pushed: usize) {
    assert_eq!(
        c.packets + c.foreign + c.malformed + c.duplicated + c.late,
        pushed as u64,
        "{c:?}"
    );
}

#[test]
fn clean_capture_has_three_complete_sweeps() {
    let packets = lidar_packets(LB);
    assert_eq!(packets.len(), 192);
    let (sweeps, c) = assemble(&packets);
    assert_eq!(sweeps.len(), 3);
    assert!(sweeps.iter().all(Sweep::is_complete));
    assert_eq!(
        c,
        Counters {
            packets: 192,
            sweeps: 3,
            ..Counters::default()
        }
    );
}

#[test]
fn truncated_packet_is_malformed_and_its_sweep_partial() {
    let clean = assemble(&lidar_packets(LB)).0;
    let mut packets = lidar_packets(LB);
    let cut = packets[64 + 10].1.len() - 100;
    packets[64 + 10].1.truncate(cut);
    let (sweeps, c) = assemble(&packets);
    assert_eq!(c.malformed, 1);
    assert_eq!(c.lost, 1);
    assert_eq!(c.partial_sweeps, 1);
    assert_eq!(sweeps.len(), 3);
    assert!(!sweeps[1].is_complete());
    assert_eq!(sweeps[1].packets_received, 63);
    assert!(sweeps[1].points.len() < clean[1].points.len());
    assert_eq!(sweeps[0], clean[0]);
    assert_eq!(sweeps[2], clean[2]);
    assert_accounted(&c, packets.len());
    // An empty and a one-byte datagram, and one a byte too long.
    let mut a = SweepAssembler::new(metadata(LB_META)).unwrap();
    let mut long = packets[0].1.clone();
    long.push(0);
    for d in [&[][..], &[1u8][..], &long] {
        assert!(a.push(d, 0).is_none());
    }
    assert_eq!(a.counters().malformed, 3);
}

#[test]
fn reordered_packets_are_counted_and_kept() {
    let clean = assemble(&lidar_packets(LB)).0;
    let mut packets = lidar_packets(LB);
    packets.swap(64 + 5, 64 + 9);
    let (sweeps, c) = assemble(&packets);
    assert_eq!(
        c.reordered, 4,
        "packets 6..=9 of the rotation arrive after the tenth"
    );
    assert_eq!((c.lost, c.partial_sweeps, c.late), (0, 0, 0));
    assert_eq!(
        sweeps, clean,
        "the sweeps do not depend on the order within a rotation"
    );
    assert_accounted(&c, packets.len());
}

#[test]
fn packet_reordered_past_its_sweep_is_late() {
    let mut packets = lidar_packets(LB);
    // The last packet of rotation 1796 arrives after the first of 1797.
    packets.swap(127, 128);
    let (sweeps, c) = assemble(&packets);
    assert_eq!(
        (c.reordered, c.late, c.lost, c.partial_sweeps),
        (1, 1, 1, 1)
    );
    assert_eq!(sweeps.len(), 3);
    assert!(!sweeps[1].is_complete());
    assert!(sweeps[2].is_complete());
    assert_accounted(&c, packets.len());
}

#[test]
fn duplicated_packet_is_counted_and_skipped() {
    let clean = assemble(&lidar_packets(LB)).0;
    let mut packets = lidar_packets(LB);
    let again = packets[70].clone();
    packets.insert(80, again);
    // And one that comes again after its rotation was emitted.
    let late_again = packets[100].clone();
    packets.insert(140, late_again);
    let (sweeps, c) = assemble(&packets);
    assert_eq!(c.duplicated, 2);
    assert_eq!(
        (c.lost, c.reordered, c.late, c.partial_sweeps),
        (0, 0, 0, 0)
    );
    assert_eq!(sweeps, clean);
    assert_accounted(&c, packets.len());
}

#[test]
fn lost_packets_and_rotations_are_counted() {
    let packets = lidar_packets(LB);
    // Three packets out of the middle rotation.
    let some_lost: Vec<_> = packets
        .iter()
        .enumerate()
        .filter(|(i, _)| ![70, 71, 100].contains(i))
        .map(|(_, p)| p.clone())
        .collect();
    let (sweeps, c) = assemble(&some_lost);
    assert_eq!((c.lost, c.partial_sweeps, c.sweeps), (3, 1, 3));
    assert_eq!(sweeps[1].packets_received, 61);
    // The whole middle rotation.
    let rotation_lost: Vec<_> = packets[..64]
        .iter()
        .chain(&packets[128..])
        .cloned()
        .collect();
    let (sweeps, c) = assemble(&rotation_lost);
    assert_eq!((c.lost, c.partial_sweeps), (64, 0));
    assert_eq!(
        sweeps.iter().map(|s| s.frame_id).collect::<Vec<_>>(),
        [1795, 1797]
    );
}

#[test]
fn a_stream_that_starts_or_ends_mid_rotation_gives_partial_sweeps_without_loss() {
    let packets = lidar_packets(LB);
    let (sweeps, c) = assemble(&packets[20..150]);
    assert_eq!(sweeps.len(), 3);
    assert_eq!((c.lost, c.partial_sweeps), (0, 2));
    assert_eq!(sweeps[0].packets_received, 44);
    assert!(sweeps[1].is_complete());
    assert_eq!(sweeps[2].packets_received, 22);
}

#[test]
fn foreign_packets_are_counted_and_skipped() {
    let packets = lidar_packets(LB);
    let mut a = SweepAssembler::new(metadata(LB_META)).unwrap();
    // Another port.
    assert!(a.push_udp(7503, &packets[0].1, 0).is_none());
    assert_eq!(a.counters().foreign, 1);
    // Another sensor (serial number) and another session (initialization id).
    let mut other_sn = packets[0].1.clone();
    other_sn[8] ^= 0x01;
    let mut other_init = packets[0].1.clone();
    other_init[4] ^= 0x01;
    a.push(&other_sn, 0);
    a.push(&other_init, 0);
    assert_eq!(a.counters().foreign, 3);
    assert_eq!(a.counters().packets, 0);

    // In a capture: an ARP frame (not IP), a TCP and an ICMP packet (not UDP), a UDP datagram
    // for another port, then the capture's lidar packets.
    let mut frames = vec![
        (1, ethernet(0x0806, &[], &[0u8; 28])),
        (2, ethernet(0x0800, &[], &ipv4(6, 7, 0, &[0u8; 20]))),
        (3, ethernet(0x0800, &[], &ipv4(1, 8, 0, &[8, 0, 0, 0]))),
        (4, udp_frame(9999, b"hello")),
    ];
    frames.extend(packets.iter().map(|(t, p)| (*t, udp_frame(7502, p))));
    let capture =
        decode_capture(write_pcap(LE_MICROS, &frames).as_slice(), metadata(LB_META)).unwrap();
    assert_eq!(capture.pcap.non_ip, 1);
    assert_eq!(capture.pcap.non_udp, 2);
    assert_eq!(capture.counters.foreign, 4);
    assert_eq!(capture.sweeps.len(), 3);
    assert!(capture.sweeps.iter().all(Sweep::is_complete));
}

#[test]
fn truncated_pcap_keeps_what_came_before() {
    let bytes = capture_bytes(LB);
    let clean = decode_capture(bytes.as_slice(), metadata(LB_META)).unwrap();
    // Cut in the middle of the file: inside some record of the second rotation.
    let cut = &bytes[..bytes.len() / 2];
    let capture = decode_capture(cut, metadata(LB_META)).unwrap();
    assert!(
        matches!(capture.error, Some(PcapError::Truncated { .. })),
        "{:?}",
        capture.error
    );
    assert_eq!(capture.sweeps.len(), 2);
    assert_eq!(capture.sweeps[0], clean.sweeps[0]);
    assert!(!capture.sweeps[1].is_complete());
    assert_eq!(capture.counters.partial_sweeps, 1);
    assert_eq!(
        capture.counters.lost, 0,
        "the stream ended; nothing was lost"
    );
    // Cut inside a record header and inside the global header.
    let mut reader = PcapReader::new(&bytes[..24 + 16 + 8490 + 7]).unwrap();
    assert!(reader.next().unwrap().is_ok());
    assert!(matches!(
        reader.next(),
        Some(Err(PcapError::Truncated { .. }))
    ));
    assert!(reader.next().is_none());
    assert!(matches!(
        PcapReader::new(&bytes[..10]),
        Err(PcapError::Truncated { .. })
    ));
    assert!(matches!(
        PcapReader::new(&[][..]),
        Err(PcapError::Truncated { .. })
    ));
}

#[test]
fn garbage_is_not_a_pcap_and_not_a_packet() {
    let garbage: Vec<u8> = (0..20_000u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    assert!(matches!(
        PcapReader::new(garbage.as_slice()),
        Err(PcapError::NotPcap { .. })
    ));
    let pcapng = [0x0a, 0x0d, 0x0d, 0x0a, 0, 0, 0, 0];
    assert!(matches!(
        PcapReader::new(&pcapng[..]),
        Err(PcapError::Pcapng)
    ));
    // A valid header followed by garbage: framed records of garbage, or a bad length.
    let mut file = write_pcap(LE_MICROS, &[]);
    file.extend(&garbage);
    let mut reader = PcapReader::new(file.as_slice()).unwrap();
    let items: Vec<_> = reader.by_ref().collect();
    assert!(items.len() <= 2);
    assert!(items.last().is_some_and(Result::is_err));
    // Garbage of exactly a packet's size.
    let meta = metadata(LB_META);
    let size = meta.lidar_packet_bytes();
    let mut a = SweepAssembler::new(meta).unwrap();
    assert!(a.push(&garbage[..size], 0).is_none());
    assert!(a.flush().is_none());
    assert_eq!(a.counters().malformed, 1);
    // Garbage records in a capture.
    let frames: Vec<_> = garbage
        .chunks(700)
        .enumerate()
        .map(|(i, c)| (i as u64, c.to_vec()))
        .collect();
    let capture =
        decode_capture(write_pcap(LE_MICROS, &frames).as_slice(), metadata(LB_META)).unwrap();
    assert!(capture.sweeps.is_empty());
    assert_eq!(capture.pcap.records, frames.len() as u64);
}

#[test]
fn both_byte_orders_and_nanosecond_timestamps_read_alike() {
    let packets = lidar_packets(LB);
    let frames: Vec<_> = packets
        .iter()
        .map(|(t, p)| (*t, udp_frame(7502, p)))
        .collect();
    let reference = decode_capture(capture_bytes(LB).as_slice(), metadata(LB_META)).unwrap();
    for (big_endian, nanos) in [(false, false), (true, false), (false, true), (true, true)] {
        let file = write_pcap(Format { big_endian, nanos }, &frames);
        let reader = PcapReader::new(file.as_slice()).unwrap();
        assert_eq!(reader.nanosecond_timestamps(), nanos);
        let times: Vec<u64> = reader.map(|d| d.unwrap().timestamp_ns).collect();
        assert_eq!(times, packets.iter().map(|(t, _)| *t).collect::<Vec<_>>());
        let capture = decode_capture(file.as_slice(), metadata(LB_META)).unwrap();
        assert_eq!(capture.sweeps, reference.sweeps);
    }
}

#[test]
fn vlan_tags_and_ip_fragments_are_read_through() {
    let packets = lidar_packets(LB);
    let mut frames = Vec::new();
    for (i, (t, p)) in packets.iter().enumerate() {
        let id = u16::try_from(i).unwrap();
        let segment = udp(7502, p);
        // Fragments of 1480 bytes, the last one first.
        let pieces: Vec<_> = segment.chunks(1480).enumerate().collect();
        for (k, piece) in pieces.iter().rev() {
            let more = if *k + 1 < pieces.len() { 0x2000 } else { 0 };
            let offset = u16::try_from(k * 1480 / 8).unwrap();
            let ip = ipv4(17, id, more | offset, piece);
            frames.push((*t, ethernet(0x0800, &[5, 6], &ip)));
        }
    }
    let capture =
        decode_capture(write_pcap(LE_MICROS, &frames).as_slice(), metadata(LB_META)).unwrap();
    assert_eq!(capture.pcap.reassembled, 192);
    assert_eq!(capture.sweeps.len(), 3);
    assert!(capture.sweeps.iter().all(Sweep::is_complete));
}

#[test]
fn frame_id_wraps_and_restarts() {
    let packets = lidar_packets(LB);
    let set_frame = |p: &[u8], id: u16| {
        let mut p = p.to_vec();
        p[2..4].copy_from_slice(&id.to_le_bytes());
        p
    };
    // Rotations 65535, 0: the wrap is one rotation on, nothing lost.
    let wrapped: Vec<_> = packets[..128]
        .iter()
        .enumerate()
        .map(|(i, (t, p))| (*t, set_frame(p, if i < 64 { u16::MAX } else { 0 })))
        .collect();
    let (sweeps, c) = assemble(&wrapped);
    assert_eq!(
        sweeps.iter().map(|s| s.frame_id).collect::<Vec<_>>(),
        [u16::MAX, 0]
    );
    assert_eq!((c.lost, c.late), (0, 0));
    // The sensor counts from 5 again after 1797: many old frame ids in a row are followed.
    let mut restarted = packets.clone();
    restarted.extend(packets[..64].iter().map(|(t, p)| (*t, set_frame(p, 5))));
    restarted.extend(packets[..64].iter().map(|(t, p)| (*t, set_frame(p, 6))));
    let (sweeps, _) = assemble(&restarted);
    let ids: Vec<u16> = sweeps.iter().map(|s| s.frame_id).collect();
    assert_eq!(ids.first(), Some(&1795));
    assert_eq!(ids.last(), Some(&6));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn random_datagrams_never_panic(datagrams in proptest::collection::vec(
        proptest::collection::vec(any::<u8>(), 0..9000), 0..8))
    {
        let mut a = SweepAssembler::new(metadata(LB_META)).unwrap();
        for d in &datagrams {
            let _ = a.push(d, 0);
            let _ = a.push_udp(7502, d, 0);
        }
        let _ = a.flush();
        assert_accounted(a.counters(), 2 * datagrams.len());
    }

    #[test]
    fn random_capture_bytes_never_panic(body in proptest::collection::vec(any::<u8>(), 0..4000),
                                        big_endian in any::<bool>(), nanos in any::<bool>()) {
        let mut file = write_pcap(Format { big_endian, nanos }, &[]);
        file.extend(&body);
        if let Ok(capture) = decode_capture(file.as_slice(), metadata(LB_META)) {
            prop_assert!(capture.sweeps.is_empty());
        }
        let _ = PcapReader::new(body.as_slice()).map(|r| r.count());
    }

    #[test]
    fn mutated_real_packets_never_panic(flips in proptest::collection::vec((0usize..8490, any::<u8>()), 1..16),
                                        which in 0usize..192) {
        let packets = lidar_packets(LB);
        let mut p = packets[which].1.clone();
        for (at, x) in flips {
            if let Some(b) = p.get_mut(at) {
                *b ^= x;
            }
        }
        let mut a = SweepAssembler::new(metadata(LB_META)).unwrap();
        let _ = a.push(&p, 0);
        for (t, q) in &packets[..64] {
            let _ = a.push(q, *t);
        }
        let _ = a.flush();
        assert_accounted(a.counters(), 65);
    }

    #[test]
    fn random_frames_in_a_capture_never_panic(frames in proptest::collection::vec(
        proptest::collection::vec(any::<u8>(), 0..200), 0..20))
    {
        // Random link-layer frames, some with an IPv4/UDP look.
        let frames: Vec<(u64, Vec<u8>)> = frames
            .into_iter()
            .enumerate()
            .map(|(i, f)| {
                let f = if i % 2 == 0 { ethernet(0x0800, &[], &f) } else { f };
                (i as u64, f)
            })
            .collect();
        let capture = decode_capture(write_pcap(LE_MICROS, &frames).as_slice(), metadata(LB_META)).unwrap();
        prop_assert!(capture.error.is_none());
        prop_assert_eq!(capture.pcap.records, frames.len() as u64);
    }
}
