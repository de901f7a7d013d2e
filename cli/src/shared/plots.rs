//! Plots for the reports (plotters), with the shipped DejaVu Sans font (Bitstream Vera licence,
//! `assets/fonts/`) so labels look the same on every machine, and PNGs encoded with `image`.

use anyhow::{Result, anyhow};
use plotters::prelude::*;
use std::path::Path;
use voxel_grid::files::write_atomically;

const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

pub fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The font is compiled in and known to parse; a failure would only lose the labels.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// One point of a scatter plot with its label.
pub struct LabelledPoint {
    pub x: f64,
    pub y: f64,
    pub label: String,
    /// Index into `series` names and a small palette.
    pub series: usize,
}

fn palette(i: usize) -> RGBColor {
    const COLOURS: [RGBColor; 10] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
    ];
    COLOURS[i % COLOURS.len()]
}

/// The label of a log axis's key point: decades and their 2× and 5× only (`0.05`, `0.1`, `2e-4`),
/// blank for the minor ticks between them, so labels never run into each other.
fn log_tick_label(v: f64) -> String {
    if !(v.is_finite() && v > 0.0) {
        return String::new();
    }
    let decade = v.log10().floor();
    let mantissa = v / 10f64.powf(decade);
    let Some(m) = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .find(|m| (mantissa - m).abs() < 1e-6 * m)
    else {
        return String::new();
    };
    let value = m * 10f64.powf(decade);
    if (1e-3..1e4).contains(&value) {
        let digits = (-(value.log10().floor()) as i32).max(0) as usize;
        format!("{value:.digits$}")
    } else {
        format!("{value:.0e}")
    }
}

/// Draws labelled points on log–log axes into any backend.
fn draw_loglog<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[String],
    points: &[LabelledPoint],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("drawing the plot failed: {e}");
    root.fill(&WHITE).map_err(err)?;
    let range = |v: Vec<f64>| {
        let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = v.iter().copied().fold(0.0f64, f64::max);
        (lo / 2.0)..(hi * 2.0)
    };
    let xs = range(points.iter().map(|p| p.x).collect());
    let ys = range(points.iter().map(|p| p.y).collect());
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(80)
        .build_cartesian_2d(xs.log_scale(), ys.log_scale())
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .x_label_formatter(&|v| log_tick_label(*v))
        .y_label_formatter(&|v| log_tick_label(*v))
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 16))
        .draw()
        .map_err(err)?;
    for (i, name) in series.iter().enumerate() {
        let colour = palette(i);
        chart
            .draw_series(
                points
                    .iter()
                    .filter(|p| p.series == i)
                    .map(|p| Circle::new((p.x, p.y), 5, colour.filled())),
            )
            .map_err(err)?
            .label(name.clone())
            .legend(move |(x, y)| Circle::new((x, y), 5, colour.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .position(SeriesLabelPosition::MiddleRight)
        .draw()
        .map_err(err)?;
    for p in points {
        chart
            .draw_series(std::iter::once(Text::new(
                p.label.clone(),
                (p.x, p.y),
                ("sans-serif", 12).into_font().color(&BLACK),
            )))
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// Writes a log–log scatter of labelled points as PNG and SVG (atomically).
pub fn loglog_scatter(
    png: &Path,
    svg: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[String],
    points: &[LabelledPoint],
) -> Result<()> {
    register_font();
    let (w, h) = (960u32, 640u32);
    let mut buffer = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        draw_loglog(root, title, x_label, y_label, series, points)?;
    }
    write_png(png, w, h, buffer)?;
    let mut text = String::new();
    {
        let root = SVGBackend::with_string(&mut text, (w, h)).into_drawing_area();
        draw_loglog(root, title, x_label, y_label, series, points)?;
    }
    write_atomically(svg, |f| std::io::Write::write_all(f, text.as_bytes()))?;
    Ok(())
}

/// One panel of a scatter plot: points with a colour value in [0, 1].
pub struct Panel {
    pub title: String,
    pub points: Vec<(f64, f64, f64)>,
}

/// A colour for `v` in [0, 1] around the hue circle (angles wrap).
fn hue(v: f64) -> RGBColor {
    let h = (v.rem_euclid(1.0)) * 6.0;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    let c = |v: f64| (40.0 + 200.0 * v) as u8;
    RGBColor(c(r), c(g), c(b))
}

fn draw_panels<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    panels: &[Panel],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("drawing the plot failed: {e}");
    root.fill(&WHITE).map_err(err)?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(err)?;
    let areas = root.split_evenly((1, panels.len().max(1)));
    for (area, panel) in areas.into_iter().zip(panels) {
        let bound = |f: fn(&(f64, f64, f64)) -> f64| {
            let v: Vec<f64> = panel.points.iter().map(f).collect();
            let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let pad = 0.05 * (hi - lo).max(1e-9);
            (lo - pad)..(hi + pad)
        };
        let mut chart = ChartBuilder::on(&area)
            .caption(&panel.title, ("sans-serif", 16))
            .margin(8)
            .build_cartesian_2d(bound(|p| p.0), bound(|p| p.1))
            .map_err(err)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(0)
            .y_labels(0)
            .draw()
            .map_err(err)?;
        chart
            .draw_series(
                panel
                    .points
                    .iter()
                    .map(|&(x, y, c)| Circle::new((x, y), 3, hue(c).filled())),
            )
            .map_err(err)?;
    }
    Ok(())
}

/// Writes side-by-side scatter panels (points coloured by a cyclic value) as a PNG.
pub fn panels_png(path: &Path, title: &str, panels: &[Panel]) -> Result<()> {
    register_font();
    let (w, h) = (360 * panels.len().max(1) as u32, 400u32);
    let mut buffer = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        draw_panels(root, title, panels)?;
    }
    write_png(path, w, h, buffer)
}

fn write_png(path: &Path, w: u32, h: u32, buffer: Vec<u8>) -> Result<()> {
    let img = image::RgbImage::from_raw(w, h, buffer).expect("w·h·3 bytes");
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png)?;
    write_atomically(path, |f| std::io::Write::write_all(f, bytes.get_ref()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::log_tick_label;

    #[test]
    fn log_ticks_label_decades_and_their_doubles_and_fives_only() {
        assert_eq!(log_tick_label(0.05), "0.05");
        assert_eq!(log_tick_label(0.1), "0.1");
        assert_eq!(log_tick_label(0.2), "0.2");
        assert_eq!(log_tick_label(1.0), "1");
        assert_eq!(log_tick_label(5000.0), "5000");
        assert_eq!(log_tick_label(2e-4), "2e-4");
        assert_eq!(log_tick_label(1e6), "1e6");
        for minor in [0.06, 0.07, 0.08, 0.09, 0.3, 3.0, 0.0, -1.0, f64::NAN] {
            assert_eq!(log_tick_label(minor), "", "{minor}");
        }
    }
}
