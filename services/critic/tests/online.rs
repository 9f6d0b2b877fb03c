//! The critic's core on simulated sweeps, without any transport: when a forecast is
//! evaluated, that arrival order does not matter, what is discarded and counted, that an
//! oracle scores near 1, and that bad points and forecasts are skipped, never a panic.
//!
//! The grid is the `cpu` profile with three horizons (0, 0.2, 0.4 s) so that a forecast
//! needs only 5 sweeps; the simulated log (urban, seed 5, 1.2 s) is made once per binary.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::OnceLock;

use occ_critic::{
    CriticConfig, CriticError, Evaluation, METRICS_VALUES, OnlineCritic, THIN_BEHIND_SWEEPS,
};
use occ_geom::{Grid, GridConfig};
use occ_msg::{DType, FrameFlags, FrameHeader, SweepHeader, TensorHeader};
use occ_raycast::{FREE, OCCUPIED};
use occ_sim::{Scenario, SimConfig, SimSweep, World};

fn grid() -> Grid {
    let mut c = GridConfig::cpu();
    c.horizons_ms = vec![0, 200, 400];
    Grid::new(c).unwrap()
}

fn critic() -> OnlineCritic {
    OnlineCritic::new(CriticConfig::new(grid())).unwrap()
}

fn sim() -> &'static [SimSweep] {
    static SWEEPS: OnceLock<Vec<SimSweep>> = OnceLock::new();
    SWEEPS.get_or_init(|| {
        World::new(&SimConfig::new(Scenario::Urban, 5, 1.2))
            .unwrap()
            .collect()
    })
}

/// A sweep as it comes off the wire: header and `[points, 4]` rows.
fn wire_sweep(s: &SimSweep, sweep_id: u64, time_ns: i64) -> (SweepHeader, Vec<f32>) {
    let p = &s.world_from_sensor;
    let t = p.translation.vector;
    let q = p.rotation.coords; // x, y, z, w
    let header = SweepHeader {
        frame: FrameHeader {
            sequence: sweep_id,
            sweep_id,
            sensor_time_ns: time_ns,
            ..FrameHeader::default()
        },
        world_from_sensor_translation_m: [t.x, t.y, t.z],
        world_from_sensor_rotation_xyzw: [q.x, q.y, q.z, q.w],
        points: s.points_sensor.len() as u32,
        ..SweepHeader::default()
    };
    let rows = s
        .points_sensor
        .iter()
        .zip(&s.intensity)
        .flat_map(|(p, &i)| [p[0], p[1], p[2], i])
        .collect();
    (header, rows)
}

fn push_sim_sweep(critic: &mut OnlineCritic, index: usize) {
    let s = &sim()[index];
    let (h, rows) = wire_sweep(s, index as u64, s.time_ns);
    critic.push_sweep(&h, &rows).unwrap();
}

/// A forecast for sweep `sweep_id` of the grid: header and `[2, T, L, W]` payload whose
/// channel 0 is `logits` (one `[L, W]` map repeated over the horizons when it has that
/// length) and channel 1 zeros.
fn wire_forecast(sweep_id: u64, logits: &[f32]) -> (TensorHeader, Vec<f32>) {
    let g = grid();
    let [t, l, w] = g.forecast_shape();
    let frame = FrameHeader {
        sequence: sweep_id,
        sweep_id,
        sensor_time_ns: sim()[sweep_id as usize % sim().len()].time_ns,
        ingest_mono_ns: 1_000 + sweep_id as i64,
        publish_mono_ns: 2_000 + sweep_id as i64,
        flags: FrameFlags::PARTIAL_HISTORY,
        reserved: 0,
    };
    let header = TensorHeader::new(frame, DType::F32, &[2, t, l, w], g.grid_from_sensor()).unwrap();
    let n = t * l * w;
    let mut payload = Vec::with_capacity(2 * n);
    if logits.len() == n {
        payload.extend_from_slice(logits);
    } else {
        assert_eq!(logits.len(), l * w);
        for _ in 0..t {
            payload.extend_from_slice(logits);
        }
    }
    payload.resize(2 * n, 0.0);
    (header, payload)
}

