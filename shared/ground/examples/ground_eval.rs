//! Precision and recall of the ground labels on simulated sweeps, where the ground is
//! known (`occ_sim::SimSweep::is_ground`). Ground is the positive class; every point of a
//! sweep counts, the ones outside the segmentation's range band included (they are
//! labelled not ground).
//!
//! ```text
//! cargo run --release -p occ-ground --example ground_eval -- [SWEEPS] [SEED] [--dense]
//! ```
//!
//! Prints one JSON line per scenario and one for all of them together, with three
//! confusions:
//! - `all_points`: every point of every sweep;
//! - `in_band`: only points whose range is inside the segmentation's band
//!   (`range_min_m`, `range_max_m`); outside it nothing can be ground;
//! - `in_band_without_foot`: as `in_band`, leaving out object returns less than
//!   [`FOOT_M`] above the simulator's flat ground. Those are geometrically ground-like
//!   (within `max_dist_to_line_m` plus the range noise of a ground line), so the figure
//!   shows how much of the false-positive rate they account for.

#![allow(clippy::print_stdout)]

use occ_clock::Stopwatch;
use occ_ground::{GroundConfig, GroundSegmenter, LabelConfusion};
use occ_sim::{LidarConfig, Scenario, SimConfig, World};

/// Object returns lower than this above the ground are "foot" points.
const FOOT_M: f32 = 0.15;

#[derive(Default)]
struct Confusions {
    all_points: LabelConfusion,
    in_band: LabelConfusion,
    in_band_without_foot: LabelConfusion,
}

impl Confusions {
    fn merge(&mut self, other: &Confusions) {
        self.all_points.merge(&other.all_points);
        self.in_band.merge(&other.in_band);
        self.in_band_without_foot.merge(&other.in_band_without_foot);
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dense = args.iter().any(|a| a == "--dense");
    let mut numbers = args.iter().filter(|a| !a.starts_with("--"));
    let sweeps: u64 = numbers.next().map_or(Ok(20), |s| s.parse())?;
    let seed: u64 = numbers.next().map_or(Ok(0), |s| s.parse())?;
    let lidar = if dense {
        LidarConfig::dense()
    } else {
        LidarConfig::default()
    };
    let mut segmenter = GroundSegmenter::new(GroundConfig::default())?;
    let mut labels = Vec::new();
    let mut total = Confusions::default();
    let (mut band_pred, mut band_true) = (Vec::new(), Vec::new());
    let (mut foot_pred, mut foot_true) = (Vec::new(), Vec::new());
    let band = GroundConfig::default();
    for scenario in Scenario::ALL {
        let config = SimConfig {
            lidar: lidar.clone(),
            ..SimConfig::new(scenario, seed, sweeps as f64 / lidar.rate_hz + 1.0)
        };
        let mut world = World::new(&config)?;
        let mut confusion = Confusions::default();
        let ground_z_m = -lidar.mount_height_m as f32;
        let (mut n, mut segment_s) = (0u64, 0.0);
        while n < sweeps {
            let Some(sweep) = world.next_sweep() else {
                break;
            };
            let watch = Stopwatch::start();
            segmenter.segment(&sweep.points_sensor, &mut labels);
            segment_s += watch.elapsed_s();
            confusion.all_points.add(&labels, &sweep.is_ground)?;
            band_pred.clear();
            band_true.clear();
            foot_pred.clear();
            foot_true.clear();
            for ((p, &pred), &truth) in sweep
                .points_sensor
                .iter()
                .zip(&labels)
                .zip(&sweep.is_ground)
            {
                let range_m = f64::from(p[0]).hypot(f64::from(p[1]));
                if !(range_m > band.range_min_m && range_m < band.range_max_m) {
                    continue;
                }
                band_pred.push(pred);
                band_true.push(truth);
                if truth || p[2] - ground_z_m >= FOOT_M {
                    foot_pred.push(pred);
                    foot_true.push(truth);
                }
            }
            confusion.in_band.add(&band_pred, &band_true)?;
            confusion.in_band_without_foot.add(&foot_pred, &foot_true)?;
            n += 1;
        }
        total.merge(&confusion);
        print_line(scenario.name(), seed, n, dense, &confusion, Some(segment_s));
    }
    print_line("all", seed, sweeps, dense, &total, None);
    Ok(())
}

fn print_line(
    scenario: &str,
    seed: u64,
    sweeps: u64,
    dense: bool,
    c: &Confusions,
    segment_s: Option<f64>,
) {
    let figures = |c: &LabelConfusion| {
        serde_json::json!({
            "points": c.points(),
            "precision": c.precision(),
            "recall": c.recall(),
            "confusion": c,
        })
    };
    let line = serde_json::json!({
        "scenario": scenario,
        "seed": seed,
        "sweeps": sweeps,
        "lidar": if dense { "dense" } else { "default" },
        "all_points": figures(&c.all_points),
        "in_band": figures(&c.in_band),
        "in_band_without_foot": figures(&c.in_band_without_foot),
        "segment_ms_per_sweep": segment_s.map(|s| 1e3 * s / sweeps.max(1) as f64),
    });
    println!("{line}");
}
