//! A tiny rasterizer for [`crate::plot`] figures: lines, rectangles with opacity and a
//! built-in 5x7 bitmap font, into an RGB buffer encoded with the `png` crate.

use crate::error::TelemetryError;
use crate::plot::{Anchor, Figure, Rgb, Shape};

/// Glyph scale: each font pixel is this many image pixels.
const SCALE: i64 = 2;
/// Horizontal advance of one character, px (5 columns + 1 space, scaled).
pub(crate) const CHAR_ADVANCE_PX: f64 = (6 * SCALE) as f64;

/// Classic 5x7 font, printable ASCII 0x20..=0x5F (lowercase is drawn as uppercase):
/// five column bytes per glyph, bit 0 the top row.
const FONT: [[u8; 5]; 64] = [
    [0x00, 0x00, 0x00, 0x00, 0x00], // space
    [0x00, 0x00, 0x5F, 0x00, 0x00], // !
    [0x00, 0x07, 0x00, 0x07, 0x00], // "
    [0x14, 0x7F, 0x14, 0x7F, 0x14], // #
    [0x24, 0x2A, 0x7F, 0x2A, 0x12], // $
    [0x23, 0x13, 0x08, 0x64, 0x62], // %
    [0x36, 0x49, 0x55, 0x22, 0x50], // &
    [0x00, 0x05, 0x03, 0x00, 0x00], // '
    [0x00, 0x1C, 0x22, 0x41, 0x00], // (
    [0x00, 0x41, 0x22, 0x1C, 0x00], // )
    [0x14, 0x08, 0x3E, 0x08, 0x14], // *
    [0x08, 0x08, 0x3E, 0x08, 0x08], // +
    [0x00, 0x50, 0x30, 0x00, 0x00], // ,
    [0x08, 0x08, 0x08, 0x08, 0x08], // -
    [0x00, 0x60, 0x60, 0x00, 0x00], // .
    [0x20, 0x10, 0x08, 0x04, 0x02], // /
    [0x3E, 0x51, 0x49, 0x45, 0x3E], // 0
    [0x00, 0x42, 0x7F, 0x40, 0x00], // 1
    [0x42, 0x61, 0x51, 0x49, 0x46], // 2
    [0x21, 0x41, 0x45, 0x4B, 0x31], // 3
    [0x18, 0x14, 0x12, 0x7F, 0x10], // 4
    [0x27, 0x45, 0x45, 0x45, 0x39], // 5
    [0x3C, 0x4A, 0x49, 0x49, 0x30], // 6
    [0x01, 0x71, 0x09, 0x05, 0x03], // 7
    [0x36, 0x49, 0x49, 0x49, 0x36], // 8
    [0x06, 0x49, 0x49, 0x29, 0x1E], // 9
    [0x00, 0x36, 0x36, 0x00, 0x00], // :
    [0x00, 0x56, 0x36, 0x00, 0x00], // ;
    [0x08, 0x14, 0x22, 0x41, 0x00], // <
    [0x14, 0x14, 0x14, 0x14, 0x14], // =
    [0x00, 0x41, 0x22, 0x14, 0x08], // >
    [0x02, 0x01, 0x51, 0x09, 0x06], // ?
    [0x32, 0x49, 0x79, 0x41, 0x3E], // @
    [0x7E, 0x11, 0x11, 0x11, 0x7E], // A
    [0x7F, 0x49, 0x49, 0x49, 0x36], // B
    [0x3E, 0x41, 0x41, 0x41, 0x22], // C
    [0x7F, 0x41, 0x41, 0x22, 0x1C], // D
    [0x7F, 0x49, 0x49, 0x49, 0x41], // E
    [0x7F, 0x09, 0x09, 0x09, 0x01], // F
    [0x3E, 0x41, 0x49, 0x49, 0x7A], // G
    [0x7F, 0x08, 0x08, 0x08, 0x7F], // H
    [0x00, 0x41, 0x7F, 0x41, 0x00], // I
    [0x20, 0x40, 0x41, 0x3F, 0x01], // J
    [0x7F, 0x08, 0x14, 0x22, 0x41], // K
    [0x7F, 0x40, 0x40, 0x40, 0x40], // L
    [0x7F, 0x02, 0x0C, 0x02, 0x7F], // M
    [0x7F, 0x04, 0x08, 0x10, 0x7F], // N
    [0x3E, 0x41, 0x41, 0x41, 0x3E], // O
    [0x7F, 0x09, 0x09, 0x09, 0x06], // P
    [0x3E, 0x41, 0x51, 0x21, 0x5E], // Q
    [0x7F, 0x09, 0x19, 0x29, 0x46], // R
    [0x46, 0x49, 0x49, 0x49, 0x31], // S
    [0x01, 0x01, 0x7F, 0x01, 0x01], // T
    [0x3F, 0x40, 0x40, 0x40, 0x3F], // U
    [0x1F, 0x20, 0x40, 0x20, 0x1F], // V
    [0x3F, 0x40, 0x38, 0x40, 0x3F], // W
    [0x63, 0x14, 0x08, 0x14, 0x63], // X
    [0x07, 0x08, 0x70, 0x08, 0x07], // Y
    [0x61, 0x51, 0x49, 0x45, 0x43], // Z
    [0x00, 0x7F, 0x41, 0x41, 0x00], // [
    [0x02, 0x04, 0x08, 0x10, 0x20], // backslash
    [0x00, 0x41, 0x41, 0x7F, 0x00], // ]
    [0x04, 0x02, 0x01, 0x02, 0x04], // ^
    [0x40, 0x40, 0x40, 0x40, 0x40], // _
];

