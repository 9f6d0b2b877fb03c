//! Procedural scenes: the static world (buildings, parked vehicles, poles, barriers,
//! vegetation) and the moving agents of each scenario. Everything random comes from the
//! scene's own seeded stream, drawn in a fixed order.

use std::collections::BTreeMap;
use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::Vector3;
use occ_geom::{ObjectBox, pose_from_xyz_yaw};

use crate::Scenario;
use crate::path::{Path, PathBuilder, PathPose};
use crate::rng::Rng;
use crate::traffic::{Idm, Pedestrian, Signal, SpeedEvent, StopLine, Traffic, Vehicle};

/// Scenery is generated along at most this much road; beyond it the world is bare ground.
const MAX_SCENERY_M: f64 = 6000.0;

/// The ego's body: width, length, height, metres.
pub(crate) const EGO_SIZE_M: [f64; 3] = [1.9, 4.0, 1.6];
/// How far the ego's box centre lies ahead of `base_link` (the rear axle), metres.
pub(crate) const EGO_CENTRE_AHEAD_M: f64 = 1.2;

/// A static object with its lidar reflectivity.
#[derive(Debug, Clone)]
pub(crate) struct StaticObject {
    /// The box, world frame.
    pub bx: ObjectBox,
    /// Reflectivity in [0, 1].
    pub reflectivity: f64,
}

/// A whole scene.
#[derive(Debug, Clone)]
pub(crate) struct Scene {
    /// Static objects.
    pub statics: Vec<StaticObject>,
    /// Moving agents; vehicle 0 is the ego.
    pub traffic: Traffic,
}

/// Base reflectivity of a label.
pub(crate) fn base_reflectivity(label: &str) -> f64 {
    match label {
        "car" => 0.5,
        "truck" | "bus" => 0.45,
        "pedestrian" => 0.3,
        "building" => 0.35,
        "pole" => 0.6,
        "barrier" => 0.75,
        "vegetation" => 0.25,
        _ => 0.4,
    }
}

struct Builder {
    seed: u64,
    /// Streams handed out so far by [`Builder::fresh_stream`].
    streams: u64,
    rng: Rng,
    statics: Vec<StaticObject>,
    counters: BTreeMap<&'static str, usize>,
    traffic: Traffic,
}

impl Builder {
    /// Switches to the next random stream. Each block of the scene (a row of buildings, a
    /// group of agents) draws from its own stream, so that a longer log only extends the
    /// rows that depend on its length and leaves every other draw as it was.
    fn fresh_stream(&mut self) {
        self.streams += 1;
        self.rng = Rng::stream(self.seed, self.streams);
    }

    /// Switches to a stream named by `tag` (for blocks whose number depends on the length).
    fn tagged_stream(&mut self, tag: u64) {
        self.rng = Rng::stream(self.seed, 1 << 32 | tag);
    }

    fn new_id(&mut self, label: &'static str) -> String {
        let n = self.counters.entry(label).or_insert(0);
        let id = format!("{label}-{n:03}");
        *n += 1;
        id
    }

    fn reflectivity(&mut self, label: &str) -> f64 {
        (base_reflectivity(label) * self.rng.range(0.8, 1.2)).clamp(0.02, 1.0)
    }

    /// A static box standing on the ground, centred at `at` (x, y, heading).
    fn add_static(&mut self, label: &'static str, at: PathPose, size_m: [f64; 3]) {
        let id = self.new_id(label);
        let reflectivity = self.reflectivity(label);
        self.statics.push(StaticObject {
            bx: ObjectBox {
                id,
                label: label.to_string(),
                frame_from_box: pose_from_xyz_yaw(at.x_m, at.y_m, 0.5 * size_m[2], at.yaw_rad),
                size_m: Vector3::new(size_m[0], size_m[1], size_m[2]),
            },
            reflectivity,
        });
    }

    /// A random passenger car or van: (label, size).
    fn car_body(&mut self, van_prob: f64) -> (&'static str, [f64; 3]) {
        if self.rng.chance(van_prob) {
            (
                "truck",
                [
                    self.rng.range(1.95, 2.1),
                    self.rng.range(5.2, 6.4),
                    self.rng.range(2.2, 2.8),
                ],
            )
        } else {
            (
                "car",
                [
                    self.rng.range(1.75, 1.95),
                    self.rng.range(4.2, 4.9),
                    self.rng.range(1.4, 1.7),
                ],
            )
        }
    }

