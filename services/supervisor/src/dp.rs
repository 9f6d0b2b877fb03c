//! Data-parallel `occ train`: `--workers N` on one machine, `--rank R --world N
//! --coordinator HOST:PORT` across machines (ARCHITECTURE.md, "Training on many workers").
//!
//! Every worker runs its own graphs over its share of the runs. The runs of a job are its
//! (epoch, log) pairs in order, and run `i` belongs to rank `i mod N`. Round `k` holds runs
//! `kN .. kN + N`, one per rank, all at the learning rate of the round's first run's
//! epoch. In a round every rank's trainer sums its batch gradients with the others'
//! before each Adam step (occ-collective, through this worker's [`Bridge`]), so all ranks
//! keep the same weights; a rank whose log ends first keeps taking part in the steps of
//! the others until all are done. A rank without a run in the job's last round takes part
//! with nothing. After each round a rank keeps a copy of its checkpoint
//! (`round.safetensors`) and the count of rounds done (`rounds.json`); `--resume`
//! continues the same job from there, and the ranks check that they agree.

use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context as _;
use occ_collective::bridge::{self, Frame};
use occ_collective::{Collective, JoinSpec};

use crate::cli::TrainArgs;
use crate::output;

/// One rank's place in a job, from the command line.
#[derive(Debug, Clone)]
pub struct RankArgs {
    /// The rendezvous and engine settings.
    pub spec: JoinSpec,
}

impl RankArgs {
    /// `--rank R --world N --coordinator HOST:PORT` (with `--advertise`, `--data-port` and
    /// `--collective-timeout-s`), or `None` without `--world`.
    ///
    /// # Errors
    /// A missing or bad setting.
    pub fn from_train(args: &TrainArgs) -> anyhow::Result<Option<Self>> {
        let Some(world) = args.world else {
            return Ok(None);
        };
        let rank = args
            .rank
            .context("--world needs --rank (this worker's rank, 0..world)")?;
        let coordinator = args
            .coordinator
            .clone()
            .context("--world needs --coordinator HOST:PORT (rank 0's rendezvous)")?;
        let mut spec = JoinSpec::local(rank, world, 0);
        spec.coordinator = coordinator;
        let port = spec.coordinator_port()?;
        spec.advertise = match &args.advertise {
            Some(host) => host.clone(),
            None => hostname(),
        };
        spec.data_port = args
            .data_port
            .unwrap_or_else(|| occ_collective::default_data_port(port, rank));
        spec.timeout = Duration::from_secs(args.collective_timeout_s);
        Ok(Some(Self { spec }))
    }
}

/// This machine's host name (what `--advertise` defaults to).
fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "127.0.0.1".to_string())
}

/// The runs of rank `rank` of `world`: per round, the (epoch offset, log index) it trains,
/// or `None` in a round where it has no run. Runs are the job's (epoch, log) pairs in
/// order; the epoch of a round is that of its first run, so all ranks of a round share
/// a learning rate.
#[must_use]
pub fn rank_rounds(logs: usize, epochs: u64, rank: u32, world: u32) -> Vec<(u64, Option<usize>)> {
    let world = world.max(1) as usize;
    let runs = logs * usize::try_from(epochs).unwrap_or(0);
    let rounds = runs.div_ceil(world);
    (0..rounds)
        .map(|k| {
            let first = k * world;
            let epoch = (first / logs.max(1)) as u64;
            let run = first + rank as usize;
            (epoch, (run < runs).then(|| run % logs.max(1)))
        })
        .collect()
}

/// Where a rank keeps its progress through a job.
#[derive(Debug, Clone)]
pub struct RoundFiles {
    dir: PathBuf,
}

