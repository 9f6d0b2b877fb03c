//! The trainer's side of data-parallel training: the worker's all-reduce bridge over its
//! Unix socket (`--grad-reduce`, occ_collective::bridge).

use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::time::Duration;

use occ_clock::Stopwatch;
use occ_collective::bridge::{self, Frame};
use occ_model::GradReduce;

/// How long the stage tries to reach its worker's bridge at start.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// The bridge of this worker, connected.
#[derive(Debug)]
pub struct SocketReduce {
    stream: UnixStream,
    path: PathBuf,
    world: u32,
    rank: u32,
}

impl SocketReduce {
    /// Connects to the bridge at `path` and reads its greeting.
    ///
    /// # Errors
    /// What failed, with the path.
    pub fn connect(path: &Path) -> Result<Self, String> {
        let watch = Stopwatch::start();
        let mut stream = loop {
            match UnixStream::connect(path) {
                Ok(s) => break s,
                Err(e) if watch.elapsed() > CONNECT_TIMEOUT => {
                    return Err(format!(
                        "--grad-reduce {}: no all-reduce bridge in {} s: {e}",
                        path.display(),
                        CONNECT_TIMEOUT.as_secs()
                    ));
                }
                Err(_) => std::thread::sleep(Duration::from_millis(50)),
            }
        };
        let _ = stream.set_read_timeout(Some(CONNECT_TIMEOUT));
        let (world, rank) = bridge::read_hello(&mut stream)
            .map_err(|e| format!("--grad-reduce {}: {e}", path.display()))?;
        // the bridge bounds each all-reduce itself
        let _ = stream.set_read_timeout(None);
        tracing::info!(world, rank, path = %path.display(), "data-parallel: this trainer is one rank");
        Ok(Self {
            stream,
            path: path.to_path_buf(),
            world,
            rank,
        })
    }
}

impl GradReduce for SocketReduce {
    fn all_reduce_sum(&mut self, buf: Vec<f32>) -> Result<Vec<f32>, String> {
        let io = |e: std::io::Error| {
            format!(
                "the all-reduce bridge {} (rank {} of {}): {e}",
                self.path.display(),
                self.rank,
                self.world
            )
        };
        bridge::write_values(&mut self.stream, &buf).map_err(io)?;
        match bridge::read_frame(&mut self.stream).map_err(io)? {
            Frame::Values(sum) => Ok(sum),
            Frame::Error(message) => Err(message),
        }
    }

    fn world(&self) -> usize {
        self.world as usize
    }
}
