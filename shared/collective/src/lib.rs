//! The all-reduce of data-parallel training (`occ train --workers N`, or `--rank R --world N
//! --coordinator HOST:PORT` across machines).
//!
//! A job is `world` processes, one per rank. They meet at a **rendezvous**: rank 0 listens on
//! the coordinator's port, every other rank connects to it and says where its data port is,
//! and rank 0 answers every rank with the whole list. The ranks then connect to each other
//! through the **engine**, timely dataflow's communication layer (`timely_communication`: a
//! TCP connection between every two processes, serialised typed channels, one worker
//! thread per process). An all-reduce sends this rank's buffer to every rank and sums the
//! `world` buffers in rank order, so the sum is the same on every rank to the bit.
//!
//! burn's own collective (`burn-collective`) was the first choice. It is not used:
//! - it has no release for burn 0.22, the burn the network trains with;
//! - with 0.21.0, the second multi-node all-reduce of a job never returns (its
//!   synchronisation clears a copy of the list of peers that synced, not the list);
//! - registering again for each call returned a buffer that was not reduced at all.
//!
//! The reports are in `docs/upstream/burn-collective-0.21.md`.
//!
//! Every call is bounded. The engine's calls block without a limit (its connections retry
//! forever), so they run on the engine's thread and the caller waits at most
//! [`JoinSpec::timeout`]. A rank that cannot reach the coordinator, or a peer that died, is
//! then a [`CollectiveError`] that says which, never a hang. A failed collective refuses
//! every later call: a job restarts from its last checkpoint, never from a partial step.
//!
//! ```no_run
//! use occ_collective::{Collective, JoinSpec};
//! # fn main() -> Result<(), occ_collective::CollectiveError> {
//! let spec = JoinSpec::local(0, 2, 29_500);
//! let collective = Collective::join(&spec)?;
//! let sum = collective.all_reduce_sum(vec![1.0, 2.0])?; // the same on every rank
//! # let _ = sum;
//! # Ok(())
//! # }
//! ```

pub mod bridge;
mod rendezvous;

use std::collections::BTreeMap;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use timely_communication::{Bytesable, Config, Pull as _, Push as _};

/// The default limit on one collective call: the rendezvous, or one all-reduce (a batch's
/// gradients: every rank reaches its step within a batch's compute of the others).
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(120);

/// How often the engine's thread looks for a part that has not come.
const POLL: Duration = Duration::from_millis(20);

/// Where a rank joins a job.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JoinSpec {
    /// This worker's rank, `0..world`. Rank 0 hosts the rendezvous.
    pub rank: u32,
    /// The number of workers.
    pub world: u32,
    /// `HOST:PORT` of the coordinator (rank 0 listens on PORT on every interface).
    pub coordinator: String,
    /// The host the other ranks reach this rank at (its data port).
    pub advertise: String,
    /// This rank's data port (the engine's connections from the other ranks).
    pub data_port: u16,
    /// The most one collective call may take.
    pub timeout: Duration,
}

impl JoinSpec {
    /// A job on this machine: coordinator `127.0.0.1:port`, and rank `r` serving its data on
    /// `port + 1 + r`.
    #[must_use]
    pub fn local(rank: u32, world: u32, port: u16) -> Self {
        Self {
            rank,
            world,
            coordinator: format!("127.0.0.1:{port}"),
            advertise: "127.0.0.1".to_string(),
            data_port: default_data_port(port, rank),
            timeout: DEFAULT_TIMEOUT,
        }
    }

    /// The coordinator's port.
    ///
    /// # Errors
    /// [`CollectiveError::Spec`] if `coordinator` is not `HOST:PORT`.
    pub fn coordinator_port(&self) -> Result<u16, CollectiveError> {
        let (host, port) = self.coordinator.rsplit_once(':').ok_or_else(|| {
            CollectiveError::Spec(format!(
                "--coordinator {:?}: expected HOST:PORT",
                self.coordinator
            ))
        })?;
        if host.is_empty() {
            return Err(CollectiveError::Spec(format!(
                "--coordinator {:?}: no host",
                self.coordinator
            )));
        }
        port.parse::<u16>().ok().filter(|p| *p > 0).ok_or_else(|| {
            CollectiveError::Spec(format!(
                "--coordinator {:?}: the port must be 1-65535",
                self.coordinator
            ))
        })
    }