impl RoundFiles {
    /// In the rank's output folder.
    #[must_use]
    pub fn new(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
        }
    }

    fn state(&self) -> PathBuf {
        self.dir.join("rounds.json")
    }

    /// Rounds done and the training log's length after the last one (0 and 0 at first).
    #[must_use]
    pub fn done(&self) -> (u64, u64) {
        let Ok(text) = std::fs::read_to_string(self.state()) else {
            return (0, 0);
        };
        let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
        (
            v.get("rounds_done")
                .and_then(serde_json::Value::as_u64)
                .unwrap_or(0),
            v.get("log_bytes")
                .and_then(serde_json::Value::as_u64)
                .unwrap_or(0),
        )
    }

    /// At the start of a job: no round done yet (marks the folder as a data-parallel
    /// rank's).
    ///
    /// # Errors
    /// The file could not be written.
    pub fn start(&self) -> anyhow::Result<()> {
        if self.state().exists() {
            return Ok(());
        }
        self.write_state(0, 0)
    }

    /// After round `k` (0-based): the checkpoint files are copied to `round.*` and the count
    /// written.
    ///
    /// # Errors
    /// A file that could not be copied or written.
    pub fn complete(&self, k: u64, log: &Path) -> anyhow::Result<()> {
        self.copy_set(CHECKPOINT, ROUND)?;
        let log_bytes = std::fs::metadata(log).map_or(0, |m| m.len());
        self.write_state(k + 1, log_bytes)
    }

    /// `rounds.json`, written whole or not at all.
    fn write_state(&self, rounds_done: u64, log_bytes: u64) -> anyhow::Result<()> {
        let tmp = self.dir.join("rounds.json.tmp");
        std::fs::write(
            &tmp,
            format!("{{\"rounds_done\":{rounds_done},\"log_bytes\":{log_bytes}}}\n"),
        )
        .with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, self.state())
            .with_context(|| format!("writing {}", self.state().display()))
    }

    /// Before resuming: the checkpoint as it was after the last round done, and the
    /// training log cut to that round's end (a round cut short by a failure trains again).
    ///
    /// # Errors
    /// A file that could not be restored.
    pub fn restore(&self, log: &Path) -> anyhow::Result<u64> {
        let checkpoints = self.suffixes(CHECKPOINT)?;
        if !self.state().exists() && !checkpoints.is_empty() {
            anyhow::bail!(
                "{} holds a checkpoint but no rounds.json: it is not a data-parallel job's folder \
                 (give each rank its own --out, or start without --resume)",
                self.dir.display()
            );
        }
        // the checkpoint of a round cut short goes; round 0 starts from nothing
        for rest in &checkpoints {
            let _ = std::fs::remove_file(self.dir.join(format!("{CHECKPOINT}{rest}")));
        }
        let (rounds, log_bytes) = self.done();
        if rounds == 0 {
            let _ = std::fs::remove_file(log);
            return Ok(0);
        }
        self.copy_set(ROUND, CHECKPOINT)?;
        if let Ok(file) = std::fs::OpenOptions::new().write(true).open(log) {
            file.set_len(log_bytes)
                .with_context(|| format!("cutting {} to its last round", log.display()))?;
        }
        Ok(rounds)
    }

    /// Before a run of one worker: the checkpoint files as they are, copied to
    /// `run-start.*` (the copies of an earlier run removed), so that a run a stage failure
    /// cuts short can start again from exactly there ([`Self::restore_run_start`]).
    ///
    /// # Errors
    /// A file that could not be copied or removed.
    pub fn save_run_start(&self) -> anyhow::Result<()> {
        self.remove_set(RUN_START)?;
        self.copy_set(CHECKPOINT, RUN_START)
    }

    /// After a run cut short: the checkpoint files as [`Self::save_run_start`] found them
    /// (none when there were none) and the training log cut to `log_bytes`.
    ///
    /// # Errors
    /// A file that could not be restored.
    pub fn restore_run_start(&self, log: &Path, log_bytes: u64) -> anyhow::Result<()> {
        self.remove_set(CHECKPOINT)?;
        self.copy_set(RUN_START, CHECKPOINT)?;
        if let Ok(file) = std::fs::OpenOptions::new().write(true).open(log) {
            file.set_len(log_bytes)
                .with_context(|| format!("cutting {} to the run's start", log.display()))?;
        }
        Ok(())
    }

    /// The `run-start.*` copies, once the training is done.
    ///
    /// # Errors
    /// A file that could not be removed.
    pub fn discard_run_start(&self) -> anyhow::Result<()> {
        self.remove_set(RUN_START)
    }

    /// Removes every `PREFIX*` file of the folder.
    fn remove_set(&self, prefix: &str) -> anyhow::Result<()> {
        for rest in self.suffixes(prefix)? {
            let path = self.dir.join(format!("{prefix}{rest}"));
            std::fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
        }
        Ok(())
    }

    /// Copies every `FROM<rest>` file of the folder to `TO<rest>`.
    fn copy_set(&self, from: &str, to: &str) -> anyhow::Result<()> {
        for rest in self.suffixes(from)? {
            let (src, dst) = (
                self.dir.join(format!("{from}{rest}")),
                self.dir.join(format!("{to}{rest}")),
            );
            std::fs::copy(&src, &dst)
                .with_context(|| format!("copying {} to {}", src.display(), dst.display()))?;
        }
        Ok(())
    }

    /// What follows `prefix` in the names of the folder's files that start with it.
    fn suffixes(&self, prefix: &str) -> anyhow::Result<Vec<String>> {
        let mut out = Vec::new();
        for entry in std::fs::read_dir(&self.dir)
            .with_context(|| format!("listing {}", self.dir.display()))?
        {
            let name = entry?.file_name();
            if let Some(rest) = name.to_str().and_then(|n| n.strip_prefix(prefix)) {
                out.push(rest.to_string());
            }
        }
        Ok(out)
    }
}