/// Persistence: +4 where a non-ground return of the present sweep lands, -4 elsewhere.
fn persistence(index: usize) -> Vec<f32> {
    let g = grid();
    let s = &sim()[index];
    let mut out = vec![-4.0f32; g.cells()];
    for (p, &ground) in s.points_sensor.iter().zip(&s.is_ground) {
        if ground {
            continue;
        }
        if let Some(c) = g.cell_of([f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]) {
            out[c.row * g.width + c.col] = 4.0;
        }
    }
    out
}

fn push_forecast(critic: &mut OnlineCritic, sweep_id: u64, logits: &[f32]) {
    let (h, p) = wire_forecast(sweep_id, logits);
    critic.push_forecast(&h, &p).unwrap();
}

fn rows_bits(e: &Evaluation) -> Vec<[u32; METRICS_VALUES]> {
    e.metrics_rows()
        .iter()
        .map(|r| r.map(f32::to_bits))
        .collect()
}

#[test]
fn a_forecast_is_evaluated_only_once_its_last_horizon_sweep_has_arrived() {
    let mut c = critic();
    push_sim_sweep(&mut c, 0);
    let logits = persistence(0);
    let (header, payload) = wire_forecast(0, &logits);
    c.push_forecast(&header, &payload).unwrap();
    assert!(c.evaluate_ready().is_empty());
    for k in 1..4 {
        push_sim_sweep(&mut c, k);
        assert!(c.evaluate_ready().is_empty(), "evaluated after sweep {k}");
        assert_eq!(c.pending_forecasts(), 1);
    }
    push_sim_sweep(&mut c, 4);
    let evaluations = c.evaluate_ready();
    assert_eq!(evaluations.len(), 1);
    let e = &evaluations[0];
    assert_eq!(e.forecast, header.frame, "lineage is the forecast's frame");
    assert_eq!(e.grid_from_sensor, header.grid_from_sensor);
    assert_eq!(e.horizon_sweep_ids, vec![0, 2, 4]);
    assert_eq!(e.freespace.len(), 3 * grid().cells());
    assert_eq!(e.metrics.len(), 3);
    // the ground truth has all three classes at every horizon
    for t in e.freespace.chunks_exact(grid().cells()) {
        assert!(t.contains(&FREE) && t.contains(&OCCUPIED) && t.contains(&0));
    }
    for row in e.metrics_rows() {
        assert!(row.iter().all(|v| v.is_finite()), "{row:?}");
    }
    assert_eq!(c.pending_forecasts(), 0);
    assert_eq!(c.counters().evaluated, 1);
    assert!(c.evaluate_ready().is_empty(), "evaluated once only");
}

/// Runs forecasts for sweeps 0..4 over sweeps 0..9 in an arrival order given by `events`
/// (Some(k): sweep k; None: the next forecast), evaluating after every event when
/// `eager`. Returns the evaluations and the summary rows.
fn run_order(
    events: &[Option<usize>],
    eager: bool,
) -> (Vec<Evaluation>, Vec<[u32; METRICS_VALUES]>) {
    let mut c = critic();
    let mut out = Vec::new();
    let mut next_forecast = 0;
    for e in events {
        match e {
            Some(k) => push_sim_sweep(&mut c, *k),
            None => {
                push_forecast(&mut c, next_forecast, &persistence(next_forecast as usize));
                next_forecast += 1;
            }
        }
        if eager {
            out.extend(c.evaluate_ready());
        }
    }
    out.extend(c.evaluate_ready());
    let summary = c.finish();
    assert_eq!(summary.counters.evaluated, 4);
    assert_eq!(summary.counters.discarded(), 0);
    let rows = summary.rows().iter().map(|r| r.map(f32::to_bits)).collect();
    (out, rows)
}

