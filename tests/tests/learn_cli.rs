//! End-to-end tests of learning: `occ eval` (the paper's metrics through the graph, figures,
//! a recording), a model whose shapes do not fit the graph, and `occ train` with its
//! checkpoint, resume, refusal of a corrupt checkpoint, and the exported model evaluated.
//! Every command runs the real binaries on the shipped graph files of `deploy/`, each test
//! with its own transport prefix.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use occ_clock::Stopwatch;

/// Longest a command may take before the test kills it.
const COMMAND_TIMEOUT: Duration = Duration::from_secs(240);

/// The output of a finished command.
struct Finished {
    ok: bool,
    stdout: String,
    stderr: String,
}

/// Runs `occ ARGS` in `dir` to its end (killed after [`COMMAND_TIMEOUT`]).
fn occ(dir: &Path, args: &[&str]) -> Finished {
    occ_tests::require_stage_binaries();
    let out = dir.join("stdout.txt");
    let err = dir.join("stderr.txt");
    let mut child = Command::new(occ_tests::bin("occ"))
        .args(args)
        .current_dir(dir)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out).unwrap())
        .stderr(std::fs::File::create(&err).unwrap())
        .spawn()
        .unwrap();
    let watch = Stopwatch::start();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if watch.elapsed() > COMMAND_TIMEOUT {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "occ {args:?} did not end within {COMMAND_TIMEOUT:?}:\n{}",
                std::fs::read_to_string(&err).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    Finished {
        ok: status.success(),
        stdout: std::fs::read_to_string(&out).unwrap_or_default(),
        stderr: std::fs::read_to_string(&err).unwrap_or_default(),
    }
}

fn assert_ok(f: &Finished, what: &str) {
    assert!(
        f.ok,
        "{what} failed:\nstdout:\n{}\nstderr:\n{}",
        f.stdout, f.stderr
    );
}

/// A shipped graph file (`deploy/NAME`) copied into `dir` with its own transport prefix.
fn graph(dir: &Path, name: &str, tag: &str) -> PathBuf {
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../deploy")
        .join(name);
    let text = std::fs::read_to_string(&shipped).unwrap();
    let (before, rest) = text
        .split_once("prefix = \"")
        .expect("a [transport] prefix");
    let (_, after) = rest.split_once('"').unwrap();
    let prefix = format!("occt_{tag}_{}_", std::process::id());
    let path = dir.join(name);
    std::fs::write(&path, format!("{before}prefix = \"{prefix}\"{after}")).unwrap();
    path
}

/// `occ sim` of an urban log of `seconds` into `dir`.
fn simulate(dir: &Path, seconds: &str, seed: &str) -> PathBuf {
    let log = dir.join(format!("urban_{seed}.mcap"));
    let f = occ(
        dir,
        &[
            "sim",
            "--scenario",
            "urban",
            "--seed",
            seed,
            "--duration",
            seconds,
            "--out",
            log.to_str().unwrap(),
        ],
    );
    assert_ok(&f, "occ sim");
    log
}

/// A folder of the stage binaries (`--bin-dir`) whose critic is the real one, except that
/// its first run is killed with SIGKILL `after_s` seconds in (the restarts run it whole).
fn bins_with_a_critic_killed_once(dir: &Path, after_s: u32) -> PathBuf {
    bins_with_a_critic_killed_once_then(dir, after_s, "")
}

