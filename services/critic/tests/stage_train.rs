//! The critic stage in train mode (`--grad-occ`), in-process on its own transport prefix.
//! The test plays ingest, running `lead` sweeps ahead (the longest horizon, 30 sweeps on
//! the `cpu` profile, with `lead + 2`-deep queues), and the trainer: it publishes forecast
//! k, then waits for the critic's gradient of forecast k before it publishes forecast
//! k + 1 (and the next sweep). Every forecast must get exactly one `grad_occ` message, in
//! order, with the forecast's lineage: a gradient for the three forecasts whose 3 s of
//! future the log holds, `NO_GRADIENT` and `PAST_END` for the others (their future lies beyond the sweep
//! flagged `END_OF_LOG`); freespace and metrics as outside train mode; a clean exit and
//! nothing left in /dev/shm. Both variants (`ours`, `ff`).
//!
//! The `cpu` profile's seven horizons are kept (the stage takes profiles only): 33 sweeps,
//! three evaluations.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use occ_clock::Stopwatch;
use occ_critic::{CriticArgs, CriticStage};
use occ_geom::{Grid, Profile};
use occ_graph::MessageType;
use occ_msg::{DType, FrameFlags, FrameHeader, SweepHeader, TensorHeader};
use occ_stage::edges::{grid_edge_spec, sweep_spec_depth};
use occ_stage::{StageArgs, StageExit, StatusWatcher, SystemMonotonicClock, run_stage_with};
use occ_transport::{Subscriber, Transport, TransportConfig};

const HASH: &str = "critic-train-test";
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

