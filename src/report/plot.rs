//! Loss curves as SVG, drawn with plotters.

use plotters::prelude::*;

const SIZE: (u32, u32) = (900, 260);

/// One term's loss over the style steps, with a dashed line before each step of `boundaries`
/// (the first steps of the levels after the first). The SVG is returned as text to inline into
/// the page.
pub(super) fn curve(title: &str, values: &[f32], boundaries: &[usize]) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let n = values.len().max(2) as f64;
        let finite = || values.iter().copied().filter(|v| v.is_finite());
        let lo = finite().fold(f32::INFINITY, f32::min).min(0.0) as f64;
        let hi = finite().fold(f32::NEG_INFINITY, f32::max) as f64;
        // A flat curve still gets a visible range.
        let hi = if hi > lo { hi * 1.05 } else { lo + 1.0 };
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(80)
            .build_cartesian_2d(0f64..n - 1.0, lo..hi)
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc("style step")
            .x_labels(values.len().clamp(2, 10))
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.3e}"))
            .light_line_style(WHITE)
            .draw()
            .map_err(|e| e.to_string())?;
        let grey = ShapeStyle::from(&RGBColor(150, 150, 150)).stroke_width(1);
        for &at in boundaries.iter().filter(|&&at| at > 0 && at < values.len()) {
            let x = at as f64 - 0.5;
            chart
                .draw_series(DashedLineSeries::new([(x, lo), (x, hi)], 5, 4, grey))
                .map_err(|e| e.to_string())?;
        }
        chart
            .draw_series(LineSeries::new(
                values
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| v.is_finite())
                    .map(|(i, &v)| (i as f64, v as f64)),
                ShapeStyle::from(&RGBColor(31, 119, 180)).stroke_width(2),
            ))
            .map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}
