//! Rendering: the summary table `mantra demo` prints and the text of `report.md`. The verdicts
//! come from [`super::claims`]; nothing here decides one.

use super::claims::{discussion, guard_bound, sweep_shape, thresholds};
use super::format::{fixed_width, max_of, md_table, num, pct};
use crate::sim::plots::{self, Rendered};
use crate::sim::summary::{FitMethod, GridCell, Summary, TrackingSpeedup};
use std::fmt::Write as _;

/// The compact fixed-width table of the key numbers (printed by `mantra demo`).
pub fn summary_table(summary: &Summary) -> String {
    let mut rows: Vec<Vec<String>> = vec![vec![
        "experiment".into(),
        "quantity".into(),
        "ours".into(),
        "paper".into(),
    ]];
    let mut row = |e: &str, q: String, ours: String, paper: &str| {
        rows.push(vec![e.into(), q, ours, paper.into()]);
    };
    if let Some(id) = &summary.inverse_dynamics {
        for f in &id.fits {
            let label = format!(
                "{} J={}{}",
                f.method.as_str(),
                f.latent_dim,
                if f.auto { " auto" } else { "" }
            );
            let paper_mse = match f.method {
                FitMethod::Direct => "~1e-3 (raw)",
                FitMethod::Rough => "inaccurate",
            };
            row(
                "III-A",
                format!("{label}: MSE (std.)"),
                num(f.mse_standardized),
                paper_mse,
            );
            if let Some((_, v)) = max_of(&f.rmse_q_rad) {
                row("III-A", format!("{label}: worst RMSE q (rad)"), num(v), "");
            }
            if let Some((_, v)) = max_of(&f.rmse_tau_nm) {
                row(
                    "III-A",
                    format!("{label}: worst RMSE tau (N·m)"),
                    num(v),
                    "",
                );
            }
            if f.method == FitMethod::Rough {
                row(
                    "III-A",
                    format!("{label}: mean err (std) / std ratio"),
                    format!(
                        "{} / {}–{}",
                        num(f.mean_abs_error_standardized),
                        num(f.std_ratio_min),
                        num(f.std_ratio_max)
                    ),
                    "~0 / ~1",
                );
            }
        }
        if let Some(s) = sweep_shape(&id.sweep) {
            row(
                "III-A",
                "sweep: suggested J (best MSE)".into(),
                format!(
                    "{} ({} at J={})",
                    id.sweep.suggested_latent_dim,
                    num(s.best),
                    s.best_j
                ),
                "18 used",
            );
            row(
                "III-A",
                "sweep: curve flat from J".into(),
                s.flat_from
                    .map(|j| j.to_string())
                    .unwrap_or_else(|| "does not flatten".into()),
                "21",
            );
        }
    }
    if let Some(ft) = &summary.figure_transfer {
        row(
            "III-B",
            "RMSE vs similarity eight (m)".into(),
            num(ft.desired_similarity.rmse_m),
            "",
        );
        row(
            "III-B",
            "RMSE vs literal eight (m)".into(),
            num(ft.desired_literal.rmse_m),
            "Fig. 6a",
        );
    }
    if let Some(ts) = &summary.tracking_speedup {
        for c in &ts.conditions {
            row(
                "III-C",
                format!("{}: RMSE (m)", c.name),
                num(c.rmse_m),
                match c.name.as_str() {
                    "no_transfer_stopped" | "no_transfer_continued" => "fails",
                    "transfer_stopped" => "not perfect",
                    "transfer_continued" => "accurate",
                    _ => "",
                },
            );
        }
        let settle = |t: &str| {
            ts.online_settle
                .iter()
                .find(|s| s.transfer == t)
                .map(|s| match s.settled_s {
                    Some(v) => format!("{} s", num(v)),
                    None => format!("not by {} s", num(s.ends_s)),
                })
                .unwrap_or_else(|| "—".into())
        };
        row(
            "III-C",
            "online: within limit from (none/plain/guarded)".into(),
            format!(
                "{} / {} / {}",
                settle("none"),
                settle("plain"),
                settle("guarded")
            ),
            "20–240 s / 3 s",
        );
        let guarded = guarded_cells(ts);
        if !guarded.is_empty() {
            let within = guarded
                .iter()
                .filter(|(_, g, n)| *g <= guard_bound(*n))
                .count();
            let better = guarded
                .iter()
                .filter(|(_, g, n)| *n >= thresholds::HELP_FACTOR * *g)
                .count();
            row(
                "III-C",
                "map: guarded within bound / 2x better".into(),
                format!("{within} / {better} of {}", guarded.len()),
                "",
            );
        }
    }
    if let Some(b) = &summary.breakdown {
        for p in &b.pairs {
            row(
                "breakdown",
                format!("{}: held-out MSE direct / LPA (K)", p.name),
                format!(
                    "{} / {} ({})",
                    num(p.holdout_direct_standardized),
                    num(p.holdout_lpa_standardized),
                    p.lpa_clusters
                ),
                "",
            );
            row(
                "breakdown",
                format!(
                    "{}: FK mm, {} / {} own / +direct / +LPA",
                    p.name, b.few_rows, b.many_rows
                ),
                format!(
                    "{} / {} / {} / {}",
                    num(1e3 * p.fk_own_few_m),
                    num(1e3 * p.fk_own_many_m),
                    num(1e3 * p.fk_few_plus_direct_m),
                    num(1e3 * p.fk_few_plus_lpa_m)
                ),
                "",
            );
        }
    }
    let claims = discussion(summary);
    for c in &claims {
        row(
            "claims",
            format!("{}. {}", c.number, c.short),
            c.verdict.to_string(),
            "",
        );
    }
    fixed_width(&rows)
}

