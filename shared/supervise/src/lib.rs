//! Supervision of occ's process graph: the library behind `occ run | replay | profile`.
//!
//! A [`Supervisor`] owns the stage processes of one [`occ_graph::Graph`]:
//!
//! - [`Supervisor::start`] removes the stale shared memory of dead processes under the graph's
//!   transport prefix ([`occ_transport::cleanup_dead_nodes`]), then starts every stage in
//!   reverse topological order (consumers first and the source last, so that no subscriber
//!   misses the first samples) with the common stage arguments (`--prefix --node --graph-hash
//!   --heartbeat-ms --clock [--iceoryx-root]`, then the flags derived from the graph file for
//!   occ's own binaries ([`stage_flags`]), then the node's `args`), and waits for each to
//!   publish `Ready` ([`occ_stage::StatusWatcher::wait_ready`], `ready_timeout_ms`) before the
//!   next. Every process is spawned from one long-lived thread, because `PR_SET_PDEATHSIG`
//!   follows the thread that forked; the supervisor also sets it before `exec` and refuses to
//!   run a stage whose parent already died.
//! - [`Supervisor::watch`] (or [`Supervisor::watch_until`], [`Supervisor::poll`]) reaps exits
//!   and checks heartbeats against `heartbeat_timeout_ms`. A failed stage (exit code other than
//!   0 and 78, a signal, missed heartbeats, no `Ready` in time) is killed if needed, reaped, and
//!   restarted by its [`occ_graph::RestartPolicy`]: within `max_restarts`, after
//!   [`occ_graph::RestartPolicy::backoff_for_ms`] (doubling). A configuration error (exit code
//!   78) is never restarted: the whole graph stops with [`SuperviseError::Config`] naming the
//!   node. A stage that exits with 0 is finished and not restarted.
//! - [`Supervisor::stop`]: SIGTERM (the stage runtime's cooperative stop request), after
//!   `stop_timeout_ms` SIGTERM again, after another `stop_timeout_ms` SIGKILL; every child is
//!   reaped; then the graph's shared memory is removed
//!   ([`occ_transport::remove_graph_remnants`]) so that nothing of it stays in `/dev/shm`.
//!
//! [`Supervisor::stages`] reports each stage's state, restarts, hangs, last exit, how far its
//! stop had to go and its latest published status (statistics). With `NOTIFY_SOCKET` set the
//! supervisor sends `READY=1` after start, `WATCHDOG=1` while watching, `STOPPING=1` at stop.
//!
//! Binaries are found by a [`BinaryResolver`]: next to the current executable by default,
//! overridable per kind or binary name.
//!
//! ```no_run
//! use std::sync::Arc;
//! use std::sync::atomic::AtomicBool;
//! use occ_supervise::{BinaryResolver, Supervisor};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let graph = occ_graph::load(std::path::Path::new("deploy/onboard.toml"))?;
//! let clock = Arc::new(occ_clock::SystemMonotonicClock::new());
//! let mut sup = Supervisor::new(&graph, BinaryResolver::next_to_current_exe(), clock)?;
//! sup.start()?;
//! let stop = AtomicBool::new(false); // set from a signal handler
//! sup.watch(&stop)?;
//! sup.stop()?;
//! # Ok(()) }
//! ```

mod error;
mod flags;
mod prefix_lock;
mod resolve;
mod spawner;
mod supervisor;

pub use error::{FailureReason, SuperviseError};
pub use flags::{service_flag, stage_flags, train_lead_sweeps};
pub use prefix_lock::run_state_path;
pub use resolve::BinaryResolver;
pub use supervisor::{
    ExitInfo, StageReport, StageRunState, StopEscalation, Supervisor, TapId, WatchEnd,
};
