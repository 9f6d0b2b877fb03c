//! The synthetic world: a procedural driving scene and a spinning LiDAR raycast in 3D,
//! written as an occ log (DESIGN.md, "Synthetic world").
//!
//! - **Scene**: a named [`Scenario`] (highway, urban intersection, parking lot) of
//!   buildings, parked and moving vehicles, pedestrians, poles, barriers and vegetation,
//!   all oriented boxes standing on the ground plane (world z = 0). Vehicles follow paths
//!   of lines and arcs with an IDM car-following model (leaders found along the path,
//!   red lights, curve speed limits, scripted braking); pedestrians walk straight lines.
//!   The whole world is integrated at a fixed 10 ms step.
//! - **Ego**: a vehicle like the others whose `base_link` (rear axle, on the ground) follows
//!   its path; body +y is forward. It has no body in the point cloud.
//! - **Sensor**: a spinning multi-beam LiDAR ([`LidarConfig`]) `mount_height_m` above
//!   `base_link` and [`LIDAR_FORWARD_M`] ahead of it, frame x right, y forward, z up.
//!   **Simplification: a sweep is instantaneous** — every ray is cast from the pose of the
//!   sweep time against the world at that time, so there is no rolling-shutter (motion)
//!   distortion within a sweep. Rays hit the nearest box or the ground within
//!   `max_range_m`; a ray that hits nothing gives no point. Range noise is Gaussian,
//!   dropout independent per return; intensity is `255 * reflectivity * (0.2 + 0.8 cos θ)`
//!   with a reflectivity per label (and per object) and θ the incidence angle.
//! - **Log** ([`write_log`]): per sweep a `foxglove.PointCloud` (x, y, z, intensity, frame
//!   `topics.sensor_frame`) and a `foxglove.SceneUpdate` of all object boxes (world frame,
//!   stable ids, the label in [`occ_geom::ObjectBox::label`]); `world -> base_link`
//!   transforms at 50 Hz on a grid that is offset from the sweep times (readers must
//!   interpolate); one static `base_link -> lidar` transform; a metadata record `occ.sim`.
//!
//! Scenery is generated along the ego's route for the configured duration (at most 6 km of
//! road); each block of the scene draws from its own random stream, so a longer log of the
//! same seed begins exactly like a shorter one. Known simplifications: pedestrians walk
//! their lines without yielding (vehicles yield to them), so a walker may rarely brush a
//! vehicle's side; vehicles do not change lanes.
//!
//! Every random draw comes from a SplitMix64/xoshiro256** generator of this crate seeded
//! by [`SimConfig::seed`], in a fixed order: the same configuration gives the same file,
//! byte for byte.

mod lidar;
mod path;
mod rng;
mod scene;
mod traffic;
mod world;
mod writer;

use std::path::PathBuf;

pub use world::{SimSweep, World};
pub use writer::{SimSummary, write_log};

/// Name of the vehicle frame between `world` and the sensor.
pub const BASE_FRAME: &str = "base_link";
/// How far the sensor sits ahead of `base_link`, metres.
pub const LIDAR_FORWARD_M: f64 = 0.7;
/// Log time of simulation time 0, nanoseconds since the Unix epoch (2023-11-14T22:13:20Z).
pub const START_TIME_NS: i64 = 1_700_000_000_000_000_000;
/// Integration step of the world, nanoseconds.
pub const STEP_NS: i64 = 10_000_000;
/// Period of the `world -> base_link` transforms (50 Hz), nanoseconds.
pub const TF_PERIOD_NS: i64 = 20_000_000;
/// Sweep `k` is at simulation time `SWEEP_OFFSET_NS + k * period`: off the transform grid.
pub const SWEEP_OFFSET_NS: i64 = 7_000_000;
/// Longest log the simulator writes, seconds.
pub const MAX_DURATION_S: f64 = 3600.0;

/// Why a simulation could not run.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A configuration value is out of range.
    #[error("sim config: {field} = {value} is invalid: {reason}")]
    InvalidConfig {
        /// The offending field, e.g. `lidar.beams`.
        field: &'static str,
        /// Its value, as written.
        value: String,
        /// What it must be.
        reason: &'static str,
    },
    /// No scenario of that name.
    #[error("unknown scenario {name:?} (known: highway, urban, parking)")]
    UnknownScenario {
        /// The name asked for.
        name: String,
    },
    /// Writing the log failed.
    #[error("writing the log {}", path.display())]
    Log {
        /// The log file.
        path: PathBuf,
        /// The writer's error (boxed: it is large).
        #[source]
        source: Box<occ_log::LogError>,
    },
}

