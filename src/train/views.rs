//! Training and validation views from the recipe's own imagery. A place is a point at one level; its
//! views are the north-up tile the database would store there, then simulated photos through
//! synth-queries' renderer: a height anywhere inside the level, a heading residual (small when the
//! heading is known, any when it is not), a small centre offset, photometric jitter, blur and JPEG,
//! and as much tilt, colour, season and optics as the run's realism preset says.
//! A photo is rendered as what the encoder sees of it: the camera's centred square turned north-up by
//! the heading it reports, so off by the residual, read from the least ground that holds it.
//!
//! Ground is split once: validation places lie wholly inside the held-out region; training places render
//! nothing inside it or inside a guard band around it as wide as the largest footprint radius (half the
//! largest tile side).

use crate::camera::Camera;
use crate::encoder::preprocess;
use crate::imagery::{GroundWindow, ImageryError, Mosaic, TileReader};
use crate::levels::Level;
use crate::render::{degrade, develop, render_frame, Frame, Jitter, Realism, RealismLevel};
use crate::units::{Degrees, Metres};
use geo::{Coord, Rect};
use image::{Rgb32FImage, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How a place's photos vary.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PhotoStyle {
    /// The turned photo's heading error is uniform in +-this (degrees): the heading sensor's error when
    /// the heading is known, 180 when it is not.
    pub heading_residual_deg: f64,
    /// The photo centre lies within this fraction of the tile side of the place, and within
    /// `max_offset_m`: the grid's tiles lie a tile side apart, so a photo is up to half a side from the
    /// nearest one, and evaluation counts tiles within 100 m as correct.
    pub offset_fraction: f64,
    pub max_offset_m: f64,
    /// Photometric jitter strength (see [`Jitter::draw`]).
    pub jitter: f64,
    /// Gaussian blur sigma is uniform in [0, this] pixels of the photo.
    pub max_blur_px: f32,
    /// JPEG quality is uniform in this range.
    pub jpeg_quality: (u8, u8),
    /// Rendered photo side in pixels (the encoder's input is resized from it).
    pub width_px: u32,
    /// How far photos differ from the map besides (tilt, colour, season, optics, noise; its JPEG
    /// quality caps the range above): synth-queries' presets.
    #[serde(default)]
    pub realism: RealismLevel,
}

impl PhotoStyle {
    /// The largest photo centre offset at `level`.
    pub fn max_offset(&self, level: &Level) -> Metres {
        Metres((self.offset_fraction * level.footprint_m.0).min(self.max_offset_m))
    }

    /// Training photos for a heading that is known to within 10 degrees, or unknown, at `realism`.
    pub fn training(heading_known: bool, realism: RealismLevel) -> PhotoStyle {
        PhotoStyle {
            heading_residual_deg: if heading_known { 10.0 } else { 180.0 },
            offset_fraction: 0.5,
            max_offset_m: 100.0,
            jitter: 0.2,
            max_blur_px: 1.2,
            jpeg_quality: (50, 95),
            width_px: 300,
            realism,
        }
    }

    /// Validation photos: another jitter than training's.
    pub fn validation(heading_known: bool, realism: RealismLevel) -> PhotoStyle {
        PhotoStyle {
            jitter: 0.15,
            max_blur_px: 0.8,
            jpeg_quality: (70, 95),
            ..PhotoStyle::training(heading_known, realism)
        }
    }
}

/// One place: a point at a level.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Place {
    /// Index into the recipe's levels.
    pub level: usize,
    pub x: Metres,
    pub y: Metres,
}

/// Where training and validation may render.
#[derive(Debug, Clone)]
pub struct Ground {
    /// The mission area.
    pub area: Rect,
    /// The held-out rectangle.
    pub holdout: Rect,
    /// Width of the band around the holdout that training never renders.
    pub guard: Metres,
}

fn contains(outer: &Rect, r: &Rect) -> bool {
    r.min().x >= outer.min().x && r.min().y >= outer.min().y && r.max().x <= outer.max().x && r.max().y <= outer.max().y
}

fn square(x: f64, y: f64, half: f64) -> Rect {
    Rect::new(
        Coord {
            x: x - half,
            y: y - half,
        },
        Coord {
            x: x + half,
            y: y + half,
        },
    )
}

