//! Unit tests of the scorer's core (no shared memory).

use occ_geom::{Grid, Pose, Profile, pose_from_xyz_yaw};
use occ_plan::{
    Bank, BankConfig, EgoState, PlanError, Trajectory, Waypoint, build_bank_with, horizon_stamps_s,
};

use crate::{
    CandidateSource, EgoSource, MAX_POSE_SPAN_NS, POSE_HISTORY, Scorer, ScorerConfig, ScorerError,
    frame_seed,
};

const PERIOD_NS: i64 = 100_000_000;
const SPEED_MPS: f64 = 8.0;
const WORLD_YAW_RAD: f64 = 0.3;

fn grid() -> Grid {
    Grid::profile(Profile::Cpu)
}

/// The ego at sweep `k` (10 Hz), driving straight at 8 m/s with world yaw 0.3 rad
/// (forward is `(-sin h, cos h)` in the world).
fn pose_at(k: u64) -> (i64, Pose) {
    let t_ns = 1_000_000_000 + k as i64 * PERIOD_NS;
    let s = SPEED_MPS * k as f64 * 0.1;
    let p = pose_from_xyz_yaw(
        100.0 - WORLD_YAW_RAD.sin() * s,
        -50.0 + WORLD_YAW_RAD.cos() * s,
        1.8,
        WORLD_YAW_RAD,
    );
    (t_ns, p)
}

fn scorer_with_poses(config: ScorerConfig, sweeps: std::ops::Range<u64>) -> Scorer {
    let mut s = Scorer::new(grid(), config).unwrap();
    for k in sweeps {
        let (t, p) = pose_at(k);
        s.push_pose(k, t, p).unwrap();
    }
    s
}

/// A forecast `[2, T, L, W]` from `(logit, residual)` of (horizon, cell centre x, y).
fn forecast(grid: &Grid, f: impl Fn(usize, f64, f64) -> (f32, f32)) -> Vec<f32> {
    let cells = grid.horizons() * grid.length * grid.width;
    let mut out = vec![0.0f32; 2 * cells];
    let (logits, residual) = out.split_at_mut(cells);
    let mut i = 0;
    for t in 0..grid.horizons() {
        for row in 0..grid.length {
            for col in 0..grid.width {
                let (x, y) = grid.cell_center_m(col, row);
                let (l, r) = f(t, x, y);
                logits[i] = l;
                residual[i] = r;
                i += 1;
            }
        }
    }
    out
}

/// The centre of the cell a waypoint lands in (clamped to the grid, as occ-plan reads it).
fn cell_centre(grid: &Grid, w: &Waypoint) -> (f64, f64) {
    let c = grid.config();
    let col = (((w.x_m - c.x_min_m) / c.cell_m).floor().max(0.0) as usize).min(grid.width - 1);
    let row = (((w.y_m - c.y_min_m) / c.cell_m).floor().max(0.0) as usize).min(grid.length - 1);
    grid.cell_center_m(col, row)
}

/// Free everywhere, with a residual that rewards progress ahead (`-y` per waypoint).
fn open_road(_t: usize, _x: f64, y: f64) -> (f32, f32) {
    (-10.0, -y as f32)
}

#[test]
fn a_wall_ahead_makes_the_plan_stop_short() {
    let g = grid();
    let mut s = scorer_with_poses(ScorerConfig::default(), 0..3);
    let open = s.plan(&forecast(&g, open_road), 2).unwrap();
    let last = open.waypoints.last().unwrap();
    assert!(last.y_m > 20.0, "open road: {:?}", open.waypoints);
    assert_eq!(open.ego.source, EgoSource::Poses { poses: 3 });

    // occupied from 6 m ahead onwards, at every horizon
    let wall = forecast(&g, |t, x, y| {
        if y >= 6.0 {
            (10.0, open_road(t, x, y).1)
        } else {
            open_road(t, x, y)
        }
    });
    let stopped = s.plan(&wall, 2).unwrap();
    for w in &stopped.waypoints {
        assert!(cell_centre(&g, w).1 < 6.0, "{:?}", stopped.waypoints);
    }
    assert!(stopped.cost < 0.0, "no occupied cell: {}", stopped.cost);
    assert!(stopped.waypoints.last().unwrap().y_m < last.y_m);
    // the first waypoint is the present: the origin of the reference frame
    assert_eq!(stopped.waypoints[0], Waypoint::new(0.0, 0.0, 0.0));
}

