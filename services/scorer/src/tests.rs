//! Unit tests of the scorer's core (no shared memory).

use occ_geom::{Grid, Pose, Profile, pose_from_xyz_yaw};
use occ_plan::{
    Bank, BankConfig, EgoState, PlanError, Trajectory, Waypoint, build_bank_with, horizon_stamps_s,
};

use crate::{
    CandidateSource, EgoSource, MAX_POSE_SPAN_NS, POSE_HISTORY, PlanCost, Scorer, ScorerConfig,
    ScorerError, frame_seed,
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
    // the cost is the map's plus the prior's: the map's part touches no occupied cell
    let prior = occ_plan::Prior {
        reference: &stopped.prior,
        weight_per_m: occ_plan::PRIOR_WEIGHT_PER_M,
    };
    let map_cost = stopped.cost - prior.trajectory(&stopped.waypoints);
    assert!(map_cost < 0.0, "an occupied cell: {map_cost}");
    assert!(stopped.waypoints.last().unwrap().y_m < last.y_m);
    // the first waypoint is the present: the origin of the reference frame
    assert_eq!(stopped.waypoints[0], Waypoint::new(0.0, 0.0, 0.0));
}

#[test]
fn an_obstacle_in_the_lane_is_avoided() {
    let g = grid();
    // a car's width straight ahead, from 10 m on
    let blocked = |x: f64, y: f64| (-1.0..=1.0).contains(&x) && y >= 10.0;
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
    // the map's part of the cost (without the prior's) touches no occupied cell
    let prior = occ_plan::Prior {
        reference: &plan.prior,
        weight_per_m: occ_plan::PRIOR_WEIGHT_PER_M,
    };
    assert!(plan.cost - prior.trajectory(&plan.waypoints) < 0.0);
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
        ..EgoState::default()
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
        ..ScorerConfig::default()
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
        ..ScorerConfig::default()
    };
    assert!(matches!(
        Scorer::new(grid(), zero),
        Err(ScorerError::Config {
            field: "--candidates",
            ..
        })
    ));
}

/// Training: the expert trajectory and the max-margin loss's gradient w.r.t. the residual.
mod grad {
    use occ_geom::GridConfig;
    use occ_plan::{Candidates, SplitMix64};

    use super::*;
    use crate::{Expert, NoExpert, train_pose_history};

    /// The cpu profile's longest horizon in sweeps (3 s at 10 Hz).
    const LONGEST: u64 = 30;

    fn train_scorer(grid: Grid) -> Scorer {
        let config = ScorerConfig {
            candidates: CandidateSource::Sampler { count: 300 },
            pose_history: train_pose_history(&grid, LONGEST as usize),
            ..ScorerConfig::default()
        };
        Scorer::new(grid, config).unwrap()
    }

    fn with_poses(mut s: Scorer, sweeps: impl IntoIterator<Item = u64>) -> Scorer {
        for k in sweeps {
            let (t, p) = pose_at(k);
            s.push_pose(k, t, p).unwrap();
        }
        s
    }

    fn ready(s: &Scorer, sweep_id: u64) -> Trajectory {
        match s.expert(sweep_id) {
            Expert::Ready(t) => t,
            other => panic!("expert of {sweep_id}: {other:?}"),
        }
    }

    #[test]
    fn the_expert_is_the_logged_future_in_the_present_frame() {
        let g = grid();
        assert_eq!(train_pose_history(&g, 30), POSE_HISTORY + 30);
        assert_eq!(train_pose_history(&g, 10), POSE_HISTORY + 30);
        assert_eq!(train_pose_history(&g, 40), POSE_HISTORY + 40);
        let s = with_poses(train_scorer(g.clone()), 0..=LONGEST + 2);
        let expert = ready(&s, 2);
        assert_eq!(expert.len(), g.horizons());
        // straight ahead (+y) at 8 m/s: 4 m per 0.5 s horizon, heading 0
        for (k, w) in expert.iter().enumerate() {
            assert!(w.x_m.abs() < 1e-9, "{w:?}");
            assert!((w.y_m - 4.0 * k as f64).abs() < 1e-9, "{w:?}");
            assert!(w.heading_rad.abs() < 1e-9, "{w:?}");
        }
        // the future of sweep 3 reaches sweep 33, which has not come yet
        assert_eq!(s.expert(3), Expert::Waiting { needed: 33 });
        let mut s = s;
        s.set_end_of_log(LONGEST + 2);
        assert_eq!(
            s.expert(3),
            Expert::Impossible(NoExpert::PastEndOfLog {
                needed: 33,
                last: 32
            })
        );
        // the mark is forgotten with the history (a restarted source)
        let (t, p) = pose_at(0);
        s.push_pose(0, t, p).unwrap();
        assert_eq!(s.expert(0), Expert::Waiting { needed: 5 });
    }

