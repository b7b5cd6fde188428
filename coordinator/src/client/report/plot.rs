//! A small RGB raster canvas with 8x8 bitmap text (font8x8, no system fonts) and the report's charts: line charts
//! (linear or log y, faint and bold lines, dashes, legend), grouped bar charts and frame strips, written as PNG.

use font8x8::{BASIC_FONTS, UnicodeFonts};
use std::path::Path;

pub type Rgb = [u8; 3];

pub const WHITE: Rgb = [255, 255, 255];
pub const BLACK: Rgb = [0, 0, 0];
pub const GRID: Rgb = [228, 228, 228];
pub const AXIS: Rgb = [60, 60, 60];

/// Colours for series that have no colour of their own (a colour-blind-safe palette).
pub const PALETTE: [Rgb; 8] = [
    [0, 114, 178],
    [230, 159, 0],
    [0, 158, 115],
    [204, 121, 167],
    [86, 180, 233],
    [213, 94, 0],
    [120, 120, 120],
    [240, 228, 66],
];

pub struct Canvas {
    pub width: usize,
    pub height: usize,
    /// Row-major RGB, 3 bytes a pixel.
    pub pixels: Vec<u8>,
}

impl Canvas {
    pub fn new(width: usize, height: usize, bg: Rgb) -> Canvas {
        let mut pixels = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            pixels.extend_from_slice(&bg);
        }
        Canvas {
            width,
            height,
            pixels,
        }
    }

    pub fn get(&self, x: usize, y: usize) -> Rgb {
        let i = (y * self.width + x) * 3;
        [self.pixels[i], self.pixels[i + 1], self.pixels[i + 2]]
    }

    /// Paints one pixel, `alpha` of the way from what is there to `c`; outside the canvas nothing happens.
    pub fn blend(&mut self, x: i64, y: i64, c: Rgb, alpha: f32) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
            return;
        }
        let i = (y as usize * self.width + x as usize) * 3;
        let a = alpha.clamp(0.0, 1.0);
        for k in 0..3 {
            let old = self.pixels[i + k] as f32;
            self.pixels[i + k] = (old + (c[k] as f32 - old) * a).round() as u8;
        }
    }

    pub fn set(&mut self, x: i64, y: i64, c: Rgb) {
        self.blend(x, y, c, 1.0);
    }

    /// Fills `[x0, x1) x [y0, y1)`.
    pub fn rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        for y in y0.max(0)..y1.min(self.height as i64) {
            for x in x0.max(0)..x1.min(self.width as i64) {
                self.set(x, y, c);
            }
        }
    }

    pub fn hline(&mut self, x0: i64, x1: i64, y: i64, c: Rgb) {
        self.rect(x0.min(x1), y, x0.max(x1) + 1, y + 1, c);
    }

    pub fn vline(&mut self, x: i64, y0: i64, y1: i64, c: Rgb) {
        self.rect(x, y0.min(y1), x + 1, y0.max(y1) + 1, c);
    }

    /// A straight segment. Width 1 is drawn pixel by pixel (each once, so `alpha` stays faint); wider lines stamp
    /// a square brush. `dash`: (on, off) lengths in pixels.
    pub fn line(&mut self, a: (f64, f64), b: (f64, f64), style: &Stroke) {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len = (dx * dx + dy * dy).sqrt();
        let n = (len.ceil() as usize).max(1);
        let r = (style.width as i64 - 1) / 2;
        let mut last = (i64::MIN, i64::MIN);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            if let Some((on, off)) = style.dash {
                let d = (style.phase + t * len) % (on + off) as f64;
                if d >= on as f64 {
                    continue;
                }
            }
            let (x, y) = ((a.0 + t * dx).round() as i64, (a.1 + t * dy).round() as i64);
            if (x, y) == last {
                continue;
            }
            last = (x, y);
            if style.width <= 1 {
                self.blend(x, y, style.color, style.alpha);
            } else {
                for yy in y - r..=y - r + style.width as i64 - 1 {
                    for xx in x - r..=x - r + style.width as i64 - 1 {
                        self.blend(xx, yy, style.color, style.alpha);
                    }
                }
            }
        }
    }

    /// Text in the 8x8 font, each font pixel `scale` x `scale`; (x, y) is the top left corner.
    pub fn text(&mut self, x: i64, y: i64, s: &str, c: Rgb, scale: usize) {
        for (k, ch) in s.chars().enumerate() {
            let glyph = BASIC_FONTS
                .get(ch)
                .or_else(|| BASIC_FONTS.get('?'))
                .unwrap_or([0; 8]);
            let gx = x + (k * 8 * scale) as i64;
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        let (px, py) = (gx + (col * scale) as i64, y + (row * scale) as i64);
                        self.rect(px, py, px + scale as i64, py + scale as i64, c);
                    }
                }
            }
        }
    }

    /// Text turned a quarter counter-clockwise (reads bottom to top); (x, y) is the bottom left corner.
    pub fn text_up(&mut self, x: i64, y: i64, s: &str, c: Rgb) {
        for (k, ch) in s.chars().enumerate() {
            let glyph = BASIC_FONTS
                .get(ch)
                .or_else(|| BASIC_FONTS.get('?'))
                .unwrap_or([0; 8]);
            let gy = y - (k * 8) as i64;
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        self.set(x + row as i64, gy - col as i64, c);
                    }
                }
            }
        }
    }

    /// Copies an RGB image in, each pixel `scale` x `scale`.
    pub fn blit(&mut self, x: i64, y: i64, rgb: &[u8], w: usize, h: usize, scale: usize) {
        for sy in 0..h {
            for sx in 0..w {
                let i = (sy * w + sx) * 3;
                if i + 2 >= rgb.len() {
                    return;
                }
                let c = [rgb[i], rgb[i + 1], rgb[i + 2]];
                let (px, py) = (x + (sx * scale) as i64, y + (sy * scale) as i64);
                self.rect(px, py, px + scale as i64, py + scale as i64, c);
            }
        }
    }

    pub fn encode_png(&self) -> Result<Vec<u8>, String> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.width as u32, self.height as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().map_err(|e| e.to_string())?;
            w.write_image_data(&self.pixels)
                .map_err(|e| e.to_string())?;
        }
        Ok(out)
    }

    pub fn save(&self, path: &Path) -> Result<(), String> {
        let bytes = self.encode_png()?;
        std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()))
    }
}

