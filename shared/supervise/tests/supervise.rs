//! The supervisor with real processes: a toy stage (`occ-toy-stage`) that crashes, hangs,
//! ignores SIGTERM or fails with a configuration error. Each test uses its own transport
//! prefix; every wait is bounded; no test asserts a wall-clock maximum.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use occ_clock::SystemMonotonicClock;
use occ_supervise::{
    BinaryResolver, ExitInfo, StageRunState, StopEscalation, SuperviseError, Supervisor,
};

const TOY: &str = env!("CARGO_BIN_EXE_occ-toy-stage");
const WAIT: Duration = Duration::from_secs(20);

fn prefix(tag: &str) -> String {
    format!("os_{tag}_{}_", std::process::id())
}

fn quote(args: &[&str]) -> String {
    let items: Vec<String> = args.iter().map(|a| format!("{a:?}")).collect();
    format!("[{}]", items.join(", "))
}

/// Two nodes, `ingest` then `recorder`, each running the toy stage with its own args.
fn graph(prefix: &str, ingest: &[&str], recorder: &[&str], extra: &str) -> occ_graph::Graph {
    let text = format!(
        r#"[graph]
name = "sup"
mode = "run"
[transport]
prefix = "{prefix}"
[[node]]
name = "ingest"
kind = "ingest"
outputs = [{{ service = "sweep", message = "sweep" }}]
args = {ingest}
heartbeat_ms = 20
heartbeat_timeout_ms = 400
stop_timeout_ms = 300
backoff_ms = 20
max_restarts = 5
{extra}
[[node]]
name = "recorder"
kind = "recorder"
inputs = [{{ service = "sweep", message = "sweep" }}]
args = {recorder}
heartbeat_ms = 20
heartbeat_timeout_ms = 400
stop_timeout_ms = 300
backoff_ms = 20
max_restarts = 5
"#,
        ingest = quote(ingest),
        recorder = quote(recorder),
    );
    occ_graph::parse(Path::new("test.toml"), &text).unwrap_or_else(|e| panic!("{e}"))
}

fn supervisor(g: &occ_graph::Graph) -> Supervisor {
    Supervisor::new(
        g,
        BinaryResolver::single(TOY),
        Arc::new(SystemMonotonicClock),
    )
    .expect("supervisor")
}

fn shm_files(prefix: &str) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.contains(prefix))
                .collect()
        })
        .unwrap_or_default()
}

fn alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    unsafe { libc::kill(pid as libc::pid_t, 0) == 0 }
}

#[test]
fn clean_start_and_stop_leaves_nothing() {
    let p = prefix("clean");
    let g = graph(&p, &["--mode", "ok"], &["--mode", "ok"], "");
    let mut sup = supervisor(&g);
    sup.start().expect("start");
    let pids: Vec<u32> = sup.stages().iter().filter_map(|s| s.pid).collect();
    assert_eq!(pids.len(), 2);
    assert!(
        sup.stages()
            .iter()
            .all(|s| s.state == StageRunState::Running)
    );
    assert!(!shm_files(&p).is_empty(), "the graph runs in /dev/shm");
    // a few heartbeats, nothing happens
    assert!(
        !sup.watch_until(Duration::from_millis(300), |_| false)
            .expect("watch")
    );
    sup.stop().expect("stop");
    for s in sup.stages() {
        assert_eq!(s.state, StageRunState::Stopped, "{s:?}");
        assert_eq!(
            s.stop_escalation,
            Some(StopEscalation::Cooperative),
            "{s:?}"
        );
        assert_eq!(s.last_exit, Some(ExitInfo::Code(0)), "{s:?}");
        assert_eq!(s.restarts, 0);
    }
    for pid in pids {
        assert!(!alive(pid), "process {pid} survived the stop");
    }
    assert_eq!(shm_files(&p), Vec::<String>::new());
}

