//! Four panels laid out like Fig. 7 of the paper: [a] ω, [b] θ, [c] q_y, [d] τ.

use std::path::Path;
use std::sync::Once;

use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::FontStyle;
use porter_config::Bounds;

use porter_simrobot::paper::Trajectory;

const FONT: &str = "sans-serif";

#[derive(Debug, thiserror::Error)]
#[error("plotting {path}: {reason}")]
pub struct PlotError {
    path: String,
    reason: String,
}

fn register_font() {
    static ONCE: Once = Once::new();
    // A font shipped in a crate, so the plot needs nothing from the system.
    ONCE.call_once(|| {
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
    });
}

struct Series<'a> {
    label: &'a str,
    color: RGBColor,
    points: Vec<(f64, f64)>,
    dashed: bool,
}

/// A lower and an upper bound over `x`, dashed grey, one legend entry for both.
fn bound_lines(lo: f64, hi: f64, x: (f64, f64)) -> [Series<'static>; 2] {
    let grey = RGBColor(90, 90, 90);
    [("bounds", lo), ("", hi)].map(|(label, y)| Series {
        label,
        color: grey,
        points: vec![(x.0, y), (x.1, y)],
        dashed: true,
    })
}

/// ZOH steps of a per-sample reference, drawn as a staircase.
fn staircase(
    tr: &Trajectory,
    f: impl Fn(&porter_simrobot::paper::Row) -> f64,
    t_end: f64,
) -> Vec<(f64, f64)> {
    let mut pts = Vec::new();
    for (i, r) in tr.samples.iter().enumerate() {
        let t_next = tr.samples.get(i + 1).map_or(t_end, |n| n.t);
        pts.push((r.t, f(r)));
        pts.push((t_next, f(r)));
    }
    pts
}

