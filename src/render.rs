//! Simulated photos from the map's imagery: a camera frame at any heading and tilt rendered from the
//! mosaic as a true perspective view of the ground plane, then degraded as real photos differ from the
//! map (colour cast, haze, season, blur, defocus) and developed with photometric jitter and noise.
//! `hevpr synth-queries` writes them as query sets; training renders its views with them.

pub use crate::choice::RealismLevel;
use crate::encoder::preprocess::bilinear;
use crate::imagery::{GroundWindow, ImageryError, TileReader};
use crate::units::{Degrees, Epsg, Metres};
use image::{Rgb, Rgb32FImage, RgbImage};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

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

/// How far simulated photos may differ from the map: the largest change of each kind, from which each
/// photo draws its own [`Look`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Realism {
    /// Largest camera pitch and roll, each drawn in +-`tilt`.
    pub tilt: Degrees,
    /// Largest colour cast: each channel's gain drawn in `1 +- colour_cast`.
    pub colour_cast: f64,
    /// Largest haze: the fraction of a bright bluish veil blended in, drawn in `0..=haze`.
    pub haze: f64,
    /// Largest season shift: a hue rotation drawn in +-`season_deg` degrees, with saturation and
    /// brightness gains drawn in `1 +- season_deg / 100`.
    pub season_deg: f64,
    /// Largest Gaussian blur, its sigma drawn in `0..=blur_px` pixels of the photo.
    pub blur_px: f64,
    /// Largest defocus, a disc of radius drawn in `0..=defocus_px` pixels.
    pub defocus_px: f64,
    /// Largest sensor noise, its standard deviation (0..1 units) drawn in `0..=noise`.
    pub noise: f64,
    /// Lowest JPEG quality the photo is saved at, drawn in `jpeg_quality..=90`.
    pub jpeg_quality: u8,
}

impl RealismLevel {
    /// The preset's largest changes.
    pub fn realism(self) -> Realism {
        match self {
            RealismLevel::None => Realism::NONE,
            RealismLevel::Mild => Realism {
                tilt: Degrees(3.0),
                colour_cast: 0.08,
                haze: 0.1,
                season_deg: 8.0,
                blur_px: 0.7,
                defocus_px: 0.0,
                noise: 0.01,
                jpeg_quality: 75,
            },
            RealismLevel::Hard => Realism {
                tilt: Degrees(10.0),
                colour_cast: 0.2,
                haze: 0.3,
                season_deg: 25.0,
                blur_px: 1.5,
                defocus_px: 2.0,
                noise: 0.03,
                jpeg_quality: 35,
            },
        }
    }
}

impl Realism {
    /// No change: nadir photos in the map's colours, saved at JPEG quality 90.
    pub const NONE: Realism = Realism {
        tilt: Degrees(0.0),
        colour_cast: 0.0,
        haze: 0.0,
        season_deg: 0.0,
        blur_px: 0.0,
        defocus_px: 0.0,
        noise: 0.0,
        jpeg_quality: 90,
    };

    /// One photo's changes; draws nothing from `rng` for a change whose largest value is zero, so that
    /// photos without realism stay as they were for the same seed.
    pub fn draw(&self, rng: &mut ChaCha8Rng) -> Look {
        let mut sym = |max: f64| if max > 0.0 { rng.random_range(-max..=max) } else { 0.0 };
        let (pitch, roll) = (sym(self.tilt.0), sym(self.tilt.0));
        let cast = [sym(self.colour_cast), sym(self.colour_cast), sym(self.colour_cast)];
        let hue_deg = sym(self.season_deg);
        let (saturation, brightness) = (sym(self.season_deg / 100.0), sym(self.season_deg / 100.0));
        let mut up = |max: f64| if max > 0.0 { rng.random_range(0.0..=max) } else { 0.0 };
        let (haze, blur_px, defocus_px, noise) = (up(self.haze), up(self.blur_px), up(self.defocus_px), up(self.noise));
        let jpeg_quality = if self.jpeg_quality < 90 {
            rng.random_range(self.jpeg_quality..=90)
        } else {
            self.jpeg_quality
        };
        Look {
            pitch: Degrees(pitch),
            roll: Degrees(roll),
            cast: cast.map(|c| 1.0 + c as f32),
            haze: haze as f32,
            hue_deg: hue_deg as f32,
            saturation: 1.0 + saturation as f32,
            brightness: 1.0 + brightness as f32,
            blur_px: blur_px as f32,
            defocus_px: defocus_px as f32,
            noise,
            jpeg_quality,
        }
    }
}

