//! Behaviour of the stage runtime with a toy stage run as a real child process: the test
//! executable re-runs itself (`current_exe`) with `TOY_ARGS_ENV` set, and its `toy_child_entry`
//! test then becomes the stage. Every test uses its own prefix (with the process id); every
//! wait is bounded; nothing of a test's prefix stays in /dev/shm.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use occ_msg::{DType, FrameFlags, FrameHeader, TensorHeader};
use occ_stage::{
    EXIT_CONFIG, EXIT_FAILURE, Health, InputId, NOTIFY_SOCKET_ENV, SdNotify, Stage, StageArgs,
    StageContext, StageError, StageExit, StageState, StatusWatcher, Step, SystemMonotonicClock,
    run_stage_exit, run_stage_with, sd_notify,
};
use occ_transport::{Publisher, QosSpec, ServiceSpec, Subscriber, Transport, TransportConfig};

const TOY_ARGS_ENV: &str = "OCC_STAGE_TEST_TOY_ARGS";
const WAIT: Duration = Duration::from_secs(10);
const GRAPH_HASH: &str = "toygraph";

// ---------------------------------------------------------------- the toy stage

#[derive(Debug, clap::Args)]
struct ToyArgs {
    /// serve | hang | busy | count | notify | notify-unset | fail-init-config |
    /// fail-init-runtime
    #[arg(long, default_value = "serve")]
    mode: String,
    /// hang: steps before process stops returning; count: steps before Done.
    #[arg(long, default_value_t = 3)]
    steps: u64,
}

struct Toy {
    mode: String,
    steps: u64,
    done_after: u64,
    input: Subscriber<FrameHeader>,
    input_id: InputId,
    /// serve: a gradient edge, for the restart's lost-gradients message.
    grad: Option<Publisher<TensorHeader>>,
    grad_sequence: u64,
}

/// The toy's gradient edge.
fn grad_spec(node: &str) -> ServiceSpec {
    ServiceSpec::tensor(
        format!("{node}/grad"),
        DType::F32,
        &GRAD_DIMS.map(|d| d as u64),
        GRAPH_HASH,
        QosSpec::default(),
    )
}

const GRAD_DIMS: [usize; 2] = [2, 3];

fn input_spec(node: &str) -> ServiceSpec {
    let qos = QosSpec {
        buffer: 16,
        ..QosSpec::default()
    };
    ServiceSpec::tensor(format!("{node}/in"), DType::U8, &[0], GRAPH_HASH, qos)
}

impl Stage for Toy {
    type Args = ToyArgs;

    fn init(ctx: &mut StageContext, args: ToyArgs) -> Result<Self, StageError> {
        match args.mode.as_str() {
            "fail-init-config" => return Err(StageError::config("--mode", "asked to fail")),
            "fail-init-runtime" => return Err(StageError::runtime("toy init", "asked to fail")),
            "notify" => {
                if !sd_notify(SdNotify::Ready)? {
                    return Err(StageError::runtime("sd_notify", "NOTIFY_SOCKET is unset"));
                }
            }
            "notify-unset" => {
                if sd_notify(SdNotify::Ready)? {
                    return Err(StageError::runtime(
                        "sd_notify",
                        "sent without NOTIFY_SOCKET",
                    ));
                }
            }
            "serve" | "hang" | "busy" | "count" => {}
            other => return Err(StageError::config("--mode", format!("unknown {other:?}"))),
        }
        let input = ctx
            .transport()
            .subscriber::<FrameHeader>(&input_spec(ctx.node()))?;
        let input_id = ctx.input();
        let grad = if args.mode == "serve" {
            Some(
                ctx.transport()
                    .publisher::<TensorHeader>(&grad_spec(ctx.node()))?,
            )
        } else {
            None
        };
        Ok(Self {
            mode: args.mode,
            steps: 0,
            done_after: args.steps,
            input,
            input_id,
            grad,
            grad_sequence: 0,
        })
    }

