//! The stage lifecycle, its context, and the one entry point: [`run_stage`].

use std::ffi::OsString;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use clap::{Args, Parser, ValueEnum};
use occ_clock::{Clock, LogClock};
use occ_msg::{FrameHeader, TensorHeader};
use occ_transport::{
    Publisher, Received, Subscriber, Transport, TransportConfig, TransportError, WireHeader,
};

use crate::clock::SystemMonotonicClock;
use crate::error::{ErrorClass, StageError};
use crate::signal;
use crate::stamp::{LineageStamp, stamps_spec};
use crate::stats::{InputId, StageStats, StatsSnapshot};
use crate::status::{StageState, StageStatus, status_spec};

/// Exit code of a clean stop (a stop request or `Step::Done`, then `stop` succeeded).
pub const EXIT_OK: u8 = 0;
/// Exit code of a runtime failure: the supervisor may restart the stage by policy.
pub const EXIT_FAILURE: u8 = 1;
/// Exit code of a configuration error (`EX_CONFIG` of `sysexits.h`): bad arguments, an `init`
/// that returned [`ErrorClass::Config`]. The supervisor must never restart it.
pub const EXIT_CONFIG: u8 = 78;

/// How a stage run ended, and the exit code that says so.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StageExit {
    /// Clean stop: exit code [`EXIT_OK`].
    Clean,
    /// Runtime failure: exit code [`EXIT_FAILURE`]; restartable.
    Failure,
    /// Configuration error: exit code [`EXIT_CONFIG`]; never restarted.
    Config,
}

impl StageExit {
    /// The process exit code.
    pub const fn code(self) -> u8 {
        match self {
            Self::Clean => EXIT_OK,
            Self::Failure => EXIT_FAILURE,
            Self::Config => EXIT_CONFIG,
        }
    }

    /// How an exit code reads (for the supervisor); any code other than 0 and 78 is a failure.
    pub const fn from_code(code: i32) -> Self {
        match code {
            0 => Self::Clean,
            78 => Self::Config,
            _ => Self::Failure,
        }
    }

    /// Whether a supervisor may restart a stage that ended this way (after a failure only).
    pub const fn is_restartable(self) -> bool {
        matches!(self, Self::Failure)
    }

    fn of(error: &StageError) -> Self {
        match error.class() {
            ErrorClass::Config => Self::Config,
            ErrorClass::Runtime => Self::Failure,
        }
    }
}

impl From<StageExit> for ExitCode {
    fn from(exit: StageExit) -> Self {
        ExitCode::from(exit.code())
    }
}

/// Most samples `--restart-history` accepts (each costs one sample of shared memory per edge).
pub const MAX_RESTART_HISTORY: usize = 64;

/// The samples every grid edge keeps for a restarted consumer in lock-step: two, since
/// the trainer has up to two frames in flight (`--in-flight 2`). A critic or scorer that
/// died before it took the older of them gets both again; with one sample it got only the
/// newer, and neither the older one's gradient nor lock-step ingest's next credit (the
/// older one's stamp) could ever come.
pub const GRID_RESTART_HISTORY: usize = 2;

/// Which clock the stage gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ValueEnum)]
pub enum ClockMode {
    /// Onboard: host-monotonic time ([`SystemMonotonicClock`]).
    #[default]
    Monotonic,
    /// Replay: a [`LogClock`] that the runtime advances to the `sensor_time_ns` of every input
    /// the stage records (and that ingest may advance itself).
    Log,
}

