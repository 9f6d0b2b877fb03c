//! Tests across the crate's modules.

use std::f64::consts::{FRAC_PI_4, PI};

use nalgebra::Vector3;
use occ_geom::{Grid, ObjectBox, Profile, pose_from_xyz_yaw};
use proptest::prelude::*;

use crate::*;

fn cpu() -> Grid {
    Grid::profile(Profile::Cpu)
}

// ---------------------------------------------------------------- Fresnel

/// `(x, C(x), S(x))` from `scipy.special.fresnel` 1.17.1 (returns (S, C)).
const FRESNEL_SCIPY: [(f64, f64, f64); 17] = [
    (0.1, 0.09999753262708506, 0.0005235895476122108),
    (0.5, 0.4923442258714464, 0.06473243285999929),
    (1.0, 0.779893400376823, 0.4382591473903547),
    (1.4, 0.5430957835462566, 0.7135250773634121),
    (1.5, 0.44526117603982157, 0.697504960082093),
    (1.6, 0.36546168344048763, 0.6388876835093806),
    (2.0, 0.48825340607534073, 0.34341567836369824),
    (2.5, 0.45741300964177706, 0.6191817558195929),
    (3.0, 0.6057207892976857, 0.496312998967375),
    (4.0, 0.4984260330381776, 0.42051575424692844),
    (5.0, 0.5636311887040122, 0.49919138191711687),
    (5.9, 0.44859195316983, 0.5163306915041536),
    (6.0, 0.4995314678555011, 0.4469607612369303),
    (7.5, 0.5160182501523364, 0.46070123294683063),
    (10.0, 0.49989869420551575, 0.46816997858488224),
    (25.0, 0.5127323855397702, 0.4999935154694762),
    (100.0, 0.4999998986788179, 0.49681690114783755),
];

#[test]
fn fresnel_matches_known_values() {
    let (c, s) = fresnel(1.0);
    assert!((c - 0.7798934003768228).abs() < 1e-14, "{c}");
    assert!((s - 0.4382591473903548).abs() < 1e-14, "{s}");
    for (x, c_ref, s_ref) in FRESNEL_SCIPY {
        let (c, s) = fresnel(x);
        assert!((c - c_ref).abs() < 1e-13, "C({x}) = {c}, scipy {c_ref}");
        assert!((s - s_ref).abs() < 1e-13, "S({x}) = {s}, scipy {s_ref}");
        let (cn, sn) = fresnel(-x);
        assert_eq!((cn, sn), (-c, -s));
    }
    assert_eq!(fresnel(0.0), (0.0, 0.0));
    assert_eq!(fresnel(f64::INFINITY), (0.5, 0.5));
    assert_eq!(fresnel(f64::NEG_INFINITY), (-0.5, -0.5));
    let (c, s) = fresnel(1e6);
    assert!((c - 0.5).abs() < 1e-6 && (s - 0.5).abs() < 1e-6);
    assert!(fresnel(f64::NAN).0.is_nan());
}

#[test]
fn fresnel_derivative_and_continuity() {
    // C'(x) = cos(πx²/2), S'(x) = sin(πx²/2), checked by central differences across
    // the whole range, including the method boundaries at 1.5 and 6.
    let h = 1e-5;
    let mut x = 0.01;
    while x < 12.0 {
        let (c1, s1) = fresnel(x + h);
        let (c0, s0) = fresnel(x - h);
        let arg = 0.5 * PI * x * x;
        assert!(
            ((c1 - c0) / (2.0 * h) - arg.cos()).abs() < 1e-6,
            "C' at {x}"
        );
        assert!(
            ((s1 - s0) / (2.0 * h) - arg.sin()).abs() < 1e-6,
            "S' at {x}"
        );
        x += 0.0137;
    }
    for b in [1.5, 6.0] {
        // Both sides 1e-12 apart: the slopes are at most 1, so any step above 2e-12
        // would be a jump between the methods.
        let (a, c) = (fresnel(b - 1e-12), fresnel(b + 1e-12));
        let arg = 0.5 * PI * b * b;
        let (dc, ds) = (2e-12 * arg.cos(), 2e-12 * arg.sin());
        assert!(
            (c.0 - a.0 - dc).abs() < 1e-14 && (c.1 - a.1 - ds).abs() < 1e-14,
            "jump at {b}"
        );
    }
}

// ---------------------------------------------------------------- Sampler

fn ego(speed_mps: f64, curvature_per_m: f64) -> EgoState {
    EgoState {
        speed_mps,
        curvature_per_m,
        ..EgoState::default()
    }
}

#[test]
fn sampler_is_deterministic_and_prefix_stable() {
    let stamps = horizon_stamps_s(&cpu());
    let a = sample_candidates(&ego(8.0, 0.01), 2000, 42, &stamps).unwrap();
    let b = sample_candidates(&ego(8.0, 0.01), 2000, 42, &stamps).unwrap();
    let c = sample_candidates(&ego(8.0, 0.01), 100, 42, &stamps).unwrap();
    let d = sample_candidates(&ego(8.0, 0.01), 2000, 43, &stamps).unwrap();
    assert_eq!(a.len(), 2000);
    assert_eq!(a.stamps(), 7);
    assert_eq!(a, b);
    assert_eq!(c.waypoints(), &a.waypoints()[..700]);
    assert_ne!(a, d);
    // Pinned values: a change here changes every seeded experiment.
    let w = a.get(0).unwrap()[6];
    let again = sample_candidates(&ego(8.0, 0.01), 1, 42, &stamps).unwrap();
    assert_eq!(again.get(0).unwrap()[6], w);
}

#[test]
fn fine_and_coarse_agree_and_start_at_the_origin() {
    let grid = cpu();
    let coarse_stamps = horizon_stamps_s(&grid);
    let fine_stamps = fine_stamps_s(3.0);
    let mut s = Sampler::new(SamplerConfig::default()).unwrap();
    let mut coarse = Candidates::default();
    let mut fine = Candidates::default();
    s.sample_into(&ego(6.0, -0.03), 500, 9, &coarse_stamps, &mut coarse)
        .unwrap();
    s.sample_into(&ego(6.0, -0.03), 500, 9, &fine_stamps, &mut fine)
        .unwrap();
    assert_eq!(fine.stamps(), 61);
    for (c, f) in coarse.iter().zip(fine.iter()) {
        assert_eq!(c[0], Waypoint::default());
        for k in 0..7 {
            assert_eq!(c[k], f[10 * k]);
        }
    }
}

#[test]
fn arc_length_never_runs_backwards() {
    let mut s = Sampler::new(SamplerConfig::default()).unwrap();
    let fine = fine_stamps_s(3.0);
    let mut out = Candidates::default();
    s.sample_into(&ego(3.0, 0.0), 2000, 1, &fine, &mut out)
        .unwrap();
    let mut braking_to_stop = 0;
    for spec in s.specs() {
        let mut last = 0.0;
        for &t in &fine {
            let a = spec.arc_length_m(t);
            assert!(a >= last - 1e-12, "{spec:?} at {t}: {a} < {last}");
            last = a;
        }
        if spec.accel_mps2 < 0.0 && spec.speed_mps < -spec.accel_mps2 * 3.0 {
            braking_to_stop += 1;
            let stop = spec.speed_mps * spec.speed_mps / (-2.0 * spec.accel_mps2);
            assert!((spec.arc_length_m(3.0) - stop).abs() < 1e-9);
        }
    }
    assert!(braking_to_stop > 100, "{braking_to_stop}");
    // Consecutive waypoints of a stopped candidate coincide (no backwards motion).
    for (spec, c) in s.specs().iter().zip(out.iter()) {
        if spec.accel_mps2 < 0.0 && spec.speed_mps < -spec.accel_mps2 * 2.0 {
            assert!(c[60].distance_m(&c[50]) < 1e-9);
        }
    }
}

