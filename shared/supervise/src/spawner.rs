//! The one long-lived thread that starts every stage process.
//!
//! `PR_SET_PDEATHSIG` fires when the *thread* that forked the child ends, not the process: a
//! stage spawned from a short-lived thread would be sent SIGTERM as soon as that thread
//! returned. Every spawn therefore goes through this thread, which lives as long as the
//! [`crate::Supervisor`] (and is joined only after every child was reaped).

use std::io;
use std::process::{Child, Command};
use std::sync::mpsc;
use std::thread::JoinHandle;

type Reply = mpsc::Sender<io::Result<Child>>;

/// Handle to the spawner thread.
#[derive(Debug)]
pub(crate) struct Spawner {
    requests: Option<mpsc::Sender<(Command, Reply)>>,
    thread: Option<JoinHandle<()>>,
}

impl Spawner {
    /// Start the thread.
    pub(crate) fn new() -> io::Result<Self> {
        let (tx, rx) = mpsc::channel::<(Command, Reply)>();
        let thread = std::thread::Builder::new()
            .name("occ-spawner".to_string())
            .spawn(move || {
                for (mut command, reply) in rx {
                    let _ = reply.send(command.spawn());
                }
            })?;
        Ok(Self {
            requests: Some(tx),
            thread: Some(thread),
        })
    }

    /// Spawn `command` on the spawner thread; `None` if the thread is gone.
    pub(crate) fn spawn(&self, command: Command) -> Option<io::Result<Child>> {
        let (tx, rx) = mpsc::channel();
        self.requests.as_ref()?.send((command, tx)).ok()?;
        rx.recv().ok()
    }
}

impl Drop for Spawner {
    fn drop(&mut self) {
        drop(self.requests.take());
        if let Some(thread) = self.thread.take()
            && thread.join().is_err()
        {
            tracing::error!("the spawner thread panicked");
        }
    }
}
