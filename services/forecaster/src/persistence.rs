//! The persistence baseline: the present occupancy carried forward to every horizon.

use occ_geom::Grid;

use crate::{Backend, ForecastError, check_lengths};

/// Logit magnitude of the persistence forecast: `+L` where the present sweep saw the cell
/// occupied, `-L` elsewhere. `sigmoid(4) ~ 0.982`, confident but not saturated, so BCE and
/// the raycast critic stay finite.
pub const PERSISTENCE_LOGIT: f32 = 4.0;

/// Height bins whose centre lies below this height in the sensor frame are left out of the
/// persistence map: they hold the ground (about 1.84 m below the simulated sensor), which
/// the critic rightly scores as free (ground returns end no obstacle ray). For another
/// mounting the cutoff is [`GROUND_CLEARANCE_M`] above its road.
pub const GROUND_CUTOFF_Z_M: f64 = -1.5;

/// How far above the road the ground cutoff lies, metres (1.84 - 1.5).
pub const GROUND_CLEARANCE_M: f64 = 0.34;

/// The first height bin whose centre lies at or above `cutoff_z_m`.
fn first_bin_above(grid: &Grid, cutoff_z_m: f64) -> usize {
    let c = grid.config();
    (0..grid.height)
        .take_while(|&z| c.z_min_m + (z as f64 + 0.5) * c.z_cell_m < cutoff_z_m)
        .count()
}

/// The last observed occupancy carried forward.
///
/// A cell is occupied in the present sweep (input slot `T_in - 1`) if any of its height bins
/// above the ground ([`GROUND_CUTOFF_Z_M`]) is non-zero; every horizon gets `+L` there and `-L` elsewhere, and the
/// residual cost is zero. Moving objects are not moved: that is what a learned model must
/// beat.
#[derive(Debug, Clone)]
pub struct Persistence {
    grid: Grid,
    logit: f32,
    /// The first height bin that counts (bins below [`GROUND_CUTOFF_Z_M`] hold the ground).
    min_bin: usize,
}

impl Persistence {
    /// A persistence forecaster for a grid, with [`PERSISTENCE_LOGIT`].
    pub fn new(grid: &Grid) -> Self {
        Self::with_logit(grid, PERSISTENCE_LOGIT)
    }

    /// A persistence forecaster with another logit magnitude `L` (its absolute value is used).
    pub fn with_logit(grid: &Grid, logit: f32) -> Self {
        let min_bin = first_bin_above(grid, GROUND_CUTOFF_Z_M);
        Self {
            grid: grid.clone(),
            logit: logit.abs(),
            min_bin,
        }
    }
}

/// The input channels persistence reads: the present sweep's (slot `T_in - 1`) height bins
/// above the ground ([`GROUND_CUTOFF_Z_M`]), channel `t * H + z`. The trainable network's
/// present-occupancy prior starts from the same channels.
pub fn present_channels(grid: &Grid) -> Vec<usize> {
    let p = Persistence::new(grid);
    let h = grid.height;
    let present = (grid.history() - 1) * h;
    (p.min_bin..h).map(|z| present + z).collect()
}

impl Backend for Persistence {
    fn set_sensor_height_m(&mut self, height_m: f64) {
        if occ_ground::plausible_height(height_m) {
            self.min_bin = first_bin_above(&self.grid, GROUND_CLEARANCE_M - height_m);
        }
    }

    fn forecast(
        &mut self,
        input_u8: &[u8],
        out_logits: &mut [f32],
        out_residual: &mut [f32],
    ) -> Result<(), ForecastError> {
        check_lengths(&self.grid, input_u8, out_logits, out_residual)?;
        let cells = self.grid.cells();
        let h = self.grid.height;
        let present = (self.grid.history() - 1) * h * cells;
        let (first, rest) = out_logits.split_at_mut(cells);
        first.fill(-self.logit);
        for z in self.min_bin..h {
            let start = present + z * cells;
            let bins = &input_u8[start..start + cells];
            for (logit, &v) in first.iter_mut().zip(bins) {
                if v != 0 {
                    *logit = self.logit;
                }
            }
        }
        for horizon in rest.chunks_exact_mut(cells) {
            horizon.copy_from_slice(first);
        }
        out_residual.fill(0.0);
        Ok(())
    }
}