/// The named scenarios.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Scenario {
    /// A divided three-lane highway with gentle curves; the ego cruises at about 27 m/s
    /// behind a lead car that brakes hard (to 5-8 m/s) and speeds up again.
    Highway,
    /// A city intersection: the ego follows a lead car, stops behind it at a red light,
    /// then turns right when it is green; cross traffic turning and going straight,
    /// buildings, parked cars, pedestrians on the sidewalks and on the crosswalks.
    #[default]
    Urban,
    /// A parking lot: rows of parked cars, a slow ego driving a serpentine through the
    /// aisles with U-turns, a few slow cars, pedestrians on a walkway and by the store.
    Parking,
}

impl Scenario {
    /// Every scenario, for listing.
    pub const ALL: [Scenario; 3] = [Scenario::Highway, Scenario::Urban, Scenario::Parking];

    /// The scenario's name, as on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Scenario::Highway => "highway",
            Scenario::Urban => "urban",
            Scenario::Parking => "parking",
        }
    }

    /// Parses a scenario name.
    pub fn from_name(name: &str) -> Result<Scenario, SimError> {
        Scenario::ALL
            .into_iter()
            .find(|s| s.name() == name)
            .ok_or_else(|| SimError::UnknownScenario {
                name: name.to_string(),
            })
    }

    /// One line on what happens in it.
    pub fn description(self) -> &'static str {
        match self {
            Scenario::Highway => {
                "multi-lane highway, gentle curves, a lead car brakes hard and the ego brakes behind it"
            }
            Scenario::Urban => {
                "intersection: the ego stops behind a lead car at a red light, then turns right; cross traffic, parked cars, pedestrians"
            }
            Scenario::Parking => {
                "parking lot: rows of parked cars, a slow ego turning through the aisles, walking pedestrians"
            }
        }
    }
}

/// The sensors `occ sim --lidar` knows ([`LidarConfig::named`]).
pub const LIDAR_NAMES: [&str; 3] = ["sim32", "hdl64", "os128"];

/// The spinning LiDAR.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarConfig {
    /// Number of beams (rings), evenly spaced in elevation unless `elevations_deg` lists
    /// them.
    pub beams: usize,
    /// The beams' elevations, degrees, lowest first (a sensor's beam table); empty: `beams`
    /// evenly spaced over `[elevation_min_deg, elevation_max_deg]`.
    pub elevations_deg: Vec<f64>,
    /// Elevation of the lowest beam, degrees (negative: down).
    pub elevation_min_deg: f64,
    /// Elevation of the highest beam, degrees.
    pub elevation_max_deg: f64,
    /// Firings per revolution (azimuth columns), evenly spaced over 360 degrees.
    pub azimuth_steps: usize,
    /// Sweeps per second.
    pub rate_hz: f64,
    /// Returns beyond this range are not reported, metres.
    pub max_range_m: f64,
    /// Standard deviation of the Gaussian range noise, metres (0: none).
    pub range_noise_m: f64,
    /// Probability that a return is dropped.
    pub dropout_prob: f64,
    /// Height of the sensor above `base_link` (on the ground), metres.
    pub mount_height_m: f64,
    /// Pitch of the sensor on its mount, degrees, positive nose down (0: level).
    pub pitch_deg: f64,
}

impl Default for LidarConfig {
    /// 32 beams from -30 to +10 degrees, 1024 steps, 10 Hz, 100 m, 2 cm noise, 1 %
    /// dropout, mounted 1.84 m up (ALGORITHMS.md §3).
    fn default() -> Self {
        LidarConfig {
            beams: 32,
            elevations_deg: Vec::new(),
            elevation_min_deg: -30.0,
            elevation_max_deg: 10.0,
            azimuth_steps: 1024,
            rate_hz: 10.0,
            max_range_m: 100.0,
            range_noise_m: 0.02,
            dropout_prob: 0.01,
            mount_height_m: 1.84,
            pitch_deg: 0.0,
        }
    }
}

impl LidarConfig {
    /// An upsampled sensor for benchmarks: 128 beams x 1024 steps over the same field of
    /// view (about 100k points per urban sweep).
    pub fn dense() -> LidarConfig {
        LidarConfig {
            beams: 128,
            ..LidarConfig::default()
        }
    }

