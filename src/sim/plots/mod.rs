//! PNG plots of the experiments, drawn with `plotters`' bitmap backend.
//!
//! Text is rasterized in pure Rust (`ab_glyph`) with DejaVu Sans embedded in the binary
//! (`fonts/DejaVuSans.ttf`, Bitstream Vera licence in `fonts/LICENSE-DejaVu.txt`), so drawing
//! needs no fontconfig, freetype or system fonts.
//!
//! [`render_all`] draws only what its [`ReportInput`] holds: an experiment run alone yields
//! only its own plots. Every line is downsampled to at most [`MAX_LINE_POINTS`] points.
//!
//! | file | contents |
//! |---|---|
//! | [`FIG3_DIRECT`], [`FIG3_ROUGH`] | joint positions per WAM joint: source, target, transferred (Fig. 3) |
//! | [`FIG4_DIRECT`], [`FIG4_ROUGH`] | joint torques, likewise (Fig. 4) |
//! | [`FIG5_SWEEP`] | held-out MSE against `J`, log scale, suggested `J` marked (Fig. 5) |
//! | [`FIG6_EIGHTS`] | figure eights, desired and achieved, in the plane of the desired eight (Fig. 6) |
//! | [`TRANSFER_MAP`] | III-C's transfer map: tracking RMSE of every burn-in × eight × transfer cell, learning stopped and continued ([`tracking`]) |
//! | [`ONLINE_CURVE`] | III-C's online learning: windowed tracking RMSE against seconds of learning, per transfer ([`tracking`]) |
//! | [`BREAKDOWN`] | the breakdown study: held-out transfer MSE, figure error and FK-model error per arm pair, direct and LPA |

use super::summary::{
    CONDITION_NAMES, FigureTraces, IdTraces, ReportInput, Sweep, Traces, TrackingTraces,
};
use crate::linalg::{Moments, sorted_symmetric_eigen};
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::register_font;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

pub const FIG3_DIRECT: &str = "fig3_joint_positions_direct.png";
pub const FIG3_ROUGH: &str = "fig3_joint_positions_rough.png";
pub const FIG4_DIRECT: &str = "fig4_torques_direct.png";
pub const FIG4_ROUGH: &str = "fig4_torques_rough.png";
pub const FIG5_SWEEP: &str = "fig5_sweep.png";
pub const FIG6_EIGHTS: &str = "fig6_figure_eights.png";
pub const TRANSFER_MAP: &str = "transfer_map.png";
pub const ONLINE_CURVE: &str = "online_curve.png";
pub const BREAKDOWN: &str = "breakdown.png";

mod breakdown;
mod tracking;

/// Most points drawn per line; longer lines are resampled at evenly spaced indices.
pub const MAX_LINE_POINTS: usize = 2000;

/// The paper's colours: source red, target blue, transferred (dashed) green.
const SOURCE: RGBColor = RGBColor(214, 39, 40);
const TARGET: RGBColor = RGBColor(31, 119, 180);
const TRANSFERRED: RGBColor = RGBColor(0, 150, 0);
const ACCENT: RGBColor = RGBColor(255, 127, 14);
const GREY: RGBColor = RGBColor(120, 120, 120);
const PURPLE: RGBColor = RGBColor(148, 103, 189);
const GRID_LIGHT: RGBColor = RGBColor(236, 236, 236);
const GRID_BOLD: RGBColor = RGBColor(205, 205, 205);

/// The family name the embedded font is registered under.
const FAMILY: &str = "sans-serif";
static FONT: &[u8] = include_bytes!("fonts/DejaVuSans.ttf");

/// A plot that could not be drawn.
#[derive(Debug, Clone, PartialEq)]
pub struct PlotError {
    /// The file being drawn.
    pub path: PathBuf,
    pub message: String,
}

impl fmt::Display for PlotError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "drawing {}: {}", self.path.display(), self.message)
    }
}

impl std::error::Error for PlotError {}

/// A drawn plot.
#[derive(Debug, Clone, PartialEq)]
pub struct Rendered {
    /// One of the file-name constants of this module.
    pub file_name: &'static str,
    pub path: PathBuf,
    /// One sentence saying what the plot shows (used as the image's alt text).
    pub caption: String,
}

type DrawResult = Result<(), String>;

fn err<E: fmt::Display>(e: E) -> String {
    e.to_string()
}

