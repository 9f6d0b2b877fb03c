//! `occ-scorer`: the trajectory scorer stage process (started by the occ supervisor).

use std::process::ExitCode;

fn main() -> ExitCode {
    occ_stage::run_stage::<occ_scorer::ScorerStage>(std::env::args_os())
}
