//! What a query photo says of itself. Its EXIF (read by kamadak-exif) and its XMP packet (the one the
//! `image` crate extracts from JPEG, PNG, WebP and TIFF, parsed by namespace with roxmltree) are read
//! into one [`PhotoMeta`], each value with the field that gave it, as OpenDroneMap's photo reader
//! does across drone makers. From it come the photo's own camera ([`intrinsics`]), its attitude
//! ([`attitude`]) and the view of it that lines up with the database's tiles ([`frame`]).
//! `hevpr synth-queries` writes the same fields into its photos ([`mod@write`]).
//!
//! Nothing here fails a photo: an unreadable block or a value that cannot be true (a focal length of
//! 0, a yaw of 720 degrees, a latitude past 90) is left out and said in [`PhotoMeta::problems`],
//! which every answer carries.

pub mod attitude;
mod exif;
pub mod frame;
pub mod intrinsics;
pub mod write;
mod xmp;

use crate::encoder::preprocess::{decode_image, DecodeError, MAX_PIXELS};
use crate::error::FileError;
use crate::units::{Degrees, Metres};
use image::Rgb32FImage;
use serde::Serialize;
use std::path::Path;

pub use attitude::{Attitude, Convention};
pub use frame::{frame_photo, FrameError, FrameOptions, Framed, Framing, PhotoReading, MAX_TILT_DEG};
pub use intrinsics::{FocalGiven, PhotoCamera};

/// A value and the metadata field it came from (`EXIF FocalLength`, `XMP drone-dji:GimbalYawDegree`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Sourced<T> {
    pub value: T,
    pub source: String,
}

impl<T> Sourced<T> {
    pub fn new(value: T, source: impl Into<String>) -> Sourced<T> {
        Sourced {
            value,
            source: source.into(),
        }
    }
}

/// A position in WGS 84 from the photo's metadata.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GpsFix {
    pub lat: Degrees,
    pub lon: Degrees,
    /// Altitude above sea level, when recorded.
    pub alt_m: Option<f64>,
}

/// One maker's camera (or airframe) angles as recorded, and the convention they follow.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Angles {
    pub yaw_deg: Option<f64>,
    pub pitch_deg: Option<f64>,
    pub roll_deg: Option<f64>,
    pub convention: Convention,
    /// The fields, e.g. `XMP drone-dji:Gimbal{Yaw,Pitch,Roll}Degree`.
    pub source: String,
}

/// DJI's lens calibration (`drone-dji:DewarpData`): focal lengths and the principal point's offset
/// from the image centre, in pixels of the full-size image; the distortion terms are not used.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Dewarp {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// Everything hevpr reads from a photo's metadata.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PhotoMeta {
    /// The decoded image's size, pixels.
    pub width_px: u32,
    pub height_px: u32,
    /// The size EXIF records (PixelX/YDimension, else ImageWidth/Length): the size the camera's pixel
    /// values refer to, which a resized copy no longer has.
    pub exif_size: Option<(u32, u32)>,
    pub make: Option<String>,
    pub model: Option<String>,
    /// EXIF FocalLength, millimetres.
    pub focal_mm: Option<f64>,
    /// EXIF FocalPlaneX/YResolution in pixels per millimetre (its unit applied).
    pub focal_plane_px_per_mm: Option<(f64, f64)>,
    /// EXIF FocalLengthIn35mmFilm, millimetres.
    pub focal_35mm: Option<f64>,
    /// When the photo was taken (EXIF DateTimeOriginal), `YYYY-MM-DDTHH:MM:SS`, local camera time.
    pub time: Option<String>,
    pub gps: Option<Sourced<GpsFix>>,
    /// EXIF GPSImgDirection: degrees clockwise from north to the image's top edge.
    pub image_direction_deg: Option<Sourced<f64>>,
    /// The camera's (gimbal's) angles.
    pub camera: Option<Angles>,
    /// The airframe's angles.
    pub flight: Option<Angles>,
    /// Height above the take-off point (DJI RelativeAltitude), metres.
    pub relative_altitude: Option<Sourced<Metres>>,
    /// Height above sea level (DJI AbsoluteAltitude), metres.
    pub absolute_altitude: Option<Sourced<Metres>>,
    /// DJI CalibratedFocalLength, pixels of the full-size image.
    pub calibrated_focal_px: Option<f64>,
    /// DJI CalibratedOpticalCenterX/Y, pixels of the full-size image.
    pub optical_centre_px: Option<(f64, f64)>,
    pub dewarp: Option<Dewarp>,
    /// Blocks and fields that were present but unreadable or impossible, each naming its field.
    pub problems: Vec<String>,
}

impl PhotoMeta {
    /// No metadata, for an image of `width_px` x `height_px`.
    pub fn of_size(width_px: u32, height_px: u32) -> PhotoMeta {
        PhotoMeta {
            width_px,
            height_px,
            ..PhotoMeta::default()
        }
    }