fn embed(out: &mut String, rendered: &[Rendered], file: &str) {
    if let Some(r) = rendered.iter().find(|r| r.file_name == file) {
        let _ = writeln!(out, "![{}]({})\n", r.caption, r.file_name);
    }
}

/// The text of `report.md`.
pub(super) fn report_markdown(summary: &Summary, rendered: &[Rendered]) -> String {
    let mut o = String::new();
    o.push_str(
        "# mantra: alignment-based transfer learning between robot models\n\n\
         A reproduction of the experiments of Bócsi, Csató and Peters, *Alignment-based \
         Transfer Learning for Robot Models* (2013), Section III, run by `mantra demo` \
         through the mantra service on simulated arms: a Barrett WAM (7 DoF, 500 Hz) and a \
         Master-arm stand-in (8 DoF, 480 Hz; its geometry is documented in docs/user-guide.md, The simulator, because \
         the Sarcos Master's is not public). Every verdict below follows from the numbers by \
         the threshold written beside it.\n\n",
    );
    o.push_str("## Key numbers\n\n```text\n");
    o.push_str(&summary_table(summary));
    o.push_str("```\n\n## Setup\n\n");
    if let Some(id) = &summary.inverse_dynamics {
        let _ = writeln!(
            o,
            "- **III-A, inverse dynamics with direct correspondence.** Both arms track their \
             own trefoil knot at the same speed; the recordings are resampled with cubic \
             splines to common times, giving {} paired rows of q, q̇, q̈ and τ ({} Master \
             columns, {} WAM columns). Both are reduced by PCA to J dimensions, a linear map \
             between the latent spaces is fitted by direct correspondence (least squares on \
             the pairs) and, for contrast, by rough alignment (matching the latent Gaussians, \
             no pairs); the Master's rows are transferred into the WAM's space and compared \
             with the WAM's own rows. A held-out sweep over J shows where the error stops \
             falling.",
            id.rows, id.source_dims, id.target_dims
        );
    }
    if let Some(ft) = &summary.figure_transfer {
        let _ = writeln!(
            o,
            "- **III-B, direct figure transfer.** With {} Master joints and {} WAM joints \
             enabled, kinematic data (joints and end-effector position) of both arms' trefoils \
             are aligned by direct correspondence at J = {}. The Master draws a figure eight \
             with its analytic controller; its joint trajectory is transferred and played on \
             the WAM. The WAM's path is compared with two desired eights: the paper's (the \
             eight the WAM's analytic controller draws from its trefoil's start posture, \
             *literal*) and the Master's eight mapped by the scale and offset between the two \
             trefoils (*similarity*).",
            ft.source_joints, ft.target_joints, ft.latent_dim
        );
    }
    if let Some(ts) = &summary.tracking_speedup {
        let st = &ts.setup;
        let _ = writeln!(
            o,
            "- **III-C, speeding up tracking-control learning.** The WAM (4 joints) makes {} s \
             of quasi-random motion from {}; a sparse GP learns its forward kinematics from \
             those rows. Rough alignment between the Master's trefoil data and those {} s \
             yields transferred samples that train the GP further; the GP-based task-space \
             controller then tracks the paper's figure eight: centred at the trefoil's start \
             point ({} m), in the {} plane, amplitude {} m (the largest inside the trefoil's \
             bounding box), period {} s, {} s tracked, with learning stopped or continued. \
             *Plain* transfer is the paper's (skewness signs, the transferred rows weighted like \
             the arm's own); *guarded* transfer chooses the signs from the data (consistency \
             with a model of the burn-in), gives the transferred rows a noise of their own, \
             fitted by the marginal likelihood, and keeps them only if they help predict the \
             burn-in's own rows held out in blocks (the transfer guard). The burn-in-only model's own error on the \
             eight's postures is {} m. A transfer map repeats every condition over burn-in \
             lengths and eights of other sizes, and an online curve follows learning while \
             tracking.",
            num(ts.burn_in_s),
            st.burn_in_start,
            num(ts.burn_in_s),
            st.eight_center_m.map(num).join(", "),
            st.eight_plane,
            num(st.eight_size_m),
            num(st.eight_period_s),
            num(st.eight_tracked_s),
            num(st.burn_in_model_rmse_on_eight_m)
        );
    }
    o.push_str("\n## Results\n\n");

    if let Some(id) = &summary.inverse_dynamics {
        o.push_str("### III-A: inverse dynamics\n\n");
        let rows: Vec<Vec<String>> = id
            .fits
            .iter()
            .map(|f| {
                vec![
                    f.method.as_str().into(),
                    f.latent_dim.to_string(),
                    if f.auto { "yes" } else { "no" }.into(),
                    format!("`{}`", f.alignment_id),
                    num(f.mse_standardized),
                    num(f.mean_abs_error_standardized),
                    format!("{}–{}", num(f.std_ratio_min), num(f.std_ratio_max)),
                ]
            })
            .collect();
        o.push_str(&md_table(
            &[
                "method",
                "J",
                "auto",
                "alignment",
                "MSE (standardized)",
                "mean error (std)",
                "std ratio",
            ],
            &rows,
        ));
        o.push('\n');
        let joints = id
            .fits
            .iter()
            .map(|f| f.rmse_q_rad.len().max(f.rmse_tau_nm.len()))
            .max()
            .unwrap_or(0);
        if joints > 0 {
            let mut header = vec!["joint".to_string()];
            for f in &id.fits {
                let l = format!("{} J={}", f.method.as_str(), f.latent_dim);
                header.push(format!("{l} q (rad)"));
                header.push(format!("{l} τ (N·m)"));
            }
            let rows: Vec<Vec<String>> = (0..joints)
                .map(|j| {
                    let mut r = vec![(j + 1).to_string()];
                    for f in &id.fits {
                        let get = |v: &[f64]| v.get(j).map(|&x| num(x)).unwrap_or_default();
                        r.push(get(&f.rmse_q_rad));
                        r.push(get(&f.rmse_tau_nm));
                    }
                    r
                })
                .collect();
            o.push_str("RMSE per WAM joint of the transferred rows:\n\n");
            let header: Vec<&str> = header.iter().map(String::as_str).collect();
            o.push_str(&md_table(&header, &rows));
            o.push('\n');
        }
        for f in [
            plots::FIG3_DIRECT,
            plots::FIG3_ROUGH,
            plots::FIG4_DIRECT,
            plots::FIG4_ROUGH,
        ] {
            embed(&mut o, rendered, f);
        }
        let _ = writeln!(
            o,
            "Sweep over J (held-out MSE, standardized units); suggested J = {} by the rule: \
             {}.\n",
            id.sweep.suggested_latent_dim, id.sweep.rule
        );
        let rows: Vec<Vec<String>> = id
            .sweep
            .points
            .iter()
            .map(|p| vec![p.latent_dim.to_string(), num(p.mse_standardized)])
            .collect();
        o.push_str(&md_table(&["J", "held-out MSE"], &rows));
        o.push('\n');
        embed(&mut o, rendered, plots::FIG5_SWEEP);
    }
    if let Some(ft) = &summary.figure_transfer {
        o.push_str("### III-B: direct figure transfer\n\n");
        let rows = vec![
            vec![
                "similarity-mapped Master eight".into(),
                num(ft.desired_similarity.rmse_m),
                num(ft.desired_similarity.max_error_m),
            ],
            vec![
                "literal (paper's definition)".into(),
                num(ft.desired_literal.rmse_m),
                num(ft.desired_literal.max_error_m),
            ],
        ];
        o.push_str(&md_table(
            &["desired eight", "RMSE (m)", "max error (m)"],
            &rows,
        ));
        let _ = writeln!(
            o,
            "\n{} transferred samples were clamped at the WAM's joint limits.\n",
            ft.clamped
        );
    }
    if let Some(ts) = &summary.tracking_speedup {
        tracking_section(&mut o, ts, rendered);
    }
    if rendered.iter().any(|r| r.file_name == plots::FIG6_EIGHTS) {
        o.push_str("### Figure eights (III-B and III-C)\n\n");
        embed(&mut o, rendered, plots::FIG6_EIGHTS);
    }

    if let Some(b) = &summary.breakdown {
        breakdown_section(&mut o, b, rendered);
    }
    o.push_str("## Discussion\n\nEach claim of the paper, our numbers, and a verdict by the stated threshold.\n\n");
    for c in discussion(summary) {
        let _ = writeln!(o, "### {}. {}\n", c.number, c.title);
        let _ = writeln!(o, "- **Paper:** {}.", c.paper);
        let _ = writeln!(o, "- **Ours:** {}.", c.ours);
        let _ = writeln!(o, "- **Verdict: {}** ({}).", c.verdict, c.rule);
        if let Some(r) = &c.reason {
            let _ = writeln!(o, "- **Why:** {r}.");
        }
        o.push('\n');
    }

    if !summary.timings_s.is_empty() {
        o.push_str("## Stage timings\n\n");
        let rows: Vec<Vec<String>> = summary
            .timings_s
            .iter()
            .map(|(k, v)| vec![format!("`{k}`"), num(*v)])
            .collect();
        o.push_str(&md_table(&["stage", "seconds"], &rows));
        // Stages nest (a run's total contains its experiments), so the sum would count twice.
        if let Some(total) = summary.timings_s.get("total") {
            let _ = writeln!(o, "\nTotal (wall clock): {} s.", num(*total));
        }
    }
    o
}

