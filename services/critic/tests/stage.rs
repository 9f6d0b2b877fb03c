//! The critic stage in-process on its own transport prefix: the test plays ingest and the
//! forecaster in lock-step (one sweep and its forecast, then wait for the critic's stamp),
//! and checks that freespace and metrics come out for each forecast whose 3 s of future
//! sweeps arrived, with the forecast's lineage, and that the END_OF_LOG forecast produces
//! one final summary and a clean exit. Nothing of the prefix stays in /dev/shm.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use occ_clock::Stopwatch;
use occ_critic::{CriticArgs, CriticStage, METRICS_VALUES};
use occ_geom::{Grid, Profile};
use occ_graph::MessageType;
use occ_msg::{DType, FrameFlags, FrameHeader, SweepHeader, TensorHeader};
use occ_stage::edges::{DEFAULT_QUEUE_DEPTH, grid_edge_spec, sweep_spec};
use occ_stage::{
    LineageStamp, StageArgs, StageExit, StatusWatcher, SystemMonotonicClock, run_stage_with,
    stamps_spec,
};
use occ_transport::{Received, Subscriber, Transport, TransportConfig};

const HASH: &str = "critic-stage-test";
const MAX_POINTS: usize = 16_384;
const SUBSCRIBERS: usize = 2;
const WAIT: Duration = Duration::from_secs(30);
const SWEEP_PERIOD_NS: i64 = 100_000_000;

fn shm_files(prefix: &str) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .map(|dir| {
            dir.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.contains(prefix))
                .collect()
        })
        .unwrap_or_default()
}

/// A street: walls at x = ±8 m along y, a parked car at (4, 30) m, flat ground at z = 0.
/// The sensor sits 1.84 m up at y = `y_m`, looking along +y. Returns sensor-frame rows.
fn street_rows(y_m: f32) -> Vec<f32> {
    let mut rows = Vec::new();
    for step in 0..360 {
        let a = (step as f32 + 0.25).to_radians();
        let (dx, dy) = (a.cos(), a.sin());
        // the first wall (or the car's near face, y in [28, 32] m, x in [3, 5]) along the ray
        let mut range = 30.0f32;
        if dx.abs() > 1e-3 {
            range = range.min(8.0 / dx.abs());
            let t = (3.0 / dx).max(0.0);
            let y = y_m + t * dy;
            if dx > 0.0 && (28.0..32.0).contains(&y) {
                range = range.min(t);
            }
        }
        for z in [-1.2f32, -0.4, 0.6] {
            rows.extend_from_slice(&[range * dx, range * dy, z, 1.0]);
        }
        let mut r = 2.0;
        while r < range - 1.0 {
            rows.extend_from_slice(&[r * dx, r * dy, -1.84, 1.0]);
            r += 0.5;
        }
    }
    rows
}

struct Outputs {
    freespace: Vec<(TensorHeader, Vec<i8>)>,
    metrics: Vec<(TensorHeader, Vec<f32>)>,
}

fn drain(
    outputs: &mut Outputs,
    freespace: &Subscriber<TensorHeader>,
    metrics: &Subscriber<TensorHeader>,
) {
    while let Some(s) = freespace.try_receive().unwrap() {
        let values = s.payload().iter().map(|&b| b as i8).collect();
        outputs.freespace.push((*s.header(), values));
    }
    while let Some(s) = metrics.try_receive().unwrap() {
        let values = s.payload_f32().unwrap().to_vec();
        outputs.metrics.push((*s.header(), values));
    }
}

fn wait_stamp(stamps: &Subscriber<LineageStamp>, sweep_id: u64) -> LineageStamp {
    let watch = Stopwatch::start();
    loop {
        assert!(watch.elapsed() < WAIT, "no stamp for forecast {sweep_id}");
        let got: Option<Received<LineageStamp>> =
            stamps.receive_timeout(Duration::from_millis(100)).unwrap();
        if let Some(s) = got
            && s.header().frame.sweep_id == sweep_id
        {
            return *s.header();
        }
    }
}