/// The arguments every stage binary takes (the supervisor passes them).
#[derive(Debug, Clone, PartialEq, Eq, Args)]
pub struct StageArgs {
    /// Transport prefix of the graph (iceoryx2 resource prefix), e.g. `occ_1234abcd_`.
    #[arg(long)]
    pub prefix: String,
    /// This node's name in the graph; its status service is `<node>/status`.
    #[arg(long)]
    pub node: String,
    /// Hash of the graph file; services opened with another hash are refused.
    #[arg(long, default_value = "none")]
    pub graph_hash: String,
    /// Heartbeat period in milliseconds.
    #[arg(long, default_value_t = 100)]
    pub heartbeat_ms: u64,
    /// Clock: `monotonic` onboard, `log` in replay.
    #[arg(long, value_enum, default_value_t = ClockMode::Monotonic)]
    pub clock: ClockMode,
    /// iceoryx2 root path for node and service files (default: iceoryx2's own).
    #[arg(long)]
    pub iceoryx_root: Option<PathBuf>,
    /// A restart: the previous process of this node finished every primary input up to
    /// this sweep id, so those that come again (from the producer's history) are replays
    /// ([`Incoming::Replay`]: skipped and counted as discarded, or used to rebuild state).
    /// The supervisor passes it from the node's last stamp.
    #[arg(long)]
    pub resume_after_sweep: Option<u64>,
    /// Lock-step: every edge keeps its newest samples for a consumer that restarts, the
    /// sweep edges this many and the grid edges [`GRID_RESTART_HISTORY`] (0: no history).
    /// The supervisor passes it in lock-step, where a restarted stage must get again the input its predecessor
    /// died with ([`crate::edges::restart_history_sweeps`]).
    #[arg(long, default_value_t = 0)]
    pub restart_history: usize,
    /// A directory for this node alone that outlives its process for the graph's run (the
    /// supervisor passes one in lock-step, private to the user, and removes it at the end):
    /// a stage whose state is more than its inputs' history keeps it there, so that its
    /// restart continues exactly (the critic's window and sums).
    #[arg(long)]
    pub state_dir: Option<PathBuf>,
}

impl StageArgs {
    /// Arguments with default heartbeat, graph hash and clock.
    pub fn new(prefix: impl Into<String>, node: impl Into<String>) -> Self {
        Self {
            prefix: prefix.into(),
            node: node.into(),
            graph_hash: "none".to_string(),
            heartbeat_ms: 100,
            clock: ClockMode::Monotonic,
            iceoryx_root: None,
            resume_after_sweep: None,
            restart_history: 0,
            state_dir: None,
        }
    }

    /// The history of every sweep edge (`--restart-history`).
    pub fn sweep_history(&self) -> usize {
        self.restart_history
    }

    /// The history of every grid edge: [`GRID_RESTART_HISTORY`] samples with
    /// `--restart-history`, else none.
    pub fn grid_history(&self) -> usize {
        if self.restart_history > 0 {
            GRID_RESTART_HISTORY
        } else {
            0
        }
    }

    /// The transport configuration these arguments name.
    pub fn transport_config(&self) -> TransportConfig {
        let config = TransportConfig::new(self.prefix.clone());
        match &self.iceoryx_root {
            Some(root) => config.with_root_path(root),
            None => config,
        }
    }

    fn validate(&self) -> Result<(), StageError> {
        if self.node.is_empty() || self.node.contains('/') {
            return Err(StageError::config(
                "--node",
                format!("{:?} must be non-empty and contain no '/'", self.node),
            ));
        }
        if self.prefix.is_empty() {
            return Err(StageError::config("--prefix", "must be non-empty"));
        }
        if self.restart_history > MAX_RESTART_HISTORY {
            return Err(StageError::config(
                "--restart-history",
                format!("{} is above {MAX_RESTART_HISTORY}", self.restart_history),
            ));
        }
        if self.heartbeat_ms == 0 || self.heartbeat_ms > 60_000 {
            return Err(StageError::config(
                "--heartbeat-ms",
                format!("{} is outside 1..=60000", self.heartbeat_ms),
            ));
        }
        Ok(())
    }
}

/// A stage without arguments of its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Args)]
pub struct NoArgs {}

/// What one `process` step did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// One unit of work was done: counted as processed, its processing time recorded.
    Continue,
    /// Nothing to do (the wait for input timed out): counted as idle.
    Idle,
    /// The stage is finished (end of log, source exhausted); no work is counted for this step.
    /// The runtime stops it and exits with code 0.
    Done,
}

/// A stage: ordinary Rust behind a lifecycle. The runtime calls `init` once, then `process`
/// until a stop is requested or it returns [`Step::Done`], then `stop` once (also after a
/// failed `process`).
///
/// Ports are opened in `init` from [`StageContext::transport`] and owned by the stage. The
/// runtime publishes heartbeats between steps, so `process` must not block for long: wait for
/// input with [`StageContext::receive`] (bounded by the time to the next heartbeat) or with a
/// timeout of at most [`StageContext::wait_budget`]; run one long computation that cannot be
/// split through [`StageContext::busy`], which heartbeats while it runs.
pub trait Stage: Sized {
    /// The stage's own command-line arguments (after the common [`StageArgs`]).
    type Args: Args + std::fmt::Debug;

