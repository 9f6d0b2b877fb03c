//! The persistence baseline: the present occupancy carried forward to every horizon.

use occ_geom::Grid;

use crate::{Backend, ForecastError, check_lengths};

/// Logit magnitude of the persistence forecast: `+L` where the present sweep saw the cell
/// occupied, `-L` elsewhere. `sigmoid(4) ~ 0.982`, confident but not saturated, so BCE and
/// the raycast critic stay finite.
pub const PERSISTENCE_LOGIT: f32 = 4.0;

/// The last observed occupancy carried forward.
///
/// A cell is occupied in the present sweep (input slot `T_in - 1`) if any of its `H`
/// height bins is non-zero; every horizon gets `+L` there and `-L` elsewhere, and the
/// residual cost is zero. Moving objects are not moved: that is what a learned model must
/// beat.
#[derive(Debug, Clone)]
pub struct Persistence {
    grid: Grid,
    logit: f32,
}

impl Persistence {
    /// A persistence forecaster for a grid, with [`PERSISTENCE_LOGIT`].
    pub fn new(grid: &Grid) -> Self {
        Self::with_logit(grid, PERSISTENCE_LOGIT)
    }

    /// A persistence forecaster with another logit magnitude `L` (its absolute value is used).
    pub fn with_logit(grid: &Grid, logit: f32) -> Self {
        Self {
            grid: grid.clone(),
            logit: logit.abs(),
        }
    }
}

impl Backend for Persistence {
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
        for z in 0..h {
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
