//! Simulated flights: the frames of one flight over the mission area, in time order, with flight.csv of
//! the truth. The path is a lawnmower survey, a straight transit or a random smooth path, flown at a
//! constant ground speed with the camera facing the direction of travel; the height follows a slow
//! swell between the chosen bounds; each frame draws its own tilt and look from the realism preset, and
//! dropouts blank stretches of frames (water, cloud). Each JPEG carries the metadata a drone writes, as
//! synth-queries' photos do.

use super::synth::{capture_time_at, region_rect, write_photo};
use super::EvalError;
use crate::error::{AtPath, FileProblem};
use crate::imagery::Mosaic;
use crate::photo::write::PhotoRecord;
use crate::photo::Attitude;
use crate::recipe::Recipe;
use crate::render::{degrade, develop, render_frame, Frame, Jitter, Realism};
use crate::staging::Staged;
use crate::units::{Degrees, Metres};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;

/// The truth of a simulated flight, inside its folder.
pub const FLIGHT_CSV: &str = "flight.csv";
/// flight.csv's columns: each frame's name, time, true position, height and camera angles, and whether
/// it is a dropout (blanked).
pub const FLIGHT_HEADER: &str = "image,time_s,x,y,epsg,height_m,yaw_deg,pitch_deg,roll_deg,dropout\n";
/// The period of the height's swell between its bounds, seconds.
const HEIGHT_PERIOD_S: f64 = 180.0;

/// The shape of a simulated flight's path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlightPath {
    /// A survey of parallel lanes, back and forth.
    Lawnmower,
    /// A straight line across the area, turned back at its ends.
    Transit,
    /// A smooth curve through random waypoints.
    Random,
}

impl std::str::FromStr for FlightPath {
    type Err = String;

    fn from_str(s: &str) -> Result<FlightPath, String> {
        match s {
            "lawnmower" => Ok(FlightPath::Lawnmower),
            "transit" => Ok(FlightPath::Transit),
            "random" => Ok(FlightPath::Random),
            other => Err(format!("{other:?} is not a path: lawnmower, transit or random")),
        }
    }
}

/// How a flight is simulated.
#[derive(Debug, Clone)]
pub struct FlightOptions {
    pub path: FlightPath,
    pub frames: usize,
    /// Frames a second.
    pub fps: f64,
    /// Ground speed, metres a second.
    pub speed_mps: f64,
    /// The lowest and highest flight height.
    pub heights: (Metres, Metres),
    pub realism: Realism,
    /// Stretches of blank frames: how many, and how many frames each.
    pub dropouts: (usize, usize),
    /// The part of the mission area every frame lies wholly inside; all of it when `None`.
    pub within: Option<crate::tiles::Region>,
    pub seed: u64,
    /// Frame width in pixels (the height follows the camera's aspect).
    pub width_px: u32,
}

/// One simulated frame's truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightFrame {
    pub time_s: f64,
    pub x: f64,
    pub y: f64,
    pub height_m: f64,
    /// The camera's yaw: degrees clockwise from north to the image's top edge, the direction of travel.
    pub yaw_deg: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
    pub dropout: bool,
}

/// A polyline's points at equal arc-length steps of `step` metres, `count` of them, the path flown back
/// and forth when it is shorter than that.
fn walk(points: &[(f64, f64)], step: f64, count: usize) -> Vec<((f64, f64), f64)> {
    let mut lens = vec![0.0];
    for w in points.windows(2) {
        lens.push(lens.last().unwrap() + (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1));
    }
    let total = *lens.last().unwrap();
    (0..count)
        .map(|i| {
            // Back and forth: the distance folded into [0, total].
            let d = if total > 0.0 {
                let d = (i as f64 * step) % (2.0 * total);
                if d > total {
                    2.0 * total - d
                } else {
                    d
                }
            } else {
                0.0
            };
            let backwards = total > 0.0 && (i as f64 * step) % (2.0 * total) > total;
            let k = lens.partition_point(|&l| l <= d).clamp(1, points.len() - 1);
            let (a, b) = (points[k - 1], points[k]);
            let seg = (lens[k] - lens[k - 1]).max(1e-9);
            let t = ((d - lens[k - 1]) / seg).clamp(0.0, 1.0);
            let (dx, dy) = if backwards {
                (a.0 - b.0, a.1 - b.1)
            } else {
                (b.0 - a.0, b.1 - a.1)
            };
            let yaw = dx.atan2(dy).to_degrees().rem_euclid(360.0);
            ((a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1)), yaw)
        })
        .collect()
}

