//! The BEV grid: a validated configuration with named profiles, and cell indexing.

use serde::{Deserialize, Serialize};

/// Named grid profiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Profile {
    /// ALGORITHMS.md §1: 704 x 400 x 27 cells at 0.2 m, 20 sweeps, 7 horizons.
    Reference,
    /// The real-time CPU profile (ARCHITECTURE.md gives the reasons for its numbers).
    Cpu,
    /// The `cpu` profile's grid moved 25.6 m forward (y in [-25.6, 76.8)): the same cells
    /// and cost, 76.8 m of view ahead for highway speeds (ARCHITECTURE.md, "The planner's
    /// choice").
    #[serde(rename = "cpu_ahead")]
    CpuAhead,
}

impl Profile {
    /// Every profile, for listing.
    pub const ALL: [Profile; 3] = [Profile::Reference, Profile::Cpu, Profile::CpuAhead];

    /// The profile's name as written in graph files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Profile::Reference => "reference",
            Profile::Cpu => "cpu",
            Profile::CpuAhead => "cpu_ahead",
        }
    }

    /// Parses a profile name.
    pub fn from_name(name: &str) -> Result<Profile, GridError> {
        Profile::ALL
            .into_iter()
            .find(|p| p.name() == name)
            .ok_or_else(|| GridError::UnknownProfile {
                name: name.to_string(),
            })
    }

    /// The configuration of this profile.
    pub fn config(self) -> GridConfig {
        match self {
            Profile::Reference => GridConfig::reference(),
            Profile::Cpu => GridConfig::cpu(),
            Profile::CpuAhead => GridConfig::cpu_ahead(),
        }
    }
}

/// Points on the ego vehicle itself, in the sensor frame of their own sweep, are removed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoBox {
    /// Lateral extent, metres.
    pub x_min_m: f64,
    /// Lateral extent, metres.
    pub x_max_m: f64,
    /// Longitudinal extent, metres.
    pub y_min_m: f64,
    /// Longitudinal extent, metres.
    pub y_max_m: f64,
}

impl EgoBox {
    /// ALGORITHMS.md §1: x in [-0.8, 0.8], y in [-1.5, 2.5].
    pub const REFERENCE: EgoBox = EgoBox {
        x_min_m: -0.8,
        x_max_m: 0.8,
        y_min_m: -1.5,
        y_max_m: 2.5,
    };

    /// The simulated car of `occ sim` (1.9 m wide, 4.0 m long, its centre 0.5 m ahead of the
    /// lidar): x in [-0.95, 0.95], y in [-1.5, 2.5].
    pub const SIM_CAR: EgoBox = EgoBox {
        x_min_m: -0.95,
        x_max_m: 0.95,
        y_min_m: -1.5,
        y_max_m: 2.5,
    };

    /// Checks that every bound is finite and that the sensor (the origin) lies strictly
    /// inside: the critic's footprint rule starts every ray where it leaves the box.
    pub fn validate(&self) -> Result<(), GridError> {
        for (field, value, below_zero) in [
            ("x_min_m", self.x_min_m, true),
            ("x_max_m", self.x_max_m, false),
            ("y_min_m", self.y_min_m, true),
            ("y_max_m", self.y_max_m, false),
        ] {
            let inside = if below_zero { value < 0.0 } else { value > 0.0 };
            if !(value.is_finite() && inside) {
                return Err(GridError::EgoBoxOutside { field, value });
            }
        }
        Ok(())
    }

    /// Whether a sensor-frame point (x, y) is on the ego vehicle (closed box).
    #[inline]
    pub fn contains(&self, x_m: f32, y_m: f32) -> bool {
        let (x, y) = (f64::from(x_m), f64::from(y_m));
        x >= self.x_min_m && x <= self.x_max_m && y >= self.y_min_m && y <= self.y_max_m
    }
}

impl std::str::FromStr for EgoBox {
    type Err = String;

    /// `x_min_m,x_max_m,y_min_m,y_max_m` in metres (the stages' `--ego-box`), validated.
    fn from_str(text: &str) -> Result<EgoBox, String> {
        let values: Vec<f64> = text
            .split(',')
            .map(|v| v.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|e| format!("{text:?}: {e} (expected x_min_m,x_max_m,y_min_m,y_max_m)"))?;
        let [x_min_m, x_max_m, y_min_m, y_max_m] = values[..] else {
            return Err(format!(
                "{text:?}: {} values, expected 4 (x_min_m,x_max_m,y_min_m,y_max_m)",
                values.len()
            ));
        };
        let b = EgoBox {
            x_min_m,
            x_max_m,
            y_min_m,
            y_max_m,
        };
        b.validate().map_err(|e| e.to_string())?;
        Ok(b)
    }
}