#[test]
fn sampler_distributions_follow_the_paper() {
    let mut s = Sampler::new(SamplerConfig::paper()).unwrap();
    let mut out = Candidates::default();
    let n = 20_000;
    s.sample_into(&ego(7.25, 0.0), n, 5, &[0.0, 3.0], &mut out)
        .unwrap();
    let specs = s.specs();
    let frac = |f: &dyn Fn(&CandidateSpec) -> bool| {
        specs.iter().filter(|s| f(s)).count() as f64 / n as f64
    };
    let lines = frac(&|s| matches!(s.shape, Shape::Line));
    let circles = frac(&|s| matches!(s.shape, Shape::Circle { .. }));
    let mirrored = frac(&|s| s.mirrored);
    let kept = frac(&|s| s.speed_mps == 7.25);
    assert!((lines - 0.5).abs() < 0.02, "{lines}");
    assert!((circles - 0.25).abs() < 0.02, "{circles}");
    assert!((mirrored - 0.5).abs() < 0.02, "{mirrored}");
    assert!((kept - 0.2).abs() < 0.02, "{kept}");
    for sp in specs {
        assert!((-5.0..5.0).contains(&sp.accel_mps2));
        assert!((0.0..15.0).contains(&sp.speed_mps) || sp.speed_mps == 7.25);
        match sp.shape {
            Shape::Circle { curvature_per_m } => assert_eq!(curvature_per_m, 0.01),
            Shape::Clothoid { scale_m, .. } => assert!((6.0..80.0).contains(&scale_m)),
            Shape::Line => {}
        }
    }
    // Mirroring makes the set left-right balanced.
    let mean_x: f64 = out.iter().map(|c| c[1].x_m).sum::<f64>() / n as f64;
    assert!(mean_x.abs() < 0.5, "{mean_x}");
}

#[test]
fn circles_and_clothoids_have_the_right_geometry() {
    // A left-curving ego: circles keep its curvature; clothoids start at it and tighten.
    let k0 = 0.05;
    let mut s = Sampler::new(SamplerConfig {
        mirror_prob: 0.0,
        ..SamplerConfig::paper()
    })
    .unwrap();
    let mut out = Candidates::default();
    s.sample_into(&ego(10.0, k0), 400, 3, &[0.0], &mut out)
        .unwrap();
    let mut checked = [0usize; 2];
    for spec in s.specs() {
        if spec.speed_mps < 1.0 || spec.accel_mps2 < 0.0 {
            continue;
        }
        // Heading along the path equals the direction of motion (finite differences),
        // and the curvature is d heading / d s.
        let arc = |t: f64| spec.arc_length_m(t);
        let (t, dt) = (0.5, 1e-4);
        let (p0, p1) = (spec.waypoint_at(t - dt), spec.waypoint_at(t + dt));
        let dir = (p1.y_m - p0.y_m).atan2(p1.x_m - p0.x_m) - std::f64::consts::FRAC_PI_2;
        let h = spec.waypoint_at(t).heading_rad;
        assert!(wrap_angle_rad(dir - h).abs() < 1e-5, "{spec:?}");
        let ds = arc(t + dt) - arc(t - dt);
        let kappa = wrap_angle_rad(p1.heading_rad - p0.heading_rad) / ds;
        let k_start = {
            let (q0, q1) = (spec.waypoint_at(0.0), spec.waypoint_at(1e-4));
            wrap_angle_rad(q1.heading_rad - q0.heading_rad) / arc(1e-4)
        };
        match spec.shape {
            Shape::Circle { .. } => {
                assert!((kappa - k0).abs() < 1e-5);
                // On the circle of radius 1/k0 centred to the left, (-20, 0).
                let w = spec.waypoint_at(2.0);
                assert!(((w.x_m + 20.0).hypot(w.y_m) - 20.0).abs() < 1e-9);
                checked[0] += 1;
            }
            Shape::Clothoid { scale_m, .. } => {
                assert!((k_start - k0).abs() < 1e-3, "{k_start}");
                let s_mid = arc(t);
                let expect = k0 + PI * s_mid / (scale_m * scale_m);
                assert!(
                    (kappa - expect).abs() < 1e-4 * expect.max(1.0),
                    "{kappa} vs {expect}"
                );
                checked[1] += 1;
            }
            Shape::Line => {
                assert_eq!(spec.waypoint_at(2.0).x_m, 0.0);
            }
        }
        // Left turns go to -x.
        if !matches!(spec.shape, Shape::Line) {
            assert!(spec.waypoint_at(3.0).x_m < 0.0);
        }
    }
    assert!(checked[0] > 10 && checked[1] > 10, "{checked:?}");
}

/// Heading-derived curvature of a spec at arc time `t_s` (central differences).
fn curvature_at(spec: &CandidateSpec, t_s: f64) -> f64 {
    let dt = 1e-4;
    let (p0, p1) = (spec.waypoint_at(t_s - dt), spec.waypoint_at(t_s + dt));
    wrap_angle_rad(p1.heading_rad - p0.heading_rad)
        / (spec.arc_length_m(t_s + dt) - spec.arc_length_m(t_s - dt))
}

#[test]
fn relaxing_clothoids_start_at_the_ego_curvature_and_unwind() {
    for k0 in [0.05, -0.03] {
        let mut s = Sampler::new(SamplerConfig {
            mirror_prob: 0.0,
            shape_probs: [0.0, 0.0, 1.0],
            clothoid_relax_prob: 1.0,
            prior_first: false,
            ..SamplerConfig::default()
        })
        .unwrap();
        let mut out = Candidates::default();
        s.sample_into(&ego(10.0, k0), 200, 4, &[0.0], &mut out)
            .unwrap();
        let mut checked = 0;
        for spec in s.specs() {
            let Shape::Clothoid { scale_m, .. } = spec.shape else {
                panic!("only clothoids were asked for: {spec:?}");
            };
            if spec.speed_mps < 1.0 || spec.accel_mps2 < 0.0 {
                continue;
            }
            // Heading follows the direction of motion.
            let (q0, q1) = (spec.waypoint_at(0.5 - 1e-4), spec.waypoint_at(0.5 + 1e-4));
            let dir = (q1.y_m - q0.y_m).atan2(q1.x_m - q0.x_m) - std::f64::consts::FRAC_PI_2;
            assert!(wrap_angle_rad(dir - spec.waypoint_at(0.5).heading_rad).abs() < 1e-5);
            // Starts at k0 and moves toward zero at the spiral's rate π / α².
            assert!((curvature_at(spec, 1e-3) - k0).abs() < 1e-3, "{spec:?}");
            let s_mid = spec.arc_length_m(0.5);
            let expect = k0 - k0.signum() * PI * s_mid / (scale_m * scale_m);
            let got = curvature_at(spec, 0.5);
            assert!((got - expect).abs() < 1e-4, "{got} vs {expect}");
            checked += 1;
        }
        assert!(checked > 20, "{checked}");
    }
    // The default draws both kinds, about half each.
    let mut s = Sampler::new(SamplerConfig::default()).unwrap();
    let mut out = Candidates::default();
    s.sample_into(&ego(8.0, 0.02), 20_000, 6, &[0.0], &mut out)
        .unwrap();
    let (relax, tighten) = s.specs().iter().fold((0, 0), |(r, t), sp| match sp.shape {
        Shape::Clothoid { entry_u, .. } if entry_u < 0.0 => (r + 1, t),
        Shape::Clothoid { .. } => (r, t + 1),
        _ => (r, t),
    });
    let frac = f64::from(relax) / f64::from(relax + tighten);
    assert!((frac - 0.5).abs() < 0.03, "{frac}");
}

#[test]
fn speeds_are_drawn_around_the_ego_speed() {
    let mut s = Sampler::new(SamplerConfig::default()).unwrap();
    let mut out = Candidates::default();
    for (v0, lo, hi) in [(27.0, 17.0, 37.0), (0.0, 0.0, 15.0), (8.0, 0.0, 18.0)] {
        s.sample_into(&ego(v0, 0.0), 5000, 8, &[0.0], &mut out)
            .unwrap();
        let speeds: Vec<f64> = s.specs().iter().map(|sp| sp.speed_mps).collect();
        assert!(speeds.iter().all(|&v| (lo..hi).contains(&v) || v == v0));
        let max = speeds.iter().copied().fold(0.0, f64::max);
        let min = speeds.iter().copied().fold(f64::INFINITY, f64::min);
        assert!(max > hi - 0.1 && min < lo + 0.1, "{v0}: {min}..{max}");
    }
}