/// [`bins_with_a_critic_killed_once`], running the shell command `then` after the kill
/// (`$state` is the critic's `--state-dir`, empty without one).
fn bins_with_a_critic_killed_once_then(dir: &Path, after_s: u32, then: &str) -> PathBuf {
    occ_tests::require_stage_binaries();
    let bins = dir.join("bin");
    std::fs::create_dir(&bins).unwrap();
    for name in [
        "occ-ingest",
        "occ-voxelizer",
        "occ-forecaster",
        "occ-scorer",
        "occ-recorder",
    ] {
        std::os::unix::fs::symlink(occ_tests::bin(name), bins.join(name)).unwrap();
    }
    let critic = bins.join("occ-critic");
    std::fs::write(
        &critic,
        format!(
            "#!/bin/sh\nmarker=\"$(dirname \"$0\")/crashed\"\nstate=\nprev=\nfor a in \"$@\"; do\n  if [ \"$prev\" = --state-dir ]; then state=\"$a\"; fi\n  prev=\"$a\"\ndone\nif [ ! -e \"$marker\" ]; then\n  touch \"$marker\"\n  \"{real}\" \"$@\" &\n  pid=$!\n  sleep {after_s}\n  kill -9 $pid\n  {then}\n  exit 1\nfi\nexec \"{real}\" \"$@\"\n",
            real = occ_tests::bin("occ-critic").display()
        ),
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt as _;
    std::fs::set_permissions(&critic, std::fs::Permissions::from_mode(0o755)).unwrap();
    bins
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn floats(v: &serde_json::Value, key: &str) -> Vec<f64> {
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("{key} is a list: {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap_or(f64::NAN))
        .collect()
}

/// `occ eval GRAPH --model persistence LOG EXTRA... --json` in `dir`: the command's
/// output, and its report when it wrote one.
fn persistence_eval(
    dir: &Path,
    graph: &Path,
    log: &Path,
    extra: &[&str],
) -> (Finished, Option<serde_json::Value>) {
    let json = dir.join("eval.json");
    let _ = std::fs::remove_file(&json);
    let mut args = vec![
        "eval",
        graph.to_str().unwrap(),
        "--model",
        "persistence",
        log.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let f = occ(dir, &args);
    let report = json.exists().then(|| read_json(&json));
    (f, report)
}

/// `occ train GRAPH --log LOG --out OUT EXTRA...` in `dir`.
fn occ_train(dir: &Path, graph: &Path, log: &Path, out: &Path, extra: &[&str]) -> Finished {
    let mut args = vec![
        "train",
        graph.to_str().unwrap(),
        "--log",
        log.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    occ(dir, &args)
}

/// Messages per topic of an MCAP file.
fn topic_counts(path: &Path) -> std::collections::BTreeMap<String, usize> {
    let bytes = std::fs::read(path).unwrap();
    let mut counts = std::collections::BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        *counts.entry(m.unwrap().channel.topic.clone()).or_insert(0) += 1;
    }
    counts
}

#[test]
fn eval_reports_the_papers_metrics_with_figures_and_a_recording() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let log = simulate(d, "4", "1");
    let g = graph(d, "replay.toml", "eval");
    let json = d.join("eval.json");
    let figures = d.join("figures");
    let record = d.join("eval.mcap");
    let f = occ(
        d,
        &[
            "eval",
            g.to_str().unwrap(),
            "--model",
            "persistence",
            log.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
            "--figures",
            figures.to_str().unwrap(),
            "--record",
            record.to_str().unwrap(),
        ],
    );
    assert_ok(&f, "occ eval --model persistence");
    assert!(
        f.stdout.contains("abs_rel") && f.stdout.contains("box_%"),
        "{}",
        f.stdout
    );

    let r = read_json(&json);
    // 40 sweeps; a forecast is scored when the sweep 3 s later exists: sweeps 0..=9.
    assert_eq!(r["forecasts_evaluated"], 10, "{r}");
    assert_eq!(
        floats(&r, "horizons_s"),
        vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    );
    for key in ["f1", "ap", "bce", "abs_rel"] {
        let v = floats(&r, key);
        assert_eq!(v.len(), 7, "{key}");
        assert!(v.iter().all(|x| x.is_finite() && *x >= 0.0), "{key}: {v:?}");
        assert!(r["mean"][key].as_f64().unwrap().is_finite(), "mean {key}");
    }
    for key in ["f1", "ap"] {
        assert!(floats(&r, key).iter().all(|x| *x <= 1.0), "{key}");
    }
    // persistence at horizon 0 is the present sweep's own occupancy: far better than chance
    assert!(floats(&r, "f1")[0] > 0.8, "{r}");
    assert_eq!(floats(&r, "planning_horizons_s"), vec![1.0, 2.0, 3.0]);
    for key in ["l2_m", "point_collision_pct", "box_collision_pct"] {
        assert_eq!(floats(&r, key).len(), 3, "{key}");
    }
    // plans of sweeps 0..=9 have an expert 3 s ahead; the others do not. Sweep 0 has no ego
    // state yet (one pose): it is left out of every planning row and counted.
    assert_eq!(r["planning"]["samples"], 9, "{r}");
    assert_eq!(r["planning_rows"]["without_reference"], 1, "{r}");
    assert_eq!(r["plans_without_expert"], 30, "{r}");
    let rows = r["planning_rows"]["rows"].as_array().unwrap();
    let names: Vec<&str> = rows
        .iter()
        .map(|row| row["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "model",
            "constant",
            "constant_accel",
            "oracle",
            "oracle_turns"
        ]
    );
    // the candidates cover the expert (the oracle), and persistence's cost is flat on the
    // free road, so its plans are the graph's prior (deploy/replay.toml's constant-accel:
    // the constant_accel row, not the constant-speed one)
    assert_eq!(r["prior"], "constant-accel", "{r}");
    let l2 = |row: &serde_json::Value, h: usize| row["on_grid"]["l2_m"][h].as_f64().unwrap();
    assert!(l2(&rows[3], 2) < 0.5, "{r}");
    for h in 0..3 {
        assert!((l2(&rows[0], h) - l2(&rows[2], h)).abs() < 0.05, "{r}");
    }
    assert!(l2(&rows[1], 2) > l2(&rows[2], 2) + 1.0, "{r}");
    assert!(
        floats(&r, "l2_m")
            .iter()
            .all(|x| x.is_finite() && *x >= 0.0)
    );

    let pngs = r["figures"].as_array().unwrap();
    assert_eq!(pngs.len(), 3, "{r}");
    for p in pngs {
        let bytes = std::fs::read(p.as_str().unwrap()).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        // 8 panels of 160 columns with 4-pixel gaps
        let width = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
        assert_eq!(width, 8 * 160 + 7 * 4);
    }
    // every forecast with a future was evaluated, nothing restarted
    assert_eq!(
        (r["forecasts_lost"].as_u64(), r["restarts"].as_u64()),
        (Some(0), Some(0))
    );
    assert_eq!(r["runs"][0]["forecasts_expected"], 10, "{r}");
    assert!(
        f.stdout.contains("runs: 0 forecast(s) lost, 0 restart(s)"),
        "{}",
        f.stdout
    );
    let counts = topic_counts(&record);
    assert_eq!(counts["/occ/forecast/occupancy"], 40, "{counts:?}");
    assert_eq!(counts["/occ/freespace"], 10, "{counts:?}");
    assert_eq!(counts["/occ/plan"], 40, "{counts:?}");

    // the planner's prior and its weight: the graph file's scorer args, else the flags
    assert_eq!(r["prior_weight_per_m"], 50.0, "{r}");
    assert!(
        f.stdout.contains("prior constant-accel with weight 50"),
        "{}",
        f.stdout
    );
    let (f, r) = persistence_eval(
        d,
        &g,
        &log,
        &["--prior-weight", "0", "--prior", "constant-speed"],
    );
    assert_ok(&f, "occ eval --prior-weight 0 --prior constant-speed");
    let r = r.unwrap();
    assert_eq!(r["prior_weight_per_m"], 0.0, "{r}");
    assert_eq!(r["prior"], "constant-speed", "{r}");
    assert!(
        f.stdout.contains("prior constant-speed with weight 0"),
        "{}",
        f.stdout
    );
    // with the constant-speed prior, persistence's flat cost plans the constant row
    let rows = r["planning_rows"]["rows"].as_array().unwrap();
    let l2 = |row: &serde_json::Value| row["on_grid"]["l2_m"][2].as_f64().unwrap();
    assert!((l2(&rows[0]) - l2(&rows[1])).abs() < 0.05, "{r}");
    let (f, _) = persistence_eval(d, &g, &log, &["--prior-weight=-1"]);
    assert!(
        !f.ok && f.stderr.contains("--prior-weight -1"),
        "{}",
        f.stderr
    );
}

/// A critic killed in the middle of `occ eval` continues from its state directory: the
/// run loses nothing, and its report is the clean run's, said with the restart.
#[test]
fn an_eval_whose_critic_is_killed_reports_what_a_clean_eval_does() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let log = simulate(d, "6", "2");
    let g = graph(d, "replay.toml", "evalkill");
    let (f, clean) = persistence_eval(d, &g, &log, &[]);
    assert_ok(&f, "the clean eval");
    let clean = clean.expect("a report");
    let bins = bins_with_a_critic_killed_once(d, 2);
    let (f, killed) = persistence_eval(d, &g, &log, &["--bin-dir", bins.to_str().unwrap()]);
    assert_ok(&f, "the eval with a killed critic");
    assert!(
        f.stderr.contains("its run continues exactly"),
        "{}",
        f.stderr
    );
    let killed = killed.expect("a report");
    let (c, k) = (&clean["runs"][0], &killed["runs"][0]);
    assert_eq!(k["restarts"], 1, "{killed}");
    assert_eq!(k["forecasts_lost"], 0, "{killed}");
    assert_eq!(k["forecasts_evaluated"], 30, "{killed}");
    for key in [
        "mean",
        "f1",
        "ap",
        "bce",
        "abs_rel",
        "f1_curve",
        "l2_m",
        "box_collision_pct",
    ] {
        assert!(!clean[key].is_null(), "{key}: {clean}");
        assert_eq!(killed[key], clean[key], "{key}: {killed}\n{clean}");
    }
    assert_eq!(k["forecasts_evaluated"], c["forecasts_evaluated"]);
}

/// A critic whose state is lost with it (the state directory gone, as on a full disk)
/// loses its window: the eval says so and fails.
#[test]
fn an_eval_that_loses_forecasts_to_a_crash_says_so_and_fails() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let log = simulate(d, "6", "2");
    let g = graph(d, "replay.toml", "evalcrash");
    // the stage binaries, but a critic killed 2 s into its first run with its state
    // (then the real one)
    let bins = bins_with_a_critic_killed_once_then(d, 2, "rm -rf \"$state\"");
    let (f, report) = persistence_eval(d, &g, &log, &["--bin-dir", bins.to_str().unwrap()]);
    assert!(!f.ok, "a run that lost forecasts must fail:\n{}", f.stdout);
    assert!(
        f.stderr.contains("lost forecasts to stage restarts")
            && f.stderr.contains("critic restarted 1 time(s)"),
        "{}",
        f.stderr
    );
    // the report is still written, and says what was lost and why
    let r = report.expect("a report");
    let run = &r["runs"][0];
    assert_eq!(run["forecasts_expected"], 30, "{r}");
    assert_eq!(run["restarts"], 1, "{r}");
    let lost = run["forecasts_lost"].as_u64().unwrap();
    assert!(lost > 0 && lost <= 30, "{r}");
    assert_eq!(
        run["forecasts_evaluated"].as_u64().unwrap() + lost,
        30,
        "{r}"
    );
    assert!(
        f.stdout.contains("critic restarted 1 time(s)"),
        "{}",
        f.stdout
    );
    assert!(
        f.stderr
            .contains("restarted without the previous process's state"),
        "{}",
        f.stderr
    );
}

#[test]
fn eval_reads_a_log_with_other_topics_and_frames_from_flags_or_the_graph_file() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let log = d.join("velodyne.mcap");
    let names = [
        ("--points-topic", "/velodyne_points"),
        ("--world-frame", "map"),
        ("--sensor-frame", "velodyne"),
    ];
    let mut sim = vec!["sim", "--duration", "4", "--out", log.to_str().unwrap()];
    for (flag, value) in names {
        sim.extend([flag, value]);
    }
    assert_ok(&occ(d, &sim), "occ sim with other names");
    let g = graph(d, "replay.toml", "topics");
    let eval = |graph: &Path, extra: &[&str]| persistence_eval(d, graph, &log, extra);
    // with the defaults there is no sweep: a clear error naming the topic
    let (f, _) = eval(&g, &[]);
    assert!(!f.ok, "{}", f.stdout);
    assert!(f.stderr.contains("/lidar/points"), "{}", f.stderr);
    // the flags reach the reader and the ingest stage
    let flags: Vec<&str> = names.iter().flat_map(|(f, v)| [*f, *v]).collect();
    let (f, report) = eval(&g, &flags);
    assert_ok(&f, "occ eval with the log's names as flags");
    assert_eq!(report.expect("a report")["forecasts_evaluated"], 10);
    // the same names in the graph file's [node.ingest]
    let text = std::fs::read_to_string(&g).unwrap().replace(
        "[node.ingest]\n",
        "[node.ingest]\npoints_topic = \"/velodyne_points\"\nworld_frame = \"map\"\nsensor_frame = \"velodyne\"\n",
    );
    let named = d.join("replay_named.toml");
    std::fs::write(&named, text).unwrap();
    let (f, report) = eval(&named, &[]);
    assert_ok(&f, "occ eval with the log's names in the graph file");
    assert_eq!(report.expect("a report")["forecasts_evaluated"], 10);
}

