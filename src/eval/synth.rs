//! Simulated query sets: nadir drone photos at chosen heights, cut from georeferenced imagery with a
//! random centre in the mission area, a random yaw, the camera's frame (width x height footprint at that
//! height) and photometric jitter, written with the CSV `hevpr eval` reads.

use super::EvalError;
use crate::encoder::preprocess::bilinear;
use crate::error::{AtPath, FileProblem};
use crate::imagery::{GroundWindow, Mosaic, TileReader};
use crate::recipe::Recipe;
use crate::staging::Staged;
use crate::units::{Degrees, Metres};
use image::{Rgb, Rgb32FImage, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The CSV of a simulated set, inside its folder.
pub const QUERIES_CSV: &str = "queries.csv";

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
}

/// Photometric changes of one photo, drawn by [`Jitter::draw`].
#[derive(Debug, Clone, Copy)]
pub struct Jitter {
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub gamma: f32,
    /// Standard deviation of the added Gaussian noise, in [0, 1] units.
    pub noise: f64,
}

impl Jitter {
    /// Factors uniform in `1 +- strength`; noise `strength / 20`.
    pub fn draw(rng: &mut ChaCha8Rng, strength: f64) -> Jitter {
        let mut j = || 1.0 + rng.random_range(-strength..=strength) as f32;
        let (brightness, contrast, saturation, gamma) = (j(), j(), j(), j());
        Jitter {
            brightness,
            contrast,
            saturation,
            gamma,
            noise: strength / 20.0,
        }
    }
}

/// A nadir camera frame on the ground.
#[derive(Debug, Clone, Copy)]
pub struct Frame {
    pub centre_x: Metres,
    pub centre_y: Metres,
    /// Ground width of the frame (the camera's footprint width at its height).
    pub width: Metres,
    /// Height / width of the image.
    pub aspect: f64,
    /// Degrees clockwise from north to the image's top edge.
    pub yaw: Degrees,
}

impl Frame {
    /// Half the side of the north-up square window that holds the frame at any yaw.
    pub fn radius(&self) -> Metres {
        Metres(self.width.0.hypot(self.width.0 * self.aspect) / 2.0)
    }

    /// Half the side of the north-up square window that holds the frame at its yaw.
    pub fn half_extent(&self) -> Metres {
        let t = self.yaw.0.to_radians();
        let (w, h) = (self.width.0, self.width.0 * self.aspect);
        let (c, s) = (t.cos().abs(), t.sin().abs());
        Metres((w * c + h * s).max(w * s + h * c) / 2.0)
    }
}

/// The pixels a camera at `frame` sees, `width_px` wide, as RGB in [0, 1], with the valid fraction of
/// the window read for it (the north-up square that holds the frame, see [`Frame::half_extent`]).
pub fn render_frame(
    reader: &mut TileReader,
    epsg: crate::units::Epsg,
    frame: &Frame,
    width_px: u32,
) -> Result<(Rgb32FImage, f64), crate::imagery::ImageryError> {
    let out_w = width_px;
    let out_h = ((width_px as f64 * frame.aspect).round() as u32).max(1);
    // The window holds the frame at its yaw, and no more ground.
    let diag = 2.0 * frame.half_extent().0;
    let m_per_px = frame.width.0 / out_w as f64;
    let window_px = (diag / m_per_px).ceil() as usize;
    let (cx, cy) = (frame.centre_x.0, frame.centre_y.0);
    let window = GroundWindow {
        min_x: Metres(cx - diag / 2.0),
        max_y: Metres(cy + diag / 2.0),
        side: Metres(diag),
        epsg,
    };
    let px = reader.read(&window, window_px)?;
    let img = px.to_rgb32f();
    // Image right points along bearing yaw + 90 degrees, image down along yaw + 180 degrees.
    let t = frame.yaw.0.to_radians();
    let (right, down) = ((t.cos(), -t.sin()), (-t.sin(), -t.cos()));
    let px_m = diag / window_px as f64;
    let mut out = Rgb32FImage::new(out_w, out_h);
    for v in 0..out_h {
        for u in 0..out_w {
            let du = (u as f64 + 0.5 - out_w as f64 / 2.0) * m_per_px;
            let dv = (v as f64 + 0.5 - out_h as f64 / 2.0) * m_per_px;
            let (gx, gy) = (du * right.0 + dv * down.0, du * right.1 + dv * down.1);
            let col = (gx + diag / 2.0) / px_m;
            let row = (diag / 2.0 - gy) / px_m;
            out.put_pixel(u, v, image::Rgb(bilinear(&img, col, row)));
        }
    }
    Ok((out, px.valid_fraction))
}

