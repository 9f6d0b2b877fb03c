//! The scorer stage in process (`run_stage_with` on a thread) against sweeps and forecasts
//! published by the test: one plan per forecast with the forecast's lineage and the plan's
//! shape, one lineage stamp per forecast (the primary input), a clean exit after END_OF_LOG, and nothing of
//! the test's prefix left in /dev/shm.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use occ_geom::{Grid, Profile, pose_from_xyz_yaw};
use occ_graph::MessageType;
use occ_msg::{DType, FrameFlags, FrameHeader, SweepHeader, TensorHeader};
use occ_scorer::stage::tensor_spec;
use occ_scorer::{PlanCost, ScorerArgs, ScorerStage};
use occ_stage::edges::{grid_edge_spec, sweep_spec, sweep_spec_depth};
use occ_stage::{
    LineageStamp, StageArgs, StageExit, StatusWatcher, SystemMonotonicClock, run_stage_with,
    stamps_spec,
};
use occ_transport::{Transport, TransportConfig};

const WAIT: Duration = Duration::from_secs(10);
const HASH: &str = "scorertest";
const MAX_POINTS: usize = 16;
const FRAMES: u64 = 5;

fn shm_files(prefix: &str) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.contains(prefix))
                .collect()
        })
        .unwrap_or_default()
}

fn sweep_header(k: u64) -> SweepHeader {
    let s = 6.0 * k as f64 * 0.1;
    let pose = pose_from_xyz_yaw(10.0, 20.0 + s, 1.8, 0.0);
    let t = pose.translation.vector;
    let q = pose.rotation.coords; // [x, y, z, w]
    SweepHeader {
        frame: FrameHeader {
            sequence: k,
            sweep_id: k,
            sensor_time_ns: 5_000_000_000 + k as i64 * 100_000_000,
            ingest_mono_ns: 1_000 + k as i64,
            publish_mono_ns: 0,
            flags: if k + 1 == FRAMES {
                FrameFlags::END_OF_LOG
            } else {
                0
            },
            reserved: 0,
        },
        world_from_sensor_translation_m: [t.x, t.y, t.z],
        world_from_sensor_rotation_xyzw: [q.x, q.y, q.z, q.w],
        points: 0,
        dropped_points: 0,
        sensor_height_m: 0.0,
        reserved: [0; 3],
    }
}

/// Removes the prefix's shared memory when dropped, also after a failed assertion.
struct Cleanup(TransportConfig);

impl Drop for Cleanup {
    fn drop(&mut self) {
        let _ = occ_transport::remove_graph_remnants(&self.0);
    }
}