    fn process(&mut self, ctx: &mut StageContext) -> Result<Step, StageError> {
        self.steps += 1;
        if let Some(grad) = &self.grad {
            // every step, as the critic and the scorer do: sent once at most
            ctx.send_lost_gradients_marker(grad, &GRAD_DIMS, &mut self.grad_sequence)?;
        }
        match self.mode.as_str() {
            "hang" if self.steps > self.done_after => {
                // stops heartbeating, but still honours a stop request
                while !ctx.stop_requested() {
                    std::thread::sleep(Duration::from_millis(20));
                }
                Ok(Step::Idle)
            }
            "busy" if self.steps > self.done_after => {
                // one computation 30 heartbeat periods long, then done
                ctx.busy(|| std::thread::sleep(Duration::from_millis(1500)))?;
                Ok(Step::Done)
            }
            "count" if self.steps > self.done_after => Ok(Step::Done),
            "count" => Ok(Step::Continue),
            _ => {
                match ctx.receive(&self.input, self.input_id, Duration::from_millis(50))? {
                    Some(_sample) => {
                        std::thread::sleep(Duration::from_millis(1)); // the "work"
                        Ok(Step::Continue)
                    }
                    None => Ok(Step::Idle),
                }
            }
        }
    }
}

/// Becomes the toy stage when the test executable is re-run as a child; a no-op otherwise.
#[test]
fn toy_child_entry() {
    let Ok(joined) = std::env::var(TOY_ARGS_ENV) else {
        return;
    };
    let args = std::iter::once("toy-stage".to_string())
        .chain(joined.split('\u{1f}').map(str::to_string))
        .collect::<Vec<_>>();
    let exit = run_stage_exit::<Toy>(args);
    std::process::exit(i32::from(exit.code()));
}

// ---------------------------------------------------------------- helpers

fn prefix(test: &str) -> String {
    format!("occst_{test}_{}_", std::process::id())
}

/// Cleans the prefix when dropped (after the transports and the child), then checks that
/// nothing of it is left in /dev/shm.
struct Graph {
    config: TransportConfig,
    _logs: tempfile::TempDir,
    log_path: PathBuf,
}

impl Graph {
    fn new(test: &str) -> Self {
        let logs = tempfile::tempdir().unwrap();
        let log_path = logs.path().join("child.log");
        Self {
            config: TransportConfig::new(prefix(test)),
            _logs: logs,
            log_path,
        }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log_path).unwrap_or_default()
    }

    fn spawn(&self, node: &str, extra: &[&str]) -> Child {
        self.spawn_with_notify(node, extra, None)
    }

    /// Spawn the toy with `$NOTIFY_SOCKET` set to `notify_socket`, or removed when `None`.
    fn spawn_with_notify(
        &self,
        node: &str,
        extra: &[&str],
        notify_socket: Option<&std::path::Path>,
    ) -> Child {
        let mut args = vec![
            "--prefix".to_string(),
            self.config.prefix.clone(),
            "--node".to_string(),
            node.to_string(),
            "--graph-hash".to_string(),
            GRAPH_HASH.to_string(),
            "--heartbeat-ms".to_string(),
            "50".to_string(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        let stderr = std::fs::File::create(&self.log_path).unwrap();
        let mut command = Command::new(std::env::current_exe().unwrap());
        match notify_socket {
            Some(path) => command.env(NOTIFY_SOCKET_ENV, path),
            None => command.env_remove(NOTIFY_SOCKET_ENV),
        };
        command
            .args([
                "toy_child_entry",
                "--exact",
                "--nocapture",
                "--test-threads=1",
            ])
            .env(TOY_ARGS_ENV, args.join("\u{1f}"))
            .env("RUST_LOG", "debug")
            .stdout(Stdio::null())
            .stderr(stderr)
            .spawn()
            .unwrap()
    }

    fn transport(&self, name: &str) -> Transport {
        Transport::new(&self.config, name).unwrap()
    }

    fn watcher(&self, transport: &Transport, node: &str) -> StatusWatcher {
        StatusWatcher::new(transport, node, GRAPH_HASH, Arc::new(SystemMonotonicClock)).unwrap()
    }

    fn shm_remnants(&self) -> Vec<String> {
        std::fs::read_dir("/dev/shm")
            .map(|dir| {
                dir.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.contains(&self.config.prefix))
                    .collect()
            })
            .unwrap_or_default()
    }

    /// Remove the prefix's remnants and assert that /dev/shm holds nothing of it.
    fn finish(self) {
        occ_transport::remove_graph_remnants(&self.config).unwrap();
        let left = self.shm_remnants();
        assert!(left.is_empty(), "left in /dev/shm: {left:?}");
    }
}