#[test]
fn a_low_mounted_sensor_is_evaluated_on_its_own_road_and_the_graph_can_say_the_height() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // a sensor 0.4 m above the road, the height written nowhere but in its transform
    let log = d.join("low.mcap");
    let sim = [
        "sim",
        "--duration",
        "4",
        "--seed",
        "4",
        "--mount-height-m",
        "0.4",
        "--out",
        log.to_str().unwrap(),
    ];
    assert_ok(&occ(d, &sim), "occ sim --mount-height-m 0.4");
    let g = graph(d, "replay.toml", "mount");
    let eval = |graph: &Path| {
        let (f, report) = persistence_eval(d, graph, &log, &[]);
        assert_ok(&f, "occ eval");
        report.expect("a report")
    };
    let r = eval(&g);
    assert!(floats(&r, "f1")[0] > 0.9, "{r}");
    assert!(r["mean"]["f1"].as_f64().unwrap() > 0.6, "{r}");
    // the graph file's setting wins: told the default 1.84 m, no road is found, and every
    // ground return stops its ray
    let text = std::fs::read_to_string(&g)
        .unwrap()
        .replace("[node.ingest]\n", "[node.ingest]\nsensor_height_m = 1.84\n");
    let told = d.join("replay_told.toml");
    std::fs::write(&told, text).unwrap();
    let wrong = eval(&told);
    assert!(wrong["mean"]["f1"].as_f64().unwrap() < 0.3, "{wrong}");
}