/// The checkpoint files' prefix (`checkpoint.safetensors`, `checkpoint.safetensors.adam`),
/// and that of their copies after the last round done.
const CHECKPOINT: &str = "checkpoint.";
const ROUND: &str = "round.";
/// The checkpoint files as they were at the start of the run of one worker now running.
const RUN_START: &str = "run-start.";

/// The worker's side of its trainer's all-reduce: a Unix socket that the forecaster stage
/// of each graph run connects to (`--grad-reduce`), in front of the worker's [`Collective`],
/// which lives for the whole job.
#[derive(Debug)]
pub struct Bridge {
    path: PathBuf,
    collective: Arc<Collective>,
    state: Arc<Mutex<BridgeState>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

#[derive(Debug, Default)]
struct BridgeState {
    /// The first failure of the collective, which ends the job.
    error: Option<String>,
    /// The length of the last buffer reduced (what a rank without a run sends).
    len: Option<usize>,
    /// Whether a trainer connected in this run already.
    connected: bool,
}

impl Bridge {
    /// Listens at `path` (replacing a stale socket).
    ///
    /// # Errors
    /// The socket could not be made.
    pub fn start(collective: Arc<Collective>, path: &Path) -> anyhow::Result<Self> {
        let _ = std::fs::remove_file(path);
        let listener = UnixListener::bind(path)
            .with_context(|| format!("the all-reduce bridge socket {}", path.display()))?;
        listener
            .set_nonblocking(true)
            .context("the all-reduce bridge socket")?;
        let mut bridge = Self {
            path: path.to_path_buf(),
            collective,
            state: Arc::new(Mutex::new(BridgeState::default())),
            stop: Arc::new(AtomicBool::new(false)),
            thread: None,
        };
        let (collective, state, stop) = (
            Arc::clone(&bridge.collective),
            Arc::clone(&bridge.state),
            Arc::clone(&bridge.stop),
        );
        let thread = std::thread::Builder::new()
            .name("all-reduce-bridge".into())
            .spawn(move || {
                while !stop.load(Ordering::Acquire) {
                    match listener.accept() {
                        Ok((stream, _)) => serve(stream, &collective, &state),
                        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                            std::thread::sleep(Duration::from_millis(20));
                        }
                        Err(e) => {
                            tracing::warn!(error = %e, "all-reduce bridge: accept failed");
                            std::thread::sleep(Duration::from_millis(20));
                        }
                    }
                }
            })
            .context("starting the all-reduce bridge")?;
        bridge.thread = Some(thread);
        Ok(bridge)
    }

    /// The socket the forecaster stage is given.
    #[must_use]
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A new graph run: its trainer may connect (once).
    pub fn begin_run(&self) {
        if let Ok(mut s) = self.state.lock() {
            s.connected = false;
        }
    }