/// Registers the embedded font once per process.
fn ensure_font() -> DrawResult {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    if ok {
        Ok(())
    } else {
        Err("the embedded DejaVu Sans font could not be parsed".into())
    }
}

/// Draws every plot the input has data for into `dir` (which must exist).
pub fn render_all(dir: &Path, input: &ReportInput) -> Result<Vec<Rendered>, PlotError> {
    let mut out = Vec::new();
    let mut draw = |file_name: &'static str, caption: String, f: &dyn Fn(&Path) -> DrawResult| {
        let path = dir.join(file_name);
        ensure_font()
            .and_then(|()| f(&path))
            .map_err(|message| PlotError {
                path: path.clone(),
                message,
            })?;
        out.push(Rendered {
            file_name,
            path,
            caption,
        });
        Ok::<(), PlotError>(())
    };

    if let Some(id) = &input.inverse_dynamics {
        for (file, traces, which, quantity, unit, fig) in [
            (
                FIG3_DIRECT,
                &id.q,
                Which::Direct,
                "joint position",
                "rad",
                "3",
            ),
            (
                FIG3_ROUGH,
                &id.q,
                Which::Rough,
                "joint position",
                "rad",
                "3",
            ),
            (
                FIG4_DIRECT,
                &id.tau,
                Which::Direct,
                "joint torque",
                "N·m",
                "4",
            ),
            (
                FIG4_ROUGH,
                &id.tau,
                Which::Rough,
                "joint torque",
                "N·m",
                "4",
            ),
        ] {
            if which.of(traces).iter().all(Vec::is_empty) || id.t.is_empty() {
                continue;
            }
            let name = which.name();
            let caption = format!(
                "Fig. {fig} ({name}): {quantity} of each WAM joint, source (Master) red, \
                 target (WAM) blue, transferred by {name} alignment dashed green"
            );
            draw(file, caption, &|p| {
                joint_grid(p, id, traces, which, quantity, unit)
            })?;
        }
    }
    if let Some(id) = &input.summary.inverse_dynamics
        && !id.sweep.points.is_empty()
    {
        let caption = format!(
            "Fig. 5: held-out MSE (standardized) against the latent dimension J; suggested J = {}",
            id.sweep.suggested_latent_dim
        );
        draw(FIG5_SWEEP, caption, &|p| sweep_plot(p, &id.sweep))?;
    }
    let panels = eight_panels(input.figure_transfer.as_ref(), input.tracking.as_ref());
    if !panels.is_empty() {
        let caption = "Fig. 6: desired and achieved figure eights, projected onto the plane of \
                       the desired eight"
            .to_string();
        draw(FIG6_EIGHTS, caption, &|p| eights_plot(p, &panels))?;
    }
    if let Some(ts) = &input.summary.tracking_speedup {
        if !ts.grid.is_empty() {
            let caption = "Transfer map: figure-eight tracking RMSE for every burn-in, eight and \
                           transfer, with learning stopped and continued"
                .to_string();
            draw(TRANSFER_MAP, caption, &|p| {
                tracking::transfer_map_plot(p, ts)
            })?;
        }
        if !ts.online_curve.is_empty() {
            let caption = "Online learning: tracking RMSE over a sliding window of one loop \
                           against seconds of learning, per transfer"
                .to_string();
            draw(ONLINE_CURVE, caption, &|p| {
                tracking::online_curve_plot(p, ts)
            })?;
        }
    }
    if let Some(b) = &input.summary.breakdown
        && !b.pairs.is_empty()
    {
        let caption = "Where the linear map breaks down: held-out transfer MSE, figure error \
                       and forward-kinematics model error per arm pair (id identical, L forearm \
                       ratio, o joint offset in rad, M5 Master-5, perm permuted joints), direct \
                       and LPA"
            .to_string();
        draw(BREAKDOWN, caption, &|p| breakdown::breakdown_plot(p, b))?;
    }
    Ok(out)
}

/// Indices of at most `max` points spread evenly over `0..n`, first and last included.
pub fn downsample_indices(n: usize, max: usize) -> Vec<usize> {
    let m = n.min(max.max(2));
    if m == n {
        return (0..n).collect();
    }
    (0..m)
        .map(|k| ((k as f64) * (n - 1) as f64 / (m - 1) as f64).round() as usize)
        .collect()
}

