//! Simulated query sets: drone photos at chosen heights, cut from georeferenced imagery with a random
//! centre in the mission area, a random yaw, the camera's frame (width x height footprint at that
//! height) and photometric jitter, written with the CSV `hevpr eval` reads. Each JPEG carries the
//! metadata a drone writes (EXIF size, focal length, GPS and time; DJI-style XMP gimbal angles and
//! height above take-off), so the folder also reads as a real flight's.

use super::EvalError;
use crate::error::{AtPath, FileProblem};
use crate::imagery::{Mosaic, TileReader};
use crate::photo::write::{with_metadata, PhotoRecord};
use crate::photo::Attitude;
use crate::recipe::Recipe;
use crate::render::{degrade, develop, render_frame, Frame, Jitter, Look, Realism};
use crate::staging::Staged;
use crate::units::{Degrees, Epsg, Metres};
use image::Rgb32FImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};

/// The CSV of a simulated set, inside its folder.
pub const QUERIES_CSV: &str = "queries.csv";

/// queries.csv's columns: what `hevpr eval` reads, then how each photo differs from the map.
const CSV_HEADER: &str = "image,x,y,epsg,lat,lon,height_m,yaw_deg,pitch_deg,roll_deg,cast_r,cast_g,cast_b,haze,hue_deg,saturation,brightness,blur_px,defocus_px,noise,jpeg_quality\n";

/// One photo's line of queries.csv: its name, position (x, y, lon, lat), height, yaw and look.
fn csv_row(
    name: &str,
    at: (Metres, Metres, Degrees, Degrees),
    epsg: Epsg,
    h: Metres,
    yaw: Degrees,
    l: &Look,
) -> String {
    let (x, y, lon, lat) = at;
    format!(
        "{name},{:.2},{:.2},{},{:.7},{:.7},{},{:.4},{:.2},{:.2},{:.3},{:.3},{:.3},{:.3},{:.1},{:.3},{:.3},{:.2},{:.2},{:.4},{}\n",
        x.0,
        y.0,
        epsg.0,
        lat.0,
        lon.0,
        h.0,
        yaw.0,
        l.pitch.0,
        l.roll.0,
        l.cast[0],
        l.cast[1],
        l.cast[2],
        l.haze,
        l.hue_deg,
        l.saturation,
        l.brightness,
        l.blur_px,
        l.defocus_px,
        l.noise,
        l.jpeg_quality
    )
}

/// The time simulated photo `i` is taken: one a second from 10:00 on 1 June 2026, as EXIF writes it.
fn capture_time(i: usize) -> String {
    capture_time_at(i as f64)
}

