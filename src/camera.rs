//! The nadir pinhole camera: image size and focal length in pixels, and the ground footprint they give.

use crate::units::{Degrees, Metres, Pixels};
use serde::{Deserialize, Serialize};

/// A downward-looking pinhole camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Image width in pixels.
    pub width_px: Pixels,
    /// Image height in pixels.
    pub height_px: Pixels,
    /// Focal length in pixels.
    pub focal_px: Pixels,
}

impl Camera {
    /// A camera from its focal length in pixels.
    pub fn new(width_px: Pixels, height_px: Pixels, focal_px: Pixels) -> Self {
        Camera {
            width_px,
            height_px,
            focal_px,
        }
    }

    /// A camera from its horizontal field of view: focal = (width / 2) / tan(hfov / 2).
    pub fn from_hfov(width_px: Pixels, height_px: Pixels, hfov: Degrees) -> Self {
        let focal = width_px.0 / 2.0 / (hfov.to_radians() / 2.0).tan();
        Camera::new(width_px, height_px, Pixels(focal))
    }

    /// The horizontal field of view.
    pub fn hfov(&self) -> Degrees {
        Degrees((2.0 * (self.width_px.0 / 2.0 / self.focal_px.0).atan()).to_degrees())
    }

    /// Side of the square ground footprint that a centre-cropped query covers from height `h`:
    /// h * min(width, height) / focal.
    ///
    /// # Units
    /// `h` above ground and the result in metres.
    pub fn square_footprint(&self, h: Metres) -> Metres {
        Metres(h.0 * self.width_px.0.min(self.height_px.0) / self.focal_px.0)
    }

    /// Width of the full ground footprint from height `h`: h * width / focal.
    ///
    /// # Units
    /// `h` above ground and the result in metres.
    pub fn footprint_width(&self, h: Metres) -> Metres {
        Metres(h.0 * self.width_px.0 / self.focal_px.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn footprint_from_focal() {
        // 4000 x 3000 px, f = 3000 px: the square crop is 3000 px, so side = h.
        let cam = Camera::new(Pixels(4000.0), Pixels(3000.0), Pixels(3000.0));
        assert_eq!(cam.square_footprint(Metres(150.0)), Metres(150.0));
        assert!((cam.footprint_width(Metres(150.0)).0 - 200.0).abs() < 1e-12);
    }

    #[test]
    fn footprint_from_hfov() {
        // 90 degrees: focal = w / 2, so the width footprint is 2 h.
        let cam = Camera::from_hfov(Pixels(1000.0), Pixels(1000.0), Degrees(90.0));
        assert!((cam.focal_px.0 - 500.0).abs() < 1e-9);
        assert!((cam.square_footprint(Metres(100.0)).0 - 200.0).abs() < 1e-9);
        assert!((cam.hfov().0 - 90.0).abs() < 1e-9);
        // 60 degrees on a 4:3 sensor: side = h * 0.75 * 2 tan(30) = 0.8660 h.
        let cam = Camera::from_hfov(Pixels(4000.0), Pixels(3000.0), Degrees(60.0));
        let expected = 300.0 * 0.75 * 2.0 * (30f64).to_radians().tan();
        assert!((cam.square_footprint(Metres(300.0)).0 - expected).abs() < 1e-9);
        assert!((expected - 259.8076).abs() < 1e-4);
    }
}
