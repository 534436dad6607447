//! PNG plots for reports (`ogd eval`) and training runs (`curves.png`): charts with a title, labelled
//! axes with numbers and a legend, drawn by `plotters` into an RGB buffer and encoded by `png`, and
//! drawings over a camera's picture. Text uses the font ogd ships (DejaVu Sans cut to Latin characters,
//! `trainer/assets/fonts/`, its licence beside it), so plots look the same on every machine.

use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;

pub type Rgb = [u8; 3];
pub const BLACK: Rgb = [0, 0, 0];
pub const GREY: Rgb = [150, 150, 150];
pub const BLUE: Rgb = [31, 119, 180];
pub const GREEN: Rgb = [44, 160, 44];
pub const ORANGE: Rgb = [255, 127, 14];
pub const RED: Rgb = [214, 39, 40];
pub const PURPLE: Rgb = [148, 103, 189];
/// Colours of a chart's series in order (matplotlib's first ones).
pub const PALETTE: [Rgb; 5] = [BLUE, ORANGE, GREEN, RED, PURPLE];

const FONT: &str = "sans-serif";
/// Points beyond which a series is drawn one pixel wide.
const DENSE: usize = 200;
static FONT_BYTES: &[u8] = include_bytes!("../assets/fonts/DejaVuSans-subset.ttf");

/// Registers the shipped font with plotters (once; every text style names it).
fn fonts() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).unwrap_or_else(|_| panic!("the font ogd ships (assets/fonts) parses")));
}

fn color(c: Rgb) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

fn drawing<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow::anyhow!("drawing a plot: {e}")
}

/// An RGB picture with data coordinates for drawing over it.
pub struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
    x: (f64, f64),
    y: (f64, f64),
}

