//! `occ-forecaster`: the forecaster stage process (started by the occ supervisor).

use std::process::ExitCode;

fn main() -> ExitCode {
    occ_stage::run_stage::<occ_forecaster::stage::ForecasterStage>(std::env::args_os())
}
