//! The spinning LiDAR: rays cast in 3D against oriented boxes and the ground plane.
//!
//! Acceleration: every sweep, each box within range is transformed into the sensor frame,
//! its azimuth interval (exact, from the 8 corners) and a conservative elevation interval
//! are computed, and it is entered in the azimuth columns it covers, sorted by its distance
//! from the sensor. A ray only tests the boxes of its own column, stops at the first box
//! farther than its current nearest hit, and skips boxes outside its elevation interval.

use std::f64::consts::{PI, TAU};

use nalgebra::{Matrix3, Point3, Vector3};
use occ_geom::{ObjectBox, Pose};

use crate::LidarConfig;
use crate::rng::Rng;

/// Reflectivity of the road surface.
pub(crate) const GROUND_REFLECTIVITY: f64 = 0.12;

/// One box, prepared for a sweep.
#[derive(Debug, Clone, Copy)]
struct Prepared {
    /// `box_from_sensor` rotation, row-major.
    rot: [[f64; 3]; 3],
    /// The sensor origin in the box frame.
    origin_box: [f64; 3],
    half_m: [f64; 3],
    /// Distance from the sensor to the box.
    min_dist_m: f64,
    el_lo_rad: f64,
    el_hi_rad: f64,
    reflectivity: f64,
    /// Azimuth columns `[lo, hi]` (unwrapped) the box may cover; `None`: all of them.
    columns: Option<(i64, i64)>,
}

impl Prepared {
    /// Entry distance along the unit direction `d` (sensor frame) and the cosine of the
    /// incidence angle on the entered face.
    #[inline]
    fn intersect(&self, d: [f64; 3]) -> Option<(f64, f64)> {
        let mut t_near = f64::NEG_INFINITY;
        let mut t_far = f64::INFINITY;
        let mut cos = 0.0;
        for a in 0..3 {
            let r = self.rot[a];
            let da = r[0] * d[0] + r[1] * d[1] + r[2] * d[2];
            let o = self.origin_box[a];
            let h = self.half_m[a];
            if da.abs() < 1e-15 {
                if o.abs() > h {
                    return None;
                }
                continue;
            }
            let inv = 1.0 / da;
            let t1 = (-h - o) * inv;
            let t2 = (h - o) * inv;
            let (lo, hi) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
            if lo > t_near {
                t_near = lo;
                cos = da.abs();
            }
            if hi < t_far {
                t_far = hi;
            }
            if t_near > t_far {
                return None;
            }
        }
        (t_near > 0.0).then_some((t_near, cos))
    }
}

/// Returns of one sweep.
#[derive(Debug, Clone, Default)]
pub(crate) struct Returns {
    pub points_sensor: Vec<[f32; 3]>,
    pub intensity: Vec<f32>,
    pub is_ground: Vec<bool>,
}

/// The caster: ray directions and per-sweep scratch space.
#[derive(Debug, Clone)]
pub(crate) struct Caster {
    /// Per beam: (elevation, sin, cos).
    beams: Vec<(f64, f64, f64)>,
    /// Per azimuth step: (cos, sin).
    azimuths: Vec<(f64, f64)>,
    max_range_m: f64,
    range_noise_m: f64,
    dropout_prob: f64,
    prepared: Vec<Prepared>,
    order: Vec<u32>,
    columns: Vec<Vec<u32>>,
}

/// Elevation of beam `i` of `config`, radians (its table, or evenly spaced; lowest first).
pub(crate) fn beam_elevation_rad(config: &LidarConfig, i: usize) -> f64 {
    if let Some(&e) = config.elevations_deg.get(i) {
        return e.to_radians();
    }
    let (lo, hi) = (config.elevation_min_deg, config.elevation_max_deg);
    let e = if config.beams > 1 {
        lo + (hi - lo) * i as f64 / (config.beams - 1) as f64
    } else {
        lo
    };
    e.to_radians()
}

/// Azimuth of step `j`, radians from the sensor's +x axis, counter-clockwise.
pub(crate) fn azimuth_rad(config: &LidarConfig, j: usize) -> f64 {
    TAU * j as f64 / config.azimuth_steps as f64
}

