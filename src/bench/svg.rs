//! Line charts as plain SVG text, panels side by side with a legend column each: the one
//! plotter of the harness (`bench run`'s figures, `bench plot`'s). A plotting crate would be
//! a big dependency for four kinds of line chart.

use std::fmt::Write as _;

/// One marker of a series.
#[derive(Debug, Clone)]
pub struct Point {
    /// Abscissa.
    pub x: f64,
    /// Ordinate.
    pub y: f64,
    /// Text drawn next to the marker (may be empty).
    pub label: String,
}

/// A line of a chart.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// Markers, joined in order of `x`.
    pub points: Vec<Point>,
}

/// One panel.
#[derive(Debug, Clone)]
pub struct Chart {
    /// Drawn above the panel.
    pub title: String,
    /// Under the x axis.
    pub x_label: String,
    /// Along the y axis.
    pub y_label: String,
    /// Logarithmic x axis (times, dimensions).
    pub x_log: bool,
    /// The lines.
    pub series: Vec<Series>,
}

const PALETTE: [&str; 10] = [
    "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf", "#7f7f7f",
    "#bcbd22", "#e377c2",
];
/// Panel size and margins (left, right, top, bottom) in pixels.
const W: f64 = 520.0;
const H: f64 = 380.0;
const ML: f64 = 56.0;
const MR: f64 = 16.0;
const MT: f64 = 36.0;
const MB: f64 = 46.0;
/// Width of the legend column right of each panel.
const LEGEND_W: f64 = 280.0;
/// Legend entries longer than this are cut (with an ellipsis) to stay in their column.
const LEGEND_CHARS: usize = 52;

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// A tick value as a reader writes it: 5, 0.2, 1000.
fn tick_text(v: f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.into()
    }
}

/// About five round ticks (1, 2 or 5 × 10^e apart) covering `[lo, hi]`.
fn linear_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let raw = (hi - lo) / 5.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

/// 1, 2, 5 × 10^e inside `[lo, hi]` (both > 0).
fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let (e0, e1) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
    (e0..=e1)
        .flat_map(|e| [1.0, 2.0, 5.0].map(|m| m * 10f64.powi(e)))
        .filter(|v| *v >= lo * (1.0 - 1e-9) && *v <= hi * (1.0 + 1e-9))
        .collect()
}

/// Maps data to pixels inside a panel whose left edge is `x0`.
struct Frame {
    x0: f64,
    x_log: bool,
    x: (f64, f64),
    y: (f64, f64),
}

impl Frame {
    fn px(&self, v: f64) -> f64 {
        let t = |v: f64| if self.x_log { v.log10() } else { v };
        let (a, b) = (t(self.x.0), t(self.x.1));
        self.x0 + ML + (t(v) - a) / (b - a) * (W - ML - MR)
    }
    fn py(&self, v: f64) -> f64 {
        MT + (1.0 - (v - self.y.0) / (self.y.1 - self.y.0)) * (H - MT - MB)
    }
}

/// The data range of a chart: x padded (a factor on a log axis), y in whole tens.
fn frame(c: &Chart, x0: f64) -> Option<Frame> {
    let pts: Vec<&Point> = c.series.iter().flat_map(|s| &s.points).collect();
    if pts.is_empty() {
        return None;
    }
    let (mut xl, mut xh) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.x), b.max(p.x)));
    let (yl, yh) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.y), b.max(p.y)));
    if c.x_log {
        (xl, xh) = (xl / 1.5, xh * 1.5);
    } else {
        let pad = if xh > xl { 0.05 * (xh - xl) } else { 1.0 };
        (xl, xh) = (xl - pad, xh + pad);
    }
    let y0 = (yl / 10.0).floor() * 10.0;
    let y1 = ((yh / 10.0).ceil() * 10.0).max(y0 + 10.0);
    Some(Frame {
        x0,
        x_log: c.x_log,
        x: (xl, xh),
        y: (y0.max(0.0).min(yl), y1),
    })
}

/// The SVG elements of one panel starting at `x0`.
fn panel(c: &Chart, x0: f64, out: &mut String) {
    let mid = x0 + (W + LEGEND_W) / 2.0;
    let _ = writeln!(
        out,
        r#"<text x="{mid:.1}" y="20" text-anchor="middle" font-size="14">{}</text>"#,
        esc(&c.title)
    );
    let Some(f) = frame(c, x0) else {
        let _ = writeln!(
            out,
            r#"<text x="{mid:.1}" y="{:.1}" text-anchor="middle" font-size="12">no rows to draw</text>"#,
            H / 2.0
        );
        return;
    };
    draw_axes(c, &f, x0, out);
    for (i, s) in c.series.iter().enumerate() {
        draw_series(s, i, &f, x0, out);
    }
}

