//! The report's figures (plotters' SVG backend): bars of mean F1 with sd error bars per
//! group and configuration, with the chance level as a dashed line; and learning curves,
//! mean ± sd over seeds per configuration. Axes fit the data, text is at least 13 px, the
//! legend is compact, and the title is the document's (no caption repeating it).

use super::analyse::{arch_rank, group_rank};
use crate::query::{self, ALWAYS_TRUE};
use anyhow::Result;
use plotters::prelude::*;
use std::collections::BTreeMap;

/// Bars of mean F1 with sd error bars per group and configuration, and the chance level
/// (`chance`, group → F1) as a dashed line across each group.
pub fn svg_bars(
    data: &BTreeMap<String, BTreeMap<String, Vec<f64>>>,
    chance: Option<&BTreeMap<String, f64>>,
) -> Result<String> {
    let mut configs: Vec<&String> = data.keys().collect();
    configs.sort_by_key(|c| (arch_rank(c), c.to_string()));
    let mut groups: Vec<String> = data.values().flat_map(|g| g.keys().cloned()).collect();
    groups.sort_by_key(|g| group_rank(g));
    groups.dedup();
    // The y axis fits the data (and the chance level), with room for the legend above.
    let mut top: f64 = 0.0;
    for gs in data.values() {
        for xs in gs.values() {
            let s = query::summarize(xs);
            top = top.max(s.mean + s.sd.unwrap_or(0.0));
        }
    }
    if let Some(c) = chance {
        top = c.values().fold(top, |t, v| t.max(*v));
    }
    let legend_rows = configs.len() + usize::from(chance.is_some());
    let y_max = y_top(top, legend_rows);
    let mut svg = String::new();
    {
        let width = 200 + 130 * groups.len() as u32;
        let root = SVGBackend::with_string(&mut svg, (width.max(560), 380)).into_drawing_area();
        root.fill(&WHITE)?;
        let nb = configs.len().max(1) as f64;
        let mut chart = ChartBuilder::on(&root)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(60)
            .right_y_label_area_size(0)
            .build_cartesian_2d(0f64..groups.len() as f64, 0f64..y_max)?;
        let gl = groups.clone();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .label_style(("sans-serif", 14))
            .axis_desc_style(("sans-serif", 15))
            .x_labels(groups.len() * 4)
            .x_label_formatter(&|x| {
                let i = (*x - 0.5).round();
                if (x - 0.5 - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < gl.len() {
                    gl[i as usize].clone()
                } else {
                    String::new()
                }
            })
            .y_desc("F1 (final evaluation)")
            .draw()?;
        for (ci, c) in configs.iter().enumerate() {
            let color = PALETTE[ci % PALETTE.len()];
            let w = 0.8 / nb;
            let mut bars = Vec::new();
            let mut errs = Vec::new();
            for (gi, g) in groups.iter().enumerate() {
                let Some(xs) = data[*c].get(g) else { continue };
                let s = query::summarize(xs);
                let x0 = gi as f64 + 0.1 + ci as f64 * w;
                bars.push(Rectangle::new(
                    [(x0, 0.0), (x0 + w * 0.9, s.mean)],
                    color.filled(),
                ));
                if let Some(sd) = s.sd {
                    let xm = x0 + w * 0.45;
                    errs.push(ErrorBar::new_vertical(
                        xm,
                        (s.mean - sd).max(0.0),
                        s.mean,
                        (s.mean + sd).min(y_max),
                        BLACK.filled(),
                        6,
                    ));
                }
            }
            chart
                .draw_series(bars)?
                .label(c.to_string())
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 10, y + 5)], color.filled())
                });
            chart.draw_series(errs)?;
        }
        if let Some(chance) = chance {
            let lines: Vec<_> = groups
                .iter()
                .enumerate()
                .filter_map(|(gi, g)| {
                    let y = *chance.get(g)?;
                    let x = gi as f64;
                    Some(plotters::element::DashedPathElement::new(
                        vec![(x + 0.05, y), (x + 0.95, y)],
                        6,
                        4,
                        BLACK.stroke_width(2),
                    ))
                })
                .collect();
            if !lines.is_empty() {
                chart
                    .draw_series(lines)?
                    .label(ALWAYS_TRUE)
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 10, y)], BLACK));
            }
        }
        legend(&mut chart)?;
        root.present()?;
    }
    Ok(svg)
}

const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// The top of a [0, y] axis for data reaching `top`: a tenth above it, rounded up to a
/// tenth, and room for a legend of `rows` lines (about 6 % of the height each) above the
/// data.
fn y_top(top: f64, rows: usize) -> f64 {
    let top = if top.is_finite() && top > 0.0 {
        top
    } else {
        1.0
    };
    let with_legend = top / (1.0 - (0.07 * rows as f64).min(0.5));
    ((with_legend * 1.05 * 10.0).ceil() / 10.0).max(0.1)
}

/// A compact legend in the upper right, 13 px text.
type Chart<'a, 'b> = ChartContext<
    'a,
    SVGBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

fn legend<'a, 'b: 'a>(chart: &mut Chart<'a, 'b>) -> Result<()> {
    chart
        .configure_series_labels()
        .label_font(("sans-serif", 13))
        .margin(6)
        .legend_area_size(14)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.4))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}

pub use super::analyse::Curve;

/// Learning curves, one per configuration: the mean as a line, ± sd as a band.
pub fn svg_curves(series: &[(String, Curve)], x_desc: &str, y_desc: &str) -> Result<String> {
    let (mut x_max, mut y_max) = (1f64, 0f64);
    for (_, c) in series {
        for (x, m, s) in c {
            x_max = x_max.max(*x);
            y_max = y_max.max(m + s);
        }
    }
    let y_max = y_top(y_max, series.len());
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (640, 380)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..x_max, 0f64..y_max)?;
        chart
            .configure_mesh()
            .label_style(("sans-serif", 14))
            .axis_desc_style(("sans-serif", 15))
            .x_desc(x_desc)
            .y_desc(y_desc)
            .draw()?;
        for (i, (label, c)) in series.iter().enumerate() {
            let color = PALETTE[i % PALETTE.len()];
            if c.iter().any(|p| p.2 > 0.0) {
                let mut band: Vec<(f64, f64)> = c.iter().map(|(x, m, s)| (*x, m + s)).collect();
                band.extend(c.iter().rev().map(|(x, m, s)| (*x, (m - s).max(0.0))));
                chart.draw_series(std::iter::once(Polygon::new(
                    band,
                    color.mix(0.18).filled(),
                )))?;
            }
            chart
                .draw_series(LineSeries::new(
                    c.iter().map(|(x, m, _)| (*x, *m)),
                    color.stroke_width(2),
                ))?
                .label(label.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 12, y)], color.stroke_width(2))
                });
        }
        legend(&mut chart)?;
        root.present()?;
    }
    Ok(svg)
}
