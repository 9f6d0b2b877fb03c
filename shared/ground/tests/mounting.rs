//! Ground segmentation that is not told the mounting: simulated sensors at 0.4, 1.0, 1.84
//! and 2.5 m above the road and at a 3 degree pitch, the height estimated from each sweep
//! (`resolve_sensor_height_m(None, ..)`), against the default mounting told its height.
//! Ground precision and recall (in the segmentation's range band, against the
//! simulator's labels) stay within 2 points of the default's.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use occ_ground::{GroundConfig, GroundSegmenter, LabelConfusion, resolve_sensor_height_m};
use occ_sim::{Scenario, SimConfig, World};

const SWEEPS: usize = 8;

/// Precision and recall over SWEEPS sweeps of each scenario with the sensor mounted
/// `height_m` up and pitched `pitch_deg`; the segmenter is told `known_m` or estimates.
fn confusion(height_m: f64, pitch_deg: f64, known_m: Option<f64>) -> (LabelConfusion, f64) {
    let band = GroundConfig::default();
    let mut segmenter = GroundSegmenter::new(band).unwrap();
    let mut total = LabelConfusion::default();
    let mut worst_error_m = 0.0f64;
    let (mut labels, mut pred, mut truth) = (Vec::new(), Vec::new(), Vec::new());
    for scenario in Scenario::ALL {
        let mut config = SimConfig::new(scenario, 5, 2.0);
        config.lidar.mount_height_m = height_m;
        config.lidar.pitch_deg = pitch_deg;
        let mut world = World::new(&config).unwrap();
        for _ in 0..SWEEPS {
            let sweep = world.next_sweep().expect("a sweep");
            let h = resolve_sensor_height_m(known_m, &sweep.points_sensor);
            worst_error_m = worst_error_m.max((h - height_m).abs());
            segmenter.set_sensor_height_m(h).unwrap();
            segmenter.segment(&sweep.points_sensor, &mut labels);
            pred.clear();
            truth.clear();
            for ((p, &l), &t) in sweep
                .points_sensor
                .iter()
                .zip(&labels)
                .zip(&sweep.is_ground)
            {
                let range_m = f64::from(p[0]).hypot(f64::from(p[1]));
                if range_m > band.range_min_m && range_m < band.range_max_m {
                    pred.push(l);
                    truth.push(t);
                }
            }
            total.add(&pred, &truth).unwrap();
        }
    }
    (total, worst_error_m)
}

#[test]
fn an_unknown_mounting_segments_as_well_as_the_default_told_its_height() {
    let (reference, _) = confusion(1.84, 0.0, Some(1.84));
    let (p0, r0) = (reference.precision().unwrap(), reference.recall().unwrap());
    for (height_m, pitch_deg) in [(0.4, 0.0), (1.0, 0.0), (1.84, 0.0), (2.5, 0.0), (1.84, 3.0)] {
        let (c, worst_error_m) = confusion(height_m, pitch_deg, None);
        let (p, r) = (c.precision().unwrap(), c.recall().unwrap());
        eprintln!(
            "mounted {height_m} m, pitch {pitch_deg} deg: precision {p:.4} recall {r:.4} \
             (default {p0:.4} {r0:.4}), worst height error {worst_error_m:.3} m"
        );
        assert!(
            (p - p0).abs() <= 0.02 && (r - r0).abs() <= 0.02,
            "mounted {height_m} m, pitch {pitch_deg}: precision {p:.4} recall {r:.4} against {p0:.4} {r0:.4}"
        );
        assert!(worst_error_m < 0.1, "height off by {worst_error_m} m");
    }
    // what the estimate fixes: a 0.4 m mounting segmented as if it were 1.84 m finds no road
    let (wrong, _) = confusion(0.4, 0.0, Some(1.84));
    let r = wrong.recall().unwrap_or(0.0);
    eprintln!("mounted 0.4 m, segmented as 1.84 m: recall {r:.4}");
    assert!(r < r0 - 0.5, "recall {r:.4}");
}
