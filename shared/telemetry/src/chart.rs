//! A line chart of named series over a shared x axis, side by side in panels: the training
//! curve of `occ train` and the per-horizon F1 / AP chart of `occ eval`. Drawn with the
//! latency plot's primitives, so PNG and SVG show the same figure.

use std::path::Path;

use crate::error::TelemetryError;
use crate::plot::{Anchor, Figure, PALETTE, Shape, nice_range, svg_text, tick_label};
use crate::raster;

const BLACK: [u8; 3] = [0, 0, 0];
const LIGHT_GREY: [u8; 3] = [225, 225, 225];
const WHITE: [u8; 3] = [255, 255, 255];

/// One named line of a panel.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend text.
    pub name: String,
    /// Points `(x, y)`; non-finite ones are left out.
    pub points: Vec<(f64, f64)>,
}

/// One panel: a title, axis labels and its series (colours in series order, the same in
/// every panel, so that one name keeps its colour across panels).
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    /// Drawn above the panel.
    pub title: String,
    /// Below the x axis.
    pub x_label: String,
    /// Along the y axis.
    pub y_label: String,
    /// `Some((lo, hi))` fixes the y range (for example `[0, 1]` for F1); `None` fits it.
    pub y_range: Option<(f64, f64)>,
    /// The lines.
    pub series: Vec<Series>,
}

/// Panels side by side in a `width_px` x `height_px` figure.
fn build(panels: &[Panel], width_px: u32, height_px: u32) -> Result<Figure, TelemetryError> {
    if panels.is_empty() || width_px < 240 * panels.len() as u32 || height_px < 200 {
        return Err(TelemetryError::PlotTooSmall {
            width_px,
            height_px,
            min_width_px: 240 * panels.len().max(1) as u32,
            min_height_px: 200,
        });
    }
    let (w, h) = (f64::from(width_px), f64::from(height_px));
    let mut shapes = vec![Shape::Rect {
        x: 0.0,
        y: 0.0,
        w,
        h,
        fill: WHITE,
        opacity: 1.0,
    }];
    let slot = w / panels.len() as f64;
    for (k, panel) in panels.iter().enumerate() {
        let (left, right) = (k as f64 * slot + 72.0, (k + 1) as f64 * slot - 16.0);
        let (top, bottom) = (40.0, h - 56.0);
        let finite = |p: &&(f64, f64)| p.0.is_finite() && p.1.is_finite();
        let xs = panel
            .series
            .iter()
            .flat_map(|s| s.points.iter().filter(finite).map(|p| p.0));
        let (x_lo, x_hi) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
        let ys = panel
            .series
            .iter()
            .flat_map(|s| s.points.iter().filter(finite).map(|p| p.1));
        let (y_lo, y_hi) = panel.y_range.unwrap_or_else(|| {
            ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| {
                (a.min(y), b.max(y))
            })
        });
        let (x_ticks, x_lo, x_hi) = nice_range(x_lo, x_hi, 6);
        let (y_ticks, y_lo, y_hi) = nice_range(y_lo, y_hi, 5);
        let sx = |x: f64| left + (x - x_lo) / (x_hi - x_lo) * (right - left);
        let sy = |y: f64| bottom - (y.clamp(y_lo, y_hi) - y_lo) / (y_hi - y_lo) * (bottom - top);
        let line = |x1, y1, x2, y2, color, width| Shape::Line {
            x1,
            y1,
            x2,
            y2,
            color,
            width,
            dashed: false,
        };
        let text = |x, y, text: String, anchor, vertical| Shape::Text {
            x,
            y,
            text,
            anchor,
            vertical,
            color: BLACK,
        };
        for &v in &y_ticks {
            shapes.push(line(left, sy(v), right, sy(v), LIGHT_GREY, 1.0));
            shapes.push(text(left - 6.0, sy(v), tick_label(v), Anchor::End, false));
        }
        for &v in &x_ticks {
            shapes.push(line(sx(v), top, sx(v), bottom, LIGHT_GREY, 1.0));
            shapes.push(text(
                sx(v),
                bottom + 14.0,
                tick_label(v),
                Anchor::Middle,
                false,
            ));
        }
        shapes.push(line(left, bottom, right, bottom, BLACK, 1.0));
        shapes.push(line(left, top, left, bottom, BLACK, 1.0));
        shapes.push(text(
            0.5 * (left + right),
            20.0,
            panel.title.clone(),
            Anchor::Middle,
            false,
        ));
        shapes.push(text(
            0.5 * (left + right),
            bottom + 36.0,
            panel.x_label.clone(),
            Anchor::Middle,
            false,
        ));
        shapes.push(text(
            left - 52.0,
            0.5 * (top + bottom),
            panel.y_label.clone(),
            Anchor::Middle,
            true,
        ));
        for (i, s) in panel.series.iter().enumerate() {
            let color = PALETTE[i % PALETTE.len()];
            let points: Vec<(f64, f64)> = s
                .points
                .iter()
                .filter(finite)
                .map(|&(x, y)| (sx(x), sy(y)))
                .collect();
            if points.len() == 1 {
                let (x, y) = points[0];
                shapes.push(line(x - 3.0, y, x + 3.0, y, color, 3.0));
            }
            shapes.push(Shape::Polyline {
                points,
                color,
                width: 2.0,
            });
            let ly = top + 10.0 + 16.0 * i as f64;
            shapes.push(line(right - 150.0, ly, right - 130.0, ly, color, 3.0));
            shapes.push(text(
                right - 124.0,
                ly,
                s.name.clone(),
                Anchor::Start,
                false,
            ));
        }
    }
    Ok(Figure {
        width_px,
        height_px,
        shapes,
    })
}

/// Writes the chart to `path`: PNG when the extension is `png` (any case), SVG otherwise.
///
/// # Errors
/// [`TelemetryError::PlotTooSmall`] (or no panel), [`TelemetryError::PngEncode`],
/// [`TelemetryError::Io`].
pub fn write_chart(
    panels: &[Panel],
    path: &Path,
    width_px: u32,
    height_px: u32,
) -> Result<(), TelemetryError> {
    let figure = build(panels, width_px, height_px)?;
    let is_png = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    let bytes = if is_png {
        raster::encode_png(&raster::rasterize(&figure), width_px, height_px)?
    } else {
        svg_text(&figure).into_bytes()
    };
    std::fs::write(path, bytes).map_err(|source| TelemetryError::Io {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    fn panel() -> Panel {
        Panel {
            title: "loss".into(),
            x_label: "sample".into(),
            y_label: "BCE".into(),
            y_range: None,
            series: vec![
                Series {
                    name: "train".into(),
                    points: (0..50)
                        .map(|i| (f64::from(i), 1.0 / f64::from(i + 1)))
                        .collect(),
                },
                Series {
                    name: "one".into(),
                    points: vec![(3.0, 0.5), (f64::NAN, 1.0)],
                },
            ],
        }
    }

    #[test]
    fn writes_png_and_svg_and_refuses_tiny_figures() {
        let dir = std::env::temp_dir().join(format!("occ-chart-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let png = dir.join("c.png");
        write_chart(&[panel(), panel()], &png, 900, 400).unwrap();
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        let svg = dir.join("c.svg");
        write_chart(&[panel()], &svg, 600, 400).unwrap();
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(
            text.contains("polyline") && text.contains("train"),
            "{text}"
        );
        assert!(write_chart(&[panel(), panel()], &svg, 300, 400).is_err());
        assert!(write_chart(&[], &svg, 600, 400).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