impl Canvas {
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
        Canvas { w, h, px, x: (0.0, width as f64), y: (height as f64, 0.0) }
    }

    /// Pixel coordinates of a data point.
    fn to_px(&self, x: f64, y: f64) -> (f64, f64) {
        let u = (x - self.x.0) / (self.x.1 - self.x.0) * self.w as f64;
        let v = self.h as f64 - (y - self.y.0) / (self.y.1 - self.y.0) * self.h as f64;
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

    /// A title and a legend (a swatch of each colour and its name) in a white box at the top left.
    pub fn legend(&mut self, title: &str, entries: &[(&str, Rgb)]) -> anyhow::Result<()> {
        fonts();
        let (w, h) = (self.w as u32, self.h as u32);
        let root = BitMapBackend::with_buffer(&mut self.px, (w, h)).into_drawing_area();
        let (line, pad) = (18i32, 6i32);
        let text = (FONT, 14).into_font().color(&RGBColor(0, 0, 0));
        let width = entries.iter().map(|e| e.0.len() + 4).chain([title.len()]).max().unwrap_or(0) as i32 * 7 + 2 * pad;
        let height = line * (entries.len() as i32 + 1) + 2 * pad;
        root.draw(&Rectangle::new([(4, 4), (4 + width, 4 + height)], WHITE.mix(0.85).filled())).map_err(drawing)?;
        root.draw(&Rectangle::new([(4, 4), (4 + width, 4 + height)], color(BLACK).stroke_width(1))).map_err(drawing)?;
        root.draw(&Text::new(title.to_string(), (4 + pad, 4 + pad), text.clone())).map_err(drawing)?;
        for (i, (name, c)) in entries.iter().enumerate() {
            let y = 4 + pad + line * (i as i32 + 1) + line / 2 - 2;
            root.draw(&PathElement::new(vec![(4 + pad, y), (4 + pad + 22, y)], color(*c).stroke_width(3))).map_err(drawing)?;
            root.draw(&Text::new(name.to_string(), (4 + pad + 30, y - line / 2 + 2), text.clone())).map_err(drawing)?;
        }
        root.present().map_err(drawing)?;
        Ok(())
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

/// One series of a chart: a line through its points (and a dot on each with `dots`).
pub struct Line {
    pub label: String,
    pub points: Vec<[f64; 2]>,
    pub color: Rgb,
    pub width: u32,
    pub dots: bool,
}

impl Line {
    pub fn new(label: impl Into<String>, points: Vec<[f64; 2]>, color: Rgb) -> Line {
        Line { label: label.into(), points, color, width: 2, dots: false }
    }
}

/// Bars from 0 to `height` over `[from, to)`.
pub struct Bars {
    pub label: String,
    pub bins: Vec<(f64, f64, f64)>,
    pub color: Rgb,
}

/// A chart: title, axis names, series on the left axis and optionally on a second one at the right.
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub size: (u32, u32),
    /// Axis ranges; None fits the data (5% room on each side).
    pub x: Option<(f64, f64)>,
    pub y: Option<(f64, f64)>,
    pub lines: Vec<Line>,
    pub bars: Vec<Bars>,
    /// The right axis: its name and series (e.g. the learning rate beside the losses).
    pub y2: Option<(String, Vec<Line>)>,
}

/// The range of `values` with 5% room, or (v - 1, v + 1) when they are all one value v.
fn fit(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.filter(|v| v.is_finite()).fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
    if lo > hi {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 * lo.abs().max(1.0) {
        return (lo - lo.abs().max(1.0) * 0.1, hi + hi.abs().max(1.0) * 0.1);
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad, hi + pad)
}

/// Tick numbers short enough to read: 3 significant digits, scientific outside [1e-3, 1e5).
fn tick(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if !(1e-3..1e5).contains(&a) {
        format!("{v:.1e}")
    } else {
        // Four significant digits, trailing zeros dropped: 0.0025, 22, 1.5.
        let decimals = (3 - a.log10().floor() as i32).max(0) as usize;
        let s = format!("{v:.decimals$}");
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        }
    }
}

impl Chart {
    pub fn new(title: impl Into<String>, x_label: impl Into<String>, y_label: impl Into<String>) -> Chart {
        Chart { title: title.into(), x_label: x_label.into(), y_label: y_label.into(), size: (640, 400), x: None, y: None, lines: Vec::new(), bars: Vec::new(), y2: None }
    }

    /// The chart drawn on a white canvas of `size`.
    pub fn draw(&self) -> anyhow::Result<Canvas> {
        fonts();
        let (w, h) = self.size;
        let mut px = vec![255u8; (w * h * 3) as usize];
        let all_lines = || self.lines.iter().flat_map(|l| l.points.iter());
        let x = self.x.unwrap_or_else(|| fit(all_lines().map(|p| p[0]).chain(self.bars.iter().flat_map(|b| b.bins.iter().flat_map(|q| [q.0, q.1])))));
        let y = self.y.unwrap_or_else(|| fit(all_lines().map(|p| p[1]).chain(self.bars.iter().flat_map(|b| b.bins.iter().flat_map(|q| [0.0, q.2])))));
        let y2 = self.y2.as_ref().map_or((0.0, 1.0), |(_, ls)| fit(ls.iter().flat_map(|l| l.points.iter().map(|p| p[1]))));
        {
            let root = BitMapBackend::with_buffer(&mut px, (w, h)).into_drawing_area();
            let mut b = ChartBuilder::on(&root);
            b.caption(&self.title, (FONT, 18)).margin(12).x_label_area_size(42).y_label_area_size(62);
            if self.y2.is_some() {
                b.right_y_label_area_size(70);
            }
            let mut chart = b.build_cartesian_2d(x.0..x.1, y.0..y.1).map_err(drawing)?.set_secondary_coord(x.0..x.1, y2.0..y2.1);
            let fmt = |v: &f64| tick(*v);
            chart
                .configure_mesh()
                .x_desc(self.x_label.as_str())
                .y_desc(self.y_label.as_str())
                .label_style((FONT, 13))
                .axis_desc_style((FONT, 14))
                .x_label_formatter(&fmt)
                .y_label_formatter(&fmt)
                .light_line_style(RGBColor(245, 245, 245))
                .bold_line_style(RGBColor(225, 225, 225))
                .draw()
                .map_err(drawing)?;
            for bars in &self.bars {
                let c = color(bars.color);
                chart
                    .draw_series(bars.bins.iter().map(|&(a, b, top)| Rectangle::new([(a, 0.0), (b, top)], c.filled())))
                    .map_err(drawing)?
                    .label(bars.label.as_str())
                    .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 18, y + 5)], c.filled()));
            }
            for l in &self.lines {
                let c = color(l.color);
                // A thick line is drawn as polygons whose joins spike far past a sharp zigzag (a noisy
                // loss of a thousand steps): dense series are drawn one pixel wide.
                let stroke = c.stroke_width(if l.points.len() > DENSE { 1 } else { l.width });
                let series = chart.draw_series(LineSeries::new(l.points.iter().map(|p| (p[0], p[1])), stroke)).map_err(drawing)?;
                // An unnamed series (one of several of a kind) has no legend entry of its own.
                if l.label.is_empty() {
                } else if l.dots {
                    let w = l.width;
                    series.label(l.label.as_str()).legend(move |(x, y)| EmptyElement::at((x, y)) + PathElement::new(vec![(0, 0), (20, 0)], c.stroke_width(w)) + Circle::new((10, 0), 4, c.filled()));
                } else {
                    series.label(l.label.as_str()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
                }
                if l.dots {
                    chart.draw_series(l.points.iter().map(|p| Circle::new((p[0], p[1]), 3, c.filled()))).map_err(drawing)?;
                }
            }
            if let Some((label, lines)) = &self.y2 {
                chart.configure_secondary_axes().y_desc(label.as_str()).label_style((FONT, 13)).axis_desc_style((FONT, 14)).y_label_formatter(&fmt).draw().map_err(drawing)?;
                for l in lines {
                    let c = color(l.color);
                    chart
                        .draw_secondary_series(LineSeries::new(l.points.iter().map(|p| (p[0], p[1])), c.stroke_width(if l.points.len() > DENSE { 1 } else { l.width })))
                        .map_err(drawing)?
                        .label(l.label.as_str())
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
                }
            }
            if self.lines.len() + self.bars.len() + self.y2.as_ref().map_or(0, |y| y.1.len()) > 0 {
                chart
                    .configure_series_labels()
                    .position(SeriesLabelPosition::UpperRight)
                    .label_font((FONT, 13))
                    .background_style(WHITE.mix(0.85))
                    .border_style(color(BLACK))
                    .draw()
                    .map_err(drawing)?;
            }
            root.present().map_err(drawing)?;
        }
        Ok(Canvas { w: w as usize, h: h as usize, px, x, y })
    }
}

