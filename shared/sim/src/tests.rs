//! Crate tests: configuration, lidar geometry, scenario behaviour, determinism.

use std::collections::BTreeSet;

use nalgebra::{Point3, Vector3};
use occ_geom::{ObjectBox, pose_from_xyz_yaw, yaw_of};

use crate::lidar::{Caster, Returns, beam_elevation_rad};
use crate::rng::Rng;
use crate::*;

fn exact_lidar(beams: usize, steps: usize) -> LidarConfig {
    LidarConfig {
        beams,
        azimuth_steps: steps,
        range_noise_m: 0.0,
        dropout_prob: 0.0,
        ..LidarConfig::default()
    }
}

fn tiny(scenario: Scenario, duration_s: f64) -> SimConfig {
    let mut c = SimConfig::new(scenario, 3, duration_s);
    c.lidar = exact_lidar(2, 16);
    c
}

#[test]
fn scenario_names_round_trip_and_urban_is_the_default() {
    for s in Scenario::ALL {
        assert_eq!(Scenario::from_name(s.name()).unwrap(), s);
        assert!(!s.description().is_empty());
    }
    assert_eq!(Scenario::default(), Scenario::Urban);
    assert_eq!(SimConfig::default().scenario, Scenario::Urban);
    let err = Scenario::from_name("mall").unwrap_err().to_string();
    assert!(err.contains("mall") && err.contains("urban"), "{err}");
}

#[test]
fn invalid_configs_name_their_field() {
    let field_of = |c: &SimConfig| match c.validate() {
        Err(SimError::InvalidConfig { field, .. }) => field,
        other => panic!("expected an invalid config, got {other:?}"),
    };
    let mut c = SimConfig::new(Scenario::Urban, 0, f64::NAN);
    assert_eq!(field_of(&c), "duration_s");
    c.duration_s = 0.0;
    assert_eq!(field_of(&c), "duration_s");
    c.duration_s = 0.005; // before the first sweep
    assert_eq!(field_of(&c), "duration_s");
    let mut c = SimConfig::new(Scenario::Urban, 0, 60.0);
    c.lidar.beams = 0;
    assert_eq!(field_of(&c), "lidar.beams");
    let mut c = SimConfig::new(Scenario::Urban, 0, 60.0);
    c.lidar.dropout_prob = 1.0;
    assert_eq!(field_of(&c), "lidar.dropout_prob");
    let mut c = SimConfig::new(Scenario::Urban, 0, 60.0);
    c.lidar.elevation_min_deg = 20.0;
    assert_eq!(field_of(&c), "lidar.elevation_min_deg");
    let mut c = SimConfig::new(Scenario::Urban, 0, 60.0);
    c.lidar.rate_hz = 0.0;
    assert_eq!(field_of(&c), "lidar.rate_hz");
    let mut c = SimConfig::new(Scenario::Urban, 0, 60.0);
    c.topics.sensor_frame = "base_link".into();
    assert_eq!(field_of(&c), "topics.sensor_frame");
    assert!(World::new(&c).is_err());
    assert!(SimConfig::default().validate().is_ok());
    assert!(LidarConfig::dense().validate().is_ok());
    // 60 s at 10 Hz is 600 sweeps.
    assert_eq!(SimConfig::default().total_sweeps(), 600);
    assert_eq!(SimConfig::new(Scenario::Urban, 0, 1.5).total_sweeps(), 15);
}

#[test]
fn ground_returns_land_at_h_over_tan_of_the_depression() {
    let cfg = LidarConfig {
        elevation_min_deg: -30.0,
        elevation_max_deg: 10.0,
        ..exact_lidar(9, 90)
    };
    let mut caster = Caster::new(&cfg);
    let h = 1.84;
    // Anywhere, facing anywhere: the ground is flat.
    let world_from_sensor = pose_from_xyz_yaw(30.0, -12.0, h, 0.7);
    let mut out = Returns::default();
    caster.cast(&world_from_sensor, &[], &mut Rng::new(1), &mut out);
    let downward: Vec<f64> = (0..cfg.beams)
        .map(|i| beam_elevation_rad(&cfg, i))
        .filter(|e| *e < 0.0 && h / (-e).tan() <= cfg.max_range_m)
        .collect();
    assert_eq!(out.points_sensor.len(), downward.len() * cfg.azimuth_steps);
    assert!(out.points_sensor.len() <= cfg.beams * cfg.azimuth_steps);
    for (p, g) in out.points_sensor.iter().zip(&out.is_ground) {
        assert!(*g);
        let (x, y, z) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        assert!((z + h).abs() < 1e-4, "z {z}");
        let range_xy = x.hypot(y);
        let elevation = z.atan2(range_xy);
        let expect = h / (-elevation).tan();
        assert!((range_xy - expect).abs() < 1e-3);
        // The elevation is one of the beams'.
        assert!(downward.iter().any(|e| (e - elevation).abs() < 1e-5));
    }
    // The -30 degree beam lands at 1.84 / tan(30 deg) = 3.187 m.
    let nearest = out
        .points_sensor
        .iter()
        .map(|p| f64::from(p[0]).hypot(f64::from(p[1])))
        .fold(f64::MAX, f64::min);
    assert!((nearest - h / 30f64.to_radians().tan()).abs() < 1e-3);
}

