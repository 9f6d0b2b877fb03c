//! The candidate sampler of ALGORITHMS.md §6: lines, circles and clothoids.
//!
//! Every candidate is built in a canonical frame (forward f, left l, heading positive
//! to the left) and then mapped to the reference frame as `x = -l`, `y = f`; a mirrored
//! candidate has `x` and the heading negated. Shapes:
//! - **line**: `f = s`, `l = 0`, heading 0;
//! - **circle** of signed curvature κ (positive left): `f = sin(κs)/κ`,
//!   `l = 2 sin²(κs/2)/κ`, heading `κs`; κ is the ego's curvature with magnitude at
//!   least 0.01 1/m (a straight-driving ego gets +0.01, and mirroring makes both sides);
//! - **clothoid** of scale α (curvature `π σ / α²` at arc `σ` along the spiral), entered
//!   where its curvature equals the ego's (`σ₀ = |κ₀| α² / π`, so the path starts with the
//!   ego's curvature and tightens), turning to the side of κ₀ (left when κ₀ = 0):
//!   with `u = (σ₀ + s)/α` and Fresnel `(C, S)`, the spiral's points `α (C(u), S(u))`
//!   relative to the entry point, rotated by the entry tangent angle `θ₀ = π u₀²/2`;
//!   heading `π (u² - u₀²)/2`. (The published code enters at `|κ₀|/π` in units of
//!   length, a slip; here the entry curvature matches.)
//!
//! Arc length: `s(t) = v t + a t²/2` until the speed reaches 0, then constant (the
//! **fix**: the published code lets braking candidates run backwards).
//!
//! Draws: one SplitMix64 stream seeded with the caller's seed, exactly six uniform draws
//! per candidate in this order: acceleration, keep-speed coin, speed, shape, clothoid
//! scale, mirror coin. So candidate `i` of a seed is the same whatever the count asked for.

use serde::{Deserialize, Serialize};

use crate::fresnel::fresnel;
use crate::rng::SplitMix64;
use crate::{Candidates, EgoState, PlanError, Waypoint, wrap_angle_rad};

/// Sampler parameters; [`Default`] is the paper's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplerConfig {
    /// Lower bound of the uniform acceleration, m/s².
    pub accel_min_mps2: f64,
    /// Upper bound of the uniform acceleration, m/s².
    pub accel_max_mps2: f64,
    /// Probability of keeping the ego's current speed (else uniform in [0, max)).
    pub keep_speed_prob: f64,
    /// Upper bound of the uniform speed, m/s.
    pub speed_max_mps: f64,
    /// Probabilities of line, circle, clothoid (must sum to 1).
    pub shape_probs: [f64; 3],
    /// Smallest curvature magnitude of a circle, 1/m.
    pub min_circle_curvature_per_m: f64,
    /// Lower bound of the uniform clothoid scale α, metres.
    pub clothoid_scale_min_m: f64,
    /// Upper bound of the uniform clothoid scale α, metres.
    pub clothoid_scale_max_m: f64,
    /// Probability of mirroring a candidate left-right.
    pub mirror_prob: f64,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        Self {
            accel_min_mps2: -5.0,
            accel_max_mps2: 5.0,
            keep_speed_prob: 0.2,
            speed_max_mps: 15.0,
            shape_probs: [0.5, 0.25, 0.25],
            min_circle_curvature_per_m: 0.01,
            clothoid_scale_min_m: 6.0,
            clothoid_scale_max_m: 80.0,
            mirror_prob: 0.5,
        }
    }
}

fn invalid(field: &'static str, value: f64, reason: &'static str) -> PlanError {
    PlanError::InvalidConfig {
        field,
        value,
        reason,
    }
}

