//! The critic's training output without transport: the loss gradient w.r.t. the occupancy
//! head of both variants against central finite differences of the critic's own loss on a
//! tiny grid, a perfect forecast against a wrong one, and train mode's promise that every
//! forecast comes out exactly once, in sweep id order, evaluated or not.
//!
//! The grid is 12 m x 12 m at 0.5 m (24 x 24 cells) with two horizons (0, 0.2 s); the
//! sweeps are a corridor (walls at x = ±4 m) over flat ground, seen from a sensor that
//! moves 0.2 m along y per sweep.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use occ_critic::{
    CriticConfig, DiscardReason, Evaluation, LossVariant, OnlineCritic, Outcome, Unevaluable,
};
use occ_geom::{Grid, GridConfig};
use occ_msg::{DType, FrameFlags, FrameHeader, SweepHeader, TensorHeader};
use occ_raycast::{FREE, OCCUPIED, UNKNOWN};

const PERIOD_NS: i64 = 100_000_000;

fn grid() -> Grid {
    let mut c = GridConfig::cpu();
    c.x_min_m = -6.0;
    c.x_max_m = 6.0;
    c.y_min_m = -6.0;
    c.y_max_m = 6.0;
    c.cell_m = 0.5;
    c.horizons_ms = vec![0, 200];
    Grid::new(c).unwrap()
}

fn critic(variant: LossVariant, gradients: bool) -> OnlineCritic {
    let mut config = CriticConfig::new(grid());
    config.variant = variant;
    config.gradients = gradients;
    OnlineCritic::new(config).unwrap()
}

/// Sweep `k` (time `k` periods): walls at x = ±4 m (returns within 5.5 m), ground points
/// from 1.5 m on, in the sensor frame of a sensor at world y = 0.2 k m.
fn sweep(k: u64, flags: u32) -> (SweepHeader, Vec<f32>) {
    let mut rows = Vec::new();
    for step in 0..120 {
        let a = (step as f32 * 3.0 + 0.7).to_radians();
        let (dx, dy) = (a.cos(), a.sin());
        let wall = if dx.abs() > 1e-3 {
            4.0 / dx.abs()
        } else {
            f32::INFINITY
        };
        let mut r = 1.5;
        while r < wall.min(5.5) {
            rows.extend_from_slice(&[r * dx, r * dy, -1.84, 1.0]);
            r += 0.5;
        }
        if wall < 5.5 {
            for z in [-1.0f32, 0.0] {
                rows.extend_from_slice(&[wall * dx, wall * dy, z, 1.0]);
            }
        }
    }
    let header = SweepHeader {
        frame: FrameHeader {
            sequence: k,
            sweep_id: k,
            sensor_time_ns: k as i64 * PERIOD_NS,
            flags,
            ..FrameHeader::default()
        },
        world_from_sensor_translation_m: [0.0, 0.2 * k as f64, 1.84],
        world_from_sensor_rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
        points: (rows.len() / 4) as u32,
        ..SweepHeader::default()
    };
    (header, rows)
}

fn push_sweep(c: &mut OnlineCritic, k: u64, flags: u32) {
    let (h, rows) = sweep(k, flags);
    c.push_sweep(&h, &rows).unwrap();
}

fn forecast(sweep_id: u64, head: &[f32]) -> (TensorHeader, Vec<f32>) {
    let g = grid();
    let [t, l, w] = g.forecast_shape();
    let frame = FrameHeader {
        sequence: sweep_id,
        sweep_id,
        sensor_time_ns: sweep_id as i64 * PERIOD_NS,
        ingest_mono_ns: 10 + sweep_id as i64,
        publish_mono_ns: 20 + sweep_id as i64,
        flags: FrameFlags::PARTIAL_HISTORY,
        reserved: 0,
    };
    let header = TensorHeader::new(frame, DType::F32, &[2, t, l, w], g.grid_from_sensor()).unwrap();
    let mut payload = head.to_vec();
    payload.resize(2 * t * l * w, 0.5);
    (header, payload)
}

/// Evaluates `head` as the forecast of sweep 0 (sweeps 0..=2 held).
fn evaluate(c: &mut OnlineCritic, head: &[f32]) -> Evaluation {
    let (h, p) = forecast(0, head);
    c.push_forecast(&h, &p).unwrap();
    let mut out = c.evaluate_ready();
    assert_eq!(out.len(), 1);
    out.pop().unwrap()
}

fn loss_of(c: &mut OnlineCritic, head: &[f32]) -> f64 {
    let e = evaluate(c, head);
    let loss = e.gradient.as_ref().unwrap().loss;
    c.recycle(e);
    loss
}