/// The frame as an 8-bit photo after `jitter` (saturation, contrast, brightness, gamma, then noise).
pub fn develop(frame: &Rgb32FImage, jitter: &Jitter, rng: &mut ChaCha8Rng) -> RgbImage {
    let (w, h) = frame.dimensions();
    let noise = Normal::new(0.0, jitter.noise.max(1e-12)).expect("positive sigma");
    let mean: f32 = frame.pixels().map(|p| p.0.iter().sum::<f32>()).sum::<f32>() / (3 * w * h) as f32;
    RgbImage::from_fn(w, h, |u, v| {
        let p = frame.get_pixel(u, v).0;
        let grey = (p[0] + p[1] + p[2]) / 3.0;
        Rgb(std::array::from_fn(|k| {
            let s = grey + (p[k] - grey) * jitter.saturation;
            let c = mean + (s - mean) * jitter.contrast;
            let b = (c * jitter.brightness).clamp(0.0, 1.0);
            let g = b.powf(jitter.gamma) + noise.sample(rng) as f32;
            (g.clamp(0.0, 1.0) * 255.0).round() as u8
        }))
    })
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
    let mosaic = Mosaic::open(recipe)?;
    let area = crate::tiles::mission_area(recipe, &mosaic)?;
    crate::tiles::check_scale(recipe, &mosaic, &area.rect)?;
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
    let planned = Mosaic::open(recipe)?.epsg;
    if mosaic.epsg != planned {
        return Err(EvalError::file(
            imagery.unwrap_or(&recipe.path),
            format!(
                "plans in {} where the recipe plans in {planned}; set [area] crs in the recipe",
                mosaic.epsg
            ),
        ));
    }
    let mut reader = mosaic.reader()?;
    let camera = recipe.camera();
    let aspect = camera.height_px.0 / camera.width_px.0;
    let staged = Staged::begin(out, QUERIES_CSV, "a query set")?;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let rect = match opts.within {
        Some(region) => region.rect(&area.rect).ok_or_else(|| {
            EvalError::file(
                &recipe.path,
                format!("the region {region} lies outside the mission area"),
            )
        })?,
        None => area.rect,
    };
    let (x0, y0, x1, y1) = (rect.min().x, rect.min().y, rect.max().x, rect.max().y);
    let mut made = Vec::new();
    let mut csv = String::from("image,x,y,epsg,lat,lon,height_m,yaw_deg\n");
    for i in 0..opts.count {
        let h = opts.heights[i % opts.heights.len()];
        let mut frame = Frame {
            centre_x: Metres(0.0),
            centre_y: Metres(0.0),
            width: camera.footprint_width(h),
            aspect,
            yaw: Degrees(0.0),
        };
        let r = frame.radius().0;
        if 2.0 * r >= (x1 - x0).min(y1 - y0) {
            return Err(EvalError::file(
                &recipe.path,
                format!(
                    "heights: a frame at {} m ({:.0} m across) does not fit in {}",
                    h.0,
                    2.0 * r,
                    opts.within
                        .map_or("the mission area".into(), |w| format!("the region {w}"))
                ),
            ));
        }
        let mut tries = 0;
        let img = loop {
            tries += 1;
            frame.centre_x = Metres(rng.random_range(x0 + r..x1 - r));
            frame.centre_y = Metres(rng.random_range(y0 + r..y1 - r));
            frame.yaw = Degrees(rng.random_range(-opts.max_yaw.0..=opts.max_yaw.0));
            let (img, valid) = render_frame(&mut reader, mosaic.epsg, &frame, opts.width_px)?;
            if valid >= opts.min_valid_fraction {
                break img;
            }
            if tries >= 200 {
                return Err(EvalError::file(
                    &recipe.path,
                    format!(
                        "no frame at {} m with {} valid pixels in 200 tries",
                        h.0, opts.min_valid_fraction
                    ),
                ));
            }
        };
        let jitter = Jitter::draw(&mut rng, opts.jitter);
        let photo = develop(&img, &jitter, &mut rng);
        let name = format!("q{i:04}.jpg");
        let path = staged.dir.join(&name);
        let mut jpeg = std::io::BufWriter::new(std::fs::File::create(&path).at(&path)?);
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
            .encode_image(&photo)
            .at(&path)?;
        let (cx, cy, yaw) = (frame.centre_x.0, frame.centre_y.0, frame.yaw.0);
        let (lon, lat) = mosaic.to_lonlat(&[(Metres(cx), Metres(cy))])?[0];
        let _ = writeln!(
            csv,
            "{name},{cx:.2},{cy:.2},{},{:.7},{:.7},{},{yaw:.1}",
            mosaic.epsg.0, lat.0, lon.0, h.0
        );
        made.push(SynthQuery {
            image: out.join(&name),
            x: Metres(cx),
            y: Metres(cy),
            lon,
            lat,
            height: h,
            yaw: Degrees(yaw),
        });
    }
    let path = staged.dir.join(QUERIES_CSV);
    std::fs::write(&path, csv).at(&path)?;
    staged.publish()?;
    Ok(made)
}