    #[test]
    fn gaps_mistimed_and_evicted_poses_mean_no_expert() {
        // sweep 25 is missing while later ones are held
        let s = with_poses(train_scorer(grid()), (0..=LONGEST).filter(|&k| k != 25));
        assert_eq!(
            s.expert(0),
            Expert::Impossible(NoExpert::Gap { needed: 25 })
        );
        // missing before the END_OF_LOG sweep, even with nothing later held
        let mut s = with_poses(train_scorer(grid()), (0..=LONGEST).filter(|&k| k != 30));
        assert_eq!(s.expert(0), Expert::Waiting { needed: 30 });
        s.set_end_of_log(29);
        assert_eq!(
            s.expert(0),
            Expert::Impossible(NoExpert::PastEndOfLog {
                needed: 30,
                last: 29
            })
        );
        s.set_end_of_log(31);
        assert_eq!(
            s.expert(0),
            Expert::Impossible(NoExpert::Gap { needed: 30 })
        );
        // the log skipped time without a gap in the ids: sweep 30 is 60 ms late
        let mut s = with_poses(train_scorer(grid()), 0..LONGEST);
        let (t, p) = pose_at(LONGEST);
        s.push_pose(LONGEST, t + 60_000_000, p).unwrap();
        assert!(
            matches!(
                s.expert(0),
                Expert::Impossible(NoExpert::TimeMismatch {
                    sweep_id: 30,
                    after_ns: 3_060_000_000,
                    horizon_ns: 3_000_000_000
                })
            ),
            "{:?}",
            s.expert(0)
        );
        // outside train mode the history (8 poses) cannot hold 3 s: the present is evicted
        let s = scorer_with_poses(ScorerConfig::default(), 0..LONGEST + 1);
        assert_eq!(s.expert(0), Expert::Impossible(NoExpert::Gap { needed: 0 }));
        // a history too short for the ego state is refused
        let short = ScorerConfig {
            pose_history: 2,
            ..ScorerConfig::default()
        };
        assert!(matches!(
            Scorer::new(grid(), short),
            Err(ScorerError::Config { .. })
        ));
    }

    /// A forecast whose residual is `expert_residual` at the expert's cells and 0 elsewhere,
    /// logits -10 (free) everywhere.
    fn forecast_marking(g: &Grid, expert: &[Waypoint], expert_residual: f32) -> Vec<f32> {
        let cells = g.horizons() * g.length * g.width;
        let mut f = vec![0.0f32; 2 * cells];
        let (logits, residual) = f.split_at_mut(cells);
        logits.fill(-10.0);
        for (t, w) in expert.iter().enumerate() {
            residual[t * g.length * g.width + cell_index(g, w)] = expert_residual;
        }
        f
    }

    fn cell_index(g: &Grid, w: &Waypoint) -> usize {
        let c = g.config();
        let col = (((w.x_m - c.x_min_m) / c.cell_m).floor() as usize).min(g.width - 1);
        let row = (((w.y_m - c.y_min_m) / c.cell_m).floor() as usize).min(g.length - 1);
        row * g.width + col
    }

