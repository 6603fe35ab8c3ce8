//! PNG line charts of a run (coverage, transform error, sweep times) with `plotters`.
//!
//! Charts are drawn into an RGB buffer and encoded with the `image` crate, so no system font
//! or graphics library is needed: the labels use a bundled DejaVu Sans Mono, registered once
//! per process.

use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

/// The font the charts use.
static FONT: &[u8] = include_bytes!("../assets/DejaVuSansMono.ttf");
const FAMILY: &str = "sans-serif";

/// A chart could not be drawn or written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlotError {
    /// Drawing failed.
    #[error("drawing `{path}`: {message}")]
    Draw {
        /// The chart's file.
        path: String,
        /// What plotters said.
        message: String,
    },
    /// Writing the file failed.
    #[error("writing `{path}`: {source}")]
    Write {
        /// The chart's file.
        path: String,
        /// The encoder's error.
        source: image::ImageError,
    },
}

/// One named line.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Legend text.
    pub name: String,
    /// Points `(x, y)`, in x order.
    pub points: Vec<(f64, f64)>,
}

/// What a chart shows.
#[derive(Clone, Debug, PartialEq)]
pub struct Chart<'a> {
    /// Title.
    pub title: &'a str,
    /// Label of the x axis.
    pub x_label: &'a str,
    /// Label of the y axis.
    pub y_label: &'a str,
    /// Range of y; `None` fits the data (from 0).
    pub y_range: Option<(f64, f64)>,
    /// Draw y on a log scale (values at or below 0 are dropped).
    pub log_y: bool,
}

fn register_font() {
    static DONE: OnceLock<()> = OnceLock::new();
    DONE.get_or_init(|| {
        if plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_err() {
            tracing::warn!("the bundled font could not be loaded; charts may lack labels");
        }
    });
}

/// Colours of the lines, cycled.
const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// The colour of line `i`.
pub fn colour(i: usize) -> (u8, u8, u8) {
    let c = PALETTE[i % PALETTE.len()];
    (c.0, c.1, c.2)
}

/// Draws `series` as lines into a `width` x `height` PNG at `path`.
pub fn line_chart(
    path: &Path,
    chart: &Chart<'_>,
    series: &[Series],
    (width, height): (u32, u32),
) -> Result<(), PlotError> {
    register_font();
    let name = path.display().to_string();
    let draw_err = |e: &dyn std::fmt::Display| PlotError::Draw {
        path: name.clone(),
        message: e.to_string(),
    };
    let mut buffer = vec![0u8; width as usize * height as usize * 3];
    let points = |s: &Series| -> Vec<(f64, f64)> {
        s.points
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite() && (!chart.log_y || *y > 0.0))
            .collect()
    };
    let all: Vec<(f64, f64)> = series.iter().flat_map(points).collect();
    let x_max = all.iter().map(|p| p.0).fold(0.0f64, f64::max).max(1e-9);
    let x_min = all.iter().map(|p| p.0).fold(x_max, f64::min).min(0.0);
    let (y_min, y_max) = chart.y_range.unwrap_or_else(|| {
        let hi = all.iter().map(|p| p.1).fold(0.0f64, f64::max);
        let lo = if chart.log_y {
            all.iter().map(|p| p.1).fold(hi, f64::min)
        } else {
            0.0
        };
        (lo, if hi > lo { hi * 1.05 } else { lo + 1.0 })
    });
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_err(&e))?;
        let mut builder = ChartBuilder::on(&root);
        builder
            .caption(chart.title, (FAMILY, 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60);
        let legend = |i: usize, name: String| {
            let c = PALETTE[i % PALETTE.len()];
            (name, c)
        };
        macro_rules! draw_lines {
            ($ctx:expr) => {{
                let mut ctx = $ctx;
                ctx.configure_mesh()
                    .x_desc(chart.x_label)
                    .y_desc(chart.y_label)
                    .y_label_formatter(&|v: &f64| tick(*v))
                    .label_style((FAMILY, 14))
                    .draw()
                    .map_err(|e| draw_err(&e))?;
                for (i, s) in series.iter().enumerate() {
                    let (label, c) = legend(i, s.name.clone());
                    ctx.draw_series(LineSeries::new(points(s), c.stroke_width(2)))
                        .map_err(|e| draw_err(&e))?
                        .label(label)
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                        });
                }
                if !series.is_empty() {
                    ctx.configure_series_labels()
                        .background_style(WHITE.mix(0.85))
                        .border_style(BLACK)
                        .label_font((FAMILY, 13))
                        .draw()
                        .map_err(|e| draw_err(&e))?;
                }
            }};
        }
        if chart.log_y {
            let ctx = builder
                .build_cartesian_2d(x_min..x_max, (y_min.max(1e-6)..y_max.max(2e-6)).log_scale())
                .map_err(|e| draw_err(&e))?;
            draw_lines!(ctx);
        } else {
            let ctx = builder
                .build_cartesian_2d(x_min..x_max, y_min..y_max)
                .map_err(|e| draw_err(&e))?;
            draw_lines!(ctx);
        }
        root.present().map_err(|e| draw_err(&e))?;
    }
    image::save_buffer(path, &buffer, width, height, image::ColorType::Rgb8).map_err(|source| {
        PlotError::Write {
            path: path.display().to_string(),
            source,
        }
    })
}

/// A tick label: at most four decimals, trailing zeros dropped (a log axis's 0.6 is
/// 0.6000000000000001 in floating point, which the default label prints in full).
fn tick(v: f64) -> String {
    let s = format!("{v:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s.is_empty() || s == "-" || s == "-0" {
        "0".to_string()
    } else {
        s.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_labels_are_short() {
        assert_eq!(tick(0.6000000000000001), "0.6");
        assert_eq!(tick(0.01), "0.01");
        assert_eq!(tick(100.0), "100");
        assert_eq!(tick(0.0), "0");
        assert_eq!(tick(-0.00001), "0");
        assert_eq!(tick(2.5), "2.5");
    }

    #[test]
    fn a_chart_is_a_png_with_the_lines_drawn() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.png");
        let series = vec![
            Series {
                name: "a".into(),
                points: (0..50)
                    .map(|i| (f64::from(i), f64::from(i) / 50.0))
                    .collect(),
            },
            Series {
                name: "b".into(),
                points: vec![(0.0, 0.5), (49.0, f64::NAN), (49.0, 0.5)],
            },
        ];
        let chart = Chart {
            title: "coverage",
            x_label: "time (s)",
            y_label: "share",
            y_range: Some((0.0, 1.0)),
            log_y: false,
        };
        line_chart(&path, &chart, &series, (400, 300)).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (400, 300));
        let (r, g, b) = colour(0);
        let blue = img.pixels().filter(|p| p.0 == [r, g, b]).count();
        assert!(blue > 100, "line pixels: {blue}");
        // Labels were drawn: there is dark text beyond the axes.
        let dark = img.pixels().filter(|p| p.0.iter().all(|&v| v < 80)).count();
        assert!(dark > 200, "dark pixels: {dark}");
        // A log chart of the same data works too.
        let log = Chart {
            log_y: true,
            y_range: None,
            ..chart
        };
        line_chart(&dir.path().join("l.png"), &log, &series, (400, 300)).unwrap();
    }
}
