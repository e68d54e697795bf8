//! III-C's plots beyond the paper: the transfer map (a heat map of every grid cell) and the
//! online learning curve.

use super::{
    ACCENT, DrawResult, FAMILY, GREY, GRID_BOLD, GRID_LIGHT, SOURCE, TARGET, TRANSFERRED, err,
    log_tick_label, segments, tick_label,
};
use crate::sim::report::guard_bound;
use crate::sim::summary::{GridCell, TrackingSpeedup};
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use std::path::Path;

/// The transfer kinds in the order they are drawn, with their colours.
const TRANSFERS: [(&str, RGBColor); 3] = [
    ("none", SOURCE),
    ("plain", TARGET),
    ("guarded", TRANSFERRED),
];

/// The heat map's colour scale: log10 of the RMSE from 0.1 mm (green) to 1 m (red).
const LOG_LO: f64 = -4.0;
const LOG_HI: f64 = 0.0;

/// Green → yellow → red for `t` in [0, 1].
fn heat(t: f64) -> RGBColor {
    let t = t.clamp(0.0, 1.0);
    let (r, g) = if t < 0.5 {
        (2.0 * t, 1.0)
    } else {
        (1.0, 2.0 * (1.0 - t))
    };
    RGBColor((60.0 + 195.0 * r) as u8, (70.0 + 150.0 * g) as u8, 70)
}

/// "no transfer", "plain transfer", "guarded transfer".
fn transfer_label(name: &str) -> String {
    if name == "none" {
        "no transfer".into()
    } else {
        format!("{name} transfer")
    }
}

fn heat_of(rmse: f64) -> RGBColor {
    heat((rmse.max(1e-12).log10() - LOG_LO) / (LOG_HI - LOG_LO))
}

/// An RMSE for a cell: `0.42 mm`, `3.1 cm`, `0.84 m`.
fn metres(v: f64) -> String {
    if !v.is_finite() {
        "—".into()
    } else if v < 0.01 {
        format!("{:.2} mm", 1e3 * v)
    } else if v < 1.0 {
        format!("{:.1} cm", 1e2 * v)
    } else {
        format!("{v:.2} m")
    }
}

/// The values present in the grid, in first-seen order (burn-ins sorted).
fn axes(grid: &[GridCell]) -> (Vec<f64>, Vec<String>) {
    let mut burn_ins: Vec<f64> = Vec::new();
    let mut places: Vec<String> = Vec::new();
    for c in grid {
        if !burn_ins.contains(&c.burn_in_s) {
            burn_ins.push(c.burn_in_s);
        }
        if !places.contains(&c.placement) {
            places.push(c.placement.clone());
        }
    }
    burn_ins.sort_by(f64::total_cmp);
    (burn_ins, places)
}

