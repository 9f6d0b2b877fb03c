//! End to end: the whole six-stage graph (ingest, voxelizer, forecaster, critic, scorer,
//! recorder) as real processes under `occ run | replay`, with faults injected from outside:
//! a lock-step replay is deterministic, killing the supervisor leaves no orphan, a killed
//! stage is restarted, a stopped (hung) stage is detected by its missed heartbeats, and a bad
//! graph file or a stage's configuration error fails fast without restarts.
//!
//! The stage binaries must be built next to `occ` (`cargo build --workspace --bins`;
//! `cargo test --workspace` and `scripts/test` build them). Each test writes its graph file
//! into its own temporary folder with its own transport prefix (`occt_<name>_<pid>_`) and
//! checks that `/dev/shm` holds nothing of it at the end. Every wait is bounded; a test that
//! fails SIGKILLs its `occ`, whose stages then die with it (PR_SET_PDEATHSIG).

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::Duration;

use occ_clock::Stopwatch;
use occ_log::{LogReader, LogTopics};
use occ_recorder::{TOPIC_LATENCY, TOPIC_METRICS, TOPIC_OCCUPANCY, TOPIC_PLAN, TOPIC_POINTS};
use occ_tests::{STAGE_BINARIES, bin, require_stage_binaries, shm_files};

/// Longest any single `occ` command may take before the test kills it and fails.
const RUN_TIMEOUT: Duration = Duration::from_secs(60);
/// Longest the graph may take to report every stage ready.
const READY_TIMEOUT: Duration = Duration::from_secs(30);
/// How long a stage process may outlive its SIGKILLed supervisor.
const ORPHAN_TIMEOUT: Duration = Duration::from_secs(5);
/// Sweep period of the simulated logs (10 Hz).
const SWEEP_PERIOD_NS: i64 = 100_000_000;
/// A bad graph or a stage's configuration error must end `occ` within this (it takes well
/// under a second).
const FAIL_FAST: Duration = Duration::from_secs(20);
const POLL: Duration = Duration::from_millis(20);

/// The test's own transport prefix.
fn prefix(tag: &str) -> String {
    format!("occt_{tag}_{}_", std::process::id())
}

/// Simulates a 4 s urban log (40 sweeps) with `occ sim` into `dir`.
fn simulate(dir: &Path) -> PathBuf {
    simulate_for(dir, "drive.mcap", 4)
}

/// Simulates a `seconds` long urban log (10 sweeps a second) into `dir/name`.
fn simulate_for(dir: &Path, name: &str, seconds: u32) -> PathBuf {
    let log = dir.join(name);
    let out = occ_tests::occ(&[
        "sim",
        "--scenario",
        "urban",
        "--seed",
        "1",
        "--duration",
        &seconds.to_string(),
        "--out",
        log.to_str().unwrap(),
    ]);
    let (stdout, stderr) = occ_tests::text(&out);
    assert!(out.status.success(), "occ sim failed:\n{stdout}\n{stderr}");
    log
}

/// Sensor times of the log's sweeps, in order.
fn sweep_times(log: &Path) -> Vec<i64> {
    let reader = LogReader::open(log, &LogTopics::default()).expect("open the log");
    reader
        .sweeps()
        .map(|s| s.expect("a usable sweep").time_ns)
        .collect()
}

/// A six-stage graph file, as `occ demo` writes it, with knobs for the tests.
#[derive(Debug)]
struct GraphFile {
    tag: String,
    mode: &'static str,
    prefix: String,
    /// Body of `[node.ingest]`.
    ingest: String,
    /// Body of `[node.forecaster]`.
    forecaster: String,
    recording: PathBuf,
    /// Extra node-level lines (`heartbeat_timeout_ms = 500`, `args = [...]`), per node.
    extra: Vec<(&'static str, String)>,
    /// Extra `[graph]` lines (`max_points = 4096`).
    graph_extra: String,
}

impl GraphFile {
    /// A replay graph (ingest reads the log given by `--log`).
    fn replay(tag: &str, pace: &str, recording: PathBuf) -> Self {
        Self {
            tag: tag.to_string(),
            mode: "replay",
            prefix: prefix(tag),
            ingest: format!("source = \"log\"\npace = \"{pace}\""),
            forecaster: "backend = \"persistence\"".to_string(),
            recording,
            extra: Vec::new(),
            graph_extra: String::new(),
        }
    }

    /// An onboard graph: the simulator as a live sensor at real time, `sim_s` seconds long.
    fn run_sim(tag: &str, sim_s: u32, recording: PathBuf) -> Self {
        let mut g = Self::replay(tag, "realtime", recording);
        g.mode = "run";
        g.ingest = "source = \"sim\"\nscenario = \"urban\"\nseed = 1\npace = \"realtime\"".into();
        g.extra
            .push(("ingest", format!("args = [\"--duration\", \"{sim_s}\"]")));
        g
    }

    fn with_graph(mut self, line: &str) -> Self {
        self.graph_extra.push_str(line);
        self.graph_extra.push('\n');
        self
    }

    fn with(mut self, node: &'static str, line: &str) -> Self {
        self.extra.push((node, line.to_string()));
        self
    }

    fn toml(&self) -> String {
        let extra = |node: &str| -> String {
            self.extra
                .iter()
                .filter(|(n, _)| *n == node)
                .map(|(_, line)| format!("{line}\n"))
                .collect()
        };
        let recording = format!("{:?}", self.recording.to_str().expect("utf-8 path"));
        format!(
            r#"# occ-tests graph_cli: {tag}
[graph]
name = "cli_{tag}"
mode = "{mode}"
grid = "cpu"
{graph_extra}
[transport]
prefix = "{prefix}"

[[node]]
name = "ingest"
kind = "ingest"
outputs = [{{ service = "sweep", message = "sweep" }}]
{ingest_extra}[node.ingest]
{ingest}

[[node]]
name = "voxelizer"
kind = "voxelizer"
inputs = [{{ service = "sweep", message = "sweep" }}]
outputs = [{{ service = "bev_input", message = "bev_input" }}]
{voxelizer_extra}
[[node]]
name = "forecaster"
kind = "forecaster"
inputs = [{{ service = "bev_input", message = "bev_input" }}]
outputs = [{{ service = "forecast", message = "forecast" }}]
{forecaster_extra}[node.forecaster]
{forecaster}

[[node]]
name = "critic"
kind = "critic"
inputs = [
    {{ service = "forecast", message = "forecast" }},
    {{ service = "sweep", message = "sweep" }},
]
outputs = [
    {{ service = "freespace", message = "freespace" }},
    {{ service = "metrics", message = "metrics" }},
]
{critic_extra}
[[node]]
name = "scorer"
kind = "scorer"
inputs = [
    {{ service = "forecast", message = "forecast" }},
    {{ service = "sweep", message = "sweep" }},
]
outputs = [{{ service = "plan", message = "plan" }}]
{scorer_extra}
[[node]]
name = "recorder"
kind = "recorder"
args = ["--out", {recording}]
inputs = [
    {{ service = "forecast", message = "forecast" }},
    {{ service = "freespace", message = "freespace" }},
    {{ service = "plan", message = "plan" }},
    {{ service = "metrics", message = "metrics" }},
]
{recorder_restart}{recorder_extra}
[[chain]]
name = "sweep_to_plan"
from = "ingest"
to = "scorer"
budget_ms = 100

[[chain]]
name = "sweep_to_forecast"
from = "ingest"
to = "forecaster"
budget_ms = 60
"#,
            tag = self.tag,
            mode = self.mode,
            graph_extra = self.graph_extra,
            prefix = self.prefix,
            ingest = self.ingest,
            forecaster = self.forecaster,
            ingest_extra = extra("ingest"),
            voxelizer_extra = extra("voxelizer"),
            forecaster_extra = extra("forecaster"),
            critic_extra = extra("critic"),
            scorer_extra = extra("scorer"),
            recorder_extra = extra("recorder"),
            recorder_restart = if extra("recorder").contains("restart =") {
                ""
            } else {
                "restart = \"never\"\n"
            },
        )
    }