/// How one simulated photo differs from the map, drawn by [`Realism::draw`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Look {
    pub pitch: Degrees,
    pub roll: Degrees,
    /// Gains of red, green and blue.
    pub cast: [f32; 3],
    /// Fraction of the haze veil blended in.
    pub haze: f32,
    /// Hue rotation about the grey axis, degrees.
    pub hue_deg: f32,
    pub saturation: f32,
    pub brightness: f32,
    /// Gaussian blur sigma, pixels.
    pub blur_px: f32,
    /// Defocus disc radius, pixels.
    pub defocus_px: f32,
    /// Sensor noise standard deviation, 0..1 units.
    pub noise: f64,
    pub jpeg_quality: u8,
}

/// The colour of haze: a bright, slightly blue veil.
const HAZE: [f32; 3] = [0.78, 0.82, 0.9];

/// The frame as the camera records it under `look`: the season (hue, saturation, brightness), haze, the
/// colour cast, then the optics (defocus, blur). Noise and JPEG come after, when it is developed and saved.
/// A look that changes nothing returns the frame as it is.
pub fn degrade(frame: Rgb32FImage, look: &Look) -> Rgb32FImage {
    let colour_kept = look.hue_deg == 0.0
        && look.saturation == 1.0
        && look.brightness == 1.0
        && look.haze == 0.0
        && look.cast == [1.0; 3];
    let mut out = if colour_kept { frame } else { recolour(&frame, look) };
    if look.defocus_px >= 0.5 {
        out = defocus(&out, look.defocus_px);
    }
    if look.blur_px > 0.05 {
        out = image::imageops::blur(&out, look.blur_px);
    }
    out
}

/// The season, haze and colour cast of `look`, pixel by pixel.
fn recolour(frame: &Rgb32FImage, look: &Look) -> Rgb32FImage {
    let (w, h) = frame.dimensions();
    // Rotation about the grey axis (Rodrigues' formula on the unit vector (1, 1, 1) / sqrt 3).
    let t = look.hue_deg.to_radians();
    let (c, s) = (t.cos(), t.sin());
    let (a, b) = ((1.0 - c) / 3.0, s / 3f32.sqrt());
    let rot = [[c + a, a - b, a + b], [a + b, c + a, a - b], [a - b, a + b, c + a]];
    Rgb32FImage::from_fn(w, h, |u, v| {
        let p = frame.get_pixel(u, v).0;
        let q: [f32; 3] = std::array::from_fn(|k| rot[k][0] * p[0] + rot[k][1] * p[1] + rot[k][2] * p[2]);
        let grey = (q[0] + q[1] + q[2]) / 3.0;
        Rgb(std::array::from_fn(|k| {
            let seasoned = (grey + (q[k] - grey) * look.saturation) * look.brightness;
            let hazy = seasoned * (1.0 - look.haze) + HAZE[k] * look.haze;
            (hazy * look.cast[k]).clamp(0.0, 1.0)
        }))
    })
}

/// A disc blur of `radius` pixels: each pixel the mean of the disc around it (edges clamped).
fn defocus(img: &Rgb32FImage, radius: f32) -> Rgb32FImage {
    let (w, h) = img.dimensions();
    let r = radius.ceil() as i64;
    let disc: Vec<(i64, i64)> = (-r..=r)
        .flat_map(|dy| (-r..=r).map(move |dx| (dx, dy)))
        .filter(|&(dx, dy)| ((dx * dx + dy * dy) as f32).sqrt() <= radius)
        .collect();
    Rgb32FImage::from_fn(w, h, |u, v| {
        let mut sum = [0f32; 3];
        for &(dx, dy) in &disc {
            let x = (u as i64 + dx).clamp(0, w as i64 - 1) as u32;
            let y = (v as i64 + dy).clamp(0, h as i64 - 1) as u32;
            let p = img.get_pixel(x, y).0;
            for k in 0..3 {
                sum[k] += p[k];
            }
        }
        Rgb(sum.map(|s| s / disc.len() as f32))
    })
}