fn terminate(child: &Child) {
    let pid = libc::pid_t::try_from(child.id()).unwrap();
    // SAFETY: kill(2) with a pid we spawned and have not yet reaped, so it names our child.
    let rc = unsafe { libc::kill(pid, libc::SIGTERM) };
    assert_eq!(rc, 0);
}

/// Wait (bounded) for the child to exit; kill it and fail if it does not.
fn wait_exit(child: &mut Child, graph: &Graph) -> i32 {
    let watch = occ_clock::Stopwatch::start();
    while watch.elapsed() < WAIT {
        if let Some(status) = child.try_wait().unwrap() {
            return status
                .code()
                .unwrap_or_else(|| panic!("killed by a signal: {status:?}\n{}", graph.log()));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
    panic!("the stage did not exit within {WAIT:?}\n{}", graph.log());
}

// ---------------------------------------------------------------- tests

#[test]
fn becomes_ready_heartbeats_and_stops_cleanly_on_sigterm() {
    let graph = Graph::new("ready");
    let transport = graph.transport("watcher");
    let mut watcher = graph.watcher(&transport, "toy");
    let mut child = graph.spawn("toy", &[]);

    let ready = watcher.wait_ready(WAIT).unwrap();
    let ready = ready.unwrap_or_else(|| panic!("never ready\n{}", graph.log()));
    assert_eq!(ready.node_name(), "toy");
    assert_eq!(ready.pid, child.id());
    assert_eq!(ready.heartbeat_period_ns, 50_000_000);

    // heartbeats: strictly increasing sequences while running
    let mut last = ready.sequence();
    for _ in 0..3 {
        let next = watcher
            .wait_for(WAIT, |s| s.sequence() > last)
            .unwrap()
            .unwrap_or_else(|| panic!("no heartbeat after {last}\n{}", graph.log()));
        assert_eq!(next.state(), Some(StageState::Running));
        assert!(next.idle_steps > 0, "an idle stage counts idle steps");
        last = next.sequence();
    }
    assert!(matches!(
        watcher.check(1_000_000_000).unwrap(),
        Health::Alive { .. }
    ));

    terminate(&child);
    assert_eq!(wait_exit(&mut child, &graph), 0, "{}", graph.log());
    drop(watcher);
    drop(transport);
    graph.finish();
}

#[test]
fn config_error_in_init_exits_with_ex_config_and_runtime_error_with_one() {
    let graph = Graph::new("init");
    let mut child = graph.spawn("toy", &["--mode", "fail-init-config"]);
    assert_eq!(wait_exit(&mut child, &graph), i32::from(EXIT_CONFIG));
    assert!(graph.log().contains("asked to fail"), "{}", graph.log());

    let mut child = graph.spawn("toy", &["--mode", "fail-init-runtime"]);
    assert_eq!(wait_exit(&mut child, &graph), i32::from(EXIT_FAILURE));
    graph.finish();
}

#[test]
fn bad_arguments_are_configuration_errors() {
    let graph = Graph::new("args");
    let mut child = graph.spawn("toy", &["--clock", "sundial"]);
    assert_eq!(wait_exit(&mut child, &graph), i32::from(EXIT_CONFIG));
    let mut child = graph.spawn("toy", &["--heartbeat-ms", "0"]);
    assert_eq!(wait_exit(&mut child, &graph), i32::from(EXIT_CONFIG));
    let mut child = graph.spawn("a/b", &[]);
    assert_eq!(wait_exit(&mut child, &graph), i32::from(EXIT_CONFIG));
    graph.finish();
}

/// A toy stage started with `args`, ready, with a driver's publisher on its input. Fields
/// are dropped in order: the publisher and the watcher before the transport that made them.
struct DrivenToy {
    publisher: occ_transport::Publisher<FrameHeader>,
    watcher: StatusWatcher,
    child: Child,
    transport: Transport,
}

fn drive_toy(graph: &Graph, args: &[&str]) -> DrivenToy {
    let transport = graph.transport("driver");
    let mut watcher = graph.watcher(&transport, "toy");
    let child = graph.spawn("toy", args);
    watcher
        .wait_ready(WAIT)
        .unwrap()
        .unwrap_or_else(|| panic!("never ready\n{}", graph.log()));
    let publisher = transport
        .publisher::<FrameHeader>(&input_spec("toy"))
        .unwrap();
    DrivenToy {
        publisher,
        watcher,
        child,
        transport,
    }
}

impl DrivenToy {
    /// SIGTERM, a clean exit, and the graph's clean-up.
    fn finish(mut self, graph: Graph) {
        terminate(&self.child);
        assert_eq!(wait_exit(&mut self.child, &graph), 0, "{}", graph.log());
        drop(self.publisher);
        drop(self.watcher);
        drop(self.transport);
        graph.finish();
    }
}

#[test]
fn statistics_count_processed_inputs_and_sequence_gap_drops() {
    let graph = Graph::new("stats");
    let mut toy = drive_toy(&graph, &["--clock", "log"]);
    let clock = SystemMonotonicClock;
    let sequences = [0u64, 1, 2, 5, 6, 7];
    for (i, &seq) in sequences.iter().enumerate() {
        let last = i + 1 == sequences.len();
        toy.publisher
            .publish_with(0, |h, _| {
                h.sequence = seq;
                // every frame of a graph derives from its own sweep (a repeated id is skipped)
                h.sweep_id = seq;
                h.sensor_time_ns = 1_000 + seq as i64;
                h.publish_mono_ns = occ_clock::Clock::now_ns(&clock);
                h.flags = if last { FrameFlags::END_OF_LOG } else { 0 };
            })
            .unwrap();
    }
    let status = toy
        .watcher
        .wait_for(WAIT, |s| s.processed >= sequences.len() as u64)
        .unwrap()
        .unwrap_or_else(|| panic!("not all processed\n{}", graph.log()));
    assert_eq!(status.processed, 6);
    assert_eq!(status.inputs, 6);
    assert_eq!(status.drops, 2, "sequences 3 and 4 were never sent");
    assert!(status.processing_max_ns >= status.processing_p99_ns);
    assert!(status.processing_p99_ns >= status.processing_p50_ns);
    assert!(status.processing_p50_ns > 0);
    assert!(status.queue_wait_max_ns >= status.queue_wait_p50_ns);
    assert_eq!(status.clock_ns, 1_007, "the log clock follows the inputs");

    toy.finish(graph);
}

#[test]
fn a_restarted_stage_skips_the_inputs_it_finished_and_a_repeat_of_the_newest() {
    let graph = Graph::new("resume");
    // the previous process of this node finished sweeps up to 3
    let mut toy = drive_toy(&graph, &["--resume-after-sweep", "3"]);
    // 2 and 3 again (a producer's history), 4 and 5 new, 5 once more (a repeat)
    let sweeps = [2u64, 3, 4, 5, 5];
    for (seq, &sweep_id) in sweeps.iter().enumerate() {
        toy.publisher
            .publish_with(0, |h, _| {
                h.sequence = seq as u64;
                h.sweep_id = sweep_id;
            })
            .unwrap();
        // one at a time: the queue is two deep
        std::thread::sleep(Duration::from_millis(30));
    }
    let status = toy
        .watcher
        .wait_for(WAIT, |s| s.processed + s.discarded >= sweeps.len() as u64)
        .unwrap()
        .unwrap_or_else(|| panic!("not all taken\n{}", graph.log()));
    assert_eq!(status.processed, 2, "sweeps 4 and 5");
    assert_eq!(status.discarded, 3, "sweeps 2 and 3, and 5 again");
    assert!(
        graph
            .log()
            .contains("a primary input already done came again"),
        "{}",
        graph.log()
    );
    toy.finish(graph);
}

/// What the toy sent on its gradient edge by the time it took one input.
fn lost_gradients_markers(resume: &[&str]) -> Vec<TensorHeader> {
    let graph = Graph::new(if resume.is_empty() { "first" } else { "again" });
    // subscribed before the toy starts: its first send reaches this queue
    let listener = graph.transport("listener");
    let grad = listener
        .subscriber::<TensorHeader>(&grad_spec("toy"))
        .unwrap();
    let mut toy = drive_toy(&graph, resume);
    toy.publisher
        .publish_with(0, |h, _| h.sweep_id = 10)
        .unwrap();
    toy.watcher
        .wait_for(WAIT, |s| s.processed >= 1)
        .unwrap()
        .unwrap_or_else(|| panic!("never took its input\n{}", graph.log()));
    let mut got = Vec::new();
    while let Some(sample) = grad.try_receive().unwrap() {
        assert!(sample.payload_f32().unwrap().iter().all(|&v| v == 0.0));
        assert_eq!(sample.payload_f32().unwrap().len(), 6);
        got.push(*sample.header());
    }
    drop(grad);
    drop(listener);
    toy.finish(graph);
    got
}

#[test]
fn a_restarted_stage_tells_its_gradient_edge_what_its_predecessor_finished() {
    let markers = lost_gradients_markers(&["--resume-after-sweep", "3"]);
    assert_eq!(markers.len(), 1, "one message, before anything else");
    let frame = markers[0].frame;
    assert_eq!(frame.sweep_id, 3, "the predecessor's last finished input");
    assert_eq!(
        frame.flags,
        FrameFlags::LOST_THROUGH | FrameFlags::NO_GRADIENT
    );
    // a first start has lost nothing and says nothing
    assert!(lost_gradients_markers(&[]).is_empty());
}

#[test]
fn a_stage_that_stops_heartbeating_misses_its_deadline() {
    let graph = Graph::new("hang");
    let transport = graph.transport("watcher");
    let mut watcher = graph.watcher(&transport, "toy");
    let mut child = graph.spawn("toy", &["--mode", "hang", "--steps", "3"]);
    watcher
        .wait_ready(WAIT)
        .unwrap()
        .unwrap_or_else(|| panic!("never ready\n{}", graph.log()));

    let deadline_ns = 300_000_000; // six heartbeat periods
    let watch = occ_clock::Stopwatch::start();
    let missed = loop {
        match watcher.check(deadline_ns).unwrap() {
            Health::Missed { age_ns } => break age_ns,
            Health::Exited { state } => panic!("exited in {state:?}\n{}", graph.log()),
            Health::Awaiting { .. } | Health::Alive { .. } => {}
        }
        assert!(
            watch.elapsed() < WAIT,
            "no missed deadline\n{}",
            graph.log()
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(missed > deadline_ns);
    assert!(child.try_wait().unwrap().is_none(), "hung, not dead");

    // the hung process still honours SIGTERM
    terminate(&child);
    assert_eq!(wait_exit(&mut child, &graph), 0, "{}", graph.log());
    drop(watcher);
    drop(transport);
    graph.finish();
}

#[test]
fn a_busy_computation_keeps_heartbeating() {
    let graph = Graph::new("busy");
    let transport = graph.transport("watcher");
    let mut watcher = graph.watcher(&transport, "toy");
    let mut child = graph.spawn("toy", &["--mode", "busy", "--steps", "3"]);
    watcher
        .wait_ready(WAIT)
        .unwrap()
        .unwrap_or_else(|| panic!("never ready\n{}", graph.log()));
    let deadline_ns = 300_000_000; // six heartbeat periods; the computation takes 30
    let watch = occ_clock::Stopwatch::start();
    let mut alive_checks = 0;
    let state = loop {
        match watcher.check(deadline_ns).unwrap() {
            Health::Missed { age_ns } => panic!("missed, {age_ns} ns\n{}", graph.log()),
            Health::Exited { state } => break state,
            Health::Alive { .. } => alive_checks += 1,
            Health::Awaiting { .. } => {}
        }
        assert!(watch.elapsed() < WAIT, "never done\n{}", graph.log());
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(state, StageState::Stopped, "{}", graph.log());
    assert!(alive_checks > 30, "{alive_checks} checks while busy");
    assert_eq!(wait_exit(&mut child, &graph), 0, "{}", graph.log());
    drop(watcher);
    drop(transport);
    graph.finish();
}

#[test]
fn in_process_run_ends_on_done_and_returns_its_statistics() {
    let graph = Graph::new("inproc");
    let mut args = StageArgs::new(graph.config.prefix.clone(), "counter");
    args.graph_hash = GRAPH_HASH.to_string();
    let toy_args = ToyArgs {
        mode: "count".to_string(),
        steps: 5,
    };
    let outcome = run_stage_with::<Toy>(args, toy_args, Arc::new(AtomicBool::new(false)));
    assert_eq!(outcome.exit, StageExit::Clean, "{:?}", outcome.error);
    assert_eq!(outcome.stats.processed, 5);
    assert_eq!(outcome.stats.drops, 0);
    graph.finish();
}

#[test]
fn in_process_config_error_is_classified() {
    let graph = Graph::new("inproc_cfg");
    let args = StageArgs::new(graph.config.prefix.clone(), "cfg");
    let toy_args = ToyArgs {
        mode: "fail-init-config".to_string(),
        steps: 0,
    };
    let outcome = run_stage_with::<Toy>(args, toy_args, Arc::new(AtomicBool::new(false)));
    assert_eq!(outcome.exit, StageExit::Config);
    assert!(!outcome.exit.is_restartable());
    assert!(matches!(outcome.error, Some(StageError::Config { .. })));
    graph.finish();
}

#[test]
fn sd_notify_reaches_the_socket_in_notify_socket_and_is_a_no_op_without_it() {
    let graph = Graph::new("notify");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("notify.sock");
    let socket = std::os::unix::net::UnixDatagram::bind(&path).unwrap();
    socket.set_read_timeout(Some(WAIT)).unwrap();

    let mut child = graph.spawn_with_notify("toy", &["--mode", "notify"], Some(&path));
    let mut buf = [0u8; 64];
    let n = socket
        .recv(&mut buf)
        .unwrap_or_else(|e| panic!("no notification: {e}\n{}", graph.log()));
    assert_eq!(&buf[..n], b"READY=1");
    terminate(&child);
    assert_eq!(wait_exit(&mut child, &graph), 0, "{}", graph.log());

    // without NOTIFY_SOCKET, sd_notify reports that it sent nothing and init goes on
    let transport = graph.transport("watcher");
    let mut watcher = graph.watcher(&transport, "quiet");
    let mut child = graph.spawn_with_notify("quiet", &["--mode", "notify-unset"], None);
    watcher
        .wait_ready(WAIT)
        .unwrap()
        .unwrap_or_else(|| panic!("never ready\n{}", graph.log()));
    terminate(&child);
    assert_eq!(wait_exit(&mut child, &graph), 0, "{}", graph.log());
    drop(watcher);
    drop(transport);
    graph.finish();
}
