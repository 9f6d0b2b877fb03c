//! The voxelizer: keeps a history of sweeps, aligns them to the present sensor frame
//! with their poses, and voxelizes them into the input tensor `[T_in * H, L, W]`
//! (ALGORITHMS.md §1-2).
//!
//! The tensor is `u8` binary occupancy (1 if at least one point falls in the voxel).
//! Channel `t * H + z` holds history slot `t` and height bin `z`; slot 0 is the
//! oldest sweep and slot `T_in - 1` the present one. Slots whose sweep is not yet in
//! the history (the start of a log) are all zero and reported in [`VoxelStats`].
//!
//! Why `u8`: the reference input is 540 x 704 x 400 = 152 MB as `u8` and would be
//! 608 MB as `f32`. Every frame rewrites the whole tensor, so bytes written bound the
//! voxelizer's speed and size the shared-memory pool; binary values need no more than
//! a byte, and the forecaster casts to `f32` inside its first layer.

use std::collections::VecDeque;

use occ_geom::{EgoBox, Grid, Pose, ref_from_sweep};

/// Why voxelization was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum VoxelError {
    /// The output buffer does not have the tensor's size.
    #[error("output buffer holds {got} bytes, the input tensor {shape:?} needs {expected}")]
    BufferSize {
        /// Bytes provided.
        got: usize,
        /// Bytes needed.
        expected: usize,
        /// Tensor shape.
        shape: [usize; 3],
    },
    /// No sweep has been pushed yet.
    #[error("no sweep in the history: push a sweep before voxelizing")]
    Empty,
    /// A pose has a non-finite component.
    #[error("sweep {sweep_id}: world_from_sensor has non-finite values")]
    BadPose {
        /// The sweep.
        sweep_id: u64,
    },
}

/// What happened to the points of one pushed sweep.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PushStats {
    /// Points kept in the history.
    pub kept: usize,
    /// Points with a NaN or infinite coordinate, dropped.
    pub dropped_nonfinite: usize,
    /// Points on the ego vehicle, dropped.
    pub dropped_ego: usize,
}

/// What one voxelization did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct VoxelStats {
    /// History slots that had a sweep.
    pub filled_slots: usize,
    /// History slots with no sweep yet (all zero).
    pub missing_slots: usize,
    /// Points that landed in the grid.
    pub points_in_grid: usize,
    /// Points outside the grid extent.
    pub points_outside: usize,
}

#[derive(Debug)]
struct StoredSweep {
    sweep_id: u64,
    time_ns: i64,
    world_from_sensor: Pose,
    points_sensor: Vec<[f32; 3]>,
}

/// Sweep history plus voxelization into a caller-provided buffer.
#[derive(Debug)]
pub struct Voxelizer {
    grid: Grid,
    /// Most recent sweep at the back.
    history: VecDeque<StoredSweep>,
    /// How many sweeps the history spans: `(T_in - 1) * stride + 1`.
    capacity: usize,
    /// Allocations recycled from evicted sweeps.
    spare: Vec<Vec<[f32; 3]>>,
}

/// A point transform straight into continuous grid coordinates (col, row, bin).
#[derive(Debug, Clone, Copy)]
struct GridAffine {
    m: [[f32; 3]; 3],
    b: [f32; 3],
}

impl GridAffine {
    fn new(grid: &Grid, ref_from_sweep: &Pose) -> GridAffine {
        let c = grid.config();
        let scale = [1.0 / c.cell_m, 1.0 / c.cell_m, 1.0 / c.z_cell_m];
        let min = [c.x_min_m, c.y_min_m, c.z_min_m];
        let r = ref_from_sweep.rotation.to_rotation_matrix();
        let t = ref_from_sweep.translation.vector;
        let mut m = [[0.0f32; 3]; 3];
        let mut b = [0.0f32; 3];
        for i in 0..3 {
            for (j, mij) in m[i].iter_mut().enumerate() {
                *mij = (r[(i, j)] * scale[i]) as f32;
            }
            b[i] = ((t[i] - min[i]) * scale[i]) as f32;
        }
        GridAffine { m, b }
    }
}

impl Voxelizer {
    /// A voxelizer for `grid` with an empty history.
    pub fn new(grid: Grid) -> Voxelizer {
        let c = grid.config();
        let capacity = (c.history - 1) * c.history_stride + 1;
        Voxelizer {
            grid,
            history: VecDeque::with_capacity(capacity + 1),
            capacity,
            spare: Vec::new(),
        }
    }

    /// The grid.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// Bytes of the input tensor, `T_in * H * L * W`.
    pub fn input_len(&self) -> usize {
        self.grid.input_channels() * self.grid.cells()
    }