    /// Open ports, load models, validate configuration. A [`StageError::Config`] (or a transport
    /// attribute/type/QoS mismatch) exits with [`EXIT_CONFIG`] and is never restarted.
    fn init(ctx: &mut StageContext, args: Self::Args) -> Result<Self, StageError>;

    /// One unit of work: wait (bounded) for input, produce output.
    fn process(&mut self, ctx: &mut StageContext) -> Result<Step, StageError>;

    /// Connects late subscribers to this stage's publishers
    /// ([`occ_transport::Publisher::update_connections`]), so that a restarted consumer gets
    /// the producer's history even while this stage has nothing to send (lock-step). The
    /// runtime calls it with every heartbeat; the default does nothing.
    fn connect_outputs(&self) -> Result<(), StageError> {
        Ok(())
    }

    /// Release resources, flush outputs. The default does nothing.
    fn stop(&mut self, ctx: &mut StageContext) -> Result<(), StageError> {
        let _ = ctx;
        Ok(())
    }
}

/// What a stage gets from the runtime: its name and arguments, the transport, the clock, the
/// statistics and the stop flag.
#[derive(Debug)]
pub struct StageContext {
    /// The runtime's status port (`None` until the runtime opened it); declared before
    /// `transport`, so that it is dropped before the node that made it.
    status: Option<StatusPublisher>,
    args: StageArgs,
    transport: Transport,
    clock: Arc<dyn Clock>,
    log_clock: Option<LogClock>,
    mono: SystemMonotonicClock,
    stats: StageStats,
    stop: Arc<AtomicBool>,
    heartbeat_period_ns: i64,
    next_heartbeat_mono_ns: i64,
    step_input_mono_ns: Option<i64>,
    /// The lineage of this step's stamp: the primary input's frame and its receive time.
    step_lineage: Option<(FrameHeader, i64)>,
    /// The newest primary input taken (its `sweep_id`), or `--resume-after-sweep`: a primary
    /// sample at or below it that comes again is skipped (see [`Self::receive`]).
    primary_watermark: Option<PrimaryWatermark>,
    /// The restart's [`Self::send_lost_gradients_marker`] was sent (once a process).
    lost_marker_sent: bool,
}

/// A sample from [`StageContext::receive_or_replay`].
#[derive(Debug)]
pub enum Incoming<H: WireHeader> {
    /// Work to do: recorded as this step's input.
    New(Received<H>),
    /// A primary input that this node already finished (before a restart, or a repeat).
    Replay(Received<H>),
}

/// What [`StageContext::receive`] skips on the primary input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PrimaryWatermark {
    /// A restart: every sweep id up to this one was done by the previous process.
    ResumeAfter(u64),
    /// The newest primary sample's sweep id: the same id again is a repeat.
    Newest(u64),
}

impl PrimaryWatermark {
    /// Whether a primary sample of `sweep_id` was already done.
    fn covers(self, sweep_id: u64) -> bool {
        match self {
            Self::ResumeAfter(last) => sweep_id <= last,
            Self::Newest(newest) => sweep_id == newest,
        }
    }
}

impl StageContext {
    fn new(args: StageArgs, stop: Arc<AtomicBool>) -> Result<Self, StageError> {
        args.validate()?;
        let transport = Transport::new(&args.transport_config(), &args.node)?;
        let (clock, log_clock): (Arc<dyn Clock>, _) = match args.clock {
            ClockMode::Monotonic => (Arc::new(SystemMonotonicClock), None),
            ClockMode::Log => {
                let log = LogClock::new(0);
                (Arc::new(log.clone()), Some(log))
            }
        };
        let primary_watermark = args.resume_after_sweep.map(PrimaryWatermark::ResumeAfter);
        let heartbeat_period_ns = i64::try_from(args.heartbeat_ms)
            .unwrap_or(i64::MAX / 1_000_000)
            .saturating_mul(1_000_000);
        Ok(Self {
            status: None,
            args,
            transport,
            clock,
            log_clock,
            mono: SystemMonotonicClock,
            stats: StageStats::default(),
            stop,
            heartbeat_period_ns,
            next_heartbeat_mono_ns: 0,
            step_input_mono_ns: None,
            step_lineage: None,
            primary_watermark,
            lost_marker_sent: false,
        })
    }

    /// This node's name.
    pub fn node(&self) -> &str {
        &self.args.node
    }

    /// The common arguments.
    pub fn args(&self) -> &StageArgs {
        &self.args
    }