#[test]
fn a_box_straight_ahead_shows_up_at_plus_y() {
    let cfg = exact_lidar(32, 1024);
    let mut caster = Caster::new(&cfg);
    let world_from_sensor = pose_from_xyz_yaw(5.0, 7.0, 1.84, 2.1);
    // 10 m ahead of the sensor, standing on the ground, 2 m wide, 1 m deep, 3 m tall.
    let ahead = world_from_sensor * Point3::new(0.0, 10.5, 0.0);
    let bx = ObjectBox {
        id: "wall".into(),
        label: "building".into(),
        frame_from_box: pose_from_xyz_yaw(ahead.x, ahead.y, 1.5, 2.1),
        size_m: Vector3::new(2.0, 1.0, 3.0),
    };
    let mut out = Returns::default();
    caster.cast(
        &world_from_sensor,
        &[(&bx, 0.35)],
        &mut Rng::new(1),
        &mut out,
    );
    let hits: Vec<&[f32; 3]> = out
        .points_sensor
        .iter()
        .zip(&out.is_ground)
        .filter(|(_, g)| !**g)
        .map(|(p, _)| p)
        .collect();
    assert!(hits.len() > 50, "{}", hits.len());
    for p in &hits {
        // The near face is at y = 10 in the sensor frame, within |x| <= 1.
        assert!((p[1] - 10.0).abs() < 1e-3, "{p:?}");
        assert!(p[0].abs() <= 1.0 + 1e-3);
        assert!(p[2] >= -1.84 - 1e-3 && p[2] <= 3.0 - 1.84 + 1e-3);
    }
    // The box shadows the ground behind it: no ground return behind it in its column.
    for (p, g) in out.points_sensor.iter().zip(&out.is_ground) {
        if *g && p[0].abs() < 0.9 {
            assert!(p[1] < 10.0, "ground seen through the box: {p:?}");
        }
        assert!(
            (f64::from(p[0]).powi(2) + f64::from(p[1]).powi(2) + f64::from(p[2]).powi(2)).sqrt()
                <= cfg.max_range_m + 1e-3
        );
    }
    // Intensity is plausible: in range, and the box hit head-on is brighter than the
    // asphalt seen at a grazing angle.
    assert!(out.intensity.iter().all(|i| (0.0..=255.0).contains(i)));
    let mean = |ground: bool| {
        let v: Vec<f32> = out
            .intensity
            .iter()
            .zip(&out.is_ground)
            .filter(|(_, g)| **g == ground)
            .map(|(i, _)| *i)
            .collect();
        v.iter().sum::<f32>() / v.len() as f32
    };
    assert!(
        mean(false) > 2.0 * mean(true),
        "{} vs {}",
        mean(false),
        mean(true)
    );
}

#[test]
fn world_sweeps_are_sane_and_ground_truth_is_right() {
    let mut c = SimConfig::new(Scenario::Urban, 11, 0.25);
    c.lidar = exact_lidar(32, 1024);
    let mut w = World::new(&c).unwrap();
    let mut n = 0;
    while let Some(s) = w.next_sweep() {
        n += 1;
        assert!(s.points_sensor.len() <= 32 * 1024);
        assert_eq!(s.points_sensor.len(), s.intensity.len());
        assert_eq!(s.points_sensor.len(), s.is_ground.len());
        assert!(s.points_sensor.len() > 10_000, "{}", s.points_sensor.len());
        let grounds = s.is_ground.iter().filter(|g| **g).count();
        assert!(grounds > 1000 && grounds < s.points_sensor.len());
        for (p, g) in s.points_sensor.iter().zip(&s.is_ground) {
            let p_s = Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            assert!(p_s.coords.norm() <= c.lidar.max_range_m + 1e-3);
            let p_w = s.world_from_sensor * p_s;
            if *g {
                assert!(p_w.z.abs() < 1e-3, "ground point at z {}", p_w.z);
            } else {
                let inside = s.boxes.iter().any(|b| {
                    let grown = ObjectBox {
                        size_m: b.size_m.add_scalar(2e-3),
                        ..b.clone()
                    };
                    grown.contains(&p_w)
                });
                assert!(inside, "an obstacle point on no box: {p_w:?}");
            }
        }
        // The sensor is 1.84 m up, 0.7 m ahead of base_link.
        assert!((s.world_from_sensor.translation.vector.z - 1.84).abs() < 1e-12);
    }
    assert_eq!(n, 3);
    assert!(w.next_sweep().is_none());
}