    /// Shape of the input tensor `[T_in * H, L, W]`.
    pub fn input_shape(&self) -> [usize; 3] {
        self.grid.input_shape()
    }

    /// Number of sweeps held.
    pub fn len(&self) -> usize {
        self.history.len()
    }

    /// Whether no sweep is held.
    pub fn is_empty(&self) -> bool {
        self.history.is_empty()
    }

    /// Forgets every sweep (a gap in the log, a seek).
    pub fn clear(&mut self) {
        for s in self.history.drain(..) {
            self.spare.push(s.points_sensor);
        }
    }

    /// The present sweep's id and time, if any.
    pub fn present(&self) -> Option<(u64, i64)> {
        self.history.back().map(|s| (s.sweep_id, s.time_ns))
    }

    /// The present sweep's pose, if any.
    pub fn world_from_present(&self) -> Option<&Pose> {
        self.history.back().map(|s| &s.world_from_sensor)
    }

    /// Adds a sweep (points in its own sensor frame) as the new present one. Non-finite
    /// points and points on the ego vehicle are dropped and counted.
    pub fn push(
        &mut self,
        sweep_id: u64,
        time_ns: i64,
        world_from_sensor: Pose,
        points_sensor: &[[f32; 3]],
    ) -> Result<PushStats, VoxelError> {
        let finite_pose = world_from_sensor
            .translation
            .vector
            .iter()
            .chain(world_from_sensor.rotation.coords.iter())
            .all(|v| v.is_finite());
        if !finite_pose {
            return Err(VoxelError::BadPose { sweep_id });
        }
        let mut points = self.spare.pop().unwrap_or_default();
        points.clear();
        let stats = filter_points(points_sensor, &self.grid.config().ego_box, &mut points);
        self.history.push_back(StoredSweep {
            sweep_id,
            time_ns,
            world_from_sensor,
            points_sensor: points,
        });
        while self.history.len() > self.capacity {
            if let Some(old) = self.history.pop_front() {
                self.spare.push(old.points_sensor);
            }
        }
        Ok(stats)
    }

    /// Writes the input tensor for the present sweep into `out`, which must hold
    /// exactly [`Voxelizer::input_len`] bytes. Every byte of `out` is written, so it
    /// may be an uninitialised-then-zeroed or recycled shared-memory sample.
    pub fn voxelize_into(&self, out: &mut [u8]) -> Result<VoxelStats, VoxelError> {
        let expected = self.input_len();
        if out.len() != expected {
            return Err(VoxelError::BufferSize {
                got: out.len(),
                expected,
                shape: self.input_shape(),
            });
        }
        let present = self.history.back().ok_or(VoxelError::Empty)?;
        let c = self.grid.config();
        let slot_len = self.grid.height * self.grid.cells();
        let mut stats = VoxelStats::default();
        for (slot, block) in out.chunks_exact_mut(slot_len).enumerate() {
            block.fill(0);
            // Slot T_in - 1 is the present sweep; slot t lies (T_in - 1 - t) * stride back.
            let back = (c.history - 1 - slot) * c.history_stride;
            let Some(sweep) = self
                .history
                .len()
                .checked_sub(1 + back)
                .and_then(|i| self.history.get(i))
            else {
                stats.missing_slots += 1;
                continue;
            };
            stats.filled_slots += 1;
            let affine = GridAffine::new(
                &self.grid,
                &ref_from_sweep(&present.world_from_sensor, &sweep.world_from_sensor),
            );
            let inside = scatter(&self.grid, &affine, &sweep.points_sensor, block);
            stats.points_in_grid += inside;
            stats.points_outside += sweep.points_sensor.len() - inside;
        }
        Ok(stats)
    }
}

/// Keeps the finite points that are not on the ego vehicle.
fn filter_points(points: &[[f32; 3]], ego: &EgoBox, out: &mut Vec<[f32; 3]>) -> PushStats {
    let mut stats = PushStats::default();
    out.reserve(points.len());
    for p in points {
        if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
            stats.dropped_nonfinite += 1;
        } else if ego.contains(p[0], p[1]) {
            stats.dropped_ego += 1;
        } else {
            out.push(*p);
        }
    }
    stats.kept = out.len();
    stats
}