#[test]
fn an_obstacle_in_the_lane_is_avoided() {
    let g = grid();
    let blocked = |x: f64, y: f64| (-2.0..=2.0).contains(&x) && y >= 10.0;
    let f = forecast(&g, |t, x, y| {
        let (l, r) = open_road(t, x, y);
        (if blocked(x, y) { 10.0 } else { l }, r)
    });
    let mut s = scorer_with_poses(ScorerConfig::default(), 0..3);
    let plan = s.plan(&f, 2).unwrap();
    for w in &plan.waypoints {
        let (x, y) = cell_centre(&g, w);
        assert!(
            !blocked(x, y),
            "waypoint {w:?} in the obstacle: {:?}",
            plan.waypoints
        );
    }
    assert!(plan.cost < 0.0);
}

#[test]
fn same_inputs_give_identical_plans() {
    let g = grid();
    let f = forecast(&g, |t, x, y| {
        (
            ((x * 0.3).sin() * (y * 0.2).cos() * 4.0) as f32,
            (t as f64 - y * 0.5) as f32,
        )
    });
    let mut a = scorer_with_poses(ScorerConfig::default(), 0..3);
    let mut b = scorer_with_poses(ScorerConfig::default(), 0..3);
    let pa = a.plan(&f, 2).unwrap();
    let pb = b.plan(&f, 2).unwrap();
    assert_eq!(pa, pb);
    assert_eq!(pa.to_f32(), pb.to_f32());
    // and again on the same scorer
    assert_eq!(a.plan(&f, 2).unwrap(), pa);
    assert_eq!(pa.candidates, crate::DEFAULT_CANDIDATES);
    // frames draw with their own seeds
    assert_ne!(frame_seed(0, 1), frame_seed(0, 2));
    assert_ne!(frame_seed(0, 1), frame_seed(1, 1));
}

#[test]
fn nan_cells_are_never_chosen_and_an_all_nan_forecast_is_refused() {
    let g = grid();
    // NaN in a band at the last horizon: the candidates ending there are NaN
    let f = forecast(&g, |t, x, y| {
        if t == 6 && (0.0..8.0).contains(&y) {
            (f32::NAN, 0.0)
        } else {
            open_road(t, x, y)
        }
    });
    let mut s = scorer_with_poses(ScorerConfig::default(), 0..3);
    let plan = s.plan(&f, 2).unwrap();
    assert!(plan.nan_candidates > 0, "{plan:?}");
    assert!(plan.cost.is_finite());
    let (_, y) = cell_centre(&g, plan.waypoints.last().unwrap());
    assert!(!(0.0..8.0).contains(&y));

    let all_nan = forecast(&g, |_, _, _| (f32::NAN, 0.0));
    match s.plan(&all_nan, 2) {
        Err(ScorerError::Plan(PlanError::NoFiniteCost { candidates })) => {
            assert_eq!(candidates, crate::DEFAULT_CANDIDATES);
        }
        other => panic!("expected NoFiniteCost, got {other:?}"),
    }
    // infinities saturate instead
    let inf = forecast(&g, |_, _, _| (f32::INFINITY, f32::NEG_INFINITY));
    assert!(s.plan(&inf, 2).unwrap().cost.is_finite());
}

#[test]
fn a_forecast_of_the_wrong_length_names_both_lengths() {
    let mut s = scorer_with_poses(ScorerConfig::default(), 0..3);
    let expected = s.forecast_len();
    assert_eq!(expected, 2 * 7 * 256 * 160);
    let err = s.plan(&vec![0.0; 1234], 2).unwrap_err();
    assert!(matches!(err, ScorerError::ForecastLength { got: 1234, .. }));
    let text = err.to_string();
    assert!(
        text.contains("1234") && text.contains(&expected.to_string()),
        "{text}"
    );
    assert!(text.contains("[2, 7, 256, 160]"), "{text}");
}

#[test]
fn ego_state_from_the_pose_history_and_its_fallbacks() {
    // no pose, then one: stationary
    let mut s = Scorer::new(grid(), ScorerConfig::default()).unwrap();
    let e = s.ego_state(0);
    assert_eq!(e.source, EgoSource::Stationary);
    assert!(e.present_pose_missing);
    let (t, p) = pose_at(0);
    s.push_pose(0, t, p).unwrap();
    let e = s.ego_state(0);
    assert_eq!(e.source, EgoSource::Stationary);
    assert_eq!(e.state, EgoState::default());
    assert!(!e.present_pose_missing);
    // the first frame still gets a plan
    let f = forecast(&grid(), open_road);
    assert_eq!(s.plan(&f, 0).unwrap().waypoints.len(), 7);

    // two poses: first-order difference; three: second order
    let (t, p) = pose_at(1);
    s.push_pose(1, t, p).unwrap();
    let e = s.ego_state(1);
    assert_eq!(e.source, EgoSource::Poses { poses: 2 });
    assert!((e.state.speed_mps - SPEED_MPS).abs() < 1e-6, "{e:?}");
    let (t, p) = pose_at(2);
    s.push_pose(2, t, p).unwrap();
    let e = s.ego_state(2);
    assert_eq!(e.source, EgoSource::Poses { poses: 3 });
    assert!((e.state.speed_mps - SPEED_MPS).abs() < 1e-6, "{e:?}");
    assert!(e.state.curvature_per_m.abs() < 1e-9);
    // an older sweep is estimated at its own pose
    assert_eq!(s.ego_state(1).source, EgoSource::Poses { poses: 2 });

    // the forecast's sweep has no pose yet: the latest before it stands in
    let e = s.ego_state(5);
    assert!(e.present_pose_missing);
    assert_eq!(e.source, EgoSource::Poses { poses: 3 });
}

