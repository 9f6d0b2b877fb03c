//! Moving agents: vehicles on paths with an IDM car-following model (leaders found in a
//! corridor along the path, traffic-light stop lines, curve speed limits, scripted speed
//! changes), and pedestrians walking straight lines.

use crate::path::{Path, PathPose};

/// Intelligent Driver Model parameters (Treiber et al. 2000), plus a lateral
/// acceleration limit for curves.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Idm {
    /// Desired speed, m/s.
    pub v0_mps: f64,
    /// Maximum acceleration, m/s^2.
    pub a_max_mps2: f64,
    /// Comfortable deceleration, m/s^2.
    pub b_comf_mps2: f64,
    /// Desired time headway, seconds.
    pub headway_s: f64,
    /// Gap kept when stopped, metres.
    pub gap_min_m: f64,
    /// Lateral acceleration allowed in curves, m/s^2.
    pub lat_accel_mps2: f64,
}

/// The hardest braking any vehicle applies, m/s^2.
const MAX_DECEL_MPS2: f64 = 9.0;
/// Braking a vehicle accepts to stop at a line that turns red; beyond it drives on.
const STOP_LINE_DECEL_MPS2: f64 = 5.0;
/// Spacing of the samples along a vehicle's path that look for leaders, metres.
const SAMPLE_STEP_M: f64 = 2.0;

/// From `t_s` on, the vehicle wants `v0_mps` and sheds excess speed at `decel_mps2`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SpeedEvent {
    /// Simulation time of the change, seconds.
    pub t_s: f64,
    /// New desired speed, m/s.
    pub v0_mps: f64,
    /// Braking used while faster than that, m/s^2.
    pub decel_mps2: f64,
}

/// A fixed-time traffic signal: green for `green_s` of every `period_s`, from `green_start_s`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Signal {
    /// Start of one green phase, seconds.
    pub green_start_s: f64,
    /// Length of the green phase, seconds.
    pub green_s: f64,
    /// Cycle length, seconds.
    pub period_s: f64,
}

impl Signal {
    /// Whether the signal is green at `t_s`.
    pub(crate) fn is_green(&self, t_s: f64) -> bool {
        (t_s - self.green_start_s).rem_euclid(self.period_s) < self.green_s
    }
}

/// A stop line on a vehicle's path: its front stops before `s_m` while the signal is red.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StopLine {
    /// Arc length of the line on the vehicle's path, metres.
    pub s_m: f64,
    /// The signal that governs it.
    pub signal: Signal,
}

/// A vehicle driving along a path.
#[derive(Debug, Clone)]
pub(crate) struct Vehicle {
    /// Stable id.
    pub id: String,
    /// Class label.
    pub label: &'static str,
    /// Width, length, height, metres.
    pub size_m: [f64; 3],
    /// Lidar reflectivity in [0, 1].
    pub reflectivity: f64,
    /// The path it follows.
    pub path: Path,
    /// Arc length of its reference point, metres.
    pub s_m: f64,
    /// Speed, m/s.
    pub v_mps: f64,
    /// `s_m` one step earlier.
    pub prev_s_m: f64,
    /// `v_mps` one step earlier.
    pub prev_v_mps: f64,
    /// How far the box centre lies ahead of the reference point, metres.
    pub centre_ahead_m: f64,
    /// Car-following parameters.
    pub idm: Idm,
    /// Scripted changes of the desired speed, sorted by time.
    pub events: Vec<SpeedEvent>,
    /// Traffic-light stop lines.
    pub stop_lines: Vec<StopLine>,
}

