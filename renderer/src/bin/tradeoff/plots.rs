//! PNG plots (plotters, bitmap backend): error against frame time per scene, every method and
//! fidelity, with the Pareto front of the default-mode ICS family drawn as a line.

use crate::analysis::{ERROR_LABEL, error, pareto_front};
use crate::measure::Measurement;
use anyhow::{Result, anyhow};
use plotters::prelude::*;
use renderer::{Fidelity, Method};
use std::path::Path;

/// Plot size in pixels.
pub const PLOT_SIZE: (u32, u32) = (960, 640);

fn method_color(m: Method) -> RGBColor {
    match m {
        Method::Raycast => RGBColor(140, 140, 140),
        Method::RaycastPhong => RGBColor(60, 60, 60),
        Method::Ics => RGBColor(31, 119, 180),
        Method::Scs => RGBColor(255, 127, 14),
        Method::PiIcs => RGBColor(44, 160, 44),
        Method::PiScs => RGBColor(214, 39, 40),
    }
}

/// Lower bound of the log error axis (an error of exactly 0 is drawn here).
const ERROR_FLOOR: f64 = 1e-5;

/// Error (against the converged reference) vs median frame time for one scene.
pub fn error_vs_time(
    path: &Path,
    scene: &str,
    ms: &[Measurement],
    excluded: &dyn Fn(&crate::grid::Setting) -> bool,
) -> Result<()> {
    let pts: Vec<&Measurement> = ms
        .iter()
        .filter(|m| m.scene == scene && !excluded(&m.setting))
        .collect();
    if pts.is_empty() {
        return Ok(());
    }
    let e = |m: &Measurement| error(m).max(ERROR_FLOOR);
    let t = |m: &Measurement| (m.time_median_s * 1e3).max(1e-3);
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for m in &pts {
        x0 = x0.min(t(m));
        x1 = x1.max(t(m));
        y0 = y0.min(e(m));
        y1 = y1.max(e(m));
    }
    let (x0, x1, y0, y1) = (x0 / 1.2, x1 * 1.2, y0 / 1.5, y1 * 1.5);
    let root = BitMapBackend::new(path, PLOT_SIZE).into_drawing_area();
    let err = |e: &dyn std::fmt::Display| anyhow!("plot {}: {e}", path.display());
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("{scene}: error vs frame time (median over viewpoints)"),
            ("sans-serif", 22),
        )
        .margin(12)
        .x_label_area_size(48)
        .y_label_area_size(72)
        .build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("median frame time (ms)")
        .y_desc(ERROR_LABEL)
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .draw()
        .map_err(|e| err(&e))?;
    for method in Method::ALL {
        for fid in [Fidelity::Default, Fidelity::Paper] {
            let series: Vec<(f64, f64)> = pts
                .iter()
                .filter(|m| m.setting.method == method && m.setting.fidelity == fid)
                .map(|m| (t(m), e(m)))
                .collect();
            if series.is_empty() {
                continue;
            }
            let c = method_color(method);
            let label = match fid {
                Fidelity::Default => method.name().to_string(),
                Fidelity::Paper => format!("{} (paper)", method.name()),
            };
            if fid == Fidelity::Default {
                chart
                    .draw_series(series.iter().map(|&p| Circle::new(p, 4, c.filled())))
                    .map_err(|e| err(&e))?
                    .label(label)
                    .legend(move |(x, y)| Circle::new((x + 10, y), 4, c.filled()));
            } else {
                chart
                    .draw_series(series.iter().map(|&p| Cross::new(p, 4, c.stroke_width(2))))
                    .map_err(|e| err(&e))?
                    .label(label)
                    .legend(move |(x, y)| Cross::new((x + 10, y), 4, c.stroke_width(2)));
            }
        }
    }
    let fam: Vec<&&Measurement> = pts
        .iter()
        .filter(|m| m.setting.method.is_slice_based() && m.setting.fidelity == Fidelity::Default)
        .collect();
    let xy: Vec<(f64, f64)> = fam.iter().map(|m| (t(m), e(m))).collect();
    let front: Vec<(f64, f64)> = pareto_front(&xy).into_iter().map(|i| xy[i]).collect();
    chart
        .draw_series(LineSeries::new(front.clone(), BLACK.stroke_width(2)))
        .map_err(|e| err(&e))?
        .label("Pareto front (ICS family, default)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(2)));
    chart
        .draw_series(
            front
                .iter()
                .map(|&p| Circle::new(p, 7, BLACK.stroke_width(1))),
        )
        .map_err(|e| err(&e))?;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
