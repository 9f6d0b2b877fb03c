//! Oriented object boxes (ground truth from logs, obstacles in the simulator).

use nalgebra::{Point3, Vector3};

use crate::Pose;

/// An oriented 3D box. The box frame has x right, y forward, z up, its origin at the
/// box centre; `size_m` is the full extent along those axes (width, length, height).
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectBox {
    /// Track or entity id, stable across time for one object.
    pub id: String,
    /// Class label ("car", "pedestrian", "building", ...); empty when unknown.
    pub label: String,
    /// Pose of the box centre in the frame the box is given in (`world` in logs).
    pub frame_from_box: Pose,
    /// Full size along the box's x, y, z axes, metres.
    pub size_m: Vector3<f64>,
}

impl ObjectBox {
    /// Whether a point given in the box's parent frame lies inside the box (closed).
    pub fn contains(&self, p_frame: &Point3<f64>) -> bool {
        let p_box = self.frame_from_box.inverse_transform_point(p_frame);
        let h = self.size_m * 0.5;
        p_box.x.abs() <= h.x && p_box.y.abs() <= h.y && p_box.z.abs() <= h.z
    }

    /// The same box expressed in another frame: `new_from_frame * frame_from_box`.
    pub fn transformed(&self, new_from_frame: &Pose) -> ObjectBox {
        ObjectBox {
            frame_from_box: new_from_frame * self.frame_from_box,
            ..self.clone()
        }
    }

    /// The four corners of the box's footprint (x, y) in the parent frame, counter-clockwise.
    pub fn footprint_corners(&self) -> [[f64; 2]; 4] {
        let h = self.size_m * 0.5;
        let local = [(-h.x, -h.y), (h.x, -h.y), (h.x, h.y), (-h.x, h.y)];
        local.map(|(x, y)| {
            let p = self.frame_from_box * Point3::new(x, y, 0.0);
            [p.x, p.y]
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose_from_xyz_yaw;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn rotated_box_contains_points_along_its_length() {
        // A 2 m wide, 4 m long box turned 90 degrees: its length now lies along x.
        let b = ObjectBox {
            id: "a".into(),
            label: "car".into(),
            frame_from_box: pose_from_xyz_yaw(10.0, 0.0, 0.75, FRAC_PI_2),
            size_m: Vector3::new(2.0, 4.0, 1.5),
        };
        assert!(b.contains(&Point3::new(11.9, 0.0, 0.5)));
        assert!(!b.contains(&Point3::new(10.0, 1.5, 0.5)));
        assert!(!b.contains(&Point3::new(10.0, 0.0, 2.0)));
        let c = b.footprint_corners();
        let xs: Vec<f64> = c.iter().map(|p| p[0]).collect();
        assert!(xs.iter().cloned().fold(f64::MIN, f64::max) - 12.0 < 1e-9);
    }
}
