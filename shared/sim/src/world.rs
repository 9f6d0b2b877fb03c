//! The in-process simulation: the scene stepped in time and swept by the LiDAR.

use std::collections::{BTreeMap, VecDeque};

use nalgebra::{Translation3, UnitQuaternion, Vector3};
use occ_geom::{ObjectBox, Pose, pose_from_xyz_yaw};

use crate::lidar::{Caster, Returns};
use crate::path::PathPose;
use crate::rng::Rng;
use crate::scene::{self, Scene};
use crate::{
    BASE_FRAME, LIDAR_FORWARD_M, START_TIME_NS, STEP_NS, SWEEP_OFFSET_NS, SimConfig, SimError,
    TF_PERIOD_NS,
};

/// One simulated sweep.
#[derive(Debug, Clone)]
pub struct SimSweep {
    /// Sweep number, from 0.
    pub index: u64,
    /// Log time of the sweep, nanoseconds (every ray is cast at this time).
    pub time_ns: i64,
    /// Returns in the sensor frame (x right, y forward, z up), metres, ordered by azimuth
    /// step (counter-clockwise from +x) and within a step by beam, lowest first. A ray that
    /// hits nothing within range (or whose return is dropped) gives no point.
    pub points_sensor: Vec<[f32; 3]>,
    /// Intensity per point, 0 to 255.
    pub intensity: Vec<f32>,
    /// Per point: true for a return from the ground plane (ground truth for ground
    /// segmentation), false for one from a box.
    pub is_ground: Vec<bool>,
    /// Sensor pose at `time_ns`.
    pub world_from_sensor: Pose,
    /// Every object box at `time_ns`, world frame, the ego excluded. Ids are stable
    /// over time and the order is the same in every sweep.
    pub boxes: Vec<ObjectBox>,
    /// Speed of the ego at `time_ns`, m/s.
    pub ego_speed_mps: f64,
}

/// The simulation: build it with [`World::new`], then take sweeps with
/// [`World::next_sweep`].
#[derive(Debug)]
pub struct World {
    config: SimConfig,
    scene: Scene,
    /// Integration steps done; the traffic state is at `steps * STEP_NS`.
    steps: i64,
    next_sweep: u64,
    total_sweeps: u64,
    period_ns: i64,
    caster: Caster,
    base_from_sensor: Pose,
    /// `world_from_base` on the 50 Hz grid, not yet taken by the writer.
    pending_poses: VecDeque<(i64, Pose)>,
}

fn pose_2d(p: PathPose, z_m: f64) -> Pose {
    pose_from_xyz_yaw(p.x_m, p.y_m, z_m, p.yaw_rad)
}

impl World {
    /// Validates `config` and builds its scene.
    pub fn new(config: &SimConfig) -> Result<World, SimError> {
        config.validate()?;
        let scene = scene::build(config.scenario, config.seed, config.duration_s);
        let base_from_sensor = Pose::from_parts(
            Translation3::new(0.0, LIDAR_FORWARD_M, config.lidar.mount_height_m),
            // nose down: the forward axis (y) turns toward -z, about the x axis (right)
            UnitQuaternion::from_axis_angle(
                &Vector3::x_axis(),
                -config.lidar.pitch_deg.to_radians(),
            ),
        );
        let mut world = World {
            config: config.clone(),
            scene,
            steps: 0,
            next_sweep: 0,
            total_sweeps: config.total_sweeps(),
            period_ns: config.lidar.period_ns(),
            caster: Caster::new(&config.lidar),
            base_from_sensor,
            pending_poses: VecDeque::new(),
        };
        let first = world.world_from_base(0.0);
        world.pending_poses.push_back((START_TIME_NS, first));
        tracing::debug!(
            scenario = config.scenario.name(),
            seed = config.seed,
            statics = world.scene.statics.len(),
            vehicles = world.scene.traffic.vehicles.len(),
            pedestrians = world.scene.traffic.pedestrians.len(),
            sweeps = world.total_sweeps,
            "sim world built"
        );
        Ok(world)
    }