#[test]
fn box_ids_are_unique_stable_and_labelled() {
    let known: BTreeSet<&str> = [
        "car",
        "truck",
        "pedestrian",
        "building",
        "pole",
        "barrier",
        "vegetation",
    ]
    .into_iter()
    .collect();
    for scenario in Scenario::ALL {
        let mut w = World::new(&tiny(scenario, 1.0)).unwrap();
        let first = w.next_sweep().unwrap();
        let ids: Vec<&str> = first.boxes.iter().map(|b| b.id.as_str()).collect();
        let unique: BTreeSet<&str> = ids.iter().copied().collect();
        assert_eq!(unique.len(), ids.len(), "{scenario:?}: duplicate ids");
        assert!(!unique.contains("ego"));
        for b in &first.boxes {
            assert!(known.contains(b.label.as_str()), "label {}", b.label);
            assert!(b.id.starts_with(&b.label));
            // Everything stands on the ground.
            let bottom = b.frame_from_box.translation.vector.z - 0.5 * b.size_m.z;
            assert!(bottom.abs() < 1e-9);
        }
        let labels: BTreeSet<&str> = first.boxes.iter().map(|b| b.label.as_str()).collect();
        assert!(labels.contains("car"), "{scenario:?}: {labels:?}");
        if scenario != Scenario::Highway {
            assert!(labels.contains("pedestrian"), "{scenario:?}: {labels:?}");
        }
        let mut last = first.clone();
        while let Some(s) = w.next_sweep() {
            last = s;
        }
        let later: Vec<&str> = last.boxes.iter().map(|b| b.id.as_str()).collect();
        assert_eq!(ids, later, "{scenario:?}: ids changed over time");
        // Something moved.
        assert!(first.boxes.iter().zip(&last.boxes).any(|(a, b)| {
            (a.frame_from_box.translation.vector - b.frame_from_box.translation.vector).norm() > 0.5
        }));
    }
}

#[test]
fn different_seeds_give_different_scenes() {
    let a = World::new(&tiny(Scenario::Urban, 0.1))
        .unwrap()
        .next_sweep()
        .unwrap();
    let mut c = tiny(Scenario::Urban, 0.1);
    c.seed = 4;
    let b = World::new(&c).unwrap().next_sweep().unwrap();
    assert_ne!(a.boxes, b.boxes);
}