#[test]
fn arrival_order_of_sweeps_and_forecasts_does_not_change_the_result() {
    let sweeps = || (0..9).map(Some);
    // every sweep first, then the forecasts
    let a: Vec<_> = sweeps().chain((0..4).map(|_| None)).collect();
    // each forecast right after its sweep
    let mut b = Vec::new();
    for k in 0..9 {
        b.push(Some(k));
        if k < 4 {
            b.push(None);
        }
    }
    // forecasts first (waiting for their present sweep), then the sweeps
    let c: Vec<_> = (0..4).map(|_| None).chain(sweeps()).collect();
    // forecasts three sweeps late
    let mut d = Vec::new();
    for k in 0..9 {
        d.push(Some(k));
        if (3..7).contains(&k) {
            d.push(None);
        }
    }
    let (ref_evals, ref_rows) = run_order(&a, false);
    assert_eq!(ref_evals.len(), 4);
    let ids: Vec<u64> = ref_evals.iter().map(|e| e.forecast.sweep_id).collect();
    assert_eq!(ids, vec![0, 1, 2, 3]);
    for (name, events, eager) in [
        ("b", &b, true),
        ("c", &c, true),
        ("d", &d, true),
        ("a eager", &a, true),
    ] {
        let (evals, rows) = run_order(events, eager);
        assert_eq!(evals.len(), 4, "{name}");
        for (x, y) in ref_evals.iter().zip(&evals) {
            assert_eq!(x.forecast, y.forecast, "{name}");
            assert_eq!(x.horizon_sweep_ids, y.horizon_sweep_ids, "{name}");
            assert_eq!(rows_bits(x), rows_bits(y), "{name}");
            assert!(x.freespace == y.freespace, "{name}: freespace differs");
        }
        assert_eq!(ref_rows, rows, "{name}: summary");
    }
}

#[test]
fn forecasts_whose_futures_cannot_arrive_are_discarded_and_counted() {
    let mut c = critic();
    let logits = persistence(0);
    // sweep 2 never arrives: forecast 0 (needs it at 0.2 s) has a gap, forecast 1 does not
    // (0.2 s is sweep 3, 0.4 s sweep 5), forecast 2 has no present sweep
    for k in [0, 1, 3, 4, 5] {
        push_sim_sweep(&mut c, k);
        if k <= 1 {
            push_forecast(&mut c, k as u64, &logits);
        }
        if k == 1 {
            push_forecast(&mut c, 2, &logits);
        }
        c.evaluate_ready();
    }
    let n = c.counters();
    assert_eq!(n.discarded_gap, 1, "{n:?}");
    assert_eq!(n.discarded_missing_present, 1, "{n:?}");
    assert_eq!(n.evaluated, 1, "{n:?}");
    assert_eq!(c.pending_forecasts(), 0);

    // a time gap with consecutive ids: sweep 6 stamped 0.5 s after sweep 5
    let mut c = critic();
    for k in 0..6 {
        let s = &sim()[k];
        let time = s.time_ns + if k >= 3 { 300_000_000 } else { 0 };
        let (h, rows) = wire_sweep(s, k as u64, time);
        c.push_sweep(&h, &rows).unwrap();
        if k == 1 {
            push_forecast(&mut c, 1, &logits);
        }
    }
    assert!(c.evaluate_ready().is_empty());
    assert_eq!(c.counters().discarded_gap, 1);

    // a forecast that comes after its present sweep was released
    let mut c = critic();
    let window = c.window_sweeps() as usize;
    for k in 0..window + 2 {
        let s = &sim()[k % sim().len()];
        let (h, rows) = wire_sweep(s, k as u64, k as i64 * 100_000_000);
        c.push_sweep(&h, &rows).unwrap();
    }
    assert!(c.stored_sweeps() <= window + 1);
    push_forecast(&mut c, 0, &logits);
    assert!(c.evaluate_ready().is_empty());
    assert_eq!(c.counters().discarded_too_old, 1);

    // the end of the log drops whatever still waits
    let mut c = critic();
    push_sim_sweep(&mut c, 0);
    push_sim_sweep(&mut c, 1);
    push_forecast(&mut c, 0, &logits);
    push_forecast(&mut c, 1, &logits);
    assert!(c.evaluate_ready().is_empty());
    let summary = c.finish();
    assert_eq!(summary.counters.discarded_end_of_log, 2);
    assert_eq!(summary.pending, 0);
    // nothing evaluated: every row is NaN
    assert!(summary.rows().iter().flatten().all(|v| v.is_nan()));
    assert_eq!(summary.rows().len(), 3);
}

