//! Behaviour of the transport: round trip, zero copy, attribute checks, events, isolation,
//! cross-process hand-off and dead-node cleanup. Every test uses its own prefix (with the
//! process id, so concurrent runs never meet); every wait is bounded.

#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions

use std::process::Command;
use std::sync::mpsc;
use std::thread;
use std::time::Duration;

use occ_msg::{DType, FrameHeader, TensorHeader};
use occ_transport::{
    ATTR_SHAPE, QosSpec, ServiceSpec, Transport, TransportConfig, TransportError,
    cleanup_dead_nodes,
};

const WAIT: Duration = Duration::from_secs(5);
const CHILD_PREFIX_ENV: &str = "OCC_TRANSPORT_TEST_CHILD_PREFIX";

fn prefix(test: &str) -> String {
    format!("occt_{test}_{}_", std::process::id())
}

/// Removes the prefix's last remnant in /dev/shm when the test ends (declared before the
/// transports, so it drops after them). Best effort: a failed test may leave it behind.
struct Remnants(TransportConfig);

impl Drop for Remnants {
    fn drop(&mut self) {
        let _ = occ_transport::remove_graph_remnants(&self.0);
    }
}

/// A configuration with the test's own prefix, and its clean-up guard.
fn graph(test: &str) -> (TransportConfig, Remnants) {
    let config = TransportConfig::new(prefix(test));
    (config.clone(), Remnants(config))
}

fn tensor_header(seq: u64, dtype: DType, shape: &[usize]) -> TensorHeader {
    let frame = FrameHeader {
        sequence: seq,
        sweep_id: 40 + seq,
        sensor_time_ns: 1_000_000 * seq as i64,
        ingest_mono_ns: 17,
        publish_mono_ns: 23,
        flags: 2,
        reserved: 0,
    };
    let mut m = [0.0f32; 12];
    for (i, v) in m.iter_mut().enumerate() {
        *v = i as f32 * 0.5;
    }
    TensorHeader::new(frame, dtype, shape, m).unwrap()
}

fn pattern(i: usize) -> u8 {
    (i.wrapping_mul(31) ^ (i >> 9)) as u8
}

/// The shared-memory file and the offset in it that back `addr` in this process.
fn shm_location(addr: usize) -> Option<(String, u64)> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    for line in maps.lines() {
        let mut it = line.split_whitespace();
        let range = it.next()?;
        let _perms = it.next()?;
        let offset = u64::from_str_radix(it.next()?, 16).ok()?;
        let _dev = it.next()?;
        let _inode = it.next()?;
        let path = it.collect::<Vec<_>>().join(" ");
        let (lo, hi) = range.split_once('-')?;
        let lo = usize::from_str_radix(lo, 16).ok()?;
        let hi = usize::from_str_radix(hi, 16).ok()?;
        if (lo..hi).contains(&addr) {
            return Some((path, offset + (addr - lo) as u64));
        }
    }
    None
}

fn shm_files(prefix: &str) -> Vec<(String, u64)> {
    let mut out = Vec::new();
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with(prefix) {
                let len = e.metadata().map(|m| m.len()).unwrap_or(0);
                out.push((name, len));
            }
        }
    }
    out
}

#[test]
fn round_trip_of_a_1mb_tensor_keeps_header_and_bytes() {
    let (config, _remnants) = graph("roundtrip");
    let shape = [1024usize, 1024];
    let spec = ServiceSpec::tensor(
        "occ/test/roundtrip",
        DType::U8,
        &[1024, 1024],
        "g1",
        QosSpec::default(),
    );
    let transport = Transport::new(&config, "roundtrip").unwrap();
    let subscriber = transport.subscriber::<TensorHeader>(&spec).unwrap();
    let publisher = transport.publisher::<TensorHeader>(&spec).unwrap();

    let header = tensor_header(5, DType::U8, &shape);
    let mut loan = publisher.loan(1 << 20).unwrap();
    *loan.header_mut() = header;
    for (i, b) in loan.payload_mut().iter_mut().enumerate() {
        *b = pattern(i);
    }
    assert_eq!(loan.send().unwrap(), 1);

    let sample = subscriber.receive_timeout(WAIT).unwrap().expect("sample");
    assert_eq!(*sample.header(), header);
    assert_eq!(sample.payload().len(), 1 << 20);
    assert!(
        sample
            .payload()
            .iter()
            .enumerate()
            .all(|(i, &b)| b == pattern(i))
    );
    assert_eq!(sample.payload().as_ptr() as usize % 64, 0);
}