/// (time, speed, unwrapped yaw) of the ego per sweep.
fn ego_track(config: &SimConfig) -> Vec<(f64, f64, f64)> {
    let mut w = World::new(config).unwrap();
    let mut out: Vec<(f64, f64, f64)> = Vec::new();
    while let Some(s) = w.next_sweep() {
        let t = (s.time_ns - START_TIME_NS) as f64 * 1e-9;
        let mut yaw = yaw_of(&s.world_from_sensor);
        if let Some(&(_, _, prev)) = out.last() {
            yaw = prev + (yaw - prev + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
        }
        out.push((t, s.ego_speed_mps, yaw));
    }
    out
}

#[test]
fn urban_ego_accelerates_stops_at_the_light_and_turns() {
    let track = ego_track(&tiny(Scenario::Urban, 45.0));
    let v_max_before = track.iter().take(100).map(|r| r.1).fold(0.0, f64::max);
    assert!(
        v_max_before > 5.0,
        "the ego never got going: {v_max_before}"
    );
    // The longest stretch at standstill.
    let (mut best, mut run_start, mut stop_end) = (0.0, None::<f64>, 0.0);
    for &(t, v, _) in &track {
        match (v < 0.2, run_start) {
            (true, None) => run_start = Some(t),
            (false, Some(t0)) => {
                if t - t0 > best {
                    best = t - t0;
                    stop_end = t;
                }
                run_start = None;
            }
            _ => {}
        }
    }
    assert!(best >= 3.0, "stopped for only {best} s");
    let yaw_at_stop = track.iter().find(|r| r.0 >= stop_end).map(|r| r.2).unwrap();
    let turned = track
        .iter()
        .filter(|r| r.0 > stop_end)
        .map(|r| (r.2 - yaw_at_stop).abs())
        .fold(0.0, f64::max);
    assert!(
        turned > 60f64.to_radians(),
        "turned only {} deg",
        turned.to_degrees()
    );
    let last = track.last().unwrap();
    assert!(
        last.1 > 5.0,
        "the ego did not drive on after the turn: {}",
        last.1
    );
}

#[test]
fn highway_ego_brakes_behind_the_lead() {
    let track = ego_track(&tiny(Scenario::Highway, 18.0));
    let v0 = track[0].1;
    assert!(v0 > 25.0, "{v0}");
    let (i_min, v_min) = track
        .iter()
        .enumerate()
        .map(|(i, r)| (i, r.1))
        .fold((0, f64::MAX), |a, b| if b.1 < a.1 { b } else { a });
    assert!(v_min < 0.6 * v0, "the ego only slowed to {v_min} m/s");
    let v_after = track[i_min..].iter().map(|r| r.1).fold(0.0, f64::max);
    assert!(v_after > v_min + 2.0, "the ego never sped up again");
    // The road curves gently.
    let yaw_change = (track.last().unwrap().2 - track[0].2).abs();
    assert!(yaw_change > 0.05 && yaw_change < 1.0, "{yaw_change}");
}

#[test]
fn parking_ego_drives_slowly_and_turns() {
    let mut c = tiny(Scenario::Parking, 30.0);
    c.seed = 5;
    let track = ego_track(&c);
    let v_max = track.iter().map(|r| r.1).fold(0.0, f64::max);
    assert!(v_max > 2.0 && v_max < 5.0, "{v_max}");
    let turned = track
        .iter()
        .map(|r| (r.2 - track[0].2).abs())
        .fold(0.0, f64::max);
    assert!(
        turned > 90f64.to_radians(),
        "turned only {} deg",
        turned.to_degrees()
    );
}

#[test]
fn the_same_seed_gives_the_same_file_and_another_seed_another() {
    let dir = tempfile::tempdir().unwrap();
    let config = SimConfig::new(Scenario::Urban, 42, 1.5);
    let write = |c: &SimConfig, name: &str| {
        let path = dir.path().join(name);
        let mut calls = 0;
        let summary = write_log(c, &path, &mut |done, total| {
            calls += 1;
            assert_eq!(done, calls);
            assert_eq!(total, 15);
        })
        .unwrap();
        assert_eq!(calls, 15);
        assert_eq!(summary.sweeps, 15);
        assert!(summary.points > 15 * 10_000);
        assert!(summary.boxes_max > 100);
        std::fs::read(path).unwrap()
    };
    let a = write(&config, "a.mcap");
    let b = write(&config, "b.mcap");
    assert!(a == b, "same seed, different bytes");
    let mut other = config.clone();
    other.seed = 43;
    let c = write(&other, "c.mcap");
    assert!(a != c, "different seeds, same bytes");
}

#[test]
fn the_log_reads_back_with_interpolated_poses() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("u.mcap");
    let mut config = SimConfig::new(Scenario::Highway, 9, 1.0);
    config.lidar = exact_lidar(4, 64);
    write_log(&config, &path, &mut |_, _| {}).unwrap();
    let reader = occ_log::LogReader::open(&path, &config.topics).unwrap();
    let meta = reader.metadata().unwrap();
    let sim = meta
        .iter()
        .find(|(n, _)| n == "occ.sim")
        .map(|(_, m)| m)
        .unwrap();
    assert_eq!(sim.get("scenario").map(String::as_str), Some("highway"));
    assert_eq!(sim.get("seed").map(String::as_str), Some("9"));
    assert_eq!(sim.get("lidar.beams").map(String::as_str), Some("4"));
    let mut w = World::new(&config).unwrap();
    let mut n = 0;
    for sweep in reader.sweeps() {
        let got = sweep.unwrap();
        let want = w.next_sweep().unwrap();
        assert_eq!(got.time_ns, want.time_ns);
        // Sweep times are off the 50 Hz transform grid.
        assert_ne!((got.time_ns - START_TIME_NS) % TF_PERIOD_NS, 0);
        assert_eq!(got.points_sensor, want.points_sensor);
        let d = (got.world_from_sensor.translation.vector
            - want.world_from_sensor.translation.vector)
            .norm();
        assert!(d < 0.01, "interpolated pose off by {d} m");
        assert_eq!(got.boxes.len(), want.boxes.len());
        n += 1;
    }
    assert_eq!(n, 10);
}

