//! `occ-ingest --source udp` as a process: a real Ouster capture (occ-lidar's test data, from
//! the vendor's SDK tests) sent over loopback UDP at the capture's own timing, read back
//! through the transport and compared with the vendor's own decoding of the same rotation.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::net::UdpSocket;
use std::path::PathBuf;
use std::process::{Child, Command};
use std::time::Duration;

use occ_ingest::{DEFAULT_EDGE_SUBSCRIBERS, sweep_spec};
use occ_lidar::PcapReader;
use occ_msg::SweepHeader;
use occ_transport::{Subscriber, Transport, TransportConfig};

const INGEST: &str = env!("CARGO_BIN_EXE_occ-ingest");
/// The OS-1-128's 128 x 1024 pixels: every return fits.
const MAX_POINTS: usize = 131_072;
/// The three-rotation capture (frames 1795-1797) and the vendor's decoding of frame 1796.
const CAPTURE: &str = "OS-1-128_v2.3.0_1024x10_lb_n3.pcap";
const METADATA: &str = "OS-1-128_v2.3.0_1024x10.json";
const REFERENCE: &str = "OS-1-128_v2.3.0_1024x10_lb_n3.frame1796.xyz.f32";

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/lidar/tests/data")
        .join(name)
}

/// A free loopback UDP port (bound and released; the ingest binds it next).
fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn spawn_udp(
    prefix: &str,
    port: u16,
    extra: &[&str],
) -> (Transport, Subscriber<SweepHeader>, Child) {
    let transport = Transport::new(&TransportConfig::new(prefix), "test").expect("node");
    let spec = sweep_spec("sweep", MAX_POINTS, "h1", DEFAULT_EDGE_SUBSCRIBERS);
    let sub = transport
        .subscriber::<SweepHeader>(&spec)
        .expect("subscriber");
    let child = Command::new(INGEST)
        .args(["--prefix", prefix, "--node", "ingest", "--graph-hash", "h1"])
        .args([
            "--source",
            "udp",
            "--udp-bind",
            &format!("127.0.0.1:{port}"),
        ])
        .arg("--sensor-metadata")
        .arg(data(METADATA))
        .args(["--max-points", &MAX_POINTS.to_string()])
        .args(extra)
        .spawn()
        .expect("spawn occ-ingest");
    (transport, sub, child)
}

/// The capture's lidar datagrams (port 7502) with their capture times.
fn lidar_datagrams() -> Vec<(u64, Vec<u8>)> {
    let bytes = std::fs::read(data(CAPTURE)).unwrap();
    PcapReader::new(bytes.as_slice())
        .unwrap()
        .map(|d| d.unwrap())
        .filter(|d| d.dst_port == 7502)
        .map(|d| (d.timestamp_ns, d.payload))
        .collect()
}

/// Sends `datagrams` to `port` at their capture timing.
fn send_at_capture_timing(port: u16, datagrams: &[(u64, Vec<u8>)]) {
    let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut previous = None;
    for (t, payload) in datagrams {
        if let Some(p) = previous {
            std::thread::sleep(Duration::from_nanos(t.saturating_sub(p)));
        }
        previous = Some(*t);
        socket.send_to(payload, ("127.0.0.1", port)).unwrap();
    }
}

/// Waits until the ingest's socket takes datagrams: an ICMP port unreachable makes a
/// connected socket's next send fail while nothing is bound.
fn wait_until_bound(port: u16, child: &mut Child) {
    let probe = UdpSocket::bind("127.0.0.1:0").unwrap();
    probe.connect(("127.0.0.1", port)).unwrap();
    for _ in 0..200 {
        assert!(child.try_wait().unwrap().is_none(), "occ-ingest exited");
        // a one-byte datagram is malformed for the sensor, counted and skipped
        let first = probe.send(&[0]);
        std::thread::sleep(Duration::from_millis(25));
        if first.is_ok() && probe.send(&[0]).is_ok() {
            return;
        }
    }
    panic!("occ-ingest never bound 127.0.0.1:{port}");
}

/// The vendor's xyz of every pixel with a return, column-major (column, then beam): the
/// order the decoder emits points in.
fn reference_points() -> Vec<[f32; 3]> {
    std::fs::read(data(REFERENCE))
        .unwrap()
        .chunks_exact(12)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes(c[i..i + 4].try_into().unwrap());
            [f(0), f(4), f(8)]
        })
        .filter(|p| *p != [0.0, 0.0, 0.0])
        .collect()
}