#[test]
fn plans_every_forecast_with_its_lineage_and_exits_after_end_of_log() {
    let prefix = format!("occsc_stage_{}_", std::process::id());
    let config = TransportConfig::new(prefix.clone());
    let _cleanup = Cleanup(config.clone());
    let grid = Grid::profile(Profile::Cpu);
    let [t_out, l, w] = grid.forecast_shape();
    let cells = t_out * l * w;
    {
        let transport = Transport::new(&config, "scorer_test").unwrap();
        let sweeps = transport
            .publisher::<SweepHeader>(&sweep_spec("sweep", MAX_POINTS, HASH, 4))
            .unwrap();
        let forecasts = transport
            .publisher::<TensorHeader>(&tensor_spec(
                MessageType::Forecast,
                "forecast",
                &grid,
                HASH,
                4,
            ))
            .unwrap();
        let plans = transport
            .subscriber::<TensorHeader>(&tensor_spec(MessageType::Plan, "plan", &grid, HASH, 4))
            .unwrap();
        let stamps = transport
            .subscriber::<LineageStamp>(&stamps_spec("scorer", HASH))
            .unwrap();
        let mut watcher =
            StatusWatcher::new(&transport, "scorer", HASH, Arc::new(SystemMonotonicClock)).unwrap();

        let mut args = StageArgs::new(prefix.clone(), "scorer");
        args.graph_hash = HASH.to_string();
        args.heartbeat_ms = 50;
        let scorer_args = ScorerArgs {
            max_points: MAX_POINTS,
            candidates: Some(300),
            ..ScorerArgs::default()
        };
        let stop = Arc::new(AtomicBool::new(false));
        let stage = {
            let stop = Arc::clone(&stop);
            std::thread::spawn(move || run_stage_with::<ScorerStage>(args, scorer_args, stop))
        };
        if watcher.wait_ready(WAIT).unwrap().is_none() {
            stop.store(true, std::sync::atomic::Ordering::Release);
            let outcome = stage.join().unwrap();
            panic!("the scorer never became ready: {:?}", outcome.error);
        }

        for k in 0..FRAMES {
            let sweep = sweep_header(k);
            let send_sweep = || sweeps.publish_with(0, |h, _| *h = sweep).unwrap();
            // frame 3's sweep comes after its forecast: the latest pose stands in
            if k != 3 {
                send_sweep();
            }
            let frame = FrameHeader {
                sequence: k,
                publish_mono_ns: 0,
                ..sweep.frame
            };
            let header = TensorHeader::new(
                frame,
                DType::F32,
                &[2, t_out, l, w],
                grid.grid_from_sensor(),
            )
            .unwrap();
            let mut loan = forecasts.loan(2 * cells * size_of::<f32>()).unwrap();
            *loan.header_mut() = header;
            let payload = loan.payload_f32_mut().unwrap();
            let (logits, residual) = payload.split_at_mut(cells);
            logits.fill(-8.0);
            residual.fill(0.0);
            loan.send().unwrap();
            if k == 3 {
                send_sweep();
            }

            let plan = plans
                .receive_timeout(WAIT)
                .unwrap()
                .unwrap_or_else(|| panic!("no plan for frame {k}"));
            let h = *plan.header();
            assert_eq!(h.frame.sequence, k);
            assert_eq!(h.frame.sweep_id, k);
            assert_eq!(h.frame.sensor_time_ns, sweep.frame.sensor_time_ns);
            assert_eq!(h.frame.ingest_mono_ns, sweep.frame.ingest_mono_ns);
            assert_eq!(h.frame.flags, sweep.frame.flags);
            assert!(h.frame.publish_mono_ns > 0);
            assert_eq!(h.dtype(), Some(DType::F32));
            assert_eq!(h.dims(), &[t_out as u64, 3]);
            assert_eq!(h.grid_from_sensor, grid.grid_from_sensor());
            let rows = plan.payload_f32().unwrap();
            assert_eq!(rows.len(), t_out * 3);
            assert!(rows.iter().all(|v| v.is_finite()), "{rows:?}");
            // the present waypoint is the origin of the present sensor frame
            assert_eq!(&rows[..3], &[0.0, 0.0, 0.0]);
            drop(plan);

            // the runtime's lineage stamp of this step names the forecast (the primary input)
            let stamp = stamps
                .receive_timeout(WAIT)
                .unwrap()
                .unwrap_or_else(|| panic!("no stamp for frame {k}"));
            assert_eq!(stamp.header().frame.sweep_id, k);
            assert_eq!(stamp.header().frame.sequence, k, "the forecast's sequence");
        }

        let outcome = stage.join().unwrap();
        assert_eq!(outcome.exit, StageExit::Clean, "{:?}", outcome.error);
        // the END_OF_LOG step returns Done, which the runtime does not count as processed
        assert_eq!(outcome.stats.processed, FRAMES - 1);
        assert_eq!(outcome.stats.drops, 0);
        drop(watcher);
    }
    occ_transport::remove_graph_remnants(&config).unwrap();
    assert_eq!(shm_files(&prefix), Vec::<String>::new());
}

#[test]
fn a_missing_bank_is_a_configuration_error() {
    let prefix = format!("occsc_nobank_{}_", std::process::id());
    let config = TransportConfig::new(prefix.clone());
    {
        let _cleanup = Cleanup(config.clone());
        let mut args = StageArgs::new(prefix.clone(), "scorer");
        args.graph_hash = HASH.to_string();
        let scorer_args = ScorerArgs {
            bank: Some("/nonexistent/bank.json".into()),
            ..ScorerArgs::default()
        };
        let outcome =
            run_stage_with::<ScorerStage>(args, scorer_args, Arc::new(AtomicBool::new(false)));
        assert_eq!(outcome.exit, StageExit::Config, "{:?}", outcome.error);
        let text = outcome.error.map(|e| e.to_string()).unwrap_or_default();
        assert!(
            text.contains("--bank") && text.contains("/nonexistent/bank.json"),
            "{text}"
        );
    }
    assert_eq!(shm_files(&prefix), Vec::<String>::new());
}

