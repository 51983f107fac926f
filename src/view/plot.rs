//! Charts: lines over time (a retargeted hand's joints, an object's displacement in a trial) and
//! horizontal bars (success per object), drawn by `plotters` into an RGB buffer and captioned in
//! the bundled font, so they look the same on a headless machine without system fonts.

use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::{Error, Result};
use crate::io::Image8;

/// The family name the bundled font is registered under.
const FAMILY: &str = "sans-serif";

fn register_font() {
    static REGISTER: Once = Once::new();
    REGISTER.call_once(|| {
        // A failure leaves charts without text, which plotters then reports as an error.
        let _ = plotters::style::register_font(FAMILY, FontStyle::Normal, super::text::FONT_BYTES);
    });
}

fn chart_error(e: impl std::fmt::Display) -> Error {
    Error::InvalidValue { what: "chart".into(), problem: e.to_string() }
}

/// One line of a [`line_chart`].
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// `(x, y)` points in order; non-finite ones break the line.
    pub points: Vec<(f64, f64)>,
}

/// Draws into a fresh white `width × height` RGB picture.
fn draw(
    width: u32,
    height: u32,
    paint: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<()>,
) -> Result<Image8> {
    if !(64..=8192).contains(&width) || !(64..=8192).contains(&height) {
        return Err(Error::InvalidSetting {
            name: "chart size".into(),
            value: format!("{width} x {height}"),
            expected: "64 to 8192 pixels a side".into(),
        });
    }
    register_font();
    let mut data = vec![255u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut data, (width, height)).into_drawing_area();
        paint(&root)?;
        root.present().map_err(chart_error)?;
    }
    Ok(Image8 { width, height, channels: 3, data })
}

/// Lines of `series` under `title` with axis descriptions, and dashed vertical `marks` (x,
/// caption: phase boundaries, a grasp segment). Axes fit the finite points. Errors: no finite
/// point, a size outside 64…8192 pixels.
pub fn line_chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    marks: &[(f64, String)],
    (width, height): (u32, u32),
) -> Result<Image8> {
    let finite = series.iter().flat_map(|s| s.points.iter()).filter(|(x, y)| x.is_finite() && y.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in finite {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if !(x0.is_finite() && y0.is_finite()) {
        return Err(Error::Empty { what: format!("points to plot in {title:?}") });
    }
    if x1 - x0 < 1e-12 {
        (x0, x1) = (x0 - 0.5, x1 + 0.5);
    }
    let pad = ((y1 - y0) * 0.05).max(1e-9);
    let (y0, y1) = (y0 - pad, y1 + pad);
    draw(width, height, |root| {
        root.fill(&WHITE).map_err(chart_error)?;
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FAMILY, 16))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(chart_error)?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .label_style((FAMILY, 12))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(chart_error)?;
        for (x, caption) in marks {
            let grey = RGBColor(120, 120, 120);
            chart
                .draw_series(DashedLineSeries::new([(*x, y0), (*x, y1)], 4, 3, grey.stroke_width(1)))
                .map_err(chart_error)?;
            chart
                .draw_series(std::iter::once(Text::new(
                    caption.clone(),
                    (*x, y1),
                    (FAMILY, 11).into_font().color(&grey),
                )))
                .map_err(chart_error)?;
        }
        for (k, line) in series.iter().enumerate() {
            let colour = Palette99::pick(k).to_rgba();
            // Non-finite points split the line into runs.
            let mut runs: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
            for &(x, y) in &line.points {
                if x.is_finite() && y.is_finite() {
                    if let Some(run) = runs.last_mut() {
                        run.push((x, y));
                    }
                } else if runs.last().is_some_and(|r| !r.is_empty()) {
                    runs.push(Vec::new());
                }
            }
            for (r, run) in runs.into_iter().enumerate() {
                let drawn = chart.draw_series(LineSeries::new(run, colour.stroke_width(2))).map_err(chart_error)?;
                if r == 0 && !line.name.is_empty() {
                    drawn
                        .label(line.name.clone())
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2)));
                }
            }
        }
        if series.iter().any(|s| !s.name.is_empty()) {
            chart
                .configure_series_labels()
                .label_font((FAMILY, 11))
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(180, 180, 180))
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(chart_error)?;
        }
        Ok(())
    })
}