    fn validate(&self) -> Result<u16, CollectiveError> {
        if self.world == 0 {
            return Err(CollectiveError::Spec("--world must be at least 1".into()));
        }
        if self.rank >= self.world {
            return Err(CollectiveError::Spec(format!(
                "--rank {} is outside 0..{} (--world {})",
                self.rank, self.world, self.world
            )));
        }
        if self.timeout.is_zero() {
            return Err(CollectiveError::Spec(
                "the collective timeout must be above 0".into(),
            ));
        }
        let port = self.coordinator_port()?;
        if self.data_port == 0 {
            return Err(CollectiveError::Spec(
                "the data port must be 1-65535".into(),
            ));
        }
        if self.advertise.is_empty() || self.advertise.contains(char::is_whitespace) {
            return Err(CollectiveError::Spec(format!(
                "--advertise {:?}: a host name or address",
                self.advertise
            )));
        }
        if self.rank == 0 && self.data_port == port {
            return Err(CollectiveError::Spec(format!(
                "rank 0's data port {} is the coordinator's",
                self.data_port
            )));
        }
        Ok(port)
    }
}

/// Rank `rank`'s data port when none is given: after the coordinator's, one per rank, so
/// that the ranks of one machine do not collide.
#[must_use]
pub fn default_data_port(coordinator_port: u16, rank: u32) -> u16 {
    let port = u32::from(coordinator_port) + 1 + rank;
    u16::try_from(port).unwrap_or(u16::MAX)
}

/// Why a collective call failed.
#[derive(Debug, thiserror::Error)]
pub enum CollectiveError {
    /// A bad rank, world, address or port.
    #[error("data-parallel settings: {0}")]
    Spec(String),
    /// The coordinator's port is held by another process.
    #[error("rank 0 cannot host the coordinator on port {port}: {source}")]
    CoordinatorPort {
        /// The port.
        port: u16,
        /// Why it could not be bound.
        #[source]
        source: std::io::Error,
    },
    /// The rendezvous did not complete in time.
    #[error(
        "rank {rank}: the rendezvous at the coordinator {coordinator} did not complete in {secs} s: {why}"
    )]
    Rendezvous {
        /// This rank.
        rank: u32,
        /// The coordinator's address.
        coordinator: String,
        /// The limit.
        secs: u64,
        /// What was missing.
        why: String,
    },
    /// Another rank's settings do not match this job's.
    #[error("rank {rank}: the rendezvous refused the job: {reason}")]
    Refused {
        /// This rank.
        rank: u32,
        /// Why.
        reason: String,
    },
    /// An all-reduce did not complete in time.
    #[error(
        "rank {rank}: all-reduce {index} did not complete in {secs} s: no part from rank(s) {missing:?} (a rank died or stalled)"
    )]
    Timeout {
        /// This rank.
        rank: u32,
        /// Which all-reduce of the job (0-based).
        index: u64,
        /// The limit.
        secs: u64,
        /// The ranks whose part had not come.
        missing: Vec<u32>,
    },
    /// The engine failed (its connections between the ranks broke).
    #[error("rank {rank}: the collective engine: {reason}")]
    Engine {
        /// This rank.
        rank: u32,
        /// What failed.
        reason: String,
    },
    /// The collective is unusable after an earlier failure.
    #[error("rank {0}: the collective failed earlier and cannot be used")]
    Failed(u32),
}

/// One rank's part of one all-reduce, as the engine carries it: rank (u32), index (u64),
/// length (u64), then the values, little-endian.
#[derive(Debug, Clone)]
struct Part {
    rank: u32,
    index: u64,
    values: Vec<f32>,
}

const PART_HEADER: usize = 4 + 8 + 8;