/// A street: walls at x = ±8 m along y, flat ground at z = 0; the sensor 1.84 m up.
/// Sensor-frame rows.
fn street_rows() -> Vec<f32> {
    let mut rows = Vec::new();
    for step in 0..360 {
        let a = (step as f32 + 0.25).to_radians();
        let (dx, dy) = (a.cos(), a.sin());
        let range = if dx.abs() > 1e-3 {
            (8.0 / dx.abs()).min(30.0)
        } else {
            30.0
        };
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

#[derive(Default)]
struct Outputs {
    freespace: Vec<TensorHeader>,
    metrics: Vec<TensorHeader>,
    grads: Vec<(TensorHeader, Vec<f32>)>,
}

impl Outputs {
    fn drain(
        &mut self,
        freespace: &Subscriber<TensorHeader>,
        metrics: &Subscriber<TensorHeader>,
        grads: &Subscriber<TensorHeader>,
    ) {
        while let Some(s) = freespace.try_receive().unwrap() {
            self.freespace.push(*s.header());
        }
        while let Some(s) = metrics.try_receive().unwrap() {
            self.metrics.push(*s.header());
        }
        while let Some(s) = grads.try_receive().unwrap() {
            self.grads
                .push((*s.header(), s.payload_f32().unwrap().to_vec()));
        }
    }
}

fn run_train_mode(variant: &str) {
    let prefix = format!("occcrt_{variant}_{}_", std::process::id());
    let config = TransportConfig::new(prefix.clone());
    let grid = Grid::profile(Profile::Cpu);
    let lead = *grid.horizon_sweeps().last().unwrap() as u64;
    let depth = lead as usize + 2;
    let n_sweeps = lead + 3; // forecasts 0, 1, 2 get their futures
    let evaluable = 3;

    let mut args = StageArgs::new(prefix.clone(), "critic");
    args.graph_hash = HASH.to_string();
    args.heartbeat_ms = 50;
    let critic_args = CriticArgs {
        max_points: MAX_POINTS,
        subscribers: SUBSCRIBERS,
        queue_depth: depth,
        grad_occ: Some(MessageType::GradOcc.name().to_string()),
        variant: variant.to_string(),
        ..CriticArgs::new()
    };
    let stop = Arc::new(AtomicBool::new(false));
    let stage = std::thread::spawn({
        let stop = stop.clone();
        move || run_stage_with::<CriticStage>(args, critic_args, stop)
    });

    let transport = Transport::new(&config, "critic_train_test").unwrap();
    let mut watcher =
        StatusWatcher::new(&transport, "critic", HASH, Arc::new(SystemMonotonicClock)).unwrap();
    assert!(
        watcher.wait_ready(WAIT).unwrap().is_some(),
        "critic not ready"
    );
    let edge = |m: MessageType| grid_edge_spec(m, m.name(), &grid, HASH, SUBSCRIBERS, depth);
    let sweeps = transport
        .publisher::<SweepHeader>(&sweep_spec_depth(
            "sweep",
            MAX_POINTS,
            HASH,
            SUBSCRIBERS,
            depth,
        ))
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
    let grads = transport
        .subscriber::<TensorHeader>(&edge(MessageType::GradOcc))
        .unwrap();

    // occupied (ours) or free (ff) at the walls' columns, the opposite elsewhere
    let [t, l, w] = grid.forecast_shape();
    let sign = if variant == "ff" { -1.0 } else { 1.0 };
    let mut logits = vec![-3.0 * sign; 2 * t * l * w];
    for (i, v) in logits[..t * l * w].iter_mut().enumerate() {
        let (x_m, _) = grid.cell_center_m(i % w, 0);
        if (7.6..8.4).contains(&x_m.abs()) {
            *v = 3.0 * sign;
        }
    }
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
    let rows = street_rows();
    let points = rows.len() / 4;
    assert!(points <= MAX_POINTS);
    let publish_sweep = |k: u64| {
        let y_m = 0.8 * k as f32;
        let mut loan = sweeps.loan(rows.len() * 4).unwrap();
        loan.payload_f32_mut().unwrap().copy_from_slice(&rows);
        *loan.header_mut() = SweepHeader {
            frame: frame_of(k),
            world_from_sensor_translation_m: [0.0, f64::from(y_m), 1.84],
            world_from_sensor_rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
            points: points as u32,
            ..SweepHeader::default()
        };
        loan.send().unwrap();
    };

    let mut out = Outputs::default();
    // ingest runs `lead` sweeps ahead of the trainer
    for k in 0..=lead.min(n_sweeps - 1) {
        publish_sweep(k);
    }
    for k in 0..n_sweeps {
        let mut loan = forecasts.loan(logits.len() * 4).unwrap();
        *loan.header_mut() = TensorHeader::new(
            frame_of(k),
            DType::F32,
            &[2, t, l, w],
            grid.grid_from_sensor(),
        )
        .unwrap();
        loan.payload_f32_mut().unwrap().copy_from_slice(&logits);
        loan.send().unwrap();
        // the trainer waits for this forecast's gradient
        let watch = Stopwatch::start();
        while out.grads.len() as u64 <= k {
            assert!(
                watch.elapsed() < WAIT,
                "{variant}: no gradient for forecast {k}"
            );
            if stage.is_finished() {
                let outcome = stage.join().unwrap();
                panic!(
                    "{variant}: the critic ended early at forecast {k}: {:?} {:?}",
                    outcome.exit, outcome.error
                );
            }
            std::thread::sleep(Duration::from_millis(2));
            out.drain(&freespace, &metrics, &grads);
        }
        assert_eq!(
            out.grads.len() as u64,
            k + 1,
            "{variant}: one gradient each"
        );
        assert_eq!(
            out.grads[k as usize].0.frame.sweep_id, k,
            "{variant}: in order"
        );
        if k + lead + 1 < n_sweeps {
            publish_sweep(k + lead + 1);
        }
    }

    let watch = Stopwatch::start();
    while !stage.is_finished() {
        if watch.elapsed() > WAIT {
            stop.store(true, Ordering::Release);
            panic!("{variant}: the critic did not end after END_OF_LOG");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let outcome = stage.join().unwrap();
    assert_eq!(outcome.exit, StageExit::Clean, "{:?}", outcome.error);
    assert_eq!(outcome.stats.drops, 0);
    out.drain(&freespace, &metrics, &grads);

    // exactly one gradient per forecast, with its lineage
    assert_eq!(out.grads.len() as u64, n_sweeps, "{variant}");
    for (seq, (h, values)) in out.grads.iter().enumerate() {
        let k = seq as u64;
        let sent = frame_of(k);
        assert_eq!(h.frame.sweep_id, k);
        assert_eq!(h.frame.sequence, k);
        assert_eq!(h.frame.sensor_time_ns, sent.sensor_time_ns);
        assert_eq!(h.frame.ingest_mono_ns, sent.ingest_mono_ns);
        assert!(h.frame.publish_mono_ns > 0);
        assert_eq!(h.dtype(), Some(DType::F32));
        assert_eq!(h.dims(), &[t as u64, l as u64, w as u64]);
        assert_eq!(h.grid_from_sensor, grid.grid_from_sensor());
        assert_eq!(values.len(), t * l * w);
        if k < evaluable {
            // a real gradient carries its loss in the header
            assert_eq!(
                h.frame.flags & !FrameFlags::HAS_LOSS,
                sent.flags,
                "{variant}: gradient {k}"
            );
            assert!(
                h.frame.loss().is_some_and(f32::is_finite),
                "{variant}: loss {k}"
            );
            assert!(values.iter().all(|v| v.is_finite()));
            assert!(
                values.iter().any(|&v| v != 0.0),
                "{variant}: gradient {k} is all zeros"
            );
        } else {
            // its future lies past the log's end: no later frame has one either
            assert_eq!(
                h.frame.flags,
                sent.flags | FrameFlags::NO_GRADIENT | FrameFlags::PAST_END,
                "{variant}: gradient {k}"
            );
            assert!(values.iter().all(|&v| v == 0.0));
        }
    }
    assert_ne!(
        out.grads.last().unwrap().0.frame.flags & FrameFlags::END_OF_LOG,
        0
    );

    // freespace and metrics as outside train mode: one each per evaluation, then the summary
    let evaluated: Vec<u64> = out.freespace.iter().map(|h| h.frame.sweep_id).collect();
    assert_eq!(evaluated, (0..evaluable).collect::<Vec<_>>(), "{variant}");
    assert_eq!(out.metrics.len() as u64, evaluable + 1, "{variant}");
    let summary = out.metrics.last().unwrap();
    assert_eq!(summary.frame.sweep_id, n_sweeps - 1);
    assert_ne!(summary.frame.flags & FrameFlags::END_OF_LOG, 0);
    for h in &out.metrics[..evaluable as usize] {
        assert_eq!(h.frame.flags & FrameFlags::END_OF_LOG, 0);
    }

    drop((
        sweeps, forecasts, freespace, metrics, grads, watcher, transport,
    ));
    occ_transport::remove_graph_remnants(&config).unwrap();
    assert_eq!(shm_files(&prefix), Vec::<String>::new());
}

#[test]
fn train_mode_sends_one_gradient_per_forecast_with_the_raymax_loss() {
    run_train_mode("ours");
}

#[test]
fn train_mode_sends_one_gradient_per_forecast_with_the_ff_loss() {
    run_train_mode("ff");
}