#[test]
fn a_ros2_bag_inspects_and_evaluates_as_the_same_drive_in_foxglove() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let names = [
        "--points-topic",
        "/velodyne_points",
        "--world-frame",
        "map",
        "--sensor-frame",
        "velodyne",
    ];
    let bag = d.join("drive_ros2.mcap");
    let mut sim = vec![
        "sim",
        "--duration",
        "4",
        "--seed",
        "6",
        "--format",
        "ros2",
        "--out",
        bag.to_str().unwrap(),
    ];
    sim.extend(names);
    assert_ok(&occ(d, &sim), "occ sim --format ros2");
    let fox = d.join("drive.mcap");
    let sim = [
        "sim",
        "--duration",
        "4",
        "--seed",
        "6",
        "--out",
        fox.to_str().unwrap(),
    ];
    assert_ok(&occ(d, &sim), "occ sim");
    // inspect lists what it found
    let mut inspect = vec!["inspect", bag.to_str().unwrap()];
    inspect.extend(names);
    let f = occ(d, &inspect);
    assert_ok(&f, "occ inspect of a ROS 2 bag");
    for want in [
        "sensor_msgs/msg/PointCloud2",
        "tf2_msgs/msg/TFMessage",
        "/tf_static",
        "40 usable of 40 clouds",
        "base_link -> velodyne",
        "usable      yes",
    ] {
        assert!(f.stdout.contains(want), "{want:?} in:\n{}", f.stdout);
    }
    // the same drive, the same figures
    let g = graph(d, "replay.toml", "ros2");
    let eval = |log: &Path, extra: &[&str]| {
        let (f, report) = persistence_eval(d, &g, log, extra);
        assert_ok(&f, "occ eval");
        report.expect("a report")
    };
    let a = eval(&bag, &names);
    let b = eval(&fox, &[]);
    assert_eq!(a["forecasts_evaluated"], 10, "{a}");
    assert_eq!(a["forecasts_evaluated"], b["forecasts_evaluated"]);
    for key in ["f1", "ap"] {
        for (x, y) in floats(&a, key).iter().zip(floats(&b, key)) {
            assert!((x - y).abs() < 1e-3, "{key}: {x} against {y}");
        }
    }
}