/// The time `time_s` seconds after 10:00 on 1 June 2026, to the whole second, as EXIF writes it.
pub(super) fn capture_time_at(time_s: f64) -> String {
    let s = 10 * 3600 + time_s.max(0.0).floor() as usize;
    let (day, s) = (1 + s / 86_400, s % 86_400);
    format!("2026:06:{day:02} {:02}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// Writes `photo` to `path` as a JPEG of `quality` carrying `record`'s metadata.
pub(super) fn write_photo(
    path: &Path,
    photo: &image::RgbImage,
    quality: u8,
    record: &PhotoRecord,
) -> Result<(), EvalError> {
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, quality)
        .encode_image(photo)
        .at(path)?;
    let bytes = with_metadata(&jpeg, record).at(path)?;
    std::fs::write(path, bytes).at(path)?;
    Ok(())
}

/// How queries are simulated.
#[derive(Debug, Clone)]
pub struct SynthOptions {
    /// Flight heights; query i flies at `heights[i % len]`.
    pub heights: Vec<Metres>,
    pub count: usize,
    /// Output image width in pixels (the height follows the camera's aspect).
    pub width_px: u32,
    /// Yaw is uniform in [-max_yaw, max_yaw].
    pub max_yaw: Degrees,
    /// Photometric jitter strength: brightness, contrast, saturation and gamma vary by up to this
    /// fraction, and Gaussian noise of `jitter / 20` (in [0, 1] units) is added.
    pub jitter: f64,
    /// Frames with fewer valid pixels than this fraction are redrawn elsewhere.
    pub min_valid_fraction: f64,
    /// The part of the mission area frames lie wholly inside; all of it when `None`.
    pub within: Option<crate::tiles::Region>,
    pub seed: u64,
    /// How far the photos differ from the map.
    pub realism: Realism,
    /// The camera the photos are taken with; the recipe's when `None`.
    pub camera: Option<crate::camera::Camera>,
}

/// One simulated query.
#[derive(Debug, Clone)]
pub struct SynthQuery {
    pub image: PathBuf,
    pub x: Metres,
    pub y: Metres,
    pub lon: Degrees,
    pub lat: Degrees,
    pub height: Metres,
    pub yaw: Degrees,
    /// How the photo differs from the map (its tilt included).
    pub look: Look,
}

/// The mosaic queries are cut from: `recipe`'s imagery, or `imagery` over the same area, which must plan
/// in the recipe's CRS, `planned`.
fn source_mosaic(recipe: &Recipe, imagery: Option<&Path>, planned: Epsg) -> Result<Mosaic, EvalError> {
    let mut source = recipe.clone();
    if let Some(path) = imagery {
        source.imagery = vec![crate::recipe::ImagerySpec {
            path: path.to_path_buf(),
            bands: None,
            name: None,
            date: None,
            scaling: None,
        }];
    }
    let mut mosaic = Mosaic::open(&source)?;
    mosaic.resolve_stretches()?;
    if mosaic.epsg != planned {
        return Err(EvalError::file(
            imagery.unwrap_or(&recipe.path),
            format!(
                "plans in {} where the recipe plans in {planned}; set [area] crs in the recipe",
                mosaic.epsg
            ),
        ));
    }
    Ok(mosaic)
}

/// The part of the mission area `area` that simulated frames lie wholly inside: `within`, else all of it.
pub(super) fn region_rect(
    recipe: &Recipe,
    area: geo::Rect,
    within: Option<crate::tiles::Region>,
) -> Result<geo::Rect, EvalError> {
    match within {
        Some(region) => region.rect(&area).ok_or_else(|| {
            EvalError::file(
                &recipe.path,
                format!("the region {region} lies outside the mission area"),
            )
        }),
        None => Ok(area),
    }
}

/// Where frames are drawn: the rectangle they lie wholly inside, and what they are read from.
struct Drawing<'a> {
    recipe: &'a Recipe,
    rect: geo::Rect,
    epsg: Epsg,
    opts: &'a SynthOptions,
}

impl Drawing<'_> {
    /// A random frame at `frame`'s height, width and aspect with at least the wanted valid pixels, and
    /// its pixels; at most 200 tries.
    fn draw(
        &self,
        reader: &mut TileReader,
        frame: &mut Frame,
        h: Metres,
        rng: &mut ChaCha8Rng,
    ) -> Result<Rgb32FImage, EvalError> {
        let (x0, y0, x1, y1) = (
            self.rect.min().x,
            self.rect.min().y,
            self.rect.max().x,
            self.rect.max().y,
        );
        let room = (x1 - x0).min(y1 - y0);
        // A tilted frame that would reach outside the region is tilted less, until it fits.
        frame.tilt_less_until(|f| 2.0 * f.reach().0 < room);
        let r = frame.reach().0;
        if 2.0 * r >= room {
            return Err(EvalError::file(
                &self.recipe.path,
                format!(
                    "heights: a frame at {} m ({:.0} m across) does not fit in {}",
                    h.0,
                    2.0 * r,
                    self.opts
                        .within
                        .map_or("the mission area".into(), |w| format!("the region {w}"))
                ),
            ));
        }
        for _ in 0..200 {
            frame.centre_x = Metres(rng.random_range(x0 + r..x1 - r));
            frame.centre_y = Metres(rng.random_range(y0 + r..y1 - r));
            frame.yaw = Degrees(rng.random_range(-self.opts.max_yaw.0..=self.opts.max_yaw.0));
            let (img, valid) = render_frame(reader, self.epsg, frame, self.opts.width_px)?;
            if valid >= self.opts.min_valid_fraction {
                return Ok(img);
            }
        }
        Err(EvalError::file(
            &self.recipe.path,
            format!(
                "no frame at {} m with {} valid pixels in 200 tries",
                h.0, self.opts.min_valid_fraction
            ),
        ))
    }
}