/// Horizontal bars, one per `(name, value)` from 0 to `max` (e.g. success %), the value written
/// at each bar's end, under `title`. Errors: no bars, a non-finite value, `max` not positive.
pub fn bar_chart(title: &str, value_label: &str, bars: &[(String, f64)], max: f64, width: u32) -> Result<Image8> {
    if bars.is_empty() {
        return Err(Error::Empty { what: format!("bars for {title:?}") });
    }
    if !(max.is_finite() && max > 0.0) || bars.iter().any(|(_, v)| !v.is_finite()) {
        return Err(Error::InvalidValue {
            what: format!("bar chart {title:?}"),
            problem: format!("values must be finite and the scale's end positive, got max {max}"),
        });
    }
    let name_width = bars.iter().map(|(n, _)| super::text::text_width(n, 12.0)).fold(0.0, f32::max);
    let height = (70 + 22 * bars.len()) as u32;
    let rows = bars.len() as f64;
    draw(width, height.max(120), |root| {
        root.fill(&WHITE).map_err(chart_error)?;
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FAMILY, 16))
            .margin(12)
            .x_label_area_size(34)
            .y_label_area_size(name_width as u32 + 14)
            .build_cartesian_2d(0.0..max * 1.12, 0.0..rows)
            .map_err(chart_error)?;
        let names: Vec<String> = bars.iter().map(|(n, _)| n.clone()).collect();
        let label = move |y: &f64| {
            // Row k spans [rows − k − 1, rows − k): the first bar on top.
            let k = rows - y.floor() - 1.0;
            if (y - y.floor() - 0.5).abs() < 1e-6 && k >= 0.0 {
                names.get(k as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .disable_y_mesh()
            .y_labels(2 * bars.len() + 1)
            .y_label_formatter(&label)
            .x_desc(value_label)
            .label_style((FAMILY, 12))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(chart_error)?;
        let bar_colour = RGBColor(90, 120, 200);
        chart
            .draw_series(bars.iter().enumerate().map(|(k, (_, v))| {
                let y = rows - k as f64 - 1.0;
                Rectangle::new([(0.0, y + 0.15), (v.clamp(0.0, max), y + 0.85)], bar_colour.filled())
            }))
            .map_err(chart_error)?;
        chart
            .draw_series(bars.iter().enumerate().map(|(k, (_, v))| {
                let y = rows - k as f64 - 1.0;
                Text::new(format!(" {v:.1}"), (v.clamp(0.0, max), y + 0.75), (FAMILY, 11))
            }))
            .map_err(chart_error)?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(image: &Image8, colour: [u8; 3]) -> usize {
        image.data.chunks(3).filter(|p| *p == colour).count()
    }

    #[test]
    fn bars_are_as_long_as_their_values() {
        let bars = vec![("apple".to_string(), 100.0), ("mug".to_string(), 50.0), ("pan".to_string(), 0.0)];
        let image = bar_chart("success per object", "success %", &bars, 100.0, 400).unwrap();
        // The bar colour fills a row in proportion to its value: the first about twice the second.
        let row_fill = |y: u32| {
            (0..image.width)
                .filter(|&x| {
                    let k = 3 * (y * image.width + x) as usize;
                    image.data[k..k + 3] == [90, 120, 200]
                })
                .count()
        };
        let rows: Vec<usize> = (0..image.height).map(row_fill).filter(|&n| n > 0).collect();
        let (longest, shortest) = (rows.iter().max().copied().unwrap(), rows.iter().min().copied().unwrap());
        assert!(longest > 150, "a full bar spans most of the plot: {longest} px");
        assert!((longest as f64 / shortest as f64 - 2.0).abs() < 0.1, "100 % vs 50 %: {longest} vs {shortest} px");
        assert!(bar_chart("t", "%", &[], 100.0, 400).is_err());
        assert!(bar_chart("t", "%", &[("a".into(), f64::NAN)], 100.0, 400).is_err());
    }

    #[test]
    fn lines_and_marks_are_drawn_and_empty_charts_refused() {
        let series =
            [Series { name: "x".into(), points: (0..50).map(|k| (f64::from(k), f64::from(k).sin())).collect() }];
        let image = line_chart("t", "step", "m", &series, &[(25.0, "push".into())], (320, 200)).unwrap();
        let first = Palette99::pick(0).to_rgba();
        assert!(count(&image, [first.0, first.1, first.2]) > 100, "the line in the first palette colour");
        assert!(count(&image, [120, 120, 120]) > 20, "the dashed mark");
        let empty = [Series { name: String::new(), points: vec![(f64::NAN, 1.0)] }];
        assert!(line_chart("t", "x", "y", &empty, &[], (320, 200)).is_err());
        assert!(line_chart("t", "x", "y", &series, &[], (10, 200)).is_err());
    }
}
