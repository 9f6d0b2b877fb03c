//! Geometry and the BEV grid.
//!
//! Frames: every body frame (sensor, ego, object) has x to the right, y forward and
//! z up (ALGORITHMS.md, notation). The *reference frame* of a sample is the sensor
//! frame at the present sweep. Transforms are named `target_from_source`.

mod grid;
mod object;
mod pose;

pub use grid::{CellIndex, EgoBox, Grid, GridConfig, GridError, Profile};
pub use object::ObjectBox;
pub use pose::{Pose, interpolate_pose, pose_from_xyz_yaw, ref_from_sweep, yaw_of, yaw_rotation};
