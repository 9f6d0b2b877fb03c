//! The supervisor: start in order, watch, restart, stop, reap, clean up.

use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use occ_clock::Clock;
use occ_graph::{Graph, Mode, Node, Restart};
use occ_stage::{
    ClockMode, EXIT_CONFIG, Health, LineageStamp, SdNotify, StageState, StageStatus, StatusWatcher,
    sd_notify, stamps_spec,
};
use occ_telemetry::{
    ChainSpec, LatencyRecorder, LatencyReport, LatencySeries, RecorderConfig, Stamp,
};
use occ_transport::{
    ServiceSpec, Subscriber, Transport, TransportConfig, cleanup_dead_nodes, remove_graph_remnants,
};

use crate::error::{FailureReason, SuperviseError};
use crate::resolve::BinaryResolver;
use crate::spawner::Spawner;

const NS_PER_MS: i64 = 1_000_000;
/// Poll period while waiting for a process to exit during a stop.
const REAP_POLL: Duration = Duration::from_millis(10);
/// Slice of a blocking ready wait between checks that the process is still alive.
const READY_SLICE: Duration = Duration::from_millis(50);

/// How a stage process ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExitInfo {
    /// Exited with this code.
    Code(i32),
    /// Killed by this signal.
    Signal(i32),
}

impl ExitInfo {
    fn of(status: ExitStatus) -> Self {
        match (status.code(), status.signal()) {
            (Some(code), _) => Self::Code(code),
            (None, Some(sig)) => Self::Signal(sig),
            (None, None) => Self::Code(-1),
        }
    }

    /// Whether this is a clean exit (code 0).
    pub fn is_clean(self) -> bool {
        self == Self::Code(0)
    }

    /// Whether this is a configuration error (code 78).
    pub fn is_config_error(self) -> bool {
        self == Self::Code(i32::from(EXIT_CONFIG))
    }
}

impl std::fmt::Display for ExitInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Code(c) => write!(f, "exit code {c}"),
            Self::Signal(s) => write!(f, "killed by signal {s}"),
        }
    }
}

/// Where a stage is in its supervised life.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageRunState {
    /// Not started yet.
    Pending,
    /// Spawned; waiting for `Ready`.
    Starting,
    /// Ready and heartbeating.
    Running,
    /// Failed; waiting out the backoff before its restart.
    Backoff,
    /// Exited with code 0 by itself (`Step::Done`); not restarted.
    Finished,
    /// Failed for good (configuration error, policy `never`, budget used up).
    Failed,
    /// Being stopped by the supervisor.
    Stopping,
    /// Stopped and reaped by the supervisor.
    Stopped,
}

/// How far a stop had to go for a stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum StopEscalation {
    /// The stage stopped on the cooperative request (the first SIGTERM).
    Cooperative,
    /// It stopped after the second SIGTERM.
    Terminated,
    /// It had to be SIGKILLed.
    Killed,
}

/// One stage, for reports.
#[derive(Debug, Clone)]
pub struct StageReport {
    /// The node's name.
    pub name: String,
    /// The binary run.
    pub binary: PathBuf,
    /// The state now.
    pub state: StageRunState,
    /// Restarts done so far.
    pub restarts: u32,
    /// Hangs detected (missed heartbeats) so far.
    pub hangs: u32,
    /// The current process id, while one runs.
    pub pid: Option<u32>,
    /// How the last process ended, if one did.
    pub last_exit: Option<ExitInfo>,
    /// How far the last stop had to go, after a stop.
    pub stop_escalation: Option<StopEscalation>,
    /// The latest status the stage published (its statistics), if any.
    pub last_status: Option<StageStatus>,
}

/// Why [`Supervisor::watch`] returned without an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchEnd {
    /// The stop flag was set; call [`Supervisor::stop`].
    StopRequested,
    /// Every stage finished by itself (exit code 0).
    Finished,
}

#[derive(Debug)]
struct Slot {
    node: Node,
    binary: PathBuf,
    /// Flags derived from the graph file ([`crate::stage_flags`]).
    flags: Vec<String>,
    child: Option<Child>,
    watcher: Option<StatusWatcher>,
    state: StageRunState,
    restarts: u32,
    hangs: u32,
    spawned_ns: i64,
    restart_at_ns: i64,
    last_exit: Option<ExitInfo>,
    stop_escalation: Option<StopEscalation>,
    last_status: Option<StageStatus>,
    /// The newest frame the node stamped: for ingest the last sweep it published (its
    /// restart gets `--resume-after-ns` / `--resume-sweep-id`), for every other node the
    /// newest primary input it finished (its restart gets `--resume-after-sweep`).
    last_stamped: Option<occ_msg::FrameHeader>,
    /// Whether `binary` is occ's own stage binary (the derived flags are its own).
    own_binary: bool,
}

