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
//! - occ's defaults widen both at speed: circles draw their curvature from a window of
//!   ±1 m/s² lateral acceleration around κ₀ (`κ₀ ± 1 / max(v₀², 1)`), and the clothoid
//!   scale's upper bound grows to the spiral of 0.25 m/s³ lateral jerk (`sqrt(π v₀³ / 0.25)`,
//!   497 m at 27 m/s where the paper stops at 80 m), so a highway curve is followed, entered
//!   and left; shapes are 20 % lines, 40 % circles, 40 % clothoids, and nothing is mirrored
//!   (the windows and the two clothoid directions cover both sides, and a mirrored candidate
//!   would start with the opposite curvature);
//! - **relaxing clothoid** (occ's addition, a turn's exit): the same spiral entered at
//!   `u = -u₀` and mirrored to the side of κ₀, so the path starts with the ego's curvature
//!   and unwinds toward straight at the same rate (past straight it curves the other way).
//!
//! Every path starts along the ego's velocity, which a sensor ahead of the rear axle does not
//! point along in a turn ([`EgoState::slip_rad`], `atan(κ d)`: 5° for the simulated lidar
//! 0.7 m ahead in a 7.5 m turn, 0.3 m of lateral error after a second): the path is rotated
//! by the slip, the headings stay the body's.
//!
//! Arc length: `s(t) = v t + a t²/2` until the speed reaches 0, then constant (the
//! **fix**: the published code lets braking candidates run backwards).
//!
//! Speeds: the ego's current speed with probability `keep_speed_prob` (occ: 0.5, with the
//! acceleration drawn within ±1.5 m/s² of the ego's, `accel_window_mps2`), else uniform in
//! `[0, speed_max_mps)` (the paper) or, with `speed_window_mps = w > 0` (occ's default),
//! uniform in `[max(0, v₀ - w), max(speed_max_mps, v₀ + w))`: the paper's range for urban
//! speeds, and a window around the ego's speed where it drives faster (the highway's 27 m/s
//! is outside the paper's 0-15 m/s).
//!
//! **The prior candidate** ([`SamplerConfig::prior_first`], occ's default): candidate 0 is
//! the prior's trajectory ([`prior_spec`] of [`SamplerConfig::prior_model`], no draw): by
//! default [`constant_state_spec`], the ego keeping its speed and curvature, or with
//! [`PriorModel::ConstantAccel`] keeping its acceleration too. It is the reference of the
//! planner's tie-breaking [`crate::Prior`], so with a flat cost the plan is this candidate.
//!
//! Draws: one SplitMix64 stream seeded with the caller's seed, exactly six uniform draws
//! per drawn candidate in this order: acceleration, keep-speed coin, speed, shape, clothoid
//! scale, mirror coin (the clothoid's tighten/relax choice is the position of the shape draw
//! within the clothoid interval). So drawn candidate `i` of a seed is the same whatever the
//! count asked for; with the prior first it is candidate `i + 1`.

use serde::{Deserialize, Serialize};

use crate::fresnel::fresnel;
use crate::rng::SplitMix64;
use crate::{Candidates, EgoState, PlanError, Waypoint, wrap_angle_rad};

