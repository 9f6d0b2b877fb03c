//! The recorder stage in-process (`run_stage_with` on a thread, its own transport prefix): this
//! test publishes the four inputs in lock-step with the recorder's lineage stamps, ends the log,
//! and reads the finished recording back.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use occ_geom::{Grid, Profile};
use occ_graph::MessageType;
use occ_msg::{DType, FrameFlags, FrameHeader, TensorHeader};
use occ_recorder::{
    ForecastMetrics, GRAPH_METADATA, PlanLatency, RecorderArgs, RecorderStage, TOPIC_COST,
    TOPIC_FREESPACE, TOPIC_LATENCY, TOPIC_METRICS, TOPIC_OCCUPANCY, TOPIC_PLAN, edge_spec,
};
use occ_stage::edges::DEFAULT_EDGE_SUBSCRIBERS;
use occ_stage::{
    LineageStamp, StageArgs, StageExit, StageOutcome, StageState, StatusWatcher,
    SystemMonotonicClock, run_stage_with, stamps_spec,
};
use occ_transport::{Publisher, Subscriber, Transport, TransportConfig};
use prost::Message as _;

const HASH: &str = "rectest";
const NODE: &str = "recorder";
const WAIT: Duration = Duration::from_secs(10);
const SWEEPS: u64 = 4;

const GRAPH_TOML: &str = r#"[graph]
name = "rec_test"
mode = "run"
grid = "cpu"

[[node]]
name = "ingest"
kind = "ingest"
outputs = [{ service = "sweep", message = "sweep" }]
"#;

fn prefix(test: &str) -> String {
    format!("occrec_{test}_{}_", std::process::id())
}

fn frame(sweep: u64, flags: u32) -> FrameHeader {
    FrameHeader {
        sequence: sweep,
        sweep_id: sweep,
        sensor_time_ns: 2_000_000_000 + sweep as i64 * 100_000_000,
        ingest_mono_ns: 1_000_000 * (sweep as i64 + 1),
        publish_mono_ns: 1_000_000 * (sweep as i64 + 1) + 40_000_000,
        flags,
        reserved: 0,
    }
}

fn publish(
    publisher: &Publisher<TensorHeader>,
    grid: &Grid,
    frame: FrameHeader,
    dtype: DType,
    shape: &[usize],
    bytes: &[u8],
) {
    publisher
        .publish_with(bytes.len(), |h, payload| {
            *h = TensorHeader::new(frame, dtype, shape, grid.grid_from_sensor()).unwrap();
            payload.copy_from_slice(bytes);
        })
        .unwrap();
}

fn f32_bytes(values: impl Iterator<Item = f32>) -> Vec<u8> {
    values.flat_map(f32::to_le_bytes).collect()
}

struct Feeder {
    grid: Grid,
    forecast: Publisher<TensorHeader>,
    freespace: Publisher<TensorHeader>,
    plan: Publisher<TensorHeader>,
    metrics: Publisher<TensorHeader>,
    stamps: Subscriber<LineageStamp>,
}

impl Feeder {
    fn new(transport: &Transport, grid: &Grid) -> Self {
        let open = |m: MessageType| {
            transport
                .publisher::<TensorHeader>(&edge_spec(
                    m,
                    m.name(),
                    grid,
                    HASH,
                    DEFAULT_EDGE_SUBSCRIBERS,
                ))
                .unwrap()
        };
        Self {
            grid: grid.clone(),
            forecast: open(MessageType::Forecast),
            freespace: open(MessageType::Freespace),
            plan: open(MessageType::Plan),
            metrics: open(MessageType::Metrics),
            stamps: transport
                .subscriber::<LineageStamp>(&stamps_spec(NODE, HASH))
                .unwrap(),
        }
    }

    /// One sweep: plan, freespace and metrics first (the plan before its forecast, to test the
    /// latency join), then the forecast; returns when the recorder stamped the forecast.
    fn sweep(&self, sweep: u64, last: bool) -> bool {
        let g = &self.grid;
        let [t, l, w] = g.forecast_shape();
        let flags = if last { FrameFlags::END_OF_LOG } else { 0 };
        let plan = f32_bytes((0..t).flat_map(|k| [0.0, 2.0 * k as f32, 0.0]));
        publish(
            &self.plan,
            g,
            frame(sweep, flags),
            DType::F32,
            &[t, 3],
            &plan,
        );
        if !last {
            let fs: Vec<u8> = (0..t * l * w).map(|i| ((i % 3) as i8 - 1) as u8).collect();
            publish(
                &self.freespace,
                g,
                frame(sweep, 0),
                DType::I8,
                &[t, l, w],
                &fs,
            );
            let cols = occ_graph::METRICS_VALUES_PER_HORIZON;
            let m = f32_bytes((0..t * cols).map(|i| i as f32 * 0.01 + sweep as f32));
            publish(
                &self.metrics,
                g,
                frame(sweep, 0),
                DType::F32,
                &[t, cols],
                &m,
            );
        }
        let n = 2 * t * l * w;
        let values = f32_bytes((0..n).map(|i| ((i % 17) as f32 - 8.0) * 0.5 + sweep as f32));
        publish(
            &self.forecast,
            g,
            frame(sweep, flags),
            DType::F32,
            &[2, t, l, w],
            &values,
        );
        self.await_stamp(sweep)
    }

