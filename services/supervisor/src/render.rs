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
}

impl Canvas {
    fn new(width: usize, height: usize, background: [u8; 3]) -> Canvas {
        let mut rgb = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            rgb.extend_from_slice(&background);
        }
        Canvas { width, height, rgb }
    }

    fn put(&mut self, x: i64, y: i64, color: [u8; 3]) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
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
    let ground_z = -1.84f32 + 0.25;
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