#[test]
fn the_prior_is_candidate_zero_and_wins_on_a_flat_cost() {
    let grid = cpu();
    let stamps = horizon_stamps_s(&grid);
    let state = ego(11.0, 0.015);
    let reference = constant_state_trajectory(&state, &stamps);
    let cands = sample_candidates(&state, 500, 12, &stamps).unwrap();
    assert_eq!(cands.get(0).unwrap(), reference.as_slice());
    // The drawn candidates follow it: the paper's draws, shifted by one.
    let drawn = {
        let mut s = Sampler::new(SamplerConfig {
            prior_first: false,
            ..SamplerConfig::default()
        })
        .unwrap();
        let mut out = Candidates::default();
        s.sample_into(&state, 499, 12, &stamps, &mut out).unwrap();
        out
    };
    assert_eq!(&cands.waypoints()[7..], drawn.waypoints());
    let flat = vec![3.5f32; CostDims::of(&grid).len()];
    let prior = Prior {
        reference: &reference,
        weight_per_m: PRIOR_WEIGHT_PER_M,
    };
    let mut scores = Vec::new();
    let p = plan(
        &grid,
        CostSource::Map(&flat),
        &cands,
        Some(prior),
        &mut scores,
    )
    .unwrap();
    assert_eq!(p.index, 0);
    assert!((p.cost - 7.0 * 3.5).abs() < 1e-9);
    // Without the prior candidate in the set, the nearest one to the prior wins.
    let p = plan(
        &grid,
        CostSource::Map(&flat),
        &drawn,
        Some(prior),
        &mut scores,
    )
    .unwrap();
    let dist = |c: &[Waypoint]| prior.trajectory(c);
    let nearest = drawn.iter().map(dist).fold(f64::INFINITY, f64::min);
    assert_eq!(dist(drawn.get(p.index).unwrap()), nearest);
    // A real cost still decides: an obstacle on the prior's path moves the plan off it.
    let dims = CostDims::of(&grid);
    let mut blocked = flat.clone();
    for (t, w) in reference.iter().enumerate().skip(1) {
        for dx in -3i32..=3 {
            for dy in -3i32..=3 {
                let x = w.x_m + f64::from(dx) * 0.4;
                let y = w.y_m + f64::from(dy) * 0.4;
                blocked[t * dims.cells() + dims.clamped_cell(x, y)] = 500.0;
            }
        }
    }
    let p = plan(
        &grid,
        CostSource::Map(&blocked),
        &cands,
        Some(prior),
        &mut scores,
    )
    .unwrap();
    assert_ne!(p.index, 0);
    assert!(p.cost < scores[0]);
    // A bad prior is an error, not a silent zero.
    let short = Prior {
        reference: &reference[..3],
        weight_per_m: 1.0,
    };
    assert!(
        plan(
            &grid,
            CostSource::Map(&flat),
            &cands,
            Some(short),
            &mut scores
        )
        .is_err()
    );
    let negative = Prior {
        reference: &reference,
        weight_per_m: -1.0,
    };
    assert!(
        plan(
            &grid,
            CostSource::Map(&flat),
            &cands,
            Some(negative),
            &mut scores
        )
        .is_err()
    );
}

#[test]
fn the_constant_accel_prior_keeps_the_acceleration_stops_and_is_candidate_zero() {
    let grid = cpu();
    let stamps = horizon_stamps_s(&grid);
    // braking at 2 m/s² from 5 m/s: stops after 2.5 s, 6.25 m on
    let braking = EgoState {
        accel_mps2: -2.0,
        ..ego(5.0, 0.0)
    };
    let ca = prior_trajectory(PriorModel::ConstantAccel, &braking, &stamps);
    let cs = prior_trajectory(PriorModel::ConstantSpeed, &braking, &stamps);
    for (&t, (a, c)) in stamps.iter().zip(ca.iter().zip(&cs)) {
        let s = if t < 2.5 { 5.0 * t - t * t } else { 6.25 };
        assert!(
            (a.y_m - s).abs() < 1e-9 && a.x_m.abs() < 1e-12,
            "{t}: {a:?}"
        );
        assert!((c.y_m - 5.0 * t).abs() < 1e-9, "{t}: {c:?}");
    }
    assert_eq!(cs, constant_state_trajectory(&braking, &stamps));
    // a measured acceleration beyond the bound is clamped, so a noisy difference cannot fling
    // the prior off
    let wild = EgoState {
        accel_mps2: 40.0,
        ..ego(5.0, 0.0)
    };
    let spec = prior_spec(PriorModel::ConstantAccel, &wild);
    assert_eq!(spec.accel_mps2, PRIOR_ACCEL_LIMIT_MPS2);
    assert_eq!(prior_spec(PriorModel::ConstantSpeed, &wild).accel_mps2, 0.0);
    // the sampler's candidate 0 is the configured prior, and the drawn ones do not change
    let turning = EgoState {
        accel_mps2: 1.2,
        ..ego(9.0, 0.02)
    };
    let draw = |model| {
        let mut s = Sampler::new(SamplerConfig {
            prior_model: model,
            ..SamplerConfig::default()
        })
        .unwrap();
        let mut out = Candidates::default();
        s.sample_into(&turning, 50, 3, &stamps, &mut out).unwrap();
        out
    };
    let (with_ca, with_cs) = (
        draw(PriorModel::ConstantAccel),
        draw(PriorModel::ConstantSpeed),
    );
    assert_eq!(
        with_ca.get(0).unwrap(),
        prior_trajectory(PriorModel::ConstantAccel, &turning, &stamps).as_slice()
    );
    assert_ne!(with_ca.get(0), with_cs.get(0));
    let per = stamps.len();
    assert_eq!(&with_ca.waypoints()[per..], &with_cs.waypoints()[per..]);
    // the names round-trip, and a wrong one says what is expected
    for m in PriorModel::ALL {
        assert_eq!(m.name().parse::<PriorModel>(), Ok(m));
    }
    let err = "constant-velocity".parse::<PriorModel>().unwrap_err();
    assert!(err.contains("constant-speed or constant-accel"), "{err}");
}

#[test]
fn the_loss_ranks_with_the_same_prior_as_the_planner() {
    let grid = cpu();
    let stamps = horizon_stamps_s(&grid);
    let state = ego(9.0, -0.01);
    let reference = constant_state_trajectory(&state, &stamps);
    let cands = sample_candidates(&state, 300, 13, &stamps).unwrap();
    let flat = vec![0.0f32; CostDims::of(&grid).len()];
    // Expert = prior. A weight of 1 makes every term relu(-w d + d) = 0 (the margin is the
    // same distance); a weight of 0.5 leaves half of it, and the farthest candidate wins.
    let loss = |weight_per_m: f64| {
        let prior = Prior {
            reference: &reference,
            weight_per_m,
        };
        max_margin_loss(
            &grid,
            CostSource::Map(&flat),
            &reference,
            &cands,
            Margin::L2,
            Some(prior),
        )
        .unwrap()
    };
    assert_eq!(loss(1.0).loss, 0.0);
    let half = loss(0.5);
    let far = cands
        .iter()
        .map(|c| {
            c.iter()
                .zip(&reference)
                .map(|(a, b)| a.distance_m(b))
                .sum::<f64>()
        })
        .fold(0.0, f64::max);
    assert!(
        (half.loss - 0.5 * far).abs() < 1e-9,
        "{} vs {}",
        half.loss,
        far
    );
    let none = max_margin_loss(
        &grid,
        CostSource::Map(&flat),
        &reference,
        &cands,
        Margin::L2,
        None,
    )
    .unwrap();
    assert!((none.loss - far).abs() < 1e-9);
    assert_eq!(none.argmax, half.argmax);
}