    /// The metadata of image file bytes whose decoded size is `width_px` x `height_px`.
    pub fn read(bytes: &[u8], width_px: u32, height_px: u32) -> PhotoMeta {
        let mut m = PhotoMeta::of_size(width_px, height_px);
        exif::read(bytes, &mut m);
        xmp::read(bytes, &mut m);
        m
    }

    /// The heading of the image's top edge the metadata gives, and its field: the camera's attitude
    /// (its yaw and, when known, pitch and roll), else the airframe's yaw, else EXIF GPSImgDirection.
    pub fn heading(&self) -> Option<Sourced<Degrees>> {
        if let Some(a) = self.attitude() {
            return Some(Sourced::new(a.value.heading(), a.source));
        }
        if let Some(f) = &self.flight {
            if let Some(y) = f.yaw_deg {
                return Some(Sourced::new(Degrees(y), f.source.clone()));
            }
        }
        self.image_direction_deg
            .as_ref()
            .map(|d| Sourced::new(Degrees(d.value), d.source.clone()))
    }

    /// The camera's attitude: from its yaw, pitch and roll, a missing pitch or roll taken as
    /// straight down and level; `None` without a camera yaw.
    pub fn attitude(&self) -> Option<Sourced<Attitude>> {
        let c = self.camera.as_ref()?;
        let yaw = c.yaw_deg?;
        let pitch = c.pitch_deg.unwrap_or(c.convention.nadir_pitch_deg());
        let roll = c.roll_deg.unwrap_or(0.0);
        let a = Attitude::from_angles(Degrees(yaw), Degrees(pitch), Degrees(roll), c.convention);
        Some(Sourced::new(a, c.source.clone()))
    }

    /// The first problem with a field a heading comes from (a yaw, GPSImgDirection): why a heading
    /// the photo carries may not have been used.
    pub fn heading_problem(&self) -> Option<&str> {
        (self.problems.iter())
            .find(|p| p.contains("Yaw") || p.contains("GPSImgDirection"))
            .map(String::as_str)
    }

    /// Whether the camera's pitch is recorded, so its tilt is known rather than assumed.
    pub fn tilt_known(&self) -> bool {
        self.camera.as_ref().is_some_and(|c| c.pitch_deg.is_some())
    }
}

/// A photo as read: its pixels, RGB in [0, 1], and its metadata.
#[derive(Debug, Clone)]
pub struct Photo {
    pub image: Rgb32FImage,
    pub meta: PhotoMeta,
}

/// Decodes image bytes (JPEG, PNG or TIFF, at most [`MAX_PIXELS`]) and reads their metadata.
pub fn decode_photo(bytes: &[u8]) -> Result<Photo, DecodeError> {
    let img = decode_image(bytes, MAX_PIXELS)?;
    let meta = PhotoMeta::read(bytes, img.width(), img.height());
    Ok(Photo {
        image: img.to_rgb32f(),
        meta,
    })
}

/// [`decode_photo`] of several files, decoded in parallel; each error names its file.
pub fn open_photos<P: AsRef<Path> + Sync>(paths: &[P]) -> Vec<Result<Photo, FileError>> {
    use rayon::prelude::*;
    paths
        .par_iter()
        .map(|p| {
            let p = p.as_ref();
            let bytes = std::fs::read(p).map_err(|e| FileError::new(p, e))?;
            decode_photo(&bytes).map_err(|e| FileError::new(p, format!("not a readable image: {e}")))
        })
        .collect()
}

/// The metadata of an image file without decoding its pixels (only its header, for the size).
pub fn read_meta(path: &Path) -> Result<PhotoMeta, FileError> {
    let bytes = std::fs::read(path).map_err(|e| FileError::new(path, e))?;
    let (w, h) = image::ImageReader::new(std::io::Cursor::new(&bytes))
        .with_guessed_format()
        .map_err(|e| FileError::new(path, e))?
        .into_dimensions()
        .map_err(|e| FileError::new(path, format!("not a readable image: {e}")))?;
    Ok(PhotoMeta::read(&bytes, w, h))
}

/// Checks an angle read from `field`: finite and within +-`max` degrees, else a problem naming it.
fn check_angle(v: f64, field: &str, max: f64, problems: &mut Vec<String>) -> Option<f64> {
    if v.is_finite() && v.abs() <= max {
        Some(v)
    } else {
        problems.push(format!("{field}: {v} degrees is not an angle in [-{max}, {max}]"));
        None
    }
}

/// Checks a GPS position read from `field`.
fn check_position(lat: f64, lon: f64, field: &str, problems: &mut Vec<String>) -> bool {
    let ok = lat.is_finite() && lon.is_finite() && lat.abs() <= 90.0 && lon.abs() <= 180.0;
    if !ok {
        problems.push(format!(
            "{field}: latitude {lat}, longitude {lon} is not a position (latitude within +-90, longitude within +-180)"
        ));
    }
    ok
}

/// Checks a positive length read from `field` (a focal length, a resolution).
fn check_positive(v: f64, field: &str, unit: &str, problems: &mut Vec<String>) -> Option<f64> {
    if v.is_finite() && v > 0.0 {
        Some(v)
    } else {
        problems.push(format!("{field}: {v} {unit} is not positive"));
        None
    }
}