#[test]
fn arguments_parse_with_the_documented_defaults() {
    use clap::Parser;
    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        scorer: ScorerArgs,
    }
    let cli = Cli::try_parse_from(["occ-scorer"]).unwrap();
    let d = ScorerArgs::default();
    assert_eq!(
        (
            &cli.scorer.profile,
            cli.scorer.max_points,
            cli.scorer.subscribers,
            &cli.scorer.forecast,
            &cli.scorer.sweep,
            &cli.scorer.plan,
            &cli.scorer.bank,
            cli.scorer.candidates,
            cli.scorer.seed,
            &cli.scorer.grad_cost,
            cli.scorer.queue_depth,
            cli.scorer.lead_sweeps
        ),
        (
            &d.profile,
            d.max_points,
            d.subscribers,
            &d.forecast,
            &d.sweep,
            &d.plan,
            &d.bank,
            d.candidates,
            d.seed,
            &d.grad_cost,
            d.queue_depth,
            d.lead_sweeps
        )
    );
    assert_eq!((d.grad_cost.as_deref(), d.queue_depth), (None, 2));
    let grid = Grid::profile(Profile::Cpu);
    assert_eq!(d.lead_sweeps(&grid), 30);
    assert_eq!(
        d.scorer_config(&grid).unwrap().pose_history,
        occ_scorer::POSE_HISTORY
    );
    let cli = Cli::try_parse_from([
        "occ-scorer",
        "--forecast",
        "f2",
        "--sweep",
        "s2",
        "--plan",
        "p2",
        "--candidates",
        "50",
        "--seed",
        "9",
        "--bank",
        "b.json",
        "--grad-cost",
        "g2",
        "--queue-depth",
        "32",
        "--lead-sweeps",
        "40",
        "--ego-box",
        "-1,1,-1.2,3.5",
        "--prior-weight",
        "4",
        "--occupancy-read",
        "footprint",
    ])
    .unwrap();
    assert_eq!(cli.scorer.grad_cost.as_deref(), Some("g2"));
    assert_eq!(cli.scorer.prior_weight, 4.0);
    assert_eq!(cli.scorer.occupancy_read, "footprint");
    // IL reads no occupancy whatever the reading; ours and FF read it where they are told
    assert_eq!(PlanCost::of("ours", "footprint"), PlanCost::Footprint);
    assert_eq!(PlanCost::of("ff", "footprint"), PlanCost::Footprint);
    assert_eq!(PlanCost::of("ours", "cell"), PlanCost::Heads);
    assert_eq!(PlanCost::of("il", "footprint"), PlanCost::Residual);
    let b = cli.scorer.ego_box.expect("--ego-box");
    assert_eq!((b.x_min_m, b.y_max_m), (-1.0, 3.5));
    let g = occ_stage::edges::stage_grid("cpu", Some(b)).unwrap();
    assert_eq!(g.config().ego_box, b);
    // a box without the sensor inside is a configuration error naming the flag
    let bad = "0.5,1,-1,1".parse::<occ_geom::EgoBox>();
    assert!(bad.is_err());
    let err = occ_stage::edges::stage_grid("cpu", Some(occ_geom::EgoBox { x_min_m: 0.5, ..b }))
        .unwrap_err()
        .to_string();
    assert!(err.contains("--ego-box"), "{err}");
    assert_eq!(cli.scorer.queue_depth, 32);
    assert_eq!(cli.scorer.lead_sweeps, Some(40));
    let train = ScorerArgs {
        bank: None,
        ..cli.scorer.clone()
    };
    assert_eq!(
        train.scorer_config(&grid).unwrap().pose_history,
        occ_scorer::POSE_HISTORY + 40
    );
    let zero = ScorerArgs {
        queue_depth: 0,
        ..ScorerArgs::default()
    };
    assert!(zero.scorer_config(&grid).is_err());
    assert_eq!(cli.scorer.forecast, "f2");
    assert_eq!(cli.scorer.sweep, "s2");
    assert_eq!(cli.scorer.plan, "p2");
    assert_eq!(cli.scorer.candidates, Some(50));
    assert_eq!(cli.scorer.seed, 9);
    assert_eq!(
        cli.scorer.bank.as_deref(),
        Some(std::path::Path::new("b.json"))
    );
}