#[test]
fn the_residual_source_is_the_clamped_residual_alone() {
    let grid = cpu();
    let n = CostDims::of(&grid).len();
    let mut residual = random_tensor(n, 21, -30.0, 30.0);
    residual[0] = 4000.0;
    let cands = sample_candidates(&ego(5.0, 0.0), 200, 14, &horizon_stamps_s(&grid)).unwrap();
    let clamped: Vec<f32> = residual.iter().map(|r| r.clamp(-1000.0, 1000.0)).collect();
    let (mut a, mut b) = (Vec::new(), Vec::new());
    score_candidates(&grid, CostSource::Residual(&residual), &cands, None, &mut a).unwrap();
    score_candidates(&grid, CostSource::Map(&clamped), &cands, None, &mut b).unwrap();
    assert_eq!(a, b);
    assert_eq!(CostSource::Residual(&residual).at(0), 1000.0);
}

#[test]
fn sampler_rejects_bad_input() {
    let stamps = [0.0, 1.0];
    assert!(matches!(
        sample_candidates(&ego(f64::NAN, 0.0), 10, 1, &stamps),
        Err(PlanError::NonFinite { .. })
    ));
    assert!(sample_candidates(&ego(1.0, f64::INFINITY), 10, 1, &stamps).is_err());
    let bad = SamplerConfig {
        shape_probs: [0.5, 0.5, 0.5],
        ..SamplerConfig::default()
    };
    assert!(matches!(
        Sampler::new(bad),
        Err(PlanError::InvalidConfig {
            field: "shape_probs",
            ..
        })
    ));
    // A reversing ego keeps speed 0, never a negative speed.
    let c = sample_candidates(&ego(-3.0, 0.0), 500, 2, &stamps).unwrap();
    assert!(c.iter().all(|w| w[1].y_m.is_finite()));
}

// ---------------------------------------------------------------- Costs and plan

fn random_tensor(n: usize, seed: u64, lo: f64, hi: f64) -> Vec<f32> {
    let mut r = SplitMix64::new(seed);
    (0..n).map(|_| r.uniform(lo, hi) as f32).collect()
}

#[test]
fn cost_map_is_the_clamped_sum() {
    let grid = cpu();
    let n = CostDims::of(&grid).len();
    let mut residual = random_tensor(n, 1, -50.0, 50.0);
    let logits = random_tensor(n, 2, -6.0, 6.0);
    residual[0] = 5000.0;
    residual[1] = -5000.0;
    let mut out = vec![0.0; n];
    cost_map(&grid, &residual, &logits, &mut out).unwrap();
    assert_eq!(out[0], 1000.0);
    assert_eq!(out[1], -1000.0);
    let x = logits[7];
    let expect = residual[7] + 200.0 / (1.0 + (-x).exp());
    assert!((out[7] - expect).abs() < 1e-4);
    assert!(matches!(
        cost_map(&grid, &residual[..n - 1], &logits, &mut out),
        Err(PlanError::ShapeMismatch {
            what: "residual cost",
            ..
        })
    ));
}

#[test]
fn scoring_matches_a_brute_force_sum_and_both_sources_agree() {
    let grid = cpu();
    let dims = CostDims::of(&grid);
    let n = dims.len();
    let residual = random_tensor(n, 3, -20.0, 20.0);
    let logits = random_tensor(n, 4, -5.0, 5.0);
    let mut map = vec![0.0; n];
    cost_map(&grid, &residual, &logits, &mut map).unwrap();
    let cands = sample_candidates(&ego(9.0, 0.02), 300, 11, &horizon_stamps_s(&grid)).unwrap();
    let mut a = Vec::new();
    let mut b = Vec::new();
    score_candidates(&grid, CostSource::Map(&map), &cands, None, &mut a).unwrap();
    score_candidates(
        &grid,
        CostSource::Heads {
            residual: &residual,
            logits: &logits,
        },
        &cands,
        None,
        &mut b,
    )
    .unwrap();
    assert_eq!(a, b);
    let c = grid.config();
    for (k, cand) in cands.iter().enumerate() {
        let mut sum = 0.0f64;
        for (t, w) in cand.iter().enumerate() {
            let col =
                (((w.x_m - c.x_min_m) / c.cell_m).floor().max(0.0) as usize).min(grid.width - 1);
            let row =
                (((w.y_m - c.y_min_m) / c.cell_m).floor().max(0.0) as usize).min(grid.length - 1);
            sum += f64::from(map[t * dims.cells() + row * grid.width + col]);
        }
        assert!((sum - a[k]).abs() < 1e-9);
    }
    let p = plan(&grid, CostSource::Map(&map), &cands, None, &mut a).unwrap();
    assert!(a.iter().all(|&v| v >= p.cost));
    // Shape mismatches are errors.
    assert!(matches!(
        score_candidates(&grid, CostSource::Map(&map[..10]), &cands, None, &mut a),
        Err(PlanError::ShapeMismatch {
            what: "cost map",
            ..
        })
    ));
    let short = Candidates::new(vec![0.0, 1.0]);
    assert!(score_candidates(&grid, CostSource::Map(&map), &short, None, &mut a).is_err());
}

#[test]
fn waypoints_off_the_grid_read_the_border_cell() {
    let grid = cpu();
    let dims = CostDims::of(&grid);
    assert_eq!(dims.clamped_cell(-100.0, -100.0), 0);
    assert_eq!(dims.clamped_cell(100.0, 100.0), dims.cells() - 1);
    assert_eq!(dims.clamped_cell(100.0, -100.0), grid.width - 1);
    assert_eq!(dims.cell_in_grid(100.0, 0.0), None);
    let cell = grid.cell_of([1.3, 7.9, 0.0]).unwrap();
    assert_eq!(
        dims.clamped_cell(1.3, 7.9),
        cell.row * grid.width + cell.col
    );
}

#[test]
fn argmin_breaks_ties_to_the_lowest_index_and_skips_nan() {
    assert_eq!(argmin(&[3.0, 1.0, 1.0, 2.0]).unwrap().index, 1);
    assert_eq!(argmin(&[f64::NAN, 5.0, 5.0]).unwrap().index, 1);
    assert!(matches!(argmin(&[]), Err(PlanError::NoCandidates)));
    assert!(matches!(
        argmin(&[f64::NAN]),
        Err(PlanError::NoFiniteCost { .. })
    ));
}

#[test]
fn plan_avoids_an_obstacle() {
    // High cost on a block straight ahead at all horizons: the plan must not go there.
    let grid = cpu();
    let dims = CostDims::of(&grid);
    let mut map = vec![0.0f32; dims.len()];
    for t in 0..dims.horizons {
        for row in 0..grid.length {
            for col in 0..grid.width {
                let (x, y) = grid.cell_center_m(col, row);
                if x.abs() < 2.0 && y > 5.0 && y < 40.0 {
                    map[t * dims.cells() + row * grid.width + col] = 1000.0;
                }
            }
        }
    }
    let cands = sample_candidates(&ego(8.0, 0.0), 2000, 3, &horizon_stamps_s(&grid)).unwrap();
    let mut scratch = Vec::new();
    let p = plan(&grid, CostSource::Map(&map), &cands, None, &mut scratch).unwrap();
    assert_eq!(p.cost, 0.0);
    let chosen = cands.get(p.index).unwrap();
    assert!(
        chosen
            .iter()
            .all(|w| !(w.x_m.abs() < 2.0 && w.y_m > 5.0 && w.y_m < 40.0))
    );
}

// ---------------------------------------------------------------- Max-margin loss

/// The loss by its definition, for the oracle and finite differences.
fn loss_oracle(
    grid: &Grid,
    map: &[f32],
    expert: &[Waypoint],
    cands: &Candidates,
    free: Option<&[bool]>,
) -> f64 {
    let dims = CostDims::of(grid);
    let at = |t: usize, w: &Waypoint| f64::from(map[dims.waypoint_index(t, w)]);
    cands
        .iter()
        .map(|c| {
            c.iter()
                .enumerate()
                .map(|(t, w)| {
                    let mut m = w.distance_m(&expert[t]);
                    if let Some(f) = free {
                        let ok = dims
                            .cell_in_grid(w.x_m, w.y_m)
                            .is_some_and(|i| f[t * dims.cells() + i]);
                        if !ok {
                            m += 200.0;
                        }
                    }
                    (at(t, &expert[t]) - at(t, w) + m).max(0.0)
                })
                .sum::<f64>()
        })
        .fold(f64::NEG_INFINITY, f64::max)
}

