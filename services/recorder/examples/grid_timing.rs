//! Quick timing of the recorder's grid path on a grid profile: `cargo run --release -p
//! occ-recorder --example grid_timing -- [cpu|reference] [frames]`. For three kinds of input
//! (a persistence-like forecast: logits +-4, ~5% occupied cells in blobs, a raycast freespace;
//! the same with the 5% scattered cell by cell; uniform random values) it writes `frames`
//! forecasts and freespace grids to a temporary MCAP and prints ms per frame (writer calls and
//! `finish`, over all frames) and bytes per frame (file size / frames), for the occupancy grids
//! alone (`cost_every = 0`), the freespace grids alone, and the forecast with the default
//! `cost_every`; at zstd level 1 (the recorder's) and 3 (zstd's default, the recorder's level
//! before).

#![allow(clippy::print_stdout)] // the example's output

use std::path::Path;

use occ_clock::Stopwatch;
use occ_geom::{Grid, Profile};
use occ_msg::{DType, FrameHeader, TensorHeader};
use occ_recorder::{GraphRecord, RecordingOptions, RecordingWriter};

/// splitmix64: a small deterministic generator.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

/// A world of blobs (boxes) covering ~5% of the cells, taller than the grid so that the grid's
/// window slides along it as the ego moves.
struct World {
    rows: usize,
    cols: usize,
    occupied: Vec<bool>,
}

impl World {
    fn new(grid: &Grid, extra_rows: usize, rng: &mut Rng) -> Self {
        let (rows, cols) = (grid.length + extra_rows, grid.width);
        let mut occupied = vec![false; rows * cols];
        let target = rows * cols / 20;
        let mut n = 0;
        while n < target {
            let (h, w) = (2 + rng.below(12), 2 + rng.below(6));
            let (r0, c0) = (rng.below(rows - h), rng.below(cols - w));
            for r in r0..r0 + h {
                for c in c0..c0 + w {
                    let cell = &mut occupied[r * cols + c];
                    n += usize::from(!*cell);
                    *cell = true;
                }
            }
        }
        Self {
            rows,
            cols,
            occupied,
        }
    }

    /// ~5% of the cells occupied one by one, at random (no blobs).
    fn scattered(grid: &Grid, extra_rows: usize, rng: &mut Rng) -> Self {
        let (rows, cols) = (grid.length + extra_rows, grid.width);
        let occupied = (0..rows * cols).map(|_| rng.below(20) == 0).collect();
        Self {
            rows,
            cols,
            occupied,
        }
    }

    fn at(&self, row: usize, col: usize) -> bool {
        row < self.rows && self.occupied[row * self.cols + col]
    }
}

/// Inputs of one frame: forecast `[2, T, L, W]` and freespace `[T, L, W]`.
struct Frame {
    forecast: Vec<f32>,
    freespace: Vec<i8>,
}

/// Persistence-like: every horizon the present occupancy at +-4, cost 0; freespace by casting
/// rays from the sensor cell through the world as seen `shift` rows further on.
fn realistic(grid: &Grid, world: &World, sweep: usize) -> Frame {
    let [t_out, l, w] = grid.forecast_shape();
    let cells = l * w;
    let origin = 2 * sweep;
    let mut forecast = vec![0.0f32; 2 * t_out * cells];
    for r in 0..l {
        for c in 0..w {
            let v = if world.at(origin + r, c) { 4.0 } else { -4.0 };
            for t in 0..t_out {
                forecast[t * cells + r * w + c] = v;
            }
        }
    }
    let (sr, sc) = (l as f32 / 2.0, w as f32 / 2.0);
    let mut freespace = vec![0i8; t_out * cells];
    for (t, &h) in grid.horizon_sweeps().iter().enumerate() {
        let shift = origin + 2 * h;
        let plane = &mut freespace[t * cells..(t + 1) * cells];
        for k in 0..1440 {
            let a = k as f32 * std::f32::consts::TAU / 1440.0;
            let (dr, dc) = (a.cos(), a.sin());
            for step in 0..(0.45 * l as f32) as usize * 2 {
                let d = step as f32 * 0.5;
                let (r, c) = (sr + d * dr, sc + d * dc);
                if r < 0.0 || c < 0.0 || r >= l as f32 || c >= w as f32 {
                    break;
                }
                let (r, c) = (r as usize, c as usize);
                if world.at(shift + r, c) {
                    plane[r * w + c] = 1;
                    break;
                }
                plane[r * w + c] = -1;
            }
        }
    }
    Frame {
        forecast,
        freespace,
    }
}

