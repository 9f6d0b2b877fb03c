//! occ's stage runtime: each service binary is ordinary Rust behind one entry point.
//!
//! A stage implements [`Stage`] (`init`, `process`, `stop`) and its `main` calls
//! [`run_stage`]. The runtime parses the common arguments ([`StageArgs`]: `--prefix`, `--node`,
//! `--graph-hash`, `--heartbeat-ms`, `--clock monotonic|log`, `--iceoryx-root`), sets up
//! `tracing`, asks to die with the supervisor (`PR_SET_PDEATHSIG`), turns SIGTERM/SIGINT into a
//! cooperative stop, and drives the lifecycle, publishing a [`StageStatus`] on `<node>/status`
//! at every state change and every heartbeat period. The supervisor reads it with a
//! [`StatusWatcher`].
//!
//! ```no_run
//! use std::process::ExitCode;
//! use std::time::Duration;
//! use occ_msg::{DType, FrameHeader};
//! use occ_stage::{InputId, NoArgs, Stage, StageContext, StageError, Step, run_stage};
//! use occ_transport::{QosSpec, ServiceSpec, Subscriber};
//!
//! struct Sink { input: Subscriber<FrameHeader>, id: InputId }
//!
//! impl Stage for Sink {
//!     type Args = NoArgs;
//!     fn init(ctx: &mut StageContext, _: NoArgs) -> Result<Self, StageError> {
//!         let spec = ServiceSpec::tensor("plans", DType::U8, &[0], &ctx.args().graph_hash, QosSpec::default());
//!         let input = ctx.transport().subscriber(&spec)?;
//!         Ok(Self { input, id: ctx.input() })
//!     }
//!     fn process(&mut self, ctx: &mut StageContext) -> Result<Step, StageError> {
//!         match ctx.receive(&self.input, self.id, Duration::from_millis(100))? {
//!             Some(_sample) => Ok(Step::Continue), // the work goes here
//!             None => Ok(Step::Idle),
//!         }
//!     }
//! }
//!
//! fn main() -> ExitCode {
//!     run_stage::<Sink>(std::env::args_os())
//! }
//! ```
//!
//! # Exit codes
//! | code | meaning | supervisor |
//! |---|---|---|
//! | 0 ([`EXIT_OK`]) | clean stop: a stop request (SIGTERM, SIGINT) or `Step::Done`, then `stop` | done |
//! | 1 ([`EXIT_FAILURE`]) | runtime failure in `init`, `process` or `stop`, or of the transport | restart by policy |
//! | 78 ([`EXIT_CONFIG`], `EX_CONFIG`) | bad arguments, or an `init` error of class [`ErrorClass::Config`] (including a service opened with another graph's attributes, types or QoS) | never restart |
//!
//! A stage killed by a signal has no exit code; the supervisor treats it as a failure.
//!
//! # Clocks
//! [`StageContext::now_ns`] is the injected clock: host-monotonic onboard
//! ([`SystemMonotonicClock`], `CLOCK_MONOTONIC`, one epoch for every process), a
//! [`occ_clock::LogClock`] in replay, advanced to the `sensor_time_ns` of each input the stage
//! records. Heartbeats, statistics and `publish_mono_ns` always use host-monotonic time, so
//! latencies and queue waits compare across processes.
//!
//! # Heartbeats
//! iceoryx2 ports are single-threaded, so heartbeats come from the stage's own loop, between
//! `process` steps: a `process` must return within about one heartbeat period
//! ([`StageContext::wait_budget`]). `init` sends no heartbeats; the supervisor waits for
//! `Ready` with its own start-up timeout.

mod clock;
pub mod edges;
mod error;
mod notify;
mod runtime;
mod signal;
mod stamp;
mod stats;
mod status;
mod watcher;

pub use clock::SystemMonotonicClock;
pub use error::{ErrorClass, StageError};
pub use notify::{NOTIFY_SOCKET_ENV, SdNotify, sd_notify, sd_notify_to};
pub use runtime::{
    ClockMode, EXIT_CONFIG, EXIT_FAILURE, EXIT_OK, GRID_RESTART_HISTORY, Incoming, MAX_BUSY_MS,
    MAX_RESTART_HISTORY, NoArgs, Stage, StageArgs, StageContext, StageExit, StageOutcome, Step,
    run_stage, run_stage_exit, run_stage_with,
};
pub use signal::{install_stop_handlers, set_parent_death_signal, stop_signalled};
pub use stamp::{
    LINEAGE_STAMP_TYPE, LineageStamp, STAMP_BUFFER, STAMP_SUBSCRIBERS, stamps_service_name,
    stamps_spec,
};
pub use stats::{DurationWindow, InputId, STATS_WINDOW, StageStats, StatsSnapshot};
pub use status::{
    NODE_NAME_BYTES, STAGE_STATUS_TYPE, STATUS_SUBSCRIBERS, StageState, StageStatus, node_id_hash,
    status_service_name, status_spec,
};
pub use watcher::{Health, StatusWatcher};