pub fn text_width(s: &str, scale: usize) -> usize {
    s.chars().count() * 8 * scale
}

/// How a line is drawn.
#[derive(Clone, Debug)]
pub struct Stroke {
    pub color: Rgb,
    pub width: usize,
    pub alpha: f32,
    pub dash: Option<(usize, usize)>,
    /// Where in the dash pattern the segment starts (so dashes run on across segments).
    pub phase: f64,
}

impl Stroke {
    pub fn solid(color: Rgb, width: usize) -> Stroke {
        Stroke {
            color,
            width,
            alpha: 1.0,
            dash: None,
            phase: 0.0,
        }
    }
}

/// Tick positions for `[lo, hi]`: steps of 1, 2 or 5 times a power of ten, about `target` of them.
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    // multiples of the step, rounded to its decimals (3 x 0.2 is 0.6, not 0.6000000000000001)
    let scale = 10f64.powi((-step.log10().floor()).max(0.0) as i32);
    let (first, last) = (
        (lo / step - 1e-9).ceil() as i64,
        (hi / step + 1e-9).floor() as i64,
    );
    (first..=last)
        .map(|k| (k as f64 * step * scale).round() / scale)
        .collect()
}

/// Ticks of a log axis: every decade, with 2 and 5 between when there are few decades.
pub fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let (a, b) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
    let mults: &[f64] = if b - a <= 2 { &[1.0, 2.0, 5.0] } else { &[1.0] };
    let mut v = Vec::new();
    for e in a..=b {
        for m in mults {
            let t = m * 10f64.powi(e);
            if t >= lo * (1.0 - 1e-9) && t <= hi * (1.0 + 1e-9) {
                v.push(t);
            }
        }
    }
    v
}

/// A tick label: short, without trailing zeros.
pub fn tick_label(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if !(1e-3..1e5).contains(&a) {
        let s = format!("{v:.0e}");
        return s.replace("e-0", "e-").replace("e0", "e");
    }
    let s = if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.4}")
    };
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