impl Caster {
    pub(crate) fn new(config: &LidarConfig) -> Caster {
        let beams = (0..config.beams)
            .map(|i| {
                let e = beam_elevation_rad(config, i);
                (e, e.sin(), e.cos())
            })
            .collect();
        let azimuths = (0..config.azimuth_steps)
            .map(|j| {
                let a = azimuth_rad(config, j);
                (a.cos(), a.sin())
            })
            .collect();
        Caster {
            beams,
            azimuths,
            max_range_m: config.max_range_m,
            range_noise_m: config.range_noise_m,
            dropout_prob: config.dropout_prob,
            prepared: Vec::new(),
            order: Vec::new(),
            columns: vec![Vec::new(); config.azimuth_steps],
        }
    }

    fn prepare(&mut self, world_from_sensor: &Pose, boxes: &[(&ObjectBox, f64)]) {
        self.prepared.clear();
        let sensor_from_world = world_from_sensor.inverse();
        for (bx, reflectivity) in boxes {
            let sensor_from_box = sensor_from_world * bx.frame_from_box;
            let r_sb: Matrix3<f64> = sensor_from_box.rotation.to_rotation_matrix().into_inner();
            let t_sb: Vector3<f64> = sensor_from_box.translation.vector;
            let half = bx.size_m * 0.5;
            let o_b = sensor_from_box.inverse_transform_point(&Point3::origin());
            let mut d2 = 0.0;
            for a in 0..3 {
                let excess = o_b[a].abs() - half[a];
                if excess > 0.0 {
                    d2 += excess * excess;
                }
            }
            let min_dist_m = d2.sqrt();
            if min_dist_m <= 0.0 || min_dist_m > self.max_range_m {
                // The sensor inside a box sees nothing of it; far boxes are not seen.
                continue;
            }
            // Horizontal extent of the box around its centre, its vertical extent, and the
            // azimuths of its corners.
            let mut r_h: f64 = 0.0;
            let mut z_half = 0.0;
            for a in 0..3 {
                z_half += (r_sb[(2, a)] * half[a]).abs();
            }
            let mut corners = [[0.0f64; 2]; 8];
            let mut n = 0;
            for sx in [-1.0, 1.0] {
                for sy in [-1.0, 1.0] {
                    for sz in [-1.0, 1.0] {
                        let c = r_sb * Vector3::new(sx * half.x, sy * half.y, sz * half.z);
                        r_h = r_h.max(c.x.hypot(c.y));
                        if let Some(slot) = corners.get_mut(n) {
                            *slot = [t_sb.x + c.x, t_sb.y + c.y];
                        }
                        n += 1;
                    }
                }
            }
            let rho = t_sb.x.hypot(t_sb.y);
            let (z_lo, z_hi) = (t_sb.z - z_half, t_sb.z + z_half);
            let d_min = (rho - r_h).max(0.0);
            let d_max = rho + r_h;
            let el_hi_rad = if z_hi >= 0.0 {
                z_hi.atan2(d_min)
            } else {
                z_hi.atan2(d_max)
            };
            let el_lo_rad = if z_lo <= 0.0 {
                z_lo.atan2(d_min)
            } else {
                z_lo.atan2(d_max)
            };
            let columns = self.columns_of(rho, r_h, [t_sb.x, t_sb.y], &corners);
            let rot_bs = r_sb.transpose();
            let rot = [0, 1, 2].map(|i| [rot_bs[(i, 0)], rot_bs[(i, 1)], rot_bs[(i, 2)]]);
            self.prepared.push(Prepared {
                rot,
                origin_box: [o_b.x, o_b.y, o_b.z],
                half_m: [half.x, half.y, half.z],
                min_dist_m,
                el_lo_rad,
                el_hi_rad,
                reflectivity: *reflectivity,
                columns,
            });
        }
        // Sort by distance (ties by input order) so columns come out sorted.
        self.order.clear();
        self.order.extend(0..self.prepared.len() as u32);
        let prepared = &self.prepared;
        self.order.sort_by(|&a, &b| {
            let (pa, pb) = (&prepared[a as usize], &prepared[b as usize]);
            pa.min_dist_m.total_cmp(&pb.min_dist_m).then(a.cmp(&b))
        });
        for col in &mut self.columns {
            col.clear();
        }
    }