pub fn write_png(
    tr: &Trajectory,
    bounds: &Bounds,
    title: &str,
    path: &Path,
) -> Result<(), PlotError> {
    register_font();
    let err = plot_error(path);
    let t_end = tr.fine.last().map_or(1.0, |r| r.t);
    let (root, body) = titled_canvas(path, (1400, 1000), title)?;
    let panels = body.split_evenly((2, 2));

    let fine = |f: fn(&porter_simrobot::paper::Row) -> f64| {
        tr.fine.iter().map(|r| (r.t, f(r))).collect::<Vec<_>>()
    };
    let blue = RGBColor(31, 119, 180);
    let red = RGBColor(214, 39, 40);
    let green = RGBColor(44, 160, 44);
    let magenta = RGBColor(200, 0, 200);
    let grey = RGBColor(90, 90, 90);

    let specs: [(&str, &str, SeriesLabelPosition, Vec<Series>); 4] = [
        (
            "[a] turning angular velocity",
            "ω [rad/s]",
            SeriesLabelPosition::LowerRight,
            vec![
                Series {
                    label: "ω",
                    color: blue,
                    points: fine(|r| r.omega),
                    dashed: false,
                },
                Series {
                    label: "ω_ref (MPC output)",
                    color: red,
                    points: staircase(tr, |r| r.omega_ref, t_end),
                    dashed: false,
                },
                Series {
                    label: "ω_refc",
                    color: grey,
                    points: fine(|r| r.omega_refc),
                    dashed: true,
                },
            ],
        ),
        (
            "[b] roll angle",
            "θ [rad]",
            SeriesLabelPosition::UpperRight,
            [
                Series {
                    label: "θ",
                    color: blue,
                    points: fine(|r| r.theta),
                    dashed: false,
                },
                Series {
                    label: "θ_ref",
                    color: red,
                    points: staircase(tr, |r| r.theta_ref, t_end),
                    dashed: false,
                },
            ]
            .into_iter()
            .chain(bound_lines(
                bounds.theta_ref_min,
                bounds.theta_ref_max,
                (0.0, t_end),
            ))
            .collect(),
        ),
        (
            "[c] zero moment point",
            "q_y [m]",
            SeriesLabelPosition::UpperRight,
            [
                Series {
                    label: "q_y linear (26)",
                    color: green,
                    points: fine(|r| r.q_y),
                    dashed: false,
                },
                Series {
                    label: "q_y nonlinear (3)",
                    color: magenta,
                    points: fine(|r| r.q_y_nl),
                    dashed: false,
                },
            ]
            .into_iter()
            .chain(bound_lines(bounds.q_y_min, bounds.q_y_max, (0.0, t_end)))
            .collect(),
        ),
        (
            "[d] actuator torque",
            "τ [N·m]",
            SeriesLabelPosition::UpperRight,
            [
                Series {
                    label: "τ linear (28)",
                    color: green,
                    points: fine(|r| r.tau),
                    dashed: false,
                },
                Series {
                    label: "τ nonlinear (27)",
                    color: magenta,
                    points: fine(|r| r.tau_nl),
                    dashed: false,
                },
            ]
            .into_iter()
            .chain(bound_lines(bounds.tau_min, bounds.tau_max, (0.0, t_end)))
            .collect(),
        ),
    ];

    for (area, (caption, ylabel, legend_at, series)) in panels.iter().zip(specs) {
        draw_panel(area, caption, ylabel, legend_at, series, (0.0, t_end), path)?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// What went wrong plotting `path`, from a plotters error.
fn plot_error(path: &Path) -> impl Fn(&dyn std::fmt::Display) -> PlotError + '_ {
    move |e| PlotError {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

/// A drawing area of a PNG file.
type Canvas<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// A white `size` canvas on `path` with `title` across its top: the root (to present) and the
/// area below the title.
fn titled_canvas<'a>(
    path: &'a Path,
    size: (u32, u32),
    title: &str,
) -> Result<(Canvas<'a>, Canvas<'a>), PlotError> {
    let err = plot_error(path);
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let (head, body) = root.split_vertically(40);
    head.draw(&Text::new(
        title.to_owned(),
        (20, 10),
        (FONT, 24).into_font(),
    ))
    .map_err(|e| err(&e))?;
    Ok((root, body))
}

/// A chart on `area` over `x` × `y` in the house style: the caption, the axes' labels, a light
/// mesh; `(margin, y label area)` in pixels.
#[allow(clippy::too_many_arguments)]
fn styled_chart<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, plotters::coord::Shift>,
    caption: &str,
    x_desc: &str,
    y_desc: &str,
    x: (f64, f64),
    y: (f64, f64),
    (margin, y_label): (u32, u32),
    path: &Path,
) -> Result<ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>, PlotError> {
    let err = plot_error(path);
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FONT, 20))
        .margin(margin)
        .x_label_area_size(40)
        .y_label_area_size(y_label)
        .build_cartesian_2d(x.0..x.1, y.0..y.1)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 16))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| err(&e))?;
    Ok(chart)
}

/// A panel of a multi-panel figure: [`styled_chart`] over t [s] = `x`, its y range `y` padded
/// by 8 %.
fn panel_chart<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, plotters::coord::Shift>,
    caption: &str,
    ylabel: &str,
    x: (f64, f64),
    (lo, hi): (f64, f64),
    path: &Path,
) -> Result<ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>, PlotError> {
    let pad = 0.08 * (hi - lo).max(1e-6);
    styled_chart(
        area,
        caption,
        "t [s]",
        ylabel,
        x,
        (lo - pad, hi + pad),
        (12, 70),
        path,
    )
}