    /// The transport node (open publishers and subscribers from it in `init`).
    pub fn transport(&self) -> &Transport {
        &self.transport
    }

    /// The injected clock: host-monotonic onboard, log time in replay.
    pub fn clock(&self) -> &Arc<dyn Clock> {
        &self.clock
    }

    /// The injected clock's time, nanoseconds.
    pub fn now_ns(&self) -> i64 {
        self.clock.now_ns()
    }

    /// The log clock in `--clock log` (for ingest, which advances it), else `None`.
    pub fn log_clock(&self) -> Option<&LogClock> {
        self.log_clock.as_ref()
    }

    /// Host-monotonic time in nanoseconds: what `publish_mono_ns` and `ingest_mono_ns` carry.
    /// Use it for latency stamps, never for the stage's logic (that is [`Self::now_ns`]).
    pub fn mono_now_ns(&self) -> i64 {
        self.mono.now_ns()
    }

    /// Stamp a frame about to be published: `publish_mono_ns` = now (host-monotonic).
    pub fn stamp_publish(&self, frame: &mut FrameHeader) {
        frame.publish_mono_ns = self.mono_now_ns();
    }

    /// Train mode, a restarted stage: sends on its gradient edge `publisher` the
    /// [`occ_msg::FrameFlags::LOST_THROUGH`] message of the last input its predecessor
    /// finished (`--resume-after-sweep`), a zero `[dims]` f32 payload, as the publisher's
    /// next `sequence` (then advanced). Once a process: a stage calls it at the start of
    /// every step, and a first start (no such flag) or a later call sends nothing.
    pub fn send_lost_gradients_marker(
        &mut self,
        publisher: &Publisher<TensorHeader>,
        dims: &[usize],
        sequence: &mut u64,
    ) -> Result<(), StageError> {
        let Some(after) = self.args().resume_after_sweep else {
            return Ok(());
        };
        if self.lost_marker_sent {
            return Ok(());
        }
        let mut frame = occ_msg::lost_gradients_marker(after, *sequence);
        self.stamp_publish(&mut frame);
        let header = TensorHeader::new(frame, occ_msg::DType::F32, dims, [0.0; 12])
            .ok_or_else(|| StageError::runtime("tensor header", "rank above MAX_RANK"))?;
        let values: usize = dims.iter().product();
        let mut loan = publisher.loan(values * size_of::<f32>())?;
        *loan.header_mut() = header;
        loan.payload_f32_mut()?.fill(0.0);
        loan.send()?;
        *sequence += 1;
        self.lost_marker_sent = true;
        tracing::warn!(
            after_sweep_id = after,
            "restarted: told the trainer that the gradients the previous process had not sent are lost"
        );
        Ok(())
    }

    /// Whether a stop was requested (SIGTERM, SIGINT, or [`Self::request_stop`]). A long
    /// `process` should check it and return.
    pub fn stop_requested(&self) -> bool {
        self.stop.load(Ordering::Acquire) || signal::stop_signalled()
    }

