//! Maps of distortion, estimate and residual as image files: a PNG heat map (for any viewer)
//! and an SVG that wraps the same pixels with a title, axes and a colour bar.
//!
//! Orientation follows the pixel frame: image columns are `x_px` (growing rightwards) and image
//! rows are `y_px` (growing downwards, as detector rows are read out). Signed maps use a
//! diverging blue-white-red scale symmetric about zero, so maps drawn with one limit compare
//! directly; non-negative maps (coverage `n_eff`, standard errors) a sequential white-to-green
//! scale from 0 to the limit ([`Palette`]). Several maps can be drawn side by side in one figure
//! ([`write_panels`]), e.g. a learned map beside its coverage and uncertainty.

use std::fmt::Write as _;
use std::path::Path;
use thiserror::Error;

/// A figure that could not be written.
#[derive(Debug, Error)]
pub enum FigureError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("PNG encoding failed: {0}")]
    Png(String),
    #[error("map has {found} values, expected {expected}")]
    Shape { found: usize, expected: usize },
}

/// A scalar map over the detector.
#[derive(Debug, Clone)]
pub struct Map {
    pub title: String,
    /// Row-major, `y` outer (increasing `y_px`), `x` inner (increasing `x_px`).
    pub values: Vec<f64>,
    pub side: usize,
    /// The map spans `[-half_extent_px, half_extent_px]` on both axes.
    pub half_extent_px: f64,
    /// Colour scale limit: `-limit` is full blue, `+limit` full red.
    pub limit: f64,
    pub unit: String,
}

/// How values map to colours.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Palette {
    /// Blue (`-limit`) to white (0) to red (`+limit`).
    Diverging,
    /// White (0) to dark green (`limit`), for non-negative quantities.
    Sequential,
}

const UPSCALE: usize = 4;

fn paint(palette: Palette, value: f64, limit: f64) -> [u8; 3] {
    match palette {
        Palette::Diverging => colour(value, limit),
        Palette::Sequential => {
            let t = if limit > 0.0 {
                (value / limit).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let end = [0.0, 90.0, 50.0];
            let mix = |k: usize| (255.0 + (end[k] - 255.0) * t).round() as u8;
            [mix(0), mix(1), mix(2)]
        }
    }
}

fn colour(value: f64, limit: f64) -> [u8; 3] {
    let t = if limit > 0.0 {
        (value / limit).clamp(-1.0, 1.0)
    } else {
        0.0
    };
    let (end, s) = if t < 0.0 {
        ([59.0, 76.0, 192.0], -t)
    } else {
        ([180.0, 4.0, 38.0], t)
    };
    let mix = |k: usize| (255.0 + (end[k] - 255.0) * s).round() as u8;
    [mix(0), mix(1), mix(2)]
}

fn encode_png(width: usize, height: usize, rgb: &[u8]) -> Result<Vec<u8>, FigureError> {
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, width as u32, height as u32);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder
            .write_header()
            .map_err(|e| FigureError::Png(e.to_string()))?;
        writer
            .write_image_data(rgb)
            .map_err(|e| FigureError::Png(e.to_string()))?;
    }
    Ok(bytes)
}

