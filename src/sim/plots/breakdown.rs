//! The breakdown study's plot: per arm pair (in order of growing difference), the held-out
//! transfer error of the direct map and of LPA, the figure error, and the forward-kinematics
//! models' error, each on a log scale.

use super::{
    ACCENT, DrawResult, FAMILY, GREY, GRID_BOLD, GRID_LIGHT, PURPLE, SOURCE, TARGET, TRANSFERRED,
    err, log_tick_label,
};
use crate::sim::summary::Breakdown;
use plotters::prelude::*;
use std::path::Path;

/// One panel: series `(label, colour, values per pair)` against the pair index.
fn panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    title: &str,
    y_desc: &str,
    names: &[String],
    series: &[(&str, RGBColor, Vec<f64>)],
) -> DrawResult {
    let values = series.iter().flat_map(|s| s.2.iter()).filter(|v| **v > 0.0);
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(*v), hi.max(*v))
    });
    let (lo, hi) = if lo.is_finite() {
        (lo / 2.0, hi * 2.0)
    } else {
        (1e-6, 1.0)
    };
    let n = names.len().max(1) as f64;
    let mut chart = ChartBuilder::on(area)
        .caption(title, (FAMILY, 19))
        .margin(14)
        .x_label_area_size(70)
        .y_label_area_size(80)
        .build_cartesian_2d(-0.5..n - 0.5, (lo..hi).log_scale())
        .map_err(err)?;
    chart
        .configure_mesh()
        .light_line_style(GRID_LIGHT)
        .bold_line_style(GRID_BOLD)
        .x_labels(names.len().max(1))
        .x_label_formatter(&|v| {
            let i = v.round();
            if (v - i).abs() < 1e-6 && i >= 0.0 {
                names.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_label_formatter(&|v| log_tick_label(*v))
        .label_style((FAMILY, 13))
        .axis_desc_style((FAMILY, 15))
        .y_desc(y_desc)
        .draw()
        .map_err(err)?;
    for (label, color, v) in series {
        let points: Vec<(f64, f64)> = v
            .iter()
            .enumerate()
            .filter(|(_, y)| **y > 0.0 && y.is_finite())
            .map(|(i, y)| (i as f64, *y))
            .collect();
        let color = *color;
        chart
            .draw_series(LineSeries::new(points.clone(), color.stroke_width(2)))
            .map_err(err)?
            .label(*label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(2))
            });
        chart
            .draw_series(points.iter().map(|&p| Circle::new(p, 4, color.filled())))
            .map_err(err)?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.9))
        .border_style(GRID_BOLD)
        .label_font((FAMILY, 13))
        .draw()
        .map_err(err)?;
    Ok(())
}

/// A pair's name short enough for the axis: `links x1.5` → `L1.5`, `offset 0.6` → `o0.6`,
/// `master-5` → `M5`, `identical` → `id`, `permuted` → `perm`.
fn short_name(name: &str) -> String {
    if let Some(r) = name.strip_prefix("links x") {
        format!("L{r}")
    } else if let Some(d) = name.strip_prefix("offset ") {
        format!("o{d}")
    } else {
        match name {
            "identical" => "id".into(),
            "master-5" => "M5".into(),
            "permuted" => "perm".into(),
            other => other.chars().take(5).collect(),
        }
    }
}

/// Three panels: held-out transfer MSE, figure error, forward-kinematics model error.
pub(super) fn breakdown_plot(path: &Path, b: &Breakdown) -> DrawResult {
    let root = BitMapBackend::new(path, (1500, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let areas = root.split_evenly((1, 3));
    let names: Vec<String> = b.pairs.iter().map(|p| short_name(&p.name)).collect();
    let col = |f: fn(&crate::sim::summary::BreakdownPair) -> f64| -> Vec<f64> {
        b.pairs.iter().map(f).collect()
    };
    panel(
        &areas[0],
        "held-out transfer error",
        "MSE (target standardized units)",
        &names,
        &[
            ("direct", SOURCE, col(|p| p.holdout_direct_standardized)),
            ("LPA", TARGET, col(|p| p.holdout_lpa_standardized)),
        ],
    )?;
    panel(
        &areas[1],
        "figure error (held-out motion)",
        "end-effector RMSE (m)",
        &names,
        &[
            ("direct", SOURCE, col(|p| p.figure_direct_m)),
            ("LPA", TARGET, col(|p| p.figure_lpa_m)),
        ],
    )?;
    let own_few = format!("{} own rows", b.few_rows);
    let own_many = format!("{} own rows", b.many_rows);
    let plus_direct = format!("{} own + {} direct", b.few_rows, b.transferred_rows);
    let plus_lpa = format!("{} own + {} LPA", b.few_rows, b.transferred_rows);
    panel(
        &areas[2],
        "forward-kinematics GP error",
        "RMSE on held-out motion (m)",
        &names,
        &[
            (own_few.as_str(), GREY, col(|p| p.fk_own_few_m)),
            (own_many.as_str(), PURPLE, col(|p| p.fk_own_many_m)),
            (
                plus_direct.as_str(),
                ACCENT,
                col(|p| p.fk_few_plus_direct_m),
            ),
            (plus_lpa.as_str(), TRANSFERRED, col(|p| p.fk_few_plus_lpa_m)),
        ],
    )?;
    root.present().map_err(err)
}
