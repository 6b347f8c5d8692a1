//! Simulated query sets: nadir drone photos at chosen heights, cut from georeferenced imagery with a
//! random centre in the mission area, a random yaw, the camera's frame (width x height footprint at that
//! height) and photometric jitter, written with the CSV `hevpr eval` reads.

use super::EvalError;
use crate::encoder::preprocess::bilinear;
use crate::error::{AtPath, FileProblem};
use crate::imagery::{GroundWindow, Mosaic};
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
    pub seed: u64,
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
    let area = crate::tiles::mission_area(recipe, &Mosaic::open(recipe)?).at(&recipe.path)?;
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
    let (out_w, out_h) = (opts.width_px, ((opts.width_px as f64 * aspect).round() as u32).max(1));
    let staged = Staged::begin(out, QUERIES_CSV, "a query set")?;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let noise = Normal::new(0.0, (opts.jitter / 20.0).max(1e-12)).expect("positive sigma");
    let (x0, y0, x1, y1) = (
        area.rect.min().x,
        area.rect.min().y,
        area.rect.max().x,
        area.rect.max().y,
    );
    let mut made = Vec::new();
    let mut csv = String::from("image,x,y,epsg,lat,lon,height_m,yaw_deg\n");
    for i in 0..opts.count {
        let h = opts.heights[i % opts.heights.len()];
        let frame_w = camera.footprint_width(h).0;
        let frame_h = frame_w * aspect;
        let diag = frame_w.hypot(frame_h);
        if diag >= (x1 - x0).min(y1 - y0) {
            return Err(EvalError::file(
                &recipe.path,
                format!(
                    "heights: a frame at {} m ({diag:.0} m across) does not fit in the mission area",
                    h.0
                ),
            ));
        }
        let m_per_px = frame_w / out_w as f64;
        let window_px = (diag / m_per_px).ceil() as usize;
        let mut tries = 0;
        let (cx, cy, yaw, img) = loop {
            tries += 1;
            let cx = rng.random_range(x0 + diag / 2.0..x1 - diag / 2.0);
            let cy = rng.random_range(y0 + diag / 2.0..y1 - diag / 2.0);
            let yaw = rng.random_range(-opts.max_yaw.0..=opts.max_yaw.0);
            let window = GroundWindow {
                min_x: Metres(cx - diag / 2.0),
                max_y: Metres(cy + diag / 2.0),
                side: Metres(diag),
                epsg: mosaic.epsg,
            };
            let px = reader.read(&window, window_px)?;
            if px.valid_fraction >= opts.min_valid_fraction {
                break (cx, cy, yaw, px.to_rgb32f());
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
        // Image right points along bearing yaw + 90 degrees, image down along yaw + 180 degrees.
        let t = yaw.to_radians();
        let (right, down) = ((t.cos(), -t.sin()), (-t.sin(), -t.cos()));
        let px_m = diag / window_px as f64;
        let j = |rng: &mut ChaCha8Rng| 1.0 + rng.random_range(-opts.jitter..=opts.jitter);
        let (brightness, contrast, saturation, gamma) = (j(&mut rng), j(&mut rng), j(&mut rng), j(&mut rng));
        let mut frame = Rgb32FImage::new(out_w, out_h);
        for v in 0..out_h {
            for u in 0..out_w {
                let du = (u as f64 + 0.5 - out_w as f64 / 2.0) * m_per_px;
                let dv = (v as f64 + 0.5 - out_h as f64 / 2.0) * m_per_px;
                let (gx, gy) = (du * right.0 + dv * down.0, du * right.1 + dv * down.1);
                let col = (gx + diag / 2.0) / px_m;
                let row = (diag / 2.0 - gy) / px_m;
                frame.put_pixel(u, v, image::Rgb(bilinear(&img, col, row)));
            }
        }
        let mean: f32 = frame.pixels().map(|p| p.0.iter().sum::<f32>()).sum::<f32>() / (3 * out_w * out_h) as f32;
        let photo = RgbImage::from_fn(out_w, out_h, |u, v| {
            let p = frame.get_pixel(u, v).0;
            let grey = (p[0] + p[1] + p[2]) / 3.0;
            Rgb(std::array::from_fn(|k| {
                let s = grey + (p[k] - grey) * saturation as f32;
                let c = mean + (s - mean) * contrast as f32;
                let b = (c * brightness as f32).clamp(0.0, 1.0);
                let g = b.powf(gamma as f32) + noise.sample(&mut rng) as f32;
                (g.clamp(0.0, 1.0) * 255.0).round() as u8
            }))
        });
        let name = format!("q{i:04}.jpg");
        let path = staged.dir.join(&name);
        let mut jpeg = std::io::BufWriter::new(std::fs::File::create(&path).at(&path)?);
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
            .encode_image(&photo)
            .at(&path)?;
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