/// The grid with its tick labels, the plot's border and the axis labels.
fn draw_axes(c: &Chart, f: &Frame, x0: f64, out: &mut String) {
    let (left, right, top, bottom) = (x0 + ML, x0 + W - MR, MT, H - MB);
    let xt = if c.x_log {
        log_ticks(f.x.0, f.x.1)
    } else {
        linear_ticks(f.x.0, f.x.1)
    };
    for v in xt {
        let x = f.px(v);
        let _ = writeln!(
            out,
            r##"<line x1="{x:.1}" y1="{top}" x2="{x:.1}" y2="{bottom}" stroke="#ddd"/><text x="{x:.1}" y="{:.1}" text-anchor="middle" font-size="10">{}</text>"##,
            bottom + 14.0,
            tick_text(v)
        );
    }
    for v in linear_ticks(f.y.0, f.y.1) {
        let y = f.py(v);
        let _ = writeln!(
            out,
            r##"<line x1="{left}" y1="{y:.1}" x2="{right}" y2="{y:.1}" stroke="#eee"/><text x="{:.1}" y="{:.1}" text-anchor="end" font-size="10">{}</text>"##,
            left - 4.0,
            y + 3.0,
            tick_text(v)
        );
    }
    let _ = writeln!(
        out,
        r##"<rect x="{left}" y="{top}" width="{:.1}" height="{:.1}" fill="none" stroke="#333"/>"##,
        right - left,
        bottom - top
    );
    let _ = writeln!(
        out,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="11">{}</text>"#,
        (left + right) / 2.0,
        H - 10.0,
        esc(&c.x_label)
    );
    let _ = writeln!(
        out,
        r#"<text transform="translate({:.1},{:.1}) rotate(-90)" text-anchor="middle" font-size="11">{}</text>"#,
        x0 + 14.0,
        (top + bottom) / 2.0,
        esc(&c.y_label)
    );
}

/// Series `i`: its line, its markers (with tooltips and labels) and its legend entry.
fn draw_series(s: &Series, i: usize, f: &Frame, x0: f64, out: &mut String) {
    let color = PALETTE[i % PALETTE.len()];
    // Past ten series the colours repeat, dashed.
    let dash = if (i / PALETTE.len()) % 2 == 1 {
        r#" stroke-dasharray="6,3""#
    } else {
        ""
    };
    let mut pts = s.points.clone();
    pts.sort_by(|a, b| a.x.total_cmp(&b.x));
    if pts.len() > 1 {
        let path: Vec<String> = pts
            .iter()
            .map(|p| format!("{:.1},{:.1}", f.px(p.x), f.py(p.y)))
            .collect();
        let _ = writeln!(
            out,
            r#"<polyline points="{}" fill="none" stroke="{color}" stroke-width="1.5"{dash}/>"#,
            path.join(" ")
        );
    }
    for (j, p) in pts.iter().enumerate() {
        let (x, y) = (f.px(p.x), f.py(p.y));
        let _ = writeln!(
            out,
            r#"<circle cx="{x:.1}" cy="{y:.1}" r="3" fill="{color}"><title>{}: {} ({}, {:.1})</title></circle>"#,
            esc(&s.name),
            esc(&p.label),
            tick_text(p.x),
            p.y
        );
        if !p.label.is_empty() {
            // Slanted, and alternately above and below the line, so that the labels of
            // neighbouring markers (indexes of similar speed) overlap less.
            let (lx, ly) = (x + 3.0, if j % 2 == 0 { y - 5.0 } else { y + 12.0 });
            let _ = writeln!(
                out,
                r#"<text x="{lx:.1}" y="{ly:.1}" font-size="8" fill="{color}" transform="rotate(-25 {lx:.1} {ly:.1})">{}</text>"#,
                esc(&p.label)
            );
        }
    }
    let ly = MT + 8.0 + 13.0 * i as f64;
    let lx = x0 + W + 4.0;
    let _ = writeln!(
        out,
        r#"<line x1="{lx:.1}" y1="{ly:.1}" x2="{:.1}" y2="{ly:.1}" stroke="{color}" stroke-width="2"{dash}/><text x="{:.1}" y="{:.1}" font-size="9">{}</text>"#,
        lx + 18.0,
        lx + 22.0,
        ly + 3.0,
        esc(&legend_text(&s.name))
    );
}