impl Vehicle {
    /// A vehicle whose reference point is its box centre.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        id: String,
        label: &'static str,
        size_m: [f64; 3],
        reflectivity: f64,
        path: Path,
        s_m: f64,
        v_mps: f64,
        idm: Idm,
    ) -> Vehicle {
        Vehicle {
            id,
            label,
            size_m,
            reflectivity,
            path,
            s_m,
            v_mps,
            prev_s_m: s_m,
            prev_v_mps: v_mps,
            centre_ahead_m: 0.0,
            idm,
            events: Vec::new(),
            stop_lines: Vec::new(),
        }
    }

    /// Arc length of the front bumper, metres.
    pub(crate) fn front_s_m(&self) -> f64 {
        self.s_m + self.centre_ahead_m + 0.5 * self.size_m[1]
    }

    /// The box centre at reference arc length `s_m`.
    pub(crate) fn centre_at(&self, s_m: f64) -> PathPose {
        self.path.pose_at(s_m + self.centre_ahead_m)
    }

    /// Desired speed and the braking used above it, at `t_s`.
    fn desired(&self, t_s: f64) -> (f64, f64) {
        let mut out = (self.idm.v0_mps, self.idm.b_comf_mps2);
        for e in &self.events {
            if e.t_s <= t_s {
                out = (e.v0_mps, e.decel_mps2);
            }
        }
        out
    }
}

/// A pedestrian walking a straight line from `start_s` on (standing before).
#[derive(Debug, Clone)]
pub(crate) struct Pedestrian {
    /// Stable id.
    pub id: String,
    /// Where it stands at the start, world metres.
    pub start_m: [f64; 2],
    /// Walking heading (yaw, body +y forward), radians.
    pub yaw_rad: f64,
    /// Walking speed, m/s (0: standing).
    pub speed_mps: f64,
    /// When it starts walking, seconds.
    pub start_s: f64,
    /// Width, depth, height, metres.
    pub size_m: [f64; 3],
    /// Lidar reflectivity in [0, 1].
    pub reflectivity: f64,
}

impl Pedestrian {
    /// Position at `t_s`.
    pub(crate) fn position_at(&self, t_s: f64) -> [f64; 2] {
        let d = self.speed_mps * (t_s - self.start_s).max(0.0);
        let f = PathPose::new(0.0, 0.0, self.yaw_rad).forward();
        [self.start_m[0] + f[0] * d, self.start_m[1] + f[1] * d]
    }

    fn velocity_at(&self, t_s: f64) -> [f64; 2] {
        if t_s < self.start_s {
            return [0.0, 0.0];
        }
        let f = PathPose::new(0.0, 0.0, self.yaw_rad).forward();
        [f[0] * self.speed_mps, f[1] * self.speed_mps]
    }
}

/// What another agent looks like to a vehicle searching for its leader.
#[derive(Debug, Clone, Copy)]
struct Agent {
    vehicle: Option<usize>,
    centre: [f64; 2],
    forward: [f64; 2],
    right: [f64; 2],
    half_length_m: f64,
    half_width_m: f64,
    velocity: [f64; 2],
}

fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

/// All moving agents. Vehicle 0 is the ego.
#[derive(Debug, Clone, Default)]
pub(crate) struct Traffic {
    /// Vehicles, the ego first.
    pub vehicles: Vec<Vehicle>,
    /// Pedestrians.
    pub pedestrians: Vec<Pedestrian>,
}

impl Traffic {
    fn agents(&self, t_s: f64) -> Vec<Agent> {
        let mut out = Vec::with_capacity(self.vehicles.len() + self.pedestrians.len());
        for (i, v) in self.vehicles.iter().enumerate() {
            let c = v.centre_at(v.s_m);
            let f = c.forward();
            out.push(Agent {
                vehicle: Some(i),
                centre: [c.x_m, c.y_m],
                forward: f,
                right: c.right(),
                half_length_m: 0.5 * v.size_m[1],
                half_width_m: 0.5 * v.size_m[0],
                velocity: [f[0] * v.v_mps, f[1] * v.v_mps],
            });
        }
        for p in &self.pedestrians {
            let pose = PathPose::new(0.0, 0.0, p.yaw_rad);
            out.push(Agent {
                vehicle: None,
                centre: p.position_at(t_s),
                forward: pose.forward(),
                right: pose.right(),
                half_length_m: 0.5 * p.size_m[1],
                half_width_m: 0.5 * p.size_m[0],
                velocity: p.velocity_at(t_s),
            });
        }
        out
    }

    /// Advances every vehicle by `dt_s` from time `t_s` (accelerations from the state at
    /// `t_s` for all, then a semi-implicit Euler update; speeds never go negative).
    pub(crate) fn step(&mut self, t_s: f64, dt_s: f64) {
        let agents = self.agents(t_s);
        let accels: Vec<f64> = (0..self.vehicles.len())
            .map(|i| self.accel(i, t_s, &agents))
            .collect();
        for (v, a) in self.vehicles.iter_mut().zip(accels) {
            v.prev_s_m = v.s_m;
            v.prev_v_mps = v.v_mps;
            v.v_mps = (v.v_mps + a * dt_s).max(0.0);
            v.s_m += v.v_mps * dt_s;
        }
    }