struct LossCase {
    grid: Grid,
    residual: Vec<f32>,
    logits: Vec<f32>,
    map: Vec<f32>,
    expert: Trajectory,
    cands: Candidates,
    free: Vec<bool>,
}

fn loss_case(seed: u64) -> LossCase {
    let grid = cpu();
    let n = CostDims::of(&grid).len();
    let residual = random_tensor(n, seed, -30.0, 30.0);
    let logits = random_tensor(n, seed + 1, -4.0, 4.0);
    let mut map = vec![0.0; n];
    cost_map(&grid, &residual, &logits, &mut map).unwrap();
    let stamps = horizon_stamps_s(&grid);
    let expert = sample_candidates(&ego(7.0, 0.0), 1, seed + 2, &stamps)
        .unwrap()
        .get(0)
        .unwrap()
        .to_vec();
    let cands = sample_candidates(&ego(7.0, 0.0), 200, seed + 3, &stamps).unwrap();
    let mut r = SplitMix64::new(seed + 4);
    let free = (0..n).map(|_| r.unit() < 0.7).collect();
    LossCase {
        grid,
        residual,
        logits,
        map,
        expert,
        cands,
        free,
    }
}

#[test]
fn loss_matches_the_oracle_for_both_margins() {
    for seed in [10, 20, 30] {
        let c = loss_case(seed);
        let l2 = max_margin_loss(
            &c.grid,
            CostSource::Map(&c.map),
            &c.expert,
            &c.cands,
            Margin::L2,
            None,
        )
        .unwrap();
        let oracle = loss_oracle(&c.grid, &c.map, &c.expert, &c.cands, None);
        assert!((l2.loss - oracle).abs() < 1e-9, "{} vs {oracle}", l2.loss);
        let fg = max_margin_loss(
            &c.grid,
            CostSource::Map(&c.map),
            &c.expert,
            &c.cands,
            Margin::FreespaceGuided(FreeMask::Bool(&c.free)),
            None,
        )
        .unwrap();
        let oracle = loss_oracle(&c.grid, &c.map, &c.expert, &c.cands, Some(&c.free));
        assert!((fg.loss - oracle).abs() < 1e-9);
        assert!(fg.loss >= l2.loss);
        // The i8 ground-truth freespace gives the same result as the bool mask.
        let gt: Vec<i8> = c.free.iter().map(|&f| if f { -1 } else { 1 }).collect();
        let fg8 = max_margin_loss(
            &c.grid,
            CostSource::Map(&c.map),
            &c.expert,
            &c.cands,
            Margin::FreespaceGuided(FreeMask::GtFreespace(&gt)),
            None,
        )
        .unwrap();
        assert_eq!(fg, fg8);
        // Heads and map agree.
        let heads = max_margin_loss(
            &c.grid,
            CostSource::Heads {
                residual: &c.residual,
                logits: &c.logits,
            },
            &c.expert,
            &c.cands,
            Margin::L2,
            None,
        )
        .unwrap();
        assert_eq!(heads, l2);
    }
}

#[test]
fn loss_gradient_matches_finite_differences() {
    let mut checked = 0;
    for seed in [1u64, 2, 3, 4, 5] {
        let c = loss_case(seed * 100);
        let margin_free = FreeMask::Bool(&c.free);
        for margin in [Margin::L2, Margin::FreespaceGuided(margin_free)] {
            let free = match margin {
                Margin::L2 => None,
                Margin::FreespaceGuided(_) => Some(c.free.as_slice()),
            };
            let res = max_margin_loss(
                &c.grid,
                CostSource::Map(&c.map),
                &c.expert,
                &c.cands,
                margin,
                None,
            )
            .unwrap();
            // Away from ties and kinks: the maximiser must be unique by a gap, and no
            // term of it may sit near zero.
            let h = 0.01f32;
            let mut totals: Vec<f64> = Vec::new();
            for cand in c.cands.iter() {
                let mut one = Candidates::new(c.cands.stamps_s().to_vec());
                one.push(cand).unwrap();
                totals.push(loss_oracle(&c.grid, &c.map, &c.expert, &one, free));
            }
            totals.sort_by(|a, b| b.total_cmp(a));
            if totals[0] - totals[1] < 0.5 || res.terms.iter().any(|&t| t > 0.0 && t < 0.5) {
                continue;
            }
            let mut dense = vec![0.0f32; c.map.len()];
            res.accumulate_grad_costs(&c.grid, 1.0, &mut dense).unwrap();
            let mut probe: Vec<usize> = res.expert_cells.clone();
            probe.extend(&res.candidate_cells);
            probe.extend([5, 1234, 99_999]);
            for &i in &probe {
                let mut plus = c.map.clone();
                plus[i] += h;
                let mut minus = c.map.clone();
                minus[i] -= h;
                let fd = (loss_oracle(&c.grid, &plus, &c.expert, &c.cands, free)
                    - loss_oracle(&c.grid, &minus, &c.expert, &c.cands, free))
                    / (2.0 * f64::from(h));
                assert!(
                    (fd - f64::from(dense[i])).abs() < 1e-3,
                    "cell {i}: fd {fd} vs analytic {}",
                    dense[i]
                );
            }
            checked += 1;
        }
    }
    assert!(checked >= 4, "too few well-posed cases: {checked}");
}

#[test]
fn gradient_through_the_heads_matches_finite_differences() {
    let c = loss_case(777);
    let heads = |r: &[f32], x: &[f32]| {
        max_margin_loss(
            &c.grid,
            CostSource::Heads {
                residual: r,
                logits: x,
            },
            &c.expert,
            &c.cands,
            Margin::L2,
            None,
        )
        .unwrap()
    };
    let res = heads(&c.residual, &c.logits);
    assert!(res.loss > 0.0);
    let sparse = res.grad_costs_sparse(0.5);
    let n = c.map.len();
    let (mut gr, mut gx) = (vec![0.0f32; n], vec![0.0f32; n]);
    cost_backward_sparse(&c.grid, &c.residual, &c.logits, &sparse, &mut gr, &mut gx).unwrap();
    // Dense path gives the same.
    let mut dense = vec![0.0f32; n];
    res.accumulate_grad_costs(&c.grid, 0.5, &mut dense).unwrap();
    let (mut gr2, mut gx2) = (vec![0.0f32; n], vec![0.0f32; n]);
    cost_backward_dense(&c.grid, &c.residual, &c.logits, &dense, &mut gr2, &mut gx2).unwrap();
    for i in 0..n {
        assert!((gr[i] - gr2[i]).abs() < 1e-6 && (gx[i] - gx2[i]).abs() < 1e-6);
    }
    let mut checked = 0;
    for &(i, _) in &sparse {
        for (which, base, grad, h) in [(0, &c.residual, &gr, 1e-2f32), (1, &c.logits, &gx, 1e-3)] {
            let mut p = base.clone();
            p[i] += h;
            let mut m = base.clone();
            m[i] -= h;
            let (lp, lm) = if which == 0 {
                (heads(&p, &c.logits), heads(&m, &c.logits))
            } else {
                (heads(&c.residual, &p), heads(&c.residual, &m))
            };
            if lp.argmax != res.argmax || lm.argmax != res.argmax {
                continue;
            }
            let fd = 0.5 * (lp.loss - lm.loss) / (2.0 * f64::from(h));
            let an = f64::from(grad[i]);
            assert!(
                (fd - an).abs() < 2e-2 * an.abs().max(1.0),
                "{which} cell {i}: {fd} vs {an}"
            );
            checked += 1;
        }
    }
    assert!(checked > 0);
    // Inside the clamp the gradient passes; outside it is 0.
    assert_eq!(cell_cost_grad(5000.0, 0.0), (0.0, 0.0));
    let (dr, dx) = cell_cost_grad(0.0, 0.0);
    assert_eq!(dr, 1.0);
    assert!((dx - 50.0).abs() < 1e-6);
}