#[test]
fn crashing_stage_is_restarted_and_graph_continues() {
    let p = prefix("crash");
    let dir = tempfile::tempdir().expect("tempdir");
    let once = dir.path().join("once");
    let once = once.to_str().expect("utf-8");
    let g = graph(
        &p,
        &["--mode", "ok"],
        &["--mode", "crash", "--steps", "5", "--once", once],
        "",
    );
    let mut sup = supervisor(&g);
    sup.start().expect("start");
    let restarted = sup
        .watch_until(WAIT, |s| {
            s.stage("recorder")
                .is_some_and(|r| r.restarts == 1 && r.state == StageRunState::Running)
        })
        .expect("watch");
    assert!(restarted, "{:?}", sup.stages());
    let rec = sup.stage("recorder").expect("recorder");
    assert_eq!(rec.last_exit, Some(ExitInfo::Code(1)));
    // the graph continues: the other stage was never touched, both keep running
    assert!(
        !sup.watch_until(Duration::from_millis(300), |_| false)
            .expect("watch")
    );
    let ingest = sup.stage("ingest").expect("ingest");
    assert_eq!((ingest.restarts, ingest.state), (0, StageRunState::Running));
    let rec = sup.stage("recorder").expect("recorder");
    assert_eq!((rec.restarts, rec.state), (1, StageRunState::Running));
    sup.stop().expect("stop");
    assert_eq!(shm_files(&p), Vec::<String>::new());
}

#[test]
fn hanging_stage_is_detected_by_missed_heartbeats_and_restarted() {
    let p = prefix("hang");
    let dir = tempfile::tempdir().expect("tempdir");
    let once = dir.path().join("once");
    let once = once.to_str().expect("utf-8");
    let g = graph(
        &p,
        &["--mode", "hang", "--steps", "3", "--once", once],
        &["--mode", "ok"],
        "",
    );
    let mut sup = supervisor(&g);
    sup.start().expect("start");
    let detected = sup
        .watch_until(WAIT, |s| {
            s.stage("ingest")
                .is_some_and(|r| r.hangs == 1 && r.state == StageRunState::Running)
        })
        .expect("watch");
    assert!(detected, "{:?}", sup.stages());
    let ingest = sup.stage("ingest").expect("ingest");
    assert_eq!(ingest.restarts, 1);
    assert_eq!(ingest.last_exit, Some(ExitInfo::Signal(libc::SIGKILL)));
    sup.stop().expect("stop");
    assert_eq!(shm_files(&p), Vec::<String>::new());
}

#[test]
fn config_error_at_start_is_not_restarted() {
    let p = prefix("cfg");
    let g = graph(&p, &["--mode", "ok"], &["--mode", "config-error"], "");
    let mut sup = supervisor(&g);
    let err = sup.start().expect_err("a configuration error");
    assert!(
        matches!(&err, SuperviseError::Config { node } if node == "recorder"),
        "{err:?}"
    );
    assert!(err.to_string().contains("'recorder'"), "{err}");
    let rec = sup.stage("recorder").expect("recorder");
    assert_eq!(rec.restarts, 0);
    assert_eq!(rec.state, StageRunState::Failed);
    assert_eq!(rec.last_exit, Some(ExitInfo::Code(78)));
    // consumers start first: the source was never started
    let ingest = sup.stage("ingest").expect("ingest");
    assert_eq!(ingest.state, StageRunState::Pending);
    assert_eq!(ingest.pid, None);
    assert_eq!(shm_files(&p), Vec::<String>::new());
}

#[test]
fn config_error_while_running_stops_the_graph() {
    let p = prefix("cfgrun");
    let g = graph(
        &p,
        &["--mode", "exit-config", "--steps", "5"],
        &["--mode", "ok"],
        "",
    );
    let mut sup = supervisor(&g);
    sup.start().expect("start");
    let err = sup
        .watch_until(WAIT, |_| false)
        .expect_err("a configuration error");
    assert!(
        matches!(&err, SuperviseError::Config { node } if node == "ingest"),
        "{err:?}"
    );
    assert_eq!(sup.stage("ingest").expect("ingest").restarts, 0);
    assert!(sup.stages().iter().all(|s| s.pid.is_none()));
    assert_eq!(shm_files(&p), Vec::<String>::new());
}

#[test]
fn restart_budget_is_bounded() {
    let p = prefix("budget");
    let g = graph(
        &p,
        &["--mode", "crash", "--steps", "2"],
        &["--mode", "ok"],
        "",
    );
    let mut sup = supervisor(&g);
    sup.start().expect("start");
    let err = sup
        .watch_until(WAIT, |_| false)
        .expect_err("budget used up");
    assert!(
        matches!(&err, SuperviseError::RestartBudget { node, restarts: 5, max_restarts: 5, .. } if node == "ingest"),
        "{err:?}"
    );
    assert_eq!(shm_files(&p), Vec::<String>::new());
}