/// `(lo, hi)` of the finite values, padded by 5% (or ±1 if there are none or all are equal).
fn padded_range<'a>(values: impl IntoIterator<Item = &'a f64>) -> (f64, f64) {
    let (lo, hi) = values
        .into_iter()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let span = hi - lo;
    if span <= f64::EPSILON * lo.abs().max(1.0) {
        let pad = lo.abs().max(1.0) * 0.05;
        return (lo - pad, hi + pad);
    }
    (lo - 0.05 * span, hi + 0.05 * span)
}

/// Tick labels with as many decimals as ticks about a fifth of the axis span apart need.
fn tick_label(v: f64, span: f64) -> String {
    let step = span.abs().max(1e-12) / 5.0;
    let decimals = (-step.log10().floor()).clamp(0.0, 6.0) as usize;
    let s = format!("{v:.decimals$}");
    if s.trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        "0".into()
    } else {
        s
    }
}

/// Tick labels of a log axis: `1e-3`, `2e-3`, …
fn log_tick_label(v: f64) -> String {
    format!("{v:.0e}")
}

/// A solid line as separate two-point segments. plotters joins the segments of a thick
/// polyline with miters, which shoot out as long spikes where a noisy path turns sharply;
/// separate segments have no joins.
fn segments(
    run: Vec<(f64, f64)>,
    style: ShapeStyle,
) -> impl Iterator<Item = PathElement<(f64, f64)>> {
    (1..run.len()).map(move |i| PathElement::new(vec![run[i - 1], run[i]], style))
}

/// Runs of consecutive finite `(x, y)` points (a non-finite point breaks the line).
fn finite_runs(points: impl Iterator<Item = (f64, f64)>) -> Vec<Vec<(f64, f64)>> {
    let mut runs = vec![Vec::new()];
    for (x, y) in points {
        if x.is_finite() && y.is_finite() {
            runs.last_mut().expect("never empty").push((x, y));
        } else if !runs.last().expect("never empty").is_empty() {
            runs.push(Vec::new());
        }
    }
    runs.retain(|r| !r.is_empty());
    runs
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Which {
    Direct,
    Rough,
}

impl Which {
    fn of(self, traces: &Traces) -> &[Vec<f64>] {
        match self {
            Which::Direct => &traces.direct,
            Which::Rough => &traces.rough,
        }
    }
    fn name(self) -> &'static str {
        match self {
            Which::Direct => "direct",
            Which::Rough => "rough",
        }
    }
}

#[derive(Debug, Clone, Copy)]
enum Dash {
    Solid,
    Dashed,
}

/// A line sample for a legend at pixel `(x, y)`, `len` px long.
fn legend_sample<DB: DrawingBackend>(
    x: i32,
    y: i32,
    len: i32,
    color: RGBColor,
    dash: Dash,
) -> DynElement<'static, DB, (i32, i32)> {
    let style = color.stroke_width(3);
    let ends = vec![(x, y), (x + len, y)];
    match dash {
        Dash::Solid => PathElement::new(ends, style).into_dyn(),
        Dash::Dashed => DashedPathElement::new(ends, 6, 3, style).into_dyn(),
    }
}

/// A legend drawn into an area of its own: one row per `(label, colour, dash)`.
fn legend_box(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    title: &str,
    entries: &[(String, RGBColor, Dash)],
) -> DrawResult {
    let (w, h) = area.dim_in_pixel();
    let rows = entries.len() as i32 + 1;
    let (x0, y0) = (30, (h as i32 - rows * 30) / 2);
    area.draw(&Rectangle::new(
        [(x0 - 15, y0 - 15), (w as i32 - 15, y0 + rows * 30)],
        GRID_BOLD.stroke_width(1),
    ))
    .map_err(err)?;
    area.draw(&Text::new(
        title.to_string(),
        (x0, y0),
        (FAMILY, 17).into_font(),
    ))
    .map_err(err)?;
    for (i, (label, color, dash)) in entries.iter().enumerate() {
        let y = y0 + 30 * (i as i32 + 1) + 10;
        let sample = legend_sample(x0, y, 30, *color, *dash);
        area.draw(&sample).map_err(err)?;
        area.draw(&Text::new(
            label.clone(),
            (x0 + 40, y - 8),
            (FAMILY, 15).into_font(),
        ))
        .map_err(err)?;
    }
    Ok(())
}

