//! The report's figures: bars of mean F1 with sd error bars per group and configuration,
//! and the chance level as a dashed line (plotters' SVG backend).

use super::analyse::{arch_rank, group_rank};
use crate::query::{self, ALWAYS_TRUE};
use anyhow::Result;
use plotters::prelude::*;
use std::collections::BTreeMap;

/// Bars of mean F1 with sd error bars per group and configuration, and the chance level
/// (`chance`, group → F1) as a dashed line across each group.
pub fn svg_bars(
    title: &str,
    data: &BTreeMap<String, BTreeMap<String, Vec<f64>>>,
    chance: Option<&BTreeMap<String, f64>>,
) -> Result<String> {
    let mut configs: Vec<&String> = data.keys().collect();
    configs.sort_by_key(|c| (arch_rank(c), c.to_string()));
    let mut groups: Vec<String> = data.values().flat_map(|g| g.keys().cloned()).collect();
    groups.sort_by_key(|g| group_rank(g));
    groups.dedup();
    let palette = [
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
    let mut svg = String::new();
    {
        let width = 160 + 120 * groups.len() as u32;
        let root = SVGBackend::with_string(&mut svg, (width.max(520), 360)).into_drawing_area();
        root.fill(&WHITE)?;
        let nb = configs.len().max(1) as f64;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .right_y_label_area_size(0)
            .build_cartesian_2d(0f64..groups.len() as f64, 0f64..1.3f64)?;
        let gl = groups.clone();
        chart
            .configure_mesh()
            .disable_x_mesh()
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
            let color = palette[ci % palette.len()];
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
                        (s.mean + sd).min(1.05),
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
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()?;
        root.present()?;
    }
    Ok(svg)
}
