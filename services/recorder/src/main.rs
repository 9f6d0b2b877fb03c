//! `occ-recorder`: the recorder stage process (started by the occ supervisor).

use std::process::ExitCode;

use occ_recorder::RecorderStage;
use occ_stage::run_stage;

fn main() -> ExitCode {
    run_stage::<RecorderStage>(std::env::args_os())
}