    /// Writes the graph file as `dir/<name>` and returns its path.
    fn write(&self, dir: &Path, name: &str) -> PathBuf {
        let path = dir.join(name);
        std::fs::write(&path, self.toml()).expect("write the graph file");
        path
    }
}

/// How an `occ` command ended.
#[derive(Debug)]
struct Finished {
    status: ExitStatus,
    stdout: String,
    stderr: String,
    wall_s: f64,
}

impl Finished {
    fn assert_success(&self, what: &str) {
        assert!(
            self.status.success(),
            "{what}: {}\nstdout:\n{}\nstderr:\n{}",
            self.status,
            self.stdout,
            self.stderr
        );
        assert!(
            !self.stderr.contains("panicked"),
            "{what} panicked:\n{}",
            self.stderr
        );
    }
}

/// An `occ` process started by the test, its output going to files (a pipe nobody reads
/// while the graph runs could fill up and block the stages' logging). Dropped while still
/// running (a failed test), it is SIGKILLed and reaped.
#[derive(Debug)]
struct Occ {
    child: Child,
    stdout: PathBuf,
    stderr: PathBuf,
    watch: Stopwatch,
}

impl Occ {
    /// Starts `occ ARGS`; `verbose` runs it with `-v` (info logs, stages too), otherwise with
    /// `OCC_LOG=warn`.
    fn start(dir: &Path, tag: &str, args: &[&str], verbose: bool) -> Self {
        let stdout = dir.join(format!("{tag}.stdout"));
        let stderr = dir.join(format!("{tag}.stderr"));
        let mut cmd = Command::new(bin("occ"));
        if verbose {
            cmd.arg("-v").env_remove("OCC_LOG");
        } else {
            cmd.env("OCC_LOG", "warn");
        }
        cmd.args(args)
            .stdin(Stdio::null())
            .stdout(File::create(&stdout).expect("stdout file"))
            .stderr(File::create(&stderr).expect("stderr file"));
        let watch = Stopwatch::start();
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start occ {args:?}: {e}"));
        Self {
            child,
            stdout,
            stderr,
            watch,
        }
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn stderr_text(&self) -> String {
        occ_tests::strip_ansi(&std::fs::read_to_string(&self.stderr).unwrap_or_default())
    }

    fn stdout_text(&self) -> String {
        std::fs::read_to_string(&self.stdout).unwrap_or_default()
    }

    fn exited(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(Some(_)))
    }

    /// Waits until every stage is ready (occ says so on stderr) and returns the stage
    /// processes, by binary name.
    fn wait_ready(&mut self) -> BTreeMap<String, u32> {
        let watch = Stopwatch::start();
        while !self.stderr_text().contains("every stage is ready") {
            assert!(
                !self.exited(),
                "occ exited before the graph was ready:\n{}\n{}",
                self.stdout_text(),
                self.stderr_text()
            );
            assert!(
                watch.elapsed() < READY_TIMEOUT,
                "the graph was not ready within {READY_TIMEOUT:?}:\n{}",
                self.stderr_text()
            );
            std::thread::sleep(POLL);
        }
        let stages = stage_children(self.pid());
        let mut expected: Vec<&str> = STAGE_BINARIES.to_vec();
        expected.sort_unstable();
        assert_eq!(
            stages.keys().map(String::as_str).collect::<Vec<_>>(),
            expected,
            "every stage runs as a child of occ"
        );
        stages
    }

    /// Waits for the command to end (at most [`RUN_TIMEOUT`]).
    fn finish(&mut self) -> Finished {
        loop {
            match self.child.try_wait() {
                Ok(Some(status)) => {
                    return Finished {
                        status,
                        stdout: self.stdout_text(),
                        stderr: self.stderr_text(),
                        wall_s: self.watch.elapsed_s(),
                    };
                }
                Ok(None) => {}
                Err(e) => panic!("waitpid occ: {e}"),
            }
            if self.watch.elapsed() > RUN_TIMEOUT {
                let _ = self.child.kill();
                let _ = self.child.wait();
                panic!(
                    "occ did not end within {RUN_TIMEOUT:?} (killed):\nstdout:\n{}\nstderr:\n{}",
                    self.stdout_text(),
                    self.stderr_text()
                );
            }
            std::thread::sleep(POLL);
        }
    }
}

/// Starts `occ replay` of `g` (written to `dir/<tag>.toml`) on `log`, with `extra` flags,
/// its latency report going to `dir/<tag>.json`; the process and the report's path.
fn start_replay(
    dir: &Path,
    g: &GraphFile,
    log: &Path,
    extra: &[&str],
    verbose: bool,
) -> (Occ, PathBuf) {
    let tag = g.tag.as_str();
    let graph = g.write(dir, &format!("{tag}.toml"));
    let json = dir.join(format!("{tag}.json"));
    let mut args = vec![
        "replay",
        graph.to_str().unwrap(),
        "--log",
        log.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    (Occ::start(dir, tag, &args, verbose), json)
}

impl Drop for Occ {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Runs `occ ARGS` to its end.
fn run_occ(dir: &Path, tag: &str, args: &[&str]) -> Finished {
    Occ::start(dir, tag, args, false).finish()
}

/// A process as `/proc/<pid>/stat` describes it.
#[derive(Debug, Clone, PartialEq, Eq)]
struct ProcStat {
    comm: String,
    state: char,
    ppid: u32,
}

fn proc_stat(pid: u32) -> Option<ProcStat> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // pid (comm) state ppid ...; comm may hold spaces and parentheses
    let open = text.find('(')?;
    let close = text.rfind(')')?;
    let comm = text.get(open + 1..close)?.to_string();
    let mut rest = text.get(close + 1..)?.split_whitespace();
    let state = rest.next()?.chars().next()?;
    let ppid = rest.next()?.parse().ok()?;
    Some(ProcStat { comm, state, ppid })
}

/// The children of `parent` whose name starts with `occ-`, by name.
fn stage_children(parent: u32) -> BTreeMap<String, u32> {
    let mut out = BTreeMap::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return out;
    };
    for entry in dir.filter_map(Result::ok) {
        let Some(pid) = entry
            .file_name()
            .to_str()
            .and_then(|s| s.parse::<u32>().ok())
        else {
            continue;
        };
        if let Some(stat) = proc_stat(pid)
            && stat.ppid == parent
            && stat.comm.starts_with("occ-")
            && stat.state != 'Z'
        {
            out.insert(stat.comm, pid);
        }
    }
    out
}

/// Whether process `pid` (named `comm`) has ended: gone, a zombie, or its pid reused.
fn ended(pid: u32, comm: &str) -> bool {
    proc_stat(pid).is_none_or(|s| s.state == 'Z' || s.comm != comm)
}

fn signal(pid: u32, sig: libc::c_int) {
    let pid = libc::pid_t::try_from(pid).expect("pid fits pid_t");
    // SAFETY: kill has no memory preconditions; the pid is a stage process found as a child
    // of the test's own `occ` a moment ago.
    let rc = unsafe { libc::kill(pid, sig) };
    assert_eq!(
        rc,
        0,
        "kill({pid}, {sig}): {}",
        std::io::Error::last_os_error()
    );
}

/// Per topic, the (log_time, publish_time, data) of every message, in file order.
type Recording = BTreeMap<String, Vec<(u64, u64, Vec<u8>)>>;

fn read_recording(path: &Path) -> Recording {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut out = Recording::new();
    for message in mcap::MessageStream::new(&bytes).expect("an MCAP file") {
        let m = message.unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        out.entry(m.channel.topic.clone()).or_default().push((
            m.log_time,
            m.publish_time,
            m.data.into_owned(),
        ));
    }
    out
}

fn count(rec: &Recording, topic: &str) -> usize {
    rec.get(topic).map_or(0, Vec::len)
}

/// The `--json` latency report.
fn read_report(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).expect("latency JSON")
}