/// A camera over the ground: where it is, how high, which way it faces and how it is tilted.
#[derive(Debug, Clone, Copy)]
pub struct Frame {
    /// The ground point below the camera (planning CRS), which is the photo's position.
    pub centre_x: Metres,
    pub centre_y: Metres,
    /// Ground width of the frame seen from straight above (the camera's footprint width at its height).
    pub width: Metres,
    /// Height / width of the image.
    pub aspect: f64,
    /// Degrees clockwise from north to the image's top edge.
    pub yaw: Degrees,
    /// The camera's height above the ground.
    pub height: Metres,
    /// Tilt of the optical axis from straight down toward the image's top edge.
    pub pitch: Degrees,
    /// Tilt of the optical axis from straight down toward the image's right edge.
    pub roll: Degrees,
}

impl Frame {
    /// Half the side of the north-up square around the camera's ground point that holds the frame at any
    /// yaw, at its pitch and roll: the farthest corner's distance (infinite for a corner above the
    /// horizon).
    pub fn reach(&self) -> Metres {
        let far = (self.corner_offsets().iter())
            .map(|c| c.map_or(f64::INFINITY, |(dx, dy)| dx.hypot(dy)))
            .fold(0.0, f64::max);
        Metres(far)
    }

    /// Lessens the tilt (pitch and roll together, by a fifth at a time) until `fits` holds; straight down
    /// when no tilt down to a hundredth of it does.
    pub fn tilt_less_until(&mut self, fits: impl Fn(&Frame) -> bool) {
        let (pitch, roll) = (self.pitch, self.roll);
        let mut k = 1.0;
        while !fits(self) && k > 0.01 {
            k *= 0.8;
            (self.pitch, self.roll) = (Degrees(pitch.0 * k), Degrees(roll.0 * k));
        }
        if !fits(self) {
            (self.pitch, self.roll) = (Degrees(0.0), Degrees(0.0));
        }
    }

    /// Half the side of the north-up square around the camera's ground point that holds the frame (its
    /// corners below the horizon).
    pub fn half_extent(&self) -> Metres {
        let half = (self.corner_offsets().iter().flatten())
            .map(|(dx, dy)| dx.abs().max(dy.abs()))
            .fold(0.0, f64::max);
        Metres(half)
    }

    fn corner_offsets(&self) -> [Option<(f64, f64)>; 4] {
        let p = self.projection();
        [(0.0, 0.0), (1.0, 0.0), (0.0, self.aspect), (1.0, self.aspect)].map(|(u, v)| p.ground_offset(u, v))
    }

    /// Where the ray through image point (`u`, `v`) meets the ground, as (east, north) metres from the
    /// camera's ground point; `u` runs 0..1 across the width, `v` 0..aspect down the height. None for a
    /// ray at or above the horizon.
    pub fn ground_offset(&self, u: f64, v: f64) -> Option<(f64, f64)> {
        self.projection().ground_offset(u, v)
    }

    fn projection(&self) -> Projection {
        let (p, r, b) = (
            self.pitch.0.to_radians(),
            self.roll.0.to_radians(),
            self.yaw.0.to_radians(),
        );
        Projection {
            focal: self.height.0 / self.width.0,
            aspect: self.aspect,
            height: self.height.0,
            pitch: (p.cos(), p.sin()),
            roll: (r.cos(), r.sin()),
            right: (b.cos(), -b.sin()),
            down: (-b.sin(), -b.cos()),
        }
    }
}

/// A frame's rays to the ground, with its rotations' sines and cosines computed once per frame.
struct Projection {
    /// The height over the nadir footprint's width: the focal length in units of the image width.
    focal: f64,
    aspect: f64,
    height: f64,
    /// (cos, sin) of pitch and roll.
    pitch: (f64, f64),
    roll: (f64, f64),
    /// Image right points along bearing yaw + 90 degrees, image down along yaw + 180 degrees.
    right: (f64, f64),
    down: (f64, f64),
}

