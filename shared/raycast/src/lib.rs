//! 2D ray traversal and the raycast kernels of the method (ALGORITHMS.md §4).
//!
//! Everything here is a plain function over slices:
//! - [`Rays`] / [`build_rays`]: a future sweep turned into rays in continuous grid
//!   coordinates (cells; column = x, row = y), structure of arrays.
//! - [`Traversal`]: 2D Amanatides–Woo, the primitive every kernel shares. It walks
//!   from the origin through the endpoint **on to the grid edge**, entering the
//!   grid first when the origin lies outside.
//! - [`gt_freespace`]: ground-truth visible freespace `[T, L, W]` i8 (§4.1).
//! - [`Raymax`]: emergent occupancy to freespace, forward and BCE backward (§4.2).
//! - [`render_distance`]: expected ray distance, forward and backward, L1 / L2 /
//!   abs-rel losses (§4.3).
//! - [`bench`]: the synthetic LiDAR-like setting and the timings `occ bench raycast` prints.
//!
//! Tensors are flat, row-major `[T, L, W]` slices: index `t * L * W + row * W + col`.
//! Parallel kernels use rayon (the caller's pool, see [`rayon::ThreadPool::install`])
//! and give bit-identical results whatever the thread count.

pub mod bench;
pub mod evaluate;
mod freespace;
mod raymax;
mod rays;
mod render;
mod traverse;

pub use freespace::{FREE, FreespaceWorkspace, OCCUPIED, UNKNOWN, gt_freespace, gt_freespace_with};
pub use raymax::{NOT_TRAVERSED, Raymax};
pub use rays::{RayStats, Rays, build_rays};
pub use render::{DistanceLoss, RenderOutput, RenderWorkspace, render_distance};
pub use traverse::{CellVisit, GridDims, NoTraversal, T_FIXED_ONE, Traversal};

/// Counts a kernel reports about the rays it walked.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct TraversalStats {
    /// Rays given to the kernel.
    pub rays: u64,
    /// Rays refused by [`Traversal::new`]: a non-finite coordinate or zero length.
    pub rays_invalid: u64,
    /// Valid rays whose line (from the origin on) never enters the grid.
    pub rays_missed: u64,
    /// Valid rays not walked at all because their cells were proven to be already
    /// recorded by the previously walked rays of the same origin (see the kernels'
    /// `walk_every_ray`); their effect on the result is already there, and their cells
    /// are not counted in `cell_visits`.
    pub rays_shared: u64,
    /// Valid rays walked only from the point where they leave a proven common prefix
    /// with the previously walked rays of the same origin (see the kernels'
    /// `walk_every_ray`); the cells of the prefix are not counted in `cell_visits`.
    pub rays_shared_prefix: u64,
    /// Cells visited, summed over the rays walked (the throughput unit of the benchmarks).
    pub cell_visits: u64,
}

impl TraversalStats {
    /// Element-wise sum.
    /// Starts the traversal of one ray, counting it as invalid or missed when it has
    /// none (the shared bookkeeping of every kernel).
    pub(crate) fn start(
        &mut self,
        dims: &GridDims,
        ox: f32,
        oy: f32,
        ex: f32,
        ey: f32,
    ) -> Option<Traversal> {
        match Traversal::new(dims, ox, oy, ex, ey) {
            Ok(t) => Some(t),
            Err(NoTraversal::Invalid) => {
                self.rays_invalid += 1;
                None
            }
            Err(NoTraversal::Missed) => {
                self.rays_missed += 1;
                None
            }
        }
    }

    pub fn merged(self, o: TraversalStats) -> TraversalStats {
        TraversalStats {
            rays: self.rays + o.rays,
            rays_invalid: self.rays_invalid + o.rays_invalid,
            rays_missed: self.rays_missed + o.rays_missed,
            rays_shared: self.rays_shared + o.rays_shared,
            rays_shared_prefix: self.rays_shared_prefix + o.rays_shared_prefix,
            cell_visits: self.cell_visits + o.cell_visits,
        }
    }
}

/// Why a kernel refused its input. Shapes are checked before any work is done.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RaycastError {
    /// A tensor has the wrong number of elements.
    #[error("{what}: expected {expected} elements ([{horizons}, {length}, {width}]), got {got}")]
    TensorShape {
        /// Which argument.
        what: &'static str,
        /// Elements expected.
        expected: usize,
        /// Elements given.
        got: usize,
        /// Horizons (T).
        horizons: usize,
        /// Rows (L).
        length: usize,
        /// Columns (W).
        width: usize,
    },
    /// The arrays of a [`Rays`] differ in length.
    #[error(
        "rays of horizon {horizon}: arrays differ in length (ox {ox}, oy {oy}, ex {ex}, ey {ey}, obstacle {obstacle})"
    )]
    RayArrays {
        /// Horizon index.
        horizon: usize,
        /// `ox.len()`.
        ox: usize,
        /// `oy.len()`.
        oy: usize,
        /// `ex.len()`.
        ex: usize,
        /// `ey.len()`.
        ey: usize,
        /// `obstacle.len()`.
        obstacle: usize,
    },
    /// Per-point labels do not match the points.
    #[error("{what}: {got} labels for {points} points")]
    LabelCount {
        /// Which argument.
        what: &'static str,
        /// Points given.
        points: usize,
        /// Labels given.
        got: usize,
    },
    /// Grid dimensions that the kernels cannot index.
    #[error(
        "grid {width} x {length} with cell {cell_m} m: dimensions must be >= 1, cells < 2^31, cell finite and > 0"
    )]
    BadGrid {
        /// Columns.
        width: usize,
        /// Rows.
        length: usize,
        /// Cell size, metres.
        cell_m: f64,
    },
    /// No horizons were given.
    #[error("no horizons given")]
    NoHorizons,
}

/// Checks a `[T, L, W]` tensor length.
pub(crate) fn check_tensor(
    what: &'static str,
    got: usize,
    dims: &GridDims,
    horizons: usize,
) -> Result<(), RaycastError> {
    let expected = horizons * dims.cells();
    if got == expected {
        Ok(())
    } else {
        Err(RaycastError::TensorShape {
            what,
            expected,
            got,
            horizons,
            length: dims.length,
            width: dims.width,
        })
    }
}

/// Checks every horizon's ray arrays.
pub(crate) fn check_rays(rays: &[Rays]) -> Result<(), RaycastError> {
    if rays.is_empty() {
        return Err(RaycastError::NoHorizons);
    }
    rays.iter().enumerate().try_for_each(|(h, r)| r.check(h))
}