    #[test]
    fn the_loss_is_small_when_the_expert_is_cheapest_and_positive_otherwise() {
        let g = grid();
        let mut s = with_poses(train_scorer(g.clone()), 0..=LONGEST + 2);
        let expert = ready(&s, 2);
        let cells = g.horizons() * g.length * g.width;
        let mut grad = vec![f32::NAN; cells];

        // the expert's cells are by far the cheapest: only candidates in the same cells
        // violate the margin (by less than a cell's diagonal per horizon), and there the
        // expert's +1 and the candidate's -1 cancel
        let cheap = forecast_marking(&g, &expert, -900.0);
        s.plan(&cheap, 2).unwrap();
        let loss = s
            .grad_cost(&cheap, s.candidates(), s.prior(), &expert, &mut grad)
            .unwrap();
        // per horizon the margin adds at most a cell's diagonal, and the prior at most its
        // weight times as much (|e - r| - |w - r| <= |e - w|, the triangle inequality)
        let diagonal_m = g.config().cell_m * std::f64::consts::SQRT_2;
        let bound = (1.0 + occ_plan::PRIOR_WEIGHT_PER_M) * g.horizons() as f64 * diagonal_m;
        assert!(loss.loss >= 0.0 && loss.loss <= bound, "{loss:?}");
        assert!(grad.iter().all(|&v| v == 0.0));

        // the expert's cells are expensive: every candidate off them beats it
        let dear = forecast_marking(&g, &expert, 500.0);
        s.plan(&dear, 2).unwrap();
        let loss = s
            .grad_cost(&dear, s.candidates(), s.prior(), &expert, &mut grad)
            .unwrap();
        assert!(loss.loss > 500.0, "{loss:?}");
        // at horizon 0 every trajectory is at the origin: a relu kink, no gradient there
        assert_eq!(loss.violated, g.horizons() - 1);
        let per_horizon = g.length * g.width;
        for (t, w) in expert.iter().enumerate().skip(1) {
            assert_eq!(
                grad[t * per_horizon + cell_index(&g, w)],
                1.0,
                "horizon {t}"
            );
        }
        assert_eq!(
            grad.iter().filter(|&&v| v == -1.0).count(),
            g.horizons() - 1
        );
        assert_eq!(
            grad.iter().filter(|&&v| v != 0.0).count(),
            2 * (g.horizons() - 1)
        );
        assert_eq!(grad.iter().sum::<f32>(), 0.0);

        // bad shapes and NaN costs are errors, not panics
        let err = s
            .grad_cost(&dear[1..], s.candidates(), s.prior(), &expert, &mut grad)
            .unwrap_err();
        assert!(matches!(err, ScorerError::ForecastLength { .. }), "{err}");
        let err = s
            .grad_cost(&dear, s.candidates(), s.prior(), &expert, &mut grad[1..])
            .unwrap_err();
        assert!(matches!(err, ScorerError::GradLength { .. }), "{err}");
        let mut nan = dear.clone();
        nan[cells + 3 * per_horizon + cell_index(&g, &expert[3])] = f32::NAN;
        let err = s
            .grad_cost(&nan, s.candidates(), s.prior(), &expert, &mut grad)
            .unwrap_err();
        assert!(
            matches!(err, ScorerError::NonFiniteLoss { what: "expert", .. }),
            "{err}"
        );
    }

    #[test]
    fn gradients_are_deterministic() {
        let g = grid();
        let (residual, logits) = occ_plan::bench::synthetic_heads(&g, 11);
        let mut f = logits;
        f.extend_from_slice(&residual);
        let run = || {
            let mut s = with_poses(train_scorer(g.clone()), 0..=LONGEST + 2);
            let expert = ready(&s, 2);
            s.plan(&f, 2).unwrap();
            let mut grad = vec![0.0f32; g.horizons() * g.length * g.width];
            let loss = s
                .grad_cost(&f, s.candidates(), s.prior(), &expert, &mut grad)
                .unwrap();
            (loss, grad.iter().map(|v| v.to_bits()).collect::<Vec<_>>())
        };
        let (a, b) = (run(), run());
        assert!(a.0.loss > 0.0, "{:?}", a.0);
        assert_eq!(a, b);
    }

    /// A tiny grid: 8 x 16 cells of 1 m, x [-4, 4), y [-6, 10), the cpu profile's horizons.
    fn tiny_grid() -> Grid {
        Grid::new(GridConfig {
            x_min_m: -4.0,
            x_max_m: 4.0,
            y_min_m: -6.0,
            y_max_m: 10.0,
            cell_m: 1.0,
            ..GridConfig::cpu()
        })
        .unwrap()
    }