/// Simulates queries from `recipe`'s imagery (or `imagery`, another source or date over the same area,
/// when given) into the folder `out`: `q0000.jpg`... and `queries.csv`.
pub fn synth_queries(
    recipe: &Recipe,
    imagery: Option<&Path>,
    out: &Path,
    opts: &SynthOptions,
) -> Result<Vec<SynthQuery>, EvalError> {
    if opts.heights.is_empty() || opts.count == 0 || opts.width_px < 16 {
        return Err(EvalError::file(
            out,
            "needs at least one height, one query and an image width of 16 px or more",
        ));
    }
    let planned = Mosaic::open(recipe)?;
    let area = crate::tiles::mission_area(recipe, &planned)?;
    crate::tiles::check_scale(recipe, &planned, &area.rect)?;
    let mosaic = source_mosaic(recipe, imagery, planned.epsg)?;
    let mut reader = mosaic.reader()?;
    let camera = opts.camera.unwrap_or_else(|| recipe.camera());
    let aspect = camera.height_px.0 / camera.width_px.0;
    let staged = Staged::begin(out, QUERIES_CSV, "a query set")?;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let rect = region_rect(recipe, area.rect, opts.within)?;
    let drawing = Drawing {
        recipe,
        rect,
        epsg: mosaic.epsg,
        opts,
    };
    let mut made = Vec::new();
    let mut csv = String::from(CSV_HEADER);
    for i in 0..opts.count {
        let h = opts.heights[i % opts.heights.len()];
        let look = opts.realism.draw(&mut rng);
        let mut frame = Frame {
            centre_x: Metres(0.0),
            centre_y: Metres(0.0),
            width: camera.footprint_width(h),
            aspect,
            yaw: Degrees(0.0),
            height: h,
            pitch: look.pitch,
            roll: look.roll,
        };
        let img = drawing.draw(&mut reader, &mut frame, h, &mut rng)?;
        let look = Look {
            pitch: frame.pitch,
            roll: frame.roll,
            ..look
        };
        let img = degrade(img, &look);
        let mut jitter = Jitter::draw(&mut rng, opts.jitter);
        jitter.noise = jitter.noise.hypot(look.noise);
        let photo = develop(&img, &jitter, &mut rng);
        let name = format!("q{i:04}.jpg");
        let path = staged.dir.join(&name);
        let (cx, cy) = (frame.centre_x.0, frame.centre_y.0);
        let (lon, lat) = mosaic.to_lonlat(&[(Metres(cx), Metres(cy))])?[0];
        let attitude = Attitude::from_frame(frame.yaw, frame.pitch, frame.roll);
        // The heading of the image's top edge seen from above: the frame's yaw, less what pitch and
        // roll together turn it by.
        let yaw = attitude.heading().0;
        let record = PhotoRecord {
            width_px: photo.width(),
            height_px: photo.height(),
            focal_px: camera.focal_px.0 * photo.width() as f64 / camera.width_px.0,
            lat,
            lon,
            relative_altitude: h,
            time: capture_time(i),
            attitude,
        };
        write_photo(&path, &photo, look.jpeg_quality, &record)?;
        let at = (Metres(cx), Metres(cy), lon, lat);
        csv.push_str(&csv_row(&name, at, mosaic.epsg, h, Degrees(yaw), &look));
        made.push(SynthQuery {
            image: out.join(&name),
            x: Metres(cx),
            y: Metres(cy),
            lon,
            lat,
            height: h,
            yaw: Degrees(yaw),
            look,
        });
    }
    let path = staged.dir.join(QUERIES_CSV);
    std::fs::write(&path, csv).at(&path)?;
    staged.publish()?;
    Ok(made)
}