/// `name`, cut to [`LEGEND_CHARS`] characters.
fn legend_text(name: &str) -> String {
    if name.chars().count() <= LEGEND_CHARS {
        return name.to_string();
    }
    name.chars().take(LEGEND_CHARS - 1).chain(['…']).collect()
}

/// A figure of panels side by side, as an SVG document.
pub fn figure(charts: &[Chart]) -> String {
    let legend_rows = charts.iter().map(|c| c.series.len()).max().unwrap_or(0);
    let height = H.max(MT + 16.0 + 13.0 * legend_rows as f64);
    let width = (W + LEGEND_W) * charts.len().max(1) as f64;
    let mut out = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{width:.0}\" height=\"{height:.0}\" font-family=\"sans-serif\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n"
    );
    for (i, c) in charts.iter().enumerate() {
        panel(c, i as f64 * (W + LEGEND_W), &mut out);
    }
    out + "</svg>\n"
}

#[cfg(test)]
mod tests {
    use super::*;

    fn attr(el: &str, name: &str) -> f64 {
        let key = format!(" {name}=\"");
        let start = el.find(&key).expect(name) + key.len();
        el[start..].split('"').next().unwrap().parse().unwrap()
    }

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(
            linear_ticks(0.0, 100.0),
            vec![0.0, 20.0, 40.0, 60.0, 80.0, 100.0]
        );
        assert_eq!(linear_ticks(0.6, 20.4), vec![5.0, 10.0, 15.0, 20.0]);
        assert_eq!(log_ticks(0.03, 3.0), vec![0.05, 0.1, 0.2, 0.5, 1.0, 2.0]);
        assert_eq!(tick_text(0.05), "0.05");
        assert_eq!(tick_text(20.0), "20");
    }

    #[test]
    fn markers_land_inside_the_frame_in_order() {
        let pt = |x: f64, y: f64| Point {
            x,
            y,
            label: "a<b".into(),
        };
        let c = Chart {
            title: "t & u".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            x_log: true,
            series: vec![
                Series {
                    name: "s1".into(),
                    points: vec![pt(10.0, 50.0), pt(0.1, 90.0), pt(1.0, 70.0)],
                },
                Series {
                    name: "s2".into(),
                    points: vec![pt(3.0, 12.5)],
                },
            ],
        };
        let svg = figure(&[c]);
        assert!(svg.contains("t &amp; u") && svg.contains("a&lt;b") && !svg.contains("a<b"));
        assert_eq!(
            svg.matches("<polyline").count(),
            1,
            "a one-point series has no line"
        );
        let circles: Vec<(f64, f64)> = svg
            .lines()
            .filter(|l| l.starts_with("<circle"))
            .map(|l| (attr(l, "cx"), attr(l, "cy")))
            .collect();
        assert_eq!(circles.len(), 4);
        for &(x, y) in &circles {
            assert!(
                (ML..=W - MR).contains(&x) && (MT..=H - MB).contains(&y),
                "{x},{y}"
            );
        }
        // Sorted by x: 0.1 (R 90, highest) first, then 1, then 10; on a log axis 1 is halfway.
        let (a, b, c) = (circles[0], circles[1], circles[2]);
        assert!(a.0 < b.0 && b.0 < c.0 && a.1 < b.1 && b.1 < c.1);
        assert!(((b.0 - a.0) - (c.0 - b.0)).abs() < 0.2, "{circles:?}");
    }

    #[test]
    fn long_legend_entries_are_cut() {
        assert_eq!(legend_text("gem"), "gem");
        let long = "x".repeat(80);
        let cut = legend_text(&long);
        assert_eq!(cut.chars().count(), LEGEND_CHARS);
        assert!(cut.ends_with('…'));
    }

    #[test]
    fn an_empty_chart_says_so() {
        let c = Chart {
            title: "e".into(),
            x_label: String::new(),
            y_label: String::new(),
            x_log: false,
            series: vec![],
        };
        assert!(figure(&[c]).contains("no rows to draw"));
    }
}