/// Marks the voxels of `points` in one history slot (`[H, L, W]`), which is zero.
/// Returns how many points fell inside the grid.
///
/// One pass with a branch per point measured faster here than a branch-free write
/// (a chain of read-modify-writes on one cell), than a two-pass split into an index
/// buffer, and than marking an L2-resident bitset and expanding it (BENCHMARKS.md).
#[inline(never)]
fn scatter(grid: &Grid, a: &GridAffine, points: &[[f32; 3]], block: &mut [u8]) -> usize {
    let (w, l, h) = (grid.width, grid.length, grid.height);
    let (wf, lf, hf) = (w as f32, l as f32, h as f32);
    let mut inside = 0usize;
    for p in points {
        let gx = a.m[0][0] * p[0] + a.m[0][1] * p[1] + a.m[0][2] * p[2] + a.b[0];
        let gy = a.m[1][0] * p[0] + a.m[1][1] * p[1] + a.m[1][2] * p[2] + a.b[1];
        let gz = a.m[2][0] * p[0] + a.m[2][1] * p[1] + a.m[2][2] * p[2] + a.b[2];
        // floor((p - min) / cell); the half-open bounds drop everything outside,
        // including points just below the minimum (ALGORITHMS.md §1, fix).
        if gx >= 0.0 && gx < wf && gy >= 0.0 && gy < lf && gz >= 0.0 && gz < hf {
            // Truncation equals floor for non-negative values; the clamps guard the
            // rounding of values a hair below the upper bound.
            let (col, row, bin) = (gx as usize, gy as usize, gz as usize);
            let idx = (bin.min(h - 1) * l + row.min(l - 1)) * w + col.min(w - 1);
            if let Some(v) = block.get_mut(idx) {
                *v = 1;
                inside += 1;
            }
        }
    }
    inside
}

#[cfg(test)]
mod tests {
    use super::*;
    use occ_geom::{GridConfig, Profile, pose_from_xyz_yaw};

    fn small_grid(history: usize, stride: usize) -> Grid {
        let mut c = GridConfig::cpu();
        c.history = history;
        c.history_stride = stride;
        Grid::new(c).unwrap()
    }

    fn index(g: &Grid, slot: usize, p_ref: [f64; 3]) -> usize {
        let c = g.cell_of(p_ref).unwrap();
        ((slot * g.height + c.bin) * g.length + c.row) * g.width + c.col
    }

    #[test]
    fn a_static_world_point_lands_in_the_same_cell_in_every_slot() {
        let g = small_grid(3, 1);
        let mut v = Voxelizer::new(g.clone());
        let p_world = nalgebra::Point3::new(3.3, 20.1, 0.5);
        let mut poses = Vec::new();
        for k in 0..3 {
            let world_from_sensor =
                pose_from_xyz_yaw(0.1 * k as f64, 2.0 * k as f64, 1.84, 0.05 * k as f64);
            let p = world_from_sensor.inverse_transform_point(&p_world);
            v.push(
                k,
                k as i64 * 100,
                world_from_sensor,
                &[[p.x as f32, p.y as f32, p.z as f32]],
            )
            .unwrap();
            poses.push(world_from_sensor);
        }
        let mut out = vec![7u8; v.input_len()];
        let stats = v.voxelize_into(&mut out).unwrap();
        assert_eq!(stats.filled_slots, 3);
        assert_eq!(stats.points_in_grid, 3);
        let p_ref = poses[2].inverse_transform_point(&p_world);
        let expect = [p_ref.x, p_ref.y, p_ref.z];
        for slot in 0..3 {
            assert_eq!(out[index(&g, slot, expect)], 1, "slot {slot}");
        }
        assert_eq!(out.iter().map(|&b| b as usize).sum::<usize>(), 3);
    }

    #[test]
    fn slots_are_time_major_oldest_first_with_stride() {
        let g = small_grid(3, 2);
        let mut v = Voxelizer::new(g.clone());
        // Sweep k has one point at x = k metres, sensor fixed at the origin.
        for k in 0..5u64 {
            v.push(k, 0, Pose::identity(), &[[k as f32 + 0.5, 10.0, 0.0]])
                .unwrap();
        }
        let mut out = vec![0u8; v.input_len()];
        v.voxelize_into(&mut out).unwrap();
        // Slots hold sweeps 0, 2, 4 (stride 2), oldest first.
        for (slot, k) in [(0usize, 0u64), (1, 2), (2, 4)] {
            assert_eq!(out[index(&g, slot, [k as f64 + 0.5, 10.0, 0.0])], 1);
        }
        assert_eq!(out.iter().filter(|&&b| b != 0).count(), 3);
    }