#[test]
fn a_model_whose_shapes_do_not_fit_the_graph_is_refused_with_both_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let log = simulate(d, "1", "2");
    let model = d.join("reference.onnx");
    let f = occ(
        d,
        &[
            "export",
            "--profile",
            "reference",
            "--out",
            model.to_str().unwrap(),
        ],
    );
    assert_ok(&f, "occ export --profile reference");
    let g = graph(d, "replay.toml", "shape");
    let f = occ(
        d,
        &[
            "eval",
            g.to_str().unwrap(),
            "--model",
            model.to_str().unwrap(),
            log.to_str().unwrap(),
        ],
    );
    assert!(
        !f.ok,
        "a reference model in the cpu graph must be refused:\n{}",
        f.stdout
    );
    assert!(
        f.stderr.contains("[1, 540, 704, 400]") && f.stderr.contains("[1, 45, 256, 160]"),
        "both shapes in the message:\n{}",
        f.stderr
    );
}

/// The trainer forwards the next frame while the critic and the scorer work on the last
/// one (`--in-flight 2`, the default), and runs each backward on its worker thread beside
/// the next forward (`--backward-threads 1`, the default). No Adam step falls between, so
/// the training ends with exactly the weights of the sequential order (`--in-flight 1
/// --backward-threads 0`).
#[test]
fn training_ahead_ends_with_the_weights_of_the_sequential_order() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // 45 sweeps: 15 frames with a 3 s future, so the batch of 8 steps once in the log
    let log = simulate(d, "4.5", "5");
    let ahead = graph(d, "train.toml", "ahead");
    let text = std::fs::read_to_string(&ahead).unwrap();
    let args = r#"args = ["--accumulate", "8","#;
    assert!(
        text.contains(args),
        "the forecaster's args in deploy/train.toml"
    );
    let sequential = d.join("train_sequential.toml");
    std::fs::write(
        &sequential,
        text.replace(
            args,
            r#"args = ["--in-flight", "1", "--backward-threads", "0", "--accumulate", "8","#,
        )
        .replace("prefix = \"occt_ahead_", "prefix = \"occt_seq_"),
    )
    .unwrap();
    let run = |g: &Path, out: &str| {
        let out = d.join(out);
        let finished = occ_train(d, g, &log, &out, &["-v"]);
        assert_ok(&finished, "occ train");
        // after the first frame past the log's end and the one after it, the network no
        // longer runs: 28 of the 30 frames without a future are not forwarded
        let log_text = occ_tests::strip_ansi(&finished.stderr);
        assert!(
            log_text.contains("trained=15 skipped=30 not_forwarded=28 lost=0"),
            "{out:?}: {log_text}"
        );
        let records: Vec<serde_json::Value> = std::fs::read_to_string(out.join("train.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        (std::fs::read(out.join("model.onnx")).unwrap(), records)
    };
    let (model_ahead, records_ahead) = run(&ahead, "ahead");
    let (model_seq, records_seq) = run(&sequential, "sequential");
    assert_eq!(records_ahead.len(), 15, "one line per trained frame");
    assert_eq!(records_seq.len(), 15);
    let ahead_count = records_ahead.iter().filter(|r| r["ahead"] == true).count();
    assert!(
        ahead_count >= 10,
        "{ahead_count} of 15 frames forwarded ahead"
    );
    assert!(records_seq.iter().all(|r| r["ahead"] == false));
    for r in records_ahead.iter().chain(&records_seq) {
        for key in ["forward_ms", "wait_ms", "backward_ms", "backward_wait_ms"] {
            assert!(r[key].as_f64().is_some_and(|ms| ms >= 0.0), "{key}: {r}");
        }
    }
    for (a, s) in records_ahead.iter().zip(&records_seq) {
        assert_eq!(a["sweep_id"], s["sweep_id"]);
        assert_eq!(a["raw_losses"], s["raw_losses"], "sweep {}", a["sweep_id"]);
    }
    assert!(model_ahead == model_seq, "the exported models differ");
}

#[test]
fn train_resumes_refuses_a_corrupt_checkpoint_and_exports_a_model_that_eval_runs() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // 35 sweeps: the 5 frames whose 3 s future is in the log get gradients
    let log = simulate(d, "3.5", "3");
    let g = graph(d, "train.toml", "train");
    let out = d.join("run");
    let train = |extra: &[&str]| occ_train(d, &g, &log, &out, extra);
    let f = train(&[]);
    assert_ok(&f, "occ train");
    let lines = |p: &Path| std::fs::read_to_string(p).unwrap().lines().count();
    let log_file = out.join("train.jsonl");
    assert_eq!(lines(&log_file), 5, "one line per trained frame");
    let first: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(&log_file)
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    assert!(first["loss"].as_f64().unwrap().is_finite(), "{first}");
    // the weighted losses and the raw ones (the critic's, the planner's max-margin loss)
    let weighted = first["losses"].as_array().unwrap();
    let raw = first["raw_losses"].as_array().unwrap();
    assert_eq!(weighted.len(), raw.len(), "{first}");
    assert!(!raw.is_empty(), "{first}");
    for (w, r) in weighted.iter().zip(raw) {
        assert_eq!(w.is_null(), r.is_null(), "{first}");
        if let (Some(w), Some(r)) = (w.as_f64(), r.as_f64()) {
            assert!(w.abs() <= r.abs() + 1e-6, "a loss weight above 1? {first}");
        }
    }
    let checkpoint = out.join("checkpoint.safetensors");
    assert!(checkpoint.is_file() && out.join("model.onnx").is_file());

    // a second run must say whether it continues
    let f = train(&[]);
    assert!(!f.ok && f.stderr.contains("--resume"), "{}", f.stderr);
    let f = train(&["--resume"]);
    assert_ok(&f, "occ train --resume");
    assert_eq!(lines(&log_file), 10, "the resumed run appends to the log");
    // the resumed run is the next epoch, so the learning-rate schedule goes on
    let epochs: Vec<u64> = std::fs::read_to_string(&log_file)
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["epoch"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(epochs, [0, 0, 0, 0, 0, 1, 1, 1, 1, 1]);

    // the exported model runs in the eval graph; its metadata says it is `ours`
    let json = d.join("eval.json");
    let model = out.join("model.onnx");
    let f = occ(
        d,
        &[
            "eval",
            graph(d, "replay.toml", "evalm").to_str().unwrap(),
            "--model",
            model.to_str().unwrap(),
            log.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
        ],
    );
    assert_ok(&f, "occ eval of the trained model");
    let r = read_json(&json);
    assert_eq!(r["variant"], "ours");
    assert_eq!(r["forecasts_evaluated"], 5, "{r}");

    // a truncated checkpoint is reported, and training does not start from scratch
    let bytes = std::fs::read(&checkpoint).unwrap();
    std::fs::write(&checkpoint, &bytes[..bytes.len() / 2]).unwrap();
    let f = train(&["--resume"]);
    assert!(!f.ok, "a corrupt checkpoint must stop the training");
    assert!(
        f.stderr.contains("checkpoint.safetensors"),
        "the file is named:\n{}",
        f.stderr
    );
    assert_eq!(lines(&log_file), 10, "nothing was trained");
}

/// A 128-beam sensor (about 241k points a sweep) through the real binaries: `occ eval`
/// evaluates every forecast that has a future, on every ray, without a restart (one
/// evaluation outlasts the hang timeout, and the critic heartbeats meanwhile); `occ train`
/// trains on it; `occ demo --lidar os128` runs it in real time and its critic evaluates.
#[test]
fn a_128_beam_log_runs_through_eval_train_and_the_demo() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let log = d.join("os128.mcap");
    let sim = [
        "sim",
        "--duration",
        "3.5",
        "--seed",
        "6",
        "--lidar",
        "os128",
        "--out",
        log.to_str().unwrap(),
    ];
    assert_ok(&occ(d, &sim), "occ sim --lidar os128");
    // 35 sweeps: the first 5 forecasts have their 3 s future
    let (f, report) = persistence_eval(d, &graph(d, "replay.toml", "dense"), &log, &[]);
    assert_ok(&f, "occ eval of a 128-beam log");
    let r = report.expect("a report");
    let run = &r["runs"][0];
    assert_eq!(run["forecasts_expected"], 5, "{r}");
    assert_eq!(run["forecasts_evaluated"], 5, "{r}");
    assert_eq!(run["restarts"], 0, "{r}");
    assert!(r["mean"]["f1"].as_f64().unwrap() > 0.6, "{r}");

    let out = d.join("run");
    let f = occ_train(d, &graph(d, "train.toml", "densetrain"), &log, &out, &[]);
    assert_ok(&f, "occ train on a 128-beam log");
    let trained = std::fs::read_to_string(out.join("train.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(trained, 5, "one line per trained frame");

    let demo = d.join("demo");
    let f = occ(
        d,
        &[
            "demo",
            "--lidar",
            "os128",
            "--duration",
            "4",
            "--model",
            "persistence",
            "--out",
            demo.to_str().unwrap(),
        ],
    );
    assert_ok(&f, "occ demo --lidar os128");
    let evaluated: usize = f
        .stdout
        .split_once(" forecasts evaluated")
        .and_then(|(before, _)| before.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no critic table:\n{}", f.stdout));
    assert!((1..=10).contains(&evaluated), "{}", f.stdout);
}

/// A critic killed while `occ train` runs stops the run: no stage is restarted inside a
/// training run, where the frames it held and the gradient summed since the last Adam
/// step would be lost. `occ train` runs that run again from its start (the checkpoint and
/// `train.jsonl` as they were), and training is deterministic, so it ends with the model,
/// the checkpoint and the losses of a training that never failed.
#[test]
fn a_run_cut_short_by_a_killed_critic_trains_again_and_ends_as_the_clean_training() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let log = simulate(d, "7", "8");
    let g = graph(d, "train.toml", "traincrash");
    let clean = d.join("clean");
    assert_ok(&occ_train(d, &g, &log, &clean, &[]), "the clean training");
    let bins = bins_with_a_critic_killed_once(d, 6);
    let out = d.join("run");
    let f = occ_train(d, &g, &log, &out, &["--bin-dir", bins.to_str().unwrap()]);
    assert_ok(&f, "occ train with a critic killed once");
    assert!(
        f.stderr.contains("it starts again from its start")
            && f.stderr
                .contains("was run again after a stage failed, and completed"),
        "{}",
        f.stderr
    );
    let losses = |dir: &Path| -> Vec<serde_json::Value> {
        std::fs::read_to_string(dir.join("train.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["raw_losses"].clone())
            .collect()
    };
    let (a, b) = (losses(&clean), losses(&out));
    // 70 sweeps: 40 frames with a 3 s future, each once, with the critic's loss
    assert_eq!(a.len(), 40, "{} trained frames", a.len());
    assert!(a.iter().all(|l| l[0].is_number()), "{a:?}");
    assert_eq!(b, a, "the losses differ from the clean training's");
    // the exported model (the checkpoints' safetensors headers list their tensors in no
    // fixed order, so two clean trainings' files differ too)
    let model = |dir: &Path| std::fs::read(dir.join("model.onnx")).unwrap();
    assert!(
        model(&out) == model(&clean),
        "model.onnx differs from the clean training's"
    );
    let left: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|n| n.starts_with("run-start."))
        .collect();
    assert!(
        left.is_empty(),
        "the run's start copies were left: {left:?}"
    );
}

#[test]
fn an_eval_over_several_workers_merges_to_the_single_workers_report() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let logs: Vec<PathBuf> = ["3", "4", "5"]
        .iter()
        .map(|seed| simulate(d, "4", seed))
        .collect();
    let g = graph(d, "replay.toml", "evalworkers");
    let report = |workers: &str| {
        let json = d.join(format!("eval_{workers}.json"));
        let mut args = vec!["eval", g.to_str().unwrap(), "--model", "persistence"];
        args.extend(logs.iter().map(|l| l.to_str().unwrap()));
        args.extend(["--json", json.to_str().unwrap(), "--workers", workers]);
        let f = occ(d, &args);
        assert_ok(&f, &format!("occ eval --workers {workers}"));
        let mut r = read_json(&json);
        // the only field that may differ: how long it took
        r.as_object_mut().unwrap().remove("wall_s");
        r
    };
    let one = report("1");
    let two = report("2");
    assert_eq!(one["forecasts_evaluated"], 30, "{one}");
    assert_eq!(
        one["runs"].as_array().unwrap().len(),
        3,
        "one run per log: {one}"
    );
    assert_eq!(one, two, "the report depends on the number of workers");
    // more workers than logs is fine; none is an error
    assert_eq!(report("8"), one);
    let f = occ(
        d,
        &[
            "eval",
            g.to_str().unwrap(),
            "--model",
            "persistence",
            logs[0].to_str().unwrap(),
            "--workers",
            "0",
        ],
    );
    assert!(!f.ok && f.stderr.contains("--workers 0"), "{}", f.stderr);
}

/// `occ train --workers 2` over two copies of a log: every rank's batch holds the same
/// samples, so the mean over both ranks is the mean of one, and the job ends with exactly
/// the model of one worker on the log. Each rank writes its own folder and round count.
#[test]
fn two_local_workers_end_with_the_model_of_one() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // 45 sweeps: 15 frames with a 3 s future, a batch of 8 steps once, the rest at the end
    let log = simulate(d, "4.5", "5");
    let copy = d.join("copy.mcap");
    std::fs::copy(&log, &copy).unwrap();
    let g = graph(d, "train.toml", "dp");
    let one = occ_train(d, &g, &log, &d.join("one"), &[]);
    assert_ok(&one, "occ train, one worker");
    let two = occ(
        d,
        &[
            "train",
            g.to_str().unwrap(),
            "--log",
            log.to_str().unwrap(),
            copy.to_str().unwrap(),
            "--out",
            d.join("two").to_str().unwrap(),
            "--workers",
            "2",
        ],
    );
    assert_ok(&two, "occ train --workers 2");
    assert!(
        two.stdout.contains("2 workers on this machine"),
        "{}",
        two.stdout
    );
    let model_one = std::fs::read(d.join("one/model.onnx")).unwrap();
    let model_two = std::fs::read(d.join("two/model.onnx")).unwrap();
    assert!(model_one == model_two, "the data-parallel model differs");
    for rank in 0..2 {
        let r = d.join(format!("two/rank-{rank}"));
        let lines = std::fs::read_to_string(r.join("train.jsonl")).unwrap();
        assert_eq!(lines.lines().count(), 15, "rank {rank}");
        let rounds = read_json(&r.join("rounds.json"));
        assert_eq!(rounds["rounds_done"], 1, "rank {rank}");
        assert!(r.join("round.safetensors").exists());
    }
    assert!(
        !d.join("two/rank-1/model.onnx").exists(),
        "only rank 0 exports"
    );
}

/// The pids of `occ train` processes whose command line holds `needle`.
fn pids_with(needle: &str) -> Vec<i32> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if cmd.contains(" train ") && cmd.contains(needle) {
            out.push(pid);
        }
    }
    out
}