/// Figs. 3 and 4: one panel per target joint with the source, target and transferred curves;
/// the legend fills the first free cell.
fn joint_grid(
    path: &Path,
    id: &IdTraces,
    traces: &Traces,
    which: Which,
    quantity: &str,
    unit: &str,
) -> DrawResult {
    let transferred = which.of(traces);
    let joints = id
        .target_joints
        .max(transferred.len())
        .max(traces.target.len());
    let cols = 4;
    let rows = (joints + 1).div_ceil(cols);
    let root = BitMapBackend::new(path, (1600, 400 * rows as u32 + 60)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let title = format!(
        "Master → WAM, {} alignment: {quantity} ({unit}) per WAM joint",
        which.name()
    );
    let body = root.titled(&title, (FAMILY, 26)).map_err(err)?;
    let cells = body.split_evenly((rows, cols));
    let idx = downsample_indices(id.t.len(), MAX_LINE_POINTS);
    let (t_lo, t_hi) =
        id.t.iter()
            .filter(|v| v.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
    let (t_lo, t_hi) = if t_lo.is_finite() {
        (t_lo, t_hi.max(t_lo + 1e-9))
    } else {
        (0.0, 1.0)
    };
    let empty = Vec::new();

    for (j, cell) in cells.iter().enumerate().take(joints) {
        let source = traces.source.get(j).unwrap_or(&empty);
        let target = traces.target.get(j).unwrap_or(&empty);
        let moved = transferred.get(j).unwrap_or(&empty);
        let (lo, hi) = padded_range(source.iter().chain(target).chain(moved));
        let mut chart = ChartBuilder::on(cell)
            .caption(format!("joint {}", j + 1), (FAMILY, 17))
            .margin(8)
            .x_label_area_size(42)
            .y_label_area_size(64)
            .build_cartesian_2d(t_lo..t_hi, lo..hi)
            .map_err(err)?;
        let (t_span, y_span) = (t_hi - t_lo, hi - lo);
        chart
            .configure_mesh()
            .light_line_style(GRID_LIGHT)
            .bold_line_style(GRID_BOLD)
            .x_labels(6)
            .y_labels(6)
            .x_label_formatter(&|v| tick_label(*v, t_span))
            .y_label_formatter(&|v| tick_label(*v, y_span))
            .label_style((FAMILY, 12))
            .axis_desc_style((FAMILY, 13))
            .x_desc("t (s)")
            .y_desc(format!("{quantity} ({unit})"))
            .draw()
            .map_err(err)?;
        let line = |values: &Vec<f64>| {
            finite_runs(
                idx.iter()
                    .filter(|&&i| i < values.len())
                    .map(|&i| (id.t[i], values[i])),
            )
        };
        for run in line(source) {
            chart
                .draw_series(segments(run, SOURCE.stroke_width(2)))
                .map_err(err)?;
        }
        for run in line(target) {
            chart
                .draw_series(segments(run, TARGET.stroke_width(2)))
                .map_err(err)?;
        }
        for run in line(moved) {
            chart
                .draw_series(DashedLineSeries::new(
                    run,
                    8,
                    5,
                    TRANSFERRED.stroke_width(2),
                ))
                .map_err(err)?;
        }
    }
    if let Some(cell) = cells.get(joints) {
        legend_box(
            cell,
            "legend (panel k: joint k of each arm)",
            &[
                ("source: Master".into(), SOURCE, Dash::Solid),
                ("target: WAM".into(), TARGET, Dash::Solid),
                (
                    format!("transferred Master → WAM ({})", which.name()),
                    TRANSFERRED,
                    Dash::Dashed,
                ),
            ],
        )?;
    }
    root.present().map_err(err)
}

/// Fig. 5: held-out MSE against J on a log axis, the suggested J marked.
fn sweep_plot(path: &Path, sweep: &Sweep) -> DrawResult {
    let points: Vec<(f64, f64)> = sweep
        .points
        .iter()
        .filter(|p| p.mse_standardized.is_finite() && p.mse_standardized > 0.0)
        .map(|p| (p.latent_dim as f64, p.mse_standardized))
        .collect();
    let j_max = sweep
        .points
        .iter()
        .map(|p| p.latent_dim)
        .max()
        .unwrap_or(1)
        .max(sweep.suggested_latent_dim) as f64;
    let (lo, hi) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p.1), hi.max(p.1))
        });
    let (lo, hi) = if lo.is_finite() {
        (lo / 2.0, hi * 2.0)
    } else {
        (1e-3, 1.0)
    };

    let root = BitMapBackend::new(path, (1000, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Direct correspondence: held-out error against latent dimension (Fig. 5)",
            (FAMILY, 22),
        )
        .margin(16)
        .x_label_area_size(50)
        .y_label_area_size(80)
        .build_cartesian_2d(-0.5..j_max + 0.5, (lo..hi).log_scale())
        .map_err(err)?;
    chart
        .configure_mesh()
        .light_line_style(GRID_LIGHT)
        .bold_line_style(GRID_BOLD)
        .x_labels(15)
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| log_tick_label(*v))
        .label_style((FAMILY, 14))
        .axis_desc_style((FAMILY, 16))
        .x_desc("latent dimension J")
        .y_desc("held-out MSE (standardized units)")
        .draw()
        .map_err(err)?;
    chart
        .draw_series(segments(points.clone(), TARGET.stroke_width(2)))
        .map_err(err)?
        .label("held-out MSE")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], TARGET.stroke_width(2)));
    chart
        .draw_series(points.iter().map(|&p| Circle::new(p, 4, TARGET.filled())))
        .map_err(err)?;
    let paper_j = super::report::paper::FLAT_ABOVE_J as f64;
    if paper_j <= j_max {
        chart
            .draw_series(DashedLineSeries::new(
                vec![(paper_j, lo), (paper_j, hi)],
                3,
                4,
                GREY.stroke_width(2),
            ))
            .map_err(err)?
            .label(format!(
                "paper: flat above J = {}",
                super::report::paper::FLAT_ABOVE_J
            ))
            .legend(|(x, y)| {
                DashedPathElement::new(vec![(x, y), (x + 24, y)], 3, 3, GREY.stroke_width(2))
            });
    }
    let j = sweep.suggested_latent_dim as f64;
    chart
        .draw_series(DashedLineSeries::new(
            vec![(j, lo), (j, hi)],
            8,
            5,
            ACCENT.stroke_width(2),
        ))
        .map_err(err)?
        .label(format!(
            "suggested J = {} ({})",
            sweep.suggested_latent_dim, sweep.rule
        ))
        .legend(|(x, y)| {
            DashedPathElement::new(vec![(x, y), (x + 24, y)], 6, 3, ACCENT.stroke_width(2))
        });
    chart
        .draw_series(std::iter::once(Text::new(
            format!("J = {}", sweep.suggested_latent_dim),
            (j + 0.25, (lo * hi).sqrt()),
            (FAMILY, 15).into_font().color(&ACCENT),
        )))
        .map_err(err)?;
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