    #[test]
    fn the_dense_gradient_matches_finite_differences_of_the_loss() {
        dense_gradient_matches_finite_differences(PlanCost::Heads);
    }

    #[test]
    fn the_footprint_costs_gradient_matches_finite_differences_of_the_loss() {
        dense_gradient_matches_finite_differences(PlanCost::Footprint);
    }

    fn dense_gradient_matches_finite_differences(cost: PlanCost) {
        let g = tiny_grid();
        let config = ScorerConfig {
            cost,
            ..ScorerConfig::default()
        };
        let s = Scorer::new(g.clone(), config).unwrap();
        let stamps = horizon_stamps_s(&g);
        let line = |vx: f64, vy: f64| -> Trajectory {
            stamps
                .iter()
                .map(|&t| Waypoint::new(vx * t + 0.3, vy * t + 0.2, 0.1 * t))
                .collect()
        };
        let expert = line(0.2, 2.5);
        let mut candidates = Candidates::new(stamps.clone());
        for (vx, vy) in [
            (0.0, 0.0),
            (0.0, 1.0),
            (0.5, 2.0),
            (-0.8, 2.7),
            (1.1, 3.0),
            (0.0, 2.5),
        ] {
            candidates.push(&line(vx, vy)).unwrap();
        }
        let cells = g.horizons() * g.length * g.width;
        let mut rng = SplitMix64::new(5);
        let mut f: Vec<f32> = (0..2 * cells)
            .map(|i| {
                if i < cells {
                    rng.uniform(-3.0, 3.0) as f32
                } else {
                    rng.uniform(-20.0, 20.0) as f32
                }
            })
            .collect();
        // a clamped cell under the expert at horizon 4: no gradient through it
        let clamped = cells + 4 * g.length * g.width + cell_index(&g, &expert[4]);
        f[clamped] = 5000.0;

        let prior = line(0.0, 2.0);
        let mut grad = vec![0.0f32; cells];
        let base = s
            .grad_cost(&f, &candidates, &prior, &expert, &mut grad)
            .unwrap();
        assert!(base.loss > 0.0 && base.violated > 0, "{base:?}");
        assert_eq!(grad[clamped - cells], 0.0);
        let mut scratch = vec![0.0f32; cells];
        let eps = 1e-2f32;
        let mut nonzero = 0;
        for i in 0..cells {
            let mut loss_at = |r: f32| {
                let mut p = f.clone();
                p[cells + i] = r;
                s.grad_cost(&p, &candidates, &prior, &expert, &mut scratch)
                    .unwrap()
            };
            let r = f[cells + i];
            let (hi, lo) = (loss_at(r + eps), loss_at(r - eps));
            // the same linear piece: the same maximiser
            assert_eq!(
                (hi.argmax, lo.argmax),
                (base.argmax, base.argmax),
                "cell {i}"
            );
            let numeric = (hi.loss - lo.loss) / (2.0 * f64::from(eps));
            assert!(
                (numeric - f64::from(grad[i])).abs() < 5e-3,
                "cell {i}: numeric {numeric}, analytic {}",
                grad[i]
            );
            nonzero += usize::from(grad[i] != 0.0);
        }
        assert!(nonzero >= 2, "{cost:?}: {nonzero}");
    }