#[test]
fn received_payload_is_the_loaned_shared_memory_not_a_copy() {
    let (config, _remnants) = graph("zerocopy");
    let p = config.prefix.clone();
    let spec = ServiceSpec::tensor(
        "occ/test/zerocopy",
        DType::U8,
        &[1 << 16],
        "g1",
        QosSpec::default(),
    );
    let transport = Transport::new(&config, "zerocopy").unwrap();
    let subscriber = transport.subscriber::<FrameHeader>(&spec).unwrap();
    let publisher = transport.publisher::<FrameHeader>(&spec).unwrap();

    let mut loan = publisher.loan(1 << 16).unwrap();
    loan.payload_mut().fill(0xA5);
    let loaned = shm_location(loan.payload().as_ptr() as usize).expect("loaned payload is mapped");
    loan.send().unwrap();
    let sample = subscriber.receive_timeout(WAIT).unwrap().expect("sample");
    let received =
        shm_location(sample.payload().as_ptr() as usize).expect("received payload is mapped");

    // The same bytes of the same shared-memory object, whatever address each port mapped it at.
    assert_eq!(loaned, received);
    assert!(
        received.0.starts_with(&format!("/dev/shm/{p}")),
        "{received:?}"
    );
    assert!(sample.payload().iter().all(|&b| b == 0xA5));
}

#[test]
fn f32_views_work_in_place_and_refuse_other_dtypes() {
    let (config, _remnants) = graph("f32");
    let spec = ServiceSpec::tensor(
        "occ/test/f32",
        DType::F32,
        &[3, 100],
        "g1",
        QosSpec::default(),
    );
    let transport = Transport::new(&config, "f32").unwrap();
    let subscriber = transport.subscriber::<TensorHeader>(&spec).unwrap();
    let publisher = transport.publisher::<TensorHeader>(&spec).unwrap();
    let mut loan = publisher.loan(spec.max_payload_bytes).unwrap();
    *loan.header_mut() = tensor_header(0, DType::F32, &[3, 100]);
    for (i, v) in loan.payload_f32_mut().unwrap().iter_mut().enumerate() {
        *v = i as f32 * 0.25;
    }
    loan.send().unwrap();
    let sample = subscriber.receive_timeout(WAIT).unwrap().expect("sample");
    let floats = sample.payload_f32().unwrap();
    assert_eq!(floats.len(), 300);
    assert!(
        floats
            .iter()
            .enumerate()
            .all(|(i, &v)| v == i as f32 * 0.25)
    );

    let u8_spec = ServiceSpec::tensor("occ/test/u8", DType::U8, &[64], "g1", QosSpec::default());
    let u8_sub = transport.subscriber::<FrameHeader>(&u8_spec).unwrap();
    let u8_pub = transport.publisher::<FrameHeader>(&u8_spec).unwrap();
    u8_pub.publish_with(64, |_, p| p.fill(1)).unwrap();
    let sample = u8_sub.receive_timeout(WAIT).unwrap().expect("sample");
    assert!(matches!(
        sample.payload_f32(),
        Err(TransportError::DTypeMismatch { .. })
    ));
}

#[test]
fn oversized_loan_is_refused() {
    let (config, _remnants) = graph("oversize");
    let spec = ServiceSpec::tensor(
        "occ/test/oversize",
        DType::U8,
        &[100],
        "g1",
        QosSpec::default(),
    );
    let transport = Transport::new(&config, "oversize").unwrap();
    let publisher = transport.publisher::<FrameHeader>(&spec).unwrap();
    let err = publisher.loan(101).unwrap_err();
    assert!(
        matches!(
            err,
            TransportError::PayloadTooLarge {
                requested: 101,
                max: 100,
                ..
            }
        ),
        "{err}"
    );
    assert!(publisher.loan(100).is_ok());
}