    /// A named sensor (`occ sim --lidar NAME`, [`LIDAR_NAMES`]), 10 Hz, mounted 1.84 m up
    /// (change `mount_height_m` for another mounting); the vertical angles are the
    /// datasheets' nominal ones:
    /// - `sim32`: the default, 32 beams evenly from -30 to +10 degrees, 1024 columns
    ///   (about 31k points an urban sweep);
    /// - `hdl64`: a Velodyne HDL-64E-like table, 64 beams over +2.0 .. -24.33 degrees: the
    ///   upper block of 32 from +2.0 down in steps of 1/3 degree, the lower block of 32
    ///   from -8.83 down in steps of 1/2 degree; 2048 columns (0.18 degree at 10 Hz), 120 m
    ///   (at most 131,072 returns a sweep);
    /// - `os128`: an Ouster OS1-128-like table, 128 beams evenly over +-22.5 degrees
    ///   (0.354 degree apart), 2048 columns, 120 m (at most 262,144 returns a sweep).
    pub fn named(name: &str) -> Result<LidarConfig, SimError> {
        let base = LidarConfig::default();
        match name {
            "sim32" => Ok(base),
            "hdl64" => {
                let upper = (0..32).map(|k| 2.0 - f64::from(k) / 3.0);
                let lower = (0..32).map(|k| -8.83 - 0.5 * f64::from(k));
                let mut elevations_deg: Vec<f64> = upper.chain(lower).collect();
                elevations_deg.sort_by(f64::total_cmp);
                Ok(LidarConfig::with_table(base, elevations_deg))
            }
            "os128" => {
                let elevations_deg = (0..128)
                    .map(|k| -22.5 + 45.0 * f64::from(k) / 127.0)
                    .collect();
                Ok(LidarConfig::with_table(base, elevations_deg))
            }
            other => Err(SimError::InvalidConfig {
                field: "lidar",
                value: other.to_string(),
                reason: "unknown sensor; known: sim32, hdl64, os128",
            }),
        }
    }

    fn with_table(base: LidarConfig, elevations_deg: Vec<f64>) -> LidarConfig {
        LidarConfig {
            beams: elevations_deg.len(),
            elevation_min_deg: elevations_deg.first().copied().unwrap_or(0.0),
            elevation_max_deg: elevations_deg.last().copied().unwrap_or(0.0),
            elevations_deg,
            azimuth_steps: 2048,
            max_range_m: 120.0,
            ..base
        }
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |field: &'static str, value: String, reason: &'static str| {
            Err(SimError::InvalidConfig {
                field,
                value,
                reason,
            })
        };
        if !(1..=4096).contains(&self.beams) {
            return bad("lidar.beams", self.beams.to_string(), "must be in 1..=4096");
        }
        if !(1..=65536).contains(&self.azimuth_steps) {
            return bad(
                "lidar.azimuth_steps",
                self.azimuth_steps.to_string(),
                "must be in 1..=65536",
            );
        }
        if self.beams * self.azimuth_steps > 16 << 20 {
            return bad(
                "lidar.beams",
                self.beams.to_string(),
                "beams * azimuth_steps must be at most 16777216",
            );
        }
        for (field, v) in [
            ("lidar.elevation_min_deg", self.elevation_min_deg),
            ("lidar.elevation_max_deg", self.elevation_max_deg),
        ] {
            if !(v.is_finite() && v > -89.0 && v < 89.0) {
                return bad(
                    field,
                    v.to_string(),
                    "must be finite, strictly between -89 and 89",
                );
            }
        }
        if !self.elevations_deg.is_empty() {
            let table = &self.elevations_deg;
            if table.len() != self.beams {
                return bad(
                    "lidar.elevations_deg",
                    format!("{} entries", table.len()),
                    "must list exactly lidar.beams elevations",
                );
            }
            let sorted = table.windows(2).all(|w| w[0] <= w[1]);
            let inside = table
                .iter()
                .all(|&e| e >= self.elevation_min_deg && e <= self.elevation_max_deg);
            if !sorted || !inside {
                return bad(
                    "lidar.elevations_deg",
                    format!("{table:?}"),
                    "must be sorted, lowest first, within [elevation_min_deg, elevation_max_deg]",
                );
            }
        }
        if self.elevation_min_deg > self.elevation_max_deg {
            return bad(
                "lidar.elevation_min_deg",
                self.elevation_min_deg.to_string(),
                "must not exceed lidar.elevation_max_deg",
            );
        }
        if !(self.rate_hz.is_finite() && self.rate_hz >= 0.1 && self.rate_hz <= 1000.0) {
            return bad(
                "lidar.rate_hz",
                self.rate_hz.to_string(),
                "must be in [0.1, 1000]",
            );
        }
        if !(self.max_range_m.is_finite() && self.max_range_m > 0.0 && self.max_range_m <= 10_000.0)
        {
            return bad(
                "lidar.max_range_m",
                self.max_range_m.to_string(),
                "must be in (0, 10000]",
            );
        }
        if !(self.range_noise_m.is_finite() && (0.0..=10.0).contains(&self.range_noise_m)) {
            return bad(
                "lidar.range_noise_m",
                self.range_noise_m.to_string(),
                "must be in [0, 10]",
            );
        }
        if !(self.dropout_prob.is_finite() && (0.0..1.0).contains(&self.dropout_prob)) {
            return bad(
                "lidar.dropout_prob",
                self.dropout_prob.to_string(),
                "must be in [0, 1)",
            );
        }
        if !(self.mount_height_m.is_finite()
            && self.mount_height_m > 0.0
            && self.mount_height_m <= 10.0)
        {
            return bad(
                "lidar.mount_height_m",
                self.mount_height_m.to_string(),
                "must be in (0, 10]",
            );
        }
        if !(self.pitch_deg.is_finite() && self.pitch_deg.abs() <= 30.0) {
            return bad(
                "lidar.pitch_deg",
                self.pitch_deg.to_string(),
                "must be in [-30, 30]",
            );
        }
        Ok(())
    }

