//! The `occ` binary starts and documents every subcommand of the CLI contract.
#![allow(clippy::unwrap_used)]

use std::process::Command;

#[test]
fn every_subcommand_has_help() {
    for sub in ["sim", "inspect", "demo", "bench"] {
        let out = Command::new(env!("CARGO_BIN_EXE_occ"))
            .args([sub, "--help"])
            .output()
            .unwrap();
        assert!(out.status.success(), "occ {sub} --help failed");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.contains("Usage: occ"), "{text}");
    }
}

#[test]
fn unknown_scenario_is_a_clear_error() {
    let out = Command::new(env!("CARGO_BIN_EXE_occ"))
        .args(["sim", "--scenario", "moon", "--out", "/nonexistent/x.mcap"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("moon"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}