#[test]
fn loss_rejects_bad_input() {
    let c = loss_case(5);
    let mut bad = c.expert.clone();
    bad[3].x_m = f64::NAN;
    assert!(matches!(
        max_margin_loss(
            &c.grid,
            CostSource::Map(&c.map),
            &bad,
            &c.cands,
            Margin::L2,
            None
        ),
        Err(PlanError::NonFinite { .. })
    ));
    assert!(matches!(
        max_margin_loss(
            &c.grid,
            CostSource::Map(&c.map[1..]),
            &c.expert,
            &c.cands,
            Margin::L2,
            None
        ),
        Err(PlanError::ShapeMismatch { .. })
    ));
    assert!(matches!(
        max_margin_loss(
            &c.grid,
            CostSource::Map(&c.map),
            &c.expert,
            &c.cands,
            Margin::FreespaceGuided(FreeMask::Bool(&c.free[1..])),
            None
        ),
        Err(PlanError::ShapeMismatch {
            what: "freespace mask",
            ..
        })
    ));
}

#[test]
fn expert_among_candidates_on_a_flat_map_gives_zero_loss_gradient_elsewhere() {
    // On a constant map the loss is the largest L2 margin sum; its gradient cancels
    // wherever expert and candidate share a cell (t = 0).
    let grid = cpu();
    let dims = CostDims::of(&grid);
    let map = vec![10.0f32; dims.len()];
    let stamps = horizon_stamps_s(&grid);
    let cands = sample_candidates(&ego(5.0, 0.0), 50, 1, &stamps).unwrap();
    let expert = cands.get(0).unwrap().to_vec();
    let res = max_margin_loss(
        &grid,
        CostSource::Map(&map),
        &expert,
        &cands,
        Margin::L2,
        None,
    )
    .unwrap();
    assert_eq!(res.terms[0], 0.0);
    let mut g = vec![0.0f32; dims.len()];
    res.accumulate_grad_costs(&grid, 1.0, &mut g).unwrap();
    assert!((g.iter().map(|v| f64::from(*v)).sum::<f64>()).abs() < 1e-9);
}

// ---------------------------------------------------------------- Metrics

fn object(x_m: f64, y_m: f64, yaw_rad: f64, width_m: f64, length_m: f64) -> ObjectBox {
    ObjectBox {
        id: "o".into(),
        label: "car".into(),
        frame_from_box: pose_from_xyz_yaw(x_m, y_m, 0.75, yaw_rad),
        size_m: Vector3::new(width_m, length_m, 1.5),
    }
}

/// Straight ahead at 5 m/s: y = 5 t.
fn straight(speed_mps: f64) -> Trajectory {
    (0..7)
        .map(|k| Waypoint::new(0.0, speed_mps * 0.5 * k as f64, 0.0))
        .collect()
}

fn standing() -> Trajectory {
    vec![Waypoint::default(); 7]
}

#[test]
fn a_box_straight_ahead_is_hit_at_two_seconds() {
    let grid = cpu();
    let boxes = vec![vec![object(0.0, 10.0, 0.0, 2.0, 4.0)]; 7];
    let mut m = PlanningMetrics::new(&grid).unwrap();
    let out = m
        .add(&grid, &straight(5.0), &standing(), &boxes)
        .unwrap()
        .unwrap();
    assert_eq!(
        out.point_collision,
        vec![Some(false), Some(true), Some(false)]
    );
    assert_eq!(
        out.box_collision,
        vec![Some(false), Some(true), Some(false)]
    );
    assert_eq!(out.l2_m, vec![5.0, 10.0, 15.0]);
    let r = m.report();
    assert_eq!(r.horizons_s, vec![1.0, 2.0, 3.0]);
    assert_eq!(r.box_collision_pct, vec![Some(0.0), Some(100.0), Some(0.0)]);
    assert_eq!(
        r.point_collision_pct,
        vec![Some(0.0), Some(100.0), Some(0.0)]
    );
    assert_eq!(r.mean.l2_m, Some(10.0));
    let json = serde_json::to_value(&r).unwrap();
    for key in [
        "horizons_s",
        "l2_m",
        "point_collision_pct",
        "box_collision_pct",
    ] {
        assert!(json.get(key).is_some(), "{key}");
    }
    // At 1 s the footprint (y in [3.5, 7.5]) stops short of the box (y from 8): no hit,
    // but at 1.2 s past it would be: a box collision before the point reaches the box.
    let early = Waypoint::new(0.0, 6.0, 0.0);
    assert!(box_collides(&Footprint::EGO, &early, &boxes[0]));
    assert!(!point_collides(&grid, &early, &boxes[0]));
}

#[test]
fn a_box_beside_the_path_is_not_hit() {
    let grid = cpu();
    // 2 m wide box whose near side is at x = 1.0, 0.2 m clear of the footprint's 0.8.
    let boxes = vec![vec![object(2.0, 10.0, 0.0, 2.0, 4.0)]; 7];
    let mut m = PlanningMetrics::new(&grid).unwrap();
    let out = m
        .add(&grid, &straight(5.0), &standing(), &boxes)
        .unwrap()
        .unwrap();
    assert_eq!(out.box_collision, vec![Some(false); 3]);
    assert_eq!(out.point_collision, vec![Some(false); 3]);
    // The same box 0.15 m closer touches the footprint's side.
    let closer = vec![vec![object(1.75, 10.0, 0.0, 2.0, 4.0)]; 7];
    let out = m
        .add(&grid, &straight(5.0), &standing(), &closer)
        .unwrap()
        .unwrap();
    assert_eq!(
        out.box_collision,
        vec![Some(false), Some(true), Some(false)]
    );
    assert_eq!(out.point_collision, vec![Some(false); 3]);
    let r = m.report();
    assert_eq!(r.box_collision_pct, vec![Some(0.0), Some(50.0), Some(0.0)]);
}

#[test]
fn a_plan_grazing_a_box_corner() {
    let grid = cpu();
    // A 2 x 2 box turned 45 degrees: its corner points at the ego's right side.
    let half_diag = 2f64.sqrt();
    let fp = Footprint::EGO;
    let at = Waypoint::new(0.0, 10.0, 0.0);
    let into = object(0.8 + half_diag - 0.05, 10.0, FRAC_PI_4, 2.0, 2.0);
    let clear = object(0.8 + half_diag + 0.05, 10.0, FRAC_PI_4, 2.0, 2.0);
    assert!(box_collides(&fp, &at, std::slice::from_ref(&into)));
    assert!(!box_collides(&fp, &at, std::slice::from_ref(&clear)));
    // The corner is far from the waypoint's cell centre: no point collision.
    assert!(!point_collides(&grid, &at, std::slice::from_ref(&into)));
    // The ego's own front-right corner grazing an axis-aligned box's corner.
    let corner = object(0.8 + 1.0 - 0.03, 12.5 + 1.0 - 0.03, 0.0, 2.0, 2.0);
    let miss = object(0.8 + 1.0 + 0.03, 12.5 + 1.0 - 0.03, 0.0, 2.0, 2.0);
    assert!(box_collides(&fp, &at, std::slice::from_ref(&corner)));
    assert!(!box_collides(&fp, &at, std::slice::from_ref(&miss)));
    // A turned ego: heading +90 degrees (facing -x), its front now reaches x = -2.5.
    let turned = Waypoint::new(0.0, 10.0, std::f64::consts::FRAC_PI_2);
    let left = object(-2.5 - 1.0 + 0.05, 10.0, 0.0, 2.0, 2.0);
    assert!(box_collides(&fp, &turned, std::slice::from_ref(&left)));
    assert!(!box_collides(&fp, &at, std::slice::from_ref(&left)));
}

