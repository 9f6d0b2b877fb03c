//! A peer that dies mid-job: the survivor's next all-reduce fails in its time limit and says
//! so; the collective then refuses further calls instead of hanging.

#![allow(clippy::unwrap_used)] // the child ranks are helpers outside #[test] functions

mod common;

use std::time::Duration;

use occ_collective::{Collective, CollectiveError, JoinSpec};

#[test]
#[ignore = "rank 1 of a_dead_peer_is_a_timeout_not_a_hang"]
fn rank_one_dies() {
    let (rank, port, _) = common::child_settings();
    let spec = JoinSpec::local(rank, 2, port);
    let collective = Collective::join(&spec).unwrap();
    collective
        .all_reduce_sum(common::buffer(rank, 0, 1000))
        .unwrap();
    // dies without a word, as a killed worker does
    std::process::exit(9);
}

#[test]
fn a_dead_peer_is_a_timeout_not_a_hang() {
    let port = common::free_port();
    let mut child = common::spawn_child("rank_one_dies", &format!("1:{port}"));
    let mut spec = JoinSpec::local(0, 2, port);
    spec.timeout = Duration::from_secs(3);
    let collective = Collective::join(&spec).unwrap();
    let first = collective
        .all_reduce_sum(common::buffer(0, 0, 1000))
        .unwrap();
    assert_eq!(first.len(), 1000);
    assert_eq!(child.wait().unwrap().code(), Some(9));
    let err = collective
        .all_reduce_sum(common::buffer(0, 1, 1000))
        .unwrap_err();
    // the engine either waits out its limit for rank 1's part, or sees the connection break
    match &err {
        CollectiveError::Timeout {
            rank: 0,
            index: 1,
            missing,
            ..
        } => assert_eq!(missing, &[1]),
        CollectiveError::Engine { rank: 0, reason } => {
            assert!(reason.contains("rank(s) [1]"), "{reason}");
        }
        other => panic!("{other:?}"),
    }
    let again = collective
        .all_reduce_sum(common::buffer(0, 2, 1000))
        .unwrap_err();
    assert!(matches!(again, CollectiveError::Failed(0)), "{again:?}");
}
