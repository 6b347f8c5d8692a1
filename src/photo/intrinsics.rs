//! A photo's own camera: its focal length in pixels of the file as it is, and its principal point,
//! each from the first source that has it.

use super::PhotoMeta;
use crate::camera::Camera;
use crate::units::{Degrees, Pixels};
use serde::Serialize;

/// The diagonal of a 35 mm film frame (36 x 24 mm), millimetres: what FocalLengthIn35mmFilm is
/// defined on.
pub(super) const FILM_DIAGONAL_MM: f64 = 43.266_615;

/// A focal length given with the lookup, which comes before anything the photo says.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FocalGiven {
    /// Pixels of the file as it is.
    Px(Pixels),
    /// The horizontal field of view.
    Hfov(Degrees),
}

impl FocalGiven {
    /// A focal length of `f` pixels, checked: finite and positive.
    pub fn px(f: f64) -> Result<FocalGiven, String> {
        if f.is_finite() && f > 0.0 {
            Ok(FocalGiven::Px(Pixels(f)))
        } else {
            Err(format!("{f} is not a positive number of pixels"))
        }
    }

    /// A horizontal field of view of `deg` degrees, checked: within (1, 179).
    pub fn hfov(deg: f64) -> Result<FocalGiven, String> {
        if deg > 1.0 && deg < 179.0 {
            Ok(FocalGiven::Hfov(Degrees(deg)))
        } else {
            Err(format!("{deg} is not a field of view in (1, 179) degrees"))
        }
    }
}

/// A photo's pinhole camera, in pixels of the file as it is.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PhotoCamera {
    pub focal_px: f64,
    /// The principal point (column, row), pixels from the top-left corner.
    pub principal_px: (f64, f64),
    /// How the focal length was found (`EXIF FocalLength x FocalPlaneXResolution`, `the recipe's camera`).
    pub focal_source: String,
    /// How the principal point was found.
    pub principal_source: String,
    /// True when nothing in the photo gave a focal length and the recipe's camera is assumed.
    pub assumed: bool,
}

impl PhotoCamera {
    /// The camera of a photo described by `meta`: [`PhotoCamera::from_metadata`], else `recipe`'s
    /// (scaled to the photo's width), marked as assumed.
    pub fn of(meta: &PhotoMeta, given: Option<FocalGiven>, recipe: &Camera) -> PhotoCamera {
        PhotoCamera::from_metadata(meta, given).unwrap_or_else(|| {
            let mut c = PhotoCamera::with_focal(
                meta,
                recipe.focal_px.0 * meta.width_px as f64 / recipe.width_px.0,
                "the recipe's camera (the photo gives no focal length)".into(),
            );
            c.assumed = true;
            c
        })
    }

    /// The camera `given` or the metadata says: the focal length from `given`, else DJI's
    /// DewarpData, else CalibratedFocalLength, else FocalLength x FocalPlaneXResolution, else
    /// FocalLengthIn35mmFilm (on the frame's diagonal, so a 4:3 sensor is not taken as 36 mm wide).
    /// Pixel values of the full-size image are scaled to the file's width, since a resized copy keeps
    /// its original's EXIF. `None` when nothing gives a focal length.
    pub fn from_metadata(meta: &PhotoMeta, given: Option<FocalGiven>) -> Option<PhotoCamera> {
        let (w, h) = (meta.width_px as f64, meta.height_px as f64);
        let scale = w / meta.exif_size.map_or(w, |(ew, _)| ew as f64);
        let scaled = scaled_note(meta);
        let (focal_px, focal_source) = if let Some(g) = given {
            match g {
                FocalGiven::Px(f) => (f.0, "given in pixels".to_string()),
                FocalGiven::Hfov(a) => (
                    w / 2.0 / (a.to_radians() / 2.0).tan(),
                    format!("given as a {:.1} degree horizontal field of view", a.0),
                ),
            }
        } else if let Some(d) = meta.dewarp {
            (d.fx * scale, format!("XMP drone-dji:DewarpData fx{scaled}"))
        } else if let Some(f) = meta.calibrated_focal_px {
            (f * scale, format!("XMP drone-dji:CalibratedFocalLength{scaled}"))
        } else if let (Some(mm), Some((px_per_mm, _))) = (meta.focal_mm, meta.focal_plane_px_per_mm) {
            (
                mm * px_per_mm * scale,
                format!("EXIF FocalLength x FocalPlaneXResolution{scaled}"),
            )
        } else if let Some(f35) = meta.focal_35mm {
            (
                f35 * w.hypot(h) / FILM_DIAGONAL_MM,
                "EXIF FocalLengthIn35mmFilm, on the frame's diagonal".to_string(),
            )
        } else {
            return None;
        };
        Some(PhotoCamera::with_focal(meta, focal_px, focal_source))
    }