/// The breakdown study: its setup, one table row per pair, and the plot.
fn breakdown_section(o: &mut String, b: &crate::sim::summary::Breakdown, rendered: &[Rendered]) {
    let _ = writeln!(
        o,
        "## Where the linear map breaks down\n\n\
         Not in the paper: its open question. The source is the WAM-4; each target arm moves \
         the same joint motion ({} rows at 50 Hz, noise 1 mrad / 1 mm), so the pairs are exact \
         and only the arm differs. Both maps use q + x, y, z at J = {}: the direct linear map \
         and LPA (local linear maps blended by a Gaussian mixture, K chosen on held-out rows). \
         *Held-out*: MSE on the last 20 % of the rows (target standardized units), both maps \
         fitted on the first 80 %. *Figure*: a held-out joint-space Lissajous motion of the \
         source ({} rows) transferred; the target's end effector at the transferred joints \
         against its true path (RMSE). *FK*: exact GPs q → x, y, z on {} evenly spaced own \
         rows, on {}, and on {} plus {} transferred source rows, scored on the target's \
         held-out motion (RMSE). See `sim::experiments::breakdown` for the family.\n",
        b.motion_rows,
        b.latent_dim,
        b.test_rows,
        b.few_rows,
        b.many_rows,
        b.few_rows,
        b.transferred_rows
    );
    let rows: Vec<Vec<String>> = b
        .pairs
        .iter()
        .map(|p| {
            vec![
                p.name.clone(),
                p.lpa_clusters.to_string(),
                num(p.holdout_direct_standardized),
                num(p.holdout_lpa_standardized),
                num(1e3 * p.figure_direct_m),
                num(1e3 * p.figure_lpa_m),
                num(1e3 * p.fk_own_few_m),
                num(1e3 * p.fk_own_many_m),
                num(1e3 * p.fk_few_plus_direct_m),
                num(1e3 * p.fk_few_plus_lpa_m),
            ]
        })
        .collect();
    o.push_str(&md_table(
        &[
            "pair",
            "LPA K",
            "held-out direct",
            "held-out LPA",
            "figure direct (mm)",
            "figure LPA (mm)",
            "FK own few (mm)",
            "FK own many (mm)",
            "FK few + direct (mm)",
            "FK few + LPA (mm)",
        ],
        &rows,
    ));
    o.push('\n');
    embed(o, rendered, crate::sim::plots::BREAKDOWN);
}