/// One line of a figure-eight panel.
struct EightLine<'a> {
    label: String,
    path: &'a [[f64; 3]],
    color: RGBColor,
    dash: Dash,
}

/// One panel of Fig. 6: its lines are projected onto the plane of `reference`.
struct EightPanel<'a> {
    title: String,
    reference: &'a [[f64; 3]],
    lines: Vec<EightLine<'a>>,
}

fn eight_panels<'a>(
    figure: Option<&'a FigureTraces>,
    tracking: Option<&'a TrackingTraces>,
) -> Vec<EightPanel<'a>> {
    let mut panels = Vec::new();
    if let Some(f) = figure
        && !f.desired_similarity.is_empty()
    {
        panels.push(EightPanel {
            title: "III-B: direct figure transfer".into(),
            reference: &f.desired_similarity,
            lines: vec![
                EightLine {
                    label: "desired (similarity)".into(),
                    path: &f.desired_similarity,
                    color: TARGET,
                    dash: Dash::Dashed,
                },
                EightLine {
                    label: "desired (literal)".into(),
                    path: &f.desired_literal,
                    color: PURPLE,
                    dash: Dash::Dashed,
                },
                EightLine {
                    label: "achieved (transferred)".into(),
                    path: &f.achieved,
                    color: SOURCE,
                    dash: Dash::Solid,
                },
            ],
        });
    }
    if let Some(tr) = tracking
        && !tr.desired.is_empty()
    {
        // The paper's conditions in their order, then any others.
        let mut conditions: Vec<&(String, Vec<[f64; 3]>)> = tr.conditions.iter().collect();
        conditions.sort_by_key(|(name, _)| {
            CONDITION_NAMES
                .iter()
                .position(|n| n == name)
                .unwrap_or(CONDITION_NAMES.len())
        });
        for (name, achieved) in conditions {
            panels.push(EightPanel {
                title: format!("III-C: {}", name.replace('_', " ")),
                reference: &tr.desired,
                lines: vec![
                    EightLine {
                        label: "desired".into(),
                        path: &tr.desired,
                        color: TARGET,
                        dash: Dash::Dashed,
                    },
                    EightLine {
                        label: "achieved".into(),
                        path: achieved,
                        color: SOURCE,
                        dash: Dash::Solid,
                    },
                ],
            });
        }
    }
    panels
}