/// Whether two boxes' footprints overlap (separating axis test on the rectangles).
fn footprints_overlap(a: &ObjectBox, b: &ObjectBox) -> bool {
    let (ca, cb) = (a.footprint_corners(), b.footprint_corners());
    for corners in [&ca, &cb] {
        for k in 0..2 {
            let (p, q) = (corners[k], corners[k + 1]);
            let axis = [q[1] - p[1], p[0] - q[0]];
            let proj = |c: &[[f64; 2]; 4]| {
                c.iter()
                    .map(|v| v[0] * axis[0] + v[1] * axis[1])
                    .fold((f64::MAX, f64::MIN), |(lo, hi), x| (lo.min(x), hi.max(x)))
            };
            let ((a0, a1), (b0, b1)) = (proj(&ca), proj(&cb));
            if a1 < b0 || b1 < a0 {
                return false;
            }
        }
    }
    true
}

#[test]
fn the_ego_never_touches_anything() {
    for scenario in Scenario::ALL {
        for seed in [1, 2] {
            let mut c = tiny(scenario, 60.0);
            c.seed = seed;
            let mut w = World::new(&c).unwrap();
            while let Some(s) = w.next_sweep() {
                let world_from_ego = s.world_from_sensor
                    * pose_from_xyz_yaw(
                        0.0,
                        crate::scene::EGO_CENTRE_AHEAD_M - LIDAR_FORWARD_M,
                        0.0,
                        0.0,
                    );
                let ego = ObjectBox {
                    id: "ego".into(),
                    label: "car".into(),
                    frame_from_box: world_from_ego,
                    size_m: Vector3::from(crate::scene::EGO_SIZE_M),
                };
                for b in &s.boxes {
                    let t = (s.time_ns - START_TIME_NS) as f64 * 1e-9;
                    assert!(
                        !footprints_overlap(&ego, b),
                        "{scenario:?} seed {seed} at {t:.1} s: the ego touches {}",
                        b.id
                    );
                }
            }
        }
    }
}

#[test]
fn a_longer_log_starts_like_a_shorter_one() {
    for scenario in Scenario::ALL {
        let mut short = SimConfig::new(scenario, 8, 0.2);
        short.lidar = exact_lidar(32, 512);
        let long = SimConfig {
            duration_s: 30.0,
            ..short.clone()
        };
        let a = World::new(&short).unwrap().next_sweep().unwrap();
        let b = World::new(&long).unwrap().next_sweep().unwrap();
        assert_eq!(a.points_sensor, b.points_sensor, "{scenario:?}");
        assert_eq!(a.world_from_sensor, b.world_from_sensor);
    }
}

#[test]
fn named_lidars_carry_their_beam_tables() {
    for name in LIDAR_NAMES {
        let c = LidarConfig::named(name).unwrap();
        c.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    let hdl = LidarConfig::named("hdl64").unwrap();
    assert_eq!((hdl.beams, hdl.elevations_deg.len()), (64, 64));
    assert!((hdl.elevations_deg[0] + 24.33).abs() < 1e-9);
    assert!((hdl.elevations_deg[63] - 2.0).abs() < 1e-12);
    // the upper block is 1/3 degree apart, the lower 1/2
    assert!((hdl.elevations_deg[63] - hdl.elevations_deg[62] - 1.0 / 3.0).abs() < 1e-9);
    assert!((hdl.elevations_deg[1] - hdl.elevations_deg[0] - 0.5).abs() < 1e-9);
    assert_eq!(beam_elevation_rad(&hdl, 0), (-24.33f64).to_radians());
    let os = LidarConfig::named("os128").unwrap();
    assert_eq!((os.beams, os.azimuth_steps), (128, 2048));
    assert!((os.elevations_deg[127] - os.elevations_deg[0] - 45.0).abs() < 1e-9);
    assert!(LidarConfig::named("vlp99").is_err());
    let mut short = hdl.clone();
    short.elevations_deg.pop();
    let err = short.validate().unwrap_err().to_string();
    assert!(err.contains("lidar.elevations_deg"), "{err}");
}