impl Grid {
    /// This grid with another ego box (validated).
    pub fn with_ego_box(&self, ego_box: EgoBox) -> Result<Grid, GridError> {
        Grid::new(GridConfig {
            ego_box,
            ..self.config().clone()
        })
    }
}

/// The grid as written in configuration. Validate it with [`Grid::new`].
///
/// Extents are half-open: x in `[x_min_m, x_max_m)`. Each extent must be a whole
/// number of cells.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridConfig {
    /// Lateral extent (columns), metres.
    pub x_min_m: f64,
    /// Lateral extent (columns), metres.
    pub x_max_m: f64,
    /// Longitudinal extent (rows), metres.
    pub y_min_m: f64,
    /// Longitudinal extent (rows), metres.
    pub y_max_m: f64,
    /// Vertical extent (height bins), metres.
    pub z_min_m: f64,
    /// Vertical extent (height bins), metres.
    pub z_max_m: f64,
    /// Cell size in x and y, metres.
    pub cell_m: f64,
    /// Height-bin size, metres.
    pub z_cell_m: f64,
    /// Number of past sweeps in the input tensor (T_in), the present one included.
    pub history: usize,
    /// Take every `history_stride`-th sweep into the history (1 = consecutive sweeps).
    pub history_stride: usize,
    /// Nominal sweep period of the sensor, milliseconds.
    pub sweep_period_ms: u64,
    /// Forecast times, milliseconds after the present sweep (index 0 is the present).
    pub horizons_ms: Vec<u64>,
    /// Points on the ego vehicle (sensor frame) are removed.
    pub ego_box: EgoBox,
}

impl GridConfig {
    /// ALGORITHMS.md §1 (nuScenes): x [-40, 40), y [-70.4, 70.4), z [-2, 3.4) at 0.2 m,
    /// 20 sweeps at 20 Hz, 7 forecasts at 0, 0.5, ..., 3.0 s.
    pub fn reference() -> GridConfig {
        GridConfig {
            x_min_m: -40.0,
            x_max_m: 40.0,
            y_min_m: -70.4,
            y_max_m: 70.4,
            z_min_m: -2.0,
            z_max_m: 3.4,
            cell_m: 0.2,
            z_cell_m: 0.2,
            history: 20,
            history_stride: 1,
            sweep_period_ms: 50,
            horizons_ms: (0..7).map(|k| k * 500).collect(),
            ego_box: EgoBox::REFERENCE,
        }
    }

    /// The real-time CPU profile: 0.4 m cells over x [-32, 32), y [-51.2, 51.2), nine
    /// 0.6 m height bins, 5 sweeps taken every other sweep of a 10 Hz sensor (0.8 s),
    /// the same 7 horizons. 256 x 160 cells, 45 input channels: about 1/30 of the
    /// reference input. ARCHITECTURE.md gives the budget behind these numbers. The ego box
    /// is the simulated car's ([`EgoBox::SIM_CAR`]).
    pub fn cpu() -> GridConfig {
        GridConfig {
            x_min_m: -32.0,
            x_max_m: 32.0,
            y_min_m: -51.2,
            y_max_m: 51.2,
            z_min_m: -2.0,
            z_max_m: 3.4,
            cell_m: 0.4,
            z_cell_m: 0.6,
            history: 5,
            history_stride: 2,
            sweep_period_ms: 100,
            horizons_ms: (0..7).map(|k| k * 500).collect(),
            ego_box: EgoBox::SIM_CAR,
        }
    }
}

impl GridConfig {
    /// [`GridConfig::cpu`] moved 25.6 m forward: y in [-25.6, 76.8), the same 256 x 160 cells
    /// (so the same network and forecaster time), 3 s at 25.6 m/s ahead instead of 17 m/s.
    pub fn cpu_ahead() -> GridConfig {
        GridConfig {
            y_min_m: -25.6,
            y_max_m: 76.8,
            ..GridConfig::cpu()
        }
    }
}