    /// Request a cooperative stop: the loop ends after this step.
    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::Release);
    }

    /// Count `n` items of input this stage dropped itself (points past `max_points`): they
    /// reach the stage table and the latency report as `discarded`.
    pub fn record_discarded(&mut self, n: u64) {
        self.stats.record_discarded(n);
    }

    /// Register an input for drop accounting (call once per input port, in `init`).
    pub fn input(&mut self) -> InputId {
        self.stats.add_input()
    }

    /// Account for an input sample as its processing starts: sequence gaps count as drops, the
    /// queue wait (`publish_mono_ns` to now) is recorded, the step's processing time is measured
    /// from now, and in `--clock log` the clock advances to its `sensor_time_ns`.
    /// [`Self::receive`] calls it for you.
    pub fn record_input(&mut self, input: InputId, frame: &FrameHeader) {
        let now = self.mono_now_ns();
        let dropped = self.stats.record_sequence(input, frame.sequence);
        if dropped > 0 {
            tracing::debug!(
                input = input.0,
                sequence = frame.sequence,
                dropped,
                "input sequence gap"
            );
        }
        if frame.publish_mono_ns > 0 {
            self.stats
                .record_queue_wait(now.saturating_sub(frame.publish_mono_ns));
        }
        if let Some(log) = &self.log_clock {
            log.advance_to(frame.sensor_time_ns);
        }
        self.step_input_mono_ns.get_or_insert(now);
        if input == InputId(0) && self.step_lineage.is_none() {
            self.step_lineage = Some((*frame, now));
        }
    }

    /// Name this step's lineage: the frame its stamp on `<node>/stamps` carries (by default the
    /// first sample of the primary input, the first input registered, recorded in the step).
    /// A source stage (ingest) calls it with the frame it published; the receive time is now.
    pub fn set_lineage(&mut self, frame: &FrameHeader) {
        let now = self.mono_now_ns();
        self.step_lineage = Some((*frame, now));
    }

    /// How long `process` may block before the next heartbeat is due (at least 1 ms).
    pub fn wait_budget(&self) -> Duration {
        let left_ns = self
            .next_heartbeat_mono_ns
            .saturating_sub(self.mono_now_ns())
            .clamp(1_000_000, self.heartbeat_period_ns.max(1_000_000));
        Duration::from_nanos(u64::try_from(left_ns).unwrap_or(1_000_000))
    }

    /// Wait for the next sample on `subscriber`, for at most `timeout` and at most the
    /// [`Self::wait_budget`], and record it as `input` ([`Self::record_input`]). `Ok(None)` on
    /// timeout, a stop request, or a signal that interrupted the wait.
    ///
    /// On the primary input (the first registered) a sample that was already done is
    /// skipped, counted as discarded, and `Ok(None)` returned ([`Self::receive_or_replay`]
    /// says which).
    pub fn receive<H: WireHeader>(
        &mut self,
        subscriber: &Subscriber<H>,
        input: InputId,
        timeout: Duration,
    ) -> Result<Option<Received<H>>, StageError> {
        match self.receive_or_replay(subscriber, input, timeout)? {
            Some(Incoming::New(sample)) => Ok(Some(sample)),
            Some(Incoming::Replay(sample)) => {
                tracing::info!(
                    service = subscriber.service(),
                    sweep_id = sample.header().frame().sweep_id,
                    "a primary input already done came again; skipped"
                );
                self.stats.record_discarded(1);
                Ok(None)
            }
            None => Ok(None),
        }
    }

    /// [`Self::receive`] for a stage that keeps state across samples (the voxelizer's
    /// history): a primary sample that was already done comes as [`Incoming::Replay`], not
    /// recorded (no stamp, no statistics), for the stage to rebuild its state from. Already
    /// done: the newest primary sweep id again (a restarted producer sends its last output
    /// once more), and after a restart (`--resume-after-sweep N`) every sweep id up to `N`
    /// (the producer's history hands the new process what its predecessor finished).
    pub fn receive_or_replay<H: WireHeader>(
        &mut self,
        subscriber: &Subscriber<H>,
        input: InputId,
        timeout: Duration,
    ) -> Result<Option<Incoming<H>>, StageError> {
        if self.stop_requested() {
            return Ok(None);
        }
        match subscriber.receive_timeout(timeout.min(self.wait_budget())) {
            Ok(Some(sample)) => {
                let frame = *sample.header().frame();
                if input == InputId(0) {
                    if self
                        .primary_watermark
                        .is_some_and(|mark| mark.covers(frame.sweep_id))
                    {
                        return Ok(Some(Incoming::Replay(sample)));
                    }
                    self.primary_watermark = Some(PrimaryWatermark::Newest(frame.sweep_id));
                }
                self.record_input(input, &frame);
                Ok(Some(Incoming::New(sample)))
            }
            Ok(None) | Err(TransportError::Interrupted { .. }) => Ok(None),
            Err(e) => Err(e.into()),
        }
    }

    /// The statistics so far.
    pub fn stats(&mut self) -> StatsSnapshot {
        self.stats.snapshot()
    }
}

/// How a run ended: the exit, the final statistics, and the error if there was one.
#[derive(Debug)]
pub struct StageOutcome {
    /// Clean, failure or configuration error.
    pub exit: StageExit,
    /// The statistics at the end of the run.
    pub stats: StatsSnapshot,
    /// The error that ended the run, if any.
    pub error: Option<StageError>,
}

impl StageOutcome {
    fn failed(error: StageError, stats: StatsSnapshot) -> Self {
        Self {
            exit: StageExit::of(&error),
            stats,
            error: Some(error),
        }
    }
}

/// Publishes the stage's status on `<node>/status`.
#[derive(Debug)]
struct StatusPublisher {
    publisher: Publisher<StageStatus>,
    template: StageStatus,
    sequence: u64,
}