    fn accel(&self, i: usize, t_s: f64, agents: &[Agent]) -> f64 {
        let Some(me) = self.vehicles.get(i) else {
            return 0.0;
        };
        let idm = me.idm;
        let v = me.v_mps;
        let lookahead_m = (15.0 + 4.0 * v).clamp(25.0, 100.0);

        // Free-road term, with the curve under the vehicle limiting the desired speed.
        let (v0_event, decel_event) = me.desired(t_s);
        let v_curve = curve_speed(me.path.curvature_at(me.s_m), idm.lat_accel_mps2);
        let (v_des, decel) = if v_curve < v0_event {
            (v_curve, idm.b_comf_mps2)
        } else {
            (v0_event, decel_event)
        };
        let a_free = if v <= v_des {
            if v_des > 0.01 {
                idm.a_max_mps2 * (1.0 - (v / v_des).powi(4))
            } else {
                0.0
            }
        } else {
            -decel * (v - v_des).min(1.0)
        };

        // Curves ahead: brake so as to enter each at its speed.
        let mut a_curve = f64::INFINITY;
        let n = (lookahead_m / SAMPLE_STEP_M).ceil() as usize;
        for k in 1..=n {
            let d = k as f64 * SAMPLE_STEP_M;
            let va = curve_speed(me.path.curvature_at(me.s_m + d), idm.lat_accel_mps2);
            if v > va {
                a_curve = a_curve.min((va * va - v * v) / (2.0 * d));
            }
        }

        // Interaction with leaders and red lights.
        let interact = |v_lead: f64, gap_m: f64| -> f64 {
            let s_star = idm.gap_min_m
                + (v * idm.headway_s
                    + v * (v - v_lead) / (2.0 * (idm.a_max_mps2 * idm.b_comf_mps2).sqrt()))
                .max(0.0);
            -idm.a_max_mps2 * (s_star / gap_m.max(0.1)).powi(2)
        };
        let mut a_int: f64 = 0.0;
        let front_s = me.front_s_m();
        for line in &me.stop_lines {
            if line.signal.is_green(t_s) {
                continue;
            }
            let gap = line.s_m - front_s;
            let can_stop = v < 2.0 || gap > v * v / (2.0 * STOP_LINE_DECEL_MPS2);
            if gap > -0.5 && can_stop {
                a_int = a_int.min(interact(0.0, gap));
            }
        }

        let me_centre = me.centre_at(me.s_m);
        let reach2 = (lookahead_m + 15.0).powi(2);
        let mut samples: Vec<PathPose> = Vec::new();
        for a in agents {
            if a.vehicle == Some(i) {
                continue;
            }
            let (dx, dy) = (a.centre[0] - me_centre.x_m, a.centre[1] - me_centre.y_m);
            if dx * dx + dy * dy > reach2 {
                continue;
            }
            if samples.is_empty() {
                samples = (0..=n)
                    .map(|k| me.path.pose_at(front_s + k as f64 * SAMPLE_STEP_M))
                    .collect();
            }
            for (k, p) in samples.iter().enumerate() {
                let rel = [a.centre[0] - p.x_m, a.centre[1] - p.y_m];
                let (f, r) = (p.forward(), p.right());
                let along = dot(rel, f);
                if along.abs() > 0.5 * SAMPLE_STEP_M + 1e-9 {
                    continue;
                }
                let lat = dot(rel, r);
                let ext_along = (a.half_length_m * dot(a.forward, f)).abs()
                    + (a.half_width_m * dot(a.right, f)).abs();
                let ext_lat = (a.half_length_m * dot(a.forward, r)).abs()
                    + (a.half_width_m * dot(a.right, r)).abs();
                let margin = if a.vehicle.is_some() { 0.3 } else { 0.6 };
                let oncoming = a.vehicle.is_some() && dot(a.forward, f) < -0.5;
                if lat.abs() < 0.5 * me.size_m[0] + ext_lat + margin && !oncoming {
                    let gap = k as f64 * SAMPLE_STEP_M + along - ext_along;
                    a_int = a_int.min(interact(dot(a.velocity, f).max(0.0), gap));
                }
                break;
            }
        }

        (a_free + a_int)
            .min(a_curve)
            .clamp(-MAX_DECEL_MPS2, idm.a_max_mps2)
    }
}

