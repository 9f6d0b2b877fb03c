//! The sensor's height above the ground: from the log's transforms or a setting when there
//! is one, else estimated from the sweep itself, with no height assumed.
//!
//! The estimate ([`estimate_sensor_height_m`]): the lowest return of each cell of a polar
//! grid around the sensor (36 sectors by 1 m rings, 2 to 20 m) is a ground candidate,
//! since where the road is seen at all, nothing lies below it; walls and cars only add
//! candidates above it. The median candidate is a first ground height; a least-squares
//! plane `z = a x + b y + c` through the candidates within [`INLIER_M`] of it (then of the
//! plane, once more) gives the height under the sensor, `-c`. A pitched or rolled sensor
//! tilts that plane but not its height at the centre.

/// Plausible heights of a sensor above the road, metres: an estimate or a transform outside
/// them is not used.
pub const SENSOR_HEIGHT_RANGE_M: (f64, f64) = (0.1, 5.0);

/// The mounting the segmentation assumes when nothing else is known (ALGORITHMS.md §3).
pub const DEFAULT_SENSOR_HEIGHT_M: f64 = 1.84;

/// Distance of a candidate from the ground estimate to count in the plane fit, metres.
pub const INLIER_M: f64 = 0.25;

const SECTORS: usize = 36;
const RING_MIN_M: f64 = 2.0;
const RING_MAX_M: f64 = 20.0;
const RING_STEP_M: f64 = 1.0;
/// Fewest candidates an estimate stands on.
const MIN_CANDIDATES: usize = 12;

/// Whether `height_m` is a plausible sensor height ([`SENSOR_HEIGHT_RANGE_M`]).
pub fn plausible_height(height_m: f64) -> bool {
    height_m.is_finite() && (SENSOR_HEIGHT_RANGE_M.0..=SENSOR_HEIGHT_RANGE_M.1).contains(&height_m)
}

/// The ground's height below the sensor estimated from one sweep (sensor frame, z up),
/// metres; `None` when fewer than a dozen cells see anything, or the result is not
/// plausible. Non-finite points are ignored.
pub fn estimate_sensor_height_m(points_sensor: &[[f32; 3]]) -> Option<f64> {
    let rings = ((RING_MAX_M - RING_MIN_M) / RING_STEP_M) as usize;
    let mut lowest = vec![[f64::NAN; 3]; SECTORS * rings];
    for p in points_sensor {
        let [x, y, z] = p.map(f64::from);
        if !(x.is_finite() && y.is_finite() && z.is_finite()) {
            continue;
        }
        let range = x.hypot(y);
        if !(RING_MIN_M..RING_MAX_M).contains(&range) {
            continue;
        }
        let ring = ((range - RING_MIN_M) / RING_STEP_M) as usize;
        let angle = y.atan2(x) + std::f64::consts::PI;
        let sector = ((angle / std::f64::consts::TAU * SECTORS as f64) as usize).min(SECTORS - 1);
        let cell = &mut lowest[sector * rings + ring.min(rings - 1)];
        if cell[2].is_nan() || z < cell[2] {
            *cell = [x, y, z];
        }
    }
    let candidates: Vec<[f64; 3]> = lowest.into_iter().filter(|c| !c[2].is_nan()).collect();
    if candidates.len() < MIN_CANDIDATES {
        return None;
    }
    let mut zs: Vec<f64> = candidates.iter().map(|c| c[2]).collect();
    zs.sort_by(f64::total_cmp);
    let median = zs[zs.len() / 2];
    let mut plane = [0.0, 0.0, median];
    for _ in 0..2 {
        let inliers: Vec<[f64; 3]> = candidates
            .iter()
            .copied()
            .filter(|c| (c[2] - (plane[0] * c[0] + plane[1] * c[1] + plane[2])).abs() < INLIER_M)
            .collect();
        if inliers.len() < MIN_CANDIDATES {
            break;
        }
        match fit_plane(&inliers) {
            Some(p) => plane = p,
            None => break,
        }
    }
    let height_m = -plane[2];
    plausible_height(height_m).then_some(height_m)
}

