//! The review's plots (plotters), each drawn twice: PNG for the page, SVG to zoom.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::{Error, Result};

/// Where Debian's DejaVu fonts are (package fonts-dejavu-core, which setup installs).
const FONT_PATHS: &[&str] = &["/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf", "/usr/share/fonts/dejavu/DejaVuSans.ttf", "/usr/share/fonts/TTF/DejaVuSans.ttf"];
pub const FONT: &str = "sans-serif";
const SIZE: (u32, u32) = (900, 360);

/// Registers the labels' font once; the error names the places looked at.
pub fn ensure_font() -> Result<()> {
    static FONT_LOADED: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    FONT_LOADED
        .get_or_init(|| {
            let env = std::env::var("RIG_FONT").ok();
            let candidates: Vec<String> = env.into_iter().chain(FONT_PATHS.iter().map(|s| s.to_string())).collect();
            for p in &candidates {
                if let Ok(bytes) = std::fs::read(p) {
                    let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                    return plotters::style::register_font(FONT, FontStyle::Normal, bytes).map_err(|_| format!("{p}: not a font"));
                }
            }
            Err(format!("no font for the plots' labels: tried {} (Debian: fonts-dejavu-core; or set RIG_FONT)", candidates.join(", ")))
        })
        .clone()
        .map_err(Error::Render)
}

#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub color: RGBColor,
    pub points: Vec<(f64, f64)>,
    /// Drawn as separate dots rather than a line.
    pub dots: bool,
}

#[derive(Debug, Clone)]
pub struct Marker {
    pub label: String,
    pub at: (f64, f64),
    pub color: RGBColor,
}

#[derive(Debug, Clone)]
pub struct Chart {
    pub file_stem: String,
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    pub markers: Vec<Marker>,
    /// Same scale on both axes (the top-down track).
    pub equal_axes: bool,
    /// Names for integer y values (the agent's stages).
    pub y_names: Option<Vec<(i32, String)>>,
    /// Spans of x shaded behind the series (the faults' windows on time plots):
    /// (from, to, label).
    pub bands: Vec<(f64, f64, String)>,
}

/// The shade of a fault's window.
const BAND: RGBColor = RGBColor(255, 170, 60);

fn bounds(chart: &Chart) -> ((f64, f64), (f64, f64)) {
    let points = chart.series.iter().flat_map(|s| s.points.iter()).chain(chart.markers.iter().map(|m| &m.at)).filter(|(x, y)| x.is_finite() && y.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in points {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !x0.is_finite() {
        return ((0.0, 1.0), (0.0, 1.0));
    }
    if let Some(names) = &chart.y_names {
        let lo = names.iter().map(|(v, _)| *v).min().unwrap_or(0) as f64;
        let hi = names.iter().map(|(v, _)| *v).max().unwrap_or(1) as f64;
        return ((x0, x1.max(x0 + 1e-3)), (lo - 0.5, hi + 0.5));
    }
    let pad = |a: f64, b: f64| {
        let span = (b - a).max(1e-3);
        (a - span * 0.05, b + span * 0.05)
    };
    let (mut xr, mut yr) = (pad(x0, x1), pad(y0, y1));
    if chart.equal_axes {
        // Equal metres per pixel on both axes.
        let (w, h) = (SIZE.0 as f64 - 120.0, SIZE.1 as f64 - 90.0);
        let scale = ((xr.1 - xr.0) / w).max((yr.1 - yr.0) / h);
        let (cx, cy) = ((xr.0 + xr.1) / 2.0, (yr.0 + yr.1) / 2.0);
        xr = (cx - scale * w / 2.0, cx + scale * w / 2.0);
        yr = (cy - scale * h / 2.0, cy + scale * h / 2.0);
    }
    (xr, yr)
}

fn draw<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, chart: &Chart) -> std::result::Result<(), String> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(err)?;
    let ((x0, x1), (y0, y1)) = bounds(chart);
    let mut ctx = ChartBuilder::on(&root)
        .caption(&chart.title, (FONT, 18))
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(if chart.y_names.is_some() { 110 } else { 60 })
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(err)?;
    let names = chart.y_names.clone();
    let y_fmt = move |v: &f64| match &names {
        Some(n) => n.iter().find(|(k, _)| (*k as f64 - v).abs() < 1e-6).map_or(String::new(), |(_, s)| s.clone()),
        None => format!("{v:.1}"),
    };
    let mut mesh = ctx.configure_mesh();
    mesh.x_desc(&chart.x_label).y_desc(&chart.y_label).label_style((FONT, 12)).y_label_formatter(&y_fmt);
    if let Some(n) = &chart.y_names {
        mesh.y_labels(n.len() + 1);
    }
    mesh.draw().map_err(err)?;
    for (i, (from, to, label)) in chart.bands.iter().enumerate() {
        let (a, b) = (from.max(x0), to.min(x1));
        if b <= a {
            continue;
        }
        let shade = BAND.mix(0.18 + 0.07 * (i % 3) as f64);
        let drawn = ctx.draw_series(std::iter::once(Rectangle::new([(a, y0), (b, y1)], shade.filled()))).map_err(err)?;
        // One legend entry for all the windows.
        if i == 0 {
            drawn.label(if chart.bands.len() == 1 { label.clone() } else { format!("faults ({})", chart.bands.len()) }).legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], BAND.mix(0.4).filled()));
        }
    }
    for s in &chart.series {
        let color = s.color;
        if s.dots {
            ctx.draw_series(s.points.iter().map(|&p| Circle::new(p, 2, color.filled()))).map_err(err)?.label(&s.name).legend(move |(x, y)| Circle::new((x + 10, y), 3, color.filled()));
        } else {
            ctx.draw_series(LineSeries::new(s.points.iter().copied(), color.stroke_width(2))).map_err(err)?.label(&s.name).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        }
    }
    for m in &chart.markers {
        let color = m.color;
        ctx.draw_series(std::iter::once(Cross::new(m.at, 8, color.stroke_width(3)))).map_err(err)?.label(&m.label).legend(move |(x, y)| Cross::new((x + 10, y), 5, color.stroke_width(2)));
    }
    ctx.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).label_font((FONT, 12)).position(SeriesLabelPosition::UpperRight).draw().map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// Draws the chart as `DIR/STEM.png` and `DIR/STEM.svg`; returns both paths.
pub fn render(chart: &Chart, dir: &Path) -> Result<(PathBuf, PathBuf)> {
    ensure_font()?;
    let png = dir.join(format!("{}.png", chart.file_stem));
    let svg = dir.join(format!("{}.svg", chart.file_stem));
    draw(BitMapBackend::new(&png, SIZE).into_drawing_area(), chart).map_err(|e| Error::Render(format!("{}: {e}", png.display())))?;
    draw(SVGBackend::new(&svg, SIZE).into_drawing_area(), chart).map_err(|e| Error::Render(format!("{}: {e}", svg.display())))?;
    Ok((png, svg))
}