impl Bytesable for Part {
    fn from_bytes(bytes: timely_bytes::arc::Bytes) -> Self {
        let b: &[u8] = &bytes;
        let word = |at: usize, n: usize| -> u64 {
            b.get(at..at + n).map_or(u64::MAX, |s| {
                s.iter()
                    .rev()
                    .fold(0u64, |acc, &x| (acc << 8) | u64::from(x))
            })
        };
        let rank = u32::try_from(word(0, 4)).unwrap_or(u32::MAX);
        let index = word(4, 8);
        let len = usize::try_from(word(12, 8)).unwrap_or(0);
        let values = b
            .get(PART_HEADER..)
            .unwrap_or(&[])
            .chunks_exact(4)
            .take(len)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect::<Vec<_>>();
        // a malformed part (never made by this crate) reads as rank u32::MAX, which no
        // all-reduce waits for
        if values.len() == len {
            Self {
                rank,
                index,
                values,
            }
        } else {
            Self {
                rank: u32::MAX,
                index,
                values: Vec::new(),
            }
        }
    }

    fn length_in_bytes(&self) -> usize {
        PART_HEADER + 4 * self.values.len()
    }

    fn into_bytes<W: std::io::Write>(&self, writer: &mut W) {
        let mut out = Vec::with_capacity(self.length_in_bytes());
        out.extend_from_slice(&self.rank.to_le_bytes());
        out.extend_from_slice(&self.index.to_le_bytes());
        out.extend_from_slice(&(self.values.len() as u64).to_le_bytes());
        for v in &self.values {
            out.extend_from_slice(&v.to_le_bytes());
        }
        // The engine writes into its own buffers; a failed write cannot be reported from
        // here, and a part that does not arrive is the peer's timeout.
        let _ = writer.write_all(&out);
    }
}

type ReduceResult = Result<Vec<f32>, CollectiveError>;

/// One rank's membership of a job: joined once, then one all-reduce per call.
#[derive(Debug)]
pub struct Collective {
    rank: u32,
    world: u32,
    timeout: Duration,
    engine: Option<Mutex<EngineHandle>>,
}

struct EngineHandle {
    jobs: Option<Sender<Vec<f32>>>,
    results: Receiver<ReduceResult>,
    guards: Option<timely_communication::WorkerGuards<()>>,
    reduces: u64,
    failed: bool,
}

impl std::fmt::Debug for EngineHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EngineHandle")
            .field("reduces", &self.reduces)
            .field("failed", &self.failed)
            .finish_non_exhaustive()
    }
}

/// How long dropping a collective waits for the engine to close its connections.
const SHUTDOWN_WAIT: Duration = Duration::from_secs(5);

impl Drop for EngineHandle {
    /// Closing the queue ends the engine's loop, and the engine then closes its
    /// connections, which ends the other ranks' receiving side cleanly. That waits for the
    /// other ranks to close theirs; a rank that is gone or keeps its collective would make
    /// it wait for ever, so it is bounded: after [`SHUTDOWN_WAIT`] (or at once, after a
    /// failure) the engine's threads are left to end with the process.
    fn drop(&mut self) {
        self.jobs = None;
        let Some(guards) = self.guards.take() else {
            return;
        };
        if self.failed {
            std::mem::forget(guards);
            return;
        }
        let (done_tx, done_rx) = mpsc::channel();
        let closer = std::thread::Builder::new()
            .name("collective-close".into())
            .spawn(move || {
                drop(guards);
                let _ = done_tx.send(());
            });
        if closer.is_ok() && done_rx.recv_timeout(SHUTDOWN_WAIT).is_err() {
            tracing::warn!(
                secs = SHUTDOWN_WAIT.as_secs(),
                "the collective's connections did not close in time (another rank still holds them); leaving them to the process's end"
            );
        }
    }
}