impl SamplerConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), PlanError> {
        let finite = [
            ("accel_min_mps2", self.accel_min_mps2),
            ("accel_max_mps2", self.accel_max_mps2),
        ];
        for (field, v) in finite {
            if !v.is_finite() {
                return Err(invalid(field, v, "must be finite"));
            }
        }
        if self.accel_min_mps2 > self.accel_max_mps2 {
            return Err(invalid(
                "accel_min_mps2",
                self.accel_min_mps2,
                "must not exceed accel_max_mps2",
            ));
        }
        for (field, v) in [
            ("keep_speed_prob", self.keep_speed_prob),
            ("mirror_prob", self.mirror_prob),
            ("shape_probs", self.shape_probs[0]),
            ("shape_probs", self.shape_probs[1]),
            ("shape_probs", self.shape_probs[2]),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(invalid(field, v, "must be a probability in [0, 1]"));
            }
        }
        let sum: f64 = self.shape_probs.iter().sum();
        if (sum - 1.0).abs() > 1e-9 {
            return Err(invalid("shape_probs", sum, "must sum to 1"));
        }
        for (field, v) in [
            ("speed_max_mps", self.speed_max_mps),
            (
                "min_circle_curvature_per_m",
                self.min_circle_curvature_per_m,
            ),
            ("clothoid_scale_min_m", self.clothoid_scale_min_m),
            ("clothoid_scale_max_m", self.clothoid_scale_max_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(field, v, "must be finite and > 0"));
            }
        }
        if self.clothoid_scale_min_m > self.clothoid_scale_max_m {
            return Err(invalid(
                "clothoid_scale_min_m",
                self.clothoid_scale_min_m,
                "must not exceed clothoid_scale_max_m",
            ));
        }
        Ok(())
    }
}

/// The path shape of a candidate, in the canonical (unmirrored) frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Shape {
    /// Straight ahead.
    Line,
    /// A circular arc of signed curvature (positive turns left).
    Circle {
        /// Signed curvature, 1/m.
        curvature_per_m: f64,
    },
    /// A clothoid (Euler spiral) entered at the ego's curvature.
    Clothoid {
        /// Scale α, metres: curvature `π σ / α²` at spiral arc σ.
        scale_m: f64,
        /// Fresnel argument at entry, `u₀ = σ₀ / α`.
        entry_u: f64,
        /// Fresnel integrals at entry, `(C(u₀), S(u₀))`.
        entry_cs: (f64, f64),
        /// +1 turns left, -1 right.
        turn_sign: f64,
    },
}

/// The drawn parameters of one candidate; evaluate it at any time with
/// [`CandidateSpec::waypoint_at`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CandidateSpec {
    /// Path shape.
    pub shape: Shape,
    /// Initial speed, m/s (never negative).
    pub speed_mps: f64,
    /// Constant acceleration, m/s².
    pub accel_mps2: f64,
    /// Mirrored left-right.
    pub mirrored: bool,
}

impl CandidateSpec {
    /// Arc length travelled by `t_s`: `v t + a t²/2`, held at its maximum once the
    /// speed reaches 0 (never decreasing).
    #[inline]
    pub fn arc_length_m(&self, t_s: f64) -> f64 {
        let (v, a) = (self.speed_mps, self.accel_mps2);
        if a < 0.0 {
            let t_stop = v / -a;
            if t_s >= t_stop {
                return v * t_stop * 0.5;
            }
        }
        v * t_s + 0.5 * a * t_s * t_s
    }

    /// The waypoint at `t_s` in the reference frame.
    #[inline]
    pub fn waypoint_at(&self, t_s: f64) -> Waypoint {
        let s = self.arc_length_m(t_s);
        let (f, l, h) = match self.shape {
            Shape::Line => (s, 0.0, 0.0),
            Shape::Circle { curvature_per_m: k } => {
                let th = k * s;
                let (sin_th, _) = th.sin_cos();
                let half = (0.5 * th).sin();
                (sin_th / k, 2.0 * half * half / k, th)
            }
            Shape::Clothoid {
                scale_m,
                entry_u,
                entry_cs: (c0, s0),
                turn_sign,
            } => {
                let u = entry_u + s / scale_m;
                let (c, sn) = fresnel(u);
                let (df, dl) = (scale_m * (c - c0), scale_m * (sn - s0));
                let th0 = std::f64::consts::FRAC_PI_2 * entry_u * entry_u;
                let (s_th0, c_th0) = th0.sin_cos();
                let f = c_th0 * df + s_th0 * dl;
                let l = -s_th0 * df + c_th0 * dl;
                let h = std::f64::consts::FRAC_PI_2 * (u * u - entry_u * entry_u);
                (f, turn_sign * l, turn_sign * h)
            }
        };
        let sign = if self.mirrored { -1.0 } else { 1.0 };
        Waypoint::new(sign * -l, f, wrap_angle_rad(sign * h))
    }
}