impl Ground {
    /// The held-out rectangle grown by the guard band.
    pub fn excluded(&self) -> Rect {
        let g = self.guard.0;
        Rect::new(
            Coord {
                x: self.holdout.min().x - g,
                y: self.holdout.min().y - g,
            },
            Coord {
                x: self.holdout.max().x + g,
                y: self.holdout.max().y + g,
            },
        )
    }

    /// Whether a training window of half side `half` around (x, y) stays in the area and out of the
    /// excluded ground.
    pub fn trains(&self, x: f64, y: f64, half: f64) -> bool {
        let w = square(x, y, half);
        let e = self.excluded();
        let apart =
            w.max().x <= e.min().x || w.min().x >= e.max().x || w.max().y <= e.min().y || w.min().y >= e.max().y;
        contains(&self.area, &w) && apart
    }

    /// Whether a validation window lies wholly inside the holdout (and the area).
    pub fn validates(&self, x: f64, y: f64, half: f64) -> bool {
        let w = square(x, y, half);
        contains(&self.holdout, &w) && contains(&self.area, &w)
    }
}

/// The largest half side of any window a place of `level` renders: its tile, or a photo from the top of
/// the level at the largest residual, moved by the largest offset.
pub fn place_radius(camera: &Camera, level: &Level, style: &PhotoStyle) -> Metres {
    let side = camera.square_footprint(level.max_m).0;
    let turn = style.heading_residual_deg.abs().min(45.0).to_radians();
    // A tilted camera sees farther: the corner ray's angle grows by up to the tilt of both axes.
    let (h, tilt) = (
        level.max_m.0,
        style.realism.realism().tilt.0.to_radians() * std::f64::consts::SQRT_2,
    );
    let reach = |r: f64| h * ((r / h).atan() + tilt).min(1.4).tan();
    let photo = reach(side / 2.0 * (turn.cos() + turn.sin())) + style.max_offset(level).0;
    Metres((level.footprint_m.0 / 2.0).max(photo))
}

/// The guard band: the largest footprint radius, half the largest tile side.
pub fn guard_band(levels: &[Level]) -> Metres {
    Metres(levels.iter().map(|l| l.footprint_m.0 / 2.0).fold(0.0, f64::max))
}

/// The tile window of a place.
pub fn tile_window(mosaic: &Mosaic, level: &Level, x: Metres, y: Metres) -> GroundWindow {
    let side = level.footprint_m;
    GroundWindow {
        min_x: Metres(x.0 - side.0 / 2.0),
        max_y: Metres(y.0 + side.0 / 2.0),
        side,
        epsg: mosaic.epsg,
    }
}

/// What views are drawn from: the imagery, the camera and the recipe's levels.
#[derive(Clone, Copy)]
pub struct Scene<'a> {
    pub mosaic: &'a Mosaic,
    pub camera: &'a Camera,
    pub levels: &'a [Level],
}

/// How places are drawn: from `area`, `per_level` at each level, each tile with at least `min_valid`
/// valid pixels, sized for photos of `style`.
pub struct PlaceDraw<'a> {
    pub area: &'a Rect,
    pub style: &'a PhotoStyle,
    pub per_level: usize,
    pub min_valid: f64,
}

/// Up to `draw.per_level` places at each level whose windows pass `fits` and whose tile has enough valid
/// pixels, drawn uniformly from the area; levels in order, then places.
pub fn sample_places(
    reader: &mut TileReader,
    scene: Scene,
    draw: &PlaceDraw,
    fits: impl Fn(f64, f64, f64) -> bool,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<Place>, ImageryError> {
    let (mosaic, area, per_level) = (scene.mosaic, draw.area, draw.per_level);
    let mut out = Vec::new();
    for (li, level) in scene.levels.iter().enumerate() {
        let half = place_radius(scene.camera, level, draw.style).0;
        let (x0, x1) = (area.min().x + half, area.max().x - half);
        let (y0, y1) = (area.min().y + half, area.max().y - half);
        if x0 >= x1 || y0 >= y1 {
            continue;
        }
        let (mut made, mut tries) = (0, 0);
        while made < per_level && tries < 200 * per_level {
            tries += 1;
            let (x, y) = (rng.random_range(x0..x1), rng.random_range(y0..y1));
            if !fits(x, y, half) {
                continue;
            }
            let px = reader.read(&tile_window(mosaic, level, Metres(x), Metres(y)), 32)?;
            if px.valid_fraction < draw.min_valid {
                continue;
            }
            out.push(Place {
                level: li,
                x: Metres(x),
                y: Metres(y),
            });
            made += 1;
        }
    }
    Ok(out)
}

/// How a place's views are made: `views` images (the tile, then photos of `style`) at `size` pixels,
/// from `seed`.
pub struct ViewSpec<'a> {
    pub views: usize,
    pub size: u32,
    pub style: &'a PhotoStyle,
    pub seed: u64,
}