/// One panel of [`Series`] over `x` (its y range fitted to them, padded), with a legend of the
/// labelled ones at `legend_at`.
fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    caption: &str,
    ylabel: &str,
    legend_at: SeriesLabelPosition,
    series: Vec<Series>,
    x: (f64, f64),
    path: &Path,
) -> Result<(), PlotError> {
    let err = plot_error(path);
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for s in &series {
        for &(_, y) in &s.points {
            lo = lo.min(y);
            hi = hi.max(y);
        }
    }
    let mut chart = panel_chart(area, caption, ylabel, (x.0, x.1), (lo, hi), path)?;
    for s in series {
        let style = ShapeStyle::from(&s.color).stroke_width(2);
        let anno = if s.dashed {
            chart
                .draw_series(DashedLineSeries::new(s.points, 8, 6, style))
                .map_err(|e| err(&e))?
        } else {
            chart
                .draw_series(LineSeries::new(s.points, style))
                .map_err(|e| err(&e))?
        };
        if !s.label.is_empty() {
            let c = s.color;
            anno.label(s.label).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
            });
        }
    }
    chart
        .configure_series_labels()
        .position(legend_at)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FONT, 14))
        .draw()
        .map_err(|e| err(&e))?;
    Ok(())
}

/// Control's roll feedback on the whole robot, `t` [s] from the turn's start within `x`:
/// [a] θ̇ of the plant and θ̇ the roll PD took (the roll observer's, `theta_dot_fb`), [b] the
/// posture torque control asked for (τ_ff + τ_fb) and its PD share τ_fb, the τ bounds dashed.
/// Rows of (t, θ̇ plant, θ̇ PD, τ_ff, τ_fb).
pub fn write_roll_feedback_png(
    rows: &[(f64, f64, f64, f64, f64)],
    bounds: &Bounds,
    x: (f64, f64),
    title: &str,
    path: &Path,
) -> Result<(), PlotError> {
    register_font();
    let err = plot_error(path);
    let (root, body) = titled_canvas(path, (1400, 900), title)?;
    let panels = body.split_evenly((2, 1));
    let inside: Vec<_> = rows.iter().filter(|r| r.0 >= x.0 && r.0 <= x.1).collect();
    let line = |f: fn(&(f64, f64, f64, f64, f64)) -> f64| {
        inside.iter().map(|r| (r.0, f(r))).collect::<Vec<_>>()
    };
    let blue = RGBColor(31, 119, 180);
    let red = RGBColor(214, 39, 40);
    let magenta = RGBColor(200, 0, 200);
    let rate = vec![
        Series {
            label: "θ̇ of the plant",
            color: blue,
            points: line(|r| r.1),
            dashed: false,
        },
        Series {
            label: "θ̇ the roll PD took (roll observer)",
            color: red,
            points: line(|r| r.2),
            dashed: false,
        },
    ];
    let torque = [
        Series {
            label: "τ asked for (τ_ff + τ_fb)",
            color: magenta,
            points: line(|r| r.3 + r.4),
            dashed: false,
        },
        Series {
            label: "τ_fb (the PD)",
            color: red,
            points: line(|r| r.4),
            dashed: false,
        },
    ]
    .into_iter()
    .chain(bound_lines(bounds.tau_min, bounds.tau_max, x))
    .collect();
    draw_panel(
        &panels[0],
        "[a] roll rate",
        "θ̇ [rad/s]",
        SeriesLabelPosition::UpperRight,
        rate,
        x,
        path,
    )?;
    draw_panel(
        &panels[1],
        "[b] posture torque control asks for",
        "τ [N·m]",
        SeriesLabelPosition::UpperRight,
        torque,
        x,
        path,
    )?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// The roll loop's step response on the whole robot against the closed loop (6) it is tuned
/// to: rows of (t [s], θ_ref, θ (plant), θ of (6)) [rad].
pub fn write_roll_step_png(
    omega_r: f64,
    zeta_r: f64,
    rows: &[(f64, f64, f64, f64)],
    path: &Path,
) -> Result<(), PlotError> {
    register_font();
    let err = plot_error(path);
    let t_end = rows.last().map_or(1.0, |r| r.0);
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for r in rows {
        for y in [r.1, r.2, r.3] {
            lo = lo.min(y);
            hi = hi.max(y);
        }
    }
    let pad = 0.08 * (hi - lo).max(1e-6);
    let root = BitMapBackend::new(path, (1000, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let caption = format!(
        "roll loop step response: whole robot vs (6) (ω_r = {:.2} rad/s, ζ_r = {zeta_r})",
        omega_r
    );
    let mut chart = styled_chart(
        &root,
        &caption,
        "t [s]",
        "θ [rad]",
        (0.0, t_end),
        ((lo - pad), (hi + pad)),
        (16, 70),
        path,
    )?;
    type Pick = fn(&(f64, f64, f64, f64)) -> f64;
    let series: [(&str, RGBColor, Pick, bool); 3] = [
        ("θ_ref", RGBColor(90, 90, 90), |r| r.1, true),
        ("θ of (6)", RGBColor(214, 39, 40), |r| r.3, false),
        (
            "θ (plant, roll 2-DOF control)",
            RGBColor(31, 119, 180),
            |r| r.2,
            false,
        ),
    ];
    for (label, color, f, dashed) in series {
        let pts: Vec<(f64, f64)> = rows.iter().map(|r| (r.0, f(r))).collect();
        let style = ShapeStyle::from(&color).stroke_width(2);
        let anno = if dashed {
            chart
                .draw_series(DashedLineSeries::new(pts, 8, 6, style))
                .map_err(|e| err(&e))?
        } else {
            chart
                .draw_series(LineSeries::new(pts, style))
                .map_err(|e| err(&e))?
        };
        anno.label(label).legend(move |(x, y)| {
            PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
        });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FONT, 14))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// fig7 planned by several MPC presets, one line each, on the 1 ms grid: [a] ω, [b] θ,
/// [c] q_y by (3), [d] τ by (27), the bounds dashed.
pub fn write_compare_png(
    runs: &[(&str, &Trajectory)],
    bounds: &Bounds,
    title: &str,
    path: &Path,
) -> Result<(), PlotError> {
    register_font();
    let err = plot_error(path);
    let t_end = runs
        .iter()
        .filter_map(|(_, tr)| tr.fine.last().map(|r| r.t))
        .fold(0.0f64, f64::max)
        .clamp(0.1, 1.5);
    let (root, body) = titled_canvas(path, (1400, 1000), title)?;
    let panels = body.split_evenly((2, 2));
    let colors = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(255, 127, 14),
    ];
    let grey = RGBColor(90, 90, 90);
    type Pick = fn(&porter_simrobot::paper::Row) -> f64;
    type Panel<'a> = (&'a str, &'a str, Pick, Option<(f64, f64)>);
    let specs: [Panel; 4] = [
        (
            "[a] turning angular velocity ω",
            "ω [rad/s]",
            |r| r.omega,
            None,
        ),
        (
            "[b] roll angle θ",
            "θ [rad]",
            |r| r.theta,
            Some((bounds.theta_ref_min, bounds.theta_ref_max)),
        ),
        (
            "[c] zero moment point, nonlinear (3)",
            "q_y [m]",
            |r| r.q_y_nl,
            Some((bounds.q_y_min, bounds.q_y_max)),
        ),
        (
            "[d] actuator torque, nonlinear (27)",
            "τ [N·m]",
            |r| r.tau_nl,
            Some((bounds.tau_min, bounds.tau_max)),
        ),
    ];
    for (area, (caption, ylabel, pick, bound)) in panels.iter().zip(specs) {
        let series: Vec<Vec<(f64, f64)>> = runs
            .iter()
            .map(|(_, tr)| {
                tr.fine
                    .iter()
                    .filter(|r| r.t <= t_end)
                    .map(|r| (r.t, pick(r)))
                    .collect()
            })
            .collect();
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for p in series.iter().flatten() {
            lo = lo.min(p.1);
            hi = hi.max(p.1);
        }
        if let Some((blo, bhi)) = bound {
            // Show the bound the signal approaches, not the far one.
            if lo < 0.0 {
                lo = lo.min(blo);
            }
            if hi > 0.0 {
                hi = hi.max(bhi);
            }
        }
        let mut chart = panel_chart(area, caption, ylabel, (0.0, t_end), (lo, hi), path)?;
        for (i, ((name, _), pts)) in runs.iter().zip(series).enumerate() {
            let c = colors[i % colors.len()];
            chart
                .draw_series(LineSeries::new(pts, ShapeStyle::from(&c).stroke_width(2)))
                .map_err(|e| err(&e))?
                .label(*name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                });
        }
        if let Some((blo, bhi)) = bound {
            for y in [blo, bhi] {
                if chart.y_range().contains(&y) {
                    chart
                        .draw_series(DashedLineSeries::new(
                            vec![(0.0, y), (t_end, y)],
                            8,
                            6,
                            ShapeStyle::from(&grey).stroke_width(2),
                        ))
                        .map_err(|e| err(&e))?;
                }
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 14))
            .draw()
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// A baggage run's identification: the estimate with its ±2σ band, the true bag and the mass
/// the MPC planned with, over the whole run (t = 0 at the turn start); the wiggle's span
/// shaded. The turn itself is in `<scenario>.png` (the four panels of Fig. 7).
pub fn write_payload_png(
    cfg: &porter_config::Config,
    sc: porter_simrobot::paper::Scenario,
    _tr: &Trajectory,
    obs: &[porter_simrobot::scenario::PayloadObservation],
    path: &Path,
) -> Result<(), PlotError> {
    register_font();
    let err = plot_error(path);
    let (t0, t1) = (
        obs.first().map_or(0.0, |p| p.t),
        obs.last().map_or(1.0, |p| p.t),
    );
    let hi = cfg.payload.max_mass * 1.3 + 1.0;
    let root = BitMapBackend::new(path, (1100, 550)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let caption = format!(
        "{}: the bag's mass, identified (design {})",
        sc.title(),
        cfg.payload.design.name()
    );
    let mut chart = styled_chart(
        &root,
        &caption,
        "t [s] (0: the turn starts)",
        "bag [kg]",
        (t0, t1),
        (-1.0, hi),
        (16, 60),
        path,
    )?;
    // The wiggle's samples, shaded.
    let shade = RGBColor(255, 230, 180);
    chart
        .draw_series(
            obs.windows(2)
                .filter(|w| w[0].excitation)
                .map(|w| Rectangle::new([(w[0].t, -1.0), (w[1].t, hi)], shade.filled())),
        )
        .map_err(|e| err(&e))?
        .label("identification wiggle")
        .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], shade.filled()));
    let band = RGBColor(31, 119, 180);
    let clamp = |m: f64| m.clamp(-1.0, hi);
    let upper: Vec<(f64, f64)> = obs
        .iter()
        .map(|p| (p.t, clamp(p.estimate + 2.0 * p.std)))
        .collect();
    let lower: Vec<(f64, f64)> = obs
        .iter()
        .rev()
        .map(|p| (p.t, clamp(p.estimate - 2.0 * p.std)))
        .collect();
    let poly: Vec<(f64, f64)> = upper.into_iter().chain(lower).collect();
    chart
        .draw_series(std::iter::once(Polygon::new(poly, band.mix(0.25).filled())))
        .map_err(|e| err(&e))?
        .label("estimate ± 2σ")
        .legend(move |(x, y)| {
            Rectangle::new([(x, y - 5), (x + 20, y + 5)], band.mix(0.25).filled())
        });
    type Pick = fn(&porter_simrobot::scenario::PayloadObservation) -> f64;
    let series: [(&str, RGBColor, Pick); 3] = [
        ("true bag", RGBColor(20, 20, 20), |p| p.bag),
        ("estimate", band, |p| p.estimate),
        ("planned (MPC, control)", RGBColor(214, 39, 40), |p| {
            p.planned
        }),
    ];
    for (label, color, f) in series {
        let pts: Vec<(f64, f64)> = obs.iter().map(|p| (p.t, clamp(f(p)))).collect();
        chart
            .draw_series(LineSeries::new(
                pts,
                ShapeStyle::from(&color).stroke_width(2),
            ))
            .map_err(|e| err(&e))?
            .label(label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FONT, 14))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