impl StatusPublisher {
    fn new(ctx: &StageContext) -> Result<Self, StageError> {
        let spec = status_spec(&ctx.args.node, &ctx.args.graph_hash);
        let publisher = ctx.transport.publisher::<StageStatus>(&spec)?;
        let mut template = StageStatus::for_node(&ctx.args.node);
        template.heartbeat_period_ns = ctx.heartbeat_period_ns;
        Ok(Self {
            publisher,
            template,
            sequence: 0,
        })
    }

    fn publish(&mut self, ctx: &mut StageContext, state: StageState) -> Result<(), StageError> {
        let stats = ctx.stats.snapshot();
        let mono_ns = ctx.mono_now_ns();
        let mut status = self.template;
        status.frame.sequence = self.sequence;
        status.frame.publish_mono_ns = mono_ns;
        status.frame.sensor_time_ns = ctx.now_ns();
        status.state = state as u32;
        status.processed = stats.processed;
        status.idle_steps = stats.idle_steps;
        status.inputs = stats.inputs;
        status.drops = stats.drops;
        status.discarded = stats.discarded;
        status.last_processing_ns = stats.last_processing_ns;
        status.processing_p50_ns = stats.processing_p50_ns;
        status.processing_p99_ns = stats.processing_p99_ns;
        status.processing_max_ns = stats.processing_max_ns;
        status.queue_wait_p50_ns = stats.queue_wait_p50_ns;
        status.queue_wait_p99_ns = stats.queue_wait_p99_ns;
        status.queue_wait_max_ns = stats.queue_wait_max_ns;
        status.mono_ns = mono_ns;
        status.clock_ns = status.frame.sensor_time_ns;
        self.publisher
            .publish_with(0, |header, _| *header = status)?;
        self.sequence += 1;
        ctx.next_heartbeat_mono_ns = mono_ns.saturating_add(ctx.heartbeat_period_ns);
        tracing::trace!(sequence = status.frame.sequence, ?state, "status");
        Ok(())
    }

    /// Publish a final state; a failure here is logged, not returned (the run's outcome wins).
    fn publish_final(&mut self, ctx: &mut StageContext, state: StageState) {
        if let Err(e) = self.publish(ctx, state) {
            tracing::warn!(error = %e, ?state, "cannot publish the final status");
        }
    }
}

/// Publishes the stage's lineage stamps on `<node>/stamps`.
#[derive(Debug)]
struct StampPublisher {
    publisher: Publisher<LineageStamp>,
    sequence: u64,
}

impl StampPublisher {
    fn new(ctx: &StageContext) -> Result<Self, StageError> {
        let spec = stamps_spec(&ctx.args.node, &ctx.args.graph_hash);
        let publisher = ctx.transport.publisher::<LineageStamp>(&spec)?;
        Ok(Self {
            publisher,
            sequence: 0,
        })
    }

    fn publish(
        &mut self,
        frame: FrameHeader,
        received_mono_ns: i64,
        done_mono_ns: i64,
    ) -> Result<(), StageError> {
        let stamp = LineageStamp {
            frame,
            received_mono_ns,
            done_mono_ns,
            stamp_sequence: self.sequence,
        };
        self.publisher
            .publish_with(0, |header, _| *header = stamp)?;
        self.sequence += 1;
        Ok(())
    }
}

impl StageContext {
    /// Publishes the stage's status now (a heartbeat when `Running`); without a status
    /// port (before the runtime opened it) nothing.
    fn publish_status(&mut self, state: StageState) -> Result<(), StageError> {
        let Some(mut status) = self.status.take() else {
            return Ok(());
        };
        let result = status.publish(self, state);
        self.status = Some(status);
        result
    }

    /// [`Self::publish_status`] for a final state: a failure is logged, not returned (the
    /// run's outcome wins).
    fn publish_final_status(&mut self, state: StageState) {
        if let Some(mut status) = self.status.take() {
            status.publish_final(self, state);
            self.status = Some(status);
        }
    }

