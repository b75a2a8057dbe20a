//! Plots (PNG or SVG, chosen by the output file's extension) with `plotters`:
//!
//! - [`plot_ape`]: left, a top view of ground truth (grey) and aligned estimate, each estimate
//!   segment coloured by its error (jet-like colour map from the minimum to the maximum error,
//!   with a colour bar); right, the error over time (or pose index) with the rmse, mean and
//!   median as horizontal lines. The top view shows the two world axes with the largest extent
//!   of the ground truth (x–z for KITTI, where y points down), with equal scale on both axes.
//! - [`plot_box`]: one box per group (
//!   quartiles by linear interpolation as numpy, whiskers to the most extreme run within
//!   1.5 IQR as matplotlib) with every run's value drawn as a dot, and the p-value in the title.

use crate::metrics::PoseErrors;
use crate::{EvalError, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use ssp_geometry::{Se3, Vec3};
use std::path::Path;

/// Size of the APE figure (pixels): two square-ish panels side by side.
const APE_SIZE: (u32, u32) = (1400, 640);
/// Size of the box-plot figure.
const BOX_SIZE: (u32, u32) = (800, 600);
/// Width of the colour bar strip.
const COLORBAR_WIDTH: u32 = 110;
/// Margin added around the data range (fraction of the range).
const RANGE_MARGIN: f64 = 0.05;
/// Anchor colours of the error colour map (low → high: blue, cyan, green, yellow, red).
const COLORMAP: [(f64, f64, f64); 5] = [
    (0.0, 0.0, 0.7),
    (0.0, 0.8, 1.0),
    (0.1, 0.8, 0.1),
    (1.0, 0.85, 0.0),
    (0.85, 0.0, 0.0),
];

type PlotResult<T> = std::result::Result<T, Box<dyn std::error::Error>>;

/// Colour for a value in [0, 1] (clamped).
pub fn colormap(u: f64) -> RGBColor {
    let u = if u.is_finite() {
        u.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let segments = (COLORMAP.len() - 1) as f64;
    let x = u * segments;
    let i = (x.floor() as usize).min(COLORMAP.len() - 2);
    let f = x - i as f64;
    let (a, b) = (COLORMAP[i], COLORMAP[i + 1]);
    let mix = |p: f64, q: f64| ((p + (q - p) * f) * 255.0).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

fn plot_err(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::Plot {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Runs a drawing closure on a PNG or SVG backend chosen by the extension.
fn with_backend(
    path: &Path,
    size: (u32, u32),
    draw: &dyn Fn(&DrawingArea<BitMapBackend, Shift>) -> PlotResult<()>,
    draw_svg: &dyn Fn(&DrawingArea<SVGBackend, Shift>) -> PlotResult<()>,
) -> Result<()> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "png" => {
            let root = BitMapBackend::new(path, size).into_drawing_area();
            draw(&root).map_err(|e| plot_err(path, e))?;
            root.present().map_err(|e| plot_err(path, e))
        }
        "svg" => {
            let root = SVGBackend::new(path, size).into_drawing_area();
            draw_svg(&root).map_err(|e| plot_err(path, e))?;
            root.present().map_err(|e| plot_err(path, e))
        }
        _ => Err(plot_err(path, "unsupported plot format (use .png or .svg)")),
    }
}

/// Indices of the two axes with the largest extent of the given positions.
fn top_view_axes(p: &[Vec3]) -> (usize, usize) {
    let mut ext = [0.0f64; 3];
    for (k, e) in ext.iter_mut().enumerate() {
        let (lo, hi) = p
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
                (l.min(v[k]), h.max(v[k]))
            });
        *e = if hi >= lo { hi - lo } else { 0.0 };
    }
    // Drop the axis with the smallest extent, keep the others in x, y, z order.
    let drop = (0..3).fold(0, |m, k| if ext[k] < ext[m] { k } else { m });
    let keep: Vec<usize> = (0..3).filter(|&k| k != drop).collect();
    (keep[0], keep[1])
}

/// Everything the APE figure needs.
struct ApeFigure<'a> {
    reference: &'a [Vec3],
    estimate: &'a [Vec3],
    errors: &'a [f64],
    ids: &'a [usize],
    times: Option<&'a [f64]>,
    title: &'a str,
    unit: &'a str,
    stats: crate::Statistics,
}