#[test]
fn stage_ignoring_sigterm_is_killed_and_reaped() {
    let p = prefix("term");
    let g = graph(&p, &["--mode", "ok"], &["--mode", "ignore-term"], "");
    let mut sup = supervisor(&g);
    sup.start().expect("start");
    let pid = sup.stage("recorder").and_then(|s| s.pid).expect("pid");
    sup.stop().expect("stop");
    let rec = sup.stage("recorder").expect("recorder");
    assert_eq!(rec.stop_escalation, Some(StopEscalation::Killed));
    assert_eq!(rec.last_exit, Some(ExitInfo::Signal(libc::SIGKILL)));
    assert!(!alive(pid), "reaped: the pid is gone, not a zombie");
    let ingest = sup.stage("ingest").expect("ingest");
    assert_eq!(ingest.stop_escalation, Some(StopEscalation::Cooperative));
    assert_eq!(shm_files(&p), Vec::<String>::new());
}

#[test]
fn missing_binary_names_the_node() {
    let p = prefix("nobin");
    let g = graph(&p, &[], &[], "");
    let mut sup = Supervisor::new(
        &g,
        BinaryResolver::in_dir("/nonexistent-occ-dir"),
        Arc::new(SystemMonotonicClock),
    )
    .expect("supervisor");
    let err = sup.start().expect_err("no binary");
    // consumers start first: the recorder is the first binary looked for
    assert!(
        matches!(&err, SuperviseError::BinaryNotFound { node, binary, .. } if node == "recorder" && binary == "occ-recorder"),
        "{err:?}"
    );
    assert_eq!(shm_files(&p), Vec::<String>::new());
}

/// The scheduling policy of every thread of `pid` (field 41 of `/proc/PID/task/TID/stat`).
fn thread_policies(pid: u32) -> Vec<u32> {
    let mut policies = Vec::new();
    for task in std::fs::read_dir(format!("/proc/{pid}/task")).expect("tasks") {
        let stat = std::fs::read_to_string(task.expect("task").path().join("stat")).expect("stat");
        // Fields after the command name, which ends at the last ')': state is field 3.
        let rest = &stat[stat.rfind(')').expect("comm") + 2..];
        let policy = rest.split_whitespace().nth(41 - 3).expect("policy field");
        policies.push(policy.parse().expect("policy"));
    }
    policies
}

#[cfg(target_os = "linux")]
#[test]
fn idle_cpu_priority_puts_the_node_and_its_threads_in_sched_idle() {
    let p = prefix("idle");
    let g = graph(
        &p,
        &["--mode", "ok"],
        &["--mode", "ok"],
        "cpu_priority = \"idle\"",
    );
    let mut sup = supervisor(&g);
    sup.start().expect("start");
    let pid_of = |name: &str| {
        sup.stages()
            .iter()
            .find(|s| s.name == name)
            .and_then(|s| s.pid)
            .expect("running")
    };
    let (ingest, recorder) = (pid_of("ingest"), pid_of("recorder"));
    let idle = thread_policies(ingest);
    let normal = thread_policies(recorder);
    sup.stop().expect("stop");
    let sched_idle = u32::try_from(libc::SCHED_IDLE).expect("policy");
    assert!(
        !idle.is_empty() && idle.iter().all(|&p| p == sched_idle),
        "{idle:?}"
    );
    assert!(
        !normal.is_empty() && normal.iter().all(|&p| p == 0),
        "{normal:?}"
    );
}

#[test]
fn a_second_graph_on_a_running_prefix_gets_one_clear_error_and_starts_nothing() {
    let p = prefix("twice");
    let g = graph(&p, &["--mode", "ok"], &["--mode", "ok"], "");
    let mut first = supervisor(&g);
    first.start().expect("start");
    let mut second = supervisor(&g);
    let e = second.start().unwrap_err().to_string();
    assert!(
        e.contains(&p) && e.contains("another graph with this prefix is running"),
        "{e}"
    );
    assert!(e.contains(&format!("pid {}", std::process::id())), "{e}");
    assert!(
        second
            .stages()
            .iter()
            .all(|s| s.pid.is_none() && s.restarts == 0)
    );
    // the first graph is untouched, and once it stops the prefix is free
    assert!(
        first
            .stages()
            .iter()
            .all(|s| s.state == StageRunState::Running)
    );
    first.stop().expect("stop");
    second.start().expect("the prefix is free again");
    second.stop().expect("stop");
    assert_eq!(shm_files(&p), Vec::<String>::new());
}