pub struct Series {
    pub label: Option<String>,
    pub points: Vec<(f64, f64)>,
    pub stroke: Stroke,
}

pub struct LineChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub log_y: bool,
    /// Fixed y range (else from the data).
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series>,
    /// Lines under the title (e.g. what the faint lines are).
    pub note: Option<String>,
    /// x counts something (iterations, epochs): whole-number ticks only.
    pub integer_x: bool,
}

/// Maps data to pixels inside a plot rectangle.
struct Frame {
    left: f64,
    top: f64,
    w: f64,
    h: f64,
    x: (f64, f64),
    y: (f64, f64),
    log_y: bool,
}

impl Frame {
    fn px(&self, x: f64, y: f64) -> (f64, f64) {
        let fy = if self.log_y {
            (y.log10() - self.y.0.log10()) / (self.y.1.log10() - self.y.0.log10())
        } else {
            (y - self.y.0) / (self.y.1 - self.y.0)
        };
        let fx = (x - self.x.0) / (self.x.1 - self.x.0);
        (self.left + fx * self.w, self.top + (1.0 - fy) * self.h)
    }
}

fn axes(c: &mut Canvas, f: &Frame, x_ticks: &[f64], y_ticks: &[f64], x_label: &str, y_label: &str) {
    let (l, t, r, b) = (
        f.left as i64,
        f.top as i64,
        (f.left + f.w) as i64,
        (f.top + f.h) as i64,
    );
    for &v in y_ticks {
        let (_, y) = f.px(f.x.0, v);
        let y = y.round() as i64;
        c.hline(l + 1, r, y, GRID);
        c.hline(l - 4, l, y, AXIS);
        let s = tick_label(v);
        c.text(l - 7 - text_width(&s, 1) as i64, y - 4, &s, AXIS, 1);
    }
    for &v in x_ticks {
        let (x, _) = f.px(v, f.y.1);
        let x = x.round() as i64;
        c.vline(x, t, b - 1, GRID);
        c.vline(x, b, b + 4, AXIS);
        let s = tick_label(v);
        c.text(x - text_width(&s, 1) as i64 / 2, b + 8, &s, AXIS, 1);
    }
    c.hline(l, r, b, AXIS);
    c.vline(l, t, b, AXIS);
    c.text(
        (l + r) / 2 - text_width(x_label, 1) as i64 / 2,
        b + 24,
        x_label,
        BLACK,
        1,
    );
    c.text_up(
        6,
        (t + b) / 2 + text_width(y_label, 1) as i64 / 2,
        y_label,
        BLACK,
    );
}

fn legend(c: &mut Canvas, x_right: i64, y: i64, items: &[(String, Stroke)]) {
    if items.is_empty() {
        return;
    }
    let wmax = items
        .iter()
        .map(|(s, _)| text_width(s, 1))
        .max()
        .unwrap_or(0) as i64;
    let (bw, bh) = (wmax + 36, items.len() as i64 * 12 + 6);
    let x0 = x_right - bw - 4;
    c.rect(x0, y, x0 + bw, y + bh, WHITE);
    for k in [y, y + bh] {
        c.hline(x0, x0 + bw, k, GRID);
    }
    for k in [x0, x0 + bw] {
        c.vline(k, y, y + bh, GRID);
    }
    for (i, (s, st)) in items.iter().enumerate() {
        let yy = y + 5 + i as i64 * 12;
        let mut st = st.clone();
        st.alpha = st.alpha.max(0.6);
        st.phase = 0.0;
        c.line(
            ((x0 + 4) as f64, (yy + 4) as f64),
            ((x0 + 26) as f64, (yy + 4) as f64),
            &st,
        );
        c.text(x0 + 30, yy, s, BLACK, 1);
    }
}