/// Draws `count` candidate specs for this ego state into `out` (cleared first).
pub fn sample_specs(
    config: &SamplerConfig,
    ego: &EgoState,
    count: usize,
    seed: u64,
    out: &mut Vec<CandidateSpec>,
) -> Result<(), PlanError> {
    config.validate()?;
    ego.validate()?;
    out.clear();
    out.reserve(count);
    let mut rng = SplitMix64::new(seed);
    let k0 = ego.curvature_per_m;
    let side = if k0 < 0.0 { -1.0 } else { 1.0 };
    let circle_k = side * k0.abs().max(config.min_circle_curvature_per_m);
    let [p_line, p_circle, _] = config.shape_probs;
    for _ in 0..count {
        let accel_mps2 = rng.uniform(config.accel_min_mps2, config.accel_max_mps2);
        let keep = rng.unit() < config.keep_speed_prob;
        let drawn_speed = rng.uniform(0.0, config.speed_max_mps);
        let shape_u = rng.unit();
        let scale_m = rng.uniform(config.clothoid_scale_min_m, config.clothoid_scale_max_m);
        let mirrored = rng.unit() < config.mirror_prob;
        let speed_mps = if keep {
            ego.speed_mps.max(0.0)
        } else {
            drawn_speed
        };
        let shape = if shape_u < p_line {
            Shape::Line
        } else if shape_u < p_line + p_circle {
            Shape::Circle {
                curvature_per_m: circle_k,
            }
        } else {
            let entry_u = k0.abs() * scale_m / std::f64::consts::PI;
            Shape::Clothoid {
                scale_m,
                entry_u,
                entry_cs: fresnel(entry_u),
                turn_sign: side,
            }
        };
        out.push(CandidateSpec {
            shape,
            speed_mps,
            accel_mps2,
            mirrored,
        });
    }
    Ok(())
}

/// Evaluates specs at `stamps_s` into `out` (its candidates are replaced).
pub fn evaluate_specs(specs: &[CandidateSpec], stamps_s: &[f64], out: &mut Candidates) {
    out.set_stamps(stamps_s);
    let wps = out.waypoints_mut();
    wps.clear();
    wps.reserve(specs.len() * stamps_s.len());
    for spec in specs {
        wps.extend(stamps_s.iter().map(|&t| spec.waypoint_at(t)));
    }
}

/// A reusable sampler: draws specs and evaluates them without reallocating per frame.
#[derive(Debug, Clone, Default)]
pub struct Sampler {
    config: SamplerConfig,
    specs: Vec<CandidateSpec>,
}

impl Sampler {
    /// A sampler with this configuration (validated).
    pub fn new(config: SamplerConfig) -> Result<Self, PlanError> {
        config.validate()?;
        Ok(Self {
            config,
            specs: Vec::new(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SamplerConfig {
        &self.config
    }

    /// Draws `count` candidates for `ego` with `seed` and evaluates them at `stamps_s`
    /// (the coarse horizons, or [`crate::fine_stamps_s`]) into `out`.
    pub fn sample_into(
        &mut self,
        ego: &EgoState,
        count: usize,
        seed: u64,
        stamps_s: &[f64],
        out: &mut Candidates,
    ) -> Result<(), PlanError> {
        sample_specs(&self.config, ego, count, seed, &mut self.specs)?;
        evaluate_specs(&self.specs, stamps_s, out);
        Ok(())
    }

    /// The specs of the last [`Sampler::sample_into`] call, in candidate order.
    pub fn specs(&self) -> &[CandidateSpec] {
        &self.specs
    }
}

/// One-shot: `count` candidates (paper configuration) at `stamps_s`.
pub fn sample_candidates(
    ego: &EgoState,
    count: usize,
    seed: u64,
    stamps_s: &[f64],
) -> Result<Candidates, PlanError> {
    let mut s = Sampler::new(SamplerConfig::default())?;
    let mut out = Candidates::new(stamps_s.to_vec());
    s.sample_into(ego, count, seed, stamps_s, &mut out)?;
    Ok(out)
}