    fn await_stamp(&self, sweep: u64) -> bool {
        let step = Duration::from_millis(50);
        for _ in 0..200 {
            if let Some(s) = self.stamps.receive_timeout(step).unwrap()
                && s.header().frame.sweep_id == sweep
            {
                return true;
            }
        }
        false
    }

    fn summary(&self, sweep: u64) {
        let t = self.grid.horizons();
        let cols = occ_graph::METRICS_VALUES_PER_HORIZON;
        let m = f32_bytes((0..t * cols).map(|i| 0.5 + i as f32 * 0.001));
        publish(
            &self.metrics,
            &self.grid,
            frame(sweep, FrameFlags::END_OF_LOG),
            DType::F32,
            &[t, cols],
            &m,
        );
    }
}

fn join_within(handle: JoinHandle<StageOutcome>, stop: &AtomicBool) -> StageOutcome {
    for _ in 0..400 {
        if handle.is_finished() {
            return handle.join().unwrap();
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    stop.store(true, Ordering::Release);
    let outcome = handle.join().unwrap();
    panic!("the recorder did not finish by itself: {outcome:?}");
}

/// A recorder on its own thread and prefix, and the test's side of its edges.
struct Rig {
    config: TransportConfig,
    transport: Option<Transport>,
    feeder: Option<Feeder>,
    handle: Option<JoinHandle<StageOutcome>>,
    stop: Arc<AtomicBool>,
}

impl Rig {
    fn start(test: &str, rec_args: RecorderArgs) -> Rig {
        let config = TransportConfig::new(prefix(test));
        let grid = Grid::profile(Profile::Cpu);
        let transport = Transport::new(&config, "feeder").unwrap();
        let feeder = Feeder::new(&transport, &grid);
        let mut watcher =
            StatusWatcher::new(&transport, NODE, HASH, Arc::new(SystemMonotonicClock)).unwrap();
        let mut args = StageArgs::new(config.prefix.clone(), NODE);
        args.graph_hash = HASH.to_string();
        args.heartbeat_ms = 50;
        let stop = Arc::new(AtomicBool::new(false));
        let stage_stop = stop.clone();
        let handle =
            std::thread::spawn(move || run_stage_with::<RecorderStage>(args, rec_args, stage_stop));
        let ready = watcher.wait_for(WAIT, |s| s.state() == Some(StageState::Ready));
        if ready.unwrap().is_none() {
            stop.store(true, Ordering::Release);
            let outcome = handle.join().unwrap();
            drop((feeder, watcher, transport));
            let _ = occ_transport::remove_graph_remnants(&config);
            panic!("recorder not ready: {outcome:?}");
        }
        Rig {
            config,
            transport: Some(transport),
            feeder: Some(feeder),
            handle: Some(handle),
            stop,
        }
    }

    fn feeder(&self) -> &Feeder {
        self.feeder.as_ref().unwrap()
    }

    fn sweeps(&self, n: u64, end: bool) {
        for s in 0..n {
            if !self.feeder().sweep(s, end && s + 1 == n) {
                self.stop.store(true, Ordering::Release);
                let outcome = self.handle.as_ref().map(|h| h.is_finished());
                panic!("no stamp of sweep {s} within 10 s (recorder finished: {outcome:?})");
            }
        }
    }

    /// Waits for the recorder to finish by itself (or stops it first when `stop`).
    fn finish(mut self, stop: bool) -> StageOutcome {
        if stop {
            self.stop.store(true, Ordering::Release);
        }
        join_within(self.handle.take().unwrap(), &self.stop)
    }
}

impl Drop for Rig {
    /// Stops a recorder still running (a failed test), then removes the prefix's shared memory.
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(handle) = self.handle.take() {
            let _ = handle.join();
        }
        drop(self.feeder.take());
        drop(self.transport.take());
        let _ = occ_transport::remove_graph_remnants(&self.config);
    }
}

/// Messages per topic: (log time, data).
type PerTopic = BTreeMap<String, Vec<(u64, Vec<u8>)>>;

fn read_topics(path: &std::path::Path) -> (Vec<u8>, PerTopic) {
    let bytes = std::fs::read(path).unwrap();
    let mut per_topic = PerTopic::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        assert_eq!(m.log_time, m.publish_time);
        per_topic
            .entry(m.channel.topic.clone())
            .or_default()
            .push((m.log_time, m.data.into_owned()));
    }
    (bytes, per_topic)
}