    /// Runs `work`, one long computation that cannot wait for input in between (one
    /// evaluation of a 128-beam sweep takes longer than a hang timeout), on a scoped thread,
    /// while this thread goes on heartbeating every `--heartbeat-ms`. The heartbeats stop
    /// after [`MAX_BUSY_MS`], so that a computation that never ends is still found hung.
    ///
    /// # Errors
    /// A failed heartbeat; [`StageError::Runtime`] if `work` panicked.
    pub fn busy<T: Send>(&mut self, work: impl FnOnce() -> T + Send) -> Result<T, StageError> {
        let deadline_ns = self.mono_now_ns().saturating_add(MAX_BUSY_MS * 1_000_000);
        std::thread::scope(|scope| {
            let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
            let worker = scope.spawn(move || {
                let out = work();
                // the receiver outlives the worker (it is joined below)
                let _ = done_tx.send(());
                out
            });
            loop {
                match done_rx.recv_timeout(self.wait_budget()) {
                    Ok(()) | Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
                    Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                        let now_ns = self.mono_now_ns();
                        if now_ns >= self.next_heartbeat_mono_ns && now_ns < deadline_ns {
                            self.publish_status(StageState::Running)?;
                        }
                    }
                }
            }
            worker.join().map_err(|_| StageError::Runtime {
                what: "a busy computation".into(),
                reason: "it panicked".into(),
            })
        })
    }
}

/// Longest a [`StageContext::busy`] computation is covered by heartbeats, milliseconds.
pub const MAX_BUSY_MS: i64 = 60_000;

/// Run stage `S` in this process with already-parsed arguments, until `stop` is set, a stop
/// signal arrives (if handlers are installed), or the stage is done. For tests and benchmarks
/// that drive a stage in-process; binaries call [`run_stage`].
pub fn run_stage_with<S: Stage>(
    args: StageArgs,
    stage_args: S::Args,
    stop: Arc<AtomicBool>,
) -> StageOutcome {
    let mut ctx = match StageContext::new(args, stop) {
        Ok(ctx) => ctx,
        Err(e) => return StageOutcome::failed(e, StatsSnapshot::default()),
    };
    let ports =
        StatusPublisher::new(&ctx).and_then(|status| Ok((status, StampPublisher::new(&ctx)?)));
    let mut stamps = match ports {
        Ok((status, stamps)) => {
            ctx.status = Some(status);
            stamps
        }
        Err(e) => return StageOutcome::failed(e, StatsSnapshot::default()),
    };
    let outcome = run_lifecycle::<S>(&mut ctx, &mut stamps, stage_args);
    // ports before the node that made them
    drop(stamps);
    ctx.status = None;
    drop(ctx);
    outcome
}

fn run_lifecycle<S: Stage>(
    ctx: &mut StageContext,
    stamps: &mut StampPublisher,
    stage_args: S::Args,
) -> StageOutcome {
    if let Err(e) = ctx.publish_status(StageState::Init) {
        return StageOutcome::failed(e, ctx.stats());
    }
    let mut stage = match S::init(ctx, stage_args) {
        Ok(stage) => stage,
        Err(e) => {
            ctx.publish_final_status(StageState::Failed);
            return StageOutcome::failed(e, ctx.stats());
        }
    };
    if let Err(e) = ctx.publish_status(StageState::Ready) {
        drop(stage);
        return StageOutcome::failed(e, ctx.stats());
    }
    tracing::info!(heartbeat_ms = ctx.args.heartbeat_ms, clock = ?ctx.args.clock, "ready");

    let mut failure = process_loop(&mut stage, ctx, stamps).err();
    match (&failure, signal::last_stop_signal()) {
        (Some(_), _) => tracing::info!("process failed; stopping"),
        (None, Some(sig)) => tracing::info!(signal = sig, "stop requested by signal"),
        (None, None) => tracing::info!("stopping"),
    }
    ctx.publish_final_status(StageState::Stopping);
    if let Err(e) = stage.stop(ctx) {
        match &failure {
            // the process error is the one returned; this one is only logged
            Some(_) => tracing::error!(error = %e, "stop failed after a process failure"),
            None => failure = Some(e),
        }
    }
    drop(stage);
    let stats = ctx.stats();
    match failure {
        Some(e) => {
            ctx.publish_final_status(StageState::Failed);
            StageOutcome::failed(e, stats)
        }
        None => {
            ctx.publish_final_status(StageState::Stopped);
            tracing::info!(
                processed = stats.processed,
                drops = stats.drops,
                processing_p50_ns = stats.processing_p50_ns,
                processing_p99_ns = stats.processing_p99_ns,
                queue_wait_p99_ns = stats.queue_wait_p99_ns,
                "stopped"
            );
            StageOutcome {
                exit: StageExit::Clean,
                stats,
                error: None,
            }
        }
    }
}

