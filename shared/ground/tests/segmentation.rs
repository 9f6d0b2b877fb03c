//! Ground segmentation on synthetic spinning-LiDAR scans of known scenes.

#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions

use occ_ground::{GroundConfig, GroundError, GroundSegmenter, LabelConfusion, segment_ground};

const SENSOR_HEIGHT_M: f64 = 1.84;

/// A scene: ground at `-SENSOR_HEIGHT_M`, flat up to `ramp_start_y_m`, then rising with
/// `ramp_slope` per metre of y; optionally an axis-aligned box standing on it.
#[derive(Clone, Copy)]
struct Scene {
    ramp_start_y_m: f64,
    ramp_slope: f64,
    /// (min, max) corners in the sensor frame.
    obstacle: Option<([f64; 3], [f64; 3])>,
}

impl Scene {
    fn flat() -> Scene {
        Scene {
            ramp_start_y_m: f64::INFINITY,
            ramp_slope: 0.0,
            obstacle: None,
        }
    }

    /// Distance along the unit direction `d` to the ground, if hit.
    fn ground_hit(&self, d: [f64; 3]) -> Option<f64> {
        let mut best: Option<f64> = None;
        if d[2] < 0.0 {
            let t = -SENSOR_HEIGHT_M / d[2];
            if t * d[1] <= self.ramp_start_y_m {
                best = Some(t);
            }
        }
        let den = d[2] - self.ramp_slope * d[1];
        if self.ramp_start_y_m.is_finite() && den < 0.0 {
            let t = (-SENSOR_HEIGHT_M - self.ramp_slope * self.ramp_start_y_m) / den;
            if t > 0.0 && t * d[1] >= self.ramp_start_y_m {
                best = Some(best.map_or(t, |b| b.min(t)));
            }
        }
        best
    }