fn entries<'a>(report: &'a serde_json::Value, key: &str) -> &'a Vec<serde_json::Value> {
    report[key]
        .as_array()
        .unwrap_or_else(|| panic!("no {key:?} array in {report}"))
}

fn stage_field(report: &serde_json::Value, stage: &str, field: &str) -> u64 {
    entries(report, "stages")
        .iter()
        .find(|s| s["name"] == stage)
        .and_then(|s| s[field].as_u64())
        .unwrap_or_else(|| panic!("no stage {stage:?} with {field:?} in {report}"))
}

fn assert_no_shm(prefix: &str) {
    assert_eq!(
        shm_files(prefix),
        Vec::<String>::new(),
        "/dev/shm still holds files of prefix {prefix}"
    );
}

/// A lock-step replay of `log` through a fresh graph that records into `dir/<tag>.mcap`.
fn lockstep_replay(
    dir: &Path,
    log: &Path,
    tag: &str,
    ingest_args: Option<&str>,
) -> (Finished, Recording, serde_json::Value) {
    let mut g = GraphFile::replay(tag, "realtime", dir.join(format!("{tag}.mcap")));
    if let Some(args) = ingest_args {
        g = g.with("ingest", args);
    }
    lockstep_replay_of(dir, log, &g)
}

/// [`lockstep_replay`] of the graph `g`: its run, recording and latency report.
fn lockstep_replay_of(
    dir: &Path,
    log: &Path,
    g: &GraphFile,
) -> (Finished, Recording, serde_json::Value) {
    let tag = g.tag.as_str();
    let graph = g.write(dir, &format!("{tag}.toml"));
    let json = dir.join(format!("{tag}.json"));
    let done = run_occ(
        dir,
        tag,
        &[
            "replay",
            graph.to_str().unwrap(),
            "--log",
            log.to_str().unwrap(),
            "--pace",
            "lockstep",
            "--json",
            json.to_str().unwrap(),
        ],
    );
    done.assert_success(&format!("lock-step replay {tag}"));
    assert_no_shm(&g.prefix);
    (done, read_recording(&g.recording), read_report(&json))
}

#[test]
fn lockstep_replay_is_deterministic() {
    require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    let log = simulate(dir.path());
    // Nothing is lost (checked in `lockstep_replay_loses_no_sweep`), so no credit times out.
    let credit = None;
    let (a_run, a, a_report) = lockstep_replay(dir.path(), &log, "det_a", credit);
    let (b_run, b, b_report) = lockstep_replay(dir.path(), &log, "det_b", credit);
    eprintln!(
        "lock-step replays took {:.1} s and {:.1} s",
        a_run.wall_s, b_run.wall_s
    );

    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        b.keys().collect::<Vec<_>>(),
        "the same topics"
    );
    let counts: Vec<(&String, usize)> = a.iter().map(|(t, m)| (t, m.len())).collect();
    eprintln!("messages per topic: {counts:?}");
    assert!(count(&a, TOPIC_PLAN) > 0, "no plans recorded: {counts:?}");
    assert_eq!(
        count(&a, TOPIC_PLAN),
        count(&a, TOPIC_OCCUPANCY),
        "one plan per recorded forecast: {counts:?}"
    );
    assert_same_recordings(&a, &b);
    for report in [&a_report, &b_report] {
        for stage in entries(report, "stages") {
            assert_eq!(stage["drops"], 0, "a stage lost input samples: {stage}");
            assert_eq!(stage["restarts"], 0, "a stage restarted: {stage}");
        }
    }
}

/// Every topic of `a` and `b` holds the same messages, byte for byte and in order (the
/// latency reports only as many).
fn assert_same_recordings(a: &Recording, b: &Recording) {
    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        b.keys().collect::<Vec<_>>(),
        "the same topics"
    );
    for (topic, messages) in a {
        if topic == TOPIC_LATENCY {
            assert_eq!(
                messages.len(),
                count(b, topic),
                "{topic}: message counts differ"
            );
            continue;
        }
        let other = &b[topic];
        assert_eq!(
            messages.len(),
            other.len(),
            "{topic}: message counts differ"
        );
        for (i, (x, y)) in messages.iter().zip(other).enumerate() {
            assert!(
                x == y,
                "{topic}: message {i} differs (log_time {} vs {}, publish_time {} vs {}, {} vs {} bytes)",
                x.0,
                y.0,
                x.1,
                y.1,
                x.2.len(),
                y.2.len()
            );
        }
    }
}

/// The number a tracing line gives `key` (`key=N`).
fn log_field(line: &str, key: &str) -> Option<u64> {
    line.split_once(&format!(" {key}="))
        .and_then(|(_, rest)| rest.split(' ').next())
        .and_then(|n| n.parse().ok())
}

/// A lock-step replay of a 12 s log in which `node` (binary `occ-<node>`) is SIGKILLed
/// 0.7 s after the graph is ready, and a clean run of the same log.
struct KilledRun {
    clean: Recording,
    killed: Recording,
    /// A cut recording was left beside the killed run's (`<recording>.cut`).
    cut_left: bool,
    done: Finished,
    report: serde_json::Value,
    sweeps: usize,
}

fn lockstep_with_a_kill(node: &'static str) -> KilledRun {
    lockstep_with_a_kill_after(node, &wait_700_ms, None)
}

fn wait_700_ms(_prefix: &str) {
    std::thread::sleep(Duration::from_millis(700));
}

