//! A localization stand-in: publishes ego poses into a running graph's pose service, the
//! way a localization process would (ARCHITECTURE.md, "Poses from outside").
//!
//! ```sh
//! cargo run --release -p occ-ingest --example pose_publisher -- \
//!     --prefix occ_onboard_ --service pose --rate-hz 50 --speed-mps 5 --duration-s 60
//! ```
//!
//! The graph's ingest node takes them with `[node.ingest] pose_service = "pose"`. The poses
//! drive a straight line along +x at `--speed-mps` with a slow yaw, stamped on the clock
//! the sweeps use: here the time since this program started plus `--start-ns`, which
//! matches a simulated live sensor (`source = "sim"`, whose clock starts at
//! `occ_sim::START_TIME_NS`, 1700000000000000000) started at the same moment. On a vehicle the stamp is
//! the localization's own time on the LiDAR's clock (PTP), and the pose is the LiDAR's:
//! the vehicle pose composed with the LiDAR's mounting.

use std::time::Duration;

use anyhow::{Context, bail};
use clap::Parser;
use occ_clock::{Clock, MonotonicClock};
use occ_msg::PoseHeader;
use occ_stage::edges::pose_spec;
use occ_transport::{Transport, TransportConfig};

#[derive(Debug, Parser)]
struct Args {
    /// The graph's transport prefix (`[transport] prefix`).
    #[arg(long)]
    prefix: String,
    /// The pose service (`[node.ingest] pose_service`).
    #[arg(long, default_value = "pose")]
    service: String,
    /// Poses a second.
    #[arg(long, default_value_t = 50.0)]
    rate_hz: f64,
    /// Forward speed of the drawn path, m/s.
    #[arg(long, default_value_t = 5.0)]
    speed_mps: f64,
    /// The sensor's height above the world's z = 0, m.
    #[arg(long, default_value_t = 1.8)]
    height_m: f64,
    /// Added to every stamp (the sweeps' clock at this program's start), ns.
    #[arg(long, default_value_t = 0)]
    start_ns: i64,
    /// How long to publish, s.
    #[arg(long, default_value_t = 60.0)]
    duration_s: f64,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if !(args.rate_hz.is_finite() && args.rate_hz > 0.0 && args.rate_hz <= 1000.0) {
        bail!("--rate-hz {} must be in (0, 1000]", args.rate_hz);
    }
    if !(args.duration_s.is_finite() && args.duration_s > 0.0) {
        bail!(
            "--duration-s {} must be a finite duration > 0",
            args.duration_s
        );
    }
    let transport = Transport::new(&TransportConfig::new(&args.prefix), "pose_publisher")
        .context("opening the graph's transport")?;
    let publisher = transport
        .publisher::<PoseHeader>(&pose_spec(&args.service))
        .with_context(|| format!("publishing on the pose service {:?}", args.service))?;
    let period_ns = (1e9 / args.rate_hz) as i64;
    let clock = MonotonicClock::new();
    let start_ns = clock.now_ns();
    let end_ns = start_ns.saturating_add((args.duration_s * 1e9) as i64);
    let mut sequence = 0u64;
    let mut due_ns = start_ns;
    while clock.now_ns() < end_ns {
        let t_s = (clock.now_ns() - start_ns) as f64 * 1e-9;
        let yaw = 0.02 * t_s;
        let (s, c) = (0.5 * yaw).sin_cos();
        let stamp_ns = args.start_ns.saturating_add((t_s * 1e9) as i64);
        publisher
            .publish_with(0, |h, _payload| {
                h.frame.sequence = sequence;
                h.frame.sensor_time_ns = stamp_ns;
                h.world_from_sensor_translation_m = [args.speed_mps * t_s, 0.0, args.height_m];
                h.world_from_sensor_rotation_xyzw = [0.0, 0.0, s, c];
            })
            .context("publishing a pose")?;
        sequence += 1;
        due_ns = due_ns.saturating_add(period_ns);
        let wait_ns = due_ns.saturating_sub(clock.now_ns()).max(0);
        std::thread::sleep(Duration::from_nanos(wait_ns as u64));
    }
    Ok(())
}
