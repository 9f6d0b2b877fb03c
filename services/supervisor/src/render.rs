//! Pictures: a bird's-eye view of one sweep with its object boxes, as PNG.

use std::path::Path;

use anyhow::Context;
use nalgebra::Point3;
use occ_geom::{Grid, ObjectBox, Pose};

/// An RGB image, row 0 at the top.
struct Canvas {
    width: usize,
    height: usize,
    rgb: Vec<u8>,
    /// Pixels outside `[x0, x1) x [y0, y1)` are not drawn (one panel of a figure).
    clip: Option<(i64, i64, i64, i64)>,
}

impl Canvas {
    fn new(width: usize, height: usize, background: [u8; 3]) -> Canvas {
        let mut rgb = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            rgb.extend_from_slice(&background);
        }
        Canvas {
            width,
            height,
            rgb,
            clip: None,
        }
    }

    fn put(&mut self, x: i64, y: i64, color: [u8; 3]) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
            return;
        }
        if let Some((x0, y0, x1, y1)) = self.clip
            && (!(x0..x1).contains(&x) || !(y0..y1).contains(&y))
        {
            return;
        }
        let i = (y as usize * self.width + x as usize) * 3;
        if let Some(px) = self.rgb.get_mut(i..i + 3) {
            px.copy_from_slice(&color);
        }
    }

    /// A line by simple sampling (enough for box outlines).
    fn line(&mut self, a: (f64, f64), b: (f64, f64), color: [u8; 3]) {
        let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).clamp(1, 100_000);
        for k in 0..=steps {
            let t = k as f64 / steps as f64;
            let x = a.0 + (b.0 - a.0) * t;
            let y = a.1 + (b.1 - a.1) * t;
            self.put(x.floor() as i64, y.floor() as i64, color);
        }
    }

    fn write_png(&self, path: &Path) -> anyhow::Result<()> {
        let file =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut encoder = png::Encoder::new(
            std::io::BufWriter::new(file),
            self.width as u32,
            self.height as u32,
        );
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder
            .write_header()
            .with_context(|| format!("writing {}", path.display()))?;
        writer
            .write_image_data(&self.rgb)
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }
}

/// Height colours from low (blue) to high (yellow).
fn height_color(z_m: f32, z_min: f32, z_max: f32) -> [u8; 3] {
    let t = ((z_m - z_min) / (z_max - z_min)).clamp(0.0, 1.0);
    [
        (40.0 + 215.0 * t) as u8,
        (120.0 + 120.0 * t) as u8,
        (255.0 * (1.0 - t)) as u8,
    ]
}

/// Draws one sweep in its own sensor frame over `grid`'s extent (one pixel per
/// cell, forward up): object boxes outlined in dark red, points over them coloured
/// by height (ground-level points grey), the ego box in white.
pub fn sweep_bev_png(
    grid: &Grid,
    points_sensor: &[[f32; 3]],
    world_from_sensor: &Pose,
    boxes_world: &[ObjectBox],
    path: &Path,
) -> anyhow::Result<()> {
    let c = grid.config();
    let (w, l) = (grid.width, grid.length);
    let mut canvas = Canvas::new(w, l, [16, 16, 20]);
    // Pixel of a sensor-frame (x, y): column from x, row from y with forward up.
    let pixel = |x_m: f64, y_m: f64| -> (f64, f64) {
        let (col, row) = grid.to_grid_xy(x_m, y_m);
        (col, l as f64 - row)
    };
    let sensor_from_world = world_from_sensor.inverse();
    for b in boxes_world {
        let corners = b.transformed(&sensor_from_world).footprint_corners();
        for k in 0..4 {
            let a = corners[k];
            let z = corners[(k + 1) % 4];
            canvas.line(pixel(a[0], a[1]), pixel(z[0], z[1]), [120, 40, 40]);
        }
    }
    // grey below 0.25 m above the road, the road where the sweep itself puts it
    let ground_z = (0.25 - occ_ground::resolve_sensor_height_m(None, points_sensor)) as f32;
    for p in points_sensor {
        let (x, y) = pixel(f64::from(p[0]), f64::from(p[1]));
        let color = if p[2] < ground_z {
            [90, 90, 100]
        } else {
            height_color(p[2], ground_z, c.z_max_m as f32)
        };
        canvas.put(x.floor() as i64, y.floor() as i64, color);
    }
    let e = c.ego_box;
    let ego = [
        (e.x_min_m, e.y_min_m),
        (e.x_max_m, e.y_min_m),
        (e.x_max_m, e.y_max_m),
        (e.x_min_m, e.y_max_m),
    ];
    for k in 0..4 {
        let (a, z) = (ego[k], ego[(k + 1) % 4]);
        canvas.line(pixel(a.0, a.1), pixel(z.0, z.1), [255, 255, 255]);
    }
    // The sensor origin.
    let o = world_from_sensor.inverse_transform_point(&(world_from_sensor * Point3::origin()));
    let (ox, oy) = pixel(o.x, o.y);
    canvas.put(ox as i64, oy as i64, [255, 255, 255]);
    canvas.write_png(path)
}

