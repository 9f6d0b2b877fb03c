//! The latency plot: chain latency over sweep time, with its histogram.
//!
//! Layout, left to right: a time panel (one polyline per chain over sweep time, the
//! chain's budget as a dashed line of its colour, dropped sweeps as short ticks along the
//! top edge, a legend with p99 and drops per chain) and a histogram panel sharing the
//! latency axis (horizontal bars, one semi-transparent set per chain). Both panels have
//! axes with ticks and labels.
//!
//! The figure is built once as a list of primitives and rendered either as SVG text
//! ([`render_svg`]) or rasterized into RGB and encoded as PNG ([`render_png`]), so both
//! outputs show the same figure.

use std::fmt::Write as _;
use std::path::Path;

use crate::error::TelemetryError;
use crate::quantile::quantile_nearest_rank;
use crate::raster;
use crate::report::LatencySeries;

/// Default figure width, px.
pub const DEFAULT_WIDTH_PX: u32 = 1000;
/// Default figure height, px.
pub const DEFAULT_HEIGHT_PX: u32 = 560;
/// Smallest accepted width, px.
pub const MIN_WIDTH_PX: u32 = 400;
/// Smallest accepted height, px.
pub const MIN_HEIGHT_PX: u32 = 240;
/// Number of histogram bins over the latency axis.
pub const HISTOGRAM_BINS: usize = 24;

/// An RGB colour.
pub(crate) type Rgb = [u8; 3];

const BLACK: Rgb = [0, 0, 0];
const GREY: Rgb = [120, 120, 120];
const LIGHT_GREY: Rgb = [225, 225, 225];
const WHITE: Rgb = [255, 255, 255];
pub(crate) const PALETTE: [Rgb; 6] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
];

/// Horizontal anchor of a text.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Anchor {
    Start,
    Middle,
    End,
}

/// A drawing primitive, in pixel coordinates (origin top left).
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Shape {
    Line {
        x1: f64,
        y1: f64,
        x2: f64,
        y2: f64,
        color: Rgb,
        width: f64,
        dashed: bool,
    },
    Polyline {
        points: Vec<(f64, f64)>,
        color: Rgb,
        width: f64,
    },
    Rect {
        x: f64,
        y: f64,
        w: f64,
        h: f64,
        fill: Rgb,
        opacity: f64,
    },
    /// `y` is the text's vertical centre; `vertical` reads bottom to top, centred on (x, y).
    Text {
        x: f64,
        y: f64,
        text: String,
        anchor: Anchor,
        vertical: bool,
        color: Rgb,
    },
}

/// A figure: its size and primitives.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Figure {
    pub width_px: u32,
    pub height_px: u32,
    pub shapes: Vec<Shape>,
}

/// The smallest 1-2-5 step (1, 2 or 5 times a power of ten) at least `raw` (positive).
fn nice_step(raw: f64) -> f64 {
    let magnitude = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * magnitude)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * magnitude)
}

/// Ticks for `[0, max]` at a 1-2-5 step, about `target` of them; returns (ticks, axis max).
fn nice_ticks(max: f64, target: usize) -> (Vec<f64>, f64) {
    let max = if max.is_finite() && max > 0.0 {
        max
    } else {
        1.0
    };
    let step = nice_step(max / target.max(1) as f64);
    let count = (max / step).ceil() as usize;
    let ticks: Vec<f64> = (0..=count).map(|i| i as f64 * step).collect();
    let axis_max = count as f64 * step;
    (ticks, axis_max)
}

/// Ticks over `[lo, hi]` at a 1-2-5 step, about `target` of them; returns (ticks, axis
/// low, axis high), the axis widened to whole steps. An empty or degenerate range becomes
/// `[lo - 1, lo + 1]` (or `[0, 1]` without a finite value).
pub(crate) fn nice_range(lo: f64, hi: f64, target: usize) -> (Vec<f64>, f64, f64) {
    let (lo, hi) = match (lo.is_finite(), hi.is_finite()) {
        (true, true) if hi > lo => (lo, hi),
        (true, _) => (lo - 1.0, lo + 1.0),
        _ => (0.0, 1.0),
    };
    let step = nice_step((hi - lo) / target.max(1) as f64);
    let (first, last) = ((lo / step).floor(), (hi / step).ceil());
    let ticks = (0..=((last - first) as usize))
        .map(|i| (first + i as f64) * step)
        .collect();
    (ticks, first * step, last * step)
}