/// The waypoints of `path` inside the rectangle (x0, y0, x1, y1), lanes `lane` metres apart.
fn waypoints(
    path: FlightPath,
    (x0, y0, x1, y1): (f64, f64, f64, f64),
    lane: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<(f64, f64)> {
    match path {
        FlightPath::Lawnmower => {
            // Lanes along the longer side.
            let along_y = y1 - y0 >= x1 - x0;
            let (a0, a1, b0, b1) = if along_y { (x0, x1, y0, y1) } else { (y0, y1, x0, x1) };
            let lanes = (((a1 - a0) / lane).floor() as usize + 1).max(1);
            let step = if lanes > 1 { (a1 - a0) / (lanes - 1) as f64 } else { 0.0 };
            let mut pts = Vec::new();
            for i in 0..lanes {
                let a = if lanes > 1 {
                    a0 + i as f64 * step
                } else {
                    (a0 + a1) / 2.0
                };
                let (s, e) = if i % 2 == 0 { (b0, b1) } else { (b1, b0) };
                for b in [s, e] {
                    pts.push(if along_y { (a, b) } else { (b, a) });
                }
            }
            pts
        }
        FlightPath::Transit => {
            // From a random point of one short edge to a random point of the other.
            let u = |rng: &mut ChaCha8Rng| rng.random_range(0.0..=1.0);
            if y1 - y0 >= x1 - x0 {
                vec![(x0 + u(rng) * (x1 - x0), y0), (x0 + u(rng) * (x1 - x0), y1)]
            } else {
                vec![(x0, y0 + u(rng) * (y1 - y0)), (x1, y0 + u(rng) * (y1 - y0))]
            }
        }
        FlightPath::Random => {
            let knots: Vec<(f64, f64)> = (0..8)
                .map(|_| (rng.random_range(x0..=x1), rng.random_range(y0..=y1)))
                .collect();
            catmull_rom(&knots, 24, (x0, y0, x1, y1))
        }
    }
}

/// A Catmull-Rom curve through `knots`, `per` points a span, clamped to the rectangle.
fn catmull_rom(knots: &[(f64, f64)], per: usize, (x0, y0, x1, y1): (f64, f64, f64, f64)) -> Vec<(f64, f64)> {
    let at = |i: isize| knots[i.clamp(0, knots.len() as isize - 1) as usize];
    let mut out = Vec::new();
    for i in 0..knots.len() as isize - 1 {
        let (p0, p1, p2, p3) = (at(i - 1), at(i), at(i + 1), at(i + 2));
        for s in 0..per {
            let t = s as f64 / per as f64;
            let (t2, t3) = (t * t, t * t * t);
            let c = |a: f64, b: f64, c: f64, d: f64| {
                0.5 * (2.0 * b
                    + (c - a) * t
                    + (2.0 * a - 5.0 * b + 4.0 * c - d) * t2
                    + (3.0 * b - a - 3.0 * c + d) * t3)
            };
            out.push((
                c(p0.0, p1.0, p2.0, p3.0).clamp(x0, x1),
                c(p0.1, p1.1, p2.1, p3.1).clamp(y0, y1),
            ));
        }
    }
    out.push(*knots.last().unwrap());
    out
}

/// Which frames are dropouts: `count` stretches of `len` frames, spread over the flight after its first
/// tenth, none touching another.
fn dropout_frames(frames: usize, (count, len): (usize, usize), rng: &mut ChaCha8Rng) -> Vec<bool> {
    let mut out = vec![false; frames];
    if count == 0 || len == 0 {
        return out;
    }
    let start = frames / 10;
    let slot = (frames - start) / count;
    for k in 0..count {
        let room = slot.saturating_sub(len + 1);
        let at = start + k * slot + if room > 0 { rng.random_range(0..=room) } else { 0 };
        for f in out.iter_mut().skip(at).take(len) {
            *f = true;
        }
    }
    out
}

/// A dropout's image: a flat, slightly noisy expanse (water or cloud) with nothing to match.
fn blank(width: u32, height: u32, rng: &mut ChaCha8Rng) -> image::RgbImage {
    let base = if rng.random_bool(0.5) {
        [38.0, 62.0, 84.0]
    } else {
        [226.0, 228.0, 232.0]
    };
    image::RgbImage::from_fn(width, height, |_, _| {
        let n: f64 = rng.random_range(-3.0..=3.0);
        image::Rgb(base.map(|c| (c + n).round().clamp(0.0, 255.0) as u8))
    })
}

/// Where a flight goes: each frame's ground point and yaw, which frames are dropouts, and the height
/// swell's phase; `rng` continues for the frames' looks.
struct Plan {
    /// The rectangle every frame lies inside: (min x, min y, max x, max y).
    rect: (f64, f64, f64, f64),
    steps: Vec<((f64, f64), f64)>,
    dropped: Vec<bool>,
    phase: f64,
}

fn plan(recipe: &Recipe, mosaic: &Mosaic, opts: &FlightOptions, rng: &mut ChaCha8Rng) -> Result<Plan, EvalError> {
    let (h_lo, h_hi) = (opts.heights.0 .0, opts.heights.1 .0);
    let area = crate::tiles::mission_area(recipe, mosaic)?;
    let rect = region_rect(recipe, area.rect, opts.within)?;
    let camera = recipe.camera();
    // Every frame fits inside the rectangle at the highest height, straight down; a tilted frame that
    // would reach outside it is tilted less (`shoot`).
    let widest = Frame {
        centre_x: Metres(0.0),
        centre_y: Metres(0.0),
        width: camera.footprint_width(Metres(h_hi)),
        aspect: camera.height_px.0 / camera.width_px.0,
        yaw: Degrees(0.0),
        height: Metres(h_hi),
        pitch: Degrees(0.0),
        roll: Degrees(0.0),
    };
    let margin = widest.reach().0;
    let inner = (
        rect.min().x + margin,
        rect.min().y + margin,
        rect.max().x - margin,
        rect.max().y - margin,
    );
    if inner.0 >= inner.2 || inner.1 >= inner.3 {
        return Err(EvalError::file(
            &recipe.path,
            format!(
                "heights: a frame at {h_hi} m ({:.0} m across at any heading) does not fit in {}",
                2.0 * margin,
                opts.within
                    .map_or("the mission area".into(), |w| format!("the region {w}"))
            ),
        ));
    }
    let lane = 0.8 * camera.footprint_width(Metres(h_lo)).0;
    let route = waypoints(opts.path, inner, lane, rng);
    Ok(Plan {
        rect: (rect.min().x, rect.min().y, rect.max().x, rect.max().y),
        steps: walk(&route, opts.speed_mps / opts.fps, opts.frames),
        dropped: dropout_frames(opts.frames, opts.dropouts, rng),
        phase: rng.random_range(0.0..std::f64::consts::TAU),
    })
}

/// Simulates a flight from `recipe`'s imagery into the folder `out`: f00000.jpg... and flight.csv.
pub fn synth_flight(recipe: &Recipe, out: &Path, opts: &FlightOptions) -> Result<Vec<FlightFrame>, EvalError> {
    let (h_lo, h_hi) = (opts.heights.0 .0, opts.heights.1 .0);
    let sound = opts.frames > 0 && opts.fps > 0.0 && opts.speed_mps >= 0.0 && h_lo > 0.0 && h_hi >= h_lo;
    if !sound {
        return Err(EvalError::file(
            out,
            "needs frames, a positive frame rate, a speed of 0 or more and heights MIN,MAX with 0 < MIN <= MAX",
        ));
    }
    if opts.dropouts.0 * (opts.dropouts.1 + 1) > opts.frames * 9 / 10 {
        return Err(EvalError::file(
            out,
            "the dropouts take more frames than the flight has",
        ));
    }
    let mut mosaic = Mosaic::open(recipe)?;
    mosaic.resolve_stretches()?;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let plan = plan(recipe, &mosaic, opts, &mut rng)?;
    let mut reader = mosaic.reader()?;
    let staged = Staged::begin(out, FLIGHT_CSV, "a flight")?;
    let mut csv = String::from(FLIGHT_HEADER);
    let mut made = Vec::with_capacity(opts.frames);
    for (i, &((x, y), yaw)) in plan.steps.iter().enumerate() {
        let time_s = i as f64 / opts.fps;
        let swell = 0.5 - 0.5 * (std::f64::consts::TAU * time_s / HEIGHT_PERIOD_S + plan.phase).cos();
        let f = FlightFrame {
            time_s,
            x,
            y,
            height_m: h_lo + (h_hi - h_lo) * swell,
            yaw_deg: yaw,
            pitch_deg: 0.0,
            roll_deg: 0.0,
            dropout: plan.dropped[i],
        };
        let name = format!("f{i:05}.jpg");
        let path = staged.dir.join(&name);
        let at = (path.as_path(), plan.rect, opts);
        let f = shoot(&mut reader, (recipe, &mosaic), f, at, &mut rng)?;
        csv.push_str(&format!(
            "{name},{:.3},{:.2},{:.2},{},{:.2},{:.4},{:.2},{:.2},{}\n",
            f.time_s,
            f.x,
            f.y,
            mosaic.epsg.0,
            f.height_m,
            f.yaw_deg,
            f.pitch_deg,
            f.roll_deg,
            u8::from(f.dropout)
        ));
        made.push(f);
    }
    let path = staged.dir.join(FLIGHT_CSV);
    std::fs::write(&path, csv).at(&path)?;
    staged.publish()?;
    Ok(made)
}

/// Renders and writes the frame of `f` (its position, height, yaw and dropout) at `path`, with the tilt
/// and look it draws (the tilt lessened until the frame lies inside `rect`); `f` with its tilt and the
/// heading its metadata records.
fn shoot(
    reader: &mut crate::imagery::TileReader,
    (recipe, mosaic): (&Recipe, &Mosaic),
    f: FlightFrame,
    (path, (x0, y0, x1, y1), opts): (&Path, (f64, f64, f64, f64), &FlightOptions),
    rng: &mut ChaCha8Rng,
) -> Result<FlightFrame, EvalError> {
    let camera = recipe.camera();
    let mut look = opts.realism.draw(rng);
    let mut frame = Frame {
        centre_x: Metres(f.x),
        centre_y: Metres(f.y),
        width: camera.footprint_width(Metres(f.height_m)),
        aspect: camera.height_px.0 / camera.width_px.0,
        yaw: Degrees(f.yaw_deg),
        height: Metres(f.height_m),
        pitch: look.pitch,
        roll: look.roll,
    };
    frame.tilt_less_until(|fr| {
        let r = fr.reach().0;
        f.x - r >= x0 && f.x + r <= x1 && f.y - r >= y0 && f.y + r <= y1
    });
    (look.pitch, look.roll) = (frame.pitch, frame.roll);
    let (img, _) = render_frame(reader, mosaic.epsg, &frame, opts.width_px)?;
    let mut jitter = Jitter::draw(rng, 0.1);
    jitter.noise = jitter.noise.hypot(look.noise);
    let photo = if f.dropout {
        blank(img.width(), img.height(), rng)
    } else {
        develop(&degrade(img, &look), &jitter, rng)
    };
    let (lon, lat) = mosaic.to_lonlat(&[(Metres(f.x), Metres(f.y))])?[0];
    let attitude = Attitude::from_frame(frame.yaw, frame.pitch, frame.roll);
    let record = PhotoRecord {
        width_px: photo.width(),
        height_px: photo.height(),
        focal_px: camera.focal_px.0 * photo.width() as f64 / camera.width_px.0,
        lat,
        lon,
        relative_altitude: Metres(f.height_m),
        time: capture_time_at(f.time_s),
        attitude,
    };
    write_photo(path, &photo, look.jpeg_quality, &record)?;
    Ok(FlightFrame {
        yaw_deg: attitude.heading().0,
        pitch_deg: look.pitch.0,
        roll_deg: look.roll.0,
        ..f
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_walk_keeps_its_step_and_turns_back_at_the_end() {
        let pts = walk(&[(0.0, 0.0), (0.0, 100.0)], 30.0, 6);
        let ys: Vec<f64> = pts.iter().map(|p| p.0 .1).collect();
        assert_eq!(ys, vec![0.0, 30.0, 60.0, 90.0, 80.0, 50.0]);
        assert_eq!(pts[1].1, 0.0, "north");
        assert_eq!(pts[4].1, 180.0, "back south");
    }

    #[test]
    fn dropouts_are_apart_and_as_long_as_asked() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let d = dropout_frames(200, (2, 20), &mut rng);
        assert_eq!(d.iter().filter(|&&b| b).count(), 40);
        assert!(!d[..20].iter().any(|&b| b), "the first tenth flies clear");
        let starts = d.windows(2).filter(|w| !w[0] && w[1]).count();
        assert_eq!(starts, 2);
    }

    #[test]
    fn lawnmower_lanes_cover_the_rectangle() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let pts = waypoints(FlightPath::Lawnmower, (0.0, 0.0, 300.0, 1000.0), 100.0, &mut rng);
        assert_eq!(pts.len(), 8, "four lanes along y");
        assert_eq!((pts[0], pts[1], pts[2]), ((0.0, 0.0), (0.0, 1000.0), (100.0, 1000.0)));
    }
}