    #[test]
    fn il_learns_and_plans_on_the_residual_alone() {
        let g = tiny_grid();
        let config = |cost| ScorerConfig {
            cost,
            ..ScorerConfig::default()
        };
        let il = Scorer::new(g.clone(), config(PlanCost::Residual)).unwrap();
        let ours = Scorer::new(g.clone(), config(PlanCost::Heads)).unwrap();
        let stamps = horizon_stamps_s(&g);
        let line = |vy: f64| -> Trajectory {
            stamps
                .iter()
                .map(|&t| Waypoint::new(0.3, vy * t + 0.2, 0.0))
                .collect()
        };
        let expert = line(2.5);
        let mut candidates = Candidates::new(stamps.clone());
        for vy in [0.0, 1.0, 2.5] {
            candidates.push(&line(vy)).unwrap();
        }
        let cells = g.horizons() * g.length * g.width;
        // residual 0, occupancy certain everywhere except under the stopped candidate
        let mut f = vec![0.0f32; 2 * cells];
        f[..cells].fill(20.0);
        for (t, w) in line(0.0).iter().enumerate() {
            f[t * g.length * g.width + cell_index(&g, w)] = -20.0;
        }
        let mut grad = vec![0.0f32; cells];
        // ours reads the occupancy: the stopped candidate is far cheaper than the expert
        let loss_ours = ours
            .grad_cost(&f, &candidates, &expert, &expert, &mut grad)
            .unwrap();
        assert!(loss_ours.loss > 100.0, "{loss_ours:?}");
        // IL does not: flat residual, only the margin is left
        let loss_il = il
            .grad_cost(&f, &candidates, &expert, &expert, &mut grad)
            .unwrap();
        assert!(loss_il.loss < 1e-9, "{loss_il:?}");
        assert!(grad.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn an_expert_off_the_grid_has_no_loss() {
        let g = tiny_grid();
        let s = Scorer::new(g.clone(), ScorerConfig::default()).unwrap();
        let stamps = horizon_stamps_s(&g);
        // 5 m/s ahead leaves y < 10 m after 2 s
        let expert: Trajectory = stamps
            .iter()
            .map(|&t| Waypoint::new(0.0, 5.0 * t, 0.0))
            .collect();
        // y = 10 m at 2 s, horizon 4: the grid ends at y < 10 m
        assert_eq!(s.expert_off_grid(&expert), Some(4));
        let mut candidates = Candidates::new(stamps.clone());
        candidates.push(&expert).unwrap();
        let cells = g.horizons() * g.length * g.width;
        let mut grad = vec![0.0f32; cells];
        let err = s
            .grad_cost(
                &vec![0.0; 2 * cells],
                &candidates,
                &expert,
                &expert,
                &mut grad,
            )
            .unwrap_err();
        assert!(
            matches!(err, ScorerError::ExpertOffGrid { horizon: 4 }),
            "{err}"
        );
    }
}

#[test]
fn a_flat_cost_plans_the_prior_and_ties_never_go_to_a_random_draw() {
    let g = grid();
    let flat = forecast(&g, |_, _, _| (-4.0, 0.0));
    let mut s = scorer_with_poses(ScorerConfig::default(), 0..3);
    let plan = s.plan(&flat, 2).unwrap();
    assert_eq!(plan.index, 0);
    assert_eq!(plan.waypoints, plan.prior);
    // the prior keeps the ego's speed: the last waypoint is speed x 3 s ahead
    let v = plan.ego.state.speed_mps;
    assert!(v > 1.0, "{v}");
    let ahead = plan
        .waypoints
        .last()
        .unwrap()
        .distance_m(&Waypoint::default());
    assert!(
        (ahead - 3.0 * v).abs() < 0.05 * 3.0 * v,
        "{ahead} vs {}",
        3.0 * v
    );
    // with the prior off, ties go to the lowest index: still the prior candidate
    let off = ScorerConfig {
        prior_weight_per_m: 0.0,
        ..ScorerConfig::default()
    };
    let mut s = scorer_with_poses(off, 0..3);
    assert_eq!(s.plan(&flat, 2).unwrap().index, 0);
    let bad = ScorerConfig {
        prior_weight_per_m: f64::NAN,
        ..ScorerConfig::default()
    };
    assert!(matches!(
        Scorer::new(grid(), bad),
        Err(ScorerError::Config {
            field: "--prior-weight",
            ..
        })
    ));
}

#[test]
fn the_sweep_edge_history_holds_the_poses_of_the_ego_state() {
    // a restarted scorer rebuilds its ego state from the sweep edge's history
    assert_eq!(occ_stage::edges::EGO_STATE_SWEEPS, crate::scorer::EGO_POSES);
    let grid = Grid::profile(occ_geom::Profile::Cpu);
    assert!(occ_stage::edges::restart_history_sweeps(&grid) >= crate::scorer::EGO_POSES);
}