/// Shown for characters the font lacks.
const UNKNOWN: [u8; 5] = [0x7F, 0x41, 0x41, 0x41, 0x7F];

fn glyph(ch: char) -> [u8; 5] {
    let upper = ch.to_ascii_uppercase();
    let code = upper as u32;
    if (0x20..=0x5F).contains(&code) {
        FONT.get((code - 0x20) as usize).copied().unwrap_or(UNKNOWN)
    } else {
        UNKNOWN
    }
}

/// An RGB image being drawn.
struct Canvas {
    width: i64,
    height: i64,
    rgb: Vec<u8>,
}

impl Canvas {
    fn new(width: u32, height: u32) -> Self {
        let len = width as usize * height as usize * 3;
        Self {
            width: i64::from(width),
            height: i64::from(height),
            rgb: vec![255; len],
        }
    }

    fn blend(&mut self, x: i64, y: i64, color: Rgb, opacity: f64) {
        if x < 0 || y < 0 || x >= self.width || y >= self.height {
            return;
        }
        let i = ((y * self.width + x) * 3) as usize;
        if let Some(px) = self.rgb.get_mut(i..i + 3) {
            for (dst, &src) in px.iter_mut().zip(&color) {
                let v = f64::from(*dst) * (1.0 - opacity) + f64::from(src) * opacity;
                *dst = v.round().clamp(0.0, 255.0) as u8;
            }
        }
    }

    fn fill_rect(&mut self, x: f64, y: f64, w: f64, h: f64, color: Rgb, opacity: f64) {
        let (x0, y0) = (x.round() as i64, y.round() as i64);
        let (x1, y1) = ((x + w).round() as i64, (y + h).round() as i64);
        for py in y0.max(0)..y1.min(self.height) {
            for px in x0.max(0)..x1.min(self.width) {
                self.blend(px, py, color, opacity);
            }
        }
    }

