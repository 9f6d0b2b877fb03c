//! The supervisor's side of the status service: latest status, readiness, missed heartbeats.

use std::sync::Arc;
use std::time::Duration;

use occ_clock::{Clock, Stopwatch};
use occ_transport::{Subscriber, Transport, TransportError};

use crate::status::{StageState, StageStatus, status_spec};

/// What the watcher knows about a stage's liveness at a given time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Health {
    /// No status received yet; `waited_ns` since the watcher was created.
    Awaiting {
        /// Time since the watcher was created, nanoseconds of the watcher's clock.
        waited_ns: i64,
    },
    /// The last status arrived within the deadline.
    Alive {
        /// Time since the last status arrived, nanoseconds.
        age_ns: i64,
    },
    /// The last status is older than the deadline: the stage hangs or died.
    Missed {
        /// Time since the last status arrived, nanoseconds.
        age_ns: i64,
    },
    /// The stage published a final state ([`StageState::Stopped`] or [`StageState::Failed`]);
    /// it sends no more heartbeats, by design.
    Exited {
        /// The final state.
        state: StageState,
    },
}

/// Watches one node's `<node>/status` service.
///
/// Deadlines are measured on the watcher's clock from the moment a status was *received*
/// (drained by [`Self::poll`]), so they do not depend on the stage's clock.
#[derive(Debug)]
pub struct StatusWatcher {
    node: String,
    subscriber: Subscriber<StageStatus>,
    clock: Arc<dyn Clock>,
    created_ns: i64,
    latest: Option<StageStatus>,
    last_received_ns: Option<i64>,
    received: u64,
}

impl StatusWatcher {
    /// Open (or create) the status service of `node` in the graph with `graph_hash`; `clock`
    /// measures heartbeat ages (the supervisor's host-monotonic clock).
    pub fn new(
        transport: &Transport,
        node: &str,
        graph_hash: &str,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, TransportError> {
        let subscriber = transport.subscriber::<StageStatus>(&status_spec(node, graph_hash))?;
        let created_ns = clock.now_ns();
        Ok(Self {
            node: node.to_string(),
            subscriber,
            clock,
            created_ns,
            latest: None,
            last_received_ns: None,
            received: 0,
        })
    }

    /// The node watched.
    pub fn node(&self) -> &str {
        &self.node
    }

    /// Drain every queued status without waiting; returns the latest status known (new or not).
    pub fn poll(&mut self) -> Result<Option<StageStatus>, TransportError> {
        while let Some(sample) = self.subscriber.try_receive()? {
            self.accept(*sample.header());
        }
        Ok(self.latest)
    }

    fn accept(&mut self, status: StageStatus) {
        self.latest = Some(status);
        self.last_received_ns = Some(self.clock.now_ns());
        self.received += 1;
    }

    /// The latest status received, if any.
    pub fn latest(&self) -> Option<&StageStatus> {
        self.latest.as_ref()
    }

    /// Status messages received so far.
    pub fn received(&self) -> u64 {
        self.received
    }

    /// Block (on the service's event, no polling) until a status satisfying `accept` arrives or
    /// `timeout` passes; returns that status or `None`. The latest known status is tested first.
    pub fn wait_for(
        &mut self,
        timeout: Duration,
        mut accept: impl FnMut(&StageStatus) -> bool,
    ) -> Result<Option<StageStatus>, TransportError> {
        if let Some(s) = self.poll()?
            && accept(&s)
        {
            return Ok(Some(s));
        }
        let watch = Stopwatch::start();
        loop {
            let left = timeout.saturating_sub(watch.elapsed());
            if left.is_zero() {
                return Ok(None);
            }
            match self.subscriber.receive_timeout(left) {
                Ok(Some(sample)) => {
                    let status = *sample.header();
                    drop(sample);
                    self.accept(status);
                    if accept(&status) {
                        return Ok(Some(status));
                    }
                }
                Ok(None) => return Ok(None),
                Err(TransportError::Interrupted { .. }) => {}
                Err(e) => return Err(e),
            }
        }
    }

    /// Wait until the stage reports ready (or any later state); `None` on timeout.
    pub fn wait_ready(&mut self, timeout: Duration) -> Result<Option<StageStatus>, TransportError> {
        self.wait_for(timeout, |s| {
            s.state().is_some_and(|st| st >= StageState::Ready)
        })
    }

    /// Liveness now, against `deadline_ns` (for example three heartbeat periods). Call
    /// [`Self::poll`] first to take in the latest heartbeats.
    pub fn health(&self, deadline_ns: i64) -> Health {
        let now = self.clock.now_ns();
        if let Some(state) = self.latest.and_then(|s| s.state())
            && state.is_final()
        {
            return Health::Exited { state };
        }
        match self.last_received_ns {
            None => Health::Awaiting {
                waited_ns: now.saturating_sub(self.created_ns),
            },
            Some(t) => {
                let age_ns = now.saturating_sub(t);
                if age_ns > deadline_ns {
                    Health::Missed { age_ns }
                } else {
                    Health::Alive { age_ns }
                }
            }
        }
    }

    /// [`Self::poll`], then [`Self::health`].
    pub fn check(&mut self, deadline_ns: i64) -> Result<Health, TransportError> {
        self.poll()?;
        Ok(self.health(deadline_ns))
    }
}
