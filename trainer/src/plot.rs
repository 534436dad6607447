//! Small PNG plots for reports (`ogd eval`): an RGB canvas with lines, dots and bars in data
//! coordinates, and axes with ticks. No text is drawn: report.md says what the axes and colours are.

use std::path::Path;

use anyhow::Context;

pub type Rgb = [u8; 3];
pub const BLACK: Rgb = [0, 0, 0];
pub const GREY: Rgb = [150, 150, 150];
pub const BLUE: Rgb = [31, 119, 180];
pub const GREEN: Rgb = [44, 160, 44];
pub const ORANGE: Rgb = [255, 127, 14];

/// A white canvas mapping the data box [x0, x1] x [y0, y1] onto its pixels, with a margin.
pub struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
    x: (f64, f64),
    y: (f64, f64),
    margin: f64,
}

impl Canvas {
    pub fn new(w: usize, h: usize, x: (f64, f64), y: (f64, f64)) -> Canvas {
        let pad = |(a, b): (f64, f64)| if (b - a).abs() < 1e-9 { (a - 1.0, b + 1.0) } else { (a, b) };
        Canvas { w, h, px: vec![255; w * h * 3], x: pad(x), y: pad(y), margin: 30.0 }
    }

    /// `img` (RGB8, row-major) enlarged `scale` times (nearest pixel) as the canvas, its data
    /// coordinates the source image's continuous pixel coordinates (u right, v down): what a
    /// camera projection gives, drawn over the camera's picture.
    pub fn over_image(width: usize, height: usize, img: &[u8], scale: usize) -> Canvas {
        let (w, h) = (width * scale, height * scale);
        let mut px = vec![0u8; w * h * 3];
        for v in 0..h {
            for u in 0..w {
                let s = ((v / scale) * width + u / scale) * 3;
                px[(v * w + u) * 3..(v * w + u) * 3 + 3].copy_from_slice(&img[s..s + 3]);
            }
        }
        Canvas { w, h, px, x: (0.0, width as f64), y: (height as f64, 0.0), margin: 0.0 }
    }

    /// Pixel coordinates of a data point.
    fn to_px(&self, x: f64, y: f64) -> (f64, f64) {
        let m = self.margin;
        let u = m + (x - self.x.0) / (self.x.1 - self.x.0) * (self.w as f64 - 2.0 * m);
        let v = self.h as f64 - m - (y - self.y.0) / (self.y.1 - self.y.0) * (self.h as f64 - 2.0 * m);
        (u, v)
    }

    fn set(&mut self, u: i64, v: i64, c: Rgb) {
        if u >= 0 && v >= 0 && (u as usize) < self.w && (v as usize) < self.h {
            let i = (v as usize * self.w + u as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    fn dot_px(&mut self, u: f64, v: f64, r: i64, c: Rgb) {
        for dv in -r..=r {
            for du in -r..=r {
                if du * du + dv * dv <= r * r {
                    self.set(u.round() as i64 + du, v.round() as i64 + dv, c);
                }
            }
        }
    }

    fn segment_px(&mut self, a: (f64, f64), b: (f64, f64), width: i64, c: Rgb) {
        let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
        for k in 0..=n {
            let t = k as f64 / n as f64;
            self.dot_px(a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1), width / 2, c);
        }
    }

    /// A polyline through data points, with a dot on each.
    pub fn line(&mut self, pts: &[[f64; 2]], width: i64, c: Rgb) {
        let p: Vec<(f64, f64)> = pts.iter().map(|q| self.to_px(q[0], q[1])).collect();
        for w in p.windows(2) {
            self.segment_px(w[0], w[1], width, c);
        }
        for &(u, v) in &p {
            self.dot_px(u, v, width / 2 + 1, c);
        }
    }

    /// A filled bar from y = y0 of the data box up to `top`, between x = a and b.
    pub fn bar(&mut self, a: f64, b: f64, top: f64, c: Rgb) {
        let (u0, v0) = self.to_px(a, self.y.0);
        let (u1, v1) = self.to_px(b, top);
        for v in v1.round() as i64..=v0.round() as i64 {
            for u in u0.round() as i64..=u1.round() as i64 {
                self.set(u, v, c);
            }
        }
    }

    /// The two axes through the box's lower-left corner, with a tick every `dx` and `dy`.
    pub fn axes(&mut self, dx: f64, dy: f64) {
        let (x0, x1, y0, y1) = (self.x.0, self.x.1, self.y.0, self.y.1);
        self.segment_px(self.to_px(x0, y0), self.to_px(x1, y0), 1, BLACK);
        self.segment_px(self.to_px(x0, y0), self.to_px(x0, y1), 1, BLACK);
        let mut t = (x0 / dx).ceil() * dx;
        while t <= x1 + 1e-9 {
            let (u, v) = self.to_px(t, y0);
            self.segment_px((u, v), (u, v + 5.0), 1, BLACK);
            t += dx;
        }
        let mut t = (y0 / dy).ceil() * dy;
        while t <= y1 + 1e-9 {
            let (u, v) = self.to_px(x0, t);
            self.segment_px((u - 5.0, v), (u, v), 1, BLACK);
            t += dy;
        }
    }

    /// Write as an 8-bit RGB PNG.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(file), self.w as u32, self.h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().with_context(|| format!("writing {}", path.display()))?;
        writer.write_image_data(&self.px).with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_land_where_the_data_says_and_the_png_decodes() {
        let mut c = Canvas::new(100, 80, (0.0, 10.0), (0.0, 10.0));
        c.line(&[[0.0, 0.0], [10.0, 10.0]], 1, BLUE);
        // The data box's corners map to the margin's corners.
        let at = |c: &Canvas, u: usize, v: usize| c.px[(v * c.w + u) * 3..(v * c.w + u) * 3 + 3].to_vec();
        assert_eq!(at(&c, 30, 50), BLUE.to_vec());
        assert_eq!(at(&c, 70, 30), BLUE.to_vec());
        assert_eq!(at(&c, 70, 50), vec![255, 255, 255]);
        let path = std::env::temp_dir().join(format!("ogd-plot-{}.png", std::process::id()));
        c.save(&path).unwrap();
        let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
        let reader = dec.read_info().unwrap();
        assert_eq!((reader.info().width, reader.info().height), (100, 80));
        std::fs::remove_file(path).unwrap();
    }

    #[test]
    fn over_an_image_data_coordinates_are_its_pixels() {
        let img: Vec<u8> = (0..4 * 2).flat_map(|i| [i as u8 * 10, 0, 0]).collect();
        let mut c = Canvas::over_image(4, 2, &img, 3);
        assert_eq!((c.w, c.h), (12, 6));
        // Source pixel (3, 1) fills canvas pixels 9..12 x 3..6.
        assert_eq!(&c.px[(4 * 12 + 10) * 3..(4 * 12 + 10) * 3 + 3], &[70, 0, 0]);
        // The point (0.5, 0.5), the centre of source pixel (0, 0), is the canvas point (1.5, 1.5):
        // its dot covers canvas pixel (2, 2) and leaves (5, 5) alone.
        c.line(&[[0.5, 0.5]], 1, BLUE);
        assert_eq!(&c.px[(2 * 12 + 2) * 3..(2 * 12 + 2) * 3 + 3], &BLUE);
        assert_eq!(&c.px[(5 * 12 + 5) * 3..(5 * 12 + 5) * 3 + 3], &[50, 0, 0], "source pixel (1, 1)");
    }
}