#[test]
fn poses_are_checked_bounded_and_reset_on_a_restarted_source() {
    let mut s = Scorer::new(grid(), ScorerConfig::default()).unwrap();
    let mut bad = pose_at(0).1;
    bad.translation.vector.y = f64::NAN;
    assert!(matches!(
        s.push_pose(0, 0, bad),
        Err(ScorerError::NonFinitePose { sweep_id: 0 })
    ));
    assert_eq!(s.poses(), 0);
    for k in 0..20 {
        let (t, p) = pose_at(k);
        s.push_pose(k, t, p).unwrap();
    }
    assert_eq!(s.poses(), POSE_HISTORY);
    // the source restarts at sweep 0
    let (t, p) = pose_at(0);
    s.push_pose(0, t, p).unwrap();
    assert_eq!(s.poses(), 1);
    assert_eq!(s.ego_state(0).source, EgoSource::Stationary);

    // a gap longer than MAX_POSE_SPAN_NS: the pose before it is not used
    let mut s = Scorer::new(grid(), ScorerConfig::default()).unwrap();
    let (t0, p0) = pose_at(0);
    s.push_pose(0, t0, p0).unwrap();
    let (_, p1) = pose_at(1);
    s.push_pose(1, t0 + MAX_POSE_SPAN_NS + 1, p1).unwrap();
    assert_eq!(s.ego_state(1).source, EgoSource::Stationary);
}

fn straight(speed_mps: f64) -> Trajectory {
    horizon_stamps_s(&grid())
        .iter()
        .map(|&t| Waypoint::new(0.0, speed_mps * t, 0.0))
        .collect()
}

#[test]
fn bank_candidates_are_used_and_checked() {
    let config = BankConfig {
        min_members: 4,
        per_query: 4,
        ..BankConfig::default()
    };
    let ego = EgoState {
        speed_mps: SPEED_MPS,
        curvature_per_m: 0.0,
    };
    let members: Vec<Trajectory> = (0..6).map(|k| straight(2.0 + k as f64)).collect();
    let bank = build_bank_with(config.clone(), members.iter().map(|t| (ego, t.clone())));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bank.json");
    bank.save(&path).unwrap();
    let bank = Bank::load(&path).unwrap();
    let config_with = |bank: Bank| ScorerConfig {
        candidates: CandidateSource::Bank(Box::new(bank)),
        seed: 3,
    };
    let mut s = scorer_with_poses(config_with(bank.clone()), 0..3);
    let plan = s.plan(&forecast(&grid(), open_road), 2).unwrap();
    assert_eq!(plan.candidates, 4);
    assert!(members.contains(&plan.waypoints), "{:?}", plan.waypoints);

    // stamps other than the grid's horizons
    let mut other = bank.clone();
    other.config.stamps_s.pop();
    assert!(matches!(
        Scorer::new(grid(), config_with(other)),
        Err(ScorerError::Config {
            field: "--bank",
            ..
        })
    ));
    // no bucket large enough
    let mut thin = bank;
    thin.config.min_members = 100;
    thin.config.per_query = 100;
    let err = Scorer::new(grid(), config_with(thin)).unwrap_err();
    assert!(err.to_string().contains("bucket"), "{err}");
}

#[test]
fn plan_rows_and_bad_configurations() {
    let mut s = scorer_with_poses(ScorerConfig::default(), 0..3);
    let plan = s.plan(&forecast(&grid(), open_road), 2).unwrap();
    let mut out = vec![0.0f32; s.plan_len()];
    plan.write_f32(&mut out).unwrap();
    assert_eq!(out, plan.to_f32());
    let w = plan.waypoints[3];
    assert_eq!(
        &out[9..12],
        &[w.x_m as f32, w.y_m as f32, w.heading_rad as f32]
    );
    let err = plan.write_f32(&mut [0.0; 5]).unwrap_err();
    assert!(err.to_string().contains("21") && err.to_string().contains('5'));

    let zero = ScorerConfig {
        candidates: CandidateSource::Sampler { count: 0 },
        seed: 0,
    };
    assert!(matches!(
        Scorer::new(grid(), zero),
        Err(ScorerError::Config {
            field: "--candidates",
            ..
        })
    ));
}
