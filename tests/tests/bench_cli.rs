//! End to end: the `occ bench` lines carry the keys of DESIGN.md's contract, and
//! `occ bank` builds a candidate bank from a simulated log.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use occ_tests::{assert_clean_failure, occ, text};

fn json_lines(args: &[&str]) -> Vec<serde_json::Value> {
    let out = occ(args);
    let (stdout, stderr) = text(&out);
    assert!(
        out.status.success(),
        "occ {args:?} failed:\n{stdout}\n{stderr}"
    );
    stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}

#[test]
fn bench_raycast_prints_one_line_per_kernel_with_the_contract_keys() {
    let lines = json_lines(&[
        "bench",
        "raycast",
        "--profile",
        "cpu",
        "--points",
        "3000",
        "--iters",
        "1",
        "--threads",
        "1",
    ]);
    let names: Vec<&str> = lines.iter().map(|l| l["bench"].as_str().unwrap()).collect();
    for kernel in [
        "raycast.gt_freespace",
        "raycast.raymax_fwd",
        "raycast.raymax_fwd_bwd",
        "raycast.render_fwd_bwd",
        "raycast.critic_step",
    ] {
        assert!(names.contains(&kernel), "{kernel} missing from {names:?}");
    }
    for l in &lines {
        assert_eq!(l["threads"], 1);
        assert!(l["rays_per_s"].as_f64().unwrap() > 0.0, "{l}");
        assert!(
            l["cell_visits_per_s_per_core"].as_f64().unwrap() > 0.0,
            "{l}"
        );
        assert!(l["ms_p50"].as_f64().unwrap() > 0.0, "{l}");
    }
}

#[test]
fn bench_raycast_refuses_an_unknown_kernel() {
    assert_clean_failure(
        &occ(&["bench", "raycast", "--only", "nonsense", "--iters", "1"]),
        "nonsense",
    );
}

#[test]
fn bench_plan_prints_ms_per_frame() {
    let lines = json_lines(&["bench", "plan", "--iters", "5"]);
    assert_eq!(lines.len(), 1);
    let l = &lines[0];
    assert_eq!(l["bench"], "plan");
    assert_eq!(l["threads"], 1);
    assert!(l["ms_per_frame_p50"].as_f64().unwrap() > 0.0);
    assert_eq!(l["candidates"], 2000);
}

#[test]
fn bank_is_built_from_a_simulated_log_and_bad_logs_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("sim.mcap");
    let bank = dir.path().join("bank.json");
    let out = occ(&[
        "sim",
        "--duration",
        "5",
        "--seed",
        "4",
        "--out",
        log.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{:?}", text(&out));
    let out = occ(&[
        "bank",
        "--log",
        log.to_str().unwrap(),
        "--out",
        bank.to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&bank).unwrap()).unwrap();
    assert!(!saved["buckets"].as_array().unwrap().is_empty(), "{saved}");

    let garbage = dir.path().join("garbage.mcap");
    std::fs::write(&garbage, b"nope").unwrap();
    assert_clean_failure(
        &occ(&[
            "bank",
            "--log",
            garbage.to_str().unwrap(),
            "--out",
            bank.to_str().unwrap(),
        ]),
        "garbage.mcap",
    );
}

#[test]
fn bench_forecast_times_the_persistence_baseline() {
    let lines = json_lines(&["bench", "forecast", "--iters", "3"]);
    assert_eq!(lines.len(), 1);
    assert_eq!(lines[0]["bench"], "forecast.persistence");
    assert!(lines[0]["ms_p50"].as_f64().unwrap() > 0.0);
    assert_clean_failure(
        &occ(&[
            "bench",
            "forecast",
            "--model",
            "/nonexistent/m.onnx",
            "--iters",
            "1",
        ]),
        "m.onnx",
    );
}

#[test]
fn bench_train_times_one_or_two_networks_at_once_and_refuses_bad_settings() {
    // one network, two, and one whose backwards run on a worker beside its forwards
    for (copies, backward_threads) in [("1", "0"), ("2", "0"), ("1", "1")] {
        let lines = json_lines(&[
            "bench",
            "train",
            "--iters",
            "2",
            "--copies",
            copies,
            "--threads",
            "1",
            "--backward-threads",
            backward_threads,
        ]);
        assert_eq!(lines.len(), 1);
        let l = &lines[0];
        assert_eq!(l["bench"], "train.sample");
        assert_eq!(l["copies"].to_string(), copies, "{l}");
        assert_eq!(l["backward_threads"].to_string(), backward_threads, "{l}");
        assert_eq!(l["malloc"], "kept", "{l}");
        for key in ["forward_ms_p50", "backward_ms_p50", "samples_per_s"] {
            assert!(l[key].as_f64().unwrap() > 0.0, "{key}: {l}");
        }
    }
    assert_clean_failure(
        &occ(&["bench", "train", "--iters", "1", "--copies", "0"]),
        "--copies",
    );
    assert_clean_failure(
        &occ(&["bench", "train", "--iters", "1", "--malloc", "jemalloc"]),
        "jemalloc",
    );
}
