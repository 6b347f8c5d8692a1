//! Simulated photos from the map's imagery: a nadir camera frame at any heading rendered from the
//! mosaic, then developed with photometric jitter and noise. `hevpr synth-queries` writes them as query
//! sets; training renders its views with them.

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
    epsg: Epsg,
    frame: &Frame,
    width_px: u32,
) -> Result<(Rgb32FImage, f64), ImageryError> {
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
