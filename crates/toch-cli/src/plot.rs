//! Per-frame line plots with text (PNG): stacked panels, each with a title, axis labels,
//! tick values and a legend, drawn with plotters in the embedded DejaVu Sans
//! (`fixtures/fonts/`, Bitstream Vera licence) and encoded with `png`.

use std::path::Path;

use anyhow::{Context, Result, anyhow};
use plotters::prelude::*;
use plotters::style::FontStyle;

/// The font every plot's text is drawn in.
const FONT: &[u8] = include_bytes!("../../../fixtures/fonts/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";

/// One line of a panel. Values that are not finite are gaps (e.g. frames where a metric
/// is undefined), not zeros.
pub struct Series {
    /// Legend entry.
    pub label: String,
    /// RGB colour.
    pub colour: [u8; 3],
    /// Line width in pixels (draw the reference wider, on top).
    pub width: u32,
    /// One value per frame.
    pub values: Vec<f64>,
}

/// One panel: a title, the y axis's label and its lines, drawn in order (the last on top).
pub struct Panel {
    /// Panel title.
    pub title: String,
    /// Label of the y axis, with its unit.
    pub y_label: String,
    /// The lines.
    pub series: Vec<Series>,
}

/// Writes panels stacked vertically into a PNG of `width` × (`panel_height` × panels)
/// pixels, under a figure title, with frames on the x axes.
pub fn write_png(
    path: &Path,
    title: &str,
    panels: &[Panel],
    width: u32,
    panel_height: u32,
) -> Result<()> {
    // Registering the same bytes again is harmless; plotters keeps the first.
    let _ = plotters::style::register_font(FAMILY, FontStyle::Normal, FONT);
    let height = panel_height * panels.len().max(1) as u32 + 40;
    let mut pixels = vec![255u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_error)?;
        let (head, body) = root.split_vertically(40);
        head.titled(title, (FAMILY, 22)).map_err(plot_error)?;
        for (panel, area) in panels
            .iter()
            .zip(body.split_evenly((panels.len().max(1), 1)))
        {
            draw_panel(&area, panel)?;
        }
        root.present().map_err(plot_error)?;
    }
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().context("png header")?;
        w.write_image_data(&pixels).context("png data")?;
    }
    toch_formats::write_atomic(path, &bytes)?;
    Ok(())
}

fn plot_error<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing the plot: {e:?}")
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    panel: &Panel,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let frames = panel
        .series
        .iter()
        .map(|s| s.values.len())
        .max()
        .unwrap_or(0)
        .max(2);
    let finite = || {
        panel
            .series
            .iter()
            .flat_map(|s| s.values.iter().copied())
            .filter(|v| v.is_finite())
    };
    let lo = finite().fold(f64::INFINITY, f64::min);
    let hi = finite().fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if lo.is_finite() {
        (lo.min(0.0), hi)
    } else {
        (0.0, 1.0)
    };
    let hi = if hi - lo < 1e-9 {
        lo + 1.0
    } else {
        hi + 0.05 * (hi - lo)
    };
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, (FAMILY, 16))
        .margin(8)
        .x_label_area_size(34)
        .y_label_area_size(56)
        .build_cartesian_2d(0f64..(frames - 1) as f64, lo..hi)
        .map_err(plot_error)?;
    let y_digits = if hi - lo >= 10.0 { 0 } else { 1 };
    chart
        .configure_mesh()
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| format!("{y:.y_digits$}"))
        .x_desc("frame")
        .y_desc(panel.y_label.as_str())
        .label_style((FAMILY, 12))
        .axis_desc_style((FAMILY, 13))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(plot_error)?;
    for s in &panel.series {
        let [r, g, b] = s.colour;
        let style = ShapeStyle::from(&RGBColor(r, g, b)).stroke_width(s.width);
        // Runs of finite values, each its own line: undefined frames stay gaps.
        let mut runs: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
        for (f, v) in s.values.iter().enumerate() {
            if v.is_finite() {
                runs.last_mut()
                    .expect("one run at least")
                    .push((f as f64, *v));
            } else if !runs.last().expect("one run at least").is_empty() {
                runs.push(Vec::new());
            }
        }
        let mut first = true;
        for run in runs.into_iter().filter(|r| !r.is_empty()) {
            let drawn = chart
                .draw_series(LineSeries::new(run, style))
                .map_err(plot_error)?;
            if std::mem::take(&mut first) {
                drawn
                    .label(s.label.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], style));
            }
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font((FAMILY, 12))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(160, 160, 160))
        .draw()
        .map_err(plot_error)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plot_has_its_text_its_lines_and_its_gaps() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.png");
        let mut gappy: Vec<f64> = (0..50).map(|f| 10.0 + f as f64).collect();
        for v in &mut gappy[20..30] {
            *v = f64::NAN;
        }
        let panel = |series| Panel {
            title: "a title".into(),
            y_label: "value [mm]".into(),
            series,
        };
        let blue = [30, 90, 220];
        write_png(
            &path,
            "figure",
            &[
                panel(vec![Series {
                    label: "blue".into(),
                    colour: blue,
                    width: 2,
                    values: gappy,
                }]),
                panel(vec![]),
            ],
            400,
            200,
        )
        .unwrap();
        let decoder =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (400, 440));
        let px = |x: u32, y: u32| {
            let o = ((y * info.width + x) * 3) as usize;
            [buf[o], buf[o + 1], buf[o + 2]]
        };
        // The figure title is drawn: dark pixels in the top band.
        assert!((0..400).any(|x| (0..40).any(|y| px(x, y).iter().all(|c| *c < 100))));
        // The line is drawn in its colour, and the gap leaves columns without it.
        let has_blue = |x: u32| (40..240).any(|y| px(x, y) == blue);
        let columns: Vec<bool> = (0..400).map(has_blue).collect();
        assert!(columns.iter().filter(|b| **b).count() > 100);
        let first = columns.iter().position(|b| *b).unwrap();
        let last = columns.iter().rposition(|b| *b).unwrap();
        assert!(
            (first..last).any(|x| !columns[x] && !columns[x + 1]),
            "no gap in the line"
        );
    }
}
