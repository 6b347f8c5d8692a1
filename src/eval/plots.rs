//! The report's pictures: recall@N per mode, memory usage against performance ratio, the height confusion
//! matrix (plotters, labelled in DejaVu Sans), and a grid of example queries with their top tiles and
//! their refined footprints.

use super::{EvalError, Report};
use crate::error::AtPath;
use crate::imagery::{GroundWindow, Mosaic};
use crate::plot::{draw_png, font, legend, line, palette, text};
use crate::recipe::Recipe;
use crate::units::{Epsg, Metres};
use image::{Rgb, RgbImage};
use plotters::prelude::*;
use std::collections::HashMap;
use std::path::Path;

const SIZE: (u32, u32) = (1000, 480);

/// recall.png: place recall against N, one line per mode, a panel per threshold.
pub fn recall(dir: &Path, r: &Report) -> Result<(), EvalError> {
    Ok(draw_png(&dir.join("recall.png"), SIZE, |root| {
        let panels = root.split_evenly((1, r.thresholds_m.len().max(1)));
        for (panel, t) in panels.iter().zip(&r.thresholds_m) {
            let key = super::threshold_key(*t);
            let mut chart = ChartBuilder::on(panel)
                .caption(format!("Place recall, positives within {t} m"), ("sans-serif", 20))
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(48)
                .build_cartesian_2d(0f64..21f64, 0f64..1.02f64)
                .map_err(text)?;
            chart.configure_mesh().x_desc("N").y_desc("R@N").draw().map_err(text)?;
            for (i, m) in r.modes.iter().enumerate() {
                let pts: Vec<(f64, f64)> = r
                    .recall_ns
                    .iter()
                    .zip(&m.place_recall[&key])
                    .map(|(&n, &v)| (n as f64, v))
                    .collect();
                line(&mut chart, &pts, palette(i), &m.name, 4)?;
            }
            legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        }
        Ok(())
    })?)
}

/// localisation_cdf.png: the share of queries within each position error, refined and retrieval only,
/// per heading mode.
pub fn error_cdf(dir: &Path, r: &Report) -> Result<(), EvalError> {
    Ok(draw_png(&dir.join("localisation_cdf.png"), SIZE, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption("Position error of the default lookup's answers", ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d(-0.3f64..3f64, 0f64..1.02f64)
            .map_err(text)?;
        // Log-scaled by hand: x is log10 of the error, labelled in metres.
        chart
            .configure_mesh()
            .x_desc("error (m, log scale)")
            .y_desc("share of queries within")
            .x_label_formatter(&|v| format!("{:.1}", 10f64.powf(*v)))
            .draw()
            .map_err(text)?;
        let mut i = 0;
        for mode in r.localisation.keys() {
            for (kind, refined) in [("refined", true), ("retrieval only", false)] {
                let mut e: Vec<f64> = (r.per_query.iter())
                    .filter_map(|q| q.localisation.get(mode))
                    .map(|l| {
                        if refined {
                            l.refined.error_m
                        } else {
                            l.retrieval_only.error_m
                        }
                    })
                    .collect();
                e.sort_by(f64::total_cmp);
                let n = e.len().max(1) as f64;
                let pts: Vec<(f64, f64)> = (e.iter().enumerate())
                    .map(|(k, &v)| (v.clamp(0.5, 1000.0).log10(), (k + 1) as f64 / n))
                    .collect();
                line(&mut chart, &pts, palette(i), &format!("{mode}, {kind}"), 0)?;
                i += 1;
            }
        }
        legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        Ok(())
    })?)
}