/// Least squares `z = a x + b y + c` through `points`: `[a, b, c]`, or `None` when the
/// points are degenerate (on one line).
fn fit_plane(points: &[[f64; 3]]) -> Option<[f64; 3]> {
    // Normal equations of the 3 x 3 system, solved by Cramer's rule.
    let (mut sxx, mut sxy, mut sx, mut syy, mut sy, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    let (mut sxz, mut syz, mut sz) = (0.0, 0.0, 0.0);
    for &[x, y, z] in points {
        sxx += x * x;
        sxy += x * y;
        sx += x;
        syy += y * y;
        sy += y;
        n += 1.0;
        sxz += x * z;
        syz += y * z;
        sz += z;
    }
    let m = [[sxx, sxy, sx], [sxy, syy, sy], [sx, sy, n]];
    let r = [sxz, syz, sz];
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(&m);
    if d.abs() < 1e-9 * (sxx * syy * n).max(1.0) {
        return None;
    }
    let mut out = [0.0; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let mut mk = m;
        for (row, &v) in mk.iter_mut().zip(&r) {
            row[k] = v;
        }
        *o = det(&mk) / d;
    }
    Some(out)
}

/// Largest disagreement between a transform's height and the sweep's own estimate before
/// the estimate wins, metres.
pub const TRANSFORM_TOLERANCE_M: f64 = 0.3;

/// A height read from the log's transforms, checked against the sweep: the transform's
/// when the sweep's own estimate agrees within [`TRANSFORM_TOLERANCE_M`] (or there is no
/// estimate), else the estimate (a `base_link` that is not on the road: at the rear axle,
/// say). Returns the height and whether the transform was overruled.
pub fn checked_transform_height_m(transform_m: f64, points_sensor: &[[f32; 3]]) -> (f64, bool) {
    match estimate_sensor_height_m(points_sensor) {
        Some(e) if (e - transform_m).abs() > TRANSFORM_TOLERANCE_M => (e, true),
        _ => (transform_m, false),
    }
}

/// A sweep's sensor height from what is known, in this order: `known_m` (a setting, or
/// the log's transforms) when plausible, else the sweep's own estimate, else
/// [`DEFAULT_SENSOR_HEIGHT_M`]. Every reader of a sweep (the critic, persistence, the
/// figures) resolves it through here, so all agree.
pub fn resolve_sensor_height_m(known_m: Option<f64>, points_sensor: &[[f32; 3]]) -> f64 {
    known_m
        .filter(|&h| plausible_height(h))
        .or_else(|| estimate_sensor_height_m(points_sensor))
        .unwrap_or(DEFAULT_SENSOR_HEIGHT_M)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Flat ground `height_m` below a sensor pitched by `pitch_rad` (nose down about x,
    /// the sensor frame's right axis), rings from 2.5 to 19.5 m, plus a wall and a car
    /// body above it.
    fn scene(height_m: f64, pitch_rad: f64) -> Vec<[f32; 3]> {
        let mut points = Vec::new();
        let (s, c) = pitch_rad.sin_cos();
        let mut push = |x: f64, y: f64, z: f64| {
            // world (level) to sensor: rotate by +pitch about x
            let (ys, zs) = (c * y - s * z, s * y + c * z);
            points.push([x as f32, ys as f32, zs as f32]);
        };
        for k in 0..720 {
            let a = k as f64 / 720.0 * std::f64::consts::TAU;
            for r in [2.5, 4.0, 6.0, 9.0, 13.0, 19.5] {
                push(r * a.cos(), r * a.sin(), -height_m);
            }
        }
        for k in 0..200 {
            // a wall 8 m to the right, from the ground up to 3 m
            push(
                8.0,
                -10.0 + 0.1 * k as f64,
                -height_m + 3.0 * (k % 10) as f64 / 10.0,
            );
            // a car body 5 m ahead, 0.3 to 1.5 m above the road
            push(
                -1.0 + 0.01 * k as f64,
                5.0,
                -height_m + 0.3 + 0.006 * k as f64,
            );
        }
        points
    }

    #[test]
    fn the_height_is_found_at_every_mounting_and_pitch() {
        for height_m in [0.4, 1.0, 1.84, 2.5] {
            for pitch_deg in [0.0f64, 3.0, -3.0] {
                let points = scene(height_m, pitch_deg.to_radians());
                let got = estimate_sensor_height_m(&points).expect("an estimate");
                assert!(
                    (got - height_m).abs() < 0.03,
                    "mounted {height_m} m, pitch {pitch_deg} deg: estimated {got} m"
                );
            }
        }
    }

    #[test]
    fn a_transform_that_disagrees_with_the_road_is_overruled() {
        let points = scene(1.84, 0.0);
        assert_eq!(checked_transform_height_m(1.9, &points), (1.9, false));
        // base_link at a 0.35 m axle: the transform says 1.49 m
        let (h, overruled) = checked_transform_height_m(1.49, &points);
        assert!(overruled && (h - 1.84).abs() < 0.03, "{h}");
        assert_eq!(checked_transform_height_m(1.49, &[]), (1.49, false));
    }

    #[test]
    fn too_little_or_implausible_gives_no_estimate_and_resolution_falls_back() {
        assert_eq!(estimate_sensor_height_m(&[]), None);
        assert_eq!(estimate_sensor_height_m(&[[f32::NAN, 1.0, 0.0]; 100]), None);
        // everything 9 m below: not a plausible mounting
        assert_eq!(estimate_sensor_height_m(&scene(9.0, 0.0)), None);
        assert_eq!(resolve_sensor_height_m(None, &[]), DEFAULT_SENSOR_HEIGHT_M);
        assert_eq!(resolve_sensor_height_m(Some(0.4), &scene(2.5, 0.0)), 0.4);
        // an implausible setting is not used: the sweep's own estimate is
        let h = resolve_sensor_height_m(Some(-1.0), &scene(2.5, 0.0));
        assert!((h - 2.5).abs() < 0.03, "{h}");
    }
}