fn process_loop<S: Stage>(
    stage: &mut S,
    ctx: &mut StageContext,
    stamps: &mut StampPublisher,
) -> Result<(), StageError> {
    loop {
        if ctx.stop_requested() {
            return Ok(());
        }
        if ctx.mono_now_ns() >= ctx.next_heartbeat_mono_ns {
            ctx.publish_status(StageState::Running)?;
            if let Err(e) = stage.connect_outputs() {
                // a subscriber that died mid-connection; the next heartbeat tries again
                tracing::debug!(error = %e, "connecting late subscribers failed");
            }
        }
        ctx.step_input_mono_ns = None;
        ctx.step_lineage = None;
        let start_ns = ctx.mono_now_ns();
        let step = match stage.process(ctx) {
            Ok(step) => step,
            Err(e) if e.is_interrupted() => Step::Idle,
            Err(e) => return Err(e),
        };
        match step {
            Step::Continue => {
                let from_ns = ctx.step_input_mono_ns.unwrap_or(start_ns);
                let done_ns = ctx.mono_now_ns();
                ctx.stats.record_processed(done_ns.saturating_sub(from_ns));
                if let Some((frame, received_ns)) = ctx.step_lineage.take() {
                    stamps.publish(frame, received_ns, done_ns)?;
                }
            }
            Step::Idle => ctx.stats.record_idle(),
            Step::Done => {
                // a last unit of work (an end-of-log sample) still gets its stamp
                if let Some((frame, received_ns)) = ctx.step_lineage.take() {
                    stamps.publish(frame, received_ns, ctx.mono_now_ns())?;
                }
                tracing::info!("stage is done");
                return Ok(());
            }
        }
    }
}

#[derive(Debug, Parser)]
#[command(about = "An occ stage process (started by the occ supervisor)")]
struct Cli<A: Args> {
    #[command(flatten)]
    common: StageArgs,
    #[command(flatten)]
    stage: A,
}

fn init_tracing() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    // A second initialisation (a test driving two stages) keeps the first subscriber.
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// The one entry point of a stage binary: `fn main() -> ExitCode { run_stage::<MyStage>(std::env::args_os()) }`.
///
/// Parses [`StageArgs`] and `S::Args` from `args` (the first item is the program name), sets up
/// `tracing` (`RUST_LOG`, default `info`, to stderr), asks for SIGTERM when the parent dies
/// (`PR_SET_PDEATHSIG`), installs SIGTERM/SIGINT handlers that request a cooperative stop, and
/// runs the lifecycle: status `Init`, `init`, status `Ready`, `process` in a loop with a
/// `Running` heartbeat every `--heartbeat-ms`, then status `Stopping`, `stop`, and status
/// `Stopped` (or `Failed`).
///
/// Exit codes: [`EXIT_OK`] (0) after a clean stop; [`EXIT_FAILURE`] (1) after a runtime
/// failure (restartable); [`EXIT_CONFIG`] (78, `EX_CONFIG`) for bad arguments or a
/// configuration error in `init` (never restart). `--help` exits with 0.
pub fn run_stage<S: Stage>(
    args: impl IntoIterator<Item = impl Into<OsString> + Clone>,
) -> ExitCode {
    run_stage_exit::<S>(args).into()
}

/// [`run_stage`], returning the [`StageExit`] instead of the process exit code.
pub fn run_stage_exit<S: Stage>(
    args: impl IntoIterator<Item = impl Into<OsString> + Clone>,
) -> StageExit {
    let cli = match Cli::<S::Args>::try_parse_from(args) {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return match e.kind() {
                clap::error::ErrorKind::DisplayHelp | clap::error::ErrorKind::DisplayVersion => {
                    StageExit::Clean
                }
                _ => StageExit::Config,
            };
        }
    };
    init_tracing();
    let span = tracing::info_span!("stage", node = %cli.common.node);
    let _entered = span.enter();
    if let Err(e) = signal::set_parent_death_signal() {
        tracing::warn!(error = %e, "cannot ask to die with the parent");
    }
    if let Err(e) = signal::install_stop_handlers() {
        tracing::error!(error = %e, "cannot install signal handlers");
        return StageExit::Failure;
    }
    let outcome = run_stage_with::<S>(cli.common, cli.stage, Arc::new(AtomicBool::new(false)));
    if let Some(e) = &outcome.error {
        tracing::error!(error = %e, exit_code = outcome.exit.code(), "stage ended with an error");
    }
    outcome.exit
}