/// Uniform random: logits in [-8, 8], cost in [0, 10], freespace in {-1, 0, 1}.
fn random(grid: &Grid, rng: &mut Rng) -> Frame {
    let [t_out, l, w] = grid.forecast_shape();
    let n = t_out * l * w;
    let mut forecast: Vec<f32> = (0..n).map(|_| 16.0 * rng.unit() - 8.0).collect();
    forecast.extend((0..n).map(|_| 10.0 * rng.unit()));
    let freespace = (0..n).map(|_| rng.below(3) as i8 - 1).collect();
    Frame {
        forecast,
        freespace,
    }
}

fn header(
    grid: &Grid,
    sweep: usize,
    dtype: DType,
    shape: &[usize],
) -> Result<TensorHeader, String> {
    let frame = FrameHeader {
        sequence: sweep as u64,
        sweep_id: sweep as u64,
        sensor_time_ns: 1_000_000_000 + sweep as i64 * 100_000_000,
        ..FrameHeader::default()
    };
    TensorHeader::new(frame, dtype, shape, grid.grid_from_sensor())
        .ok_or_else(|| format!("rank of {shape:?} too high"))
}

/// Writes every frame's forecast (or freespace) to `path`: (ms per frame, bytes per frame).
fn measure(
    grid: &Grid,
    frames: &[Frame],
    path: &Path,
    freespace: bool,
    options: RecordingOptions,
) -> Result<(f64, f64), Box<dyn std::error::Error>> {
    let [t_out, l, w] = grid.forecast_shape();
    let sw = Stopwatch::start();
    let mut rec =
        RecordingWriter::with_options(path, &GraphRecord::default(), grid, "lidar", options)?;
    for (s, f) in frames.iter().enumerate() {
        if freespace {
            let h = header(grid, s, DType::I8, &[t_out, l, w])?;
            rec.write_freespace(&h, &f.freespace)?;
        } else {
            let h = header(grid, s, DType::F32, &[2, t_out, l, w])?;
            rec.write_forecast(&h, &f.forecast)?;
        }
    }
    rec.finish()?;
    let ms = sw.elapsed_s() * 1e3 / frames.len() as f64;
    let bytes = std::fs::metadata(path)?.len() as f64 / frames.len() as f64;
    Ok((ms, bytes))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let profile = Profile::from_name(&args.next().unwrap_or_else(|| "cpu".into()))?;
    let n: usize = args.next().map_or(Ok(60), |s| s.parse())?;
    let grid = Grid::profile(profile);
    let mut rng = Rng(7);
    let world = World::new(&grid, 2 * n + 64, &mut rng);
    let scattered = World::scattered(&grid, 2 * n + 64, &mut rng);
    let dir = std::env::temp_dir().join(format!("occ_grid_timing_{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    for (name, frames) in [
        (
            "persistence-like",
            (0..n)
                .map(|s| realistic(&grid, &world, s))
                .collect::<Vec<_>>(),
        ),
        (
            "persistence-like, scattered",
            (0..n)
                .map(|s| realistic(&grid, &scattered, s))
                .collect::<Vec<_>>(),
        ),
        (
            "random",
            (0..n).map(|_| random(&grid, &mut rng)).collect::<Vec<_>>(),
        ),
    ] {
        let occupied = frames
            .iter()
            .map(|f| {
                f.forecast[..grid.cells()]
                    .iter()
                    .filter(|&&v| v > 0.0)
                    .count()
            })
            .sum::<usize>() as f64
            / (n * grid.cells()) as f64;
        println!("{name} ({n} frames, {:.1}% occupied):", 100.0 * occupied);
        for level in [1, 3] {
            let options = RecordingOptions {
                zstd_level: level,
                ..RecordingOptions::DEFAULT
            };
            let no_cost = RecordingOptions {
                cost_every: 0,
                ..options
            };
            let path = dir.join("grids.mcap");
            let (o_ms, o_bytes) = measure(&grid, &frames, &path, false, no_cost)?;
            let (s_ms, s_bytes) = measure(&grid, &frames, &path, true, options)?;
            let (f_ms, f_bytes) = measure(&grid, &frames, &path, false, options)?;
            println!(
                "  zstd {level}: occupancy {o_ms:.2} ms {:.1} kB/frame; freespace {s_ms:.2} ms \
                 {:.1} kB/frame; occupancy + freespace {:.2} ms {:.1} kB/frame; forecast with \
                 cost every {}: {f_ms:.2} ms {:.1} kB/frame",
                o_bytes / 1e3,
                s_bytes / 1e3,
                o_ms + s_ms,
                (o_bytes + s_bytes) / 1e3,
                options.cost_every,
                f_bytes / 1e3,
            );
        }
    }
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}