/// Draws a line chart; series with no finite points (or non-positive ones on a log axis) are left out.
pub fn line_chart(chart: &LineChart, width: usize, height: usize) -> Canvas {
    let mut c = Canvas::new(width, height, WHITE);
    c.text(
        (width as i64 - text_width(&chart.title, 1) as i64) / 2,
        6,
        &chart.title,
        BLACK,
        1,
    );
    let mut top = 22.0;
    if let Some(n) = &chart.note {
        c.text((width as i64 - text_width(n, 1) as i64) / 2, 18, n, AXIS, 1);
        top = 34.0;
    }
    let ok = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite() && (!chart.log_y || y > 0.0);
    let pts: Vec<(f64, f64)> = chart
        .series
        .iter()
        .flat_map(|s| s.points.iter().copied().filter(ok))
        .collect();
    if pts.is_empty() {
        let s = "no data";
        c.text(
            (width - text_width(s, 2)) as i64 / 2,
            height as i64 / 2,
            s,
            AXIS,
            2,
        );
        return c;
    }
    let (mut x0, mut x1) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
    if chart.integer_x {
        x0 = x0.floor();
        x1 = x1.ceil().max(x0 + 1.0);
    } else if x1 <= x0 {
        x0 -= 1.0;
        x1 += 1.0;
    }
    let (mut y0, mut y1) = chart.y_range.unwrap_or_else(|| {
        pts.iter()
            .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)))
    });
    if chart.log_y {
        y0 = 10f64.powf(y0.log10().floor());
        y1 = 10f64.powf(y1.log10().ceil());
        if y1 <= y0 {
            y1 = y0 * 10.0;
        }
    } else if y1 <= y0 {
        y0 -= 0.5;
        y1 += 0.5;
    } else if chart.y_range.is_none() {
        let pad = (y1 - y0) * 0.05;
        y0 -= pad;
        y1 += pad;
    }
    let mut x_ticks = nice_ticks(x0, x1, 6);
    if chart.integer_x {
        x_ticks.retain(|t| t.fract() == 0.0);
    }
    let y_ticks = if chart.log_y {
        log_ticks(y0, y1)
    } else {
        nice_ticks(y0, y1, 5)
    };
    let left = 20.0
        + y_ticks
            .iter()
            .map(|v| text_width(&tick_label(*v), 1))
            .max()
            .unwrap_or(8) as f64
        + 10.0;
    let items: Vec<(String, Stroke)> = chart
        .series
        .iter()
        .filter_map(|s| s.label.clone().map(|l| (l, s.stroke.clone())))
        .collect();
    // many entries go beside the plot, a few inside its top right corner
    let outside = items.len() > 3;
    let legend_w = if outside {
        items
            .iter()
            .map(|(s, _)| text_width(s, 1))
            .max()
            .unwrap_or(0) as f64
            + 44.0
    } else {
        0.0
    };
    let f = Frame {
        left,
        top,
        w: width as f64 - left - 16.0 - legend_w,
        h: height as f64 - top - 44.0,
        x: (x0, x1),
        y: (y0, y1),
        log_y: chart.log_y,
    };
    axes(
        &mut c,
        &f,
        &x_ticks,
        &y_ticks,
        &chart.x_label,
        &chart.y_label,
    );
    for s in &chart.series {
        let p: Vec<(f64, f64)> = s.points.iter().copied().filter(ok).collect();
        let mut st = s.stroke.clone();
        if p.len() == 1 {
            let (x, y) = f.px(p[0].0, p[0].1);
            let r = st.width.max(2) as i64;
            for yy in -r..=r {
                for xx in -r..=r {
                    c.blend(x as i64 + xx, y as i64 + yy, st.color, st.alpha);
                }
            }
        }
        for w in p.windows(2) {
            let (a, b) = (f.px(w[0].0, w[0].1), f.px(w[1].0, w[1].1));
            c.line(a, b, &st);
            st.phase += ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
        }
    }
    let right = if outside {
        width as i64 - 4
    } else {
        (f.left + f.w) as i64
    };
    legend(&mut c, right, f.top as i64 + 4, &items);
    c
}

/// One panel of a grouped bar chart: values in [0, 1] (None: no bar), `values[group][bar]`.
pub struct BarPanel {
    pub title: String,
    pub values: Vec<Vec<Option<f64>>>,
}

pub struct BarChart {
    pub title: String,
    pub groups: Vec<String>,
    pub bars: Vec<(String, Rgb)>,
    pub panels: Vec<BarPanel>,
}