    /// The collective's first failure, if any.
    #[must_use]
    pub fn error(&self) -> Option<String> {
        self.state.lock().ok().and_then(|s| s.error.clone())
    }

    /// A round in which this rank has no run: it takes part in every step of the others
    /// with nothing (zeros, no samples, done) until all are done.
    ///
    /// # Errors
    /// The collective's failure.
    pub fn idle_round(&self) -> anyhow::Result<()> {
        let len = self
            .state
            .lock()
            .ok()
            .and_then(|s| s.len)
            .context("a rank without a run before any run of its own")?;
        let world = self.collective.world() as f32;
        loop {
            let mut buf = vec![0.0f32; len];
            if let Some(done) = buf.last_mut() {
                *done = 1.0;
            }
            let sum = reduce(&self.collective, &self.state, buf).map_err(|e| anyhow::anyhow!(e))?;
            if sum.last().copied().unwrap_or(world) >= world {
                return Ok(());
            }
        }
    }
}

impl Drop for Bridge {
    /// Ends the bridge's thread, so that the collective's last reference goes with the
    /// bridge: the engine then shuts its connections down cleanly (the other ranks see an
    /// end, not a broken socket).
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
        let _ = std::fs::remove_file(&self.path);
    }
}

/// One all-reduce through the job's collective, after which the bridge knows the buffer's
/// length; the collective's first failure is kept (and answers every later call).
fn reduce(
    collective: &Collective,
    state: &Mutex<BridgeState>,
    values: Vec<f32>,
) -> Result<Vec<f32>, String> {
    if let Some(error) = state.lock().ok().and_then(|s| s.error.clone()) {
        return Err(error);
    }
    let len = values.len();
    let result = collective.all_reduce_sum(values).map_err(|e| e.to_string());
    if let Ok(mut s) = state.lock() {
        match &result {
            Ok(_) => s.len = Some(len),
            Err(text) => {
                s.error.get_or_insert_with(|| text.clone());
            }
        }
    }
    result
}

/// One trainer's connection: every frame all-reduced and answered, until it closes. After
/// a failure every frame is answered with the error.
fn serve(mut stream: UnixStream, collective: &Collective, state: &Mutex<BridgeState>) {
    let _ = stream.set_nonblocking(false);
    if bridge::write_hello(&mut stream, collective.world(), collective.rank()).is_err() {
        return;
    }
    // A second trainer in one run is a restarted one: it would start the run's batches
    // again while the other ranks go on, so the job stops instead.
    if let Ok(mut s) = state.lock() {
        if s.connected {
            s.error.get_or_insert_with(|| {
                "the trainer restarted during a data-parallel round and cannot rejoin its steps"
                    .into()
            });
        }
        s.connected = true;
    }
    loop {
        let values = match bridge::read_frame(&mut stream) {
            Ok(Frame::Values(v)) => v,
            Ok(Frame::Error(_)) | Err(_) => return,
        };
        let answer = reduce(collective, state, values);
        let written = match &answer {
            Ok(sum) => bridge::write_values(&mut stream, sum),
            Err(error) => bridge::write_error(&mut stream, error),
        };
        if written.is_err() {
            return;
        }
    }
}

/// Joins the job and checks that every rank resumes from the same round.
///
/// # Errors
/// The rendezvous failed, or the ranks disagree.
pub fn join(spec: &JoinSpec, rounds_done: u64) -> anyhow::Result<Arc<Collective>> {
    let collective = Collective::join(spec)?;
    // every rank sends its count in its own slot: rank r's count at r
    let mut buf = vec![0.0f32; spec.world as usize];
    buf[spec.rank as usize] = rounds_done as f32;
    let counts = collective.all_reduce_sum(buf)?;
    if counts.iter().any(|c| *c != rounds_done as f32) {
        anyhow::bail!(
            "the ranks are at different rounds of this job (rounds done per rank: {counts:?}): \
             resume every rank from the same --out state, or start again without --resume"
        );
    }
    Ok(Arc::new(collective))
}