#[test]
fn memory_is_bounded_and_a_source_restart_drops_what_is_held() {
    let mut c = critic();
    let window = c.window_sweeps() as usize;
    // small sweeps: a ring of wall returns
    let ring: Vec<f32> = (0..360)
        .flat_map(|d| {
            let a = (d as f32).to_radians();
            [10.0 * a.cos(), 10.0 * a.sin(), 0.0, 1.0]
        })
        .collect();
    let header = |id: u64| SweepHeader {
        frame: FrameHeader {
            sweep_id: id,
            sensor_time_ns: id as i64 * 100_000_000,
            ..FrameHeader::default()
        },
        points: 360,
        ..SweepHeader::default()
    };
    for id in 0..3 * window as u64 {
        c.push_sweep(&header(id), &ring).unwrap();
        assert!(c.stored_sweeps() <= window + 1);
    }
    // forecasts far ahead of the sweeps wait, up to a bound
    let logits = vec![0.0f32; grid().cells()];
    for k in 0..window as u64 + 5 {
        push_forecast(&mut c, 10_000 + k, &logits);
    }
    assert!(c.pending_forecasts() <= window + 1);
    assert_eq!(c.counters().discarded_too_old, 4);
    // a duplicate of the newest sweep is ignored
    let newest = 3 * window as u64 - 1;
    assert!(c.push_sweep(&header(newest), &ring).unwrap().duplicate);
    assert_eq!(c.counters().sweeps_duplicate, 1);
    // ids going back: a restart
    let pending = c.pending_forecasts() as u64;
    c.push_sweep(&header(0), &ring).unwrap();
    assert_eq!(c.stored_sweeps(), 1);
    assert_eq!(c.pending_forecasts(), 0);
    assert_eq!(c.counters().source_restarts, 1);
    assert_eq!(c.counters().discarded_restart, pending);
}

#[test]
fn an_oracle_from_the_ground_truth_scores_near_one_and_beats_all_occupied() {
    let mut c = critic();
    for k in 0..5 {
        push_sim_sweep(&mut c, k);
    }
    let cells = grid().cells();
    push_forecast(&mut c, 0, &vec![4.0f32; cells]);
    let all_occupied = c.evaluate_ready().pop().unwrap();
    // oracle: occupied where the ground truth is, free everywhere else
    let oracle: Vec<f32> = all_occupied
        .freespace
        .iter()
        .map(|&g| if g == OCCUPIED { 6.0 } else { -6.0 })
        .collect();
    push_forecast(&mut c, 0, &oracle);
    let o = c.evaluate_ready().pop().unwrap();
    assert_eq!(
        o.freespace, all_occupied.freespace,
        "same sweeps, same ground truth"
    );
    for (h, (om, am)) in o.metrics.iter().zip(&all_occupied.metrics).enumerate() {
        let (ot, at) = (om.traversed, am.traversed);
        assert!(ot.f1 > 0.95 && ot.ap > 0.95, "horizon {h}: oracle {ot:?}");
        assert!(at.f1 < 0.05, "horizon {h}: all occupied {at:?}");
        assert!(ot.bce < at.bce, "horizon {h}: {ot:?} vs {at:?}");
        let abs_rel = om.abs_rel.mean.unwrap();
        assert!(abs_rel < 0.2, "horizon {h}: oracle abs-rel {abs_rel}");
    }
    // the run's means are the means of the two samples
    let summary = c.summary();
    for (h, r) in summary.report.per_horizon.iter().enumerate() {
        assert_eq!(r.samples, 2);
        let mean = (o.metrics[h].traversed.f1 + all_occupied.metrics[h].traversed.f1) / 2.0;
        assert!((r.traversed.unwrap().f1 - mean).abs() < 1e-12);
        assert!((summary.rows()[h][1] - mean as f32).abs() < 1e-6);
    }
}

