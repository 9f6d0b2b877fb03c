//! `occ-critic`: the critic stage process (started by the occ supervisor).

use std::process::ExitCode;

fn main() -> ExitCode {
    occ_stage::run_stage::<occ_critic::CriticStage>(std::env::args_os())
}