/// Supervises one graph's stage processes.
///
/// Lifecycle: [`Self::new`], [`Self::start`] (clean stale shared memory, start every stage in
/// reverse topological order, consumers first, and wait for each to be ready), [`Self::watch`] (heartbeats, exits,
/// restarts), [`Self::stop`] (cooperative, SIGTERM, SIGKILL; reap; remove the graph's shared
/// memory). Dropping a supervisor stops its stages the same way.
#[derive(Debug)]
pub struct Supervisor {
    graph_name: String,
    graph_hash: String,
    config: TransportConfig,
    clock_mode: ClockMode,
    clock: Arc<dyn Clock>,
    tick: Duration,
    slots: Vec<Slot>,
    transport: Option<Transport>,
    notify: bool,
    spawner: Option<Spawner>,
    latency: LatencyRecorder,
    /// `RUST_LOG` for the stages; `None` leaves the environment as it is.
    stage_log: Option<String>,
    /// Per slot: the subscriber of `<node>/stamps` (while started).
    stamps: Vec<Option<Subscriber<LineageStamp>>>,
    /// The prefix's lock, held while started.
    prefix_lock: Option<crate::prefix_lock::PrefixLock>,
    /// Lock-step: every stage's replay is exact after a restart, and the stages that keep
    /// state beyond their inputs keep it in a folder of this run's directory.
    lockstep: bool,
    /// The run's state directory (lock-step, while started).
    state_dir: Option<crate::prefix_lock::RunStateDir>,
    /// Extra tensor subscribers on the supervisor's own node ([`Self::tap`]), closed before
    /// the graph's shared memory is removed.
    taps: Vec<Option<Subscriber<occ_msg::TensorHeader>>>,
}

/// A subscriber opened by [`Supervisor::tap`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TapId(usize);

fn ms_to_ns(ms: u64) -> i64 {
    i64::try_from(ms)
        .unwrap_or(i64::MAX)
        .saturating_mul(NS_PER_MS)
}

fn ns_to_ms(ns: i64) -> u64 {
    u64::try_from(ns / NS_PER_MS).unwrap_or(0)
}

/// Whether `binary` is occ's own stage binary for `node`: its file is named `occ-<kind>`.
fn is_own_binary(node: &Node, binary: &std::path::Path) -> bool {
    binary
        .file_name()
        .is_some_and(|f| f.to_string_lossy() == node.kind.default_binary())
}