/// One frame of `occ eval`, to draw ([`eval_figure_png`]).
#[derive(Debug)]
pub struct EvalFrame<'a> {
    /// The present sweep, sensor frame.
    pub points_sensor: &'a [[f32; 3]],
    /// Object boxes at the present time, in the sensor (reference) frame.
    pub boxes_ref: &'a [ObjectBox],
    /// The recorded forecast and ground-truth freespace per horizon.
    pub grids: &'a crate::eval::FrameGrids,
    /// The plan, one waypoint per horizon, reference frame.
    pub plan: &'a [occ_plan::Waypoint],
    /// The expert's (logged) trajectory, when the log goes on long enough.
    pub expert: Option<&'a [occ_plan::Waypoint]>,
    /// The constant-speed-and-curvature reference (the planner's prior).
    pub constant: Option<&'a [occ_plan::Waypoint]>,
    /// The drawn candidate nearest the expert (the oracle).
    pub oracle: Option<&'a [occ_plan::Waypoint]>,
    /// The head was recorded as freespace probability (FF): drawn as `1 - p`.
    pub head_is_freespace: bool,
}

/// Panel gap and label strip, pixels.
const GAP_PX: usize = 4;
const LABEL_PX: usize = 9;

/// 3 x 5 glyphs for the horizon labels (bit 2 is the left column).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 3, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        's' => [0, 3, 6, 3, 6],
        _ => return None,
    })
}

impl Canvas {
    /// Text in the 3 x 5 font, scaled 1, top-left at (x, y).
    fn text(&mut self, x: usize, y: usize, text: &str, color: [u8; 3]) {
        for (k, c) in text.chars().enumerate() {
            let Some(rows) = glyph(c) else { continue };
            for (r, bits) in rows.iter().enumerate() {
                for b in 0..3 {
                    if bits & (4 >> b) != 0 {
                        self.put((x + 4 * k + b) as i64, (y + r) as i64, color);
                    }
                }
            }
        }
    }
}

/// Occupancy probability to colour: dark blue-grey, through orange, to near white.
fn occupancy_color(p: f32) -> [u8; 3] {
    let p = p.clamp(0.0, 1.0);
    let stops = [
        [20.0, 22.0, 40.0],
        [220.0, 90.0, 30.0],
        [255.0, 240.0, 200.0],
    ];
    let (a, b, t) = if p < 0.5 {
        (stops[0], stops[1], p * 2.0)
    } else {
        (stops[1], stops[2], p * 2.0 - 1.0)
    };
    std::array::from_fn(|i| (a[i] + (b[i] - a[i]) * t) as u8)
}

/// Ground-truth freespace to colour: free green, occupied red, unknown dark.
fn freespace_color(v: i8) -> [u8; 3] {
    match v {
        v if v < 0 => [70, 170, 95],
        0 => [30, 30, 36],
        _ => [225, 60, 50],
    }
}