/// Grouped bars, one panel above the other sharing the group labels (written upwards under the last panel).
pub fn bar_chart(chart: &BarChart, width: usize, panel_height: usize) -> Canvas {
    let label_h = chart
        .groups
        .iter()
        .map(|g| text_width(g, 1))
        .max()
        .unwrap_or(0)
        + 12;
    let legend_h = 16;
    let top = 24 + legend_h;
    let height = top + chart.panels.len() * (panel_height + 18) + label_h + 8;
    let mut c = Canvas::new(width, height, WHITE);
    c.text(
        (width as i64 - text_width(&chart.title, 1) as i64) / 2,
        6,
        &chart.title,
        BLACK,
        1,
    );
    // legend: one row of swatches
    let mut lx = 60i64;
    for (name, col) in &chart.bars {
        c.rect(lx, 22, lx + 10, 32, *col);
        c.text(lx + 14, 23, name, BLACK, 1);
        lx += 14 + text_width(name, 1) as i64 + 16;
    }
    let left = 60.0;
    let plot_w = width as f64 - left - 12.0;
    let n_groups = chart.groups.len().max(1);
    let gw = plot_w / n_groups as f64;
    let n_bars = chart.bars.len().max(1);
    let bw = ((gw * 0.8) / n_bars as f64).max(1.0);
    for (pi, panel) in chart.panels.iter().enumerate() {
        let ptop = (top + pi * (panel_height + 18) + 12) as f64;
        let f = Frame {
            left,
            top: ptop,
            w: plot_w,
            h: panel_height as f64 - 12.0,
            x: (0.0, n_groups as f64),
            y: (0.0, 1.0),
            log_y: false,
        };
        c.text(left as i64 + 4, ptop as i64 - 11, &panel.title, BLACK, 1);
        let (l, b) = (left as i64, (f.top + f.h) as i64);
        for k in 0..=4 {
            let v = k as f64 / 4.0;
            let (_, y) = f.px(0.0, v);
            let y = y.round() as i64;
            c.hline(l + 1, (left + plot_w) as i64, y, GRID);
            c.hline(l - 4, l, y, AXIS);
            let s = format!("{}%", k * 25);
            c.text(l - 7 - text_width(&s, 1) as i64, y - 4, &s, AXIS, 1);
        }
        for (g, vals) in panel.values.iter().enumerate() {
            let gx = left + g as f64 * gw + gw * 0.1;
            for (k, v) in vals.iter().enumerate() {
                let Some(v) = v else { continue };
                let x0 = gx + k as f64 * bw;
                let (_, y) = f.px(0.0, v.clamp(0.0, 1.0));
                let col = chart.bars.get(k).map(|b| b.1).unwrap_or(AXIS);
                let y = (y.round() as i64).min(b - 1);
                c.rect(
                    x0.round() as i64,
                    y,
                    ((x0 + bw).round() as i64 - 1).max(x0.round() as i64 + 1),
                    b,
                    col,
                );
            }
        }
        c.hline(l, (left + plot_w) as i64, b, AXIS);
        c.vline(l, ptop as i64, b, AXIS);
    }
    let base = (top + chart.panels.len() * (panel_height + 18)) as i64 + 4;
    for (g, name) in chart.groups.iter().enumerate() {
        let x = left + g as f64 * gw + gw / 2.0 - 4.0;
        c.text_up(x as i64, base + text_width(name, 1) as i64, name, BLACK);
    }
    c
}

/// One row of a frame strip.
pub struct StripRow<'a> {
    pub label: String,
    pub frames: Vec<&'a [u8]>,
    pub width: usize,
    pub height: usize,
}