/// The speed at which a curve of `curvature_per_m` gives `lat_accel_mps2`.
fn curve_speed(curvature_per_m: f64, lat_accel_mps2: f64) -> f64 {
    if curvature_per_m.abs() < 1e-6 {
        f64::INFINITY
    } else {
        (lat_accel_mps2 / curvature_per_m.abs()).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::path::PathBuilder;

    fn idm() -> Idm {
        Idm {
            v0_mps: 12.0,
            a_max_mps2: 1.5,
            b_comf_mps2: 2.5,
            headway_s: 1.4,
            gap_min_m: 2.5,
            lat_accel_mps2: 2.0,
        }
    }

    fn car(id: &str, s_m: f64, v_mps: f64) -> Vehicle {
        let path = PathBuilder::new(0.0, 0.0, 0.0).line(1000.0).build();
        Vehicle::new(
            id.into(),
            "car",
            [1.9, 4.5, 1.5],
            0.5,
            path,
            s_m,
            v_mps,
            idm(),
        )
    }

    #[test]
    fn a_follower_stops_behind_a_stopped_car_without_collision() {
        let mut t = Traffic::default();
        t.vehicles.push(car("f", 0.0, 12.0));
        let mut lead = car("l", 80.0, 0.0);
        lead.idm.v0_mps = 0.0;
        t.vehicles.push(lead);
        let dt = 0.01;
        for k in 0..3000 {
            t.step(k as f64 * dt, dt);
            let gap = t.vehicles[1].s_m - t.vehicles[0].s_m - 4.5;
            assert!(gap > 0.5, "step {k}: gap {gap}");
        }
        assert!(t.vehicles[0].v_mps < 0.05);
        let gap = t.vehicles[1].s_m - t.vehicles[0].s_m - 4.5;
        assert!((gap - 2.5).abs() < 0.6, "{gap}");
    }

    #[test]
    fn a_red_light_holds_a_car_until_green() {
        let mut t = Traffic::default();
        let mut c = car("c", 0.0, 10.0);
        c.stop_lines.push(StopLine {
            s_m: 60.0,
            signal: Signal {
                green_start_s: 20.0,
                green_s: 25.0,
                period_s: 49.0,
            },
        });
        t.vehicles.push(c);
        let dt = 0.01;
        for k in 0..2000 {
            t.step(k as f64 * dt, dt);
            assert!(t.vehicles[0].front_s_m() < 60.0);
        }
        assert!(t.vehicles[0].v_mps < 0.05);
        for k in 2000..2600 {
            t.step(k as f64 * dt, dt);
        }
        assert!(t.vehicles[0].front_s_m() > 60.0);
    }

    #[test]
    fn a_crossing_pedestrian_makes_a_car_yield() {
        let mut t = Traffic::default();
        t.vehicles.push(car("c", 0.0, 8.0));
        // Walks across the lane (heading -x) 40 m ahead, from 3 m right of it.
        t.pedestrians.push(Pedestrian {
            id: "p".into(),
            start_m: [3.0, 45.0],
            yaw_rad: std::f64::consts::FRAC_PI_2,
            speed_mps: 1.0,
            start_s: 0.0,
            size_m: [0.6, 0.5, 1.8],
            reflectivity: 0.3,
        });
        let dt = 0.01;
        let mut min_gap = f64::MAX;
        for k in 0..1500 {
            let ts = k as f64 * dt;
            t.step(ts, dt);
            let p = t.pedestrians[0].position_at(ts);
            if p[0].abs() < 1.3 {
                min_gap = min_gap.min(p[1] - 0.25 - t.vehicles[0].front_s_m());
            }
        }
        assert!(min_gap > 0.5, "{min_gap}");
        assert!(
            t.vehicles[0].s_m > 60.0,
            "the car went on after the pedestrian passed"
        );
    }
}