/// The plane of a path: its mean and its two principal axes (largest variance first).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub origin: [f64; 3],
    pub axes: [[f64; 3]; 2],
}

impl Plane {
    /// The mean and the two leading eigenvectors of the covariance of the path's finite
    /// points; `None` with fewer than three finite points.
    pub fn of(path: &[[f64; 3]]) -> Option<Plane> {
        let flat: Vec<f64> = path
            .iter()
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .flatten()
            .copied()
            .collect();
        if flat.len() < 9 {
            return None;
        }
        let mut m = Moments::new(3);
        m.push_chunk(&flat).ok()?;
        let eig = sorted_symmetric_eigen(&m.covariance()).ok()?;
        let mean = m.mean();
        let axis = |j: usize| [0, 1, 2].map(|i| eig.vectors[(i, j)]);
        Some(Plane {
            origin: [mean[0], mean[1], mean[2]],
            axes: [axis(0), axis(1)],
        })
    }

    /// In-plane coordinates of `p` relative to the origin.
    pub fn project(&self, p: &[f64; 3]) -> (f64, f64) {
        let d = [0, 1, 2].map(|i| p[i] - self.origin[i]);
        let dot = |a: &[f64; 3]| a[0] * d[0] + a[1] * d[1] + a[2] * d[2];
        (dot(&self.axes[0]), dot(&self.axes[1]))
    }
}