/// `occ train --workers N`: N local workers, ranks `0..N`, each `occ train --rank R` with
/// its output in `OUT/rank-R` and its log in `OUT/rank-R/worker.log`. A worker that fails
/// stops the job, and the error names its rank; the model of rank 0 is copied to `OUT`.
///
/// # Errors
/// A worker that failed, or the job could not start.
pub fn run_local_workers(args: &TrainArgs, workers: u32) -> anyhow::Result<()> {
    let runs = args.logs.len() as u64 * u64::from(args.epochs);
    anyhow::ensure!(
        runs >= u64::from(workers),
        "--workers {workers}: the job has {runs} run(s) ({} log(s) x {} epoch(s)); every worker needs at least one",
        args.logs.len(),
        args.epochs
    );
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let port = match &args.coordinator {
        Some(c) => JoinSpec {
            coordinator: c.clone(),
            ..JoinSpec::local(0, workers, 1)
        }
        .coordinator_port()?,
        None => free_port()?,
    };
    let exe = std::env::current_exe().context("finding the occ binary")?;
    let mut children = Vec::new();
    for rank in 0..workers {
        let dir = args.out.join(format!("rank-{rank}"));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let log_path = dir.join("worker.log");
        let log = std::fs::File::create(&log_path)
            .with_context(|| format!("creating {}", log_path.display()))?;
        let mut cmd = std::process::Command::new(&exe);
        cmd.arg("train")
            .arg(&args.graph)
            .arg("--log")
            .args(&args.logs)
            .arg("--out")
            .arg(&dir)
            .args(["--epochs", &args.epochs.to_string()])
            .args(["--rank", &rank.to_string(), "--world", &workers.to_string()])
            .args(["--coordinator", &format!("127.0.0.1:{port}")])
            .args(["--advertise", "127.0.0.1"])
            .args([
                "--collective-timeout-s",
                &args.collective_timeout_s.to_string(),
            ])
            .args(args.topics.to_args())
            .stdin(std::process::Stdio::null())
            .stdout(log.try_clone().context("the worker's log")?)
            .stderr(log);
        if args.resume {
            cmd.arg("--resume");
        }
        if let Some(bin) = &args.bin_dir {
            cmd.arg("--bin-dir").arg(bin);
        }
        let child = cmd
            .spawn()
            .with_context(|| format!("starting worker {rank} ({})", exe.display()))?;
        children.push((rank, child, log_path, dir));
    }
    output::line(&format!(
        "{workers} workers on this machine (coordinator 127.0.0.1:{port}); their logs: {}/rank-*/worker.log",
        args.out.display()
    ));
    let result = watch_workers(&mut children, runs);
    if result.is_err() {
        for (_, child, _, _) in &mut children {
            stop_child(child);
        }
    }
    result?;
    let rank0 = args.out.join("rank-0");
    for name in ["model.onnx", "train_curve.png"] {
        let from = rank0.join(name);
        if from.exists() {
            std::fs::copy(&from, args.out.join(name))
                .with_context(|| format!("copying {}", from.display()))?;
        }
    }
    output::line(&format!(
        "data-parallel training done: {workers} workers; model {} (rank 0's; every rank holds the same weights)",
        args.out.join("model.onnx").display()
    ));
    Ok(())
}

type Worker = (u32, std::process::Child, PathBuf, PathBuf);