/// A tick label without trailing zeros.
pub(crate) fn tick_label(v: f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s.is_empty() || s == "-0" {
        "0".to_owned()
    } else {
        s.to_owned()
    }
}

/// Build the figure for `series` at `width_px` x `height_px`.
pub(crate) fn build(
    series: &LatencySeries,
    width_px: u32,
    height_px: u32,
) -> Result<Figure, TelemetryError> {
    if width_px < MIN_WIDTH_PX || height_px < MIN_HEIGHT_PX {
        return Err(TelemetryError::PlotTooSmall {
            width_px,
            height_px,
            min_width_px: MIN_WIDTH_PX,
            min_height_px: MIN_HEIGHT_PX,
        });
    }
    let (w, h) = (f64::from(width_px), f64::from(height_px));
    let (left, right, top, bottom, gap) = (72.0, 20.0, 40.0, h - 56.0, 48.0);
    let plot_w = w - left - right - gap;
    let ts = (left, left + plot_w * 0.74);
    let hist = (ts.1 + gap, w - right);
    let mut shapes = Vec::new();
    shapes.push(Shape::Rect {
        x: 0.0,
        y: 0.0,
        w,
        h,
        fill: WHITE,
        opacity: 1.0,
    });

    // Ranges.
    let latency_max = series
        .chains
        .iter()
        .flat_map(|c| {
            c.points
                .iter()
                .map(|p| p.latency_ms)
                .chain([c.budget_ms as f64])
        })
        .fold(0.0f64, f64::max);
    let (y_ticks, y_max) = nice_ticks(latency_max * 1.08, 6);
    let t_max = series
        .chains
        .iter()
        .flat_map(|c| {
            c.points
                .iter()
                .map(|p| p.t_s)
                .chain(c.drops_t_s.iter().copied())
        })
        .fold(0.0f64, f64::max);
    let (x_ticks, x_max) = nice_ticks(t_max, 8);
    let sx = |t: f64| ts.0 + (t / x_max) * (ts.1 - ts.0);
    let sy = |ms: f64| bottom - (ms.clamp(0.0, y_max) / y_max) * (bottom - top);

    // Histogram counts.
    let counts: Vec<Vec<u64>> = series
        .chains
        .iter()
        .map(|c| {
            let mut bins = vec![0u64; HISTOGRAM_BINS];
            for p in &c.points {
                let i = ((p.latency_ms / y_max) * HISTOGRAM_BINS as f64).floor();
                let i = if i.is_finite() && i > 0.0 {
                    i as usize
                } else {
                    0
                };
                if let Some(b) = bins.get_mut(i.min(HISTOGRAM_BINS - 1)) {
                    *b += 1;
                }
            }
            bins
        })
        .collect();
    let count_max = counts.iter().flatten().copied().max().unwrap_or(0);
    let (c_ticks, c_max) = nice_ticks(count_max as f64, 3);
    let sc = |n: f64| hist.0 + (n / c_max) * (hist.1 - hist.0);

    // Grid and y ticks (shared latency axis).
    for &v in &y_ticks {
        let y = sy(v);
        for (x1, x2) in [ts, hist] {
            shapes.push(Shape::Line {
                x1,
                y1: y,
                x2,
                y2: y,
                color: LIGHT_GREY,
                width: 1.0,
                dashed: false,
            });
        }
        shapes.push(Shape::Line {
            x1: ts.0 - 5.0,
            y1: y,
            x2: ts.0,
            y2: y,
            color: BLACK,
            width: 1.0,
            dashed: false,
        });
        shapes.push(Shape::Line {
            x1: hist.0 - 5.0,
            y1: y,
            x2: hist.0,
            y2: y,
            color: BLACK,
            width: 1.0,
            dashed: false,
        });
        shapes.push(Shape::Text {
            x: ts.0 - 8.0,
            y,
            text: tick_label(v),
            anchor: Anchor::End,
            vertical: false,
            color: BLACK,
        });
    }
    for &t in &x_ticks {
        let x = sx(t);
        shapes.push(Shape::Line {
            x1: x,
            y1: top,
            x2: x,
            y2: bottom,
            color: LIGHT_GREY,
            width: 1.0,
            dashed: false,
        });
        shapes.push(Shape::Line {
            x1: x,
            y1: bottom,
            x2: x,
            y2: bottom + 5.0,
            color: BLACK,
            width: 1.0,
            dashed: false,
        });
        shapes.push(Shape::Text {
            x,
            y: bottom + 16.0,
            text: tick_label(t),
            anchor: Anchor::Middle,
            vertical: false,
            color: BLACK,
        });
    }
    for &n in &c_ticks {
        let x = sc(n);
        shapes.push(Shape::Line {
            x1: x,
            y1: bottom,
            x2: x,
            y2: bottom + 5.0,
            color: BLACK,
            width: 1.0,
            dashed: false,
        });
        shapes.push(Shape::Text {
            x,
            y: bottom + 16.0,
            text: tick_label(n),
            anchor: Anchor::Middle,
            vertical: false,
            color: BLACK,
        });
    }

    // Histogram bars.
    let bin_h = (bottom - top) / HISTOGRAM_BINS as f64;
    for (ci, bins) in counts.iter().enumerate() {
        let color = PALETTE[ci % PALETTE.len()];
        for (bi, &n) in bins.iter().enumerate() {
            if n == 0 {
                continue;
            }
            let y = bottom - (bi + 1) as f64 * bin_h;
            shapes.push(Shape::Rect {
                x: hist.0,
                y: y + 0.5,
                w: sc(n as f64) - hist.0,
                h: bin_h - 1.0,
                fill: color,
                opacity: 0.5,
            });
        }
    }

    // Budgets, series and drops.
    for (ci, chain) in series.chains.iter().enumerate() {
        let color = PALETTE[ci % PALETTE.len()];
        let y = sy(chain.budget_ms as f64);
        shapes.push(Shape::Line {
            x1: ts.0,
            y1: y,
            x2: hist.1,
            y2: y,
            color,
            width: 1.5,
            dashed: true,
        });
        let label = format!("budget {} ms", chain.budget_ms);
        let label_w = label.chars().count() as f64 * raster::CHAR_ADVANCE_PX + 4.0;
        shapes.push(Shape::Rect {
            x: hist.1 - label_w,
            y: y - 17.0,
            w: label_w,
            h: 16.0,
            fill: WHITE,
            opacity: 0.8,
        });
        shapes.push(Shape::Text {
            x: hist.1 - 2.0,
            y: y - 9.0,
            text: label,
            anchor: Anchor::End,
            vertical: false,
            color,
        });
        let points: Vec<(f64, f64)> = chain
            .points
            .iter()
            .map(|p| (sx(p.t_s), sy(p.latency_ms)))
            .collect();
        if let [(x, y)] = points.as_slice() {
            shapes.push(Shape::Rect {
                x: x - 2.5,
                y: y - 2.5,
                w: 5.0,
                h: 5.0,
                fill: color,
                opacity: 1.0,
            });
        } else if points.len() > 1 {
            shapes.push(Shape::Polyline {
                points,
                color,
                width: 1.5,
            });
        }
        for &t in &chain.drops_t_s {
            let x = sx(t);
            shapes.push(Shape::Line {
                x1: x,
                y1: top,
                x2: x,
                y2: top + 10.0,
                color,
                width: 2.0,
                dashed: false,
            });
        }
    }

    // Axes frames.
    for (x1, x2) in [ts, hist] {
        shapes.push(Shape::Line {
            x1,
            y1: bottom,
            x2,
            y2: bottom,
            color: BLACK,
            width: 1.0,
            dashed: false,
        });
        shapes.push(Shape::Line {
            x1,
            y1: top,
            x2: x1,
            y2: bottom,
            color: BLACK,
            width: 1.0,
            dashed: false,
        });
    }

    // Labels.
    let title = if series
        .chains
        .iter()
        .all(|c| c.points.is_empty() && c.drops_t_s.is_empty())
    {
        "chain latency per sweep (no data)"
    } else {
        "chain latency per sweep"
    };
    shapes.push(Shape::Text {
        x: w / 2.0,
        y: top / 2.0,
        text: title.to_owned(),
        anchor: Anchor::Middle,
        vertical: false,
        color: BLACK,
    });
    shapes.push(Shape::Text {
        x: (ts.0 + ts.1) / 2.0,
        y: h - 14.0,
        text: "sweep time [s]".to_owned(),
        anchor: Anchor::Middle,
        vertical: false,
        color: BLACK,
    });
    shapes.push(Shape::Text {
        x: (hist.0 + hist.1) / 2.0,
        y: h - 14.0,
        text: "sweeps".to_owned(),
        anchor: Anchor::Middle,
        vertical: false,
        color: BLACK,
    });
    shapes.push(Shape::Text {
        x: 16.0,
        y: (top + bottom) / 2.0,
        text: "latency [ms]".to_owned(),
        anchor: Anchor::Middle,
        vertical: true,
        color: BLACK,
    });

    // Legend.
    let entries: Vec<(Rgb, String)> = series
        .chains
        .iter()
        .enumerate()
        .map(|(ci, c)| {
            let mut lat: Vec<f64> = c.points.iter().map(|p| p.latency_ms).collect();
            lat.sort_by(f64::total_cmp);
            let p99 = quantile_nearest_rank(&lat, 0.99)
                .map_or_else(|| "-".to_owned(), |v| format!("{v:.1}"));
            (
                PALETTE[ci % PALETTE.len()],
                format!("{}  p99 {p99} ms  drops {}", c.name, c.drops_t_s.len()),
            )
        })
        .collect();
    if !entries.is_empty() {
        let longest = entries
            .iter()
            .map(|(_, s)| s.chars().count())
            .max()
            .unwrap_or(0) as f64;
        let (lx, ly) = (ts.0 + 10.0, top + 16.0);
        let box_w = 40.0 + longest * raster::CHAR_ADVANCE_PX;
        let box_h = 8.0 + entries.len() as f64 * 20.0;
        shapes.push(Shape::Rect {
            x: lx,
            y: ly,
            w: box_w,
            h: box_h,
            fill: WHITE,
            opacity: 0.85,
        });
        for (x1, y1, x2, y2) in [
            (lx, ly, lx + box_w, ly),
            (lx, ly + box_h, lx + box_w, ly + box_h),
            (lx, ly, lx, ly + box_h),
            (lx + box_w, ly, lx + box_w, ly + box_h),
        ] {
            shapes.push(Shape::Line {
                x1,
                y1,
                x2,
                y2,
                color: GREY,
                width: 1.0,
                dashed: false,
            });
        }
        for (i, (color, text)) in entries.into_iter().enumerate() {
            let y = ly + 14.0 + i as f64 * 20.0;
            shapes.push(Shape::Line {
                x1: lx + 8.0,
                y1: y,
                x2: lx + 30.0,
                y2: y,
                color,
                width: 3.0,
                dashed: false,
            });
            shapes.push(Shape::Text {
                x: lx + 36.0,
                y,
                text,
                anchor: Anchor::Start,
                vertical: false,
                color: BLACK,
            });
        }
    }
    Ok(Figure {
        width_px,
        height_px,
        shapes,
    })
}