/// Fig. 6: one panel per III-B / III-C comparison, equal scales on both axes; paths that run
/// off far beyond the desired eight are clipped at three times its size.
fn eights_plot(path: &Path, panels: &[EightPanel<'_>]) -> DrawResult {
    let cols = panels.len().min(3);
    let rows = panels.len().div_ceil(cols);
    let root =
        BitMapBackend::new(path, (520 * cols as u32, 540 * rows as u32 + 60)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let body = root
        .titled(
            "Figure eights: desired and achieved WAM end-effector paths (in the plane of the desired eight)",
            (FAMILY, 22),
        )
        .map_err(err)?;
    let cells = body.split_evenly((rows, cols));
    for (panel, cell) in panels.iter().zip(&cells) {
        let Some(plane) = Plane::of(panel.reference) else {
            cell.draw(&Text::new(
                format!("{}: desired path has too few points", panel.title),
                (20, 40),
                (FAMILY, 15).into_font(),
            ))
            .map_err(err)?;
            continue;
        };
        let projected: Vec<Vec<(f64, f64)>> = panel
            .lines
            .iter()
            .map(|l| l.path.iter().map(|p| plane.project(p)).collect())
            .collect();
        let extent = |pts: &[(f64, f64)]| {
            pts.iter()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .fold(0.0f64, |m, (x, y)| m.max(x.abs()).max(y.abs()))
        };
        let reference: Vec<(f64, f64)> = panel.reference.iter().map(|p| plane.project(p)).collect();
        let r = extent(&reference).max(1e-6);
        let all = projected.iter().map(|p| extent(p)).fold(0.0f64, f64::max);
        let clip = 3.0 * r;
        let clipped = all * 1.05 > clip;
        let lim = (all * 1.05).clamp(1.25 * r, clip);
        let caption = if clipped {
            format!("{} (clipped at ±{:.3} m)", panel.title, lim)
        } else {
            panel.title.clone()
        };
        let mut chart = ChartBuilder::on(cell)
            .caption(caption, (FAMILY, 17))
            .margin(10)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d(-lim..lim, -lim..lim)
            .map_err(err)?;
        let span = 2.0 * lim;
        chart
            .configure_mesh()
            .light_line_style(GRID_LIGHT)
            .bold_line_style(GRID_BOLD)
            .x_labels(5)
            .y_labels(5)
            .x_label_formatter(&|v| tick_label(*v, span))
            .y_label_formatter(&|v| tick_label(*v, span))
            .label_style((FAMILY, 12))
            .axis_desc_style((FAMILY, 13))
            .x_desc("in-plane axis 1 (m)")
            .y_desc("in-plane axis 2 (m)")
            .draw()
            .map_err(err)?;
        // The desired paths go on top of the achieved ones (the legend lists them last).
        for (line, pts) in panel.lines.iter().zip(&projected).rev() {
            let idx = downsample_indices(pts.len(), MAX_LINE_POINTS);
            let inside = |&(x, y): &(f64, f64)| x.abs() <= lim && y.abs() <= lim;
            let runs = finite_runs(
                idx.iter()
                    .map(|&i| pts[i])
                    .map(|p| if inside(&p) { p } else { (f64::NAN, f64::NAN) }),
            );
            let (color, dash) = (line.color, line.dash);
            let mut first = true;
            // An empty first series still carries the legend entry.
            for run in std::iter::once(Vec::new()).chain(runs) {
                let style = color.stroke_width(2);
                let anno = match dash {
                    Dash::Solid => chart.draw_series(segments(run, style)),
                    Dash::Dashed => chart.draw_series(DashedLineSeries::new(run, 8, 5, style)),
                }
                .map_err(err)?;
                if first {
                    anno.label(line.label.clone())
                        .legend(move |(x, y)| legend_sample(x, y, 20, color, dash));
                    first = false;
                }
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperMiddle)
            .background_style(WHITE.mix(0.85))
            .border_style(GRID_BOLD)
            .label_font((FAMILY, 13))
            .draw()
            .map_err(err)?;
    }
    root.present().map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn downsampling_keeps_at_most_the_limit_with_both_ends() {
        let idx = downsample_indices(60_001, MAX_LINE_POINTS);
        assert_eq!(idx.len(), MAX_LINE_POINTS);
        assert_eq!(idx[0], 0);
        assert_eq!(*idx.last().unwrap(), 60_000);
        assert!(idx.windows(2).all(|w| w[0] < w[1]));
        // Evenly spaced: every gap is within one index of (n − 1)/(m − 1).
        let gap = 60_000.0 / (MAX_LINE_POINTS - 1) as f64;
        assert!(
            idx.windows(2)
                .all(|w| ((w[1] - w[0]) as f64 - gap).abs() <= 1.0)
        );
        assert_eq!(downsample_indices(5, MAX_LINE_POINTS), vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn the_plane_of_a_tilted_eight_is_found_and_projection_preserves_in_plane_distances() {
        // A Gerono eight in a plane spanned by two orthonormal, tilted vectors.
        let (s, c) = (0.6f64, 0.8f64);
        let e1 = [c, s, 0.0];
        let e2 = [-s * 0.5f64.sqrt(), c * 0.5f64.sqrt(), 0.5f64.sqrt()];
        let centre = [0.4, -0.2, 0.7];
        let path: Vec<[f64; 3]> = (0..600)
            .map(|k| {
                let u = std::f64::consts::TAU * k as f64 / 600.0;
                let (a, b) = (0.1 * u.sin(), 0.05 * (2.0 * u).sin());
                [0, 1, 2].map(|i| centre[i] + a * e1[i] + b * e2[i])
            })
            .collect();
        let plane = Plane::of(&path).unwrap();
        for (o, c) in plane.origin.iter().zip(centre) {
            assert!((o - c).abs() < 1e-12);
        }
        // Axis 1 is ±e1 (largest variance), axis 2 is ±e2.
        let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
        assert!((dot(plane.axes[0], e1).abs() - 1.0).abs() < 1e-9);
        assert!((dot(plane.axes[1], e2).abs() - 1.0).abs() < 1e-9);
        for k in [0usize, 77, 311] {
            let (x, y) = plane.project(&path[k]);
            let d = [0, 1, 2].map(|i| path[k][i] - centre[i]);
            assert!((x * x + y * y - dot(d, d)).abs() < 1e-12);
        }
    }

    #[test]
    fn degenerate_data_still_draws_every_plot_without_panicking() {
        use crate::sim::summary::{
            Condition, GridCell, InverseDynamics, OnlinePoint, OnlineSettle, Summary, SweepPoint,
            TrackingSetup, TrackingSpeedup,
        };
        let dir = tempfile::tempdir().unwrap();
        let nan = f64::NAN;
        let flat = vec![vec![0.3; 4]; 7];
        let input = ReportInput {
            summary: Summary {
                inverse_dynamics: Some(InverseDynamics {
                    source_dims: 32,
                    target_dims: 28,
                    rows: 4,
                    fits: vec![],
                    sweep: Sweep {
                        // A zero MSE has no place on a log axis and is left out.
                        points: vec![
                            SweepPoint {
                                latent_dim: 0,
                                mse_standardized: 0.0,
                            },
                            SweepPoint {
                                latent_dim: 1,
                                mse_standardized: 0.0,
                            },
                        ],
                        suggested_latent_dim: 1,
                        rule: "r".into(),
                    },
                }),
                tracking_speedup: Some(TrackingSpeedup {
                    burn_in_s: 3.0,
                    conditions: vec![Condition {
                        name: "analytic".into(),
                        rmse_m: 0.0,
                        max_error_m: 0.0,
                        learn_p99_us: None,
                        model_rmse_m: None,
                    }],
                    setup: TrackingSetup {
                        eight_center_m: [nan, 0.0, 0.0],
                        eight_size_m: 0.0,
                        eight_plane: String::new(),
                        eight_period_s: 0.0,
                        eight_tracked_s: 0.0,
                        burn_in_start: String::new(),
                        burn_in_start_posture_rad: Vec::new(),
                        burn_in_model_rmse_on_eight_m: nan,
                        burn_in_reach_m: Vec::new(),
                        placements: Vec::new(),
                    },
                    tracking_limit_m: 0.0,
                    // One cell, a non-finite one and a zero: drawn without panicking.
                    grid: vec![GridCell {
                        burn_in_s: 3.0,
                        placement: "paper".into(),
                        transfer: "guarded".into(),
                        learning: "stopped".into(),
                        rmse_m: nan,
                        max_error_m: 0.0,
                        model_rmse_m: None,
                    }],
                    analytic: Vec::new(),
                    transfers: Vec::new(),
                    online_curve: vec![
                        OnlinePoint {
                            t_s: 3.0,
                            transfer: "none".into(),
                            rmse_m: 0.0,
                        },
                        OnlinePoint {
                            t_s: nan,
                            transfer: "plain".into(),
                            rmse_m: 0.01,
                        },
                    ],
                    online_settle: vec![OnlineSettle {
                        transfer: "none".into(),
                        settled_s: Some(3.0),
                        final_rmse_m: nan,
                        ends_s: 3.0,
                    }],
                }),
                ..Summary::default()
            },
            inverse_dynamics: Some(IdTraces {
                t: vec![0.0, nan, 0.0, 0.0],
                target_joints: 7,
                q: Traces {
                    source: vec![vec![nan; 4]; 8],
                    target: flat.clone(),
                    direct: flat.clone(),
                    rough: vec![],
                },
                tau: Traces {
                    direct: vec![vec![1.0, nan, 2.0]],
                    ..Traces::default()
                },
            }),
            figure_transfer: Some(FigureTraces {
                desired_similarity: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
                desired_literal: vec![],
                achieved: vec![[nan, 0.0, 0.0]],
            }),
            tracking: Some(TrackingTraces {
                desired: vec![[0.1, 0.2, 0.3]; 50],
                conditions: vec![("analytic".into(), vec![[1e6, 0.0, 0.0]; 3])],
            }),
        };
        let drawn = render_all(dir.path(), &input).unwrap();
        let names: Vec<&str> = drawn.iter().map(|r| r.file_name).collect();
        // No rough traces: no rough plots; everything else is drawn.
        assert_eq!(
            names,
            [
                FIG3_DIRECT,
                FIG4_DIRECT,
                FIG5_SWEEP,
                FIG6_EIGHTS,
                TRANSFER_MAP,
                ONLINE_CURVE
            ]
        );
    }

    #[test]
    fn tick_labels_show_the_decimals_the_span_needs() {
        assert_eq!(tick_label(0.5, 1.3), "0.5");
        assert_eq!(tick_label(0.2, 0.5), "0.2");
        assert_eq!(tick_label(20.0, 40.0), "20");
        assert_eq!(tick_label(0.004, 0.02), "0.004");
        assert_eq!(tick_label(-0.0001, 1.0), "0");
        assert_eq!(log_tick_label(0.001), "1e-3");
    }

    #[test]
    fn non_finite_points_break_a_line_into_runs() {
        let runs = finite_runs([(0.0, 1.0), (1.0, f64::NAN), (2.0, 2.0), (3.0, 3.0)].into_iter());
        assert_eq!(runs, vec![vec![(0.0, 1.0)], vec![(2.0, 2.0), (3.0, 3.0)]]);
    }
}
