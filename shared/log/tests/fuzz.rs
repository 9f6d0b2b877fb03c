//! Mutated logs never panic or abort the reader: every one of a few thousand seeded
//! mutations of a small log (flipped bytes, length fields set to huge values, cut chunk
//! indexes) opens with a clear error or reads to the end, each sweep an item or an error.
//!
//! `OCC_FUZZ_ITERS=N` runs N mutations instead of 2,500, `OCC_FUZZ_SEED=S` starts from
//! another seed, and `OCC_FUZZ_LAST=PATH` writes each input there before trying it (BENCHMARKS.md, "The log reader under mutation", has the long run).

#![allow(clippy::unwrap_used)]

use std::io::Cursor;
use std::panic::{AssertUnwindSafe, catch_unwind};

use occ_geom::pose_from_xyz_yaw;
use occ_log::{LogReader, LogTopics, LogWriter};

const MS: i64 = 1_000_000;

/// SplitMix64.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// A small log: poses, and 6 sweeps of 300 points in several chunks.
fn small_log() -> Vec<u8> {
    let mut log = LogWriter::new(Cursor::new(Vec::new()), &LogTopics::default()).unwrap();
    for j in 0..6i64 {
        let t = 100 * MS * j;
        log.write_transform(
            t,
            "world",
            "lidar",
            &pose_from_xyz_yaw(j as f64, 0.0, 1.8, 0.0),
        )
        .unwrap();
        let pts: Vec<[f32; 3]> = (0..300)
            .map(|i| [i as f32 * 0.1, (j + i) as f32 * 0.05, 0.5])
            .collect();
        log.write_points(t, "lidar", &pts, None).unwrap();
    }
    log.finish().unwrap().into_inner()
}

/// One mutation of `bytes`, chosen by `rng`.
fn mutate(bytes: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut out = bytes.to_vec();
    let n = out.len();
    // Half the mutations land in the last 1/8 (summary, indexes, footer): most of the
    // reader's trust in lengths and offsets lives there.
    let pos = |rng: &mut Rng| {
        if rng.next().is_multiple_of(2) {
            n - 1 - rng.below(n / 8)
        } else {
            rng.below(n)
        }
    };
    match rng.next() % 5 {
        0 => {
            let p = pos(rng);
            out[p] ^= 1 << rng.below(8);
        }
        1 => {
            for _ in 0..1 + rng.below(8) {
                let p = pos(rng);
                out[p] = rng.next() as u8;
            }
        }
        2 => {
            // a length or offset field set to something huge
            let p = pos(rng).min(n - 8);
            let v: u64 = match rng.next() % 3 {
                0 => u64::MAX,
                1 => 1 << (40 + rng.below(20)),
                _ => rng.next(),
            };
            out[p..p + 8].copy_from_slice(&v.to_le_bytes());
        }
        3 => {
            // a run of bytes removed before the footer, so the file still ends in magic
            let p = pos(rng).min(n - 40);
            let len = 1 + rng.below(16);
            out.drain(p..(p + len).min(n - 30));
        }
        _ => {
            // a small count nudged
            let p = pos(rng).min(n - 4);
            let v = u32::from_le_bytes([out[p], out[p + 1], out[p + 2], out[p + 3]]);
            let v = v.wrapping_add(1 + rng.below(4) as u32);
            out[p..p + 4].copy_from_slice(&v.to_le_bytes());
        }
    }
    out
}

#[test]
fn mutated_logs_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let base = small_log();
    let env = |name: &str, default: u64| {
        std::env::var(name)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    };
    let iters = env("OCC_FUZZ_ITERS", 2_500);
    let mut rng = Rng(env("OCC_FUZZ_SEED", 0x0CC));
    let (mut opened, mut refused) = (0, 0);
    for k in 0..iters {
        let bytes = mutate(&base, &mut rng);
        if let Ok(last) = std::env::var("OCC_FUZZ_LAST") {
            // each input before it is tried, so an abort leaves it behind
            std::fs::write(last, &bytes).unwrap();
        }
        let path = dir.path().join("m.mcap");
        std::fs::write(&path, &bytes).unwrap();
        let run = catch_unwind(AssertUnwindSafe(|| {
            match LogReader::open_unchecked(&path, &LogTopics::default(), Default::default()) {
                Ok(r) => {
                    let _ = r.metadata();
                    let items = r.sweeps().take(100).count();
                    assert!(items <= 6 + 1, "mutation {k}: {items} items from 6 sweeps");
                    true
                }
                Err(e) => {
                    let text = e.to_string();
                    assert!(
                        text.contains("m.mcap"),
                        "mutation {k}: error without the file: {text}"
                    );
                    false
                }
            }
        }));
        match run {
            Ok(true) => opened += 1,
            Ok(false) => refused += 1,
            Err(_) => panic!("mutation {k} panicked the reader"),
        }
    }
    eprintln!("{iters} mutations: {opened} opened and read to the end, {refused} refused");
    // the mutations are not all caught by the magic checks alone
    assert!(
        opened > iters / 25 && refused > iters / 25,
        "opened {opened}, refused {refused}"
    );
}

/// The inputs the coverage-guided fuzzer (`fuzz/`, BENCHMARKS.md) found, each a file in
/// `tests/fuzz_regressions/`: each is refused with an error naming the damaged record,
/// found by occ's own checks before the mcap crate reads it.
#[test]
fn inputs_the_fuzzer_found_are_refused_by_name() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz_regressions");
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let run = catch_unwind(AssertUnwindSafe(|| {
            LogReader::open_unchecked(&path, &LogTopics::default(), Default::default())
                .map(|r| r.sweeps().count())
                .map_err(|e| e.to_string())
        }));
        let err = match run {
            Ok(Err(e)) => e,
            Ok(Ok(n)) => panic!("{}: opened, {n} sweeps", path.display()),
            Err(_) => panic!("{}: the reader panicked", path.display()),
        };
        assert!(
            err.contains("record at byte") && err.contains("needs"),
            "{}: {err}",
            path.display()
        );
        seen += 1;
    }
    assert!(seen >= 2, "{seen} regression inputs in {}", dir.display());
}