#[cfg(test)]
pub mod tests {
    use super::*;

    /// A decoded PNG: (width, height, RGB pixels).
    pub fn decode(path: &Path) -> (usize, usize, Vec<u8>) {
        let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
        let mut reader = dec.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        buf.truncate(info.buffer_size());
        (info.width as usize, info.height as usize, buf)
    }

    /// `c` written as a PNG and decoded again: what a reader's viewer gets.
    pub fn round_trip(c: &Canvas, name: &str) -> (usize, usize, Vec<u8>) {
        let path = std::env::temp_dir().join(format!("ogd-{name}-{}.png", std::process::id()));
        c.save(&path).unwrap();
        let img = decode(&path);
        std::fs::remove_file(&path).unwrap();
        img
    }

    /// Dark pixels (text, axes) in the box [u0, u1) x [v0, v1).
    pub fn dark(img: &(usize, usize, Vec<u8>), u: std::ops::Range<usize>, v: std::ops::Range<usize>) -> usize {
        let (w, _, px) = img;
        v.flat_map(|y| u.clone().map(move |x| (y * w + x) * 3)).filter(|&i| px[i..i + 3].iter().all(|&c| c < 110)).count()
    }

    /// Pixels of exactly colour `c`.
    pub fn of_colour(img: &(usize, usize, Vec<u8>), c: Rgb) -> usize {
        img.2.chunks_exact(3).filter(|p| *p == c).count()
    }

