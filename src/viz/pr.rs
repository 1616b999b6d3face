//! The precision and recall curves of a Tanks and Temples evaluation (`plot_graph` in the
//! toolbox's `python_toolbox/evaluation/plot.py`).
use std::path::Path;

use plotters::prelude::*;

use crate::{Error, Result};

fn text<E: ToString>(e: E) -> String {
    e.to_string()
}

/// Draws the cumulative `precision` and `recall` (shares, drawn in %) against `distance`, from 0
/// to `x_max`, with a dashed line at the threshold `tau`, under `title`.
pub fn plot_precision_recall(
    path: &Path,
    title: &str,
    tau: f64,
    x_max: f64,
    distance: &[f64],
    precision: &[f64],
    recall: &[f64],
) -> Result<()> {
    super::init_fonts();
    let plot_err = |e: String| Error::Msg(format!("{}: plotting: {e}", path.display()));
    if !(x_max > 0.0 && x_max.is_finite()) {
        return Err(plot_err(format!("the distance range {x_max} is empty")));
    }
    let tmp = path.with_extension("tmp.png");
    {
        let root = BitMapBackend::new(&tmp, (900, 600)).into_drawing_area();
        let draw = || -> std::result::Result<(), String> {
            root.fill(&WHITE).map_err(text)?;
            let mut c = ChartBuilder::on(&root)
                .caption(title, ("sans-serif", 22))
                .margin(15)
                .x_label_area_size(45)
                .y_label_area_size(60)
                .build_cartesian_2d(0f64..x_max, 0f64..100f64)
                .map_err(text)?;
            c.configure_mesh()
                .x_desc("Meters")
                .y_desc("# of points (%)")
                .draw()
                .map_err(text)?;
            let series = |v: &[f64]| -> Vec<(f64, f64)> {
                distance
                    .iter()
                    .zip(v)
                    .map(|(&d, &s)| (d, 100.0 * s))
                    .collect()
            };
            for (label, values, color) in [("precision", precision, RED), ("recall", recall, BLUE)]
            {
                c.draw_series(LineSeries::new(series(values), color.stroke_width(2)))
                    .map_err(text)?
                    .label(label)
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], color));
            }
            // The threshold, dashed: short segments along x = tau.
            let dashes = (0..20).map(|k| {
                let y0 = k as f64 * 5.0;
                PathElement::new([(tau, y0), (tau, y0 + 2.5)], BLACK.stroke_width(2))
            });
            c.draw_series(dashes).map_err(text)?;
            c.configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .border_style(BLACK)
                .background_style(WHITE.mix(0.8))
                .draw()
                .map_err(text)?;
            root.present().map_err(text)
        };
        draw().map_err(plot_err)?;
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}