/// Why a grid configuration was refused. `field` names the offending key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GridError {
    /// A value is not finite or not positive where it must be.
    #[error("grid.{field} = {value} must be finite and > 0")]
    NotPositive {
        /// Offending field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// An extent is empty or reversed.
    #[error("grid.{field}: min {min} must be below max {max}")]
    EmptyExtent {
        /// Offending axis.
        field: &'static str,
        /// Lower bound.
        min: f64,
        /// Upper bound.
        max: f64,
    },
    /// An extent is not a whole number of cells.
    #[error("grid.{field}: extent {extent_m} m is not a whole number of {cell_m} m cells")]
    NotWholeCells {
        /// Offending axis.
        field: &'static str,
        /// Extent length.
        extent_m: f64,
        /// Cell size along that axis.
        cell_m: f64,
    },
    /// A count that must be at least one is zero.
    #[error("grid.{field} must be at least 1")]
    Zero {
        /// Offending field.
        field: &'static str,
    },
    /// Horizons must be strictly increasing.
    #[error("grid.horizons_ms must be strictly increasing, got {horizons_ms:?}")]
    HorizonsNotIncreasing {
        /// The horizons.
        horizons_ms: Vec<u64>,
    },
    /// Horizons must be multiples of the sweep period, so each lands on a sweep.
    #[error("grid.horizons_ms: {horizon_ms} ms is not a multiple of sweep_period_ms {period_ms}")]
    HorizonOffSweep {
        /// The horizon.
        horizon_ms: u64,
        /// The sweep period.
        period_ms: u64,
    },
    /// The grid would be absurdly large.
    #[error("grid has {cells} cells per channel, more than the limit of {limit}")]
    TooLarge {
        /// Cells per channel.
        cells: usize,
        /// Limit.
        limit: usize,
    },
    /// The ego box does not hold the sensor strictly inside.
    #[error(
        "grid.ego_box.{field} = {value}: the sensor, at the origin, must lie strictly inside the ego box (x_min_m < 0 < x_max_m, y_min_m < 0 < y_max_m, all finite)"
    )]
    EgoBoxOutside {
        /// Offending bound.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// No such profile.
    #[error("unknown grid profile {name:?} (known: reference, cpu, cpu_ahead)")]
    UnknownProfile {
        /// The name asked for.
        name: String,
    },
}

/// Integer cell coordinates: column (x), row (y), height bin (z).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CellIndex {
    /// Column, along x.
    pub col: usize,
    /// Row, along y.
    pub row: usize,
    /// Height bin, along z.
    pub bin: usize,
}

/// A validated grid. Construct with [`Grid::new`]; the counts are derived.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    config: GridConfig,
    /// Columns (x).
    pub width: usize,
    /// Rows (y).
    pub length: usize,
    /// Height bins (z).
    pub height: usize,
}

const MAX_CELLS_PER_CHANNEL: usize = 1 << 26;

fn count_cells(field: &'static str, min: f64, max: f64, cell: f64) -> Result<usize, GridError> {
    if !(min.is_finite() && max.is_finite()) || min >= max {
        return Err(GridError::EmptyExtent { field, min, max });
    }
    let n = (max - min) / cell;
    let rounded = n.round();
    if (n - rounded).abs() > 1e-6 * n.max(1.0) || rounded < 1.0 {
        return Err(GridError::NotWholeCells {
            field,
            extent_m: max - min,
            cell_m: cell,
        });
    }
    Ok(rounded as usize)
}