#[test]
fn expert_collisions_are_excluded_and_nan_is_skipped() {
    let grid = cpu();
    let boxes = vec![vec![object(0.0, 10.0, 0.0, 2.0, 4.0)]; 7];
    let mut m = PlanningMetrics::new(&grid).unwrap();
    // The expert itself drives into the box at 2 s: that horizon is left out.
    let out = m
        .add(&grid, &standing(), &straight(5.0), &boxes)
        .unwrap()
        .unwrap();
    assert_eq!(out.box_collision, vec![Some(false), None, Some(false)]);
    let r = m.report();
    assert_eq!(r.expert_collisions, vec![0, 1, 0]);
    assert_eq!(r.box_collision_pct, vec![Some(0.0), None, Some(0.0)]);
    let mut bad = straight(5.0);
    bad[4].y_m = f64::NAN;
    assert_eq!(m.add(&grid, &bad, &standing(), &boxes).unwrap(), None);
    assert_eq!(m.report().skipped, 1);
    assert_eq!(m.report().samples, 1);
    assert!(matches!(
        m.add(&grid, &bad[..3], &standing(), &boxes),
        Err(PlanError::ShapeMismatch { .. })
    ));
}

#[test]
fn boxes_move_into_the_reference_frame() {
    let world_from_ref = pose_from_xyz_yaw(100.0, 50.0, 1.8, FRAC_PI_4);
    // A box 10 m ahead of the sensor in the world frame.
    let ahead = world_from_ref * nalgebra::Point3::new(0.0, 10.0, -1.0);
    let b = object(ahead.x, ahead.y, 0.3, 2.0, 4.0);
    let r = boxes_in_reference(&world_from_ref, &[b]);
    let t = r[0].frame_from_box.translation.vector;
    assert!((t.x).abs() < 1e-9 && (t.y - 10.0).abs() < 1e-9);
}

fn segments_cross(p: [f64; 2], q: [f64; 2], a: [f64; 2], b: [f64; 2]) -> bool {
    let orient = |u: [f64; 2], v: [f64; 2], w: [f64; 2]| {
        (v[0] - u[0]) * (w[1] - u[1]) - (v[1] - u[1]) * (w[0] - u[0])
    };
    let (d1, d2) = (orient(a, b, p), orient(a, b, q));
    let (d3, d4) = (orient(p, q, a), orient(p, q, b));
    d1 * d2 < 0.0 && d3 * d4 < 0.0
}

proptest! {
    #[test]
    fn separating_axes_match_an_edge_and_containment_oracle(
        x in -6.0f64..6.0, y in -6.0f64..6.0, yaw in -PI..PI, heading in -PI..PI,
        w in 0.3f64..5.0, l in 0.3f64..8.0,
    ) {
        let ego_q = Footprint::EGO.corners(&Waypoint::new(0.0, 0.0, heading));
        let obj = object(x, y, yaw, w, l).footprint_corners();
        let crossing = (0..4).any(|i| (0..4).any(|j| segments_cross(
            ego_q[i], ego_q[(i + 1) % 4], obj[j], obj[(j + 1) % 4])));
        let inside = ego_q.iter().any(|p| quad_contains(&obj, p[0], p[1]))
            || obj.iter().any(|p| quad_contains(&ego_q, p[0], p[1]));
        prop_assert_eq!(quads_overlap(&ego_q, &obj), crossing || inside);
    }
}

// ---------------------------------------------------------------- Bank

fn bank_items(n: usize) -> Vec<(EgoState, Trajectory)> {
    let mut r = SplitMix64::new(3);
    (0..n)
        .map(|i| {
            let speed = if i % 2 == 0 { 5.3 } else { 12.4 };
            let k = if i % 3 == 0 { 0.0 } else { 0.02 };
            let mut t = straight(speed);
            t[6].x_m += r.unit();
            (ego(speed, k), t)
        })
        .collect()
}

#[test]
fn bank_builds_saves_loads_and_serves_the_nearest_bucket() {
    let mut items = bank_items(2400);
    items.push((ego(f64::NAN, 0.0), straight(1.0)));
    items.push((ego(1.0, 0.0), straight(1.0)[..3].to_vec()));
    let mut nan = straight(2.0);
    nan[2].heading_rad = f64::NAN;
    items.push((ego(1.0, 0.0), nan));
    let bank = build_bank(items);
    assert_eq!(bank.skipped, 3);
    assert_eq!(bank.len(), 2400);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bank.json");
    bank.save(&path).unwrap();
    let back = Bank::load(&path).unwrap();
    // serde_json parses floats to within 1 ulp (exact only with its float_roundtrip
    // feature, which would change every crate of the workspace).
    assert_eq!(back.config, bank.config);
    assert_eq!(back.buckets.len(), bank.buckets.len());
    for (a, b) in back.buckets.iter().zip(&bank.buckets) {
        assert_eq!((a.speed_bin, a.yaw_rate_bin), (b.speed_bin, b.yaw_rate_bin));
        for (ta, tb) in a.trajectories.iter().zip(&b.trajectories) {
            for (wa, wb) in ta.iter().zip(tb) {
                assert!(
                    wa.distance_m(wb) < 1e-12 && (wa.heading_rad - wb.heading_rad).abs() < 1e-12
                );
            }
        }
    }
    // Buckets: (5, 0) 400, (5, 2) 800, (12, 0) 400, (12, 4) 800 members.
    let b = back.nearest_bucket(&ego(5.0, 0.0)).unwrap();
    assert_eq!((b.speed_bin, b.yaw_rate_bin), (5, 0));
    let b = back.nearest_bucket(&ego(14.0, 0.02)).unwrap();
    assert_eq!((b.speed_bin, b.yaw_rate_bin), (12, 4));
    let c = back.candidates(&ego(5.0, 0.0), 1).unwrap();
    assert_eq!(c.len(), 200);
    assert_eq!(c.stamps(), 7);
    assert!(c.iter().all(|t| (t[6].y_m - 15.9).abs() < 1e-9));
    // Distinct members (drawn without replacement).
    let mut xs: Vec<f64> = c.iter().map(|t| t[6].x_m).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    assert_eq!(xs.len(), 200);
    assert_eq!(back.candidates(&ego(5.0, 0.0), 1).unwrap(), c);
    // A bucket under 200 members is never used.
    let small = build_bank(bank_items(300));
    assert!(matches!(
        small.nearest_bucket(&ego(5.0, 0.0)),
        Err(PlanError::NoBucket {
            min_members: 200,
            ..
        })
    ));
    // A broken file is an error, not a panic.
    std::fs::write(&path, b"{\"version\": 1").unwrap();
    assert!(matches!(Bank::load(&path), Err(PlanError::Json { .. })));
    assert!(matches!(
        Bank::load(&dir.path().join("missing.json")),
        Err(PlanError::Io { .. })
    ));
}

// ---------------------------------------------------------------- Simulator

#[test]
fn ego_state_and_expert_trajectories_from_the_simulator() {
    use occ_sim::{Scenario, SimConfig, World};
    let mut config = SimConfig::new(Scenario::Urban, 3, 40.0);
    config.lidar.beams = 1;
    config.lidar.azimuth_steps = 4;
    let mut world = World::new(&config).unwrap();
    let mut poses = Vec::new();
    let mut speeds = Vec::new();
    while let Some(s) = world.next_sweep() {
        poses.push((s.time_ns, s.world_from_sensor));
        speeds.push(s.ego_speed_mps);
    }
    let at = |t: i64| poses.iter().find(|(pt, _)| *pt == t).map(|(_, p)| *p);
    let period = poses[1].0 - poses[0].0;
    let horizons: Vec<i64> = (0..7).map(|k| k * 5 * period).collect();
    let mut items = Vec::new();
    let mut worst = 0.0f64;
    let mut turning = 0;
    for i in 2..poses.len() {
        let t = poses[i].0;
        let state = ego_state_at(at, t, period).unwrap();
        // The sensor sits ahead of the rear axle, so in turns its speed is a little
        // higher than the vehicle's; the finite difference also lags acceleration.
        worst = worst.max((state.speed_mps - speeds[i]).abs());
        if state.curvature_per_m < -0.05 {
            turning += 1;
        }
        if speeds[i] < 0.05 {
            assert_eq!(state.curvature_per_m, 0.0);
        }
        match expert_trajectory(at, t, &horizons) {
            Ok(traj) => {
                assert_eq!(traj[0], Waypoint::default());
                // Forward progress matches the speed to first order.
                assert!(traj[2].y_m > -0.1);
                items.push((state, traj));
            }
            Err(PlanError::MissingPose { .. }) => {
                // Past the end of the log.
                assert!(i + 30 >= poses.len());
            }
            Err(e) => panic!("{e}"),
        }
    }
    assert!(worst < 0.3, "speed error {worst}");
    assert!(
        turning > 10,
        "the urban ego turns right at the intersection: {turning}"
    );
    let bank = build_bank(items);
    assert!(bank.len() > 150);
    assert_eq!(bank.skipped, 0);
}

