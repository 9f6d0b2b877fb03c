//! A rank whose coordinator never answers gets a clear error in its time limit, not a hang.

mod common;

use std::time::Duration;

use occ_collective::{Collective, CollectiveError, JoinSpec};

#[test]
fn a_rank_that_cannot_reach_the_coordinator_times_out_with_the_address() {
    let port = common::free_port();
    let mut spec = JoinSpec::local(1, 2, port);
    spec.timeout = Duration::from_secs(2);
    let watch = occ_clock::Stopwatch::start();
    let err = Collective::join(&spec).unwrap_err();
    assert!(
        watch.elapsed() < Duration::from_secs(20),
        "took {:?}",
        watch.elapsed()
    );
    assert!(
        matches!(err, CollectiveError::Rendezvous { rank: 1, .. }),
        "{err:?}"
    );
    let text = err.to_string();
    assert!(text.contains(&format!("127.0.0.1:{port}")), "{text}");
    assert!(text.contains("did not complete in 2 s"), "{text}");
    assert!(text.contains("cannot reach it"), "{text}");
}