impl Collective {
    /// Joins the job: the rendezvous (rank 0 hosts it), then the engine's connections to
    /// every rank, at most `spec.timeout` each. A world of one needs neither: its all-reduce
    /// is the buffer itself.
    ///
    /// # Errors
    /// [`CollectiveError::Spec`], [`CollectiveError::CoordinatorPort`],
    /// [`CollectiveError::Rendezvous`], [`CollectiveError::Refused`] or
    /// [`CollectiveError::Engine`].
    pub fn join(spec: &JoinSpec) -> Result<Self, CollectiveError> {
        let port = spec.validate()?;
        if spec.world == 1 {
            return Ok(Self {
                rank: 0,
                world: 1,
                timeout: spec.timeout,
                engine: None,
            });
        }
        let addresses = rendezvous::meet(spec, port)?;
        tracing::info!(
            rank = spec.rank,
            world = spec.world,
            ?addresses,
            "rendezvous done"
        );
        let engine = start_engine(spec, addresses)?;
        tracing::info!(rank = spec.rank, world = spec.world, coordinator = %spec.coordinator, "joined the data-parallel job");
        Ok(Self {
            rank: spec.rank,
            world: spec.world,
            timeout: spec.timeout,
            engine: Some(Mutex::new(engine)),
        })
    }

    /// This rank.
    #[must_use]
    pub fn rank(&self) -> u32 {
        self.rank
    }

    /// The number of ranks.
    #[must_use]
    pub fn world(&self) -> u32 {
        self.world
    }

    /// The element-wise sum of every rank's `buf` (in rank order), the same on every rank.
    /// Every rank must make the same calls, with buffers of the same lengths.
    ///
    /// # Errors
    /// [`CollectiveError::Timeout`] when a peer does not take part in time, or
    /// [`CollectiveError::Engine`]; the collective is then unusable
    /// ([`CollectiveError::Failed`]).
    pub fn all_reduce_sum(&self, buf: Vec<f32>) -> Result<Vec<f32>, CollectiveError> {
        let Some(engine) = &self.engine else {
            return Ok(buf);
        };
        let mut engine = engine
            .lock()
            .map_err(|_| CollectiveError::Failed(self.rank))?;
        if engine.failed {
            return Err(CollectiveError::Failed(self.rank));
        }
        let index = engine.reduces;
        engine.reduces += 1;
        let sent = engine
            .jobs
            .as_ref()
            .is_some_and(|jobs| jobs.send(buf).is_ok());
        if !sent {
            engine.failed = true;
            return Err(CollectiveError::Failed(self.rank));
        }
        // the engine's thread bounds the wait for the parts itself; this bound is for an
        // engine that is stuck elsewhere
        match engine.results.recv_timeout(self.timeout + POLL * 50) {
            Ok(Ok(sum)) => Ok(sum),
            Ok(Err(e)) => {
                engine.failed = true;
                Err(e)
            }
            Err(RecvTimeoutError::Timeout) => {
                engine.failed = true;
                Err(CollectiveError::Timeout {
                    rank: self.rank,
                    index,
                    secs: self.timeout.as_secs(),
                    missing: Vec::new(),
                })
            }
            Err(RecvTimeoutError::Disconnected) => {
                engine.failed = true;
                Err(CollectiveError::Engine {
                    rank: self.rank,
                    reason: "the engine's thread ended (its connections to the other ranks broke: a rank died)".into(),
                })
            }
        }
    }

    /// The number of all-reduces done.
    #[must_use]
    pub fn reduces(&self) -> u64 {
        self.engine
            .as_ref()
            .and_then(|e| e.lock().ok().map(|e| e.reduces))
            .unwrap_or(0)
    }
}