#[test]
fn a_stage_built_for_another_grid_fails_naming_both_shapes() {
    let (config, _remnants) = graph("shape");
    let made = ServiceSpec::tensor(
        "occ/test/bev",
        DType::F32,
        &[7, 704, 400],
        "g1",
        QosSpec::default(),
    );
    let other = ServiceSpec::tensor(
        "occ/test/bev",
        DType::F32,
        &[7, 352, 200],
        "g1",
        QosSpec::default(),
    );
    let transport = Transport::new(&config, "shape").unwrap();
    let _publisher = transport.publisher::<TensorHeader>(&made).unwrap();

    let err = transport.subscriber::<TensorHeader>(&other).unwrap_err();
    let text = err.to_string();
    match &err {
        TransportError::AttributeMismatch {
            service,
            key,
            expected,
            found,
        } => {
            assert_eq!(service, "occ/test/bev");
            assert_eq!(key, ATTR_SHAPE);
            assert_eq!(expected, "[7, 352, 200]");
            assert_eq!(found, "[7, 704, 400]");
        }
        other => panic!("unexpected error {other}"),
    }
    assert!(
        text.contains("[7, 352, 200]") && text.contains("[7, 704, 400]"),
        "{text}"
    );
    assert!(text.contains("occ/test/bev"), "{text}");
}

#[test]
fn another_graph_hash_or_header_type_is_refused() {
    let (config, _remnants) = graph("hash");
    let made = ServiceSpec::tensor("occ/test/hash", DType::U8, &[8], "aaaa", QosSpec::default());
    let other = ServiceSpec::tensor("occ/test/hash", DType::U8, &[8], "bbbb", QosSpec::default());
    let transport = Transport::new(&config, "hash").unwrap();
    let _publisher = transport.publisher::<TensorHeader>(&made).unwrap();
    match transport.subscriber::<TensorHeader>(&other).unwrap_err() {
        TransportError::AttributeMismatch {
            expected, found, ..
        } => {
            assert_eq!((expected.as_str(), found.as_str()), ("bbbb", "aaaa"));
        }
        other => panic!("unexpected error {other}"),
    }
    let err = transport.subscriber::<FrameHeader>(&made).unwrap_err();
    assert!(
        matches!(err, TransportError::IncompatibleTypes { .. }),
        "{err}"
    );
}

#[test]
fn a_service_sized_too_small_is_refused_with_both_sizes() {
    let (config, _remnants) = graph("qos");
    let made = ServiceSpec::tensor("occ/test/qos", DType::U8, &[8], "g1", QosSpec::default());
    let mut bigger = made.clone();
    bigger.qos.subscribers = 3;
    let transport = Transport::new(&config, "qos").unwrap();
    let _publisher = transport.publisher::<FrameHeader>(&made).unwrap();
    let err = transport.subscriber::<FrameHeader>(&bigger).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, TransportError::QosMismatch { .. }), "{text}");
    assert!(
        text.contains("subscribers=1") && text.contains("subscribers=3"),
        "{text}"
    );
}

#[test]
fn publishing_wakes_a_subscriber_blocked_on_the_event() {
    let (config, _remnants) = graph("wake");
    let spec = ServiceSpec::tensor(
        "occ/test/wake",
        DType::U8,
        &[4096],
        "g1",
        QosSpec::default(),
    );
    let (ready_tx, ready_rx) = mpsc::channel();
    let (sub_config, sub_spec) = (config.clone(), spec.clone());
    let waiter = thread::spawn(move || {
        let transport = Transport::new(&sub_config, "wake_sub").unwrap();
        let subscriber = transport.subscriber::<FrameHeader>(&sub_spec).unwrap();
        ready_tx.send(()).unwrap();
        let sample = subscriber.receive_timeout(Duration::from_secs(5)).unwrap();
        sample.map(|s| (s.header().sequence, s.payload().iter().all(|&b| b == 9)))
    });
    let transport = Transport::new(&config, "wake_pub").unwrap();
    let publisher = transport.publisher::<FrameHeader>(&spec).unwrap();
    ready_rx.recv_timeout(WAIT).unwrap();
    // The subscriber is (about to be) blocked in its wait; a sample sent before it blocks is
    // found by its first receive, one sent after wakes it: either way it must arrive.
    publisher
        .publish_with(4096, |h, p| {
            h.sequence = 77;
            p.fill(9);
        })
        .unwrap();
    assert_eq!(waiter.join().unwrap(), Some((77, true)));
}

