//! The run's pictures and tables: the loss and validation curves, and the untrained-against-trained
//! comparison of the final evaluation.

use super::{TrainError, TrainSummary};
use crate::eval::{threshold_key, Report};
use crate::plot::{draw_png, legend, line, palette, text};
use plotters::prelude::*;
use std::fmt::Write as _;
use std::path::Path;

/// curves.png: the losses per step (left) and the validation recalls (right).
pub fn draw(path: &Path, s: &TrainSummary) -> Result<(), TrainError> {
    draw_png(path, (1100, 440), |root| {
        let panels = root.split_evenly((1, 2));
        let steps = s.steps.max(1) as f64;
        let losses: [(&str, Vec<(f64, f64)>); 2] = [
            (
                "place loss",
                s.history
                    .iter()
                    .filter_map(|l| Some((l.step as f64, l.place_loss? as f64)))
                    .collect(),
            ),
            (
                "height loss",
                s.history
                    .iter()
                    .filter_map(|l| Some((l.step as f64, l.height_loss? as f64)))
                    .collect(),
            ),
        ];
        let top = losses
            .iter()
            .flat_map(|(_, v)| v.iter().map(|p| p.1))
            .fold(0.0f64, f64::max)
            .max(1e-3)
            * 1.05;
        let mut chart = ChartBuilder::on(&panels[0])
            .caption("Multi-similarity loss per step", ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0f64..steps, 0f64..top)
            .map_err(text)?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("loss")
            .draw()
            .map_err(text)?;
        for (i, (name, pts)) in losses.iter().enumerate().filter(|(_, (_, p))| !p.is_empty()) {
            line(&mut chart, pts, palette(i), name, 0)?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        let mut chart = ChartBuilder::on(&panels[1])
            .caption("Validation on the holdout's cached views", ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0f64..steps, 0f64..1.02f64)
            .map_err(text)?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("R@1")
            .draw()
            .map_err(text)?;
        let series: [(&str, Vec<(f64, f64)>); 2] = [
            (
                "place R@1 within 100 m",
                s.validation
                    .iter()
                    .filter_map(|v| Some((v.step as f64, v.place_r1_100m?)))
                    .collect(),
            ),
            (
                "height R@1 (level)",
                s.validation
                    .iter()
                    .filter_map(|v| Some((v.step as f64, v.height_r1_level?)))
                    .collect(),
            ),
        ];
        for (i, (name, pts)) in series.iter().enumerate() {
            if !pts.is_empty() {
                line(&mut chart, pts, palette(i + 2), name, 3)?;
            }
        }
        legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        Ok(())
    })?;
    Ok(())
}

/// The markdown table of every mode of each report, side by side: place R@1/5/10 at each threshold,
/// memory and performance ratio; then height recall and E_avg.
pub fn comparison(rows: &[(&str, Report)]) -> String {
    let mut s = String::new();
    let Some((_, first)) = rows.first() else {
        return s;
    };
    let _ = writeln!(
        s,
        "{} simulated queries inside the holdout (known heading: turned north-up by it; unknown: {} rotations searched).\n",
        first.per_query.len(),
        first.modes.iter().map(|m| m.rotations).max().unwrap_or(1)
    );
    let mut head = String::from("| weights | mode |");
    let mut rule = String::from("|---|---|");
    for t in &first.thresholds_m {
        for n in [1, 5, 10] {
            let _ = write!(head, " R@{n} {t} m |");
            rule.push_str("---|");
        }
    }
    head.push_str(" memory | perf. ratio (first threshold) |");
    rule.push_str("---|---|");
    let _ = writeln!(s, "{head}\n{rule}");
    for (name, r) in rows {
        for m in &r.modes {
            let _ = write!(s, "| {name} | {} |", m.name);
            for t in &r.thresholds_m {
                let rec = &m.place_recall[&threshold_key(*t)];
                for n in [1usize, 5, 10] {
                    let i = r.recall_ns.iter().position(|&x| x == n);
                    let _ = write!(s, " {} |", i.map_or("-".into(), |i| format!("{:.1}%", 100.0 * rec[i])));
                }
            }
            let ratio = m.performance_ratio[&threshold_key(r.thresholds_m[0])];
            let _ = writeln!(
                s,
                " {:.1}% | {} |",
                100.0 * m.memory_usage,
                ratio.map_or("-".into(), |v| format!("{v:.3}"))
            );
        }
    }
    let _ = writeln!(
        s,
        "\n| weights | height R@1 50 m | height R@1 100 m | E_avg |\n|---|---|---|---|"
    );
    for (name, r) in rows {
        let h = &r.height;
        let at = |t: &str| {
            h.recall
                .get(t)
                .and_then(|v| v.first())
                .map_or("-".into(), |v| format!("{:.1}%", 100.0 * v))
        };
        let _ = writeln!(
            s,
            "| {name} | {} | {} | {} |",
            at("50"),
            at("100"),
            h.mean_abs_error_m.map_or("-".into(), |e| format!("{e:.1} m"))
        );
    }
    s
}