/// calibration.png: the share within 25 m against the stated confidence, in ten bins, per heading mode.
pub fn calibration(dir: &Path, r: &Report) -> Result<(), EvalError> {
    Ok(draw_png(&dir.join("calibration.png"), (600, 520), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption("Confidence calibration (within 25 m)", ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d(0f64..1f64, 0f64..1.02f64)
            .map_err(text)?;
        chart
            .configure_mesh()
            .x_desc("confidence")
            .y_desc("share within 25 m")
            .draw()
            .map_err(text)?;
        line(
            &mut chart,
            &[(0.0, 0.0), (1.0, 1.0)],
            RGBColor(160, 160, 160),
            "perfect",
            0,
        )?;
        for (i, mode) in r.localisation.keys().enumerate() {
            let mut bins = [(0.0, 0.0, 0usize); 10];
            for l in r.per_query.iter().filter_map(|q| q.localisation.get(mode)) {
                let b = ((l.refined.confidence * 10.0) as usize).min(9);
                bins[b].0 += l.refined.confidence;
                bins[b].1 += (l.refined.error_m <= crate::localise::calibration::WITHIN_M) as u8 as f64;
                bins[b].2 += 1;
            }
            let pts: Vec<(f64, f64)> = (bins.iter().filter(|b| b.2 > 0))
                .map(|&(p, y, n)| (p / n as f64, y / n as f64))
                .collect();
            line(&mut chart, &pts, palette(i), mode, 5)?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        Ok(())
    })?)
}

/// memory.png: performance ratio against memory usage, a point per mode, a panel per threshold.
pub fn memory(dir: &Path, r: &Report) -> Result<(), EvalError> {
    Ok(draw_png(&dir.join("memory.png"), SIZE, |root| {
        let panels = root.split_evenly((1, r.thresholds_m.len().max(1)));
        for (panel, t) in panels.iter().zip(&r.thresholds_m) {
            let key = super::threshold_key(*t);
            let top = r
                .modes
                .iter()
                .filter_map(|m| m.performance_ratio[&key])
                .fold(1.0f64, f64::max)
                * 1.1;
            let mut chart = ChartBuilder::on(panel)
                .caption(format!("Memory against performance ({t} m)"), ("sans-serif", 20))
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(48)
                .build_cartesian_2d(0f64..1.05f64, 0f64..top)
                .map_err(text)?;
            chart
                .configure_mesh()
                .x_desc("memory usage (bytes searched / full)")
                .y_desc("performance ratio")
                .draw()
                .map_err(text)?;
            for (i, m) in r.modes.iter().enumerate() {
                let Some(ratio) = m.performance_ratio[&key] else {
                    continue;
                };
                let p = (m.memory_usage, ratio);
                let c = palette(i);
                chart.draw_series([Circle::new(p, 6, c.filled())]).map_err(text)?;
                chart
                    .draw_series([Text::new(m.name.clone(), p, ("sans-serif", 15))])
                    .map_err(text)?;
            }
        }
        Ok(())
    })?)
}

/// height_confusion.png: true level (rows) against the top-1 height hit's level (columns).
pub fn confusion(dir: &Path, r: &Report) -> Result<(), EvalError> {
    let size = (640u32, 600u32);
    let n = r.height.levels_m.len();
    let most = r.height.confusion.iter().flatten().copied().max().unwrap_or(0).max(1);
    Ok(draw_png(&dir.join("height_confusion.png"), size, |root| {
        let labels = r.height.levels_m.clone();
        // Cells are centred on integer coordinates, so ticks fall on level indices.
        let fmt = move |v: &f64| {
            let near = v.round();
            if (v - near).abs() > 1e-6 || near < 0.0 {
                return String::new();
            }
            labels.get(near as usize).map(|h| format!("{h:.0}")).unwrap_or_default()
        };
        let mut chart = ChartBuilder::on(root)
            .caption("Height: true level (rows) and top-1 height hit", ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(-0.5f64..n as f64 - 0.5, n as f64 - 0.5..-0.5f64)
            .map_err(text)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(n + 1)
            .y_labels(n + 1)
            .x_label_formatter(&fmt)
            .y_label_formatter(&fmt)
            .x_desc("predicted level (m)")
            .y_desc("true level (m)")
            .draw()
            .map_err(text)?;
        for (t, row) in r.height.confusion.iter().enumerate() {
            for (p, &c) in row.iter().enumerate() {
                let shade = 255 - (200 * c / most) as u8;
                let colour = RGBColor(shade, shade, 255);
                let (x0, y0) = (p as f64 - 0.5, t as f64 - 0.5);
                chart
                    .draw_series([Rectangle::new([(x0, y0), (x0 + 1.0, y0 + 1.0)], colour.filled())])
                    .map_err(text)?;
                if c > 0 {
                    chart
                        .draw_series([Text::new(format!("{c}"), (x0 + 0.35, y0 + 0.4), ("sans-serif", 14))])
                        .map_err(text)?;
                }
            }
        }
        Ok(())
    })?)
}

/// What the picture grid shows.
pub struct ExampleGrid<'a> {
    /// The mode whose hits are shown.
    pub mode: &'a str,
    /// The database's recipe, whose imagery gives the tile pixels.
    pub recipe: &'a Path,
    pub count: usize,
    pub threshold_m: f64,
    pub epsg: Epsg,
    /// Each tile's centre and side, metres.
    pub tiles: HashMap<String, (f64, f64, f64)>,
}

const THUMB: u32 = 128;
const GAP: u32 = 8;
const BORDER: u32 = 5;
/// Height of the caption line under each row of the example grid.
const CAPTION: u32 = 22;

/// The caption of a query row: its image, height, heading and the top-1 tile's distance.
fn caption(q: &super::QueryOutcome, top1_m: Option<f64>) -> String {
    let name = q
        .image
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let or_dash = |v: Option<f64>, unit: &str| v.map_or("-".to_string(), |v| format!("{v:.0} {unit}"));
    format!(
        "{name}: height {}, heading {}, top-1 at {}",
        or_dash(q.height_m, "m"),
        or_dash(q.yaw_deg, "deg"),
        or_dash(top1_m, "m")
    )
}

/// The last cell of an example row: the map around the refined answer with the photo's refined footprint
/// drawn on it (blue) and the true position marked (a cross), framed green within 25 m, red beyond and
/// grey when the answer was not refined; its caption; the footprint's and the cross's lines in canvas
/// pixels.
struct RefinedCell {
    thumb: RgbImage,
    frame: Rgb<u8>,
    caption: String,
    lines: Vec<Vec<(i32, i32)>>,
}

/// The refined cell of query `q` at canvas offset `at`, read through `reader`.
fn refined_cell(
    q: &super::QueryOutcome,
    reader: &mut crate::imagery::TileReader,
    epsg: Epsg,
    at: (u32, u32),
) -> Result<Option<RefinedCell>, EvalError> {
    let Some(l) = q.shown_localisation() else {
        return Ok(None);
    };
    let corners = &l.footprint;
    if corners.is_empty() || !l.refined.error_m.is_finite() {
        return Ok(None);
    }
    let xs = corners.iter().map(|c| c[0]).chain([q.x, l.refined.x]);
    let ys = corners.iter().map(|c| c[1]).chain([q.y, l.refined.y]);
    let (x0, x1) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    let (y0, y1) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    let side = (x1 - x0).max(y1 - y0) * 1.15;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let window = GroundWindow {
        min_x: Metres(cx - side / 2.0),
        max_y: Metres(cy + side / 2.0),
        side: Metres(side),
        epsg,
    };
    let tile = reader.read(&window, THUMB as usize)?.to_rgb32f();
    let px = |x: f64, y: f64| {
        let u = (x - window.min_x.0) / side * THUMB as f64;
        let v = (window.max_y.0 - y) / side * THUMB as f64;
        (
            (at.0 + BORDER) as i32 + u.round() as i32,
            (at.1 + BORDER) as i32 + v.round() as i32,
        )
    };
    let mut outline: Vec<(i32, i32)> = corners.iter().map(|c| px(c[0], c[1])).collect();
    outline.push(outline[0]);
    let (tx, ty) = px(q.x, q.y);
    let lines = vec![
        outline,
        vec![(tx - 6, ty - 6), (tx + 6, ty + 6)],
        vec![(tx - 6, ty + 6), (tx + 6, ty - 6)],
    ];
    let within = l.refined.error_m <= crate::localise::calibration::WITHIN_M;
    let (frame, caption) = match (&l.reason, within) {
        (Some(reason), _) => (Rgb([150, 150, 150]), format!("not refined: {reason}")),
        (None, true) => (Rgb([30, 170, 60]), format!("refined {:.1} m", l.refined.error_m)),
        (None, false) => (Rgb([210, 40, 40]), format!("refined {:.0} m", l.refined.error_m)),
    };
    let caption = format!("{caption}, conf {:.2}", l.refined.confidence);
    Ok(Some(RefinedCell {
        thumb: to_rgb8(&tile),
        frame,
        caption: truncate(&caption, 24),
        lines,
    }))
}

/// `text` cut to `chars` characters, with an ellipsis when cut.
fn truncate(text: &str, chars: usize) -> String {
    if text.chars().count() <= chars {
        return text.to_string();
    }
    text.chars().take(chars - 1).chain(['…']).collect()
}

/// A square thumbnail of `img`, THUMB pixels a side.
fn to_rgb8(img: &image::Rgb32FImage) -> RgbImage {
    let sq = crate::encoder::preprocess::square(img, THUMB);
    RgbImage::from_fn(THUMB, THUMB, |x, y| {
        let p = sq.get_pixel(x, y).0;
        Rgb(p.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8))
    })
}