/// Waits for every worker, with one progress bar over all their trained samples. The first
/// worker to fail ends the wait with an error that names its rank.
fn watch_workers(children: &mut [Worker], runs: u64) -> anyhow::Result<()> {
    let progress = output::progress_bar(runs, "runs");
    progress.set_prefix("data-parallel");
    let mut done = vec![false; children.len()];
    loop {
        if occ_stage::stop_signalled() {
            progress.abandon_with_message("stopped");
            anyhow::bail!("stopped by a signal; resume with --resume");
        }
        let mut trained = 0u64;
        let mut finished_runs = 0u64;
        for (i, (rank, child, log, dir)) in children.iter_mut().enumerate() {
            trained += count_lines(&dir.join("train.jsonl"));
            finished_runs += RoundFiles::new(dir).done().0;
            if done[i] {
                continue;
            }
            if let Some(status) = child.try_wait().context("waiting for a worker")? {
                if !status.success() {
                    progress.abandon_with_message(format!("rank {rank} failed"));
                    let code = status
                        .code()
                        .map_or_else(|| "a signal".to_string(), |c| format!("code {c}"));
                    anyhow::bail!(
                        "rank {rank} exited with {code}; the job is stopped. Its log: {} (last line: {}). Resume the job with --resume",
                        log.display(),
                        last_line(log)
                    );
                }
                done[i] = true;
            }
        }
        progress.set_position(finished_runs.min(runs));
        progress.set_message(format!("{trained} trained samples"));
        if done.iter().all(|d| *d) {
            progress.finish();
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn stop_child(child: &mut std::process::Child) {
    if let Ok(Some(_)) = child.try_wait() {
        return;
    }
    if let Ok(pid) = i32::try_from(child.id()) {
        // SAFETY: kill(2) with a pid this process started and has not reaped.
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
    }
    for _ in 0..50 {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = child.kill();
    let _ = child.wait();
}

fn count_lines(path: &Path) -> u64 {
    std::fs::read(path).map_or(0, |b| b.iter().filter(|&&c| c == b'\n').count() as u64)
}

fn last_line(path: &Path) -> String {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| {
            t.lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .map(str::to_string)
        })
        .unwrap_or_else(|| "-".into())
}

/// A port nothing listens on now (below 60000), for a coordinator on this machine.
pub fn free_port() -> anyhow::Result<u16> {
    for _ in 0..20 {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").context("finding a free port")?;
        let port = listener.local_addr().context("finding a free port")?.port();
        drop(listener);
        if port < 60_000 {
            return Ok(port);
        }
    }
    anyhow::bail!("no free port below 60000 for the coordinator")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_go_round_robin_and_a_round_shares_its_epoch() {
        // 3 logs, 2 epochs, 2 ranks: runs 0..6, rounds (0,1) (2,3) (4,5)
        assert_eq!(
            rank_rounds(3, 2, 0, 2),
            vec![(0, Some(0)), (0, Some(2)), (1, Some(1))]
        );
        assert_eq!(
            rank_rounds(3, 2, 1, 2),
            vec![(0, Some(1)), (0, Some(0)), (1, Some(2))]
        );
        // 3 runs on 2 ranks: rank 1 has no run in the last round
        assert_eq!(rank_rounds(3, 1, 1, 2), vec![(0, Some(1)), (0, None)]);
        assert_eq!(rank_rounds(3, 1, 0, 2), vec![(0, Some(0)), (0, Some(2))]);
        // one rank: every run in order
        assert_eq!(
            rank_rounds(2, 2, 0, 1),
            vec![(0, Some(0)), (0, Some(1)), (1, Some(0)), (1, Some(1))]
        );
    }

    #[test]
    fn a_round_is_kept_and_restored_with_the_log_cut_to_it() {
        let dir = tempfile::tempdir().unwrap();
        let files = RoundFiles::new(dir.path());
        let log = dir.path().join("train.jsonl");
        // a folder with a checkpoint of another training is refused
        std::fs::write(dir.path().join("checkpoint.safetensors"), b"other").unwrap();
        assert!(
            files
                .restore(&log)
                .unwrap_err()
                .to_string()
                .contains("no rounds.json")
        );
        files.start().unwrap();
        assert_eq!(files.done(), (0, 0));
        std::fs::write(dir.path().join("checkpoint.safetensors"), b"round1").unwrap();
        std::fs::write(&log, "a\nb\n").unwrap();
        files.complete(0, &log).unwrap();
        assert_eq!(files.done(), (1, 4));
        // the next round fails part-way
        std::fs::write(dir.path().join("checkpoint.safetensors"), b"partial").unwrap();
        std::fs::write(&log, "a\nb\nc\n").unwrap();
        assert_eq!(files.restore(&log).unwrap(), 1);
        assert_eq!(
            std::fs::read(dir.path().join("checkpoint.safetensors")).unwrap(),
            b"round1"
        );
        assert_eq!(std::fs::read_to_string(&log).unwrap(), "a\nb\n");
    }
}
