//! `occ-ingest`: the sweep ingest stage process (started by the occ supervisor).

use std::process::ExitCode;

fn main() -> ExitCode {
    occ_stage::run_stage::<occ_ingest::IngestStage>(std::env::args_os())
}
