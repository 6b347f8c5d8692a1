//! track.png: a track over the database's map, beside the flight's truth when it is known.

use super::{FixKind, TrackFrame};
use crate::error::FileError;
use crate::imagery::{GroundWindow, MapRaster};
use crate::plot::{draw_png_on, text};
use crate::units::Metres;
use plotters::prelude::*;
use std::path::Path;

/// The picture's side, pixels.
const SIDE_PX: u32 = 1000;
const TRUTH: RGBColor = RGBColor(0, 200, 255);
const TRACK: RGBColor = RGBColor(230, 30, 30);
const PROPAGATED: RGBColor = RGBColor(255, 165, 0);
const ANSWER: RGBColor = RGBColor(200, 0, 200);

/// The square of ground the picture shows: the track's and the truth's extent with a margin, metres.
fn window(points: &[(f64, f64)], map: &MapRaster) -> Option<GroundWindow> {
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for &(x, y) in points {
        (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
    }
    if x0 > x1 {
        return None;
    }
    let side = (x1 - x0).max(y1 - y0) * 1.15 + 200.0;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    Some(GroundWindow {
        min_x: Metres(cx - side / 2.0),
        max_y: Metres(cy + side / 2.0),
        side: Metres(side),
        epsg: map.grid().epsg,
    })
}

/// A scale bar's length: 1, 2 or 5 times a power of ten, near a fifth of `side_m`.
fn bar_m(side_m: f64) -> f64 {
    let want = side_m / 5.0;
    let ten = 10f64.powf(want.log10().floor());
    [5.0, 2.0, 1.0]
        .into_iter()
        .map(|k| k * ten)
        .find(|&b| b <= want)
        .unwrap_or(ten)
}

/// Writes `path`: the map under the frames' track (red, a dot a fused or absolute frame, an orange ring
/// a propagated one), the frames' own answers (magenta) and `truth` (cyan; a position a frame, `None`
/// where unknown), with a legend and a scale bar. Errors name the file.
pub fn plot(
    path: &Path,
    map: &MapRaster,
    frames: &[TrackFrame],
    truth: &[Option<(f64, f64)>],
) -> Result<(), FileError> {
    let placed: Vec<(f64, f64, FixKind)> = (frames.iter())
        .filter(|f| f.estimate.x.is_finite())
        .map(|f| (f.estimate.x, f.estimate.y, f.estimate.fix))
        .collect();
    let known: Vec<(f64, f64)> = truth.iter().flatten().copied().collect();
    let all: Vec<(f64, f64)> = placed.iter().map(|p| (p.0, p.1)).chain(known.iter().copied()).collect();
    let w = window(&all, map).ok_or_else(|| FileError::new(path, "no frame was placed: nothing to plot"))?;
    let n = SIDE_PX as usize;
    let rgba = map.read_rgba(&w, n).map_err(|e| FileError::new(path, e.to_string()))?;
    // The map lightened a little (and grey where it does not reach), so the lines stand out.
    let buf: Vec<u8> = rgba
        .chunks_exact(4)
        .flat_map(|p| {
            let a = p[3] as f32 / 255.0;
            [0, 1, 2].map(|c| ((p[c] as f32 * a + 160.0 * (1.0 - a)) * 0.8 + 255.0 * 0.2) as u8)
        })
        .collect();
    let side = w.side.0;
    let px = |x: f64, y: f64| {
        let k = SIDE_PX as f64 / side;
        (((x - w.min_x.0) * k) as i32, ((w.max_y.0 - y) * k) as i32)
    };
    let answers: Vec<(i32, i32)> = (frames.iter())
        .filter_map(|f| f.absolute.as_ref())
        .filter(|a| a.x.is_finite())
        .map(|a| px(a.x, a.y))
        .filter(|&(x, y)| (0..SIDE_PX as i32).contains(&x) && (0..SIDE_PX as i32).contains(&y))
        .collect();
    draw_png_on(path, (SIDE_PX, SIDE_PX), buf, |root| {
        root.draw(&PathElement::new(
            known.iter().map(|&(x, y)| px(x, y)).collect::<Vec<_>>(),
            TRUTH.stroke_width(3),
        ))
        .map_err(text)?;
        for &p in &answers {
            root.draw(&Cross::new(p, 3, ANSWER.stroke_width(1))).map_err(text)?;
        }
        let line: Vec<(i32, i32)> = placed.iter().map(|p| px(p.0, p.1)).collect();
        root.draw(&PathElement::new(line, TRACK.stroke_width(2)))
            .map_err(text)?;
        for &(x, y, fix) in &placed {
            let dot = match fix {
                FixKind::Propagated => Circle::new(px(x, y), 3, PROPAGATED.stroke_width(1)),
                _ => Circle::new(px(x, y), 2, TRACK.filled()),
            };
            root.draw(&dot).map_err(text)?;
        }
        legend(root, frames.len(), !known.is_empty())?;
        scale_bar(root, side)
    })
}

fn legend(root: &DrawingArea<BitMapBackend, plotters::coord::Shift>, frames: usize, truth: bool) -> Result<(), String> {
    let rows: Vec<(&str, RGBColor)> = [
        ("fused track", TRACK),
        ("propagated (no fix used)", PROPAGATED),
        ("each frame's own answer", ANSWER),
    ]
    .into_iter()
    .chain(truth.then_some(("truth", TRUTH)))
    .collect();
    let h = 34 + 22 * rows.len() as i32;
    root.draw(&Rectangle::new([(10, 10), (290, 10 + h)], WHITE.mix(0.85).filled()))
        .map_err(text)?;
    root.draw(&Text::new(
        format!("hevpr track: {frames} frames"),
        (20, 18),
        ("sans-serif", 17),
    ))
    .map_err(text)?;
    for (i, (label, c)) in rows.into_iter().enumerate() {
        let y = 50 + 22 * i as i32;
        root.draw(&PathElement::new(vec![(20, y), (48, y)], c.stroke_width(3)))
            .map_err(text)?;
        root.draw(&Text::new(label, (58, y - 8), ("sans-serif", 15)))
            .map_err(text)?;
    }
    Ok(())
}

fn scale_bar(root: &DrawingArea<BitMapBackend, plotters::coord::Shift>, side_m: f64) -> Result<(), String> {
    let m = bar_m(side_m);
    let len = (m / side_m * SIDE_PX as f64) as i32;
    let (x, y) = (20, SIDE_PX as i32 - 30);
    root.draw(&Rectangle::new(
        [(x - 6, y - 26), (x + len + 6, y + 12)],
        WHITE.mix(0.85).filled(),
    ))
    .map_err(text)?;
    root.draw(&Rectangle::new([(x, y), (x + len, y + 6)], BLACK.filled()))
        .map_err(text)?;
    root.draw(&Text::new(format!("{m} m"), (x, y - 22), ("sans-serif", 15)))
        .map_err(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scale_bars_are_round() {
        assert_eq!(bar_m(1000.0), 200.0);
        assert_eq!(bar_m(3000.0), 500.0);
        assert_eq!(bar_m(40.0), 5.0);
    }
}
