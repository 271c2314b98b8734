//! One SVG per task: each target's estimate with its interval, per estimator, against the true value.

use std::path::Path;

use plotters::prelude::*;

use crate::{BenchError, PolicyEstimate, TaskResult};

/// Colours of the estimators, in the order they were run.
const COLOURS: [RGBColor; 4] =
    [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44), RGBColor(148, 103, 189)];

/// Every target some estimator evaluated at the primary setting, once, in the order first seen
/// (an importance-sampling estimator leaves out what it cannot weight).
pub(crate) fn targets(task: &TaskResult) -> Vec<&PolicyEstimate> {
    let mut seen: Vec<&PolicyEstimate> = Vec::new();
    for p in task.estimators.iter().flat_map(|e| &e.primary.policies) {
        if !seen.iter().any(|q| q.policy == p.policy) {
            seen.push(p);
        }
    }
    seen
}

/// Draws the primary setting of `task` into the SVG file `path`, titled with `title`.
pub fn plot_task(task: &TaskResult, title: &str, path: &Path) -> Result<(), BenchError> {
    let fail = |e: &dyn std::fmt::Display| BenchError::Plot { path: path.to_path_buf(), message: e.to_string() };
    let first = task.estimators.first().ok_or_else(|| fail(&"no estimator to plot"))?;
    let targets = targets(task);
    let names: Vec<String> = targets.iter().map(|p| p.policy.clone()).collect();
    let position = |name: &str| names.iter().position(|n| n == name).unwrap_or(0) as f64;
    let n = names.len();
    let values = task
        .estimators
        .iter()
        .flat_map(|e| e.primary.policies.iter().flat_map(|p| [p.truth, p.estimate, p.ci_low, p.ci_high]));
    let (lo, hi) =
        values.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| (l.min(v), h.max(v)));
    let pad = ((hi - lo) * 0.05).max(1e-9);
    // Headroom at the top keeps the legend off the points.
    let (lo, hi) = (lo - pad, hi + 4.0 * pad);

    let root = SVGBackend::new(path, (1100, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(70)
        .y_label_area_size(80)
        .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), lo..hi)
        .map_err(|e| fail(&e))?;
    let label = |x: &f64| {
        let i = x.round();
        if (x - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < n {
            names[i as usize].clone()
        } else {
            String::new()
        }
    };
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n + 1)
        .x_label_formatter(&label)
        .x_label_style(("sans-serif", 11))
        .y_desc(format!("value (H = {}, γ = {}, {})", first.primary.horizon, first.primary.gamma, first.primary.unit))
        .draw()
        .map_err(|e| fail(&e))?;

    let truth = targets.iter().enumerate().flat_map(|(i, p)| {
        let x = i as f64;
        [PathElement::new(vec![(x - 0.4, p.truth), (x + 0.4, p.truth)], BLACK.stroke_width(2))]
    });
    chart
        .draw_series(truth)
        .map_err(|e| fail(&e))?
        .label("true value")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK.stroke_width(2)));

    let k = task.estimators.len() as f64;
    for (j, estimator) in task.estimators.iter().enumerate() {
        let colour = COLOURS[j % COLOURS.len()];
        let offset = (j as f64 - (k - 1.0) / 2.0) * 0.18;
        let bars = estimator.primary.policies.iter().flat_map(|p| {
            let x = position(&p.policy) + offset;
            [
                PathElement::new(vec![(x, p.ci_low), (x, p.ci_high)], colour.stroke_width(2)),
                PathElement::new(vec![(x - 0.04, p.ci_low), (x + 0.04, p.ci_low)], colour.stroke_width(2)),
                PathElement::new(vec![(x - 0.04, p.ci_high), (x + 0.04, p.ci_high)], colour.stroke_width(2)),
            ]
        });
        chart.draw_series(bars).map_err(|e| fail(&e))?;
        let points = estimator
            .primary
            .policies
            .iter()
            .map(|p| Circle::new((position(&p.policy) + offset, p.estimate), 4, colour.filled()));
        chart
            .draw_series(points)
            .map_err(|e| fail(&e))?
            .label(format!("{} (95% interval)", estimator.estimator))
            .legend(move |(x, y)| Circle::new((x + 8, y), 4, colour.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(|e| fail(&e))?;
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}