#[test]
fn bad_points_and_bad_forecasts_are_skipped_and_counted() {
    let mut c = critic();
    let mut bad_points = 0u64;
    for k in 0..5 {
        let s = &sim()[k];
        let (h, mut rows) = wire_sweep(s, k as u64, s.time_ns);
        for (i, row) in rows.chunks_exact_mut(4).enumerate() {
            match i % 50 {
                0 => row[0] = f32::NAN,
                1 => row[2] = f32::INFINITY,
                2 => row[1] = f32::NEG_INFINITY,
                _ => continue,
            }
            bad_points += 1;
        }
        // one point on the ego vehicle
        rows[12..16].copy_from_slice(&[0.1, 0.2, -1.0, 0.0]);
        let stats = c.push_sweep(&h, &rows).unwrap();
        assert_eq!(stats.on_ego, 1);
        assert!(stats.non_finite > 0);
    }
    assert_eq!(c.counters().points_non_finite, bad_points);
    assert_eq!(c.counters().points_on_ego, 5);
    push_forecast(&mut c, 0, &persistence(0));
    let e = c
        .evaluate_ready()
        .pop()
        .expect("evaluated despite the NaN points");
    assert!(e.metrics_rows().iter().flatten().all(|v| v.is_finite()));

    // forecasts: NaN logits, a wrong shape, a short payload
    let mut logits = persistence(1);
    logits[7] = f32::NAN;
    let (h, p) = wire_forecast(1, &logits);
    assert!(matches!(
        c.push_forecast(&h, &p),
        Err(CriticError::NonFiniteForecast {
            sweep_id: 1,
            count: 3
        })
    ));
    let (mut h, p) = wire_forecast(1, &persistence(1));
    assert!(c.push_forecast(&h, &p[1..]).is_err());
    h.shape[1] = 7;
    assert!(matches!(
        c.push_forecast(&h, &p),
        Err(CriticError::ForecastShape { .. })
    ));
    h.dtype = DType::U8 as u32;
    assert!(c.push_forecast(&h, &p).is_err());
    assert_eq!(c.counters().forecasts_refused, 4);
    assert_eq!(c.pending_forecasts(), 0);

    // sweeps: a NaN pose, a payload shorter than the header says
    let s = &sim()[5];
    let (mut h, rows) = wire_sweep(s, 5, s.time_ns);
    assert!(c.push_sweep(&h, &rows[..rows.len() - 4]).is_err());
    h.world_from_sensor_translation_m[1] = f64::NAN;
    assert!(matches!(
        c.push_sweep(&h, &rows),
        Err(CriticError::BadPose { sweep_id: 5 })
    ));
    h.world_from_sensor_rotation_xyzw = [0.0; 4];
    h.world_from_sensor_translation_m[1] = 0.0;
    assert!(c.push_sweep(&h, &rows).is_err());
    assert_eq!(c.counters().sweeps_refused, 3);
    assert_eq!(c.stored_sweeps(), 5);

    // an empty future sweep: the evaluation fails, is counted, and adds nothing
    let before = c.summary();
    let empty = SweepHeader {
        frame: FrameHeader {
            sweep_id: 5,
            sensor_time_ns: s.time_ns,
            ..FrameHeader::default()
        },
        points: 0,
        ..SweepHeader::default()
    };
    c.push_sweep(&empty, &[]).unwrap();
    push_sim_sweep(&mut c, 6);
    push_forecast(&mut c, 1, &persistence(1));
    push_sim_sweep(&mut c, 7);
    assert!(c.evaluate_ready().is_empty());
    assert_eq!(c.counters().evaluation_failures, 1);
    assert_eq!(c.summary().report, before.report);
}

