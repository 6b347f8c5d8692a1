//! Writing the report folder: report.json, report.md, descriptors.parquet and the pictures.

use super::{plots, EvalError, EvalOptions, QuerySet, Report};
use crate::encoder::{Descriptors, Encoder};
use crate::error::AtPath;
use crate::names::col as names;
use crate::search::Searcher;
use crate::units::Epsg;
use arrow::array::{ArrayRef, Float64Array};
use arrow::datatypes::{DataType, Field};
use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Arc;

fn pct(v: f64) -> String {
    format!("{:.1}", 100.0 * v)
}

/// Writes every file of the report into `dir`.
pub fn write(
    dir: &Path,
    r: &Report,
    searcher: &Searcher,
    encoder: &Encoder,
    set: &QuerySet,
    encoded: &Descriptors,
    opts: &EvalOptions,
) -> Result<(), EvalError> {
    let json = dir.join("report.json");
    let text = serde_json::to_string_pretty(r).at(&json)?;
    std::fs::write(&json, text).at(&json)?;

    let col = |name: &str, v: Vec<Option<f64>>| -> (Field, ArrayRef) {
        (
            Field::new(name, DataType::Float64, true),
            Arc::new(Float64Array::from(v)),
        )
    };
    let q = &r.per_query;
    crate::shards::write_descriptor_table(
        &dir.join("descriptors.parquet"),
        set.queries.iter().map(|q| q.image.display().to_string()).collect(),
        vec![
            col(names::X, q.iter().map(|o| Some(o.x)).collect()),
            col(names::Y, q.iter().map(|o| Some(o.y)).collect()),
            col(names::HEIGHT_M, q.iter().map(|o| o.height_m).collect()),
        ],
        (&encoded.height, encoded.height_dim),
        (&encoded.place, encoded.place_dim),
        &serde_json::to_string(&encoder.identity).at(&json)?,
    )?;

    let mut notes = Vec::new();
    for f in [
        plots::recall,
        plots::memory,
        plots::confusion,
        plots::error_cdf,
        plots::calibration,
    ] {
        if let Err(e) = f(dir, r) {
            notes.push(format!("A plot was not drawn: {e}"));
        }
    }
    let grid_mode = r
        .modes
        .iter()
        .find(|m| m.k == Some(5))
        .or_else(|| r.modes.first())
        .map(|m| m.name.clone())
        .unwrap_or_default();
    let mut examples = Vec::new();
    match &opts.recipe {
        Some(recipe) if opts.examples > 0 => {
            let mut tiles = HashMap::new();
            for l in searcher.existing_levels() {
                for t in &searcher.level(l)?.0.rows {
                    tiles.insert(t.tile_id.clone(), (t.x, t.y, t.footprint_m));
                }
            }
            let grid = plots::ExampleGrid {
                mode: &grid_mode,
                recipe,
                count: opts.examples,
                threshold_m: r.thresholds_m.first().copied().unwrap_or(100.0),
                epsg: Epsg(searcher.manifest.epsg),
                tiles,
            };
            examples = plots::examples(dir, r, &grid)?;
        }
        _ => notes
            .push("No picture grid: no recipe was given (the database's recipe) to draw example tiles from.".into()),
    }
    let md = markdown(r, &grid_mode, &examples, &notes);
    let path = dir.join("report.md");
    Ok(std::fs::write(&path, md).at(&path)?)
}

fn markdown(r: &Report, grid_mode: &str, examples: &[usize], notes: &[String]) -> String {
    let mut s = String::new();
    header_list(&mut s, r);
    height_table(&mut s, r);
    place_table(&mut s, r);
    latency_table(&mut s, r);
    localisation_table(&mut s, r);
    plot_links(&mut s);
    examples_table(&mut s, r, grid_mode, examples);
    for n in notes {
        let _ = writeln!(s, "\n{n}");
    }
    s
}

