//! Plot helpers shared by every picture hevpr draws (evaluation reports, training curves): the font,
//! PNG output through plotters' bitmap backend, the palette, lines and legends.

use crate::error::{AtPath, FileError};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Registers a TrueType font as plotters' sans-serif: $HEVPR_FONT, else DejaVu Sans where Debian, Arch or
/// Fedora put it.
pub fn font() -> Result<(), String> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let candidates: Vec<String> = std::env::var("HEVPR_FONT")
            .into_iter()
            .chain(FONT_PATHS.iter().map(|s| s.to_string()))
            .collect();
        let path = candidates
            .iter()
            .find(|p| Path::new(p).exists())
            .ok_or("plots need a TrueType font: install fonts-dejavu-core, or set HEVPR_FONT to a .ttf file")?;
        let bytes: &'static [u8] = Box::leak(
            std::fs::read(path)
                .map_err(|e| format!("{path}: {e}"))?
                .into_boxed_slice(),
        );
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("{path}: not a TrueType font"))
    })
    .clone()
}

/// A plotters error as text.
pub fn text(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// Draws a white `size` picture with `draw` and saves it as the PNG `path`; errors name the file.
pub fn draw_png(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend, Shift>) -> Result<(), String>,
) -> Result<(), FileError> {
    draw_png_on(path, size, vec![255u8; (size.0 * size.1 * 3) as usize], draw)
}

/// [`draw_png`] over `buf`, an RGB picture of `size` (a map, say).
pub fn draw_png_on(
    path: &Path,
    size: (u32, u32),
    mut buf: Vec<u8>,
    draw: impl FnOnce(&DrawingArea<BitMapBackend, Shift>) -> Result<(), String>,
) -> Result<(), FileError> {
    font().at(path)?;
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        draw(&root).at(path)?;
        root.present().at(path)?;
    }
    image::save_buffer(path, &buf, size.0, size.1, image::ExtendedColorType::Rgb8).at(path)
}

/// The `i`th colour of the palette (matplotlib's first six), repeating.
pub fn palette(i: usize) -> RGBColor {
    [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
    ][i % 6]
}

/// A chart with metres, steps or counts on both axes.
pub type Chart<'a, 'b> = ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// A labelled line through `pts` in `c`, with a dot of radius `dot` at each point (none for 0).
pub fn line(chart: &mut Chart, pts: &[(f64, f64)], c: RGBColor, label: &str, dot: u32) -> Result<(), String> {
    chart
        .draw_series(LineSeries::new(pts.to_vec(), c.stroke_width(2)))
        .map_err(text)?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
    if dot > 0 {
        chart
            .draw_series(pts.iter().map(|&p| Circle::new(p, dot, c.filled())))
            .map_err(text)?;
    }
    Ok(())
}

/// The chart's legend box at `pos`.
pub fn legend<'a>(chart: &mut Chart<'a, 'a>, pos: SeriesLabelPosition) -> Result<(), String> {
    chart
        .configure_series_labels()
        .position(pos)
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .label_font(("sans-serif", 15))
        .draw()
        .map_err(text)
}