/// Starts the engine over `addresses` (one per rank) and waits for its connections.
fn start_engine(spec: &JoinSpec, addresses: Vec<String>) -> Result<EngineHandle, CollectiveError> {
    let rank = spec.rank;
    let world = spec.world;
    let timeout = spec.timeout;
    let (jobs, job_rx) = mpsc::channel::<Vec<f32>>();
    let (result_tx, results) = mpsc::channel::<ReduceResult>();
    let (ready_tx, ready_rx) = mpsc::channel::<()>();
    // the engine calls the worker closure once, on its own thread; the closure must be
    // `Fn + Sync`, so its one-time state is taken out of a mutex
    let state = Arc::new(Mutex::new(Some((job_rx, result_tx, ready_tx))));
    let config = Config::Cluster {
        threads: 1,
        process: rank as usize,
        addresses,
        report: false,
        zerocopy: false,
    };
    let (guards_tx, guards_rx) = mpsc::channel();
    // `initialize` connects to every rank before it returns, retrying without a limit
    std::thread::Builder::new()
        .name(format!("collective-connect-{rank}"))
        .spawn(move || {
            let guards = timely_communication::initialize(config, move |allocator| {
                let taken = state.lock().ok().and_then(|mut s| s.take());
                if let Some((job_rx, result_tx, ready_tx)) = taken {
                    engine_loop(
                        allocator, rank, world, timeout, &job_rx, &result_tx, &ready_tx,
                    );
                }
            });
            let _ = guards_tx.send(guards);
        })
        .map_err(|e| CollectiveError::Engine {
            rank,
            reason: format!("starting the engine: {e}"),
        })?;
    let guards = match guards_rx.recv_timeout(timeout) {
        Ok(Ok(guards)) => guards,
        Ok(Err(reason)) => return Err(CollectiveError::Engine { rank, reason }),
        Err(_) => {
            return Err(CollectiveError::Rendezvous {
                rank,
                coordinator: spec.coordinator.clone(),
                secs: timeout.as_secs(),
                why: "the engine could not connect to every rank's data port".into(),
            });
        }
    };
    if ready_rx.recv_timeout(timeout).is_err() {
        std::mem::forget(guards);
        return Err(CollectiveError::Engine {
            rank,
            reason: "the engine's worker did not start".into(),
        });
    }
    Ok(EngineHandle {
        jobs: Some(jobs),
        results,
        guards: Some(guards),
        reduces: 0,
        failed: false,
    })
}

/// The engine's worker: per job, this rank's part to every rank, then the parts of every
/// rank for that index, summed in rank order. Parts of later indices that come early wait
/// in `early`.
fn engine_loop(
    mut allocator: timely_communication::Allocator,
    rank: u32,
    world: u32,
    timeout: Duration,
    jobs: &Receiver<Vec<f32>>,
    results: &Sender<ReduceResult>,
    ready: &Sender<()>,
) {
    let (mut senders, mut receiver) = allocator.allocate::<Part>(0);
    let _ = ready.send(());
    let mut early: BTreeMap<u64, Vec<Option<Vec<f32>>>> = BTreeMap::new();
    let world_n = world as usize;
    let mut index = 0u64;
    while let Ok(values) = jobs.recv() {
        let part = Part {
            rank,
            index,
            values,
        };
        for sender in &mut senders {
            sender.send(part.clone());
            sender.done();
        }
        drop(part);
        let watch = occ_clock::Stopwatch::start();
        let complete = loop {
            // the engine's receiving thread panics when a peer's connection breaks, and the
            // worker's next `receive` then panics too: that is a dead rank, not a crash here
            let received = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                allocator.receive();
            }));
            if received.is_err() {
                let _ = results.send(Err(CollectiveError::Engine {
                    rank,
                    reason: format!(
                        "all-reduce {index}: the connection to the other ranks broke (no part yet from rank(s) {:?}: a rank died)",
                        missing_ranks(&early, index, world)
                    ),
                }));
                return;
            }
            while let Some(p) = receiver.recv() {
                if p.index >= index && (p.rank as usize) < world_n {
                    let slot = early.entry(p.index).or_insert_with(|| vec![None; world_n]);
                    slot[p.rank as usize] = Some(p.values);
                }
            }
            allocator.release();
            if early
                .get(&index)
                .is_some_and(|parts| parts.iter().all(Option::is_some))
            {
                break true;
            }
            if watch.elapsed() > timeout {
                break false;
            }
            allocator.await_events(Some(POLL));
        };
        if !complete {
            let _ = results.send(Err(CollectiveError::Timeout {
                rank,
                index,
                secs: timeout.as_secs(),
                missing: missing_ranks(&early, index, world),
            }));
            return;
        }
        let parts = early.remove(&index).unwrap_or_default();
        let result = sum_in_rank_order(rank, parts);
        if results.send(result).is_err() {
            return;
        }
        index += 1;
    }
}

/// The ranks whose part of all-reduce `index` has not come.
fn missing_ranks(early: &BTreeMap<u64, Vec<Option<Vec<f32>>>>, index: u64, world: u32) -> Vec<u32> {
    early.get(&index).map_or_else(
        || (0..world).collect(),
        |parts| {
            (0..world)
                .filter(|r| parts.get(*r as usize).is_none_or(Option::is_none))
                .collect()
        },
    )
}