/// The title and the run's facts: database, encoder, queries, command, time.
fn header_list(s: &mut String, r: &Report) {
    let db = &r.database;
    let _ = writeln!(
        s,
        "# HE-VPR evaluation: {}, snapshot {}\n",
        db["area"].as_str().unwrap_or("?"),
        db["snapshot"]
    );
    let _ = writeln!(
        s,
        "- Database: `{}` ({} tiles in {} levels, EPSG:{}, {} descriptors, {} place bytes)",
        db["path"].as_str().unwrap_or("?"),
        db["tiles"],
        db["levels_m"].as_array().map_or(0, |a| a.len()),
        db["epsg"],
        serde_json::to_value(r.encoder.dtype)
            .unwrap_or_default()
            .as_str()
            .unwrap_or("?"),
        db["place_bytes"]
    );
    let _ = writeln!(
        s,
        "- Encoder: {} (weights sha256 {}); the database computed in {}, the queries in {}",
        r.encoder.architecture,
        r.encoder.weights_sha256,
        r.encoder.precision,
        r.queries["precision"].as_str().unwrap_or("?")
    );
    let _ = writeln!(
        s,
        "- Queries: `{}` ({}), {} queries, {} with a height",
        r.queries["source"].as_str().unwrap_or("?"),
        r.queries["format"].as_str().unwrap_or("?"),
        r.queries["count"],
        r.queries["with_height"]
    );
    if let Some(labels) = r.queries["labels"].as_object() {
        let said: Vec<String> = labels
            .iter()
            .map(|(label, sources)| {
                let by: Vec<String> = sources
                    .as_object()
                    .into_iter()
                    .flatten()
                    .map(|(source, n)| format!("{source} ({n})"))
                    .collect();
                format!("{label} from {}", by.join(", "))
            })
            .collect();
        let _ = writeln!(s, "- Labels: {}", said.join("; "));
    }
    for m in r.modes.iter().filter_map(|m| m.prior.as_ref().map(|p| (m, p))) {
        let (mode, p) = m;
        let _ = writeln!(
            s,
            "- {}: the true level among the prior's levels (+-{:.0} m) for {:.1}% of {} photos, among those searched {:.1}%, among the height stage's own pick {:.1}%",
            mode.name,
            p.tolerance_m,
            100.0 * p.true_level_in_prior,
            p.queries,
            100.0 * p.true_level_searched,
            100.0 * p.true_level_in_height_stage
        );
    }
    let _ = writeln!(s, "- Command: `{}`", r.command.join(" "));
    let _ = writeln!(
        s,
        "- Time: {:.1} s ({:.2} queries/s): reading {:.1} s, encoding {:.1} s, searching {:.1} s\n",
        r.timing.total_s, r.timing.queries_per_s, r.timing.read_s, r.timing.encode_s, r.timing.search_s
    );
}

/// Height estimation: recall at each N and threshold, and the mean error.
fn height_table(s: &mut String, r: &Report) {
    let _ = writeln!(s, "## Height estimation (%)\n");
    let mut head = String::from("| Method |");
    let mut rule = String::from("|---|");
    for t in &r.height_thresholds_m {
        for n in &r.height_ns {
            let _ = write!(head, " R@{n} ({t} m) |");
            rule.push_str("---|");
        }
    }
    let _ = writeln!(s, "{head} E_avg (m) |\n{rule}---|");
    let mut row = String::from("| HE branch |");
    for t in &r.height_thresholds_m {
        for v in &r.height.recall[&super::threshold_key(*t)] {
            let _ = write!(row, " {} |", pct(*v));
        }
    }
    let mae = r.height.mean_abs_error_m.map_or("-".into(), |m| format!("{m:.1}"));
    let _ = writeln!(s, "{row} {mae} |\n");
}

/// Place recognition per mode: recall, performance ratio, memory, levels, fallbacks; then the queries
/// without a positive.
fn place_table(s: &mut String, r: &Report) {
    let _ = writeln!(s, "## Place recognition (%)\n");
    let mut head = String::from("| Method |");
    let mut rule = String::from("|---|");
    for t in &r.thresholds_m {
        for n in &r.recall_ns {
            let _ = write!(head, " R@{n} ({t} m) |");
            rule.push_str("---|");
        }
    }
    for t in &r.thresholds_m {
        let _ = write!(head, " Perf. ratio ({t} m) |");
        rule.push_str("---|");
    }
    let _ = writeln!(
        s,
        "{head} Memory usage | Read per lookup | Index | Levels searched | Fallbacks |\n{rule}---|---|---|---|---|"
    );
    for m in &r.modes {
        let mut row = format!("| {} |", m.name);
        for t in &r.thresholds_m {
            for v in &m.place_recall[&super::threshold_key(*t)] {
                let _ = write!(row, " {} |", pct(*v));
            }
        }
        for t in &r.thresholds_m {
            let v = m.performance_ratio[&super::threshold_key(*t)];
            let _ = write!(row, " {} |", v.map_or("-".into(), |v| format!("{v:.3}")));
        }
        let _ = writeln!(
            row,
            " {}% | {} | {} | {:.2} | {} |",
            pct(m.memory_usage),
            human_bytes(m.bytes_read_mean),
            m.index,
            m.levels_searched_mean,
            m.fallbacks
        );
        s.push_str(&row);
    }
    let _ = writeln!(s);
    for t in &r.thresholds_m {
        let _ = writeln!(
            s,
            "Queries with no tile within {t} m (left out of place recall at {t} m): {}.",
            r.no_positive[&super::threshold_key(*t)]
        );
    }
}

/// Bytes in binary units.
fn human_bytes(b: f64) -> String {
    match b {
        b if b >= 1024.0 * 1024.0 => format!("{:.1} MiB", b / (1024.0 * 1024.0)),
        b if b >= 1024.0 => format!("{:.1} KiB", b / 1024.0),
        b => format!("{b:.0} B"),
    }
}

/// Latency per mode and stage.
fn latency_table(s: &mut String, r: &Report) {
    let _ = writeln!(s, "\n## Latency per query (ms, p50 / p95)\n");
    let _ = writeln!(s, "| Method | encode | height | place | total |\n|---|---|---|---|---|");
    for m in &r.modes {
        let mut row = format!("| {} |", m.name);
        for stage in ["encode", "height", "place", "total"] {
            let p = &m.latency_ms[stage];
            let _ = write!(row, " {:.2} / {:.2} |", p.p50, p.p95);
        }
        let _ = writeln!(s, "{row}");
    }
    let _ = writeln!(s, "\nEncode times are a batch's time divided by its size.\n");
}