    /// The configuration it runs.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// Number of sweeps it will produce.
    pub fn total_sweeps(&self) -> u64 {
        self.total_sweeps
    }

    /// The fixed mounting of the sensor on the ego (`base_link`).
    pub fn base_from_sensor(&self) -> Pose {
        self.base_from_sensor
    }

    /// The metadata the log carries (record `occ.sim`).
    pub fn metadata(&self) -> BTreeMap<String, String> {
        let c = &self.config;
        let l = &c.lidar;
        let mut m = BTreeMap::new();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_string(), v);
        };
        put(
            "generator",
            format!("occ-sim {}", env!("CARGO_PKG_VERSION")),
        );
        put("scenario", c.scenario.name().to_string());
        put("seed", c.seed.to_string());
        put("duration_s", c.duration_s.to_string());
        put("sweeps", self.total_sweeps.to_string());
        put("start_time_ns", START_TIME_NS.to_string());
        put("sweep_offset_ns", SWEEP_OFFSET_NS.to_string());
        put("sweep_model", "instantaneous".to_string());
        put("tf_rate_hz", (1e9 / TF_PERIOD_NS as f64).to_string());
        put("base_frame", BASE_FRAME.to_string());
        put("lidar.beams", l.beams.to_string());
        if !l.elevations_deg.is_empty() {
            let table: Vec<String> = l.elevations_deg.iter().map(|e| format!("{e:.4}")).collect();
            put("lidar.elevations_deg", table.join(","));
        }
        put("lidar.elevation_min_deg", l.elevation_min_deg.to_string());
        put("lidar.elevation_max_deg", l.elevation_max_deg.to_string());
        put("lidar.azimuth_steps", l.azimuth_steps.to_string());
        put("lidar.rate_hz", l.rate_hz.to_string());
        put("lidar.max_range_m", l.max_range_m.to_string());
        put("lidar.range_noise_m", l.range_noise_m.to_string());
        put("lidar.dropout_prob", l.dropout_prob.to_string());
        put("lidar.mount_height_m", l.mount_height_m.to_string());
        put("lidar.pitch_deg", l.pitch_deg.to_string());
        put("lidar.forward_m", LIDAR_FORWARD_M.to_string());
        m
    }

    fn time_s(steps: i64) -> f64 {
        (steps * STEP_NS) as f64 * 1e-9
    }

    /// `world_from_base` with the ego's reference at interpolation `alpha` between the
    /// previous and the current step.
    fn world_from_base(&self, alpha: f64) -> Pose {
        match self.scene.traffic.vehicles.first() {
            Some(e) => {
                let s = e.prev_s_m + (e.s_m - e.prev_s_m) * alpha;
                pose_2d(e.path.pose_at(s), 0.0)
            }
            None => Pose::identity(),
        }
    }

    /// Steps until the current state lies after simulation time `t_ns`.
    fn advance_past(&mut self, t_ns: i64) {
        let dt_s = STEP_NS as f64 * 1e-9;
        while self.steps * STEP_NS <= t_ns {
            self.scene.traffic.step(World::time_s(self.steps), dt_s);
            self.steps += 1;
            let now_ns = self.steps * STEP_NS;
            if now_ns % TF_PERIOD_NS == 0 {
                let pose = self.world_from_base(1.0);
                self.pending_poses.push_back((START_TIME_NS + now_ns, pose));
            }
        }
    }

    /// Takes the `world_from_base` samples up to log time `time_ns`.
    pub(crate) fn take_poses_until(&mut self, time_ns: i64) -> Vec<(i64, Pose)> {
        let mut out = Vec::new();
        while let Some(&(t, p)) = self.pending_poses.front() {
            if t > time_ns {
                break;
            }
            out.push((t, p));
            self.pending_poses.pop_front();
        }
        out
    }

    /// Steps on to the first transform at or after the last sweep and takes every
    /// remaining sample, so that every sweep time is bracketed by transforms.
    pub(crate) fn take_final_poses(&mut self) -> Vec<(i64, Pose)> {
        let last_ns =
            SWEEP_OFFSET_NS + (self.total_sweeps.saturating_sub(1) as i64) * self.period_ns;
        let end_ns = (last_ns / TF_PERIOD_NS + 1) * TF_PERIOD_NS;
        self.advance_past(end_ns - 1);
        self.take_poses_until(i64::MAX)
    }

    /// Advances to the next sweep and returns it; `None` after the last one.
    pub fn next_sweep(&mut self) -> Option<SimSweep> {
        if self.next_sweep >= self.total_sweeps {
            return None;
        }
        let index = self.next_sweep;
        self.next_sweep += 1;
        let t_ns = SWEEP_OFFSET_NS + index as i64 * self.period_ns;
        self.advance_past(t_ns);
        // The state is at `steps`; the sweep lies in the step before it.
        let prev_ns = (self.steps - 1) * STEP_NS;
        let alpha = ((t_ns - prev_ns) as f64 / STEP_NS as f64).clamp(0.0, 1.0);
        let t_s = t_ns as f64 * 1e-9;

        let world_from_base = self.world_from_base(alpha);
        let world_from_sensor = world_from_base * self.base_from_sensor;
        let traffic = &self.scene.traffic;
        let ego_speed_mps = traffic
            .vehicles
            .first()
            .map_or(0.0, |e| e.prev_v_mps + (e.v_mps - e.prev_v_mps) * alpha);

        let mut boxes = Vec::with_capacity(
            self.scene.statics.len() + traffic.vehicles.len() + traffic.pedestrians.len(),
        );
        let mut reflectivity = Vec::with_capacity(boxes.capacity());
        for s in &self.scene.statics {
            boxes.push(s.bx.clone());
            reflectivity.push(s.reflectivity);
        }
        for v in traffic.vehicles.iter().skip(1) {
            let s = v.prev_s_m + (v.s_m - v.prev_s_m) * alpha;
            let c = v.centre_at(s);
            boxes.push(ObjectBox {
                id: v.id.clone(),
                label: v.label.to_string(),
                frame_from_box: pose_2d(c, 0.5 * v.size_m[2]),
                size_m: Vector3::from(v.size_m),
            });
            reflectivity.push(v.reflectivity);
        }
        for p in &traffic.pedestrians {
            let xy = p.position_at(t_s);
            boxes.push(ObjectBox {
                id: p.id.clone(),
                label: "pedestrian".to_string(),
                frame_from_box: pose_from_xyz_yaw(xy[0], xy[1], 0.5 * p.size_m[2], p.yaw_rad),
                size_m: Vector3::from(p.size_m),
            });
            reflectivity.push(p.reflectivity);
        }

        let targets: Vec<(&ObjectBox, f64)> = boxes.iter().zip(reflectivity).collect();
        let mut rng = Rng::stream(self.config.seed, 0x5EED_0000_0000 + index);
        let mut returns = Returns::default();
        self.caster
            .cast(&world_from_sensor, &targets, &mut rng, &mut returns);
        tracing::trace!(index, points = returns.points_sensor.len(), "sweep cast");

        Some(SimSweep {
            index,
            time_ns: START_TIME_NS + t_ns,
            points_sensor: returns.points_sensor,
            intensity: returns.intensity,
            is_ground: returns.is_ground,
            world_from_sensor,
            boxes,
            ego_speed_mps,
        })
    }
}

impl Iterator for World {
    type Item = SimSweep;

    /// The same as [`World::next_sweep`].
    fn next(&mut self) -> Option<SimSweep> {
        self.next_sweep()
    }
}