fn xml_escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for ch in text.chars() {
        match ch {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            c => out.push(c),
        }
    }
    out
}

fn css(color: Rgb) -> String {
    format!("rgb({},{},{})", color[0], color[1], color[2])
}

pub(crate) fn svg_text(figure: &Figure) -> String {
    let mut s = String::new();
    let (w, h) = (figure.width_px, figure.height_px);
    // `write!` into a String cannot fail; the results are ignored on purpose.
    let _ = writeln!(s, r#"<?xml version="1.0" encoding="UTF-8"?>"#);
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="DejaVu Sans, Helvetica, Arial, sans-serif" font-size="12">"#
    );
    for shape in &figure.shapes {
        let _ = match shape {
            Shape::Line {
                x1,
                y1,
                x2,
                y2,
                color,
                width,
                dashed,
            } => writeln!(
                s,
                r#"<line x1="{x1:.1}" y1="{y1:.1}" x2="{x2:.1}" y2="{y2:.1}" stroke="{}" stroke-width="{width}"{}/>"#,
                css(*color),
                if *dashed {
                    r#" stroke-dasharray="6 4""#
                } else {
                    ""
                }
            ),
            Shape::Polyline {
                points,
                color,
                width,
            } => {
                let pts: Vec<String> = points
                    .iter()
                    .map(|(x, y)| format!("{x:.1},{y:.1}"))
                    .collect();
                writeln!(
                    s,
                    r#"<polyline points="{}" fill="none" stroke="{}" stroke-width="{width}" stroke-linejoin="round"/>"#,
                    pts.join(" "),
                    css(*color)
                )
            }
            Shape::Rect {
                x,
                y,
                w,
                h,
                fill,
                opacity,
            } => writeln!(
                s,
                r#"<rect x="{x:.1}" y="{y:.1}" width="{:.1}" height="{:.1}" fill="{}" fill-opacity="{opacity}"/>"#,
                w.max(0.0),
                h.max(0.0),
                css(*fill)
            ),
            Shape::Text {
                x,
                y,
                text,
                anchor,
                vertical,
                color,
            } => {
                let anchor = match anchor {
                    Anchor::Start => "start",
                    Anchor::Middle => "middle",
                    Anchor::End => "end",
                };
                let rotate = if *vertical {
                    format!(r#" transform="rotate(-90 {x:.1} {y:.1})""#)
                } else {
                    String::new()
                };
                // dy centres the text on y without relying on dominant-baseline support.
                writeln!(
                    s,
                    r#"<text x="{x:.1}" y="{y:.1}" dy="0.35em" text-anchor="{anchor}" fill="{}"{rotate}>{}</text>"#,
                    css(*color),
                    xml_escape(text)
                )
            }
        };
    }
    s.push_str("</svg>\n");
    s
}

/// The plot of `series` as SVG text.
///
/// # Errors
/// [`TelemetryError::PlotTooSmall`].
pub fn render_svg(
    series: &LatencySeries,
    width_px: u32,
    height_px: u32,
) -> Result<String, TelemetryError> {
    Ok(svg_text(&build(series, width_px, height_px)?))
}

/// The plot of `series` as PNG bytes (8-bit RGB).
///
/// # Errors
/// [`TelemetryError::PlotTooSmall`] or [`TelemetryError::PngEncode`].
pub fn render_png(
    series: &LatencySeries,
    width_px: u32,
    height_px: u32,
) -> Result<Vec<u8>, TelemetryError> {
    let figure = build(series, width_px, height_px)?;
    raster::encode_png(
        &raster::rasterize(&figure),
        figure.width_px,
        figure.height_px,
    )
}

/// Write the plot to `path`: PNG when the extension is `png` (any case), SVG otherwise.
///
/// # Errors
/// As [`render_svg`] and [`render_png`], and [`TelemetryError::Io`].
pub fn write_plot(
    series: &LatencySeries,
    path: &Path,
    width_px: u32,
    height_px: u32,
) -> Result<(), TelemetryError> {
    let is_png = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    let bytes = if is_png {
        render_png(series, width_px, height_px)?
    } else {
        render_svg(series, width_px, height_px)?.into_bytes()
    };
    std::fs::write(path, bytes).map_err(|source| TelemetryError::Io {
        path: path.to_path_buf(),
        source,
    })
}