/// examples.png: a row per example query, its picture, its top tiles framed green when the tile lies
/// within the threshold of the query and red otherwise, then its refined footprint ([`RefinedCell`]);
/// each tile captioned with its distance and each row with the query's height, heading and top-1
/// distance. Returns the examples' indices.
pub fn examples(dir: &Path, r: &Report, grid: &ExampleGrid) -> Result<Vec<usize>, EvalError> {
    let ExampleGrid {
        mode,
        recipe: recipe_path,
        count,
        threshold_m,
        epsg,
        tiles,
    } = grid;
    let (count, threshold_m) = (*count, *threshold_m);
    let path = dir.join("examples.png");
    let recipe = Recipe::load(recipe_path).at(recipe_path)?;
    let mosaic = Mosaic::open(&recipe)?;
    let mut reader = mosaic.reader()?;
    let n = r.per_query.len();
    let picks: Vec<usize> = (0..count.min(n)).map(|i| i * n / count.min(n)).collect();
    // The query, five tiles and the refined footprint.
    let (tiles_shown, cols) = (5usize, 7u32);
    let cell = THUMB + 2 * BORDER + GAP;
    let row_h = cell + 2 * CAPTION;
    let white = Rgb([255, 255, 255]);
    let mut canvas = RgbImage::from_pixel(cols * cell + GAP, picks.len() as u32 * row_h + GAP, white);
    let mut captions: Vec<(i32, i32, String)> = Vec::new();
    let mut lines: Vec<Vec<(i32, i32)>> = Vec::new();
    for (row, &i) in picks.iter().enumerate() {
        let q = &r.per_query[i];
        let y0 = GAP + row as u32 * row_h;
        let query = crate::encoder::preprocess::open(&q.image).at(&q.image)?;
        let mut place = |col: u32, thumb: &RgbImage, frame: Rgb<u8>| {
            let x0 = GAP + col * cell;
            for y in 0..THUMB + 2 * BORDER {
                for x in 0..THUMB + 2 * BORDER {
                    canvas.put_pixel(x0 + x, y0 + y, frame);
                }
            }
            image::imageops::replace(&mut canvas, thumb, (x0 + BORDER) as i64, (y0 + BORDER) as i64);
        };
        place(0, &to_rgb8(&query), Rgb([90, 90, 90]));
        let hits = &q.modes[*mode];
        let below = (y0 + THUMB + 2 * BORDER + 4) as i32;
        captions.push((
            GAP as i32,
            below + CAPTION as i32,
            caption(q, hits.distances_m.first().copied()),
        ));
        for (k, (id, d)) in hits
            .tile_ids
            .iter()
            .zip(&hits.distances_m)
            .take(tiles_shown)
            .enumerate()
        {
            let Some(&(x, y, side)) = tiles.get(id) else {
                continue;
            };
            let window = GroundWindow {
                min_x: Metres(x - side / 2.0),
                max_y: Metres(y + side / 2.0),
                side: Metres(side),
                epsg: *epsg,
            };
            let tile = reader.read(&window, THUMB as usize)?.to_rgb32f();
            let frame = if *d <= threshold_m {
                Rgb([30, 170, 60])
            } else {
                Rgb([210, 40, 40])
            };
            place(k as u32 + 1, &to_rgb8(&tile), frame);
            captions.push((
                (GAP + (k as u32 + 1) * cell) as i32,
                below,
                format!("#{} {d:.0} m", k + 1),
            ));
        }
        let col = cols - 1;
        if let Some(c) = refined_cell(q, &mut reader, *epsg, (GAP + col * cell, y0))? {
            place(col, &c.thumb, c.frame);
            captions.push(((GAP + col * cell) as i32, below, c.caption));
            lines.extend(c.lines);
        }
    }
    font().at(&path)?;
    let (w, h) = canvas.dimensions();
    {
        let root = BitMapBackend::with_buffer(canvas.as_mut(), (w, h)).into_drawing_area();
        let style = ("sans-serif", 15).into_font().color(&BLACK);
        for l in &lines {
            let blue = RGBColor(40, 110, 240).stroke_width(2);
            root.draw(&PathElement::new(l.clone(), blue)).map_err(text).at(&path)?;
        }
        for (x, y, t) in &captions {
            root.draw_text(t, &style, (*x, *y)).map_err(text).at(&path)?;
        }
        root.present().map_err(text).at(&path)?;
    }
    canvas.save(&path).at(&path)?;
    Ok(picks)
}