/// Rows of frames, each under its label; small frames are scaled up to at least `min_h` pixels high.
pub fn frame_strip(title: &str, rows: &[StripRow], min_h: usize) -> Canvas {
    let pad = 4usize;
    let scale_of = |r: &StripRow| min_h.div_ceil(r.height.max(1)).max(1);
    let width = rows
        .iter()
        .map(|r| {
            let s = scale_of(r);
            (r.frames.len() * (r.width * s + pad) + pad).max(text_width(&r.label, 1) + 2 * pad)
        })
        .max()
        .unwrap_or(0)
        .max(text_width(title, 1) + 2 * pad)
        .max(200);
    let height = 20
        + rows
            .iter()
            .map(|r| 14 + r.height * scale_of(r) + pad)
            .sum::<usize>()
        + pad;
    let mut c = Canvas::new(width, height, WHITE);
    c.text(pad as i64, 6, title, BLACK, 1);
    let mut y = 20i64;
    for r in rows {
        let s = scale_of(r);
        c.text(pad as i64, y + 2, &r.label, BLACK, 1);
        y += 14;
        for (k, f) in r.frames.iter().enumerate() {
            let x = (pad + k * (r.width * s + pad)) as i64;
            c.blit(x, y, f, r.width, r.height, s);
        }
        y += (r.height * s + pad) as i64;
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(bytes: &[u8]) -> (u32, u32, Vec<u8>) {
        let dec = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        buf.truncate(info.buffer_size());
        (info.width, info.height, buf)
    }

    #[test]
    fn png_decodes_at_the_stated_size_with_text_and_lines() {
        let chart = LineChart {
            title: "loss".into(),
            x_label: "epoch".into(),
            y_label: "mse".into(),
            log_y: true,
            y_range: None,
            series: vec![
                Series {
                    label: Some("train".into()),
                    points: (1..20).map(|i| (i as f64, 1.0 / i as f64)).collect(),
                    stroke: Stroke::solid(PALETTE[0], 2),
                },
                Series {
                    label: Some("val".into()),
                    points: (1..20).map(|i| (i as f64, 1.5 / i as f64)).collect(),
                    stroke: Stroke {
                        dash: Some((6, 4)),
                        ..Stroke::solid(PALETTE[1], 1)
                    },
                },
            ],
            note: None,
            integer_x: true,
        };
        let c = line_chart(&chart, 480, 320);
        let (w, h, px) = decode(&c.encode_png().unwrap());
        assert_eq!((w, h), (480, 320));
        assert_eq!(px.len(), 480 * 320 * 3);
        // the series colour and black text are both on it
        let has = |col: Rgb| px.chunks_exact(3).any(|p| p == col);
        assert!(has(PALETTE[0]) && has(BLACK));
    }

    #[test]
    fn text_draws_glyph_pixels() {
        let mut c = Canvas::new(20, 10, WHITE);
        c.text(0, 0, "A", BLACK, 1);
        let dark = (0..8)
            .flat_map(|y| (0..8).map(move |x| (x, y)))
            .filter(|&(x, y)| c.get(x, y) == BLACK)
            .count();
        assert!(dark > 10, "{dark}");
        assert_eq!(c.get(12, 4), WHITE);
    }

    #[test]
    fn ticks_are_round() {
        assert_eq!(nice_ticks(0.0, 1.0, 5), vec![0.0, 0.2, 0.4, 0.6, 0.8, 1.0]);
        assert_eq!(
            log_ticks(0.01, 1.0),
            vec![0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0]
        );
        assert_eq!(tick_label(0.25), "0.25");
        assert_eq!(tick_label(150.0), "150");
        assert_eq!(tick_label(0.0001), "1e-4");
    }

    #[test]
    fn bar_chart_and_strip_have_their_sizes() {
        let chart = BarChart {
            title: "t".into(),
            groups: vec!["open-microwave".into(), "b".into()],
            bars: vec![
                ("state".into(), PALETTE[0]),
                ("in-domain".into(), PALETTE[1]),
            ],
            panels: vec![BarPanel {
                title: "train".into(),
                values: vec![vec![Some(0.5), None], vec![Some(1.0), Some(0.0)]],
            }],
        };
        let c = bar_chart(&chart, 300, 120);
        assert_eq!(c.pixels.len(), c.width * c.height * 3);
        assert!(c.pixels.chunks_exact(3).any(|p| p == PALETTE[0]));
        let f = vec![7u8; 4 * 4 * 3];
        let s = frame_strip(
            "x",
            &[StripRow {
                label: "state".into(),
                frames: vec![&f, &f],
                width: 4,
                height: 4,
            }],
            16,
        );
        assert!(s.pixels.chunks_exact(3).any(|p| p == [7, 7, 7]));
    }
}