    #[test]
    fn a_chart_has_a_title_axis_numbers_and_each_series_in_its_colour() {
        let mut c = Chart::new("Mean displacement error", "horizon (s)", "error (m)");
        c.lines.push(Line::new("decoder", vec![[0.0, 0.0], [5.0, 4.0]], BLUE));
        c.lines.push(Line::new("constant velocity", vec![[0.0, 0.0], [5.0, 9.0]], ORANGE));
        c.y2 = Some(("learning rate".into(), vec![Line::new("lr", vec![[0.0, 1e-4], [5.0, 0.0]], GREEN)]));
        let img = round_trip(&c.draw().unwrap(), "chart");
        assert_eq!((img.0, img.1), (640, 400));
        // Title band, x numbers and name below the plot, y numbers and name at the left and right.
        assert!(dark(&img, 150..490, 0..30) > 100, "title");
        assert!(dark(&img, 80..560, 360..400) > 100, "x axis numbers and name");
        assert!(dark(&img, 0..70, 40..340) > 100, "y axis numbers and name");
        assert!(dark(&img, 570..640, 40..340) > 100, "right axis numbers and name");
        for (name, col) in [("decoder", BLUE), ("constant velocity", ORANGE), ("lr", GREEN)] {
            assert!(of_colour(&img, col) > 100, "{name} drawn in its colour");
        }
        // Nothing outside the title is text where the plot is empty: the white corner stays white.
        let blank = Chart::new("", "", "").draw().unwrap();
        assert!(blank.px[..3 * 50].iter().all(|&v| v == 255));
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

    #[test]
    fn a_legend_over_a_picture_writes_its_names() {
        let grey = vec![90u8; 300 * 200 * 3];
        let mut c = Canvas::over_image(300, 200, &grey, 1);
        c.legend("frame 7: RFS 6.25", &[("predicted", ORANGE), ("expert", BLACK)]).unwrap();
        let img = round_trip(&c, "legend");
        assert!(of_colour(&img, ORANGE) > 20, "the predicted swatch");
        assert!(dark(&img, 40..200, 8..70) > 50, "the title and names in the box");
        assert_eq!(&img.2[(150 * 300 + 250) * 3..(150 * 300 + 250) * 3 + 3], &[90, 90, 90], "the picture outside the box");
    }

    #[test]
    fn a_dense_zigzag_stays_inside_the_plot() {
        let mut c = Chart::new("noisy", "step", "loss");
        c.lines.push(Line::new("loss", (0..1000).map(|i| [i as f64, if i % 2 == 0 { 1.0 } else { 20.0 }]).collect(), ORANGE));
        let canvas = c.draw().unwrap();
        // The title band above the plot area holds no orange (a thick line's joins would spike into it).
        let orange = |rows: std::ops::Range<usize>| rows.flat_map(|v| (0..canvas.w).map(move |u| (v, u))).filter(|&(v, u)| canvas.px[(v * canvas.w + u) * 3..(v * canvas.w + u) * 3 + 3] == ORANGE).count();
        assert_eq!(orange(0..30), 0, "the series spiked above the plot");
        assert!(orange(30..canvas.h) > 0);
    }

    #[test]
    fn ticks_read_short() {
        assert_eq!(tick(0.25), "0.25");
        assert_eq!(tick(2.0), "2");
        assert_eq!(tick(0.0025), "0.0025");
        assert_eq!(tick(0.003), "0.003");
        assert_eq!(tick(12345.0), "12345");
        assert_eq!(tick(1e-4), "1.0e-4");
        assert_eq!(tick(0.0), "0");
        assert_eq!(fit([3.0, 3.0].into_iter()), (2.7, 3.3));
    }
}