/// The guarded cells of the transfer map with their no-transfer counterparts:
/// `(cell, guarded RMSE, none RMSE)`.
fn guarded_cells(ts: &TrackingSpeedup) -> Vec<(&GridCell, f64, f64)> {
    ts.grid
        .iter()
        .filter(|c| c.transfer == "guarded")
        .filter_map(|g| {
            ts.grid
                .iter()
                .find(|n| {
                    n.transfer == "none"
                        && n.burn_in_s == g.burn_in_s
                        && n.placement == g.placement
                        && n.learning == g.learning
                })
                .map(|n| (g, g.rmse_m, n.rmse_m))
        })
        .collect()
}

/// III-C's section of `report.md`: the conditions, the transfers, the transfer map and the
/// online curve.
fn tracking_section(o: &mut String, ts: &TrackingSpeedup, rendered: &[Rendered]) {
    o.push_str("### III-C: speeding up tracking-control learning\n\n");
    let rows: Vec<Vec<String>> = ts
        .conditions
        .iter()
        .map(|c| {
            vec![
                c.name.clone(),
                num(c.rmse_m),
                num(c.max_error_m),
                c.model_rmse_m.map(num).unwrap_or_else(|| "—".into()),
                c.learn_p99_us.map(num).unwrap_or_else(|| "—".into()),
            ]
        })
        .collect();
    o.push_str(&md_table(
        &[
            "condition",
            "RMSE (m)",
            "max error (m)",
            "model's own error on the eight (m)",
            "Learn p99 (µs)",
        ],
        &rows,
    ));
    let _ = writeln!(
        o,
        "\nTracking limit of the verdicts: {} m. Burn-in reach (largest end-effector distance \
         from the start point): {}.\n",
        num(ts.tracking_limit_m),
        ts.setup
            .burn_in_reach_m
            .iter()
            .map(|(b, r)| format!("{} m after {} s", num(*r), num(*b)))
            .collect::<Vec<_>>()
            .join(", ")
    );
    if !ts.transfers.is_empty() {
        o.push_str("The transfers (rough alignment, J = 7, Master-5 trefoil → WAM-4 burn-in):\n\n");
        let rows: Vec<Vec<String>> = ts
            .transfers
            .iter()
            .map(|t| {
                vec![
                    num(t.burn_in_s),
                    t.transfer.clone(),
                    t.sign_policy.clone(),
                    t.sign_search
                        .as_ref()
                        .map(|s| {
                            format!(
                                "{}: {} (runner-up {}, margin {})",
                                s.criterion,
                                num(s.score),
                                num(s.runner_up_score),
                                pct(s.margin_relative)
                            )
                        })
                        .unwrap_or_else(|| "—".into()),
                    num(t.rows_fk_rmse_m),
                    format!(
                        "{} / {}",
                        num(t.own_noise_variance),
                        t.transferred_noise_variance.map_or("—".into(), num)
                    ),
                    format!(
                        "{} / {}",
                        t.transferred_rows_kept, t.transferred_rows_filtered
                    ),
                    t.guard
                        .as_ref()
                        .map(|g| {
                            format!(
                                "{} alone, {} with; {}",
                                num(g.own_only_nmse),
                                num(g.with_transfer_nmse),
                                if g.transfer_kept { "kept" } else { "dropped" }
                            )
                        })
                        .unwrap_or_else(|| "—".into()),
                ]
            })
            .collect();
        o.push_str(&md_table(
            &[
                "burn-in (s)",
                "transfer",
                "signs",
                "sign search",
                "rows' error vs true kinematics (m)",
                "noise own / transferred (std.)",
                "rows kept / filtered",
                "guard: held-out nMSE of the burn-in",
            ],
            &rows,
        ));
        o.push('\n');
    }
    if !ts.grid.is_empty() {
        o.push_str(
            "The transfer map (tracking RMSE, m; guarded cells marked * exceed the bound \
             max(1.25 × none, none + 1 mm)):\n\n",
        );
        let mut keys: Vec<(f64, String)> = Vec::new();
        for c in &ts.grid {
            let k = (c.burn_in_s, c.placement.clone());
            if !keys.contains(&k) {
                keys.push(k);
            }
        }
        let get = |b: f64, p: &str, t: &str, l: &str| {
            ts.grid
                .iter()
                .find(|c| {
                    c.burn_in_s == b && c.placement == p && c.transfer == t && c.learning == l
                })
                .map(|c| c.rmse_m)
        };
        let rows: Vec<Vec<String>> = keys
            .iter()
            .map(|(b, p)| {
                let mut r = vec![num(*b), p.clone()];
                for l in ["stopped", "continued"] {
                    let none = get(*b, p, "none", l);
                    for t in ["none", "plain", "guarded"] {
                        let v = get(*b, p, t, l);
                        let mark = match (t, v, none) {
                            ("guarded", Some(g), Some(n)) if g > guard_bound(n) => "*",
                            _ => "",
                        };
                        r.push(v.map(|v| format!("{}{mark}", num(v))).unwrap_or_default());
                    }
                }
                r
            })
            .collect();
        o.push_str(&md_table(
            &[
                "burn-in (s)",
                "eight",
                "none, stopped",
                "plain, stopped",
                "guarded, stopped",
                "none, continued",
                "plain, continued",
                "guarded, continued",
            ],
            &rows,
        ));
        o.push('\n');
        let places: Vec<String> = ts
            .setup
            .placements
            .iter()
            .map(|p| format!("{} (A = {} m)", p.name, num(p.amplitude_m)))
            .collect();
        let _ = writeln!(o, "Eights: {}.\n", places.join(", "));
        embed(o, rendered, plots::TRANSFER_MAP);
    }
    if !ts.online_settle.is_empty() {
        o.push_str("The online curve (learning continued while tracking the paper's eight):\n\n");
        let rows: Vec<Vec<String>> = ts
            .online_settle
            .iter()
            .map(|s| {
                vec![
                    s.transfer.clone(),
                    s.settled_s
                        .map(num)
                        .unwrap_or_else(|| "not within the limit at the end".into()),
                    num(s.final_rmse_m),
                    num(s.ends_s),
                ]
            })
            .collect();
        o.push_str(&md_table(
            &[
                "transfer",
                "within the limit from (s of learning)",
                "last loop's RMSE (m)",
                "curve ends (s)",
            ],
            &rows,
        ));
        o.push('\n');
        embed(o, rendered, plots::ONLINE_CURVE);
    }
}