#[test]
fn a_wait_without_a_publisher_times_out_empty() {
    let (config, _remnants) = graph("timeout");
    let spec = ServiceSpec::tensor(
        "occ/test/timeout",
        DType::U8,
        &[8],
        "g1",
        QosSpec::default(),
    );
    let transport = Transport::new(&config, "timeout").unwrap();
    let subscriber = transport.subscriber::<FrameHeader>(&spec).unwrap();
    assert!(
        subscriber
            .receive_timeout(Duration::from_millis(50))
            .unwrap()
            .is_none()
    );
}

#[test]
fn two_prefixes_with_the_same_service_name_never_meet() {
    let (a, _remnants_a) = graph("iso_a");
    let (b, _remnants_b) = graph("iso_b");
    let spec = ServiceSpec::tensor("occ/test/same", DType::U8, &[64], "g1", QosSpec::default());
    // Graph b even has another shape: it must not notice graph a at all.
    let spec_b = ServiceSpec::tensor("occ/test/same", DType::U8, &[128], "g2", QosSpec::default());
    let ta = Transport::new(&a, "iso_a").unwrap();
    let tb = Transport::new(&b, "iso_b").unwrap();
    let sub_a = ta.subscriber::<FrameHeader>(&spec).unwrap();
    let sub_b = tb.subscriber::<FrameHeader>(&spec_b).unwrap();
    let pub_a = ta.publisher::<FrameHeader>(&spec).unwrap();
    pub_a
        .publish_with(64, |h, p| {
            h.sequence = 1;
            p.fill(3);
        })
        .unwrap();
    assert!(sub_a.receive_timeout(WAIT).unwrap().is_some());
    assert!(
        sub_b
            .receive_timeout(Duration::from_millis(100))
            .unwrap()
            .is_none()
    );
}

#[test]
fn shared_memory_matches_the_documented_formula() {
    let (config, _remnants) = graph("shm");
    let p = config.prefix.clone();
    let qos = QosSpec {
        subscribers: 2,
        buffer: 3,
        history: 1,
        loans: 2,
        borrows: 1,
        ..QosSpec::default()
    };
    let spec = ServiceSpec::tensor("occ/test/shm", DType::F32, &[64, 1024], "g1", qos);
    let transport = Transport::new(&config, "shm").unwrap();
    let _publisher = transport.publisher::<TensorHeader>(&spec).unwrap();
    let estimate = spec.shm_bytes::<TensorHeader>() as u64;
    let files = shm_files(&p);
    let total: u64 = files.iter().map(|(_, n)| n).sum();
    // The data segment dominates; management adds a little, never less than the estimate.
    assert!(
        total >= estimate,
        "estimate {estimate} > actual {total}: {files:?}"
    );
    assert!(
        total <= estimate + estimate / 20 + (1 << 20),
        "estimate {estimate}, actual {total}: {files:?}"
    );
}

/// Child role of the cross-process test: publish one sample, report where it lies, wait for
/// the parent's acknowledgement. Does nothing unless the parent started it.
#[test]
fn cross_process_child_role() {
    let Ok(p) = std::env::var(CHILD_PREFIX_ENV) else {
        return;
    };
    let config = TransportConfig::new(p);
    let spec = ServiceSpec::tensor(
        "occ/test/xproc",
        DType::U8,
        &[1 << 20],
        "g1",
        QosSpec::default(),
    );
    let ack = ServiceSpec::tensor(
        "occ/test/xproc_ack",
        DType::U8,
        &[0],
        "g1",
        QosSpec::default(),
    );
    let transport = Transport::new(&config, "xproc_child").unwrap();
    let ack_sub = transport.subscriber::<FrameHeader>(&ack).unwrap();
    let publisher = transport.publisher::<TensorHeader>(&spec).unwrap();
    let mut loan = publisher.loan(1 << 20).unwrap();
    let (path, offset) = shm_location(loan.payload().as_ptr() as usize).unwrap();
    let mut header = tensor_header(1, DType::U8, &[1 << 20]);
    header.frame.sweep_id = offset;
    header.frame.reserved = path.len() as u32;
    *loan.header_mut() = header;
    let payload = loan.payload_mut();
    for (i, b) in payload.iter_mut().enumerate() {
        *b = pattern(i);
    }
    payload[..path.len()].copy_from_slice(path.as_bytes());
    loan.send().unwrap();
    assert!(
        ack_sub
            .receive_timeout(Duration::from_secs(20))
            .unwrap()
            .is_some(),
        "no ack"
    );
}

