//! The line charts of the reports (success curves, calibration): one frame for all of them,
//! drawn into a temporary PNG and renamed into place, so a failed drawing leaves no file.

use crate::error::{Error, Result};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use std::ops::Range;
use std::path::Path;

/// The chart the drawing closure fills: f64 x, y in [0, 1].
pub type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// What a chart looks like around its series.
pub struct Frame<'a> {
    pub size: (u32, u32),
    pub caption: &'a str,
    pub caption_font: u32,
    pub x: Range<f64>,
    pub x_desc: &'a str,
    pub y_desc: &'a str,
}

/// Draw a chart with y in [0, 1] and a legend into `path`; `series` draws the lines.
pub fn unit_chart(
    path: &Path,
    frame: &Frame,
    series: impl FnOnce(&mut Chart) -> std::result::Result<(), String>,
) -> Result<()> {
    let err = |e: String| Error::Image {
        path: path.to_path_buf(),
        message: e,
    };
    let tmp = path.with_extension("tmp.png");
    {
        let root = BitMapBackend::new(&tmp, frame.size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(frame.caption, ("sans-serif", frame.caption_font))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(frame.x.clone(), 0f64..1f64)
            .map_err(|e| err(e.to_string()))?;
        // every x of these charts is a count (iterations, timesteps): integer tick labels
        chart
            .configure_mesh()
            .x_label_formatter(&|x| format!("{}", x.round() as i64))
            .x_desc(frame.x_desc)
            .y_desc(frame.y_desc)
            .draw()
            .map_err(|e| err(e.to_string()))?;
        series(&mut chart).map_err(err)?;
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(e.to_string()))?;
        root.present().map_err(|e| err(e.to_string()))?;
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// A labelled line (x, y) in the legend.
pub fn line(
    chart: &mut Chart,
    pts: impl IntoIterator<Item = (f64, f64)>,
    colour: RGBAColor,
    label: String,
) -> std::result::Result<(), String> {
    chart
        .draw_series(LineSeries::new(pts, colour.stroke_width(2)))
        .map_err(|e| e.to_string())?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
    Ok(())
}

/// A labelled line (x, y) over a shaded band [lo, hi]: points are (x, y, lo, hi).
pub fn band_line(
    chart: &mut Chart,
    pts: &[(f64, f64, f64, f64)],
    colour: RGBAColor,
    label: String,
) -> std::result::Result<(), String> {
    let mut band: Vec<(f64, f64)> = pts.iter().map(|p| (p.0, p.3)).collect();
    band.extend(pts.iter().rev().map(|p| (p.0, p.2)));
    chart
        .draw_series(std::iter::once(Polygon::new(
            band,
            colour.mix(0.15).filled(),
        )))
        .map_err(|e| e.to_string())?;
    line(chart, pts.iter().map(|p| (p.0, p.1)), colour, label)
}