#[test]
fn stage_publishes_freespace_and_metrics_with_lineage_and_ends_with_a_summary() {
    let prefix = format!("occcr_{}_", std::process::id());
    let config = TransportConfig::new(prefix.clone());
    let grid = Grid::profile(Profile::Cpu);
    let horizons = grid.horizons();
    let max_horizon = *grid.horizon_sweeps().iter().max().unwrap() as u64;
    let n_sweeps = max_horizon + 3; // forecasts 0, 1, 2 get their futures

    let mut args = StageArgs::new(prefix.clone(), "critic");
    args.graph_hash = HASH.to_string();
    args.heartbeat_ms = 50;
    let critic_args = CriticArgs {
        max_points: MAX_POINTS,
        subscribers: SUBSCRIBERS,
        ..CriticArgs::new()
    };
    let stop = Arc::new(AtomicBool::new(false));
    let stage = std::thread::spawn({
        let stop = stop.clone();
        move || run_stage_with::<CriticStage>(args, critic_args, stop)
    });

    let transport = Transport::new(&config, "critic_test").unwrap();
    let mut watcher =
        StatusWatcher::new(&transport, "critic", HASH, Arc::new(SystemMonotonicClock)).unwrap();
    assert!(
        watcher.wait_ready(WAIT).unwrap().is_some(),
        "critic not ready"
    );
    let edge =
        |m: MessageType| grid_edge_spec(m, m.name(), &grid, HASH, SUBSCRIBERS, DEFAULT_QUEUE_DEPTH);
    let sweeps = transport
        .publisher::<SweepHeader>(&sweep_spec("sweep", MAX_POINTS, HASH, SUBSCRIBERS))
        .unwrap();
    let forecasts = transport
        .publisher::<TensorHeader>(&edge(MessageType::Forecast))
        .unwrap();
    let freespace = transport
        .subscriber::<TensorHeader>(&edge(MessageType::Freespace))
        .unwrap();
    let metrics = transport
        .subscriber::<TensorHeader>(&edge(MessageType::Metrics))
        .unwrap();
    let stamps = transport
        .subscriber::<LineageStamp>(&stamps_spec("critic", HASH))
        .unwrap();

    // the forecast: occupied at the walls' columns, free elsewhere, every horizon
    let [t, l, w] = grid.forecast_shape();
    let mut logits = vec![-3.0f32; 2 * t * l * w];
    for (i, v) in logits[..t * l * w].iter_mut().enumerate() {
        let col = i % w;
        let (x_m, _) = grid.cell_center_m(col, 0);
        if (7.6..8.4).contains(&x_m.abs()) {
            *v = 3.0;
        }
    }

    let mut outputs = Outputs {
        freespace: Vec::new(),
        metrics: Vec::new(),
    };
    let frame_of = |k: u64| FrameHeader {
        sequence: k,
        sweep_id: k,
        sensor_time_ns: 5_000_000_000 + k as i64 * SWEEP_PERIOD_NS,
        ingest_mono_ns: 77_000 + k as i64,
        publish_mono_ns: 0,
        flags: if k + 1 == n_sweeps {
            FrameFlags::END_OF_LOG
        } else if k < 2 {
            FrameFlags::PARTIAL_HISTORY
        } else {
            0
        },
        reserved: 0,
    };
    for k in 0..n_sweeps {
        let frame = frame_of(k);
        let y_m = 0.8 * k as f32;
        let rows = street_rows(y_m);
        let points = rows.len() / 4;
        assert!(points <= MAX_POINTS);
        let mut loan = sweeps.loan(rows.len() * 4).unwrap();
        loan.payload_f32_mut().unwrap().copy_from_slice(&rows);
        *loan.header_mut() = SweepHeader {
            frame,
            world_from_sensor_translation_m: [0.0, f64::from(y_m), 1.84],
            world_from_sensor_rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
            points: points as u32,
            ..SweepHeader::default()
        };
        loan.send().unwrap();

        let mut loan = forecasts.loan(logits.len() * 4).unwrap();
        *loan.header_mut() =
            TensorHeader::new(frame, DType::F32, &[2, t, l, w], grid.grid_from_sensor()).unwrap();
        loan.payload_f32_mut().unwrap().copy_from_slice(&logits);
        loan.send().unwrap();

        let stamp = wait_stamp(&stamps, k);
        assert_eq!(stamp.frame.sweep_id, k);
        drain(&mut outputs, &freespace, &metrics);
    }

    let watch = Stopwatch::start();
    while !stage.is_finished() {
        if watch.elapsed() > WAIT {
            stop.store(true, Ordering::Release);
            panic!("the critic did not end after END_OF_LOG");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let outcome = stage.join().unwrap();
    assert_eq!(outcome.exit, StageExit::Clean, "{:?}", outcome.error);
    assert_eq!(outcome.stats.drops, 0);
    drain(&mut outputs, &freespace, &metrics);

    // freespace: forecasts 0, 1, 2 with their lineage
    let evaluated: Vec<u64> = outputs
        .freespace
        .iter()
        .map(|(h, _)| h.frame.sweep_id)
        .collect();
    assert_eq!(evaluated, vec![0, 1, 2]);
    for (seq, (h, values)) in outputs.freespace.iter().enumerate() {
        let k = h.frame.sweep_id;
        let sent = frame_of(k);
        assert_eq!(h.frame.sequence, seq as u64);
        assert_eq!(h.frame.sensor_time_ns, sent.sensor_time_ns);
        assert_eq!(h.frame.ingest_mono_ns, sent.ingest_mono_ns);
        // a real-time critic that fell behind the test's pace may thin its rays (flagged)
        assert_eq!(h.frame.flags & !FrameFlags::THINNED_RAYS, sent.flags);
        assert!(h.frame.publish_mono_ns > 0);
        assert_eq!(h.dtype(), Some(DType::I8));
        assert_eq!(h.dims(), &[t as u64, l as u64, w as u64]);
        assert_eq!(h.grid_from_sensor, grid.grid_from_sensor());
        assert_eq!(values.len(), t * l * w);
        assert!(values.iter().all(|v| (-1..=1).contains(v)));
        for map in values.chunks_exact(l * w) {
            assert!(
                map.contains(&-1) && map.contains(&1),
                "free and occupied cells"
            );
        }
    }

    // metrics: one per evaluation, then the END_OF_LOG summary
    assert_eq!(outputs.metrics.len(), 4);
    let (rows, summary) = outputs.metrics.split_at(3);
    for (seq, ((h, values), (fh, _))) in rows.iter().zip(&outputs.freespace).enumerate() {
        assert_eq!(h.frame.sequence, seq as u64);
        assert_eq!(h.frame.sweep_id, fh.frame.sweep_id);
        assert_eq!(h.frame.ingest_mono_ns, fh.frame.ingest_mono_ns);
        assert_eq!(h.frame.flags & FrameFlags::END_OF_LOG, 0);
        assert_eq!(h.dtype(), Some(DType::F32));
        assert_eq!(h.dims(), &[t as u64, METRICS_VALUES as u64]);
        assert_eq!(values.len(), horizons * METRICS_VALUES);
        for row in values.chunks_exact(METRICS_VALUES) {
            assert!(row[..3].iter().all(|v| v.is_finite()), "{row:?}");
            assert!((0.0..=1.0).contains(&row[1]) && (0.0..=1.0).contains(&row[2]));
            // the F1 curve: F1 values, offset 0's equal to the row's F1
            assert!(row[4..].iter().all(|v| (0.0..=1.0).contains(v)), "{row:?}");
            assert_eq!(row[4 + occ_metrics::F1_CURVE_ZERO], row[1]);
        }
    }
    let (h, values) = &summary[0];
    let last = frame_of(n_sweeps - 1);
    assert_eq!(h.frame.sweep_id, last.sweep_id);
    assert_eq!(h.frame.ingest_mono_ns, last.ingest_mono_ns);
    assert_ne!(h.frame.flags & FrameFlags::END_OF_LOG, 0);
    assert_eq!(h.dims(), &[t as u64, METRICS_VALUES as u64]);
    // the summary is the mean of the three evaluations, per horizon and metric
    for (i, &mean) in values.iter().enumerate() {
        let col = i % METRICS_VALUES;
        let samples: Vec<f32> = rows.iter().map(|(_, v)| v[i]).collect();
        if col != 3 {
            let expected = samples.iter().sum::<f32>() / 3.0;
            assert!((mean - expected).abs() < 1e-4, "{i}: {mean} vs {expected}");
        } else if samples.iter().all(|v| v.is_nan()) {
            assert!(mean.is_nan());
        }
    }

    drop((
        sweeps, forecasts, freespace, metrics, stamps, watcher, transport,
    ));
    occ_transport::remove_graph_remnants(&config).unwrap();
    assert_eq!(shm_files(&prefix), Vec::<String>::new());
}

#[test]
fn bad_arguments_are_configuration_errors() {
    let prefix = format!("occcr_cfg_{}_", std::process::id());
    let config = TransportConfig::new(prefix.clone());
    for (what, args) in [
        (
            "profile",
            CriticArgs {
                profile: "huge".to_string(),
                ..CriticArgs::new()
            },
        ),
        (
            "threads",
            CriticArgs {
                threads: 0,
                ..CriticArgs::new()
            },
        ),
        (
            "max points",
            CriticArgs {
                max_points: 0,
                ..CriticArgs::new()
            },
        ),
        (
            "variant",
            CriticArgs {
                variant: "il".to_string(),
                ..CriticArgs::new()
            },
        ),
        (
            "queue depth",
            CriticArgs {
                queue_depth: 0,
                ..CriticArgs::new()
            },
        ),
    ] {
        let stage_args = StageArgs::new(prefix.clone(), "critic");
        let outcome =
            run_stage_with::<CriticStage>(stage_args, args, Arc::new(AtomicBool::new(false)));
        assert_eq!(
            outcome.exit,
            StageExit::Config,
            "{what}: {:?}",
            outcome.error
        );
    }
    occ_transport::remove_graph_remnants(&config).unwrap();
    assert_eq!(shm_files(&prefix), Vec::<String>::new());
}

#[test]
fn the_binary_prints_its_flags() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_occ-critic"))
        .arg("--help")
        .output()
        .unwrap();
    assert!(out.status.success());
    let help = String::from_utf8_lossy(&out.stdout);
    for flag in [
        "--forecast",
        "--sweep",
        "--freespace",
        "--metrics",
        "--profile",
        "--max-points",
        "--subscribers",
        "--threads",
        "--grad-occ",
        "--variant",
        "--queue-depth",
    ] {
        assert!(help.contains(flag), "{flag} missing from\n{help}");
    }
}