fn cells() -> usize {
    let [t, l, w] = grid().forecast_shape();
    t * l * w
}

/// Distinct values 0.007 apart in [-4, 4): a perturbation of 1e-3 changes no argmax.
fn spread_logits() -> Vec<f32> {
    let n = cells();
    (0..n)
        .map(|c| ((c * 7919) % n) as f32 / n as f32 * 8.0 - 4.0)
        .collect()
}

fn with_sweeps(variant: LossVariant) -> OnlineCritic {
    let mut c = critic(variant, true);
    for k in 0..3 {
        push_sweep(&mut c, k, 0);
    }
    c
}

fn check_finite_differences(variant: LossVariant) {
    let mut c = with_sweeps(variant);
    let o = spread_logits();
    let e = evaluate(&mut c, &o);
    let g = e.gradient.clone().unwrap();
    assert_eq!(g.grad_occ.len(), cells());
    assert!(
        g.cells > 0 && g.loss > 0.0,
        "{variant}: {} {}",
        g.cells,
        g.loss
    );
    // the ground truth has all three classes at both horizons
    for map in e.freespace.chunks_exact(cells() / 2) {
        assert!(map.contains(&FREE) && map.contains(&OCCUPIED) && map.contains(&UNKNOWN));
    }
    let h = 1e-3f32;
    let (mut checked, mut nonzero) = (0, 0);
    for cell in (0..cells()).step_by(3) {
        let mut p = o.clone();
        let mut m = o.clone();
        p[cell] += h;
        m[cell] -= h;
        let fd = (loss_of(&mut c, &p) - loss_of(&mut c, &m)) / f64::from(p[cell] - m[cell]);
        let grad = f64::from(g.grad_occ[cell]);
        assert!(
            (fd - grad).abs() < 1e-8 + 2e-3 * grad.abs(),
            "{variant}, cell {cell}: finite difference {fd}, gradient {grad}"
        );
        checked += 1;
        if grad != 0.0 {
            nonzero += 1;
        }
    }
    assert!(
        checked > 300 && nonzero > 30,
        "{variant}: {nonzero} of {checked}"
    );
    match variant {
        // FF: a gradient on every traversed cell, the unseen ones among them (the
        // raymax BCE's cells and target), and on every labelled cell
        LossVariant::Ff => {
            let with_gradient = g.grad_occ.iter().filter(|&&v| v != 0.0).count();
            assert_eq!(with_gradient, g.cells);
            let labelled = e.freespace.iter().filter(|&&v| v != UNKNOWN).count();
            assert!(g.cells > labelled, "{} vs {labelled}", g.cells);
            for (&gr, &gt) in g.grad_occ.iter().zip(&e.freespace) {
                if gt != UNKNOWN {
                    assert_ne!(gr, 0.0);
                }
            }
            let mut ours = with_sweeps(LossVariant::Ours);
            let cells_ours = evaluate(&mut ours, &spread_logits())
                .gradient
                .unwrap()
                .cells;
            assert_eq!(g.cells, cells_ours, "the same cells as the raymax loss");
        }
        // raymax: the gradient sums to the mean of (sigmoid - target) over traversed cells,
        // and flows to argmax cells only (fewer than the traversed cells)
        LossVariant::Ours => {
            let with_gradient = g.grad_occ.iter().filter(|&&v| v != 0.0).count();
            assert!(with_gradient < g.cells, "{with_gradient} vs {}", g.cells);
        }
    }
}

#[test]
fn the_raymax_gradient_matches_finite_differences_of_the_loss() {
    check_finite_differences(LossVariant::Ours);
}

#[test]
fn the_ff_gradient_matches_finite_differences_of_the_loss() {
    check_finite_differences(LossVariant::Ff);
}

fn norm(v: &[f32]) -> f64 {
    v.iter()
        .map(|&x| f64::from(x) * f64::from(x))
        .sum::<f64>()
        .sqrt()
}