/// The figure of one evaluated frame, as PNG: two rows of panels, one pixel per cell,
/// forward up. Top row: the input sweep (points by height, boxes dark red), then the
/// forecast occupancy probability at each horizon (labelled in seconds). Bottom row: the
/// plan (green) against the expert (magenta), the oracle candidate (cyan) and the
/// constant-speed-and-curvature prior (grey) over the forecast at the last horizon with the
/// boxes, then the ground-truth freespace at each horizon (free green, occupied red,
/// unknown dark).
pub fn eval_figure_png(grid: &Grid, frame: &EvalFrame<'_>, path: &Path) -> anyhow::Result<()> {
    let (w, l) = (grid.width, grid.length);
    let horizons = grid.config().horizons_ms.clone();
    let cols = horizons.len() + 1;
    let panel_h = l + LABEL_PX;
    let mut canvas = Canvas::new(
        cols * w + (cols - 1) * GAP_PX,
        2 * panel_h + GAP_PX,
        [0, 0, 0],
    );
    let origin = |col: usize, row: usize| (col * (w + GAP_PX), row * (panel_h + GAP_PX) + LABEL_PX);
    // Pixel of a reference-frame (x, y) in a panel.
    let pixel = |col: usize, row: usize, x_m: f64, y_m: f64| -> (f64, f64) {
        let (ox, oy) = origin(col, row);
        let (c, r) = grid.to_grid_xy(x_m, y_m);
        (ox as f64 + c, oy as f64 + l as f64 - r)
    };
    let occupancy = |t: usize, cell: usize| -> f32 {
        let p = frame
            .grids
            .occupancy_u8
            .get(t)
            .and_then(|plane| plane.get(cell))
            .map_or(0.0, |&v| f32::from(v) / 255.0);
        if frame.head_is_freespace { 1.0 - p } else { p }
    };
    let fill = |canvas: &mut Canvas, col: usize, row: usize, color: &dyn Fn(usize) -> [u8; 3]| {
        let (ox, oy) = origin(col, row);
        for r in 0..l {
            for c in 0..w {
                canvas.put((ox + c) as i64, (oy + l - 1 - r) as i64, color(r * w + c));
            }
        }
    };
    let clip_to = |canvas: &mut Canvas, col: usize, row: usize| {
        let (ox, oy) = origin(col, row);
        canvas.clip = Some((ox as i64, oy as i64, (ox + w) as i64, (oy + l) as i64));
    };
    let draw_boxes = |canvas: &mut Canvas, col: usize, row: usize| {
        clip_to(canvas, col, row);
        for b in frame.boxes_ref {
            let corners = b.footprint_corners();
            for k in 0..4 {
                let (a, z) = (corners[k], corners[(k + 1) % 4]);
                canvas.line(
                    pixel(col, row, a[0], a[1]),
                    pixel(col, row, z[0], z[1]),
                    [150, 40, 40],
                );
            }
        }
        canvas.clip = None;
    };
    // Top left: the input sweep.
    fill(&mut canvas, 0, 0, &|_| [16, 16, 20]);
    draw_boxes(&mut canvas, 0, 0);
    let ground_z = (0.25 - occ_ground::resolve_sensor_height_m(None, frame.points_sensor)) as f32;
    for p in frame.points_sensor {
        let (x, y) = pixel(0, 0, f64::from(p[0]), f64::from(p[1]));
        let (ox, oy) = origin(0, 0);
        if x < ox as f64 || x >= (ox + w) as f64 || y < oy as f64 || y >= (oy + l) as f64 {
            continue;
        }
        let color = if p[2] < ground_z {
            [90, 90, 100]
        } else {
            height_color(p[2], ground_z, grid.config().z_max_m as f32)
        };
        canvas.put(x.floor() as i64, y.floor() as i64, color);
    }
    for (t, ms) in horizons.iter().enumerate() {
        let label = format!("{:.1}s", *ms as f64 / 1000.0);
        fill(&mut canvas, t + 1, 0, &|cell| {
            occupancy_color(occupancy(t, cell))
        });
        let (ox, oy) = origin(t + 1, 0);
        canvas.text(ox + 2, oy - LABEL_PX + 2, &label, [230, 230, 230]);
        fill(&mut canvas, t + 1, 1, &|cell| {
            freespace_color(
                frame
                    .grids
                    .freespace
                    .get(t)
                    .and_then(|plane| plane.get(cell))
                    .copied()
                    .unwrap_or(0),
            )
        });
        let (ox, oy) = origin(t + 1, 1);
        canvas.text(ox + 2, oy - LABEL_PX + 2, &label, [230, 230, 230]);
    }
    // Bottom left: plan and expert over the last horizon's forecast.
    let last = horizons.len().saturating_sub(1);
    fill(&mut canvas, 0, 1, &|cell| {
        let c = occupancy_color(occupancy(last, cell));
        c.map(|v| v / 2)
    });
    draw_boxes(&mut canvas, 0, 1);
    let polyline = |canvas: &mut Canvas, wps: &[occ_plan::Waypoint], color: [u8; 3]| {
        clip_to(canvas, 0, 1);
        for pair in wps.windows(2) {
            let a = pixel(0, 1, pair[0].x_m, pair[0].y_m);
            let b = pixel(0, 1, pair[1].x_m, pair[1].y_m);
            for d in [-0.5, 0.0, 0.5] {
                canvas.line((a.0 + d, a.1), (b.0 + d, b.1), color);
            }
        }
        for wp in wps {
            let (x, y) = pixel(0, 1, wp.x_m, wp.y_m);
            for dx in -1..=1 {
                for dy in -1..=1 {
                    canvas.put(x as i64 + dx, y as i64 + dy, color);
                }
            }
        }
        canvas.clip = None;
    };
    for (wps, color) in [
        (frame.constant, [150, 150, 150]),
        (frame.oracle, [60, 200, 230]),
        (frame.expert, [230, 60, 230]),
    ] {
        if let Some(wps) = wps {
            polyline(&mut canvas, wps, color);
        }
    }
    polyline(&mut canvas, frame.plan, [60, 230, 90]);
    canvas.write_png(path)
}