/// Sampler parameters; [`SamplerConfig::paper`] is the paper's, [`Default`] occ's (the
/// module documentation lists the differences).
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
    /// Half-width of the speed window around the ego's speed, m/s; 0 draws from
    /// `[0, speed_max_mps)` as the paper does.
    #[serde(default)]
    pub speed_window_mps: f64,
    /// Probability that a clothoid relaxes the ego's curvature instead of tightening it.
    #[serde(default)]
    pub clothoid_relax_prob: f64,
    /// Candidate 0 is the prior's trajectory ([`prior_spec`] of `prior_model`).
    #[serde(default)]
    pub prior_first: bool,
    /// The prior's motion model (candidate 0 with `prior_first`).
    #[serde(default)]
    pub prior_model: PriorModel,
    /// Circles: curvature uniform in `κ₀ ± a / max(v₀², 1)` (a window of lateral
    /// acceleration `a` around the ego's curvature, drawn with the clothoid-scale draw, which
    /// a circle does not use); 0 keeps the paper's single circle of curvature κ₀ (at least
    /// `min_circle_curvature_per_m` in magnitude).
    #[serde(default)]
    pub circle_lateral_accel_mps2: f64,
    /// Clothoids: the scale's upper bound grows to `sqrt(π v₀³ / j)`, the spiral whose
    /// lateral jerk at the ego's speed is `j`, where that exceeds `clothoid_scale_max_m`
    /// (the paper's 6-80 m spirals are sharp at highway speeds); 0 keeps the paper's bound.
    #[serde(default)]
    pub clothoid_jerk_mps3: f64,
    /// Candidates that keep the ego's speed draw their acceleration from `a₀ ± w` around the
    /// ego's (clamped to the acceleration bounds) instead of the whole range; 0 keeps the
    /// paper's uniform acceleration for them too.
    #[serde(default)]
    pub accel_window_mps2: f64,
}

/// occ's speed window, m/s: with accelerations of ±5 m/s² over 3 s the drawn speeds reach
/// 15 m/s either side of the ego's.
pub const SPEED_WINDOW_MPS: f64 = 10.0;
/// occ's window of lateral acceleration for circles, m/s².
pub const CIRCLE_LATERAL_ACCEL_MPS2: f64 = 1.0;
/// occ's acceleration window around the ego's, m/s².
pub const ACCEL_WINDOW_MPS2: f64 = 1.5;
/// occ's gentlest clothoid, as lateral jerk at the ego's speed, m/s³.
pub const CLOTHOID_JERK_MPS3: f64 = 0.25;

impl SamplerConfig {
    /// ALGORITHMS.md §6 as the paper has it: speeds U(0, 15) m/s, clothoids that only
    /// tighten, no prior candidate.
    pub fn paper() -> Self {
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
            speed_window_mps: 0.0,
            clothoid_relax_prob: 0.0,
            prior_first: false,
            prior_model: PriorModel::ConstantSpeed,
            circle_lateral_accel_mps2: 0.0,
            clothoid_jerk_mps3: 0.0,
            accel_window_mps2: 0.0,
        }
    }
}

impl Default for SamplerConfig {
    /// The paper's, with the prior candidate first, half the candidates keeping the ego's
    /// speed (accelerations within [`ACCEL_WINDOW_MPS2`] of the ego's), the others within
    /// [`SPEED_WINDOW_MPS`] of it, shapes 20 / 40 / 40 %, circles within
    /// [`CIRCLE_LATERAL_ACCEL_MPS2`] of lateral acceleration, clothoids up to
    /// [`CLOTHOID_JERK_MPS3`] of lateral jerk and half of them relaxing, no mirroring
    /// (RESULTS.md, "Candidate coverage", says what each step bought).
    fn default() -> Self {
        Self {
            mirror_prob: 0.0,
            keep_speed_prob: 0.5,
            shape_probs: [0.2, 0.4, 0.4],
            speed_window_mps: SPEED_WINDOW_MPS,
            circle_lateral_accel_mps2: CIRCLE_LATERAL_ACCEL_MPS2,
            clothoid_jerk_mps3: CLOTHOID_JERK_MPS3,
            accel_window_mps2: ACCEL_WINDOW_MPS2,
            clothoid_relax_prob: 0.5,
            prior_first: true,
            ..Self::paper()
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
            ("speed_window_mps", self.speed_window_mps),
            ("circle_lateral_accel_mps2", self.circle_lateral_accel_mps2),
            ("clothoid_jerk_mps3", self.clothoid_jerk_mps3),
            ("accel_window_mps2", self.accel_window_mps2),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(field, v, "must be finite and >= 0"));
            }
        }
        for (field, v) in [
            ("keep_speed_prob", self.keep_speed_prob),
            ("mirror_prob", self.mirror_prob),
            ("clothoid_relax_prob", self.clothoid_relax_prob),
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
    /// A clothoid (Euler spiral) entered at the ego's curvature: tightening (`entry_u ≥ 0`)
    /// or relaxing (`entry_u < 0`, the spiral run from `-u₀` toward 0).
    Clothoid {
        /// Scale α, metres: curvature `π σ / α²` at spiral arc σ.
        scale_m: f64,
        /// Fresnel argument at entry, `u₀ = σ₀ / α` (negated for a relaxing clothoid).
        entry_u: f64,
        /// Fresnel integrals at entry, `(C(u₀), S(u₀))`.
        entry_cs: (f64, f64),
        /// +1 turns left at the growing end of the spiral, -1 right (a relaxing clothoid
        /// of a left-turning ego has -1: it starts on the spiral's negative branch).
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
    /// The path starts along the ego's velocity, this angle left of its forward axis
    /// ([`EgoState::slip_rad`]); headings stay the body's.
    #[serde(default)]
    pub slip_rad: f64,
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
        let l = sign * l;
        if self.slip_rad == 0.0 {
            return Waypoint::new(-l, f, wrap_angle_rad(sign * h));
        }
        // the path's frame is the velocity's: rotated by the slip from the body's
        let (sb, cb) = self.slip_rad.sin_cos();
        let (fwd, left) = (cb * f - sb * l, sb * f + cb * l);
        Waypoint::new(-left, fwd, wrap_angle_rad(sign * h))
    }
}