    /// The azimuth columns a box covers, from its centre (horizontal distance `rho`,
    /// horizontal radius `r_h`) and corners, all in the sensor frame.
    fn columns_of(
        &self,
        rho: f64,
        r_h: f64,
        centre: [f64; 2],
        corners: &[[f64; 2]; 8],
    ) -> Option<(i64, i64)> {
        // A box around the sensor's vertical axis may be seen in every direction.
        if rho <= r_h * 1.000_001 + 1e-9 {
            return None;
        }
        // Otherwise the box lies within 90 degrees of its centre's azimuth, so corner
        // azimuths relative to it do not wrap.
        let phi_c = centre[1].atan2(centre[0]);
        let (mut lo, mut hi) = (0.0f64, 0.0f64);
        for c in corners {
            let rel = (c[1].atan2(c[0]) - phi_c + PI).rem_euclid(TAU) - PI;
            lo = lo.min(rel);
            hi = hi.max(rel);
        }
        let step = TAU / self.azimuths.len() as f64;
        let j_lo = ((phi_c + lo) / step).floor() as i64 - 1;
        let j_hi = ((phi_c + hi) / step).ceil() as i64 + 1;
        if j_hi - j_lo + 1 >= self.azimuths.len() as i64 {
            return None;
        }
        Some((j_lo, j_hi))
    }

    /// Casts one sweep from `world_from_sensor` (ground: world z = 0) against `boxes`
    /// (world frame, with reflectivities); `rng` draws noise and dropout.
    pub(crate) fn cast(
        &mut self,
        world_from_sensor: &Pose,
        boxes: &[(&ObjectBox, f64)],
        rng: &mut Rng,
        out: &mut Returns,
    ) {
        out.points_sensor.clear();
        out.intensity.clear();
        out.is_ground.clear();
        self.prepare(world_from_sensor, boxes);
        let steps = self.azimuths.len() as i64;
        let order = std::mem::take(&mut self.order);
        for &k in &order {
            let Some(p) = self.prepared.get(k as usize) else {
                continue;
            };
            match p.columns {
                None => {
                    for col in &mut self.columns {
                        col.push(k);
                    }
                }
                Some((lo, hi)) => {
                    for j in lo..=hi {
                        if let Some(col) = self.columns.get_mut(j.rem_euclid(steps) as usize) {
                            col.push(k);
                        }
                    }
                }
            }
        }
        self.order = order;

        // Ground plane in the sensor frame: world z of the origin, and the world z of a
        // direction is `up . d` with `up` the world z axis in sensor coordinates.
        let origin_z = world_from_sensor.translation.vector.z;
        let up = world_from_sensor.rotation.inverse() * Vector3::z();
        let max_range = self.max_range_m;
        for (j, &(ca, sa)) in self.azimuths.iter().enumerate() {
            let Some(col) = self.columns.get(j) else {
                continue;
            };
            for &(el, se, ce) in &self.beams {
                let d = [ce * ca, ce * sa, se];
                let dz = up.x * d[0] + up.y * d[1] + up.z * d[2];
                let mut best_t = f64::INFINITY;
                let mut hit: Option<(f64, f64, bool)> = None; // (cos, reflectivity, ground)
                if dz < -1e-12 {
                    let t = -origin_z / dz;
                    if t > 0.0 && t <= max_range {
                        best_t = t;
                        hit = Some((-dz, GROUND_REFLECTIVITY, true));
                    }
                }
                for &k in col {
                    let Some(p) = self.prepared.get(k as usize) else {
                        continue;
                    };
                    if p.min_dist_m >= best_t {
                        break;
                    }
                    if el < p.el_lo_rad - 1e-9 || el > p.el_hi_rad + 1e-9 {
                        continue;
                    }
                    if let Some((t, cos)) = p.intersect(d)
                        && t < best_t
                        && t <= max_range
                    {
                        best_t = t;
                        hit = Some((cos, p.reflectivity, false));
                    }
                }
                let Some((cos, refl, ground)) = hit else {
                    continue;
                };
                if self.dropout_prob > 0.0 && rng.chance(self.dropout_prob) {
                    continue;
                }
                let mut range = best_t;
                if self.range_noise_m > 0.0 {
                    range = (range + self.range_noise_m * rng.normal()).max(0.05);
                    if range > max_range {
                        continue;
                    }
                }
                out.points_sensor.push([
                    (d[0] * range) as f32,
                    (d[1] * range) as f32,
                    (d[2] * range) as f32,
                ]);
                let intensity =
                    (255.0 * refl * (0.2 + 0.8 * cos.clamp(0.0, 1.0))).clamp(0.0, 255.0);
                out.intensity.push(intensity as f32);
                out.is_ground.push(ground);
            }
        }
    }
}