/// [`lockstep_with_a_kill`], killing once `wait` (given the graph's prefix) returns, the
/// killed run's graph with the node line `line` (of the node killed).
fn lockstep_with_a_kill_after(
    node: &'static str,
    wait: &dyn Fn(&str),
    line: Option<&str>,
) -> KilledRun {
    require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    let log = simulate_for(dir.path(), "resume.mcap", 12);
    let sweeps = sweep_times(&log).len();
    let (_, clean, _) = lockstep_replay(dir.path(), &log, &format!("{node}_clean"), None);
    assert_eq!(count(&clean, TOPIC_PLAN), sweeps, "one plan per sweep");

    let mut g = GraphFile::replay(
        &format!("{node}_killed"),
        "realtime",
        dir.path().join(format!("{node}_killed.mcap")),
    );
    if let Some(line) = line {
        g.extra.push((node, line.to_string()));
    }
    let (mut occ, json) = start_replay(dir.path(), &g, &log, &["--pace", "lockstep"], false);
    let stages = occ.wait_ready();
    wait(&g.prefix);
    let binary = format!("occ-{node}");
    let pid = stages[binary.as_str()];
    assert!(
        !ended(pid, &binary),
        "{binary} finished before it could be killed"
    );
    signal(pid, libc::SIGKILL);
    let done = occ.finish();
    done.assert_success(&format!("the lock-step replay with a killed {node}"));
    assert_no_shm(&g.prefix);
    let report = read_report(&json);
    assert!(
        stage_field(&report, node, "restarts") >= 1,
        "no restart of {node}: {report}"
    );
    KilledRun {
        clean,
        killed: read_recording(&g.recording),
        cut_left: Path::new(&format!("{}.cut", g.recording.display())).exists(),
        done,
        report,
        sweeps,
    }
}

/// Kills `node` in the middle of a lock-step replay: its restart resumes (`resumed` is in
/// the log), no credit waits out its timeout, and the recording is the clean run's.
fn assert_exact_restart(node: &'static str, resumed: &str) -> String {
    assert_exact_restart_of(lockstep_with_a_kill(node), node, resumed)
}

/// [`assert_exact_restart`] of a run already made; returns occ's stderr.
fn assert_exact_restart_of(run: KilledRun, node: &str, resumed: &str) -> String {
    let stderr = &run.done.stderr;
    assert!(
        !stderr.contains("no credit in time"),
        "the restarted {node} left a credit to its timeout:\n{stderr}"
    );
    assert!(
        stderr.contains(resumed),
        "the restart of {node} did not resume:\n{stderr}"
    );
    for chain in entries(&run.report, "chains") {
        assert_eq!(chain["drops"], 0, "a chain lost sweeps: {chain}");
    }
    // nothing lost, nothing sent twice: the recording is the clean run's
    assert_eq!(
        count(&run.killed, TOPIC_PLAN),
        run.sweeps,
        "one plan per sweep"
    );
    assert_same_recordings(&run.clean, &run.killed);
    run.done.stderr
}

#[test]
fn a_killed_ingest_resumes_after_its_last_sweep_and_the_recording_is_unchanged() {
    assert_exact_restart("ingest", "resumes after the last sweep published");
}

#[test]
fn a_killed_voxelizer_rebuilds_its_history_and_the_recording_is_unchanged() {
    assert_exact_restart("voxelizer", "resumes after the last input finished");
}

#[test]
fn a_killed_forecaster_gets_its_input_again_and_the_recording_is_unchanged() {
    assert_exact_restart("forecaster", "resumes after the last input finished");
}

#[test]
fn a_killed_scorer_gets_its_input_again_and_the_recording_is_unchanged() {
    assert_exact_restart("scorer", "resumes after the last input finished");
}