impl Projection {
    /// [`Frame::ground_offset`].
    fn ground_offset(&self, u: f64, v: f64) -> Option<(f64, f64)> {
        // Camera axes: x to the image's right, y down it, z along the optical axis.
        let (x, y, z) = (u - 0.5, v - self.aspect / 2.0, self.focal);
        let ((pc, ps), (rc, rs)) = (self.pitch, self.roll);
        // Pitch turns the optical axis toward -y (the top edge), then roll toward +x.
        let (y, z) = (y * pc - z * ps, y * ps + z * pc);
        let (x, z) = (x * rc + z * rs, -x * rs + z * rc);
        if z <= 1e-6 {
            return None;
        }
        let t = self.height / z;
        let (right, down) = (self.right, self.down);
        Some((t * (x * right.0 + y * down.0), t * (x * right.1 + y * down.1)))
    }
}

/// The pixels a camera at `frame` sees, `width_px` wide, as RGB in [0, 1], with the valid fraction of
/// the window read for it (the north-up square that holds the frame, see [`Frame::half_extent`]).
pub fn render_frame(
    reader: &mut TileReader,
    epsg: Epsg,
    frame: &Frame,
    width_px: u32,
) -> Result<(Rgb32FImage, f64), ImageryError> {
    let out_w = width_px;
    let out_h = ((width_px as f64 * frame.aspect).round() as u32).max(1);
    // The window holds the frame, and no more ground, at the resolution of the photo's centre.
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
    let px_m = diag / window_px as f64;
    let projection = frame.projection();
    let mut out = Rgb32FImage::new(out_w, out_h);
    for v in 0..out_h {
        for u in 0..out_w {
            let (iu, iv) = ((u as f64 + 0.5) / out_w as f64, (v as f64 + 0.5) / out_w as f64);
            let Some((gx, gy)) = projection.ground_offset(iu, iv) else {
                continue;
            };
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn frame(yaw: f64, pitch: f64, roll: f64) -> Frame {
        Frame {
            centre_x: Metres(0.0),
            centre_y: Metres(0.0),
            width: Metres(300.0),
            aspect: 0.75,
            yaw: Degrees(yaw),
            height: Metres(200.0),
            pitch: Degrees(pitch),
            roll: Degrees(roll),
        }
    }

    fn close(a: (f64, f64), b: (f64, f64)) -> bool {
        (a.0 - b.0).abs() < 1e-6 && (a.1 - b.1).abs() < 1e-6
    }

    #[test]
    fn a_nadir_frame_is_its_footprint_turned_by_the_yaw() {
        let f = frame(0.0, 0.0, 0.0);
        assert!(close(f.ground_offset(0.5, 0.375).unwrap(), (0.0, 0.0)));
        // North up: the top-right corner lies north-east, half the footprint across.
        assert!(close(f.ground_offset(1.0, 0.0).unwrap(), (150.0, 112.5)));
        // Facing east, the image's top points east and its right south.
        let e = frame(90.0, 0.0, 0.0);
        assert!(close(e.ground_offset(0.5, 0.0).unwrap(), (112.5, 0.0)));
        assert!(close(e.ground_offset(1.0, 0.375).unwrap(), (0.0, -150.0)));
        assert!((f.half_extent().0 - 150.0).abs() < 1e-9);
        assert!((f.reach().0 - 187.5).abs() < 1e-9);
    }

    #[test]
    fn a_tilted_camera_looks_ahead_of_the_ground_point_below_it() {
        let h = 200.0;
        for (yaw, bearing_of_top) in [(0.0f64, 0.0f64), (90.0, 90.0), (-30.0, -30.0)] {
            let b = bearing_of_top.to_radians();
            // Pitched 10 degrees: the photo's centre is h tan 10 ahead, toward its top edge.
            let (dx, dy) = frame(yaw, 10.0, 0.0).ground_offset(0.5, 0.375).unwrap();
            let d = h * 10f64.to_radians().tan();
            assert!(close((dx, dy), (d * b.sin(), d * b.cos())), "yaw {yaw}: {dx}, {dy}");
            // Rolled 10 degrees: toward its right edge.
            let (dx, dy) = frame(yaw, 0.0, 10.0).ground_offset(0.5, 0.375).unwrap();
            let r = b + std::f64::consts::FRAC_PI_2;
            assert!(close((dx, dy), (d * r.sin(), d * r.cos())), "yaw {yaw}: {dx}, {dy}");
        }
        // The far edge is farther than the near one, and the radius bounds every tilt up to its own.
        let f = frame(0.0, 10.0, 0.0);
        let (far, near) = (
            f.ground_offset(0.5, 0.0).unwrap().1,
            -f.ground_offset(0.5, 0.75).unwrap().1,
        );
        assert!(far > near + 20.0, "{far} {near}");
        for (p, r) in [(10.0, 10.0), (-10.0, 10.0), (10.0, -10.0), (-10.0, -10.0), (0.0, 10.0)] {
            let reach = frame(0.0, p, r).reach().0;
            let widest = (0..360)
                .map(|yaw| frame(yaw as f64, p, r).half_extent().0)
                .fold(0.0, f64::max);
            assert!(
                widest <= reach + 1e-9 && widest > reach * 0.99,
                "{p} {r}: {widest} {reach}"
            );
        }
        assert!(
            frame(0.0, 89.9, 0.0).ground_offset(0.5, 0.0).is_none(),
            "a ray above the horizon"
        );
    }

    #[test]
    fn no_realism_draws_nothing_and_changes_nothing() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let look = Realism::NONE.draw(&mut rng);
        assert_eq!(rng.random::<u64>(), ChaCha8Rng::seed_from_u64(5).random::<u64>());
        let img = Rgb32FImage::from_fn(8, 6, |u, v| Rgb([u as f32 / 8.0, v as f32 / 6.0, 0.3]));
        let same = degrade(img.clone(), &look);
        for (a, b) in img.pixels().zip(same.pixels()) {
            for k in 0..3 {
                assert!((a.0[k] - b.0[k]).abs() < 1e-6);
            }
        }
        assert_eq!(look.jpeg_quality, 90);
    }

    #[test]
    fn each_change_does_what_it_says() {
        let none = Realism::NONE.draw(&mut ChaCha8Rng::seed_from_u64(1));
        let red = Rgb32FImage::from_pixel(4, 4, Rgb([0.8, 0.1, 0.1]));
        // A hue rotation of 120 degrees turns red into green and keeps grey grey.
        let turned = degrade(red.clone(), &Look { hue_deg: 120.0, ..none });
        let p = turned.get_pixel(1, 1).0;
        assert!((p[1] - 0.8).abs() < 1e-4 && (p[0] - 0.1).abs() < 1e-4, "{p:?}");
        let grey = Rgb32FImage::from_pixel(4, 4, Rgb([0.4, 0.4, 0.4]));
        let g = degrade(grey.clone(), &Look { hue_deg: 77.0, ..none }).get_pixel(0, 0).0;
        assert!(g.iter().all(|v| (v - 0.4).abs() < 1e-5), "{g:?}");
        // Full haze is the veil; a cast scales each channel.
        let h = degrade(red.clone(), &Look { haze: 1.0, ..none }).get_pixel(2, 2).0;
        assert!(h.iter().zip(HAZE).all(|(a, b)| (a - b).abs() < 1e-6), "{h:?}");
        let c = degrade(
            grey.clone(),
            &Look {
                cast: [1.2, 1.0, 0.5],
                ..none
            },
        )
        .get_pixel(0, 0)
        .0;
        assert!((c[0] - 0.48).abs() < 1e-5 && (c[2] - 0.2).abs() < 1e-5, "{c:?}");
        // Defocus spreads a point over a disc and keeps the total.
        let mut dot = Rgb32FImage::new(15, 15);
        dot.put_pixel(7, 7, Rgb([1.0, 1.0, 1.0]));
        let d = degrade(
            dot,
            &Look {
                defocus_px: 3.0,
                ..none
            },
        );
        let lit = d.pixels().filter(|p| p.0[0] > 0.0).count();
        let total: f32 = d.pixels().map(|p| p.0[0]).sum();
        assert_eq!(lit, 29, "the pixels within 3 of the centre");
        assert!((total - 1.0).abs() < 1e-4, "{total}");
        // The hard preset's draws stay within its bounds.
        let hard = RealismLevel::Hard.realism();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for _ in 0..200 {
            let l = hard.draw(&mut rng);
            assert!(l.pitch.0.abs() <= 10.0 && l.roll.0.abs() <= 10.0);
            assert!((35..=90).contains(&l.jpeg_quality));
            assert!(l.cast.iter().all(|c| (0.8..=1.2).contains(c)) && (0.0..=0.3).contains(&l.haze));
        }
    }
}
