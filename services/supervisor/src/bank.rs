//! `occ bank`: the data-driven candidate bank (ALGORITHMS.md §6) from the expert
//! trajectories of logs.

use anyhow::{Context, bail};
use occ_geom::{Grid, Profile};
use occ_log::LogReader;
use occ_plan::{EgoState, Trajectory, build_bank, ego_state_at, expert_trajectory};

use crate::cli::BankArgs;
use crate::output;

/// Finite differences for the ego state look this far back.
const EGO_STATE_DT_NS: i64 = 100_000_000;

/// Builds the bank and writes it.
pub fn run(args: &BankArgs) -> anyhow::Result<()> {
    let profile = Profile::from_name(&args.profile)?;
    let topics = crate::cli::log_topics(&args.topics.names());
    let grid = Grid::profile(profile);
    let horizons_ns: Vec<i64> = grid
        .config()
        .horizons_ms
        .iter()
        .map(|&h| h as i64 * 1_000_000)
        .collect();
    let mut items: Vec<(EgoState, Trajectory)> = Vec::new();
    let mut skipped = 0u64;
    for log in &args.logs {
        let reader =
            LogReader::open(log, &topics).with_context(|| format!("opening {}", log.display()))?;
        let pose_at = |t| reader.world_from_sensor(t);
        for t0 in reader.cloud_log_times_ns() {
            // Frames near the ends of the log lack the past or the future poses.
            match (
                ego_state_at(pose_at, t0, EGO_STATE_DT_NS),
                expert_trajectory(pose_at, t0, &horizons_ns),
            ) {
                (Ok(ego), Ok(traj)) => items.push((ego, traj)),
                _ => skipped += 1,
            }
        }
    }
    if items.is_empty() {
        bail!("no frame of the logs has the 3 s of future poses a bank entry needs");
    }
    let frames = items.len();
    let bank = build_bank(items);
    bank.save(&args.out)
        .with_context(|| format!("writing the bank {}", args.out.display()))?;
    output::line(&format!(
        "wrote {}: {} trajectories in {} buckets from {} logs ({} frames without full past and future poses skipped, {} trajectories not finite)",
        args.out.display(),
        frames,
        bank.buckets.len(),
        args.logs.len(),
        skipped,
        bank.skipped,
    ));
    Ok(())
}