fn base64(data: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(data.len().div_ceil(3) * 4);
    for chunk in data.chunks(3) {
        let b = [
            chunk[0],
            *chunk.get(1).unwrap_or(&0),
            *chunk.get(2).unwrap_or(&0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for k in 0..4 {
            if k <= chunk.len() {
                out.push(char::from(ALPHABET[((n >> (18 - 6 * k)) & 63) as usize]));
            } else {
                out.push('=');
            }
        }
    }
    out
}

impl Map {
    fn heat_png(&self) -> Result<Vec<u8>, FigureError> {
        let (w, rgb) = self.heat_rgb(Palette::Diverging)?;
        encode_png(w, w, &rgb)
    }

    /// The upscaled heat map as RGB rows and its side in image pixels.
    fn heat_rgb(&self, palette: Palette) -> Result<(usize, Vec<u8>), FigureError> {
        let expected = self.side * self.side;
        if self.values.len() != expected {
            return Err(FigureError::Shape {
                found: self.values.len(),
                expected,
            });
        }
        let w = self.side * UPSCALE;
        let mut rgb = Vec::with_capacity(w * w * 3);
        for row in 0..w {
            for col in 0..w {
                rgb.extend(paint(
                    palette,
                    self.values[(row / UPSCALE) * self.side + col / UPSCALE],
                    self.limit,
                ));
            }
        }
        Ok((w, rgb))
    }

    /// The labelled SVG document.
    pub fn to_svg(&self) -> Result<String, FigureError> {
        self.to_svg_with(Palette::Diverging)
    }

    /// The labelled SVG document in the given palette.
    pub fn to_svg_with(&self, palette: Palette) -> Result<String, FigureError> {
        let (w, rgb) = self.heat_rgb(palette)?;
        let png = encode_png(w, w, &rgb)?;
        let size = self.side * UPSCALE;
        // The title wraps at "; ": the first part large, the details below it.
        let title_lines: Vec<&str> = self.title.split("; ").collect();
        let left = 70;
        let top = 24 + 20 * title_lines.len();
        let bar_x = left + size + 30;
        let mut s = String::new();
        let _ = write!(
            s,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{}" height="{}" font-family="sans-serif" font-size="13">"#,
            bar_x + 110,
            top + size + 60
        );
        let _ = write!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
        for (i, line) in title_lines.iter().enumerate() {
            let size_px = if i == 0 { 16 } else { 13 };
            let _ = write!(
                s,
                r#"<text x="{left}" y="{}" font-size="{size_px}">{}</text>"#,
                24 + 20 * i,
                escape(line)
            );
        }
        let _ = write!(
            s,
            r#"<image x="{left}" y="{top}" width="{size}" height="{size}" style="image-rendering:pixelated" href="data:image/png;base64,{}"/>"#,
            base64(&png)
        );
        let _ = write!(
            s,
            r#"<rect x="{left}" y="{top}" width="{size}" height="{size}" fill="none" stroke="black"/>"#
        );
        let h = self.half_extent_px;
        for (i, v) in [-h, 0.0, h].iter().enumerate() {
            let offset = i * size / 2;
            let _ = write!(
                s,
                r#"<text x="{}" y="{}" text-anchor="middle">{v:.0}</text>"#,
                left + offset,
                top + size + 18
            );
            let _ = write!(
                s,
                r#"<text x="{}" y="{}" text-anchor="end">{v:.0}</text>"#,
                left - 6,
                top + offset + 4
            );
        }
        let _ = write!(
            s,
            r#"<text x="{}" y="{}" text-anchor="middle">x_px (columns)</text>"#,
            left + size / 2,
            top + size + 40
        );
        let _ = write!(
            s,
            r#"<text transform="translate({},{}) rotate(-90)" text-anchor="middle">y_px (rows, downwards)</text>"#,
            left - 45,
            top + size / 2
        );
        let steps = 40;
        let bottom = match palette {
            Palette::Diverging => -self.limit,
            Palette::Sequential => 0.0,
        };
        for k in 0..steps {
            let v = self.limit + (bottom - self.limit) * k as f64 / (steps - 1) as f64;
            let [r, g, b] = paint(palette, v, self.limit);
            let _ = write!(
                s,
                r#"<rect x="{bar_x}" y="{}" width="20" height="{}" fill="rgb({r},{g},{b})"/>"#,
                top + k * size / steps,
                size / steps + 1
            );
        }
        let middle = 0.5 * (self.limit + bottom);
        for (frac, v) in [(0.0, self.limit), (0.5, middle), (1.0, bottom)] {
            let text = match palette {
                Palette::Diverging => format!("{v:+.3}"),
                Palette::Sequential => format!("{v:.3}"),
            };
            let _ = write!(
                s,
                r#"<text x="{}" y="{}">{text} {}</text>"#,
                bar_x + 26,
                top as f64 + frac * size as f64 + 4.0,
                escape(&self.unit)
            );
            if palette == Palette::Sequential && frac == 0.0 {
                // The top of a sequential scale is a cap: larger values share its colour.
                s.push_str(&format!(
                    r#"<text x="{}" y="{}" font-size="11">and above</text>"#,
                    bar_x + 26,
                    top + 18
                ));
            }
        }
        s.push_str("</svg>\n");
        Ok(s)
    }

    /// Write `<stem>.svg` and `<stem>.png` into `dir`.
    pub fn write(&self, dir: &Path, stem: &str) -> Result<(), FigureError> {
        let io = |path: &Path| {
            let path = path.display().to_string();
            move |source| FigureError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let svg_path = dir.join(format!("{stem}.svg"));
        crate::support::atomic_file::write_atomic(&svg_path, self.to_svg()?.as_bytes())
            .map_err(io(&svg_path))?;
        let png_path = dir.join(format!("{stem}.png"));
        crate::support::atomic_file::write_atomic(&png_path, &self.heat_png()?)
            .map_err(io(&png_path))?;
        Ok(())
    }
}

/// Draw maps side by side: `<stem>.svg` (each panel labelled as [`Map::to_svg_with`]) and
/// `<stem>.png` (the heat maps in a row, 8 white pixels apart) in `dir`.
pub fn write_panels(dir: &Path, stem: &str, panels: &[(&Map, Palette)]) -> Result<(), FigureError> {
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |source| FigureError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let mut svg = String::new();
    let (mut width, mut height) = (0usize, 0usize);
    let mut images = Vec::new();
    for (map, palette) in panels {
        let inner = map.to_svg_with(*palette)?;
        let size = |attr: &str| -> usize {
            inner
                .split(&format!("{attr}=\""))
                .nth(1)
                .and_then(|rest| rest.split('"').next())
                .and_then(|v| v.parse().ok())
                .unwrap_or(0)
        };
        let (w, h) = (size("width"), size("height"));
        svg.push_str(&inner.replacen("<svg ", &format!(r#"<svg x="{width}" y="0" "#), 1));
        width += w;
        height = height.max(h);
        images.push(map.heat_rgb(*palette)?);
    }
    let document = format!(
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}">{svg}</svg>
"#
    );
    let svg_path = dir.join(format!("{stem}.svg"));
    crate::support::atomic_file::write_atomic(&svg_path, document.as_bytes())
        .map_err(io(&svg_path))?;
    const GAP: usize = 8;
    let rows = images.iter().map(|(w, _)| *w).max().unwrap_or(0);
    let cols = images
        .iter()
        .map(|(w, _)| *w + GAP)
        .sum::<usize>()
        .saturating_sub(GAP);
    let mut rgb = vec![255u8; rows * cols * 3];
    let mut x0 = 0;
    for (w, pixels) in &images {
        for row in 0..*w {
            let dst = (row * cols + x0) * 3;
            rgb[dst..dst + w * 3].copy_from_slice(&pixels[row * w * 3..(row + 1) * w * 3]);
        }
        x0 += w + GAP;
    }
    let png_path = dir.join(format!("{stem}.png"));
    crate::support::atomic_file::write_atomic(
        &png_path,
        &encode_png(cols.max(1), rows.max(1), &rgb)?,
    )
    .map_err(io(&png_path))?;
    Ok(())
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc4648_vectors() {
        for (input, want) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(input.as_bytes()), want);
        }
    }

    #[test]
    fn svg_embeds_a_png_of_the_right_size() {
        let map = Map {
            title: "test <map>".into(),
            values: (0..9).map(|v| v as f64 - 4.0).collect(),
            side: 3,
            half_extent_px: 256.0,
            limit: 4.0,
            unit: "px".into(),
        };
        let svg = map.to_svg().unwrap();
        assert!(
            svg.contains("data:image/png;base64,iVBORw0KGgo") && svg.contains("test &lt;map&gt;")
        );
        assert_eq!(colour(-4.0, 4.0), [59, 76, 192]);
        assert_eq!(colour(0.0, 4.0), [255, 255, 255]);
        assert_eq!(paint(Palette::Sequential, 0.0, 4.0), [255, 255, 255]);
        assert_eq!(paint(Palette::Sequential, 9.0, 4.0), [0, 90, 50]);
        let dir = std::env::temp_dir().join(format!("stu-hil-panels-{}", std::process::id()));
        write_panels(
            &dir,
            "two",
            &[(&map, Palette::Diverging), (&map, Palette::Sequential)],
        )
        .unwrap();
        let svg = std::fs::read_to_string(dir.join("two.svg")).unwrap();
        assert_eq!(svg.matches("<svg ").count(), 3);
        let png = std::fs::read(dir.join("two.png")).unwrap();
        let info = png::Decoder::new(std::io::Cursor::new(png))
            .read_info()
            .unwrap();
        // Two 12 px panels and an 8 px gap.
        assert_eq!((info.info().width, info.info().height), (32, 12));
        let _ = std::fs::remove_dir_all(&dir);
        let bad = Map {
            values: vec![0.0; 4],
            ..map
        };
        assert!(matches!(
            bad.to_svg(),
            Err(FigureError::Shape {
                found: 4,
                expected: 9
            })
        ));
    }
}
