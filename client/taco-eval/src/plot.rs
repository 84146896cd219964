//! `taco-sim fly --plot`: one SVG per flight — the path seen from above and from the side
//! (reference vs flown), the position error over time, and the gains over time — because a
//! tracking failure or a gain schedule is read faster from a picture than from a trace CSV.
//! Rendered with `plotters` (SVG backend: no font or image libraries needed).

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;
use taco_core::Gains;

use crate::error::EvalError;
use crate::fly::VehicleReport;
use taco_gain_loop::gain_loop::GainChange;

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;
/// One line of a panel: label, colour, points.
type Series = (String, RGBColor, Vec<(f64, f64)>);

fn range(vals: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in vals.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return 0.0..1.0;
    }
    let pad = ((hi - lo) * 0.05).max(0.05);
    (lo - pad)..(hi + pad)
}

fn err<E: std::fmt::Debug>(e: E) -> EvalError {
    EvalError::Plot(format!("{e:?}"))
}

/// One panel: `series` of (label, colour, points) on shared axes.
fn panel(
    area: &Area<'_>,
    caption: &str,
    (x_desc, y_desc): (&str, &str),
    series: &[Series],
) -> Result<(), EvalError> {
    let xr = range(series.iter().flat_map(|s| s.2.iter().map(|p| p.0)));
    let yr = range(series.iter().flat_map(|s| s.2.iter().map(|p| p.1)));
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(52)
        .build_cartesian_2d(xr, yr)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(err)?;
    for (label, colour, pts) in series {
        let c = *colour;
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
            .map_err(err)?
            .label(label.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(err)?;
    Ok(())
}

const REF: RGBColor = RGBColor(120, 120, 120);
const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// The gain schedule of `vehicle` as steps over [0, end_s]: (t, gains) from the start gains
/// and the recorded changes.
fn schedule(
    start: &Gains,
    changes: &[GainChange],
    vehicle: usize,
    end_s: f64,
) -> Vec<(f64, [f64; 8])> {
    let mut out = vec![(0.0, start.to_array())];
    for c in changes.iter().filter(|c| c.vehicle == vehicle) {
        let prev = out.last().expect("non-empty").1;
        out.push((c.t_s, prev));
        out.push((c.t_s, c.gains));
    }
    let last = out.last().expect("non-empty").1;
    out.push((end_s, last));
    out
}

/// Writes the SVG of `report`'s flight (its trace must be recorded) with the gains it flew.
pub fn flight_svg(
    path: &Path,
    title: &str,
    report: &VehicleReport,
    start_gains: &Gains,
    changes: &[GainChange],
) -> Result<(), EvalError> {
    if report.trace.is_empty() {
        return Err(EvalError::Plot("the flight has no recorded trace".into()));
    }
    let tr = &report.trace;
    let root = SVGBackend::new(path, (1400, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(err)?;
    let (top, bottom) = root.split_vertically(500);
    let (xy, xz) = top.split_horizontally(700);
    let (e, g) = bottom.split_horizontally(700);
    let flown = PALETTE[0];
    let pick = |f: &dyn Fn(&taco_sim::scenario::TraceRow) -> (f64, f64)| -> Vec<(f64, f64)> {
        tr.iter().map(f).collect()
    };
    panel(
        &xy,
        "top view",
        ("x, m", "y, m"),
        &[
            (
                "reference".into(),
                REF,
                pick(&|r| (r.ref_pos_world_m[0], r.ref_pos_world_m[1])),
            ),
            (
                "flown".into(),
                flown,
                pick(&|r| (r.state.pos_world_m[0], r.state.pos_world_m[1])),
            ),
        ],
    )?;
    panel(
        &xz,
        "side view",
        ("x, m", "z, m"),
        &[
            (
                "reference".into(),
                REF,
                pick(&|r| (r.ref_pos_world_m[0], r.ref_pos_world_m[2])),
            ),
            (
                "flown".into(),
                flown,
                pick(&|r| (r.state.pos_world_m[0], r.state.pos_world_m[2])),
            ),
        ],
    )?;
    let e_series = pick(&|r| {
        let d: f64 = (0..3)
            .map(|k| (r.state.pos_world_m[k] - r.ref_pos_world_m[k]).powi(2))
            .sum();
        (r.t_s, d.sqrt())
    });
    panel(
        &e,
        &format!(
            "position error (mean {:.4} m, max {:.4} m{})",
            report.mean_err_m,
            report.max_err_m,
            if report.crashed { ", CRASHED" } else { "" }
        ),
        ("t, s", "|x − x_ref|, m"),
        &[("error".into(), PALETTE[1], e_series)],
    )?;
    let end_s = tr.last().map_or(0.0, |r| r.t_s);
    let sched = schedule(start_gains, changes, report.vehicle, end_s);
    // kR and kΩ are an order of magnitude larger: drawn divided by 20 and 2 to share the axes.
    let names = [
        "kp_x", "kp_y", "kp_z", "kv_x", "kv_y", "kv_z", "kR / 20", "kΩ / 2",
    ];
    let scale = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 20.0, 2.0];
    let gains: Vec<Series> = (0..8)
        .map(|k| {
            (
                names[k].to_string(),
                PALETTE[k],
                sched.iter().map(|(t, g)| (*t, g[k] / scale[k])).collect(),
            )
        })
        .collect();
    panel(&g, "gains", ("t, s", "gain"), &gains)?;
    root.present().map_err(err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    use crate::fly::{FlySpec, fly_with};
    use taco_gain_loop::scheduler::GainSource;
    use taco_sim::params::VehicleParams;
    use taco_sim::traj::{AnyTrajectory, MinSnap};

    #[test]
    fn writes_an_svg_with_every_panel() {
        let ms = MinSnap::with_avg_speed(&[[0.0, 0.0, 1.0], [1.0, 0.5, 1.2], [2.0, 0.0, 1.0]], 1.5)
            .unwrap();
        let spec = FlySpec {
            trajectories: vec![Arc::new(AnyTrajectory::from(ms))],
            params: VehicleParams::crazyflie(),
            gains: Gains::NOMINAL,
            record_traces: true,
            realtime_speed: None,
        };
        let out = fly_with(&spec, |_, _| {});
        let changes = [GainChange {
            t_s: 0.5,
            vehicle: 0,
            gains: [8.0, 8.0, 16.0, 5.0, 5.0, 10.0, 500.0, 40.0],
            source: GainSource::Tuned,
        }];
        let dir = std::env::temp_dir().join(format!("taco-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("f.svg");
        flight_svg(
            &p,
            "test flight",
            &out.vehicles[0],
            &Gains::NOMINAL,
            &changes,
        )
        .unwrap();
        let svg = std::fs::read_to_string(&p).unwrap();
        assert!(svg.starts_with("<svg"));
        for t in [
            "top view",
            "side view",
            "position error",
            "gains",
            "kp_x",
            "reference",
        ] {
            assert!(svg.contains(t), "missing {t}");
        }
        let mut empty = out.vehicles[0].clone();
        empty.trace.clear();
        assert!(flight_svg(&p, "x", &empty, &Gains::NOMINAL, &[]).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn schedule_steps_at_each_change() {
        let c = [GainChange {
            t_s: 1.0,
            vehicle: 0,
            gains: [1.0; 8],
            source: GainSource::Tuned,
        }];
        let s = schedule(&Gains::NOMINAL, &c, 0, 2.0);
        assert_eq!(s.len(), 4);
        assert_eq!(s[1], (1.0, Gains::NOMINAL.to_array()));
        assert_eq!(s[2], (1.0, [1.0; 8]));
        assert_eq!(s[3], (2.0, [1.0; 8]));
        assert_eq!(schedule(&Gains::NOMINAL, &c, 1, 2.0).len(), 2);
    }
}