    /// The sweep period, nanoseconds.
    pub fn period_ns(&self) -> i64 {
        (1e9 / self.rate_hz).round() as i64
    }
}

/// Everything a simulation needs.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Which scene.
    pub scenario: Scenario,
    /// Seed of every random draw.
    pub seed: u64,
    /// Length of the log, seconds.
    pub duration_s: f64,
    /// The sensor.
    pub lidar: LidarConfig,
    /// Topic and frame names of the log.
    pub topics: occ_log::LogTopics,
    /// Foxglove protobuf (occ's own) or a ROS 2 bag (CDR, ROS frames).
    pub format: occ_log::LogFormat,
}

impl Default for SimConfig {
    /// The urban scenario, seed 0, 60 s, the default sensor and topics.
    fn default() -> Self {
        SimConfig::new(Scenario::Urban, 0, 60.0)
    }
}

impl SimConfig {
    /// A configuration with the default sensor and topics.
    pub fn new(scenario: Scenario, seed: u64, duration_s: f64) -> SimConfig {
        SimConfig {
            scenario,
            seed,
            duration_s,
            lidar: LidarConfig::default(),
            topics: occ_log::LogTopics::default(),
            format: occ_log::LogFormat::Foxglove,
        }
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), SimError> {
        let d = self.duration_s;
        if !(d.is_finite() && d > 0.0 && d <= MAX_DURATION_S) {
            return Err(SimError::InvalidConfig {
                field: "duration_s",
                value: d.to_string(),
                reason: "must be finite, > 0 and at most 3600",
            });
        }
        self.lidar.validate()?;
        if self.total_sweeps() == 0 {
            return Err(SimError::InvalidConfig {
                field: "duration_s",
                value: d.to_string(),
                reason: "must cover at least one sweep (the first is 7 ms after the start)",
            });
        }
        let t = &self.topics;
        for (field, name) in [
            ("topics.points", &t.points),
            ("topics.tf", &t.tf),
            ("topics.boxes", &t.boxes),
            ("topics.world_frame", &t.world_frame),
            ("topics.sensor_frame", &t.sensor_frame),
        ] {
            if name.is_empty() {
                return Err(SimError::InvalidConfig {
                    field,
                    value: String::new(),
                    reason: "must not be empty",
                });
            }
        }
        for (field, name) in [
            ("topics.world_frame", &t.world_frame),
            ("topics.sensor_frame", &t.sensor_frame),
        ] {
            if name == BASE_FRAME {
                return Err(SimError::InvalidConfig {
                    field,
                    value: name.clone(),
                    reason: "must differ from the simulator's base_link frame",
                });
            }
        }
        if t.world_frame == t.sensor_frame {
            return Err(SimError::InvalidConfig {
                field: "topics.sensor_frame",
                value: t.sensor_frame.clone(),
                reason: "must differ from topics.world_frame",
            });
        }
        Ok(())
    }

    /// Number of sweeps in the log: those at `SWEEP_OFFSET_NS + k * period < duration`.
    pub fn total_sweeps(&self) -> u64 {
        let duration_ns = (self.duration_s * 1e9).round();
        let period_ns = self.lidar.period_ns();
        if !(duration_ns.is_finite() && period_ns > 0) {
            return 0;
        }
        let duration_ns = duration_ns as i64;
        if duration_ns <= SWEEP_OFFSET_NS {
            return 0;
        }
        ((duration_ns - SWEEP_OFFSET_NS - 1) / period_ns + 1) as u64
    }
}

#[cfg(test)]
mod tests;