/// Position, heading and height of the default lookup's answers, refined beside retrieval only.
fn localisation_table(s: &mut String, r: &Report) {
    if r.localisation.is_empty() {
        return;
    }
    let _ = writeln!(s, "## Localisation (the default lookup's answers)\n");
    if let Some(l) = r.localisation.values().next() {
        let _ = writeln!(s, "Top {} candidates refined, matched by {}.\n", l.refine, l.matcher);
    }
    let _ = writeln!(
        s,
        "| Heading | Answer | refined % | median / mean / p90 error (m) | within 5 / 10 / 25 / 50 m (%) | heading error median / p90 (deg) | height error median (%) | precision / coverage at confidence 0.9 (%) | ECE | refine p50 / p95 (ms) |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
    for (mode, l) in &r.localisation {
        for (kind, f) in [("refined", &l.refined), ("retrieval only", &l.retrieval_only)] {
            let w = |k: &str| 100.0 * f.within_m.get(k).copied().unwrap_or(0.0);
            let heading = f
                .heading_error_deg
                .map_or("-".into(), |h| format!("{:.2} / {:.2}", h.median, h.p90));
            let height = f
                .height_error_fraction
                .map_or("-".into(), |h| format!("{:.1}", 100.0 * h.median));
            let precision = f
                .confidence
                .precision_at_sure
                .map_or("-".into(), |p| format!("{:.1}", 100.0 * p));
            let ms = if kind == "refined" {
                format!("{:.0} / {:.0}", l.refine_ms.p50, l.refine_ms.p95)
            } else {
                "-".into()
            };
            let _ = writeln!(
                s,
                "| {mode} | {kind} | {:.1} | {:.1} / {:.1} / {:.1} | {:.1} / {:.1} / {:.1} / {:.1} | {heading} | {height} | {precision} / {:.1} | {:.3} | {ms} |",
                100.0 * f.refined_fraction,
                f.error_m.median,
                f.error_m.mean,
                f.error_m.p90,
                w("5"),
                w("10"),
                w("25"),
                w("50"),
                100.0 * f.confidence.coverage_at_sure,
                f.confidence.ece
            );
        }
        if !l.reasons.is_empty() {
            let why: Vec<String> = l.reasons.iter().map(|(k, n)| format!("{k} {n}")).collect();
            let _ = writeln!(
                s,
                "| {mode} | not refined, by reason | {} | | | | | | | |",
                why.join(", ")
            );
        }
    }
    let _ = writeln!(
        s,
        "\nConfidence is the probability of lying within 25 m ({}).\n",
        r.calibration.provenance
    );
}

/// The plots.
fn plot_links(s: &mut String) {
    let _ = writeln!(s, "## Plots\n");
    let _ = writeln!(s, "![Place recall against N](recall.png)\n");
    let _ = writeln!(s, "![Memory usage against performance ratio](memory.png)\n");
    let _ = writeln!(s, "![Height confusion matrix](height_confusion.png)\n");
    let _ = writeln!(s, "![Position error CDF](localisation_cdf.png)\n");
    let _ = writeln!(s, "![Confidence calibration](calibration.png)\n");
}

/// The picture grid and its rows: each example query and its top-1 tile.
/// A query's refined error for the examples table: metres, or `not refined (reason)`.
fn refined_error(q: &super::QueryOutcome) -> String {
    match q.shown_localisation() {
        Some(l) if l.reason.is_none() => format!("{:.1}", l.refined.error_m),
        Some(l) => format!("not refined ({})", l.reason_kind.as_ref().map_or("-", |r| r.kind())),
        None => "-".into(),
    }
}

fn examples_table(s: &mut String, r: &Report, grid_mode: &str, examples: &[usize]) {
    if !examples.is_empty() {
        let _ = writeln!(
            s,
            "## Examples ({grid_mode}, top 5; green: within {} m; last column: the photo's refined footprint \
             (blue) over the map, the cross where it was taken, green within 25 m, red beyond, grey unrefined)\n\n\
             ![Examples](examples.png)\n",
            r.thresholds_m.first().copied().unwrap_or(100.0)
        );
        let _ = writeln!(
            s,
            "| row | query | height (m) | top-1 tile | its distance (m) | refined error (m) |\n|---|---|---|---|---|---|"
        );
        for (row, &i) in examples.iter().enumerate() {
            let q = &r.per_query[i];
            let h = &q.modes[grid_mode];
            let _ = writeln!(
                s,
                "| {} | `{}` | {} | {} | {:.0} | {} |",
                row + 1,
                q.image.display(),
                q.height_m.map_or("-".into(), |h| format!("{h:.0}")),
                h.tile_ids.first().map_or("-", |t| t.as_str()),
                h.distances_m.first().copied().unwrap_or(f64::NAN),
                refined_error(q)
            );
        }
    }
}