#[test]
fn the_recorder_stage_records_its_inputs_and_finishes_at_end_of_log() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("recordings/run.mcap");
    let graph_file = dir.path().join("graph.toml");
    std::fs::write(&graph_file, GRAPH_TOML).unwrap();
    let mut rec_args = RecorderArgs::new(&out);
    rec_args.graph_file = Some(graph_file.clone());
    let rig = Rig::start("eol", rec_args);
    rig.sweeps(SWEEPS, true);
    // the critic's run summary ends the metrics
    rig.feeder().summary(SWEEPS - 1);
    let outcome = rig.finish(false);
    assert_eq!(outcome.exit, StageExit::Clean, "{:?}", outcome.error);
    assert_eq!(outcome.stats.drops, 0);
    assert!(outcome.stats.processed >= SWEEPS, "{:?}", outcome.stats);

    let (bytes, per_topic) = read_topics(&out);
    let count = |t: &str| per_topic.get(t).map_or(0, Vec::len);
    assert_eq!(count(TOPIC_OCCUPANCY), SWEEPS as usize);
    // --cost-every 10 by default: sweep 0 only
    assert_eq!(count(TOPIC_COST), 1);
    assert_eq!(count(TOPIC_PLAN), SWEEPS as usize);
    assert_eq!(count(TOPIC_FREESPACE), SWEEPS as usize - 1);
    assert_eq!(count(TOPIC_METRICS), SWEEPS as usize);
    assert_eq!(count(TOPIC_LATENCY), SWEEPS as usize);
    // every topic in sweep order, at log time
    for msgs in per_topic.values() {
        assert!(msgs.windows(2).all(|w| w[0].0 < w[1].0));
    }
    let metrics: Vec<ForecastMetrics> = per_topic[TOPIC_METRICS]
        .iter()
        .map(|m| ForecastMetrics::decode(m.1.as_slice()).unwrap())
        .collect();
    assert!(metrics.last().unwrap().summary);
    assert_eq!(metrics.iter().filter(|m| m.summary).count(), 1);
    // every horizon carries its F1 curve, after the four metrics of its row
    let first = &metrics[0].horizons[0];
    assert_eq!(first.f1_curve.len(), occ_graph::METRICS_F1_CURVE_POINTS);
    assert!(
        (first.f1_curve[0] - (first.bce + 0.04)).abs() < 1e-6,
        "{first:?}"
    );
    // each plan met its forecast: both latencies known (40 ms by construction)
    for m in &per_topic[TOPIC_LATENCY] {
        let l = PlanLatency::decode(m.1.as_slice()).unwrap();
        assert!((l.sweep_to_plan_ms - 40.0).abs() < 1e-9, "{l:?}");
        assert!((l.sweep_to_forecast_ms - 40.0).abs() < 1e-9, "{l:?}");
    }
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let graph = summary
        .metadata_indexes
        .iter()
        .map(|i| mcap::read::metadata(&bytes, i).unwrap())
        .find(|m| m.name == GRAPH_METADATA)
        .unwrap();
    assert_eq!(graph.metadata["text"], GRAPH_TOML);
    assert_eq!(graph.metadata["profile"], "cpu");
    assert_eq!(graph.metadata["graph_hash"], HASH);
}

#[test]
fn a_stop_request_before_the_end_still_finalizes_the_recording() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("stopped.mcap");
    let mut rec_args = RecorderArgs::new(&out);
    // occupancy and freespace of sweeps 0 and 2, cost of every sweep
    rec_args.grids_every = 2;
    rec_args.cost_every = 1;
    let rig = Rig::start("stop", rec_args);
    rig.sweeps(3, false);
    let outcome = rig.finish(true);
    assert_eq!(outcome.exit, StageExit::Clean, "{:?}", outcome.error);
    let (_, per_topic) = read_topics(&out);
    let sweeps = |topic: &str| -> Vec<u64> {
        per_topic.get(topic).map_or(Vec::new(), |m| {
            m.iter()
                .map(|(t, _)| (t - 2_000_000_000) / 100_000_000)
                .collect()
        })
    };
    assert_eq!(sweeps(TOPIC_OCCUPANCY), [0, 2]);
    assert_eq!(sweeps(TOPIC_FREESPACE), [0, 2]);
    assert_eq!(sweeps(TOPIC_COST), [0, 1, 2]);
    assert_eq!(sweeps(TOPIC_PLAN), [0, 1, 2]);
    assert_eq!(sweeps(TOPIC_METRICS), [0, 1, 2]);
    assert_eq!(sweeps(TOPIC_LATENCY), [0, 1, 2]);
}

#[test]
fn without_the_critics_summary_the_recorder_finishes_after_the_grace() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("grace.mcap");
    let mut rec_args = RecorderArgs::new(&out);
    rec_args.end_grace_ms = 300;
    let rig = Rig::start("grace", rec_args);
    rig.sweeps(2, true);
    let outcome = rig.finish(false);
    assert_eq!(outcome.exit, StageExit::Clean, "{:?}", outcome.error);
    let (_, per_topic) = read_topics(&out);
    assert_eq!(per_topic[TOPIC_OCCUPANCY].len(), 2);
    assert_eq!(per_topic[TOPIC_METRICS].len(), 1);
}