#[test]
fn a_perfect_forecast_has_a_lower_loss_and_a_smaller_gradient_than_a_wrong_one() {
    // the ground truth of these sweeps
    let mut c = with_sweeps(LossVariant::Ours);
    let gt = evaluate(&mut c, &vec![0.0; cells()]).freespace;

    // ours: occupancy +12 where the ground truth is occupied, -12 elsewhere
    let perfect: Vec<f32> = gt
        .iter()
        .map(|&g| if g == OCCUPIED { 12.0 } else { -12.0 })
        .collect();
    let good = evaluate(&mut c, &perfect);
    let wrong = evaluate(&mut c, &perfect.iter().map(|&x| -x).collect::<Vec<_>>());
    let (gg, wg) = (good.gradient.unwrap(), wrong.gradient.unwrap());
    assert!(gg.loss < 0.05 * wg.loss, "ours: {} vs {}", gg.loss, wg.loss);
    // Not zero: a cell's freespace comes from the lowest ray that crosses it, which may pass
    // an obstacle that the ray marking the cell free in the ground truth does not (the
    // raymax's one-ray rule, ALGORITHMS.md §4.2); 6 % of the wrong forecast's norm here.
    let (good_norm, wrong_norm) = (norm(&gg.grad_occ), norm(&wg.grad_occ));
    assert!(good_norm < 0.1 * wrong_norm, "{good_norm} vs {wrong_norm}");
    for (h, (g, w)) in good.metrics.iter().zip(&wrong.metrics).enumerate() {
        assert!(g.traversed.f1 > 0.9, "ours, horizon {h}: {:?}", g.traversed);
        assert!(g.traversed.bce < w.traversed.bce);
    }

    // ff: freespace +12 where free, -12 elsewhere: near zero loss and gradient (unknown
    // cells count as not free, in the loss as in the metrics)
    let mut c = with_sweeps(LossVariant::Ff);
    let perfect: Vec<f32> = gt
        .iter()
        .map(|&g| if g == FREE { 12.0 } else { -12.0 })
        .collect();
    let good = evaluate(&mut c, &perfect);
    assert_eq!(good.freespace, gt, "same sweeps, same ground truth");
    // every traversed cell wrong: free called not free, the rest (unseen ones too) free
    let wrong = evaluate(&mut c, &perfect.iter().map(|&x| -x).collect::<Vec<_>>());
    let (gg, wg) = (good.gradient.unwrap(), wrong.gradient.unwrap());
    assert!(gg.loss < 1e-4, "ff: {}", gg.loss);
    assert!(gg.grad_occ.iter().all(|v| v.abs() < 1e-6));
    assert!(wg.loss > 10.0, "ff wrong: {}", wg.loss);
    // the FF metrics score sigmoid(head) as the freespace probability
    for (h, (g, w)) in good.metrics.iter().zip(&wrong.metrics).enumerate() {
        assert!(
            g.traversed.f1 > 0.99 && g.traversed.ap > 0.99,
            "ff, horizon {h}"
        );
        assert!(
            w.traversed.f1 < 0.01,
            "ff wrong, horizon {h}: {:?}",
            w.traversed
        );
    }
    // without train mode: no gradient, the same metrics
    let mut plain = critic(LossVariant::Ff, false);
    for k in 0..3 {
        push_sweep(&mut plain, k, 0);
    }
    let e = evaluate(&mut plain, &perfect);
    assert!(e.gradient.is_none());
    assert_eq!(e.metrics, good.metrics);
}

fn push_head(c: &mut OnlineCritic, sweep_id: u64) {
    let (h, p) = forecast(sweep_id, &spread_logits());
    c.push_forecast(&h, &p).unwrap();
}

/// (sweep id, None for an evaluation with a gradient, or the reason it has none).
fn summary(outcomes: &[Outcome]) -> Vec<(u64, Option<Unevaluable>)> {
    outcomes
        .iter()
        .map(|o| match o {
            Outcome::Evaluated(e) => {
                assert_eq!(e.gradient.as_ref().unwrap().grad_occ.len(), cells());
                (e.forecast.sweep_id, None)
            }
            Outcome::Unevaluated(u) => (u.forecast.sweep_id, Some(u.reason)),
        })
        .collect()
}

