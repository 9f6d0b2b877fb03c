//! `occ-voxelizer`: the voxelizer stage process (started by the occ supervisor).

use std::process::ExitCode;

fn main() -> ExitCode {
    occ_stage::run_stage::<occ_voxelizer::stage::VoxelizerStage>(std::env::args_os())
}