#[test]
fn bench_runs_and_reports_its_keys() {
    let r = bench::run(&cpu(), 200, 3, false).unwrap();
    assert_eq!(r.bench, "plan");
    assert_eq!(r.occupancy_read, "cell");
    let f = bench::run(&cpu(), 200, 3, true).unwrap();
    assert_eq!(f.occupancy_read, "footprint");
    assert!(f.score_ms_p50 > 0.0);
    assert_eq!(r.threads, 1);
    assert!(r.ms_per_frame_p50 > 0.0 && r.candidates_per_s > 0.0);
    let json = serde_json::to_value(&r).unwrap();
    assert!(json.get("ms_per_frame_p50").is_some());
}

// ---------------------------------------------------------------- Footprint reach

/// The reach of the cpu grid's footprint (the simulated 1.9 x 4.0 m car).
fn cpu_reach() -> (Grid, CostDims, FootprintReach) {
    let g = cpu();
    let reach = FootprintReach::new(&g, &Footprint::of_grid(&g)).unwrap();
    (g.clone(), CostDims::of(&g), reach)
}

#[test]
fn the_footprint_is_covered_by_squares_along_its_centre_line() {
    let (_, _, reach) = cpu_reach();
    // 4.0 m long, 1.9 m wide: ceil(4.0 / 1.9) = 3 points, 0.95 m from either end, 1.05 m
    // apart; squares of half side round(0.95 / 0.4) = 2 cells.
    let ys: Vec<f64> = reach.points_m().iter().map(|p| p[1]).collect();
    for (y, want) in ys.iter().zip([-0.55, 0.5, 1.55]) {
        assert!((y - want).abs() < 1e-12, "{ys:?}");
    }
    assert_eq!(ys.len(), 3);
    assert!(reach.points_m().iter().all(|p| p[0] == 0.0));
    assert_eq!(reach.radius_cells(), 2);
    // The cells whose centre lies inside x in [-0.95, 0.95], y in [-1.5, 2.5]: centres at
    // odd multiples of 0.2 m, so 4 columns (-0.6 ... 0.6) by 10 rows (-1.4 ... 2.2).
    assert_eq!(reach.ego_cells(), 40);
    let bad = Footprint {
        width_m: 0.0,
        ..Footprint::of_grid(&cpu())
    };
    assert!(FootprintReach::new(&cpu(), &bad).is_err());
    let long = Footprint {
        width_m: 0.1,
        ..Footprint::of_grid(&cpu())
    };
    assert!(FootprintReach::new(&cpu(), &long).is_err());
}

#[test]
fn dilation_is_the_brute_force_window_maximum_with_the_ego_left_out() {
    let (g, dims, reach) = cpu_reach();
    let mut rng = SplitMix64::new(7);
    let logits: Vec<f32> = (0..dims.len())
        .map(|_| rng.uniform(-4.0, 4.0) as f32)
        .collect();
    let (mut scratch, mut out) = (Vec::new(), Vec::new());
    reach
        .dilate(&dims, &logits, &mut scratch, &mut out)
        .unwrap();
    let footprint = Footprint::of_grid(&g).corners(&Waypoint::new(0.0, 0.0, 0.0));
    let k = reach.radius_cells() as i64;
    let (w, l) = (dims.width as i64, dims.length as i64);
    for i in (0..dims.len()).step_by(97) {
        let t = i / dims.cells();
        let (row, col) = (
            ((i % dims.cells()) as i64) / w,
            ((i % dims.cells()) as i64) % w,
        );
        let mut want = f32::NEG_INFINITY;
        for r in (row - k).max(0)..=(row + k).min(l - 1) {
            for c in (col - k).max(0)..=(col + k).min(w - 1) {
                let (x, y) = g.cell_center_m(c as usize, r as usize);
                if !quad_contains(&footprint, x, y) {
                    let j = t * dims.cells() + (r * w + c) as usize;
                    want = want.max(logits[j]);
                }
            }
        }
        assert_eq!(out[i], want, "cell {i}");
    }
    // A NaN spreads over its square, and only there.
    let mut with_nan = logits.clone();
    let centre = 3 * dims.cells() + 100 * dims.width + 20;
    with_nan[centre] = f32::NAN;
    reach
        .dilate(&dims, &with_nan, &mut scratch, &mut out)
        .unwrap();
    assert!(out[centre + 2 * dims.width + 2].is_nan());
    assert!(!out[centre + 3 * dims.width].is_nan());
    assert!(!out[centre + 3].is_nan());
    assert!(
        reach
            .dilate(&dims, &logits[1..], &mut scratch, &mut out)
            .is_err()
    );
}

#[test]
fn the_footprint_cost_sees_an_obstacle_beside_the_waypoints() {
    let (g, dims, reach) = cpu_reach();
    // A stopped car 1.0 m to the right of the straight path, 10 m ahead: no waypoint cell
    // of the straight line touches it, the footprint (0.95 m to either side) does.
    let mut logits = vec![-8.0f32; dims.len()];
    let residual = vec![0.0f32; dims.len()];
    for t in 0..dims.horizons {
        for y in [9.8, 10.2, 10.6] {
            let cell = dims.clamped_cell(1.0, y);
            logits[t * dims.cells() + cell] = 8.0;
        }
    }
    let stamps = horizon_stamps_s(&g);
    let mut cands = Candidates::new(stamps.clone());
    let straight: Vec<Waypoint> = stamps
        .iter()
        .map(|&s| Waypoint::new(0.0, 10.0 * s / 3.0, 0.0))
        .collect();
    // Through y = 10 m at t = 3 s (3.33 m/s); and the same line 2.5 m to the left.
    let left: Vec<Waypoint> = straight
        .iter()
        .map(|w| Waypoint::new(w.x_m - 2.5, w.y_m, 0.0))
        .collect();
    cands.push(&straight).unwrap();
    cands.push(&left).unwrap();
    let cell_source = CostSource::Heads {
        residual: &residual,
        logits: &logits,
    };
    let (mut scratch, mut dilated) = (Vec::new(), Vec::new());
    reach
        .dilate(&dims, &logits, &mut scratch, &mut dilated)
        .unwrap();
    let foot = CostSource::Footprint {
        residual: &residual,
        dilated: &dilated,
        reach: &reach,
    };
    let mut costs = Vec::new();
    let by_cell = plan(&g, cell_source, &cands, None, &mut costs).unwrap();
    assert_eq!(
        by_cell.index, 0,
        "one cell per waypoint sees nothing: {costs:?}"
    );
    assert!((costs[0] - costs[1]).abs() < 1e-9);
    let by_foot = plan(&g, foot, &cands, None, &mut costs).unwrap();
    assert_eq!(by_foot.index, 1, "the footprint sees the car: {costs:?}");
    assert!(costs[0] > costs[1] + 100.0, "{costs:?}");
    // The expert's cost and the loss read the footprint too.
    let straight_cost = trajectory_cost(&g, foot, &straight).unwrap();
    assert!((straight_cost - costs[0]).abs() < 1e-6);
    // A waypoint turned by 90 degrees reads along x, not along y.
    let turned = Waypoint::new(0.0, 10.2, FRAC_PI_4 * 2.0);
    let t = dims.horizons - 1;
    assert!(reach.read(&dims, &dilated, t, &turned) > 7.0);
    let far = Waypoint::new(-2.0, 10.2, FRAC_PI_4 * 2.0);
    assert!(reach.read(&dims, &dilated, t, &far) < -7.0);
    assert!(
        reach.read(&dims, &dilated, t, &Waypoint::new(-3.0, 10.2, 0.0)) < -7.0,
        "2 m to the left of the car, heading straight"
    );
}