#[test]
fn a_sample_crosses_processes_without_a_copy() {
    let (config, _remnants) = graph("xproc");
    let p = config.prefix.clone();
    let spec = ServiceSpec::tensor(
        "occ/test/xproc",
        DType::U8,
        &[1 << 20],
        "g1",
        QosSpec::default(),
    );
    let ack = ServiceSpec::tensor(
        "occ/test/xproc_ack",
        DType::U8,
        &[0],
        "g1",
        QosSpec::default(),
    );
    let transport = Transport::new(&config, "xproc_parent").unwrap();
    let subscriber = transport.subscriber::<TensorHeader>(&spec).unwrap();
    let ack_pub = transport.publisher::<FrameHeader>(&ack).unwrap();

    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["cross_process_child_role", "--exact", "--test-threads=1"])
        .env(CHILD_PREFIX_ENV, &p)
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let sample = subscriber.receive_timeout(Duration::from_secs(20)).unwrap();
    let sample = match sample {
        Some(s) => s,
        None => {
            let _ = child.kill();
            let _ = child.wait();
            panic!("no sample from the child process");
        }
    };
    let path_len = sample.header().frame.reserved as usize;
    let payload = sample.payload();
    let child_path = String::from_utf8(payload[..path_len].to_vec()).unwrap();
    assert!(
        payload
            .iter()
            .enumerate()
            .skip(path_len)
            .all(|(i, &b)| b == pattern(i))
    );
    let here = shm_location(payload.as_ptr() as usize).unwrap();
    // Same shared-memory object, same offset in it, as the child's loan: read in place.
    assert_eq!(here, (child_path, sample.header().frame.sweep_id));
    assert!(here.0.starts_with(&format!("/dev/shm/{p}")), "{here:?}");
    drop(sample);
    ack_pub.publish_with(0, |h, _| h.sequence = 1).unwrap();
    assert!(child.wait().unwrap().success());
}

/// Child role of the cleanup test: open a publisher and die without dropping anything.
#[test]
fn dead_node_child_role() {
    let Ok(p) = std::env::var(format!("{CHILD_PREFIX_ENV}_ABORT")) else {
        return;
    };
    let config = TransportConfig::new(p);
    let spec = ServiceSpec::tensor(
        "occ/test/dead",
        DType::U8,
        &[4096],
        "g1",
        QosSpec::default(),
    );
    let transport = Transport::new(&config, "doomed").unwrap();
    let _publisher = transport.publisher::<FrameHeader>(&spec).unwrap();
    std::process::abort();
}

#[test]
fn stale_resources_of_a_dead_process_are_removed() {
    let (config, _remnants) = graph("dead");
    let p = config.prefix.clone();
    let status = Command::new(std::env::current_exe().unwrap())
        .args(["dead_node_child_role", "--exact", "--test-threads=1"])
        .env(format!("{CHILD_PREFIX_ENV}_ABORT"), &p)
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(!status.success(), "the child was meant to die");
    assert!(
        !shm_files(&p).is_empty(),
        "the dead child left shared memory behind"
    );

    let report = cleanup_dead_nodes(&config).unwrap();
    assert_eq!(
        (report.dead, report.cleaned, report.failed),
        (1, 1, 0),
        "{report:?}"
    );
    assert_eq!(cleanup_dead_nodes(&config).unwrap().dead, 0);
    // Only iceoryx2's per-prefix node counter is left; the supervisor removes it after a stop.
    let left = shm_files(&p);
    assert!(
        left.iter().all(|(name, _)| name.ends_with(".global_mgmt")),
        "left over: {left:?}"
    );
    assert!(occ_transport::remove_graph_remnants(&config).unwrap());
    assert!(shm_files(&p).is_empty(), "left over: {:?}", shm_files(&p));

    // The service can be made again from scratch.
    let spec = ServiceSpec::tensor(
        "occ/test/dead",
        DType::U8,
        &[4096],
        "g1",
        QosSpec::default(),
    );
    let transport = Transport::new(&config, "reborn").unwrap();
    assert!(transport.publisher::<FrameHeader>(&spec).is_ok());
    // ... and while a node is alive the remnants are not touched.
    assert!(occ_transport::remove_graph_remnants(&config).is_err());
}