#[test]
fn train_mode_reports_every_forecast_once_in_sweep_id_order() {
    let mut c = critic(LossVariant::Ours, true);
    for k in 0..3 {
        push_sweep(&mut c, k, 0);
    }
    push_head(&mut c, 0);
    let out = c.resolve_ready_at_most(usize::MAX);
    assert_eq!(summary(&out), vec![(0, None)]);
    // the lineage is the forecast's
    let (h, _) = forecast(0, &[]);
    assert_eq!(*out[0].forecast(), h.frame);

    // forecast 1 waits for sweep 3; a refused forecast 2 is held back behind it
    push_head(&mut c, 1);
    let (h, mut p) = forecast(2, &spread_logits());
    p[5] = f32::NAN;
    assert!(c.push_forecast(&h, &p).is_err());
    assert!(c.resolve_ready_at_most(usize::MAX).is_empty());
    assert_eq!(c.held_outcomes(), 1);
    push_sweep(&mut c, 3, 0);
    let out = c.resolve_ready_at_most(usize::MAX);
    assert_eq!(
        summary(&out),
        vec![(1, None), (2, Some(Unevaluable::Refused))]
    );

    // sweeps 4 and 7 never come; sweep 8 ends the log
    for k in [5, 6, 8] {
        let flags = if k == 8 { FrameFlags::END_OF_LOG } else { 0 };
        push_sweep(&mut c, k, flags);
    }
    assert!(c.log_ended());
    for k in 3..=9 {
        push_head(&mut c, k);
    }
    // one evaluation per call: the others stay for the next, the order holds
    let mut out = Vec::new();
    let mut calls = 0;
    while c.pending_forecasts() > 0 || c.held_outcomes() > 0 {
        let step = c.resolve_ready_at_most(1);
        assert!(
            step.iter()
                .filter(|o| matches!(o, Outcome::Evaluated(_)))
                .count()
                <= 1
        );
        out.extend(step);
        calls += 1;
        assert!(calls < 10);
    }
    let missing = Some(Unevaluable::Discarded(DiscardReason::MissingPresent));
    let end = Some(Unevaluable::Discarded(DiscardReason::EndOfLog));
    assert_eq!(
        summary(&out),
        vec![
            (3, None),
            (4, missing),
            (
                5,
                Some(Unevaluable::Discarded(DiscardReason::FutureGap {
                    horizon: 1
                }))
            ),
            (6, None),
            (7, missing),
            (8, end),
            (9, end),
        ]
    );
    let n = c.counters();
    assert_eq!((n.evaluated, n.gradients), (4, 4));
    assert_eq!(n.forecasts + n.forecasts_refused, 10);
    assert!(c.summary().mean_loss.unwrap() > 0.0);
}

#[test]
fn at_the_end_of_the_log_every_forecast_still_waiting_is_reported() {
    let mut c = critic(LossVariant::Ff, true);
    for k in 0..3 {
        push_sweep(&mut c, k, 0);
    }
    for k in 0..4 {
        push_head(&mut c, k);
    }
    // forecast 0 is complete; 1..3 wait for sweeps that (the log's last forecast says) never
    // come: the sweep flagged END_OF_LOG was lost on the way
    let out = c.resolve_ready_at_most(usize::MAX);
    assert_eq!(summary(&out), vec![(0, None)]);
    assert_eq!(c.pending_forecasts(), 3);
    let s = c.finish();
    assert_eq!(s.counters.discarded_end_of_log, 3);
    let end = Some(Unevaluable::Discarded(DiscardReason::EndOfLog));
    assert_eq!(
        summary(&c.take_outcomes()),
        vec![(1, end), (2, end), (3, end)]
    );
    assert_eq!(c.held_outcomes(), 0);

    // outside train mode nothing unevaluated is reported, and nothing is held
    let mut c = critic(LossVariant::Ours, false);
    for k in 0..3 {
        push_sweep(&mut c, k, 0);
    }
    for k in 0..4 {
        push_head(&mut c, k);
    }
    let out = c.resolve_ready_at_most(usize::MAX);
    assert!(matches!(&out[..], [Outcome::Evaluated(e)] if e.gradient.is_none()));
    c.finish();
    assert!(c.take_outcomes().is_empty());
}

/// Train mode with `metrics_every = 3`: the 1st and 4th evaluations carry metrics, the
/// others none, and every one carries the same ground truth, loss and gradient as a critic
/// that takes every metric, for both variants.
#[test]
fn metrics_every_n_skips_the_metrics_and_keeps_the_gradient() {
    for variant in LossVariant::ALL {
        let mut sparse = {
            let mut config = CriticConfig::new(grid());
            config.variant = variant;
            config.gradients = true;
            config.metrics_every = 3;
            OnlineCritic::new(config).unwrap()
        };
        let mut full = critic(variant, true);
        for k in 0..3 {
            push_sweep(&mut sparse, k, 0);
            push_sweep(&mut full, k, 0);
        }
        let head = spread_logits();
        for i in 0..4 {
            let a = evaluate(&mut sparse, &head);
            let b = evaluate(&mut full, &head);
            assert_eq!(a.metrics.is_empty(), i % 3 != 0, "{variant} evaluation {i}");
            assert_eq!(b.metrics.len(), 2);
            assert_eq!(a.freespace, b.freespace);
            assert_eq!(a.gradient, b.gradient, "{variant} evaluation {i}");
            sparse.recycle(a);
            full.recycle(b);
        }
    }
}