    /// A line of `width` px, stamped as squares every half pixel; dashed is 6 on, 4 off.
    fn line(
        &mut self,
        (x1, y1): (f64, f64),
        (x2, y2): (f64, f64),
        color: Rgb,
        width: f64,
        dashed: bool,
    ) {
        let length = ((x2 - x1).powi(2) + (y2 - y1).powi(2)).sqrt();
        let steps = (length * 2.0).ceil().max(1.0) as i64;
        let half = (width / 2.0).max(0.5);
        let r0 = (-half + 0.5).floor() as i64;
        let r1 = (half - 0.5).floor() as i64;
        let mut last: Option<(i64, i64)> = None;
        for i in 0..=steps {
            let t = i as f64 / steps as f64;
            if dashed && (t * length) % 10.0 >= 6.0 {
                continue;
            }
            let cx = (x1 + (x2 - x1) * t).round() as i64;
            let cy = (y1 + (y2 - y1) * t).round() as i64;
            if last == Some((cx, cy)) {
                continue;
            }
            last = Some((cx, cy));
            for dy in r0..=r1 {
                for dx in r0..=r1 {
                    self.blend(cx + dx, cy + dy, color, 1.0);
                }
            }
        }
    }

    fn text(&mut self, x: f64, y: f64, text: &str, anchor: Anchor, vertical: bool, color: Rgb) {
        let n = text.chars().count() as f64;
        let length = (n * CHAR_ADVANCE_PX - SCALE as f64).max(0.0);
        let start = match anchor {
            Anchor::Start => 0.0,
            Anchor::Middle => -length / 2.0,
            Anchor::End => -length,
        };
        let glyph_h = (7 * SCALE) as f64;
        for (i, ch) in text.chars().enumerate() {
            let columns = glyph(ch);
            for (c, bits) in columns.iter().enumerate() {
                for r in 0..7 {
                    if bits >> r & 1 == 0 {
                        continue;
                    }
                    let along = start + i as f64 * CHAR_ADVANCE_PX + (c as i64 * SCALE) as f64;
                    let across = -glyph_h / 2.0 + (r * SCALE) as f64;
                    let (px, py) = if vertical {
                        // Reads bottom to top: "along" goes up, "across" goes right.
                        (x + across, y - along - SCALE as f64)
                    } else {
                        (x + along, y + across)
                    };
                    self.fill_rect(px, py, SCALE as f64, SCALE as f64, color, 1.0);
                }
            }
        }
    }
}

/// Rasterize `figure` into 8-bit RGB, row-major, top row first.
pub(crate) fn rasterize(figure: &Figure) -> Vec<u8> {
    let mut canvas = Canvas::new(figure.width_px, figure.height_px);
    for shape in &figure.shapes {
        match shape {
            Shape::Line {
                x1,
                y1,
                x2,
                y2,
                color,
                width,
                dashed,
            } => {
                canvas.line((*x1, *y1), (*x2, *y2), *color, *width, *dashed);
            }
            Shape::Polyline {
                points,
                color,
                width,
            } => {
                for pair in points.windows(2) {
                    if let [a, b] = pair {
                        canvas.line(*a, *b, *color, *width, false);
                    }
                }
            }
            Shape::Rect {
                x,
                y,
                w,
                h,
                fill,
                opacity,
            } => {
                canvas.fill_rect(*x, *y, *w, *h, *fill, *opacity);
            }
            Shape::Text {
                x,
                y,
                text,
                anchor,
                vertical,
                color,
            } => {
                canvas.text(*x, *y, text, *anchor, *vertical, *color);
            }
        }
    }
    canvas.rgb
}

/// Encode 8-bit RGB as PNG.
pub(crate) fn encode_png(
    rgb: &[u8],
    width_px: u32,
    height_px: u32,
) -> Result<Vec<u8>, TelemetryError> {
    let mut out = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut out, width_px, height_px);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder
            .write_header()
            .map_err(|source| TelemetryError::PngEncode { source })?;
        writer
            .write_image_data(rgb)
            .map_err(|source| TelemetryError::PngEncode { source })?;
        writer
            .finish()
            .map_err(|source| TelemetryError::PngEncode { source })?;
    }
    Ok(out)
}
