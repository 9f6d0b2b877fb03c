//! Helpers of the multi-process tests: a free port, and this test binary run again as
//! another rank (`--ignored --exact NAME`, the rank's settings in the environment).

#![allow(dead_code)] // each test file uses a part of it
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use std::process::{Child, Command, Stdio};

/// The environment variable that gives a child process its rank and port.
pub const CHILD_ENV: &str = "OCC_COLLECTIVE_TEST_CHILD";

/// A port nothing listens on now, with the next two free as well as far as one can tell.
pub fn free_port() -> u16 {
    for _ in 0..50 {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        drop(listener);
        if port < 65_000
            && (1..=2).all(|k| std::net::TcpListener::bind(("127.0.0.1", port + k)).is_ok())
        {
            return port;
        }
    }
    panic!("no free port range");
}

/// Runs the ignored test `name` of this binary as a child with `value` in [`CHILD_ENV`].
pub fn spawn_child(name: &str, value: &str) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .args([
            "--ignored",
            "--exact",
            name,
            "--nocapture",
            "--test-threads",
            "1",
        ])
        .env(CHILD_ENV, value)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The child's settings: `(rank, port, extra)`.
pub fn child_settings() -> (u32, u16, String) {
    let value = std::env::var(CHILD_ENV).expect("run by its parent test");
    let mut parts = value.splitn(3, ':');
    let rank = parts.next().unwrap().parse().unwrap();
    let port = parts.next().unwrap().parse().unwrap();
    (rank, port, parts.next().unwrap_or("").to_string())
}

/// The buffer rank `rank` sends in round `round`: values of very different magnitudes,
/// so that a sum in another order or a missing term shows.
pub fn buffer(rank: u32, round: u32, len: usize) -> Vec<f32> {
    (0..len)
        .map(|i| {
            let x = (i as f32 + 1.0) * (rank as f32 + 1.5) + round as f32;
            if i % 3 == 0 { x * 1e-6 } else { x.sin() * 1e3 }
        })
        .collect()
}