#[test]
fn a_capture_over_udp_gives_the_vendors_sweep() {
    let prefix = format!("oing_udp_{}_", std::process::id());
    let port = free_port();
    let (transport, sub, mut child) = spawn_udp(&prefix, port, &[]);
    wait_until_bound(port, &mut child);
    let datagrams = lidar_datagrams();
    assert_eq!(datagrams.len(), 192, "three rotations of 64 packets");
    // frames 1795, 1796 and 1797: 1795 and 1796 close when the next rotation begins
    let sender = std::thread::spawn(move || send_at_capture_timing(port, &datagrams));
    let mut sweeps = Vec::new();
    for _ in 0..100 {
        if let Some(s) = sub.receive_timeout(Duration::from_millis(50)).unwrap() {
            let rows: Vec<[f32; 4]> = s
                .payload_f32()
                .unwrap()
                .chunks_exact(4)
                .map(|r| [r[0], r[1], r[2], r[3]])
                .collect();
            sweeps.push((*s.header(), rows));
        }
        if sweeps.len() == 2 {
            break;
        }
    }
    sender.join().unwrap();
    stop_with_sigterm(&mut child);
    assert_eq!(sweeps.len(), 2, "two closed rotations");
    let (header, rows) = &sweeps[1];
    assert_eq!(header.frame.sweep_id, 1);
    assert_eq!(header.dropped_points, 0);
    // stationary-sensor mode without poses: the identity
    assert_eq!(header.world_from_sensor_translation_m, [0.0; 3]);
    assert_eq!(header.world_from_sensor_rotation_xyzw, [0.0, 0.0, 0.0, 1.0]);
    // stamped on the host's monotonic clock, a rotation (100 ms) after the first sweep
    let dt_ns = header.frame.sensor_time_ns - sweeps[0].0.frame.sensor_time_ns;
    assert!((50_000_000..300_000_000).contains(&dt_ns), "{dt_ns} ns");
    let reference = reference_points();
    assert_eq!(rows.len(), reference.len(), "point count");
    let mut worst_m = 0.0f32;
    for (k, (row, r)) in rows.iter().zip(&reference).enumerate() {
        // occ's sensor frame (x right, y forward) from the vendor's (x forward, y left)
        let vendor = [row[1], -row[0], row[2]];
        let d = (0..3)
            .map(|i| (vendor[i] - r[i]).powi(2))
            .sum::<f32>()
            .sqrt();
        worst_m = worst_m.max(d);
        assert!(d <= 1e-3, "point {k}: ours {vendor:?}, the vendor's {r:?}");
    }
    eprintln!("{} points, worst distance {worst_m:.2e} m", rows.len());
    drop(sub);
    drop(transport);
    occ_transport::remove_graph_remnants(&TransportConfig::new(&prefix)).unwrap();
}

/// Stops the ingest with SIGTERM (its cooperative stop) and checks that it exits 0.
fn stop_with_sigterm(child: &mut Child) {
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let exit = child.wait().unwrap();
    assert_eq!(exit.code(), Some(0), "{exit:?}");
}

#[test]
fn a_wrong_metadata_file_or_address_is_a_configuration_error() {
    for (tag, args) in [
        (
            "meta",
            vec![
                "--udp-bind",
                "127.0.0.1:0",
                "--sensor-metadata",
                "/nonexistent.json",
            ],
        ),
        (
            "addr",
            vec![
                "--udp-bind",
                "localhost",
                "--sensor-metadata",
                "/nonexistent.json",
            ],
        ),
        ("none", vec!["--udp-bind", "127.0.0.1:0"]),
    ] {
        let prefix = format!("oing_udpcfg_{tag}_{}_", std::process::id());
        let status = Command::new(INGEST)
            .args(["--prefix", &prefix, "--node", "ingest", "--source", "udp"])
            .args(&args)
            .status()
            .expect("run occ-ingest");
        assert_eq!(
            status.code(),
            Some(i32::from(occ_stage::EXIT_CONFIG)),
            "{tag}"
        );
        occ_transport::remove_graph_remnants(&TransportConfig::new(&prefix)).unwrap();
    }
    // a metadata file that is not the sensor's
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("sensor.json");
    std::fs::write(&bad, "{\"lidar_mode\": 3}").unwrap();
    let prefix = format!("oing_udpcfg_bad_{}_", std::process::id());
    let status = Command::new(INGEST)
        .args(["--prefix", &prefix, "--node", "ingest", "--source", "udp"])
        .args(["--udp-bind", "127.0.0.1:0", "--sensor-metadata"])
        .arg(&bad)
        .status()
        .expect("run occ-ingest");
    assert_eq!(status.code(), Some(i32::from(occ_stage::EXIT_CONFIG)));
    occ_transport::remove_graph_remnants(&TransportConfig::new(&prefix)).unwrap();
}
