//! The forecaster stage (DESIGN.md, "The graph"): turns the BEV input tensor into a forecast.
//!
//! Input: the voxelizer's `u8` tensor `[T_in * H, L, W]`, channel `t * H + z`, slot
//! `T_in - 1` being the present sweep ([`occ_geom::Grid::input_shape`]). Output: occupancy
//! logits and residual cost, each `f32` `[T_out, L, W]` ([`occ_geom::Grid::forecast_shape`]),
//! which the graph's `forecast` edge carries as `[2, T_out, L, W]` in that order.
//!
//! Two backends implement [`Backend`]:
//! - [`Persistence`]: the last observed occupancy carried forward to every horizon, an
//!   honest baseline;
//! - [`OnnxForecaster`]: an ONNX model run by tract, on a configurable number of threads.
//!
//! [`stage::ForecasterStage`] runs a backend as the graph's `forecaster` process (`main.rs`).

mod bench;
mod error;
mod onnx;
mod persistence;
pub mod reduce;
pub mod stage;
pub mod trainable;

pub use bench::{bench, bench_input};
pub use error::ForecastError;
pub use onnx::{InputType, OnnxForecaster, OpTime};
pub use persistence::{GROUND_CUTOFF_Z_M, PERSISTENCE_LOGIT, Persistence};

/// A forecaster: one BEV input in, one forecast out, written into caller-provided slices
/// (later a loaned shared-memory sample).
pub trait Backend {
    /// Forecasts from `input_u8` (`[T_in * H, L, W]`), writing occupancy logits and residual
    /// cost (each `[T_out, L, W]`, row-major) into the two output slices. Every slice must
    /// have exactly the grid's length; otherwise nothing is written and an error returned.
    fn forecast(
        &mut self,
        input_u8: &[u8],
        out_logits: &mut [f32],
        out_residual: &mut [f32],
    ) -> Result<(), ForecastError>;

    /// The sensor's height above the ground for the next forecasts, metres (what the
    /// `bev_input` frame carries). A learned backend ignores it (the default).
    fn set_sensor_height_m(&mut self, height_m: f64) {
        let _ = height_m;
    }
}

/// Checks the three slice lengths against a grid, as every backend must before writing.
pub(crate) fn check_lengths(
    grid: &occ_geom::Grid,
    input: &[u8],
    out_logits: &[f32],
    out_residual: &[f32],
) -> Result<(), ForecastError> {
    let [c, l, w] = grid.input_shape();
    let expected_in = c * l * w;
    if input.len() != expected_in {
        return Err(ForecastError::InputLength {
            expected: expected_in,
            got: input.len(),
        });
    }
    let [t, l, w] = grid.forecast_shape();
    let expected_out = t * l * w;
    for (which, got) in [
        ("occupancy logits", out_logits.len()),
        ("residual cost", out_residual.len()),
    ] {
        if got != expected_out {
            return Err(ForecastError::OutputLength {
                which,
                expected: expected_out,
                got,
            });
        }
    }
    Ok(())
}