impl Supervisor {
    /// A supervisor for `graph`, its binaries found by `binaries`, its deadlines measured on
    /// `clock` (host-monotonic: `occ_clock::SystemMonotonicClock`). Starts nothing yet but the
    /// spawner thread.
    pub fn new(
        graph: &Graph,
        binaries: BinaryResolver,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, SuperviseError> {
        let mut config = TransportConfig::new(graph.transport_prefix());
        if let Some(root) = &graph.transport().root {
            config = config.with_root_path(root);
        }
        let mut slots: Vec<Slot> = graph
            .topological_order()
            .into_iter()
            .map(|node| {
                let binary = binaries.resolve(node);
                let own_binary = is_own_binary(node, &binary);
                Slot {
                    node: node.clone(),
                    binary,
                    // occ's own stage binaries get the flags derived from the graph file; a tool or
                    // a test double resolved instead gets none
                    flags: if own_binary {
                        crate::stage_flags(graph, node)
                    } else {
                        Vec::new()
                    },
                    own_binary,
                    last_stamped: None,
                    child: None,
                    watcher: None,
                    state: StageRunState::Pending,
                    restarts: 0,
                    hangs: 0,
                    spawned_ns: 0,
                    restart_at_ns: 0,
                    last_exit: None,
                    stop_escalation: None,
                    last_status: None,
                }
            })
            .collect();
        // In lock-step every stage paces the replay: nothing is real-time, and a stage
        // starved of CPU would only stall the others. Idle nodes run in the normal class.
        let lockstep = graph.nodes().iter().any(|n| {
            n.ingest
                .as_ref()
                .is_some_and(|i| i.pace == occ_graph::Pace::Lockstep)
        });
        if lockstep {
            for slot in &mut slots {
                slot.node.cpu_priority = occ_graph::CpuPriority::Normal;
            }
        }
        let min_heartbeat = slots
            .iter()
            .map(|s| s.node.heartbeat_ms)
            .min()
            .unwrap_or(100);
        let tick = Duration::from_millis((min_heartbeat / 2).clamp(5, 100));
        let clock_mode = match graph.mode() {
            Mode::Run | Mode::Profile => ClockMode::Monotonic,
            Mode::Replay | Mode::Train | Mode::Eval => ClockMode::Log,
        };
        let chains = graph
            .chains()
            .iter()
            .map(|c| ChainSpec::new(&c.name, &c.from, &c.to, c.budget_ms))
            .collect();
        let mut latency = LatencyRecorder::new(chains, RecorderConfig::default()).map_err(|e| {
            SuperviseError::Latency {
                graph: graph.name().to_string(),
                reason: e.to_string(),
            }
        })?;
        for slot in &slots {
            latency.declare_stage(&slot.node.name);
        }
        let stamps = slots.iter().map(|_| None).collect();
        let spawner = Spawner::new().map_err(|source| SuperviseError::Spawn {
            node: String::new(),
            path: PathBuf::from("occ-spawner thread"),
            source,
        })?;
        Ok(Self {
            graph_name: graph.name().to_string(),
            graph_hash: graph.graph_hash_hex(),
            config,
            clock_mode,
            clock,
            tick,
            slots,
            transport: None,
            notify: true,
            spawner: Some(spawner),
            latency,
            stage_log: None,
            stamps,
            prefix_lock: None,
            lockstep,
            state_dir: None,
            taps: Vec::new(),
        })
    }

    /// The `RUST_LOG` filter every stage gets (default: the supervisor's environment).
    pub fn with_stage_log(mut self, filter: impl Into<String>) -> Self {
        self.stage_log = Some(filter.into());
        self
    }

    /// Open every stage's `<node>/stamps` subscriber (before the stages start, so that no
    /// stamp is missed).
    fn open_stamps(&mut self) -> Result<(), SuperviseError> {
        let Some(transport) = &self.transport else {
            return Ok(());
        };
        for (slot, sub) in self.slots.iter().zip(&mut self.stamps) {
            let spec = stamps_spec(&slot.node.name, &self.graph_hash);
            let subscriber = transport
                .subscriber::<LineageStamp>(&spec)
                .map_err(|source| SuperviseError::Transport {
                    op: "subscribe to a stage's stamps",
                    prefix: self.config.prefix.clone(),
                    source: Box::new(source),
                })?;
            *sub = Some(subscriber);
        }
        Ok(())
    }

    /// Feed every stamp that arrived into the latency recorder; an ingest node's stamps also
    /// say the last sweep it published.
    fn drain_stamps(&mut self) {
        for (slot, sub) in self.slots.iter_mut().zip(&self.stamps) {
            let Some(sub) = sub else { continue };
            let input = slot.node.inputs.first().map(|e| e.service.as_str());
            loop {
                match sub.try_receive() {
                    Ok(Some(sample)) => {
                        let s = *sample.header();
                        if slot
                            .last_stamped
                            .is_none_or(|f| s.frame.sweep_id >= f.sweep_id)
                        {
                            slot.last_stamped = Some(s.frame);
                        }
                        self.latency.record(&Stamp {
                            stage: &slot.node.name,
                            input,
                            header: s.frame,
                            received_mono_ns: s.received_mono_ns,
                            done_mono_ns: s.done_mono_ns,
                        });
                    }
                    Ok(None) => break,
                    Err(e) => {
                        tracing::warn!(node = %slot.node.name, error = %e, "cannot read stamps");
                        break;
                    }
                }
            }
        }
    }

    /// The supervisor's own transport node, while started.
    fn started_transport(&self) -> Result<&Transport, SuperviseError> {
        self.transport
            .as_ref()
            .ok_or_else(|| SuperviseError::NotStarted {
                graph: self.graph_name.clone(),
            })
    }

    /// Subscribes the supervisor's own node to a tensor service of the started graph (the
    /// `--metrics` exporter reads the critic's `metrics` this way). The subscriber lives until
    /// [`Self::stop`], which closes it before it removes the graph's shared memory.
    pub fn tap(&mut self, spec: &ServiceSpec) -> Result<TapId, SuperviseError> {
        let transport = self.started_transport()?;
        let subscriber = transport
            .subscriber::<occ_msg::TensorHeader>(spec)
            .map_err(|source| SuperviseError::Transport {
                op: "subscribe to a service for the supervisor",
                prefix: self.config.prefix.clone(),
                source: Box::new(source),
            })?;
        self.taps.push(Some(subscriber));
        Ok(TapId(self.taps.len() - 1))
    }

    /// The subscriber of `id`, until [`Self::stop`].
    pub fn tapped(&self, id: TapId) -> Option<&Subscriber<occ_msg::TensorHeader>> {
        self.taps.get(id.0).and_then(Option::as_ref)
    }

    /// The latency report so far: chains rebuilt from the stages' lineage stamps, per-stage
    /// processing times and drops, and the restarts. After [`Self::stop`] it is final (every
    /// sweep that did not complete a chain is a drop); while running, sweeps younger than the
    /// chain timeout are pending.
    pub fn latency_report(&mut self) -> LatencyReport {
        self.drain_stamps();
        for slot in &self.slots {
            self.latency
                .set_restarts(&slot.node.name, u64::from(slot.restarts));
            if let Some(status) = &slot.last_status {
                self.latency
                    .set_discarded(&slot.node.name, status.discarded);
                self.latency.set_status_drops(&slot.node.name, status.drops);
            }
        }
        if self.transport.is_some() {
            self.latency.report_at(self.clock.now_ns())
        } else {
            self.latency.report_final()
        }
    }

    /// Per-sweep chain latencies over log time, for the latency plot.
    pub fn latency_series(&mut self) -> LatencySeries {
        self.drain_stamps();
        self.latency.series()
    }

    /// The clock the stages get (`--clock`); by default `log` in replay, train and eval,
    /// `monotonic` in run and profile.
    pub fn with_clock_mode(mut self, mode: ClockMode) -> Self {
        self.clock_mode = mode;
        self
    }

    /// Whether to speak sd_notify (`READY`, `WATCHDOG`, `STOPPING`) when `NOTIFY_SOCKET` is
    /// set (default true).
    pub fn with_sd_notify(mut self, on: bool) -> Self {
        self.notify = on;
        self
    }

    /// The transport configuration of the graph (its prefix).
    pub fn transport_config(&self) -> &TransportConfig {
        &self.config
    }

    /// Every stage, in start order.
    pub fn stages(&self) -> Vec<StageReport> {
        self.slots
            .iter()
            .map(|s| StageReport {
                name: s.node.name.clone(),
                binary: s.binary.clone(),
                state: s.state,
                restarts: s.restarts,
                hangs: s.hangs,
                pid: s.child.as_ref().map(Child::id),
                last_exit: s.last_exit,
                stop_escalation: s.stop_escalation,
                last_status: s.last_status,
            })
            .collect()
    }

    /// One stage by node name.
    pub fn stage(&self, name: &str) -> Option<StageReport> {
        self.stages().into_iter().find(|s| s.name == name)
    }

    fn transport_err(
        &self,
        op: &'static str,
    ) -> impl FnOnce(occ_transport::TransportError) -> SuperviseError {
        let prefix = self.config.prefix.clone();
        move |source| SuperviseError::Transport {
            op,
            prefix,
            source: Box::new(source),
        }
    }

    fn cleanup_dead(&self) -> Result<(), SuperviseError> {
        let report = cleanup_dead_nodes(&self.config)
            .map_err(self.transport_err("cleanup of dead nodes"))?;
        if report.dead > 0 || report.failed > 0 {
            tracing::info!(prefix = %self.config.prefix, ?report, "removed stale shared memory of dead processes");
        }
        Ok(())
    }

    fn notify(&self, n: SdNotify<'_>) {
        if self.notify
            && let Err(e) = sd_notify(n)
        {
            tracing::warn!(error = %e, "sd_notify failed");
        }
    }

    /// Remove the stale shared memory of dead processes under the graph's prefix, then start
    /// every stage in reverse topological order (consumers first), waiting for each to report ready (within its
    /// `ready_timeout_ms`) before the next. A stage that fails to start is restarted by its
    /// policy; a configuration error (exit code 78) is never restarted. On error every stage
    /// started is stopped and the shared memory removed before the error is returned.
    pub fn start(&mut self) -> Result<(), SuperviseError> {
        if self.transport.is_some() {
            return Err(SuperviseError::AlreadyStarted {
                graph: self.graph_name.clone(),
            });
        }
        if let Some(root) = &self.config.root_path {
            crate::prefix_lock::check_private_root(root)?;
        }
        let lock = crate::prefix_lock::PrefixLock::acquire(&self.config.prefix)?;
        tracing::debug!(path = %lock.path().display(), "transport prefix locked");
        self.cleanup_dead()?;
        // iceoryx2 makes the prefix's management file 0666: another user's one is refused
        // before the node opens it, and ours is made 0600 once the node has created it
        occ_transport::secure_global_mgmt(&self.config)
            .map_err(self.transport_err("check the prefix's management file"))?;
        let transport = Transport::new(&self.config, "occ-supervisor")
            .map_err(self.transport_err("open the supervisor's node"))?;
        occ_transport::secure_global_mgmt(&self.config)
            .map_err(self.transport_err("make the prefix's management file private"))?;
        if self.lockstep {
            let dir = crate::prefix_lock::RunStateDir::create(&self.config.prefix)?;
            tracing::debug!(path = %dir.path().display(), "the stages' state directory");
            self.state_dir = Some(dir);
        }
        // held from here until stop (an early return above drops it)
        self.prefix_lock = Some(lock);
        self.transport = Some(transport);
        if let Err(e) = self.open_stamps() {
            self.shutdown_after_error();
            return Err(e);
        }
        tracing::info!(graph = %self.graph_name, prefix = %self.config.prefix, stages = self.slots.len(), "starting");
        // Consumers first, the source last: every subscriber exists before its publisher sends,
        // so no stage misses the first samples (lock-step ingest would wait for a credit
        // that a stage which never saw sweep 0 cannot give).
        for i in (0..self.slots.len()).rev() {
            if let Err(e) = self.start_until_ready(i) {
                tracing::error!(error = %e, "start failed; stopping the graph");
                self.shutdown_after_error();
                return Err(e);
            }
        }
        self.notify(SdNotify::Ready);
        tracing::info!(graph = %self.graph_name, "every stage is ready");
        Ok(())
    }

    /// Start stage `i` and wait for it to be ready, restarting it by policy.
    fn start_until_ready(&mut self, i: usize) -> Result<(), SuperviseError> {
        loop {
            self.launch(i)?;
            let reason = match self.wait_ready(i)? {
                None => return Ok(()),
                Some(reason) => reason,
            };
            let attempt = self.slots[i].restarts;
            self.after_failure(i, reason)?;
            let wait = self.slots[i].node.restart.backoff_for_ms(attempt);
            std::thread::sleep(Duration::from_millis(wait));
        }
    }

    /// Block until stage `i` is ready (`None`) or fails (why).
    fn wait_ready(&mut self, i: usize) -> Result<Option<FailureReason>, SuperviseError> {
        let timeout_ms = self.slots[i].node.ready_timeout_ms;
        let deadline = self.slots[i]
            .spawned_ns
            .saturating_add(ms_to_ns(timeout_ms));
        loop {
            if let Some(exit) = self.try_reap(i)? {
                return Ok(Some(FailureReason::Exited(exit)));
            }
            let left_ns = deadline.saturating_sub(self.clock.now_ns());
            if left_ns <= 0 {
                self.kill_and_reap(i)?;
                return Ok(Some(FailureReason::NotReady { timeout_ms }));
            }
            let slice = READY_SLICE.min(Duration::from_nanos(u64::try_from(left_ns).unwrap_or(0)));
            let slot = &mut self.slots[i];
            let Some(watcher) = slot.watcher.as_mut() else {
                return Ok(Some(FailureReason::NotReady { timeout_ms }));
            };
            let ready = watcher
                .wait_ready(slice)
                .map_err(|source| SuperviseError::Watch {
                    node: slot.node.name.clone(),
                    source: Box::new(source),
                })?;
            if let Some(status) = ready {
                slot.last_status = Some(status);
                if status.state() == Some(StageState::Failed) {
                    // it will exit with its code; the next round reads it
                    std::thread::sleep(REAP_POLL);
                    continue;
                }
                slot.state = StageRunState::Running;
                tracing::info!(node = %slot.node.name, pid = ?slot.child.as_ref().map(Child::id), "ready");
                return Ok(None);
            }
        }
    }

    /// Open stage `i`'s status watcher and spawn its process (from the spawner thread).
    fn launch(&mut self, i: usize) -> Result<(), SuperviseError> {
        let transport = self.started_transport()?;
        let slot = &self.slots[i];
        let node = slot.node.name.clone();
        if !slot.binary.is_file() {
            return Err(SuperviseError::BinaryNotFound {
                node,
                binary: slot.node.binary.clone(),
                path: slot.binary.clone(),
            });
        }
        let watcher =
            StatusWatcher::new(transport, &node, &self.graph_hash, Arc::clone(&self.clock))
                .map_err(|source| SuperviseError::Watch {
                    node: node.clone(),
                    source: Box::new(source),
                })?;
        let command = self.command(slot);
        let spawned = self
            .spawner
            .as_ref()
            .and_then(|s| s.spawn(command))
            .ok_or_else(|| SuperviseError::SpawnerGone { node: node.clone() })?;
        let child = spawned.map_err(|source| SuperviseError::Spawn {
            node: node.clone(),
            path: slot.binary.clone(),
            source,
        })?;
        tracing::info!(node = %node, pid = child.id(), binary = %slot.binary.display(), "spawned");
        #[cfg(target_os = "linux")]
        if slot.node.cpu_priority == occ_graph::CpuPriority::Idle {
            // SAFETY: sched_getscheduler reads nothing of ours.
            let policy = unsafe { libc::sched_getscheduler(child.id() as libc::pid_t) };
            if policy != libc::SCHED_IDLE {
                tracing::warn!(node = %node, policy, "the node asked for SCHED_IDLE and runs in another class");
            }
        }
        let now = self.clock.now_ns();
        let slot = &mut self.slots[i];
        slot.watcher = Some(watcher);
        slot.child = Some(child);
        slot.spawned_ns = now;
        slot.state = StageRunState::Starting;
        slot.stop_escalation = None;
        Ok(())
    }

    fn command(&self, slot: &Slot) -> Command {
        let node = &slot.node;
        let mut c = Command::new(&slot.binary);
        c.arg("--prefix")
            .arg(&self.config.prefix)
            .arg("--node")
            .arg(&node.name)
            .arg("--graph-hash")
            .arg(&self.graph_hash)
            .arg("--heartbeat-ms")
            .arg(node.heartbeat_ms.to_string())
            .arg("--clock")
            .arg(match self.clock_mode {
                ClockMode::Monotonic => "monotonic",
                ClockMode::Log => "log",
            });
        if let Some(root) = &self.config.root_path {
            c.arg("--iceoryx-root").arg(root);
        }
        if let Some(dir) = self.state_dir.as_ref().filter(|_| slot.own_binary) {
            c.arg("--state-dir").arg(dir.node_dir(&node.name));
        }
        c.args(&slot.flags).args(&node.args).stdin(Stdio::null());
        // A restarted ingest resumes after the last sweep it published (occ-ingest's
        // `--resume-after-ns`), any other stage after the last primary input it finished
        // (`--resume-after-sweep`); the first start, and a binary not occ's, get nothing.
        if slot.restarts > 0
            && slot.own_binary
            && let Some(last) = slot.last_stamped
        {
            if node.kind == occ_graph::NodeKind::Ingest {
                tracing::warn!(node = %node.name, after_sweep_id = last.sweep_id, "the restart resumes after the last sweep published");
                c.arg("--resume-after-ns")
                    .arg(last.sensor_time_ns.to_string())
                    .arg("--resume-sweep-id")
                    .arg(last.sweep_id.saturating_add(1).to_string());
            } else {
                tracing::warn!(node = %node.name, after_sweep_id = last.sweep_id, "the restart resumes after the last input finished");
                c.arg("--resume-after-sweep").arg(last.sweep_id.to_string());
            }
        }
        if let Some(filter) = &self.stage_log {
            c.env("RUST_LOG", filter);
        }
        let parent = std::process::id();
        let idle = node.cpu_priority == occ_graph::CpuPriority::Idle;
        let hook = move || {
            #[cfg(target_os = "linux")]
            if idle {
                let param = libc::sched_param { sched_priority: 0 };
                // SAFETY: sched_setscheduler reads `param` and touches no other memory; the
                // policy holds for the process and every thread it starts after exec. A
                // priority hint: where it is refused the stage runs in the normal class
                // (the supervisor checks and warns after the spawn).
                let _ = unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) };
            }
            #[cfg(target_os = "linux")]
            {
                let sig = libc::c_ulong::try_from(libc::SIGTERM).unwrap_or(15);
                // SAFETY: PR_SET_PDEATHSIG takes a signal number and touches no memory.
                if unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, sig, 0, 0, 0) } != 0 {
                    return Err(std::io::Error::last_os_error());
                }
            }
            // The supervisor may have died between fork and prctl: then do not run.
            // SAFETY: getppid has no preconditions.
            let ppid = unsafe { libc::getppid() };
            if u32::try_from(ppid).ok() != Some(parent) {
                return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
            }
            Ok(())
        };
        // SAFETY: the hook runs in the forked child before exec and only makes
        // async-signal-safe calls (sched_setscheduler, prctl, getppid); it allocates
        // nothing (a raw OS error).
        unsafe { c.pre_exec(hook) };
        c
    }

    /// Reap stage `i` if its process exited; the exit.
    fn try_reap(&mut self, i: usize) -> Result<Option<ExitInfo>, SuperviseError> {
        let slot = &mut self.slots[i];
        let Some(child) = slot.child.as_mut() else {
            return Ok(slot.last_exit);
        };
        match child.try_wait() {
            Ok(Some(status)) => {
                let exit = ExitInfo::of(status);
                tracing::info!(node = %slot.node.name, pid = child.id(), %exit, "exited");
                slot.child = None;
                slot.last_exit = Some(exit);
                Self::drain_status(slot);
                slot.watcher = None;
                Ok(Some(exit))
            }
            Ok(None) => Ok(None),
            Err(source) => Err(SuperviseError::Process {
                node: slot.node.name.clone(),
                op: "waitpid",
                source,
            }),
        }
    }

    fn drain_status(slot: &mut Slot) {
        if let Some(w) = slot.watcher.as_mut()
            && let Ok(Some(s)) = w.poll()
        {
            slot.last_status = Some(s);
        }
    }

    /// SIGKILL stage `i` and reap it.
    fn kill_and_reap(&mut self, i: usize) -> Result<(), SuperviseError> {
        let slot = &mut self.slots[i];
        let Some(mut child) = slot.child.take() else {
            return Ok(());
        };
        let node = slot.node.name.clone();
        if let Err(e) = child.kill() {
            tracing::warn!(node = %node, error = %e, "SIGKILL failed");
        }
        let status = child.wait().map_err(|source| SuperviseError::Process {
            node: node.clone(),
            op: "waitpid",
            source,
        })?;
        slot.last_exit = Some(ExitInfo::of(status));
        Self::drain_status(slot);
        slot.watcher = None;
        tracing::info!(node = %node, "killed and reaped");
        // what it stamped before it was killed, then the iceoryx2 resources it left behind
        self.drain_stamps();
        self.cleanup_dead()
    }

    /// Book a failure of stage `i` (already reaped): either schedule a restart (state
    /// `Backoff`) or return the error that stops the graph.
    fn after_failure(&mut self, i: usize, reason: FailureReason) -> Result<(), SuperviseError> {
        // the stamps the dead stage sent before it died, before its resources are cleaned
        // up: an ingest's last one is where its restart resumes
        self.drain_stamps();
        self.cleanup_dead()?;
        let now = self.clock.now_ns();
        let slot = &mut self.slots[i];
        let node = slot.node.name.clone();
        if let FailureReason::Exited(exit) = reason
            && exit.is_config_error()
        {
            slot.state = StageRunState::Failed;
            tracing::error!(node = %node, "configuration error: not restarted");
            return Err(SuperviseError::Config { node });
        }
        let policy = slot.node.restart;
        if policy.restart == Restart::Never {
            slot.state = StageRunState::Failed;
            return Err(SuperviseError::Failed { node, reason });
        }
        if slot.restarts >= policy.max_restarts {
            slot.state = StageRunState::Failed;
            return Err(SuperviseError::RestartBudget {
                node,
                reason,
                restarts: slot.restarts,
                max_restarts: policy.max_restarts,
            });
        }
        let wait_ms = policy.backoff_for_ms(slot.restarts);
        slot.restarts += 1;
        slot.state = StageRunState::Backoff;
        slot.restart_at_ns = now.saturating_add(ms_to_ns(wait_ms));
        tracing::warn!(node = %node, %reason, restart = slot.restarts, max_restarts = policy.max_restarts, backoff_ms = wait_ms, "stage failed; restarting");
        Ok(())
    }

    /// One pass over every stage: reap exits, check heartbeats and ready deadlines, restart
    /// those whose backoff is over. Returns whether every stage has finished by itself. On
    /// error the graph must be stopped ([`Self::watch`] does it).
    pub fn poll(&mut self) -> Result<bool, SuperviseError> {
        if self.transport.is_none() {
            return Err(SuperviseError::NotStarted {
                graph: self.graph_name.clone(),
            });
        }
        self.drain_stamps();
        for i in 0..self.slots.len() {
            self.poll_one(i)?;
        }
        Ok(self
            .slots
            .iter()
            .all(|s| s.state == StageRunState::Finished))
    }

    fn poll_one(&mut self, i: usize) -> Result<(), SuperviseError> {
        match self.slots[i].state {
            StageRunState::Starting | StageRunState::Running => {}
            StageRunState::Backoff => {
                if self.clock.now_ns() >= self.slots[i].restart_at_ns {
                    tracing::info!(node = %self.slots[i].node.name, restart = self.slots[i].restarts, "restarting");
                    self.launch(i)?;
                }
                return Ok(());
            }
            _ => return Ok(()),
        }
        if let Some(exit) = self.try_reap(i)? {
            if exit.is_clean() {
                self.slots[i].state = StageRunState::Finished;
                tracing::info!(node = %self.slots[i].node.name, "finished");
                return Ok(());
            }
            return self.after_failure(i, FailureReason::Exited(exit));
        }
        let now = self.clock.now_ns();
        let slot = &mut self.slots[i];
        let deadline_ns = ms_to_ns(slot.node.heartbeat_timeout_ms);
        let Some(watcher) = slot.watcher.as_mut() else {
            return Ok(());
        };
        let health = watcher
            .check(deadline_ns)
            .map_err(|source| SuperviseError::Watch {
                node: slot.node.name.clone(),
                source: Box::new(source),
            })?;
        if let Some(s) = watcher.latest() {
            slot.last_status = Some(*s);
        }
        let ready = slot
            .last_status
            .and_then(|s| s.state())
            .is_some_and(|st| st >= StageState::Ready);
        let failure = match (slot.state, health) {
            (StageRunState::Starting, _) if ready => {
                slot.state = StageRunState::Running;
                tracing::info!(node = %slot.node.name, "ready");
                None
            }
            (StageRunState::Starting, _) => {
                let timeout_ms = slot.node.ready_timeout_ms;
                (now.saturating_sub(slot.spawned_ns) > ms_to_ns(timeout_ms))
                    .then_some(FailureReason::NotReady { timeout_ms })
            }
            (_, Health::Missed { age_ns }) => {
                slot.hangs += 1;
                tracing::warn!(node = %slot.node.name, silent_ms = ns_to_ms(age_ns), timeout_ms = slot.node.heartbeat_timeout_ms, "missed heartbeats: hung");
                Some(FailureReason::Hung {
                    silent_ms: ns_to_ms(age_ns),
                })
            }
            _ => None,
        };
        if let Some(reason) = failure {
            self.kill_and_reap(i)?;
            return self.after_failure(i, reason);
        }
        Ok(())
    }

    /// Watch the graph until `stop` is set ([`WatchEnd::StopRequested`]: call [`Self::stop`]
    /// next) or every stage finished by itself. A fatal failure (configuration error, policy
    /// `never`, restart budget used up) stops the whole graph and is returned.
    pub fn watch(&mut self, stop: &AtomicBool) -> Result<WatchEnd, SuperviseError> {
        let end = self.watch_loop(None, |_| stop.load(Ordering::Acquire))?;
        Ok(if end {
            WatchEnd::StopRequested
        } else {
            WatchEnd::Finished
        })
    }

    /// Watch for at most `timeout`, until `done(self)` holds: `Ok(true)` when it did, `Ok(false)`
    /// on timeout or when every stage finished. Errors as [`Self::watch`].
    pub fn watch_until(
        &mut self,
        timeout: Duration,
        done: impl FnMut(&Self) -> bool,
    ) -> Result<bool, SuperviseError> {
        let deadline = self
            .clock
            .now_ns()
            .saturating_add(i64::try_from(timeout.as_nanos()).unwrap_or(i64::MAX));
        self.watch_loop(Some(deadline), done)
    }

    /// `Ok(true)` when `done` held, `Ok(false)` when all finished or the deadline passed.
    fn watch_loop(
        &mut self,
        deadline_ns: Option<i64>,
        mut done: impl FnMut(&Self) -> bool,
    ) -> Result<bool, SuperviseError> {
        loop {
            if done(self) {
                return Ok(true);
            }
            match self.poll() {
                Ok(true) => return Ok(false),
                Ok(false) => {}
                Err(e @ SuperviseError::NotStarted { .. }) => return Err(e),
                Err(e) => {
                    tracing::error!(error = %e, "stopping the graph");
                    self.shutdown_after_error();
                    return Err(e);
                }
            }
            if done(self) {
                return Ok(true);
            }
            self.notify(SdNotify::Watchdog);
            if deadline_ns.is_some_and(|d| self.clock.now_ns() >= d) {
                return Ok(false);
            }
            std::thread::sleep(self.tick);
        }
    }

    fn shutdown_after_error(&mut self) {
        if let Err(e) = self.stop() {
            tracing::error!(error = %e, "stop after an error failed");
        }
    }

    fn signal(&self, i: usize, sig: libc::c_int, name: &'static str) {
        let slot = &self.slots[i];
        let Some(pid) = slot
            .child
            .as_ref()
            .and_then(|c| libc::pid_t::try_from(c.id()).ok())
        else {
            return;
        };
        // SAFETY: kill has no memory preconditions; `pid` is our own unreaped child, so the id
        // cannot have been reused by another process.
        if unsafe { libc::kill(pid, sig) } != 0 {
            tracing::warn!(node = %slot.node.name, pid, signal = name, error = %std::io::Error::last_os_error(), "kill failed");
        } else {
            tracing::debug!(node = %slot.node.name, pid, signal = name, "signalled");
        }
    }

    /// Stop every stage: a cooperative stop request (SIGTERM, which the stage runtime turns into
    /// a clean stop), after `stop_timeout_ms` a second SIGTERM, after another `stop_timeout_ms`
    /// SIGKILL; reap every child; then remove the graph's shared memory (dead nodes and the
    /// per-prefix segment), so that nothing of the graph stays in `/dev/shm`. Idempotent.
    pub fn stop(&mut self) -> Result<(), SuperviseError> {
        let started = self.transport.is_some() || self.slots.iter().any(|s| s.child.is_some());
        if !started {
            return Ok(());
        }
        self.notify(SdNotify::Stopping);
        tracing::info!(graph = %self.graph_name, "stopping");
        let now = self.clock.now_ns();
        // (deadline, escalation so far) per stage with a process; sinks are asked first
        let mut phases: Vec<Option<(i64, StopEscalation)>> = vec![None; self.slots.len()];
        for i in (0..self.slots.len()).rev() {
            if self.slots[i].state == StageRunState::Backoff {
                self.slots[i].state = StageRunState::Stopped;
            }
            if self.slots[i].child.is_some() {
                self.signal(i, libc::SIGTERM, "SIGTERM (cooperative stop)");
                self.slots[i].state = StageRunState::Stopping;
                phases[i] = Some((
                    now.saturating_add(ms_to_ns(self.slots[i].node.stop_timeout_ms)),
                    StopEscalation::Cooperative,
                ));
            }
        }
        let mut first_error = None;
        loop {
            let mut left = 0;
            for (i, entry) in phases.iter_mut().enumerate() {
                let Some((deadline, phase)) = *entry else {
                    continue;
                };
                match self.try_reap(i) {
                    Ok(Some(_)) => {
                        self.slots[i].state = StageRunState::Stopped;
                        self.slots[i].stop_escalation = Some(phase);
                        *entry = None;
                        continue;
                    }
                    Ok(None) => {}
                    Err(e) => {
                        tracing::error!(error = %e, "cannot wait for a stage");
                        first_error.get_or_insert(e);
                    }
                }
                let now = self.clock.now_ns();
                if now < deadline {
                    left += 1;
                    continue;
                }
                let node = self.slots[i].node.name.clone();
                match phase {
                    StopEscalation::Cooperative => {
                        tracing::warn!(node = %node, "no stop within stop_timeout_ms: SIGTERM again");
                        self.signal(i, libc::SIGTERM, "SIGTERM");
                        let t = ms_to_ns(self.slots[i].node.stop_timeout_ms);
                        *entry = Some((now.saturating_add(t), StopEscalation::Terminated));
                        left += 1;
                    }
                    StopEscalation::Terminated | StopEscalation::Killed => {
                        tracing::warn!(node = %node, "no stop after SIGTERM: SIGKILL");
                        if let Err(e) = self.kill_and_reap(i) {
                            first_error.get_or_insert(e);
                        }
                        self.slots[i].state = StageRunState::Stopped;
                        self.slots[i].stop_escalation = Some(StopEscalation::Killed);
                        *entry = None;
                    }
                }
            }
            if left == 0 {
                break;
            }
            std::thread::sleep(REAP_POLL);
        }
        for slot in &mut self.slots {
            Self::drain_status(slot);
            slot.watcher = None;
        }
        self.drain_stamps();
        for sub in &mut self.stamps {
            *sub = None;
        }
        self.taps.clear();
        // the supervisor's own node goes last, then the prefix's remnants
        self.transport = None;
        if let Err(source) = remove_graph_remnants(&self.config) {
            first_error.get_or_insert(SuperviseError::Remnants {
                graph: self.graph_name.clone(),
                prefix: self.config.prefix.clone(),
                source: Box::new(source),
            });
        }
        self.state_dir = None;
        self.prefix_lock = None;
        tracing::info!(graph = %self.graph_name, "stopped; every stage reaped");
        match first_error {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        if let Err(e) = self.stop() {
            tracing::error!(error = %e, "stop on drop failed");
        }
        // every child is reaped: the spawner thread may end now
        drop(self.spawner.take());
    }
}