    fn obstacle_hit(&self, d: [f64; 3]) -> Option<f64> {
        let (lo, hi) = self.obstacle?;
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for k in 0..3 {
            if d[k].abs() < 1e-12 {
                if 0.0 < lo[k] || 0.0 > hi[k] {
                    return None;
                }
            } else {
                let (a, b) = (lo[k] / d[k], hi[k] / d[k]);
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
        }
        (t0 <= t1 && t0 > 0.0).then_some(t0)
    }
}

/// A 32-beam spinning LiDAR at the origin: elevations -25 to +5 degrees, azimuth steps
/// of 0.25 degrees, returns up to 100 m with a deterministic +-1 cm range jitter.
/// Returns the points and whether each hit the ground.
fn scan(scene: &Scene) -> (Vec<[f32; 3]>, Vec<bool>) {
    let (mut points, mut truth) = (Vec::new(), Vec::new());
    let mut seed: u64 = 0x9E37_79B9_7F4A_7C15;
    for beam in 0..32 {
        let elevation = (-25.0 + 30.0 * f64::from(beam) / 31.0_f64).to_radians();
        for step in 0..1440 {
            let azimuth = (f64::from(step) * 0.25).to_radians();
            let d = [
                elevation.cos() * azimuth.cos(),
                elevation.cos() * azimuth.sin(),
                elevation.sin(),
            ];
            let ground = scene.ground_hit(d);
            let obstacle = scene.obstacle_hit(d);
            let (t, is_ground) = match (ground, obstacle) {
                (Some(g), Some(o)) if o < g => (o, false),
                (Some(g), _) => (g, true),
                (None, Some(o)) => (o, false),
                (None, None) => continue,
            };
            if t > 100.0 {
                continue;
            }
            seed = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            let jitter = ((seed >> 40) as f64 / (1u64 << 24) as f64 - 0.5) * 0.02;
            let t = t + jitter;
            points.push([(t * d[0]) as f32, (t * d[1]) as f32, (t * d[2]) as f32]);
            truth.push(is_ground);
        }
    }
    (points, truth)
}

fn in_band(p: &[f32; 3], c: &GroundConfig) -> bool {
    let r = f64::from(p[0]).hypot(f64::from(p[1]));
    r > c.range_min_m && r < c.range_max_m
}

/// Confusion over the points inside the range band (outside it nothing is segmented).
fn confusion(points: &[[f32; 3]], predicted: &[bool], truth: &[bool]) -> LabelConfusion {
    let c = GroundConfig::default();
    let keep: Vec<usize> = (0..points.len())
        .filter(|&i| in_band(&points[i], &c))
        .collect();
    let p: Vec<bool> = keep.iter().map(|&i| predicted[i]).collect();
    let t: Vec<bool> = keep.iter().map(|&i| truth[i]).collect();
    let mut confusion = LabelConfusion::default();
    confusion.add(&p, &t).unwrap();
    confusion
}

fn segment(points: &[[f32; 3]]) -> Vec<bool> {
    let mut out = Vec::new();
    segment_ground(points, &GroundConfig::default(), &mut out).unwrap();
    out
}

#[test]
fn flat_plane_is_ground() {
    let (points, truth) = scan(&Scene::flat());
    assert!(truth.iter().all(|&t| t));
    let mut out = Vec::new();
    let stats = segment_ground(&points, &GroundConfig::default(), &mut out).unwrap();
    assert_eq!(out.len(), points.len());
    let c = confusion(&points, &out, &truth);
    let recall = c.recall().unwrap();
    assert!(recall > 0.99, "recall {recall} ({c:?})");
    assert_eq!(stats.points, points.len());
    assert_eq!(stats.non_finite_points, 0);
    assert!(stats.lines >= 360, "{stats:?}");
}

#[test]
fn box_wall_is_not_ground() {
    // A wall 2.5 m high across the road 10 m ahead, and a car-sized box to the right.
    let ground_z = -SENSOR_HEIGHT_M;
    for obstacle in [
        ([-6.0, 10.0, ground_z], [6.0, 10.4, ground_z + 2.5]),
        ([3.0, -2.0, ground_z], [4.8, 2.5, ground_z + 1.5]),
    ] {
        let scene = Scene {
            obstacle: Some(obstacle),
            ..Scene::flat()
        };
        let (points, truth) = scan(&scene);
        let out = segment(&points);
        let c = confusion(&points, &out, &truth);
        assert!(truth.iter().any(|&t| !t));
        // Every obstacle point more than 0.2 m above the ground is not ground. (Lower ones
        // may be: the lowest point of a bin at the foot of a face can join a ground line,
        // and points within `max_dist_to_line_m` of that line count as ground.)
        let wrong: Vec<_> = (0..points.len())
            .filter(|&i| !truth[i] && f64::from(points[i][2]) > ground_z + 0.2 && out[i])
            .collect();
        let shown: Vec<_> = wrong.iter().map(|&i| points[i]).collect();
        assert!(
            wrong.is_empty(),
            "{} obstacle points labelled ground: {shown:?}",
            wrong.len()
        );
        let (precision, recall) = (c.precision().unwrap(), c.recall().unwrap());
        assert!(precision > 0.995, "precision {precision} ({c:?})");
        assert!(recall > 0.98, "recall {recall} ({c:?})");
    }
}

#[test]
fn gentle_slope_is_ground() {
    // The whole ground tilted by 3 % along y would put the start far from the sensor
    // height; a gentle rise from 5 m ahead is the realistic case.
    let scene = Scene {
        ramp_start_y_m: 5.0,
        ramp_slope: 0.05,
        obstacle: None,
    };
    let (points, truth) = scan(&scene);
    let out = segment(&points);
    let c = confusion(&points, &out, &truth);
    let recall = c.recall().unwrap();
    assert!(recall > 0.98, "recall {recall} ({c:?})");
}

/// Recall on the ramp points straight ahead (|x| < 2 m, y beyond the ramp start).
fn ramp_recall(slope: f64) -> f64 {
    let scene = Scene {
        ramp_start_y_m: 10.0,
        ramp_slope: slope,
        obstacle: None,
    };
    let (points, truth) = scan(&scene);
    let out = segment(&points);
    let ramp: Vec<usize> = (0..points.len())
        .filter(|&i| {
            points[i][0].abs() < 2.0
                && points[i][1] > 12.0
                && in_band(&points[i], &GroundConfig::default())
        })
        .collect();
    assert!(ramp.len() > 100 && ramp.iter().all(|&i| truth[i]));
    ramp.iter().filter(|&&i| out[i]).count() as f64 / ramp.len() as f64
}

#[test]
fn ramp_up_to_max_slope_is_ground() {
    let recall = ramp_recall(0.35);
    assert!(recall > 0.9, "ramp of slope 0.35: recall {recall}");
}

#[test]
fn ramp_steeper_than_max_slope_is_not_ground() {
    let recall = ramp_recall(0.8);
    assert!(recall < 0.2, "ramp of slope 0.8: recall {recall}");
}

#[test]
fn non_finite_points_are_not_ground_and_counted() {
    let (points, _) = scan(&Scene::flat());
    let clean = segment(&points);
    let mut dirty = points.clone();
    let bad = [
        [f32::NAN, 1.0, -1.84],
        [3.0, f32::INFINITY, -1.84],
        [3.0, 1.0, f32::NEG_INFINITY],
    ];
    for (k, p) in bad.iter().enumerate() {
        dirty.insert(k * 1000, *p);
    }
    let mut out = Vec::new();
    let stats = segment_ground(&dirty, &GroundConfig::default(), &mut out).unwrap();
    assert_eq!(stats.non_finite_points, 3);
    for k in 0..3 {
        assert!(!out[k * 1000]);
    }
    let kept: Vec<bool> = (0..dirty.len())
        .filter(|i| ![0, 1000, 2000].contains(i))
        .map(|i| out[i])
        .collect();
    assert_eq!(kept, clean);
}

#[test]
fn out_of_range_points_are_not_ground() {
    let points = [
        [0.1, 0.2, -1.84],
        [80.0, 0.0, -1.84],
        [f32::MAX, 0.0, -1.84],
    ];
    let mut out = Vec::new();
    let stats = segment_ground(&points, &GroundConfig::default(), &mut out).unwrap();
    assert_eq!(out, vec![false; 3]);
    assert_eq!(stats.out_of_range_points, 3);
    assert_eq!(stats.ground_points, 0);
}

#[test]
fn empty_input() {
    let mut out = vec![true];
    let stats = segment_ground(&[], &GroundConfig::default(), &mut out).unwrap();
    assert!(out.is_empty());
    assert_eq!(stats.points, 0);
}

#[test]
fn segmenter_is_reusable_and_deterministic() {
    let (a, _) = scan(&Scene::flat());
    let (b, _) = scan(&Scene {
        obstacle: Some(([-6.0, 10.0, -1.84], [6.0, 10.4, 0.7])),
        ..Scene::flat()
    });
    let mut seg = GroundSegmenter::new(GroundConfig::default()).unwrap();
    let (mut first, mut again) = (Vec::new(), Vec::new());
    let s1 = seg.segment(&a, &mut first);
    let mut other = Vec::new();
    seg.segment(&b, &mut other);
    let s2 = seg.segment(&a, &mut again);
    assert_eq!(first, again);
    assert_eq!(s1, s2);
    assert_ne!(other.len(), 0);
}

#[test]
fn config_defaults_match_algorithms_md() {
    let c = GroundConfig::default();
    assert_eq!((c.n_segments, c.n_bins), (360, 120));
    assert_eq!(c.max_dist_to_line_m, 0.1);
    assert_eq!(c.max_slope, 0.4);
    assert_eq!((c.long_threshold_m, c.max_long_height_m), (2.0, 0.2));
    assert_eq!(c.max_start_height_m, 0.4);
    assert_eq!(c.sensor_height_m, 1.84);
    assert_eq!(c.line_search_angle_rad, 0.2);
    assert_eq!((c.range_min_m, c.range_max_m), (0.8, 70.4));
    assert_eq!(c.max_fit_error_m, 0.1);
    c.validate().unwrap();
}

#[test]
fn config_toml() {
    let c: GroundConfig = toml::from_str("line_search_angle_rad = 1.5\nn_bins = 100\n").unwrap();
    assert_eq!(c.line_search_angle_rad, 1.5);
    assert_eq!(c.n_bins, 100);
    assert_eq!(c.n_segments, 360);
    let text = toml::to_string(&GroundConfig::default()).unwrap();
    assert_eq!(
        toml::from_str::<GroundConfig>(&text).unwrap(),
        GroundConfig::default()
    );
    let err = toml::from_str::<GroundConfig>("max_slop = 0.3\n").unwrap_err();
    assert!(err.to_string().contains("max_slop"), "{err}");
}

#[test]
fn config_errors_name_the_field() {
    let bad = |f: fn(&mut GroundConfig)| {
        let mut c = GroundConfig::default();
        f(&mut c);
        GroundSegmenter::new(c).unwrap_err()
    };
    assert_eq!(bad(|c| c.n_bins = 0), GroundError::Zero { field: "n_bins" });
    assert!(matches!(
        bad(|c| c.max_slope = f64::NAN),
        GroundError::NotPositive {
            field: "max_slope",
            ..
        }
    ));
    assert!(matches!(
        bad(|c| c.max_dist_to_line_m = -0.1),
        GroundError::NotPositive {
            field: "max_dist_to_line_m",
            ..
        }
    ));
    assert!(matches!(
        bad(|c| c.line_search_angle_rad = -1.0),
        GroundError::Negative {
            field: "line_search_angle_rad",
            ..
        }
    ));
    assert!(matches!(
        bad(|c| c.range_min_m = 80.0),
        GroundError::EmptyRange { .. }
    ));
    assert!(matches!(
        bad(|c| c.n_segments = 1 << 20),
        GroundError::TooManyBins { .. }
    ));
    let msg = bad(|c| c.sensor_height_m = 0.0).to_string();
    assert!(msg.contains("ground.sensor_height_m"), "{msg}");
}
