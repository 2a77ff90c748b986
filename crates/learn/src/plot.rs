//! Minimal SVG charts for the reproduction's figures (learning curves, overlaid histograms):
//! pure string building, so a figure is a file any browser opens and a test can read.

use std::fmt::Write;

/// One named series of points.
pub struct Series<'a> {
    pub name: &'a str,
    pub points: Vec<(f64, f64)>,
    /// Palette slot: give a model the same slot in every figure and it keeps its colour.
    pub colour: usize,
}

const W: f64 = 640.0;
const H: f64 = 400.0;
const PAD: f64 = 56.0;
const COLOURS: [&str; 6] = [
    "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b",
];

fn bounds(series: &[Series<'_>]) -> (f64, f64, f64, f64) {
    let mut b = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for (x, y) in series
        .iter()
        .flat_map(|s| s.points.iter())
        .filter(|(x, y)| x.is_finite() && y.is_finite())
    {
        b = (b.0.min(*x), b.1.max(*x), b.2.min(*y), b.3.max(*y));
    }
    if !b.0.is_finite() {
        return (0.0, 1.0, 0.0, 1.0);
    }
    let widen = |lo: f64, hi: f64| {
        if hi > lo {
            (lo, hi)
        } else {
            (lo - 0.5, hi + 0.5)
        }
    };
    let ((x0, x1), (y0, y1)) = (widen(b.0, b.1), widen(b.2, b.3));
    (x0, x1, y0, y1)
}

/// A line chart of `series` with axis labels and a legend.
pub fn lines(title: &str, x_label: &str, y_label: &str, series: &[Series<'_>]) -> String {
    chart(title, x_label, y_label, series, false)
}

/// Step outlines of histograms sharing bins: each series holds (left edge, density) points plus a
/// final (right edge, 0).
pub fn steps(title: &str, x_label: &str, y_label: &str, series: &[Series<'_>]) -> String {
    chart(title, x_label, y_label, series, true)
}

fn chart(title: &str, x_label: &str, y_label: &str, series: &[Series<'_>], step: bool) -> String {
    let (x0, x1, y0, y1) = bounds(series);
    let axes = Axes {
        x0,
        x1,
        y0: if step { 0.0 } else { y0 },
        y1,
    };
    let mut s = String::new();
    frame(&mut s, &axes, title, (x_label, y_label));
    for (i, ser) in series.iter().enumerate() {
        line(&mut s, &axes, i, ser, step);
    }
    s.push_str("</svg>\n");
    s
}

/// The data ranges the plot area spans.
struct Axes {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
}

impl Axes {
    fn sx(&self, x: f64) -> f64 {
        PAD + (x - self.x0) / (self.x1 - self.x0) * (W - 2.0 * PAD)
    }

    fn sy(&self, y: f64) -> f64 {
        H - PAD - (y - self.y0) / (self.y1 - self.y0) * (H - 2.0 * PAD)
    }
}

/// The SVG's opening, the title, both axes with five ticks each, and the axis labels.
fn frame(s: &mut String, axes: &Axes, title: &str, (x_label, y_label): (&str, &str)) {
    let Axes { x0, x1, y0, y1 } = *axes;
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12">"#
    );
    let _ = write!(
        s,
        r#"<rect width="{W}" height="{H}" fill="white"/><text x="{}" y="20" text-anchor="middle" font-size="14">{}</text>"#,
        W / 2.0,
        escape(title)
    );
    let _ = write!(
        s,
        r#"<line x1="{PAD}" y1="{}" x2="{}" y2="{}" stroke="black"/><line x1="{PAD}" y1="{PAD}" x2="{PAD}" y2="{}" stroke="black"/>"#,
        H - PAD,
        W - PAD,
        H - PAD,
        H - PAD
    );
    for k in 0..=4 {
        let (fx, fy) = (
            x0 + (x1 - x0) * k as f64 / 4.0,
            y0 + (y1 - y0) * k as f64 / 4.0,
        );
        let _ = write!(
            s,
            r#"<text x="{:.1}" y="{}" text-anchor="middle">{}</text>"#,
            axes.sx(fx),
            H - PAD + 16.0,
            tick(fx)
        );
        let _ = write!(
            s,
            r#"<text x="{}" y="{:.1}" text-anchor="end">{}</text>"#,
            PAD - 4.0,
            axes.sy(fy) + 4.0,
            tick(fy)
        );
    }
    let _ = write!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
        W / 2.0,
        H - 16.0,
        escape(x_label)
    );
    let _ = write!(
        s,
        r#"<text x="16" y="{}" text-anchor="middle" transform="rotate(-90 16 {})">{}</text>"#,
        H / 2.0,
        H / 2.0,
        escape(y_label)
    );
}

/// Series `i`'s path (straight segments, or steps) and its legend entry.
fn line(s: &mut String, axes: &Axes, i: usize, ser: &Series<'_>, step: bool) {
    let colour = COLOURS[ser.colour % COLOURS.len()];
    let mut d = String::new();
    let mut last_y = None;
    for (k, &(x, y)) in ser
        .points
        .iter()
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .enumerate()
    {
        let cmd = if k == 0 { 'M' } else { 'L' };
        if step && let Some(ly) = last_y {
            let _ = write!(d, "L{:.1},{:.1} ", axes.sx(x), axes.sy(ly));
        }
        let _ = write!(d, "{cmd}{:.1},{:.1} ", axes.sx(x), axes.sy(y));
        last_y = Some(y);
    }
    let _ = write!(
        s,
        r#"<path d="{}" fill="none" stroke="{colour}" stroke-width="1.5"/>"#,
        d.trim_end()
    );
    let _ = write!(
        s,
        r#"<rect x="{}" y="{}" width="12" height="3" fill="{colour}"/><text x="{}" y="{}">{}</text>"#,
        W - PAD - 110.0,
        PAD + 16.0 * i as f64,
        W - PAD - 94.0,
        PAD + 16.0 * i as f64 + 5.0,
        escape(ser.name)
    );
}

fn tick(v: f64) -> String {
    if v.abs() >= 1000.0 {
        format!("{v:.0}")
    } else if v.abs() >= 10.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

fn escape(t: &str) -> String {
    t.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chart_is_well_formed_svg_with_every_series() {
        let s = lines(
            "t <1>",
            "x",
            "y",
            &[
                Series {
                    name: "a",
                    points: vec![(0.0, 1.0), (1.0, 2.0)],
                    colour: 0,
                },
                Series {
                    name: "b&c",
                    points: vec![(0.0, 0.0)],
                    colour: 7,
                },
            ],
        );
        assert!(s.starts_with("<svg") && s.trim_end().ends_with("</svg>"));
        assert_eq!(s.matches("<path").count(), 2);
        // Slots past the palette wrap around.
        assert!(s.contains(COLOURS[0]) && s.contains(COLOURS[7 % COLOURS.len()]));
        assert!(s.contains("t &lt;1&gt;") && s.contains("b&amp;c"));
        // The first point maps to the left axis, the last to the right end.
        assert!(s.contains(&format!("M{PAD:.1},")));
    }
}