impl Grid {
    /// Validates a configuration.
    pub fn new(config: GridConfig) -> Result<Grid, GridError> {
        config.ego_box.validate()?;
        for (field, value) in [("cell_m", config.cell_m), ("z_cell_m", config.z_cell_m)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(GridError::NotPositive { field, value });
            }
        }
        let width = count_cells("x", config.x_min_m, config.x_max_m, config.cell_m)?;
        let length = count_cells("y", config.y_min_m, config.y_max_m, config.cell_m)?;
        let height = count_cells("z", config.z_min_m, config.z_max_m, config.z_cell_m)?;
        if config.history == 0 {
            return Err(GridError::Zero { field: "history" });
        }
        if config.history_stride == 0 {
            return Err(GridError::Zero {
                field: "history_stride",
            });
        }
        if config.sweep_period_ms == 0 {
            return Err(GridError::Zero {
                field: "sweep_period_ms",
            });
        }
        if config.horizons_ms.is_empty() {
            return Err(GridError::Zero {
                field: "horizons_ms",
            });
        }
        if config.horizons_ms.windows(2).any(|w| w[0] >= w[1]) {
            return Err(GridError::HorizonsNotIncreasing {
                horizons_ms: config.horizons_ms.clone(),
            });
        }
        if let Some(&h) = config
            .horizons_ms
            .iter()
            .find(|&&h| h % config.sweep_period_ms != 0)
        {
            return Err(GridError::HorizonOffSweep {
                horizon_ms: h,
                period_ms: config.sweep_period_ms,
            });
        }
        // saturating: a 2^32 x 2^32 grid must not wrap to a small one
        let cells = width.saturating_mul(length);
        if cells > MAX_CELLS_PER_CHANNEL || height > 4096 {
            return Err(GridError::TooLarge {
                cells,
                limit: MAX_CELLS_PER_CHANNEL,
            });
        }
        Ok(Grid {
            config,
            width,
            length,
            height,
        })
    }

    /// A named profile's grid.
    pub fn profile(profile: Profile) -> Grid {
        match Grid::new(profile.config()) {
            Ok(g) => g,
            // The built-in profiles are validated by the tests below.
            Err(e) => unreachable!("built-in profile {} is invalid: {e}", profile.name()),
        }
    }

    /// The configuration this grid was built from.
    pub fn config(&self) -> &GridConfig {
        &self.config
    }

    /// Cells per channel, `L * W`.
    pub fn cells(&self) -> usize {
        self.width * self.length
    }

    /// Number of past sweeps in the input (T_in).
    pub fn history(&self) -> usize {
        self.config.history
    }

    /// Number of forecast times (T_out).
    pub fn horizons(&self) -> usize {
        self.config.horizons_ms.len()
    }

    /// Input channels, `T_in * H`.
    pub fn input_channels(&self) -> usize {
        self.config.history * self.height
    }

    /// Shape of the input tensor `[T_in * H, L, W]`.
    pub fn input_shape(&self) -> [usize; 3] {
        [self.input_channels(), self.length, self.width]
    }

    /// Shape of a forecast tensor `[T_out, L, W]`.
    pub fn forecast_shape(&self) -> [usize; 3] {
        [self.horizons(), self.length, self.width]
    }

    /// Cell of a point in the reference frame: `floor((p - min) / cell)`, `None` outside
    /// the half-open extent, or for a non-finite coordinate (ALGORITHMS.md §1, with the
    /// fix that points just below the minimum are dropped, not put in cell 0).
    pub fn cell_of(&self, p_m: [f64; 3]) -> Option<CellIndex> {
        let c = &self.config;
        let idx = |v: f64, min: f64, cell: f64, n: usize| -> Option<usize> {
            let f = ((v - min) / cell).floor();
            // Comparisons are false for NaN, so non-finite input is dropped here.
            if f >= 0.0 && f < n as f64 {
                Some(f as usize)
            } else {
                None
            }
        };
        Some(CellIndex {
            col: idx(p_m[0], c.x_min_m, c.cell_m, self.width)?,
            row: idx(p_m[1], c.y_min_m, c.cell_m, self.length)?,
            bin: idx(p_m[2], c.z_min_m, c.z_cell_m, self.height)?,
        })
    }

    /// Continuous 2D grid coordinates (column, row) of a reference-frame point, in cells.
    pub fn to_grid_xy(&self, x_m: f64, y_m: f64) -> (f64, f64) {
        let c = &self.config;
        ((x_m - c.x_min_m) / c.cell_m, (y_m - c.y_min_m) / c.cell_m)
    }

    /// Centre of a cell (column, row) in the reference frame, metres.
    pub fn cell_center_m(&self, col: usize, row: usize) -> (f64, f64) {
        let c = &self.config;
        (
            c.x_min_m + (col as f64 + 0.5) * c.cell_m,
            c.y_min_m + (row as f64 + 0.5) * c.cell_m,
        )
    }

    /// The affine map from sensor metres to grid cells, row-major 3x4, as carried in
    /// `occ_msg::TensorHeader::grid_from_sensor`.
    pub fn grid_from_sensor(&self) -> [f32; 12] {
        let c = &self.config;
        let (ic, iz) = (1.0 / c.cell_m, 1.0 / c.z_cell_m);
        [
            ic as f32,
            0.0,
            0.0,
            (-c.x_min_m * ic) as f32,
            0.0,
            ic as f32,
            0.0,
            (-c.y_min_m * ic) as f32,
            0.0,
            0.0,
            iz as f32,
            (-c.z_min_m * iz) as f32,
        ]
    }

    /// Forecast horizons in sweeps after the present one.
    pub fn horizon_sweeps(&self) -> Vec<usize> {
        self.config
            .horizons_ms
            .iter()
            .map(|h| (h / self.config.sweep_period_ms) as usize)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn a_grid_whose_cell_count_would_wrap_is_too_large() {
        // 2^32 x 2^32 cells: width * length wraps to 0 in 64 bits
        let side = 4_294_967_296.0;
        let config = GridConfig {
            x_min_m: 0.0,
            x_max_m: side,
            y_min_m: 0.0,
            y_max_m: side,
            cell_m: 1.0,
            ..Profile::Cpu.config()
        };
        assert!(
            matches!(Grid::new(config), Err(GridError::TooLarge { cells, .. }) if cells == usize::MAX),
            "a 2^32 x 2^32 grid was accepted"
        );
    }

    #[test]
    fn reference_profile_matches_algorithms_md() {
        let g = Grid::profile(Profile::Reference);
        assert_eq!((g.length, g.width, g.height), (704, 400, 27));
        assert_eq!(g.input_shape(), [540, 704, 400]);
        assert_eq!(g.forecast_shape(), [7, 704, 400]);
        assert_eq!(g.horizon_sweeps(), vec![0, 10, 20, 30, 40, 50, 60]);
    }

    #[test]
    fn cpu_profile_is_valid_and_smaller() {
        let g = Grid::profile(Profile::Cpu);
        assert_eq!((g.length, g.width, g.height), (256, 160, 9));
        assert_eq!(g.input_channels(), 45);
        assert_eq!(g.horizon_sweeps(), vec![0, 5, 10, 15, 20, 25, 30]);
        let r = Grid::profile(Profile::Reference);
        assert!(g.cells() * g.input_channels() * 25 < r.cells() * r.input_channels());
    }

    #[test]
    fn an_ego_box_must_hold_the_sensor() {
        assert_eq!(EgoBox::SIM_CAR.validate(), Ok(()));
        for (bad, field) in [
            (
                EgoBox {
                    x_min_m: 0.1,
                    ..EgoBox::SIM_CAR
                },
                "x_min_m",
            ),
            (
                EgoBox {
                    y_max_m: f64::NAN,
                    ..EgoBox::SIM_CAR
                },
                "y_max_m",
            ),
        ] {
            let err = Grid::new(GridConfig {
                ego_box: bad,
                ..GridConfig::cpu()
            })
            .unwrap_err();
            assert!(
                matches!(err, GridError::EgoBoxOutside { field: f, .. } if f == field),
                "{err}"
            );
        }
        assert_eq!("-1,1,-2,3".parse::<EgoBox>().map(|b| b.y_max_m), Ok(3.0));
        assert!("-1,1,-2".parse::<EgoBox>().is_err());
        assert!("1,2,-2,3".parse::<EgoBox>().is_err());
        assert!("a,1,-2,3".parse::<EgoBox>().is_err());
    }

    #[test]
    fn cpu_ahead_is_the_cpu_grid_moved_forward() {
        let (a, c) = (
            Grid::profile(Profile::CpuAhead),
            Grid::profile(Profile::Cpu),
        );
        assert_eq!(a.input_shape(), c.input_shape());
        assert!((a.config().y_max_m - c.config().y_max_m - 25.6).abs() < 1e-9);
        assert_eq!(Profile::from_name("cpu_ahead"), Ok(Profile::CpuAhead));
    }

    #[test]
    fn profiles_round_trip_through_toml() {
        for p in Profile::ALL {
            let text = toml::to_string(&p.config()).unwrap();
            let back: GridConfig = toml::from_str(&text).unwrap();
            assert_eq!(back, p.config());
            assert_eq!(Profile::from_name(p.name()).unwrap(), p);
        }
        assert!(Profile::from_name("gpu").is_err());
    }

    #[test]
    fn unknown_fields_are_refused() {
        let mut text = toml::to_string(&GridConfig::cpu()).unwrap();
        text.push_str("\ncell_size = 3\n");
        let err = toml::from_str::<GridConfig>(&text).unwrap_err().to_string();
        assert!(err.contains("cell_size"), "{err}");
    }

    #[test]
    fn invalid_configs_name_their_field() {
        let mut c = GridConfig::cpu();
        c.cell_m = 0.3;
        assert!(matches!(
            Grid::new(c),
            Err(GridError::NotWholeCells { field: "x", .. })
        ));
        let mut c = GridConfig::cpu();
        c.x_min_m = 40.0;
        assert!(matches!(
            Grid::new(c),
            Err(GridError::EmptyExtent { field: "x", .. })
        ));
        let mut c = GridConfig::cpu();
        c.cell_m = f64::NAN;
        assert!(matches!(
            Grid::new(c),
            Err(GridError::NotPositive {
                field: "cell_m",
                ..
            })
        ));
        let mut c = GridConfig::cpu();
        c.horizons_ms = vec![0, 500, 500];
        assert!(matches!(
            Grid::new(c),
            Err(GridError::HorizonsNotIncreasing { .. })
        ));
        let mut c = GridConfig::cpu();
        c.horizons_ms = vec![0, 250];
        assert!(matches!(
            Grid::new(c),
            Err(GridError::HorizonOffSweep {
                horizon_ms: 250,
                ..
            })
        ));
        let mut c = GridConfig::cpu();
        c.history = 0;
        assert!(matches!(
            Grid::new(c),
            Err(GridError::Zero { field: "history" })
        ));
    }

    #[test]
    fn cell_indexing_floors_and_drops_outside() {
        let g = Grid::profile(Profile::Reference);
        // The minimum corner is cell 0.
        assert_eq!(
            g.cell_of([-40.0, -70.4, -2.0]),
            Some(CellIndex {
                col: 0,
                row: 0,
                bin: 0
            })
        );
        // Just below the minimum is dropped, not truncated into cell 0 (the fix).
        assert_eq!(g.cell_of([-40.05, 0.0, 0.0]), None);
        assert_eq!(g.cell_of([0.0, -70.45, 0.0]), None);
        assert_eq!(g.cell_of([0.0, 0.0, -2.1]), None);
        // The maximum is excluded (half-open).
        assert_eq!(g.cell_of([40.0, 0.0, 0.0]), None);
        assert_eq!(
            g.cell_of([39.99, 70.39, 3.39])
                .map(|c| (c.col, c.row, c.bin)),
            Some((399, 703, 26))
        );
        // Origin lands in the cell right of and ahead of the centre line.
        assert_eq!(
            g.cell_of([0.0, 0.0, 0.0]),
            Some(CellIndex {
                col: 200,
                row: 352,
                bin: 10
            })
        );
        assert_eq!(g.cell_of([f64::NAN, 0.0, 0.0]), None);
        assert_eq!(g.cell_of([f64::INFINITY, 0.0, 0.0]), None);
    }

    #[test]
    fn grid_from_sensor_agrees_with_cell_of() {
        let g = Grid::profile(Profile::Cpu);
        let m = g.grid_from_sensor();
        let p = [3.3, -7.7, 1.1];
        let c = g.cell_of(p).unwrap();
        let apply = |r: usize| {
            f64::from(m[4 * r]) * p[0]
                + f64::from(m[4 * r + 1]) * p[1]
                + f64::from(m[4 * r + 2]) * p[2]
                + f64::from(m[4 * r + 3])
        };
        assert_eq!(apply(0).floor() as usize, c.col);
        assert_eq!(apply(1).floor() as usize, c.row);
        assert_eq!(apply(2).floor() as usize, c.bin);
    }

    proptest! {
        #[test]
        fn cell_of_matches_a_brute_force_search(x in -45.0f64..45.0, y in -75.0f64..75.0, z in -3.0f64..4.0) {
            let g = Grid::profile(Profile::Cpu);
            let c = g.config().clone();
            let brute = |v: f64, min: f64, cell: f64, n: usize| (0..n).find(|&i| {
                let lo = min + i as f64 * cell;
                v >= lo && v < lo + cell
            });
            let expect = match (brute(x, c.x_min_m, c.cell_m, g.width), brute(y, c.y_min_m, c.cell_m, g.length), brute(z, c.z_min_m, c.z_cell_m, g.height)) {
                (Some(col), Some(row), Some(bin)) => Some(CellIndex { col, row, bin }),
                _ => None,
            };
            let got = g.cell_of([x, y, z]);
            // Float rounding at a cell face may move a point by one cell; away from
            // faces the two must agree exactly.
            let near_face = |v: f64, min: f64, cell: f64| {
                let f = (v - min) / cell;
                (f - f.round()).abs() < 1e-9
            };
            if !(near_face(x, c.x_min_m, c.cell_m) || near_face(y, c.y_min_m, c.cell_m) || near_face(z, c.z_min_m, c.z_cell_m)) {
                prop_assert_eq!(got, expect);
            }
        }
    }
}