/// The critic holds up to 3 s of forecasts waiting for their futures, more than the
/// edges' history: it keeps its window and sums in its state directory, and its restart
/// continues the run, so that every evaluation and the final summary are the clean run's.
#[test]
fn a_killed_critic_restores_its_window_and_the_recording_is_unchanged() {
    // killed once it has evaluated a few forecasts, as its own state file says
    // (occ_supervise's RunStateDir: beside the prefix's lock)
    let evaluated = |prefix: &str| -> Option<u64> {
        let dir = occ_supervise::run_state_path(prefix);
        let state: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("critic/state.json")).ok()?).ok()?;
        state["run"]["counters"]["evaluated"].as_u64()
    };
    let wait = |prefix: &str| {
        let clock = Stopwatch::start();
        while evaluated(prefix).unwrap_or(0) < 3 {
            assert!(
                clock.elapsed_s() < 60.0,
                "the critic evaluated nothing in 60 s"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    };
    let run = lockstep_with_a_kill_after("critic", &wait, None);
    let stderr = assert_exact_restart_of(run, "critic", "its run continues exactly");
    // it was killed with forecasts waiting: the window restored is not empty
    let line = stderr
        .lines()
        .find(|l| l.contains("its run continues exactly"))
        .unwrap();
    let waiting =
        log_field(line, "forecasts").unwrap_or_else(|| panic!("no forecast count in {line:?}"));
    eprintln!("{line}");
    assert!(waiting > 0, "no forecast was waiting at the kill: {line}");
    assert!(
        !line.contains("evaluated=0"),
        "nothing evaluated before the kill: {line}"
    );
    assert!(
        !stderr.contains("the evaluations the previous process still held are lost"),
        "{stderr}"
    );
}

/// A recorder killed with SIGKILL leaves its file cut (no summary, no end). Its restart
/// moves the cut file aside and copies the readable part into the new recording first, so
/// the run's recording is complete and valid, holds what the killed process wrote out, and
/// misses at most one gap: the messages of its last chunk, not yet written when it died.
#[test]
fn a_killed_recorder_keeps_what_it_wrote_before_the_kill() {
    // the replay graphs say "never" (deploy/replay.toml); a graph may restart it
    let run =
        lockstep_with_a_kill_after("recorder", &wait_700_ms, Some("restart = \"on-failure\""));
    let stderr = &run.done.stderr;
    let line = stderr
        .lines()
        .find(|l| l.contains("copied from the cut file"))
        .unwrap_or_else(|| panic!("the restarted recorder did not continue:\n{stderr}"));
    eprintln!("{line}");
    let copied =
        log_field(line, "messages").unwrap_or_else(|| panic!("no message count in {line:?}"));
    assert!(copied > 0, "nothing was written before the kill: {line}");
    let mut missing_total = 0;
    for (topic, clean) in &run.clean {
        if topic == TOPIC_LATENCY {
            continue; // its values are the run's own timings
        }
        let killed = run.killed.get(topic).map_or(&[][..], Vec::as_slice);
        // the killed run's messages are the clean run's, in order, less one gap
        let (mut at, mut missing) = (0, Vec::new());
        for (i, message) in clean.iter().enumerate() {
            if killed.get(at) == Some(message) {
                at += 1;
            } else {
                missing.push(i);
            }
        }
        assert_eq!(
            at,
            killed.len(),
            "{topic}: a message the clean run does not have"
        );
        if let (Some(first), Some(last)) = (missing.first(), missing.last()) {
            assert_eq!(
                last - first + 1,
                missing.len(),
                "{topic}: the missing messages are not one gap: {missing:?}"
            );
        }
        missing_total += missing.len();
        assert_eq!(
            killed.last(),
            clean.last(),
            "{topic}: the run's end differs"
        );
    }
    eprintln!("messages missing from the killed run's recording: {missing_total}");
    assert!(
        !run.killed.is_empty() && count(&run.killed, TOPIC_PLAN) >= run.sweeps / 2,
        "{missing_total} missing"
    );
    assert!(!run.cut_left, "the cut file was left beside the recording");
}

/// The replay graphs never restart the recorder: killed with SIGKILL, it stops the run and
/// leaves its recording cut, which ordinary readers refuse; `occ recover` copies what it
/// holds into a complete file.
#[test]
fn a_recording_cut_by_a_killed_recorder_is_recovered() {
    require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let log = simulate_for(d, "cut.mcap", 12);
    let g = GraphFile::replay("recorder_cut", "realtime", d.join("cut_recording.mcap"));
    let (mut occ, _) = start_replay(d, &g, &log, &["--pace", "lockstep"], false);
    let stages = occ.wait_ready();
    wait_700_ms(&g.prefix);
    signal(stages["occ-recorder"], libc::SIGKILL);
    let done = occ.finish();
    assert!(
        !done.status.success(),
        "the run goes on without its recorder"
    );
    assert!(
        done.stderr.contains("restart policy is 'never'"),
        "{}",
        done.stderr
    );
    let cut = std::fs::read(&g.recording).unwrap();
    assert!(
        mcap::MessageStream::new(&cut).unwrap().any(|m| m.is_err()),
        "the cut file reads as whole"
    );
    let recovered = d.join("recovered.mcap");
    let f = run_occ(
        d,
        "recover",
        &[
            "recover",
            g.recording.to_str().unwrap(),
            "--out",
            recovered.to_str().unwrap(),
        ],
    );
    assert!(f.status.success(), "occ recover: {}", f.stderr);
    let rec = read_recording(&recovered);
    assert!(
        count(&rec, TOPIC_PLAN) > 0,
        "nothing recovered: {}",
        f.stdout
    );
    assert!(
        count(&rec, TOPIC_OCCUPANCY) > 0,
        "nothing recovered: {}",
        f.stdout
    );
}

#[test]
fn lockstep_replay_loses_no_sweep() {
    require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    let log = simulate(dir.path());
    let sweeps = sweep_times(&log).len();
    // A 1.5 s credit timeout: far above one sweep's wait, below the sum of the 40 waits
    // (a timeout that counted from the first wait, not each sweep's, passed nodes over).
    let (run, rec, report) = lockstep_replay(
        dir.path(),
        &log,
        "lossless",
        Some(r#"args = ["--credit-timeout-ms", "1500"]"#),
    );
    assert!(
        !run.stderr.contains("no credit in time"),
        "a credit timed out:\n{}",
        run.stderr
    );
    for chain in entries(&report, "chains") {
        assert_eq!(chain["drops"], 0, "a chain lost sweeps: {chain}");
    }
    for stage in entries(&report, "stages") {
        assert_eq!(stage["drops"], 0, "a stage lost input samples: {stage}");
    }
    assert_eq!(
        count(&rec, TOPIC_PLAN),
        sweeps,
        "one plan per sweep of the log"
    );
}

#[test]
fn killing_the_supervisor_leaves_no_orphan() {
    require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    let g = GraphFile::run_sim("orphan", 120, dir.path().join("orphan.mcap"));
    let graph = g.write(dir.path(), "orphan.toml");
    let graph = graph.to_str().unwrap();

    let mut occ = Occ::start(dir.path(), "orphan_1", &["run", graph], false);
    let stages = occ.wait_ready();
    let files = shm_files(&g.prefix);
    assert!(!files.is_empty(), "the graph runs in /dev/shm");
    // every file of the running graph is the user's alone, iceoryx2's management file
    // (created 0666) included
    for name in &files {
        use std::os::unix::fs::PermissionsExt;
        let Ok(meta) = std::fs::metadata(Path::new("/dev/shm").join(name)) else {
            continue; // removed meanwhile
        };
        let mode = meta.permissions().mode() & 0o777;
        assert_eq!(mode & 0o077, 0, "{name} is {mode:o}");
    }
    assert!(
        files.iter().any(|n| n.ends_with(".global_mgmt")),
        "no management file among {files:?}"
    );
    occ.child.kill().expect("SIGKILL occ");
    occ.child.wait().expect("reap occ");

    // PR_SET_PDEATHSIG: every stage gets SIGTERM when the supervisor dies and stops
    let watch = Stopwatch::start();
    let mut alive: Vec<(&String, &u32)> = stages.iter().collect();
    while !alive.is_empty() && watch.elapsed() < ORPHAN_TIMEOUT {
        alive.retain(|(name, pid)| !ended(**pid, name));
        std::thread::sleep(POLL);
    }
    assert!(
        alive.is_empty(),
        "stages outlived their SIGKILLed supervisor by {ORPHAN_TIMEOUT:?}: {alive:?}"
    );
    // the dead supervisor's own node stays behind until the next start removes it
    assert!(
        !shm_files(&g.prefix).is_empty(),
        "expected the dead graph's stale shared memory in /dev/shm"
    );

    let second = run_occ(dir.path(), "orphan_2", &["run", graph, "--duration", "2"]);
    second.assert_success("the second run over the stale shared memory");
    assert_no_shm(&g.prefix);
}

/// Kills `node` 0.5 s into a real-time replay of a 4 s log: the stage restarts, the graph
/// goes on to the last sweep, and every sweep has a plan or is counted as a drop.
fn assert_realtime_restart(node: &str) {
    require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    let log = simulate(dir.path());
    let times = sweep_times(&log);
    let recording = dir.path().join("crash.mcap");
    let g = GraphFile::replay(&format!("crash_{node}"), "realtime", recording.clone());
    let (mut occ, json) = start_replay(dir.path(), &g, &log, &[], false);
    let stages = occ.wait_ready();
    std::thread::sleep(Duration::from_millis(500));
    signal(stages[format!("occ-{node}").as_str()], libc::SIGKILL);
    // Ingest published sweep k no earlier than k sweep periods after occ started, so every
    // sweep later than this offset was published after the kill.
    let killed_after_ns = i64::try_from(occ.watch.elapsed().as_nanos()).unwrap();
    let done = occ.finish();
    done.assert_success(&format!("the replay with a killed {node}"));
    assert_no_shm(&g.prefix);

    let report = read_report(&json);
    assert!(
        stage_field(&report, node, "restarts") >= 1,
        "no restart of the {node}: {report}"
    );
    let rec = read_recording(&recording);
    let t0 = times[0];
    let last = *times.last().unwrap();
    assert!(
        last - t0 > killed_after_ns + 5 * SWEEP_PERIOD_NS,
        "the graph took too long to start to test a crash in a {} s log (killed at {:.2} s)",
        (last - t0) as f64 / 1e9,
        killed_after_ns as f64 / 1e9
    );
    let plan_times: Vec<i64> = rec
        .get(TOPIC_PLAN)
        .map(|m| {
            m.iter()
                .map(|(t, _, _)| i64::try_from(*t).unwrap())
                .collect()
        })
        .unwrap_or_default();
    let after: Vec<&i64> = plan_times
        .iter()
        .filter(|&&t| t - t0 > killed_after_ns)
        .collect();
    assert!(
        after.len() >= 3,
        "too few plans after the crash ({:.2} s into the log): {} of {}",
        killed_after_ns as f64 / 1e9,
        after.len(),
        plan_times.len()
    );
    assert_eq!(plan_times.last(), Some(&last), "the last sweep has a plan");
    // what the kill lost is counted: every sweep has a plan or is a drop of the chain
    let chain = entries(&report, "chains")
        .iter()
        .find(|c| c["name"] == "sweep_to_plan")
        .unwrap_or_else(|| panic!("no sweep_to_plan chain in {report}"));
    let (planned, dropped) = (
        chain["samples"].as_u64().unwrap(),
        chain["drops"].as_u64().unwrap(),
    );
    assert_eq!(
        planned as usize,
        plan_times.len(),
        "the chain's samples are the recorded plans: {chain}"
    );
    assert_eq!(
        (planned + dropped) as usize,
        times.len(),
        "{planned} plans and {dropped} drops for {} sweeps: {chain}",
        times.len()
    );
}

#[test]
fn a_killed_stage_is_restarted_and_the_graph_continues() {
    assert_realtime_restart("voxelizer");
}

#[test]
fn a_killed_forecaster_in_real_time_loses_only_counted_sweeps() {
    assert_realtime_restart("forecaster");
}

#[test]
fn a_killed_scorer_in_real_time_loses_only_counted_sweeps() {
    assert_realtime_restart("scorer");
}

#[test]
fn a_killed_ingest_in_real_time_loses_only_counted_sweeps() {
    assert_realtime_restart("ingest");
}

#[test]
fn a_hung_stage_is_detected_by_its_missed_heartbeats() {
    require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    let log = simulate(dir.path());
    let g = GraphFile::replay("hang", "realtime", dir.path().join("hang.mcap"))
        .with("scorer", "heartbeat_timeout_ms = 500");
    let (mut occ, json) = start_replay(dir.path(), &g, &log, &[], true);
    let stages = occ.wait_ready();
    std::thread::sleep(Duration::from_millis(500));
    // stopped, the scorer neither works nor heartbeats; the supervisor SIGKILLs it
    signal(stages["occ-scorer"], libc::SIGSTOP);
    let done = occ.finish();
    done.assert_success("the replay with a hung scorer");
    assert_no_shm(&g.prefix);
    let detected = done
        .stderr
        .lines()
        .any(|l| l.contains("missed heartbeats") && l.contains("scorer"));
    assert!(
        detected,
        "no missed heartbeats of the scorer:\n{}",
        done.stderr
    );
    let report = read_report(&json);
    assert!(
        stage_field(&report, "scorer", "restarts") >= 1,
        "no restart of the scorer: {report}"
    );
    assert!(
        ended(stages["occ-scorer"], "occ-scorer"),
        "the stopped scorer still exists"
    );
}

/// Asserts that `out` failed within [`FAIL_FAST`], without a panic and without a restart,
/// saying every one of `needles` on stderr.
fn assert_fails_fast(out: &Finished, what: &str, needles: &[&str]) {
    assert!(
        !out.status.success(),
        "{what} was accepted:\nstdout:\n{}\nstderr:\n{}",
        out.stdout,
        out.stderr
    );
    assert!(
        !out.stderr.contains("panicked"),
        "{what}: panicked:\n{}",
        out.stderr
    );
    for needle in needles {
        assert!(
            out.stderr.contains(needle),
            "{what}: stderr lacks {needle:?}:\n{}",
            out.stderr
        );
    }
    assert!(
        !out.stderr.contains("restarting"),
        "{what} was retried:\n{}",
        out.stderr
    );
    // generous: a retried failure takes restarts x (backoff + start), a hang the 10 s
    // ready timeout
    assert!(
        out.wall_s < FAIL_FAST.as_secs_f64(),
        "{what} took {:.1} s to fail",
        out.wall_s
    );
}

#[test]
fn a_log_without_one_usable_sweep_fails_fast_instead_of_hanging() {
    require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    // poses, and ten clouds whose every point is NaN
    let log = dir.path().join("nan.mcap");
    let topics = occ_log::LogTopics::default();
    let mut w = occ_log::LogWriter::create(&log, &topics).unwrap();
    let t0 = 1_700_000_000_000_000_000i64;
    for k in 0..10i64 {
        let t = t0 + k * 100_000_000;
        let pose = occ_geom::pose_from_xyz_yaw(0.0, k as f64, 1.84, 0.0);
        w.write_transform(t, &topics.world_frame, &topics.sensor_frame, &pose)
            .unwrap();
        w.write_points(t, &topics.sensor_frame, &[[f32::NAN; 3]; 50], None)
            .unwrap();
    }
    w.finish().unwrap();
    let g = GraphFile::replay("nan", "lockstep", dir.path().join("nan_rec.mcap"));
    let graph = g.write(dir.path(), "nan.toml");
    let out = run_occ(
        dir.path(),
        "nan",
        &[
            "replay",
            graph.to_str().unwrap(),
            "--log",
            log.to_str().unwrap(),
        ],
    );
    assert_fails_fast(&out, "a log of NaN clouds", &["without one usable sweep"]);
    assert_no_shm(&g.prefix);
}

#[test]
fn a_bad_graph_file_is_reported_and_not_retried() {
    require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    let log = simulate(dir.path());
    let log = log.to_str().unwrap();

    // a TOML syntax error: file and line; nothing starts
    let syntax = dir.path().join("syntax.toml");
    std::fs::write(
        &syntax,
        "[graph]\nname = \"bad\"\nmode = \"replay\"\n[[node]\nname = \"x\"\n",
    )
    .unwrap();
    let out = run_occ(
        dir.path(),
        "syntax",
        &["replay", syntax.to_str().unwrap(), "--log", log],
    );
    assert_fails_fast(&out, "a TOML syntax error", &["syntax.toml:4:"]);
    assert!(!out.stderr.contains("starting graph"), "{}", out.stderr);

    // a validation error (an unknown kind): file and line of the field; nothing starts
    let g = GraphFile::replay("badkind", "realtime", dir.path().join("badkind.mcap"));
    let text = g
        .toml()
        .replace("kind = \"voxelizer\"", "kind = \"voxeliser\"");
    let line = text
        .lines()
        .position(|l| l.contains("voxeliser"))
        .map(|i| i + 1)
        .unwrap();
    let badkind = dir.path().join("badkind.toml");
    std::fs::write(&badkind, text).unwrap();
    let out = run_occ(
        dir.path(),
        "badkind",
        &["replay", badkind.to_str().unwrap(), "--log", log],
    );
    let location = format!("badkind.toml:{line}:");
    assert_fails_fast(&out, "an unknown node kind", &[&location, "voxeliser"]);
    assert!(!out.stderr.contains("starting graph"), "{}", out.stderr);
    assert_no_shm(&g.prefix);

    // a forecaster whose model does not exist: the stage's configuration error (exit code
    // 78) stops the graph at start, never restarted
    let mut g = GraphFile::replay("onnx", "realtime", dir.path().join("onnx.mcap"));
    let model = dir.path().join("nonexistent.onnx");
    g.forecaster = format!("backend = \"onnx\"\nmodel = {:?}", model.to_str().unwrap());
    let graph = g.write(dir.path(), "onnx.toml");
    let out = run_occ(
        dir.path(),
        "onnx",
        &["replay", graph.to_str().unwrap(), "--log", log],
    );
    assert_fails_fast(
        &out,
        "a missing ONNX model",
        &[
            "node 'forecaster'",
            "configuration error",
            "nonexistent.onnx",
        ],
    );
    eprintln!("the configuration error took {:.1} s", out.wall_s);
    assert_no_shm(&g.prefix);
}

#[test]
fn points_beyond_max_points_are_counted_in_the_stage_table_and_the_json() {
    require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    // the first sweep is small, so fitting max_points to it leaves the graph's 4096
    let log = dir.path().join("growing.mcap");
    let file = std::fs::File::create(&log).unwrap();
    let mut w = occ_log::LogWriter::new(
        std::io::BufWriter::new(file),
        &occ_log::LogTopics::default(),
    )
    .unwrap();
    let (sweeps, big) = (20i64, 5_000usize);
    for j in 0..sweeps {
        let t = 1_000_000_000 + 100_000_000 * j;
        let pose = occ_geom::pose_from_xyz_yaw(0.5 * j as f64, 0.0, 1.8, 0.0);
        w.write_transform(t, "world", "lidar", &pose).unwrap();
        let n = if j == 0 { 100 } else { big };
        let pts: Vec<[f32; 3]> = (0..n)
            .map(|i| {
                let a = i as f32 * 0.01;
                [10.0 * a.cos(), 10.0 * a.sin(), 0.5]
            })
            .collect();
        w.write_points(t, "lidar", &pts, None).unwrap();
    }
    drop(w.finish().unwrap());
    let g = GraphFile::replay("trunc", "lockstep", dir.path().join("trunc.mcap"))
        .with_graph("max_points = 4096");
    let (done, _, report) = lockstep_replay_of(dir.path(), &log, &g);
    let want = (sweeps as u64 - 1) * (big as u64 - 4096);
    assert_eq!(
        stage_field(&report, "ingest", "discarded"),
        want,
        "{report}"
    );
    assert_eq!(
        stage_field(&report, "voxelizer", "discarded"),
        0,
        "{report}"
    );
    let text = format!("{}{}", done.stdout, done.stderr);
    assert!(
        text.contains("discarded"),
        "the stage table has no discarded column:\n{text}"
    );
    assert!(
        text.contains(&want.to_string()),
        "the table does not show {want}:\n{text}"
    );
}

/// One `GET path` against `addr`; the whole response.
fn http_get(addr: &str, path: &str) -> String {
    use std::io::{Read as _, Write as _};
    let mut s = std::net::TcpStream::connect(addr).expect("connect to the metrics server");
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: {addr}\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

/// The samples of a Prometheus text body, `name{labels}` to value, after checking that
/// every sample line parses and every family has a `# TYPE`.
fn prometheus_samples(body: &str) -> BTreeMap<String, f64> {
    let mut typed = Vec::new();
    let mut out = BTreeMap::new();
    for line in body.lines().filter(|l| !l.is_empty()) {
        if let Some(rest) = line.strip_prefix("# TYPE ") {
            typed.push(rest.split(' ').next().unwrap().to_string());
            continue;
        }
        if line.starts_with('#') {
            continue;
        }
        let (key, value) = line.rsplit_once(' ').unwrap_or_else(|| panic!("{line:?}"));
        let value: f64 = value.parse().unwrap_or_else(|_| panic!("{line:?}"));
        let name = key.split('{').next().unwrap();
        assert!(
            typed.iter().any(|t| name.starts_with(t.as_str())),
            "{name} has no # TYPE line:\n{body}"
        );
        out.insert(key.to_string(), value);
    }
    out
}

#[test]
fn metrics_are_scraped_in_the_prometheus_text_format_while_the_graph_runs() {
    require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    let log = simulate_for(dir.path(), "drive.mcap", 6);
    let g = GraphFile::replay("metrics", "realtime", dir.path().join("metrics.mcap"));
    let (mut occ, _) = start_replay(dir.path(), &g, &log, &["--metrics", "127.0.0.1:0"], false);
    occ.wait_ready();
    let stderr = occ.stderr_text();
    let addr = stderr
        .split("metrics (Prometheus text format) at http://")
        .nth(1)
        .and_then(|rest| rest.split("/metrics").next())
        .unwrap_or_else(|| panic!("occ did not say where the metrics are:\n{stderr}"))
        .to_string();
    // scrape until the first sweeps completed their chains (refreshed once a second)
    let watch = Stopwatch::start();
    let samples = loop {
        let response = http_get(&addr, "/metrics");
        assert!(response.starts_with("HTTP/1.1 200 OK\r\n"), "{response}");
        assert!(
            response.contains("Content-Type: text/plain; version=0.0.4"),
            "{response}"
        );
        let body = response.split("\r\n\r\n").nth(1).unwrap_or_default();
        let samples = prometheus_samples(body);
        let count = samples
            .get("occ_chain_latency_seconds_count{chain=\"sweep_to_plan\"}")
            .copied()
            .unwrap_or(0.0);
        // the critic evaluates a forecast once its 3 s of future have arrived
        let evaluated = samples
            .get("occ_critic_evaluations_total")
            .copied()
            .unwrap_or(0.0);
        if count >= 5.0 && evaluated >= 3.0 {
            break samples;
        }
        assert!(
            watch.elapsed() < Duration::from_secs(20),
            "no completed chain or critic evaluation in the metrics after 20 s:\n{body}"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(http_get(&addr, "/other").starts_with("HTTP/1.1 404"));
    // the histogram's buckets are cumulative and end at the count
    let chain = "chain=\"sweep_to_plan\"";
    let buckets: Vec<(f64, f64)> = samples
        .iter()
        .filter(|(k, _)| k.starts_with("occ_chain_latency_seconds_bucket{") && k.contains(chain))
        .map(|(k, v)| {
            let le = k.split("le=\"").nth(1).unwrap().trim_end_matches("\"}");
            let le = if le == "+Inf" {
                f64::INFINITY
            } else {
                le.parse().unwrap()
            };
            (le, *v)
        })
        .collect();
    let mut sorted = buckets.clone();
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
    assert!(sorted.windows(2).all(|w| w[0].1 <= w[1].1), "{sorted:?}");
    let count = samples[&format!("occ_chain_latency_seconds_count{{{chain}}}")];
    assert_eq!(
        sorted.last().unwrap(),
        &(f64::INFINITY, count),
        "{sorted:?}"
    );
    assert!(samples[&format!("occ_chain_latency_seconds_sum{{{chain}}}")] > 0.0);
    assert_eq!(
        samples[&format!("occ_chain_budget_seconds{{{chain}}}")],
        0.1
    );
    for stage in [
        "ingest",
        "voxelizer",
        "forecaster",
        "critic",
        "scorer",
        "recorder",
    ] {
        let s = format!("{{stage=\"{stage}\"}}");
        assert_eq!(samples[&format!("occ_stage_running{s}")], 1.0, "{stage}");
        assert_eq!(
            samples[&format!("occ_stage_restarts_total{s}")],
            0.0,
            "{stage}"
        );
        assert_eq!(
            samples[&format!("occ_stage_hangs_total{s}")],
            0.0,
            "{stage}"
        );
        let age = samples[&format!("occ_stage_heartbeat_age_seconds{s}")];
        assert!((0.0..3.0).contains(&age), "{stage}: heartbeat {age} s old");
    }
    // the online critic's F1 and AP per horizon, of the last evaluation and the run's mean
    for h in ["0.0", "1.0", "3.0"] {
        for key in ["f1", "ap", "f1_mean", "ap_mean"] {
            let v = samples[&format!("occ_critic_{key}{{horizon_s=\"{h}\"}}")];
            assert!(v > 0.0 && v <= 1.0, "{key} at {h} s: {v}");
        }
    }
    assert!(samples.contains_key(&format!("occ_chain_misses_total{{{chain}}}")));
    assert!(samples.contains_key(&format!("occ_chain_drops_total{{{chain}}}")));
    let done = occ.finish();
    done.assert_success("the replay with --metrics");
    assert_no_shm(&g.prefix);
}

#[test]
fn a_metrics_address_in_use_is_a_clear_error_before_the_graph_starts() {
    require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    let log = simulate(dir.path());
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let g = GraphFile::replay("metricsbusy", "realtime", dir.path().join("busy.mcap"));
    let (mut occ, _) = start_replay(dir.path(), &g, &log, &["--metrics", &addr], false);
    let done = occ.finish();
    assert!(!done.status.success(), "{}", done.stderr);
    assert!(
        done.stderr.contains(&format!("--metrics {addr}")),
        "{}",
        done.stderr
    );
    assert_no_shm(&g.prefix);
}

#[test]
fn the_live_view_streams_forecast_grids_to_a_websocket_client() {
    use prost::Message as _;
    use tungstenite::client::IntoClientRequest as _;
    require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    let log = simulate_for(dir.path(), "drive.mcap", 6);
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let addr = format!("127.0.0.1:{port}");
    let g = GraphFile::replay("live", "realtime", dir.path().join("live.mcap"));
    // the recorder (the graph's last node but the chains) also takes the sweeps, whose
    // points go to the live view only
    let graph = g.write(dir.path(), "live.toml");
    let text = std::fs::read_to_string(&graph).unwrap();
    let metrics_input = "    { service = \"metrics\", message = \"metrics\" },\n]";
    let at = text.rfind(metrics_input).expect("the recorder's inputs");
    assert!(text[..at].ends_with("{ service = \"plan\", message = \"plan\" },\n"));
    let text = format!(
        "{}    {{ service = \"metrics\", message = \"metrics\" }},\n    {{ service = \"sweep\", message = \"sweep\" }},\n]{}",
        &text[..at],
        &text[at + metrics_input.len()..]
    );
    std::fs::write(&graph, text).unwrap();
    let json = dir.path().join("live.json");
    let mut occ = Occ::start(
        dir.path(),
        "live",
        &[
            "replay",
            graph.to_str().unwrap(),
            "--log",
            log.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
            "--live",
            &addr,
        ],
        false,
    );
    occ.wait_ready();
    let mut request = format!("ws://{addr}").into_client_request().unwrap();
    request
        .headers_mut()
        .insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
    let (mut ws, response) = tungstenite::connect(request).expect("connect to the live view");
    assert_eq!(
        response.headers()["sec-websocket-protocol"],
        "foxglove.sdk.v1"
    );
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    }
    // the server advertises every recorded topic; subscribe to the occupancy grids
    let watch = Stopwatch::start();
    let channel = loop {
        assert!(
            watch.elapsed() < Duration::from_secs(20),
            "no advertisement"
        );
        let tungstenite::Message::Text(text) = ws.read().expect("a message from the server") else {
            continue;
        };
        let msg: serde_json::Value = serde_json::from_str(&text).unwrap();
        if msg["op"] != "advertise" {
            continue;
        }
        let channels = msg["channels"].as_array().unwrap();
        let topics: Vec<&str> = channels
            .iter()
            .map(|c| c["topic"].as_str().unwrap())
            .collect();
        for topic in [TOPIC_OCCUPANCY, TOPIC_PLAN, TOPIC_METRICS, TOPIC_LATENCY] {
            assert!(
                topics.contains(&topic),
                "{topic} not advertised: {topics:?}"
            );
        }
        let grid = channels
            .iter()
            .find(|c| c["topic"] == TOPIC_OCCUPANCY)
            .unwrap();
        assert_eq!(grid["schemaName"], "foxglove.Grid", "{grid}");
        assert_eq!(grid["encoding"], "protobuf", "{grid}");
        let points = channels
            .iter()
            .find(|c| c["topic"] == TOPIC_POINTS)
            .unwrap_or_else(|| panic!("{TOPIC_POINTS} not advertised: {topics:?}"));
        assert_eq!(points["schemaName"], "foxglove.PointCloud", "{points}");
        break (grid["id"].as_u64().unwrap(), points["id"].as_u64().unwrap());
    };
    let (channel, points_channel) = channel;
    let subscribe = serde_json::json!({
        "op": "subscribe",
        "subscriptions": [
            { "id": 7, "channelId": channel },
            { "id": 8, "channelId": points_channel },
        ],
    });
    ws.send(tungstenite::Message::Text(subscribe.to_string().into()))
        .unwrap();
    // a message: opcode 1, subscription id (u32 LE), log time (u64 LE), the encoded message
    let mut grid = None;
    let mut cloud = None;
    while grid.is_none() || cloud.is_none() {
        assert!(
            watch.elapsed() < Duration::from_secs(30),
            "no grid or no points arrived"
        );
        let tungstenite::Message::Binary(bytes) = ws.read().expect("a message from the server")
        else {
            continue;
        };
        if bytes.first() != Some(&1) {
            continue;
        }
        let subscription = u32::from_le_bytes(bytes[1..5].try_into().unwrap());
        let log_time_ns = u64::from_le_bytes(bytes[5..13].try_into().unwrap());
        assert!(log_time_ns > 0);
        match subscription {
            7 => {
                grid =
                    Some(foxglove::messages::Grid::decode(&bytes[13..]).expect("a foxglove.Grid"));
            }
            8 => {
                cloud = Some(
                    foxglove::messages::PointCloud::decode(&bytes[13..])
                        .expect("a foxglove.PointCloud"),
                );
            }
            other => panic!("a message for subscription {other}"),
        }
    }
    let (grid, cloud) = (grid.unwrap(), cloud.unwrap());
    // x, y, z, intensity as float32, 16 bytes a point, finite, within the simulated range
    let names: Vec<&str> = cloud.fields.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(names, ["x", "y", "z", "intensity"]);
    assert_eq!(cloud.point_stride, 16);
    assert!(cloud.data.len() >= 16 * 1000, "{} bytes", cloud.data.len());
    assert_eq!(cloud.data.len() % 16, 0);
    let values: Vec<f32> = cloud
        .data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert!(values.iter().all(|v| v.is_finite() && v.abs() < 200.0));
    let cpu = occ_geom::Grid::profile(occ_geom::Profile::Cpu);
    assert_eq!(grid.column_count as usize, cpu.width);
    assert_eq!(grid.fields.len(), cpu.horizons(), "{:?}", grid.fields);
    assert_eq!(grid.fields[0].name, "p_0.0s", "{:?}", grid.fields);
    assert_eq!(
        grid.data.len(),
        grid.row_stride as usize * cpu.length,
        "one row of cells per grid row"
    );
    drop(ws);
    let done = occ.finish();
    done.assert_success("the replay with --live");
    assert_no_shm(&g.prefix);
}

#[test]
fn the_live_view_needs_a_recorder() {
    let dir = tempfile::tempdir().unwrap();
    let graph = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/onboard.toml");
    let done = run_occ(
        dir.path(),
        "livenorec",
        &[
            "run",
            graph.to_str().unwrap(),
            "--live",
            "127.0.0.1:0",
            "--duration",
            "1",
        ],
    );
    assert!(!done.status.success(), "{}", done.stderr);
    assert!(
        done.stderr.contains("has no recorder node"),
        "{}",
        done.stderr
    );
}