#[test]
fn handoff_benchmark_runs_and_reports_finite_figures() {
    let r = occ_transport::bench_handoff(1 << 16, 5, &prefix("bench")).unwrap();
    assert_eq!((r.bytes, r.iters), (1 << 16, 5));
    for v in [
        r.handoff_us_p50,
        r.handoff_us_p99,
        r.uds_copy_us_p50,
        r.uds_copy_us_p99,
    ] {
        assert!(v.is_finite() && v >= 0.0, "{r:?}");
    }
    assert!(r.handoff_us_p99 >= r.handoff_us_p50);
}

/// The figure for BENCHMARKS.md: `cargo test -p occ-transport --test transport -- --ignored
/// --nocapture handoff_of_22_5_mb`. Prints one JSON line; asserts nothing about timing.
#[test]
#[ignore = "benchmark; run on demand"]
fn handoff_of_22_5_mb() {
    let bytes = 22_500_000;
    let r = occ_transport::bench_handoff(bytes, 100, &prefix("bench22")).unwrap();
    println!(
        "{{\"bench\": \"transport.handoff\", \"threads\": 2, \"bytes\": {}, \"iters\": {}, \"handoff_us_p50\": {:.1}, \"handoff_us_p99\": {:.1}, \"uds_copy_us_p50\": {:.1}, \"uds_copy_us_p99\": {:.1}}}",
        r.bytes, r.iters, r.handoff_us_p50, r.handoff_us_p99, r.uds_copy_us_p50, r.uds_copy_us_p99
    );
}

#[test]
fn the_management_file_is_made_private_and_another_users_is_refused() {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let prefix = format!("otr_mgmt_{}_", std::process::id());
    let config = TransportConfig::new(prefix.clone());
    let transport = Transport::new(&config, "mgmt").expect("node");
    let file = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(Result::ok)
        .map(|e| e.path())
        .find(|p| {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            name.starts_with(&prefix) && name.contains("_node.") && name.ends_with(".global_mgmt")
        })
        .expect("iceoryx2's management file of the prefix");
    assert_eq!(occ_transport::secure_global_mgmt(&config).unwrap(), 1);
    let meta = std::fs::metadata(&file).unwrap();
    assert_eq!(
        meta.permissions().mode() & 0o777,
        0o600,
        "{}",
        file.display()
    );
    // A file another user owns is refused by name (only root can make one here).
    if meta.uid() == 0 {
        std::os::unix::fs::chown(&file, Some(12_345), None).unwrap();
        let err = occ_transport::secure_global_mgmt(&config).unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("owned by uid 12345") && text.contains(&prefix),
            "{text}"
        );
        std::os::unix::fs::chown(&file, Some(0), None).unwrap();
    } else {
        eprintln!("not root: the foreign-owner case needs a second user and is not run");
    }
    drop(transport);
    occ_transport::remove_graph_remnants(&config).expect("cleanup");
    assert!(!file.exists(), "{}", file.display());
}

#[test]
fn a_late_subscriber_gets_the_history_once_the_publisher_updates_its_connections() {
    let (config, _remnants) = graph("history");
    let qos = QosSpec {
        subscribers: 2,
        ..QosSpec::default()
    };
    let spec = ServiceSpec::tensor("occ/test/history", DType::U8, &[64], "g1", qos).with_history(3);
    assert_eq!(
        (spec.qos.history, spec.qos.buffer),
        (3, 3),
        "the queue holds the history"
    );
    let transport = Transport::new(&config, "history").unwrap();
    let publisher = transport.publisher::<TensorHeader>(&spec).unwrap();
    for seq in 0..5 {
        let mut loan = publisher.loan(64).unwrap();
        *loan.header_mut() = tensor_header(seq, DType::U8, &[64]);
        loan.payload_mut().fill(seq as u8);
        loan.send().unwrap();
    }
    // a subscriber that joins after the sends (a restarted stage) gets nothing until the
    // publisher, with nothing new to send, updates its connections
    let late = transport.subscriber::<TensorHeader>(&spec).unwrap();
    assert!(late.try_receive().unwrap().is_none());
    publisher.update_connections().unwrap();
    let mut got = Vec::new();
    while let Some(sample) = late.try_receive().unwrap() {
        got.push((sample.header().frame.sequence, sample.payload()[0]));
    }
    assert_eq!(
        got,
        vec![(2, 2), (3, 3), (4, 4)],
        "the last three, oldest first"
    );
}