    #[test]
    fn missing_history_is_zero_and_reported() {
        let g = small_grid(4, 1);
        let mut v = Voxelizer::new(g.clone());
        v.push(0, 0, Pose::identity(), &[[1.0, 1.0, 0.0]]).unwrap();
        let mut out = vec![9u8; v.input_len()];
        let stats = v.voxelize_into(&mut out).unwrap();
        assert_eq!((stats.filled_slots, stats.missing_slots), (1, 3));
        let slot_len = g.height * g.cells();
        assert!(out[..3 * slot_len].iter().all(|&b| b == 0));
        assert_eq!(out[3 * slot_len..].iter().filter(|&&b| b == 1).count(), 1);
    }

    #[test]
    fn bad_points_are_dropped_and_counted() {
        let mut v = Voxelizer::new(small_grid(1, 1));
        let stats = v
            .push(
                0,
                0,
                Pose::identity(),
                &[
                    [f32::NAN, 1.0, 0.0],
                    [1.0, f32::INFINITY, 0.0],
                    [0.0, 0.0, 0.0],  // on the ego
                    [0.5, 2.4, -1.0], // on the ego
                    [0.5, 2.6, -1.0],
                    [500.0, 0.0, 0.0], // outside the grid
                ],
            )
            .unwrap();
        assert_eq!(
            stats,
            PushStats {
                kept: 2,
                dropped_nonfinite: 2,
                dropped_ego: 2
            }
        );
        let mut out = vec![0u8; v.input_len()];
        let vs = v.voxelize_into(&mut out).unwrap();
        assert_eq!((vs.points_in_grid, vs.points_outside), (1, 1));
    }

    #[test]
    fn empty_sweeps_and_wrong_buffers_are_errors_not_panics() {
        let mut v = Voxelizer::new(small_grid(2, 1));
        let mut out = vec![0u8; v.input_len()];
        assert_eq!(v.voxelize_into(&mut out), Err(VoxelError::Empty));
        v.push(0, 0, Pose::identity(), &[]).unwrap();
        assert_eq!(v.voxelize_into(&mut out).unwrap().points_in_grid, 0);
        assert!(matches!(
            v.voxelize_into(&mut out[1..]),
            Err(VoxelError::BufferSize { .. })
        ));
        let mut bad = Pose::identity();
        bad.translation.vector.x = f64::NAN;
        assert_eq!(
            v.push(1, 0, bad, &[]),
            Err(VoxelError::BadPose { sweep_id: 1 })
        );
    }

    #[test]
    fn history_is_bounded_and_clear_forgets() {
        let g = Grid::profile(Profile::Cpu);
        let mut v = Voxelizer::new(g);
        for k in 0..50 {
            v.push(k, 0, Pose::identity(), &[[1.0, 5.0, 0.0]]).unwrap();
        }
        assert_eq!(v.len(), 9); // (5 - 1) * 2 + 1
        assert_eq!(v.present().map(|p| p.0), Some(49));
        v.clear();
        assert!(v.is_empty());
    }

    proptest::proptest! {
        #[test]
        fn voxelizer_agrees_with_cell_of(
            pts in proptest::collection::vec((-35.0f32..35.0, -55.0f32..55.0, -2.5f32..4.0), 1..50),
            yaw in -3.1f64..3.1, tx in -5.0f64..5.0, ty in -5.0f64..5.0,
        ) {
            let g = small_grid(2, 1);
            let mut v = Voxelizer::new(g.clone());
            let world_from_old = pose_from_xyz_yaw(tx, ty, 0.0, yaw);
            let points: Vec<[f32; 3]> = pts.iter().map(|&(x, y, z)| [x, y, z]).collect();
            v.push(0, 0, world_from_old, &points).unwrap();
            v.push(1, 1, Pose::identity(), &[]).unwrap();
            let mut out = vec![0u8; v.input_len()];
            v.voxelize_into(&mut out).unwrap();
            let mut expect = vec![0u8; v.input_len()];
            for p in &points {
                if g.config().ego_box.contains(p[0], p[1]) { continue; }
                let q = world_from_old * nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                if let Some(c) = g.cell_of([q.x, q.y, q.z]) {
                    // Skip points within float rounding of a cell face.
                    let (fx, fy) = g.to_grid_xy(q.x, q.y);
                    let fz = (q.z - g.config().z_min_m) / g.config().z_cell_m;
                    let near = |f: f64| (f - f.round()).abs() < 1e-3;
                    if near(fx) || near(fy) || near(fz) { continue; }
                    expect[((c.bin) * g.length + c.row) * g.width + c.col] = 1;
                }
            }
            for (i, &e) in expect.iter().enumerate() {
                if e == 1 { proptest::prop_assert_eq!(out[i], 1); }
            }
        }
    }
}

pub mod bench;
pub mod stage;