/// The motion model of the planner's tie-breaking prior (the scorer's and `occ eval`'s
/// `--prior`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PriorModel {
    /// The ego keeps its speed and curvature ([`constant_state_spec`]), occ's default.
    #[default]
    ConstantSpeed,
    /// The ego keeps its curvature and its forward acceleration, clamped to
    /// ±[`PRIOR_ACCEL_LIMIT_MPS2`], until it stops ([`constant_accel_spec`]).
    ConstantAccel,
}

impl PriorModel {
    /// Both models, in the order of [`PriorModel::name`]'s list.
    pub const ALL: [Self; 2] = [Self::ConstantSpeed, Self::ConstantAccel];

    /// The command-line and report name: `constant-speed` or `constant-accel`.
    pub fn name(self) -> &'static str {
        match self {
            Self::ConstantSpeed => "constant-speed",
            Self::ConstantAccel => "constant-accel",
        }
    }
}

impl std::fmt::Display for PriorModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for PriorModel {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                format!("unknown prior {s:?}: expected constant-speed or constant-accel")
            })
    }
}

/// The constant-acceleration prior's bound on the ego's measured acceleration, m/s²: the
/// paper's sampler range, so that a noisy finite difference cannot send the prior off.
pub const PRIOR_ACCEL_LIMIT_MPS2: f64 = 5.0;

/// The prior: the ego keeping its current speed (never negative) and curvature for the
/// whole horizon, a circle (a line when the curvature is exactly 0) at zero acceleration.
pub fn constant_state_spec(ego: &EgoState) -> CandidateSpec {
    let k0 = ego.curvature_per_m;
    CandidateSpec {
        shape: if k0 == 0.0 {
            Shape::Line
        } else {
            Shape::Circle {
                curvature_per_m: k0,
            }
        },
        speed_mps: ego.speed_mps.max(0.0),
        accel_mps2: 0.0,
        mirrored: false,
        slip_rad: ego.slip_rad,
    }
}

/// The constant-acceleration prior: [`constant_state_spec`] with the ego's forward
/// acceleration (clamped to ±[`PRIOR_ACCEL_LIMIT_MPS2`]); a braking ego stops and stays.
pub fn constant_accel_spec(ego: &EgoState) -> CandidateSpec {
    CandidateSpec {
        accel_mps2: ego
            .accel_mps2
            .clamp(-PRIOR_ACCEL_LIMIT_MPS2, PRIOR_ACCEL_LIMIT_MPS2),
        ..constant_state_spec(ego)
    }
}

/// The prior of `model` for this ego state.
pub fn prior_spec(model: PriorModel, ego: &EgoState) -> CandidateSpec {
    match model {
        PriorModel::ConstantSpeed => constant_state_spec(ego),
        PriorModel::ConstantAccel => constant_accel_spec(ego),
    }
}

