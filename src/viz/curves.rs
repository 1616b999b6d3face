//! The training curves (`curves.png` of a run folder), drawn from the log's rows.
use std::path::Path;

use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::training::{LogRow, Phase};
use crate::{Error, Result};

/// One panel of the figure.
type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
/// A panel's chart: steps against values.
type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;
/// plotters' errors, as text.
type Drawn<T = ()> = std::result::Result<T, String>;

fn text<E: ToString>(e: E) -> String {
    e.to_string()
}

/// Draws `curves.png`: training loss (raw and a 25-step running mean), validation mean L1 per
/// stage, and the last stage's < 1 / < 3 accuracy with the occlusion AUROC.
pub fn plot_training_curves(path: &Path, rows: &[LogRow]) -> Result<()> {
    super::init_fonts();
    let plot_err = |e: String| Error::Msg(format!("{}: plotting: {e}", path.display()));
    let train: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.phase == Phase::Train && r.loss.is_finite())
        .map(|r| (r.step as f64, r.loss))
        .collect();
    let val: Vec<&LogRow> = rows.iter().filter(|r| r.phase == Phase::Val).collect();
    let x_max = rows.iter().map(|r| r.step).max().unwrap_or(1).max(1) as f64;
    let tmp = path.with_extension("tmp.png");
    {
        let root = BitMapBackend::new(&tmp, (1500, 450)).into_drawing_area();
        let draw = || -> Drawn {
            root.fill(&WHITE).map_err(text)?;
            let panels = root.split_evenly((1, 3));
            loss_panel(&panels[0], &train, x_max)?;
            l1_panel(&panels[1], &val, x_max)?;
            accuracy_panel(&panels[2], &val, x_max)?;
            root.present().map_err(text)
        };
        draw().map_err(plot_err)?;
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// A chart on `area` with a caption, steps `0..x_max` and values `y`.
fn chart<'a, 'b>(
    area: &'a Area<'b>,
    caption: &str,
    x_max: f64,
    y: std::ops::Range<f64>,
) -> Drawn<Chart<'a, 'b>> {
    let mut c = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(0f64..x_max, y)
        .map_err(text)?;
    c.configure_mesh().x_desc("step").draw().map_err(text)?;
    Ok(c)
}

/// The finite values' range with 5 % margins (a unit around a single value; 0..1 for none).
fn value_range(v: &mut dyn Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = v
        .filter(|x| x.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
    if lo.is_finite() && hi > lo {
        let pad = 0.05 * (hi - lo);
        (lo - pad, hi + pad)
    } else if lo.is_finite() {
        (lo - 1.0, lo + 1.0)
    } else {
        (0.0, 1.0)
    }
}

/// The training loss per step and its running mean over 25 steps.
fn loss_panel(area: &Area, train: &[(f64, f64)], x_max: f64) -> Drawn {
    let smooth: Vec<(f64, f64)> = (0..train.len())
        .map(|i| {
            let lo = i.saturating_sub(24);
            let w = &train[lo..=i];
            (
                train[i].0,
                w.iter().map(|p| p.1).sum::<f64>() / w.len() as f64,
            )
        })
        .collect();
    // The first steps' loss can be 100x the rest (the uncertainty term with an untrained S), so
    // the y range is set by the later 90 % of the steps.
    let skip = train.len() / 10;
    let (lo, hi) = value_range(&mut train[skip..].iter().map(|p| p.1));
    let mut c = chart(area, "training loss", x_max, lo..hi)?;
    let light = RGBColor(170, 200, 230);
    c.draw_series(LineSeries::new(train.iter().copied(), light))
        .map_err(text)?
        .label("per step")
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], light));
    c.draw_series(LineSeries::new(smooth, BLUE.stroke_width(2)))
        .map_err(text)?
        .label("mean of 25")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], BLUE));
    c.configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(text)
}

/// The validation mean L1 of every stage.
fn l1_panel(area: &Area, val: &[&LogRow], x_max: f64) -> Drawn {
    let stages = val.first().map_or(0, |r| r.stages.len());
    let (lo, hi) = value_range(&mut val.iter().flat_map(|r| r.stages.iter().map(|s| s.l1)));
    let mut c = chart(
        area,
        "validation mean L1 (intervals)",
        x_max,
        lo.min(0.0)..hi,
    )?;
    for k in 0..stages {
        let color = Palette99::pick(k).to_rgba();
        c.draw_series(LineSeries::new(
            val.iter().map(|r| (r.step as f64, r.stages[k].l1)),
            color.stroke_width(2),
        ))
        .map_err(text)?
        .label(format!("stage {}", k + 1))
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], color));
    }
    if stages > 0 {
        c.configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE.mix(0.8))
            .draw()
            .map_err(text)?;
    }
    Ok(())
}

/// The last stage's < 1 and < 3 interval accuracy and the occlusion AUROC.
fn accuracy_panel(area: &Area, val: &[&LogRow], x_max: f64) -> Drawn {
    let mut c = chart(area, "validation, last stage", x_max, 0f64..1f64)?;
    if val.first().is_none_or(|r| r.stages.is_empty()) {
        return Ok(());
    }
    type Get = Box<dyn Fn(&LogRow) -> Option<f64>>;
    let series: [(&str, RGBColor, Get); 3] = [
        (
            "< 1 interval",
            RED,
            Box::new(|r: &LogRow| r.stages.last().map(|s| s.less1)),
        ),
        (
            "< 3 intervals",
            GREEN,
            Box::new(|r: &LogRow| r.stages.last().map(|s| s.less3)),
        ),
        ("occlusion AUROC", BLACK, Box::new(|r: &LogRow| r.auroc)),
    ];
    for (label, color, get) in series {
        let pts: Vec<(f64, f64)> = val
            .iter()
            .filter_map(|r| get(r).filter(|v| v.is_finite()).map(|v| (r.step as f64, v)))
            .collect();
        if pts.is_empty() {
            continue;
        }
        c.draw_series(LineSeries::new(pts, color.stroke_width(2)))
            .map_err(text)?
            .label(label)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], color));
    }
    c.configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(text)
}