    /// The horizontal field of view of the file as it is.
    pub fn hfov_deg(&self, width_px: u32) -> f64 {
        (2.0 * (width_px as f64 / 2.0 / self.focal_px).atan()).to_degrees()
    }

    /// A camera of focal length `focal_px` with the principal point the metadata gives.
    fn with_focal(meta: &PhotoMeta, focal_px: f64, focal_source: String) -> PhotoCamera {
        let (w, h) = (meta.width_px as f64, meta.height_px as f64);
        let scale = w / meta.exif_size.map_or(w, |(ew, _)| ew as f64);
        let scaled = scaled_note(meta);
        let (principal_px, principal_source) = if let Some(d) = meta.dewarp {
            (
                (w / 2.0 + d.cx * scale, h / 2.0 + d.cy * scale),
                format!("XMP drone-dji:DewarpData cx, cy{scaled}"),
            )
        } else if let Some((cx, cy)) = meta.optical_centre_px {
            (
                (cx * scale, cy * scale),
                format!("XMP drone-dji:CalibratedOpticalCenterX/Y{scaled}"),
            )
        } else {
            ((w / 2.0, h / 2.0), "the image centre".to_string())
        };
        PhotoCamera {
            focal_px,
            principal_px,
            focal_source,
            principal_source,
            assumed: false,
        }
    }
}

/// How pixel values of the full-size image were scaled to the file's width, for a source's name.
fn scaled_note(meta: &PhotoMeta) -> String {
    match meta.exif_size {
        Some((ew, _)) if ew != meta.width_px => format!(
            ", scaled by {:.4} from the {ew} px wide original",
            meta.width_px as f64 / ew as f64
        ),
        _ => String::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::photo::Dewarp;

    #[test]
    fn the_first_source_found_wins_and_is_scaled_to_the_file() {
        let recipe = Camera::new(Pixels(4000.0), Pixels(3000.0), Pixels(2857.0));
        let mut m = PhotoMeta::of_size(1000, 750);
        let cam = PhotoCamera::of(&m, None, &recipe);
        assert!(cam.assumed && (cam.focal_px - 714.25).abs() < 1e-9);
        // 35 mm equivalent 24 mm on a 4:3 frame: 24 x 1250 / 43.27 = 693.4 px (36 mm rule: 666.7).
        m.focal_35mm = Some(24.0);
        let cam = PhotoCamera::of(&m, None, &recipe);
        assert!((cam.focal_px - 693.37).abs() < 0.01, "{}", cam.focal_px);
        // 8.8 mm at 4000 px over 13.2 mm, recorded for the 4000 px original of this 1000 px copy.
        m.focal_mm = Some(8.8);
        m.focal_plane_px_per_mm = Some((4000.0 / 13.2, 4000.0 / 13.2));
        m.exif_size = Some((4000, 3000));
        let cam = PhotoCamera::of(&m, None, &recipe);
        assert!((cam.focal_px - 8.8 * 4000.0 / 13.2 / 4.0).abs() < 1e-9);
        assert!(cam.focal_source.contains("scaled by 0.25"), "{}", cam.focal_source);
        m.calibrated_focal_px = Some(2900.0);
        assert!((PhotoCamera::of(&m, None, &recipe).focal_px - 725.0).abs() < 1e-9);
        m.dewarp = Some(Dewarp {
            fx: 2950.0,
            fy: 2950.0,
            cx: 8.0,
            cy: -4.0,
        });
        let cam = PhotoCamera::of(&m, None, &recipe);
        assert!((cam.focal_px - 737.5).abs() < 1e-9);
        assert_eq!(cam.principal_px, (502.0, 374.0));
        let given = PhotoCamera::of(&m, Some(FocalGiven::Hfov(Degrees(90.0))), &recipe);
        assert!((given.focal_px - 500.0).abs() < 1e-9 && !given.assumed);
    }
}