/// The constant-speed prior's waypoints at `stamps_s` ([`constant_state_spec`] evaluated
/// there).
pub fn constant_state_trajectory(ego: &EgoState, stamps_s: &[f64]) -> Vec<Waypoint> {
    prior_trajectory(PriorModel::ConstantSpeed, ego, stamps_s)
}

/// The waypoints of the prior of `model` at `stamps_s`.
pub fn prior_trajectory(model: PriorModel, ego: &EgoState, stamps_s: &[f64]) -> Vec<Waypoint> {
    let spec = prior_spec(model, ego);
    stamps_s.iter().map(|&t| spec.waypoint_at(t)).collect()
}

/// Draws `count` candidate specs for this ego state into `out` (cleared first); with
/// [`SamplerConfig::prior_first`] the first of them is the prior ([`prior_spec`]).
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
    let v0 = ego.speed_mps.max(0.0);
    let side = if k0 < 0.0 { -1.0 } else { 1.0 };
    let circle_k = side * k0.abs().max(config.min_circle_curvature_per_m);
    let [p_line, p_circle, p_clothoid] = config.shape_probs;
    let circle_window = config.circle_lateral_accel_mps2 / (v0 * v0).max(1.0);
    let scale_max_m = if config.clothoid_jerk_mps3 > 0.0 {
        config
            .clothoid_scale_max_m
            .max((std::f64::consts::PI * v0.powi(3) / config.clothoid_jerk_mps3).sqrt())
    } else {
        config.clothoid_scale_max_m
    };
    let (speed_lo, speed_hi) = if config.speed_window_mps > 0.0 {
        (
            (v0 - config.speed_window_mps).max(0.0),
            config.speed_max_mps.max(v0 + config.speed_window_mps),
        )
    } else {
        (0.0, config.speed_max_mps)
    };
    let drawn = if config.prior_first && count > 0 {
        out.push(prior_spec(config.prior_model, ego));
        count - 1
    } else {
        count
    };
    let a0 = ego
        .accel_mps2
        .clamp(config.accel_min_mps2, config.accel_max_mps2);
    for _ in 0..drawn {
        let accel_u = rng.unit();
        let keep = rng.unit() < config.keep_speed_prob;
        let accel_mps2 = if keep && config.accel_window_mps2 > 0.0 {
            (a0 + (2.0 * accel_u - 1.0) * config.accel_window_mps2)
                .clamp(config.accel_min_mps2, config.accel_max_mps2)
        } else {
            config.accel_min_mps2 + (config.accel_max_mps2 - config.accel_min_mps2) * accel_u
        };
        let drawn_speed = rng.uniform(speed_lo, speed_hi);
        let shape_u = rng.unit();
        let scale_u = rng.unit();
        let scale_m =
            config.clothoid_scale_min_m + (scale_max_m - config.clothoid_scale_min_m) * scale_u;
        let mirrored = rng.unit() < config.mirror_prob;
        let speed_mps = if keep { v0 } else { drawn_speed };
        let shape = if shape_u < p_line {
            Shape::Line
        } else if shape_u < p_line + p_circle {
            let curvature_per_m = if circle_window > 0.0 {
                k0 + (2.0 * scale_u - 1.0) * circle_window
            } else {
                circle_k
            };
            Shape::Circle { curvature_per_m }
        } else {
            let u0 = k0.abs() * scale_m / std::f64::consts::PI;
            // where the draw falls within the clothoid interval picks tighten or relax
            let within = (shape_u - p_line - p_circle) / p_clothoid.max(f64::MIN_POSITIVE);
            let (entry_u, turn_sign) = if within < config.clothoid_relax_prob {
                (-u0, -side)
            } else {
                (u0, side)
            };
            Shape::Clothoid {
                scale_m,
                entry_u,
                entry_cs: fresnel(entry_u),
                turn_sign,
            }
        };
        out.push(CandidateSpec {
            shape,
            speed_mps,
            accel_mps2,
            mirrored,
            slip_rad: ego.slip_rad,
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

/// One-shot: `count` candidates (occ's default configuration) at `stamps_s`.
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
