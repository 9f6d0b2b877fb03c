//! Support for the end-to-end tests in `tests/tests/`: finding the workspace's
//! binaries and running them as real processes.
//!
//! Cargo sets `CARGO_BIN_EXE_<name>` only for a binary's own package, so these tests
//! find the binaries next to their own executable (`target/<profile>/deps/..`), the
//! way `assert_cmd` does. `cargo test --workspace` builds them first, because
//! `occ-supervisor` has integration tests of its own.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The stage binaries a graph's nodes run by default (`occ-<kind>`); `occ run | replay |
/// profile` finds them next to `occ`.
pub const STAGE_BINARIES: [&str; 6] = [
    "occ-ingest",
    "occ-voxelizer",
    "occ-forecaster",
    "occ-critic",
    "occ-scorer",
    "occ-recorder",
];

/// `text` without its ANSI colour sequences (the stages' tracing output has them).
pub fn strip_ansi(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for c in chars.by_ref() {
                if c.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// Path of a workspace binary, e.g. `bin("occ")`.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    // target/<profile>/deps/<test-binary> -> target/<profile>/<name>
    let dir = exe
        .parent()
        .and_then(|deps| deps.parent())
        .map(PathBuf::from)
        .unwrap_or_default();
    let path = dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        path.exists(),
        "binary {} not found; run the tests with `cargo test --workspace` (or scripts/test) so it is built",
        path.display()
    );
    path
}

/// Asserts that `occ` and every stage binary ([`STAGE_BINARIES`]) are built, and returns
/// their folder. `cargo test -p occ-tests` builds none of them (Cargo builds a package's
/// binaries only for that package's own integration tests); `cargo test --workspace` and
/// `scripts/test` do, and so does `cargo build --workspace --bins`.
pub fn require_stage_binaries() -> PathBuf {
    let occ = bin("occ");
    let dir = occ.parent().map(Path::to_path_buf).unwrap_or_default();
    let missing: Vec<&str> = STAGE_BINARIES
        .iter()
        .copied()
        .filter(|name| {
            !dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX))
                .exists()
        })
        .collect();
    assert!(
        missing.is_empty(),
        "stage binaries {missing:?} not found in {}: run `cargo build --workspace --bins` \
         before `cargo test -p occ-tests` (`cargo test --workspace` and scripts/test build them)",
        dir.display()
    );
    dir
}

/// Names of the files in `/dev/shm` that contain `prefix` (a graph's transport prefix).
pub fn shm_files(prefix: &str) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.filter_map(Result::ok)
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.contains(prefix))
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}

/// Runs `occ` with arguments and returns its output.
pub fn occ(args: &[&str]) -> Output {
    let out = Command::new(bin("occ"))
        .args(args)
        .env("OCC_LOG", "warn")
        .output();
    match out {
        Ok(o) => o,
        Err(e) => panic!("could not start occ {args:?}: {e}"),
    }
}

/// Stdout and stderr of an output as text, for messages.
pub fn text(out: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Asserts that a failed command said why on stderr and did not panic.
pub fn assert_clean_failure(out: &Output, expect_in_stderr: &str) {
    let (stdout, stderr) = text(out);
    assert!(
        !out.status.success(),
        "expected failure; stdout:\n{stdout}\nstderr:\n{stderr}"
    );
    assert!(!stderr.contains("panicked"), "panicked:\n{stderr}");
    assert!(
        stderr.contains(expect_in_stderr),
        "stderr lacks {expect_in_stderr:?}:\n{stderr}"
    );
}
