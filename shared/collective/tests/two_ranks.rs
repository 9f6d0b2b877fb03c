//! Two processes on loopback sum their buffers through the engine: every round's sum is
//! the exact element-wise sum, the same on both ranks, over many rounds of one job.

#![allow(clippy::unwrap_used)] // the child ranks are helpers outside #[test] functions

mod common;

use std::time::Duration;

use occ_collective::{Collective, JoinSpec};

const ROUNDS: u32 = 40;
const LEN: usize = 100_003;

fn expected(round: u32) -> Vec<f32> {
    let a = common::buffer(0, round, LEN);
    let b = common::buffer(1, round, LEN);
    a.iter().zip(&b).map(|(x, y)| x + y).collect()
}

fn run_rank(rank: u32, port: u16) -> Result<(), String> {
    let mut spec = JoinSpec::local(rank, 2, port);
    spec.timeout = Duration::from_secs(60);
    let collective = Collective::join(&spec).map_err(|e| e.to_string())?;
    for round in 0..ROUNDS {
        let sum = collective
            .all_reduce_sum(common::buffer(rank, round, LEN))
            .map_err(|e| e.to_string())?;
        let want = expected(round);
        if sum.len() != want.len() {
            return Err(format!("round {round}: {} values", sum.len()));
        }
        if let Some(i) = (0..LEN).find(|&i| sum[i].to_bits() != want[i].to_bits()) {
            return Err(format!(
                "rank {rank} round {round}: value {i} is {} not {}",
                sum[i], want[i]
            ));
        }
    }
    if collective.reduces() != u64::from(ROUNDS) {
        return Err(format!("{} reduces counted", collective.reduces()));
    }
    Ok(())
}

#[test]
#[ignore = "rank 1 of two_processes_sum_exactly_over_many_rounds"]
fn rank_one() {
    let (rank, port, _) = common::child_settings();
    run_rank(rank, port).unwrap();
}

#[test]
fn two_processes_sum_exactly_over_many_rounds() {
    let port = common::free_port();
    let mut child = common::spawn_child("rank_one", &format!("1:{port}"));
    let mine = run_rank(0, port);
    let status = child.wait().unwrap();
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    mine.unwrap();
    assert!(status.success(), "rank 1 failed: {stderr}");
}