    fn add_vehicle(
        &mut self,
        body: (&'static str, [f64; 3]),
        path: Path,
        s_m: f64,
        v_mps: f64,
        idm: Idm,
    ) -> usize {
        let id = self.new_id(body.0);
        let refl = self.reflectivity(body.0);
        self.traffic.vehicles.push(Vehicle::new(
            id, body.0, body.1, refl, path, s_m, v_mps, idm,
        ));
        self.traffic.vehicles.len() - 1
    }

    fn add_pedestrian(&mut self, start_m: [f64; 2], yaw_rad: f64, speed_mps: f64, start_s: f64) {
        let id = self.new_id("pedestrian");
        let reflectivity = self.reflectivity("pedestrian");
        let size_m = [
            self.rng.range(0.5, 0.7),
            self.rng.range(0.4, 0.6),
            self.rng.range(1.55, 1.9),
        ];
        self.traffic.pedestrians.push(Pedestrian {
            id,
            start_m,
            yaw_rad,
            speed_mps,
            start_s,
            size_m,
            reflectivity,
        });
    }

    fn walking_speed(&mut self) -> f64 {
        self.rng.range(1.1, 1.6)
    }

    /// A row of buildings along `road` between `s_from` and `s_to`, on `side` (+1 right,
    /// -1 left), the front face `setback_m` from the road's centre line.
    fn building_row(&mut self, road: &Path, s_from: f64, s_to: f64, side: f64, setback_m: f64) {
        self.fresh_stream();
        let mut s = s_from + self.rng.range(0.0, 4.0);
        loop {
            let frontage = self.rng.range(8.0, 26.0);
            if s + frontage > s_to {
                break;
            }
            let depth = self.rng.range(8.0, 20.0);
            let height = if self.rng.chance(0.15) {
                self.rng.range(25.0, 45.0)
            } else {
                self.rng.range(5.0, 20.0)
            };
            let set = setback_m + self.rng.range(0.0, 1.0);
            let at = road
                .pose_at(s + 0.5 * frontage)
                .offset(side * (set + 0.5 * depth), 0.0);
            self.add_static("building", at, [depth, frontage, height]);
            s += frontage
                + if self.rng.chance(0.2) {
                    self.rng.range(4.0, 10.0)
                } else {
                    self.rng.range(0.0, 2.0)
                };
        }
    }

    /// Parked vehicles along `road`, centred `lateral_m` to its right (negative: left),
    /// facing the road's direction (`facing_back`: the other way).
    fn parked_row(
        &mut self,
        road: &Path,
        s_from: f64,
        s_to: f64,
        lateral_m: f64,
        facing_back: bool,
    ) {
        self.fresh_stream();
        let mut s = s_from;
        while s + 7.0 < s_to {
            if self.rng.chance(0.65) {
                let body = self.car_body(0.15);
                let yaw_jitter = self.rng.range(-0.03, 0.03);
                let lat_jitter = self.rng.range(-0.15, 0.15);
                let mut at = road.pose_at(s + 3.5).offset(lateral_m + lat_jitter, 0.0);
                at.yaw_rad += yaw_jitter + if facing_back { PI } else { 0.0 };
                self.add_static(body.0, at, body.1);
            }
            s += self.rng.range(6.5, 7.5);
        }
    }

    /// Poles every `spacing_m` along `road` at `lateral_m`.
    fn pole_row(
        &mut self,
        road: &Path,
        s_from: f64,
        s_to: f64,
        lateral_m: f64,
        spacing_m: f64,
        height_m: f64,
    ) {
        self.fresh_stream();
        let mut s = s_from + self.rng.range(0.0, spacing_m);
        while s < s_to {
            let at = road.pose_at(s).offset(lateral_m, 0.0);
            self.add_static("pole", at, [0.3, 0.3, height_m]);
            s += spacing_m;
        }
    }

    /// Barrier segments of `length_m` along `road`.
    fn barrier_row(&mut self, road: &Path, s_to: f64, lateral_m: f64, width_m: f64, height_m: f64) {
        self.fresh_stream();
        let length_m = 20.0;
        let mut s = 0.0;
        while s + length_m <= s_to {
            let at = road.pose_at(s + 0.5 * length_m).offset(lateral_m, 0.0);
            self.add_static("barrier", at, [width_m, length_m - 0.05, height_m]);
            s += length_m;
        }
    }
}

/// The ego vehicle on its path (id "ego"; never written as a box).
fn ego(path: Path, s_m: f64, v_mps: f64, idm: Idm) -> Vehicle {
    let mut v = Vehicle::new("ego".into(), "car", EGO_SIZE_M, 0.5, path, s_m, v_mps, idm);
    v.centre_ahead_m = EGO_CENTRE_AHEAD_M;
    v
}

/// Builds the scene of `scenario` for a log of `duration_s`.
pub(crate) fn build(scenario: Scenario, seed: u64, duration_s: f64) -> Scene {
    let mut b = Builder {
        seed,
        streams: 0,
        rng: Rng::stream(seed, 0),
        statics: Vec::new(),
        counters: BTreeMap::new(),
        traffic: Traffic::default(),
    };
    match scenario {
        Scenario::Highway => highway(&mut b, duration_s),
        Scenario::Urban => urban(&mut b, duration_s),
        Scenario::Parking => parking(&mut b, duration_s),
    }
    Scene {
        statics: b.statics,
        traffic: b.traffic,
    }
}

fn city_idm(v0_mps: f64) -> Idm {
    Idm {
        v0_mps,
        a_max_mps2: 1.5,
        b_comf_mps2: 2.5,
        headway_s: 1.4,
        gap_min_m: 2.5,
        lat_accel_mps2: 2.0,
    }
}

/// A four-way intersection at (0, 100) of a north-south main road and an east-west cross
/// road, each with one lane per direction (3.5 m), parking lanes, 4 m sidewalks and
/// buildings. The ego follows a lead car north, stops behind it at the red light, and
/// turns right (east) when it turns green.
fn urban(b: &mut Builder, duration_s: f64) {
    const CROSS_Y: f64 = 100.0;
    let east_len = (13.0 * duration_s + 150.0).min(MAX_SCENERY_M);
    let t_green = 24.0 + b.rng.range(-1.0, 1.0);
    let main_signal = Signal {
        green_start_s: t_green,
        green_s: 25.0,
        period_s: 49.0,
    };
    let cross_signal = Signal {
        green_start_s: t_green + 27.0,
        green_s: 20.0,
        period_s: 49.0,
    };

    // Centre lines: main road northward with s = y + 100, cross road eastward with s = x + 300.
    let main = PathBuilder::new(0.0, -100.0, 0.0).line(500.0).build();
    let cross = PathBuilder::new(-300.0, CROSS_Y, -FRAC_PI_2)
        .line(300.0 + east_len)
        .build();
    let main_s = |y: f64| y + 100.0;
    let cross_s = |x: f64| x + 300.0;

    for side in [1.0, -1.0] {
        b.building_row(&main, main_s(-80.0), main_s(88.0), side, 10.0);
        b.building_row(&main, main_s(112.0), main_s(350.0), side, 10.0);
        b.building_row(&cross, cross_s(-300.0), cross_s(-32.0), side, 10.0);
    }
    for (lat, back) in [(4.5, false), (-4.5, true)] {
        b.parked_row(&main, main_s(-60.0), main_s(80.0), lat, back);
        b.parked_row(&main, main_s(118.0), main_s(300.0), lat, back);
        b.parked_row(&cross, cross_s(-250.0), cross_s(-22.0), lat, back);
    }
    for lat in [5.9, -5.9] {
        b.pole_row(&main, main_s(-80.0), main_s(85.0), lat, 30.0, 8.0);
        b.pole_row(&main, main_s(115.0), main_s(350.0), lat, 30.0, 8.0);
        b.pole_row(&cross, cross_s(-300.0), cross_s(-15.0), lat, 30.0, 8.0);
    }
    for (x, y) in [(6.2, 93.8), (-6.2, 93.8), (6.2, 106.2), (-6.2, 106.2)] {
        b.add_static("pole", PathPose::new(x, y, 0.0), [0.35, 0.35, 5.5]);
    }

    b.fresh_stream();
    // The ego: north in the right lane (x = 1.75), a right turn of radius 9 m onto the
    // cross road's eastbound lane (y = 98.25). base_link starts at y = 0.
    let ego_path = PathBuilder::new(1.75, -20.0, 0.0)
        .line(109.25)
        .arc(9.0, -FRAC_PI_2)
        .line(east_len)
        .build();
    let mut ego_idm = city_idm(12.0);
    ego_idm.a_max_mps2 = 1.6;
    let mut e = ego(ego_path, 20.0, 0.0, ego_idm);
    e.stop_lines.push(StopLine {
        s_m: 110.0,
        signal: main_signal,
    });
    b.traffic.vehicles.push(e);

    b.fresh_stream();
    // Northbound: the lead car ahead of the ego and a follower behind it, straight on.
    let north = PathBuilder::new(1.75, -20.0, 0.0).line(600.0).build();
    let stop_north = StopLine {
        s_m: 110.0,
        signal: main_signal,
    };
    let lead_s = 40.0 + b.rng.range(-1.0, 2.0);
    let v0 = 11.0 + b.rng.range(-1.0, 1.0);
    let body = b.car_body(0.2);
    let mut idm = city_idm(v0);
    idm.a_max_mps2 = 1.4;
    let lead = b.add_vehicle(body, north.clone(), lead_s, 0.0, idm);
    b.traffic.vehicles[lead].stop_lines.push(stop_north);
    let body = b.car_body(0.2);
    let follow_s = b.rng.range(-2.0, 2.0);
    let f = b.add_vehicle(body, north, follow_s, 0.0, city_idm(11.0));
    b.traffic.vehicles[f].stop_lines.push(stop_north);

    b.fresh_stream();
    // Southbound (x = -1.75): a queue that stops at the red light (y = 110).
    let south = PathBuilder::new(-1.75, 400.0, PI).line(800.0).build();
    let mut y = 130.0 + b.rng.range(0.0, 10.0);
    for _ in 0..5 {
        let body = b.car_body(0.2);
        let v0 = b.rng.range(9.0, 12.0);
        let i = b.add_vehicle(body, south.clone(), 400.0 - y, 8.0, city_idm(v0));
        b.traffic.vehicles[i].stop_lines.push(StopLine {
            s_m: 290.0,
            signal: main_signal,
        });
        y += b.rng.range(20.0, 45.0);
    }

    b.fresh_stream();
    // Cross traffic, which has green until shortly before the ego does.
    let west_lane = |x0: f64| PathBuilder::new(x0, CROSS_Y - 1.75, -FRAC_PI_2);
    let east_lane = |x0: f64| PathBuilder::new(x0, CROSS_Y + 1.75, FRAC_PI_2);
    let cross_stop = StopLine {
        s_m: 188.5,
        signal: cross_signal,
    };
    // From the west, turning right (south) at the intersection.
    let turn_south = west_lane(-200.0)
        .line(189.25)
        .arc(9.0, -FRAC_PI_2)
        .line(400.0)
        .build();
    // From the west, straight on (later along the ego's new road).
    let west_straight = west_lane(-200.0).line(900.0 + east_len).build();
    // From the east, straight on; and turning right (north).
    let east_straight = east_lane(200.0).line(900.0).build();
    let turn_north = east_lane(200.0)
        .line(189.25)
        .arc(9.0, -FRAC_PI_2)
        .line(400.0)
        .build();
    let plan: [(&Path, f64, f64, f64); 6] = [
        (&turn_south, 120.0, 10.0, 0.0),
        (&west_straight, 70.0, 11.0, 0.1),
        (&east_straight, 110.0, 11.0, 0.1),
        (&turn_north, 60.0, 10.0, 0.0),
        (&west_straight, -100.0, 10.0, 0.5),
        (&east_straight, -60.0, 11.0, 0.2),
    ];
    for (path, s, v, truck_prob) in plan {
        let s = s + b.rng.range(-8.0, 8.0);
        let body = if b.rng.chance(truck_prob) {
            (
                "truck",
                [2.5, b.rng.range(8.0, 11.0), b.rng.range(3.2, 3.8)],
            )
        } else {
            b.car_body(0.15)
        };
        let i = b.add_vehicle(body, (*path).clone(), s, v, city_idm(v));
        b.traffic.vehicles[i].stop_lines.push(cross_stop);
    }

    b.fresh_stream();
    // Pedestrians crossing the main road on the north crosswalk while it is red, and
    // walking on along the cross road's south sidewalk.
    for k in 0..4 {
        let from_west = k % 2 == 0;
        let x = if from_west { -7.6 } else { 7.6 } + b.rng.range(-0.6, 0.6);
        let y = b.rng.range(92.0, 93.0);
        let yaw = if from_west { -FRAC_PI_2 } else { FRAC_PI_2 };
        let start = b.rng.range(1.0, 5.0);
        let v = b.walking_speed();
        b.add_pedestrian([x, y], yaw, v, start);
    }
    b.fresh_stream();
    // Pedestrians crossing the cross road on the west crosswalk once the ego has green.
    for _ in 0..2 {
        let x = b.rng.range(-8.2, -6.9);
        let start = t_green + b.rng.range(1.0, 6.0);
        let v = b.walking_speed();
        let y = 91.0 + b.rng.range(-0.5, 0.0);
        b.add_pedestrian([x, y], 0.0, v, start);
    }
    b.fresh_stream();
    // Sidewalk walkers and a few standing people.
    for _ in 0..14 {
        let on_main = b.rng.chance(0.5);
        let side = b.rng.sign();
        let lat = side * b.rng.range(6.8, 8.6);
        let dir = b.rng.sign();
        let speed = if b.rng.chance(0.15) {
            0.0
        } else {
            b.walking_speed()
        };
        let along = if b.rng.chance(0.5) {
            b.rng.range(15.0, 120.0)
        } else {
            -b.rng.range(15.0, 90.0)
        };
        if on_main {
            let yaw = if dir > 0.0 { 0.0 } else { PI };
            b.add_pedestrian([lat, CROSS_Y + along], yaw, speed, 0.0);
        } else {
            let yaw = if dir > 0.0 { -FRAC_PI_2 } else { FRAC_PI_2 };
            b.add_pedestrian([along, CROSS_Y + lat], yaw, speed, 0.0);
        }
    }

    // Last, the scenery along the ego's road east of the intersection, whose length
    // depends on the duration (so every id above is the same for any duration).
    for side in [1.0, -1.0] {
        b.building_row(&cross, cross_s(32.0), cross_s(east_len), side, 10.0);
    }
    for (lat, back) in [(4.5, false), (-4.5, true)] {
        b.parked_row(&cross, cross_s(22.0), cross_s(east_len), lat, back);
    }
    for lat in [5.9, -5.9] {
        b.pole_row(&cross, cross_s(15.0), cross_s(east_len), lat, 30.0, 8.0);
    }
}

fn highway_idm(v0_mps: f64) -> Idm {
    Idm {
        v0_mps,
        a_max_mps2: 1.2,
        b_comf_mps2: 2.5,
        headway_s: 1.4,
        gap_min_m: 3.0,
        lat_accel_mps2: 2.5,
    }
}

/// A divided highway, three 3.6 m lanes per direction, a median barrier, guard rails, poles,
/// vegetation and the odd building, with two gentle curves. The ego cruises in the middle
/// lane behind a lead car that brakes hard and then speeds up again.
fn highway(b: &mut Builder, duration_s: f64) {
    let need = (36.0 * duration_s + 700.0).min(MAX_SCENERY_M);
    let road = PathBuilder::new(0.0, 0.0, 0.0)
        .line(300.0)
        .arc(900.0, 0.3)
        .line(400.0)
        .arc(1200.0, -0.25)
        .line((need - 1270.0).max(0.0) + 500.0)
        .build();
    let scenery = need.min(road.length_m());
    const LANES_M: [f64; 3] = [2.6, 6.2, 9.8];

    b.barrier_row(&road, scenery, 0.0, 0.6, 1.0);
    for side in [1.0, -1.0] {
        b.barrier_row(&road, scenery, side * 14.0, 0.4, 0.8);
        b.pole_row(&road, 0.0, scenery, side * 15.0, 60.0, 10.0);
        // Vegetation and the odd warehouse behind the rails.
        b.fresh_stream();
        let mut s = 0.0;
        while s < scenery {
            if b.rng.chance(0.5) {
                let at = road.pose_at(s).offset(side * b.rng.range(18.0, 40.0), 0.0);
                let size = [
                    b.rng.range(3.0, 7.0),
                    b.rng.range(3.0, 7.0),
                    b.rng.range(4.0, 12.0),
                ];
                b.add_static("vegetation", at, size);
            }
            if b.rng.chance(0.12) {
                let w = b.rng.range(15.0, 40.0);
                let at = road
                    .pose_at(s)
                    .offset(side * (b.rng.range(45.0, 70.0) + 0.5 * w), 0.0);
                let size = [w, b.rng.range(20.0, 60.0), b.rng.range(6.0, 15.0)];
                b.add_static("building", at, size);
            }
            s += b.rng.range(12.0, 20.0);
        }
    }

    b.fresh_stream();
    // The ego, the lead car that brakes hard, a car further ahead and one behind.
    let ego_lane = road.offset(LANES_M[1]);
    let ego_s = 150.0;
    b.traffic
        .vehicles
        .push(ego(ego_lane.clone(), ego_s, 27.0, highway_idm(31.0)));
    let lead_s = ego_s + 40.0 + b.rng.range(0.0, 10.0);
    let body = b.car_body(0.1);
    let lead = b.add_vehicle(body, ego_lane.clone(), lead_s, 27.0, highway_idm(27.0));
    let t_brake = b.rng.range(5.0, 7.0);
    let v_low = b.rng.range(5.0, 8.0);
    b.traffic.vehicles[lead].events = vec![
        SpeedEvent {
            t_s: t_brake,
            v0_mps: v_low,
            decel_mps2: 7.5,
        },
        SpeedEvent {
            t_s: t_brake + 5.5,
            v0_mps: 27.0,
            decel_mps2: 2.5,
        },
    ];
    let body = b.car_body(0.1);
    b.add_vehicle(
        body,
        ego_lane.clone(),
        lead_s + 150.0,
        28.0,
        highway_idm(28.0),
    );
    let body = b.car_body(0.1);
    b.add_vehicle(body, ego_lane, ego_s - 40.0, 27.0, highway_idm(30.0));

    b.fresh_stream();
    // The other lanes: fast on the left, slow with trucks on the right, and oncoming traffic.
    for (lane, v_lo, v_hi, truck_prob) in [(0, 31.0, 35.0, 0.0), (2, 21.0, 26.0, 0.5)] {
        let path = road.offset(LANES_M[lane]);
        let mut s = b.rng.range(0.0, 40.0);
        for _ in 0..6 {
            let v = b.rng.range(v_lo, v_hi);
            let body = if b.rng.chance(truck_prob) {
                (
                    "truck",
                    [2.5, b.rng.range(12.0, 16.5), b.rng.range(3.5, 4.0)],
                )
            } else {
                b.car_body(0.1)
            };
            b.add_vehicle(body, path.clone(), s, v, highway_idm(v));
            s += b.rng.range(45.0, 140.0);
        }
    }
    for lane in LANES_M {
        let path = road.offset(-lane).reversed();
        let len = path.length_m();
        let mut along = b.rng.range(250.0, 400.0);
        for _ in 0..5 {
            let v = b.rng.range(25.0, 33.0);
            let body = if b.rng.chance(0.25) {
                (
                    "truck",
                    [2.5, b.rng.range(12.0, 16.5), b.rng.range(3.5, 4.0)],
                )
            } else {
                b.car_body(0.1)
            };
            // Road arc length `along` is reversed-path arc length `len - along`.
            b.add_vehicle(body, path.clone(), len - along, v, highway_idm(v));
            along += b.rng.range(150.0, 400.0);
        }
    }
}

/// A parking lot: aisles (7 m, centres every 18 m, along y) between rows of nose-in stalls,
/// a pedestrian walkway across the rows at y = 30 and a store along the top. The ego drives a
/// serpentine up one aisle and down the next, slowly, behind a car that leaves the lot.
fn parking(b: &mut Builder, duration_s: f64) {
    const PITCH_M: f64 = 18.0;
    const ROW_TOP_M: f64 = 60.0;
    let route_m = (4.5 * duration_s + 120.0).min(MAX_SCENERY_M);
    let pairs = (route_m / 184.0).ceil().max(1.0) as usize;
    // At least 8 aisles (144 m), more than the sensor sees from the start, so that short and
    // long logs begin alike.
    let aisles = (2 * pairs + 2).max(8);
    let lot_w = PITCH_M * aisles as f64;

    // Stalls: 2.6 m wide, 5 m deep, on both sides of every aisle.
    for k in 0..aisles {
        b.tagged_stream(k as u64);
        let x_aisle = PITCH_M * k as f64;
        for side in [-1.0, 1.0] {
            let mut y = 1.3;
            while y < ROW_TOP_M {
                if !(27.5..=32.5).contains(&y) && b.rng.chance(0.72) {
                    // Short enough that back-to-back rows (centres 6 m apart) never touch.
                    let body = if b.rng.chance(0.12) {
                        ("truck", [2.0, b.rng.range(5.0, 5.4), b.rng.range(2.0, 2.5)])
                    } else {
                        (
                            "car",
                            [
                                b.rng.range(1.75, 1.95),
                                b.rng.range(4.2, 4.8),
                                b.rng.range(1.4, 1.7),
                            ],
                        )
                    };
                    let x = x_aisle + side * 6.0 + b.rng.range(-0.15, 0.15);
                    let yaw = if b.rng.chance(0.5) {
                        FRAC_PI_2
                    } else {
                        -FRAC_PI_2
                    } + b.rng.range(-0.03, 0.03);
                    let y_jitter = b.rng.range(-0.1, 0.1);
                    b.add_static(body.0, PathPose::new(x, y + y_jitter, yaw), body.1);
                }
                y += 2.6;
            }
        }
        b.add_static(
            "pole",
            PathPose::new(x_aisle + 9.0, -3.0, 0.0),
            [0.3, 0.3, 9.0],
        );
        b.add_static(
            "pole",
            PathPose::new(x_aisle + 9.0, 63.0, 0.0),
            [0.3, 0.3, 9.0],
        );
        // The store along the top and a hedge along the bottom, one piece per aisle, and
        // a pedestrian on the walkway and one by the store.
        b.add_static(
            "building",
            PathPose::new(x_aisle, 95.0, 0.0),
            [PITCH_M, 30.0, 9.0],
        );
        b.add_static(
            "vegetation",
            PathPose::new(x_aisle, -30.0, 0.0),
            [PITCH_M - 0.2, 1.2, 1.2],
        );
        for (y_lo, y_hi) in [(29.0, 31.0), (76.0, 79.0)] {
            let y = b.rng.range(y_lo, y_hi);
            let x = x_aisle + b.rng.range(-0.5 * PITCH_M, 0.5 * PITCH_M);
            let yaw = if b.rng.chance(0.5) {
                FRAC_PI_2
            } else {
                -FRAC_PI_2
            };
            let speed = if b.rng.chance(0.1) {
                0.0
            } else {
                b.rng.range(1.0, 1.5)
            };
            let start = b.rng.range(0.0, 10.0);
            b.add_pedestrian([x, y], yaw, speed, start);
        }
    }
    b.fresh_stream();
    // The ego's serpentine: north up aisle 0 (1.5 m right of its centre), a right U-turn,
    // south down aisle 1, a left U-turn, north up aisle 2, ...
    let mut p = PathBuilder::new(1.5, -20.0, 0.0).line(82.0);
    for _ in 0..pairs {
        p = p.arc(7.5, -PI).line(64.0).arc(10.5, PI).line(64.0);
    }
    let ego_path = p.line(200.0).build();
    let ego_idm = Idm {
        v0_mps: 4.2,
        a_max_mps2: 1.0,
        b_comf_mps2: 1.5,
        headway_s: 1.2,
        gap_min_m: 2.0,
        lat_accel_mps2: 1.4,
    };
    b.traffic.vehicles.push(ego(ego_path, 8.0, 0.0, ego_idm));

    let slow = |v0_mps: f64| Idm { v0_mps, ..ego_idm };
    // A car ahead that leaves the lot to the west at the top of aisle 0.
    let leaving = PathBuilder::new(1.5, -20.0, 0.0)
        .line(82.0)
        .arc(6.0, FRAC_PI_2)
        .line(300.0)
        .build();
    let body = b.car_body(0.1);
    let s = 25.0 + b.rng.range(0.0, 8.0);
    b.add_vehicle(body, leaving, s, 0.0, slow(3.5));
    // An oncoming car in aisle 1 that turns into aisle 2 and leaves at the bottom.
    let oncoming = PathBuilder::new(PITCH_M + 1.5, -25.0, 0.0)
        .line(87.0)
        .arc(7.5, -PI)
        .line(300.0)
        .build();
    let body = b.car_body(0.1);
    let s = b.rng.range(0.0, 10.0);
    b.add_vehicle(body, oncoming, s, 0.0, slow(3.0));
    // A car passing along the bottom of the lot.
    let bottom = PathBuilder::new(-40.0, -16.0, -FRAC_PI_2)
        .line(lot_w + 400.0)
        .build();
    let body = b.car_body(0.1);
    let s = b.rng.range(0.0, 30.0);
    b.add_vehicle(body, bottom, s, 3.0, slow(3.5));
}