fn draw_ape<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, fig: &ApeFigure) -> PlotResult<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let root = root.titled(fig.title, ("sans-serif", 24))?;
    let (w, _) = root.dim_in_pixel();
    let (left, right) = root.split_horizontally(w / 2);
    let (map_area, bar_area) = left.split_horizontally(w / 2 - COLORBAR_WIDTH);

    // Top view, equal scale.
    let (a, b) = top_view_axes(fig.reference);
    let all: Vec<&Vec3> = fig.reference.iter().chain(fig.estimate.iter()).collect();
    let lo_a = all.iter().map(|p| p[a]).fold(f64::INFINITY, f64::min);
    let hi_a = all.iter().map(|p| p[a]).fold(f64::NEG_INFINITY, f64::max);
    let lo_b = all.iter().map(|p| p[b]).fold(f64::INFINITY, f64::min);
    let hi_b = all.iter().map(|p| p[b]).fold(f64::NEG_INFINITY, f64::max);
    let half = 0.5 * (hi_a - lo_a).max(hi_b - lo_b).max(1e-9) * (1.0 + 2.0 * RANGE_MARGIN);
    let (ca, cb) = (0.5 * (lo_a + hi_a), 0.5 * (lo_b + hi_b));
    let axis_name = ["x", "y", "z"];
    let mut chart = ChartBuilder::on(&map_area)
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .caption("top view (estimate coloured by error)", ("sans-serif", 18))
        .build_cartesian_2d(ca - half..ca + half, cb - half..cb + half)?;
    chart
        .configure_mesh()
        .x_desc(format!("{} [m]", axis_name[a]))
        .y_desc(format!("{} [m]", axis_name[b]))
        .light_line_style(WHITE)
        .draw()?;
    chart
        .draw_series(LineSeries::new(
            fig.reference.iter().map(|p| (p[a], p[b])),
            RGBColor(120, 120, 120).stroke_width(2),
        ))?
        .label("ground truth")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RGBColor(120, 120, 120)));
    let (emin, emax) = (fig.stats.min, fig.stats.max);
    let span = (emax - emin).max(f64::MIN_POSITIVE);
    // Error of each estimate pose: APE has one per pose; RPE errors belong to the pair's end
    // pose, and the poses in between take the error of the next pair end (back-fill).
    let mut per_pose = vec![f64::NAN; fig.estimate.len()];
    for (e, &i) in fig.errors.iter().zip(fig.ids) {
        if let Some(slot) = per_pose.get_mut(i) {
            *slot = *e;
        }
    }
    let mut next = f64::NAN;
    for v in per_pose.iter_mut().rev() {
        if v.is_nan() {
            *v = next;
        } else {
            next = *v;
        }
    }
    chart.draw_series(
        fig.estimate
            .windows(2)
            .zip(per_pose.iter().skip(1))
            .map(|(seg, e)| {
                let c = colormap((e - emin) / span);
                PathElement::new(
                    vec![(seg[0][a], seg[0][b]), (seg[1][a], seg[1][b])],
                    c.stroke_width(3),
                )
            }),
    )?;
    chart
        .draw_series(std::iter::once(PathElement::new(vec![], colormap(0.5))))?
        .label("estimate (aligned)")
        .legend(|(x, y)| {
            PathElement::new(vec![(x, y), (x + 20, y)], colormap(0.5).stroke_width(3))
        });
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperLeft)
        .draw()?;

    // Colour bar.
    let steps = 100;
    let mut bar = ChartBuilder::on(&bar_area)
        .margin_top(50)
        .margin_bottom(50)
        .margin_right(20)
        .y_label_area_size(75)
        .build_cartesian_2d(0.0..1.0, emin..emin + span)?;
    bar.configure_mesh()
        .disable_x_mesh()
        .disable_y_mesh()
        .disable_x_axis()
        .y_labels(6)
        .y_label_formatter(&|v| format!("{v:.3}"))
        .y_label_style(("sans-serif", 13))
        .axis_desc_style(("sans-serif", 14))
        .y_desc(format!("error [{}]", fig.unit))
        .draw()?;
    bar.draw_series((0..steps).map(|k| {
        let u0 = k as f64 / steps as f64;
        let u1 = (k + 1) as f64 / steps as f64;
        Rectangle::new(
            [(0.0, emin + u0 * span), (1.0, emin + u1 * span)],
            colormap(u0).filled(),
        )
    }))?;

    // Error over time.
    let xs: Vec<f64> = match fig.times {
        Some(t) => {
            let t0 = t.first().copied().unwrap_or(0.0);
            fig.ids
                .iter()
                .map(|&i| t.get(i).map_or(f64::NAN, |v| v - t0))
                .collect()
        }
        None => fig.ids.iter().map(|&i| i as f64).collect(),
    };
    let xmax = xs.iter().copied().fold(1.0, f64::max);
    let mut tchart = ChartBuilder::on(&right)
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .caption("error over time", ("sans-serif", 18))
        .build_cartesian_2d(
            0.0..xmax,
            0.0..emax * (1.0 + RANGE_MARGIN) + f64::MIN_POSITIVE,
        )?;
    tchart
        .configure_mesh()
        .x_desc(if fig.times.is_some() {
            "t [s]"
        } else {
            "pose index"
        })
        .y_desc(format!("error [{}]", fig.unit))
        .draw()?;
    tchart
        .draw_series(LineSeries::new(
            xs.iter().copied().zip(fig.errors.iter().copied()),
            RGBColor(40, 40, 40),
        ))?
        .label("error")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RGBColor(40, 40, 40)));
    for (name, v, c) in [
        ("rmse", fig.stats.rmse, RGBColor(200, 0, 0)),
        ("mean", fig.stats.mean, RGBColor(0, 120, 0)),
        ("median", fig.stats.median, RGBColor(0, 0, 200)),
    ] {
        tchart
            .draw_series(LineSeries::new(
                vec![(0.0, v), (xmax, v)],
                c.stroke_width(2),
            ))?
            .label(format!("{name} {v:.4}"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    tchart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .draw()?;
    Ok(())
}

/// Writes the APE figure (top view coloured by error + error over time) to `path`
/// (`.png` or `.svg`). `reference` are the paired ground-truth poses, `result` the APE
/// (or RPE) result whose aligned estimate is drawn; `times` the pair timestamps, if any.
pub fn plot_ape(
    path: &Path,
    reference: &[Se3],
    result: &PoseErrors,
    times: Option<&[f64]>,
    title: &str,
    unit: &str,
) -> Result<()> {
    if reference.is_empty() || result.errors.is_empty() {
        return Err(plot_err(path, "nothing to plot"));
    }
    let r: Vec<Vec3> = reference.iter().map(|p| p.translation).collect();
    let e: Vec<Vec3> = result.aligned.iter().map(|p| p.translation).collect();
    let fig = ApeFigure {
        reference: &r,
        estimate: &e,
        errors: &result.errors,
        ids: &result.ids,
        times,
        title,
        unit,
        stats: result.stats,
    };
    with_backend(path, APE_SIZE, &|root| draw_ape(root, &fig), &|root| {
        draw_ape(root, &fig)
    })
}

/// Colours of the groups in the box plot (cycled).
const GROUP_COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
];
/// Half width of a box, in group-index units.
const BOX_HALF_WIDTH: f64 = 0.25;
/// Whisker reach in interquartile ranges (Tukey; matplotlib's default).
const WHISKER_IQR: f64 = 1.5;

/// Percentile with linear interpolation between order statistics (numpy's default), q in [0, 1].
fn percentile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// Box-plot numbers: (whisker low, q1, median, q3, whisker high); whiskers end at the most
/// extreme values within 1.5 IQR of the box.
pub fn box_stats(values: &[f64]) -> (f64, f64, f64, f64, f64) {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let (q1, med, q3) = (
        percentile(&v, 0.25),
        percentile(&v, 0.5),
        percentile(&v, 0.75),
    );
    let iqr = q3 - q1;
    let lo = v
        .iter()
        .copied()
        .find(|x| *x >= q1 - WHISKER_IQR * iqr)
        .unwrap_or(q1);
    let hi = v
        .iter()
        .rev()
        .copied()
        .find(|x| *x <= q3 + WHISKER_IQR * iqr)
        .unwrap_or(q3);
    (lo, q1, med, q3, hi)
}

fn draw_box<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    groups: &[(String, Vec<f64>)],
    y_label: &str,
    title: &str,
) -> PlotResult<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let all = groups.iter().flat_map(|g| g.1.iter().copied());
    let (lo, hi) = all.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
        (l.min(v), h.max(v))
    });
    let pad = ((hi - lo) * 0.1).max(1e-9);
    let k = groups.len();
    let names: Vec<String> = groups.iter().map(|g| g.0.clone()).collect();
    let mut chart = ChartBuilder::on(root)
        .margin(20)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .caption(title, ("sans-serif", 20))
        .build_cartesian_2d(-0.5..k as f64 - 0.5, lo - pad..hi + pad)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(k.max(2) * 2 + 1)
        .x_label_formatter(&|x| {
            let r = x.round();
            if (x - r).abs() < 1e-6 && r >= 0.0 {
                names.get(r as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .x_label_style(("sans-serif", 18))
        .y_desc(y_label)
        .axis_desc_style(("sans-serif", 16))
        .draw()?;
    for (i, (_, values)) in groups.iter().enumerate() {
        let c = GROUP_COLORS[i % GROUP_COLORS.len()];
        let x = i as f64;
        let (wl, q1, med, q3, wh) = box_stats(values);
        let style = c.stroke_width(2);
        chart.draw_series(std::iter::once(Rectangle::new(
            [(x - BOX_HALF_WIDTH, q1), (x + BOX_HALF_WIDTH, q3)],
            c.mix(0.15).filled(),
        )))?;
        chart.draw_series(std::iter::once(Rectangle::new(
            [(x - BOX_HALF_WIDTH, q1), (x + BOX_HALF_WIDTH, q3)],
            style,
        )))?;
        let lines = [
            vec![(x - BOX_HALF_WIDTH, med), (x + BOX_HALF_WIDTH, med)],
            vec![(x, q3), (x, wh)],
            vec![(x, q1), (x, wl)],
            vec![
                (x - BOX_HALF_WIDTH / 2.0, wh),
                (x + BOX_HALF_WIDTH / 2.0, wh),
            ],
            vec![
                (x - BOX_HALF_WIDTH / 2.0, wl),
                (x + BOX_HALF_WIDTH / 2.0, wl),
            ],
        ];
        chart.draw_series(lines.into_iter().map(|l| PathElement::new(l, style)))?;
        // Every run, spread a little sideways by its rank so that equal values stay visible.
        let n = values.len().max(1) as f64;
        chart.draw_series(values.iter().enumerate().map(|(j, v)| {
            let dx = (j as f64 / n - 0.5) * BOX_HALF_WIDTH;
            Circle::new((x + dx, *v), 4, BLACK.mix(0.7).filled())
        }))?;
    }
    Ok(())
}

/// Writes a box plot of the per-run statistics of each group to `path` (`.png` or `.svg`).
pub fn plot_box(
    path: &Path,
    groups: &[(String, Vec<f64>)],
    y_label: &str,
    title: &str,
) -> Result<()> {
    if groups.is_empty() || groups.iter().any(|g| g.1.is_empty()) {
        return Err(plot_err(path, "every group needs at least one value"));
    }
    if groups
        .iter()
        .flat_map(|g| g.1.iter())
        .any(|v| !v.is_finite())
    {
        return Err(plot_err(path, "non-finite value"));
    }
    with_backend(
        path,
        BOX_SIZE,
        &|root| draw_box(root, groups, y_label, title),
        &|root| draw_box(root, groups, y_label, title),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colormap_ends() {
        assert_eq!(colormap(0.0), RGBColor(0, 0, 179));
        assert_eq!(colormap(1.0), RGBColor(217, 0, 0));
        assert_eq!(colormap(f64::NAN), colormap(0.0));
    }

    #[test]
    fn box_stats_like_numpy() {
        // numpy.percentile([1, 2, 3, 4, 100], [25, 50, 75]) = [2, 3, 4]; 100 is beyond
        // 4 + 1.5 * 2 = 7, so the upper whisker stops at 4.
        assert_eq!(
            box_stats(&[100.0, 2.0, 1.0, 4.0, 3.0]),
            (1.0, 2.0, 3.0, 4.0, 4.0)
        );
        // numpy.percentile([1, 2, 3, 4], 25) = 1.75
        assert_eq!(box_stats(&[1.0, 2.0, 3.0, 4.0]).1, 1.75);
    }

    #[test]
    fn top_view_drops_flattest_axis() {
        let p = vec![Vec3::new(0.0, 0.0, 0.0), Vec3::new(10.0, 0.5, -30.0)];
        assert_eq!(top_view_axes(&p), (0, 2));
    }
}