fn sum_in_rank_order(rank: u32, parts: Vec<Option<Vec<f32>>>) -> ReduceResult {
    let mut parts = parts.into_iter().flatten();
    let mut sum = parts.next().unwrap_or_default();
    for part in parts {
        if part.len() != sum.len() {
            return Err(CollectiveError::Engine {
                rank,
                reason: format!(
                    "a rank sent {} values where rank 0 sent {}: the ranks run different models",
                    part.len(),
                    sum.len()
                ),
            });
        }
        for (s, v) in sum.iter_mut().zip(&part) {
            *s += v;
        }
    }
    Ok(sum)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_world_of_one_returns_the_buffer() {
        let spec = JoinSpec::local(0, 1, 29_400);
        let c = Collective::join(&spec).unwrap();
        assert_eq!(c.all_reduce_sum(vec![1.5, -2.0]).unwrap(), vec![1.5, -2.0]);
        assert_eq!(c.world(), 1);
    }

    #[test]
    fn bad_settings_say_what_is_wrong() {
        let mut spec = JoinSpec::local(2, 2, 29_400);
        let msg = |s: &JoinSpec| Collective::join(s).unwrap_err().to_string();
        assert!(msg(&spec).contains("--rank 2 is outside 0..2"));
        spec.rank = 0;
        spec.coordinator = "nohost".into();
        assert!(msg(&spec).contains("expected HOST:PORT"));
        spec.coordinator = "h:0".into();
        assert!(msg(&spec).contains("1-65535"));
        spec.coordinator = "h:99999".into();
        assert!(msg(&spec).contains("1-65535"));
        spec.coordinator = "h:2000".into();
        spec.advertise = "a b".into();
        assert!(msg(&spec).contains("--advertise"));
        spec.world = 0;
        assert!(msg(&spec).contains("--world"));
    }

    #[test]
    fn a_held_coordinator_port_is_an_error_of_rank_zero() {
        let held = std::net::TcpListener::bind("0.0.0.0:0").unwrap();
        let port = held.local_addr().unwrap().port();
        let spec = JoinSpec::local(0, 2, port);
        let err = Collective::join(&spec).unwrap_err();
        assert!(
            matches!(err, CollectiveError::CoordinatorPort { .. }),
            "{err:?}"
        );
        assert!(err.to_string().contains(&port.to_string()));
    }

    #[test]
    fn data_ports_follow_the_coordinator_per_rank() {
        assert_eq!(default_data_port(29_500, 0), 29_501);
        assert_eq!(default_data_port(29_500, 3), 29_504);
        assert_eq!(default_data_port(u16::MAX, 3), u16::MAX);
    }

    #[test]
    fn a_part_survives_its_bytes_and_a_cut_one_is_no_rank() {
        let part = Part {
            rank: 3,
            index: 7,
            values: vec![1.0, -0.0, f32::MIN_POSITIVE, 3.5e30],
        };
        let mut bytes = Vec::new();
        part.into_bytes(&mut bytes);
        assert_eq!(bytes.len(), part.length_in_bytes());
        let back = Part::from_bytes(timely_bytes::arc::BytesMut::from(bytes.clone()).freeze());
        assert_eq!((back.rank, back.index), (3, 7));
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back.values), bits(&part.values));
        bytes.truncate(bytes.len() - 2);
        let cut = Part::from_bytes(timely_bytes::arc::BytesMut::from(bytes).freeze());
        assert_eq!(cut.rank, u32::MAX);
    }

    #[test]
    fn sums_are_in_rank_order_and_lengths_must_agree() {
        let sum = sum_in_rank_order(0, vec![Some(vec![1.0, 2.0]), Some(vec![0.5, -2.0])]).unwrap();
        assert_eq!(sum, vec![1.5, 0.0]);
        let err = sum_in_rank_order(1, vec![Some(vec![1.0]), Some(vec![1.0, 2.0])]).unwrap_err();
        assert!(err.to_string().contains("different models"), "{err}");
    }
}