/// The transfer map: for learning stopped and continued, a matrix with one row per burn-in
/// length and one column per eight × transfer, each cell coloured by its RMSE (log scale) and
/// labelled with it. A guarded cell whose RMSE exceeds the bound of the "never materially
/// worse" verdict ([`guard_bound`]) is outlined in black.
pub(super) fn transfer_map_plot(path: &Path, ts: &TrackingSpeedup) -> DrawResult {
    let (burn_ins, places) = axes(&ts.grid);
    let cols = places.len() * TRANSFERS.len();
    let (cell_w, cell_h) = (92i32, 40i32);
    let (left, header) = (110i32, 86i32);
    let panel_w = cell_w * cols as i32;
    let panel_h = header + cell_h * burn_ins.len() as i32 + 24;
    let width = (left + panel_w + 30).max(900);
    let height = 40 + 2 * panel_h + 100;
    let root = BitMapBackend::new(path, (width as u32, height as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    root.draw(&Text::new(
        "Transfer map: figure-eight tracking RMSE of the learned-model controller".to_string(),
        (left, 14),
        (FAMILY, 22).into_font(),
    ))
    .map_err(err)?;
    let font = |size: i32| (FAMILY, size).into_font();
    let cell = |burn_in: f64, place: &str, transfer: &str, learning: &str| {
        ts.grid.iter().find(|c| {
            c.burn_in_s == burn_in
                && c.placement == place
                && c.transfer == transfer
                && c.learning == learning
        })
    };
    for (p, learning) in ["stopped", "continued"].iter().enumerate() {
        let (x0, y0) = (left, 40 + p as i32 * panel_h);
        root.draw(&Text::new(
            format!("learning {learning} after training"),
            (x0, y0 + 10),
            font(17),
        ))
        .map_err(err)?;
        for (k, place) in places.iter().enumerate() {
            let xp = x0 + (k * TRANSFERS.len()) as i32 * cell_w;
            root.draw(&Text::new(
                format!("{place} eight"),
                (xp + 6, y0 + 38),
                font(14),
            ))
            .map_err(err)?;
            for (t, (name, color)) in TRANSFERS.iter().enumerate() {
                let x = xp + t as i32 * cell_w;
                root.draw(&Text::new(
                    name.to_string(),
                    (x + 6, y0 + 58),
                    font(13).color(color),
                ))
                .map_err(err)?;
            }
        }
        for (r, &b) in burn_ins.iter().enumerate() {
            let y = y0 + header + r as i32 * cell_h;
            root.draw(&Text::new(
                format!("burn-in {b} s"),
                (8, y + cell_h / 2 - 8),
                font(14),
            ))
            .map_err(err)?;
            for (k, place) in places.iter().enumerate() {
                for (t, (name, _)) in TRANSFERS.iter().enumerate() {
                    let x = x0 + (k * TRANSFERS.len() + t) as i32 * cell_w;
                    let corners = [(x, y), (x + cell_w - 2, y + cell_h - 2)];
                    let Some(c) = cell(b, place, name, learning) else {
                        root.draw(&Rectangle::new(corners, GRID_LIGHT.filled()))
                            .map_err(err)?;
                        continue;
                    };
                    root.draw(&Rectangle::new(corners, heat_of(c.rmse_m).filled()))
                        .map_err(err)?;
                    let none = cell(b, place, "none", learning).map(|n| n.rmse_m);
                    if *name == "guarded" && none.is_some_and(|n| c.rmse_m > guard_bound(n)) {
                        root.draw(&Rectangle::new(corners, BLACK.stroke_width(3)))
                            .map_err(err)?;
                    }
                    root.draw(&Text::new(
                        metres(c.rmse_m),
                        (x + 8, y + cell_h / 2 - 8),
                        font(14),
                    ))
                    .map_err(err)?;
                }
            }
        }
    }
    // The colour bar.
    let yb = 40 + 2 * panel_h + 6;
    let bar_w = 2 * panel_w / 3;
    for i in 0..bar_w {
        let t = i as f64 / bar_w as f64;
        root.draw(&Rectangle::new(
            [(left + i, yb), (left + i + 1, yb + 18)],
            heat(t).filled(),
        ))
        .map_err(err)?;
    }
    for e in (LOG_LO as i32)..=(LOG_HI as i32) {
        let x = left + ((e as f64 - LOG_LO) / (LOG_HI - LOG_LO) * bar_w as f64) as i32;
        root.draw(&Text::new(
            metres(10f64.powi(e)),
            (x - 14, yb + 24),
            font(12),
        ))
        .map_err(err)?;
    }
    root.draw(&Text::new(
        format!(
            "RMSE (log scale). Outlined: guarded transfer worse than max(1.25 × none, none + 1 mm); \
             tracking limit {}",
            metres(ts.tracking_limit_m)
        ),
        (left, yb + 48),
        font(13),
    ))
    .map_err(err)?;
    root.present().map_err(err)
}

/// A curve's label, colour and points.
type NamedLine<'a> = (&'a str, RGBColor, Vec<(f64, f64)>);

/// Windowed tracking RMSE against seconds of online learning, one line per transfer, with the
/// tracking limit and each curve's settling time.
pub(super) fn online_curve_plot(path: &Path, ts: &TrackingSpeedup) -> DrawResult {
    let line = |transfer: &str| -> Vec<(f64, f64)> {
        ts.online_curve
            .iter()
            .filter(|p| p.transfer == transfer && p.rmse_m.is_finite() && p.rmse_m > 0.0)
            .map(|p| (p.t_s, p.rmse_m))
            .collect()
    };
    let lines: Vec<NamedLine> = TRANSFERS.iter().map(|&(n, c)| (n, c, line(n))).collect();
    let limit = ts.tracking_limit_m;
    let ys = lines
        .iter()
        .flat_map(|l| l.2.iter().map(|p| p.1))
        .chain(std::iter::once(limit));
    let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), y| {
        (lo.min(y), hi.max(y))
    });
    let (lo, hi) = if lo.is_finite() && lo > 0.0 {
        (lo / 2.0, hi * 2.0)
    } else {
        (1e-4, 1.0)
    };
    let x_lo = ts.burn_in_s;
    let x_hi = lines
        .iter()
        .flat_map(|l| l.2.iter().map(|p| p.0))
        .fold(x_lo + 1.0, f64::max);

    let root = BitMapBackend::new(path, (1000, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Online learning while tracking the eight after the burn-in",
            (FAMILY, 22),
        )
        .margin(16)
        .x_label_area_size(50)
        .y_label_area_size(80)
        .build_cartesian_2d(x_lo..x_hi, (lo..hi).log_scale())
        .map_err(err)?;
    chart
        .configure_mesh()
        .light_line_style(GRID_LIGHT)
        .bold_line_style(GRID_BOLD)
        .x_label_formatter(&|v| tick_label(*v, x_hi - x_lo))
        .y_label_formatter(&|v| log_tick_label(*v))
        .label_style((FAMILY, 14))
        .axis_desc_style((FAMILY, 16))
        .x_desc("seconds of online learning, counting the burn-in (s)")
        .y_desc("tracking RMSE over the last loop (m)")
        .draw()
        .map_err(err)?;
    for (name, color, pts) in &lines {
        let color = *color;
        let settled = ts
            .online_settle
            .iter()
            .find(|s| s.transfer == *name)
            .and_then(|s| s.settled_s);
        let label = match settled {
            Some(t) => format!("{} (within the limit from {t:.0} s)", transfer_label(name)),
            None => format!("{} (not within the limit at the end)", transfer_label(name)),
        };
        chart
            .draw_series(segments(pts.clone(), color.stroke_width(2)))
            .map_err(err)?
            .label(label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(2))
            });
        if let Some(t) = settled {
            chart
                .draw_series(std::iter::once(Circle::new((t, limit), 6, color.filled())))
                .map_err(err)?;
        }
    }
    chart
        .draw_series(DashedLineSeries::new(
            vec![(x_lo, limit), (x_hi, limit)],
            3,
            4,
            ACCENT.stroke_width(2),
        ))
        .map_err(err)?
        .label(format!("tracking limit of the report ({})", metres(limit)))
        .legend(|(x, y)| {
            DashedPathElement::new(vec![(x, y), (x + 24, y)], 3, 3, ACCENT.stroke_width(2))
        });
    if let Some(a) = ts
        .condition("analytic")
        .map(|c| c.rmse_m)
        .filter(|v| *v > lo)
    {
        chart
            .draw_series(DashedLineSeries::new(
                vec![(x_lo, a), (x_hi, a)],
                8,
                5,
                GREY.stroke_width(2),
            ))
            .map_err(err)?
            .label("analytic controller")
            .legend(|(x, y)| {
                DashedPathElement::new(vec![(x, y), (x + 24, y)], 6, 3, GREY.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.9))
        .border_style(GRID_BOLD)
        .label_font((FAMILY, 14))
        .draw()
        .map_err(err)?;
    root.present().map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_colour_scale_runs_from_green_to_red_and_clamps_outside() {
        assert_eq!(heat_of(1e-4), heat(0.0));
        assert_eq!(heat_of(1e-9), heat(0.0));
        assert_eq!(heat_of(5.0), heat(1.0));
        let (g, r) = (heat(0.0), heat(1.0));
        assert!(g.1 > g.0 && r.0 > r.1);
    }

    #[test]
    fn cell_labels_pick_a_unit() {
        assert_eq!(metres(4.2e-4), "0.42 mm");
        assert_eq!(metres(0.031), "3.1 cm");
        assert_eq!(metres(1.5), "1.50 m");
        assert_eq!(metres(f64::NAN), "—");
    }
}