/// Train mode: the test plays ingest (sweeps up to `lead` ahead of the forecasts) and the
/// forecaster (forecast k, then wait for its plan and its gradient). Forecasts 0..=3 have their
/// whole 3 s future in the log and get a gradient; forecast 1 arrives before its last future
/// sweep and waits for it (the plan still comes at once); forecasts 4.. reach past the
/// END_OF_LOG sweep (33) and get NO_GRADIENT.
#[test]
fn train_mode_sends_one_gradient_per_forecast_in_order() {
    const SWEEPS: u64 = 34;
    const LEAD: u64 = 30;
    const DEPTH: usize = LEAD as usize + 2;
    const LATE_FORECAST: u64 = 1;
    // a forecast flagged NOT_FORECAST although its future is in the log: no gradient
    const NOT_COMPUTED: u64 = 2;
    let prefix = format!("occsc_train_{}_", std::process::id());
    let config = TransportConfig::new(prefix.clone());
    let _cleanup = Cleanup(config.clone());
    let grid = Grid::profile(Profile::Cpu);
    let [t_out, l, w] = grid.forecast_shape();
    let cells = t_out * l * w;
    let sweep_of = |k: u64| SweepHeader {
        frame: FrameHeader {
            flags: if k + 1 == SWEEPS {
                FrameFlags::END_OF_LOG
            } else {
                0
            },
            ..sweep_header(k).frame
        },
        ..sweep_header(k)
    };
    {
        let transport = Transport::new(&config, "scorer_train_test").unwrap();
        let spec = |m: MessageType, name: &str| grid_edge_spec(m, name, &grid, HASH, 4, DEPTH);
        let sweeps = transport
            .publisher::<SweepHeader>(&sweep_spec_depth("sweep", MAX_POINTS, HASH, 4, DEPTH))
            .unwrap();
        let forecasts = transport
            .publisher::<TensorHeader>(&spec(MessageType::Forecast, "forecast"))
            .unwrap();
        let plans = transport
            .subscriber::<TensorHeader>(&spec(MessageType::Plan, "plan"))
            .unwrap();
        let grads = transport
            .subscriber::<TensorHeader>(&spec(MessageType::GradCost, "grad_cost"))
            .unwrap();
        let mut watcher =
            StatusWatcher::new(&transport, "scorer", HASH, Arc::new(SystemMonotonicClock)).unwrap();

        let mut args = StageArgs::new(prefix.clone(), "scorer");
        args.graph_hash = HASH.to_string();
        args.heartbeat_ms = 50;
        let scorer_args = ScorerArgs {
            max_points: MAX_POINTS,
            candidates: Some(300),
            grad_cost: Some("grad_cost".into()),
            queue_depth: DEPTH,
            // no prior: on the flat cost every candidate then ties with the expert, and the
            // margin makes each one off the expert's cells a violation (with the prior the
            // expert, which keeps its speed here, would be the plan and the loss 0)
            prior_weight: 0.0,
            ..ScorerArgs::default()
        };
        let stop = Arc::new(AtomicBool::new(false));
        let stage = {
            let stop = Arc::clone(&stop);
            std::thread::spawn(move || run_stage_with::<ScorerStage>(args, scorer_args, stop))
        };
        if watcher.wait_ready(WAIT).unwrap().is_none() {
            stop.store(true, std::sync::atomic::Ordering::Release);
            let outcome = stage.join().unwrap();
            panic!("the scorer never became ready: {:?}", outcome.error);
        }

        let mut sent = 0u64; // sweeps published so far
        let publish_sweeps_to = |last: u64, sent: &mut u64| {
            while *sent <= last.min(SWEEPS - 1) {
                let s = sweep_of(*sent);
                sweeps.publish_with(0, |h, _| *h = s).unwrap();
                *sent += 1;
            }
        };
        let mut real = 0;
        for k in 0..SWEEPS {
            // ingest runs `lead` sweeps ahead; the late forecast's last future sweep comes
            // after the forecast
            let late = k == LATE_FORECAST;
            publish_sweeps_to(k + LEAD - u64::from(late), &mut sent);
            // the last two, past the log's end, as the trainer sends them, and one more:
            // not computed, so neither planned on nor trained
            let not_forecast = k == NOT_COMPUTED || k + 2 >= SWEEPS;
            let mut frame = FrameHeader {
                sequence: k,
                publish_mono_ns: 0,
                ..sweep_of(k).frame
            };
            if not_forecast {
                frame.flags |= FrameFlags::NOT_FORECAST;
            }
            let header = TensorHeader::new(
                frame,
                DType::F32,
                &[2, t_out, l, w],
                grid.grid_from_sensor(),
            )
            .unwrap();
            let mut loan = forecasts.loan(2 * cells * size_of::<f32>()).unwrap();
            *loan.header_mut() = header;
            let payload = loan.payload_f32_mut().unwrap();
            let (logits, residual) = payload.split_at_mut(cells);
            logits.fill(-8.0);
            residual.fill(0.0);
            loan.send().unwrap();

            let plan = plans
                .receive_timeout(WAIT)
                .unwrap()
                .unwrap_or_else(|| panic!("no plan for frame {k}"));
            assert_eq!(plan.header().frame.sweep_id, k);
            assert_eq!(plan.header().frame.flags, frame.flags, "the plan's lineage");
            if not_forecast {
                assert!(
                    plan.payload_f32().unwrap().iter().all(|&v| v == 0.0),
                    "frame {k}: the hold plan"
                );
            }
            drop(plan);
            if late {
                // the gradient waits for sweep k + 30
                assert!(
                    grads
                        .receive_timeout(Duration::from_millis(300))
                        .unwrap()
                        .is_none(),
                    "a gradient before its expert's future"
                );
                publish_sweeps_to(k + LEAD, &mut sent);
            }
            let grad = grads
                .receive_timeout(WAIT)
                .unwrap()
                .unwrap_or_else(|| panic!("no gradient for frame {k}"));
            let h = *grad.header();
            assert_eq!(h.frame.sequence, k, "the gradient's own sequence");
            assert_eq!(h.frame.sweep_id, k);
            assert_eq!(h.frame.sensor_time_ns, frame.sensor_time_ns);
            assert_eq!(h.frame.ingest_mono_ns, frame.ingest_mono_ns);
            assert!(h.frame.publish_mono_ns > 0);
            assert_eq!(h.dtype(), Some(DType::F32));
            assert_eq!(h.dims(), &[t_out as u64, l as u64, w as u64]);
            assert_eq!(h.grid_from_sensor, grid.grid_from_sensor());
            let g = grad.payload_f32().unwrap();
            assert_eq!(g.len(), cells);
            let has_future = k + LEAD < SWEEPS;
            if has_future && !not_forecast {
                // a real gradient carries its loss in the header
                assert_eq!(
                    h.frame.flags & !FrameFlags::HAS_LOSS,
                    frame.flags,
                    "frame {k}"
                );
                assert!(h.frame.loss().is_some_and(f32::is_finite), "loss {k}");
                // a flat cost map: every candidate off the expert's cells violates the margin,
                // so +1 at the expert's cell and -1 at the maximiser's for horizons 1..
                assert_eq!(
                    g.iter().filter(|&&v| v == 1.0).count(),
                    t_out - 1,
                    "frame {k}"
                );
                assert_eq!(
                    g.iter().filter(|&&v| v == -1.0).count(),
                    t_out - 1,
                    "frame {k}"
                );
                assert_eq!(g.iter().filter(|&&v| v != 0.0).count(), 2 * (t_out - 1));
                real += 1;
            } else {
                assert_eq!(
                    h.frame.flags,
                    frame.flags | FrameFlags::NO_GRADIENT,
                    "frame {k}"
                );
                assert!(g.iter().all(|&v| v == 0.0));
            }
        }
        assert_eq!(real, SWEEPS - LEAD - 1);
        assert!(
            grads
                .receive_timeout(Duration::from_millis(100))
                .unwrap()
                .is_none(),
            "one gradient per forecast"
        );

        let outcome = stage.join().unwrap();
        assert_eq!(outcome.exit, StageExit::Clean, "{:?}", outcome.error);
        assert_eq!(outcome.stats.processed, SWEEPS - 1);
        assert_eq!(outcome.stats.drops, 0);
        drop(watcher);
    }
    occ_transport::remove_graph_remnants(&config).unwrap();
    assert_eq!(shm_files(&prefix), Vec::<String>::new());
}