/// The views of one place, ready for the encoder: the tile first, then photos. The same place and spec
/// give the same images.
pub fn render_place(
    reader: &mut TileReader,
    scene: Scene,
    place: &Place,
    spec: &ViewSpec,
) -> Result<Vec<Rgb32FImage>, ImageryError> {
    let (mosaic, camera, level) = (scene.mosaic, scene.camera, &scene.levels[place.level]);
    let (views, size, style, seed) = (spec.views, spec.size, spec.style, spec.seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let tile = reader.read(&tile_window(mosaic, level, place.x, place.y), size as usize)?;
    let mut out = vec![tile.to_rgb32f()];
    while out.len() < views {
        let h = Metres(rng.random_range(level.min_m.0..level.max_m.0));
        let (r, phi) = (
            rng.random_range(0.0..=style.max_offset(level).0),
            rng.random_range(0.0..std::f64::consts::TAU),
        );
        let residual = rng.random_range(-style.heading_residual_deg..=style.heading_residual_deg);
        let realism: Realism = style.realism.realism();
        let look = realism.draw(&mut rng);
        let frame = Frame {
            centre_x: Metres(place.x.0 + r * phi.cos()),
            centre_y: Metres(place.y.0 + r * phi.sin()),
            width: camera.square_footprint(h),
            aspect: 1.0,
            yaw: Degrees(residual),
            height: h,
            pitch: look.pitch,
            roll: look.roll,
        };
        let (img, _) = render_frame(reader, mosaic.epsg, &frame, style.width_px)?;
        let img = degrade(img, &look);
        let mut jitter = Jitter::draw(&mut rng, style.jitter);
        jitter.noise = jitter.noise.hypot(look.noise);
        let photo = develop(&img, &jitter, &mut rng);
        let sigma = rng.random_range(0.0..=style.max_blur_px);
        let photo: RgbImage = if sigma > 0.05 {
            image::imageops::blur(&photo, sigma)
        } else {
            photo
        };
        let quality = rng.random_range(style.jpeg_quality.0..=style.jpeg_quality.1);
        let quality = if realism.jpeg_quality < Realism::NONE.jpeg_quality {
            quality.min(look.jpeg_quality)
        } else {
            quality
        };
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, quality)
            .encode_image(&photo)
            .map_err(|e| ImageryError::Read {
                path: "a simulated photo".into(),
                message: e.to_string(),
            })?;
        let decoded = image::load_from_memory(&jpeg).map_err(|e| ImageryError::Read {
            path: "a simulated photo".into(),
            message: e.to_string(),
        })?;
        out.push(preprocess::square(&decoded.to_rgb32f(), size));
    }
    Ok(out)
}
#[cfg(test)]
mod tests {
    use super::*;

    fn ground() -> Ground {
        Ground {
            area: Rect::new(Coord { x: 0.0, y: 0.0 }, Coord { x: 1000.0, y: 500.0 }),
            holdout: Rect::new(Coord { x: 500.0, y: 0.0 }, Coord { x: 1000.0, y: 500.0 }),
            guard: Metres(100.0),
        }
    }

    #[test]
    fn training_windows_keep_out_of_the_holdout_and_its_guard_band() {
        let g = ground();
        assert!(g.trains(300.0, 250.0, 100.0));
        assert!(!g.trains(350.0, 250.0, 100.0), "reaches into the guard band");
        assert!(!g.trains(50.0, 250.0, 100.0), "leaves the area");
        assert!(g.validates(700.0, 250.0, 100.0));
        assert!(!g.validates(550.0, 250.0, 100.0), "crosses the holdout's edge");
    }
}