/// The ray cap (`CriticConfig::max_rays`): a cap above the sweep's size changes nothing,
/// bit for bit; a cap below it keeps every k-th point, counts the rest, and the metrics of
/// persistence stay near those on every ray. (Strided by 4, this 32-beam sweep is sparser
/// than any sweep the default cap leaves: persistence's F1 moves by about 4 points.)
#[test]
fn the_ray_cap_strides_a_dense_sweep_and_counts_what_it_left_out() {
    let run = |max_rays: usize| {
        let mut config = CriticConfig::new(grid());
        config.max_rays = max_rays;
        let mut c = OnlineCritic::new(config).unwrap();
        for k in 0..5 {
            push_sim_sweep(&mut c, k);
        }
        push_forecast(&mut c, 0, &persistence(0));
        let e = c.evaluate_ready().pop().unwrap();
        (e, *c.counters())
    };
    let points: usize = (0..5).map(|k| sim()[k].points_sensor.len()).sum();
    let (all, all_counters) = run(0);
    assert_eq!(all_counters.points_strided_out, 0);
    let (above, above_counters) = run(1 << 20);
    assert_eq!(above_counters.points_strided_out, 0);
    assert_eq!(
        rows_bits(&above),
        rows_bits(&all),
        "a cap above the sweep changes nothing"
    );
    assert_eq!(above.freespace, all.freespace);

    let max_rays = sim()[0].points_sensor.len() / 3;
    let (capped, capped_counters) = run(max_rays);
    let left_out = capped_counters.points_strided_out as usize;
    assert!(
        left_out > points / 2 && left_out < points,
        "{left_out} of {points} points left out"
    );
    // the ground truth changes both ways: cells the left-out rays crossed go unseen, and
    // a left-out obstacle return no longer stops the rays through its cell
    assert_ne!(capped.freespace, all.freespace);
    for (h, (c, a)) in capped.metrics.iter().zip(&all.metrics).enumerate() {
        let (c, a) = (c.traversed, a.traversed);
        assert!(
            (c.f1 - a.f1).abs() < 0.1 && (c.ap - a.ap).abs() < 0.1,
            "horizon {h}: capped {c:?} against every ray {a:?}"
        );
    }
}

/// A real-time critic (a ray cap set) that is behind thins its rays, and counts it; in
/// lock-step (no cap) the same backlog is evaluated on every ray.
#[test]
fn a_real_time_critic_that_is_behind_thins_its_rays_and_counts_it() {
    let run = |max_rays: usize, extra_sweeps: usize| {
        let mut config = CriticConfig::new(grid());
        config.max_rays = max_rays;
        let mut c = OnlineCritic::new(config).unwrap();
        for k in 0..5 {
            push_sim_sweep(&mut c, k);
        }
        push_forecast(&mut c, 0, &persistence(0));
        // sweeps that came while the critic was busy: it is `extra_sweeps` behind
        for k in 5..5 + extra_sweeps {
            push_sim_sweep(&mut c, k);
        }
        let e = c.evaluate_ready().pop().unwrap();
        (e, *c.counters())
    };
    let cap = 1 << 20;
    let (on_time, on_time_counters) = run(cap, 1);
    assert_eq!(on_time_counters.evaluated_thinned, 0);
    assert!(!on_time.thinned);
    let (every_ray, lockstep_counters) = run(0, 2 * THIN_BEHIND_SWEEPS as usize);
    assert_eq!(lockstep_counters.evaluated_thinned, 0);
    assert_eq!(every_ray.freespace, on_time.freespace);
    for behind in [
        THIN_BEHIND_SWEEPS,
        2 * THIN_BEHIND_SWEEPS,
        3 * THIN_BEHIND_SWEEPS,
    ] {
        let (thinned, counters) = run(cap, behind as usize);
        assert_eq!(counters.evaluated, 1);
        assert_eq!(counters.evaluated_thinned, 1, "{behind} sweeps behind");
        assert!(thinned.thinned);
        assert_ne!(thinned.freespace, on_time.freespace);
        for (h, (t, a)) in thinned.metrics.iter().zip(&on_time.metrics).enumerate() {
            let (t, a) = (t.traversed, a.traversed);
            assert!(
                (t.f1 - a.f1).abs() < 0.1 && (t.ap - a.ap).abs() < 0.1,
                "horizon {h}, {behind} behind: thinned {t:?} against every ray {a:?}"
            );
        }
    }
}