/// A worker killed in the second round stops the job with an error that names its rank;
/// `--resume` continues from the first round's end and ends with the model of the job that
/// was never stopped.
#[test]
fn a_killed_worker_stops_the_job_by_rank_and_resume_ends_as_the_clean_job() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let log = simulate(d, "4.5", "5");
    let other = simulate(d, "4.5", "6");
    // 4 runs on 2 workers: 2 rounds
    let logs = [&log, &other, &other, &log].map(|p| p.to_str().unwrap().to_string());
    let g = graph(d, "train.toml", "dpkill");
    let job = |out: &Path, extra: &[&str]| {
        let mut args = vec!["train", g.to_str().unwrap(), "--log"];
        args.extend(logs.iter().map(String::as_str));
        args.extend(["--out", out.to_str().unwrap(), "--workers", "2"]);
        args.extend_from_slice(extra);
        args.iter().map(|s| s.to_string()).collect::<Vec<_>>()
    };
    let clean = occ(
        d,
        &job(&d.join("clean"), &[])
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    assert_ok(&clean, "the clean job");

    let out = d.join("killed");
    let args = job(&out, &["--collective-timeout-s", "5"]);
    occ_tests::require_stage_binaries();
    let mut parent = Command::new(occ_tests::bin("occ"))
        .args(&args)
        .current_dir(d)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(d.join("killed.out")).unwrap())
        .stderr(std::fs::File::create(d.join("killed.err")).unwrap())
        .spawn()
        .unwrap();
    // wait until rank 1 is in its second round, then kill it
    let rank1 = out.join("rank-1");
    let watch = Stopwatch::start();
    loop {
        let lines =
            std::fs::read_to_string(rank1.join("train.jsonl")).map_or(0, |t| t.lines().count());
        if rank1.join("rounds.json").exists() && lines > 15 {
            break;
        }
        assert!(
            watch.elapsed() < COMMAND_TIMEOUT,
            "rank 1 never reached its second round"
        );
        assert!(parent.try_wait().unwrap().is_none(), "the job ended early");
        std::thread::sleep(Duration::from_millis(20));
    }
    let needle = format!("{} ", rank1.display());
    let pids = pids_with(&needle);
    assert_eq!(pids.len(), 1, "rank 1's process: {pids:?}");
    // SAFETY: kill(2) on the pid of a process this test's job started.
    unsafe {
        libc::kill(pids[0], libc::SIGKILL);
    }
    let status = loop {
        if let Some(s) = parent.try_wait().unwrap() {
            break s;
        }
        assert!(watch.elapsed() < COMMAND_TIMEOUT, "the job did not stop");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(!status.success());
    let err = occ_tests::strip_ansi(&std::fs::read_to_string(d.join("killed.err")).unwrap());
    assert!(
        err.contains("rank 1 exited with a signal"),
        "the error names the rank: {err}"
    );
    assert!(
        pids_with(&format!("{} ", out.display())).is_empty(),
        "a worker outlived the job"
    );

    let resumed = occ(
        d,
        &job(&out, &["--resume"])
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    assert_ok(&resumed, "the resumed job");
    for rank in 0..2 {
        let lines = std::fs::read_to_string(out.join(format!("rank-{rank}/train.jsonl"))).unwrap();
        assert_eq!(
            lines.lines().count(),
            30,
            "rank {rank}: each trained frame once"
        );
    }
    let model_clean = std::fs::read(d.join("clean/model.onnx")).unwrap();
    let model_resumed = std::fs::read(out.join("model.onnx")).unwrap();
    assert!(
        model_clean == model_resumed,
        "the resumed job's model differs"
    );
}

/// A worker whose coordinator never answers stops in its time limit and says where it
/// looked; bad data-parallel flags are refused before anything runs.
#[test]
fn an_unreachable_coordinator_times_out_and_bad_ranks_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let log = simulate(d, "1", "5");
    let g = graph(d, "train.toml", "dpcoord");
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let coordinator = format!("127.0.0.1:{port}");
    let watch = Stopwatch::start();
    let f = occ_train(
        d,
        &g,
        &log,
        &d.join("out"),
        &[
            "--rank",
            "1",
            "--world",
            "2",
            "--coordinator",
            &coordinator,
            "--collective-timeout-s",
            "2",
        ],
    );
    assert!(!f.ok);
    assert!(
        watch.elapsed() < Duration::from_secs(60),
        "{:?}",
        watch.elapsed()
    );
    let err = occ_tests::strip_ansi(&f.stderr);
    assert!(
        err.contains(&format!(
            "rank 1: the rendezvous at the coordinator {coordinator} did not complete in 2 s"
        )),
        "{err}"
    );
    let f = occ_train(
        d,
        &g,
        &log,
        &d.join("out"),
        &["--rank", "2", "--world", "2", "--coordinator", &coordinator],
    );
    assert!(!f.ok);
    assert!(
        f.stderr.contains("--rank 2 is outside 0..2"),
        "{}",
        f.stderr
    );
    let f = occ_train(d, &g, &log, &d.join("out"), &["--rank", "0"]);
    assert!(!f.ok);
    assert!(f.stderr.contains("--world"), "{}", f.stderr);
    let f = occ_train(d, &g, &log, &d.join("out"), &["--workers", "3"]);
    assert!(!f.ok);
    assert!(
        f.stderr.contains("every worker needs at least one"),
        "{}",
        f.stderr
    );
}
